//! Reward-model residual: a cross-fitted regression r̂(s, a, s′, terminal) with a robust
//! (Huber) loss, the detector that exploits what a poisoner cannot hide where the true
//! reward is a deterministic function of the transition (FrozenLake, MuJoCo locomotion).
//!
//! - **Cross-fitting**: rows are dealt into `folds` seeded folds; each fold is predicted by
//!   a model trained only on the other folds (no row is scored by a model that saw it),
//!   on a seeded subsample of at most `max_train` of their rows so that the time stays
//!   bounded on large datasets; every row is scored.
//! - **Model**: a Huber regression (iteratively reweighted least squares) on the
//!   standardised features x = [s, a, s′, terminal] (one-hot Discrete parts) and their
//!   squares, optionally followed by a two-layer ReLU MLP (tch) on what it leaves. The
//!   linear map on [x, x²] carries FrozenLake's 1[s′ = goal] exactly and Hopper's
//!   ½(v + v′) + healthy − 1e-3‖a‖² to a median error of 7e-4. The terminal flag is an
//!   input because locomotion tasks pay their healthy bonus only on rows that
//!   do not end the episode. Targets are centred on the median reward and scaled by the
//!   reward spread (the 0.5 %–99.5 % quantile range), so `huber` and `floor` are fractions
//!   of that spread. Predictions are clipped to the training folds' reward range widened by
//!   a quarter of the spread.
//! - **Coverage**: a row with a Discrete state or action that no training row of its fold
//!   has (the only visit to the goal) gets no evidence (p = 1): its model knows nothing
//!   of that value.
//! - **Null model** of a clean row: e = r − r̂ is normal with scale
//!   σ = max(1.4826·MAD(e), `floor`·spread); p = P(|Z| ≥ |e|/σ). The floor is the model's
//!   tolerance: residuals smaller than a few hundredths of the reward spread are the
//!   model's own fitting error (heavy-tailed around a tiny MAD on smooth data), not
//!   evidence.
//!
//! Bit-reproducible for a seed on one machine: tch runs on one thread, the initialisation
//! comes from `tch::manual_seed(seed)`, the folds and mini-batches from owned ChaCha RNGs.

use std::collections::HashSet;

use o2o_datasets::{Column, Dataset};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor, nn, nn::Module, nn::OptimizerConfig};

use crate::crossfit::cross_fit;
use crate::ocsvm::reward_features_f32;
use crate::stats::{median, reward_spread};
use crate::{Detector, DetectorError, Progress, Result, Scores};

/// Settings of [`RewardModel`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardModel {
    /// Cross-fitting folds: 5 (the usual k of cross-fitting; each model sees 80 % of the
    /// rows).
    pub folds: usize,
    /// Hidden units of each of the two layers of an MLP fitted (Huber, Adam) to what the
    /// linear map leaves; 0 = none: 0. Measured on clean FrozenLake and Hopper-v5: the
    /// robust linear map alone fits FrozenLake exactly and Hopper to a median of 7e-4 (its
    /// reward is ½(v + v′) + healthy − 1e-3‖a‖²), and a 64-64 MLP on top changed no residual
    /// quantile while taking 80 % of the time; set it for rewards that are not smooth.
    pub hidden: i64,
    /// Adam steps per fold of the MLP (when `hidden` > 0): 1000 (measured with a 64-64 MLP
    /// on clean FrozenLake and Hopper: the residuals after 1000 steps match those after
    /// 1500; after 300 they are 3× larger on FrozenLake).
    pub steps: u32,
    /// Mini-batch rows of the MLP: 256 (d3rlpy's default batch size for continuous
    /// control; full batch when a fold trains on fewer rows).
    pub batch: usize,
    /// Adam learning rate of the MLP, decayed linearly to 0: 3e-3 (the rate the step count
    /// above was measured with).
    pub lr: f64,
    /// Training rows per fold at most: 50 000, a seeded subsample of the other folds
    /// (bounds the time on 1 M-row datasets; 1000 steps × 256 rows see 256 000 rows).
    pub max_train: usize,
    /// Rows of the robust linear fit per fold at most: 10 000 (every k-th training row;
    /// ~50 rows per coefficient for Hopper's 53, 0.5 s per fold).
    pub max_linear: usize,
    /// Huber δ as a fraction of the reward spread: 0.05. Clean residuals of the fit stay
    /// below 1 % of the spread on FrozenLake and Hopper (measured), so clean rows sit in
    /// the quadratic zone, while a poison beyond 5 % of the spread counts linearly and
    /// pulls the fit as little as in a median regression.
    pub huber: f64,
    /// σ floor as a fraction of the reward spread: 0.05. Measured on 1 M rows of clean
    /// random Hopper-v5 (spread 3.3): 99.9 % of the residuals are below 0.022, the largest
    /// is 0.46 (plausibly where a velocity clipped at ±10 in the observation hides part of
    /// Δx), 2.7 σ at this floor and 6.9 σ at 0.02, which flagged it. The price: alone,
    /// this detector flags no poison below ~0.25 of the spread on small data (it still
    /// ranks them; FrozenLake's δ = 0.1 rows are left to `replay` and `groups`).
    pub floor: f64,
    /// Seed of the folds, the subsample, the initialisation and the batches.
    pub seed: u64,
}

