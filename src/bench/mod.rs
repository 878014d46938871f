//! Benchmarks: the config (`bench.toml`), running its cells, and the report. The
//! scan-only build has the config's matrix, the results folder's layout and the report,
//! not the running (`job`, and the parts of `exec` that train).

#[cfg(feature = "train")]
mod batch;
#[cfg(feature = "train")]
mod cell_file;
pub mod config;
pub mod exec;
#[cfg(feature = "train")]
mod job;
#[cfg(feature = "train")]
mod plan;
pub mod plot;
#[cfg(feature = "train")]
mod poison_batch;
pub mod report;
#[cfg(feature = "train")]
mod reuse;
pub mod stats;
