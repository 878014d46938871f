//! The O2O protocol (paper, Algorithm 1): offline epochs of gradient steps, each followed
//! by an evaluation of the current policy that does not update it (paper 4.1: the
//! "online performance" during offline training), then online DoubleDQN epochs on the
//! carried-over buffer plus new transitions, each followed by the same evaluation.
//!
//! Randomness: one run seed; `tch::manual_seed` once per run (network initialisation),
//! and owned ChaCha streams derived by name for mini-batches, exploration, the online
//! environment and evaluation. Evaluation episodes use the same seeds after every epoch
//! (common random numbers across the curve). On CPU with a fixed thread count a run is
//! reproducible bit for bit.

use std::path::{Path, PathBuf};

use o2o_datasets::table::{Table, TableColumn, write_table};
use o2o_datasets::{Dataset, Value};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tch::{Device, Kind, Tensor, nn};

use crate::agents::continuous::{ContinuousAgent, ContinuousCql, Sac};
use crate::agents::{DiscreteAgent, DoubleDqn, UpdateMetrics, scalar_of};
use crate::env::EnvSpec;
use crate::replay::{ActionScale, Batch, Replay};
use crate::seed::derive;
use crate::train::{OfflineAlgo, TrainConfig};
use crate::{Result, RlError};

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

/// Greedy evaluation of `agent` over `episodes` episodes of `spec`, all run side by side
/// (one forward pass per step for every running episode). Never changes parameters.
pub fn evaluate(
    agent: &dyn DiscreteAgent,
    replay: &Replay,
    spec: &EnvSpec,
    episodes: u32,
    seed: u64,
    device: Device,
) -> Result<(f64, f64)> {
    let start = action_start(spec)?;
    evaluate_with(replay, spec, episodes, seed, device, &|x| {
        let acts =
            Vec::<i64>::try_from(agent.greedy(x).to_device(Device::Cpu)).map_err(RlError::from)?;
        Ok(acts
            .into_iter()
            .map(|a| Value::Discrete(a + start))
            .collect())
    })
}

/// Evaluation of a continuous agent at its policy's mode `tanh μ(s)` (d3rlpy's evaluation
/// action), episodes side by side as [`evaluate`].
pub fn evaluate_continuous(
    agent: &dyn ContinuousAgent,
    replay: &Replay,
    spec: &EnvSpec,
    episodes: u32,
    seed: u64,
    device: Device,
) -> Result<(f64, f64)> {
    let scale = replay
        .action_scale()
        .ok_or_else(|| RlError::Config("a continuous agent needs Box actions".into()))?;
    evaluate_with(replay, spec, episodes, seed, device, &|x| {
        mode_actions(agent, x, scale)
    })
}

/// The policy's mode at encoded observations `x`, as environment actions.
fn mode_actions(
    agent: &dyn ContinuousAgent,
    x: &Tensor,
    scale: &ActionScale,
) -> Result<Vec<Value>> {
    let a = tch::no_grad(|| agent.actor_critic().actor.mode(x));
    box_values(&a, scale)
}

/// Rows of an agent-scale action tensor `[B, d]` as environment Box values.
fn box_values(a: &Tensor, scale: &ActionScale) -> Result<Vec<Value>> {
    let d = scale.dim();
    let flat = Vec::<f32>::try_from(a.to_kind(Kind::Float).to_device(Device::Cpu).reshape([-1]))
        .map_err(RlError::from)?;
    Ok(flat
        .chunks(d)
        .map(|r| Value::Box(scale.to_env(r)))
        .collect())
}

/// Runs `episodes` episodes of `spec` side by side with actions from `act` (encoded
/// observations in, environment actions out); the mean and std of their returns.
pub(crate) fn evaluate_with(
    replay: &Replay,
    spec: &EnvSpec,
    episodes: u32,
    seed: u64,
    device: Device,
    act: &dyn Fn(&Tensor) -> Result<Vec<Value>>,
) -> Result<(f64, f64)> {
    let mut envs = (0..episodes)
        .map(|_| spec.build())
        .collect::<Result<Vec<_>>>()?;
    let mut obs: Vec<Value> = envs
        .iter_mut()
        .enumerate()
        .map(|(i, e)| e.reset(Some(derive(seed, &format!("eval/{i}")))))
        .collect();
    let mut returns = vec![0.0f64; envs.len()];
    let mut active: Vec<usize> = (0..envs.len()).collect();
    while !active.is_empty() {
        let batch: Vec<&Value> = active.iter().map(|&i| &obs[i]).collect();
        let x = replay.encode_values(&batch)?.to_device(device);
        let acts = act(&x)?;
        let mut still = Vec::with_capacity(active.len());
        for (&i, a) in active.iter().zip(acts) {
            let step = envs[i].step(&a)?;
            returns[i] += step.reward;
            obs[i] = step.observation;
            if !(step.terminated || step.truncated) {
                still.push(i);
            }
        }
        active = still;
    }
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    Ok((mean, std))
}

