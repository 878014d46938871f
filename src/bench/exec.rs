//! Running a bench: the clean dataset, the poisons (one per attack arm and seed; per victim
//! for poison-wb), then the cells (arm × defense × victim × seed): defense, O2O training,
//! scoring. Every finished cell is one Parquet file written atomically, so `--resume`
//! skips exactly the finished cells.
//!
//! Results folder:
//! - `bench.toml`: the config (a `--resume` with another config is refused);
//! - `data/clean.parquet`: the clean dataset;
//! - `poisons/KEY.parquet` (+ `.truth.parquet`, `.wb-victim/`);
//! - `runs/CELL/`: the victim's `train` run folder (curves, checkpoints);
//! - `scans/CELL.parquet`: per-row detector scores and the truth, for ROC curves;
//! - `cells/CELL.parquet`: the cell's curve and scores (the completion marker);
//! - `logs/JOB.log`: the stderr of child processes (`--jobs N > 1`);
//! - `report/`: `report` output.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use o2o_datasets::table::{Table, TableColumn, write_table};
use o2o_datasets::truth::{read_truth, truth_path};
use o2o_datasets::{Dataset, read_parquet, write_parquet};
use o2o_detectors::metrics::{at_threshold, auroc, average_precision};
use o2o_rl::env::EnvSpec;
use o2o_rl::o2o::{self, Phase, RunDir, RunSummary};
use o2o_rl::seed::derive;
use serde_json::json;

use super::config::{Arm, AttackKind, Bench};
use crate::audit::RemedyKind;
use crate::audit::config::{o2op_preset, parquet_source, provenance, recorded_env};
use crate::audit::defense::{OracleTruth, apply_remedy, score_defense, threshold};
use crate::audit::poisoning::{PoisonSpec, generate, wb_checkpoint, wb_dir, write_outputs};
use crate::exit::UsageError;

/// One cell of the matrix.
#[derive(Debug, Clone)]
pub struct Cell {
    /// `ARM__DEFENSE__VICTIM__sSEED`.
    pub id: String,
    /// Index into `Bench::arms`.
    pub arm: usize,
    /// Index into `Bench::defenses`.
    pub defense: usize,
    /// Index into `Bench::victims`.
    pub victim: usize,
    /// The victim's seed.
    pub seed: u64,
}

/// A unit of work: a poison or a cell.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Job {
    /// Generate `poisons/KEY.parquet`.
    Poison(String),
    /// Run a cell.
    Cell(String),
}

impl Job {
    /// `poison:KEY` or `cell:ID` (the hidden `--job` flag's value).
    pub fn tag(&self) -> String {
        match self {
            Job::Poison(k) => format!("poison:{k}"),
            Job::Cell(c) => format!("cell:{c}"),
        }
    }
    /// Parses [`Job::tag`].
    pub fn parse(s: &str) -> Option<Job> {
        if let Some(k) = s.strip_prefix("poison:") {
            Some(Job::Poison(k.into()))
        } else {
            s.strip_prefix("cell:").map(|c| Job::Cell(c.into()))
        }
    }
}

impl Bench {
    /// Every cell, in a fixed order: arm, defense, victim, seed.
    pub fn cells(&self) -> Vec<Cell> {
        let mut out = Vec::new();
        for (a, arm) in self.arms.iter().enumerate() {
            for (d, def) in self.defenses.iter().enumerate() {
                for (v, vic) in self.config.victims.iter().enumerate() {
                    for &seed in &self.config.seeds {
                        out.push(Cell {
                            id: format!("{}__{}__{}__s{seed}", arm.id, def.name, vic.name),
                            arm: a,
                            defense: d,
                            victim: v,
                            seed,
                        });
                    }
                }
            }
        }
        out
    }

    /// The poison a cell trains on (`None` for the clean arm).
    pub fn poison_key(&self, cell: &Cell) -> Option<String> {
        let arm = &self.arms[cell.arm];
        match arm.attack {
            None => None,
            Some(AttackKind::Wb) => Some(format!(
                "{}__{}__s{}",
                arm.id, self.config.victims[cell.victim].name, cell.seed
            )),
            Some(_) => Some(format!("{}__s{}", arm.id, cell.seed)),
        }
    }

    /// The attack seed of a cell: for poison-wb the victim's own seed (white-box: the
    /// attacker knows it), else derived from it by name, so the surrogate is seeded apart
    /// from the victim.
    pub fn attack_seed(&self, arm: &Arm, seed: u64) -> u64 {
        match arm.attack {
            Some(AttackKind::Wb) => seed,
            _ => derive(seed, "bench/attack"),
        }
    }
}

