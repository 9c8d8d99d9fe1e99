//! Errors of the evaluation.

use std::path::Path;

/// What went wrong in an evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// Reading or writing a file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// A bad line in a rollout log.
    #[error("{path}, line {line}: {message}")]
    Log {
        /// The log file.
        path: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// Another live process is evaluating into the same log.
    #[error(
        "{path}: another evaluation (pid {pid}) is writing these rollouts; wait for it to end or stop it"
    )]
    Busy {
        /// The log.
        path: String,
        /// The other process.
        pid: u32,
    },
    /// A bad setting.
    #[error("config: {0}")]
    Config(String),
    /// The policy (or other actor) failed.
    #[error("policy: {0}")]
    Actor(String),
    /// The simulator failed.
    #[error(transparent)]
    Sim(#[from] fact_sim::SimError),
    /// One rollout failed to run (not: the task failed).
    #[error("rollout {index} (seed {seed}): {message}")]
    Rollout {
        /// Rollout index.
        index: usize,
        /// Its seed.
        seed: u64,
        /// The cause.
        message: String,
    },
}

impl EvalError {
    /// An I/O error on `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.display().to_string(),
            source,
        }
    }
}

impl From<fact_core::ActorError> for EvalError {
    fn from(e: fact_core::ActorError) -> Self {
        EvalError::Actor(e.0)
    }
}
