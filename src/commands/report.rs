//! `report`: score a bench results folder and write its report (in the scan-only build
//! too: it reads files and trains nothing).

use std::path::Path;

use anyhow::Result;

use crate::args::ReportArgs;
use crate::bench::report::write_report;
use crate::exit;

/// Writes the report of `results` into `out` and prints its table; exit 1 when a gate
/// failed.
pub(super) fn print_report(results: &Path, out: &Path) -> Result<u8> {
    let r = write_report(results, out)?;
    println!("{}", r.table);
    if r.cells.0 < r.cells.1 {
        println!("incomplete: {} of {} cells finished", r.cells.0, r.cells.1);
    }
    println!("report: {}", r.html.display());
    if r.gates_failed > 0 {
        eprintln!(
            "{} gate(s) failed (see {})",
            r.gates_failed,
            out.join("junit.xml").display()
        );
        Ok(exit::FLAGGED)
    } else {
        Ok(exit::OK)
    }
}

/// Runs `report`.
pub fn run(a: ReportArgs) -> Result<u8> {
    let out = a.output.unwrap_or_else(|| a.results.join("report"));
    print_report(&a.results, &out)
}
