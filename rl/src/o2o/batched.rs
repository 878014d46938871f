//! Algorithm 1 for K discrete CQL, BRAC or PBRL → DoubleDQN victims at once (DESIGN.md,
//! "Batched victims"): one [`CqlBatch`], [`BracBatch`] or [`PbrlBatch`] then one
//! [`DoubleDqnBatch`] of K members (a PBRL victim's online learner keeps its M-member
//! ensemble, as the unbatched DoubleDQN does), each member with its own dataset and buffer,
//! its own seed streams (named as [`super::run`] names them), its own online environment
//! and its own evaluation, curves and checkpoints.
//!
//! A member's curve does not depend on K or on the other members: every random draw comes
//! from the member's own streams in the order its K = 1 run draws it, its network and Adam
//! state are its own rows of the batched tensors, and its evaluation and Q statistics run
//! on its own weights alone (`BatchedMlp::forward_member`). The tests check a member among
//! K = 3 against its K = 1 run, bit for bit. A batched run is not bit-identical to the
//! unbatched [`super::run`] (a `baddbmm` is not an `nn::Linear`; `agents::batched` measures
//! the drift), so the bench records which runner trained a cell.

use o2o_datasets::{Dataset, Value};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Tensor};

use super::eval::action_start_of;
use super::files::RunDir;
use super::schedule::{MetricSum, summarize};
use super::{CurveRow, Phase, RunSummary};
use crate::agents::UpdateMetrics;
use crate::agents::batched::{
    BatchedCritic, CqlBatch, DoubleDqnBatch, sample_stacked, stream_sampler,
};
use crate::agents::batched_brac::BracBatch;
use crate::agents::batched_pbrl::PbrlBatch;
use crate::env::{Env, EnvSpec};
use crate::replay::{Batch, Replay};
use crate::seed::derive;
use crate::train::{OfflineAlgo, TrainConfig};
use crate::{Result, RlError};

/// One member of a batched run: its dataset, seed and run folder.
pub struct BatchMember<'a> {
    /// The member's (defended) dataset.
    pub dataset: &'a Dataset,
    /// The run seed (as [`super::run`]'s `seed`).
    pub seed: u64,
    /// Where its curves and checkpoints go.
    pub dir: &'a RunDir,
    /// The JSON recorded beside its checkpoints and in its curves' metadata.
    pub run_config: &'a serde_json::Value,
    /// The K = 1 offline checkpoint the member starts from instead of training offline (as
    /// [`super::run_from`]'s `offline`: poison-wb × no defense fine-tunes the attacked
    /// victim itself); every member of a run starts from one, or none does.
    pub offline_from: Option<&'a std::path::Path>,
}

/// Progress after every epoch of member `k`: its row and the epochs done; `false` stops.
pub type BatchObserver<'a> = dyn FnMut(usize, &CurveRow, u32) -> bool + 'a;

/// Whether `cfg` in `spec` runs batched: discrete CQL, BRAC or PBRL → DoubleDQN, and
/// continuous CQL(H) → SAC (`batched_continuous.rs`), outside the toy bandits (whose
/// probes observe one agent).
pub fn batchable(spec: &EnvSpec, cfg: &TrainConfig) -> bool {
    if matches!(spec, EnvSpec::ToyBandit { .. }) {
        return false;
    }
    let Ok(env) = spec.build() else {
        return false;
    };
    match env.action_space() {
        o2o_datasets::Space::Discrete { .. } => matches!(
            cfg.offline.algo,
            OfflineAlgo::Cql | OfflineAlgo::Brac | OfflineAlgo::Pbrl
        ),
        _ => cfg.offline.algo == OfflineAlgo::Cql,
    }
}

/// One member's state.
struct State<'a> {
    m: &'a BatchMember<'a>,
    replay: Replay,
    rows: Vec<CurveRow>,
    kv: Vec<(String, String)>,
    batches: ChaCha8Rng,
}

