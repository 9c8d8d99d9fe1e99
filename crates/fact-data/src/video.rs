//! Camera streams stored as video, as LeRobot writes them by default: AV1 in MP4, 8-bit
//! yuv420p (`info.json`'s `video.codec` / `video.pix_fmt`).
//!
//! Demuxing is [`re_mp4`] (the pure-Rust MP4 reader of the Rerun viewer); AV1 decoding is
//! [`rav1d`] (the pure-Rust port of dav1d, the decoder ffmpeg and so PyAV and LeRobot use),
//! built without its assembly so nothing beyond cargo is needed. Both were chosen over
//! `mp4parse` (Firefox's demuxer, which gives sample tables only through an unstable module)
//! and over the `dav1d` bindings (which link the C library). H.264 is refused, naming the
//! codec: its Rust decoders bind C or C++ sources.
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

/// Decodes every frame of the first video track of the MP4 file at `path`, in presentation
/// order, handing each to `on_frame` (so a long file never sits decoded in memory).
pub fn decode_mp4(
    path: &Path,
    mut on_frame: impl FnMut(VideoFrame) -> Result<(), DataError>,
) -> Result<(), DataError> {
    let bytes = std::fs::read(path).map_err(crate::error::io(path))?;
    let mp4 = re_mp4::Mp4::read_bytes(&bytes)
        .map_err(|e| bad(path, format!("not a readable MP4 file: {e}")))?;
    let track = mp4
        .tracks()
        .values()
        .find(|t| t.kind == Some(re_mp4::TrackKind::Video))
        .ok_or_else(|| bad(path, "the file has no video track"))?;
    let codec = track.codec_string(&mp4).unwrap_or_else(|| "unknown".into());
    if !codec.starts_with("av01") {
        return Err(bad(
            path,
            format!(
                "video codec {codec}: fact decodes AV1 (LeRobot's default, `vcodec=\"libsvtav1\"`); \
                 re-encode the dataset's videos as AV1 or store its frames as images"
            ),
        ));
    }
    let mut decoder = Av1Decoder::new().map_err(|m| bad(path, m))?;
    // AV1 in MP4 has no reordering: samples come in presentation order.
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
        let time = s.composition_timestamp as f64 / s.timescale.max(1) as f64;
        decoder
            .send(data, s.composition_timestamp)
            .map_err(|m| bad(path, format!("sample {} (t = {time:.4} s): {m}", s.id)))?;
        while let Some((ts, image)) = decoder
            .picture()
            .map_err(|m| bad(path, format!("sample {}: {m}", s.id)))?
        {
            on_frame(VideoFrame {
                time: ts as f64 / s.timescale.max(1) as f64,
                image,
            })?;
        }
    }
    let timescale = track.timescale.max(1) as f64;
    while let Some((ts, image)) = decoder.picture().map_err(|m| bad(path, m))? {
        on_frame(VideoFrame {
            time: ts as f64 / timescale,
            image,
        })?;
    }
    Ok(())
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

    /// Hands one sample (a temporal unit) to the decoder.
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
    let mut rgb = vec![0u8; w * h * 3];
    for row in 0..h {
        // SAFETY: the planes hold `h` rows of `stride` bytes (chroma: `(h + 1) / 2` rows),
        // each at least `w` (chroma `(w + 1) / 2`) wide.
        let (yr, ur, vr) = unsafe {
            (
                std::slice::from_raw_parts((yp.as_ptr() as *const u8).add(row * ys), w),
                std::slice::from_raw_parts(
                    (up.as_ptr() as *const u8).add(row / 2 * cs),
                    w.div_ceil(2),
                ),
                std::slice::from_raw_parts(
                    (vp.as_ptr() as *const u8).add(row / 2 * cs),
                    w.div_ceil(2),
                ),
            )
        };
        for x in 0..w {
            let px = matrix.rgb(yr[x], ur[x / 2], vr[x / 2]);
            rgb[(row * w + x) * 3..(row * w + x) * 3 + 3].copy_from_slice(&px);
        }
    }
    Image::new(h, w, rgb).map_err(|e| e.to_string())
}
