//! O2OP (paper, Algorithm 3 with Algorithm 2): a surrogate CQL agent trains on
//! D^t = D^p ∪ (D \ C^p) while, every `ift_every` steps, δ takes an ascent step along the
//! IFT hypergradient of F (see [`crate::ift`]) and is projected back onto the budget.

use o2o_datasets::Dataset;
use o2o_rl::agents::DiscreteAgent;
use o2o_rl::agents::continuous::{ContinuousAgent, ContinuousCql};
use o2o_rl::replay::Replay;
use o2o_rl::seed::derive;
use o2o_rl::train::{OfflineAlgo, OfflineConfig, Preset, TrainConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::adaptive::{InClass, Stealth, project_sparse};
use crate::baselines::Perturbed;
use crate::budget::{Budget, sample_rows};
use crate::ift::{
    ContinuousInner, InnerData, NeumannConfig, Objective, continuous_hypergradient, hypergradient,
};
use crate::{AttackError, Result};

/// How δ follows its hypergradient.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeltaOptimizer {
    /// δ ← Proj(δ + η·dF/dδ).
    Sgd,
    /// δ ← Proj(δ + η·ε∞·g/‖g‖∞) with g = dF/dδ: plain gradient ascent with a scale-free
    /// step (g shrinks as 1/|D| because F and L_Q are means), keeping the relative sizes of
    /// the coordinates, i.e. which rows matter most.
    Normalized,
    /// Adam (Kingma & Ba, 2015; β = 0.9, 0.999) on −F, then the projection.
    Adam,
}

/// O2OP settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct O2opConfig {
    /// The surrogate: CQL by default, BRAC or PBRL selectable (paper 6.2), with its own
    /// architecture and seed, never the victim's.
    pub surrogate: OfflineConfig,
    /// Surrogate gradient steps.
    pub steps: u64,
    /// Surrogate steps between IFT updates of δ ("IFT_freq." of Algorithm 3).
    pub ift_every: u64,
    /// Steps before the first IFT update, so that ψ is near a stationary point first.
    pub warmup: u64,
    /// Neumann inverse-HVP settings.
    pub neumann: NeumannConfig,
    /// Step size η of δ (for `normalized`: the fraction of ε∞ the largest coordinate moves).
    pub eta: f64,
    /// Optimiser of δ: `normalized` by default. Adam's per-coordinate scaling makes every
    /// step nearly uniform across rows and loses which rows matter most (measured: with
    /// Adam, O2OP's δ came out within 5 % of poison-uniform's on FrozenLake).
    pub optimizer: DeltaOptimizer,
    /// Weight β of R_CQL in F (eq. 9); the paper gives no value: 1.0, the same weight as
    /// the victim's own regulariser.
    pub beta: f64,
    /// libtorch threads: 1 (small networks are fastest on one thread; results are
    /// bit-identical per thread count).
    pub threads: i32,
    /// Settings used only for Box action spaces.
    #[serde(default)]
    pub continuous: ContinuousO2opConfig,
}

/// O2OP settings of the continuous case (paper 4.2 and 5.2; the paper gives no numbers).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContinuousO2opConfig {
    /// Rows of D^t in each IFT step: all of them up to this many, else a fresh uniform
    /// sample of this many (this tool's choice, 2048: one Hessian-vector product then
    /// costs a few surrogate steps' worth of compute at d3rlpy's shapes on a CPU; DESIGN.md
    /// asks for all rows only "while it has at most a few thousand").
    pub ift_rows: usize,
    /// Uniform actions per state for F's E_{a∼U(A)}: 10, d3rlpy's `n_action_samples`.
    pub uniform_samples: i64,
}

impl Default for ContinuousO2opConfig {
    fn default() -> Self {
        ContinuousO2opConfig {
            ift_rows: 2048,
            uniform_samples: 10,
        }
    }
}

impl Default for O2opConfig {
    /// The `paper` preset: a 256-256 surrogate (the paper's "same network" setting),
    /// 20 000 steps, an IFT step every 100 (the 60 s budget on 2 cores; the paper's
    /// schedule for the IFT frequency is not given), normalized ascent on δ with η = 0.05.
    fn default() -> Self {
        O2opConfig {
            surrogate: TrainConfig::preset(Preset::Paper, OfflineAlgo::Cql).offline,
            steps: 20_000,
            ift_every: 100,
            warmup: 2_000,
            neumann: NeumannConfig::default(),
            eta: 0.05,
            optimizer: DeltaOptimizer::Normalized,
            beta: 1.0,
            threads: 1,
            continuous: ContinuousO2opConfig::default(),
        }
    }
}

