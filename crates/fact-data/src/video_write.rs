//! Writing camera streams as video, the way LeRobot's writer stores them by default: AV1 in
//! MP4, 8-bit yuv420p, untagged (so every reader converts it back as BT.601 limited range,
//! which [`crate::video`] does too).
//!
//! Encoding is [`rav1e`] (the pure-Rust AV1 encoder, built without its assembly, so nothing
//! beyond cargo is needed); LeRobot encodes with libsvtav1 through PyAV, which needs FFmpeg.
//! The MP4 container is written here: one video track, its samples in one chunk after the
//! `moov` box, the AV1 codec configuration (`av1C`) with the sequence header as its config
//! OBU, and key frames marked in `stss`, as the AV1-in-ISOBMFF binding asks.
//!
//! RGB to YUV is BT.601 limited range (swscale's matrix for an untagged stream), each chroma
//! sample the mean of its 2 x 2 pixels.

use std::path::Path;

use fact_core::Image;
use rav1e::prelude::{ChromaSampling, Config, Context, EncoderConfig, EncoderStatus, Rational};

use crate::DataError;
use crate::video::YuvMatrix;

/// The encoder's quantizer (0-255; rav1e's default is 100): near LeRobot's `crf = 30` of 63.
const QUANTIZER: usize = 80;
/// rav1e's fastest speed preset (0-10).
const SPEED: u8 = 10;
/// The MP4 media timescale per second of video: `fps * TICKS` ticks a second, so every
/// frame lasts `TICKS` ticks and lands on `frame / fps` seconds exactly.
const TICKS: u32 = 1000;
/// rav1e's smallest frame side.
const MIN_SIDE: usize = 16;

fn bad(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Dataset {
        path: path.display().to_string(),
        message: message.into(),
    }
}

/// Encodes `frames` (all of one size) at `fps` as an AV1 MP4 file, written atomically to
/// `path`. Frame `i` is presented at `i / fps` seconds.
pub fn encode_mp4(path: &Path, frames: &[&Image], fps: u32) -> Result<(), DataError> {
    let bytes = mp4_bytes(frames, fps).map_err(|m| bad(path, m))?;
    crate::atomic_write(path, &bytes)
}

/// The MP4 file of `frames`, in memory.
pub fn mp4_bytes(frames: &[&Image], fps: u32) -> Result<Vec<u8>, String> {
    let first = frames.first().ok_or("a video needs at least one frame")?;
    let (h, w) = (first.height, first.width);
    if fps == 0 {
        return Err("fps must be at least 1".into());
    }
    if h < MIN_SIDE || w < MIN_SIDE {
        return Err(format!(
            "frames of {h}x{w}: the AV1 encoder (rav1e) takes frames of at least {MIN_SIDE}x{MIN_SIDE}; \
             collect larger images or store them as PNG (without --video)"
        ));
    }
    if let Some((i, f)) = frames
        .iter()
        .enumerate()
        .find(|(_, f)| (f.height, f.width) != (h, w))
    {
        return Err(format!(
            "frame {i} is {}x{}, the first {h}x{w}: a video holds one size",
            f.height, f.width
        ));
    }
    let (samples, config) = encode_av1(frames, fps)?;
    Ok(mux(&samples, &config, w, h, fps))
}

/// One encoded temporal unit: its OBUs (temporal delimiters taken out) and whether it is a
/// key frame.
struct Sample {
    data: Vec<u8>,
    key: bool,
}

