//! Writing LeRobot v3.0 datasets, resumably: each episode is staged as its own parquet file
//! (atomically), and `finalize` gathers the staged episodes into the dataset's data files,
//! episode and task tables, `stats.json` and, last, `info.json`. A folder without `info.json`
//! is not yet a dataset; a killed run leaves whole staged episodes behind and a rerun carries
//! on from them.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{
    ArrayRef, BooleanArray, Float32Array, Int64Array, ListArray, RecordBatch, StringArray,
    UInt64Array,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use fact_core::{ForceWindow, Image, WINDOW_LEN, WRENCH_DIM, keys};

use crate::columns::{self, image_type, matrix_type, vector_type};
use crate::error::{io, pq};
use crate::format::{self, CAMERAS, STAGING, WRENCH_NAMES};
use crate::image::encode_png;
use crate::stats::{FloatStats, ImageStats};
use crate::{DataError, atomic_write};

/// One recorded 15 Hz frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Camera images, exterior then wrist.
    pub images: Vec<Image>,
    /// Proprioceptive state.
    pub state: Vec<f32>,
    /// The frame's F/T window, `(27, 6)`.
    pub wrench: ForceWindow,
    /// The action taken at this frame.
    pub action: Vec<f32>,
}

/// One recorded episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    /// The task string (the instruction).
    pub task: String,
    /// The frames.
    pub frames: Vec<Frame>,
    /// Whether the episode succeeded.
    pub success: bool,
    /// The failure label of a failed episode.
    pub failure: Option<String>,
    /// The simulator seed that produced it.
    pub seed: u64,
}

/// What a dataset holds per frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetSpec {
    /// Frames per second.
    pub fps: u32,
    /// Image height and width (pixels).
    pub image_size: [usize; 2],
    /// Names of the state dimensions.
    pub state_names: Vec<String>,
    /// Names of the action dimensions.
    pub action_names: Vec<String>,
    /// The settings of the simulator that recorded it, written to `meta/simulator.json`
    /// (where objects stood, the time limit, ...), so an evaluation can match them. A resumed
    /// collection must give the same.
    #[serde(default)]
    pub simulator: Option<serde_json::Value>,
    /// What the collection is (a simulator's: its task and first seed), kept in the staging
    /// area only: a resumed collection must be the same one, or two would mix into one
    /// dataset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recording: Option<serde_json::Value>,
    /// Store the cameras as AV1 video in MP4 (LeRobot's default, `dtype: "video"`, one file
    /// per episode and camera; [`crate::video_write`]) instead of PNG images in the data files.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub video: bool,
}

/// The episode metadata stored in a staged file.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StagedMeta {
    task: String,
    success: bool,
    failure: Option<String>,
    seed: u64,
    length: usize,
    /// Pixel histograms per camera, taken from the raw images while staging so that
    /// finalising never decodes the PNGs again.
    images: Vec<ImageStats>,
}

const STAGED_META_KEY: &str = "fact.episode";
const SPEC_FILE: &str = "spec.json";
/// Held by the writer while it lives: the pid of the process writing the staging area.
const LOCK_FILE: &str = "lock";

/// A dataset being written.
#[derive(Debug)]
pub struct DatasetWriter {
    root: PathBuf,
    spec: DatasetSpec,
    /// The staging area's lock, removed when the writer goes (finalize removes the staging
    /// area with it).
    _lock: fact_core::PidLock,
}

/// Take the staging area's lock: refused while another live process holds it; a lock left by
/// a killed collection is taken over.
fn take_lock(root: &Path, lock: &Path) -> Result<fact_core::PidLock, DataError> {
    fact_core::PidLock::take(lock).map_err(|e| match e {
        fact_core::LockError::Held { pid } => DataError::Dataset {
            path: root.display().to_string(),
            message: format!(
                "another collection (pid {pid}) is writing here ({}); wait for it to end or stop it",
                lock.display()
            ),
        },
        fact_core::LockError::Io(e) => io(lock)(e),
    })
}

/// What `finalize` wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSummary {
    /// Episodes.
    pub episodes: usize,
    /// Frames.
    pub frames: usize,
    /// Data files.
    pub data_files: usize,
}

