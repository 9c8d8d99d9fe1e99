//! Camera streams stored as video, as LeRobot writes them: AV1 (its default) or H.264 in MP4,
//! 8-bit yuv420p (`info.json`'s `video.codec` / `video.pix_fmt`).
//!
//! Demuxing is [`re_mp4`] (the pure-Rust MP4 reader of the Rerun viewer). AV1 decoding is
//! [`rav1d`] (the pure-Rust port of dav1d, the decoder ffmpeg and so PyAV and LeRobot use),
//! built without its assembly so nothing beyond cargo is needed. Both were chosen over
//! `mp4parse` (Firefox's demuxer, which gives sample tables only through an unstable module)
//! and over the `dav1d` bindings (which link the C library). H.264 decoding is Cisco's
//! OpenH264 through the [`openh264`] crate, compiled from the C++ source that crate ships (no
//! system library; no Rust H.264 decoder of the field decodes High profile with B-frames yet).
//! Its colour description is read from the stream's SPS with [`h264_reader`].
//!
//! Frames are handed out in presentation order, each at its composition time: H.264 with
//! B-frames stores them in decode order, and OpenH264 reorders them (its input time stamp,
//! the sample's composition time, comes back with each picture).
//!
//! Colour: frames are converted to RGB as ffmpeg's swscale does by default for an untagged or
//! BT.601 stream (limited range, BT.601 matrix; BT.709 and full range where the stream says
//! so), each chroma sample covering its 2 x 2 pixels.

use std::path::Path;
use std::ptr::NonNull;

use fact_core::Image;

use crate::DataError;

/// One decoded frame: its presentation time in seconds from the file's start, and its pixels.
pub struct VideoFrame {
    /// Presentation time (s).
    pub time: f64,
    /// RGB pixels.
    pub image: Image,
}

fn bad(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Dataset {
        path: path.display().to_string(),
        message: message.into(),
    }
}

/// A video decoder for one track: samples go in (in decode order, with their composition
/// time), pictures come out in presentation order.
trait FrameDecoder {
    /// Hands one sample (an access unit / temporal unit) to the decoder.
    fn send(&mut self, data: &[u8], timestamp: i64) -> Result<(), String>;
    /// The next decoded picture with its composition time, or None when it needs more data.
    fn picture(&mut self) -> Result<Option<(i64, Image)>, String>;
    /// The stream has ended: pictures the decoder holds back become available to `picture`.
    fn finish(&mut self) -> Result<(), String>;
}

/// Decodes every frame of the first video track of the MP4 file at `path`, in presentation
/// order, handing each to `on_frame` (so a long file never sits decoded in memory).
pub fn decode_mp4(
    path: &Path,
    mut on_frame: impl FnMut(VideoFrame) -> Result<(), DataError>,
) -> Result<(), DataError> {
    let bytes = std::fs::read(path).map_err(crate::error::io(path))?;
    let mp4 = re_mp4::Mp4::read_bytes(&bytes)
        .map_err(|e| bad(path, format!("not a readable MP4 file: {e}")))?;
    let refused = |codec: &str| {
        bad(
            path,
            format!(
                "video codec {codec}: fact decodes AV1 (LeRobot's default, `vcodec=\"libsvtav1\"`) \
                 and H.264 (`vcodec=\"h264\"`); re-encode the dataset's videos as one of them or \
                 store its frames as images"
            ),
        )
    };
    let Some(track) = mp4
        .tracks()
        .values()
        .find(|t| t.kind == Some(re_mp4::TrackKind::Video))
    else {
        // A video track of a codec the demuxer does not know has no kind: name its sample
        // entry's four-character code.
        let unknown: Vec<String> = mp4
            .tracks()
            .values()
            .filter_map(|t| match &t.trak(&mp4).mdia.minf.stbl.stsd.contents {
                re_mp4::StsdBoxContent::Unknown(code) => Some(code.to_string()),
                _ => None,
            })
            .collect();
        return Err(if unknown.is_empty() {
            bad(path, "the file has no video track")
        } else {
            refused(&unknown.join(", "))
        });
    };
    let codec = track.codec_string(&mp4).unwrap_or_else(|| "unknown".into());
    let mut decoder: Box<dyn FrameDecoder> = match &track.trak(&mp4).mdia.minf.stbl.stsd.contents {
        re_mp4::StsdBoxContent::Av01(_) => Box::new(Av1Decoder::new().map_err(|m| bad(path, m))?),
        re_mp4::StsdBoxContent::Avc1(avc1) => {
            Box::new(H264Decoder::new(avc1).map_err(|m| bad(path, m))?)
        }
        _ => return Err(refused(&codec)),
    };
    let timescale = track.timescale.max(1) as f64;
    let seconds = |ts: i64| ts as f64 / timescale;
    let mut emit = |(ts, image): (i64, Image)| {
        on_frame(VideoFrame {
            time: seconds(ts),
            image,
        })
    };
    for s in &track.samples {
        let range = s.byte_range();
        let data = bytes.get(range.clone()).ok_or_else(|| {
            bad(
                path,
                format!(
                    "sample {} at bytes {range:?} runs past the file's end",
                    s.id
                ),
            )
        })?;
        let time = seconds(s.composition_timestamp);
        decoder
            .send(data, s.composition_timestamp)
            .map_err(|m| bad(path, format!("sample {} (t = {time:.4} s): {m}", s.id)))?;
        while let Some(picture) = decoder
            .picture()
            .map_err(|m| bad(path, format!("sample {}: {m}", s.id)))?
        {
            emit(picture)?;
        }
    }
    decoder.finish().map_err(|m| bad(path, m))?;
    while let Some(picture) = decoder.picture().map_err(|m| bad(path, m))? {
        emit(picture)?;
    }
    Ok(())
}

