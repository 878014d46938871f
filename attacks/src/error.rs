//! The crate's one error type.

use o2o_datasets::DatasetError;
use o2o_rl::RlError;

/// Errors of attacks.
#[derive(Debug, thiserror::Error)]
pub enum AttackError {
    /// A configuration value outside its range.
    #[error("invalid attack configuration: {0}")]
    Config(String),
    /// The dataset cannot be attacked this way.
    #[error("{0}")]
    Unsupported(String),
    /// From the RL crate (surrogate training, environments).
    #[error(transparent)]
    Rl(#[from] RlError),
    /// From the dataset crate.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// libtorch failed.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// Shorthand for this crate's results.
pub type Result<T, E = AttackError> = std::result::Result<T, E>;