fn props() -> WriterProperties {
    WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build()
}

impl DatasetWriter {
    /// Starts (or resumes) writing a dataset in `root`. A complete dataset there is refused;
    /// a staging area from an earlier run must have the same spec.
    pub fn create(root: &Path, spec: DatasetSpec) -> Result<Self, DataError> {
        if format::info_file(root).exists() {
            return Err(DataError::Dataset {
                path: root.display().to_string(),
                message: "already holds a finished dataset; choose another folder".into(),
            });
        }
        let staging = root.join(STAGING);
        std::fs::create_dir_all(&staging).map_err(io(&staging))?;
        let lock = take_lock(root, &staging.join(LOCK_FILE))?;
        // Temporary files of writes a killed collection left (the staging area's own
        // `.parquet.tmp` files are rewritten whole when their episode is staged again).
        for dir in [root.to_path_buf(), staging.clone(), root.join("meta")] {
            fact_core::remove_stale_temps(&dir).map_err(io(&dir))?;
        }
        // From here the writer owns the lock: an error below drops it, which releases it.
        let writer = Self {
            root: root.to_path_buf(),
            spec,
            _lock: lock,
        };
        let spec_path = staging.join(SPEC_FILE);
        let text = serde_json::to_string_pretty(&writer.spec).expect("spec serialises");
        if spec_path.exists() {
            let old = std::fs::read_to_string(&spec_path).map_err(io(&spec_path))?;
            if old != text {
                let mine = serde_json::to_value(&writer.spec).expect("spec serialises");
                let diffs = match serde_json::from_str::<serde_json::Value>(&old) {
                    Ok(v) => fact_core::json_differences(&v, &mine, "this collection"),
                    Err(e) => vec![format!("{} unreadable: {e}", spec_path.display())],
                };
                return Err(DataError::Dataset {
                    path: root.display().to_string(),
                    message: format!(
                        "holds episodes staged by another collection: {}; choose another folder, or delete it to start over",
                        diffs.join(", ")
                    ),
                });
            }
        } else {
            atomic_write(&spec_path, text.as_bytes())?;
        }
        Ok(writer)
    }

    fn staged_path(&self, index: usize) -> PathBuf {
        self.root
            .join(STAGING)
            .join(format!("episode-{index:06}.parquet"))
    }

    /// A staged episode's video of camera `cam` (video datasets only).
    fn staged_video(&self, index: usize, cam: &str) -> PathBuf {
        self.root
            .join(STAGING)
            .join(format!("episode-{index:06}.{cam}.mp4"))
    }

    /// Indices of the episodes already staged.
    pub fn staged(&self) -> Result<Vec<usize>, DataError> {
        let dir = self.root.join(STAGING);
        let mut out = Vec::new();
        for e in std::fs::read_dir(&dir).map_err(io(&dir))? {
            let name = e
                .map_err(io(&dir))?
                .file_name()
                .to_string_lossy()
                .into_owned();
            if let Some(i) = name
                .strip_prefix("episode-")
                .and_then(|s| s.strip_suffix(".parquet"))
                .and_then(|s| s.parse().ok())
            {
                out.push(i);
            }
        }
        out.sort_unstable();
        Ok(out)
    }

    fn check(&self, ep: &EpisodeRecord) -> Result<(), DataError> {
        let bad = |m: String| DataError::Dataset {
            path: self.root.display().to_string(),
            message: m,
        };
        let [h, w] = self.spec.image_size;
        for (i, f) in ep.frames.iter().enumerate() {
            if f.images.len() != CAMERAS.len()
                || f.images.iter().any(|im| im.height != h || im.width != w)
            {
                return Err(bad(format!(
                    "frame {i}: expected {} images of {h}x{w}",
                    CAMERAS.len()
                )));
            }
            if f.state.len() != self.spec.state_names.len()
                || f.action.len() != self.spec.action_names.len()
            {
                return Err(bad(format!(
                    "frame {i}: state has {} values (spec {}), action {} (spec {})",
                    f.state.len(),
                    self.spec.state_names.len(),
                    f.action.len(),
                    self.spec.action_names.len()
                )));
            }
            if f.wrench.0.len() != ForceWindow::LEN {
                return Err(bad(format!(
                    "frame {i}: wrench window has {} values",
                    f.wrench.0.len()
                )));
            }
        }
        if ep.frames.is_empty() {
            return Err(bad("an episode needs at least one frame".into()));
        }
        Ok(())
    }