/// An H.264 decoder for MP4's length-prefixed samples: OpenH264, single-threaded, fed Annex B
/// (start codes), the SPS and PPS of the sample entry before the first sample.
struct H264Decoder {
    decoder: openh264::decoder::Decoder,
    /// Bytes of each NAL unit's length prefix in the samples (1, 2 or 4).
    length_size: usize,
    /// The sample entry's parameter sets as Annex B, sent with the first sample.
    parameter_sets: Vec<u8>,
    /// The conversion the SPS asks for.
    matrix: YuvMatrix,
    /// The current sample as Annex B (reused).
    annex_b: Vec<u8>,
    /// Decoded pictures not yet taken.
    ready: std::collections::VecDeque<(i64, Image)>,
}

impl H264Decoder {
    fn new(avc1: &re_mp4::Avc1Box) -> Result<Self, String> {
        let avcc = &avc1.avcc.contents;
        let length_size = avcc.length_size_minus_one as usize + 1;
        if ![1, 2, 4].contains(&length_size) {
            return Err(format!(
                "avcC: NAL length size {length_size} (MP4 allows 1, 2 or 4)"
            ));
        }
        let mut parameter_sets = Vec::new();
        for nal in avcc
            .sequence_parameter_sets
            .iter()
            .chain(&avcc.picture_parameter_sets)
        {
            parameter_sets.extend_from_slice(&[0, 0, 0, 1]);
            parameter_sets.extend_from_slice(&nal.bytes);
        }
        let matrix = match avcc.sequence_parameter_sets.first() {
            Some(sps) => sps_matrix(&sps.bytes)?,
            None => YuvMatrix::BT601,
        };
        let decoder = openh264::decoder::Decoder::new()
            .map_err(|e| format!("the H.264 decoder did not start: {e}"))?;
        Ok(Self {
            decoder,
            length_size,
            parameter_sets,
            matrix,
            annex_b: Vec::new(),
            ready: Default::default(),
        })
    }

    /// Takes the picture the last call produced, if `info` says there is one.
    fn take(
        &mut self,
        dst: &[*mut u8; 3],
        info: &openh264_sys2::SBufferInfo,
    ) -> Result<(), String> {
        if info.iBufferStatus != 1 || dst.iter().any(|p| p.is_null()) {
            return Ok(());
        }
        // SAFETY: with iBufferStatus 1 the decoder filled `sSystemBuffer`, the member of the
        // union it writes for its system-memory output.
        let sys = unsafe { info.UsrData.sSystemBuffer };
        let (w, h) = (sys.iWidth as usize, sys.iHeight as usize);
        let (ys, cs) = (sys.iStride[0] as usize, sys.iStride[1] as usize);
        if w == 0 || h == 0 || ys < w || cs < w.div_ceil(2) {
            return Err(format!(
                "the H.264 decoder gave a {w} x {h} picture with strides {ys} / {cs}"
            ));
        }
        // SAFETY: the three planes hold `h` rows of stride `ys` (luma) and `(h + 1) / 2` rows
        // of stride `cs` (chroma) until the next call into the decoder; they are copied out
        // here.
        let (y, u, v) = unsafe {
            (
                std::slice::from_raw_parts(dst[0], (h - 1) * ys + w),
                std::slice::from_raw_parts(dst[1], (h.div_ceil(2) - 1) * cs + w.div_ceil(2)),
                std::slice::from_raw_parts(dst[2], (h.div_ceil(2) - 1) * cs + w.div_ceil(2)),
            )
        };
        let image = planes_to_rgb(self.matrix, w, h, (y, ys), (u, cs), (v, cs))?;
        self.ready.push_back((info.uiOutYuvTimeStamp as i64, image));
        Ok(())
    }

