//! The checks of `bench.toml` ([`Bench::parse`]): names usable in file names, every
//! victim's and surrogate's effective configuration, the arms (one per attack and ε1,
//! clean first), the defenses (`none` first) and the gates. The scan-only build checks
//! all but the training settings (the effective configurations, the collection, the
//! budgets' ranges and the adaptive attack's settings), which it does not have
//! (`untrained.rs`).

use std::collections::HashSet;
use std::path::{Path, PathBuf};

#[cfg(feature = "train")]
use o2o_attacks::o2op::O2opConfig;
#[cfg(feature = "train")]
use o2o_rl::train::{OfflineAlgo, TrainConfig};
#[cfg(feature = "train")]
use serde::Serialize;

use super::{Arm, AttackKind, AttackSpec, Bench, BenchConfig, Budget, DefenseSpec, METRICS, usage};
use crate::audit::DetectorKind;
#[cfg(feature = "train")]
use crate::audit::config::{o2op_preset, overlay_table};

/// What the checks keep of a victim (surrogate): its effective `TrainConfig`
/// (`O2opConfig`); the scan-only build keeps nothing.
#[cfg(feature = "train")]
type Victim = TrainConfig;
#[cfg(feature = "train")]
type Surrogate = O2opConfig;
#[cfg(not(feature = "train"))]
type Victim = ();
#[cfg(not(feature = "train"))]
type Surrogate = ();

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
#[cfg(feature = "train")]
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

/// The most cells (arms × defenses × victims × seeds) a bench may declare. Each cell
/// trains a victim (seconds to hours), so a real matrix is orders of magnitude smaller
/// (the shipped benches: under 1000 each, asserted by `every_shipped_bench_loads`); the bound
/// stops a config of a few kB from listing billions of cells, gigabytes, before any runs.
pub const MAX_CELLS: u64 = 1_000_000;

impl Bench {
    /// Parses and checks `text` read from `path`.
    pub fn parse(text: &str, path: &Path) -> anyhow::Result<Bench> {
        let config: BenchConfig = toml::from_str(text).map_err(|e| {
            let e = crate::audit::config::toml_error(text, &e);
            usage(path, format!("not a bench config: {e}"))
        })?;
        let base = path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        let c = &config;
        check_name(path, "bench", &c.name)?;
        let continuous = o2o_envs::EnvSpec::parse(&c.env)
            .map_err(|e| usage(path, format!("env: {e}")))?
            .is_continuous();
        match (&c.dataset.path, &c.dataset.collect) {
            (Some(_), None) => {}
            #[cfg(feature = "train")]
            (None, Some(cc)) => cc
                .check()
                .map_err(|e| usage(path, format!("dataset.collect: {e}")))?,
            #[cfg(not(feature = "train"))]
            (None, Some(_)) => {}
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
        let mut names = HashSet::new();
        let victims = check_victims(c, path, continuous, &mut names)?;
        let surrogates = check_surrogates(c, path, continuous, &mut names)?;
        let arms = check_arms(c, path)?;
        let defenses = check_defenses(c, path)?;
        check_gates(c, path, &arms, &defenses)?;
        let cells = [arms.len(), defenses.len(), c.victims.len(), c.seeds.len()]
            .iter()
            .fold(1u64, |n, &k| n.saturating_mul(k as u64));
        if cells > MAX_CELLS {
            return Err(usage(
                path,
                format!(
                    "the matrix has {cells} cells ({} arms × {} defenses × {} victims × {} seeds); at most {MAX_CELLS}",
                    arms.len(),
                    defenses.len(),
                    c.victims.len(),
                    c.seeds.len()
                ),
            ));
        }
        if c.scoring.area_epochs == 0 {
            return Err(usage(path, "scoring.area_epochs must be ≥ 1"));
        }
        #[cfg(not(feature = "train"))]
        let _ = (victims, surrogates);
        Ok(Bench {
            config,
            text: text.to_string(),
            base,
            #[cfg(feature = "train")]
            victims,
            #[cfg(feature = "train")]
            surrogates,
            arms,
            defenses,
        })
    }
}

/// Each victim's effective `TrainConfig`; victim names go into `names`.
fn check_victims(
    c: &BenchConfig,
    path: &Path,
    continuous: bool,
    names: &mut HashSet<String>,
) -> anyhow::Result<Vec<Victim>> {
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
        #[cfg(feature = "train")]
        if continuous && v.offline != OfflineAlgo::Cql {
            return Err(usage(
                path,
                format!(
                    "victim {}: offline {} is implemented for discrete actions only (cql)",
                    v.name, v.offline
                ),
            ));
        }
        victims.push(effective_victim(v, path, continuous)?);
    }
    Ok(victims)
}

