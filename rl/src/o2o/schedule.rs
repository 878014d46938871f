//! Algorithm 1's schedule: offline epochs of gradient steps, the hand-over, online epochs
//! of environment and gradient steps; after every epoch, the evaluation row
//! (`curves.parquet`), the caller's observer and the epoch observers.

use std::path::Path;

use o2o_datasets::Value;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::Device;

use super::eval::action_start_of;
use super::files::{RunDir, write_curves};
use super::phases::{Chosen, RunPhases};
use super::{CurveRow, EpochObserver, Observer, OnlineStep, Phase, RunSummary};
use crate::agents::UpdateMetrics;
use crate::env::EnvSpec;
use crate::replay::Replay;
use crate::seed::derive;
use crate::train::TrainConfig;
use crate::{Result, RlError};

/// A run's fixed inputs.
pub(super) struct Schedule<'a> {
    pub spec: &'a EnvSpec,
    pub cfg: &'a TrainConfig,
    pub seed: u64,
    pub dir: &'a RunDir,
    pub run_config: &'a serde_json::Value,
    pub offline: Option<&'a Path>,
    pub device: Device,
}

impl Schedule<'_> {
    /// The curve row after an epoch: the evaluation and Q statistics of the current agent.
    #[allow(clippy::too_many_arguments)]
    fn row(
        &self,
        proto: &dyn RunPhases,
        replay: &Replay,
        phase: Phase,
        epoch: u32,
        gradient_step: u64,
        env_steps: u64,
        metrics: UpdateMetrics,
        epsilon: f64,
    ) -> Result<CurveRow> {
        let p = &self.cfg.protocol;
        let eval_seed = derive(self.seed, "eval");
        let (mean, std) =
            proto.evaluate(replay, self.spec, p.eval_episodes, eval_seed, self.device)?;
        let (qd, qa, qm) = proto.q_stats(replay, self.device);
        Ok(CurveRow {
            phase,
            epoch,
            gradient_step,
            env_steps,
            eval_return_mean: mean,
            eval_return_std: std,
            metrics,
            q_data_mean: qd,
            q_all_mean: qa,
            q_max_mean: qm,
            epsilon,
        })
    }

    pub(super) fn run(
        &self,
        mut proto: impl RunPhases,
        mut replay: Replay,
        observer: &mut Observer<'_>,
        observers: &mut [Box<dyn EpochObserver>],
    ) -> Result<RunSummary> {
        let (p, seed, device) = (&self.cfg.protocol, self.seed, self.device);
        let mut batch_rng = ChaCha8Rng::seed_from_u64(derive(seed, "offline/batches"));
        let kv = vec![("o2o.run_config".to_string(), self.run_config.to_string())];
        let curves = self.dir.path().join("curves.parquet");
        let mut rows: Vec<CurveRow> = Vec::new();
        let mut grad_steps = 0u64;
        // After every epoch: `curves.parquet` rewritten (an interrupted run keeps its
        // finished epochs), the caller's observer (false: stop), then the epoch observers.
        let mut record = |rows: &mut Vec<CurveRow>,
                          row: CurveRow,
                          done: u32,
                          proto: &dyn RunPhases,
                          observers: &mut [Box<dyn EpochObserver>]|
         -> Result<()> {
            let (phase, epoch) = (row.phase, row.epoch);
            rows.push(row);
            write_curves(rows, &kv, &curves)?;
            if !observer(rows.last().expect("just pushed"), done) {
                return Err(RlError::Interrupted);
            }
            observers
                .iter_mut()
                .try_for_each(|o| o.epoch_end(proto, phase, epoch))
        };

        let mut r0 = self.row(
            &proto,
            &replay,
            Phase::Offline,
            0,
            0,
            0,
            MetricSum::default().mean(),
            f64::NAN,
        )?;
        let bs = proto.offline_batch_size();
        let done = if self.offline.is_some() {
            // The loaded agent is the end of an offline phase of `offline_epochs` epochs.
            r0.epoch = p.offline_epochs;
            r0.gradient_step = p.offline_epochs as u64 * p.offline_steps_per_epoch as u64;
            grad_steps = r0.gradient_step;
            p.offline_epochs
        } else {
            0
        };
        record(&mut rows, r0, done, &proto, observers)?;
        for epoch in (1..=p.offline_epochs).filter(|_| self.offline.is_none()) {
            let mut sum = MetricSum::default();
            for _ in 0..p.offline_steps_per_epoch {
                let b = replay.sample(bs, &mut batch_rng, device);
                sum.add(&proto.offline_update(&b)?);
                grad_steps += 1;
            }
            let r = self.row(
                &proto,
                &replay,
                Phase::Offline,
                epoch,
                grad_steps,
                0,
                sum.mean(),
                f64::NAN,
            )?;
            record(&mut rows, r, epoch, &proto, observers)?;
        }
        proto.hand_over(
            &self.dir.path().join("checkpoints/offline"),
            self.run_config,
        )?;

        // Online: from the offline agent, on the carried-over buffer.
        let mut env = self.spec.build()?;
        let start = action_start_of(&*env);
        let mut explore = ChaCha8Rng::seed_from_u64(derive(seed, "online/explore"));
        let mut online_batches = ChaCha8Rng::seed_from_u64(derive(seed, "online/batches"));
        let mut obs = env.reset(Some(derive(seed, "online/env")));
        let mut env_steps = 0u64;
        let mut eps = f64::NAN;
        for epoch in 1..=p.online_epochs {
            let mut sum = MetricSum::default();
            for _ in 0..p.online_steps_per_epoch {
                let (chosen, e) = proto.explore(&obs, &replay, env_steps, &mut explore, device)?;
                eps = e;
                let env_action = match &chosen {
                    Chosen::Discrete(a) => Value::Discrete(a + start),
                    Chosen::Box(a) => Value::Box(
                        replay
                            .action_scale()
                            .map(|s| s.to_env(a))
                            .ok_or_else(|| RlError::Config("Box action, discrete buffer".into()))?,
                    ),
                };
                let step = env.step(&env_action)?;
                let r = step.reward as f32;
                match &chosen {
                    Chosen::Discrete(a) => {
                        replay.push(&obs, *a, r, &step.observation, step.terminated)?
                    }
                    Chosen::Box(a) => {
                        replay.push_box(&obs, a, r, &step.observation, step.terminated)?
                    }
                }
                let seen = OnlineStep {
                    chosen: &chosen,
                    env_action: &env_action,
                    reward: step.reward,
                };
                observers.iter_mut().for_each(|o| o.online_step(&seen));
                env_steps += 1;
                obs = if step.terminated || step.truncated {
                    env.reset(None)
                } else {
                    step.observation
                };
                for _ in 0..proto.gradient_steps_per_env_step() {
                    let b = replay.sample(proto.online_batch_size(), &mut online_batches, device);
                    sum.add(&proto.online_update(&b)?);
                    grad_steps += 1;
                }
            }
            let r = self.row(
                &proto,
                &replay,
                Phase::Online,
                epoch,
                grad_steps,
                env_steps,
                sum.mean(),
                eps,
            )?;
            record(&mut rows, r, p.offline_epochs + epoch, &proto, observers)?;
        }
        proto.save_online(&self.dir.path().join("checkpoints/online"), self.run_config)?;
        Ok(summarize(rows))
    }
}

