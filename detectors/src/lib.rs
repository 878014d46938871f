//! o2o-audit's detectors of poisoned rewards.
//!
//! Every detector maps a dataset to per-row [`Scores`]: a suspicion score where **higher
//! means more suspicious** (PyOD's convention; the opposite of scikit-learn's
//! `score_samples`), a p-value under the detector's null model of a clean row, and a short
//! reason for the rows it finds odd. [`combine`] merges detectors per row (Bonferroni of
//! the minimum p-value) and flags rows by Benjamini–Hochberg at a false-discovery level
//! (or by an explicit contamination fraction).
//!
//! Detectors never read the truth sidecar of a poisoned file: only scoring does.
//!
//! ```no_run
//! use o2o_detectors::{Detector, RewardGroups, RobustZ, combine, Threshold};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let ds = o2o_datasets::read_parquet("suspect.parquet".as_ref())?.dataset;
//! let scores = vec![RewardGroups::default().score(&ds)?, RobustZ.score(&ds)?];
//! let verdict = combine(&scores, Threshold::Fdr(0.01))?;
//! println!("{} rows flagged", verdict.flagged.len());
//! # Ok(()) }
//! ```
#![warn(missing_docs)]

mod combine;
mod crossfit;
mod error;
mod groups;
mod huber;
mod knn;
mod knn_graph;
pub mod limit;
pub mod metrics;
pub mod ocsvm;
pub mod remedy;
mod replay;
mod residual_null;
mod reward_fit;
#[cfg(feature = "train")]
mod reward_mlp;
mod reward_model;
mod scores;
mod state_features;
mod stats;
mod support;
mod zscore;

pub use combine::{Threshold, Verdict, benjamini_hochberg, combine};
pub use crossfit::cross_fit;
pub use error::{DetectorError, Result};
pub use groups::RewardGroups;
pub use huber::reward_basis;
pub use knn::KnnResidual;
pub use knn_graph::{knn_graph, reward_feature_widths};
pub use limit::{Injection, LimitConfig, LimitCurve, Limits, Plant};
pub use ocsvm::OneClassSvm;
pub use replay::{CONTRADICTION_P, EnvReplay};
#[cfg(feature = "mujoco")]
pub use replay::{ReplayModel, Unreplayable, replayed_rewards};
pub use reward_model::RewardModel;
pub use scores::{Detector, Progress, Scores, score_with_substituted_plants};
pub use support::RewardSupport;
pub use zscore::RobustZ;
