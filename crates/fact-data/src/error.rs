/// Errors of the dataset layer; each names the file and, where it applies, the feature.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// A parquet file could not be read or written.
    #[error("{path}: parquet: {message}")]
    Parquet {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// A JSON metadata file is malformed.
    #[error("{path}: {message}")]
    Json {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// A feature is missing, of the wrong type or of the wrong shape.
    #[error("{path}: feature `{feature}`: {message}")]
    Feature {
        /// The file.
        path: String,
        /// The feature key.
        feature: String,
        /// What is wrong.
        message: String,
    },
    /// The dataset is not (yet) a complete LeRobot v3.0 dataset.
    #[error("{path}: {message}")]
    Dataset {
        /// The dataset folder.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// An image could not be encoded or decoded.
    #[error("{what}: {message}")]
    Image {
        /// Which image.
        what: String,
        /// What went wrong.
        message: String,
    },
}

pub(crate) fn io(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> DataError + '_ {
    move |source| DataError::Io {
        path: path.display().to_string(),
        source,
    }
}

pub(crate) fn pq(
    path: &std::path::Path,
) -> impl FnOnce(parquet::errors::ParquetError) -> DataError + '_ {
    move |e| DataError::Parquet {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}
