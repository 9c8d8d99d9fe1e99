use thiserror::Error;

/// Errors of the policy crate. Each names the file, field or value at fault.
#[derive(Debug, Error)]
pub enum PolicyError {
    /// A config field is invalid.
    #[error("config field {field}: {message}")]
    Config {
        /// Dotted field name.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// An observation does not fit the model.
    #[error("observation field {field}: {message}")]
    Observation {
        /// Which field.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// A checkpoint's metadata is missing or unreadable.
    #[error("{path}: checkpoint metadata {field}: {message}")]
    Checkpoint {
        /// The file.
        path: String,
        /// Which metadata entry.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// A name (force method, variant, schedule) that is not one of the known ones.
    #[error("unknown {kind} {name:?}: use {choices}")]
    UnknownName {
        /// What was being named.
        kind: &'static str,
        /// The name given.
        name: String,
        /// The names known.
        choices: &'static str,
    },
    /// Normalisation statistics that do not fit the policy or are not finite.
    #[error("{field} {message}")]
    Stats {
        /// Feature and field (`state.std`, `action.q01[3]`).
        field: String,
        /// What is wrong.
        message: String,
    },
    /// A noise schedule's name or parameters are invalid.
    #[error("{0}")]
    Schedule(String),
    /// Weights file trouble (names file and tensor).
    #[error(transparent)]
    Weights(#[from] fact_nn::NnError),
}
