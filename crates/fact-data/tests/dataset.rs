//! Datasets round-trip, resume, and fail clearly on bad input.

use std::path::Path;

use fact_core::{ForceWindow, HISTORY_LEN, Image, SampleSource};
use fact_data::{Dataset, DatasetSpec, DatasetWriter, EpisodeRecord, Frame, LeRobotSource};

fn spec() -> DatasetSpec {
    spec_with_simulator(None)
}

fn spec_with_simulator(simulator: Option<serde_json::Value>) -> DatasetSpec {
    DatasetSpec {
        fps: 15,
        image_size: [8, 6],
        state_names: (0..3).map(|i| format!("s{i}")).collect(),
        action_names: (0..2).map(|i| format!("a{i}")).collect(),
        simulator,
        recording: None,
        video: false,
    }
}

/// A small episode whose values encode (episode, frame), so reads can be checked exactly.
fn episode(e: usize, len: usize) -> EpisodeRecord {
    let frames = (0..len)
        .map(|f| {
            let v = (e * 1000 + f) as f32;
            Frame {
                images: (0..2)
                    .map(|c| {
                        Image::new(
                            8,
                            6,
                            (0..8 * 6 * 3)
                                .map(|k| ((k + f * 3 + c * 50 + e) % 256) as u8)
                                .collect(),
                        )
                        .unwrap()
                    })
                    .collect(),
                state: vec![v, v + 0.5, -v],
                wrench: ForceWindow(
                    (0..ForceWindow::LEN)
                        .map(|k| v + k as f32 * 0.001)
                        .collect(),
                ),
                action: vec![v * 0.01, 1.0],
            }
        })
        .collect();
    EpisodeRecord {
        task: if e.is_multiple_of(2) {
            "insert the plug into the socket".into()
        } else {
            "push the button until it latches".into()
        },
        frames,
        success: e != 1,
        failure: (e == 1).then(|| "force".to_string()),
        seed: 100 + e as u64,
    }
}

fn write(root: &Path, lens: &[usize]) {
    let w = DatasetWriter::create(root, spec()).unwrap();
    for (e, &n) in lens.iter().enumerate() {
        w.stage(e, &episode(e, n)).unwrap();
    }
    let s = w.finalize().unwrap();
    assert_eq!((s.episodes, s.frames), (lens.len(), lens.iter().sum()));
}

