//! LeRobot v3.0 datasets for fact (the layout of LeRobot's `LeRobotDataset` v3.0,
//! https://github.com/huggingface/lerobot, and what its loaders 0.6.1 and `lerobot-dataset`
//! 0.4.4 were found to require): a resumable writer, a reader that checks every feature it needs,
//! statistics as LeRobot writes them, and the policy's [`fact_core::SampleSource`].
//!
//! Features: `observation.images.exterior` and `observation.images.wrist` (PNG in parquet as
//! `struct<bytes, path>`), `observation.state`, `observation.wrench` `[27, 6]` per frame (fact's
//! own force feature; LeRobot has none), `action`, plus the index columns. Episodes carry
//! `success`, `failure` and the simulator `seed`.

mod columns;
pub mod convert;
mod error;
pub mod features;
pub mod format;
mod image;
mod reader;
mod source;
pub mod stats;
pub mod video;
pub mod video_write;
mod writer;

pub use error::DataError;
pub use features::{FeatureMap, Mapping, WrenchLayout};
pub use image::{decode_png, encode_png};
pub use reader::{Dataset, EpisodeInfo, read_mapping, read_simulator};
pub use source::{LeRobotSource, history_frames};
pub use writer::{DatasetSpec, DatasetSummary, DatasetWriter, EpisodeRecord, Frame};

/// Writes a file atomically (fact-core's temp file + rename), naming the file on error.
pub(crate) fn atomic_write(path: &std::path::Path, bytes: &[u8]) -> Result<(), DataError> {
    fact_core::atomic_write(path, bytes).map_err(error::io(path))
}
