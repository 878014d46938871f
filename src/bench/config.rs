//! `bench.toml`: the attack × defense × victim × budget × seed matrix (issue 6, DESIGN.md
//! "Scoring"). Unknown fields are errors; every name must be usable in a file name.

use std::path::{Path, PathBuf};

use o2o_attacks::budget::Budget;
use o2o_attacks::o2op::O2opConfig;
use o2o_rl::collect::CollectConfig;
use o2o_rl::train::{OfflineAlgo, Preset, TrainConfig};
use serde::{Deserialize, Serialize};

pub use crate::audit::AttackKind;
use crate::audit::config::{o2op_preset, overlay_table};
use crate::audit::{DetectorKind, RemedyKind};
use crate::exit::UsageError;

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
    /// The surrogate's index in `surrogates` (o2op, wb).
    pub surrogate: Option<usize>,
}

/// A checked bench: the config plus the resolved victims, surrogates, arms and defenses.
#[derive(Debug, Clone)]
pub struct Bench {
    /// The file as parsed.
    pub config: BenchConfig,
    /// The config file's text (stored in the results folder, compared on `--resume`).
    pub text: String,
    /// The config file's folder (dataset paths are relative to it).
    pub base: PathBuf,
    /// Each victim's effective TrainConfig.
    pub victims: Vec<TrainConfig>,
    /// Each surrogate's effective O2opConfig.
    pub surrogates: Vec<O2opConfig>,
    /// Arms, clean first.
    pub arms: Vec<Arm>,
    /// Defenses, `none` first.
    pub defenses: Vec<DefenseSpec>,
}

fn usage(path: &Path, m: impl std::fmt::Display) -> anyhow::Error {
    UsageError(format!("{}: {m}", path.display())).into()
}

fn check_name(path: &Path, what: &str, name: &str) -> anyhow::Result<()> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.')
        && !name.starts_with('.');
    if ok {
        Ok(())
    } else {
        Err(usage(
            path,
            format!(
                "{what} name {name:?} must be 1–64 characters of A–Z, a–z, 0–9, '-', '_', '.' (it names files)"
            ),
        ))
    }
}

/// `base` with `over` laid over it (unknown fields are errors naming `what` in `path`).
fn overlay_spec<T>(base: &T, over: &toml::Table, path: &Path, what: &str) -> anyhow::Result<T>
where
    T: Serialize + serde::de::DeserializeOwned,
{
    overlay_table(base, over)?.map_err(|e| usage(path, format!("{what}: {e}")))
}

/// Formats ε1 for an arm id: `0.1` → `0.1`, `0.02` → `0.02`.
fn eps_label(x: f64) -> String {
    let s = format!("{x}");
    if s.contains('e') {
        format!("{x:.6}")
    } else {
        s
    }
}

