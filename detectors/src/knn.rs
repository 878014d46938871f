//! Nearest-neighbour reward residual for continuous data, cross-fitted.
//!
//! Rows are split into `folds` seeded folds; each row's reward is predicted by the median
//! reward of its `k` nearest neighbours among the rows of the *other* folds with the same
//! terminal flag (so no row is predicted from itself, and a fall, which forfeits a
//! locomotion task's healthy bonus, is compared with falls). The distance is Euclidean
//! in standardised (s, a, s′) space with each feature weighted by its |Pearson
//! correlation| with the reward over the fold's reference rows (a supervised metric:
//! neighbours share what the reward pays for, such as the forward velocity, rather than
//! every joint angle). The residual e = r − r̂ is put in units of σᵢ = √(σ_c² + σ_ℓ,ᵢ²):
//! σ_c = 1.4826·MAD(e) of the row's terminal class (falls are few, their neighbours
//! farther) and σ_ℓ,ᵢ = 1.4826·MAD of the row's own neighbours' rewards (neighbours that
//! disagree, in a sparse region, predict poorly), at least the f32 spacing at the
//! rewards' scale. The p-value of zᵢ = eᵢ/σᵢ comes from the null calibrated on the z of
//! the dataset itself ([`crate::residual_null`], as `model`'s: a robust scale per region
//! — terminal rows, rows at an observation clip, the rest — and a generalized-Pareto
//! tail, fitted without the rows a t₃ rejects), not from a normal model with a σ floor
//! (the former 5 % of the reward spread). README's "kNN null" has the measurements
//! behind each choice. Discrete data is left to `replay` and `groups` (skipped here).
//! References are capped at `max_reference` rows per fold (brute-force distances, two
//! threads): the cost is rows × `max_reference` × features; minutes on 100 000 rows where
//! `model` takes seconds, hence opt-in.

use ndarray::Array2;
use o2o_datasets::{Column, Dataset};
use serde::{Deserialize, Serialize};

use crate::crossfit::cross_fit;
use crate::limit::{Plant, score_plants};
use crate::ocsvm::{push_values, standardize};
use crate::residual_null::{CLIPPED, ResidualNull, TERMINAL, noise_floor, regions};
use crate::stats::median;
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
    /// Weight each standardised feature of the distance by |corr(feature, reward)| over
    /// the reference rows (a supervised metric): true. Measured on 1000 clean random
    /// Hopper-v5 episodes (21 788 rows, non-terminal rows): the median |r − r̂| falls from
    /// 0.032 to 0.013 and its 99 % quantile from 0.25 to 0.092, as the rows that share the
    /// forward velocity the reward pays for become the neighbours (unweighted, every
    /// joint angle counts as much).
    pub weight_by_correlation: bool,
    /// Rows a region of the null needs to get its own scale: 200, as `model`'s (a median
    /// |z| of 200 rows has a relative standard error near 9 %).
    pub min_region: usize,
    /// FDR of the t₃ trimming that keeps poisoned rows out of the null's tail fit: 0.2, as
    /// `model`'s. Measured on knn's residuals of 21 788 random Hopper-v5 rows under O2OP
    /// (ε1 4, ε∞ 5, ratio 0.02): at 0.05 the poison stayed in the tail fit (ξ 0.40) and
    /// recall was 0.58; at 0.2 (ξ 0.05) it is 0.96; on the clean rows neither trims any.
    pub trim_fdr: f64,
    /// Seed of the folds and of the reference subsample.
    pub seed: u64,
}

impl Default for KnnResidual {
    fn default() -> Self {
        KnnResidual {
            k: 10,
            folds: 5,
            max_reference: 20_000,
            weight_by_correlation: true,
            min_region: 200,
            trim_fdr: 0.2,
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
                let p = score_plants("knn", ds.len(), plants, |pl| {
                    let i = pl.row;
                    f.null
                        .p_value((pl.reward as f64 - f.pred[i]) / f.sigma[i], f.region[i])
                })?;
                (f.scores(self, ds), Some(p))
            }
        })
    }
}

/// The cross-fitted neighbours' predictions, each row's σ and the null of z = e/σ.
struct KnnFit {
    pred: Vec<f64>,
    sigma: Vec<f64>,
    region: Vec<u8>,
    null: ResidualNull,
}

impl KnnFit {
    fn scores(&self, k: &KnnResidual, ds: &Dataset) -> Scores {
        let r = ds.reward();
        let mut out = Scores::new(k.name(), ds.len());
        out.expected = Some(self.pred.clone());
        for (i, &ri) in r.iter().enumerate() {
            let z = (ri as f64 - self.pred[i]) / self.sigma[i];
            let g = self.region[i];
            out.score[i] = self.null.z(z, g);
            out.p_value[i] = self.null.p_value(z, g);
            if out.p_value[i] < 1e-4 {
                out.reason[i] = Some(format!(
                    "reward {} where its {} nearest transitions suggest {:.4} ({:.1} residual scales{}; p = {:.1e})",
                    r[i],
                    k.k,
                    self.pred[i],
                    out.score[i],
                    match g {
                        TERMINAL => " of terminal rows",
                        CLIPPED => " of rows at an observation clip",
                        _ => "",
                    },
                    out.p_value[i]
                ));
            }
        }
        out
    }
}