#[test]
fn a_dataset_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), &[5, 3, 7]);
    let ds = Dataset::open(dir.path()).unwrap();
    assert_eq!(ds.len(), 15);
    assert_eq!(ds.episodes().len(), 3);
    assert_eq!((ds.state_dim(), ds.action_dim(), ds.cameras()), (3, 2, 2));
    let m = ds.mapping();
    assert_eq!(
        m.cameras
            .iter()
            .map(|c| (c.key.as_str(), c.shape))
            .collect::<Vec<_>>(),
        [
            ("observation.images.exterior", [8, 6]),
            ("observation.images.wrist", [8, 6])
        ]
    );
    assert_eq!(m.wrench_layout, fact_data::WrenchLayout::Samples(27));
    let ep1 = &ds.episodes()[1];
    assert_eq!(ep1.frames, 5..8);
    assert_eq!(ep1.task, "push the button until it latches");
    assert_eq!(
        (ep1.success, ep1.failure.as_deref()),
        (Some(false), Some("force"))
    );
    let seeds: Vec<_> = ds.episodes().iter().map(|e| e.seed).collect();
    assert_eq!(
        seeds,
        (0..seeds.len())
            .map(|e| Some(100 + e as u64))
            .collect::<Vec<_>>()
    );
    for (e, ep) in ds.episodes().iter().enumerate() {
        let rec = episode(e, ep.frames.len());
        for (f, frame) in ep.frames.clone().enumerate() {
            assert_eq!(ds.state(frame), rec.frames[f].state.as_slice());
            assert_eq!(ds.action(frame), rec.frames[f].action.as_slice());
            assert_eq!(ds.wrench(frame), rec.frames[f].wrench.0.as_slice());
            for c in 0..2 {
                assert_eq!(
                    fact_data::decode_png(ds.png(c, frame), "t").unwrap(),
                    rec.frames[f].images[c]
                );
            }
        }
    }
    // Metadata LeRobot needs.
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(
        (
            info["total_episodes"].as_u64(),
            info["total_frames"].as_u64(),
            info["total_tasks"].as_u64()
        ),
        (Some(3), Some(15), Some(2))
    );
    assert_eq!(
        info["features"]["observation.wrench"]["shape"],
        serde_json::json!([27, 6])
    );
    assert_eq!(
        info["features"]["observation.images.wrist"]["names"],
        serde_json::json!(["height", "width", "channels"])
    );
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("meta/stats.json")).unwrap())
            .unwrap();
    assert_eq!(stats["observation.state"]["count"][0], 15);
    // The wrench's statistics per axis over every sample of every window, counted per frame,
    // as LeRobot (0.4.4 and 0.6.1) reduces and counts a (27, 6) feature. Value k of a window
    // is v + 0.001 k (k = 6 sample + axis), so axis a averages the frames' v, plus 0.078 (the
    // mean sample, 13, times 0.006), plus 0.001 a.
    let w = &stats["observation.wrench"];
    assert_eq!(w["count"][0], 15);
    let mean: Vec<f64> = w["mean"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m.as_f64().unwrap())
        .collect();
    assert_eq!(mean.len(), 6);
    for (a, m) in mean.iter().enumerate() {
        let want = 17034.0 / 15.0 + 0.078 + 0.001 * a as f64;
        assert!((m - want).abs() < 1e-3, "axis {a}: {m} against {want}");
    }
    assert_eq!(w["q99"].as_array().unwrap().len(), 6);
    // So are the episodes' own statistics.
    let f =
        std::fs::File::open(dir.path().join("meta/episodes/chunk-000/file-000.parquet")).unwrap();
    let b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
        .unwrap()
        .build()
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    let list = |name: &str| {
        let c = b.column_by_name(name).unwrap();
        let l = c.as_any().downcast_ref::<arrow_array::ListArray>().unwrap();
        l.value(1)
    };
    let count = list("stats/observation.wrench/count");
    let count = count
        .as_any()
        .downcast_ref::<arrow_array::Int64Array>()
        .unwrap();
    assert_eq!(count.value(0), 3, "episode 1 has 3 frames");
    assert_eq!(list("stats/observation.wrench/mean").len(), 6);
    // The index columns carry statistics too, as in LeRobot's stats.json.
    for (col, max) in [
        ("index", 14.0),
        ("episode_index", 2.0),
        ("frame_index", 6.0),
        ("task_index", 1.0),
    ] {
        assert_eq!(stats[col]["count"][0], 15, "{col}");
        assert_eq!(stats[col]["max"][0].as_f64(), Some(max), "{col}");
        assert_eq!(stats[col]["min"][0].as_f64(), Some(0.0), "{col}");
    }
    let t = stats["timestamp"]["max"][0].as_f64().unwrap();
    assert!((t - 6.0 / 15.0).abs() < 1e-6, "{t}");
    assert_eq!(
        stats["observation.images.exterior"]["mean"]
            .as_array()
            .unwrap()
            .len(),
        3
    );
    assert!(stats["action"]["q99"].is_array());
    assert!(!dir.path().join(".staging").exists());
    // LeRobot casts the data to the schema of `features`: the same columns in the same order.
    let f = std::fs::File::open(dir.path().join("data/chunk-000/file-000.parquet")).unwrap();
    let b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f).unwrap();
    let columns: Vec<String> = b
        .schema()
        .fields()
        .iter()
        .map(|f| f.name().clone())
        .collect();
    let features: Vec<String> = info["features"]
        .as_object()
        .unwrap()
        .keys()
        .cloned()
        .collect();
    assert_eq!(columns, features);
}

