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
    /// The loss, the gradient or a trained value became NaN or infinite; nothing non-finite
    /// is written, the last good checkpoint is kept.
    #[error(
        "{what} at step {step}; training stopped, the last good checkpoint ({checkpoint}) is kept"
    )]
    NonFinite {
        /// Step at which it happened.
        step: u64,
        /// What became non-finite, with its value: "loss became NaN",
        /// "parameter expert.layers.0.q.weight became inf".
        what: String,
        /// Where the last good checkpoint is (or "none written yet").
        checkpoint: String,
    },
    /// A new run asked for in a folder that holds another run's checkpoint.
    #[error(
        "{path} holds the checkpoint of an earlier run (step {step}): continue it with --resume, or replace it with --overwrite"
    )]
    Exists {
        /// The checkpoint.
        path: String,
        /// Its step ("?" when its state cannot be read).
        step: String,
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
