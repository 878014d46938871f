//! Injection–recovery detection limit: how large a poison on one row the scan would have
//! caught.
//!
//! A clean verdict says only that the detectors found no evidence. To put a number on
//! "no evidence", the scan plants synthetic poisons of known size on copies of seeded
//! random rows, scores the copies through the same detectors (the same fitted models,
//! folds and null scales as the real rows) and the same threshold, and measures the
//! recall at each size: the classic injection–recovery test of survey completeness
//! (e.g. exoplanet transit searches; Christiansen et al. 2013, ApJS 207, 35). Here:
//!
//! - **Grid**: `points` values of |δ| spaced evenly in log from the float noise (the f32
//!   spacing at the rewards' scale, 2⁻²³ · the 99.5 % quantile of |r|) to the rewards'
//!   spread (the 0.5 %–99.5 % quantile range, [`reward_spread`]).
//! - **Plants**: at each |δ|, `per_point` copies of rows drawn once without replacement
//!   from the seeded RNG (the same rows at every |δ|, so the curve varies only with |δ|),
//!   half with reward r + |δ| and half with r − |δ| (rounded to f32, as the file stores it).
//! - **Scoring**: [`Detector::score_with_plants`]. A detector with a fitted model scores a
//!   copy under that model without refitting (the cross-fitted reward model predicts the
//!   copy by its row's out-of-fold model); the default rescoring puts each plant in place
//!   of its row in a copy of the dataset, at most 2 % of the rows per copy (the poison
//!   ratio of the paper's benchmarks), and reads off the planted rows.
//! - **Threshold**: a plant counts as recovered when its p-value is at most the cut one
//!   more flagged row would need: Benjamini–Hochberg at FDR q with k real rows rejected
//!   rejects an added row with p ≤ q·(k + 1)/(n + 1) (sufficient, since the k real
//!   rejections stay rejected in the n + 1 rows); with a contamination fraction, p at most
//!   the largest flagged row's. Per detector the cut comes from that detector alone (its
//!   own flags, as `flagged_alone`); for the combination, from the combined p-values with
//!   a plant's combined p = min(1, D · min_d p_d) as [`combine`](crate::combine) does.
//! - **Limit**: the smallest grid |δ| from which the recall stays ≥ `recall` (0.9) to the
//!   end of the grid; `None` when even the spread is not recovered.
//!
//! Planted rows are never rows of the dataset: they enter no `flagged` list and no verdict.
//!
//! Known optimism: a planted δ is independent of its row, while an attacker chooses δ per
//! row (O2OP puts the largest δ where the victim's value is most sensitive, an adaptive
//! attacker where the detector's model is least sure); the limit is what an
//! *uninformed* poison of that size faces.

use rand::seq::index::sample;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use o2o_datasets::Dataset;

use crate::combine::benjamini_hochberg;
use crate::stats::{quantile, reward_spread};
use crate::{Detector, DetectorError, Result, Scores, Threshold};

/// Settings of the injection–recovery test.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitConfig {
    /// |δ| values of the log grid: 25 (about 2.5 per decade over the ~7 decades from f32
    /// noise to the spread).
    pub points: usize,
    /// Plants per |δ| (half of each sign): 200, so a recall of 0.9 is measured to ±0.02
    /// (its binomial standard error).
    pub per_point: usize,
    /// Recall that defines the limit: 0.9 (the "flagged with probability ≥ 0.9").
    pub recall: f64,
    /// Seed of the planted rows.
    pub seed: u64,
}

impl Default for LimitConfig {
    fn default() -> Self {
        LimitConfig {
            points: 25,
            per_point: 200,
            recall: 0.9,
            seed: 0,
        }
    }
}

impl LimitConfig {
    fn check(&self) -> Result<()> {
        if self.points < 2 || self.per_point < 2 || !(self.recall > 0.0 && self.recall <= 1.0) {
            return Err(DetectorError::Config(
                "limit: points ≥ 2, per_point ≥ 2 and recall in (0, 1] are required".into(),
            ));
        }
        Ok(())
    }
}

/// One planted copy of a row: row `row`'s transition with reward `reward`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Plant {
    /// The row whose transition is copied.
    pub row: usize,
    /// The planted reward (the row's reward ± |δ|, in f32).
    pub reward: f32,
}

