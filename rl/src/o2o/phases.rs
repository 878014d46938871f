//! The parts of Algorithm 1 that differ between discrete (CQL → DoubleDQN) and
//! continuous (CQL(H) → SAC) actions.

use std::path::Path;

use o2o_datasets::Value;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use super::eval::{evaluate, evaluate_continuous, q_stats, q_stats_continuous};
use super::files::{save_checkpoint, save_continuous_checkpoint};
use crate::agents::continuous::{ContinuousAgent, ContinuousCql, Sac};
use crate::agents::{DiscreteAgent, DoubleDqn, UpdateMetrics};
use crate::env::EnvSpec;
use crate::replay::{ActionScale, Batch, Replay};
use crate::train::TrainConfig;
use crate::{Result, RlError};

/// An online action chosen by [`RunPhases::explore`]: what the environment gets and what
/// the buffer stores.
pub(crate) enum Chosen {
    /// The agent's action index (the environment gets it plus the space's start).
    Discrete(i64),
    /// The agent-scale action.
    Box(Vec<f32>),
}

/// The parts of Algorithm 1 that differ between discrete (CQL → DoubleDQN) and continuous
/// (CQL(H) → SAC) actions; the schedule, evaluation and recording are shared ([`drive`]).
pub(crate) trait RunPhases {
    fn offline_batch_size(&self) -> usize;
    fn offline_update(&mut self, b: &Batch) -> Result<UpdateMetrics>;
    /// Saves the offline agent, then hands it over to the online one.
    fn hand_over(&mut self, dir: &Path, run_config: &serde_json::Value) -> Result<()>;
    fn online_batch_size(&self) -> usize;
    fn gradient_steps_per_env_step(&self) -> u32;
    /// The online action at `obs` and the exploration ε (NaN where there is none).
    fn explore(
        &mut self,
        obs: &Value,
        replay: &Replay,
        env_steps: u64,
        rng: &mut ChaCha8Rng,
        device: Device,
    ) -> Result<(Chosen, f64)>;
    fn online_update(&mut self, b: &Batch) -> Result<UpdateMetrics>;
    /// Mean and std of the evaluation return of the current agent.
    fn evaluate(
        &self,
        replay: &Replay,
        spec: &EnvSpec,
        episodes: u32,
        seed: u64,
        device: Device,
    ) -> Result<(f64, f64)>;
    fn q_stats(&self, replay: &Replay, device: Device) -> (f64, f64, f64);
    /// Q of the current agent (critics' mean) at encoded observation `x` `[1, in]`: every
    /// discrete action, or the agent-scale actions `grid` for Box actions.
    fn q_over_actions(&self, x: &Tensor, grid: &[f32]) -> Result<Vec<f64>>;
    /// The first coordinate of the policy's deterministic action at `x`, in the
    /// environment's units, for agents with an actor (the mode tanh μ(s)); `None` for
    /// agents greedy in Q.
    fn policy_action(&self, x: &Tensor) -> Result<Option<f64>>;
    fn save_online(&self, dir: &Path, run_config: &serde_json::Value) -> Result<()>;
}

pub(super) struct DiscreteRun<'a> {
    pub offline: Box<dyn DiscreteAgent>,
    pub online: Option<DoubleDqn>,
    pub cfg: &'a TrainConfig,
    pub n_actions: i64,
}

impl DiscreteRun<'_> {
    fn current(&self) -> &dyn DiscreteAgent {
        match &self.online {
            Some(o) => o,
            None => self.offline.as_ref(),
        }
    }
    fn online(&mut self) -> Result<&mut DoubleDqn> {
        self.online
            .as_mut()
            .ok_or_else(|| RlError::Config("online phase before the hand-over".into()))
    }
}

impl RunPhases for DiscreteRun<'_> {
    fn offline_batch_size(&self) -> usize {
        self.cfg.offline.batch_size()
    }
    fn offline_update(&mut self, b: &Batch) -> Result<UpdateMetrics> {
        self.offline.update(b)
    }
    fn hand_over(&mut self, dir: &Path, run_config: &serde_json::Value) -> Result<()> {
        save_checkpoint(self.offline.as_ref(), dir, run_config)?;
        self.online = Some(DoubleDqn::from_offline(
            &self.cfg.online,
            self.offline.as_ref(),
        )?);
        Ok(())
    }
    fn online_batch_size(&self) -> usize {
        self.cfg.online.batch_size
    }
    fn gradient_steps_per_env_step(&self) -> u32 {
        self.cfg.online.gradient_steps_per_env_step
    }
    fn explore(
        &mut self,
        obs: &Value,
        replay: &Replay,
        env_steps: u64,
        rng: &mut ChaCha8Rng,
        device: Device,
    ) -> Result<(Chosen, f64)> {
        let eps = self.cfg.online.epsilon.at(env_steps);
        let a = if rng.random::<f64>() < eps {
            rng.random_range(0..self.n_actions)
        } else {
            let x = replay.encode_values(&[obs])?.to_device(device);
            self.online()?.greedy(&x).int64_value(&[0])
        };
        Ok((Chosen::Discrete(a), eps))
    }
    fn online_update(&mut self, b: &Batch) -> Result<UpdateMetrics> {
        self.online()?.update(b)
    }
    fn evaluate(
        &self,
        replay: &Replay,
        spec: &EnvSpec,
        episodes: u32,
        seed: u64,
        device: Device,
    ) -> Result<(f64, f64)> {
        evaluate(self.current(), replay, spec, episodes, seed, device)
    }
    fn q_stats(&self, replay: &Replay, device: Device) -> (f64, f64, f64) {
        q_stats(self.current(), replay, device)
    }
    fn q_over_actions(&self, x: &Tensor, _grid: &[f32]) -> Result<Vec<f64>> {
        let q = tch::no_grad(|| self.current().critic().net.mean(x));
        Vec::<f64>::try_from(q.to_kind(Kind::Double).to_device(Device::Cpu).reshape([-1]))
            .map_err(RlError::from)
    }
    fn policy_action(&self, _x: &Tensor) -> Result<Option<f64>> {
        Ok(None)
    }
    fn save_online(&self, dir: &Path, run_config: &serde_json::Value) -> Result<()> {
        save_checkpoint(self.current(), dir, run_config)
    }
}