#[test]
fn samples_carry_history_from_the_same_episode_and_padded_chunks() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), &[40, 6]);
    let src = LeRobotSource::new(
        vec![std::sync::Arc::new(Dataset::open(dir.path()).unwrap())],
        4,
    );
    assert_eq!(src.len(), 46);
    // Frame 35 of episode 0: history is frames 5..35, oldest first.
    let s = src.get(35).unwrap();
    assert_eq!(s.observation.history.len(), HISTORY_LEN);
    assert_eq!(s.observation.history[0].0[0], 5.0);
    assert_eq!(s.observation.history[HISTORY_LEN - 1].0[0], 34.0);
    assert_eq!(s.observation.wrench.0[0], 35.0);
    assert_eq!(s.action_valid, vec![true; 4]);
    // Frame 2 of episode 1 (global 42): before the episode the first window repeats, never
    // episode 0's frames; the chunk is padded past the end.
    let s = src.get(42).unwrap();
    assert_eq!(s.observation.history[0].0[0], 1000.0);
    assert_eq!(s.observation.history[HISTORY_LEN - 1].0[0], 1001.0);
    assert_eq!(s.action_valid, vec![true, true, true, true]);
    let s = src.get(44).unwrap();
    assert_eq!(s.action_valid, vec![true, true, false, false]);
    assert_eq!(s.actions.step(1)[0], 10.05);
    assert_eq!(s.actions.step(2), &[0.0, 0.0]);
    assert_eq!(
        s.observation.instruction,
        "push the button until it latches"
    );
    assert!(src.get(46).is_err());
}

#[test]
fn a_killed_collection_resumes_and_the_bytes_are_reproducible() {
    let a = tempfile::tempdir().unwrap();
    {
        let w = DatasetWriter::create(a.path(), spec()).unwrap();
        w.stage(0, &episode(0, 4)).unwrap();
        w.stage(1, &episode(1, 2)).unwrap();
        // Killed here: a partly written temporary file is left behind too.
        std::fs::write(
            a.path().join(".staging/episode-000002.parquet.tmp"),
            b"half",
        )
        .unwrap();
    }
    // A killed atomic write of the staging spec, too (pid 4e9 never runs on Linux).
    let stale = a.path().join(".staging/spec.json.tmp4000000000");
    std::fs::write(&stale, b"{").unwrap();
    let err = Dataset::open(a.path()).unwrap_err().to_string();
    assert!(err.contains("fact collect"), "{err}");
    let w = DatasetWriter::create(a.path(), spec()).unwrap();
    assert_eq!(w.staged().unwrap(), vec![0, 1]);
    assert!(
        !stale.exists(),
        "the killed write's temporary file is removed"
    );
    w.stage(2, &episode(2, 3)).unwrap();
    w.finalize().unwrap();
    let b = tempfile::tempdir().unwrap();
    write(b.path(), &[4, 2, 3]);
    for f in [
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ] {
        assert_eq!(
            std::fs::read(a.path().join(f)).unwrap(),
            std::fs::read(b.path().join(f)).unwrap(),
            "{f}"
        );
    }
    // A finished dataset is not overwritten, and another layout cannot resume a staging area.
    assert!(DatasetWriter::create(a.path(), spec()).is_err());
    let c = tempfile::tempdir().unwrap();
    DatasetWriter::create(c.path(), spec()).unwrap();
    let mut other = spec();
    other.image_size = [4, 4];
    let msg = DatasetWriter::create(c.path(), other)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("image_size [8,6] (this collection: [4,4])"),
        "{msg}"
    );
}

/// An episode whose pictures are smooth (gradients that move with the frame), which AV1 keeps
/// close, with `episode`'s values.
fn smooth_episode(e: usize, len: usize, [h, w]: [usize; 2]) -> EpisodeRecord {
    let mut ep = episode(e, len);
    for (f, frame) in ep.frames.iter_mut().enumerate() {
        for (c, img) in frame.images.iter_mut().enumerate() {
            let rgb = (0..h * w)
                .flat_map(|i| {
                    let (r, x) = (i / w, i % w);
                    [
                        (x * 200 / w + 6 * f) as u8,
                        (r * 200 / h + 20 * e) as u8,
                        (60 + 90 * c) as u8,
                    ]
                })
                .collect();
            *img = Image::new(h, w, rgb).unwrap();
        }
    }
    ep
}

