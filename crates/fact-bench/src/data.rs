//! `fact bench data`: what a video dataset costs against the same dataset stored as PNG. The
//! video is decoded once when the dataset opens (every file on its own thread) and its frames
//! are kept as PNG in memory at the policy's image size, as training opens it (a PNG dataset's
//! frames of another size are resized once when it opens, too). This measures both, on the
//! dataset given.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use fact_core::SampleSource;
use fact_data::{Dataset, FeatureMap, LeRobotSource};
use serde::Serialize;

use crate::Result;

/// The figures of [`bench_data`].
#[derive(Debug, Clone, Serialize)]
pub struct DataBench {
    /// Frames in the dataset.
    pub frames: usize,
    /// Cameras stored as video.
    pub video_cameras: usize,
    /// The policy's image side the video frames are kept at (pixels).
    pub image_size: usize,
    /// Opening the video dataset as training does, decoding and resizing included (s).
    pub video_open_s: f64,
    /// Video frames decoded per second while opening (frames x video cameras / time).
    pub decoded_per_s: f64,
    /// Opening the same dataset stored as PNG as training does, resizing included (s).
    pub png_open_s: f64,
    /// Training samples read (one thread).
    pub samples: usize,
    /// Training samples per second from the video dataset, once open.
    pub video_samples_per_s: f64,
    /// Training samples per second from the PNG dataset.
    pub png_samples_per_s: f64,
}

/// Rounds of the sample-rate comparison (video, then PNG, each round).
pub const ROUNDS: usize = 5;

/// Opens the video dataset at `dir` (its features read through `map`) as training does, its
/// frames kept at `image_size`; writes it as PNG at its own size into `scratch` (which must
/// not exist; it is removed at the end) and opens that as training does; and reads `samples` training samples
/// of `horizon` actions from each at the same pseudo-random indices, one thread, in
/// [`ROUNDS`] interleaved rounds (the median of each side).
pub fn bench_data(
    dir: &Path,
    map: &FeatureMap,
    scratch: &Path,
    image_size: usize,
    samples: usize,
    horizon: usize,
) -> Result<DataBench> {
    let t = Instant::now();
    let video = Dataset::open_sized(dir, map, Some(image_size))?;
    let video_open_s = t.elapsed().as_secs_f64();
    let video_cameras = video.mapping().cameras.iter().filter(|c| c.video).count();
    if video_cameras == 0 {
        bail!(
            "{}: no camera is stored as video (dtype \"video\" in meta/info.json): nothing to compare",
            dir.display()
        );
    }
    let frames = video.len();
    fact_data::convert::video_to_images(&Dataset::open_with(dir, map)?, scratch)?;
    let t = Instant::now();
    let png = Dataset::open_sized(scratch, map, Some(image_size));
    let png_open_s = t.elapsed().as_secs_f64();
    let png = png?;
    let rate = |source: &LeRobotSource| -> Result<f64> {
        let n = source.len();
        // A fixed stride through the frames, coprime with most lengths: indices as scattered
        // as a shuffled epoch's, the same for both datasets.
        let t = Instant::now();
        for k in 0..samples {
            std::hint::black_box(source.get((k * 7919 + 13) % n)?);
        }
        Ok(samples as f64 / t.elapsed().as_secs_f64())
    };
    let video = LeRobotSource::new(vec![Arc::new(video)], horizon);
    let png = LeRobotSource::new(vec![Arc::new(png)], horizon);
    // Interleaved rounds, the median of each: neither side gains from going first (caches,
    // clock ramp-up), and one disturbed round does not decide the comparison.
    let (mut v, mut p) = (Vec::new(), Vec::new());
    for _ in 0..ROUNDS {
        v.push(rate(&video)?);
        p.push(rate(&png)?);
    }
    let median = |mut x: Vec<f64>| {
        x.sort_by(f64::total_cmp);
        x[x.len() / 2]
    };
    let (video_samples_per_s, png_samples_per_s) = (median(v), median(p));
    std::fs::remove_dir_all(scratch)?;
    Ok(DataBench {
        frames,
        video_cameras,
        image_size,
        video_open_s,
        decoded_per_s: (frames * video_cameras) as f64 / video_open_s,
        png_open_s,
        samples,
        video_samples_per_s,
        png_samples_per_s,
    })
}
