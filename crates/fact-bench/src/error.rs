//! The crate's error: what went wrong, naming the file, field or value, with the stage or file
//! it happened in as context.

use thiserror::Error;

/// Errors of the experiments. Each message names what is wrong and where; `Context` says
/// which stage or file it happened in, outermost first when printed.
#[derive(Debug, Error)]
pub enum BenchError {
    /// Bad input (a protocol field, a flag's value, a dataset without what a stage needs) or a
    /// state that stops the run; the message names the file, field and value.
    #[error("{0}")]
    Invalid(String),
    /// File trouble; the context names the file.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// JSON that could not be read or written; the context names the file.
    #[error("{0}")]
    Json(#[from] serde_json::Error),
    /// TOML that could not be read; the context names the file.
    #[error("{0}")]
    Toml(#[from] toml::de::Error),
    /// A plot could not be drawn (what the drawing backend said); the context names the file.
    #[error("drawing: {0}")]
    Plot(String),
    /// Simulator errors.
    #[error(transparent)]
    Sim(#[from] fact_sim::SimError),
    /// Dataset errors.
    #[error(transparent)]
    Data(#[from] fact_data::DataError),
    /// Evaluation errors.
    #[error(transparent)]
    Eval(#[from] fact_eval::EvalError),
    /// Training errors.
    #[error(transparent)]
    Train(#[from] fact_train::TrainError),
    /// Policy errors (configs, checkpoints).
    #[error(transparent)]
    Policy(#[from] fact_policy::PolicyError),
    /// Tensor-library errors.
    #[error(transparent)]
    Nn(#[from] fact_nn::NnError),
    /// Shared-type errors (atomic writes, task names).
    #[error(transparent)]
    Core(#[from] fact_core::CoreError),
    /// An error with where it happened.
    #[error("{context}: {cause}")]
    Context {
        /// The stage, file or item.
        context: String,
        /// What went wrong there.
        cause: Box<BenchError>,
    },
}

/// Results of this crate.
pub type Result<T, E = BenchError> = std::result::Result<T, E>;

/// Says where an error happened (`context`), or turns a missing value into an error that says
/// what was missing.
pub trait Context<T> {
    /// The error, with `context` before it.
    fn context(self, context: impl std::fmt::Display) -> Result<T>;
    /// The error, with `f()` before it (computed only on error).
    fn with_context<D: std::fmt::Display>(self, f: impl FnOnce() -> D) -> Result<T>;
}

impl<T, E: Into<BenchError>> Context<T> for std::result::Result<T, E> {
    fn context(self, context: impl std::fmt::Display) -> Result<T> {
        self.map_err(|e| BenchError::Context {
            context: context.to_string(),
            cause: Box::new(e.into()),
        })
    }

    fn with_context<D: std::fmt::Display>(self, f: impl FnOnce() -> D) -> Result<T> {
        self.map_err(|e| BenchError::Context {
            context: f().to_string(),
            cause: Box::new(e.into()),
        })
    }
}

impl<T> Context<T> for Option<T> {
    fn context(self, context: impl std::fmt::Display) -> Result<T> {
        self.ok_or_else(|| BenchError::Invalid(context.to_string()))
    }

    fn with_context<D: std::fmt::Display>(self, f: impl FnOnce() -> D) -> Result<T> {
        self.ok_or_else(|| BenchError::Invalid(f().to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn context_reads_outermost_first_and_a_missing_value_says_what_is_missing() {
        let inner: Result<()> = Err(BenchError::Invalid("field x is -1".into()));
        let e = inner
            .context("protocol p.toml")
            .context("[base]")
            .unwrap_err();
        assert_eq!(e.to_string(), "[base]: protocol p.toml: field x is -1");
        let io: std::result::Result<(), std::io::Error> =
            Err(std::io::Error::new(std::io::ErrorKind::NotFound, "gone"));
        let e = io.with_context(|| format!("reading {}", "a/b.json"));
        assert_eq!(e.unwrap_err().to_string(), "reading a/b.json: gone");
        let none: Option<u8> = None;
        assert_eq!(
            none.with_context(|| format!("no {}", "env"))
                .unwrap_err()
                .to_string(),
            "no env"
        );
    }
}