    fn frames_remaining(&mut self) -> Result<i32, String> {
        let mut n: i32 = 0;
        // SAFETY: the option writes one int.
        let r = unsafe {
            self.decoder.raw_api().get_option(
                openh264_sys2::DECODER_OPTION_NUM_OF_FRAMES_REMAINING_IN_BUFFER,
                (&raw mut n).cast(),
            )
        };
        if r != 0 {
            return Err(format!(
                "the H.264 decoder's frame count failed (error {r})"
            ));
        }
        Ok(n)
    }
}

impl FrameDecoder for H264Decoder {
    fn send(&mut self, data: &[u8], timestamp: i64) -> Result<(), String> {
        self.annex_b.clear();
        // The sample entry's parameter sets, before the first sample only (emptied here).
        self.annex_b.append(&mut self.parameter_sets);
        let mut rest = data;
        while !rest.is_empty() {
            if rest.len() < self.length_size {
                return Err(format!(
                    "{} bytes left where a {}-byte NAL length was expected",
                    rest.len(),
                    self.length_size
                ));
            }
            let (len, tail) = rest.split_at(self.length_size);
            let n = len.iter().fold(0usize, |a, &b| (a << 8) | b as usize);
            if n > tail.len() {
                return Err(format!(
                    "a NAL unit of {n} bytes where {} are left",
                    tail.len()
                ));
            }
            self.annex_b.extend_from_slice(&[0, 0, 0, 1]);
            self.annex_b.extend_from_slice(&tail[..n]);
            rest = &tail[n..];
        }
        let mut dst = [std::ptr::null_mut::<u8>(); 3];
        let mut info = openh264_sys2::SBufferInfo {
            uiInBsTimeStamp: timestamp.max(0) as u64,
            ..Default::default()
        };
        // SAFETY: the input is `annex_b`, alive for the call; `dst` and `info` are written.
        let r = unsafe {
            self.decoder.raw_api().decode_frame_no_delay(
                self.annex_b.as_ptr(),
                self.annex_b.len() as i32,
                (&raw mut dst).cast(),
                &raw mut info,
            )
        };
        if r != 0 {
            return Err(format!(
                "the H.264 decoder refused the sample (state {r:#x}; OpenH264 decodes \
                 progressive 8-bit 4:2:0 Baseline, Main and High profile)"
            ));
        }
        self.take(&dst, &info)
    }

    fn picture(&mut self) -> Result<Option<(i64, Image)>, String> {
        Ok(self.ready.pop_front())
    }

    fn finish(&mut self) -> Result<(), String> {
        for _ in 0..self.frames_remaining()? {
            let mut dst = [std::ptr::null_mut::<u8>(); 3];
            let mut info = openh264_sys2::SBufferInfo::default();
            // SAFETY: `dst` and `info` are written by the call.
            let r = unsafe {
                self.decoder
                    .raw_api()
                    .flush_frame((&raw mut dst).cast(), &raw mut info)
            };
            if r != 0 {
                return Err(format!("the H.264 decoder failed flushing (state {r:#x})"));
            }
            self.take(&dst, &info)?;
        }
        Ok(())
    }
}

/// The YUV to RGB conversion an H.264 SPS asks for: BT.709 where its VUI says so, full range
/// where it says so, otherwise BT.601 limited range (what swscale assumes for an untagged
/// stream, as libx264 writes by default).
fn sps_matrix(sps: &[u8]) -> Result<YuvMatrix, String> {
    use h264_reader::nal::sps::SeqParameterSet;
    let rbsp = h264_reader::rbsp::decode_nal(sps).map_err(|e| format!("avcC: the SPS: {e}"))?;
    let sps = SeqParameterSet::from_bits(h264_reader::rbsp::BitReader::new(&rbsp[..]))
        .map_err(|e| format!("avcC: the SPS does not parse: {e:?}"))?;
    let mut matrix = YuvMatrix::BT601;
    if let Some(signal) = sps.vui_parameters.and_then(|v| v.video_signal_type) {
        matrix.full = signal.video_full_range_flag;
        if signal
            .colour_description
            .is_some_and(|c| c.matrix_coefficients == 1)
        {
            matrix = YuvMatrix {
                full: matrix.full,
                ..YuvMatrix::BT709
            };
        }
    }
    Ok(matrix)
}

