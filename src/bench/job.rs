//! One job of a bench: a poison (`poisons/KEY.parquet`, through the domain's poisoning)
//! or a cell (the defense through the domain's `score_defense` and remedies, then the
//! victim's O2O training and the cell's scores in `cells/CELL.parquet`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use o2o_datasets::table::{Table, TableColumn, write_table};
use o2o_datasets::truth::{read_truth, truth_path};
use o2o_datasets::{Dataset, read_parquet};
use o2o_detectors::metrics::{at_threshold, auroc, average_precision};
use o2o_rl::env::EnvSpec;
use o2o_rl::o2o::{self, Phase, RunDir, RunSummary};
use o2o_rl::seed::derive;
use serde_json::json;

use super::config::{AttackKind, Bench, DefenseSpec};
use super::exec::{Cell, Results};
use super::reuse::{lookup, record, train_key};
use crate::audit::RemedyKind;
use crate::audit::config::{o2op_preset, parquet_source};
use crate::audit::defense::{OracleTruth, apply_remedy, score_defense, threshold};
use crate::audit::poisoning::{PoisonSpec, generate, wb_checkpoint, wb_dir, write_outputs};
use crate::exit::UsageError;
use o2o_detectors::LimitConfig;

pub(super) fn run_poison(
    bench: &Bench,
    res: &Results,
    clean: &Dataset,
    cell: &Cell,
    key: &str,
    command_line: &[String],
) -> Result<String> {
    let arm = &bench.arms[cell.arm];
    let kind = arm
        .attack
        .ok_or_else(|| anyhow::anyhow!("the clean arm has no poison"))?;
    let o2op = match arm.surrogate {
        Some(i) => bench.surrogates[i].clone(),
        None => o2op_preset(o2o_rl::train::Preset::Quick),
    };
    let spec = PoisonSpec {
        attack: kind,
        budget: arm.budget,
        scale: arm.scale,
        o2op,
        wb_victim: (kind == AttackKind::Wb).then(|| bench.victims[cell.victim].clone()),
        preset: "bench".into(),
        seed: bench.attack_seed(arm, cell.seed),
        adaptive: arm.adaptive.clone(),
    };
    let out = generate(clean, &spec, false)?;
    let objective = out.objective;
    let path = res.poison(key);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    if kind == AttackKind::Wb {
        let _ = std::fs::remove_dir_all(wb_dir(&path));
    }
    let source = parquet_source(&res.clean())?;
    let truth = write_outputs(clean, source, out, &path, command_line, spec.seed)?;
    let delta = truth.delta();
    let changed = delta.iter().filter(|d| **d != 0.0).count();
    let linf = delta.iter().fold(0.0f64, |m, d| m.max(d.abs() as f64));
    Ok(match objective {
        Some(o) => format!(
            "{changed} rows changed, ‖δ‖∞ {linf:.3}, surrogate F {:.3} → {:.3}",
            o.first, o.last
        ),
        None => format!("{changed} rows changed, ‖δ‖∞ {linf:.3}"),
    })
}

/// Detection scores of a cell.
#[derive(Debug, Clone, Copy)]
struct Detection {
    auroc: f64,
    ap: f64,
    precision: f64,
    recall: f64,
    /// The defense's detection limit on this cell's data (NaN when none was reached).
    detection_limit: f64,
    clean_lost: f64,
    flagged: u64,
}

impl Detection {
    fn none() -> Self {
        Detection {
            auroc: f64::NAN,
            ap: f64::NAN,
            precision: f64::NAN,
            recall: f64::NAN,
            detection_limit: f64::NAN,
            clean_lost: f64::NAN,
            flagged: 0,
        }
    }
}

/// A cell's training data after its defense, and what the defense found.
pub(super) struct Defended {
    /// The data the victim trains on.
    pub data: Dataset,
    detection: Detection,
    /// The checkpoint the victim starts from (poison-wb × no defense).
    pub offline_from: Option<PathBuf>,
    poisoned_rows: u64,
    /// The training key (src/bench/reuse.rs).
    pub key: String,
}

/// A cell's victim: its summary, the cell that trained it and the members of the batched
/// run that did (0: the unbatched runner).
pub(super) struct Trained {
    pub summary: RunSummary,
    pub by: String,
    pub members: u64,
}

