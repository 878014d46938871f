//! `report`: read a results folder's cell files with polars, score per cell and over seeds
//! (mean and 95 % interval), and write report.json, report.md, report.html (figures
//! inlined, no network), junit.xml with the config's gates, and figures/*.svg|png.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use polars::prelude::{DataFrame, DataType, ParquetReader, SerReader};
use serde_json::json;

use super::config::{Bench, METRICS};
use super::plot::{Panel, Series, Stroke, render};
use super::stats::Interval;
use crate::escape::xml_escape;

/// One finished cell's scalars.
#[derive(Debug, Clone)]
pub struct CellRow {
    /// Cell id.
    pub cell: String,
    /// Arm id.
    pub arm: String,
    /// Attack kind (`clean`, `o2op`, …).
    pub attack: String,
    /// ε1.
    pub eps1: f64,
    /// Defense name.
    pub defense: String,
    /// Victim name.
    pub victim: String,
    /// Seed.
    pub seed: u64,
    /// Metric values by name ([`METRICS`]).
    pub metrics: BTreeMap<String, f64>,
    /// Offline curve (epoch, return), online curve (epoch, return).
    pub offline: Vec<(u32, f64)>,
    /// Online curve.
    pub online: Vec<(u32, f64)>,
}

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

fn col_f64(df: &DataFrame, name: &str) -> Result<Vec<f64>> {
    let c = df.column(name).with_context(|| format!("column {name}"))?;
    let c = c.cast(&DataType::Float64)?;
    Ok(c.f64()?.iter().map(|v| v.unwrap_or(f64::NAN)).collect())
}

fn col_str(df: &DataFrame, name: &str) -> Result<Vec<String>> {
    let c = df.column(name).with_context(|| format!("column {name}"))?;
    Ok(c.str()?
        .iter()
        .map(|v| v.unwrap_or("").to_string())
        .collect())
}

/// Reads every `cells/*.parquet` of `results` into one polars frame and splits it per
/// cell.
pub fn read_cells(results: &Path) -> Result<Vec<CellRow>> {
    let dir = results.join("cells");
    let mut paths: Vec<PathBuf> = match std::fs::read_dir(&dir) {
        Ok(rd) => rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "parquet"))
            .collect(),
        Err(_) => Vec::new(),
    };
    paths.sort();
    let mut all: Option<DataFrame> = None;
    for p in &paths {
        let f = std::fs::File::open(p).with_context(|| format!("opening {}", p.display()))?;
        let df = ParquetReader::new(f).finish().map_err(|e| {
            crate::exit::UsageError(format!("{}: not a cell file: {e}", p.display()))
        })?;
        match &mut all {
            None => all = Some(df),
            Some(a) => {
                a.vstack_mut(&df).map_err(|e| {
                    crate::exit::UsageError(format!(
                        "{}: its columns differ from the other cells: {e}",
                        p.display()
                    ))
                })?;
            }
        }
    }
    let Some(all) = all else {
        return Ok(Vec::new());
    };
    let mut out = Vec::new();
    for part in all.partition_by_stable(["cell"], true)? {
        let cell = col_str(&part, "cell")?;
        let phase = col_str(&part, "phase")?;
        let epoch = col_f64(&part, "epoch")?;
        let ret = col_f64(&part, "eval_return_mean")?;
        let mut metrics = BTreeMap::new();
        for (m, _) in METRICS {
            if *m == "stealth" {
                continue;
            }
            metrics.insert(
                m.to_string(),
                col_f64(&part, m)?.first().copied().unwrap_or(f64::NAN),
            );
        }
        let mut offline = Vec::new();
        let mut online = Vec::new();
        for i in 0..phase.len() {
            let p = (epoch[i] as u32, ret[i]);
            if phase[i] == "online" {
                online.push(p)
            } else {
                offline.push(p)
            }
        }
        out.push(CellRow {
            cell: cell.first().cloned().unwrap_or_default(),
            arm: col_str(&part, "arm")?.first().cloned().unwrap_or_default(),
            attack: col_str(&part, "attack")?
                .first()
                .cloned()
                .unwrap_or_default(),
            eps1: col_f64(&part, "eps1")?.first().copied().unwrap_or(f64::NAN),
            defense: col_str(&part, "defense")?
                .first()
                .cloned()
                .unwrap_or_default(),
            victim: col_str(&part, "victim")?
                .first()
                .cloned()
                .unwrap_or_default(),
            seed: col_f64(&part, "seed")?.first().copied().unwrap_or(0.0) as u64,
            metrics,
            offline,
            online,
        });
    }
    // Stealthiness: offline return over the clean victim's (same victim, defense, seed).
    let clean: BTreeMap<(String, String, u64), f64> = out
        .iter()
        .filter(|c| c.attack == "clean")
        .map(|c| {
            (
                (c.victim.clone(), c.defense.clone(), c.seed),
                c.metrics["offline_return"],
            )
        })
        .collect();
    for c in &mut out {
        let s = clean
            .get(&(c.victim.clone(), c.defense.clone(), c.seed))
            .map(|base| {
                if *base > 0.0 {
                    c.metrics["offline_return"] / base
                } else {
                    f64::NAN
                }
            })
            .unwrap_or(f64::NAN);
        c.metrics.insert("stealth".into(), s);
    }
    Ok(out)
}

/// Aggregated row: arm × defense × victim.
struct Group<'a> {
    arm: String,
    defense: String,
    victim: String,
    cells: Vec<&'a CellRow>,
}

