//! The crate's one error type.

use o2o_datasets::DatasetError;

/// Errors of environments, policies and data collection.
#[derive(Debug, thiserror::Error)]
pub enum RlError {
    /// The environment id names no environment the tool can build.
    #[error("unknown environment id {id:?}; known ids: {}", known.join(", "))]
    UnknownEnv {
        /// The id as given.
        id: String,
        /// What the tool can build.
        known: Vec<String>,
    },
    /// The id names a known family but its parameters are malformed.
    #[error("environment id {id:?}: {reason}")]
    BadEnvId {
        /// The id as given.
        id: String,
        /// What is wrong.
        reason: String,
    },
    /// An action outside the action space.
    #[error("{env}: action {action} is outside the action space {space}")]
    InvalidAction {
        /// The environment id.
        env: String,
        /// The action, formatted.
        action: String,
        /// The space, formatted.
        space: String,
    },
    /// `step` after the episode ended, without `reset`.
    #[error("{0}: step() called after the episode ended; call reset() first")]
    StepAfterEnd(String),
    /// A configuration value outside its allowed range.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// Data collection could not produce what was asked.
    #[error("{0}")]
    Collection(String),
    /// The user interrupted the run (Ctrl-C).
    #[error("interrupted")]
    Interrupted,
    /// A checkpoint could not be read.
    #[error("{}: cannot load checkpoint: {message}", path.display())]
    Checkpoint {
        /// The file.
        path: std::path::PathBuf,
        /// What went wrong.
        message: String,
    },
    /// An output could not be written.
    #[error("{}: {message}", path.display())]
    Output {
        /// The file or folder.
        path: std::path::PathBuf,
        /// What went wrong.
        message: String,
    },
    /// MuJoCo, or the Gymnasium MJCF assets its environments load, is missing or failed.
    #[error("{0}")]
    Mujoco(String),
    /// libtorch failed.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// A dataset error.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
}

/// Shorthand for this crate's results.
pub type Result<T, E = RlError> = std::result::Result<T, E>;
