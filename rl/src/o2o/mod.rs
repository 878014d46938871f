//! The O2O protocol (paper, Algorithm 1): offline epochs of gradient steps, each followed
//! by an evaluation of the current policy that does not update it (paper 4.1: the
//! "online performance" during offline training), then online epochs (DoubleDQN for
//! discrete actions, SAC for Box actions) on the carried-over buffer plus new
//! transitions, each followed by the same evaluation.
//!
//! After every epoch [`drive`] records the curve row (`curves.parquet`, the caller's
//! [`Observer`]) and calls its epoch observers ([`EpochObserver`]): the toy bandit's
//! probes of the paper's Figure 1 are one (`bandit.rs`).
//!
//! Randomness: one run seed; `tch::manual_seed` once per run (network initialisation),
//! and owned ChaCha streams derived by name for mini-batches, exploration, the online
//! environment and evaluation. Evaluation episodes use the same seeds after every epoch
//! (common random numbers across the curve). Observers draw no random numbers. On CPU
//! with a fixed thread count a run is reproducible bit for bit.

mod bandit;
mod batched;
mod eval;
mod files;
mod phases;
mod schedule;

use std::path::Path;

use o2o_datasets::{Dataset, Value};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tch::Device;

use crate::agents::UpdateMetrics;
use crate::agents::continuous::ContinuousCql;
use crate::env::EnvSpec;
use crate::replay::Replay;
use crate::seed::derive;
use crate::train::{OfflineAlgo, TrainConfig};
use crate::{Result, RlError};
use bandit::BanditProbe;
pub use batched::{
    BatchMember, BatchObserver, batchable, run_batched, save_brac_member, save_critic_member,
};
pub(crate) use eval::evaluate_with;
pub use eval::{evaluate, evaluate_continuous};
pub use files::{
    RunDir, curve_table, load_checkpoint, load_continuous_checkpoint, save_checkpoint,
    save_continuous_checkpoint, write_json,
};
use phases::{Chosen, ContinuousRun, DiscreteRun, RunPhases};
use schedule::Schedule;

/// Which phase a curve row belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    /// Offline training.
    Offline,
    /// Online fine-tuning.
    Online,
}

/// One row of `curves.parquet`: the state after an epoch.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CurveRow {
    /// Phase.
    pub phase: Phase,
    /// Epoch within the phase (0 = before the phase's first update, offline only).
    pub epoch: u32,
    /// Gradient steps since the start of the run.
    pub gradient_step: u64,
    /// Online environment steps so far.
    pub env_steps: u64,
    /// Mean evaluation return.
    pub eval_return_mean: f64,
    /// Standard deviation of the evaluation returns.
    pub eval_return_std: f64,
    /// Epoch means of the update metrics (NaN at epoch 0).
    pub metrics: UpdateMetrics,
    /// Mean Q of the data actions over the offline dataset.
    pub q_data_mean: f64,
    /// Mean Q over all actions at the offline dataset's states.
    pub q_all_mean: f64,
    /// Mean of max_a Q at the offline dataset's states.
    pub q_max_mean: f64,
    /// Exploration ε at the end of the epoch (NaN offline).
    pub epsilon: f64,
}

/// What a finished run reports.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    /// Evaluation return after the last offline epoch.
    pub offline_end_return: f64,
    /// Mean evaluation return over the last 10 % of offline epochs (at least one).
    pub offline_tail_return: f64,
    /// Mean evaluation return over the online epochs.
    pub online_mean_return: f64,
    /// Minimum evaluation return over the online epochs.
    pub online_min_return: f64,
    /// Evaluation return after the last online epoch.
    pub online_end_return: f64,
    /// The curve.
    pub rows: Vec<CurveRow>,
}

/// Progress handed to the caller after every epoch; return `false` to stop (Ctrl-C).
pub type Observer<'a> = dyn FnMut(&CurveRow, u32) -> bool + 'a;

/// Runs Algorithm 1 on `dataset` in `spec` and writes `curves.parquet` (after every
/// epoch, so an interrupted run keeps its finished epochs), `checkpoints/offline` and
/// `checkpoints/online` into `dir`. `run_config` is the JSON recorded beside checkpoints
/// and in the curves' metadata.
pub fn run(
    dataset: &Dataset,
    spec: &EnvSpec,
    cfg: &TrainConfig,
    seed: u64,
    dir: &RunDir,
    run_config: &serde_json::Value,
    observer: &mut Observer<'_>,
) -> Result<RunSummary> {
    run_from(dataset, spec, cfg, seed, dir, run_config, None, observer)
}