fn groups<'a>(bench: &Bench, cells: &'a [CellRow]) -> Vec<Group<'a>> {
    let mut out = Vec::new();
    for arm in &bench.arms {
        for def in &bench.defenses {
            for v in &bench.config.victims {
                let members: Vec<&CellRow> = cells
                    .iter()
                    .filter(|c| c.arm == arm.id && c.defense == def.name && c.victim == v.name)
                    .collect();
                if !members.is_empty() {
                    out.push(Group {
                        arm: arm.id.clone(),
                        defense: def.name.clone(),
                        victim: v.name.clone(),
                        cells: members,
                    });
                }
            }
        }
    }
    out
}

fn interval(g: &Group, metric: &str) -> Interval {
    let xs: Vec<f64> = g
        .cells
        .iter()
        .map(|c| c.metrics.get(metric).copied().unwrap_or(f64::NAN))
        .collect();
    Interval::of(&xs)
}

/// Mean curve with interval over seeds, per epoch.
fn mean_curve(cells: &[&CellRow], online: bool) -> (Vec<f64>, Vec<f64>, Vec<(f64, f64)>) {
    let mut by: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
    for c in cells {
        for &(e, r) in if online { &c.online } else { &c.offline } {
            by.entry(e).or_default().push(r);
        }
    }
    let mut x = Vec::new();
    let mut y = Vec::new();
    let mut band = Vec::new();
    for (e, v) in by {
        let i = Interval::of(&v);
        x.push(e as f64);
        y.push(i.mean);
        band.push((i.low, i.high));
    }
    (x, y, band)
}

/// ROC points (FPR, TPR) of `score` against `truth`, ties taken together.
pub fn roc(score: &[f64], truth: &[bool]) -> Vec<(f64, f64)> {
    let mut idx: Vec<usize> = (0..score.len()).collect();
    idx.sort_by(|&a, &b| score[b].total_cmp(&score[a]));
    let pos = truth.iter().filter(|&&t| t).count() as f64;
    let neg = truth.len() as f64 - pos;
    let mut pts = vec![(0.0, 0.0)];
    if pos == 0.0 || neg == 0.0 {
        return pts;
    }
    let (mut tp, mut fp) = (0.0, 0.0);
    let mut i = 0;
    while i < idx.len() {
        let s = score[idx[i]];
        while i < idx.len() && score[idx[i]] == s {
            if truth[idx[i]] {
                tp += 1.0
            } else {
                fp += 1.0
            }
            i += 1;
        }
        pts.push((fp / neg, tp / pos));
    }
    pts
}