impl KnnResidual {
    /// The fit, or the skipped scores when the detector does not apply.
    fn fit(&self, ds: &Dataset, progress: Progress<'_>) -> Result<Result<KnnFit, Scores>> {
        if self.k == 0
            || self.folds < 2
            || self.max_reference == 0
            || !(self.trim_fdr > 0.0 && self.trim_fdr < 1.0)
        {
            return Err(DetectorError::Config(
                "knn: k ≥ 1, folds ≥ 2, max_reference ≥ 1 and 0 < trim_fdr < 1 are required".into(),
            ));
        }
        let n = ds.len();
        if !matches!(ds.observation(), Column::Box { .. }) {
            return Ok(Err(Scores::skipped(
                self.name(),
                n,
                "discrete observations: see `replay` and `groups`",
            )));
        }
        if n < self.folds * (self.k + 1) {
            return Ok(Err(Scores::skipped(
                self.name(),
                n,
                format!("fewer than {} rows", self.folds * (self.k + 1)),
            )));
        }
        let x = knn_features(ds);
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
                // The supervised metric: each standardised feature weighted by the absolute
                // Pearson correlation of that feature with the reward over this fold's
                // reference rows (never the scored ones), squared in the distance.
                let w2: Vec<f64> = if self.weight_by_correlation {
                    correlation_weights(&x, r, train)
                } else {
                    vec![1.0; x.ncols()]
                };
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
                                .zip(&w2)
                                .map(|((a, b), w)| w * (a - b).powi(2))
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
        // their residuals wider. Residuals below the f32 spacing are storage noise.
        let noise = noise_floor(r);
        let class = |flag: bool| -> f64 {
            let e: Vec<f64> = (0..n)
                .filter(|&i| term[i] == flag)
                .map(|i| resid[i].abs())
                .collect();
            if e.is_empty() {
                noise
            } else {
                (1.4826 * median(&e)).max(noise)
            }
        };
        let by_class = [class(false), class(true)];
        // In quadrature: the class's spread and the row's own neighbours' disagreement.
        let sigma: Vec<f64> = (0..n)
            .map(|i| by_class[term[i] as usize].hypot(local[i]))
            .collect();
        let z: Vec<f64> = (0..n).map(|i| resid[i] / sigma[i]).collect();
        let region = regions(ds);
        // z is in σ units already: the null's floor is only there to keep it positive.
        let null = ResidualNull::fit(
            &z,
            &region,
            &vec![true; n],
            1e-12,
            self.min_region,
            self.trim_fdr,
        );
        Ok(Ok(KnnFit {
            pred,
            sigma,
            region,
            null,
        }))
    }
}

/// The features of the distance: standardised (s, a, s′), a Discrete action as its index.
pub(crate) fn knn_features(ds: &Dataset) -> Array2<f64> {
    let meta = ds.meta();
    let mut cols = Vec::new();
    push_values(&mut cols, ds.observation(), &meta.observation_space);
    match ds.action() {
        Column::Box { .. } => push_values(&mut cols, ds.action(), &meta.action_space),
        Column::Discrete(v) => cols.push(v.iter().map(|&x| x as f64).collect()),
    }
    push_values(&mut cols, ds.next_observation(), &meta.observation_space);
    standardize(&cols, ds.len())
}

/// |Pearson correlation| of every column of `x` with the reward over rows `rows`, squared
/// (the distance's weights); a constant column or reward weighs 0.
pub(crate) fn correlation_weights(x: &Array2<f64>, r: &[f32], rows: &[usize]) -> Vec<f64> {
    let m = rows.len().max(1) as f64;
    let rm = rows.iter().map(|&i| r[i] as f64).sum::<f64>() / m;
    let rv = rows
        .iter()
        .map(|&i| (r[i] as f64 - rm).powi(2))
        .sum::<f64>();
    (0..x.ncols())
        .map(|j| {
            let xm = rows.iter().map(|&i| x[[i, j]]).sum::<f64>() / m;
            let (mut cov, mut xv) = (0.0, 0.0);
            for &i in rows {
                let dx = x[[i, j]] - xm;
                cov += dx * (r[i] as f64 - rm);
                xv += dx * dx;
            }
            let c = cov / (xv * rv).sqrt();
            if c.is_finite() { c * c } else { 0.0 }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Squared correlations against their definition: a column that is an affine map of
    /// the reward weighs 1 whatever its sign, a constant one 0, and a column of noise
    /// matches the two-pass formula computed here on the chosen rows only.
    #[test]
    fn correlation_weights_are_squared_pearson_correlations_over_the_rows() {
        let r: Vec<f32> = (0..50).map(|i| ((i * 37) % 11) as f32 - 3.0).collect();
        let noise: Vec<f64> = (0..50).map(|i| ((i * 53 + 7) % 17) as f64 / 5.0).collect();
        let mut x = Array2::<f64>::zeros((50, 4));
        for i in 0..50 {
            x[[i, 0]] = -2.0 * r[i] as f64 + 1.0;
            x[[i, 1]] = 4.0;
            x[[i, 2]] = noise[i];
            x[[i, 3]] = if i < 25 { r[i] as f64 } else { 1e6 };
        }
        let rows: Vec<usize> = (0..25).collect();
        let w = correlation_weights(&x, &r, &rows);
        assert!((w[0] - 1.0).abs() < 1e-12, "{w:?}");
        assert_eq!(w[1], 0.0);
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let (a, b): (Vec<f64>, Vec<f64>) = rows.iter().map(|&i| (noise[i], r[i] as f64)).unzip();
        let (ma, mb) = (mean(&a), mean(&b));
        let cov: f64 = a.iter().zip(&b).map(|(p, q)| (p - ma) * (q - mb)).sum();
        let va: f64 = a.iter().map(|p| (p - ma).powi(2)).sum();
        let vb: f64 = b.iter().map(|q| (q - mb).powi(2)).sum();
        assert!((w[2] - cov * cov / (va * vb)).abs() < 1e-12, "{w:?}");
        // Rows outside `rows` (the scored fold) do not enter the weights.
        assert!((w[3] - 1.0).abs() < 1e-12, "{w:?}");
    }
}
