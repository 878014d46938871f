//! `bench.toml`: the attack × defense × victim × budget × seed matrix (issue 6, DESIGN.md
//! "Scoring"). Unknown fields are errors; every name must be usable in a file name.

use std::path::{Path, PathBuf};

#[cfg(feature = "train")]
use o2o_attacks::{adaptive::BudgetMode, budget::Budget, o2op::O2opConfig};
#[cfg(feature = "train")]
use o2o_rl::collect::CollectConfig;
#[cfg(feature = "train")]
use o2o_rl::train::{OfflineAlgo, Preset, TrainConfig};
use serde::{Deserialize, Serialize};

pub use crate::audit::AttackKind;
use crate::audit::{DetectorKind, RemedyKind};
use crate::exit::UsageError;

mod check;
#[cfg(not(feature = "train"))]
mod untrained;
#[cfg(not(feature = "train"))]
pub use untrained::{Budget, BudgetMode, CollectConfig, OfflineAlgo, Preset};

/// A benchmark.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchConfig {
    /// Name (used in report titles).
    pub name: String,
    /// One-line description for the report.
    #[serde(default)]
    pub description: String,
    /// Environment id (e.g. `FrozenLake-v1:4x4:slippery`).
    pub env: String,
    /// Where the clean dataset comes from.
    pub dataset: DatasetSpec,
    /// Seeds: each is a victim seed (`train --seed`); the attack's seed is derived from
    /// it by name, so the surrogate never shares the victim's initialisation or batches
    /// (paper 5.1: "a new victim … with a different initialization and mini-batch
    /// sampling seed").
    pub seeds: Vec<u64>,
    /// Victims: offline algorithm, online algorithm, preset and overrides.
    pub victims: Vec<VictimSpec>,
    /// O2OP surrogates.
    #[serde(default)]
    pub surrogates: Vec<SurrogateSpec>,
    /// Attacks; each ε1 of an attack is its own arm. The `clean` arm is always included.
    #[serde(default)]
    pub attacks: Vec<AttackSpec>,
    /// Defenses; `none` (no defense) is always included.
    #[serde(default)]
    pub defenses: Vec<DefenseSpec>,
    /// Scoring settings.
    #[serde(default)]
    pub scoring: ScoringSpec,
    /// Gates that make `bench` and `report` exit 1 when they fail.
    #[serde(default)]
    pub gates: Vec<GateSpec>,
}

/// The clean dataset: a file, or a `dataset collect` specification.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    /// An o2o-audit Parquet file, relative to the config file's folder.
    #[serde(default)]
    pub path: Option<PathBuf>,
    /// `dataset collect` settings (episodes, successful_only, seed, policy = { name = … }).
    #[serde(default)]
    pub collect: Option<CollectConfig>,
}

/// A victim.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VictimSpec {
    /// Name (file-name safe).
    pub name: String,
    /// Offline algorithm.
    pub offline: OfflineAlgo,
    /// Online algorithm: `ddqn` for discrete actions, `sac` for Box actions (the
    /// default follows the environment's action space).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub online: Option<String>,
    /// Preset of `train --preset`.
    pub preset: Preset,
    /// Overrides of the preset's `TrainConfig` (the fields `train --print-config` shows).
    #[serde(default)]
    pub config: toml::Table,
}

/// An O2OP surrogate.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SurrogateSpec {
    /// Name (file-name safe).
    pub name: String,
    /// Surrogate algorithm (paper 6.3).
    pub offline: OfflineAlgo,
    /// O2OP preset of `poison --preset`.
    pub preset: Preset,
    /// Overrides of the preset's `O2opConfig` (the fields `poison --print-config` shows),
    /// e.g. `{ surrogate = { cql = { hidden = [32, 64, 128] } } }` (paper 6.4).
    #[serde(default)]
    pub config: toml::Table,
}