/// `video = true` stores the cameras as AV1 MP4 files, one per episode and camera, described
/// as LeRobot describes its videos; the dataset reads back with the same values and frames
/// within AV1's loss, resumes after a kill, and gives the same bytes again.
#[test]
fn a_video_dataset_round_trips_resumes_and_is_reproducible() {
    let size = [16, 24];
    let vspec = || DatasetSpec {
        video: true,
        image_size: size,
        ..spec()
    };
    let lens = [4, 2, 3];
    let write_video = |root: &Path, kill: bool| {
        if kill {
            let w = DatasetWriter::create(root, vspec()).unwrap();
            w.stage(0, &smooth_episode(0, lens[0], size)).unwrap();
            w.stage(1, &smooth_episode(1, lens[1], size)).unwrap();
        }
        let w = DatasetWriter::create(root, vspec()).unwrap();
        assert_eq!(w.staged().unwrap().len(), if kill { 2 } else { 0 });
        for (e, &n) in lens.iter().enumerate().skip(if kill { 2 } else { 0 }) {
            w.stage(e, &smooth_episode(e, n, size)).unwrap();
        }
        w.finalize().unwrap();
    };
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    write_video(a.path(), true);
    write_video(b.path(), false);
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.path().join("meta/info.json")).unwrap()).unwrap();
    let cam = &info["features"]["observation.images.wrist"];
    assert_eq!(cam["dtype"], "video");
    assert_eq!(cam["info"]["video.codec"], "av1");
    assert_eq!(cam["info"]["video.pix_fmt"], "yuv420p");
    assert!(info["video_path"].as_str().unwrap().contains("{video_key}"));
    let mut files = vec![
        "meta/info.json".to_string(),
        "meta/episodes/chunk-000/file-000.parquet".into(),
        "data/chunk-000/file-000.parquet".into(),
    ];
    for cam in ["observation.images.exterior", "observation.images.wrist"] {
        for e in 0..lens.len() {
            files.push(format!("videos/{cam}/chunk-000/file-{e:03}.mp4"));
        }
    }
    for f in &files {
        assert_eq!(
            std::fs::read(a.path().join(f)).unwrap(),
            std::fs::read(b.path().join(f)).unwrap(),
            "{f}"
        );
    }
    let ds = Dataset::open(a.path()).unwrap();
    assert!(
        ds.mapping()
            .cameras
            .iter()
            .all(|c| c.video && c.shape == size)
    );
    assert_eq!(
        ds.episodes()
            .iter()
            .map(|e| e.frames.len())
            .collect::<Vec<_>>(),
        lens
    );
    let mut worst = 0.0f64;
    for (e, ep) in ds.episodes().iter().enumerate() {
        let rec = smooth_episode(e, ep.frames.len(), size);
        for (f, frame) in ep.frames.clone().enumerate() {
            assert_eq!(ds.state(frame), rec.frames[f].state.as_slice());
            assert_eq!(ds.action(frame), rec.frames[f].action.as_slice());
            assert_eq!(ds.wrench(frame), rec.frames[f].wrench.0.as_slice());
            for c in 0..2 {
                let got = fact_data::decode_png(ds.png(c, frame), "t").unwrap();
                let want = &rec.frames[f].images[c];
                let sum: u64 = got
                    .rgb
                    .iter()
                    .zip(&want.rgb)
                    .map(|(x, y)| u64::from(x.abs_diff(*y)))
                    .sum();
                worst = worst.max(sum as f64 / want.rgb.len() as f64);
            }
        }
    }
    assert!(
        worst < 4.0,
        "mean |decoded - recorded| up to {worst} levels a frame"
    );
}