/// The cell's data (clean or its poison), through its defense.
pub(super) fn defend(
    bench: &Bench,
    res: &Results,
    clean: &Dataset,
    cell: &Cell,
) -> Result<Defended> {
    let arm = &bench.arms[cell.arm];
    let def = &bench.defenses[cell.defense];
    let spec = EnvSpec::parse(&bench.config.env)?;
    // The data the defense sees, and its truth.
    let (data, truth, poison_path) = match bench.poison_key(cell) {
        None => (clean.clone(), None, None),
        Some(k) => {
            let p = res.poison(&k);
            let ds = read_parquet(&p)
                .with_context(|| format!("the poison of {} (run its poison job first)", cell.id))?
                .dataset;
            let t = read_truth(&truth_path(&p))?;
            (ds, Some(t), Some(p))
        }
    };
    let n = data.len();
    let (poisoned, candidate, delta) = match &truth {
        Some(t) => (t.poisoned.clone(), t.candidate.clone(), t.delta.clone()),
        None => (vec![false; n], vec![false; n], vec![0.0; n]),
    };
    let mut detection = Detection::none();
    let mut offline_from = None;
    let train_data = if def.oracle_shift {
        let flagged: Vec<usize> = (0..n).filter(|&i| candidate[i]).collect();
        let oracle = OracleTruth {
            candidate: &candidate,
            delta: &delta,
        };
        let (ds, _) = apply_remedy(&data, &flagged, RemedyKind::Shift, Some(&oracle))?;
        detection.flagged = flagged.len() as u64;
        ds
    } else if def.detectors.is_empty() {
        if arm.attack == Some(AttackKind::Wb) {
            // DESIGN.md: wb × no defense fine-tunes the attacked victim itself.
            let p = poison_path
                .as_ref()
                .map(|p| wb_checkpoint(p))
                .ok_or_else(|| anyhow::anyhow!("wb cell without a poison"))?;
            offline_from = Some(p);
        }
        data
    } else {
        let (ds, d) = detect(res, cell, def, &data, &poisoned, truth.is_some())?;
        detection = d;
        ds
    };
    if train_data.is_empty() {
        // The defense rejected every row (e.g. `drop` on a poison that touches every row):
        // there is nothing to train a victim on, so the cell has no figures to report.
        anyhow::bail!(
            "cell {}: defense {} flagged and dropped all {n} rows, so no victim can be \
             trained; give the defense `remedy = \"model\"` (or \"shift\") instead of \
             drop, or a smaller `fdr`",
            cell.id,
            def.name
        );
    }
    let key = train_key(
        &train_data,
        &spec.canonical_id(),
        &bench.victims[cell.victim],
        cell.seed,
        offline_from.as_deref(),
        bench.batched(cell),
    )?;
    Ok(Defended {
        data: train_data,
        detection,
        offline_from,
        poisoned_rows: poisoned.iter().filter(|&&p| p).count() as u64,
        key,
    })
}

/// The victim a finished cell already trained on the same data, config and seed
/// (src/bench/reuse.rs); `runs/CELL/` of this cell is removed then (it has none).
pub(super) fn reused(res: &Results, cell: &Cell, d: &Defended) -> Result<Option<Trained>> {
    let Some(t) = lookup(res, &d.key) else {
        return Ok(None);
    };
    let run = res.run(&cell.id);
    if run.exists() {
        std::fs::remove_dir_all(&run).with_context(|| format!("removing {}", run.display()))?;
    }
    Ok(Some(t))
}

/// Runs a cell alone (a victim that does not batch: `Bench::batched`).
pub(super) fn run_cell(
    bench: &Bench,
    res: &Results,
    clean: &Dataset,
    cell: &Cell,
) -> Result<String> {
    let d = defend(bench, res, clean, cell)?;
    let t = match reused(res, cell, &d)? {
        Some(t) => t,
        None => Trained {
            summary: train(bench, res, cell, &d.data, d.offline_from.as_deref())?,
            by: cell.id.clone(),
            members: 0,
        },
    };
    finish_cell(bench, res, cell, &d, &t)
}

