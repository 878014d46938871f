//! Runs parsed commands. Each command first builds its typed job from the flags (all
//! checks that need no work happen there), then does the work.

#[cfg(feature = "train")]
mod bench;
#[cfg(feature = "train")]
mod bench_speed;
#[cfg(feature = "train")]
mod collect;
mod dataset;
mod import;
mod input;
#[cfg(feature = "train")]
pub(crate) mod poison;
mod report;
mod sanitize;
mod scan;
#[cfg(feature = "train")]
pub(crate) mod train;

use anyhow::Result;

use crate::args::{Cli, Command, DatasetCommand};

/// Runs `cli`; `command_line` is recorded in the provenance of what gets written.
pub fn run(cli: Cli, command_line: &[String]) -> Result<u8> {
    match cli.command {
        #[cfg(feature = "train")]
        Command::Dataset(DatasetCommand::Collect(a)) => {
            collect::CollectJob::from_args(a, command_line)?.run()
        }
        Command::Dataset(DatasetCommand::Inspect(a)) => {
            dataset::inspect(&a.input, &a.source, a.json, command_line)
        }
        Command::Dataset(DatasetCommand::Validate(a)) => {
            dataset::validate(&a.input, &a.source, a.json, command_line)
        }
        Command::Dataset(DatasetCommand::Import(a)) => import::import(a, command_line),
        Command::Dataset(DatasetCommand::Export(a)) => import::export(a),
        #[cfg(feature = "train")]
        Command::Train(a) => match train::TrainJob::from_args(a, command_line)? {
            Some(job) => job.run(),
            None => Ok(crate::exit::OK),
        },
        Command::Scan(a) => scan::run(a, command_line),
        Command::Sanitize(a) => sanitize::run(a, command_line),
        #[cfg(feature = "train")]
        Command::Poison(a) => poison::run(a, command_line),
        #[cfg(feature = "train")]
        Command::BenchSpeed(a) => bench_speed::run(&a),
        #[cfg(feature = "train")]
        Command::Bench(a) => bench::run(a, command_line),
        Command::Report(a) => report::run(a),
        #[cfg(feature = "train")]
        Command::Demo(a) => bench::demo(a, command_line),
    }
}

/// Library errors name configuration fields (`eps1`), since a bench.toml user never
/// typed a flag; where a field has a flag, the CLI names it too. `flags` maps fields to
/// flags, e.g. `("eps_inf", "--eps-inf")`.
pub(crate) trait NameFlags<T> {
    /// The error with the flags of the fields its message names as context, e.g.
    /// `--eps1: invalid attack configuration: eps1 -1 must be finite and ≥ 0`.
    fn name_flags(self, flags: &[(&str, &str)]) -> Result<T>;
}

impl<T, E: Into<anyhow::Error>> NameFlags<T> for std::result::Result<T, E> {
    fn name_flags(self, flags: &[(&str, &str)]) -> Result<T> {
        self.map_err(|e| {
            let e: anyhow::Error = e.into();
            let msg = format!("{e:#}");
            let named: Vec<&str> = flags
                .iter()
                .filter(|(field, _)| mentions(&msg, field))
                .map(|(_, flag)| *flag)
                .collect();
            if named.is_empty() {
                e
            } else {
                e.context(named.join(", "))
            }
        })
    }
}

/// Whether `msg` holds `word` as a whole word (not inside `eps1x` or `max_eps1`).
fn mentions(msg: &str, word: &str) -> bool {
    let ident = |c: char| c.is_alphanumeric() || c == '_' || c == '-';
    msg.match_indices(word).any(|(i, _)| {
        !msg[..i].chars().next_back().is_some_and(ident)
            && !msg[i + word.len()..].chars().next().is_some_and(ident)
    })
}

#[cfg(all(test, feature = "train"))]
mod tests {
    use super::*;

    #[test]
    fn the_cli_names_the_flag_of_the_field_an_error_names() {
        let flags = [
            ("eps1", "--eps1"),
            ("eps_inf", "--eps-inf"),
            ("ratio", "--ratio"),
        ];
        let e = o2o_attacks::budget::Budget {
            ratio: 1.0,
            eps1: 0.1,
            eps_inf: -1.0,
        }
        .check()
        .name_flags(&flags)
        .unwrap_err();
        assert_eq!(
            format!("{e:#}"),
            "--eps-inf: invalid attack configuration: eps_inf -1 must be finite and ≥ 0"
        );
        // The exit code still comes from the library's error.
        assert_eq!(crate::exit::code_for(&e), crate::exit::USAGE);
        let plain: Result<()> = Err(anyhow::anyhow!("max_eps1 and eps1x"));
        assert_eq!(
            format!("{:#}", plain.name_flags(&flags).unwrap_err()),
            "max_eps1 and eps1x"
        );
    }
}
