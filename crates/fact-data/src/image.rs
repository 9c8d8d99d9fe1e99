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

/// Decodes PNG bytes to an RGB image (RGBA, grey and 16-bit images are converted).
pub fn decode_png(bytes: &[u8], what: &str) -> Result<Image, DataError> {
    let err = |m: String| DataError::Image {
        what: what.to_string(),
        message: m,
    };
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(|e| err(e.to_string()))?;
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
