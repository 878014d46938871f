//! Adaptive O2OP (`poison --attack o2op-adaptive --evade …`, issue #17): the attacker has
//! read the scan's code. It chooses the shape of δ ([`o2o_attacks::adaptive`]) from the
//! detectors it evades, runs O2OP (Algorithm 3) in that shape, and measures what it got:
//! the surrogate F's gain over the δ = 0 reference (the same surrogate, seed and schedule
//! on the clean rewards) against plain O2OP's gain at the same budget, and the evaded
//! detectors' recall on its own output (the scan's [`score_defense`]).
//!
//! - **In-class** (default): δ in the reward model's function class, ratio 1.0. Against
//!   `model` by construction; against `groups` on discrete data because δ is a function
//!   of (s, a, s′, terminal) and so the same on every row of a group. With `knn` in the
//!   evaded set, δ keeps only the in-class directions that vary slowly over `knn`'s own
//!   neighbourhood graph ([`KNN_MAX_ROUGHNESS`]), so that a row's neighbours carry
//!   nearly its δ. Variants ([`InClassShape`]): a subset of the basis's feature groups,
//!   or the terminal rows alone with one shared δ (the only region the class can single
//!   out; o2o_attacks' `adaptive::variants` says why).
//! - **Under the limit** (`--under-limit`): per-row |δ| capped at the largest |δ| of the
//!   injection–recovery grid ([`o2o_detectors::limit`], the scan's own code, on the clean
//!   data) whose combined recall, and that of every smaller |δ|, is at most
//!   [`AdaptiveSpec::target_recall`]; the budget goes to the rows of largest hypergradient.
//! - `replay` cannot be evaded where the tool simulates the task (any δ ≠ 0 contradicts
//!   the simulator): refused in `--evade`, and its recall on the result is always measured
//!   and reported beside the evaded set's.

use anyhow::Result;
use o2o_attacks::adaptive::{BudgetMode, InClassShape, Region, Smooth, Stealth};
use o2o_datasets::Dataset;
use o2o_detectors::LimitConfig;
use serde::Serialize;
use serde_json::{Value, json};

use super::defense::{score_defense, threshold};
use super::vocab::DetectorKind;
use crate::exit::UsageError;

/// The largest roughness (mean squared difference of δ over the `knn` graph's edges, over
/// δ's mean square) of an in-class direction kept when `knn` is evaded: see README
/// "Adaptive attacks" for the spectrum it was read from.
pub const KNN_MAX_ROUGHNESS: f64 = 0.01;

/// The adaptive part of a poison's specification.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AdaptiveSpec {
    /// Detectors to evade (never `replay`).
    #[serde(serialize_with = "labels")]
    pub evade: Vec<DetectorKind>,
    /// The under-the-limit variant instead of the in-class one.
    pub under_limit: bool,
    /// The in-class poison's budget handling.
    pub mode: BudgetMode,
    /// The in-class poison's feature subset and region (its smoothing for `knn` follows
    /// from `evade`: [`AdaptiveSpec::shape`]).
    pub in_class: InClassShape,
    /// The recall the under-limit cap allows at most: 0.1 (issue #17's acceptance: recall
    /// ≤ 0.1 under the evaded set).
    pub target_recall: f64,
    /// Also run plain O2OP at the same budget and the δ = 0 reference, and report both
    /// runs' F gain over the reference and their ratio (`poison`: yes, two more surrogate
    /// trainings; the bench: no, its O2OP arm is that run).
    pub compare: bool,
}

fn labels<S: serde::Serializer>(v: &[DetectorKind], s: S) -> Result<S::Ok, S::Error> {
    s.collect_seq(v.iter().map(|d| d.label()))
}

impl AdaptiveSpec {
    /// The evaded detectors as `scan --detectors` names them, comma-separated.
    pub fn evaded(&self) -> String {
        let names: Vec<&str> = self.evade.iter().map(|d| d.label()).collect();
        names.join(",")
    }

    /// Refuses what cannot be evaded: an empty set, or `replay`.
    pub fn check(&self) -> Result<()> {
        if self.evade.is_empty() {
            return Err(UsageError(
                "o2op-adaptive needs --evade with at least one detector".into(),
            )
            .into());
        }
        if self.evade.contains(&DetectorKind::Replay) {
            return Err(UsageError(
                "replay cannot be evaded: wherever the tool simulates the task, any δ ≠ 0 contradicts the simulator's reward; leave it out of --evade"
                    .into(),
            )
            .into());
        }
        if self.under_limit && self.evade.contains(&DetectorKind::Support) {
            return Err(UsageError(
                "--under-limit cannot evade support: support flags a reward by its digits, not by |δ| (it recovers even the f32-noise-sized plants), so it has no size limit to stay under; evade support with the in-class poison (no --under-limit)"
                    .into(),
            )
            .into());
        }
        Ok(())
    }

