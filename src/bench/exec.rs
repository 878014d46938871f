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
#[cfg(feature = "train")]
use std::time::Instant;

use anyhow::{Context, Result};
#[cfg(feature = "train")]
use o2o_datasets::{Dataset, read_parquet, write_parquet};
#[cfg(feature = "train")]
use o2o_rl::env::EnvSpec;
#[cfg(feature = "train")]
use o2o_rl::seed::derive;

#[cfg(feature = "train")]
use super::batch::run_batch;
#[cfg(feature = "train")]
use super::config::Arm;
use super::config::{AttackKind, Bench};
#[cfg(feature = "train")]
use super::job::{run_cell, run_poison};
#[cfg(feature = "train")]
pub use super::plan::{MAX_BATCH, MEMBER_BYTES, default_batch, job_cost, longest_first, pending};
#[cfg(feature = "train")]
pub use super::poison_batch::batch_poisons;
#[cfg(feature = "train")]
use super::poison_batch::run_poison_batch;
#[cfg(feature = "train")]
use crate::audit::config::{provenance, recorded_env};
#[cfg(feature = "train")]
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

/// A unit of work: a poison, a cell, or a batch of cells whose victims train in one
/// batched network.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Job {
    /// Generate `poisons/KEY.parquet`.
    Poison(String),
    /// Generate these poisons in one batched surrogate network (`o2op_batched`).
    Poisons(Vec<String>),
    /// Run a cell.
    Cell(String),
    /// Run these cells as one batched job (`o2o::run_batched`).
    Batch(Vec<String>),
}

