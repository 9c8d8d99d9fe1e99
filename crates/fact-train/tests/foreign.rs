//! Training on a LeRobot dataset recorded elsewhere: its own feature names, one camera of
//! another size, state and action widths other than fact's, F/T as one `(6,)` reading per
//! frame or not at all, read through a source config's feature map.

use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, RecordBatch};
use arrow_schema::{Field, Schema};
use fact_core::{ForceWindow, Image, WINDOW_LEN, WRENCH_DIM, keys};
use fact_data::{
    Dataset, DatasetSpec, DatasetWriter, EpisodeRecord, FeatureMap, Frame, WrenchLayout,
    read_mapping,
};
use fact_nn::DeviceKind;
use fact_policy::force::FactConfig;
use fact_policy::{ForceMethod, PolicyConfig, load_policy};
use fact_train::{SourceConfig, TrainConfig, Trainer, build_source, fit_to_data};

const STATE: usize = 5;
const ACTION: usize = 3;
const H: usize = 10;
const W: usize = 14;

/// A fact dataset whose F/T window at frame `f` of episode `e` ends in the reading
/// `reading(e, f)`, written by fact's writer (the foreign names are put in afterwards).
fn write_fact_dataset(root: &Path, lens: &[usize]) {
    let spec = DatasetSpec {
        fps: 10,
        image_size: [H, W],
        state_names: (0..STATE).map(|i| format!("joint{i}")).collect(),
        action_names: (0..ACTION).map(|i| format!("a{i}")).collect(),
        simulator: None,
        recording: None,
        video: false,
    };
    let w = DatasetWriter::create(root, spec).unwrap();
    for (e, &len) in lens.iter().enumerate() {
        let frames = (0..len)
            .map(|f| {
                let v = (e * 100 + f) as f32;
                let mut window = vec![0.0; WINDOW_LEN * WRENCH_DIM];
                window[(WINDOW_LEN - 1) * WRENCH_DIM..].copy_from_slice(&reading(e, f));
                Frame {
                    images: (0..2)
                        .map(|c| {
                            Image::new(
                                H,
                                W,
                                (0..H * W * 3)
                                    .map(|k| ((k * 7 + f + c) % 256) as u8)
                                    .collect(),
                            )
                            .unwrap()
                        })
                        .collect(),
                    state: (0..STATE).map(|i| v * 0.01 + i as f32).collect(),
                    wrench: ForceWindow(window),
                    action: (0..ACTION).map(|i| 0.1 * i as f32 + 0.001 * v).collect(),
                }
            })
            .collect();
        let ep = EpisodeRecord {
            task: "wipe the table".into(),
            frames,
            success: true,
            failure: None,
            seed: e as u64,
        };
        w.stage(e, &ep).unwrap();
    }
    w.finalize().unwrap();
}

/// The F/T reading of frame `f` of episode `e`.
fn reading(e: usize, f: usize) -> [f32; WRENCH_DIM] {
    std::array::from_fn(|c| (e * 100 + f) as f32 + 0.1 * c as f32)
}

