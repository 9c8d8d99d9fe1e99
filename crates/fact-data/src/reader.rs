//! Reading LeRobot v3.0 datasets that carry fact's features: `info.json` is checked first
//! (version, totals, every needed feature with its dtype and shape), then the data files are
//! loaded into memory column by column (images stay PNG-encoded until a sample needs them).

use std::fs::File;
use std::ops::Range;
use std::path::{Path, PathBuf};

use arrow_array::{
    Array, BooleanArray, LargeStringArray, RecordBatch, StringArray, StringViewArray, UInt64Array,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::Value;

use fact_core::{WINDOW_LEN, WRENCH_DIM, keys};

use crate::DataError;
use crate::columns;
use crate::error::{io, pq};
use crate::format::{self, CAMERAS, STAGING};

/// One episode's metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeInfo {
    /// Episode index.
    pub index: usize,
    /// Its frames, as global frame indices.
    pub frames: Range<usize>,
    /// The task string.
    pub task: String,
    /// Success, when the dataset records it.
    pub success: Option<bool>,
    /// Failure label, when recorded.
    pub failure: Option<String>,
    /// The simulator seed that produced the episode, when recorded (fact's `seed` column).
    pub seed: Option<u64>,
}

/// A loaded dataset.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    fps: f64,
    state_dim: usize,
    action_dim: usize,
    image_shape: [usize; 2],
    episodes: Vec<EpisodeInfo>,
    /// PNG bytes per camera, per frame.
    images: Vec<Vec<Vec<u8>>>,
    state: Vec<f32>,
    wrench: Vec<f32>,
    action: Vec<f32>,
    /// Episode position (into `episodes`) of each frame.
    frame_episode: Vec<usize>,
}

fn feature<'a>(info: &'a Value, path: &Path, key: &str) -> Result<&'a Value, DataError> {
    info["features"].get(key).ok_or_else(|| DataError::Feature {
        path: path.display().to_string(),
        feature: key.to_string(),
        message: "missing from `features`".into(),
    })
}

fn shape_of(f: &Value, path: &Path, key: &str, dtype: &[&str]) -> Result<Vec<usize>, DataError> {
    let bad = |m: String| DataError::Feature {
        path: path.display().to_string(),
        feature: key.to_string(),
        message: m,
    };
    let dt = f["dtype"]
        .as_str()
        .ok_or_else(|| bad("no `dtype`".into()))?;
    if dt == "video" {
        return Err(bad(
            "stored as video; fact reads image features (PNG in parquet) only".into(),
        ));
    }
    if !dtype.contains(&dt) {
        return Err(bad(format!(
            "dtype {dt:?}, expected {}",
            dtype.join(" or ")
        )));
    }
    f["shape"]
        .as_array()
        .ok_or_else(|| bad("no `shape`".into()))?
        .iter()
        .map(|v| {
            v.as_u64()
                .map(|u| u as usize)
                .ok_or_else(|| bad(format!("bad shape entry {v}")))
        })
        .collect()
}