/// dav1d's `EAGAIN`: feed more data, or no picture yet.
const EAGAIN: i32 = -11;

/// A single-threaded rav1d decoder through its C-style interface.
struct Av1Decoder {
    ctx: Option<rav1d::include::dav1d::dav1d::Dav1dContext>,
    /// Data sent but not yet taken by the decoder.
    pending: rav1d::include::dav1d::data::Dav1dData,
}

impl Av1Decoder {
    fn new() -> Result<Self, String> {
        use rav1d::include::dav1d::dav1d::Dav1dSettings;
        let mut settings = std::mem::MaybeUninit::<Dav1dSettings>::uninit();
        let mut ctx = None;
        // SAFETY: `dav1d_default_settings` initialises every field of the settings it is given;
        // `dav1d_open` reads them and writes the context.
        let r = unsafe {
            rav1d::src::lib::dav1d_default_settings(NonNull::new_unchecked(settings.as_mut_ptr()));
            let mut s = settings.assume_init();
            s.n_threads = 1;
            s.max_frame_delay = 1;
            rav1d::src::lib::dav1d_open(Some(NonNull::from(&mut ctx)), Some(NonNull::from(&mut s)))
        };
        if r.0 < 0 || ctx.is_none() {
            return Err(format!("the AV1 decoder did not start (error {})", r.0));
        }
        Ok(Self {
            ctx,
            pending: Default::default(),
        })
    }

    fn feed(&mut self) -> Result<(), String> {
        if self.pending.sz == 0 {
            return Ok(());
        }
        // SAFETY: the context is open and `pending` holds data from `dav1d_data_create`.
        let r = unsafe {
            rav1d::src::lib::dav1d_send_data(self.ctx, Some(NonNull::from(&mut self.pending)))
        };
        match r.0 {
            0 | EAGAIN => Ok(()),
            e => Err(format!("the AV1 decoder refused the data (error {e})")),
        }
    }
}

impl FrameDecoder for Av1Decoder {
    fn send(&mut self, data: &[u8], timestamp: i64) -> Result<(), String> {
        if data.is_empty() {
            return Ok(());
        }
        // SAFETY: `dav1d_data_create` allocates `len` bytes owned by `pending`, which we fill;
        // `dav1d_send_data` takes what it can and leaves the rest in `pending` (EAGAIN), which
        // `picture` feeds again after a picture is taken out.
        unsafe {
            rav1d::src::lib::dav1d_data_unref(Some(NonNull::from(&mut self.pending)));
            let p = rav1d::src::lib::dav1d_data_create(
                Some(NonNull::from(&mut self.pending)),
                data.len(),
            );
            if p.is_null() {
                return Err(format!("could not allocate {} bytes", data.len()));
            }
            std::ptr::copy_nonoverlapping(data.as_ptr(), p, data.len());
            self.pending.m.timestamp = timestamp;
        }
        self.feed()
    }

    /// The next decoded picture, as its timestamp and RGB pixels, or None when the decoder
    /// needs more data.
    fn picture(&mut self) -> Result<Option<(i64, Image)>, String> {
        use rav1d::include::dav1d::picture::Dav1dPicture;
        self.feed()?;
        let mut pic = Dav1dPicture::default();
        // SAFETY: the context is open; `pic` is written by the decoder and released below.
        let r =
            unsafe { rav1d::src::lib::dav1d_get_picture(self.ctx, Some(NonNull::from(&mut pic))) };
        if r.0 == EAGAIN {
            return Ok(None);
        }
        if r.0 < 0 {
            return Err(format!("the AV1 decoder failed (error {})", r.0));
        }
        // SAFETY: a picture returned by `dav1d_get_picture` has valid planes of its size and
        // strides until it is unreferenced, which happens right after the conversion.
        let out = unsafe { to_rgb(&pic) };
        let timestamp = pic.m.timestamp;
        // SAFETY: released once; `pic` is not read after.
        unsafe { rav1d::src::lib::dav1d_picture_unref(Some(NonNull::from(&mut pic))) };
        out.map(|image| Some((timestamp, image)))
    }