pub(super) struct ContinuousRun<'a> {
    pub offline: ContinuousCql,
    pub online: Option<Sac>,
    pub cfg: &'a TrainConfig,
    pub scale: ActionScale,
}

impl ContinuousRun<'_> {
    fn current(&self) -> &dyn ContinuousAgent {
        match &self.online {
            Some(o) => o,
            None => &self.offline,
        }
    }
    fn online(&mut self) -> Result<&mut Sac> {
        self.online
            .as_mut()
            .ok_or_else(|| RlError::Config("online phase before the hand-over".into()))
    }
}

impl RunPhases for ContinuousRun<'_> {
    fn offline_batch_size(&self) -> usize {
        self.cfg.offline.continuous_cql.batch_size
    }
    fn offline_update(&mut self, b: &Batch) -> Result<UpdateMetrics> {
        self.offline.update(b)
    }
    fn hand_over(&mut self, dir: &Path, run_config: &serde_json::Value) -> Result<()> {
        save_continuous_checkpoint(&self.offline, dir, run_config)?;
        self.online = Some(Sac::from_offline(&self.cfg.sac, &self.offline)?);
        Ok(())
    }
    fn online_batch_size(&self) -> usize {
        self.cfg.sac.batch_size
    }
    fn gradient_steps_per_env_step(&self) -> u32 {
        self.cfg.sac.gradient_steps_per_env_step
    }
    /// a ∼ π_θ(·|s) (Algorithm 1, line 14); SAC explores through its own entropy.
    fn explore(
        &mut self,
        obs: &Value,
        replay: &Replay,
        _env_steps: u64,
        _rng: &mut ChaCha8Rng,
        device: Device,
    ) -> Result<(Chosen, f64)> {
        let x = replay.encode_values(&[obs])?.to_device(device);
        let a = tch::no_grad(|| self.current().actor_critic().actor.sample_one(&x).0);
        let a = Vec::<f32>::try_from(a.to_kind(Kind::Float).to_device(Device::Cpu).reshape([-1]))
            .map_err(RlError::from)?;
        Ok((Chosen::Box(a), f64::NAN))
    }
    fn online_update(&mut self, b: &Batch) -> Result<UpdateMetrics> {
        self.online()?.update(b)
    }
    fn evaluate(
        &self,
        replay: &Replay,
        spec: &EnvSpec,
        episodes: u32,
        seed: u64,
        device: Device,
    ) -> Result<(f64, f64)> {
        evaluate_continuous(self.current(), replay, spec, episodes, seed, device)
    }
    fn q_stats(&self, replay: &Replay, device: Device) -> (f64, f64, f64) {
        q_stats_continuous(self.current(), replay, device)
    }
    fn q_over_actions(&self, x: &Tensor, grid: &[f32]) -> Result<Vec<f64>> {
        let n = grid.len() as i64;
        let d = self.scale.dim() as i64;
        let obs = x.expand([n, x.size()[1]], false);
        let act = Tensor::from_slice(grid)
            .view([n, 1])
            .expand([n, d], false)
            .to_device(x.device());
        let q = tch::no_grad(|| self.current().actor_critic().critic.mean(&obs, &act));
        Vec::<f64>::try_from(q.to_kind(Kind::Double).to_device(Device::Cpu)).map_err(RlError::from)
    }
    fn policy_action(&self, x: &Tensor) -> Result<Option<f64>> {
        let mode = tch::no_grad(|| self.current().actor_critic().actor.mode(x));
        let a = Vec::<f32>::try_from(
            mode.to_kind(Kind::Float)
                .to_device(Device::Cpu)
                .reshape([-1]),
        )?;
        Ok(self.scale.to_env(&a).first().map(|&v| v as f64))
    }
    fn save_online(&self, dir: &Path, run_config: &serde_json::Value) -> Result<()> {
        save_continuous_checkpoint(self.current(), dir, run_config)
    }
}