impl Dataset {
    /// Opens and loads a dataset. Errors name the file and the feature.
    pub fn open(root: &Path) -> Result<Self, DataError> {
        let info_path = format::info_file(root);
        if !info_path.exists() {
            let message = if root.join(STAGING).exists() {
                "an unfinished collection (staged episodes, no meta/info.json): run `fact collect` again with the same arguments to finish it".to_string()
            } else {
                "not a LeRobot dataset: meta/info.json is missing".to_string()
            };
            return Err(DataError::Dataset {
                path: root.display().to_string(),
                message,
            });
        }
        let text = std::fs::read_to_string(&info_path).map_err(io(&info_path))?;
        let info: Value = serde_json::from_str(&text).map_err(|e| DataError::Json {
            path: info_path.display().to_string(),
            message: e.to_string(),
        })?;
        let jerr = |m: String| DataError::Json {
            path: info_path.display().to_string(),
            message: m,
        };
        let version = info["codebase_version"].as_str().unwrap_or("");
        if version != format::CODEBASE_VERSION {
            return Err(jerr(format!(
                "codebase_version {version:?}, expected {:?}",
                format::CODEBASE_VERSION
            )));
        }
        let total = |k: &str| {
            info[k]
                .as_u64()
                .map(|v| v as usize)
                .ok_or_else(|| jerr(format!("missing or non-integer `{k}`")))
        };
        let (total_episodes, total_frames) = (total("total_episodes")?, total("total_frames")?);
        let fps = info["fps"]
            .as_f64()
            .ok_or_else(|| jerr("missing `fps`".into()))?;
        let state = shape_of(
            feature(&info, &info_path, keys::STATE)?,
            &info_path,
            keys::STATE,
            &["float32", "float64"],
        )?;
        let action = shape_of(
            feature(&info, &info_path, keys::ACTION)?,
            &info_path,
            keys::ACTION,
            &["float32", "float64"],
        )?;
        let wrench = shape_of(
            feature(&info, &info_path, keys::WRENCH)?,
            &info_path,
            keys::WRENCH,
            &["float32", "float64"],
        )?;
        if wrench != format::WRENCH_SHAPE {
            return Err(DataError::Feature {
                path: info_path.display().to_string(),
                feature: keys::WRENCH.into(),
                message: format!("shape {wrench:?}, expected {:?}", format::WRENCH_SHAPE),
            });
        }
        let mut image_shape = [0, 0];
        for c in CAMERAS {
            let s = shape_of(feature(&info, &info_path, c)?, &info_path, c, &["image"])?;
            if s.len() != 3 || s[2] != 3 {
                return Err(DataError::Feature {
                    path: info_path.display().to_string(),
                    feature: c.into(),
                    message: format!("shape {s:?}, expected [height, width, 3]"),
                });
            }
            image_shape = [s[0], s[1]];
        }
        let (state_dim, action_dim) = (
            one_dim(&state, &info_path, keys::STATE)?,
            one_dim(&action, &info_path, keys::ACTION)?,
        );
        let tasks = read_tasks(&format::tasks_file(root))?;
        let mut ds = Dataset {
            root: root.to_path_buf(),
            fps,
            state_dim,
            action_dim,
            image_shape,
            episodes: Vec::new(),
            images: vec![Vec::new(); CAMERAS.len()],
            state: Vec::new(),
            wrench: Vec::new(),
            action: Vec::new(),
            frame_episode: Vec::new(),
        };
        let mut episode_of_frame: Vec<i64> = Vec::new();
        let mut task_of_frame: Vec<i64> = Vec::new();
        for path in parquet_files(&root.join("data"))? {
            for batch in read_batches(&path)? {
                let p = path.display().to_string();
                for (c, cam) in CAMERAS.iter().enumerate() {
                    ds.images[c].extend(columns::read_images(
                        columns::column(&batch, cam, &p)?,
                        &p,
                        cam,
                    )?);
                }
                let state = columns::read_vectors(
                    columns::column(&batch, keys::STATE, &p)?,
                    state_dim,
                    &p,
                    keys::STATE,
                )?;
                let action = columns::read_vectors(
                    columns::column(&batch, keys::ACTION, &p)?,
                    action_dim,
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
                // A NaN or infinity would train to an unloadable checkpoint.
                for (name, values, width) in [
                    (keys::STATE, &state, state_dim),
                    (keys::ACTION, &action, action_dim),
                    (keys::WRENCH, &wrench, WINDOW_LEN * WRENCH_DIM),
                ] {
                    if let Some(k) = values.iter().position(|v| !v.is_finite()) {
                        let row = k / width.max(1);
                        let at = |col: &str| {
                            columns::read_i64(&batch, col, &p)
                                .ok()
                                .and_then(|v| v.get(row).copied())
                                .map_or("?".to_string(), |v| v.to_string())
                        };
                        let message = format!(
                            "episode {} frame {} (row {row}): value {} is {}; every value must be finite",
                            at("episode_index"),
                            at("frame_index"),
                            k % width.max(1),
                            values[k]
                        );
                        return Err(DataError::Feature {
                            path: p,
                            feature: name.into(),
                            message,
                        });
                    }
                }
                ds.state.extend(state);
                ds.action.extend(action);
                ds.wrench.extend(wrench);
                let index = columns::read_i64(&batch, "index", &p)?;
                let start = episode_of_frame.len() as i64;
                if let Some(k) = index
                    .iter()
                    .enumerate()
                    .position(|(k, &v)| v != start + k as i64)
                {
                    return Err(DataError::Feature {
                        path: p,
                        feature: "index".into(),
                        message: format!(
                            "row {k} has index {}, expected {}",
                            index[k],
                            start + k as i64
                        ),
                    });
                }
                episode_of_frame.extend(columns::read_i64(&batch, "episode_index", &p)?);
                task_of_frame.extend(columns::read_i64(&batch, "task_index", &p)?);
            }
        }
        if episode_of_frame.len() != total_frames {
            return Err(jerr(format!(
                "total_frames is {total_frames} but the data files hold {}",
                episode_of_frame.len()
            )));
        }
        // Episodes are contiguous runs of episode_index.
        let labels: std::collections::BTreeMap<usize, EpisodeLabel> = read_episode_labels(root)?
            .into_iter()
            .map(|l| (l.index, l))
            .collect();
        let mut start = 0;
        for i in 1..=episode_of_frame.len() {
            if i == episode_of_frame.len() || episode_of_frame[i] != episode_of_frame[start] {
                let index = episode_of_frame[start] as usize;
                let t = task_of_frame[start] as usize;
                let task = tasks.get(t).cloned().ok_or_else(|| DataError::Feature {
                    path: format::tasks_file(root).display().to_string(),
                    feature: "task_index".into(),
                    message: format!("frame {start} uses task {t}, the table has {}", tasks.len()),
                })?;
                let label = labels.get(&index).cloned().unwrap_or_default();
                ds.frame_episode
                    .extend(std::iter::repeat_n(ds.episodes.len(), i - start));
                ds.episodes.push(EpisodeInfo {
                    index,
                    frames: start..i,
                    task,
                    success: label.success,
                    failure: label.failure,
                    seed: label.seed,
                });
                start = i;
            }
        }
        if ds.episodes.len() != total_episodes {
            return Err(jerr(format!(
                "total_episodes is {total_episodes} but the data holds {}",
                ds.episodes.len()
            )));
        }
        Ok(ds)
    }

    /// The simulator settings recorded with the dataset (`meta/simulator.json`), if any.
    pub fn simulator(&self) -> Result<Option<serde_json::Value>, DataError> {
        read_simulator(&self.root)
    }

    /// The dataset folder.
    pub fn root(&self) -> &Path {
        &self.root
    }
    /// Frames per second.
    pub fn fps(&self) -> f64 {
        self.fps
    }
    /// Frames in all.
    pub fn len(&self) -> usize {
        self.frame_episode.len()
    }
    /// Whether there are no frames.
    pub fn is_empty(&self) -> bool {
        self.frame_episode.is_empty()
    }
    /// The episodes.
    pub fn episodes(&self) -> &[EpisodeInfo] {
        &self.episodes
    }
    /// State dimension.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }
    /// Action dimension.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }
    /// Image height and width.
    pub fn image_shape(&self) -> [usize; 2] {
        self.image_shape
    }
    /// The episode (position in [`Dataset::episodes`]) of a frame.
    pub fn episode_of(&self, frame: usize) -> &EpisodeInfo {
        &self.episodes[self.frame_episode[frame]]
    }
    /// Position in [`Dataset::episodes`] of the episode a frame belongs to.
    pub fn episode_position(&self, frame: usize) -> usize {
        self.frame_episode[frame]
    }
    /// State of a frame.
    pub fn state(&self, frame: usize) -> &[f32] {
        &self.state[frame * self.state_dim..(frame + 1) * self.state_dim]
    }
    /// Action of a frame.
    pub fn action(&self, frame: usize) -> &[f32] {
        &self.action[frame * self.action_dim..(frame + 1) * self.action_dim]
    }
    /// F/T window of a frame, `(27, 6)`.
    pub fn wrench(&self, frame: usize) -> &[f32] {
        let n = WINDOW_LEN * WRENCH_DIM;
        &self.wrench[frame * n..(frame + 1) * n]
    }
    /// PNG bytes of camera `cam` at a frame.
    pub fn png(&self, cam: usize, frame: usize) -> &[u8] {
        &self.images[cam][frame]
    }
}

fn one_dim(shape: &[usize], path: &Path, key: &str) -> Result<usize, DataError> {
    match shape {
        [n] => Ok(*n),
        _ => Err(DataError::Feature {
            path: path.display().to_string(),
            feature: key.into(),
            message: format!("shape {shape:?}, expected one dimension"),
        }),
    }
}

/// The `.parquet` files under `dir` (chunk folders), sorted by path.
fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).map_err(io(&d))? {
            let p = e.map_err(io(&d))?.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "parquet") {
                out.push(p);
            }
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(DataError::Dataset {
            path: dir.display().to_string(),
            message: "no parquet data files".into(),
        });
    }
    Ok(out)
}