/// The plants of one test: the |δ| grid and `per_point` plants per grid value, grid-major
/// (`plants[g * per_point + k]` is plant k of `grid[g]`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Injection {
    /// The |δ| values, ascending.
    pub grid: Vec<f64>,
    /// Plants per grid value.
    pub per_point: usize,
    /// Every plant, grid-major.
    pub plants: Vec<Plant>,
}

/// Draws the plants of `ds` for `cfg` (seeded; no plants for an empty dataset).
pub fn plant(ds: &Dataset, cfg: &LimitConfig) -> Result<Injection> {
    cfg.check()?;
    let r = ds.reward();
    let n = r.len();
    if n == 0 {
        return Ok(Injection {
            grid: Vec::new(),
            per_point: cfg.per_point,
            plants: Vec::new(),
        });
    }
    let hi = reward_spread(r);
    let abs: Vec<f64> = r.iter().map(|&x| (x as f64).abs()).collect();
    let scale = quantile(&abs, 0.995).max(f64::MIN_POSITIVE);
    // The f32 spacing at the rewards' scale: smaller changes do not survive storage.
    let lo = (scale * f64::from(f32::EPSILON))
        .min(hi * 1e-6)
        .max(hi * 1e-9);
    let grid: Vec<f64> = (0..cfg.points)
        .map(|g| lo * (hi / lo).powf(g as f64 / (cfg.points - 1) as f64))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x6c69_6d69_7400);
    let rows: Vec<usize> = if n >= cfg.per_point {
        sample(&mut rng, n, cfg.per_point).into_vec()
    } else {
        // Fewer rows than plants: rows drawn with replacement.
        (0..cfg.per_point).map(|_| rng.random_range(0..n)).collect()
    };
    let mut plants = Vec::with_capacity(grid.len() * rows.len());
    for &d in &grid {
        for (k, &row) in rows.iter().enumerate() {
            let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
            plants.push(Plant {
                row,
                reward: (r[row] as f64 + sign * d) as f32,
            });
        }
    }
    Ok(Injection {
        grid,
        per_point: cfg.per_point,
        plants,
    })
}

/// The default way a detector scores plants: each plant put in place of its row in a copy
/// of the dataset, at most 2 % of the rows (and one plant per row) per copy, the copy
/// scored in full, the planted rows' p-values read off. Exact for any detector, at the
/// cost of one scoring per copy; detectors with fitted models override
/// [`Detector::score_with_plants`] to reuse them.
pub fn rescore_substituted<D: Detector + ?Sized>(
    detector: &D,
    ds: &Dataset,
    plants: &[Plant],
) -> Result<Vec<f64>> {
    let n = ds.len();
    let cap = (n / 50).max(1);
    let mut out = vec![1.0; plants.len()];
    let mut pending: Vec<usize> = (0..plants.len()).collect();
    while !pending.is_empty() {
        let mut used = std::collections::HashSet::new();
        let mut round = Vec::new();
        let mut rest = Vec::new();
        for &k in &pending {
            if round.len() < cap && used.insert(plants[k].row) {
                round.push(k);
            } else {
                rest.push(k);
            }
        }
        let mut reward = ds.reward().to_vec();
        for &k in &round {
            reward[plants[k].row] = plants[k].reward;
        }
        let copy = ds.with_rewards(reward)?;
        let s = detector.score(&copy)?;
        for &k in &round {
            out[k] = s.p_value[plants[k].row];
        }
        pending = rest;
    }
    Ok(out)
}

/// One recall curve and its limit.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LimitCurve {
    /// `combined` or the detector's name.
    pub detector: String,
    /// The smallest grid |δ| from which the recall stays ≥ the target; `None` when the
    /// largest |δ| is not recovered, or the detector did not apply.
    pub detection_limit: Option<f64>,
    /// Recall of the plants at each grid |δ| (empty when not measured).
    pub recall: Vec<f64>,
    /// Why there is no curve (a skipped detector, one that cannot score plants).
    pub not_measured: Option<String>,
}

/// The detection limits of a scan: per detector and combined, over one grid.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Limits {
    /// The |δ| grid, ascending.
    pub grid: Vec<f64>,
    /// Plants per grid value.
    pub per_point: usize,
    /// The target recall.
    pub recall: f64,
    /// One curve per detector, in the scan's order.
    pub detectors: Vec<LimitCurve>,
    /// The combination's curve (Bonferroni of the minimum, as the verdict).
    pub combined: LimitCurve,
}

