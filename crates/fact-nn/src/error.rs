use thiserror::Error;

/// Errors of the block layer: weights files and shapes, always naming the file and tensor.
#[derive(Debug, Error)]
pub enum NnError {
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// A safetensors file could not be parsed (truncated, corrupt).
    #[error("{path}: not a valid safetensors file ({message})")]
    Format {
        /// The file.
        path: String,
        /// What the parser said.
        message: String,
    },
    /// A tensor the model needs is missing from the file.
    #[error("{path}: tensor {name:?} is missing")]
    Missing {
        /// The file.
        path: String,
        /// The tensor name.
        name: String,
    },
    /// A tensor has another shape than the model's parameter.
    #[error("{path}: tensor {name:?} has shape {got:?}, the model expects {expected:?}")]
    Shape {
        /// The file.
        path: String,
        /// The tensor name.
        name: String,
        /// The model's shape.
        expected: Vec<usize>,
        /// The file's shape.
        got: Vec<usize>,
    },
    /// A tensor has a dtype other than f32.
    #[error("{path}: tensor {name:?} has dtype {dtype}, expected F32, BF16 or F16")]
    Dtype {
        /// The file.
        path: String,
        /// The tensor name.
        name: String,
        /// The file's dtype.
        dtype: String,
    },
    /// The file holds tensors the model has no parameter for.
    #[error("{path}: tensor {name:?} does not belong to this model (config and weights disagree)")]
    Unexpected {
        /// The file.
        path: String,
        /// The tensor name.
        name: String,
    },
    /// An unknown device name.
    #[error("unknown device {0:?}: use flex{1}")]
    Device(String, &'static str),
}
