use thiserror::Error;

/// Errors of the shared types: shape mismatches named by field.
#[derive(Debug, Error)]
pub enum CoreError {
    /// A buffer had the wrong length for its declared shape.
    #[error("{field}: expected {expected} values for shape {shape:?}, got {got}")]
    Shape {
        /// Which field.
        field: String,
        /// Declared shape.
        shape: Vec<usize>,
        /// Expected element count.
        expected: usize,
        /// Actual element count.
        got: usize,
    },
    /// A sample source could not produce a sample.
    #[error("{source_name}: {message}")]
    Source {
        /// Which source (file or description).
        source_name: String,
        /// What went wrong.
        message: String,
    },
    /// An unknown task name.
    #[error("unknown task {0:?}; known tasks: plug, usb, button, erase, key")]
    UnknownTask(String),
    /// An unknown action frame name.
    #[error("control.action_frame: unknown action frame {0:?}; known: measured, reference")]
    UnknownActionFrame(String),
}