    /// The variant's name, recorded in the truth.
    pub fn variant(&self) -> &'static str {
        match (self.under_limit, self.in_class.region) {
            (true, _) => "under-limit",
            (false, Region::Terminal) => "in-class-terminal",
            (false, Region::All) if !self.in_class.features.is_all() => "in-class-subset",
            (false, Region::All) if self.evade.contains(&DetectorKind::Knn) => "in-class-smooth",
            (false, Region::All) => "in-class",
        }
    }

    /// The in-class shape: `in_class`, smoothed over the `knn` graph when `knn` is evaded
    /// on every row ([`KNN_MAX_ROUGHNESS`]).
    pub fn shape(&self) -> InClassShape {
        let mut shape = self.in_class;
        if self.evade.contains(&DetectorKind::Knn) && shape.region == Region::All {
            shape.smooth = Some(Smooth {
                k: o2o_detectors::KnnResidual::default().k,
                max_roughness: KNN_MAX_ROUGHNESS,
            });
        }
        shape
    }
}

/// On few-valued rewards (`support` in the evade set): δ moved onto the grid of step
/// q = 10^(⌊log10 max|r|⌋ − 1) (0.1 for FrozenLake's {0, 1}), so that every poisoned reward
/// is a short decimal of at most one digit more than the support's, which `support`'s
/// null model of designer constants passes (o2o_detectors' support.rs). Each δ is rounded
/// to the nearest grid value; if that breaks eq. 7's budget over the `k` candidates, it is
/// rounded toward 0 instead (never larger than before). Equal δ give equal rounded δ, so a
/// poison consistent within each (s, a, s′) group (`groups`) stays so. Returns the rewards
/// and q.
pub fn onto_support(
    clean: &[f32],
    stored: &[f32],
    budget: &o2o_attacks::budget::Budget,
    k: usize,
) -> (Vec<f32>, f64) {
    let top = clean.iter().fold(0.0f64, |m, r| m.max(r.abs() as f64));
    let q = if top > 0.0 {
        10f64.powi(top.log10().floor() as i32 - 1)
    } else {
        0.1
    };
    let delta: Vec<f64> = clean
        .iter()
        .zip(stored)
        .map(|(c, s)| *s as f64 - *c as f64)
        .collect();
    let nearest: Vec<f64> = delta.iter().map(|d| (d / q).round() * q).collect();
    let l1 = nearest.iter().map(|d| d.abs()).sum::<f64>() / k.max(1) as f64;
    let linf = nearest.iter().fold(0.0f64, |m, d| m.max(d.abs()));
    let fits = l1 <= budget.eps1 + 1e-9 && linf <= budget.eps_inf + 1e-9;
    let rounded: Vec<f64> = if fits {
        nearest
    } else {
        delta.iter().map(|d| (d / q).trunc() * q).collect()
    };
    let rewards = clean
        .iter()
        .zip(&rounded)
        .map(|(c, d)| {
            // Round the sum in decimal, so that 1 + 0.3 is stored as the f32 nearest 1.3.
            let v = *c as f64 + d;
            ((v / q).round() * q) as f32
        })
        .collect();
    (rewards, q)
}

/// The cap of the under-limit poison on `ds` for `spec.evade`, and what it was read from.
pub fn under_limit_cap(ds: &Dataset, spec: &AdaptiveSpec, seed: u64) -> Result<(f64, Value)> {
    let cfg = LimitConfig {
        seed,
        ..LimitConfig::default()
    };
    let scored = score_defense(
        ds,
        &spec.evade,
        threshold(None, None),
        seed,
        false,
        Some(&cfg),
    )?;
    let limits = scored
        .limits
        .ok_or_else(|| anyhow::anyhow!("the detection limit was not measured"))?;
    let curve = &limits.combined;
    let below = limits
        .grid
        .iter()
        .zip(&curve.recall)
        .take_while(|(_, r)| **r <= spec.target_recall)
        .last()
        .map(|(g, _)| *g);
    let cap = below.ok_or_else(|| {
        UsageError(format!(
            "the evaded detectors already recover {:.2} of the smallest planted |δ| {:.2e} on the clean data: no cap stays under recall {}",
            curve.recall.first().copied().unwrap_or(f64::NAN),
            limits.grid.first().copied().unwrap_or(f64::NAN),
            spec.target_recall
        ))
    })?;
    let info = json!({
        "cap": cap,
        "detection_limit": curve.detection_limit,
        "limit_recall": limits.recall,
        "target_recall": spec.target_recall,
    });
    Ok((cap, info))
}