/// The scan-only build keeps no training settings.
#[cfg(not(feature = "train"))]
fn effective_victim(_: &super::VictimSpec, _: &Path, _: bool) -> anyhow::Result<()> {
    Ok(())
}

/// The scan-only build keeps no training settings.
#[cfg(not(feature = "train"))]
fn effective_surrogate(_: &super::SurrogateSpec, _: &Path, _: bool) -> anyhow::Result<()> {
    Ok(())
}

/// A victim's effective `TrainConfig`: its preset with its `config` laid over it, checked.
#[cfg(feature = "train")]
fn effective_victim(
    v: &super::VictimSpec,
    path: &Path,
    continuous: bool,
) -> anyhow::Result<TrainConfig> {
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
    Ok(cfg)
}

/// Each surrogate's effective `O2opConfig`; surrogate names go into `names`.
fn check_surrogates(
    c: &BenchConfig,
    path: &Path,
    continuous: bool,
    names: &mut HashSet<String>,
) -> anyhow::Result<Vec<Surrogate>> {
    let mut surrogates = Vec::new();
    for s in &c.surrogates {
        check_name(path, "surrogate", &s.name)?;
        if !names.insert(format!("s/{}", s.name)) {
            return Err(usage(path, format!("surrogate {} appears twice", s.name)));
        }
        surrogates.push(effective_surrogate(s, path, continuous)?);
    }
    Ok(surrogates)
}

/// A surrogate's effective `O2opConfig`: its O2OP preset with the surrogate of its victim
/// preset, its `config` laid over them, checked.
#[cfg(feature = "train")]
fn effective_surrogate(
    s: &super::SurrogateSpec,
    path: &Path,
    continuous: bool,
) -> anyhow::Result<O2opConfig> {
    let mut base_cfg = o2op_preset(s.preset);
    base_cfg.surrogate = TrainConfig::preset_for(s.preset, s.offline, continuous).offline;
    let mut cfg = overlay_spec(&base_cfg, &s.config, path, &format!("surrogate {}", s.name))?;
    if s.config
        .get("surrogate")
        .and_then(|o| o.get("algo"))
        .is_none()
    {
        cfg.surrogate.algo = s.offline;
    }
    cfg.check()
        .map_err(|e| usage(path, format!("surrogate {}: {e}", s.name)))?;
    Ok(cfg)
}

