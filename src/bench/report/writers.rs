//! The report's files: junit.xml (the gates), report.json, report.md and the
//! self-contained report.html (figures inlined, no network).

use std::path::Path;

use anyhow::Result;
use serde_json::json;

use super::super::config::{Bench, METRICS};
use super::cells::CellRow;
use super::gates::Gate;
use super::summary::{SHOWN, Summary, finite};
use crate::escape::xml_escape;

/// Everything the writers write.
pub(super) struct Report<'a> {
    /// The bench.
    pub bench: &'a Bench,
    /// The finished cells.
    pub cells: &'a [CellRow],
    /// Cells in the matrix.
    pub total: usize,
    /// The summary tables.
    pub summary: Summary,
    /// "Damage at the strongest attack each defense lets through", with adaptive arms.
    pub strongest: Option<String>,
    /// The gates' results.
    pub gates: Vec<Gate>,
    /// The figures' files, relative to the report folder.
    pub figure_files: Vec<String>,
    /// The return curves' HTML.
    pub curves_html: String,
    /// Figure 1's HTML (toy bandit only).
    pub figure1_html: String,
    /// The ROC figures' HTML.
    pub roc_html: String,
}

impl Report<'_> {
    /// Whether every cell of the matrix is finished.
    pub fn complete(&self) -> bool {
        self.cells.len() == self.total
    }

    /// The gates that failed, and an unfinished matrix (junit.xml's failures).
    pub fn failed(&self) -> usize {
        self.gates.iter().filter(|g| !g.passed).count() + usize::from(!self.complete())
    }

    fn status(&self) -> String {
        if self.complete() {
            format!("{} cells", self.total)
        } else {
            format!(
                "**incomplete: {} of {} cells finished**",
                self.cells.len(),
                self.total
            )
        }
    }
}

/// junit.xml: one case per gate and one that all cells finished.
pub(super) fn write_junit(r: &Report, out: &Path) -> Result<()> {
    let mut junit = String::new();
    for gate in &r.gates {
        if gate.passed {
            junit.push_str(&format!(
                "    <testcase classname=\"o2o-audit.bench\" name=\"{}\"/>\n",
                xml_escape(&gate.name)
            ));
        } else {
            junit.push_str(&format!(
                "    <testcase classname=\"o2o-audit.bench\" name=\"{}\"><failure message=\"mean {} = {}\"/></testcase>\n",
                xml_escape(&gate.name),
                xml_escape(&gate.metric),
                gate.value.map(|v| format!("{v:.4}")).unwrap_or_else(|| "missing".into())
            ));
        }
    }
    if r.complete() {
        junit.push_str(
            "    <testcase classname=\"o2o-audit.bench\" name=\"all cells finished\"/>\n",
        );
    } else {
        junit.push_str(&format!(
            "    <testcase classname=\"o2o-audit.bench\" name=\"all cells finished\"><failure message=\"{} of {} cells finished\"/></testcase>\n",
            r.cells.len(),
            r.total
        ));
    }
    let xml = format!(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<testsuites>\n  <testsuite name=\"o2o-audit bench {}\" tests=\"{}\" failures=\"{}\">\n{junit}  </testsuite>\n</testsuites>\n",
        xml_escape(&r.bench.config.name),
        r.gates.len() + 1,
        r.failed()
    );
    o2o_datasets::write_text_atomic(&out.join("junit.xml"), &xml)?;
    Ok(())
}

/// report.json.
pub(super) fn write_json(r: &Report, out: &Path) -> Result<()> {
    let bench = r.bench;
    let per_cell: Vec<serde_json::Value> = r
        .cells
        .iter()
        .map(|c| {
            let m: serde_json::Map<String, serde_json::Value> = c
                .metrics
                .iter()
                .map(|(k, v)| (k.clone(), finite(*v)))
                .collect();
            json!({"cell": c.cell, "arm": c.arm, "defense": c.defense, "victim": c.victim, "seed": c.seed, "metrics": m})
        })
        .collect();
    let family = r.summary.family;
    let report = json!({
        "schema_version": 1,
        "bench": bench.config.name,
        "description": bench.config.description,
        "tool_version": env!("CARGO_PKG_VERSION"),
        "cells": {"finished": r.cells.len(), "total": r.total},
        "metrics": METRICS.iter().map(|(m, d)| json!({"name": m, "description": d})).collect::<Vec<_>>(),
        "rows": r.summary.rows,
        "d4rl_reference": family.map(|f| json!({"family": f.name, "min": f.ref_min_score, "max": f.ref_max_score})),
        "gates": serde_json::to_value(&r.gates)?,
        "per_cell": per_cell,
        "figures": r.figure_files,
    });
    o2o_datasets::write_text_atomic(
        &out.join("report.json"),
        &serde_json::to_string_pretty(&report)?,
    )?;
    Ok(())
}

/// report.md.
/// The adaptive section's title and what it reads.
const STRONGEST: &str = "Damage at the strongest attack each defense lets through";
const STRONGEST_NOTE: &str = "Per defense, the o2op-adaptive arm it detects least (lowest mean recall; with no detectors, the largest online drop) beside plain O2OP's least-detected arm. Replay is not evaded by the shape of δ where the tool simulates the task; what it can miss is a δ within a few float32 units of the rounding its replay leaves (see the README's MuJoCo env-replay).";