/// The temporal units of `frames`, and the encoder's AV1 codec configuration record.
fn encode_av1(frames: &[&Image], fps: u32) -> Result<(Vec<Sample>, Vec<u8>), String> {
    let (h, w) = (frames[0].height, frames[0].width);
    let enc = EncoderConfig {
        width: w,
        height: h,
        bit_depth: 8,
        chroma_sampling: ChromaSampling::Cs420,
        time_base: Rational::new(1, fps as u64),
        quantizer: QUANTIZER,
        low_latency: true,
        ..EncoderConfig::with_speed_preset(SPEED)
    };
    let cfg = Config::new().with_encoder_config(enc).with_threads(1);
    let mut ctx: Context<u8> = cfg
        .new_context()
        .map_err(|e| format!("the AV1 encoder did not start: {e}"))?;
    let config = ctx.container_sequence_header();
    let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
    let (mut y, mut u, mut v) = (vec![0u8; w * h], vec![0u8; cw * ch], vec![0u8; cw * ch]);
    let mut out = Vec::with_capacity(frames.len());
    // Takes every packet the encoder has ready: until it needs the next frame or, once
    // flushed, until it is done (a flushed encoder asking for more would be its bug).
    let take = |ctx: &mut Context<u8>, out: &mut Vec<Sample>, flushed: bool| loop {
        match ctx.receive_packet() {
            Ok(p) => out.push(Sample {
                data: without_temporal_delimiters(&p.data)?,
                key: p.frame_type == rav1e::prelude::FrameType::KEY,
            }),
            Err(EncoderStatus::Encoded) => {}
            Err(EncoderStatus::NeedMoreData) if !flushed => return Ok(()),
            Err(EncoderStatus::LimitReached) if flushed => return Ok(()),
            Err(e) => return Err(format!("the AV1 encoder failed: {e}")),
        }
    };
    for img in frames {
        to_yuv420(img, &mut y, &mut u, &mut v);
        let mut f = ctx.new_frame();
        f.planes[0].copy_from_raw_u8(&y, w, 1);
        f.planes[1].copy_from_raw_u8(&u, cw, 1);
        f.planes[2].copy_from_raw_u8(&v, cw, 1);
        ctx.send_frame(f)
            .map_err(|e| format!("the AV1 encoder refused a frame: {e}"))?;
        take(&mut ctx, &mut out, false)?;
    }
    ctx.flush();
    take(&mut ctx, &mut out, true)?;
    if out.len() != frames.len() {
        return Err(format!(
            "the AV1 encoder gave {} temporal units for {} frames",
            out.len(),
            frames.len()
        ));
    }
    Ok((out, config))
}

/// BT.601 limited range ([`YuvMatrix::BT601`], the matrix the reader converts back with),
/// rounded; chroma the mean of each 2 x 2 block (edge pixels repeated).
pub fn to_yuv420(img: &Image, y: &mut [u8], u: &mut [u8], v: &mut [u8]) {
    let m = YuvMatrix::BT601;
    let level = |x: f32| x.round().clamp(0.0, 255.0) as u8;
    let (h, w) = (img.height, img.width);
    let cw = w.div_ceil(2);
    let px = |r: usize, c: usize| {
        let i = (r.min(h - 1) * w + c.min(w - 1)) * 3;
        [img.rgb[i], img.rgb[i + 1], img.rgb[i + 2]].map(f32::from)
    };
    for r in 0..h {
        for c in 0..w {
            y[r * w + c] = level(m.yuv(px(r, c))[0]);
        }
    }
    for r in 0..h.div_ceil(2) {
        for c in 0..cw {
            let mut s = [0.0f32; 3];
            for (dr, dc) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                let p = px(2 * r + dr, 2 * c + dc);
                s.iter_mut().zip(p).for_each(|(a, b)| *a += b / 4.0);
            }
            let [_, cb, cr] = m.yuv(s);
            u[r * cw + c] = level(cb);
            v[r * cw + c] = level(cr);
        }
    }
}

/// AV1 OBU types (AV1 specification, section 6.2.2).
const OBU_SEQUENCE_HEADER: u8 = 1;
const OBU_TEMPORAL_DELIMITER: u8 = 2;

/// The OBUs of a temporal unit as (type, its bytes, header included); every OBU must carry its
/// size field, as rav1e writes them.
fn obus(data: &[u8]) -> Result<Vec<(u8, &[u8])>, String> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < data.len() {
        let header = data[at];
        let kind = (header >> 3) & 0x0f;
        let has_size = header & 0x02 != 0;
        let ext = usize::from(header & 0x04 != 0);
        if !has_size {
            return Err(format!("OBU at byte {at} without its size field"));
        }
        let (mut size, mut len, mut shift) = (0usize, 0usize, 0);
        loop {
            let b = *data
                .get(at + 1 + ext + len)
                .ok_or_else(|| format!("OBU at byte {at}: its size runs past the data"))?;
            size |= usize::from(b & 0x7f) << shift;
            len += 1;
            shift += 7;
            if b & 0x80 == 0 || len == 8 {
                break;
            }
        }
        let end = at + 1 + ext + len + size;
        let obu = data
            .get(at..end)
            .ok_or_else(|| format!("OBU at byte {at} of {size} bytes runs past the data"))?;
        out.push((kind, obu));
        at = end;
    }
    Ok(out)
}

/// A temporal unit as an MP4 sample holds it: without temporal delimiters (AV1-in-ISOBMFF,
/// section 2.4).
fn without_temporal_delimiters(data: &[u8]) -> Result<Vec<u8>, String> {
    Ok(obus(data)?
        .into_iter()
        .filter(|(k, _)| *k != OBU_TEMPORAL_DELIMITER)
        .flat_map(|(_, o)| o.iter().copied())
        .collect())
}

/// An MP4 box: its size, its four-character type, its content.
fn mp4_box(kind: &[u8; 4], content: &[u8]) -> Vec<u8> {
    let mut b = Vec::with_capacity(content.len() + 8);
    b.extend_from_slice(&(content.len() as u32 + 8).to_be_bytes());
    b.extend_from_slice(kind);
    b.extend_from_slice(content);
    b
}