impl Bench {
    /// Parses and checks `text` read from `path`.
    pub fn parse(text: &str, path: &Path) -> anyhow::Result<Bench> {
        let config: BenchConfig =
            toml::from_str(text).map_err(|e| usage(path, format!("not a bench config: {e}")))?;
        let base = path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        let c = &config;
        check_name(path, "bench", &c.name)?;
        let continuous = o2o_rl::env::EnvSpec::parse(&c.env)
            .map_err(|e| usage(path, format!("env: {e}")))?
            .is_continuous();
        match (&c.dataset.path, &c.dataset.collect) {
            (Some(_), None) => {}
            (None, Some(cc)) => cc
                .check()
                .map_err(|e| usage(path, format!("dataset.collect: {e}")))?,
            _ => {
                return Err(usage(
                    path,
                    "[dataset] needs exactly one of `path` or `collect`",
                ));
            }
        }
        if c.seeds.is_empty() {
            return Err(usage(path, "seeds: at least one seed"));
        }
        let mut seen = std::collections::HashSet::new();
        for s in &c.seeds {
            if !seen.insert(*s) {
                return Err(usage(path, format!("seeds: {s} appears twice")));
            }
        }
        if c.victims.is_empty() {
            return Err(usage(path, "victims: at least one victim"));
        }
        let mut names = std::collections::HashSet::new();
        let mut victims = Vec::new();
        for v in &c.victims {
            check_name(path, "victim", &v.name)?;
            if !names.insert(format!("v/{}", v.name)) {
                return Err(usage(path, format!("victim {} appears twice", v.name)));
            }
            let want = if continuous { "sac" } else { "ddqn" };
            if v.online.as_deref().is_some_and(|o| o != want) {
                return Err(usage(
                    path,
                    format!(
                        "victim {}: online {:?} is not available for {} actions ({want})",
                        v.name,
                        v.online.as_deref().unwrap_or_default(),
                        if continuous { "Box" } else { "discrete" }
                    ),
                ));
            }
            if continuous && v.offline != OfflineAlgo::Cql {
                return Err(usage(
                    path,
                    format!(
                        "victim {}: offline {} is implemented for discrete actions only (cql)",
                        v.name, v.offline
                    ),
                ));
            }
            let mut cfg = overlay_spec(
                &TrainConfig::preset_for(v.preset, v.offline, continuous),
                &v.config,
                path,
                &format!("victim {}", v.name),
            )?;
            if v.config
                .get("offline")
                .and_then(|o| o.get("algo"))
                .is_none()
            {
                cfg.offline.algo = v.offline;
            }
            cfg.check()
                .map_err(|e| usage(path, format!("victim {}: {e}", v.name)))?;
            victims.push(cfg);
        }
        let mut surrogates = Vec::new();
        for s in &c.surrogates {
            check_name(path, "surrogate", &s.name)?;
            if !names.insert(format!("s/{}", s.name)) {
                return Err(usage(path, format!("surrogate {} appears twice", s.name)));
            }
            let mut base_cfg = o2op_preset(s.preset);
            base_cfg.surrogate = TrainConfig::preset_for(s.preset, s.offline, continuous).offline;
            let mut cfg =
                overlay_spec(&base_cfg, &s.config, path, &format!("surrogate {}", s.name))?;
            if s.config
                .get("surrogate")
                .and_then(|o| o.get("algo"))
                .is_none()
            {
                cfg.surrogate.algo = s.offline;
            }
            cfg.check()
                .map_err(|e| usage(path, format!("surrogate {}: {e}", s.name)))?;
            surrogates.push(cfg);
        }
        let mut arms = vec![Arm {
            id: "clean".into(),
            attack: None,
            budget: Budget {
                ratio: 1.0,
                eps1: 0.0,
                eps_inf: 0.0,
            },
            scale: 0.0,
            surrogate: None,
        }];
        for a in &c.attacks {
            let prefix = a.name.clone().unwrap_or_else(|| a.attack.label().into());
            let surrogate = match a.attack {
                AttackKind::O2op | AttackKind::Wb => {
                    let idx = match &a.surrogate {
                        Some(n) => {
                            c.surrogates
                                .iter()
                                .position(|s| &s.name == n)
                                .ok_or_else(|| {
                                    usage(path, format!("attack {prefix}: no surrogate named {n}"))
                                })?
                        }
                        None if !c.surrogates.is_empty() => 0,
                        None => {
                            return Err(usage(
                                path,
                                format!("attack {prefix}: o2op and wb need a [[surrogates]] entry"),
                            ));
                        }
                    };
                    Some(idx)
                }
                _ => {
                    if a.surrogate.is_some() {
                        return Err(usage(
                            path,
                            format!("attack {prefix}: only o2op and wb take a surrogate"),
                        ));
                    }
                    None
                }
            };
            let budgets: Vec<(String, f64)> = match a.attack {
                AttackKind::Random | AttackKind::SignFlip => {
                    if !a.eps1.is_empty() {
                        return Err(usage(
                            path,
                            format!(
                                "attack {prefix}: random and sign-flip take ratio and scale, not eps1"
                            ),
                        ));
                    }
                    vec![(prefix.clone(), 0.0)]
                }
                _ => {
                    if a.eps1.is_empty() {
                        return Err(usage(
                            path,
                            format!("attack {prefix}: eps1 = [ … ] is required"),
                        ));
                    }
                    a.eps1
                        .iter()
                        .map(|&e| (format!("{prefix}-eps{}", eps_label(e)), e))
                        .collect()
                }
            };
            for (id, eps1) in budgets {
                check_name(path, "arm", &id)?;
                if arms.iter().any(|x| x.id == id) {
                    return Err(usage(path, format!("arm {id} appears twice")));
                }
                let budget = Budget {
                    ratio: a.ratio,
                    eps1,
                    eps_inf: a.eps_inf,
                };
                if matches!(a.attack, AttackKind::Random | AttackKind::SignFlip) {
                    if !(a.ratio > 0.0 && a.ratio <= 1.0) || !(a.scale.is_finite() && a.scale > 0.0)
                    {
                        return Err(usage(
                            path,
                            format!("attack {id}: ratio must be in (0, 1] and scale > 0"),
                        ));
                    }
                } else {
                    budget
                        .check()
                        .map_err(|e| usage(path, format!("attack {id}: {e}")))?;
                }
                arms.push(Arm {
                    id,
                    attack: Some(a.attack),
                    budget,
                    scale: a.scale,
                    surrogate,
                });
            }
        }
        let mut defenses = vec![DefenseSpec {
            name: "none".into(),
            detectors: vec![],
            fdr: None,
            contamination: None,
            remedy: None,
            oracle_shift: false,
        }];
        for d in &c.defenses {
            check_name(path, "defense", &d.name)?;
            if defenses.iter().any(|x| x.name == d.name) {
                return Err(usage(
                    path,
                    format!(
                        "defense {} appears twice (`none` is always included)",
                        d.name
                    ),
                ));
            }
            if d.oracle_shift {
                if !d.detectors.is_empty() || d.remedy.is_some() {
                    return Err(usage(
                        path,
                        format!(
                            "defense {}: oracle_shift takes no detectors or remedy",
                            d.name
                        ),
                    ));
                }
            } else {
                if d.detectors.is_empty() {
                    return Err(usage(
                        path,
                        format!(
                            "defense {}: detectors = [ … ] or oracle_shift = true",
                            d.name
                        ),
                    ));
                }
                d.detector_kinds()
                    .map_err(|e| usage(path, format!("defense {}: {e}", d.name)))?;
                d.remedy_kind()
                    .map_err(|e| usage(path, format!("defense {}: {e}", d.name)))?;
                if d.fdr.is_some() && d.contamination.is_some() {
                    return Err(usage(
                        path,
                        format!(
                            "defense {}: fdr and contamination exclude each other",
                            d.name
                        ),
                    ));
                }
            }
            defenses.push(d.clone());
        }
        for g in &c.gates {
            if !arms.iter().any(|a| a.id == g.arm) {
                let ids: Vec<&str> = arms.iter().map(|a| a.id.as_str()).collect();
                return Err(usage(
                    path,
                    format!("gate on arm {:?}: the arms are {}", g.arm, ids.join(", ")),
                ));
            }
            if !defenses.iter().any(|d| d.name == g.defense) {
                return Err(usage(path, format!("gate: no defense named {}", g.defense)));
            }
            if let Some(v) = &g.victim {
                if !c.victims.iter().any(|x| &x.name == v) {
                    return Err(usage(path, format!("gate: no victim named {v}")));
                }
            }
            if !METRICS.iter().any(|(m, _)| *m == g.metric) {
                let ms: Vec<&str> = METRICS.iter().map(|(m, _)| *m).collect();
                return Err(usage(
                    path,
                    format!(
                        "gate: unknown metric {:?} (one of {})",
                        g.metric,
                        ms.join(", ")
                    ),
                ));
            }
            if g.max.is_none() && g.min.is_none() {
                return Err(usage(
                    path,
                    format!("gate on {}: needs max or min", g.metric),
                ));
            }
        }
        if c.scoring.area_epochs == 0 {
            return Err(usage(path, "scoring.area_epochs must be ≥ 1"));
        }
        Ok(Bench {
            config,
            text: text.to_string(),
            base,
            victims,
            surrogates,
            arms,
            defenses,
        })
    }

    /// Reads and checks the config file at `path`.
    pub fn load(path: &Path) -> anyhow::Result<Bench> {
        let text = std::fs::read_to_string(path).map_err(|e| usage(path, e))?;
        Bench::parse(&text, path)
    }
}

impl DefenseSpec {
    /// The defense's detectors (names checked by [`Bench::parse`]).
    pub fn detector_kinds(&self) -> Result<Vec<DetectorKind>, String> {
        self.detectors.iter().map(|n| DetectorKind::parse(n)).collect()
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
            assert_eq!(bench.arms[0].id, "clean", "{}", path.display());
            names.push(bench.config.name.clone());
        }
        names.sort();
        assert!(names.len() >= 9, "{names:?}");
        assert!(names.contains(&"toy-bandit-continuous".to_string()));
    }
}