    /// Stages episode `index` (atomically: a crash leaves it whole or absent).
    pub fn stage(&self, index: usize, ep: &EpisodeRecord) -> Result<(), DataError> {
        self.check(ep)?;
        let meta = StagedMeta {
            task: ep.task.clone(),
            success: ep.success,
            failure: ep.failure.clone(),
            seed: ep.seed,
            length: ep.frames.len(),
            images: (0..CAMERAS.len())
                .map(|c| {
                    let mut h = ImageStats::default();
                    for f in &ep.frames {
                        h.add(&f.images[c].rgb);
                    }
                    h
                })
                .collect(),
        };
        let mut cols: Vec<ArrayRef> = Vec::new();
        if self.spec.video {
            // The videos first: the staged parquet file marks the episode whole.
            for (c, cam) in CAMERAS.iter().enumerate() {
                let frames: Vec<&Image> = ep.frames.iter().map(|f| &f.images[c]).collect();
                crate::video_write::encode_mp4(
                    &self.staged_video(index, cam),
                    &frames,
                    self.spec.fps,
                )?;
            }
        } else {
            let mut pngs: Vec<Vec<Vec<u8>>> = vec![Vec::new(); CAMERAS.len()];
            for f in &ep.frames {
                for (c, img) in f.images.iter().enumerate() {
                    pngs[c].push(encode_png(img)?);
                }
            }
            for p in &pngs {
                let refs: Vec<&[u8]> = p.iter().map(Vec::as_slice).collect();
                cols.push(columns::images(&refs));
            }
        }
        let n = ep.frames.len();
        cols.push(columns::vectors(
            ep.frames
                .iter()
                .flat_map(|f| f.state.iter().copied())
                .collect(),
            self.spec.state_names.len(),
        ));
        cols.push(columns::matrices(
            ep.frames
                .iter()
                .flat_map(|f| f.wrench.0.iter().copied())
                .collect(),
            WINDOW_LEN,
            WRENCH_DIM,
        ));
        cols.push(columns::vectors(
            ep.frames
                .iter()
                .flat_map(|f| f.action.iter().copied())
                .collect(),
            self.spec.action_names.len(),
        ));
        let fps = self.spec.fps as f32;
        cols.push(Arc::new(Float32Array::from_iter_values(
            (0..n).map(|i| i as f32 / fps),
        )));
        cols.push(Arc::new(Int64Array::from_iter_values(0..n as i64)));
        let names: Vec<&str> = self
            .image_columns()
            .iter()
            .copied()
            .chain([
                keys::STATE,
                keys::WRENCH,
                keys::ACTION,
                "timestamp",
                "frame_index",
            ])
            .collect();
        let all = self.frame_fields();
        let fields: Vec<Field> = names
            .iter()
            .map(|n| {
                all.iter()
                    .find(|f| f.name() == n)
                    .expect("a frame field")
                    .clone()
            })
            .collect();
        let mut md = HashMap::new();
        md.insert(
            STAGED_META_KEY.to_string(),
            serde_json::to_string(&meta).expect("meta serialises"),
        );
        let schema = Arc::new(Schema::new_with_metadata(fields, md));
        let batch = RecordBatch::try_new(schema.clone(), cols).map_err(|e| DataError::Parquet {
            path: self.staged_path(index).display().to_string(),
            message: e.to_string(),
        })?;
        let path = self.staged_path(index);
        write_parquet(&path, schema, &[batch])
    }

