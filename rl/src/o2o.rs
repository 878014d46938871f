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
use tch::{Device, Kind};

use crate::agents::{DiscreteAgent, DoubleDqn, UpdateMetrics, scalar_of};
use crate::env::EnvSpec;
use crate::replay::Replay;
use crate::seed::derive;
use crate::train::TrainConfig;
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
    let mut envs = (0..episodes)
        .map(|_| spec.build())
        .collect::<Result<Vec<_>>>()?;
    let start = action_start(spec)?;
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
        let acts: Vec<i64> =
            Vec::<i64>::try_from(agent.greedy(&x).to_device(Device::Cpu)).map_err(RlError::from)?;
        let mut still = Vec::with_capacity(active.len());
        for (&i, a) in active.iter().zip(acts) {
            let step = envs[i].step(&Value::Discrete(a + start))?;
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
    Ok(match spec.build()?.action_space() {
        o2o_datasets::Space::Discrete { start, .. } => *start,
        o2o_datasets::Space::Box { .. } => 0,
    })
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
    std::fs::create_dir_all(dir).map_err(|e| RlError::Output {
        path: dir.to_path_buf(),
        message: e.to_string(),
    })?;
    for (name, vs) in agent.stores() {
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
    for (name, vs) in agent.stores_mut() {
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
    let mut replay = Replay::from_dataset(dataset)?;
    let (input, n_actions) = (replay.encoder().width(), replay.n_actions());
    let mut agent = cfg.offline.build(input, n_actions, device)?;
    if let Some(ckpt) = offline {
        load_checkpoint(agent.as_mut(), ckpt)?;
    }
    let mut batch_rng = ChaCha8Rng::seed_from_u64(derive(seed, "offline/batches"));
    if offline.is_none() {
        agent.prepare(
            &replay,
            &mut ChaCha8Rng::seed_from_u64(derive(seed, "offline/prepare")),
        )?;
    }
    let eval_seed = derive(seed, "eval");
    let p = &cfg.protocol;
    let kv = vec![("o2o.run_config".to_string(), run_config.to_string())];
    let curves = dir.path().join("curves.parquet");
    let mut rows: Vec<CurveRow> = Vec::new();
    let mut grad_steps = 0u64;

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
               agent: &dyn DiscreteAgent,
               replay: &Replay,
               epsilon|
     -> Result<CurveRow> {
        let (mean, std) = evaluate(agent, replay, spec, p.eval_episodes, eval_seed, device)?;
        let (qd, qa, qm) = q_stats(agent, replay, device);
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
        agent.as_ref(),
        &replay,
        f64::NAN,
    )?;
    let bs = cfg.offline.batch_size();
    if offline.is_some() {
        // The loaded agent is the end of an offline phase of `offline_epochs` epochs.
        let mut r = r0;
        r.epoch = p.offline_epochs;
        r.gradient_step = p.offline_epochs as u64 * p.offline_steps_per_epoch as u64;
        grad_steps = r.gradient_step;
        record(&mut rows, r, p.offline_epochs, observer)?;
    } else {
        record(&mut rows, r0, 0, observer)?;
    }
    for epoch in (1..=p.offline_epochs).filter(|_| offline.is_none()) {
        let mut sum = MetricSum::default();
        for _ in 0..p.offline_steps_per_epoch {
            let b = replay.sample(bs, &mut batch_rng, device);
            sum.add(&agent.update(&b)?);
            grad_steps += 1;
        }
        let r = row(
            Phase::Offline,
            epoch,
            grad_steps,
            0,
            sum.mean(),
            agent.as_ref(),
            &replay,
            f64::NAN,
        )?;
        record(&mut rows, r, epoch, observer)?;
    }
    save_checkpoint(
        agent.as_ref(),
        &dir.path().join("checkpoints/offline"),
        run_config,
    )?;

    // Online: DoubleDQN from the offline critic, on the carried-over buffer.
    let mut online = DoubleDqn::from_offline(&cfg.online, agent.as_ref())?;
    let mut env = spec.build()?;
    let start = action_start(spec)?;
    let mut explore = ChaCha8Rng::seed_from_u64(derive(seed, "online/explore"));
    let mut online_batches = ChaCha8Rng::seed_from_u64(derive(seed, "online/batches"));
    let mut obs = env.reset(Some(derive(seed, "online/env")));
    let mut env_steps = 0u64;
    let mut eps = f64::NAN;
    for epoch in 1..=p.online_epochs {
        let mut sum = MetricSum::default();
        for _ in 0..p.online_steps_per_epoch {
            eps = cfg.online.epsilon.at(env_steps);
            let a = if explore.random::<f64>() < eps {
                explore.random_range(0..n_actions)
            } else {
                let x = replay.encode_values(&[&obs])?.to_device(device);
                online.greedy(&x).int64_value(&[0])
            };
            let step = env.step(&Value::Discrete(a + start))?;
            replay.push(
                &obs,
                a,
                step.reward as f32,
                &step.observation,
                step.terminated,
            )?;
            env_steps += 1;
            obs = if step.terminated || step.truncated {
                env.reset(None)
            } else {
                step.observation
            };
            for _ in 0..cfg.online.gradient_steps_per_env_step {
                let b = replay.sample(cfg.online.batch_size, &mut online_batches, device);
                sum.add(&online.update(&b)?);
                grad_steps += 1;
            }
        }
        let r = row(
            Phase::Online,
            epoch,
            grad_steps,
            env_steps,
            sum.mean(),
            &online,
            &replay,
            eps,
        )?;
        record(&mut rows, r, p.offline_epochs + epoch, observer)?;
    }
    save_checkpoint(&online, &dir.path().join("checkpoints/online"), run_config)?;
    Ok(summarize(rows))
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
