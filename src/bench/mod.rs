//! Benchmarks: the config (`bench.toml`), running its cells, and the report.

mod batch;
pub mod config;
pub mod exec;
mod job;
pub mod plot;
pub mod report;
mod reuse;
pub mod stats;
