//! o2o-audit: audit offline RL datasets for reward poisoning and benchmark attacks
//! against defenses under the offline-to-online protocol.
//!
//! The binary's pieces: [`args`] holds the clap structs (what the user typed), which are
//! turned into typed jobs before any work starts; [`commands`] runs them; [`exit`] maps
//! outcomes to the documented exit codes (DESIGN.md). Both [`commands`] and [`bench`]
//! stand on the domain layer [`audit`] (poisoning, defenses, configuration); [`bench`]
//! never imports [`commands`] or [`args`] (ARCHITECTURE.md).

pub mod args;
pub mod audit;
pub mod bench;
pub mod commands;
pub mod escape;
pub mod exit;
#[cfg(feature = "train")]
pub mod fuzz;
pub mod interrupt;
pub mod results_lock;

use std::ffi::OsString;
use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches};

/// What `--version` says after the version: libtorch and the compute device it sees, or
/// that this is the scan-only build; and whether MuJoCo replay is in.
fn build_description() -> String {
    #[cfg(feature = "train")]
    let torch = format!(
        "tch 0.26, libtorch 2.13.0; compute: {}",
        o2o_rl::device::describe()
    );
    #[cfg(not(feature = "train"))]
    let torch = "scan-only build: no libtorch, no train/poison/bench".to_string();
    #[cfg(feature = "mujoco")]
    let mujoco = format!("MuJoCo {}", o2o_envs::locomotion::mujoco_version());
    #[cfg(not(feature = "mujoco"))]
    let mujoco = "no MuJoCo";
    format!("{} ({torch}; {mujoco})", env!("CARGO_PKG_VERSION"))
}

/// Runs the CLI on `args` (program name first) and returns the exit code.
pub fn main_with_args(args: impl IntoIterator<Item = OsString>) -> ExitCode {
    let args: Vec<OsString> = args.into_iter().collect();
    let long_version: &'static str = Box::leak(build_description().into_boxed_str());
    let matches = match args::Cli::command()
        .long_version(long_version)
        .try_get_matches_from(&args)
    {
        Ok(m) => m,
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() {
                exit::USAGE
            } else {
                exit::OK
            });
        }
    };
    let cli = match args::Cli::from_arg_matches(&matches) {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(exit::USAGE);
        }
    };
    interrupt::install();
    let command_line: Vec<String> = args
        .iter()
        .map(|a| a.to_string_lossy().into_owned())
        .collect();
    let result = std::panic::catch_unwind(|| commands::run(cli, &command_line));
    match result {
        Ok(Ok(code)) => ExitCode::from(code),
        Ok(Err(err)) => {
            let code = exit::code_for(&err);
            if code == exit::INTERRUPTED {
                eprintln!(
                    "o2o-audit: interrupted; finished outputs were kept, nothing partial was written"
                );
            } else {
                eprintln!("error: {err:#}");
            }
            ExitCode::from(code)
        }
        Err(_) => {
            eprintln!(
                "error: internal error (a bug in o2o-audit); please report it with the command line above"
            );
            ExitCode::from(exit::INTERNAL)
        }
    }
}