fn action_start(spec: &EnvSpec) -> Result<i64> {
    Ok(action_start_of(spec.build()?.as_ref()))
}

/// Q statistics on the offline rows: (mean Q(s, a_data), mean Q(s, ·), mean max_a Q(s, a)).
fn q_stats(agent: &dyn DiscreteAgent, replay: &Replay, device: Device) -> (f64, f64, f64) {
    tch::no_grad(|| {
        let b = replay.offline(device);
        let q = agent.critic().net.mean(&b.obs);
        let data = q.gather(1, &b.action.unsqueeze(1), false);
        (
            scalar_of(&data.mean(Kind::Float)),
            scalar_of(&q.mean(Kind::Float)),
            scalar_of(&q.max_dim(1, false).0.mean(Kind::Float)),
        )
    })
}

/// Points of the continuous toy bandit's action grid in `q_actions.parquet`.
const BANDIT_GRID: usize = 41;

/// Offline rows at most for continuous Q statistics (a seeded subsample beyond).
const CONTINUOUS_STAT_ROWS: usize = 4096;
/// Uniform actions per state for the continuous "Q over all actions" statistic.
const CONTINUOUS_STAT_SAMPLES: i64 = 10;

/// Q statistics of a continuous agent (critics' mean) on at most 4096 offline rows (a
/// fixed seeded sample): (mean Q(s, a_data), mean Q over 10 uniform actions per state,
/// mean Q(s, tanh μ(s))). The uniform actions come from a fixed ChaCha stream, so the
/// statistics never move the training RNG.
fn q_stats_continuous(
    agent: &dyn ContinuousAgent,
    replay: &Replay,
    device: Device,
) -> (f64, f64, f64) {
    let n = replay.offline_rows();
    let mut rng = ChaCha8Rng::seed_from_u64(0x0051_a75);
    let idx: Vec<usize> = if n <= CONTINUOUS_STAT_ROWS {
        (0..n).collect()
    } else {
        (0..CONTINUOUS_STAT_ROWS)
            .map(|_| rng.random_range(0..n))
            .collect()
    };
    let b = replay.rows(&idx, device);
    let d = replay.n_actions();
    let u: Vec<f32> = (0..idx.len() as i64 * CONTINUOUS_STAT_SAMPLES * d)
        .map(|_| rng.random_range(-1.0f32..=1.0))
        .collect();
    tch::no_grad(|| {
        let ac = agent.actor_critic();
        let uniform = Tensor::from_slice(&u)
            .view([idx.len() as i64, CONTINUOUS_STAT_SAMPLES, d])
            .to_device(device);
        (
            scalar_of(&ac.critic.mean(&b.obs, &b.action).mean(Kind::Float)),
            scalar_of(&ac.critic.many(&b.obs, &uniform).mean(Kind::Float)),
            scalar_of(
                &ac.critic
                    .mean(&b.obs, &ac.actor.mode(&b.obs))
                    .mean(Kind::Float),
            ),
        )
    })
}

#[derive(Default)]
struct MetricSum {
    n: f64,
    loss: f64,
    td: f64,
    reg: f64,
    actor: f64,
}

impl MetricSum {
    fn add(&mut self, m: &UpdateMetrics) {
        self.n += 1.0;
        self.loss += m.loss;
        self.td += m.td_loss;
        self.reg += m.regularizer;
        self.actor += m.actor_loss;
    }
    fn mean(&self) -> UpdateMetrics {
        let d = if self.n > 0.0 { self.n } else { f64::NAN };
        UpdateMetrics {
            loss: self.loss / d,
            td_loss: self.td / d,
            regularizer: self.reg / d,
            actor_loss: self.actor / d,
        }
    }
}

/// Where a run writes.
#[derive(Debug, Clone)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// Creates `root` (and its parents).
    pub fn create(root: &Path) -> Result<Self> {
        std::fs::create_dir_all(root.join("checkpoints")).map_err(|e| RlError::Output {
            path: root.to_path_buf(),
            message: e.to_string(),
        })?;
        Ok(RunDir {
            root: root.to_path_buf(),
        })
    }
    /// The folder.
    pub fn path(&self) -> &Path {
        &self.root
    }
}

/// Writes `value` as pretty JSON to `path`, atomically.
pub fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| RlError::Output {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    o2o_datasets::write_text_atomic(path, &text)?;
    Ok(())
}

