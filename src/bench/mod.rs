//! Benchmarks: the config (`bench.toml`), running its cells, and the report.

pub mod config;
pub mod exec;
mod job;
pub mod plot;
pub mod report;
pub mod stats;