/// Rewrites the dataset at `root` as another robot's recording would look: the exterior
/// camera as `observation.images.front`, the wrist camera dropped, the state as
/// `observation.proprio`, the action as `actions`, and the F/T as `observation.ft`, one
/// `(6,)` reading per frame (the window's last sample), or no F/T at all.
fn make_foreign(root: &Path, with_ft: bool) {
    let renames = [
        ("observation.images.exterior", "observation.images.front"),
        (keys::STATE, "observation.proprio"),
        (keys::ACTION, "actions"),
        (keys::WRENCH, "observation.ft"),
    ];
    let rename = |k: &str| {
        renames
            .iter()
            .find(|(from, _)| *from == k)
            .map_or(k.to_string(), |(_, to)| to.to_string())
    };
    let mut files = Vec::new();
    let mut stack = vec![root.join("data")];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let p = entry.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "parquet") {
                files.push(p);
            }
        }
    }
    assert!(!files.is_empty());
    for file in files {
        let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
            std::fs::File::open(&file).unwrap(),
        )
        .unwrap()
        .build()
        .unwrap();
        let batches: Vec<RecordBatch> = reader.map(|b| b.unwrap()).collect();
        let mut out = Vec::new();
        for b in &batches {
            let mut fields = Vec::new();
            let mut cols: Vec<ArrayRef> = Vec::new();
            for (f, c) in b.schema().fields().iter().zip(b.columns()) {
                let name = f.name().as_str();
                if name == "observation.images.wrist" || (name == keys::WRENCH && !with_ft) {
                    continue;
                }
                let col = if name == keys::WRENCH {
                    let windows = fact_data_matrices(c);
                    let last: Vec<f32> = windows
                        .chunks(WINDOW_LEN * WRENCH_DIM)
                        .flat_map(|w| w[(WINDOW_LEN - 1) * WRENCH_DIM..].to_vec())
                        .collect();
                    vectors(last, WRENCH_DIM)
                } else {
                    c.clone()
                };
                fields.push(Field::new(rename(name), col.data_type().clone(), true));
                cols.push(col);
            }
            let schema = Arc::new(Schema::new(fields));
            out.push(RecordBatch::try_new(schema, cols).unwrap());
        }
        let f = std::fs::File::create(&file).unwrap();
        let mut w = parquet::arrow::ArrowWriter::try_new(f, out[0].schema(), None).unwrap();
        for b in &out {
            w.write(b).unwrap();
        }
        w.close().unwrap();
    }
    let info_path = root.join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    let features = info["features"].as_object_mut().unwrap();
    features.remove("observation.images.wrist");
    let mut wrench = features.remove(keys::WRENCH).unwrap();
    wrench["shape"] = serde_json::json!([WRENCH_DIM]);
    for (from, to) in &renames[..3] {
        let f = features.remove(*from).unwrap();
        features.insert(to.to_string(), f);
    }
    if with_ft {
        features.insert("observation.ft".into(), wrench);
    }
    std::fs::write(&info_path, serde_json::to_string_pretty(&info).unwrap()).unwrap();
}

/// The flattened `(27, 6)` rows of a wrench column as fact's writer stores it.
fn fact_data_matrices(c: &ArrayRef) -> Vec<f32> {
    use arrow_array::Array;
    use arrow_array::cast::AsArray;
    let mut out = Vec::new();
    let rows = c.as_list_opt::<i32>().map(|l| l.len());
    let (n, inner) = match rows {
        Some(n) => (n, c.as_list::<i32>().values().clone()),
        None => {
            let l = c.as_fixed_size_list();
            (l.len(), l.values().clone())
        }
    };
    let values = match inner.as_list_opt::<i32>() {
        Some(l) => l.values().clone(),
        None => inner.as_fixed_size_list().values().clone(),
    };
    let v = values.as_primitive::<arrow_array::types::Float32Type>();
    out.extend_from_slice(&v.values()[..n * WINDOW_LEN * WRENCH_DIM]);
    out
}

/// A `list<float32>` column of `dim` values per row.
fn vectors(values: Vec<f32>, dim: usize) -> ArrayRef {
    let rows = values.len() / dim;
    let offsets = arrow_buffer::OffsetBuffer::from_lengths(std::iter::repeat_n(dim, rows));
    Arc::new(arrow_array::ListArray::new(
        Arc::new(Field::new("item", arrow_schema::DataType::Float32, true)),
        offsets,
        Arc::new(arrow_array::Float32Array::from(values)),
        None,
    ))
}

fn foreign_map(wrench: Option<&str>) -> FeatureMap {
    FeatureMap {
        cameras: vec!["observation.images.front".into()],
        state: "observation.proprio".into(),
        action: "actions".into(),
        wrench: wrench.map(str::to_string),
    }
}

