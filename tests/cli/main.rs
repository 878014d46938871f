//! CLI integration tests: one binary, a module per subcommand, a temp dir per test.

mod util;

mod action;
mod bench;
mod bench_poisons;
mod continuous;
mod dataset_collect;
mod dataset_import;
mod dataset_inspect;
mod dataset_validate;
mod fuzz_replay;
mod hostile;
mod interrupt;
mod interrupt_io;
mod poison;
mod replay;
mod results_lock;
mod sanitize;
mod scan;
mod scan_formats;
mod top_level;
mod train;