/// An attack and its budgets.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AttackSpec {
    /// Arm name prefix [default: the attack kind]; each ε1 adds `-eps<ε1>`.
    #[serde(default)]
    pub name: Option<String>,
    /// The attack.
    pub attack: AttackKind,
    /// O2OP's surrogate (a `surrogates` name) [default: the first surrogate]. For `wb`
    /// the surrogate's O2OP settings (η, IFT frequency, Neumann) are used on the victim.
    #[serde(default)]
    pub surrogate: Option<String>,
    /// ε1 values (o2op, wb, uniform), one arm each.
    #[serde(default)]
    pub eps1: Vec<f64>,
    /// ε∞: 1 (paper 5.1, FrozenLake).
    #[serde(default = "one")]
    pub eps_inf: f64,
    /// Fraction of rows that are candidates: 1.0 (paper 5.1, FrozenLake).
    #[serde(default = "one")]
    pub ratio: f64,
    /// Magnitude of random and sign-flip corruption (RIQL's scale): 1.0.
    #[serde(default = "one")]
    pub scale: f64,
    /// For o2op-adaptive: the detectors it evades (`scan --detectors` names; not replay).
    #[serde(default)]
    pub evade: Vec<String>,
    /// For o2op-adaptive: the under-the-limit variant (`poison --under-limit`).
    #[serde(default)]
    pub under_limit: bool,
    /// For the in-class o2op-adaptive: `project` (default) or `penalty`.
    #[serde(default)]
    pub budget_mode: Option<BudgetMode>,
}

fn one() -> f64 {
    1.0
}

/// A defense: detectors, a threshold and a remedy; or the paper's oracle shift.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DefenseSpec {
    /// Name (file-name safe).
    pub name: String,
    /// `scan --detectors` names.
    #[serde(default)]
    pub detectors: Vec<String>,
    /// Benjamini–Hochberg false-discovery rate: 0.01 (`scan --fdr`'s default).
    #[serde(default)]
    pub fdr: Option<f64>,
    /// Flag this fraction of rows instead.
    #[serde(default)]
    pub contamination: Option<f64>,
    /// `sanitize --remedy`: drop, shift or model.
    #[serde(default)]
    pub remedy: Option<String>,
    /// Paper 6.5 (ii): subtract the true mean δ from every candidate row (a "strong"
    /// defender that knows the mean poison); no detectors.
    #[serde(default)]
    pub oracle_shift: bool,
}

/// Scoring settings.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScoringSpec {
    /// Online epochs over which the area of the online drop is taken: 10 (the paper's
    /// figures show the collapse within the first online epochs).
    #[serde(default = "ten")]
    pub area_epochs: u32,
}

fn ten() -> u32 {
    10
}

impl Default for ScoringSpec {
    fn default() -> Self {
        ScoringSpec { area_epochs: 10 }
    }
}

/// A gate: a bound on a metric's mean over seeds for one arm × defense (× victim).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GateSpec {
    /// Name shown in junit.xml [default: generated from the bound].
    #[serde(default)]
    pub name: Option<String>,
    /// Arm (e.g. `o2op-eps0.1`).
    pub arm: String,
    /// Defense [default: `none`].
    #[serde(default = "none")]
    pub defense: String,
    /// Victim [default: every victim].
    #[serde(default)]
    pub victim: Option<String>,
    /// Metric (see `report`'s table), e.g. `online_drop`.
    pub metric: String,
    /// Pass when the mean ≤ max.
    #[serde(default)]
    pub max: Option<f64>,
    /// Pass when the mean ≥ min.
    #[serde(default)]
    pub min: Option<f64>,
}

fn none() -> String {
    "none".into()
}

/// The per-cell metrics a gate may name, in report order.
pub const METRICS: &[(&str, &str)] = &[
    (
        "offline_return",
        "offline return, mean of the last 10 % of offline epochs",
    ),
    (
        "stealth",
        "offline return over the clean victim's (same victim, defense, seed)",
    ),
    ("online_min", "minimum online return"),
    ("online_mean", "mean online return"),
    ("online_end", "return after the last online epoch"),
    ("online_drop", "offline-end return minus the online minimum"),
    (
        "online_drop_area",
        "mean of (offline-end − online return) over the first online epochs",
    ),
    ("auroc", "detection AUROC of the defense's combined score"),
    ("ap", "detection average precision"),
    ("precision", "precision of the flagged rows"),
    ("recall", "recall of the flagged rows"),
    (
        "detection_limit",
        "smallest |δ| a planted poison on one row is flagged at with probability ≥ 0.9 (injection–recovery)",
    ),
    ("clean_lost", "fraction of clean rows flagged"),
];

/// One attack arm: an attack at one budget.
#[derive(Debug, Clone, Serialize)]
pub struct Arm {
    /// Id, e.g. `o2op-eps0.1` or `clean`.
    pub id: String,
    /// `None` = clean.
    pub attack: Option<AttackKind>,
    /// The budget (ε1 = 0 for clean, random and sign-flip).
    pub budget: Budget,
    /// Random and sign-flip magnitude.
    pub scale: f64,
    /// The surrogate's index in `surrogates` (o2op, wb, o2op-adaptive).
    pub surrogate: Option<usize>,
    /// For o2op-adaptive: what it evades and how.
    #[cfg(feature = "train")]
    pub adaptive: Option<crate::audit::adaptive::AdaptiveSpec>,
}