fn read_batches(path: &Path) -> Result<Vec<RecordBatch>, DataError> {
    read_parquet(path).map(|(_, batches)| batches)
}

/// A whole parquet file: its schema's key-value metadata and its record batches. The parquet
/// crate's decoders index by lengths read from the file and some panic on a corrupt one (a
/// dictionary index past the dictionary, measured in `mutated_parquet_files_never_panic`);
/// such a panic is caught here and becomes an error naming the file, so a damaged dataset is
/// refused and never aborts a training run or an inspection.
pub(crate) fn read_parquet(
    path: &Path,
) -> Result<(std::collections::HashMap<String, String>, Vec<RecordBatch>), DataError> {
    let f = File::open(path).map_err(io(path))?;
    let decode = || -> Result<_, DataError> {
        let builder = ParquetRecordBatchReaderBuilder::try_new(f).map_err(pq(path))?;
        let metadata = builder.schema().metadata().clone();
        let batches = builder
            .build()
            .map_err(pq(path))?
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| DataError::Parquet {
                path: path.display().to_string(),
                message: e.to_string(),
            })?;
        Ok((metadata, batches))
    };
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(decode)).unwrap_or_else(|_| {
        Err(DataError::Parquet {
            path: path.display().to_string(),
            message: "the file is corrupt: the parquet decoder failed on its contents".into(),
        })
    })
}

