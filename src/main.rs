//! The `o2o-audit` binary: parse, run, map the outcome to an exit code.

fn main() -> std::process::ExitCode {
    o2o_audit::main_with_args(std::env::args_os())
}
