//! One-class SVM (paper 6.5 (i), the paper's first defense) with `linfa-svm`.
//!
//! Features: [s, a, r, s′] with one-hot Discrete parts and every column standardised.
//! RBF kernel exp(−‖x − y‖² / eps) with eps = the median squared distance between fit rows
//! (the median heuristic; linfa's `Gaussian(eps)` convention). Fit on a seeded subsample
//! of at most `max_fit` rows (linfa stores the dense kernel: 10 000 rows ≈ 0.8 GB), score
//! every row by `rho − weighted_sum(x)` (higher = further outside = more suspicious).
//!
//! p-values are model-based: a normal model of the decision scores of clean rows, fitted
//! robustly (median and 1.4826·MAD over every row, so a poisoned minority does not move
//! it), and p = P(Z ≥ (s − median)/σ), one-sided (only rows further outside than usual
//! are suspicious). Unlike split-conformal p-values, which cannot go below
//! 1/(calibration rows + 1) and so never pass Benjamini–Hochberg at 1 % on a 195-row
//! dataset, these reach far below it for a row well outside the boundary (a reward of 25
//! where the others are 0 or 1), and stay near 0.5 for the bulk. The null is a Student t
//! with 3 degrees of freedom rather than a normal: on clean random Hopper-v5 a normal
//! model flagged 68 of 4475 rows. On discrete data the SVM also finds the rarest clean
//! transitions as isolated as a poisoned reward (one row of the paper's FrozenLake data):
//! it is a novelty detector, not a reward check, hence not a default. Scoring costs rows
//! × support vectors × features (two threads).

use linfa::prelude::*;
use linfa_svm::Svm;
use ndarray::Array2;
use o2o_datasets::{Column, Dataset, Space};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::stats::{median, t3_two_sided};
use crate::{Detector, DetectorError, Progress, Result, Scores};

/// Settings of [`OneClassSvm`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OneClassSvm {
    /// ν, the bound on the fraction of training rows outside the boundary: 0.05
    /// (scikit-learn's `OneClassSVM` default is 0.5, far above a poisoning rate).
    pub nu: f64,
    /// Fit on at most this many rows: 10 000 (toolchain-facts: 9.7 s and 0.8 GB).
    pub max_fit: usize,
    /// Seed of the fit subsample.
    pub seed: u64,
}

impl Default for OneClassSvm {
    fn default() -> Self {
        OneClassSvm {
            nu: 0.05,
            max_fit: 10_000,
            seed: 0,
        }
    }
}

/// Appends `col`'s values as feature columns: one-hot for Discrete, one column per float
/// for Box.
pub(crate) fn push_values(out: &mut Vec<Vec<f64>>, col: &Column, space: &Space) {
    match (col, space) {
        (Column::Discrete(v), Space::Discrete { n, start }) => {
            for k in 0..*n as i64 {
                out.push(
                    v.iter()
                        .map(|x| if *x - start == k { 1.0 } else { 0.0 })
                        .collect(),
                );
            }
        }
        (Column::Box { width, values }, _) => {
            for j in 0..*width {
                out.push(
                    values
                        .iter()
                        .skip(j)
                        .step_by(*width)
                        .map(|&x| x as f64)
                        .collect(),
                );
            }
        }
        _ => {}
    }
}

/// Standardised [s, a, s′] features (no reward), rows × columns: what a reward model reads.
pub fn transition_features(ds: &Dataset) -> Array2<f64> {
    let meta = ds.meta();
    let mut cols: Vec<Vec<f64>> = Vec::new();
    push_values(&mut cols, ds.observation(), &meta.observation_space);
    push_values(&mut cols, ds.action(), &meta.action_space);
    push_values(&mut cols, ds.next_observation(), &meta.observation_space);
    standardize(&cols, ds.len())
}

/// What a reward model of r(s, a, s′, terminal) reads, standardised, row-major f32, and
/// the number of columns: [s, a, s′] (one-hot Discrete parts) and the terminal flag.
/// The flag matters: a locomotion task pays its "healthy" bonus only on rows that do
/// not end the episode, so a fall is a jump of the reward that (s, a, s′) alone hides.
pub(crate) fn reward_features_f32(ds: &Dataset) -> (Vec<f32>, usize) {
    let meta = ds.meta();
    let mut cols: Vec<Vec<f64>> = Vec::new();
    push_values(&mut cols, ds.observation(), &meta.observation_space);
    push_values(&mut cols, ds.action(), &meta.action_space);
    push_values(&mut cols, ds.next_observation(), &meta.observation_space);
    cols.push(
        ds.terminal()
            .iter()
            .map(|&t| if t { 1.0 } else { 0.0 })
            .collect(),
    );
    let (n, d) = (ds.len(), cols.len());
    let mut x = vec![0f32; n * d];
    for (j, c) in cols.iter().enumerate() {
        let mean = c.iter().sum::<f64>() / n.max(1) as f64;
        let sd = (c.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n.max(1) as f64).sqrt();
        for (i, v) in c.iter().enumerate() {
            x[i * d + j] = if sd > 0.0 {
                ((v - mean) / sd) as f32
            } else {
                0.0
            };
        }
    }
    (x, d)
}

/// Standardised [s, a, r, s′] features, rows × columns.
pub fn features(ds: &Dataset) -> Array2<f64> {
    let meta = ds.meta();
    let mut cols: Vec<Vec<f64>> = Vec::new();
    push_values(&mut cols, ds.observation(), &meta.observation_space);
    push_values(&mut cols, ds.action(), &meta.action_space);
    cols.push(ds.reward().iter().map(|&x| x as f64).collect());
    push_values(&mut cols, ds.next_observation(), &meta.observation_space);
    standardize(&cols, ds.len())
}