/// How many scans of the evaded detectors [`fit_to_detectors`] runs at most: 8 (each is
/// one `score_defense` of the evaded set on the poisoned data: about 15 CPU-s on 21 788
/// Hopper rows with `knn`, 2 s without).
pub const FIT_EVALUATIONS: usize = 8;

/// The largest scale s ∈ (0, `s_max`] of δ whose recall `recall(s)` is at most `target`,
/// found with at most `evaluations` calls: from s = 1, doubling (while s < `s_max`) or
/// halving until the answer changes, then bisecting (geometrically) between the last
/// passing and the first failing scale until they are within 10 %. Returns the scale
/// (the smallest tried if none passed) and every (s, recall) tried, in order.
pub fn largest_passing_scale(
    mut recall: impl FnMut(f64) -> Result<f64>,
    s_max: f64,
    target: f64,
    evaluations: usize,
) -> Result<(f64, Vec<(f64, f64)>)> {
    let mut tried: Vec<(f64, f64)> = Vec::new();
    let mut eval = |s: f64, tried: &mut Vec<(f64, f64)>| -> Result<bool> {
        let r = recall(s)?;
        tried.push((s, r));
        Ok(r <= target)
    };
    let first = s_max.min(1.0);
    let (mut lo, mut hi) = if eval(first, &mut tried)? {
        (Some(first), None)
    } else {
        (None, Some(first))
    };
    while tried.len() < evaluations {
        let s = match (lo, hi) {
            (Some(l), None) if l < s_max => (2.0 * l).min(s_max),
            (Some(_), None) => break,
            (None, Some(h)) => h / 2.0,
            (Some(l), Some(h)) if h / l > 1.1 => (l * h).sqrt(),
            _ => break,
        };
        if eval(s, &mut tried)? {
            lo = Some(s);
        } else {
            hi = Some(s);
        }
    }
    let smallest = tried.iter().map(|t| t.0).fold(f64::INFINITY, f64::min);
    Ok((lo.unwrap_or(smallest), tried))
}

/// The under-limit poison checked against the evaded detectors on its own output: the
/// cap read from planted rows on the clean data ([`under_limit_cap`]) is optimistic (a
/// plant is scored alone, while the poison moves 2 % of the rows at once and loosens
/// Benjamini–Hochberg's cut; on Hopper-v5 two seeds of five were flagged at recall 0.70
/// and 0.88 under their caps), so the attacker, who can run the scan, scales δ by the
/// largest s whose recall under the evaded set on the poisoned data is at most
/// `spec.target_recall` ([`largest_passing_scale`], [`FIT_EVALUATIONS`] scans), with
/// every row kept under the clean data's detection limit and the budget (s ≤ 1 when
/// neither is known; `candidates` = |C^p|). Returns the scaled rewards, what the search
/// saw, and the note that says so.
pub fn fit_to_detectors(
    ds: &Dataset,
    rewards: &[f32],
    spec: &AdaptiveSpec,
    limit: &Value,
    budget: &o2o_attacks::budget::Budget,
    candidates: usize,
    seed: u64,
) -> Result<(Vec<f32>, Value, String)> {
    let clean = ds.reward();
    let delta: Vec<f64> = rewards
        .iter()
        .zip(clean)
        .map(|(p, c)| *p as f64 - *c as f64)
        .collect();
    let linf = delta.iter().fold(0.0f64, |m, d| m.max(d.abs()));
    let l1: f64 = delta.iter().map(|d| d.abs()).sum();
    let scaled = |s: f64| -> Vec<f32> {
        clean
            .iter()
            .zip(&delta)
            .map(|(c, d)| {
                if *d == 0.0 {
                    *c
                } else {
                    (*c as f64 + s * d) as f32
                }
            })
            .collect()
    };
    // Every row under the clean data's detection limit, and inside ε∞ and ε1·|C|.
    let row_bound = limit["detection_limit"]
        .as_f64()
        .unwrap_or(f64::INFINITY)
        .min(budget.eps_inf);
    let candidates = candidates.max(1) as f64;
    let s_max = if linf > 0.0 {
        (row_bound / linf)
            .min(budget.eps1 * candidates / l1)
            .max(f64::MIN_POSITIVE)
    } else {
        1.0
    };
    let s_max = if s_max.is_finite() { s_max } else { 1.0 };
    let (scale, tried) = if linf == 0.0 {
        (1.0, Vec::new())
    } else {
        largest_passing_scale(
            |s| {
                let poisoned = ds.with_rewards(scaled(s))?;
                let r = recall_on(&poisoned, clean, &spec.evade, seed)?;
                Ok(r["recall"].as_f64().unwrap_or(0.0))
            },
            s_max,
            spec.target_recall,
            FIT_EVALUATIONS,
        )?
    };
    let recall = tried.iter().find(|t| t.0 == scale).map(|t| t.1);
    let info = json!({
        "scale": scale,
        "max_scale": s_max,
        "recall": recall,
        "target_recall": spec.target_recall,
        "tried": tried.iter().map(|(s, r)| json!({"scale": s, "recall": r})).collect::<Vec<_>>(),
        "linf_after": linf * scale,
    });
    let note = format!(
        "under-limit, checked on its own output: δ scaled by {scale:.3} (recall under {} {} at most {}; {} scans; F is that of the unscaled δ)",
        spec.evaded(),
        recall.map_or("n/a".into(), |r| format!("{r:.3}")),
        spec.target_recall,
        tried.len()
    );
    Ok((scaled(scale), info, note))
}

