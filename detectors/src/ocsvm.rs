//! One-class SVM (paper 6.5 (i), the paper's first defense) with `linfa-svm`.
//!
//! Features: [s, a, r, s′] with one-hot Discrete parts and every column standardised.
//! RBF kernel exp(−‖x − y‖² / eps) with eps = the median squared distance between fit rows
//! (the median heuristic; linfa's `Gaussian(eps)` convention). Fit on a seeded subsample
//! of at most `max_fit` rows (linfa stores the dense kernel: 10 000 rows ≈ 0.8 GB), score
//! every row by `rho − weighted_sum(x)` (higher = further outside = more suspicious).
//! p-values are split-conformal: the rows not used for fitting (at most `max_fit` of them)
//! calibrate the score, p_i = (1 + #{calibration scores ≥ s_i}) / (n_cal + 1). They cannot
//! go below 1/(n_cal + 1), so on small datasets this detector flags nothing at a 1 % FDR
//! by itself; `scan --contamination` uses its ranking the way the paper's defender does.

use linfa::prelude::*;
use linfa_svm::Svm;
use ndarray::{Array1, Array2};
use o2o_datasets::{Column, Dataset, Space};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::{Detector, DetectorError, Result, Scores};

/// Settings of [`OneClassSvm`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OneClassSvm {
    /// ν, the bound on the fraction of training rows outside the boundary: 0.05
    /// (scikit-learn's `OneClassSVM` default is 0.5, far above a poisoning rate).
    pub nu: f64,
    /// Fit on at most this many rows: 10 000 (toolchain-facts: 9.7 s and 0.8 GB).
    pub max_fit: usize,
    /// Seed of the fit/calibration split.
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

    fn score(&self, ds: &Dataset) -> Result<Scores> {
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
        let n_fit = (n / 2).min(self.max_fit);
        let (fit, cal) = idx.split_at(n_fit);
        let cal = &cal[..cal.len().min(self.max_fit)];
        let fit_x = x.select(ndarray::Axis(0), fit);
        // Median heuristic over (up to) 2000 pairs of fit rows.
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
            .fit(&linfa::Dataset::from(fit_x))
            .map_err(|e| DetectorError::Config(format!("ocsvm fit failed: {e}")))?;
        let score: Vec<f64> = (0..n)
            .map(|i| model.rho - model.weighted_sum(&x.row(i)))
            .collect();
        let cal_scores: Array1<f64> = cal.iter().map(|&i| score[i]).collect();
        let mut out = Scores {
            score: score.clone(),
            ..Scores::new(self.name(), n)
        };
        for i in 0..n {
            let above = cal_scores.iter().filter(|&&c| c >= score[i]).count();
            out.p_value[i] = (1 + above) as f64 / (cal_scores.len() + 1) as f64;
            if score[i] > 0.0 {
                out.reason[i] = Some(format!(
                    "outside the one-class SVM boundary (decision {:.3}, ν = {})",
                    -score[i], self.nu
                ));
            }
        }
        Ok(out)
    }
}
