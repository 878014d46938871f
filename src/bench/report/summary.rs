//! The summary: per arm × defense × victim, every metric's mean over seeds and its 95 %
//! interval; for environments of a D4RL family, the returns also D4RL-normalized.

use o2o_datasets::import::family::{EnvFamily, normalized_score};
use serde_json::json;

use super::super::config::METRICS;
use super::super::stats::Interval;
use super::cells::{Group, interval};

/// The metrics of the summary table, in its order (report.json has every metric).
pub(super) const SHOWN: &[&str] = &[
    "offline_return",
    "stealth",
    "online_min",
    "online_end",
    "online_drop",
    "online_drop_area",
    "auroc",
    "recall",
    "detection_limit",
    "clean_lost",
];

/// The returns that are D4RL-normalized.
const NORMALIZED: [&str; 4] = ["offline_return", "online_min", "online_mean", "online_end"];

/// The summary of the groups.
pub(super) struct Summary {
    /// The Markdown table of the [`SHOWN`] metrics.
    pub md: String,
    /// report.json's `rows`: every metric of every group.
    pub rows: Vec<serde_json::Value>,
    /// The D4RL family of the bench's environment.
    pub family: Option<&'static EnvFamily>,
    /// Its normalized returns, when there is one.
    pub normalized: Option<Normalized>,
}

/// D4RL-normalized returns.
pub(super) struct Normalized {
    /// What the numbers are.
    pub note: String,
    /// Their Markdown table.
    pub md: String,
}

/// A JSON number, or null for NaN and infinities.
pub(super) fn finite(x: f64) -> serde_json::Value {
    if x.is_finite() {
        json!(x)
    } else {
        serde_json::Value::Null
    }
}

fn interval_json(i: &Interval) -> serde_json::Value {
    json!({"mean": finite(i.mean), "ci_low": finite(i.low), "ci_high": finite(i.high), "n": i.n})
}

/// A Markdown table row: the group's names, then the intervals.
fn md_row(names: &[&str], ints: &[Interval]) -> String {
    let shown: Vec<String> = ints.iter().map(|i| i.show()).collect();
    format!("| {} | {} |\n", names.join(" | "), shown.join(" | "))
}

/// A Markdown table head: the `names` columns, then `metrics`.
fn md_head(names: &[&str], metrics: &[&str]) -> String {
    format!(
        "| {} | {} |\n|{}\n",
        names.join(" | "),
        metrics.join(" | ").replace('_', " "),
        "---|".repeat(names.len() + metrics.len())
    )
}

/// Summarises `groups` of a bench whose environment is `env`.
pub(super) fn summarize(groups: &[Group], env: &str) -> Summary {
    let mut md = md_head(&["arm", "defense", "victim", "seeds"], SHOWN);
    let mut rows = Vec::new();
    for g in groups {
        let ints: Vec<Interval> = SHOWN.iter().map(|m| interval(g, m)).collect();
        let seeds = g.cells.len().to_string();
        md.push_str(&md_row(&[&g.arm, &g.defense, &g.victim, &seeds], &ints));
        let mut m = serde_json::Map::new();
        for (name, _) in METRICS {
            m.insert(name.to_string(), interval_json(&interval(g, name)));
        }
        let first = g.cells[0];
        rows.push(json!({"arm": g.arm, "attack": first.attack, "eps1": first.eps1, "defense": g.defense, "victim": g.victim, "seeds": g.cells.len(), "metrics": m}));
    }
    // D4RL-normalized returns, for environments of a D4RL family (100·(R − min)/(max −
    // min) with D4RL's reference scores; an affine map, so means and intervals map too).
    let family = o2o_datasets::import::recognise(env);
    let normalized = family.map(|f| {
        let norm = |i: Interval| Interval {
            mean: normalized_score(f, i.mean),
            low: normalized_score(f, i.low),
            high: normalized_score(f, i.high),
            n: i.n,
        };
        let mut norm_md = md_head(&["arm", "defense", "victim"], &NORMALIZED);
        for (g, row) in groups.iter().zip(rows.iter_mut()) {
            let ints: Vec<Interval> = NORMALIZED.iter().map(|m| norm(interval(g, m))).collect();
            norm_md.push_str(&md_row(&[&g.arm, &g.defense, &g.victim], &ints));
            let mut m = serde_json::Map::new();
            for (name, i) in NORMALIZED.iter().zip(&ints) {
                m.insert(name.to_string(), interval_json(i));
            }
            row["d4rl_normalized"] = serde_json::Value::Object(m);
        }
        Normalized {
            note: format!(
                "D4RL-normalized returns (100 · (R − {}) / ({} − {}), D4RL's {} reference scores):",
                f.ref_min_score, f.ref_max_score, f.ref_min_score, f.name
            ),
            md: norm_md,
        }
    });
    Summary {
        md,
        rows,
        family,
        normalized,
    }
}