/// The arms: `clean`, then one per attack and ε1 (random and sign-flip: one).
fn check_arms(c: &BenchConfig, path: &Path) -> anyhow::Result<Vec<Arm>> {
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
        #[cfg(feature = "train")]
        adaptive: None,
    }];
    for a in &c.attacks {
        let prefix = a.name.clone().unwrap_or_else(|| a.attack.label().into());
        let surrogate = match a.attack {
            AttackKind::O2op | AttackKind::Wb | AttackKind::O2opAdaptive => {
                let idx = match &a.surrogate {
                    Some(n) => c
                        .surrogates
                        .iter()
                        .position(|s| &s.name == n)
                        .ok_or_else(|| {
                            usage(path, format!("attack {prefix}: no surrogate named {n}"))
                        })?,
                    None if !c.surrogates.is_empty() => 0,
                    None => {
                        return Err(usage(
                            path,
                            format!(
                                "attack {prefix}: o2op, wb and o2op-adaptive need a [[surrogates]] entry"
                            ),
                        ));
                    }
                };
                Some(idx)
            }
            _ => {
                if a.surrogate.is_some() {
                    return Err(usage(
                        path,
                        format!(
                            "attack {prefix}: only o2op, wb and o2op-adaptive take a surrogate"
                        ),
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
        #[cfg(feature = "train")]
        let adaptive = adaptive_spec(a, &prefix, path)?;
        #[cfg(not(feature = "train"))]
        adaptive_names(a, &prefix, path)?;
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
                if !(a.ratio > 0.0 && a.ratio <= 1.0) || !(a.scale.is_finite() && a.scale > 0.0) {
                    return Err(usage(
                        path,
                        format!("attack {id}: ratio must be in (0, 1] and scale > 0"),
                    ));
                }
            } else {
                #[cfg(feature = "train")]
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
                #[cfg(feature = "train")]
                adaptive: adaptive.clone(),
            });
        }
    }
    Ok(arms)
}

/// The scan-only build's part of [`adaptive_spec`]: `evade`, `under_limit` and
/// `budget_mode` only on o2op-adaptive, and detector names in `evade`.
#[cfg(not(feature = "train"))]
fn adaptive_names(a: &AttackSpec, prefix: &str, path: &Path) -> anyhow::Result<()> {
    if a.attack != AttackKind::O2opAdaptive {
        if !a.evade.is_empty() || a.under_limit || a.budget_mode.is_some() {
            return Err(usage(
                path,
                format!(
                    "attack {prefix}: evade, under_limit and budget_mode are for o2op-adaptive"
                ),
            ));
        }
        return Ok(());
    }
    for n in &a.evade {
        DetectorKind::parse(n).map_err(|e| usage(path, format!("attack {prefix}: evade: {e}")))?;
    }
    Ok(())
}

/// An o2op-adaptive attack's [`AdaptiveSpec`](crate::audit::adaptive::AdaptiveSpec);
/// `evade`, `under_limit` and `budget_mode` on any other attack are errors.
#[cfg(feature = "train")]
fn adaptive_spec(
    a: &AttackSpec,
    prefix: &str,
    path: &Path,
) -> anyhow::Result<Option<crate::audit::adaptive::AdaptiveSpec>> {
    if a.attack != AttackKind::O2opAdaptive {
        if !a.evade.is_empty() || a.under_limit || a.budget_mode.is_some() {
            return Err(usage(
                path,
                format!(
                    "attack {prefix}: evade, under_limit and budget_mode are for o2op-adaptive"
                ),
            ));
        }
        return Ok(None);
    }
    let evade = a
        .evade
        .iter()
        .map(|n| DetectorKind::parse(n))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| usage(path, format!("attack {prefix}: evade: {e}")))?;
    let spec = crate::audit::adaptive::AdaptiveSpec {
        evade,
        under_limit: a.under_limit,
        mode: a.budget_mode.unwrap_or(super::BudgetMode::Project),
        in_class: Default::default(),
        target_recall: 0.1,
        compare: false,
    };
    spec.check()
        .map_err(|e| usage(path, format!("attack {prefix}: {e}")))?;
    Ok(Some(spec))
}

/// The defenses: `none`, then those of the file.
fn check_defenses(c: &BenchConfig, path: &Path) -> anyhow::Result<Vec<DefenseSpec>> {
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
    Ok(defenses)
}

/// Every gate names an arm, a defense, a victim and a metric that exist, and a bound.
fn check_gates(
    c: &BenchConfig,
    path: &Path,
    arms: &[Arm],
    defenses: &[DefenseSpec],
) -> anyhow::Result<()> {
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
    Ok(())
}
