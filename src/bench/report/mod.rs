//! `report`: read a results folder's cell files with polars, score per cell and over seeds
//! (mean and 95 % interval), and write report.json, report.md, report.html (figures
//! inlined, no network), junit.xml with the config's gates, and figures/*.svg|png.
//!
//! One idea per file: [`cells`] loads the cells and groups them; `summary` scores them
//! (and D4RL-normalizes); `strongest` finds the adaptive arm each defense lets through;
//! [`gates`] checks the config's bounds; `curves`, `roc` and
//! `figure1` draw; `writers` writes the files.

pub mod cells;
mod curves;
mod figure1;
pub mod gates;
mod roc;
mod strongest;
mod summary;
mod writers;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

pub use cells::{CellRow, read_cells};
pub use roc::roc;

use super::config::Bench;
use super::exec::Results;
use crate::exit::UsageError;
use writers::Report;

/// What `report` found and wrote.
pub struct ReportOutcome {
    /// The Markdown summary table.
    pub table: String,
    /// report.html.
    pub html: PathBuf,
    /// Gates that failed.
    pub gates_failed: usize,
    /// Finished and total cells.
    pub cells: (usize, usize),
}

/// Writes the report of `results` into `out`.
pub fn write_report(results: &Path, out: &Path) -> Result<ReportOutcome> {
    let res = Results {
        root: results.to_path_buf(),
    };
    let bench = Bench::load(&res.config()).map_err(|e| {
        UsageError(format!(
            "{} is not a bench results folder ({e:#})",
            results.display()
        ))
    })?;
    let cells = read_cells(&res)?;
    // Figures of an earlier report would otherwise linger beside the new ones.
    let _ = std::fs::remove_dir_all(out.join("figures"));
    std::fs::create_dir_all(out.join("figures"))
        .with_context(|| format!("creating {}", out.display()))?;
    let groups = cells::groups(&bench, &cells);
    let mut report = Report {
        bench: &bench,
        cells: &cells,
        total: bench.cells().len(),
        summary: summary::summarize(&groups, &bench.config.env),
        strongest: strongest::strongest(&groups),
        gates: gates::evaluate(&bench, &groups),
        figure_files: Vec::new(),
        curves_html: String::new(),
        figure1_html: String::new(),
        roc_html: String::new(),
    };
    writers::write_junit(&report, out)?;
    let files = &mut report.figure_files;
    report.curves_html = curves::curve_figures(&bench, &cells, out, files)?;
    report.figure1_html = figure1::figure1(&bench, &res, out, files)?;
    report.roc_html = roc::roc_figures(&bench, &res, out, files)?;
    writers::write_json(&report, out)?;
    writers::write_markdown(&report, out)?;
    let html = writers::write_html(&report, out)?;
    Ok(ReportOutcome {
        gates_failed: report.failed(),
        cells: (cells.len(), report.total),
        table: report.summary.md,
        html,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The committed results folders of tests/fixtures/report/ (a FrozenLake matrix with a
    /// detector defense, for the ROC figure, and the toy bandit, for Figure 1; written by
    /// `bench` at 894029a, whose report read them with polars) give, in this build, the
    /// report.json, report.md and junit.xml that polars-based report wrote, byte for byte.
    #[test]
    fn the_fixture_reports_match_the_polars_reports_byte_for_byte() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/report");
        for (bench, gates_failed) in [("tiny", 1), ("bandit", 0)] {
            let out = tempfile::tempdir().unwrap();
            let r = write_report(&root.join(bench), out.path()).unwrap();
            assert_eq!(r.gates_failed, gates_failed, "{bench}");
            for file in ["report.json", "report.md", "junit.xml"] {
                let want = std::fs::read(root.join(format!("{bench}.expected/{file}"))).unwrap();
                let got = std::fs::read(out.path().join(file)).unwrap();
                assert!(got == want, "{bench}/{file} differs from the committed one");
            }
            assert!(out.path().join("report.html").is_file());
        }
    }
}