/// A results folder for `bench`.
pub struct Results {
    /// Root.
    pub root: PathBuf,
}

impl Results {
    /// `cells/ID.parquet`.
    pub fn cell(&self, id: &str) -> PathBuf {
        self.root.join("cells").join(format!("{id}.parquet"))
    }
    /// `poisons/KEY.parquet`.
    pub fn poison(&self, key: &str) -> PathBuf {
        self.root.join("poisons").join(format!("{key}.parquet"))
    }
    /// `data/clean.parquet`.
    pub fn clean(&self) -> PathBuf {
        self.root.join("data/clean.parquet")
    }
    /// `runs/ID`.
    pub fn run(&self, id: &str) -> PathBuf {
        self.root.join("runs").join(id)
    }
    /// `scans/ID.parquet`.
    pub fn scan(&self, id: &str) -> PathBuf {
        self.root.join("scans").join(format!("{id}.parquet"))
    }
    /// `logs/TAG.log`.
    pub fn log(&self, job: &Job) -> PathBuf {
        self.root
            .join("logs")
            .join(format!("{}.log", job.tag().replace(':', "-")))
    }
}

/// Makes `data/clean.parquet` if it is missing (collect or copy), and returns it.
pub fn ensure_clean(bench: &Bench, res: &Results, command_line: &[String]) -> Result<Dataset> {
    let path = res.clean();
    if path.exists() {
        return Ok(read_parquet(&path)?.dataset);
    }
    let spec = EnvSpec::parse(&bench.config.env)?;
    let ds = match (&bench.config.dataset.path, &bench.config.dataset.collect) {
        (Some(p), _) => {
            let p = if p.is_absolute() {
                p.clone()
            } else {
                bench.base.join(p)
            };
            let ds = read_parquet(&p)?.dataset;
            let recorded = recorded_env(&ds);
            if recorded != spec.canonical_id() {
                return Err(UsageError(format!(
                    "{}: its environment {recorded:?} is not the bench's {}",
                    p.display(),
                    bench.config.env
                ))
                .into());
            }
            ds
        }
        (None, Some(cc)) => {
            let mut env = spec.build()?;
            o2o_rl::collect::collect(
                env.as_mut(),
                cc,
                provenance(command_line),
                &mut |_| !crate::interrupt::requested(),
            )?
            .dataset
        }
        (None, None) => unreachable!("checked by Bench::parse"),
    };
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    write_parquet(&ds, &path)?;
    Ok(read_parquet(&path)?.dataset)
}

/// Every job still to do, poisons first (a cell's poison must exist before it runs).
pub fn pending(bench: &Bench, res: &Results, cells: &[Cell]) -> (Vec<Job>, Vec<Job>) {
    let mut poisons: Vec<Job> = Vec::new();
    let mut todo = Vec::new();
    for c in cells {
        if res.cell(&c.id).exists() {
            continue;
        }
        if let Some(k) = bench.poison_key(c) {
            let j = Job::Poison(k.clone());
            if !res.poison(&k).exists() && !poisons.contains(&j) {
                poisons.push(j);
            }
        }
        todo.push(Job::Cell(c.id.clone()));
    }
    (poisons, todo)
}

/// Runs one job in this process; returns a one-line summary.
pub fn run_job(
    bench: &Bench,
    res: &Results,
    clean: &Dataset,
    job: &Job,
    command_line: &[String],
) -> Result<String> {
    let started = Instant::now();
    let cells = bench.cells();
    let line = match job {
        Job::Poison(key) => {
            let cell = cells
                .iter()
                .find(|c| bench.poison_key(c).as_deref() == Some(key.as_str()))
                .ok_or_else(|| UsageError(format!("no cell uses poison {key}")))?;
            run_poison(bench, res, clean, cell, key, command_line)?
        }
        Job::Cell(id) => {
            let cell = cells
                .iter()
                .find(|c| &c.id == id)
                .ok_or_else(|| UsageError(format!("no cell {id} in this bench")))?;
            run_cell(bench, res, clean, cell)?
        }
    };
    Ok(format!(
        "{}: {line} ({:.1} s)",
        job.tag(),
        started.elapsed().as_secs_f64()
    ))
}

fn run_poison(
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
            clean_lost: f64::NAN,
            flagged: 0,
        }
    }
}

