//! Datasets written by LeRobot's own writer (`scripts/make_lerobot_video_fixture.py`), once by
//! the standalone `lerobot-dataset` 0.4.4 and twice by LeRobot 0.6.1 (AV1, its default, and
//! H.264 with B-frames): two cameras as video in MP4 of two sizes, several episodes per video file, its own feature names, a 7-wide
//! state, a 4-wide action and one (6,) F/T reading per frame. Read as LeRobot reads it, frame
//! for frame.

use std::path::{Path, PathBuf};

use fact_core::{WINDOW_LEN, WRENCH_DIM};
use fact_data::{Dataset, FeatureMap, WrenchLayout, decode_png};

const LENS: [usize; 3] = [6, 5, 7];
const CAMERAS: [(&str, [usize; 2]); 2] = [
    ("observation.images.front", [36, 48]),
    ("observation.images.hand", [32, 32]),
];

/// The fixtures, by the writer that made them: (folder under `tests/fixtures`, writer).
const FIXTURES: [(&str, &str); 3] = [
    ("lerobot-video", "lerobot-dataset 0.4.4"),
    ("lerobot-video-0.6.1", "LeRobot 0.6.1"),
    (
        "lerobot-h264-0.6.1",
        "LeRobot 0.6.1, H.264 (libx264, a key frame every 12)",
    ),
];

fn fixtures_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// The 0.4.4 fixture, for the tests that change a copy of it.
fn fixture() -> PathBuf {
    fixtures_dir().join(FIXTURES[0].0)
}

fn map() -> FeatureMap {
    FeatureMap {
        cameras: Vec::new(),
        state: "observation.joints".into(),
        action: "action".into(),
        wrench: Some("observation.ft".into()),
    }
}

#[test]
fn lerobots_video_dataset_reads_with_its_own_names() {
    for (name, writer) in FIXTURES {
        eprintln!("{name} (written by {writer})");
        reads_with_its_own_names(&fixtures_dir().join(name));
    }
}

fn reads_with_its_own_names(fixture: &Path) {
    let ds = Dataset::open_with(fixture, &map()).unwrap();
    assert_eq!(ds.len(), LENS.iter().sum::<usize>());
    let m = ds.mapping();
    // No cameras named: every image or video feature, sorted by name.
    assert_eq!(
        m.cameras
            .iter()
            .map(|c| (c.key.as_str(), c.shape, c.video))
            .collect::<Vec<_>>(),
        CAMERAS.map(|(k, s)| (k, s, true))
    );
    assert_eq!((ds.state_dim(), ds.action_dim()), (7, 4));
    assert_eq!(m.wrench_layout, WrenchLayout::Samples(1));
    let eps = ds.episodes();
    assert_eq!(eps.iter().map(|e| e.frames.len()).collect::<Vec<_>>(), LENS);
    // Tasks from the table LeRobot writes through pandas (the strings as its index).
    assert_eq!(eps[0].task, "wipe the table");
    assert_eq!(eps[1].task, "press the button");
    for (e, ep) in eps.iter().enumerate() {
        for (f, frame) in ep.frames.clone().enumerate() {
            let v = (e * 100 + f) as f32;
            let s = ds.state(frame);
            assert!((s[3] - (v * 0.01 + 3.0)).abs() < 1e-5, "{e} {f}");
            let a = ds.action(frame);
            assert!((a[2] - (0.2 + 0.001 * v)).abs() < 1e-5, "{e} {f}");
            let w = ds.wrench(frame);
            let last = &w[(WINDOW_LEN - 1) * WRENCH_DIM..];
            assert!((last[1] - (v + 0.1)).abs() < 1e-4, "{e} {f}: {last:?}");
        }
    }
}

/// Every frame fact decodes against the frame LeRobot's loader returns for it (its pyav
/// path: the decoded frame nearest the episode's `from_timestamp` plus the frame's
/// `timestamp`, converted by FFmpeg's swscale). Both decode with dav1d (fact with its Rust
/// port), so the difference is the YUV to RGB conversion's fixed-point rounding alone.
#[test]
fn decoded_frames_match_lerobots_to_two_levels() {
    for (name, writer) in FIXTURES {
        eprintln!("{name} (written by {writer})");
        let decoded = fixtures_dir().join(format!("{name}-decoded"));
        match_lerobots_frames(&fixtures_dir().join(name), &decoded);
    }
}

fn match_lerobots_frames(fixture: &Path, decoded: &Path) {
    let ds = Dataset::open_with(fixture, &map()).unwrap();
    for (c, (key, [h, w])) in CAMERAS.iter().enumerate() {
        let want = std::fs::read(decoded.join(format!("{key}.rgb"))).unwrap();
        let n = h * w * 3;
        assert_eq!(want.len(), ds.len() * n);
        let (mut worst, mut sum) = (0u8, 0u64);
        for f in 0..ds.len() {
            let img = decode_png(ds.png(c, f), key).unwrap();
            assert_eq!((img.height, img.width), (*h, *w));
            let theirs = &want[f * n..(f + 1) * n];
            for (k, (a, b)) in img.rgb.iter().zip(theirs).enumerate() {
                let d = a.abs_diff(*b);
                assert!(d <= 2, "{key}, frame {f}, byte {k}: fact {a}, LeRobot {b}");
                worst = worst.max(d);
                sum += d as u64;
            }
        }
        let mean = sum as f64 / want.len() as f64;
        eprintln!("{key}: max |fact - LeRobot| {worst}, mean {mean:.3}");
        assert!(mean < 1.0, "{key}: mean difference {mean}");
    }
}

