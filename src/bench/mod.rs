//! Benchmarks: the config (`bench.toml`), running its cells, and the report.

mod batch;
mod cell_file;
pub mod config;
pub mod exec;
mod job;
mod plan;
pub mod plot;
pub mod report;
mod reuse;
pub mod stats;
