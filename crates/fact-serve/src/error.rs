use thiserror::Error;

/// Errors of serving: each names the observation key, the limit or the peer involved.
#[derive(Debug, Error)]
pub enum ServeError {
    /// A request's observation is unusable.
    #[error("observation key {key:?}: {message}")]
    Request {
        /// The key (as configured for this deployment).
        key: String,
        /// What is wrong.
        message: String,
    },
    /// A message is not valid msgpack.
    #[error("malformed msgpack: {0}")]
    Msgpack(String),
    /// Something exceeded a limit.
    #[error("{what} of {size} bytes exceeds the limit of {limit} bytes")]
    Limit {
        /// What was too large.
        what: String,
        /// Its size.
        size: usize,
        /// The limit.
        limit: usize,
    },
    /// The peer broke the protocol (an unexpected frame, metadata or reply).
    #[error("protocol: {0}")]
    Protocol(String),
    /// The server answered with an error (its text frame).
    #[error("the policy server refused the request: {0}")]
    Server(String),
    /// A bad setting.
    #[error("config {field}: {message}")]
    Config {
        /// Which setting.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// The policy failed.
    #[cfg(feature = "server")]
    #[error(transparent)]
    Policy(#[from] fact_policy::PolicyError),
    /// The policy answered a non-finite action, which is never sent to a robot.
    #[error(
        "the policy produced a non-finite action (value {index} of the chunk is {value}); not sent"
    )]
    NonFinite {
        /// Its index in the row-major chunk.
        index: usize,
        /// The value.
        value: f32,
    },
    /// The robot, sensor or camera failed (runner).
    #[error("hardware: {0}")]
    Hardware(String),
    /// Network trouble.
    #[error("{context}: {source}")]
    Io {
        /// What was being done.
        context: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// Websocket trouble.
    #[error("{context}: {source}")]
    WebSocket {
        /// What was being done.
        context: String,
        /// The websocket error.
        source: Box<tungstenite::Error>,
    },
}

impl ServeError {
    /// An observation error under `key`.
    pub fn key(key: &str, message: impl std::fmt::Display) -> Self {
        ServeError::Request {
            key: key.to_string(),
            message: message.to_string(),
        }
    }

    /// A websocket error while doing `context`.
    pub fn ws(context: impl Into<String>, e: tungstenite::Error) -> Self {
        ServeError::WebSocket {
            context: context.into(),
            source: Box::new(e),
        }
    }

    /// An I/O error while doing `context`.
    pub fn io(context: impl Into<String>, e: std::io::Error) -> Self {
        ServeError::Io {
            context: context.into(),
            source: e,
        }
    }
}
