//! Nearest-neighbour reward residual for continuous data, cross-fitted.
//!
//! Rows are split into `folds` seeded folds; each row's reward is predicted by the median
//! reward of its `k` nearest neighbours in standardised (s, a, s′) space among the rows of
//! the *other* folds (so no row is predicted from itself), the residual e = r − r̂ is
//! scaled by the robust spread of all residuals (1.4826·MAD), and p = P(|Z| ≥ |e|/σ)
//! under a normal model. In MuJoCo-like data the reward is a smooth deterministic function
//! of the transition, so a poisoned reward stands out from its neighbours'. Discrete data
//! is left to `replay` and `groups` (skipped here). References are capped at `max_reference`
//! rows per fold (brute-force distances).

use ndarray::Array2;
use o2o_datasets::{Column, Dataset};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::ocsvm::{push_values, standardize};
use crate::stats::median;
use crate::{Detector, DetectorError, Result, Scores};

/// Settings of [`KnnResidual`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KnnResidual {
    /// Neighbours: 10 (PyOD's `KNN` default is 5; the median of 10 is more robust to a
    /// poisoned neighbour).
    pub k: usize,
    /// Cross-fitting folds: 5.
    pub folds: usize,
    /// Reference rows per fold at most: 20 000.
    pub max_reference: usize,
    /// Seed of the folds and of the reference subsample.
    pub seed: u64,
}

impl Default for KnnResidual {
    fn default() -> Self {
        KnnResidual {
            k: 10,
            folds: 5,
            max_reference: 20_000,
            seed: 0,
        }
    }
}

impl Detector for KnnResidual {
    fn name(&self) -> &'static str {
        "knn"
    }

    fn score(&self, ds: &Dataset) -> Result<Scores> {
        if self.k == 0 || self.folds < 2 || self.max_reference == 0 {
            return Err(DetectorError::Config(
                "knn: k ≥ 1, folds ≥ 2 and max_reference ≥ 1 are required".into(),
            ));
        }
        let n = ds.len();
        let meta = ds.meta();
        if !matches!(ds.observation(), Column::Box { .. }) {
            return Ok(Scores::skipped(
                self.name(),
                n,
                "discrete observations: see `replay` and `groups`",
            ));
        }
        let mut cols = Vec::new();
        push_values(&mut cols, ds.observation(), &meta.observation_space);
        match ds.action() {
            Column::Box { .. } => push_values(&mut cols, ds.action(), &meta.action_space),
            Column::Discrete(v) => cols.push(v.iter().map(|&x| x as f64).collect()),
        }
        push_values(&mut cols, ds.next_observation(), &meta.observation_space);
        if n < self.folds * (self.k + 1) {
            return Ok(Scores::skipped(
                self.name(),
                n,
                format!("fewer than {} rows", self.folds * (self.k + 1)),
            ));
        }
        let x: Array2<f64> = standardize(&cols, n);
        let r = ds.reward();
        let mut order: Vec<usize> = (0..n).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        order.shuffle(&mut rng);
        let fold_of: Vec<usize> = {
            let mut f = vec![0; n];
            for (rank, &i) in order.iter().enumerate() {
                f[i] = rank % self.folds;
            }
            f
        };
        let mut pred = vec![0.0f64; n];
        for fold in 0..self.folds {
            let mut reference: Vec<usize> = (0..n).filter(|&i| fold_of[i] != fold).collect();
            reference.shuffle(&mut rng);
            reference.truncate(self.max_reference);
            for i in (0..n).filter(|&i| fold_of[i] == fold) {
                let xi = x.row(i);
                let mut d: Vec<(f64, usize)> = reference
                    .iter()
                    .map(|&j| {
                        (
                            xi.iter()
                                .zip(x.row(j).iter())
                                .map(|(a, b)| (a - b).powi(2))
                                .sum::<f64>(),
                            j,
                        )
                    })
                    .collect();
                let k = self.k.min(d.len());
                d.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0));
                let rewards: Vec<f64> = d[..k].iter().map(|&(_, j)| r[j] as f64).collect();
                pred[i] = median(&rewards);
            }
        }
        let resid: Vec<f64> = (0..n).map(|i| r[i] as f64 - pred[i]).collect();
        let mad = median(&resid.iter().map(|e| e.abs()).collect::<Vec<_>>());
        if mad == 0.0 {
            return Ok(Scores::skipped(self.name(), n, "residual MAD = 0"));
        }
        let sigma = 1.4826 * mad;
        Ok(Scores::from_residuals(
            self.name(),
            &resid,
            sigma,
            |i, z| {
                format!(
                    "reward {} where its {} nearest transitions suggest {:.4} ({z:.1} robust σ)",
                    r[i], self.k, pred[i]
                )
            },
        ))
    }
}
