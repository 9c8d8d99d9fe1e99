/// Errors of the MuJoCo wrapper.
#[derive(Debug, thiserror::Error)]
pub enum MjError {
    /// The MJCF text did not parse or compile; carries MuJoCo's own message.
    #[error("MuJoCo could not load the model: {0}")]
    Load(String),
    /// The linked library is not the release the bindings were generated for.
    #[error("linked libmujoco reports version {linked}, but the bindings are for {expected}")]
    Version {
        /// Version number of the linked library (`mj_version()`).
        linked: i32,
        /// Version number the bindings were generated from.
        expected: i32,
    },
    /// A named object does not exist in the model.
    #[error("the model has no {kind} named {name:?}")]
    NoSuchName {
        /// Object kind (body, site, sensor, ...).
        kind: &'static str,
        /// The name looked up.
        name: String,
    },
    /// A buffer passed in has the wrong length.
    #[error("{what}: expected {expected} values, got {got}")]
    Length {
        /// What the buffer is.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// MuJoCo could not allocate data for the model.
    #[error("MuJoCo could not allocate mjData")]
    Alloc,
}
