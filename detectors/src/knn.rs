//! Nearest-neighbour reward residual for continuous data, cross-fitted.
//!
//! Rows are split into `folds` seeded folds; each row's reward is predicted by the median
//! reward of its `k` nearest neighbours in standardised (s, a, s′) space among the rows of
//! the *other* folds with the same terminal flag (so no row is predicted from itself, and
//! a fall, which forfeits a locomotion task's healthy bonus, is compared with falls), the
//! residual e = r − r̂ is scaled by σ = max(1.4826·MAD(e), 1.4826·MAD of the row's own
//! neighbours' rewards, `floor`·spread), with the first MAD taken within the row's
//! terminal class (falls are few, their neighbours farther), the second making σ local
//! (neighbours that disagree, in a sparse region, predict poorly), and spread the
//! rewards' 0.5 %–99.5 % quantile range, and p = P(|Z| ≥ |e|/σ) under a normal model. In
//! MuJoCo-like data the reward is a smooth deterministic function of the transition, so a
//! poisoned reward stands out from its neighbours'. Discrete data is left to `replay` and
//! `groups` (skipped here). References are capped at `max_reference` rows per fold
//! (brute-force distances, two threads): the cost is rows × `max_reference` × features.
//! Measured on 100 000 clean random Hopper-v5 rows: 130–210 s, and 1 row flagged (13
//! without the local scale), where `model` takes about a second and flags none; hence
//! opt-in.

use ndarray::Array2;
use o2o_datasets::{Column, Dataset};
use serde::{Deserialize, Serialize};

use crate::crossfit::cross_fit;
use crate::limit::{Plant, score_plants};
use crate::ocsvm::{push_values, standardize};
use crate::stats::{median, reward_spread};
use crate::{Detector, DetectorError, Progress, Result, Scores};

/// Settings of [`KnnResidual`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KnnResidual {
    /// Neighbours: 10 (PyOD's `KNN` default is 5; the median of 10 is more robust to a
    /// poisoned neighbour).
    pub k: usize,
    /// Cross-fitting folds: 5.
    pub folds: usize,
    /// Reference rows per fold at most: 20 000 (a seeded subsample of the other folds).
    pub max_reference: usize,
    /// σ floor as a fraction of the reward spread: 0.05 (neighbours' rewards differ by
    /// more than a reward model's fit; measured on clean random Hopper-v5 data).
    pub floor: f64,
    /// Seed of the folds and of the reference subsample.
    pub seed: u64,
}

impl Default for KnnResidual {
    fn default() -> Self {
        KnnResidual {
            k: 10,
            folds: 5,
            max_reference: 20_000,
            floor: 0.05,
            seed: 0,
        }
    }
}

impl Detector for KnnResidual {
    fn name(&self) -> &'static str {
        "knn"
    }

    fn score_with_progress(&self, ds: &Dataset, progress: Progress<'_>) -> Result<Scores> {
        Ok(match self.fit(ds, progress)? {
            Err(skipped) => skipped,
            Ok(f) => f.scores(self, ds),
        })
    }

    /// A plant is scored against its row's cross-fitted neighbours and scales.
    fn score_with_plants(
        &self,
        ds: &Dataset,
        plants: &[Plant],
        progress: Progress<'_>,
    ) -> Result<(Scores, Option<Vec<f64>>)> {
        Ok(match self.fit(ds, progress)? {
            Err(skipped) => (skipped, Some(vec![1.0; plants.len()])),
            Ok(f) => {
                let term = ds.terminal();
                let p = score_plants("knn", ds.len(), plants, |pl| {
                    let i = pl.row;
                    let z = (pl.reward as f64 - f.pred[i]) / f.scale(i, term[i]);
                    crate::stats::normal_two_sided(z)
                })?;
                (f.scores(self, ds), Some(p))
            }
        })
    }
}

/// The cross-fitted neighbours' predictions and scales of a dataset.
struct KnnFit {
    pred: Vec<f64>,
    local: Vec<f64>,
    sigma: [f64; 2],
}

impl KnnFit {
    fn scale(&self, i: usize, terminal: bool) -> f64 {
        self.sigma[terminal as usize].max(self.local[i])
    }

    fn scores(&self, k: &KnnResidual, ds: &Dataset) -> Scores {
        let (r, term) = (ds.reward(), ds.terminal());
        let z: Vec<f64> = (0..ds.len())
            .map(|i| (r[i] as f64 - self.pred[i]) / self.scale(i, term[i]))
            .collect();
        Scores::from_residuals(k.name(), &z, 1.0, |i, z| {
            format!(
                "reward {} where its {} nearest transitions suggest {:.4} ({z:.1} robust σ)",
                r[i], k.k, self.pred[i]
            )
        })
    }
}