/// The p-value of every plant from `p_of(plant)`, for a detector that scores a plant by its
/// row's fitted model (a plant copies its row's transition, only the reward differs).
/// A plant whose row is not in the dataset of `rows` rows is an error naming `detector`.
pub fn score_plants(
    detector: &str,
    rows: usize,
    plants: &[Plant],
    mut p_of: impl FnMut(&Plant) -> f64,
) -> Result<Vec<f64>> {
    plants
        .iter()
        .map(|pl| match pl.row < rows {
            true => Ok(p_of(pl)),
            false => Err(DetectorError::Config(format!(
                "{detector}: planted row {} of a dataset of {rows} rows",
                pl.row
            ))),
        })
        .collect()
}

/// The largest p-value that one more flagged row would need under `threshold`, given the
/// real rows' p-values `p` (see the module doc); negative when nothing can be flagged.
pub fn plant_cut(p: &[f64], threshold: Threshold) -> f64 {
    let n = p.len();
    match threshold {
        Threshold::Fdr(q) => {
            let k = benjamini_hochberg(p, q).len();
            q * (k + 1) as f64 / (n + 1) as f64
        }
        Threshold::Contamination(c) => {
            let k = (c * n as f64).round() as usize;
            if k == 0 || n == 0 {
                return -1.0;
            }
            let mut v = p.to_vec();
            v.sort_by(|a, b| a.total_cmp(b));
            v[k.min(n) - 1]
        }
    }
}

fn curve(name: &str, plant_p: &[f64], cut: f64, inj: &Injection, target: f64) -> LimitCurve {
    let recall: Vec<f64> = plant_p
        .chunks(inj.per_point)
        .map(|c| c.iter().filter(|&&p| p <= cut).count() as f64 / c.len() as f64)
        .collect();
    // The smallest |δ| from which every larger grid value is recovered at the target.
    let mut limit = None;
    for (g, &rec) in recall.iter().enumerate().rev() {
        if rec >= target {
            limit = Some(inj.grid[g]);
        } else {
            break;
        }
    }
    LimitCurve {
        detector: name.into(),
        detection_limit: limit,
        recall,
        not_measured: None,
    }
}

/// The limits from the real rows' `scores`, the plants' p-values per detector (`None`
/// where a detector cannot score plants) and the real verdict's combined p-values.
pub fn limits(
    scores: &[Scores],
    planted: &[Option<Vec<f64>>],
    combined_p: &[f64],
    threshold: Threshold,
    inj: &Injection,
    target: f64,
) -> Result<Limits> {
    if scores.len() != planted.len() {
        return Err(DetectorError::Length(
            "plants".into(),
            planted.len(),
            scores.len(),
        ));
    }
    let m = inj.plants.len();
    let none = |name: &str, why: String| LimitCurve {
        detector: name.into(),
        detection_limit: None,
        recall: Vec::new(),
        not_measured: Some(why),
    };
    let mut detectors = Vec::new();
    let mut active = 0usize;
    let mut best = vec![1.0f64; m];
    for (s, p) in scores.iter().zip(planted) {
        if let Some(why) = &s.skipped {
            detectors.push(none(&s.detector, format!("skipped: {why}")));
            continue;
        }
        active += 1;
        let Some(p) = p else {
            detectors.push(none(
                &s.detector,
                "this detector does not score planted rows (counted as p = 1 in the combination)"
                    .into(),
            ));
            continue;
        };
        if p.len() != m {
            return Err(DetectorError::Length(s.detector.clone(), p.len(), m));
        }
        for (b, &x) in best.iter_mut().zip(p) {
            *b = b.min(x);
        }
        detectors.push(curve(
            &s.detector,
            p,
            plant_cut(&s.p_value, threshold),
            inj,
            target,
        ));
    }
    let combined = if active == 0 || m == 0 {
        none("combined", "no detector applied".into())
    } else {
        let d = active as f64;
        let p: Vec<f64> = best.iter().map(|&b| (b * d).min(1.0)).collect();
        curve(
            "combined",
            &p,
            plant_cut(combined_p, threshold),
            inj,
            target,
        )
    };
    Ok(Limits {
        grid: inj.grid.clone(),
        per_point: inj.per_point,
        recall: target,
        detectors,
        combined,
    })
}