#[test]
fn a_resume_of_another_collection_is_refused_naming_what_differs() {
    let dir = tempfile::tempdir().unwrap();
    let of = |task: &str, seed: u64| DatasetSpec {
        recording: Some(serde_json::json!({"task": task, "seed": seed})),
        ..spec()
    };
    let w = DatasetWriter::create(dir.path(), of("key", 0)).unwrap();
    w.stage(0, &episode(0, 3)).unwrap();
    drop(w);
    for (other, field) in [
        (of("button", 0), "recording.task"),
        (of("key", 7), "recording.seed"),
    ] {
        let msg = DatasetWriter::create(dir.path(), other)
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains(field) && msg.contains("another collection"),
            "{msg}"
        );
    }
    let w = DatasetWriter::create(dir.path(), of("key", 0)).unwrap();
    assert_eq!(w.staged().unwrap(), vec![0]);
}

#[test]
fn a_staging_area_another_live_process_writes_is_refused_and_a_dead_ones_taken_over() {
    let dir = tempfile::tempdir().unwrap();
    drop(DatasetWriter::create(dir.path(), spec()).unwrap());
    let lock = dir.path().join(".staging/lock");
    assert!(!lock.exists(), "the lock goes with its writer");
    // Another process holds it.
    let mut other = std::process::Command::new("sleep")
        .arg("30")
        .spawn()
        .unwrap();
    std::fs::write(&lock, other.id().to_string()).unwrap();
    let msg = DatasetWriter::create(dir.path(), spec())
        .unwrap_err()
        .to_string();
    assert!(msg.contains(&format!("pid {}", other.id())), "{msg}");
    other.kill().unwrap();
    other.wait().unwrap();
    // Its writer is gone: the lock is stale and taken over.
    let w = DatasetWriter::create(dir.path(), spec()).unwrap();
    assert_eq!(
        std::fs::read_to_string(&lock).unwrap(),
        std::process::id().to_string()
    );
    w.stage(0, &episode(0, 2)).unwrap();
    w.finalize().unwrap();
    Dataset::open(dir.path()).unwrap();
}

#[test]
fn bad_datasets_give_errors_naming_file_and_feature() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), &[3]);
    let info_path = dir.path().join("meta/info.json");
    let info = std::fs::read_to_string(&info_path).unwrap();
    // A missing feature.
    let mut v: serde_json::Value = serde_json::from_str(&info).unwrap();
    v["features"]
        .as_object_mut()
        .unwrap()
        .remove("observation.state");
    std::fs::write(&info_path, v.to_string()).unwrap();
    let err = Dataset::open(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("observation.state") && err.contains("info.json"),
        "{err}"
    );
    // Without its F/T feature the dataset reads as one without F/T (force-free methods only);
    // a wrench named in the feature map must be there.
    let mut v: serde_json::Value = serde_json::from_str(&info).unwrap();
    v["features"]
        .as_object_mut()
        .unwrap()
        .remove("observation.wrench");
    std::fs::write(&info_path, v.to_string()).unwrap();
    let ds = Dataset::open(dir.path()).unwrap();
    assert!(!ds.has_wrench());
    assert!(ds.wrench(0).iter().all(|&x| x == 0.0));
    let named = fact_data::FeatureMap {
        wrench: Some("observation.wrench".into()),
        ..Default::default()
    };
    let err = Dataset::open_with(dir.path(), &named)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("observation.wrench") && err.contains("info.json"),
        "{err}"
    );
    // A mistyped one.
    let mut v: serde_json::Value = serde_json::from_str(&info).unwrap();
    v["features"]["observation.state"]["dtype"] = "int64".into();
    std::fs::write(&info_path, v.to_string()).unwrap();
    let err = Dataset::open(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("observation.state") && err.contains("int64"),
        "{err}"
    );
    // A video feature without its videos is refused clearly.
    let mut v: serde_json::Value = serde_json::from_str(&info).unwrap();
    v["features"]["observation.images.wrist"]["dtype"] = "video".into();
    v["video_path"] = serde_json::Value::Null;
    std::fs::write(&info_path, v.to_string()).unwrap();
    let err = Dataset::open(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("observation.images.wrist")
            && err.contains("video_path")
            && err.contains("info.json"),
        "{err}"
    );
    std::fs::write(&info_path, &info).unwrap();
    Dataset::open(dir.path()).unwrap();
    // A corrupt data file.
    let data = dir.path().join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() / 2]).unwrap();
    let err = Dataset::open(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("file-000.parquet") && err.contains("parquet"),
        "{err}"
    );
    // Not a dataset at all.
    let empty = tempfile::tempdir().unwrap();
    assert!(
        Dataset::open(empty.path())
            .unwrap_err()
            .to_string()
            .contains("info.json")
    );
}