impl KnnResidual {
    /// The fit, or the skipped scores when the detector does not apply.
    fn fit(&self, ds: &Dataset, progress: Progress<'_>) -> Result<Result<KnnFit, Scores>> {
        if self.k == 0 || self.folds < 2 || self.max_reference == 0 || !(self.floor >= 0.0) {
            return Err(DetectorError::Config(
                "knn: k ≥ 1, folds ≥ 2, max_reference ≥ 1 and floor ≥ 0 are required".into(),
            ));
        }
        let n = ds.len();
        let meta = ds.meta();
        if !matches!(ds.observation(), Column::Box { .. }) {
            return Ok(Err(Scores::skipped(
                self.name(),
                n,
                "discrete observations: see `replay` and `groups`",
            )));
        }
        let mut cols = Vec::new();
        push_values(&mut cols, ds.observation(), &meta.observation_space);
        match ds.action() {
            Column::Box { .. } => push_values(&mut cols, ds.action(), &meta.action_space),
            Column::Discrete(v) => cols.push(v.iter().map(|&x| x as f64).collect()),
        }
        push_values(&mut cols, ds.next_observation(), &meta.observation_space);
        if n < self.folds * (self.k + 1) {
            return Ok(Err(Scores::skipped(
                self.name(),
                n,
                format!("fewer than {} rows", self.folds * (self.k + 1)),
            )));
        }
        let x: Array2<f64> = standardize(&cols, n);
        drop(cols);
        let r = ds.reward();
        let term = ds.terminal();
        let done = std::sync::atomic::AtomicU64::new(0);
        // 1.4826·MAD of each row's neighbours' rewards: where neighbours disagree (a sparse
        // region, a rare fast state) their median is a poor guess.
        let mut local = vec![0.0f64; n];
        let pred = cross_fit(
            n,
            self.folds,
            self.max_reference,
            self.seed,
            |_, train, test| {
                let by_flag: [Vec<usize>; 2] = [
                    train.iter().copied().filter(|&j| !term[j]).collect(),
                    train.iter().copied().filter(|&j| term[j]).collect(),
                ];
                let predict = |i: usize| -> (f64, f64) {
                    let same = &by_flag[term[i] as usize];
                    let reference = if same.len() >= self.k { same } else { train };
                    let xi = x.row(i);
                    let mut d: Vec<(f64, usize)> = reference
                        .iter()
                        .map(|&j| {
                            let dist = xi
                                .iter()
                                .zip(x.row(j).iter())
                                .map(|(a, b)| (a - b).powi(2))
                                .sum::<f64>();
                            (dist, j)
                        })
                        .collect();
                    let k = self.k.min(d.len());
                    d.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    let rewards: Vec<f64> = d[..k].iter().map(|&(_, j)| r[j] as f64).collect();
                    let m = median(&rewards);
                    let mad = median(&rewards.iter().map(|v| (v - m).abs()).collect::<Vec<_>>());
                    (m, mad)
                };
                // Two threads over disjoint halves of the fold: each row's prediction is
                // computed the same way whatever the split, so results do not depend on it.
                let half = test.len().div_ceil(2);
                let (a, b) = test.split_at(half);
                let count = |rows: &[usize]| -> Vec<(f64, f64)> {
                    let mut out = Vec::with_capacity(rows.len());
                    for (c, &i) in rows.iter().enumerate() {
                        out.push(predict(i));
                        if c % 1024 == 1023 {
                            done.fetch_add(1024, std::sync::atomic::Ordering::Relaxed);
                        }
                    }
                    out
                };
                let (mut pa, pb) = std::thread::scope(|s| {
                    let h = s.spawn(|| count(b));
                    // The progress callback is not `Sync`: only this thread calls it.
                    let mut pa = Vec::with_capacity(a.len());
                    for chunk in a.chunks(1024) {
                        pa.extend(count(chunk));
                        progress(done.load(std::sync::atomic::Ordering::Relaxed), n as u64);
                    }
                    (pa, h.join())
                });
                pa.extend(
                    pb.map_err(|_| DetectorError::Config("knn: a worker thread panicked".into()))?,
                );
                for (&i, &(_, mad)) in test.iter().zip(&pa) {
                    local[i] = 1.4826 * mad;
                }
                Ok(pa.into_iter().map(|(m, _)| m).collect())
            },
        )?;
        let resid: Vec<f64> = (0..n).map(|i| r[i] as f64 - pred[i]).collect();
        // One scale per terminal class: falls are few, so their neighbours are farther and
        // their residuals wider.
        let floor = self.floor * reward_spread(r);
        let scale = |flag: bool| -> f64 {
            let e: Vec<f64> = (0..n)
                .filter(|&i| term[i] == flag)
                .map(|i| resid[i].abs())
                .collect();
            if e.is_empty() {
                floor
            } else {
                (1.4826 * median(&e)).max(floor)
            }
        };
        let sigma = [scale(false), scale(true)];
        if sigma[0] == 0.0 || sigma[1] == 0.0 {
            return Ok(Err(Scores::skipped(self.name(), n, "residual MAD = 0")));
        }
        Ok(Ok(KnnFit { pred, local, sigma }))
    }
}
