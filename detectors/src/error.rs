//! The crate's one error type.

/// Errors of detectors.
#[derive(Debug, thiserror::Error)]
pub enum DetectorError {
    /// A dataset error.
    #[error(transparent)]
    Dataset(#[from] o2o_datasets::DatasetError),
    /// A configuration value outside its range.
    #[error("invalid detector configuration: {0}")]
    Config(String),
    /// Scores of different lengths were combined.
    #[error("detector `{0}` scored {1} rows, expected {2}")]
    Length(String, usize, usize),
}

/// Shorthand for this crate's results.
pub type Result<T, E = DetectorError> = std::result::Result<T, E>;
