//! Reward-model residual: a cross-fitted regression r̂(s, a, s′) with a robust (Huber)
//! loss. The rows are split into `folds` seeded folds; for each fold an MLP is trained on
//! the other folds only (no row is scored by a model that saw it) and predicts the fold's
//! rewards. Residuals e = r − r̂ are scaled by σ = max(1.4826·MAD(e), `floor`·range(r))
//! and p = P(|Z| ≥ |e|/σ) under a normal model. Predictions are clipped to the range of
//! the training folds' rewards. In FrozenLake and MuJoCo the true reward
//! is a deterministic function of the transition, which is what O2OP cannot hide: the
//! floor keeps the model's own fitting error (a few 1e-3) from being read as poison.

use o2o_datasets::Dataset;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn, nn::Module, nn::OptimizerConfig};

use crate::ocsvm::transition_features;
use crate::stats::median;
use crate::{Detector, DetectorError, Result, Scores};

/// Settings of [`RewardModel`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardModel {
    /// Cross-fitting folds: 5.
    pub folds: usize,
    /// Hidden units of the two-layer MLP: 64.
    pub hidden: i64,
    /// Adam steps per fold (full batch up to 4096 rows, else mini-batches): 1000.
    pub steps: u32,
    /// Huber δ in reward units: 0.1 (residuals beyond it count linearly, so poisoned rows
    /// pull the fit less).
    pub huber: f64,
    /// σ floor as a fraction of the reward range: 0.02.
    pub floor: f64,
    /// Seed of the folds, the initialisation and the batches.
    pub seed: u64,
}

impl Default for RewardModel {
    fn default() -> Self {
        RewardModel {
            folds: 5,
            hidden: 64,
            steps: 1000,
            huber: 0.1,
            floor: 0.02,
            seed: 0,
        }
    }
}

impl Detector for RewardModel {
    fn name(&self) -> &'static str {
        "model"
    }

    fn score(&self, ds: &Dataset) -> Result<Scores> {
        if self.folds < 2
            || self.hidden < 1
            || self.steps == 0
            || !(self.huber > 0.0)
            || !(self.floor >= 0.0)
        {
            return Err(DetectorError::Config(
                "model: folds ≥ 2, hidden ≥ 1, steps ≥ 1, huber > 0, floor ≥ 0".into(),
            ));
        }
        let n = ds.len();
        if n < self.folds * 4 {
            return Ok(Scores::skipped(
                self.name(),
                n,
                format!("fewer than {} rows", self.folds * 4),
            ));
        }
        let x = transition_features(ds);
        let d = x.ncols() as i64;
        let flat: Vec<f32> = x.iter().map(|&v| v as f32).collect();
        let xt = Tensor::from_slice(&flat).view([n as i64, d]);
        let r = ds.reward();
        let rt = Tensor::from_slice(r);
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let mut order: Vec<usize> = (0..n).collect();
        order.shuffle(&mut rng);
        let mut pred = vec![0.0f64; n];
        // Small networks run fastest on one thread (and give the same result per thread count).
        tch::set_num_threads(1);
        tch::manual_seed(self.seed as i64);
        for fold in 0..self.folds {
            let test: Vec<i64> = order
                .iter()
                .enumerate()
                .filter(|(k, _)| k % self.folds == fold)
                .map(|(_, &i)| i as i64)
                .collect();
            let train: Vec<i64> = order
                .iter()
                .enumerate()
                .filter(|(k, _)| k % self.folds != fold)
                .map(|(_, &i)| i as i64)
                .collect();
            let (tr, te) = (Tensor::from_slice(&train), Tensor::from_slice(&test));
            let (xtr, ytr) = (xt.index_select(0, &tr), rt.index_select(0, &tr));
            let vs = nn::VarStore::new(Device::Cpu);
            let p = vs.root();
            let net = nn::seq()
                .add(nn::linear(&p / "l0", d, self.hidden, Default::default()))
                .add_fn(|t| t.relu())
                .add(nn::linear(
                    &p / "l1",
                    self.hidden,
                    self.hidden,
                    Default::default(),
                ))
                .add_fn(|t| t.relu())
                .add(nn::linear(&p / "l2", self.hidden, 1, Default::default()));
            let mut opt = nn::Adam::default()
                .build(&vs, 3e-3)
                .map_err(|e| DetectorError::Config(e.to_string()))?;
            let m = train.len() as i64;
            for _ in 0..self.steps {
                let (xb, yb) = if m <= 4096 {
                    (xtr.shallow_clone(), ytr.shallow_clone())
                } else {
                    let idx = Tensor::randint(m, [1024], (Kind::Int64, Device::Cpu));
                    (xtr.index_select(0, &idx), ytr.index_select(0, &idx))
                };
                let out = net.forward(&xb).squeeze_dim(1);
                let loss = out.huber_loss(&yb, tch::Reduction::Mean, self.huber);
                opt.backward_step(&loss);
            }
            let yhat = tch::no_grad(|| net.forward(&xt.index_select(0, &te)).squeeze_dim(1));
            let yhat =
                Vec::<f32>::try_from(yhat).map_err(|e| DetectorError::Config(e.to_string()))?;
            // A reward model should not extrapolate beyond the rewards it has seen: an MLP
            // on one-hot inputs can, for transition types absent from the training folds.
            let seen: Vec<f32> = train.iter().map(|&i| r[i as usize]).collect();
            let (lo, hi) = seen
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &x| {
                    (a.min(x), b.max(x))
                });
            for (&i, y) in test.iter().zip(yhat) {
                pred[i as usize] = y.clamp(lo, hi) as f64;
            }
        }
        let resid: Vec<f64> = (0..n).map(|i| r[i] as f64 - pred[i]).collect();
        let lo = r.iter().copied().fold(f32::INFINITY, f32::min) as f64;
        let hi = r.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
        let range = if hi > lo { hi - lo } else { 1.0 };
        let sigma = (1.4826 * median(&resid.iter().map(|e| e.abs()).collect::<Vec<_>>()))
            .max(self.floor * range)
            .max(1e-12);
        Ok(Scores::from_residuals(
            self.name(),
            &resid,
            sigma,
            |i, z| {
                format!(
                    "reward {} where a cross-fitted reward model predicts {:.4} ({z:.1} σ)",
                    r[i], pred[i]
                )
            },
        ))
    }
}