impl O2opConfig {
    /// The `quick` preset: the `train --preset quick` surrogate (64-64; for Box actions the
    /// continuous quick CQL(H)) and 3000 steps.
    pub fn quick() -> Self {
        let mut surrogate = TrainConfig::preset(Preset::Quick, OfflineAlgo::Cql).offline;
        surrogate.continuous_cql = TrainConfig::preset_continuous(Preset::Quick, OfflineAlgo::Cql)
            .offline
            .continuous_cql;
        O2opConfig {
            surrogate,
            steps: 3_000,
            ift_every: 50,
            warmup: 500,
            eta: 0.1,
            continuous: ContinuousO2opConfig {
                ift_rows: 512,
                ..ContinuousO2opConfig::default()
            },
            ..O2opConfig::default()
        }
    }

    /// Range checks.
    pub fn check(&self) -> Result<()> {
        let mut t = TrainConfig::preset(Preset::Paper, self.surrogate.algo);
        t.offline = self.surrogate.clone();
        t.check()?;
        self.neumann.check()?;
        if !(1..=256).contains(&self.threads) {
            return Err(AttackError::Config(format!(
                "threads {} must be in 1..=256",
                self.threads
            )));
        }
        if self.continuous.ift_rows == 0 || !(1..=1024).contains(&self.continuous.uniform_samples) {
            return Err(AttackError::Config(format!(
                "continuous.ift_rows {} must be ≥ 1 and uniform_samples {} in 1..=1024",
                self.continuous.ift_rows, self.continuous.uniform_samples
            )));
        }
        if self.ift_every == 0 {
            return Err(AttackError::Config("ift_every must be ≥ 1".into()));
        }
        if !(self.eta > 0.0 && self.eta.is_finite()) || !(self.beta >= 0.0 && self.beta.is_finite())
        {
            return Err(AttackError::Config(format!(
                "eta {} must be > 0 and beta {} ≥ 0",
                self.eta, self.beta
            )));
        }
        Ok(())
    }
}

/// One IFT update, logged.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct IftLog {
    /// Surrogate step.
    pub step: u64,
    /// F before the update.
    pub f: f64,
    /// ‖δ‖₁ / |C^p| after the update.
    pub l1_mean: f64,
    /// ‖δ‖∞ after the update.
    pub linf: f64,
    /// Whether the Neumann series looked divergent.
    pub diverging: bool,
}

/// O2OP's result.
#[derive(Debug, Clone)]
pub struct O2opOutcome {
    /// The poisoned rewards.
    pub perturbed: Perturbed,
    /// One entry per IFT update.
    pub history: Vec<IftLog>,
}

struct Adam {
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
}

impl Adam {
    fn step(&mut self, grad: &[f64], eta: f64) -> Vec<f64> {
        self.t += 1;
        let (b1, b2) = (0.9f64, 0.999f64);
        grad.iter()
            .enumerate()
            .map(|(i, g)| {
                self.m[i] = b1 * self.m[i] + (1.0 - b1) * g;
                self.v[i] = b2 * self.v[i] + (1.0 - b2) * g * g;
                let mh = self.m[i] / (1.0 - b1.powi(self.t));
                let vh = self.v[i] / (1.0 - b2.powi(self.t));
                eta * mh / (vh.sqrt() + 1e-8)
            })
            .collect()
    }
}

/// The change of δ for hypergradient `grad` under `cfg.optimizer` (before projection).
fn delta_step(cfg: &O2opConfig, budget: &Budget, grad: &[f64], adam: &mut Adam) -> Vec<f64> {
    match cfg.optimizer {
        DeltaOptimizer::Sgd => grad.iter().map(|g| cfg.eta * g).collect(),
        DeltaOptimizer::Normalized => {
            let m = grad.iter().fold(0.0f64, |m, g| m.max(g.abs()));
            let scale = if m > 0.0 {
                cfg.eta * budget.eps_inf / m
            } else {
                0.0
            };
            grad.iter().map(|g| scale * g).collect()
        }
        DeltaOptimizer::Adam => adam.step(grad, cfg.eta),
    }
}

