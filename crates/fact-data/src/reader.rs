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
use crate::features::{
    Camera, FeatureMap, Mapping, WrenchLayout, default_cameras, resample_window,
};
use crate::format::{self, STAGING};

/// The window of a frame of a dataset without F/T.
static ZERO_WINDOW: [f32; WINDOW_LEN * WRENCH_DIM] = [0.0; WINDOW_LEN * WRENCH_DIM];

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
    /// The keys read and their shapes (the state and action widths and the fps among them).
    mapping: Mapping,
    episodes: Vec<EpisodeInfo>,
    /// PNG bytes per camera, per frame.
    images: Vec<Vec<Vec<u8>>>,
    state: Vec<f32>,
    /// One `(27, 6)` window per frame (empty without F/T).
    wrench: Vec<f32>,
    action: Vec<f32>,
    /// Episode position (into `episodes`) of each frame.
    frame_episode: Vec<usize>,
}

fn feature<'a>(info: &'a Value, path: &Path, key: &str) -> Result<&'a Value, DataError> {
    info["features"].get(key).ok_or_else(|| {
        let mut have: Vec<&str> = info["features"]
            .as_object()
            .map(|m| m.keys().map(String::as_str).collect())
            .unwrap_or_default();
        have.sort();
        DataError::Feature {
            path: path.display().to_string(),
            feature: key.to_string(),
            message: format!(
                "missing from `features` (the dataset has {}); a training config names the \
                 dataset's own keys in `[source.features]` (cameras, state, action, wrench)",
                have.join(", ")
            ),
        }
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
    /// Opens and loads a dataset with fact's own feature names. Errors name the file and the
    /// feature.
    pub fn open(root: &Path) -> Result<Self, DataError> {
        Self::open_with(root, &FeatureMap::default())
    }

    /// Opens and loads a dataset, reading the features `map` names.
    pub fn open_with(root: &Path, map: &FeatureMap) -> Result<Self, DataError> {
        Self::open_sized(root, map, None)
    }

    /// [`Dataset::open_with`], keeping every camera's frames at `image_size` x `image_size`
    /// (resized once as the policy would resize them, [`fact_core::Image::resized_with_pad`])
    /// when given: a 480 x 640 camera frame is some hundreds of kilobytes as PNG, a policy's
    /// 64 x 64 one a few, so a long video dataset fits in memory, and no sample is resized
    /// again every epoch. Cameras already at that size are kept as stored.
    pub fn open_sized(
        root: &Path,
        map: &FeatureMap,
        image_size: Option<usize>,
    ) -> Result<Self, DataError> {
        let (info, info_path) = read_info(root)?;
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
        let mapping = resolve(&info, &info_path, map, fps)?;
        let (state_dim, action_dim) = (mapping.state.1, mapping.action.1);
        let tasks = read_tasks(&format::tasks_file(root))?;
        let mut ds = Dataset {
            root: root.to_path_buf(),
            episodes: Vec::new(),
            images: vec![Vec::new(); mapping.cameras.len()],
            state: Vec::new(),
            wrench: Vec::new(),
            action: Vec::new(),
            frame_episode: Vec::new(),
            mapping,
        };
        let mut raw_wrench: Vec<f32> = Vec::new();
        let mut timestamps: Vec<f64> = Vec::new();
        let mut episode_of_frame: Vec<i64> = Vec::new();
        let mut task_of_frame: Vec<i64> = Vec::new();
        for path in parquet_files(&root.join("data"))? {
            for batch in read_batches(&path)? {
                let p = path.display().to_string();
                let m = &ds.mapping;
                if m.cameras.iter().any(|c| c.video) {
                    timestamps.extend(columns::read_f64(&batch, "timestamp", &p)?);
                }
                for (c, cam) in m.cameras.iter().enumerate().filter(|(_, c)| !c.video) {
                    ds.images[c].extend(columns::read_images(
                        columns::column(&batch, &cam.key, &p)?,
                        &p,
                        &cam.key,
                    )?);
                }
                let (state_key, action_key) = (m.state.0.as_str(), m.action.0.as_str());
                let state = columns::read_vectors(
                    columns::column(&batch, state_key, &p)?,
                    state_dim,
                    &p,
                    state_key,
                )?;
                let action = columns::read_vectors(
                    columns::column(&batch, action_key, &p)?,
                    action_dim,
                    &p,
                    action_key,
                )?;
                let (wrench_key, wrench) = match (&m.wrench, m.wrench_layout) {
                    (Some(k), WrenchLayout::Samples(n)) => {
                        let col = columns::column(&batch, k, &p)?;
                        let v = if m.wrench_rank == 1 {
                            columns::read_vectors(col, WRENCH_DIM, &p, k)?
                        } else {
                            columns::read_matrices(col, n, WRENCH_DIM, &p, k)?
                        };
                        (k.as_str(), v)
                    }
                    _ => ("", Vec::new()),
                };
                let wrench_width = match m.wrench_layout {
                    WrenchLayout::Samples(n) => n * WRENCH_DIM,
                    WrenchLayout::Absent => 1,
                };
                // A NaN or infinity would train to an unloadable checkpoint.
                for (name, values, width) in [
                    (state_key, &state, state_dim),
                    (action_key, &action, action_dim),
                    (wrench_key, &wrench, wrench_width),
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
                raw_wrench.extend(wrench);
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
        let videos: Vec<usize> = (0..ds.mapping.cameras.len())
            .filter(|&c| ds.mapping.cameras[c].video)
            .collect();
        if !videos.is_empty() {
            let cams: Vec<&Camera> = videos.iter().map(|&c| &ds.mapping.cameras[c]).collect();
            let frames = video_frames(root, &info, &cams, &ds.episodes, &timestamps, image_size)?;
            for (c, f) in videos.into_iter().zip(frames) {
                ds.images[c] = f;
            }
        }
        if let Some(s) = image_size {
            for c in 0..ds.mapping.cameras.len() {
                let cam = &ds.mapping.cameras[c];
                if !cam.video && cam.shape != [s, s] {
                    let what = format!("{} {}", root.display(), cam.key);
                    ds.images[c] = resized_pngs(std::mem::take(&mut ds.images[c]), s, &what)?;
                }
            }
        }
        ds.wrench = match ds.mapping.wrench_layout {
            WrenchLayout::Samples(WINDOW_LEN) | WrenchLayout::Absent => raw_wrench,
            WrenchLayout::Samples(k) => windows(&raw_wrench, k, &ds.episodes),
        };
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
        self.mapping.fps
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
        self.mapping.state.1
    }
    /// Action dimension.
    pub fn action_dim(&self) -> usize {
        self.mapping.action.1
    }
    /// The features read, with their shapes.
    pub fn mapping(&self) -> &Mapping {
        &self.mapping
    }
    /// Cameras.
    pub fn cameras(&self) -> usize {
        self.mapping.cameras.len()
    }
    /// Whether the dataset has F/T (without, every window reads zero).
    pub fn has_wrench(&self) -> bool {
        self.mapping.wrench_layout.present()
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
        let n = self.state_dim();
        &self.state[frame * n..(frame + 1) * n]
    }
    /// Action of a frame.
    pub fn action(&self, frame: usize) -> &[f32] {
        let n = self.action_dim();
        &self.action[frame * n..(frame + 1) * n]
    }
    /// F/T window of a frame, `(27, 6)` (zeros in a dataset without F/T).
    pub fn wrench(&self, frame: usize) -> &[f32] {
        let n = WINDOW_LEN * WRENCH_DIM;
        if self.wrench.is_empty() {
            return &ZERO_WINDOW;
        }
        &self.wrench[frame * n..(frame + 1) * n]
    }
    /// PNG bytes of camera `cam` at a frame.
    pub fn png(&self, cam: usize, frame: usize) -> &[u8] {
        &self.images[cam][frame]
    }
}

/// Every frame's `k` F/T samples as a window of 27 ([`resample_window`]), each episode's first
/// frame starting from its own first sample.
fn windows(raw: &[f32], k: usize, episodes: &[EpisodeInfo]) -> Vec<f32> {
    let (per, n) = (k * WRENCH_DIM, WINDOW_LEN * WRENCH_DIM);
    let mut out = vec![0.0; raw.len() / per * n];
    for ep in episodes {
        for f in ep.frames.clone() {
            let prev = if f == ep.frames.start {
                &raw[f * per..f * per + WRENCH_DIM]
            } else {
                &raw[f * per - WRENCH_DIM..f * per]
            };
            resample_window(
                prev,
                &raw[f * per..(f + 1) * per],
                &mut out[f * n..(f + 1) * n],
            );
        }
    }
    out
}

/// LeRobot's default `tolerance_s`: how far a frame's timestamp may be from the decoded video
/// frame that stands for it.
pub const VIDEO_TOLERANCE_S: f64 = 1e-4;

/// Where an episode's frames of one camera are: the video file and the time in it of the
/// episode's first frame (`videos/KEY/chunk_index`, `file_index`, `from_timestamp` in
/// `meta/episodes`).
#[derive(Debug, Clone, PartialEq)]
struct VideoSpan {
    file: PathBuf,
    from: f64,
}

/// Every frame of each camera of `cams` (stored as video) as PNG bytes, in frame order: each
/// video file decoded once, each frame the decoded frame at the episode's `from_timestamp`
/// plus the frame's `timestamp`, within [`VIDEO_TOLERANCE_S`], as LeRobot's loader picks it.
/// The (camera, file) pairs are decoded in parallel, one per core; frames are kept at
/// `size` x `size` when given.
fn video_frames(
    root: &Path,
    info: &Value,
    cams: &[&Camera],
    episodes: &[EpisodeInfo],
    timestamps: &[f64],
    size: Option<usize>,
) -> Result<Vec<Vec<Vec<u8>>>, DataError> {
    // One job per (camera, file): the queries (time in the file, frame) it answers.
    let mut jobs: Vec<DecodeJob> = Vec::new();
    for (c, cam) in cams.iter().enumerate() {
        let spans = read_video_spans(root, info, &cam.key)?;
        let mut by_file: std::collections::BTreeMap<PathBuf, Vec<(f64, usize)>> =
            Default::default();
        for ep in episodes {
            let span = spans.get(&ep.index).ok_or_else(|| DataError::Feature {
                path: root
                    .join(format::META)
                    .join("episodes")
                    .display()
                    .to_string(),
                feature: format!("videos/{}/from_timestamp", cam.key),
                message: format!("episode {} has no video location", ep.index),
            })?;
            let q = by_file.entry(span.file.clone()).or_default();
            q.extend(ep.frames.clone().map(|f| (span.from + timestamps[f], f)));
        }
        jobs.extend(by_file.into_iter().map(|(file, queries)| DecodeJob {
            cam: c,
            file,
            queries,
        }));
    }
    let results = fact_core::work::par_map(
        &jobs,
        |job| {
            decode_queries(
                cams[job.cam],
                &job.file,
                job.queries.clone(),
                episodes,
                size,
            )
        },
        |message| DataError::Image {
            what: "video decoding threads".into(),
            message,
        },
    )?;
    let mut out: Vec<Vec<Vec<u8>>> = vec![vec![Vec::new(); timestamps.len()]; cams.len()];
    for (job, r) in jobs.iter().zip(results) {
        for (f, png) in r {
            out[job.cam][f] = png;
        }
    }
    Ok(out)
}

/// One video file of one camera to decode: the (time in the file, frame) queries it answers.
struct DecodeJob {
    cam: usize,
    file: PathBuf,
    queries: Vec<(f64, usize)>,
}

/// Frames (by index) and their PNG bytes.
type FramePngs = Vec<(usize, Vec<u8>)>;

/// One video file of camera `cam` decoded, answering `queries` (time in the file, frame) with
/// the frame's PNG bytes (the frame resized to `size` x `size` when given); a query with no decoded frame within tolerance is refused, naming the
/// file, the episode, the frame, the time and the nearest frame.
fn decode_queries(
    cam: &Camera,
    file: &Path,
    mut queries: Vec<(f64, usize)>,
    episodes: &[EpisodeInfo],
    size: Option<usize>,
) -> Result<FramePngs, DataError> {
    queries.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut found = vec![false; queries.len()];
    let mut decoded: Vec<f64> = Vec::new();
    let mut out: FramePngs = Vec::with_capacity(queries.len());
    crate::video::decode_mp4(file, |frame| {
        decoded.push(frame.time);
        let lo = queries.partition_point(|q| q.0 <= frame.time - VIDEO_TOLERANCE_S);
        let mut png: Option<Vec<u8>> = None;
        for k in lo..queries.len() {
            let (t, f) = queries[k];
            if t >= frame.time + VIDEO_TOLERANCE_S {
                break;
            }
            if [frame.image.height, frame.image.width] != cam.shape {
                return Err(DataError::Feature {
                    path: file.display().to_string(),
                    feature: cam.key.clone(),
                    message: format!(
                        "frames are {} x {}, info.json says {:?}",
                        frame.image.height, frame.image.width, cam.shape
                    ),
                });
            }
            if png.is_none() {
                png = Some(match size {
                    Some(s) if [s, s] != cam.shape => {
                        crate::encode_png(&frame.image.resized_with_pad(s))?
                    }
                    _ => crate::encode_png(&frame.image)?,
                });
            }
            out.push((f, png.clone().unwrap_or_default()));
            found[k] = true;
        }
        Ok(())
    })?;
    if let Some(k) = found.iter().position(|&x| !x) {
        let (t, f) = queries[k];
        let nearest = decoded
            .iter()
            .min_by(|a, b| (*a - t).abs().total_cmp(&(*b - t).abs()))
            .copied();
        let ep = episodes
            .iter()
            .find(|e| e.frames.contains(&f))
            .map_or(0, |e| e.index);
        return Err(DataError::Feature {
            path: file.display().to_string(),
            feature: cam.key.clone(),
            message: format!(
                "episode {ep}, frame {f}: no video frame within {VIDEO_TOLERANCE_S} s of t = {t:.5} s \
                 (the nearest of the file's {} frames is at {})",
                decoded.len(),
                nearest.map_or("none".to_string(), |n| format!("{n:.5} s"))
            ),
        });
    }
    Ok(out)
}

/// PNG frames resized to `size` x `size` ([`fact_core::Image::resized_with_pad`]), on one
/// thread per core; `what` names the camera in errors.
fn resized_pngs(pngs: Vec<Vec<u8>>, size: usize, what: &str) -> Result<Vec<Vec<u8>>, DataError> {
    let frames: Vec<(usize, Vec<u8>)> = pngs.into_iter().enumerate().collect();
    fact_core::work::par_map(
        &frames,
        |(i, png)| {
            let img = crate::decode_png(png, &format!("{what} frame {i}"))?;
            crate::encode_png(&img.resized_with_pad(size))
        },
        |message| DataError::Image {
            what: format!("{what} resizing threads"),
            message,
        },
    )
}

/// The video file and start time of every episode of camera `key`.
fn read_video_spans(
    root: &Path,
    info: &Value,
    key: &str,
) -> Result<std::collections::BTreeMap<usize, VideoSpan>, DataError> {
    let info_path = format::info_file(root);
    let template = info["video_path"].as_str().ok_or_else(|| DataError::Json {
        path: info_path.display().to_string(),
        message: format!("`{key}` is a video feature but `video_path` is missing"),
    })?;
    let dir = root.join(format::META).join("episodes");
    let mut out = std::collections::BTreeMap::new();
    for path in parquet_files(&dir)? {
        for batch in read_batches(&path)? {
            let p = path.display().to_string();
            let idx = columns::read_int(&batch, "episode_index", &p)?;
            let chunk = columns::read_int(&batch, &format!("videos/{key}/chunk_index"), &p)?;
            let file = columns::read_int(&batch, &format!("videos/{key}/file_index"), &p)?;
            let from = columns::read_f64(&batch, &format!("videos/{key}/from_timestamp"), &p)?;
            for k in 0..idx.len() {
                let rel = fill_template(template, key, chunk[k], file[k]).map_err(|m| {
                    DataError::Json {
                        path: info_path.display().to_string(),
                        message: format!("video_path {template:?}: {m}"),
                    }
                })?;
                out.insert(
                    idx[k] as usize,
                    VideoSpan {
                        file: root.join(rel),
                        from: from[k],
                    },
                );
            }
        }
    }
    Ok(out)
}

/// LeRobot's `video_path` template (a Python format string such as
/// `videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4`) filled in.
fn fill_template(template: &str, key: &str, chunk: i64, file: i64) -> Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| "an unclosed `{`".to_string())?
            + open;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = match name {
            "video_key" => key.to_string(),
            "chunk_index" => chunk.to_string(),
            "file_index" => file.to_string(),
            other => return Err(format!("unknown field `{other}`")),
        };
        let width = match spec.strip_suffix('d') {
            Some(w) if !w.is_empty() => w
                .trim_start_matches('0')
                .parse::<usize>()
                .map_err(|_| format!("format `{spec}`"))?,
            _ if spec.is_empty() => 0,
            _ => return Err(format!("format `{spec}`")),
        };
        out.push_str(&format!("{value:0>width$}"));
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// Resolves `map` against `info.json`: every named feature must exist with a usable dtype and
/// shape.
fn resolve(info: &Value, path: &Path, map: &FeatureMap, fps: f64) -> Result<Mapping, DataError> {
    let bad = |key: &str, message: String| DataError::Feature {
        path: path.display().to_string(),
        feature: key.into(),
        message,
    };
    let features = info["features"]
        .as_object()
        .ok_or_else(|| bad("features", "missing or not an object".into()))?;
    let mut visual: Vec<String> = features
        .iter()
        .filter(|(_, f)| matches!(f["dtype"].as_str(), Some("image" | "video")))
        .map(|(k, _)| k.clone())
        .collect();
    visual.sort();
    let names = if map.cameras.is_empty() {
        default_cameras(&visual)
    } else {
        map.cameras.clone()
    };
    if names.is_empty() {
        return Err(bad(
            "cameras",
            "the dataset has no image or video features, and a policy needs at least one camera"
                .into(),
        ));
    }
    let mut cameras = Vec::new();
    for c in &names {
        let f = feature(info, path, c)?;
        let s = shape_of(f, path, c, &["image", "video"])?;
        if s.len() != 3 || s[2] != 3 || s[0] == 0 || s[1] == 0 {
            return Err(bad(c, format!("shape {s:?}, expected [height, width, 3]")));
        }
        cameras.push(Camera {
            key: c.clone(),
            shape: [s[0], s[1]],
            video: f["dtype"] == "video",
        });
    }
    let vector = |key: &str| -> Result<(String, usize), DataError> {
        let s = shape_of(
            feature(info, path, key)?,
            path,
            key,
            &["float32", "float64"],
        )?;
        Ok((key.to_string(), one_dim(&s, path, key)?))
    };
    let (state, action) = (vector(&map.state)?, vector(&map.action)?);
    let wrench = match &map.wrench {
        Some(k) => Some(k.clone()),
        None => features
            .contains_key(keys::WRENCH)
            .then(|| keys::WRENCH.to_string()),
    };
    let (wrench_layout, wrench_rank) = match &wrench {
        None => (WrenchLayout::Absent, 0),
        Some(k) => {
            let s = shape_of(feature(info, path, k)?, path, k, &["float32", "float64"])?;
            match s.as_slice() {
                [WRENCH_DIM] => (WrenchLayout::Samples(1), 1),
                [n, WRENCH_DIM] if *n > 0 => (WrenchLayout::Samples(*n), 2),
                _ => {
                    return Err(bad(
                        k,
                        format!(
                            "shape {s:?}: F/T must be ({WRENCH_DIM},) per frame or (k, {WRENCH_DIM}) \
                             samples per frame (fx fy fz tx ty tz)"
                        ),
                    ));
                }
            }
        }
    };
    Ok(Mapping {
        cameras,
        state,
        action,
        wrench,
        wrench_layout,
        wrench_rank,
        fps,
    })
}

/// `meta/info.json` of the dataset at `root`, and its path.
fn read_info(root: &Path) -> Result<(Value, PathBuf), DataError> {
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
    Ok((info, info_path))
}

/// The features `map` names in the dataset at `root`, resolved against its `meta/info.json`
/// alone (the data files are not read).
pub fn read_mapping(root: &Path, map: &FeatureMap) -> Result<Mapping, DataError> {
    let (info, info_path) = read_info(root)?;
    let fps = info["fps"].as_f64().ok_or_else(|| DataError::Json {
        path: info_path.display().to_string(),
        message: "missing `fps`".into(),
    })?;
    resolve(&info, &info_path, map, fps)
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
pub(crate) fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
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

pub(crate) fn read_batches(path: &Path) -> Result<Vec<RecordBatch>, DataError> {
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

#[cfg(test)]
mod tests {
    use super::fill_template;

    #[test]
    fn video_path_templates_fill_as_python_formats_them() {
        let t = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
        assert_eq!(
            fill_template(t, "observation.images.top", 0, 12).unwrap(),
            "videos/observation.images.top/chunk-000/file-012.mp4"
        );
        assert_eq!(
            fill_template("v/{file_index}.mp4", "k", 1, 7).unwrap(),
            "v/7.mp4"
        );
        assert!(
            fill_template("v/{episode}.mp4", "k", 0, 0)
                .unwrap_err()
                .contains("episode")
        );
        assert!(fill_template("v/{file_index:3x}.mp4", "k", 0, 0).is_err());
        assert!(fill_template("v/{file_index", "k", 0, 0).is_err());
    }
}
