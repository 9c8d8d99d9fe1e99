//! Decodes an AV1 MP4 file as fact's dataset reader does and writes its frames as raw RGB
//! (frames x height x width x 3) to a file, printing each frame's time: for comparing with
//! another decoder.
//!
//! `cargo run --release -p fact-data --example decode_video -- IN.mp4 OUT.rgb`

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let [_, input, output] = args.as_slice() else {
        return Err("usage: decode_video IN.mp4 OUT.rgb".into());
    };
    let mut bytes = Vec::new();
    fact_data::video::decode_mp4(std::path::Path::new(input), |f| {
        println!("{:.5} s: {} x {}", f.time, f.image.height, f.image.width);
        bytes.extend_from_slice(&f.image.rgb);
        Ok(())
    })?;
    std::fs::write(output, bytes)?;
    Ok(())
}