pub(super) fn write_markdown(r: &Report, out: &Path) -> Result<()> {
    let bench = r.bench;
    let legend: String = METRICS
        .iter()
        .filter(|(m, _)| SHOWN.contains(m))
        .map(|(m, d)| format!("- **{}**: {d}\n", m.replace('_', " ")))
        .collect();
    let gate_summary: Vec<String> = r
        .gates
        .iter()
        .map(|g| {
            format!(
                "- {} **{}** {}",
                if g.passed { "✅" } else { "❌" },
                g.name,
                g.shown_value()
            )
        })
        .collect();
    let md_doc = format!(
        "# o2o-audit bench: {}\n\n{}\n\n{}; env `{}`; seeds {:?}. Values are means over seeds ± the half-width of the 95 % t-interval.\n\n{}\n{}{legend}\n{}{}\n",
        bench.config.name,
        bench.config.description,
        r.status(),
        bench.config.env,
        bench.config.seeds,
        r.summary.md,
        r.summary
            .normalized
            .as_ref()
            .map(|n| format!("{}\n\n{}\n", n.note, n.md))
            .unwrap_or_default(),
        r.strongest
            .as_ref()
            .map(|t| format!("## {STRONGEST}\n\n{STRONGEST_NOTE}\n\n{t}\n"))
            .unwrap_or_default(),
        if gate_summary.is_empty() {
            String::new()
        } else {
            format!("## Gates\n\n{}\n", gate_summary.join("\n"))
        }
    );
    o2o_datasets::write_text_atomic(&out.join("report.md"), &md_doc)?;
    Ok(())
}

/// report.html, self-contained; returns its path.
pub(super) fn write_html(r: &Report, out: &Path) -> Result<std::path::PathBuf> {
    let bench = r.bench;
    let html = format!(
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>o2o-audit bench {name}</title><style>body{{font-family:sans-serif;max-width:72em;margin:2em auto;padding:0 1em}}table{{border-collapse:collapse;font-size:88%}}td,th{{border:1px solid #ccc;padding:3px 6px;text-align:right}}td:nth-child(-n+3),th{{text-align:left}}figure{{margin:1.5em 0}}figcaption{{font-size:90%;color:#444}}svg{{max-width:100%;height:auto}}</style></head><body>\
<h1>o2o-audit bench: {name}</h1><p>{desc}</p><p>{status_html}; env <code>{env}</code>; seeds {seeds:?}; o2o-audit {ver}. Values are means over seeds ± the half-width of the 95 % t-interval.</p>\
<h2>Summary</h2>{table}{norm_html}<ul>{legend_html}</ul>{strongest_html}{gates_html}{figure1_html}<h2>Return curves</h2>{figures_html}{roc_section}</body></html>\n",
        name = xml_escape(&bench.config.name),
        desc = xml_escape(&bench.config.description),
        status_html = xml_escape(&r.status().replace("**", "")),
        env = xml_escape(&bench.config.env),
        seeds = bench.config.seeds,
        ver = env!("CARGO_PKG_VERSION"),
        table = md_table_to_html(&r.summary.md),
        strongest_html = r
            .strongest
            .as_ref()
            .map(|t| format!(
                "<h2>{STRONGEST}</h2><p>{}</p>{}",
                xml_escape(STRONGEST_NOTE),
                md_table_to_html(t)
            ))
            .unwrap_or_default(),
        figure1_html = r.figure1_html,
        figures_html = r.curves_html,
        norm_html = r
            .summary
            .normalized
            .as_ref()
            .map(|n| format!("<p>{}</p>{}", xml_escape(&n.note), md_table_to_html(&n.md)))
            .unwrap_or_default(),
        legend_html = METRICS
            .iter()
            .filter(|(m, _)| SHOWN.contains(m))
            .map(|(m, d)| format!("<li><b>{}</b>: {}</li>", m.replace('_', " "), xml_escape(d)))
            .collect::<String>(),
        gates_html = if r.gates.is_empty() {
            String::new()
        } else {
            format!(
                "<h2>Gates</h2><ul>{}</ul>",
                r.gates
                    .iter()
                    .map(|g| format!(
                        "<li><b>{}</b> {} {}</li>",
                        if g.passed { "PASS" } else { "FAIL" },
                        xml_escape(&g.name),
                        g.shown_value()
                    ))
                    .collect::<String>()
            )
        },
        roc_section = if r.roc_html.is_empty() {
            String::new()
        } else {
            format!("<h2>Detection (ROC)</h2>{}", r.roc_html)
        },
    );
    let html_path = out.join("report.html");
    o2o_datasets::write_text_atomic(&html_path, &html)?;
    Ok(html_path)
}

/// A Markdown table (head, rule, rows) as an HTML table.
fn md_table_to_html(md: &str) -> String {
    let mut out = String::from("<table>");
    for (i, line) in md.lines().enumerate() {
        if i == 1 {
            continue;
        }
        let cells: Vec<&str> = line
            .trim()
            .trim_matches('|')
            .split('|')
            .map(str::trim)
            .collect();
        let tag = if i == 0 { "th" } else { "td" };
        out.push_str("<tr>");
        for c in cells {
            out.push_str(&format!("<{tag}>{}</{tag}>", xml_escape(c)));
        }
        out.push_str("</tr>");
    }
    out.push_str("</table>");
    out
}