/// One source over two small datasets (one episode of 3 frames; two of 2), with the
/// folders that must outlive it.
fn two_datasets() -> ([tempfile::TempDir; 2], LeRobotSource) {
    let dirs = [tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap()];
    write(dirs[0].path(), &[3]);
    write(dirs[1].path(), &[2, 2]);
    let open = |p: &Path| std::sync::Arc::new(Dataset::open(p).unwrap());
    let src = LeRobotSource::new(vec![open(dirs[0].path()), open(dirs[1].path())], 2);
    (dirs, src)
}

#[test]
fn several_datasets_make_one_source() {
    let (_dirs, src) = two_datasets();
    assert_eq!(src.len(), 7);
    assert_eq!(src.get(2).unwrap().observation.state[0], 2.0);
    assert_eq!(src.get(3).unwrap().observation.state[0], 0.0);
    assert_eq!(src.get(5).unwrap().observation.state[0], 1000.0);
    assert_eq!(src.get(6).unwrap().action_valid, vec![true, false]);
    assert!(src.describe().contains('+'));
}

#[test]
fn samples_carry_the_offset_to_their_episodes_object_when_its_place_is_given() {
    let (_dirs, src) = two_datasets();
    assert_eq!(src.get(0).unwrap().goal_offset, None);
    let goals = vec![
        vec![[1.0, 2.0, 3.0]],
        vec![[10.0, 20.0, 30.0], [2000.0, 1000.0, 0.0]],
    ];
    let src = src.with_goals(goals.clone()).unwrap();
    // Frame f of episode e has the state (v, v + 0.5, -v), v = 1000 e + f.
    assert_eq!(src.get(2).unwrap().goal_offset, Some([-1.0, -0.5, 5.0]));
    assert_eq!(src.get(4).unwrap().goal_offset, Some([9.0, 18.5, 31.0]));
    assert_eq!(src.get(6).unwrap().goal_offset, Some([999.0, -1.5, 1001.0]));
    let mut short = goals;
    short[1].pop();
    let err = two_datasets().1.with_goals(short).unwrap_err().to_string();
    assert!(err.contains("1 goals for 2 episodes"), "{err}");
}

#[test]
fn simulator_settings_are_recorded_and_a_resume_must_match_them() {
    let a = tempfile::tempdir().unwrap();
    let sim = serde_json::json!({"env": {"timeout": 60.0, "workspace": {"size": [0.0, 0.0]}}});
    let w = DatasetWriter::create(a.path(), spec_with_simulator(Some(sim.clone()))).unwrap();
    w.stage(0, &episode(0, 3)).unwrap();
    // Resuming with other settings would mix episodes of two setups.
    assert!(DatasetWriter::create(a.path(), spec()).is_err());
    let w = DatasetWriter::create(a.path(), spec_with_simulator(Some(sim.clone()))).unwrap();
    w.finalize().unwrap();
    let ds = Dataset::open(a.path()).unwrap();
    assert_eq!(ds.simulator().unwrap(), Some(sim));
    let b = tempfile::tempdir().unwrap();
    let w = DatasetWriter::create(b.path(), spec()).unwrap();
    w.stage(0, &episode(0, 3)).unwrap();
    w.finalize().unwrap();
    assert_eq!(Dataset::open(b.path()).unwrap().simulator().unwrap(), None);
}

