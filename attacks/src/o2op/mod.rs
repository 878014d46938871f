//! O2OP (paper, Algorithm 3 with Algorithm 2): a surrogate CQL agent trains on
//! D^t = D^p ∪ (D \ C^p) while, every `ift_every` steps, δ takes an ascent step along the
//! IFT hypergradient of F (see [`crate::ift`]) and is projected back onto the budget.
//!
//! Files: this one holds the configuration, the logs and the entry points; `delta` the
//! state of δ (its optimiser, projection and log), `run` the discrete and continuous loops,
//! `batched` K discrete runs in one batched surrogate network.

mod batched;
mod batched_continuous;
mod delta;
mod run;

pub use batched::{
    BatchedSurrogate, O2opMember, batchable, o2op_batched, o2op_batched_with_agents,
};

use o2o_datasets::Dataset;
use o2o_rl::agents::DiscreteAgent;
use o2o_rl::agents::continuous::ContinuousCql;
use o2o_rl::train::{OfflineAlgo, OfflineConfig, Preset, TrainConfig};
use serde::{Deserialize, Serialize};

use crate::adaptive::Stealth;
use crate::baselines::Perturbed;
use crate::budget::Budget;
use crate::ift::NeumannConfig;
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
        if !(self.eta > 0.0 && self.eta.is_finite() && self.beta >= 0.0 && self.beta.is_finite()) {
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
    o2op_shaped(
        ds,
        budget,
        cfg,
        &Stealth::None,
        seed,
        &mut |event, total| match event {
            O2opEvent::Ift(log) => observer(log, total),
            O2opEvent::Surrogate { .. } => true,
        },
    )
}

/// [`o2op_with_agent`] with every [`O2opEvent`] (the heartbeats too, for a progress bar
/// that moves during the warm-up and a Ctrl-C that is noticed there), and δ shaped by
/// `stealth` (adaptive O2OP, [`crate::adaptive`]; [`Stealth::None`] is plain O2OP).
pub fn o2op_shaped(
    ds: &Dataset,
    budget: &Budget,
    cfg: &O2opConfig,
    stealth: &Stealth,
    seed: u64,
    observer: &mut dyn FnMut(O2opEvent<'_>, u64) -> bool,
) -> Result<(O2opOutcome, Surrogate)> {
    shaped(ds, budget, cfg, stealth, run::Mode::Attack, seed, observer)
}

fn shaped(
    ds: &Dataset,
    budget: &Budget,
    cfg: &O2opConfig,
    stealth: &Stealth,
    mode: run::Mode,
    seed: u64,
    observer: &mut dyn FnMut(O2opEvent<'_>, u64) -> bool,
) -> Result<(O2opOutcome, Surrogate)> {
    run::start(ds, budget, cfg, seed)?;
    if !ds.meta().action_space.is_discrete() {
        let (out, agent) = run::o2op_continuous(ds, budget, cfg, stealth, mode, seed, observer)?;
        return Ok((out, Surrogate::Continuous(Box::new(agent))));
    }
    let (out, agent) = run::o2op_discrete(ds, budget, cfg, stealth, mode, seed, observer)?;
    Ok((out, Surrogate::Discrete(agent)))
}

/// The δ = 0 reference of an O2OP run: the same surrogate, configuration, seed and
/// schedule trained on the clean rewards, logging at every IFT step the F that an attack
/// run logs there (paper eq. 9: F = E_{s∼D} E_{a∼U(A)}[Q_ψ(s, a)] − β·R_CQL(Q_ψ, D^t), on
/// that step's IFT rows and draws), with no hypergradient computed. It draws the same
/// random numbers as every attack run of `seed` on `ds` (whatever its budget or
/// stealth), so it differs from one only through δ: see [`f_gain`]. The cost is one
/// surrogate training (the attack run's, less its Neumann series).
pub fn o2op_reference(
    ds: &Dataset,
    cfg: &O2opConfig,
    seed: u64,
    observer: &mut dyn FnMut(O2opEvent<'_>, u64) -> bool,
) -> Result<Vec<IftLog>> {
    // All rows as candidates, so that no IFT step is skipped; δ stays 0 (ε = 0).
    let all = Budget {
        ratio: 1.0,
        eps1: 0.0,
        eps_inf: 0.0,
    };
    let (out, _) = shaped(
        ds,
        &all,
        cfg,
        &Stealth::None,
        run::Mode::Reference,
        seed,
        observer,
    )?;
    Ok(out.history)
}

/// What δ did to the surrogate objective F (paper eq. 9, the upper level of eq. 10).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FGain {
    /// The IFT step compared: the attack run's last.
    pub step: u64,
    /// F the attacked surrogate reached there.
    pub f: f64,
    /// F the same surrogate, seed and schedule reached there on the clean rewards (δ = 0).
    pub f_clean: f64,
    /// `f − f_clean`: the attack's effect on F. F's own rise over a run (first to last
    /// IFT step) is mostly the surrogate's training, whatever δ is.
    pub gain: f64,
}

/// The gain of an attack run's F (its `history`) over the δ = 0 reference's
/// ([`o2op_reference`], same data, configuration and seed) at the attack's last IFT step;
/// `None` when the attack logged no step or the reference has none at that step.
pub fn f_gain(history: &[IftLog], reference: &[IftLog]) -> Option<FGain> {
    let last = history.last()?;
    let clean = reference.iter().find(|r| r.step == last.step)?;
    Some(FGain {
        step: last.step,
        f: last.f,
        f_clean: clean.f,
        gain: last.f - clean.f,
    })
}
