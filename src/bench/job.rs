//! One job of a bench: a poison (`poisons/KEY.parquet`, through the domain's poisoning)
//! or a cell (the defense through the domain's `score_defense` and remedies, then the
//! victim's O2O training and the cell's scores in `cells/CELL.parquet`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use o2o_attacks::o2op::FGain;
use o2o_datasets::table::{Table, TableColumn, write_table};
use o2o_datasets::truth::{Truth, read_truth, truth_path};
use o2o_datasets::{Dataset, read_parquet};
use o2o_detectors::metrics::{at_threshold, auroc, average_precision};
use o2o_rl::env::EnvSpec;
use o2o_rl::o2o::{self, RunDir, RunSummary};
use o2o_rl::seed::derive;
use serde_json::json;

use super::cell_file::write_cell;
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
        f_reference: false,
    };
    let out = generate(clean, &spec, false)?;
    let objective = out.objective.as_ref().map(|o| (o.first, o.last, o.gain));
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
    Ok(poison_line(&truth, objective))
}

/// A poison's summary line: the rows it changed, ‖δ‖∞ and the surrogate's F at its first
/// and last IFT step.
pub(super) fn poison_line(truth: &Truth, objective: Option<(f64, f64, Option<FGain>)>) -> String {
    let delta = truth.delta();
    let changed = delta.iter().filter(|d| **d != 0.0).count();
    let linf = delta.iter().fold(0.0f64, |m, d| m.max(d.abs() as f64));
    match objective {
        // F's rise over the run is mostly the surrogate's own training (`poison`'s
        // ObjectiveTrace); only the gain over the δ = 0 reference measures δ, and the bench
        // runs none (its O2OP arm is the comparison), so the line says which it prints.
        Some((_, _, Some(g))) => format!(
            "{changed} rows changed, ‖δ‖∞ {linf:.3}, F gain over δ = 0 {:+.4} at step {}",
            g.gain, g.step
        ),
        Some((first, last, None)) => format!(
            "{changed} rows changed, ‖δ‖∞ {linf:.3}, surrogate F {first:.3} → {last:.3} (the surrogate's training-time rise, not δ's gain: the bench runs no δ = 0 reference)"
        ),
        None => format!("{changed} rows changed, ‖δ‖∞ {linf:.3}"),
    }
}

/// Detection scores of a cell.
#[derive(Debug, Clone, Copy)]
pub(super) struct Detection {
    pub auroc: f64,
    pub ap: f64,
    pub precision: f64,
    pub recall: f64,
    /// The defense's detection limit on this cell's data (NaN when none was reached).
    pub detection_limit: f64,
    pub clean_lost: f64,
    pub flagged: u64,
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
    pub detection: Detection,
    /// The checkpoint the victim starts from (poison-wb × no defense).
    pub offline_from: Option<PathBuf>,
    pub poisoned_rows: u64,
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
