//! Runs parsed commands. Each command first builds its typed job from the flags (all
//! checks that need no work happen there), then does the work.

mod bench;
mod bench_speed;
mod dataset;
mod import;
pub(crate) mod poison;
pub(crate) mod sanitize;
pub(crate) mod scan;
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

/// The provenance stub every written file starts from.
pub(crate) fn provenance(command_line: &[String]) -> o2o_datasets::Provenance {
    o2o_datasets::Provenance {
        tool: "o2o-audit".into(),
        tool_version: env!("CARGO_PKG_VERSION").into(),
        command: command_line.to_vec(),
        ..Default::default()
    }
}

/// Merges `over` into `base`, table by table.
pub(crate) fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// `base` with the TOML file at `path` laid over it; unknown fields are errors naming the
/// file. Also returns the file's own table.
pub(crate) fn overlay<T>(base: &T, path: &std::path::Path) -> Result<(T, toml::Table)>
where
    T: serde::Serialize + serde::de::DeserializeOwned,
{
    use anyhow::Context;
    let usage = |m: String| crate::exit::UsageError(format!("{}: {m}", path.display()));
    let text = std::fs::read_to_string(path).map_err(|e| usage(e.to_string()))?;
    let over: toml::Table =
        toml::from_str(&text).map_err(|e| usage(format!("not valid TOML: {e}")))?;
    let mut table = toml::Table::try_from(base).context("serialising the preset")?;
    merge(&mut table, over.clone());
    let merged = toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| usage(e.to_string()))?;
    Ok((merged, over))
}
