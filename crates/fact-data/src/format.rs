//! The LeRobotDataset v3.0 layout (huggingface/lerobot `src/lerobot/datasets/`) and fact's
//! features, in one place.

use std::path::{Path, PathBuf};

use fact_core::{WINDOW_LEN, WRENCH_DIM, keys};

/// `codebase_version` in `meta/info.json`.
pub const CODEBASE_VERSION: &str = "v3.0";
/// Files per chunk folder.
pub const CHUNKS_SIZE: usize = 1000;
/// Data files roll over at about this size (MB).
pub const DATA_FILES_SIZE_MB: usize = 100;
/// Video files roll over at this size (MB); fact writes one video file per episode and camera.
pub const VIDEO_FILES_SIZE_MB: usize = 200;
/// The video file path template.
pub const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
/// The data file path template.
pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// The robot.
pub const ROBOT_TYPE: &str = "franka_fr3";
/// Metadata folder.
pub const META: &str = "meta";
/// Folder of episodes written but not yet gathered into the dataset (resumable collection).
pub const STAGING: &str = ".staging";

/// `data/chunk-XXX/file-YYY.parquet`.
pub fn data_file(root: &Path, chunk: usize, file: usize) -> PathBuf {
    root.join(format!("data/chunk-{chunk:03}/file-{file:03}.parquet"))
}

/// `videos/KEY/chunk-XXX/file-YYY.mp4`.
pub fn video_file(root: &Path, key: &str, chunk: usize, file: usize) -> PathBuf {
    root.join(format!("videos/{key}/chunk-{chunk:03}/file-{file:03}.mp4"))
}

/// `meta/episodes/chunk-XXX/file-YYY.parquet`.
pub fn episodes_file(root: &Path, chunk: usize, file: usize) -> PathBuf {
    root.join(format!(
        "meta/episodes/chunk-{chunk:03}/file-{file:03}.parquet"
    ))
}

/// `meta/simulator.json`: fact's record of the simulator settings (not part of LeRobot's
/// format; LeRobot ignores it).
pub fn simulator_file(root: &Path) -> PathBuf {
    root.join(META).join("simulator.json")
}

/// `meta/info.json`.
pub fn info_file(root: &Path) -> PathBuf {
    root.join(META).join("info.json")
}

/// `meta/stats.json`.
pub fn stats_file(root: &Path) -> PathBuf {
    root.join(META).join("stats.json")
}

/// `meta/tasks.parquet`.
pub fn tasks_file(root: &Path) -> PathBuf {
    root.join(META).join("tasks.parquet")
}

/// The camera features, exterior then wrist (the policy's camera order).
pub const CAMERAS: [&str; 2] = [keys::IMAGE_EXTERIOR, keys::IMAGE_WRIST];

/// Names of the F/T components, the last axis of `observation.wrench`.
pub const WRENCH_NAMES: [&str; WRENCH_DIM] = ["fx", "fy", "fz", "tx", "ty", "tz"];

/// Shape of `observation.wrench` per frame.
pub const WRENCH_SHAPE: [usize; 2] = [WINDOW_LEN, WRENCH_DIM];

/// The columns every LeRobot dataset carries besides its own features.
pub const INDEX_COLUMNS: [&str; 4] = ["frame_index", "episode_index", "index", "task_index"];