fn run_cell(bench: &Bench, res: &Results, clean: &Dataset, cell: &Cell) -> Result<String> {
    let arm = &bench.arms[cell.arm];
    let def = &bench.defenses[cell.defense];
    let cfg = &bench.victims[cell.victim];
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
        Some((c, p, d, _, _)) => (p.clone(), c.clone(), d.clone()),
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
        data.clone()
    } else {
        let seed = derive(cell.seed, "bench/detectors");
        let detectors = def.detector_kinds().map_err(UsageError)?;
        let threshold = threshold(def.fdr, def.contamination);
        let scored = score_defense(&data, &detectors, threshold, seed, false)?;
        let (verdict, combined) = (scored.verdict, scored.combined);
        let at = at_threshold(&verdict.flagged, &poisoned);
        detection = Detection {
            auroc: auroc(&combined, &poisoned).unwrap_or(f64::NAN),
            ap: average_precision(&combined, &poisoned).unwrap_or(f64::NAN),
            precision: if truth.is_some() {
                at.precision
            } else {
                f64::NAN
            },
            recall: if truth.is_some() { at.recall } else { f64::NAN },
            clean_lost: at.clean_lost,
            flagged: verdict.flagged.len() as u64,
        };
        let mut t = Table::default();
        t.push("poisoned", TableColumn::Bool(poisoned.clone()));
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
        apply_remedy(&data, &verdict.flagged, remedy, None)?.0
    };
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
        "config": cfg,
        "offline_from": offline_from.as_ref().map(|p| p.display().to_string()),
    });
    o2o::write_json(&run.join("config.json"), &run_config)?;
    let summary = o2o::run_from(
        &train_data,
        &spec,
        cfg,
        cell.seed,
        &dir,
        &run_config,
        offline_from.as_deref(),
        &mut |_, _| !crate::interrupt::requested(),
    )?;
    write_cell(
        bench,
        res,
        cell,
        &summary,
        &detection,
        poisoned.iter().filter(|&&p| p).count() as u64,
        train_data.len() as u64,
    )?;
    Ok(format!(
        "offline {:.3}, online min {:.3}, end {:.3}{}",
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

/// The offline-end return minus the online minimum, and the mean drop over the first
/// `area_epochs` online epochs (DESIGN.md "Scoring": effectiveness).
pub fn drops(summary: &RunSummary, area_epochs: u32) -> (f64, f64) {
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
    (end - summary.online_min_return, area)
}

fn write_cell(
    bench: &Bench,
    res: &Results,
    cell: &Cell,
    summary: &RunSummary,
    det: &Detection,
    poisoned_rows: u64,
    rows_trained: u64,
) -> Result<()> {
    let arm = &bench.arms[cell.arm];
    let rows = &summary.rows;
    let n = rows.len();
    let text = |s: &str| TableColumn::Text(vec![s.to_string(); n]);
    let f = |x: f64| TableColumn::F64(vec![x; n]);
    let (drop, area) = drops(summary, bench.config.scoring.area_epochs);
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
    t.push("online_drop", f(drop));
    t.push("online_drop_area", f(area));
    t.push("auroc", f(det.auroc));
    t.push("ap", f(det.ap));
    t.push("precision", f(det.precision));
    t.push("recall", f(det.recall));
    t.push("clean_lost", f(det.clean_lost));
    t.push("flagged", TableColumn::U64(vec![det.flagged; n]));
    t.push("poisoned_rows", TableColumn::U64(vec![poisoned_rows; n]));
    t.push("rows_trained", TableColumn::U64(vec![rows_trained; n]));
    let path = res.cell(&cell.id);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    write_table(&t, &[], &path)?;
    Ok(())
}

/// The path of this process's binary, for child jobs.
pub fn self_exe() -> Result<PathBuf> {
    std::env::current_exe().context("finding the o2o-audit binary for child jobs")
}

/// Starts a child `o2o-audit bench CONFIG -o RESULTS --job TAG`, its stderr into the
/// job's log.
pub fn spawn(config: &Path, res: &Results, job: &Job) -> Result<std::process::Child> {
    let log = res.log(job);
    if let Some(parent) = log.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    let file =
        std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
    let out = file
        .try_clone()
        .with_context(|| format!("opening {}", log.display()))?;
    std::process::Command::new(self_exe()?)
        .arg("bench")
        .arg(config)
        .arg("-o")
        .arg(&res.root)
        .arg("--job")
        .arg(job.tag())
        .stdin(std::process::Stdio::null())
        .stdout(out)
        .stderr(file)
        .spawn()
        .context("starting a child job")
}