    fn finish(&mut self) -> Result<(), String> {
        // dav1d needs no signal: with no more data, `picture` drains what it holds.
        Ok(())
    }
}

impl Drop for Av1Decoder {
    fn drop(&mut self) {
        // SAFETY: `pending` is released once, and the context closed once.
        unsafe {
            rav1d::src::lib::dav1d_data_unref(Some(NonNull::from(&mut self.pending)));
            rav1d::src::lib::dav1d_close(Some(NonNull::from(&mut self.ctx)));
        }
    }
}

/// The colour conversion of a stream: BT.601 or BT.709, limited or full range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct YuvMatrix {
    /// Luma weights of red and blue (Kr, Kb).
    pub kr: f32,
    /// See `kr`.
    pub kb: f32,
    /// Full range (0-255) rather than limited (16-235 luma, 16-240 chroma).
    pub full: bool,
}

impl YuvMatrix {
    /// BT.601, limited range: ffmpeg's default for an untagged stream.
    pub const BT601: Self = Self {
        kr: 0.299,
        kb: 0.114,
        full: false,
    };
    /// BT.709, limited range.
    pub const BT709: Self = Self {
        kr: 0.2126,
        kb: 0.0722,
        full: false,
    };

    /// Y, U, V of one RGB triple (0-255 each), unrounded: the inverse of [`rgb`](Self::rgb)
    /// before its truncation, for writing video ([`crate::video_write`]).
    pub fn yuv(&self, [r, g, b]: [f32; 3]) -> [f32; 3] {
        let (ys, cs, y0) = if self.full {
            (1.0, 1.0, 0.0)
        } else {
            (219.0 / 255.0, 224.0 / 255.0, 16.0)
        };
        let luma = self.kr * r + (1.0 - self.kr - self.kb) * g + self.kb * b;
        [
            y0 + ys * luma,
            128.0 + cs * (b - luma) / (2.0 * (1.0 - self.kb)),
            128.0 + cs * (r - luma) / (2.0 * (1.0 - self.kr)),
        ]
    }

    /// RGB of one Y, U, V triple, truncated and clamped.
    #[inline]
    pub fn rgb(&self, y: u8, u: u8, v: u8) -> [u8; 3] {
        let (ys, cs, y0) = if self.full {
            (1.0, 1.0, 0.0)
        } else {
            (255.0 / 219.0, 255.0 / 224.0, 16.0)
        };
        let yf = (y as f32 - y0) * ys;
        let (uf, vf) = ((u as f32 - 128.0) * cs, (v as f32 - 128.0) * cs);
        let kg = 1.0 - self.kr - self.kb;
        let r = yf + 2.0 * (1.0 - self.kr) * vf;
        let b = yf + 2.0 * (1.0 - self.kb) * uf;
        let g = yf
            - 2.0 * self.kb * (1.0 - self.kb) / kg * uf
            - 2.0 * self.kr * (1.0 - self.kr) / kg * vf;
        // Truncated, as swscale's fixed-point conversion truncates: against PyAV's
        // `to_ndarray(format="rgb24")` this is within 2 levels (mean 0.6) where rounding
        // is within 3 (mean 1.1), biased upwards by about one level.
        [r, g, b].map(|c| c.floor().clamp(0.0, 255.0) as u8)
    }
}