fn config(paths: &Path, features: FeatureMap, fact: bool, steps: u64) -> TrainConfig {
    let mut policy = PolicyConfig::tiny();
    if fact {
        policy = policy.with_force(ForceMethod::Fact(FactConfig::default()), false);
    }
    TrainConfig {
        preset: "tiny".into(),
        policy: Some(policy),
        steps,
        batch_size: 8,
        seed: 4,
        checkpoint_every: steps,
        log_every: 2,
        diag_every: 0,
        stats_samples: 64,
        source: SourceConfig::Lerobot {
            paths: vec![paths.display().to_string()],
            features,
        },
        ..TrainConfig::default()
    }
}

#[test]
fn a_per_frame_reading_under_foreign_names_becomes_ramped_windows() {
    let dir = tempfile::tempdir().unwrap();
    write_fact_dataset(dir.path(), &[4, 3]);
    make_foreign(dir.path(), true);

    // fact's own names are not there: the error names the file and the missing feature, lists
    // the dataset's and says where to map them.
    let err = Dataset::open(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("info.json")
            && err.contains(keys::STATE)
            && err.contains("observation.proprio")
            && err.contains("[source.features]"),
        "{err}"
    );

    let map = foreign_map(Some("observation.ft"));
    let m = read_mapping(dir.path(), &map).unwrap();
    assert_eq!(m.cameras.len(), 1);
    assert_eq!(
        (m.cameras[0].key.as_str(), m.cameras[0].shape),
        ("observation.images.front", [H, W])
    );
    assert_eq!(m.state, ("observation.proprio".to_string(), STATE));
    assert_eq!(m.action, ("actions".to_string(), ACTION));
    assert_eq!(m.wrench_layout, WrenchLayout::Samples(1));
    let words = m.describe(Some(16));
    assert!(
        words.contains("resized to 16 x 16") && words.contains("(6,) per frame"),
        "{words}"
    );
    assert!(words.contains("3.00 s"), "30 windows at 10 fps: {words}");

    let ds = Dataset::open_with(dir.path(), &map).unwrap();
    assert!(ds.has_wrench());
    assert_eq!(
        (ds.state_dim(), ds.action_dim(), ds.cameras()),
        (STATE, ACTION, 1)
    );
    for (e, ep) in ds.episodes().iter().enumerate() {
        for (f, frame) in ep.frames.clone().enumerate() {
            let w = ds.wrench(frame);
            // The window ends at this frame's reading and starts one 27th of the way from the
            // last frame's (from this one's own at an episode's start).
            let now = reading(e, f);
            let before = if f == 0 { now } else { reading(e, f - 1) };
            for c in 0..WRENCH_DIM {
                let last = w[(WINDOW_LEN - 1) * WRENCH_DIM + c];
                let first = w[c];
                let want_first = before[c] + (now[c] - before[c]) / WINDOW_LEN as f32;
                assert!((last - now[c]).abs() < 1e-4, "episode {e} frame {f}");
                assert!((first - want_first).abs() < 1e-4, "episode {e} frame {f}");
            }
        }
    }
}

