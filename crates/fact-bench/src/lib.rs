//! fact's experiments end to end, as a library: the protocol runner
//! ([`protocol::run`]) with its cached, resumable stages, and the parts it is made of, each
//! usable on its own:
//!
//! - [`collect`]: scripted demonstrations into a LeRobot v3.0 dataset ([`collect::collect_into`]);
//! - [`dagger`]: a policy's rollouts labelled by the demonstrator ([`dagger::relabel_into`]);
//! - [`data`]: a video dataset against the same dataset stored as PNG ([`data::bench_data`]);
//! - [`localise`]: the objects' places of a recorded dataset, and the localisation probe that
//!   also pretrains a policy's image encoder ([`localise::probe_localise`]);
//! - [`train`]: training from a config with a progress bar ([`train::run_training`]);
//! - [`eval`]: closed-loop rollouts of a checkpoint into a summary ([`eval::run_eval`]);
//! - [`force_probe`]: how much a checkpoint's actions depend on the F/T stream
//!   ([`force_probe::probe_force`]);
//! - [`report`]: the paper's tables, CSV / JSON and figures of a protocol's folder
//!   ([`report::render`]);
//! - [`plot`]: the line, interval, stacked-bar and localisation plots they draw.
//!
//! The `fact` command (crate `fact-cli`) is argument handling and printing over these.

#![warn(missing_docs)]

/// Return early with [`BenchError::Invalid`] and a formatted message.
macro_rules! bail {
    ($($t:tt)*) => {
        return Err($crate::BenchError::Invalid(format!($($t)*)))
    };
}

pub mod collect;
pub mod dagger;
pub mod data;
mod error;
pub mod eval;
pub mod force_probe;
pub mod localise;
pub mod plot;
pub mod protocol;
pub mod report;
pub mod train;

pub use error::{BenchError, Context, Result};

/// The git commit this crate (and so the `fact` binary) was built from; empty when built
/// outside a git checkout.
pub const BUILD_COMMIT: &str = env!("FACT_BUILD_COMMIT");