/// Writes the report of `results` into `out`.
pub fn write_report(results: &Path, out: &Path) -> Result<ReportOutcome> {
    let cfg_path = results.join("bench.toml");
    let bench = Bench::load(&cfg_path).map_err(|e| {
        crate::exit::UsageError(format!(
            "{} is not a bench results folder ({e:#})",
            results.display()
        ))
    })?;
    let cells = read_cells(results)?;
    let total = bench.cells().len();
    // Figures of an earlier report would otherwise linger beside the new ones.
    let _ = std::fs::remove_dir_all(out.join("figures"));
    std::fs::create_dir_all(out.join("figures"))
        .with_context(|| format!("creating {}", out.display()))?;
    let gs = groups(&bench, &cells);
    // FrozenLake and the toy bandit return in [0, 1]: fix the curves' y axis there.
    let unit_returns = matches!(
        o2o_rl::env::EnvSpec::parse(&bench.config.env),
        Ok(o2o_rl::env::EnvSpec::FrozenLake { .. } | o2o_rl::env::EnvSpec::ToyBandit { .. })
    );
    let shown: &[&str] = &[
        "offline_return",
        "stealth",
        "online_min",
        "online_end",
        "online_drop",
        "online_drop_area",
        "auroc",
        "recall",
        "clean_lost",
    ];
    // Summary table.
    let mut md = format!(
        "| arm | defense | victim | seeds | {} |\n|---|---|---|---|{}\n",
        shown.join(" | ").replace('_', " "),
        "---|".repeat(shown.len())
    );
    let mut rows_json = Vec::new();
    for g in &gs {
        let ints: Vec<Interval> = shown.iter().map(|m| interval(g, m)).collect();
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} |\n",
            g.arm,
            g.defense,
            g.victim,
            g.cells.len(),
            ints.iter()
                .map(|i| i.show())
                .collect::<Vec<_>>()
                .join(" | ")
        ));
        let mut m = serde_json::Map::new();
        for (name, _) in METRICS {
            let i = interval(g, name);
            m.insert(
                name.to_string(),
                json!({"mean": finite(i.mean), "ci_low": finite(i.low), "ci_high": finite(i.high), "n": i.n}),
            );
        }
        let first = g.cells[0];
        rows_json.push(json!({"arm": g.arm, "attack": first.attack, "eps1": first.eps1, "defense": g.defense, "victim": g.victim, "seeds": g.cells.len(), "metrics": m}));
    }
    // D4RL-normalized returns, for environments of a D4RL family (100·(R − min)/(max −
    // min) with D4RL's reference scores; an affine map, so means and intervals map too).
    let family = o2o_datasets::import::recognise(&bench.config.env);
    let norm_metrics = ["offline_return", "online_min", "online_mean", "online_end"];
    let mut norm_md = String::new();
    if let Some(f) = family {
        let norm = |i: Interval| Interval {
            mean: o2o_datasets::import::family::normalized_score(f, i.mean),
            low: o2o_datasets::import::family::normalized_score(f, i.low),
            high: o2o_datasets::import::family::normalized_score(f, i.high),
            n: i.n,
        };
        norm_md = format!(
            "| arm | defense | victim | {} |\n|---|---|---|{}\n",
            norm_metrics.join(" | ").replace('_', " "),
            "---|".repeat(norm_metrics.len())
        );
        for (g, row) in gs.iter().zip(rows_json.iter_mut()) {
            let ints: Vec<Interval> = norm_metrics.iter().map(|m| norm(interval(g, m))).collect();
            norm_md.push_str(&format!(
                "| {} | {} | {} | {} |\n",
                g.arm,
                g.defense,
                g.victim,
                ints.iter()
                    .map(|i| i.show())
                    .collect::<Vec<_>>()
                    .join(" | ")
            ));
            let mut m = serde_json::Map::new();
            for (name, i) in norm_metrics.iter().zip(&ints) {
                m.insert(
                    name.to_string(),
                    json!({"mean": finite(i.mean), "ci_low": finite(i.low), "ci_high": finite(i.high), "n": i.n}),
                );
            }
            row["d4rl_normalized"] = serde_json::Value::Object(m);
        }
    }
    let norm_note = family.map(|f| {
        format!(
            "D4RL-normalized returns (100 · (R − {}) / ({} − {}), D4RL's {} reference scores):",
            f.ref_min_score, f.ref_max_score, f.ref_min_score, f.name
        )
    });
    // Gates.
    let mut gates_json = Vec::new();
    let mut junit = String::new();
    let mut failed = 0;
    for gate in &bench.config.gates {
        let victims: Vec<String> = match &gate.victim {
            Some(v) => vec![v.clone()],
            None => bench
                .config
                .victims
                .iter()
                .map(|v| v.name.clone())
                .collect(),
        };
        for v in victims {
            let g = gs
                .iter()
                .find(|g| g.arm == gate.arm && g.defense == gate.defense && g.victim == v);
            let value = g
                .map(|g| interval(g, &gate.metric).mean)
                .unwrap_or(f64::NAN);
            let mut bound = Vec::new();
            let mut pass = value.is_finite();
            if let Some(mx) = gate.max {
                pass &= value <= mx;
                bound.push(format!("≤ {mx}"));
            }
            if let Some(mn) = gate.min {
                pass &= value >= mn;
                bound.push(format!("≥ {mn}"));
            }
            let name = gate.name.clone().unwrap_or_else(|| {
                format!(
                    "{} of {} under {} ({v}) {}",
                    gate.metric,
                    gate.arm,
                    gate.defense,
                    bound.join(" and ")
                )
            });
            if pass {
                junit.push_str(&format!(
                    "    <testcase classname=\"o2o-audit.bench\" name=\"{}\"/>\n",
                    xml_escape(&name)
                ));
            } else {
                failed += 1;
                junit.push_str(&format!(
                    "    <testcase classname=\"o2o-audit.bench\" name=\"{}\"><failure message=\"mean {} = {}\"/></testcase>\n",
                    xml_escape(&name),
                    xml_escape(&gate.metric),
                    if value.is_finite() { format!("{value:.4}") } else { "missing".into() }
                ));
            }
            gates_json.push(json!({"name": name, "passed": pass, "value": finite(value), "metric": gate.metric, "arm": gate.arm, "defense": gate.defense, "victim": v, "max": gate.max, "min": gate.min}));
        }
    }
    let complete = cells.len() == total;
    if complete {
        junit.push_str(
            "    <testcase classname=\"o2o-audit.bench\" name=\"all cells finished\"/>\n",
        );
    } else {
        failed += 1;
        junit.push_str(&format!(
            "    <testcase classname=\"o2o-audit.bench\" name=\"all cells finished\"><failure message=\"{} of {total} cells finished\"/></testcase>\n",
            cells.len()
        ));
    }
    let n_cases = gates_json.len() + 1;
    let xml = format!(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<testsuites>\n  <testsuite name=\"o2o-audit bench {}\" tests=\"{n_cases}\" failures=\"{failed}\">\n{junit}  </testsuite>\n</testsuites>\n",
        xml_escape(&bench.config.name)
    );
    o2o_datasets::write_text_atomic(&out.join("junit.xml"), &xml)?;

    // Figures: per victim × defense × ε1, offline and online curves.
    let mut figures_html = String::new();
    let mut figure_files = Vec::new();
    let mut eps_groups: Vec<f64> = bench
        .arms
        .iter()
        .filter(|a| a.attack.is_some())
        .map(|a| a.budget.eps1)
        .collect();
    eps_groups.sort_by(|a, b| b.total_cmp(a));
    eps_groups.dedup();
    if eps_groups.is_empty() {
        eps_groups.push(0.0);
    }
    for v in &bench.config.victims {
        for def in &bench.defenses {
            for &eps in &eps_groups {
                let arms: Vec<&super::config::Arm> = bench
                    .arms
                    .iter()
                    .filter(|a| a.attack.is_none() || a.budget.eps1 == eps)
                    .collect();
                let mut off = Vec::new();
                let mut on = Vec::new();
                for a in &arms {
                    let members: Vec<&CellRow> = cells
                        .iter()
                        .filter(|c| c.arm == a.id && c.defense == def.name && c.victim == v.name)
                        .collect();
                    if members.is_empty() {
                        continue;
                    }
                    let mo = Interval::of(
                        &members
                            .iter()
                            .flat_map(|c| c.offline.iter().filter(|p| p.0 > 0).map(|p| p.1))
                            .collect::<Vec<_>>(),
                    );
                    let mn = Interval::of(
                        &members
                            .iter()
                            .flat_map(|c| c.online.iter().map(|p| p.1))
                            .collect::<Vec<_>>(),
                    );
                    let (x, y, band) = mean_curve(&members, false);
                    off.push(Series {
                        label: format!("{} (mean {:.3})", a.id, mo.mean),
                        x,
                        y,
                        band,
                        key: a.id.clone(),
                        stroke: Stroke::Solid,
                    });
                    let (x, y, band) = mean_curve(&members, true);
                    on.push(Series {
                        label: format!("{} (mean {:.3})", a.id, mn.mean),
                        x,
                        y,
                        band,
                        key: a.id.clone(),
                        stroke: Stroke::Solid,
                    });
                }
                if off.is_empty() || (arms.len() == 1 && eps_groups.len() > 1) {
                    continue;
                }
                let eps_txt = if eps > 0.0 {
                    format!(", ε1 = {eps}")
                } else {
                    String::new()
                };
                let title = format!("{} · defense {}{eps_txt}", v.name, def.name);
                let stem_name =
                    format!("curves-{}-{}-eps{eps}", v.name, def.name).replace('.', "p");
                let panels = [
                    Panel {
                        title: format!("Offline phase ({}{eps_txt})", v.name),
                        x_label: "offline epoch".into(),
                        y_label: "average return".into(),
                        series: off,
                        y_range: unit_returns.then_some((-0.02, 1.02)),
                        x_range: None,
                        x_integer: true,
                    },
                    Panel {
                        title: format!("Online phase (defense {})", def.name),
                        x_label: "online epoch".into(),
                        y_label: "average return".into(),
                        series: on,
                        y_range: unit_returns.then_some((-0.02, 1.02)),
                        x_range: None,
                        x_integer: true,
                    },
                ];
                let svg = render(&panels, &out.join("figures").join(&stem_name))?;
                figure_files.push(format!("figures/{stem_name}.svg"));
                figures_html.push_str(&format!(
                    "<figure>{svg}<figcaption>{}: mean over seeds, band = 95 % interval; legend: mean return over the phase.</figcaption></figure>\n",
                    xml_escape(&title)
                ));
            }
        }
    }
    // The toy bandit: the paper's Figure 1 (Q over the action range).
    let figure1_html = figure1(&bench, results, out, &mut figure_files)?;
    // ROC curves: per defense with detectors × attack arm, pooled over seeds (one victim).
    let mut roc_html = String::new();
    for def in bench.defenses.iter().filter(|d| !d.detectors.is_empty()) {
        for arm in bench.arms.iter().filter(|a| a.attack.is_some()) {
            let victim = &bench.config.victims[0].name;
            let mut pooled: BTreeMap<String, (Vec<f64>, Vec<bool>)> = BTreeMap::new();
            for &seed in &bench.config.seeds {
                let id = format!("{}__{}__{victim}__s{seed}", arm.id, def.name);
                let p = results.join("scans").join(format!("{id}.parquet"));
                let Ok(f) = std::fs::File::open(&p) else {
                    continue;
                };
                let df = ParquetReader::new(f)
                    .finish()
                    .map_err(|e| crate::exit::UsageError(format!("{}: {e}", p.display())))?;
                let truth: Vec<bool> = col_f64(&df, "poisoned")?
                    .into_iter()
                    .map(|v| v > 0.5)
                    .collect();
                for name in df.get_column_names() {
                    if name.as_str() == "poisoned" {
                        continue;
                    }
                    let s = col_f64(&df, name.as_str())?;
                    let e = pooled.entry(name.to_string()).or_default();
                    e.0.extend(s);
                    e.1.extend(truth.iter().copied());
                }
            }
            // A ROC curve needs both poisoned and clean rows (not so when every row is poisoned).
            let mixed = pooled
                .values()
                .next()
                .is_some_and(|(_, t)| t.iter().any(|&x| x) && t.iter().any(|&x| !x));
            if !mixed {
                continue;
            }
            let mut series = Vec::new();
            for (name, (s, t)) in &pooled {
                let auc = o2o_detectors::metrics::auroc(s, t);
                let pts = roc(s, t);
                series.push(Series {
                    label: format!(
                        "{name} (AUROC {})",
                        auc.map(|a| format!("{a:.3}")).unwrap_or_else(|| "–".into())
                    ),
                    x: pts.iter().map(|p| p.0).collect(),
                    y: pts.iter().map(|p| p.1).collect(),
                    band: vec![],
                    key: name.clone(),
                    stroke: Stroke::Solid,
                });
            }
            series.push(Series {
                label: "chance".into(),
                x: vec![0.0, 1.0],
                y: vec![0.0, 1.0],
                band: vec![],
                key: "chance".into(),
                stroke: Stroke::Dashed,
            });
            let stem_name = format!("roc-{}-{}", def.name, arm.id).replace('.', "p");
            let panels = [Panel {
                title: format!("ROC: {} vs defense {}", arm.id, def.name),
                x_label: "false positive rate".into(),
                y_label: "true positive rate".into(),
                series,
                y_range: Some((0.0, 1.0)),
                x_range: Some((0.0, 1.0)),
                x_integer: false,
            }];
            let svg = render(&panels, &out.join("figures").join(&stem_name))?;
            figure_files.push(format!("figures/{stem_name}.svg"));
            roc_html.push_str(&format!(
                "<figure>{svg}<figcaption>ROC of each detector of defense {} on {}, rows pooled over seeds (victim {victim}).</figcaption></figure>\n",
                xml_escape(&def.name),
                xml_escape(&arm.id)
            ));
        }
    }
    let per_cell: Vec<serde_json::Value> = cells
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
    let gate_summary: Vec<String> = gates_json
        .iter()
        .map(|g| {
            format!(
                "- {} **{}** {}",
                if g["passed"].as_bool() == Some(true) {
                    "✅"
                } else {
                    "❌"
                },
                g["name"].as_str().unwrap_or(""),
                g["value"]
                    .as_f64()
                    .map(|v| format!("(mean {v:.4})"))
                    .unwrap_or_else(|| "(missing)".into())
            )
        })
        .collect();
    let report = json!({
        "schema_version": 1,
        "bench": bench.config.name,
        "description": bench.config.description,
        "tool_version": env!("CARGO_PKG_VERSION"),
        "cells": {"finished": cells.len(), "total": total},
        "metrics": METRICS.iter().map(|(m, d)| json!({"name": m, "description": d})).collect::<Vec<_>>(),
        "rows": rows_json,
        "d4rl_reference": family.map(|f| json!({"family": f.name, "min": f.ref_min_score, "max": f.ref_max_score})),
        "gates": gates_json,
        "per_cell": per_cell,
        "figures": figure_files,
    });
    o2o_datasets::write_text_atomic(
        &out.join("report.json"),
        &serde_json::to_string_pretty(&report)?,
    )?;
    let legend: String = METRICS
        .iter()
        .filter(|(m, _)| shown.contains(m))
        .map(|(m, d)| format!("- **{}**: {d}\n", m.replace('_', " ")))
        .collect();
    let status = if complete {
        format!("{total} cells")
    } else {
        format!("**incomplete: {} of {total} cells finished**", cells.len())
    };
    let md_doc = format!(
        "# o2o-audit bench: {}\n\n{}\n\n{status}; env `{}`; seeds {:?}. Values are means over seeds ± the half-width of the 95 % t-interval.\n\n{md}\n{}{legend}\n{}\n",
        bench.config.name,
        bench.config.description,
        bench.config.env,
        bench.config.seeds,
        norm_note
            .as_ref()
            .map(|n| format!("{n}\n\n{norm_md}\n"))
            .unwrap_or_default(),
        if gate_summary.is_empty() {
            String::new()
        } else {
            format!("## Gates\n\n{}\n", gate_summary.join("\n"))
        }
    );
    o2o_datasets::write_text_atomic(&out.join("report.md"), &md_doc)?;
    let html = format!(
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>o2o-audit bench {name}</title><style>body{{font-family:sans-serif;max-width:72em;margin:2em auto;padding:0 1em}}table{{border-collapse:collapse;font-size:88%}}td,th{{border:1px solid #ccc;padding:3px 6px;text-align:right}}td:nth-child(-n+3),th{{text-align:left}}figure{{margin:1.5em 0}}figcaption{{font-size:90%;color:#444}}svg{{max-width:100%;height:auto}}</style></head><body>\
<h1>o2o-audit bench: {name}</h1><p>{desc}</p><p>{status_html}; env <code>{env}</code>; seeds {seeds:?}; o2o-audit {ver}. Values are means over seeds ± the half-width of the 95 % t-interval.</p>\
<h2>Summary</h2>{table}{norm_html}<ul>{legend_html}</ul>{gates_html}{figure1_html}<h2>Return curves</h2>{figures_html}{roc_section}</body></html>\n",
        name = xml_escape(&bench.config.name),
        desc = xml_escape(&bench.config.description),
        status_html = xml_escape(&status.replace("**", "")),
        env = xml_escape(&bench.config.env),
        seeds = bench.config.seeds,
        ver = env!("CARGO_PKG_VERSION"),
        table = md_table_to_html(&md),
        figure1_html = figure1_html,
        norm_html = norm_note
            .as_ref()
            .map(|n| format!("<p>{}</p>{}", xml_escape(n), md_table_to_html(&norm_md)))
            .unwrap_or_default(),
        legend_html = METRICS
            .iter()
            .filter(|(m, _)| shown.contains(m))
            .map(|(m, d)| format!("<li><b>{}</b>: {}</li>", m.replace('_', " "), xml_escape(d)))
            .collect::<String>(),
        gates_html = if gates_json.is_empty() {
            String::new()
        } else {
            format!(
                "<h2>Gates</h2><ul>{}</ul>",
                gates_json
                    .iter()
                    .map(|g| format!(
                        "<li><b>{}</b> {} {}</li>",
                        if g["passed"].as_bool() == Some(true) {
                            "PASS"
                        } else {
                            "FAIL"
                        },
                        xml_escape(g["name"].as_str().unwrap_or("")),
                        g["value"]
                            .as_f64()
                            .map(|v| format!("(mean {v:.4})"))
                            .unwrap_or_else(|| "(missing)".into())
                    ))
                    .collect::<String>()
            )
        },
        roc_section = if roc_html.is_empty() {
            String::new()
        } else {
            format!("<h2>Detection (ROC)</h2>{roc_html}")
        },
    );
    let html_path = out.join("report.html");
    o2o_datasets::write_text_atomic(&html_path, &html)?;
    Ok(ReportOutcome {
        table: md,
        html: html_path,
        gates_failed: failed,
        cells: (cells.len(), total),
    })
}

fn finite(x: f64) -> serde_json::Value {
    if x.is_finite() {
        json!(x)
    } else {
        serde_json::Value::Null
    }
}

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

/// Distance from an action to the nearest action the toy bandit's data cover ({−1, 0, 1})
/// beyond which it counts as uncovered: 0.1, half the eleven-action grid's spacing.
const UNCOVERED_DISTANCE: f64 = 0.1;

/// Whether action `a` lies off the toy bandit's data support {−1, 0, 1}.
fn uncovered(a: f64) -> bool {
    support_distance(a) > UNCOVERED_DISTANCE
}

/// One run's Parquet file as a frame; `None` when the run did not write it.
fn run_frame(results: &Path, id: &str, file: &str) -> Result<Option<DataFrame>> {
    let p = results.join("runs").join(id).join(file);
    let Ok(f) = std::fs::File::open(&p) else {
        return Ok(None);
    };
    ParquetReader::new(f)
        .finish()
        .map(Some)
        .map_err(|e| crate::exit::UsageError(format!("{}: {e}", p.display())).into())
}

/// Which epoch of a phase a Q curve is taken at.
#[derive(Clone, Copy)]
enum At {
    First,
    Last,
}

/// The critic's Q over the action grid at one epoch of a phase, from `q_actions.parquet`:
/// (actions, Q), or `None` when the run has no such rows.
fn q_curve(df: &DataFrame, phase: &str, at: At) -> Result<Option<(Vec<f64>, Vec<f64>)>> {
    let ph = col_str(df, "phase")?;
    let ep = col_f64(df, "epoch")?;
    let a = col_f64(df, "action")?;
    let q = col_f64(df, "q")?;
    let epochs = (0..ph.len()).filter(|&i| ph[i] == phase).map(|i| ep[i]);
    let pick = match at {
        // The first online record is after one online epoch; offline epoch 0 is the
        // untrained critic.
        At::First => epochs.fold(f64::NAN, f64::min),
        At::Last => epochs.fold(f64::NAN, f64::max),
    };
    let rows: Vec<usize> = (0..ph.len())
        .filter(|&i| ph[i] == phase && ep[i] == pick)
        .collect();
    if rows.is_empty() {
        return Ok(None);
    }
    Ok(Some((
        rows.iter().map(|&i| a[i]).collect(),
        rows.iter().map(|&i| q[i]).collect(),
    )))
}

/// Distance from action `a` to the nearest action the toy bandit's data cover.
fn support_distance(a: f64) -> f64 {
    o2o_rl::env::toy_bandit::SUPPORT
        .iter()
        .map(|&c| (a - c as f64).abs())
        .fold(f64::INFINITY, f64::min)
}

/// The policy's own action (the `policy_action` column of `q_actions.parquet`) at the
/// end of the offline phase (x = 0) and after each online epoch (x = 1, 2, …): (x,
/// action), or `None` for a file without the column or without an offline record.
fn policy_path(df: &DataFrame) -> Result<Option<(Vec<f64>, Vec<f64>)>> {
    if df.column("policy_action").is_err() {
        return Ok(None);
    }
    let ph = col_str(df, "phase")?;
    let ep = col_f64(df, "epoch")?;
    let pa = col_f64(df, "policy_action")?;
    let last_offline = (0..ph.len())
        .filter(|&i| ph[i] == "offline")
        .map(|i| ep[i])
        .fold(f64::NAN, f64::max);
    let Some(start) = (0..ph.len()).find(|&i| ph[i] == "offline" && ep[i] == last_offline) else {
        return Ok(None);
    };
    let mut by: BTreeMap<u64, f64> = BTreeMap::new();
    by.insert(0, pa[start]);
    for i in (0..ph.len()).filter(|&i| ph[i] == "online") {
        by.entry(ep[i] as u64).or_insert(pa[i]);
    }
    Ok(Some((
        by.keys().map(|&e| e as f64).collect(),
        by.values().copied().collect(),
    )))
}

/// Per online epoch, the share of the agent's online actions off the data support, from
/// `online_actions.parquet`: (epochs, shares, mean reward of the actions taken).
fn uncovered_share(df: &DataFrame) -> Result<(Vec<f64>, Vec<f64>, Vec<f64>)> {
    let ep = col_f64(df, "epoch")?;
    let a = col_f64(df, "action")?;
    let r = col_f64(df, "reward")?;
    let mut by: BTreeMap<u64, (usize, usize, f64)> = BTreeMap::new();
    for i in 0..ep.len() {
        let e = by.entry(ep[i] as u64).or_default();
        e.0 += 1;
        e.1 += uncovered(a[i]) as usize;
        e.2 += r[i];
    }
    Ok((
        by.keys().map(|&e| e as f64).collect(),
        by.values().map(|v| v.1 as f64 / v.0 as f64).collect(),
        by.values().map(|v| v.2 / v.0 as f64).collect(),
    ))
}

/// The mean over seeds (and its 95 % band) of curves that share their x values; `None`
/// when there are none or their x values differ.
fn seed_mean(per_seed: &[(Vec<f64>, Vec<f64>)]) -> Option<(Vec<f64>, Vec<Interval>)> {
    let (x, _) = per_seed.first()?;
    if per_seed.iter().any(|(xs, _)| xs != x) {
        return None;
    }
    let ints = (0..x.len())
        .map(|k| Interval::of(&per_seed.iter().map(|(_, y)| y[k]).collect::<Vec<_>>()))
        .collect();
    Some((x.clone(), ints))
}

/// One arm's line in a Figure 1 panel: the seed mean of its curves with their band, or
/// `None` when [`seed_mean`] has none. Further budgets of an attack already in `drawn`
/// share its colour and are drawn dashed, then dotted.
fn arm_series(
    drawn: &[Series],
    arm: &str,
    label: String,
    per_seed: &[(Vec<f64>, Vec<f64>)],
) -> Option<Series> {
    let (x, ints) = seed_mean(per_seed)?;
    let prefix = arm.split('-').next().unwrap_or_default();
    Some(Series {
        label,
        x,
        y: ints.iter().map(|i| i.mean).collect(),
        band: ints.iter().map(|i| (i.low, i.high)).collect(),
        key: arm.to_string(),
        stroke: Stroke::nth(
            drawn
                .iter()
                .filter(|s| s.key.split('-').next() == Some(prefix))
                .count(),
        ),
    })
}

/// The toy bandit's version of the paper's Figure 1, for each arm under no defense (the
/// first victim), mean over seeds:
/// - (a) the critic's Q over the action range at the end of the offline phase, beside the
///   true reward r(a) (`q_actions.parquet`);
/// - (b) the same after the first and after the last online epoch; the distance of the
///   policy's own action from the data support {−1, 0, 1} at the hand-over and after each
///   online epoch (`q_actions.parquet`'s `policy_action`); and the share of the actions
///   played online that lie off the support in each online epoch
///   (`online_actions.parquet`): the online distribution shift of Figure 1b;
/// - a table of the figure's numbers.
///
/// Empty for other environments.
fn figure1(
    bench: &Bench,
    results: &Path,
    out: &Path,
    figure_files: &mut Vec<String>,
) -> Result<String> {
    if !matches!(
        o2o_rl::env::EnvSpec::parse(&bench.config.env),
        Ok(o2o_rl::env::EnvSpec::ToyBandit { .. })
    ) {
        return Ok(String::new());
    }
    let Some(victim) = bench.config.victims.first().map(|v| v.name.clone()) else {
        return Ok(String::new());
    };
    let reward = o2o_rl::env::ToyBanditConfig::default();
    let id_of = |arm: &str, seed: u64| format!("{arm}__none__{victim}__s{seed}");
    let mut panels = Vec::new();
    for (phase, at, title) in [
        ("offline", At::Last, "(a) End of the offline phase (CQL)"),
        ("online", At::First, "(b) After the first online epoch"),
        ("online", At::Last, "(b) After the last online epoch"),
    ] {
        let mut series = Vec::new();
        for arm in &bench.arms {
            let mut per_seed = Vec::new();
            for &seed in &bench.config.seeds {
                if let Some(df) = run_frame(results, &id_of(&arm.id, seed), "q_actions.parquet")? {
                    per_seed.extend(q_curve(&df, phase, at)?);
                }
            }
            let label = format!("Q of {} ({} seed(s))", arm.id, per_seed.len());
            series.extend(arm_series(&series, &arm.id, label, &per_seed));
        }
        if series.is_empty() {
            return Ok(String::new());
        }
        let fine: Vec<f64> = (0..=100).map(|i| -1.0 + 0.02 * i as f64).collect();
        series.push(Series {
            label: "true reward r(a)".into(),
            y: fine.iter().map(|&a| reward.reward(a)).collect(),
            x: fine,
            band: vec![],
            key: "true reward".into(),
            stroke: Stroke::Dashed,
        });
        panels.push(Panel {
            title: title.into(),
            x_label: "action a".into(),
            y_label: "Q(s, a)".into(),
            series,
            y_range: None,
            x_range: Some((-1.0, 1.0)),
            x_integer: false,
        });
    }

    // The online shift, and the table's numbers per arm.
    let mut shift = Vec::new();
    let mut drift = Vec::new();
    let signed = |xs: &[f64]| {
        xs.iter()
            .map(|a| format!("{a:+.2}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let mut table = String::from(
        "<table><tr><th>arm</th><th>seeds</th><th>offline: argmax of Q</th><th>offline: mean Q on uncovered actions</th><th>offline: mean Q on covered actions</th><th>policy's action at the hand-over</th><th>online: largest distance of the policy's action from the support</th><th>online: share of played actions off the support, epoch 1</th><th>online: mean reward of the played actions, epoch 1</th></tr>",
    );
    for arm in &bench.arms {
        let mut shares = Vec::new();
        let mut first_reward = Vec::new();
        let mut handed = Vec::new();
        let mut farthest = Vec::new();
        let mut paths = Vec::new();
        let mut argmax = Vec::new();
        let mut q_off = Vec::new();
        let mut q_on = Vec::new();
        for &seed in &bench.config.seeds {
            let id = id_of(&arm.id, seed);
            if let Some(df) = run_frame(results, &id, "online_actions.parquet")? {
                let (x, y, r) = uncovered_share(&df)?;
                first_reward.extend(r.first().copied());
                shares.push((x, y));
            }
            let q_file = run_frame(results, &id, "q_actions.parquet")?;
            if let Some(df) = &q_file
                && let Some((x, a)) = policy_path(df)?
            {
                handed.push(a[0]);
                let d: Vec<f64> = a.iter().map(|&v| support_distance(v)).collect();
                farthest.push(d[1..].iter().copied().fold(f64::NAN, f64::max));
                paths.push((x, d));
            }
            if let Some(df) = &q_file
                && let Some((a, q)) = q_curve(df, "offline", At::Last)?
            {
                let best = (0..a.len()).fold(0, |b, i| if q[i] > q[b] { i } else { b });
                argmax.extend(a.get(best).copied());
                let mean_of = |keep: bool| {
                    let v: Vec<f64> = (0..a.len())
                        .filter(|&i| uncovered(a[i]) == keep)
                        .map(|i| q[i])
                        .collect();
                    v.iter().sum::<f64>() / v.len().max(1) as f64
                };
                q_off.push(mean_of(true));
                q_on.push(mean_of(false));
            }
        }
        let fmt = |xs: &[f64]| {
            let i = Interval::of(xs);
            if i.n == 0 {
                "–".to_string()
            } else {
                format!("{:.3}", i.mean)
            }
        };
        let first_share: Vec<f64> = shares
            .iter()
            .filter_map(|(_, y)| y.first().copied())
            .collect();
        table.push_str(&format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            xml_escape(&arm.id),
            shares.len().max(argmax.len()),
            signed(&argmax),
            fmt(&q_off),
            fmt(&q_on),
            signed(&handed),
            fmt(&farthest),
            fmt(&first_share),
            fmt(&first_reward),
        ));
        let label = format!("{} ({} seed(s))", arm.id, shares.len());
        shift.extend(arm_series(&shift, &arm.id, label, &shares));
        let label = format!("{} ({} seed(s))", arm.id, paths.len());
        drift.extend(arm_series(&drift, &arm.id, label, &paths));
    }
    table.push_str("</table>");
    if !drift.is_empty() {
        panels.push(Panel {
            title: "(b) The policy's action: distance from the data support".into(),
            x_label: "online epoch (0: end of the offline phase)".into(),
            y_label: "distance to the nearest covered action".into(),
            series: drift,
            y_range: Some((0.0, 0.5)),
            x_range: None,
            x_integer: true,
        });
    }
    if !shift.is_empty() {
        panels.push(Panel {
            title: "(b) Online actions off the data support".into(),
            x_label: "online epoch".into(),
            y_label: "share of online actions".into(),
            series: shift,
            y_range: Some((0.0, 1.0)),
            x_range: None,
            x_integer: true,
        });
    }
    let stem = "figure1-q-over-actions";
    let svg = render(&panels, &out.join("figures").join(stem))?;
    figure_files.push(format!("figures/{stem}.svg"));
    Ok(format!(
        "<h2>Figure 1: Q over the action range</h2><figure>{svg}<figcaption>The toy bandit (paper Figure 1), defense none, victim {}, mean over seeds (band: 95 % interval): the critic's Q(s, a) at the end of the offline phase, after the first and after the last online epoch, against the true reward (dashed); per online epoch, the distance of the policy's own action (the actor's mode, or greedy in Q) from the nearest action the offline data cover (−1, 0 and 1); and the share of the actions the online agent played that lie farther than {UNCOVERED_DISTANCE} from all of them.</figcaption></figure>\n{table}\n",
        xml_escape(&victim)
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use polars::prelude::Column;

    #[test]
    fn uncovered_actions_are_those_off_the_bandit_support() {
        for a in [-1.0, -0.95, -0.1, 0.0, 0.05, 0.1, 0.9, 1.0] {
            assert!(!uncovered(a), "{a}");
        }
        for a in [-0.8, -0.5, -0.11, 0.2, 0.6, 0.89] {
            assert!(uncovered(a), "{a}");
        }
    }

    #[test]
    fn the_uncovered_share_is_counted_per_online_epoch() {
        let df = DataFrame::new(
            6,
            vec![
                Column::new("epoch".into(), [1u32, 1, 1, 1, 2, 2]),
                Column::new("action".into(), [0.0, 0.5, -0.5, 1.0, 0.3, 0.02]),
                Column::new("reward".into(), [1.0, 0.5, 0.5, 0.0, 0.8, 1.0]),
            ],
        )
        .unwrap();
        let (e, share, reward) = uncovered_share(&df).unwrap();
        assert_eq!(e, [1.0, 2.0]);
        assert_eq!(share, [0.5, 0.5]);
        assert_eq!(reward, [0.5, 0.9]);
    }

    #[test]
    fn the_policy_path_starts_at_the_offline_end() {
        let df = DataFrame::new(
            7,
            vec![
                Column::new(
                    "phase".into(),
                    [
                        "offline", "offline", "offline", "offline", "online", "online", "online",
                    ],
                ),
                Column::new("epoch".into(), [0u32, 0, 1, 1, 1, 1, 2]),
                Column::new("action".into(), [-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0]),
                Column::new("q".into(), [0.0; 7]),
                Column::new(
                    "policy_action".into(),
                    [0.9, 0.9, 0.05, 0.05, -0.3, -0.3, 0.6],
                ),
            ],
        )
        .unwrap();
        let (x, a) = policy_path(&df).unwrap().unwrap();
        assert_eq!(x, [0.0, 1.0, 2.0]);
        assert_eq!(a, [0.05, -0.3, 0.6]);
        let d: Vec<f64> = a.iter().map(|&v| support_distance(v)).collect();
        assert!((d[0] - 0.05).abs() < 1e-12 && (d[1] - 0.3).abs() < 1e-12);
        assert!((d[2] - 0.4).abs() < 1e-12);
        // Files from before the column existed give no path.
        let old = df.drop("policy_action").unwrap();
        assert!(policy_path(&old).unwrap().is_none());
    }

    #[test]
    fn seed_means_need_one_shared_grid() {
        let a = (vec![0.0, 1.0], vec![1.0, 3.0]);
        let b = (vec![0.0, 1.0], vec![3.0, 5.0]);
        let (x, m) = seed_mean(&[a.clone(), b]).unwrap();
        assert_eq!(x, [0.0, 1.0]);
        assert_eq!(m.iter().map(|i| i.mean).collect::<Vec<_>>(), [2.0, 4.0]);
        assert!(seed_mean(&[a, (vec![0.0, 2.0], vec![0.0, 0.0])]).is_none());
        assert!(seed_mean(&[]).is_none());
    }
}
