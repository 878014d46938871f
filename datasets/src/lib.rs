//! o2o-audit's transition dataset: the schema, validated Parquet I/O and provenance.
//!
//! One row per transition, stored by column (DESIGN.md, "Dataset format"):
//!
//! | column | Arrow type |
//! |---|---|
//! | `episode`, `step` | UInt32 |
//! | `observation`, `next_observation`, `action` | Int64 (Discrete) or FixedSizeList<Float32, d> (Box) |
//! | `reward` | Float32, finite |
//! | `terminal`, `timeout` | Boolean |
//! | `qpos`, `qvel` (optional) | FixedSizeList<Float64>: the MuJoCo state before the step ([`SimState`]) |
//!
//! with the Parquet key-value metadata `o2o.schema_version`, `o2o.env`,
//! `o2o.observation_space`, `o2o.action_space` (Gymnasium-style JSON, see [`Space`]) and
//! `o2o.provenance` (see [`Provenance`]).
//!
//! ```no_run
//! use o2o_datasets::{read_parquet, write_parquet};
//! # fn main() -> Result<(), o2o_datasets::DatasetError> {
//! let loaded = read_parquet("clean.parquet".as_ref())?;   // validated, or an error naming file, column and rows
//! for warning in loaded.report.warnings() {
//!     eprintln!("warning: {warning}");
//! }
//! let ds = &loaded.dataset;
//! let mean = ds.episode_returns().iter().sum::<f64>() / ds.episodes().len().max(1) as f64;
//! println!("{} rows, mean return {mean}", ds.len());
//! let halved = ds.with_rewards(ds.reward().iter().map(|r| r * 0.5).collect())?;
//! write_parquet(&halved, "halved.parquet".as_ref())?;     // temp file + rename: never partial
//! # Ok(()) }
//! ```
#![warn(missing_docs)]

mod atomic;
mod column;
mod dataset;
mod error;
pub mod export;
pub mod fuzz;
mod hash;
pub mod import;
pub mod input;
mod pages;
mod read;
pub mod schema;
mod space;
mod state;
pub mod summary;
pub mod table;
pub mod truth;
mod validate;
mod write;

pub use atomic::{write_atomic, write_text_atomic};
pub use column::{Column, Value, ValueRef};
pub use dataset::{Columns, Dataset, Metadata, Provenance, SCHEMA_VERSION, Source};
pub use error::{DatasetError, Result};
pub use export::{export_d4rl, export_minari};
pub use hash::sha256_file;
pub use input::{InputFormat, Opened, detect, open, open_unvalidated};
pub use pages::READ_CODECS;
pub use read::{Loaded, MAX_EXPANSION, MEMORY_FLOOR, read_parquet, read_parquet_unvalidated};
pub use space::Space;
pub use state::{STATE_COLUMNS, SimState};
pub use validate::{FIRST_ROWS, Issue, Report, Severity, validate};
pub use write::{write_parquet, write_without_validation};

#[cfg(test)]
mod tests;