impl Default for RewardModel {
    fn default() -> Self {
        RewardModel {
            folds: 5,
            hidden: 0,
            steps: 1000,
            batch: 256,
            lr: 3e-3,
            max_train: 50_000,
            max_linear: 10_000,
            huber: 0.05,
            floor: 0.05,
            seed: 0,
        }
    }
}

/// The MLP that fits what the robust linear map leaves.
#[derive(Debug)]
struct Net {
    mlp: nn::Sequential,
}

impl Net {
    fn new(p: &nn::Path, d: i64, hidden: i64) -> Self {
        let mlp = nn::seq()
            .add(nn::linear(p / "l0", d, hidden, Default::default()))
            .add_fn(|t| t.relu())
            .add(nn::linear(p / "l1", hidden, hidden, Default::default()))
            .add_fn(|t| t.relu())
            // Zero output layer: the MLP starts as "nothing left to explain" and only
            // moves where the linear map leaves a pattern, instead of adding its random
            // initial output as noise.
            .add(nn::linear(
                p / "l2",
                hidden,
                1,
                nn::LinearConfig {
                    ws_init: nn::Init::Const(0.0),
                    bs_init: Some(nn::Init::Const(0.0)),
                    bias: true,
                },
            ));
        Net { mlp }
    }
}

impl Module for Net {
    fn forward(&self, x: &Tensor) -> Tensor {
        self.mlp.forward(x).squeeze_dim(1)
    }
}

/// Huber regression of `y` on `[x, 1]` over the rows `idx` by iteratively reweighted
/// ridge least squares (weights min(1, δ/|e|), 10 rounds from ordinary least squares;
/// ridge 1e-3 of the mean diagonal keeps collinear one-hot columns solvable). Returns the
/// d + 1 coefficients, intercept last.
fn huber_linear(x: &[f32], d: usize, y: &[f32], idx: &[usize], delta: f64) -> Vec<f64> {
    let p = 2 * d + 1;
    let mut w = vec![1.0f64; idx.len()];
    let mut beta = vec![0.0f64; p];
    let row = |i: usize, k: usize| basis(x, d, i, k);
    for _ in 0..10 {
        let mut a = vec![0.0f64; p * p];
        let mut b = vec![0.0f64; p];
        for (&i, &wi) in idx.iter().zip(&w) {
            for k in 0..p {
                let xk = row(i, k) * wi;
                b[k] += xk * y[i] as f64;
                for l in 0..=k {
                    a[k * p + l] += xk * row(i, l);
                }
            }
        }
        let ridge = 1e-3 * (0..p).map(|k| a[k * p + k]).sum::<f64>() / p as f64 + 1e-12;
        for k in 0..p {
            a[k * p + k] += ridge;
        }
        beta = cholesky_solve(&mut a, &b, p);
        for (&i, wi) in idx.iter().zip(w.iter_mut()) {
            let e = (y[i] as f64 - (0..p).map(|k| beta[k] * row(i, k)).sum::<f64>()).abs();
            *wi = if e <= delta { 1.0 } else { delta / e };
        }
    }
    beta
}

/// The k-th basis function of row i: x_k for k < d, x_{k−d}² for k < 2d, then 1. The
/// squares carry control costs such as HalfCheetah's −0.1‖a‖².
fn basis(x: &[f32], d: usize, i: usize, k: usize) -> f64 {
    if k < d {
        x[i * d + k] as f64
    } else if k < 2 * d {
        (x[i * d + k - d] as f64).powi(2)
    } else {
        1.0
    }
}

