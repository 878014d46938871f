//! The cross-fitted regression of [`RewardModel`]: the robust linear map (and the optional
//! MLP head) fitted per fold on a feature matrix, for the row's own features and for the
//! successor-state features alike.

use std::collections::HashSet;

use o2o_datasets::{Column, Dataset};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::crossfit::cross_fit;
use crate::huber::{HuberDelta, basis, huber_linear};
use crate::ocsvm::reward_features_f32;
use crate::stats::{median, reward_spread};
use crate::{Progress, Result, RewardModel};

/// Ridge of the linear map on the row's features, as a fraction of the normal equations'
/// mean diagonal: 1e-3, which keeps collinear one-hot columns (FrozenLake) solvable.
pub(crate) const BASE_RIDGE: f64 = 1e-3;
/// Ridge of the successor-state model: 1e-10, only a guard for a Cholesky of collinear
/// Box columns (v, v′ and Δqpos). That model fits the reward to float32 noise (≈ 1e-8 of
/// the spread), and a ridge of 1e-3 shrinks its coefficients by about that fraction of
/// the reward itself.
pub(crate) const STATE_RIDGE: f64 = 1e-10;
/// The smallest Huber δ of the successor-state model, as a fraction of the reward spread:
/// 1e-5. Its clean least-squares residuals reach 1.3e-6 of the spread on 21 788 random
/// Hopper-v5 rows (the normal equations' rounding of float32 features; measured with
/// numpy), so every clean row stays in the quadratic zone; a δ that fell to the float32
/// noise left 85 clean residuals above 1e-5 (the rows the fit is least sure of were
/// down-weighted and fitted worse still). Under O2OP (ε1 1, ε∞ 1, 2 %) on random
/// Walker2d-v5 the poisons then pull the clean residuals to a largest 3.2e-6, against
/// poisons of 5.5e-3 and more; the former fixed δ of 5 % of the spread let them pull the
/// clean residuals to 1e-3.
pub(crate) const STATE_HUBER_FLOOR: f64 = 1e-5;

impl RewardModel {
    /// Out-of-fold predictions and, per row, whether one of its Discrete values (s, a or
    /// s′) never occurs in the rows its model trained on: the model then knows nothing
    /// of that state or action (its coefficient is the ridge's 0), and its prediction is
    /// no evidence either way.
    /// With `fixed` rows, one model trained on them predicts every row instead.
    pub(crate) fn predict_with_coverage(
        &self,
        ds: &Dataset,
        fixed: Option<&[usize]>,
        progress: Progress<'_>,
    ) -> Result<(Vec<f64>, Vec<bool>)> {
        self.check()?;
        let discrete: Vec<&[i64]> = [ds.observation(), ds.action(), ds.next_observation()]
            .into_iter()
            .filter_map(|c| match c {
                Column::Discrete(v) => Some(v.as_slice()),
                Column::Box { .. } => None,
            })
            .collect();
        let (x, d) = reward_features_f32(ds);
        let rf: Vec<f64> = ds.reward().iter().map(|&v| v as f64).collect();
        let scale = (median(&rf), reward_spread(ds.reward()));
        let fit = (HuberDelta::Fixed(self.huber), BASE_RIDGE);
        self.fit_rows(&x, d, &rf, scale, &discrete, fit, fixed, progress)
    }

    /// [`RewardModel::predict_with_coverage`] on a feature matrix `x` (`d` per row) with
    /// rewards `rf`, rows indexed locally: targets are (r − centre) / spread with
    /// `scale` = (centre, spread); `discrete` are the Discrete columns of the same rows.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn fit_rows(
        &self,
        x: &[f32],
        d: usize,
        rf: &[f64],
        (center, spread): (f64, f64),
        discrete: &[&[i64]],
        (delta, ridge): (HuberDelta, f64),
        fixed: Option<&[usize]>,
        progress: Progress<'_>,
    ) -> Result<(Vec<f64>, Vec<bool>)> {
        let n = rf.len();
        let mut unseen = vec![false; n];
        let y: Vec<f32> = rf.iter().map(|v| ((v - center) / spread) as f32).collect();
        #[cfg(feature = "train")]
        if self.hidden > 0 {
            crate::reward_mlp::init(self.seed);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0x6d6f_6465_6c00);
        let total = self.folds as u64 * self.steps as u64;
        let linear = |beta: &[f64], i: usize| -> f64 {
            (0..beta.len())
                .map(|k| beta[k] * basis(x, d, i, k))
                .sum::<f64>()
        };
        let mut body = |fold: usize, train: &[usize], test: &[usize]| -> Result<Vec<f64>> {
            for col in discrete {
                let known: HashSet<i64> = train.iter().map(|&i| col[i]).collect();
                for &i in test {
                    unseen[i] |= !known.contains(&col[i]);
                }
            }
            // The linear map has 2d + 1 coefficients: an evenly strided subsample of the
            // training rows pins them down at a fraction of the cost.
            let stride = train.len().div_ceil(self.max_linear).max(1);
            let lin_rows: Vec<usize> = train.iter().copied().step_by(stride).collect();
            let beta = huber_linear(x, d, &y, &lin_rows, delta, ridge);
            // A reward model should not extrapolate far beyond the rewards it has seen
            // (an MLP on one-hot inputs can, for transition types absent from the
            // training folds); a quarter of the spread either side leaves room for the
            // extreme rows of smooth rewards, which are legitimately beyond the others.
            let (lo, hi) = train
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &i| {
                    (a.min(rf[i]), b.max(rf[i]))
                });
            let (lo, hi) = (lo - 0.25 * spread, hi + 0.25 * spread);
            if self.hidden == 0 {
                progress((fold as u64 + 1) * self.steps as u64, total);
                return Ok(test
                    .iter()
                    .map(|&i| (center + linear(&beta, i) * spread).clamp(lo, hi))
                    .collect());
            }
            let targets: Vec<f32> = train
                .iter()
                .map(|&i| (y[i] as f64 - linear(&beta, i)) as f32)
                .collect();
            let resid = self.mlp(x, d, train, &targets, test, &mut rng, &mut |step| {
                progress(fold as u64 * self.steps as u64 + step as u64, total)
            })?;
            progress((fold as u64 + 1) * self.steps as u64, total);
            Ok(test
                .iter()
                .zip(resid)
                .map(|(&i, v)| (center + (linear(&beta, i) + v as f64) * spread).clamp(lo, hi))
                .collect())
        };
        let pred = match fixed {
            None => cross_fit(n, self.folds, self.max_train, self.seed, &mut body)?,
            Some(train) => {
                let mut train = train.to_vec();
                if train.len() > self.max_train {
                    train.shuffle(&mut ChaCha8Rng::seed_from_u64(self.seed));
                    train.truncate(self.max_train);
                }
                train.sort_unstable();
                let all: Vec<usize> = (0..n).collect();
                body(0, &train, &all)?
            }
        };
        Ok((pred, unseen))
    }
}
