//! Training for fact: AdamW with warm-up + cosine and clipping, optional weight EMA, metrics,
//! the paper's training-starvation diagnostic (loss and gradient share per tau bin), and
//! checkpoints from which a killed run resumes bit for bit.

pub mod config;
mod error;
pub mod optim;
pub mod synthetic;
pub mod trainer;

pub use config::{OptimConfig, SourceConfig, TrainConfig};
pub use error::TrainError;
pub use synthetic::{SyntheticConfig, SyntheticSource};
pub use trainer::{StepReport, Trainer, read_metrics};

use std::sync::Arc;

use fact_core::SampleSource;

/// Build the sample source a config names, shaped for its policy.
pub fn build_source(config: &TrainConfig) -> Result<Arc<dyn SampleSource>, TrainError> {
    let policy = config.policy_config()?;
    Ok(match &config.source {
        SourceConfig::Synthetic(s) => Arc::new(SyntheticSource::new(s.clone(), &policy)),
    })
}