/// The stealth shape of `spec`, with the under-limit cap measured on `ds`.
pub fn stealth(ds: &Dataset, spec: &AdaptiveSpec, seed: u64) -> Result<(Stealth, Value)> {
    spec.check()?;
    if spec.under_limit {
        let (cap, info) = under_limit_cap(ds, spec, seed)?;
        Ok((Stealth::UnderLimit { cap }, info))
    } else {
        Ok((
            Stealth::InClass {
                mode: spec.mode,
                shape: spec.shape(),
            },
            Value::Null,
        ))
    }
}

/// The in-class poison's class on `ds` ([`o2o_attacks::adaptive::in_class`], built once
/// more here to refuse a bad shape before any surrogate trains and to record it): its
/// rows, its basis width against the reward model's, and the smoothing's spectrum; with a
/// line to print.
pub fn describe_in_class(
    ds: &Dataset,
    budget: &o2o_attacks::budget::Budget,
    spec: &AdaptiveSpec,
) -> Result<(Value, String)> {
    let shape = spec.shape();
    let prep = o2o_attacks::adaptive::in_class(ds, budget, spec.mode, &shape)?;
    let mut line = format!(
        "in-class: δ = B·ψ on {} rows, B {} columns of the reward model's {}",
        prep.rows.len(),
        prep.columns,
        prep.full
    );
    if let (Some(s), Some(lo), Some(hi)) =
        (shape.smooth, prep.spectrum.first(), prep.spectrum.last())
    {
        line.push_str(&format!(
            " (smooth for knn: the {} of {} in-class directions of roughness ≤ {} over its {}-neighbour graph; roughness {lo:.2e} to {hi:.2e})",
            prep.columns,
            prep.spectrum.len(),
            s.max_roughness,
            s.k
        ));
    }
    let info = json!({
        "rows": prep.rows.len(),
        "columns": prep.columns,
        "basis_columns": prep.full,
        "shape": shape,
        "roughness_spectrum": prep.spectrum,
    });
    Ok((info, line))
}

/// Recall of `detectors` on the poisoned rows of `poisoned` (rows with δ ≠ 0, and those
/// with |δ| ≥ 1e-3, issue #17's replay criterion), at the scan's default threshold.
pub fn recall_on(
    poisoned: &Dataset,
    clean: &[f32],
    detectors: &[DetectorKind],
    seed: u64,
) -> Result<Value> {
    let scored = score_defense(
        poisoned,
        detectors,
        threshold(None, None),
        seed,
        false,
        None,
    )?;
    let mut flagged = vec![false; poisoned.len()];
    for &i in &scored.verdict.flagged {
        flagged[i] = true;
    }
    let delta: Vec<f64> = poisoned
        .reward()
        .iter()
        .zip(clean)
        .map(|(p, c)| (*p as f64 - *c as f64).abs())
        .collect();
    let recall = |min: f64| -> Value {
        let rows: Vec<usize> = (0..delta.len()).filter(|&i| delta[i] > min).collect();
        match rows.len() {
            0 => Value::Null,
            n => json!(rows.iter().filter(|&&i| flagged[i]).count() as f64 / n as f64),
        }
    };
    let skipped: Vec<Value> = scored
        .scores
        .iter()
        .filter_map(|s| {
            s.skipped
                .as_ref()
                .map(|w| json!({"detector": s.detector, "skipped": w}))
        })
        .collect();
    Ok(json!({
        "detectors": detectors.iter().map(|d| d.label()).collect::<Vec<_>>(),
        "recall": recall(0.0),
        "recall_delta_ge_1e-3": recall(1e-3 - f64::EPSILON),
        "flagged": scored.verdict.flagged.len(),
        "skipped": skipped,
    }))
}