#[derive(Default)]
pub(super) struct MetricSum {
    n: f64,
    loss: f64,
    td: f64,
    reg: f64,
    actor: f64,
}

impl MetricSum {
    pub(super) fn add(&mut self, m: &UpdateMetrics) {
        self.n += 1.0;
        self.loss += m.loss;
        self.td += m.td_loss;
        self.reg += m.regularizer;
        self.actor += m.actor_loss;
    }
    pub(super) fn mean(&self) -> UpdateMetrics {
        let d = if self.n > 0.0 { self.n } else { f64::NAN };
        UpdateMetrics {
            loss: self.loss / d,
            td_loss: self.td / d,
            regularizer: self.reg / d,
            actor_loss: self.actor / d,
        }
    }
}

pub(super) fn summarize(rows: Vec<CurveRow>) -> RunSummary {
    let offline: Vec<&CurveRow> = rows
        .iter()
        .filter(|r| r.phase == Phase::Offline && r.epoch > 0)
        .collect();
    let online: Vec<f64> = rows
        .iter()
        .filter(|r| r.phase == Phase::Online)
        .map(|r| r.eval_return_mean)
        .collect();
    let tail = (offline.len() / 10).max(1).min(offline.len().max(1));
    let mean = |xs: &[f64]| {
        if xs.is_empty() {
            f64::NAN
        } else {
            xs.iter().sum::<f64>() / xs.len() as f64
        }
    };
    let offline_tail: Vec<f64> = offline
        .iter()
        .rev()
        .take(tail)
        .map(|r| r.eval_return_mean)
        .collect();
    let offline_end = rows
        .iter()
        .filter(|r| r.phase == Phase::Offline)
        .last()
        .map(|r| r.eval_return_mean)
        .unwrap_or(f64::NAN);
    RunSummary {
        offline_end_return: offline_end,
        offline_tail_return: mean(&offline_tail),
        online_mean_return: mean(&online),
        online_min_return: online.iter().cloned().fold(f64::NAN, f64::min),
        online_end_return: online.last().copied().unwrap_or(f64::NAN),
        rows,
    }
}