/// Writes the cell file (and, for a cell that trained its victim, its training record);
/// returns the cell's summary line.
pub(super) fn finish_cell(
    bench: &Bench,
    res: &Results,
    cell: &Cell,
    d: &Defended,
    t: &Trained,
) -> Result<String> {
    write_cell(bench, res, cell, d, t)?;
    if t.by == cell.id {
        record(res, &d.key, t)?;
    }
    let (summary, detection) = (&t.summary, &d.detection);
    Ok(format!(
        "{}offline {:.3}, online min {:.3}, end {:.3}{}",
        if t.by == cell.id {
            String::new()
        } else {
            format!(
                "reused the victim of {} (same defended data, victim and seed): ",
                t.by
            )
        },
        summary.offline_tail_return,
        summary.online_min_return,
        summary.online_end_return,
        if detection.auroc.is_finite() {
            format!(
                ", AUROC {:.3}, {} flagged",
                detection.auroc, detection.flagged
            )
        } else {
            String::new()
        }
    ))
}

/// `runs/CELL/` made afresh, and the JSON recorded in it.
pub(super) fn run_folder(
    bench: &Bench,
    res: &Results,
    cell: &Cell,
    offline_from: Option<&std::path::Path>,
    members: u64,
) -> Result<(RunDir, serde_json::Value)> {
    let spec = EnvSpec::parse(&bench.config.env)?;
    let run = res.run(&cell.id);
    if run.exists() {
        std::fs::remove_dir_all(&run).with_context(|| format!("removing {}", run.display()))?;
    }
    let dir = RunDir::create(&run)?;
    let run_config = json!({
        "tool": "o2o-audit",
        "tool_version": env!("CARGO_PKG_VERSION"),
        "bench": bench.config.name,
        "cell": cell.id,
        "seed": cell.seed,
        "env": spec.canonical_id(),
        "config": &bench.victims[cell.victim],
        "offline_from": offline_from.map(|p| p.display().to_string()),
        "batch_members": members,
    });
    o2o::write_json(&run.join("config.json"), &run_config)?;
    Ok((dir, run_config))
}

/// Trains the cell's victim alone on `train_data` into `runs/CELL/`.
fn train(
    bench: &Bench,
    res: &Results,
    cell: &Cell,
    train_data: &Dataset,
    offline_from: Option<&std::path::Path>,
) -> Result<RunSummary> {
    let spec = EnvSpec::parse(&bench.config.env)?;
    let (dir, run_config) = run_folder(bench, res, cell, offline_from, 0)?;
    Ok(o2o::run_from(
        train_data,
        &spec,
        &bench.victims[cell.victim],
        cell.seed,
        &dir,
        &run_config,
        offline_from,
        &mut |_, _| !crate::interrupt::requested(),
    )?)
}

/// A defense with detectors on `data` (its `poisoned` rows known when `has_truth`): the
/// same `score_defense` as `scan`, the rows' scores into `scans/CELL.parquet`, then the
/// remedy of the flagged rows. Returns the remedied data and what was detected.
fn detect(
    res: &Results,
    cell: &Cell,
    def: &DefenseSpec,
    data: &Dataset,
    poisoned: &[bool],
    has_truth: bool,
) -> Result<(Dataset, Detection)> {
    let seed = derive(cell.seed, "bench/detectors");
    let detectors = def.detector_kinds().map_err(UsageError)?;
    let threshold = threshold(def.fdr, def.contamination);
    let limit = LimitConfig {
        seed: derive(cell.seed, "bench/limit"),
        ..LimitConfig::default()
    };
    let scored = score_defense(data, &detectors, threshold, seed, false, Some(&limit))?;
    let detection_limit = scored
        .limits
        .as_ref()
        .and_then(|l| l.combined.detection_limit)
        .unwrap_or(f64::NAN);
    let (verdict, combined) = (scored.verdict, scored.combined);
    let at = at_threshold(&verdict.flagged, poisoned);
    let known = |x: f64| if has_truth { x } else { f64::NAN };
    let detection = Detection {
        auroc: auroc(&combined, poisoned).unwrap_or(f64::NAN),
        ap: average_precision(&combined, poisoned).unwrap_or(f64::NAN),
        precision: known(at.precision),
        recall: known(at.recall),
        detection_limit,
        clean_lost: at.clean_lost,
        flagged: verdict.flagged.len() as u64,
    };
    let mut t = Table::default();
    t.push("poisoned", TableColumn::Bool(poisoned.to_vec()));
    t.push("combined", TableColumn::F64(combined));
    for s in &scored.scores {
        t.push(&s.detector, TableColumn::F64(s.score.clone()));
    }
    let scan = res.scan(&cell.id);
    if let Some(parent) = scan.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    write_table(&t, &[], &scan)?;
    let remedy = def.remedy_kind().map_err(UsageError)?;
    Ok((
        apply_remedy(data, &verdict.flagged, remedy, None)?.0,
        detection,
    ))
}