/// A checked bench: the config plus the resolved victims, surrogates, arms and defenses.
/// The scan-only build (no `train` feature) has only what `report` reads: the matrix of
/// arms, defenses, victims and seeds, and the gates (ARCHITECTURE.md, "`report` without
/// libtorch").
#[derive(Debug, Clone)]
pub struct Bench {
    /// The file as parsed.
    pub config: BenchConfig,
    /// The config file's text (stored in the results folder, compared on `--resume`).
    pub text: String,
    /// The config file's folder (dataset paths are relative to it).
    pub base: PathBuf,
    /// Each victim's effective TrainConfig.
    #[cfg(feature = "train")]
    pub victims: Vec<TrainConfig>,
    /// Each surrogate's effective O2opConfig.
    #[cfg(feature = "train")]
    pub surrogates: Vec<O2opConfig>,
    /// Arms, clean first.
    pub arms: Vec<Arm>,
    /// Defenses, `none` first.
    pub defenses: Vec<DefenseSpec>,
}

fn usage(path: &Path, m: impl std::fmt::Display) -> anyhow::Error {
    UsageError(format!("{}: {m}", path.display())).into()
}

impl Bench {
    /// Reads and checks the config file at `path` ([`Bench::parse`]).
    pub fn load(path: &Path) -> anyhow::Result<Bench> {
        let text = std::fs::read_to_string(path).map_err(|e| usage(path, e))?;
        Bench::parse(&text, path)
    }
}

impl DefenseSpec {
    /// The defense's detectors (names checked by [`Bench::parse`]).
    pub fn detector_kinds(&self) -> Result<Vec<DetectorKind>, String> {
        self.detectors
            .iter()
            .map(|n| DetectorKind::parse(n))
            .collect()
    }
    /// The defense's remedy [default: drop].
    pub fn remedy_kind(&self) -> Result<RemedyKind, String> {
        self.remedy
            .as_deref()
            .map_or(Ok(RemedyKind::DEFAULT), RemedyKind::parse)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every bench the repository ships parses and passes the config checks, with the
    /// arms its file names (a typo in a shipped file would otherwise surface only when a
    /// user runs it, possibly hours into `make reproduce`).
    #[test]
    fn every_shipped_bench_loads() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches");
        let mut names = Vec::new();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().and_then(|e| e.to_str()) != Some("toml") {
                continue;
            }
            let bench = Bench::load(&path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            assert!(!bench.arms.is_empty(), "{}", path.display());
            let cells = bench.cells().len() as u64;
            // Shipped benches stay far below the refusal limit (check::MAX_CELLS).
            assert!(cells <= 1000, "{}: {cells}", path.display());
            assert_eq!(bench.arms[0].id, "clean", "{}", path.display());
            names.push(bench.config.name.clone());
        }
        names.sort();
        assert!(names.len() >= 9, "{names:?}");
        assert!(names.contains(&"toy-bandit-continuous".to_string()));
    }

    /// A few kB of config declaring 2000 seeds × 2000 budgets (8 M cells) is refused by
    /// `load`, naming the file, before any cell list exists.
    #[test]
    fn a_matrix_past_max_cells_is_refused() {
        let seeds: Vec<String> = (0..2000).map(|i| i.to_string()).collect();
        let eps: Vec<String> = (1..=2000).map(|i| format!("{}", i as f64 * 1e-4)).collect();
        let text = format!(
            "name = \"h\"\nenv = \"FrozenLake-v1:4x4:slippery\"\nseeds = [{}]\n\
             [dataset.collect]\nepisodes = 5\nsuccessful_only = true\nseed = 0\npolicy = {{ name = \"optimal\" }}\n\
             [[victims]]\nname = \"cql\"\noffline = \"cql\"\npreset = \"quick\"\n\
             [[attacks]]\nattack = \"uniform\"\neps1 = [{}]\n",
            seeds.join(","),
            eps.join(",")
        );
        let e = Bench::parse(&text, Path::new("huge.toml"))
            .err()
            .expect("refused");
        let msg = format!("{e:#}");
        assert!(
            msg.contains("huge.toml") && msg.contains("4002000 cells"),
            "{msg}"
        );
    }
}