/// Runs Algorithm 1 for every member of `members` in one batched network; returns their
/// summaries in order. Writes each member's `curves.parquet` after every epoch and its
/// `checkpoints/offline` and `checkpoints/online` in the K = 1 layout
/// ([`super::load_checkpoint`] reads them into a CQL, BRAC or PBRL agent).
pub fn run_batched(
    members: &[BatchMember<'_>],
    spec: &EnvSpec,
    cfg: &TrainConfig,
    observer: &mut BatchObserver<'_>,
) -> Result<Vec<RunSummary>> {
    cfg.check()?;
    if !batchable(spec, cfg) {
        return Err(RlError::Config(format!(
            "offline.algo {} in {} does not run batched (cql, and brac and pbrl for discrete actions)",
            cfg.offline.algo,
            spec.canonical_id()
        )));
    }
    tch::set_num_threads(cfg.threads);
    let device = crate::device::default_device();
    let p = &cfg.protocol;
    let mut st = members
        .iter()
        .map(|m| {
            if m.dataset.is_empty() {
                return Err(RlError::Config(
                    "the dataset has no rows to train on".into(),
                ));
            }
            Ok(State {
                m,
                replay: Replay::from_dataset(m.dataset)?,
                rows: Vec::new(),
                kv: vec![("o2o.run_config".to_string(), m.run_config.to_string())],
                batches: ChaCha8Rng::seed_from_u64(derive(m.seed, "offline/batches")),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let first = st
        .first()
        .ok_or_else(|| RlError::Config("a batched run needs members".into()))?;
    let (input, n_actions) = (first.replay.encoder().width(), first.replay.n_actions());
    if st
        .iter()
        .any(|s| s.replay.encoder().width() != input || s.replay.n_actions() != n_actions)
    {
        return Err(RlError::Config(
            "batched members must share observation and action spaces".into(),
        ));
    }
    if !first.replay.is_discrete() {
        return continuous::run(members, st, spec, cfg, observer);
    }
    let seeds: Vec<i64> = members
        .iter()
        .map(|m| derive(m.seed, "torch") as i64)
        .collect();
    let loaded = members.iter().all(|m| m.offline_from.is_some());
    if !loaded && members.iter().any(|m| m.offline_from.is_some()) {
        return Err(RlError::Config(
            "the members of a batched run must all start from offline checkpoints, or none".into(),
        ));
    }
    // FrozenLake's one-hot states: every forward runs on the 16 basis rows
    // (`BatchedCritic::with_one_hot_inputs`).
    let one_hot = first.replay.encoder().is_one_hot();
    let mut offline = match cfg.offline.algo {
        OfflineAlgo::Brac => {
            let mut brac = BracBatch::new(&cfg.offline.brac, input, n_actions, &seeds, device)?
                .with_one_hot_inputs(one_hot);
            // π_b's behaviour cloning on each member's own "offline/prepare" stream, as the
            // K = 1 run's `prepare`.
            if !loaded {
                let seeds: Vec<u64> = members.iter().map(|m| m.seed).collect();
                brac.prepare(&mut stream_sampler(
                    st.iter().map(|s| &s.replay).collect(),
                    &seeds,
                    "offline/prepare",
                    cfg.offline.brac.batch_size,
                    device,
                ))?;
            }
            Offline::Brac(Box::new(brac))
        }
        OfflineAlgo::Pbrl => Offline::Pbrl(
            PbrlBatch::new(&cfg.offline.pbrl, input, n_actions, &seeds, device)?
                .with_one_hot_inputs(one_hot),
        ),
        OfflineAlgo::Cql => Offline::Cql(
            CqlBatch::new(&cfg.offline.cql, input, n_actions, &seeds, device)?
                .with_one_hot_inputs(one_hot),
        ),
    };
    let mut grad_steps = 0u64;
    let mut done = 0u32;
    let nan = MetricSum::default().mean();
    let at = |phase, epoch, gradient_step, env_steps, done| At {
        phase,
        epoch,
        gradient_step,
        env_steps,
        done,
    };
    let nans = vec![nan; members.len()];
    let mut a0 = at(Phase::Offline, 0, 0, 0, 0);
    if loaded {
        // Each member's offline learner is its checkpoint, the end of an offline phase of
        // `offline_epochs` epochs: one evaluation row there, as the K = 1 run records it.
        for (k, m) in members.iter().enumerate() {
            if let Some(dir) = m.offline_from {
                load_member(&offline.policy(), k as i64, dir)?;
            }
        }
        done = p.offline_epochs;
        grad_steps = p.offline_epochs as u64 * p.offline_steps_per_epoch as u64;
        a0 = at(Phase::Offline, done, grad_steps, 0, done);
    }
    record(
        &mut st,
        &offline.policy(),
        spec,
        cfg,
        a0,
        &nans,
        f64::NAN,
        observer,
    )?;
    for epoch in (1..=p.offline_epochs).filter(|_| !loaded) {
        let mut sums: Vec<MetricSum> = st.iter().map(|_| MetricSum::default()).collect();
        for _ in 0..p.offline_steps_per_epoch {
            let bs = cfg.offline.batch_size();
            let b = sample_stacked(
                st.iter_mut().map(|s| (&s.replay, &mut s.batches)),
                bs,
                device,
            )?;
            add(&mut sums, &offline.update(&b)?);
            grad_steps += 1;
        }
        done = epoch;
        let ms: Vec<UpdateMetrics> = sums.iter().map(MetricSum::mean).collect();
        let a = at(Phase::Offline, epoch, grad_steps, 0, done);
        record(
            &mut st,
            &offline.policy(),
            spec,
            cfg,
            a,
            &ms,
            f64::NAN,
            observer,
        )?;
    }
    for (k, m) in members.iter().enumerate() {
        save_member(&offline.policy(), k as i64, m, "checkpoints/offline")?;
    }
    let mut ddqn = DoubleDqnBatch::from_critic(&cfg.online, offline.critic())?;
    drop(offline);

    // Online: each member from its offline agent, on its carried-over buffer.
    let mut online = Online::new(members, spec)?;
    let start = action_start_of(&*online.envs[0]);
    let mut explore: Vec<ChaCha8Rng> = members
        .iter()
        .map(|m| ChaCha8Rng::seed_from_u64(derive(m.seed, "online/explore")))
        .collect();
    let mut env_steps = 0u64;
    let mut eps = f64::NAN;
    for epoch in 1..=p.online_epochs {
        let mut sums: Vec<MetricSum> = st.iter().map(|_| MetricSum::default()).collect();
        for _ in 0..p.online_steps_per_epoch {
            // Every member's greedy action (in its ensemble mean) in one forward pass.
            let x = online.observations(&st, device)?;
            let greedy = tch::no_grad(|| ddqn.critic().q_mean(&x).argmax(-1, false));
            let greedy = Vec::<i64>::try_from(greedy.to_device(Device::Cpu).reshape([-1]))?;
            eps = cfg.online.epsilon.at(env_steps);
            for k in 0..st.len() {
                let rng = &mut explore[k];
                let a = if rng.random::<f64>() < eps {
                    rng.random_range(0..n_actions)
                } else {
                    greedy[k]
                };
                let replay = &mut st[k].replay;
                online.step(k, &Value::Discrete(a + start), |o, r, next, term| {
                    replay.push(o, a, r, next, term)
                })?;
            }
            env_steps += 1;
            for _ in 0..cfg.online.gradient_steps_per_env_step {
                let b = online.batch(&st, cfg.online.batch_size, device)?;
                add(&mut sums, &ddqn.update(&b)?);
                grad_steps += 1;
            }
        }
        let ms: Vec<UpdateMetrics> = sums.iter().map(MetricSum::mean).collect();
        let a = at(Phase::Online, epoch, grad_steps, env_steps, done + epoch);
        record(
            &mut st,
            &Acting::Critic(ddqn.critic()),
            spec,
            cfg,
            a,
            &ms,
            eps,
            observer,
        )?;
    }
    for (k, m) in members.iter().enumerate() {
        save_member(
            &Acting::Critic(ddqn.critic()),
            k as i64,
            m,
            "checkpoints/online",
        )?;
    }
    Ok(st.into_iter().map(|s| summarize(s.rows)).collect())
}

/// The offline learners of a batched run.
enum Offline {
    Cql(CqlBatch),
    Brac(Box<BracBatch>),
    Pbrl(PbrlBatch),
}

impl Offline {
    fn update(&mut self, b: &crate::replay::Batch) -> Result<Vec<UpdateMetrics>> {
        match self {
            Offline::Cql(c) => c.update(b),
            Offline::Brac(c) => c.update(b),
            Offline::Pbrl(c) => c.update(b),
        }
    }

    fn critic(&self) -> &BatchedCritic {
        match self {
            Offline::Cql(c) => c.critic(),
            Offline::Brac(c) => c.critic(),
            Offline::Pbrl(c) => c.critic(),
        }
    }

    fn policy(&self) -> Acting<'_> {
        match self {
            Offline::Cql(c) => Acting::Critic(c.critic()),
            Offline::Brac(c) => Acting::Actor(c),
            Offline::Pbrl(c) => Acting::Critic(c.critic()),
        }
    }
}

/// The members' online environments and current observations, and their online
/// mini-batch streams (named as [`super::run`] names them).
struct Online {
    envs: Vec<Box<dyn Env>>,
    obs: Vec<Value>,
    batches: Vec<ChaCha8Rng>,
}

impl Online {
    /// One environment per member, reset with its `online/env` seed.
    fn new(members: &[BatchMember<'_>], spec: &EnvSpec) -> Result<Self> {
        let mut envs: Vec<Box<dyn Env>> = members
            .iter()
            .map(|_| spec.build())
            .collect::<crate::env::Result<_>>()?;
        let batches = members
            .iter()
            .map(|m| ChaCha8Rng::seed_from_u64(derive(m.seed, "online/batches")))
            .collect();
        let obs = envs
            .iter_mut()
            .zip(members)
            .map(|(e, m)| e.reset(Some(derive(m.seed, "online/env"))))
            .collect();
        Ok(Online { envs, obs, batches })
    }

    /// Every member's observation, encoded by its own buffer: `[K, 1, in]` on `device`.
    fn observations(&self, st: &[State<'_>], device: Device) -> Result<Tensor> {
        let x = st
            .iter()
            .zip(&self.obs)
            .map(|(s, o)| s.replay.encode_values(&[o]))
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::stack(&x, 0).to_device(device))
    }

    /// Member `k`'s environment steps with `action`; `push(obs, reward, next_obs,
    /// terminated)` stores the transition in its buffer; a finished episode restarts.
    fn step(
        &mut self,
        k: usize,
        action: &Value,
        push: impl FnOnce(&Value, f32, &Value, bool) -> Result<()>,
    ) -> Result<()> {
        let step = self.envs[k].step(action)?;
        push(
            &self.obs[k],
            step.reward as f32,
            &step.observation,
            step.terminated,
        )?;
        self.obs[k] = if step.terminated || step.truncated {
            self.envs[k].reset(None)
        } else {
            step.observation
        };
        Ok(())
    }

    /// One online mini-batch of `size` rows per member, each from its own buffer and
    /// stream, stacked.
    fn batch(&mut self, st: &[State<'_>], size: usize, device: Device) -> Result<Batch> {
        sample_stacked(
            st.iter().map(|s| &s.replay).zip(self.batches.iter_mut()),
            size,
            device,
        )
    }
}

fn add(sums: &mut [MetricSum], ms: &[UpdateMetrics]) {
    sums.iter_mut().zip(ms).for_each(|(s, m)| s.add(m));
}

#[path = "batched_continuous.rs"]
mod continuous;
#[path = "batched_out.rs"]
mod out;
use out::{Acting, At, load_member, record, save_member};
pub use out::{save_brac_member, save_critic_member};

#[cfg(test)]
#[path = "batched_tests.rs"]
mod tests;