#[test]
fn non_finite_values_are_refused_naming_feature_episode_and_frame() {
    for (feature, poison) in [
        (
            "action",
            (|f: &mut Frame| f.action[0] = f32::NAN) as fn(&mut Frame),
        ),
        ("observation.state", |f: &mut Frame| {
            f.state[2] = f32::INFINITY
        }),
        ("observation.wrench", |f: &mut Frame| {
            f.wrench.0[40] = f32::NEG_INFINITY
        }),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let w = DatasetWriter::create(dir.path(), spec()).unwrap();
        w.stage(0, &episode(0, 3)).unwrap();
        let mut bad = episode(1, 4);
        poison(&mut bad.frames[2]);
        w.stage(1, &bad).unwrap();
        w.finalize().unwrap();
        let err = Dataset::open(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains(feature)
                && err.contains("episode 1 frame 2")
                && err.contains("file-000.parquet")
                && err.contains("finite"),
            "{feature}: {err}"
        );
    }
}

/// A seeded LCG: the crate has no rand dependency, and the mutations need no better.
struct Lcg(u64);

impl Lcg {
    fn below(&mut self, n: usize) -> usize {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((self.0 >> 33) as usize) % n.max(1)
    }
}

/// Each file of a dataset mutated `rounds` times (by `mutate`), opened and read as training
/// reads it; returns how many were refused. Panics (the test fails) if one panicked.
fn mutations_refused(
    root: &Path,
    names: &[&str],
    rounds: usize,
    mut mutate: impl FnMut(&mut Vec<u8>),
) -> usize {
    let mut refused = 0;
    for name in names {
        let path = root.join(name);
        let base = std::fs::read(&path).unwrap();
        for round in 0..rounds {
            let mut b = base.clone();
            mutate(&mut b);
            std::fs::write(&path, &b).unwrap();
            let outcome = std::panic::catch_unwind(|| {
                Dataset::open(root).map(|d| {
                    // What training reads of it.
                    let src = LeRobotSource::new(vec![std::sync::Arc::new(d)], 4);
                    (0..src.len().min(3)).try_for_each(|i| src.get(i).map(|_| ()))
                })
            });
            match outcome {
                Ok(Ok(_)) => {}
                Ok(Err(_)) => refused += 1,
                Err(_) => panic!("{name} round {round}: panicked ({} bytes)", b.len()),
            }
        }
        std::fs::write(&path, &base).unwrap();
    }
    refused
}

/// A dataset's `meta/info.json` and `meta/stats.json` mutated at random (digits made 9s,
/// characters changed, text cut) open or are refused with an error, never a panic.
#[test]
fn mutated_dataset_metadata_never_panics() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), &[3, 2]);
    let mut rng = Lcg(9);
    let names = ["meta/info.json", "meta/stats.json"];
    let refused = mutations_refused(dir.path(), &names, 150, |b| match rng.below(3) {
        0 => b.truncate(rng.below(b.len())),
        1 => {
            let digits: Vec<usize> = (0..b.len()).filter(|&i| b[i].is_ascii_digit()).collect();
            for _ in 0..1 + rng.below(3) {
                b[digits[rng.below(digits.len())]] = b'9';
            }
        }
        _ => {
            let i = rng.below(b.len());
            b[i] = b' ' + rng.below(94) as u8;
        }
    });
    assert!(refused > 50, "only {refused} of 300 mutations were refused");
}