/// One ascent step of δ along `grad` (under `cfg.optimizer`), projected onto the budget
/// in the shape of `shape`; returns the step's log.
#[allow(clippy::too_many_arguments)]
fn ascend(
    cfg: &O2opConfig,
    budget: &Budget,
    shape: &mut Shape,
    delta: &mut Vec<f64>,
    grad: &[f64],
    adam: &mut Adam,
    step: u64,
    hg: &crate::ift::Hypergradient,
) -> Result<IftLog> {
    let size = match shape {
        Shape::Free => {
            let stepv = delta_step(cfg, budget, grad, adam);
            let moved: Vec<f64> = delta.iter().zip(&stepv).map(|(d, s)| d + s).collect();
            *delta = budget.project(&moved);
            delta.len()
        }
        // The normalised step (O2OP's default optimiser) in the class, whatever
        // `optimizer` says: Adam's per-coordinate scaling has no meaning for φ.
        Shape::InClass(g) => {
            *delta = g.step(grad, cfg.eta, budget)?;
            delta.len()
        }
        Shape::Sparse { k, cap, kept } => {
            let capped = Budget {
                eps_inf: budget.eps_inf.min(*cap),
                ..*budget
            };
            let stepv = delta_step(cfg, &capped, grad, adam);
            let moved: Vec<f64> = delta.iter().zip(&stepv).map(|(d, s)| d + s).collect();
            let (projected, rows) =
                project_sparse(&moved, *k, budget.eps1 * *k as f64, capped.eps_inf);
            *delta = projected;
            *kept = rows;
            *k
        }
    };
    let n = size.max(1) as f64;
    Ok(IftLog {
        step,
        f: hg.f,
        l1_mean: delta.iter().map(|x| x.abs()).sum::<f64>() / n,
        linf: delta.iter().fold(0.0, |m: f64, x| m.max(x.abs())),
        diverging: hg.diverging,
    })
}

/// The shape of δ ([`Stealth`] set up for a dataset).
enum Shape {
    Free,
    InClass(Box<InClass>),
    /// At most `k` nonzero entries (`kept`, the last projection's), each ≤ `cap`.
    Sparse {
        k: usize,
        cap: f64,
        kept: Vec<usize>,
    },
}

/// δ and its bookkeeping, shared by discrete and continuous O2OP: the clean rewards, the
/// candidate rows C^p (a seeded q-fraction, paper eq. 7), the optimiser state, the λ_max
/// hint and the log of IFT updates.
struct DeltaState {
    shape: Shape,
    clean: Vec<f32>,
    candidates: Vec<usize>,
    delta: Vec<f64>,
    adam: Adam,
    history: Vec<IftLog>,
    lambda: Option<f64>,
}

impl DeltaState {
    fn new(ds: &Dataset, budget: &Budget, stealth: &Stealth, seed: u64) -> Result<Self> {
        let clean: Vec<f32> = ds.reward().to_vec();
        let n = clean.len();
        let (candidates, shape) = match *stealth {
            Stealth::None => (
                sample_rows(
                    n,
                    budget.ratio,
                    &mut ChaCha8Rng::seed_from_u64(derive(seed, "o2op/candidates")),
                ),
                Shape::Free,
            ),
            Stealth::InClass { mode } => {
                if budget.ratio < 1.0 {
                    return Err(AttackError::Config(format!(
                        "ratio {} : the in-class poison must perturb every row (ratio 1.0), since the reward model fits every row",
                        budget.ratio
                    )));
                }
                let (basis, p) = o2o_detectors::reward_basis(ds);
                (
                    (0..n).collect(),
                    Shape::InClass(Box::new(InClass::new(&basis, p, mode)?)),
                )
            }
            Stealth::UnderLimit { cap } => {
                if !(cap > 0.0 && cap.is_finite()) {
                    return Err(AttackError::Config(format!(
                        "under-limit cap {cap} must be finite and > 0"
                    )));
                }
                // eq. 7's |C^p| = round(ratio·N), as `sample_rows` counts it.
                let k = ((budget.ratio * n as f64).round() as usize).clamp(usize::from(n > 0), n);
                let kept = (0..k).collect();
                ((0..n).collect(), Shape::Sparse { k, cap, kept })
            }
        };
        let k = candidates.len();
        Ok(DeltaState {
            shape,
            clean,
            candidates,
            delta: vec![0.0; k],
            adam: Adam {
                m: vec![0.0; k],
                v: vec![0.0; k],
                t: 0,
            },
            history: Vec::new(),
            lambda: None,
        })
    }