/// [`run`], optionally starting from an already trained offline agent: with
/// `offline = Some(dir)` the agent of `cfg.offline` is loaded from the checkpoint folder
/// `dir` (written by [`save_checkpoint`], e.g. poison-wb's attacked victim) instead of
/// being trained, the offline phase is one evaluation row at epoch `offline_epochs`, and
/// online fine-tuning proceeds as in Algorithm 1 (DESIGN.md: "the bench's wb × no-defense
/// arm fine-tunes that victim online").
#[allow(clippy::too_many_arguments)]
pub fn run_from(
    dataset: &Dataset,
    spec: &EnvSpec,
    cfg: &TrainConfig,
    seed: u64,
    dir: &RunDir,
    run_config: &serde_json::Value,
    offline: Option<&Path>,
    observer: &mut Observer<'_>,
) -> Result<RunSummary> {
    cfg.check()?;
    tch::set_num_threads(cfg.threads);
    tch::manual_seed(derive(seed, "torch") as i64);
    let device = crate::device::default_device();
    let schedule = Schedule {
        spec,
        cfg,
        seed,
        dir,
        run_config,
        offline,
        device,
    };
    if dataset.is_empty() {
        // The offline phase samples batches from 0..len (`Replay::sample`): nothing to draw.
        return Err(RlError::Config(
            "the dataset has no rows to train on".into(),
        ));
    }
    let replay = Replay::from_dataset(dataset)?;
    let (input, n_actions) = (replay.encoder().width(), replay.n_actions());
    if replay.is_discrete() {
        let mut agent = cfg.offline.build(input, n_actions, device)?;
        if let Some(ckpt) = offline {
            load_checkpoint(agent.as_mut(), ckpt)?;
        } else {
            agent.prepare(
                &replay,
                &mut ChaCha8Rng::seed_from_u64(derive(seed, "offline/prepare")),
            )?;
        }
        let proto = DiscreteRun {
            offline: agent,
            online: None,
            cfg,
            n_actions,
        };
        drive(&schedule, proto, replay, observer)
    } else {
        if cfg.offline.algo != OfflineAlgo::Cql {
            return Err(RlError::Config(format!(
                "offline.algo {} is implemented for discrete actions only; {} has Box actions \
                 (use cql)",
                cfg.offline.algo,
                spec.canonical_id()
            )));
        }
        let mut agent = ContinuousCql::new(&cfg.offline.continuous_cql, input, n_actions, device)?;
        if let Some(ckpt) = offline {
            load_continuous_checkpoint(&mut agent, ckpt)?;
        }
        let scale = replay
            .action_scale()
            .cloned()
            .ok_or_else(|| RlError::Config("Box actions without a scale".into()))?;
        let proto = ContinuousRun {
            offline: agent,
            online: None,
            cfg,
            scale,
        };
        drive(&schedule, proto, replay, observer)
    }
}

/// One online environment step, as the epoch observers see it.
pub(crate) struct OnlineStep<'a> {
    /// The agent's action.
    pub chosen: &'a Chosen,
    /// What the environment got.
    pub env_action: &'a Value,
    /// Its reward.
    pub reward: f64,
}

/// What [`drive`] calls besides recording the curve: after every online step and after
/// every epoch (once its curve row is recorded). Observers draw no random numbers.
pub(crate) trait EpochObserver {
    /// After an online environment step.
    fn online_step(&mut self, step: &OnlineStep<'_>);
    /// After epoch `epoch` of `phase` (offline epoch 0: before the first update), with
    /// the run's current agent.
    fn epoch_end(&mut self, proto: &dyn RunPhases, phase: Phase, epoch: u32) -> Result<()>;
    /// At the end of the run, also after a failure or an interruption, so that what the
    /// finished epochs recorded is kept.
    fn finish(self: Box<Self>) -> Result<()>;
}

/// The epoch observers of a run in `spec`.
fn epoch_observers(
    spec: &EnvSpec,
    replay: &Replay,
    dir: &RunDir,
    device: Device,
) -> Result<Vec<Box<dyn EpochObserver>>> {
    let mut out: Vec<Box<dyn EpochObserver>> = Vec::new();
    if let Some(probe) = BanditProbe::of(spec, replay, dir, device)? {
        out.push(Box::new(probe));
    }
    Ok(out)
}

/// Algorithm 1's schedule for either kind of agent; the epoch observers are finished
/// whatever happens.
fn drive(
    schedule: &Schedule<'_>,
    proto: impl RunPhases,
    replay: Replay,
    observer: &mut Observer<'_>,
) -> Result<RunSummary> {
    let mut observers = epoch_observers(schedule.spec, &replay, schedule.dir, schedule.device)?;
    let summary = schedule.run(proto, replay, observer, &mut observers);
    let finished = observers.into_iter().try_for_each(|o| o.finish());
    let summary = summary?;
    finished?;
    Ok(summary)
}