/// The parquet files (frames, episodes, tasks) with bytes flipped, runs overwritten with 0xff
/// (huge lengths and counts in the Thrift footer), or cut short open or are refused with an
/// error, never a panic.
#[test]
fn mutated_parquet_files_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), &[3, 2]);
    let mut rng = Lcg(17);
    let names = [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/tasks.parquet",
    ];
    let refused = mutations_refused(dir.path(), &names, 120, |b| {
        let n = b.len();
        // Half of the mutations go to the footer (the last 8 bytes are its length and the
        // magic), where the sizes and offsets are.
        let at = |r: &mut Lcg| {
            if r.below(2) == 0 {
                n - 1 - r.below(n.min(400))
            } else {
                r.below(n)
            }
        };
        match rng.below(4) {
            0 => b.truncate(rng.below(n)),
            1 => {
                for _ in 0..1 + rng.below(4) {
                    let i = at(&mut rng);
                    b[i] ^= 1 << rng.below(8);
                }
            }
            2 => {
                let i = at(&mut rng);
                let end = (i + 1 + rng.below(8)).min(n);
                b[i..end].fill(0xff);
            }
            _ => {
                let i = at(&mut rng);
                b[i] = rng.below(256) as u8;
            }
        }
    });
    assert!(
        refused > 120,
        "only {refused} of 360 mutations were refused"
    );
}

/// `meta/tasks.parquet` as pandas and LeRobot write it: the task strings in a `task` column or
/// as the pandas index (named in the file's `pandas` metadata, or `__index_level_0__`), as
/// `string`, `large_string` or `string_view`; a table without them is refused naming the file.
#[test]
fn task_tables_read_in_every_layout_pandas_writes() {
    use arrow_array::{ArrayRef, Int64Array, LargeStringArray, RecordBatch, StringViewArray};
    use arrow_schema::{DataType, Field, Schema};
    use std::sync::Arc;
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), &[2, 3]);
    let tasks_file = dir.path().join("meta/tasks.parquet");
    let want: Vec<String> = (0..2).map(|e| episode(e, 1).task).collect();
    // Task index 1 first: the reader orders by task_index, not by row.
    let order = [1usize, 0];
    let rewrite = |name: &str, strings: ArrayRef, pandas_index: Option<&str>| {
        let mut md = std::collections::HashMap::new();
        if let Some(i) = pandas_index {
            md.insert(
                "pandas".to_string(),
                serde_json::json!({"index_columns": [i]}).to_string(),
            );
        }
        let schema = Arc::new(Schema::new_with_metadata(
            vec![
                Field::new("task_index", DataType::Int64, true),
                Field::new(name, strings.data_type().clone(), true),
            ],
            md,
        ));
        let idx: ArrayRef = Arc::new(Int64Array::from_iter_values(
            order.iter().map(|&i| i as i64),
        ));
        let batch = RecordBatch::try_new(schema.clone(), vec![idx, strings]).unwrap();
        let f = std::fs::File::create(&tasks_file).unwrap();
        let mut w = parquet::arrow::ArrowWriter::try_new(f, schema, None).unwrap();
        w.write(&batch).unwrap();
        w.close().unwrap();
    };
    let rows = || order.iter().map(|&i| want[i].clone()).collect::<Vec<_>>();
    let layouts: Vec<(&str, ArrayRef, Option<&str>)> = vec![
        (
            "__index_level_0__",
            Arc::new(LargeStringArray::from_iter_values(rows())),
            None,
        ),
        (
            "description",
            Arc::new(StringViewArray::from_iter_values(rows())),
            Some("description"),
        ),
        (
            "task",
            Arc::new(LargeStringArray::from_iter_values(rows())),
            None,
        ),
    ];
    for (name, strings, pandas_index) in layouts {
        rewrite(name, strings, pandas_index);
        let ds = Dataset::open(dir.path()).unwrap_or_else(|e| panic!("{name}: {e}"));
        let got: Vec<&str> = ds.episodes().iter().map(|e| e.task.as_str()).collect();
        assert_eq!(got, [want[0].as_str(), want[1].as_str()], "{name}");
    }
    rewrite(
        "words",
        Arc::new(LargeStringArray::from_iter_values(rows())),
        None,
    );
    let err = Dataset::open(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("tasks.parquet") && err.contains("words") && err.contains("__index_level_0__"),
        "{err}"
    );
}