/// Columns → a rows × columns matrix with every column standardised (constant columns
/// become 0).
pub fn standardize(cols: &[Vec<f64>], n: usize) -> Array2<f64> {
    let mut x = Array2::<f64>::zeros((n, cols.len()));
    for (j, c) in cols.iter().enumerate() {
        let mean = c.iter().sum::<f64>() / n.max(1) as f64;
        let sd = (c.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n.max(1) as f64).sqrt();
        for i in 0..n {
            x[[i, j]] = if sd > 0.0 { (c[i] - mean) / sd } else { 0.0 };
        }
    }
    x
}

impl Detector for OneClassSvm {
    fn name(&self) -> &'static str {
        "ocsvm"
    }

    /// Plants are not scored: the default rescoring would refit the SVM once per copy of
    /// the dataset (tens of fits, far beyond the scan's own time). Its limit is "not
    /// measured", and it counts as p = 1 for plants in the combination (conservative).
    fn score_with_plants(
        &self,
        ds: &Dataset,
        _plants: &[crate::Plant],
        progress: Progress<'_>,
    ) -> Result<(Scores, Option<Vec<f64>>)> {
        Ok((self.score_with_progress(ds, progress)?, None))
    }

    fn score_with_progress(&self, ds: &Dataset, progress: Progress<'_>) -> Result<Scores> {
        if !(self.nu > 0.0 && self.nu <= 1.0) || self.max_fit < 2 {
            return Err(DetectorError::Config(format!(
                "ocsvm: nu {} must be in (0, 1] and max_fit ≥ 2",
                self.nu
            )));
        }
        let n = ds.len();
        if n < 4 {
            return Ok(Scores::skipped(self.name(), n, "fewer than 4 rows"));
        }
        let x = features(ds);
        let mut idx: Vec<usize> = (0..n).collect();
        idx.shuffle(&mut ChaCha8Rng::seed_from_u64(self.seed));
        let n_fit = n.min(self.max_fit);
        let mut fit = idx[..n_fit].to_vec();
        fit.sort_unstable();
        let fit_x = x.select(ndarray::Axis(0), &fit);
        // Median heuristic over the pairs of (up to) 64 fit rows.
        let mut d2: Vec<f64> = Vec::new();
        for a in 0..fit.len().min(64) {
            for b in (a + 1)..fit.len().min(64) {
                d2.push(
                    fit_x
                        .row(a)
                        .iter()
                        .zip(fit_x.row(b).iter())
                        .map(|(p, q)| (p - q).powi(2))
                        .sum(),
                );
            }
        }
        d2.sort_by(|p, q| p.total_cmp(q));
        let eps = d2
            .get(d2.len() / 2)
            .copied()
            .filter(|&e| e > 0.0)
            .unwrap_or(1.0);
        let model = Svm::<f64, linfa::dataset::Pr>::params()
            .nu_weight(self.nu)
            .gaussian_kernel(eps)
            .fit(&linfa::Dataset::from(fit_x.clone()))
            .map_err(|e| DetectorError::Config(format!("ocsvm fit failed: {e}")))?;
        // The support vectors and their weights, as linfa's `weighted_sum` selects them.
        let sv: Vec<(usize, f64)> = model
            .alpha
            .iter()
            .enumerate()
            .filter(|(_, a)| a.abs() > 100.0 * f64::EPSILON)
            .map(|(j, &a)| (j, a))
            .collect();
        if sv.is_empty() {
            return Ok(Scores::skipped(
                self.name(),
                n,
                "the fit has no support vectors",
            ));
        }
        let score_row = |i: usize| -> f64 {
            let xi = x.row(i);
            let mut sum = 0.0;
            for &(j, a) in &sv {
                let d2: f64 = xi
                    .iter()
                    .zip(fit_x.row(j).iter())
                    .map(|(p, q)| (p - q).powi(2))
                    .sum();
                sum += a * (-d2 / eps).exp();
            }
            model.rho - sum
        };
        let half = n.div_ceil(2);
        let done = std::sync::atomic::AtomicU64::new(0);
        let run = |rows: std::ops::Range<usize>| -> Vec<f64> {
            rows.map(|i| {
                if i % 4096 == 0 {
                    done.fetch_add(4096, std::sync::atomic::Ordering::Relaxed);
                }
                score_row(i)
            })
            .collect()
        };
        let (mut scored, rest) = std::thread::scope(|s| {
            let h = s.spawn(|| run(half..n));
            let mut first = Vec::with_capacity(n);
            for start in (0..half).step_by(4096) {
                first.extend(run(start..(start + 4096).min(half)));
                progress(done.load(std::sync::atomic::Ordering::Relaxed), n as u64);
            }
            (first, h.join())
        });
        scored.extend(
            rest.map_err(|_| DetectorError::Config("ocsvm: a worker thread panicked".into()))?,
        );
        let center = median(&scored);
        let sigma = 1.4826
            * median(
                &scored
                    .iter()
                    .map(|s| (s - center).abs())
                    .collect::<Vec<_>>(),
            );
        let mut out = Scores::new(self.name(), n);
        for (i, score) in scored.into_iter().enumerate() {
            out.score[i] = score;
            if sigma > 0.0 {
                let z = (score - center) / sigma;
                out.p_value[i] = if z > 0.0 { t3_two_sided(z) / 2.0 } else { 1.0 };
            }
            if score > 0.0 {
                out.reason[i] = Some(format!(
                    "outside the one-class SVM boundary (decision {:.3}, ν = {}; p = {:.1e})",
                    -score, self.nu, out.p_value[i]
                ));
            }
        }
        Ok(out)
    }
}