    /// The cameras stored as image columns of the data files: none in a video dataset.
    fn image_columns(&self) -> &'static [&'static str] {
        if self.spec.video { &[] } else { &CAMERAS }
    }

    /// The data file's columns, sorted by name: the order `info.json`'s `features` object has
    /// (serde_json keeps object keys sorted), which LeRobot's episode-subset loading requires
    /// the parquet columns to match. A video dataset's data files hold no camera columns.
    fn frame_fields(&self) -> Vec<Field> {
        let mut f: Vec<Field> = self
            .image_columns()
            .iter()
            .map(|c| Field::new(*c, image_type(), true))
            .collect();
        f.push(Field::new(
            keys::STATE,
            vector_type(self.spec.state_names.len()),
            true,
        ));
        f.push(Field::new(keys::WRENCH, matrix_type(), true));
        f.push(Field::new(
            keys::ACTION,
            vector_type(self.spec.action_names.len()),
            true,
        ));
        f.push(Field::new("timestamp", DataType::Float32, true));
        for c in format::INDEX_COLUMNS {
            f.push(Field::new(c, DataType::Int64, true));
        }
        f.sort_by(|a, b| a.name().cmp(b.name()));
        f
    }

    /// The `features` object of `info.json`.
    fn features_json(&self) -> Value {
        let [h, w] = self.spec.image_size;
        let mut m = serde_json::Map::new();
        for c in CAMERAS {
            let mut f = json!({"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]});
            if self.spec.video {
                // As LeRobot's writer describes its videos.
                f["dtype"] = json!("video");
                f["info"] = json!({
                    "video.height": h, "video.width": w, "video.codec": "av1",
                    "video.pix_fmt": "yuv420p", "video.is_depth_map": false,
                    "video.fps": self.spec.fps, "video.channels": 3, "has_audio": false,
                });
            }
            m.insert(c.into(), f);
        }
        m.insert(keys::STATE.into(), json!({"dtype": "float32", "shape": [self.spec.state_names.len()], "names": self.spec.state_names}));
        m.insert(
            keys::WRENCH.into(),
            json!({"dtype": "float32", "shape": format::WRENCH_SHAPE, "names": WRENCH_NAMES}),
        );
        m.insert(keys::ACTION.into(), json!({"dtype": "float32", "shape": [self.spec.action_names.len()], "names": self.spec.action_names}));
        m.insert(
            "timestamp".into(),
            json!({"dtype": "float32", "shape": [1], "names": null}),
        );
        for c in format::INDEX_COLUMNS {
            m.insert(
                c.into(),
                json!({"dtype": "int64", "shape": [1], "names": null}),
            );
        }
        Value::Object(m)
    }

    /// Gathers every staged episode (they must be 0..N without gaps) into the dataset and
    /// writes its metadata; `info.json` comes last. Removes the staging area.
    pub fn finalize(self) -> Result<DatasetSummary, DataError> {
        let staged = self.staged()?;
        if staged.is_empty() || staged.iter().enumerate().any(|(i, &e)| i != e) {
            return Err(DataError::Dataset {
                path: self.root.display().to_string(),
                message: format!(
                    "staged episodes must be 0..N without gaps, found {} ({:?}...)",
                    staged.len(),
                    &staged[..staged.len().min(5)]
                ),
            });
        }
        let mut tasks: BTreeMap<String, usize> = BTreeMap::new();
        let mut task_order: Vec<String> = Vec::new();
        let schema = Arc::new(Schema::new(self.frame_fields()));
        let mut state_stats = FloatStats::new(self.spec.state_names.len());
        let mut action_stats = FloatStats::new(self.spec.action_names.len());
        // Per axis over every sample of every window, counted per frame: LeRobot's
        // `get_feature_stats` reduces a (27, 6) feature over all but its last axis (its
        // running statistics take `batch.reshape(-1, batch.shape[-1])`) and counts its frames.
        let mut wrench_stats = FloatStats::new(WRENCH_DIM);
        // The index columns, which LeRobot's writer gives statistics too.
        let mut index_stats: Vec<(&str, FloatStats)> = INDEX_COLUMNS
            .iter()
            .map(|&c| (c, FloatStats::new(1)))
            .collect();
        let mut image_stats: Vec<ImageStats> = vec![ImageStats::default(); CAMERAS.len()];
        let mut ep_rows: Vec<EpisodeRow> = Vec::new();
        let (mut file_index, mut frames_total, mut file_bytes) = (0usize, 0usize, 0usize);
        let mut writer: Option<(PathBuf, ArrowWriter<File>)> = None;
        for &e in &staged {
            let path = self.staged_path(e);
            let (meta, batch) = read_staged(&path)?;
            let n = batch.num_rows();
            if n != meta.length {
                return Err(DataError::Dataset {
                    path: path.display().to_string(),
                    message: "frame count differs from its metadata".into(),
                });
            }
            let task_index = *tasks.entry(meta.task.clone()).or_insert_with(|| {
                task_order.push(meta.task.clone());
                task_order.len() - 1
            });
            // Statistics.
            let p = path.display().to_string();
            let state = columns::read_vectors(
                columns::column(&batch, keys::STATE, &p)?,
                self.spec.state_names.len(),
                &p,
                keys::STATE,
            )?;
            let action = columns::read_vectors(
                columns::column(&batch, keys::ACTION, &p)?,
                self.spec.action_names.len(),
                &p,
                keys::ACTION,
            )?;
            let wrench = columns::read_matrices(
                columns::column(&batch, keys::WRENCH, &p)?,
                WINDOW_LEN,
                WRENCH_DIM,
                &p,
                keys::WRENCH,
            )?;
            state_stats.add(&state);
            action_stats.add(&action);
            wrench_stats.add(&wrench);
            let timestamps = columns::read_f64(&batch, "timestamp", &p)?;
            let frame_index = columns::read_int(&batch, "frame_index", &p)?;
            for (name, st) in index_stats.iter_mut() {
                let v: Vec<f32> = match *name {
                    "timestamp" => timestamps.iter().map(|&t| t as f32).collect(),
                    "frame_index" => frame_index.iter().map(|&i| i as f32).collect(),
                    "episode_index" => vec![e as f32; n],
                    "index" => (frames_total..frames_total + n).map(|i| i as f32).collect(),
                    _ => vec![task_index as f32; n],
                };
                st.add(&v);
            }
            let mut png_bytes = 0;
            for (c, cam) in CAMERAS.iter().enumerate() {
                if self.spec.video {
                    // Copied, not moved: a finalize killed half-way runs again from staging.
                    let to = format::video_file(
                        &self.root,
                        cam,
                        e / format::CHUNKS_SIZE,
                        e % format::CHUNKS_SIZE,
                    );
                    let from = self.staged_video(e, cam);
                    let bytes = std::fs::read(&from).map_err(io(&from))?;
                    if let Some(dir) = to.parent() {
                        std::fs::create_dir_all(dir).map_err(io(dir))?;
                    }
                    atomic_write(&to, &bytes)?;
                } else {
                    for png in columns::read_images(columns::column(&batch, cam, &p)?, &p, cam)? {
                        png_bytes += png.len();
                    }
                }
                let hist = meta.images.get(c).ok_or_else(|| DataError::Dataset {
                    path: p.clone(),
                    message: format!("staged episode without the pixel histogram of {cam}"),
                })?;
                image_stats[c].merge(hist);
            }
            let ep_stats = [
                (keys::STATE, stats_of(&state, self.spec.state_names.len())),
                (
                    keys::ACTION,
                    stats_of(&action, self.spec.action_names.len()),
                ),
                (keys::WRENCH, (stats_of(&wrench, WRENCH_DIM).0, n)),
            ];
            // Roll over to a new data file past the size limit.
            if writer.is_some() && file_bytes + png_bytes > format::DATA_FILES_SIZE_MB << 20 {
                let (p, w) = writer.take().expect("checked");
                w.close().map_err(pq(&p))?;
                file_index += 1;
                file_bytes = 0;
            }
            if writer.is_none() {
                let p = format::data_file(
                    &self.root,
                    file_index / format::CHUNKS_SIZE,
                    file_index % format::CHUNKS_SIZE,
                );
                writer = Some((p.clone(), open_writer(&p, schema.clone())?));
            }
            file_bytes += png_bytes;
            let episode: ArrayRef = Arc::new(Int64Array::from_iter_values(std::iter::repeat_n(
                e as i64, n,
            )));
            let global: ArrayRef = Arc::new(Int64Array::from_iter_values(
                frames_total as i64..(frames_total + n) as i64,
            ));
            let task: ArrayRef = Arc::new(Int64Array::from_iter_values(std::iter::repeat_n(
                task_index as i64,
                n,
            )));
            let cols: Vec<ArrayRef> = schema
                .fields()
                .iter()
                .map(|f| match f.name().as_str() {
                    "episode_index" => Ok(episode.clone()),
                    "index" => Ok(global.clone()),
                    "task_index" => Ok(task.clone()),
                    name => columns::column(&batch, name, &p).cloned(),
                })
                .collect::<Result<_, _>>()?;
            let (wp, w) = writer.as_mut().expect("opened");
            let full =
                RecordBatch::try_new(schema.clone(), cols).map_err(|er| DataError::Parquet {
                    path: wp.display().to_string(),
                    message: er.to_string(),
                })?;
            w.write(&full).map_err(pq(wp))?;
            ep_rows.push(EpisodeRow {
                index: e,
                task: meta.task,
                length: n,
                file: file_index,
                from: frames_total,
                success: meta.success,
                failure: meta.failure,
                seed: meta.seed,
                stats: ep_stats,
            });
            frames_total += n;
        }
        if let Some((p, w)) = writer.take() {
            w.close().map_err(pq(&p))?;
        }
        write_episodes(
            &self.root,
            &ep_rows,
            self.spec.video.then_some(self.spec.fps),
        )?;
        write_tasks(&self.root, &task_order)?;
        let mut stats = serde_json::Map::new();
        for (c, s) in CAMERAS.iter().zip(&image_stats) {
            stats.insert(c.to_string(), s.to_json());
        }
        stats.insert(keys::STATE.into(), state_stats.to_json());
        stats.insert(
            keys::WRENCH.into(),
            wrench_stats.to_json_counted(frames_total),
        );
        for (name, st) in &index_stats {
            stats.insert(name.to_string(), st.to_json());
        }
        stats.insert(keys::ACTION.into(), action_stats.to_json());
        let stats_path = format::stats_file(&self.root);
        atomic_write(
            &stats_path,
            serde_json::to_string_pretty(&Value::Object(stats))
                .expect("json")
                .as_bytes(),
        )?;
        let info = json!({
            "codebase_version": format::CODEBASE_VERSION,
            "robot_type": format::ROBOT_TYPE,
            "total_episodes": ep_rows.len(),
            "total_frames": frames_total,
            "total_tasks": task_order.len(),
            "chunks_size": format::CHUNKS_SIZE,
            "data_files_size_in_mb": format::DATA_FILES_SIZE_MB,
            "video_files_size_in_mb": format::VIDEO_FILES_SIZE_MB,
            "fps": self.spec.fps,
            "splits": {"train": format!("0:{}", ep_rows.len())},
            "data_path": format::DATA_PATH,
            "video_path": if self.spec.video { json!(format::VIDEO_PATH) } else { Value::Null },
            "features": self.features_json(),
        });
        if let Some(sim) = &self.spec.simulator {
            let p = format::simulator_file(&self.root);
            atomic_write(
                &p,
                serde_json::to_string_pretty(sim).expect("json").as_bytes(),
            )?;
        }
        let info_path = format::info_file(&self.root);
        atomic_write(
            &info_path,
            serde_json::to_string_pretty(&info)
                .expect("json")
                .as_bytes(),
        )?;
        let staging = self.root.join(STAGING);
        std::fs::remove_dir_all(&staging).map_err(io(&staging))?;
        Ok(DatasetSummary {
            episodes: ep_rows.len(),
            frames: frames_total,
            data_files: file_index + 1,
        })
    }
}

/// Per-episode `[mean, std, min, max]` per dimension and the count.
type EpStats = (Vec<[f64; 4]>, usize);

/// The index columns of every frame, whose statistics `stats.json` carries as LeRobot's does.
const INDEX_COLUMNS: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

fn stats_of(values: &[f32], dim: usize) -> EpStats {
    let mut s = FloatStats::new(dim);
    s.add(values);
    (s.moments(), s.count())
}

struct EpisodeRow {
    index: usize,
    task: String,
    length: usize,
    file: usize,
    from: usize,
    success: bool,
    failure: Option<String>,
    seed: u64,
    stats: [(&'static str, EpStats); 3],
}

fn open_writer(path: &Path, schema: Arc<Schema>) -> Result<ArrowWriter<File>, DataError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    let f = File::create(path).map_err(io(path))?;
    ArrowWriter::try_new(f, schema, Some(props())).map_err(pq(path))
}

/// Writes record batches to a parquet file atomically.
pub(crate) fn write_parquet(
    path: &Path,
    schema: Arc<Schema>,
    batches: &[RecordBatch],
) -> Result<(), DataError> {
    let tmp = path.with_extension("parquet.tmp");
    let mut w = open_writer(&tmp, schema)?;
    for b in batches {
        w.write(b).map_err(pq(&tmp))?;
    }
    w.close().map_err(pq(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))
}

fn read_staged(path: &Path) -> Result<(StagedMeta, RecordBatch), DataError> {
    let (metadata, batches) = crate::reader::read_parquet(path)?;
    let meta_text = metadata
        .get(STAGED_META_KEY)
        .cloned()
        .ok_or_else(|| DataError::Dataset {
            path: path.display().to_string(),
            message: format!("staged episode without its `{STAGED_META_KEY}` metadata"),
        })?;
    let meta: StagedMeta = serde_json::from_str(&meta_text).map_err(|e| DataError::Json {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    let schema = batches
        .first()
        .map(|b| b.schema())
        .ok_or_else(|| DataError::Dataset {
            path: path.display().to_string(),
            message: "no rows".into(),
        })?;
    // Drop the staged file's own metadata so every data file shares one schema.
    let schema = Arc::new(Schema::new(schema.fields().clone()));
    let batch = arrow_select_concat(&schema, &batches, path)?;
    Ok((meta, batch))
}

fn arrow_select_concat(
    schema: &Arc<Schema>,
    batches: &[RecordBatch],
    path: &Path,
) -> Result<RecordBatch, DataError> {
    let err = |e: arrow_schema::ArrowError| DataError::Parquet {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    if batches.len() == 1 {
        return RecordBatch::try_new(schema.clone(), batches[0].columns().to_vec()).map_err(err);
    }
    let mut cols = Vec::new();
    for c in 0..schema.fields().len() {
        let parts: Vec<&dyn arrow_array::Array> =
            batches.iter().map(|b| b.column(c).as_ref()).collect();
        cols.push(arrow_select::concat::concat(&parts).map_err(err)?);
    }
    RecordBatch::try_new(schema.clone(), cols).map_err(err)
}

/// `video_fps`: a video dataset's frame rate (each episode's videos are file `episode_index` of
/// their camera, from 0 to its length in seconds).
fn write_episodes(
    root: &Path,
    rows: &[EpisodeRow],
    video_fps: Option<u32>,
) -> Result<(), DataError> {
    let mut fields = vec![
        Field::new("episode_index", DataType::Int64, true),
        Field::new("tasks", DataType::List(columns::item(DataType::Utf8)), true),
        Field::new("length", DataType::Int64, true),
        Field::new("data/chunk_index", DataType::Int64, true),
        Field::new("data/file_index", DataType::Int64, true),
        Field::new("dataset_from_index", DataType::Int64, true),
        Field::new("dataset_to_index", DataType::Int64, true),
        Field::new("meta/episodes/chunk_index", DataType::Int64, true),
        Field::new("meta/episodes/file_index", DataType::Int64, true),
        Field::new("success", DataType::Boolean, true),
        Field::new("failure", DataType::Utf8, true),
        Field::new("seed", DataType::UInt64, true),
    ];
    let i64s = |f: &dyn Fn(&EpisodeRow) -> i64| -> ArrayRef {
        Arc::new(Int64Array::from_iter_values(rows.iter().map(f)))
    };
    let tasks = ListArray::try_new(
        columns::item(DataType::Utf8),
        OffsetBuffer::from_lengths(std::iter::repeat_n(1, rows.len())),
        Arc::new(StringArray::from_iter_values(
            rows.iter().map(|r| r.task.as_str()),
        )),
        None,
    )
    .expect("one task per episode");
    let mut cols: Vec<ArrayRef> = vec![
        i64s(&|r| r.index as i64),
        Arc::new(tasks),
        i64s(&|r| r.length as i64),
        i64s(&|r| (r.file / format::CHUNKS_SIZE) as i64),
        i64s(&|r| (r.file % format::CHUNKS_SIZE) as i64),
        i64s(&|r| r.from as i64),
        i64s(&|r| (r.from + r.length) as i64),
        i64s(&|_| 0),
        i64s(&|_| 0),
        Arc::new(BooleanArray::from_iter(
            rows.iter().map(|r| Some(r.success)),
        )),
        Arc::new(StringArray::from_iter(
            rows.iter().map(|r| r.failure.as_deref()),
        )),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.seed))),
    ];
    // Where each episode's videos lie: file `episode_index` of its camera, from its start.
    if let Some(fps) = video_fps {
        let f64s = |f: &dyn Fn(&EpisodeRow) -> f64| -> ArrayRef {
            Arc::new(arrow_array::Float64Array::from_iter_values(
                rows.iter().map(f),
            ))
        };
        for cam in CAMERAS {
            for (name, col) in [
                (
                    "chunk_index",
                    i64s(&|r| (r.index / format::CHUNKS_SIZE) as i64),
                ),
                (
                    "file_index",
                    i64s(&|r| (r.index % format::CHUNKS_SIZE) as i64),
                ),
                ("from_timestamp", f64s(&|_| 0.0)),
                ("to_timestamp", f64s(&|r| r.length as f64 / f64::from(fps))),
            ] {
                let kind = col.data_type().clone();
                fields.push(Field::new(format!("videos/{cam}/{name}"), kind, true));
                cols.push(col);
            }
        }
    }
    // Flattened per-episode stats, `stats/{feature}/{stat}`.
    for (k, (feature, _)) in rows
        .first()
        .map(|r| r.stats.clone())
        .unwrap_or_default()
        .iter()
        .enumerate()
    {
        for (s, stat) in ["mean", "std", "min", "max"].iter().enumerate() {
            fields.push(Field::new(
                format!("stats/{feature}/{stat}"),
                DataType::List(columns::item(DataType::Float64)),
                true,
            ));
            let dims = rows[0].stats[k].1.0.len();
            let values: Vec<f64> = rows
                .iter()
                .flat_map(|r| r.stats[k].1.0.iter().map(move |m| m[s]))
                .collect();
            cols.push(Arc::new(
                ListArray::try_new(
                    columns::item(DataType::Float64),
                    OffsetBuffer::from_lengths(std::iter::repeat_n(dims, rows.len())),
                    Arc::new(arrow_array::Float64Array::from(values)),
                    None,
                )
                .expect("consistent"),
            ));
        }
        fields.push(Field::new(
            format!("stats/{feature}/count"),
            DataType::List(columns::item(DataType::Int64)),
            true,
        ));
        cols.push(Arc::new(
            ListArray::try_new(
                columns::item(DataType::Int64),
                OffsetBuffer::from_lengths(std::iter::repeat_n(1, rows.len())),
                Arc::new(Int64Array::from_iter_values(
                    rows.iter().map(|r| r.stats[k].1.1 as i64),
                )),
                None,
            )
            .expect("consistent"),
        ));
    }
    let schema = Arc::new(Schema::new(fields));
    let path = format::episodes_file(root, 0, 0);
    let batch = RecordBatch::try_new(schema.clone(), cols).map_err(|e| DataError::Parquet {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    write_parquet(&path, schema, &[batch])
}

/// `meta/tasks.parquet`: `task_index` with the task strings as the pandas index.
fn write_tasks(root: &Path, tasks: &[String]) -> Result<(), DataError> {
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "fact", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3"
    });
    let mut md = HashMap::new();
    md.insert("pandas".to_string(), pandas.to_string());
    let schema = Arc::new(Schema::new_with_metadata(
        vec![
            Field::new("task_index", DataType::Int64, true),
            Field::new("task", DataType::Utf8, true),
        ],
        md,
    ));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)),
        Arc::new(StringArray::from_iter_values(
            tasks.iter().map(String::as_str),
        )),
    ];
    let path = format::tasks_file(root);
    let batch = RecordBatch::try_new(schema.clone(), cols).map_err(|e| DataError::Parquet {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    write_parquet(&path, schema, &[batch])
}