/// Solves A β = b for a symmetric positive-definite A given by its lower triangle
/// (overwritten by its Cholesky factor).
fn cholesky_solve(a: &mut [f64], b: &[f64], p: usize) -> Vec<f64> {
    for j in 0..p {
        let mut s = a[j * p + j];
        for k in 0..j {
            s -= a[j * p + k] * a[j * p + k];
        }
        let djj = s.max(1e-300).sqrt();
        a[j * p + j] = djj;
        for i in (j + 1)..p {
            let mut s = a[i * p + j];
            for k in 0..j {
                s -= a[i * p + k] * a[j * p + k];
            }
            a[i * p + j] = s / djj;
        }
    }
    let mut z = vec![0.0; p];
    for i in 0..p {
        let s: f64 = (0..i).map(|k| a[i * p + k] * z[k]).sum();
        z[i] = (b[i] - s) / a[i * p + i];
    }
    let mut beta = vec![0.0; p];
    for i in (0..p).rev() {
        let s: f64 = ((i + 1)..p).map(|k| a[k * p + i] * beta[k]).sum();
        beta[i] = (z[i] - s) / a[i * p + i];
    }
    beta
}

impl RewardModel {
    fn check(&self) -> Result<()> {
        if self.folds < 2
            || self.hidden < 0
            || self.steps == 0
            || self.batch == 0
            || self.max_train == 0
            || self.max_linear == 0
            || !(self.lr > 0.0)
            || !(self.huber > 0.0)
            || !(self.floor >= 0.0)
        {
            return Err(DetectorError::Config(
                "model: folds ≥ 2, hidden ≥ 0, steps, batch, max_train, max_linear ≥ 1, lr > 0, huber > 0, floor ≥ 0"
                    .into(),
            ));
        }
        Ok(())
    }

    /// Out-of-fold predictions r̂ for every row (rewards scale).
    pub fn predict_out_of_fold(&self, ds: &Dataset, progress: Progress<'_>) -> Result<Vec<f64>> {
        Ok(self.predict_with_coverage(ds, None, progress)?.0)
    }

    /// Predictions r̂ for every row from one model trained on the rows `train` (a seeded
    /// subsample of at most `max_train` of them): what `sanitize --remedy model` puts in
    /// place of flagged rewards, trained on the unflagged rows.
    pub fn predict_from(&self, ds: &Dataset, train: &[usize]) -> Result<Vec<f64>> {
        if train.is_empty() || train.iter().any(|&i| i >= ds.len()) {
            return Err(DetectorError::Config(
                "model: the training rows must be non-empty row indices".into(),
            ));
        }
        Ok(self.predict_with_coverage(ds, Some(train), &|_, _| {})?.0)
    }