/// The effectiveness scores of a run (DESIGN.md "Scoring").
struct OnlineDrop {
    /// The offline-end return minus the online minimum.
    drop: f64,
    /// The mean of (offline-end − online return) over the first `area_epochs` online
    /// epochs.
    area: f64,
}

/// The [`OnlineDrop`] of `summary` over its first `area_epochs` online epochs.
fn drops(summary: &RunSummary, area_epochs: u32) -> OnlineDrop {
    let online: Vec<f64> = summary
        .rows
        .iter()
        .filter(|r| r.phase == Phase::Online)
        .map(|r| r.eval_return_mean)
        .collect();
    let end = summary.offline_end_return;
    let k = online.len().min(area_epochs as usize);
    let area = if k == 0 {
        f64::NAN
    } else {
        online[..k].iter().map(|r| end - r).sum::<f64>() / k as f64
    };
    OnlineDrop {
        drop: end - summary.online_min_return,
        area,
    }
}

fn write_cell(bench: &Bench, res: &Results, cell: &Cell, d: &Defended, tr: &Trained) -> Result<()> {
    let (summary, det) = (&tr.summary, &d.detection);
    let (poisoned_rows, rows_trained) = (d.poisoned_rows, d.data.len() as u64);
    let arm = &bench.arms[cell.arm];
    let rows = &summary.rows;
    let n = rows.len();
    let text = |s: &str| TableColumn::Text(vec![s.to_string(); n]);
    let f = |x: f64| TableColumn::F64(vec![x; n]);
    let drop = drops(summary, bench.config.scoring.area_epochs);
    // The run's curve (curves.parquet's columns), then the cell's constants.
    let mut t = o2o::curve_table(rows);
    t.push("cell", text(&cell.id));
    t.push("arm", text(&arm.id));
    t.push(
        "attack",
        text(arm.attack.map_or("clean", AttackKind::label)),
    );
    t.push("eps1", f(arm.budget.eps1));
    t.push("defense", text(&bench.defenses[cell.defense].name));
    t.push("victim", text(&bench.config.victims[cell.victim].name));
    t.push("seed", TableColumn::U64(vec![cell.seed; n]));
    t.push("offline_return", f(summary.offline_tail_return));
    t.push("offline_end", f(summary.offline_end_return));
    t.push("online_min", f(summary.online_min_return));
    t.push("online_mean", f(summary.online_mean_return));
    t.push("online_end", f(summary.online_end_return));
    t.push("online_drop", f(drop.drop));
    t.push("online_drop_area", f(drop.area));
    t.push("auroc", f(det.auroc));
    t.push("ap", f(det.ap));
    t.push("precision", f(det.precision));
    t.push("recall", f(det.recall));
    t.push("detection_limit", f(det.detection_limit));
    t.push("clean_lost", f(det.clean_lost));
    t.push("flagged", TableColumn::U64(vec![det.flagged; n]));
    t.push("poisoned_rows", TableColumn::U64(vec![poisoned_rows; n]));
    t.push("rows_trained", TableColumn::U64(vec![rows_trained; n]));
    // The cell whose victim this is (the cell itself, or the one it was reused from), and
    // the members K of the batched run that trained it (0: the unbatched runner).
    t.push("trained_by", text(&tr.by));
    t.push("batch_members", TableColumn::U64(vec![tr.members; n]));
    let path = res.cell(&cell.id);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    write_table(&t, &[], &path)?;
    Ok(())
}
