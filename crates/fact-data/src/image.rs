//! PNG bytes for image features (the Hugging Face `datasets` Image encoding).

use fact_core::Image;

use crate::DataError;

/// Encodes an RGB image as PNG (deterministic: fixed compression and filter).
pub fn encode_png(img: &Image) -> Result<Vec<u8>, DataError> {
    let mut out = Vec::new();
    let err = |e: png::EncodingError| DataError::Image {
        what: "png encode".into(),
        message: e.to_string(),
    };
    {
        let mut enc = png::Encoder::new(&mut out, img.width as u32, img.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        enc.set_filter(png::Filter::Sub);
        let mut w = enc.write_header().map_err(err)?;
        w.write_image_data(&img.rgb).map_err(err)?;
    }
    Ok(out)
}

/// Largest decoded image (bytes): 4096 x 4096 RGBA.
pub const MAX_IMAGE_BYTES: usize = 64 << 20;

/// Decodes PNG bytes to an RGB image (RGBA, grey and 16-bit images are converted).
pub fn decode_png(bytes: &[u8], what: &str) -> Result<Image, DataError> {
    let err = |m: String| DataError::Image {
        what: what.to_string(),
        message: m,
    };
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(|e| err(e.to_string()))?;
    // The header's size is the file's word: bound it before allocating the pixels (the png
    // crate's limits do not cover the output buffer).
    let (hw, hh) = (reader.info().width as u64, reader.info().height as u64);
    if hw.saturating_mul(hh).saturating_mul(4) > MAX_IMAGE_BYTES as u64 {
        return Err(err(format!(
            "the PNG header claims {hw} x {hh} pixels, over the {} MiB an image may take",
            MAX_IMAGE_BYTES >> 20
        )));
    }
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| err("image too large".into()))?;
    let mut buf = vec![0; size];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| err(e.to_string()))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let px = &buf[..info.buffer_size()];
    let rgb: Vec<u8> = match info.color_type {
        png::ColorType::Rgb => px.to_vec(),
        png::ColorType::Rgba => px
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
        png::ColorType::Grayscale => px.iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => px
            .chunks_exact(2)
            .flat_map(|p| [p[0], p[0], p[0]])
            .collect(),
        other => return Err(err(format!("unsupported colour type {other:?}"))),
    };
    Image::new(h, w, rgb).map_err(|e| err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// CRC-32 (ISO-HDLC) as PNG chunks use it.
    fn crc32(bytes: &[u8]) -> u32 {
        let mut c = 0xffff_ffffu32;
        for &b in bytes {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xedb8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }

    #[test]
    fn a_header_claiming_a_huge_image_is_an_error_not_an_allocation() {
        let img = Image::new(2, 2, vec![7; 12]).unwrap();
        let mut png = encode_png(&img).unwrap();
        // IHDR's data starts at byte 16 (8 signature, 4 length, 4 type): width, height.
        png[16..20].copy_from_slice(&65_535u32.to_be_bytes());
        png[20..24].copy_from_slice(&65_535u32.to_be_bytes());
        let crc = crc32(&png[12..29]);
        png[29..33].copy_from_slice(&crc.to_be_bytes());
        let e = decode_png(&png, "frame 3 wrist").unwrap_err().to_string();
        assert!(
            e.contains("frame 3 wrist") && e.contains("65535 x 65535"),
            "{e}"
        );
    }

    #[test]
    fn png_round_trips_and_is_deterministic() {
        let rgb: Vec<u8> = (0..8 * 5 * 3).map(|i| (i * 7 % 256) as u8).collect();
        let img = Image::new(5, 8, rgb).unwrap();
        let a = encode_png(&img).unwrap();
        assert_eq!(a, encode_png(&img).unwrap());
        assert_eq!(decode_png(&a, "t").unwrap(), img);
        assert!(
            decode_png(&a[..10], "cam")
                .unwrap_err()
                .to_string()
                .contains("cam")
        );
    }
}