/// `meta/tasks.parquet`'s task strings by `task_index`, as LeRobot 0.4-0.6 and pandas write
/// them: in a `task` column, or as the pandas index (named in the file's `pandas` metadata, or
/// `__index_level_0__` when unnamed), as `string`, `large_string` or `string_view`.
fn read_tasks(path: &Path) -> Result<Vec<String>, DataError> {
    let p = path.display().to_string();
    let (metadata, batches) = read_parquet(path)?;
    let mut names = vec!["task".to_string()];
    if let Some(pandas) = metadata.get("pandas")
        && let Ok(v) = serde_json::from_str::<Value>(pandas)
        && let Some(index) = v.get("index_columns").and_then(Value::as_array)
    {
        names.extend(index.iter().filter_map(Value::as_str).map(str::to_string));
    }
    names.push("__index_level_0__".into());
    let mut out: Vec<(i64, String)> = Vec::new();
    for batch in batches {
        let idx = columns::read_i64(&batch, "task_index", &p)?;
        let Some((name, col)) = names
            .iter()
            .find_map(|n| batch.column_by_name(n).map(|c| (n, c)))
        else {
            return Err(DataError::Feature {
                path: p.clone(),
                feature: "task".into(),
                message: format!(
                    "no task strings: none of the columns {names:?} (found {:?})",
                    batch
                        .schema()
                        .fields()
                        .iter()
                        .map(|f| f.name().as_str())
                        .collect::<Vec<_>>()
                ),
            });
        };
        let strings: Vec<String> = if let Some(a) = col.as_any().downcast_ref::<StringArray>() {
            a.iter()
                .map(|v| v.unwrap_or_default().to_string())
                .collect()
        } else if let Some(a) = col.as_any().downcast_ref::<LargeStringArray>() {
            a.iter()
                .map(|v| v.unwrap_or_default().to_string())
                .collect()
        } else if let Some(a) = col.as_any().downcast_ref::<StringViewArray>() {
            a.iter()
                .map(|v| v.unwrap_or_default().to_string())
                .collect()
        } else {
            return Err(DataError::Feature {
                path: p.clone(),
                feature: name.clone(),
                message: format!("expected strings, found {}", col.data_type()),
            });
        };
        out.extend(idx.into_iter().zip(strings));
    }
    out.sort();
    Ok(out.into_iter().map(|(_, t)| t).collect())
}

/// What the episodes tables say of one episode beyond LeRobot's columns.
#[derive(Debug, Clone, Default)]
struct EpisodeLabel {
    index: usize,
    success: Option<bool>,
    failure: Option<String>,
    seed: Option<u64>,
}

/// Each episode's success, failure and seed from the episodes tables, where they carry them.
fn read_episode_labels(root: &Path) -> Result<Vec<EpisodeLabel>, DataError> {
    let dir = root.join(format::META).join("episodes");
    if !dir.exists() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for path in parquet_files(&dir)? {
        for batch in read_batches(&path)? {
            let p = path.display().to_string();
            let idx = columns::read_i64(&batch, "episode_index", &p)?;
            let success = batch
                .column_by_name("success")
                .and_then(|c| c.as_any().downcast_ref::<BooleanArray>().cloned());
            let failure = batch
                .column_by_name("failure")
                .and_then(|c| c.as_any().downcast_ref::<StringArray>().cloned());
            let seed = batch
                .column_by_name("seed")
                .and_then(|c| c.as_any().downcast_ref::<UInt64Array>().cloned());
            for (k, &e) in idx.iter().enumerate() {
                out.push(EpisodeLabel {
                    index: e as usize,
                    success: success
                        .as_ref()
                        .and_then(|a| (!a.is_null(k)).then(|| a.value(k))),
                    failure: failure
                        .as_ref()
                        .and_then(|a| (!a.is_null(k)).then(|| a.value(k).to_string())),
                    seed: seed
                        .as_ref()
                        .and_then(|a| (!a.is_null(k)).then(|| a.value(k))),
                });
            }
        }
    }
    Ok(out)
}

/// The simulator settings recorded with the dataset at `root` (`meta/simulator.json`), if
/// any, without opening the rest of the dataset.
pub fn read_simulator(root: &Path) -> Result<Option<serde_json::Value>, DataError> {
    let p = format::simulator_file(root);
    match std::fs::read_to_string(&p) {
        Ok(t) => serde_json::from_str(&t)
            .map(Some)
            .map_err(|e| DataError::Dataset {
                path: p.display().to_string(),
                message: e.to_string(),
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(io(&p)(e)),
    }
}