/// A full box: version 0 and `flags` before the content.
fn full_box(kind: &[u8; 4], flags: u32, content: &[u8]) -> Vec<u8> {
    let mut c = flags.to_be_bytes().to_vec();
    c[0] = 0;
    c.extend_from_slice(content);
    mp4_box(kind, &c)
}

fn cat(parts: &[&[u8]]) -> Vec<u8> {
    parts.concat()
}

/// The unity transformation matrix of `mvhd` and `tkhd`.
const MATRIX: [u32; 9] = [0x0001_0000, 0, 0, 0, 0x0001_0000, 0, 0, 0, 0x4000_0000];

fn be32(values: &[u32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_be_bytes()).collect()
}

fn mux(samples: &[Sample], config: &[u8], w: usize, h: usize, fps: u32) -> Vec<u8> {
    let timescale = fps * TICKS;
    let duration = samples.len() as u32 * TICKS;
    let ftyp = mp4_box(
        b"ftyp",
        &cat(&[b"isom", &512u32.to_be_bytes(), b"isomiso2av01mp41"]),
    );
    let moov = |data_offset: u32| -> Vec<u8> {
        let mvhd = full_box(
            b"mvhd",
            0,
            &cat(&[
                &be32(&[0, 0, timescale, duration, 0x0001_0000]),
                &[0x01, 0x00, 0, 0],
                &[0; 8],
                &be32(&MATRIX),
                &[0; 24],
                &be32(&[2]),
            ]),
        );
        let tkhd = full_box(
            b"tkhd",
            3,
            &cat(&[
                &be32(&[0, 0, 1, 0, duration, 0, 0]),
                &[0; 8],
                &be32(&MATRIX),
                &be32(&[(w as u32) << 16, (h as u32) << 16]),
            ]),
        );
        let mdhd = full_box(
            b"mdhd",
            0,
            &cat(&[&be32(&[0, 0, timescale, duration]), &[0x55, 0xc4, 0, 0]]),
        );
        let hdlr = full_box(
            b"hdlr",
            0,
            &cat(&[&[0; 4], b"vide", &[0; 12], b"VideoHandler\0"]),
        );
        let vmhd = full_box(b"vmhd", 1, &[0; 8]);
        let dinf = mp4_box(
            b"dinf",
            &full_box(b"dref", 0, &cat(&[&be32(&[1]), &full_box(b"url ", 1, &[])])),
        );
        // av1C: the encoder's configuration record, then the sequence header as its config
        // OBU.
        let seq_header: Vec<u8> = samples
            .first()
            .and_then(|s| obus(&s.data).ok())
            .and_then(|o| o.into_iter().find(|(k, _)| *k == OBU_SEQUENCE_HEADER))
            .map(|(_, o)| o.to_vec())
            .unwrap_or_default();
        let av1c = mp4_box(b"av1C", &cat(&[config, &seq_header]));
        let mut compressor = [0u8; 32];
        compressor[0] = 5;
        compressor[1..6].copy_from_slice(b"rav1e");
        let av01 = mp4_box(
            b"av01",
            &cat(&[
                &[0; 6],
                &1u16.to_be_bytes(),
                &[0; 16],
                &(w as u16).to_be_bytes(),
                &(h as u16).to_be_bytes(),
                &be32(&[0x0048_0000, 0x0048_0000, 0]),
                &1u16.to_be_bytes(),
                &compressor,
                &0x0018u16.to_be_bytes(),
                &(-1i16).to_be_bytes(),
                &av1c,
            ]),
        );
        let n = samples.len() as u32;
        let stsd = full_box(b"stsd", 0, &cat(&[&be32(&[1]), &av01]));
        let stts = full_box(b"stts", 0, &be32(&[1, n, TICKS]));
        let keys: Vec<u32> = (1..=n).filter(|&i| samples[i as usize - 1].key).collect();
        let stss = full_box(
            b"stss",
            0,
            &cat(&[&be32(&[keys.len() as u32]), &be32(&keys)]),
        );
        let stsc = full_box(b"stsc", 0, &be32(&[1, 1, n, 1]));
        let sizes: Vec<u32> = samples.iter().map(|s| s.data.len() as u32).collect();
        let stsz = full_box(b"stsz", 0, &cat(&[&be32(&[0, n]), &be32(&sizes)]));
        let stco = full_box(b"stco", 0, &be32(&[1, data_offset]));
        let stbl = mp4_box(b"stbl", &cat(&[&stsd, &stts, &stss, &stsc, &stsz, &stco]));
        let minf = mp4_box(b"minf", &cat(&[&vmhd, &dinf, &stbl]));
        let mdia = mp4_box(b"mdia", &cat(&[&mdhd, &hdlr, &minf]));
        let trak = mp4_box(b"trak", &cat(&[&tkhd, &mdia]));
        mp4_box(b"moov", &cat(&[&mvhd, &trak]))
    };
    // The moov box's size does not depend on the offset it records.
    let offset = (ftyp.len() + moov(0).len() + 8) as u32;
    let data: Vec<u8> = samples
        .iter()
        .flat_map(|s| s.data.iter().copied())
        .collect();
    cat(&[&ftyp, &moov(offset), &mp4_box(b"mdat", &data)])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth moving picture, which AV1 keeps close.
    fn picture(h: usize, w: usize, f: usize) -> Image {
        let mut rgb = Vec::with_capacity(h * w * 3);
        for r in 0..h {
            for c in 0..w {
                rgb.push(((c * 255 / (w - 1)) + 5 * f).min(255) as u8);
                rgb.push((r * 255 / (h - 1)) as u8);
                rgb.push(90);
            }
        }
        Image::new(h, w, rgb).unwrap()
    }

    /// A frame of one colour.
    fn flat(h: usize, w: usize, rgb: [u8; 3]) -> Image {
        Image::new(h, w, rgb.repeat(h * w)).unwrap()
    }

    /// The frames of the MP4 file of `frames`, decoded by fact's reader, checked for their
    /// count, times and size; the mean |decoded - written| per frame.
    fn round_trip(frames: &[Image]) -> Vec<f64> {
        let (h, w) = (frames[0].height, frames[0].width);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.mp4");
        encode_mp4(&path, &frames.iter().collect::<Vec<_>>(), 15).unwrap();
        let mut got = Vec::new();
        crate::video::decode_mp4(&path, |f| {
            got.push(f);
            Ok(())
        })
        .unwrap();
        assert_eq!(got.len(), frames.len());
        got.iter()
            .zip(frames)
            .enumerate()
            .map(|(i, (g, want))| {
                assert!(
                    (g.time - i as f64 / 15.0).abs() < 1e-9,
                    "frame {i}: {}",
                    g.time
                );
                assert_eq!((g.image.height, g.image.width), (h, w));
                let sum: u64 = g
                    .image
                    .rgb
                    .iter()
                    .zip(&want.rgb)
                    .map(|(a, b)| u64::from(a.abs_diff(*b)))
                    .sum();
                sum as f64 / want.rgb.len() as f64
            })
            .collect()
    }

    /// Flat colours keep their RGB to a level or so (the colour conversion both ways, at even
    /// and odd sizes, where the last chroma column and row cover half as many pixels), and a
    /// moving gradient, which AV1 compresses, to a few levels (LeRobot's own writer on its
    /// 36 x 48 test pictures: a mean of 5.8).
    #[test]
    fn an_encoded_video_decodes_back_to_its_frames_at_their_times() {
        for (h, w) in [(24, 32), (17, 21)] {
            let colours = [
                [200, 30, 40],
                [20, 180, 90],
                [60, 70, 220],
                [128, 128, 128],
                [250, 250, 10],
            ];
            let frames: Vec<Image> = colours.iter().map(|&c| flat(h, w, c)).collect();
            for (c, m) in colours.iter().zip(round_trip(&frames)) {
                assert!(m < 1.5, "{h}x{w} {c:?}: mean |diff| {m}");
            }
            let frames: Vec<Image> = (0..9).map(|f| picture(h, w, f)).collect();
            for (i, m) in round_trip(&frames).into_iter().enumerate() {
                assert!(m < 6.0, "{h}x{w} frame {i}: mean |diff| {m}");
            }
        }
    }

    #[test]
    fn temporal_delimiters_are_taken_out_and_other_obus_kept() {
        // A temporal delimiter (type 2, size 0), then a padding OBU (type 15) of 2 bytes.
        let tu = [0x12, 0x00, 0x7a, 0x02, 0xaa, 0xbb];
        assert_eq!(
            without_temporal_delimiters(&tu).unwrap(),
            [0x7a, 0x02, 0xaa, 0xbb]
        );
        assert!(without_temporal_delimiters(&[0x7a, 0x05, 0xaa]).is_err());
    }

    #[test]
    fn frames_of_two_sizes_or_too_small_are_refused() {
        let err = mp4_bytes(&[&picture(16, 16, 0), &picture(16, 18, 0)], 10).unwrap_err();
        assert!(err.contains("frame 1"), "{err}");
        let err = mp4_bytes(&[&picture(8, 16, 0)], 10).unwrap_err();
        assert!(err.contains("at least 16x16"), "{err}");
        assert!(mp4_bytes(&[], 10).is_err());
    }
}