#[test]
fn a_preset_trains_and_samples_at_the_datasets_widths_with_and_without_ft() {
    for with_ft in [true, false] {
        let data = tempfile::tempdir().unwrap();
        write_fact_dataset(data.path(), &[12, 9]);
        make_foreign(data.path(), with_ft);
        let wrench = with_ft.then_some("observation.ft");

        if !with_ft {
            // Without F/T a force method is refused, saying why and what to do.
            let mut cfg = config(data.path(), foreign_map(None), true, 4);
            fit_to_data(&mut cfg).unwrap();
            let err = build_source(&cfg).err().expect("refused").to_string();
            assert!(
                err.contains("no F/T") && err.contains("features.wrench"),
                "{err}"
            );
        }

        let mut cfg = config(data.path(), foreign_map(wrench), with_ft, 6);
        // The tiny preset has fact's widths and two cameras; the data decides.
        fit_to_data(&mut cfg).unwrap();
        let pc = cfg.policy_config().unwrap();
        assert_eq!(
            (pc.state_dim, pc.action_dim, pc.vision.cameras),
            (STATE, ACTION, 1)
        );
        let source = build_source(&cfg).unwrap();
        let run = tempfile::tempdir().unwrap();
        let mut t =
            Trainer::new(cfg.clone(), source.clone(), run.path(), DeviceKind::Flex).unwrap();
        t.run(&mut |_| {}).unwrap();
        let m = fact_train::read_metrics(&run.path().join("metrics.jsonl")).unwrap();
        assert!(m.iter().all(|r| r.loss.is_finite()), "{with_ft}");

        let policy = load_policy(
            &run.path().join("checkpoint.safetensors"),
            &burn::tensor::Device::flex(),
        )
        .unwrap();
        // The H x W camera is kept at the policy's size, resized once when the dataset opened.
        let s = source.get(5).unwrap();
        let size = cfg.policy_config().unwrap().vision.image_size;
        assert_ne!((H, W), (size, size));
        assert_eq!(
            (
                s.observation.images[0].height,
                s.observation.images[0].width
            ),
            (size, size)
        );
        let chunk = policy.predict(&s.observation, 1).unwrap();
        assert_eq!(chunk.action_dim, ACTION);
        assert!(chunk.data.iter().all(|v| v.is_finite()));
        // The trained config records what was fitted, so the checkpoint says what it reads.
        let again = policy.predict(&s.observation, 1).unwrap();
        assert_eq!(chunk.data, again.data);
    }
}

/// The datasets LeRobot's own writers made (fact-data's video fixtures, by `lerobot-dataset`
/// 0.4.4 and by LeRobot 0.6.1: AV1 or H.264 cameras of two sizes, a 7-wide state, a 4-wide
/// action, one (6,) F/T reading per frame) train FACT for a few steps and sample 4-wide actions.
#[test]
fn lerobots_own_video_dataset_trains_fact_and_samples() {
    for name in ["lerobot-video", "lerobot-video-0.6.1", "lerobot-h264-0.6.1"] {
        let fixture = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../fact-data/tests/fixtures")
            .join(name);
        eprintln!("{name}");
        trains_fact_and_samples(&fixture);
    }
}

fn trains_fact_and_samples(fixture: &Path) {
    let features = FeatureMap {
        cameras: Vec::new(),
        state: "observation.joints".into(),
        action: "action".into(),
        wrench: Some("observation.ft".into()),
    };
    let mut cfg = config(fixture, features, true, 4);
    fit_to_data(&mut cfg).unwrap();
    let pc = cfg.policy_config().unwrap();
    assert_eq!((pc.state_dim, pc.action_dim, pc.vision.cameras), (7, 4, 2));
    let source = build_source(&cfg).unwrap();
    let run = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(cfg, source.clone(), run.path(), DeviceKind::Flex).unwrap();
    t.run(&mut |_| {}).unwrap();
    let policy = load_policy(
        &run.path().join("checkpoint.safetensors"),
        &burn::tensor::Device::flex(),
    )
    .unwrap();
    // The video frames (36 x 48 and 32 x 32) are kept at the policy's size, resized once when
    // the dataset opened.
    let s = source.get(7).unwrap();
    let size = pc.vision.image_size;
    assert_ne!(size, 32);
    assert_eq!(
        s.observation
            .images
            .iter()
            .map(|i| (i.height, i.width))
            .collect::<Vec<_>>(),
        [(size, size), (size, size)]
    );
    let chunk = policy.predict(&s.observation, 3).unwrap();
    assert_eq!(chunk.action_dim, 4);
    assert!(chunk.data.iter().all(|v| v.is_finite()));
}
