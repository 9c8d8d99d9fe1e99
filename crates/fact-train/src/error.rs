use thiserror::Error;

/// Errors of training. Each names the file, field or step.
#[derive(Debug, Error)]
pub enum TrainError {
    /// A config problem (file and message naming the field).
    #[error("{path}: {message}")]
    Config {
        /// The config file.
        path: String,
        /// What is wrong, naming the field.
        message: String,
    },
    /// File trouble.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The loss became NaN or infinite; the last good checkpoint is kept.
    #[error(
        "loss became {loss} at step {step}; training stopped, the last good checkpoint ({checkpoint}) is kept"
    )]
    NonFinite {
        /// Step at which it happened.
        step: u64,
        /// The value.
        loss: f32,
        /// Where the last good checkpoint is (or "none written yet").
        checkpoint: String,
    },
    /// Resuming with a config that does not match the checkpoint's.
    #[error(
        "{path}: cannot resume: field {field} is {checkpoint} in the checkpoint but {given} in the config"
    )]
    ResumeMismatch {
        /// The checkpoint.
        path: String,
        /// Which field.
        field: String,
        /// The checkpoint's value.
        checkpoint: String,
        /// The given value.
        given: String,
    },
    /// Policy-level errors (config, checkpoint files).
    #[error(transparent)]
    Policy(#[from] fact_policy::PolicyError),
    /// Weights file trouble (names file and tensor).
    #[error(transparent)]
    Weights(#[from] fact_nn::NnError),
    /// Sample source errors.
    #[error(transparent)]
    Source(#[from] fact_core::CoreError),
}
