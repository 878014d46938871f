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
//! - **Successor-state model**: with state columns (`qpos`), the rows whose episode goes
//!   on in the next row get a second model on the same features plus the state's
//!   displacement over the step, Δqpos ([`crate::state_features`]: it carries the Δx that
//!   HalfCheetah's and Walker2d's forward reward pays and the observation omits), fitted
//!   with a MAD-scaled Huber δ followed by bisquare rounds (a poisoned row beyond the
//!   bisquare's c has no pull on the fit; [`crate::huber`]) and judged by a null of its
//!   own; the last row of each episode keeps the model of the row's own features.
//! - **Coverage**: a row with a Discrete state or action that no training row of its fold
//!   has (the only visit to the goal) gets no evidence (p = 1): its model knows nothing
//!   of that value.
//! - **Null model** of a clean row: the residual e = r − r̂ under a null calibrated on the
//!   cross-fitted residuals themselves ([`crate::residual_null`]): a robust scale per
//!   region (rows that end the episode, rows with an observation at a clip, the rest),
//!   floored by the f32 spacing at the rewards' scale, and a generalized-Pareto tail
//!   above the 95 % quantile of the scaled residuals, refitted without the rows the
//!   previous fit rejects so that a poison does not make its own tail. No fixed fraction of
//!   the reward spread: a perfect ranking gets a matching verdict (DESIGN.md, "Calibrated
//!   `model` null").
//!
//! Bit-reproducible for a seed on one machine: the folds and mini-batches come from owned
//! ChaCha RNGs; the optional MLP head ([`crate::reward_mlp`], crate feature `train`) runs
//! tch on one thread with its initialisation from `tch::manual_seed(seed)`.

use o2o_datasets::{Column, Dataset};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::huber::HuberDelta;
use crate::limit::{Plant, score_plants};
use crate::ocsvm::reward_features_f32;
use crate::residual_null::{CLIPPED, ResidualNull, TERMINAL, noise_floor, regions};
use crate::reward_fit::{STATE_HUBER_FLOOR, STATE_RIDGE};
use crate::state_features::with_displacement;
use crate::stats::{median, reward_spread};
use crate::{Detector, DetectorError, Progress, Result, Scores};

/// The error of `hidden` > 0 in a build without libtorch.
#[cfg(not(feature = "train"))]
fn no_mlp() -> DetectorError {
    DetectorError::Config(
        "model: hidden > 0 (the MLP head) needs libtorch, and this build has no `train` feature"
            .into(),
    )
}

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
    /// With Discrete states or actions (one-hot features, each transition type fitted
    /// exactly up to the ridge's bias), the residuals are a few repeated values and no tail
    /// can be fitted: the null is then normal with σ = max(1.4826·MAD, `resolution` ·
    /// spread): 0.01. Measured on 200 ε-greedy FrozenLake episodes (6631 rows): the clean
    /// residuals, all ridge bias, reach 3e-4 of the spread with a median of 7e-6, so a
    /// tail fitted to them flagged 912 clean rows; the paper's δ = 0.1 is 10 σ here.
    pub resolution: f64,
    /// Rows a region of the null (terminal rows, rows at an observation clip) needs to get
    /// its own scale: 200 (its median |e| then has a relative standard error near 9 %);
    /// rows of a smaller region get no evidence.
    pub min_region: usize,
    /// FDR of the trimming that keeps poisoned rows out of the null's own tail fit (a
    /// Student t₃ on the robust scales rejects them first): 0.2. Measured on 21 788 random
    /// Hopper-v5 rows under O2OP (ε1 1, ε∞ 1, ratio 0.02): at 0.05 the rows with |δ| < 0.1
    /// stayed in the fit (ξ 0.33) and recall was 0.70; at 0.2 it is 1.00 (precision 0.98),
    /// and on the clean data the t₃ rejects nothing at either level.
    pub trim_fdr: f64,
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
            resolution: 0.01,
            min_region: 200,
            trim_fdr: 0.2,
            seed: 0,
        }
    }
}