#[test]
fn a_video_frame_missing_at_a_timestamp_is_refused_naming_file_episode_and_time() {
    let dir = tempfile::tempdir().unwrap();
    copy_dir(&fixture(), dir.path());
    // Every odd frame half a frame late: no video frame stands for it.
    let data = dir.path().join("data/chunk-000/file-000.parquet");
    rewrite_timestamps(&data, 0.05);
    let err = Dataset::open_with(dir.path(), &map())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("file-000.mp4")
            && err.contains("episode 0")
            && err.contains("no video frame within"),
        "{err}"
    );
}

/// Adds `shift` seconds to every odd frame's `timestamp` (float32).
fn rewrite_timestamps(file: &Path, shift: f32) {
    use arrow_array::{ArrayRef, Float32Array, RecordBatch};
    use std::sync::Arc;
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
        std::fs::File::open(file).unwrap(),
    )
    .unwrap()
    .build()
    .unwrap();
    let batches: Vec<RecordBatch> = reader.map(|b| b.unwrap()).collect();
    let out: Vec<RecordBatch> = batches
        .iter()
        .map(|b| {
            let cols: Vec<ArrayRef> = b
                .schema()
                .fields()
                .iter()
                .zip(b.columns())
                .map(|(f, c)| {
                    if f.name() == "timestamp" {
                        let t = c.as_any().downcast_ref::<Float32Array>().unwrap();
                        Arc::new(Float32Array::from_iter_values(
                            t.values()
                                .iter()
                                .enumerate()
                                .map(|(k, &v)| if k % 2 == 1 { v + shift } else { v }),
                        )) as ArrayRef
                    } else {
                        c.clone()
                    }
                })
                .collect();
            RecordBatch::try_new(b.schema(), cols).unwrap()
        })
        .collect();
    let f = std::fs::File::create(file).unwrap();
    let mut w = parquet::arrow::ArrowWriter::try_new(f, out[0].schema(), None).unwrap();
    for b in &out {
        w.write(b).unwrap();
    }
    w.close().unwrap();
}

fn copy_dir(from: &Path, to: &Path) {
    for entry in std::fs::read_dir(from).unwrap() {
        let p = entry.unwrap().path();
        let dest = to.join(p.file_name().unwrap());
        if p.is_dir() {
            std::fs::create_dir_all(&dest).unwrap();
            copy_dir(&p, &dest);
        } else {
            std::fs::copy(&p, &dest).unwrap();
        }
    }
}

#[test]
fn a_video_dataset_rewritten_as_images_reads_the_same_frames_and_values() {
    let ds = Dataset::open_with(&fixture(), &map()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("png");
    fact_data::convert::video_to_images(&ds, &out).unwrap();
    assert!(!out.join("videos").exists());
    let png = Dataset::open_with(&out, &map()).unwrap();
    assert_eq!(png.len(), ds.len());
    for (a, b) in png.mapping().cameras.iter().zip(&ds.mapping().cameras) {
        assert_eq!((a.key.as_str(), a.shape), (b.key.as_str(), b.shape));
        assert!(!a.video && b.video, "{} stays video", a.key);
    }
    for f in 0..ds.len() {
        for c in 0..CAMERAS.len() {
            assert_eq!(png.png(c, f), ds.png(c, f), "camera {c} frame {f}");
        }
        assert_eq!(png.state(f), ds.state(f));
        assert_eq!(png.action(f), ds.action(f));
        assert_eq!(png.wrench(f), ds.wrench(f));
    }
    assert_eq!(png.episodes(), ds.episodes());
    // A second conversion into the same folder is refused, naming it.
    let e = fact_data::convert::video_to_images(&ds, &out)
        .unwrap_err()
        .to_string();
    assert!(e.contains(&out.display().to_string()), "{e}");
}

#[test]
fn video_frames_kept_at_the_policys_size_are_the_policys_own_resize_of_them() {
    let full = Dataset::open_with(&fixture(), &map()).unwrap();
    let sized = Dataset::open_sized(&fixture(), &map(), Some(24)).unwrap();
    assert_eq!(sized.len(), full.len());
    for f in 0..full.len() {
        for c in 0..CAMERAS.len() {
            let want = decode_png(full.png(c, f), "full")
                .unwrap()
                .resized_with_pad(24);
            let got = decode_png(sized.png(c, f), "sized").unwrap();
            assert_eq!((got.height, got.width), (24, 24));
            assert_eq!(got, want, "camera {c} frame {f}");
            // Kept smaller than the stored frames, which is the point.
            assert!(
                sized.png(c, f).len() < full.png(c, f).len(),
                "camera {c} frame {f}"
            );
        }
    }
    // At the cameras' own size nothing changes.
    let same = Dataset::open_sized(&fixture(), &map(), Some(32)).unwrap();
    for f in 0..full.len() {
        assert_eq!(
            same.png(1, f),
            full.png(1, f),
            "the 32 x 32 camera, frame {f}"
        );
    }
}