impl Job {
    /// `poison:KEY`, `poisons:KEY,KEY,…`, `cell:ID` or `batch:ID,ID,…` (the hidden `--job`
    /// flag's value).
    pub fn tag(&self) -> String {
        match self {
            Job::Poison(k) => format!("poison:{k}"),
            Job::Poisons(ks) => format!("poisons:{}", ks.join(",")),
            Job::Cell(c) => format!("cell:{c}"),
            Job::Batch(cs) => format!("batch:{}", cs.join(",")),
        }
    }
    /// A short name for logs: the tag, or a batch's first cell (poison) and how many more.
    pub fn name(&self) -> String {
        let more = |kind: &str, xs: &[String]| {
            format!(
                "{kind}-{}+{}",
                xs.first().map(String::as_str).unwrap_or(""),
                xs.len().saturating_sub(1)
            )
        };
        match self {
            Job::Batch(cs) => more("batch", cs),
            Job::Poisons(ks) => more("poisons", ks),
            j => j.tag().replace(':', "-"),
        }
    }
    /// Parses [`Job::tag`].
    pub fn parse(s: &str) -> Option<Job> {
        let list = |xs: &str| -> Option<Vec<String>> {
            let xs: Vec<String> = xs.split(',').map(String::from).collect();
            (!xs.iter().any(String::is_empty)).then_some(xs)
        };
        if let Some(k) = s.strip_prefix("poison:") {
            Some(Job::Poison(k.into()))
        } else if let Some(ks) = s.strip_prefix("poisons:") {
            list(ks).map(Job::Poisons)
        } else if let Some(cs) = s.strip_prefix("batch:") {
            list(cs).map(Job::Batch)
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

    /// Whether the cell's victim trains in the batched runner: a victim that
    /// `o2o::batchable` takes (a poison-wb × no-defense victim too: it starts from the
    /// attacked victim's checkpoint, in a batched network of such members).
    #[cfg(feature = "train")]
    pub fn batched(&self, cell: &Cell) -> bool {
        EnvSpec::parse(&self.config.env)
            .is_ok_and(|spec| o2o_rl::o2o::batchable(&spec, &self.victims[cell.victim]))
    }

    /// Whether the cell's victim starts from the attacked victim's offline checkpoint
    /// (poison-wb × no defense; DESIGN.md).
    pub fn from_checkpoint(&self, cell: &Cell) -> bool {
        let (arm, def) = (&self.arms[cell.arm], &self.defenses[cell.defense]);
        arm.attack == Some(AttackKind::Wb) && def.detectors.is_empty() && !def.oracle_shift
    }

    /// The shard units of `cells` (indices into it): the cells of one batched victim and
    /// seed together (only they can share a trained victim), any other cell alone; in the
    /// order of their first cell. `--shard I/N` takes units I, I+N, …, whatever the batch
    /// size, so that every machine agrees on the split.
    #[cfg(feature = "train")]
    pub fn units(&self, cells: &[Cell]) -> Vec<Vec<usize>> {
        let mut units: Vec<Vec<usize>> = Vec::new();
        let mut group: Vec<((usize, u64, bool), usize)> = Vec::new();
        for (i, c) in cells.iter().enumerate() {
            if !self.batched(c) {
                units.push(vec![i]);
                continue;
            }
            let g = (c.victim, c.seed, self.from_checkpoint(c));
            match group.iter().find(|(h, _)| *h == g) {
                Some(&(_, u)) => units[u].push(i),
                None => {
                    group.push((g, units.len()));
                    units.push(vec![i]);
                }
            }
        }
        units
    }

    /// The attack seed of a cell: for poison-wb the victim's own seed (white-box: the
    /// attacker knows it), else derived from it by name, so the surrogate is seeded apart
    /// from the victim.
    #[cfg(feature = "train")]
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
    /// `bench.toml`.
    pub fn config(&self) -> PathBuf {
        self.root.join("bench.toml")
    }
    /// `cells/`.
    pub fn cells_dir(&self) -> PathBuf {
        self.root.join("cells")
    }
    /// `cells/ID.parquet`.
    pub fn cell(&self, id: &str) -> PathBuf {
        self.cells_dir().join(format!("{id}.parquet"))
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
    /// `logs/NAME.log` ([`Job::name`]).
    pub fn log(&self, job: &Job) -> PathBuf {
        self.root.join("logs").join(format!("{}.log", job.name()))
    }
}

/// Makes `data/clean.parquet` if it is missing (collect or copy), and returns it.
#[cfg(feature = "train")]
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
            o2o_rl::collect::collect(env.as_mut(), cc, provenance(command_line), &mut |_| {
                !crate::interrupt::requested()
            })?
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

/// Runs one job in this process; returns a one-line summary.
#[cfg(feature = "train")]
pub fn run_job(
    bench: &Bench,
    res: &Results,
    clean: &Dataset,
    job: &Job,
    command_line: &[String],
) -> Result<String> {
    let started = Instant::now();
    let cpu0 = cpu_seconds();
    let cells = bench.cells();
    let line = match job {
        Job::Poison(key) => {
            let cell = cells
                .iter()
                .find(|c| bench.poison_key(c).as_deref() == Some(key.as_str()))
                .ok_or_else(|| UsageError(format!("no cell uses poison {key}")))?;
            run_poison(bench, res, clean, cell, key, command_line)?
        }
        Job::Poisons(keys) => {
            let members = keys
                .iter()
                .map(|key| {
                    cells
                        .iter()
                        .find(|c| bench.poison_key(c).as_deref() == Some(key.as_str()))
                        .map(|c| (c, key.as_str()))
                        .ok_or_else(|| UsageError(format!("no cell uses poison {key}")))
                })
                .collect::<Result<Vec<_>, _>>()?;
            run_poison_batch(bench, res, clean, &members, command_line)?
        }
        Job::Cell(id) => {
            let cell = cells
                .iter()
                .find(|c| &c.id == id)
                .ok_or_else(|| UsageError(format!("no cell {id} in this bench")))?;
            if bench.batched(cell) {
                run_batch(bench, res, clean, &[cell])?
            } else {
                run_cell(bench, res, clean, cell)?
            }
        }
        Job::Batch(ids) => {
            let members = ids
                .iter()
                .map(|id| {
                    cells
                        .iter()
                        .find(|c| &c.id == id)
                        .ok_or_else(|| UsageError(format!("no cell {id} in this bench")))
                })
                .collect::<Result<Vec<_>, _>>()?;
            run_batch(bench, res, clean, &members)?
        }
    };
    Ok(format!(
        "{}: {line} ({:.1} s wall, {:.1} CPU-s)",
        job.name(),
        started.elapsed().as_secs_f64(),
        cpu_seconds() - cpu0
    ))
}

/// User + system CPU seconds of this process so far (0 where getrusage fails).
#[cfg(feature = "train")]
fn cpu_seconds() -> f64 {
    // SAFETY: getrusage writes into the zeroed struct it is given and reads nothing else.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) } != 0 {
        return 0.0;
    }
    let t = |tv: libc::timeval| tv.tv_sec as f64 + tv.tv_usec as f64 * 1e-6;
    t(ru.ru_utime) + t(ru.ru_stime)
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

#[cfg(all(test, feature = "train"))]
#[path = "exec_tests.rs"]
mod tests;
