//! Any bytes in place of one file of a LeRobot v3.0 dataset (its frames, episodes or tasks
//! parquet, `info.json` or `stats.json`; the first byte picks which): the dataset opens and
//! reads as training reads it, or is refused with an error, never a panic.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

use fact_core::{ForceWindow, Image, SampleSource};
use fact_data::{Dataset, DatasetSpec, DatasetWriter, EpisodeRecord, Frame, LeRobotSource};
use libfuzzer_sys::fuzz_target;

const FILES: [&str; 5] = [
    "data/chunk-000/file-000.parquet",
    "meta/episodes/chunk-000/file-000.parquet",
    "meta/tasks.parquet",
    "meta/info.json",
    "meta/stats.json",
];

/// A small valid dataset, written once per fuzzing process.
fn template() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("fact-fuzz-dataset-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let spec = DatasetSpec {
            fps: 15,
            image_size: [8, 6],
            state_names: (0..3).map(|i| format!("s{i}")).collect(),
            action_names: (0..2).map(|i| format!("a{i}")).collect(),
            simulator: None,
            recording: None,
            video: false,
        };
        let w = DatasetWriter::create(&dir, spec).expect("template dataset");
        for e in 0..2 {
            let frames = (0..3)
                .map(|f| Frame {
                    images: (0..2)
                        .map(|c| Image::new(8, 6, vec![(e * 7 + f + c) as u8; 8 * 6 * 3]).unwrap())
                        .collect(),
                    state: vec![f as f32, 0.5, -1.0],
                    wrench: ForceWindow(vec![0.1 * f as f32; ForceWindow::LEN]),
                    action: vec![0.01 * f as f32, 1.0],
                })
                .collect();
            let ep = EpisodeRecord {
                task: "push the button until it latches".into(),
                frames,
                success: true,
                failure: None,
                seed: e as u64,
            };
            w.stage(e, &ep).expect("stage");
        }
        w.finalize().expect("finalize");
        dir
    })
}

fuzz_target!(|data: &[u8]| {
    let Some((&pick, bytes)) = data.split_first() else {
        return;
    };
    let root = template();
    let name = FILES[pick as usize % FILES.len()];
    let path = root.join(name);
    let original = std::fs::read(&path).expect("template file");
    std::fs::write(&path, bytes).expect("write");
    if let Ok(d) = Dataset::open(root) {
        let src = LeRobotSource::new(vec![std::sync::Arc::new(d)], 4);
        for i in 0..src.len().min(6) {
            let _ = src.get(i);
        }
    }
    std::fs::write(&path, original).expect("restore");
});