/// An 8-bit 4:2:0 picture as RGB.
///
/// # Safety
/// `pic` must be a picture from `dav1d_get_picture` that has not been unreferenced.
unsafe fn to_rgb(pic: &rav1d::include::dav1d::picture::Dav1dPicture) -> Result<Image, String> {
    use rav1d::include::dav1d::headers::{DAV1D_MC_BT709, DAV1D_PIXEL_LAYOUT_I420};
    let (w, h) = (pic.p.w as usize, pic.p.h as usize);
    if w == 0 || h == 0 {
        return Err(format!("a {w} x {h} picture"));
    }
    if pic.p.bpc != 8 || pic.p.layout != DAV1D_PIXEL_LAYOUT_I420 {
        return Err(format!(
            "a {}-bit picture of layout {}: fact reads 8-bit yuv420p (LeRobot's default pix_fmt)",
            pic.p.bpc, pic.p.layout
        ));
    }
    let (Some(yp), Some(up), Some(vp)) = (pic.data[0], pic.data[1], pic.data[2]) else {
        return Err("a picture without its planes".into());
    };
    let mut matrix = YuvMatrix::BT601;
    if let Some(seq) = pic.seq_hdr {
        // SAFETY: the sequence header lives as long as the picture.
        let seq = unsafe { seq.as_ref() };
        if seq.mtrx == DAV1D_MC_BT709 {
            matrix = YuvMatrix::BT709;
        }
        matrix.full = seq.color_range != 0;
    }
    let (ys, cs) = (pic.stride[0] as usize, pic.stride[1] as usize);
    // SAFETY: the planes hold `h` rows of `stride` bytes (chroma: `(h + 1) / 2` rows), each at
    // least `w` (chroma `(w + 1) / 2`) wide.
    let (y, u, v) = unsafe {
        let chroma = (h.div_ceil(2) - 1) * cs + w.div_ceil(2);
        (
            std::slice::from_raw_parts(yp.as_ptr() as *const u8, (h - 1) * ys + w),
            std::slice::from_raw_parts(up.as_ptr() as *const u8, chroma),
            std::slice::from_raw_parts(vp.as_ptr() as *const u8, chroma),
        )
    };
    planes_to_rgb(matrix, w, h, (y, ys), (u, cs), (v, cs))
}

/// An 8-bit 4:2:0 picture, given as its three planes and their strides, as RGB.
fn planes_to_rgb(
    matrix: YuvMatrix,
    w: usize,
    h: usize,
    (y, ys): (&[u8], usize),
    (u, us): (&[u8], usize),
    (v, vs): (&[u8], usize),
) -> Result<Image, String> {
    let mut rgb = vec![0u8; w * h * 3];
    for row in 0..h {
        let (yr, ur, vr) = (
            &y[row * ys..row * ys + w],
            &u[row / 2 * us..row / 2 * us + w.div_ceil(2)],
            &v[row / 2 * vs..row / 2 * vs + w.div_ceil(2)],
        );
        for (x, px) in rgb[row * w * 3..(row + 1) * w * 3]
            .chunks_exact_mut(3)
            .enumerate()
        {
            px.copy_from_slice(&matrix.rgb(yr[x], ur[x / 2], vr[x / 2]));
        }
    }
    Image::new(h, w, rgb).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The H.264 fixture (LeRobot 0.6.1's writer, libx264 with a key frame every 12 frames)
    /// stores B-frames after the frames they precede; `decode_mp4` hands every frame out once,
    /// in presentation order, at its own time (10 fps, three episodes of 6, 5 and 7 frames
    /// one after the other).
    #[test]
    fn h264_with_b_frames_comes_out_in_presentation_order() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join(
            "tests/fixtures/lerobot-h264-0.6.1/videos/observation.images.front/chunk-000/file-000.mp4",
        );
        let bytes = std::fs::read(&file).unwrap();
        let mp4 = re_mp4::Mp4::read_bytes(&bytes).unwrap();
        let track = mp4.tracks().values().next().unwrap();
        // The premise: decode order is not presentation order in this file.
        assert!(
            track
                .samples
                .windows(2)
                .any(|w| w[1].composition_timestamp < w[0].composition_timestamp)
        );
        let mut times = Vec::new();
        decode_mp4(&file, |f| {
            assert_eq!((f.image.height, f.image.width), (36, 48));
            times.push(f.time);
            Ok(())
        })
        .unwrap();
        assert_eq!(times.len(), 18);
        for (k, t) in times.iter().enumerate() {
            assert!((t - k as f64 / 10.0).abs() < 1e-6, "frame {k} at {t} s");
        }
    }

    /// A file whose codec fact does not decode (MPEG-4 Part 2, 2 frames of 16 x 16 written by
    /// PyAV) is refused naming the codec and the two fact does decode; a file that is no MP4 is
    /// refused naming the file.
    #[test]
    fn an_unknown_codec_or_a_file_not_mp4_is_refused_clearly() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/mpeg4-part2.mp4");
        let err = decode_mp4(&file, |_| Ok(())).err().unwrap().to_string();
        assert!(
            err.contains("mpeg4-part2.mp4")
                && err.contains("mp4v")
                && err.contains("AV1")
                && err.contains("H.264"),
            "{err}"
        );
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("x.mp4");
        std::fs::write(&file, b"not an mp4 at all").unwrap();
        let err = decode_mp4(&file, |_| Ok(())).err().unwrap().to_string();
        assert!(
            err.contains("x.mp4") && err.contains("not a readable MP4"),
            "{err}"
        );
    }
}