impl RewardModel {
    pub(crate) fn check(&self) -> Result<()> {
        if self.folds < 2
            || self.hidden < 0
            || self.steps == 0
            || self.batch == 0
            || self.max_train == 0
            || self.max_linear == 0
            || !(self.lr > 0.0)
            || !(self.huber > 0.0)
            || self.min_region == 0
            || self.resolution.is_nan()
            || self.resolution < 0.0
            || !(self.trim_fdr > 0.0 && self.trim_fdr < 1.0)
        {
            return Err(DetectorError::Config(
                "model: folds ≥ 2, hidden ≥ 0, steps, batch, max_train, max_linear, min_region ≥ 1, lr > 0, huber > 0, resolution ≥ 0, trim_fdr in (0, 1)"
                    .into(),
            ));
        }
        #[cfg(not(feature = "train"))]
        if self.hidden > 0 {
            return Err(no_mlp());
        }
        Ok(())
    }

    /// The MLP head's output on `test` after fitting it to `targets` on `train`.
    #[cfg(feature = "train")]
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn mlp(
        &self,
        x: &[f32],
        d: usize,
        train: &[usize],
        targets: &[f32],
        test: &[usize],
        rng: &mut ChaCha8Rng,
        progress: &mut dyn FnMut(u32),
    ) -> Result<Vec<f32>> {
        crate::reward_mlp::Fit {
            x,
            d,
            hidden: self.hidden,
            steps: self.steps,
            lr: self.lr,
            batch: self.batch,
            huber: self.huber,
        }
        .run(train, targets, test, rng, progress)
    }

    /// Without libtorch there is no MLP head; [`RewardModel::check`] refuses `hidden` > 0.
    #[cfg(not(feature = "train"))]
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn mlp(
        &self,
        _: &[f32],
        _: usize,
        _: &[usize],
        _: &[f32],
        _: &[usize],
        _: &mut ChaCha8Rng,
        _: &mut dyn FnMut(u32),
    ) -> Result<Vec<f32>> {
        Err(no_mlp())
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
}

impl RewardModel {
    /// Out-of-fold predictions, coverage, regions and the calibrated null of a dataset.
    ///
    /// With state columns, the rows with a successor row get a second model on the
    /// features plus the state's displacement over the step
    /// ([`crate::state_features`]) and a null of their own, fitted on that model's
    /// residuals; the other rows keep the model and null of the row's features alone.
    fn fit_null(&self, ds: &Dataset, progress: Progress<'_>) -> Result<Fitted> {
        let n = ds.len();
        let (mut pred, unseen) = self.predict_with_coverage(ds, None, progress)?;
        let r = ds.reward();
        let region = regions(ds);
        let discrete = [ds.observation(), ds.action(), ds.next_observation()]
            .iter()
            .any(|c| matches!(c, Column::Discrete(_)));
        let usable: Vec<bool> = unseen.iter().map(|u| !u).collect();
        let null = self.null_of(r, &pred, &region, &usable, discrete);
        let mut by_state = vec![false; n];
        let mut state_null = None;
        let (x, d) = reward_features_f32(ds);
        if let Some((rows, xs, ds_w)) = with_displacement(ds, &x, d)
            .filter(|(rows, _, _)| !discrete && rows.len() >= self.folds * 4)
        {
            let rf: Vec<f64> = rows.iter().map(|&i| r[i] as f64).collect();
            let all: Vec<f64> = r.iter().map(|&v| v as f64).collect();
            let scale = (median(&all), reward_spread(r));
            let fit = (
                HuberDelta::Mad {
                    floor: STATE_HUBER_FLOOR,
                },
                STATE_RIDGE,
            );
            let (p, _) = self.fit_rows(&xs, ds_w, &rf, scale, &[], fit, None, &|_, _| {})?;
            for (&i, v) in rows.iter().zip(p) {
                pred[i] = v;
                by_state[i] = true;
            }
            state_null = Some(self.null_of(r, &pred, &region, &by_state, false));
        }
        Ok(Fitted {
            pred,
            unseen,
            region,
            null,
            state_null,
            by_state,
        })
    }

