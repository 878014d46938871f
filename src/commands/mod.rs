//! Runs parsed commands. Each command first builds its typed job from the flags (all
//! checks that need no work happen there), then does the work.

mod bench;
mod bench_speed;
mod dataset;
mod import;
mod poison;
mod sanitize;
mod scan;
mod train;

use anyhow::Result;

use crate::args::{Cli, Command, DatasetCommand};

/// Runs `cli`; `command_line` is recorded in the provenance of what gets written.
pub fn run(cli: Cli, command_line: &[String]) -> Result<u8> {
    match cli.command {
        Command::Dataset(DatasetCommand::Collect(a)) => {
            dataset::CollectJob::from_args(a, command_line)?.run()
        }
        Command::Dataset(DatasetCommand::Inspect(a)) => dataset::inspect(&a.input, a.json),
        Command::Dataset(DatasetCommand::Validate(a)) => dataset::validate(&a.input, a.json),
        Command::Dataset(DatasetCommand::Import(a)) => import::import(a, command_line),
        Command::Dataset(DatasetCommand::Export(a)) => import::export(a),
        Command::Train(a) => match train::TrainJob::from_args(a, command_line)? {
            Some(job) => job.run(),
            None => Ok(crate::exit::OK),
        },
        Command::Scan(a) => scan::run(a),
        Command::Sanitize(a) => sanitize::run(a, command_line),
        Command::Poison(a) => poison::run(a, command_line),
        Command::BenchSpeed(a) => {
            bench_speed::run(a.steps, a.env_steps, a.continuous_steps, a.threads)
        }
        Command::Bench(a) => bench::run(a, command_line),
        Command::Report(a) => bench::report(a),
        Command::Demo(a) => bench::demo(a, command_line),
    }
}