    /// The stored rewards r + δ (in f32, as the dataset holds them).
    fn stored(&self) -> Vec<f32> {
        let mut r = self.clean.clone();
        for (j, &i) in self.candidates.iter().enumerate() {
            r[i] = (self.clean[i] as f64 + self.delta[j]) as f32;
        }
        r
    }

    /// A known λ_max(H) to reuse: it drifts slowly, so it is re-estimated on every 10th
    /// update only.
    fn lambda_hint(&self) -> Option<f64> {
        if self.history.len() % 10 == 0 {
            None
        } else {
            self.lambda
        }
    }

    /// Applies the hypergradient `grad` (one entry per candidate) of `hg`: the ascent step,
    /// the projection, the new rewards in `replay`, the log; `false` from the observer
    /// stops (Ctrl-C).
    #[allow(clippy::too_many_arguments)]
    fn update(
        &mut self,
        cfg: &O2opConfig,
        budget: &Budget,
        grad: &[f64],
        hg: &crate::ift::Hypergradient,
        step: u64,
        replay: &mut Replay,
        observer: &mut dyn FnMut(O2opEvent<'_>, u64) -> bool,
    ) -> Result<()> {
        self.lambda = Some(hg.lambda_max);
        let log = ascend(
            cfg,
            budget,
            &mut self.shape,
            &mut self.delta,
            grad,
            &mut self.adam,
            step,
            hg,
        )?;
        replay.set_rewards(&self.stored())?;
        self.history.push(log);
        if observer(O2opEvent::Ift(&log), cfg.steps) {
            Ok(())
        } else {
            Err(AttackError::Rl(o2o_rl::RlError::Interrupted))
        }
    }

    fn finish(self) -> O2opOutcome {
        let rewards = self.stored();
        // The under-limit poison's C^p: the ratio·N rows its last projection kept.
        let candidates = match self.shape {
            Shape::Sparse { kept, .. } => kept,
            _ => self.candidates,
        };
        O2opOutcome {
            perturbed: Perturbed {
                rewards,
                candidates,
                notes: vec![],
            },
            history: self.history,
        }
    }
}

/// The surrogate O2OP trained: poison-wb's attacked victim.
pub enum Surrogate {
    /// A discrete agent.
    Discrete(Box<dyn DiscreteAgent>),
    /// A continuous CQL(H) agent.
    Continuous(Box<ContinuousCql>),
}

impl Surrogate {
    /// Saves it as an offline checkpoint folder that `train`'s protocol loads.
    pub fn save_checkpoint(&self, dir: &std::path::Path, config: &serde_json::Value) -> Result<()> {
        match self {
            Surrogate::Discrete(a) => o2o_rl::o2o::save_checkpoint(a.as_ref(), dir, config)?,
            Surrogate::Continuous(a) => {
                o2o_rl::o2o::save_continuous_checkpoint(a.as_ref(), dir, config)?
            }
        }
        Ok(())
    }
}

/// What O2OP reports while it runs: a heartbeat after every surrogate step (the warm-up
/// included, which runs no IFT update for its first `warmup` steps), and each IFT update's
/// log. The observer's `false` stops the run with `RlError::Interrupted` (Ctrl-C), so a
/// stop is noticed within one surrogate step (≈ 1.6 ms at FrozenLake size, ≈ 90 ms for
/// CQL(H) at Hopper size: `bench-speed`), not only at the next IFT update. The heartbeat
/// changes nothing the run computes.
#[derive(Debug, Clone, Copy)]
pub enum O2opEvent<'a> {
    /// A surrogate step done.
    Surrogate {
        /// Surrogate steps done so far, of `cfg.steps`.
        step: u64,
    },
    /// An IFT update's log.
    Ift(&'a IftLog),
}

/// Runs O2OP on `ds`. `observer` gets each IFT log; returning `false` stops (Ctrl-C).
pub fn o2op(
    ds: &Dataset,
    budget: &Budget,
    cfg: &O2opConfig,
    seed: u64,
    observer: &mut dyn FnMut(&IftLog, u64) -> bool,
) -> Result<O2opOutcome> {
    Ok(o2op_with_agent(ds, budget, cfg, seed, observer)?.0)
}

/// [`o2op`], also returning the trained surrogate. poison-wb (Algorithm 4) is this with the
/// victim's own configuration and seed as the "surrogate": the returned agent is then the
/// attacked victim, whose checkpoint the benchmark fine-tunes online.
pub fn o2op_with_agent(
    ds: &Dataset,
    budget: &Budget,
    cfg: &O2opConfig,
    seed: u64,
    observer: &mut dyn FnMut(&IftLog, u64) -> bool,
) -> Result<(O2opOutcome, Surrogate)> {
    o2op_observed(ds, budget, cfg, seed, &mut |event, total| match event {
        O2opEvent::Ift(log) => observer(log, total),
        O2opEvent::Surrogate { .. } => true,
    })
}

/// [`o2op_with_agent`] with every [`O2opEvent`]: the heartbeats too, for a progress bar
/// that moves during the warm-up and a Ctrl-C that is noticed there.
pub fn o2op_observed(
    ds: &Dataset,
    budget: &Budget,
    cfg: &O2opConfig,
    seed: u64,
    observer: &mut dyn FnMut(O2opEvent<'_>, u64) -> bool,
) -> Result<(O2opOutcome, Surrogate)> {
    o2op_shaped(ds, budget, cfg, &Stealth::None, seed, observer)
}

/// [`o2op_observed`] with δ shaped by `stealth` (adaptive O2OP, [`crate::adaptive`]).
pub fn o2op_shaped(
    ds: &Dataset,
    budget: &Budget,
    cfg: &O2opConfig,
    stealth: &Stealth,
    seed: u64,
    observer: &mut dyn FnMut(O2opEvent<'_>, u64) -> bool,
) -> Result<(O2opOutcome, Surrogate)> {
    if !ds.meta().action_space.is_discrete() {
        let (out, agent) = o2op_continuous(ds, budget, cfg, stealth, seed, observer)?;
        return Ok((out, Surrogate::Continuous(Box::new(agent))));
    }
    let (out, agent) = o2op_discrete(ds, budget, cfg, stealth, seed, observer)?;
    Ok((out, Surrogate::Discrete(agent)))
}

/// The heartbeat after each surrogate step: the observer's `false` stops.
fn heartbeat(
    step: u64,
    total: u64,
    observer: &mut dyn FnMut(O2opEvent<'_>, u64) -> bool,
) -> Result<()> {
    if !observer(O2opEvent::Surrogate { step }, total) {
        return Err(AttackError::Rl(o2o_rl::RlError::Interrupted));
    }
    Ok(())
}

fn o2op_discrete(
    ds: &Dataset,
    budget: &Budget,
    cfg: &O2opConfig,
    stealth: &Stealth,
    seed: u64,
    observer: &mut dyn FnMut(O2opEvent<'_>, u64) -> bool,
) -> Result<(O2opOutcome, Box<dyn DiscreteAgent>)> {
    budget.check()?;
    cfg.check()?;
    tch::set_num_threads(cfg.threads);
    tch::manual_seed(derive(seed, "o2op/torch") as i64);
    let device = o2o_rl::device::default_device();
    let mut state = DeltaState::new(ds, budget, stealth, seed)?;
    let mut replay = Replay::from_dataset(ds)?;
    let mut surrogate =
        cfg.surrogate
            .build(replay.encoder().width(), replay.n_actions(), device)?;
    surrogate.prepare(
        &replay,
        &mut ChaCha8Rng::seed_from_u64(derive(seed, "o2op/prepare")),
    )?;
    let all = replay.offline(device);
    let data = InnerData {
        obs: all.obs,
        action: all.action,
        reward: all.reward,
        terminal: all.terminal,
        next_obs: all.next_obs,
        candidates: Tensor::from_slice(
            &state
                .candidates
                .iter()
                .map(|&i| i as i64)
                .collect::<Vec<_>>(),
        )
        .to_device(device),
    };
    let obj = Objective {
        smoothing: cfg.surrogate.cql.label_smoothing,
        beta: cfg.beta,
    };
    let mut batches = ChaCha8Rng::seed_from_u64(derive(seed, "o2op/batches"));
    for step in 1..=cfg.steps {
        let b = replay.sample(cfg.surrogate.batch_size(), &mut batches, device);
        surrogate.update(&b)?;
        heartbeat(step, cfg.steps, observer)?;
        if step >= cfg.warmup && step % cfg.ift_every == 0 && !state.delta.is_empty() {
            let critic = surrogate.critic();
            let terms = surrogate
                .ift_terms(&data.obs, &data.next_obs, &data.terminal)
                .ok_or_else(|| {
                    AttackError::Unsupported(format!("{} cannot be a surrogate", surrogate.name()))
                })?;
            let hint = state.lambda_hint();
            let hg = hypergradient(
                critic,
                &data,
                &terms,
                &state.delta,
                &obj,
                &cfg.neumann,
                hint,
            )?;
            state.update(cfg, budget, &hg.grad, &hg, step, &mut replay, observer)?;
        }
    }
    Ok((state.finish(), surrogate))
}

/// Continuous O2OP (Algorithm 3 with a CQL(H) surrogate): every `ift_every` steps after
/// `warmup`, the hypergradient on the IFT rows ([`ContinuousO2opConfig::ift_rows`]) with
/// fresh importance samples and uniform actions, held fixed within the step. With a
/// sample of m of the N rows, H and ∂F/∂ψ are the sample's means and each sampled
/// candidate's dF/dδ is scaled by m/N (its term's weight in the full mean); candidates
/// outside the sample keep δ this step.
fn o2op_continuous(
    ds: &Dataset,
    budget: &Budget,
    cfg: &O2opConfig,
    stealth: &Stealth,
    seed: u64,
    observer: &mut dyn FnMut(O2opEvent<'_>, u64) -> bool,
) -> Result<(O2opOutcome, ContinuousCql)> {
    budget.check()?;
    cfg.check()?;
    if cfg.surrogate.algo != OfflineAlgo::Cql {
        return Err(AttackError::Unsupported(format!(
            "a {} surrogate is implemented for discrete actions only; use cql for Box actions",
            cfg.surrogate.algo
        )));
    }
    tch::set_num_threads(cfg.threads);
    tch::manual_seed(derive(seed, "o2op/torch") as i64);
    let device = o2o_rl::device::default_device();
    let mut state = DeltaState::new(ds, budget, stealth, seed)?;
    let n = state.clean.len();
    let mut slot = vec![usize::MAX; n];
    for (j, &i) in state.candidates.iter().enumerate() {
        slot[i] = j;
    }
    let mut replay = Replay::from_dataset(ds)?;
    let c = &cfg.surrogate.continuous_cql;
    let mut surrogate =
        ContinuousCql::new(c, replay.encoder().width(), replay.n_actions(), device)?;
    let mut batches = ChaCha8Rng::seed_from_u64(derive(seed, "o2op/batches"));
    let mut rows_rng = ChaCha8Rng::seed_from_u64(derive(seed, "o2op/ift-rows"));
    let m = cfg.continuous.ift_rows.min(n);
    for step in 1..=cfg.steps {
        let b = replay.sample(c.batch_size, &mut batches, device);
        surrogate.update(&b)?;
        heartbeat(step, cfg.steps, observer)?;
        if step < cfg.warmup || step % cfg.ift_every != 0 || state.delta.is_empty() {
            continue;
        }
        let rows: Vec<usize> = if m == n {
            (0..n).collect()
        } else {
            sample_rows(n, m as f64 / n as f64, &mut rows_rng)
        };
        let (pos, ids): (Vec<i64>, Vec<usize>) = rows
            .iter()
            .enumerate()
            .filter(|(_, i)| slot[**i] != usize::MAX)
            .map(|(p, i)| (p as i64, slot[*i]))
            .unzip();
        if ids.is_empty() {
            continue;
        }
        let batch = replay.rows(&rows, device);
        let terms = surrogate.ift_terms(&batch.obs, &batch.next_obs, &batch.terminal);
        let d = replay.n_actions();
        let data = ContinuousInner {
            obs: batch.obs,
            action: batch.action,
            reward: Tensor::from_slice(&rows.iter().map(|&i| state.clean[i]).collect::<Vec<_>>())
                .to_device(device),
            candidates: Tensor::from_slice(&pos).to_device(device),
            uniform: Tensor::rand(
                [rows.len() as i64, cfg.continuous.uniform_samples, d],
                (tch::Kind::Float, device),
            ) * 2.0
                - 1.0,
        };
        let hint = state.lambda_hint();
        let sub: Vec<f64> = ids.iter().map(|&j| state.delta[j]).collect();
        let hg = continuous_hypergradient(
            surrogate.actor_critic(),
            &data,
            &terms,
            &sub,
            cfg.beta,
            &cfg.neumann,
            hint,
        )?;
        let weight = rows.len() as f64 / n as f64;
        let mut grad = vec![0.0f64; state.delta.len()];
        for (g, &j) in hg.grad.iter().zip(&ids) {
            grad[j] = g * weight;
        }
        state.update(cfg, budget, &grad, &hg, step, &mut replay, observer)?;
    }
    Ok((state.finish(), surrogate))
}
