//! Benchmarks: the config (`bench.toml`), running its cells, and the report. The
//! scan-only build has the config's matrix, the results folder's layout and the report,
//! not the running (`job`, and the parts of `exec` that train).

pub mod config;
pub mod exec;
#[cfg(feature = "train")]
mod job;
pub mod plot;
pub mod report;
pub mod stats;