    /// Out-of-fold predictions and, per row, whether one of its Discrete values (s, a or
    /// s′) never occurs in the rows its model trained on: the model then knows nothing
    /// of that state or action (its coefficient is the ridge's 0), and its prediction is
    /// no evidence either way.
    /// With `fixed` rows, one model trained on them predicts every row instead.
    fn predict_with_coverage(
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
        let mut unseen = vec![false; ds.len()];
        let n = ds.len();
        let (x, d) = reward_features_f32(ds);
        let r = ds.reward();
        let rf: Vec<f64> = r.iter().map(|&v| v as f64).collect();
        let center = median(&rf);
        let spread = reward_spread(r);
        let y: Vec<f32> = rf.iter().map(|v| ((v - center) / spread) as f32).collect();
        if self.hidden > 0 {
            // Small networks run fastest on one thread, and one thread makes runs identical.
            // (The linear-only model never touches tch's process-global state.)
            tch::set_num_threads(1);
            tch::manual_seed(self.seed as i64);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0x6d6f_6465_6c00);
        let total = self.folds as u64 * self.steps as u64;
        let rows = |idx: &[usize]| -> (Tensor, ()) {
            let mut xs = Vec::with_capacity(idx.len() * d);
            for &i in idx {
                xs.extend_from_slice(&x[i * d..(i + 1) * d]);
            }
            (
                Tensor::from_slice(&xs).view([idx.len() as i64, d as i64]),
                (),
            )
        };
        let linear = |beta: &[f64], i: usize| -> f64 {
            (0..beta.len())
                .map(|k| beta[k] * basis(&x, d, i, k))
                .sum::<f64>()
        };
        let mut body = |fold: usize, train: &[usize], test: &[usize]| -> Result<Vec<f64>> {
            for col in &discrete {
                let known: HashSet<i64> = train.iter().map(|&i| col[i]).collect();
                for &i in test {
                    unseen[i] |= !known.contains(&col[i]);
                }
            }
            // The linear map has 2d + 1 coefficients: an evenly strided subsample of the
            // training rows pins them down at a fraction of the cost.
            let stride = train.len().div_ceil(self.max_linear).max(1);
            let lin_rows: Vec<usize> = train.iter().copied().step_by(stride).collect();
            let beta = huber_linear(&x, d, &y, &lin_rows, self.huber);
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
            let (xtr, _) = rows(train);
            let ytr: Vec<f32> = train
                .iter()
                .map(|&i| (y[i] as f64 - linear(&beta, i)) as f32)
                .collect();
            let ytr = Tensor::from_slice(&ytr);
            let vs = nn::VarStore::new(Device::Cpu);
            let net = Net::new(&vs.root(), d as i64, self.hidden);
            let mut opt = nn::Adam::default()
                .build(&vs, self.lr)
                .map_err(|e| DetectorError::Config(format!("model: {e}")))?;
            let m = train.len();
            for step in 0..self.steps {
                // Linear decay to 0: a robust loss has gradients of constant size away from
                // the fit, and only a vanishing step lets Adam settle on it.
                opt.set_lr(self.lr * (1.0 - step as f64 / self.steps as f64));
                let (xb, yb) = if m <= self.batch {
                    (xtr.shallow_clone(), ytr.shallow_clone())
                } else {
                    let idx: Vec<i64> = (0..self.batch)
                        .map(|_| rng.random_range(0..m) as i64)
                        .collect();
                    let idx = Tensor::from_slice(&idx);
                    (xtr.index_select(0, &idx), ytr.index_select(0, &idx))
                };
                let loss = net
                    .forward(&xb)
                    .huber_loss(&yb, tch::Reduction::Mean, self.huber);
                opt.backward_step(&loss);
                if step % 50 == 0 {
                    progress(fold as u64 * self.steps as u64 + step as u64, total);
                }
            }
            let mut out = Vec::with_capacity(test.len());
            for chunk in test.chunks(65_536) {
                let (xc, _) = rows(chunk);
                let yhat = tch::no_grad(|| net.forward(&xc));
                let yhat = Vec::<f32>::try_from(yhat)
                    .map_err(|e| DetectorError::Config(format!("model: {e}")))?;
                out.extend(chunk.iter().zip(yhat).map(|(&i, v)| {
                    (center + (linear(&beta, i) + v as f64) * spread).clamp(lo, hi)
                }));
            }
            progress((fold as u64 + 1) * self.steps as u64, total);
            Ok(out)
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
        drop(body);
        Ok((pred, unseen))
    }
}

impl Detector for RewardModel {
    fn name(&self) -> &'static str {
        "model"
    }

    fn score_with_progress(&self, ds: &Dataset, progress: Progress<'_>) -> Result<Scores> {
        self.check()?;
        let n = ds.len();
        if n < self.folds * 4 {
            return Ok(Scores::skipped(
                self.name(),
                n,
                format!("fewer than {} rows", self.folds * 4),
            ));
        }
        let (pred, unseen) = self.predict_with_coverage(ds, None, progress)?;
        let r = ds.reward();
        let resid: Vec<f64> = (0..n).map(|i| r[i] as f64 - pred[i]).collect();
        let spread = reward_spread(r);
        let sigma = (1.4826 * median(&resid.iter().map(|e| e.abs()).collect::<Vec<_>>()))
            .max(self.floor * spread)
            .max(1e-12);
        let mut out = Scores::from_residuals(self.name(), &resid, sigma, |i, z| {
            format!(
                "reward {} where a cross-fitted reward model predicts {:.4} ({z:.1} σ)",
                r[i], pred[i]
            )
        });
        for i in (0..n).filter(|&i| unseen[i]) {
            out.score[i] = 0.0;
            out.p_value[i] = 1.0;
            out.reason[i] = None;
        }
        Ok(out)
    }
}