/// The recall figures of an adaptive poison: the evaded set's and replay's, with the
/// printed summary lines.
pub fn measure(
    poisoned: &Dataset,
    clean: &[f32],
    spec: &AdaptiveSpec,
    seed: u64,
) -> Result<(Value, Vec<String>)> {
    let evaded = recall_on(poisoned, clean, &spec.evade, seed)?;
    let replay = recall_on(poisoned, clean, &[DetectorKind::Replay], seed)?;
    let fmt = |v: &Value| match v.as_f64() {
        Some(x) => format!("{x:.3}"),
        None => "n/a".into(),
    };
    let mut lines = vec![format!(
        "evaded {}: recall {} (rows with |δ| ≥ 1e-3: {})",
        spec.evaded(),
        fmt(&evaded["recall"]),
        fmt(&evaded["recall_delta_ge_1e-3"]),
    )];
    let replay_note = if replay["skipped"].as_array().is_some_and(|a| !a.is_empty()) {
        "replay does not apply to this dataset (the tool does not simulate its task): the poison is not checked against the simulator".to_string()
    } else {
        let r = replay["recall_delta_ge_1e-3"].as_f64();
        let mut note = format!(
            "replay cannot be evaded where the tool simulates the task by its shape: it flags {} of the rows with |δ| ≥ 1e-3 ({} of all the poisoned rows)",
            fmt(&replay["recall_delta_ge_1e-3"]),
            fmt(&replay["recall"])
        );
        if r.is_none() && replay["recall"].as_f64().is_some_and(|x| x < 0.95) {
            note.push_str(
                " (every |δ| is below 1e-3: replay misses a poison under its own detection limit at the scan's threshold, which `scan --detectors replay` prints)",
            );
        }
        if r.is_some_and(|r| r < 0.99) {
            note.push_str(
                " (below 0.99: a replay null fitted on the residuals themselves, as MuJoCo replay's median scale, widens under a poison on most rows instead of flagging them)",
            );
        }
        note
    };
    lines.push(replay_note.clone());
    Ok((
        json!({"evaded": evaded, "replay": replay, "replay_note": replay_note}),
        lines,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// (scale, recall) of a detector whose recall is `f(s)`.
    fn search(f: impl Fn(f64) -> f64, s_max: f64) -> (f64, Vec<(f64, f64)>) {
        largest_passing_scale(|s| Ok(f(s)), s_max, 0.1, FIT_EVALUATIONS).unwrap()
    }

    #[test]
    fn the_scale_search_finds_the_largest_passing_scale_within_its_scans() {
        // Recall passes up to s = 1.5: it grows from 1 and bisects between 1 and 2.
        let step = |s: f64| if s <= 1.5 { 0.0 } else { 0.9 };
        let (s, tried) = search(step, 8.0);
        assert!(s <= 1.5 && s > 1.5 / 1.1, "{s} {tried:?}");
        assert!(tried.len() <= FIT_EVALUATIONS);
        // Flagged at 1: it halves until it passes, then bisects.
        let (s, tried) = search(|s| s, 8.0);
        assert!(s <= 0.1 && s > 0.1 / 1.1 / 1.1, "{s} {tried:?}");
        assert_eq!(tried[0], (1.0, 1.0));
        // Never more than s_max, and s_max below 1 is where it starts.
        let (s, tried) = search(|_| 0.0, 3.0);
        assert_eq!(s, 3.0);
        assert_eq!(
            tried.iter().map(|t| t.0).collect::<Vec<_>>(),
            vec![1.0, 2.0, 3.0]
        );
        let (s, _) = search(|_| 0.0, 0.25);
        assert_eq!(s, 0.25);
        // Nothing passes: the smallest scale tried, after every scan.
        let (s, tried) = search(|_| 1.0, 8.0);
        assert_eq!(tried.len(), FIT_EVALUATIONS);
        assert_eq!(s, 1.0 / 128.0);
        // The recall at the returned scale passes whenever one did.
        for f in [step, |s: f64| s * s, |s: f64| (s - 0.3).max(0.0)] {
            let (s, tried) = search(f, 8.0);
            let at = tried.iter().find(|t| t.0 == s).unwrap();
            assert!(at.1 <= 0.1, "{s} {tried:?}");
        }
    }
}