    /// The null of the residuals r − `pred` over the rows where `usable`.
    fn null_of(
        &self,
        r: &[f32],
        pred: &[f64],
        region: &[u8],
        usable: &[bool],
        discrete: bool,
    ) -> ResidualNull {
        let resid: Vec<f64> = (0..r.len()).map(|i| r[i] as f64 - pred[i]).collect();
        if discrete {
            let a: Vec<f64> = (0..r.len())
                .filter(|&i| usable[i])
                .map(|i| resid[i].abs())
                .collect();
            ResidualNull::normal(
                (1.4826 * median(&a))
                    .max(self.resolution * reward_spread(r))
                    .max(noise_floor(r)),
            )
        } else {
            ResidualNull::fit(
                &resid,
                region,
                usable,
                noise_floor(r),
                self.min_region,
                self.trim_fdr,
            )
        }
    }

    fn scores(&self, ds: &Dataset, f: &Fitted) -> Scores {
        let r = ds.reward();
        let n = ds.len();
        let mut out = Scores::new(self.name(), n);
        out.expected = Some(f.pred.clone());
        for i in (0..n).filter(|&i| !f.unseen[i]) {
            let e = r[i] as f64 - f.pred[i];
            let g = f.region[i];
            let null = f.null_for(i);
            out.score[i] = null.z(e, g);
            out.p_value[i] = null.p_value(e, g);
            if out.p_value[i] < 1e-4 {
                out.reason[i] = Some(format!(
                    "reward {} where a cross-fitted reward model predicts {:.4} ({:.1} residual scales{}; p = {:.1e})",
                    r[i],
                    f.pred[i],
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

    fn too_small(&self, n: usize) -> Option<Scores> {
        (n < self.folds * 4).then(|| {
            Scores::skipped(
                self.name(),
                n,
                format!("fewer than {} rows", self.folds * 4),
            )
        })
    }
}

/// What the scores of a dataset are computed from.
struct Fitted {
    pred: Vec<f64>,
    unseen: Vec<bool>,
    region: Vec<u8>,
    /// The null of the model on the row's own features.
    null: ResidualNull,
    /// The null of the successor-state model, and which rows it predicted.
    state_null: Option<ResidualNull>,
    by_state: Vec<bool>,
}

impl Fitted {
    /// The null that row `i`'s residual is judged by.
    fn null_for(&self, i: usize) -> &ResidualNull {
        match (&self.state_null, self.by_state[i]) {
            (Some(s), true) => s,
            _ => &self.null,
        }
    }
}

impl Detector for RewardModel {
    fn name(&self) -> &'static str {
        "model"
    }

    fn score_with_progress(&self, ds: &Dataset, progress: Progress<'_>) -> Result<Scores> {
        self.check()?;
        if let Some(s) = self.too_small(ds.len()) {
            return Ok(s);
        }
        let fitted = self.fit_null(ds, progress)?;
        Ok(self.scores(ds, &fitted))
    }

    /// A plant is scored by its row's out-of-fold model and the null fitted on the real
    /// rows: its features are its row's, only the reward differs.
    fn score_with_plants(
        &self,
        ds: &Dataset,
        plants: &[Plant],
        progress: Progress<'_>,
    ) -> Result<(Scores, Option<Vec<f64>>)> {
        self.check()?;
        if let Some(s) = self.too_small(ds.len()) {
            return Ok((s, Some(vec![1.0; plants.len()])));
        }
        let fitted = self.fit_null(ds, progress)?;
        let real = self.scores(ds, &fitted);
        let p = score_plants("model", ds.len(), plants, |pl| {
            let i = pl.row;
            match fitted.unseen[i] {
                true => 1.0,
                false => fitted
                    .null_for(i)
                    .p_value(pl.reward as f64 - fitted.pred[i], fitted.region[i]),
            }
        })?;
        Ok((real, Some(p)))
    }
}