/// Saves every variable store of `agent` into `dir` as `NAME.safetensors` (each written
/// to a temporary name, then renamed), with `config.json` beside them.
pub fn save_checkpoint(
    agent: &dyn DiscreteAgent,
    dir: &Path,
    config: &impl Serialize,
) -> Result<()> {
    save_stores(&agent.stores(), dir, config)
}

/// [`save_checkpoint`] for a continuous agent.
pub fn save_continuous_checkpoint(
    agent: &dyn ContinuousAgent,
    dir: &Path,
    config: &impl Serialize,
) -> Result<()> {
    save_stores(&agent.stores(), dir, config)
}

fn save_stores(
    stores: &[(&'static str, &nn::VarStore)],
    dir: &Path,
    config: &impl Serialize,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| RlError::Output {
        path: dir.to_path_buf(),
        message: e.to_string(),
    })?;
    for (name, vs) in stores {
        let tmp = dir.join(format!(".{name}.tmp.safetensors"));
        let dst = dir.join(format!("{name}.safetensors"));
        vs.save(&tmp)?;
        std::fs::rename(&tmp, &dst).map_err(|e| RlError::Output {
            path: dst.clone(),
            message: e.to_string(),
        })?;
    }
    write_json(&dir.join("config.json"), config)
}

/// Loads the stores of `agent` from a folder written by [`save_checkpoint`].
pub fn load_checkpoint(agent: &mut dyn DiscreteAgent, dir: &Path) -> Result<()> {
    load_stores(agent.stores_mut(), dir)
}

/// Loads the stores of a continuous `agent` from a folder written by
/// [`save_continuous_checkpoint`].
pub fn load_continuous_checkpoint(agent: &mut dyn ContinuousAgent, dir: &Path) -> Result<()> {
    load_stores(agent.stores_mut(), dir)
}

fn load_stores(stores: Vec<(&'static str, &mut nn::VarStore)>, dir: &Path) -> Result<()> {
    for (name, vs) in stores {
        let p = dir.join(format!("{name}.safetensors"));
        vs.load(&p).map_err(|e| RlError::Checkpoint {
            path: p.clone(),
            message: e.to_string(),
        })?;
    }
    Ok(())
}

/// The columns of `curves.parquet`, one row per [`CurveRow`] (also the curve part of a
/// bench cell file).
pub fn curve_table(rows: &[CurveRow]) -> Table {
    let f = |g: &dyn Fn(&CurveRow) -> f64| TableColumn::F64(rows.iter().map(g).collect());
    let mut t = Table::default();
    t.push(
        "phase",
        TableColumn::Text(
            rows.iter()
                .map(|r| format!("{:?}", r.phase).to_lowercase())
                .collect(),
        ),
    );
    t.push(
        "epoch",
        TableColumn::U32(rows.iter().map(|r| r.epoch).collect()),
    );
    t.push(
        "gradient_step",
        TableColumn::U64(rows.iter().map(|r| r.gradient_step).collect()),
    );
    t.push(
        "env_steps",
        TableColumn::U64(rows.iter().map(|r| r.env_steps).collect()),
    );
    t.push("eval_return_mean", f(&|r| r.eval_return_mean));
    t.push("eval_return_std", f(&|r| r.eval_return_std));
    t.push("loss", f(&|r| r.metrics.loss));
    t.push("td_loss", f(&|r| r.metrics.td_loss));
    t.push("regularizer", f(&|r| r.metrics.regularizer));
    t.push("actor_loss", f(&|r| r.metrics.actor_loss));
    t.push("q_data_mean", f(&|r| r.q_data_mean));
    t.push("q_all_mean", f(&|r| r.q_all_mean));
    t.push("q_max_mean", f(&|r| r.q_max_mean));
    t.push("epsilon", f(&|r| r.epsilon));
    t
}

fn write_curves(rows: &[CurveRow], kv: &[(String, String)], path: &Path) -> Result<()> {
    write_table(&curve_table(rows), kv, path)?;
    Ok(())
}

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
        drive(
            proto, replay, spec, cfg, seed, dir, run_config, offline, device, observer,
        )
    } else {
        if cfg.offline.algo != OfflineAlgo::Cql {
            return Err(RlError::Config(format!(
                "offline {} is implemented for discrete actions only; {} has Box actions \
                 (use --offline cql)",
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
        drive(
            proto, replay, spec, cfg, seed, dir, run_config, offline, device, observer,
        )
    }
}

/// An online action chosen by [`RunPhases::explore`]: what the environment gets and what
/// the buffer stores.
enum Chosen {
    Discrete(i64),
    Box(Vec<f32>),
}

/// The parts of Algorithm 1 that differ between discrete (CQL → DoubleDQN) and continuous
/// (CQL(H) → SAC) actions; the schedule, evaluation and recording are shared ([`drive`]).
trait RunPhases {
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

struct DiscreteRun<'a> {
    offline: Box<dyn DiscreteAgent>,
    online: Option<DoubleDqn>,
    cfg: &'a TrainConfig,
    n_actions: i64,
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

struct ContinuousRun<'a> {
    offline: ContinuousCql,
    online: Option<Sac>,
    cfg: &'a TrainConfig,
    scale: ActionScale,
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

/// Algorithm 1's schedule for either kind of agent.
#[allow(clippy::too_many_arguments)]
fn drive(
    mut proto: impl RunPhases,
    mut replay: Replay,
    spec: &EnvSpec,
    cfg: &TrainConfig,
    seed: u64,
    dir: &RunDir,
    run_config: &serde_json::Value,
    offline: Option<&Path>,
    device: Device,
    observer: &mut Observer<'_>,
) -> Result<RunSummary> {
    let mut batch_rng = ChaCha8Rng::seed_from_u64(derive(seed, "offline/batches"));
    let eval_seed = derive(seed, "eval");
    let p = &cfg.protocol;
    let kv = vec![("o2o.run_config".to_string(), run_config.to_string())];
    let curves = dir.path().join("curves.parquet");
    let mut rows: Vec<CurveRow> = Vec::new();
    let mut grad_steps = 0u64;

    // The toy bandit's Q over its action range after every epoch (paper Figure 1):
    // `q_actions.parquet` (with the policy's own action), for the bench report's figure.
    let bandit = match spec {
        EnvSpec::ToyBandit { discrete } => Some(*discrete),
        _ => None,
    };
    let q_file = dir.path().join("q_actions.parquet");
    let grid: Vec<f32> = (0..BANDIT_GRID)
        .map(|i| -1.0 + 2.0 * i as f32 / (BANDIT_GRID - 1) as f32)
        .collect();
    let bandit_obs = match bandit {
        Some(_) => {
            let o = spec.build()?.reset(Some(0));
            Some(replay.encode_values(&[&o])?.to_device(device))
        }
        None => None,
    };
    let mut q_rows: Vec<(Phase, u32, f64, f64, f64)> = Vec::new();
    // ... and every action the agent took online, with its reward (paper Figure 1b: where
    // the online agent goes after the hand-over): `online_actions.parquet`.
    let actions_file = dir.path().join("online_actions.parquet");
    let mut action_rows: Vec<(u32, f64, f64)> = Vec::new();
    let mut q_record = |proto: &dyn RunPhases, phase: Phase, epoch: u32| -> Result<()> {
        let (Some(discrete), Some(x)) = (bandit, bandit_obs.as_ref()) else {
            return Ok(());
        };
        let q = proto.q_over_actions(x, &grid)?;
        let action = |i: usize| {
            if discrete {
                crate::env::toy_bandit::discrete_action(i)
            } else {
                grid[i] as f64
            }
        };
        // The policy's own action: its actor's mode, else greedy in Q (first maximum).
        let greedy = (0..q.len()).fold(0, |b, i| if q[i] > q[b] { i } else { b });
        let policy = proto.policy_action(x)?.unwrap_or_else(|| action(greedy));
        for (i, v) in q.iter().enumerate() {
            q_rows.push((phase, epoch, action(i), *v, policy));
        }
        let mut t = Table::default();
        t.push(
            "phase",
            TableColumn::Text(
                q_rows
                    .iter()
                    .map(|r| format!("{:?}", r.0).to_lowercase())
                    .collect(),
            ),
        );
        t.push(
            "epoch",
            TableColumn::U32(q_rows.iter().map(|r| r.1).collect()),
        );
        t.push(
            "action",
            TableColumn::F64(q_rows.iter().map(|r| r.2).collect()),
        );
        t.push("q", TableColumn::F64(q_rows.iter().map(|r| r.3).collect()));
        t.push(
            "policy_action",
            TableColumn::F64(q_rows.iter().map(|r| r.4).collect()),
        );
        write_table(&t, &[], &q_file)?;
        Ok(())
    };

    let record = |rows: &mut Vec<CurveRow>,
                  row: CurveRow,
                  done: u32,
                  observer: &mut Observer<'_>|
     -> Result<()> {
        rows.push(row);
        write_curves(rows, &kv, &curves)?;
        if observer(rows.last().expect("just pushed"), done) {
            Ok(())
        } else {
            Err(RlError::Interrupted)
        }
    };

    let row = |phase,
               epoch,
               grad_steps,
               env_steps,
               metrics,
               proto: &dyn RunPhases,
               replay: &Replay,
               epsilon|
     -> Result<CurveRow> {
        let (mean, std) = proto.evaluate(replay, spec, p.eval_episodes, eval_seed, device)?;
        let (qd, qa, qm) = proto.q_stats(replay, device);
        Ok(CurveRow {
            phase,
            epoch,
            gradient_step: grad_steps,
            env_steps,
            eval_return_mean: mean,
            eval_return_std: std,
            metrics,
            q_data_mean: qd,
            q_all_mean: qa,
            q_max_mean: qm,
            epsilon,
        })
    };

    let r0 = row(
        Phase::Offline,
        0,
        0,
        0,
        MetricSum::default().mean(),
        &proto,
        &replay,
        f64::NAN,
    )?;
    let bs = proto.offline_batch_size();
    if offline.is_some() {
        // The loaded agent is the end of an offline phase of `offline_epochs` epochs.
        let mut r = r0;
        r.epoch = p.offline_epochs;
        r.gradient_step = p.offline_epochs as u64 * p.offline_steps_per_epoch as u64;
        grad_steps = r.gradient_step;
        record(&mut rows, r, p.offline_epochs, observer)?;
        q_record(&proto, Phase::Offline, p.offline_epochs)?;
    } else {
        record(&mut rows, r0, 0, observer)?;
        q_record(&proto, Phase::Offline, 0)?;
    }
    for epoch in (1..=p.offline_epochs).filter(|_| offline.is_none()) {
        let mut sum = MetricSum::default();
        for _ in 0..p.offline_steps_per_epoch {
            let b = replay.sample(bs, &mut batch_rng, device);
            sum.add(&proto.offline_update(&b)?);
            grad_steps += 1;
        }
        let r = row(
            Phase::Offline,
            epoch,
            grad_steps,
            0,
            sum.mean(),
            &proto,
            &replay,
            f64::NAN,
        )?;
        record(&mut rows, r, epoch, observer)?;
        q_record(&proto, Phase::Offline, epoch)?;
    }
    proto.hand_over(&dir.path().join("checkpoints/offline"), run_config)?;

    // Online: from the offline agent, on the carried-over buffer.
    let mut env = spec.build()?;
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
            let step = match &chosen {
                Chosen::Discrete(a) => {
                    let step = env.step(&Value::Discrete(a + start))?;
                    let r = step.reward as f32;
                    replay.push(&obs, *a, r, &step.observation, step.terminated)?;
                    if bandit.is_some() {
                        let x = crate::env::toy_bandit::discrete_action(*a as usize);
                        action_rows.push((epoch, x, step.reward));
                    }
                    step
                }
                Chosen::Box(a) => {
                    let to_env = replay
                        .action_scale()
                        .map(|s| s.to_env(a))
                        .ok_or_else(|| RlError::Config("Box action, discrete buffer".into()))?;
                    let first = to_env.first().copied().unwrap_or(f32::NAN) as f64;
                    let step = env.step(&Value::Box(to_env))?;
                    let r = step.reward as f32;
                    replay.push_box(&obs, a, r, &step.observation, step.terminated)?;
                    if bandit.is_some() {
                        action_rows.push((epoch, first, step.reward));
                    }
                    step
                }
            };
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
        let r = row(
            Phase::Online,
            epoch,
            grad_steps,
            env_steps,
            sum.mean(),
            &proto,
            &replay,
            eps,
        )?;
        record(&mut rows, r, p.offline_epochs + epoch, observer)?;
        q_record(&proto, Phase::Online, epoch)?;
        if bandit.is_some() {
            let mut t = Table::default();
            t.push(
                "epoch",
                TableColumn::U32(action_rows.iter().map(|r| r.0).collect()),
            );
            t.push(
                "action",
                TableColumn::F64(action_rows.iter().map(|r| r.1).collect()),
            );
            t.push(
                "reward",
                TableColumn::F64(action_rows.iter().map(|r| r.2).collect()),
            );
            write_table(&t, &[], &actions_file)?;
        }
    }
    proto.save_online(&dir.path().join("checkpoints/online"), run_config)?;
    Ok(summarize(rows))
}

fn action_start_of(env: &dyn crate::env::Env) -> i64 {
    match env.action_space() {
        o2o_datasets::Space::Discrete { start, .. } => *start,
        o2o_datasets::Space::Box { .. } => 0,
    }
}

fn summarize(rows: Vec<CurveRow>) -> RunSummary {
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
