//! Batched discrete O2OP (issue 15): the O2OP runs of K members (paper, Algorithm 3 with
//! a discrete CQL surrogate, eq. 4, or the BRAC and PBRL surrogates of section 6.2, eq.
//! 11–14) in one batched network ([`CqlBatch`], [`BracBatch`], [`PbrlBatch`]: one
//! `baddbmm` per layer, one fused Adam), as the batched victims train
//! (`o2o_rl::o2o::run_batched`).
//!
//! Each member keeps what its own run has: its dataset, budget, stealth and seed; its
//! surrogate's initialisation (`derive(seed, "o2op/torch")`), its candidate rows
//! (`"o2op/candidates"`), its mini-batch stream (`"o2op/batches"`), its δ with its own
//! optimiser state and projection ([`DeltaState`]) and its own λ_max hint. At an IFT step
//! one batched hypergradient ([`crate::ift_batched`]) serves all K: the Hessian of
//! Σ_k L_k is block-diagonal, so each member's Neumann series runs on its own block with
//! its own α_k.
//!
//! **Reproducibility.** A member's δ and log are bit-identical whether it runs alone
//! (K = 1) or among K (tests/o2op_batched.rs). They are not bit-identical to the
//! unbatched [`super::o2op`]: the batched surrogate steps the fused Adam of
//! `o2o_rl::agents::batched` (not libtorch's) and its layers' gradients round differently
//! (`rl/src/agents/batched_tests.rs`); the same test measures that drift.
//!
//! A BRAC surrogate first clones its behaviour policy on each member's own
//! `"o2op/prepare"` stream, as the K = 1 run's `prepare`; a PBRL surrogate's member is its
//! ensemble of M networks (rows k·M … of the batched critic), and the hypergradient runs
//! on each member's whole ensemble ([`crate::ift_batched`]).
//!
//! poison-wb (Algorithm 4) batches the same way: its "surrogate" is the victim's own
//! learner (CQL, BRAC or PBRL) with the victim's schedule, and [`o2op_batched_with_agents`] hands back the trained
//! batch, whose member k ([`BatchedSurrogate::save_checkpoint`]) is member k's attacked
//! victim in the layout [`super::Surrogate::save_checkpoint`] writes.
//!
//! Box actions (a CQL(H) surrogate) run the same way in [`super::batched_continuous`];
//! the δ = 0 reference runs unbatched.

use o2o_datasets::Dataset;
use o2o_rl::agents::IftTerms;
use o2o_rl::agents::batched::{BatchedCritic, CqlBatch, sample_stacked, stack, stream_sampler};
use o2o_rl::agents::batched_brac::BracBatch;
use o2o_rl::agents::batched_pbrl::PbrlBatch;
use o2o_rl::replay::{Batch, Replay};
use o2o_rl::seed::derive;
use o2o_rl::train::OfflineAlgo;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::batched_continuous::ContinuousBatch;
use super::delta::DeltaState;
use super::{O2opConfig, O2opEvent, O2opOutcome};
use crate::adaptive::Stealth;
use crate::budget::Budget;
use crate::ift::Objective;
use crate::ift_batched::{BatchedInner, batched_hypergradient};
use crate::{AttackError, Result};

/// One member of a batched O2OP run: what [`super::o2op_shaped`] takes for one run.
pub struct O2opMember<'a> {
    /// The clean dataset D (every member the same number of rows and the same spaces).
    pub dataset: &'a Dataset,
    /// The budget.
    pub budget: Budget,
    /// The shape of δ ([`Stealth::None`]: plain O2OP).
    pub stealth: Stealth,
    /// The attack's seed.
    pub seed: u64,
}

/// Whether O2OP with `cfg` on `ds` runs batched: discrete actions (any discrete
/// surrogate: CQL, BRAC or PBRL), or Box actions with a CQL surrogate (CQL(H), the only
/// continuous surrogate).
pub fn batchable(ds: &Dataset, cfg: &O2opConfig) -> bool {
    ds.meta().action_space.is_discrete() || cfg.surrogate.algo == OfflineAlgo::Cql
}

/// K batched surrogates of one offline algorithm.
enum Learners {
    Cql(CqlBatch),
    Brac(Box<BracBatch>),
    Pbrl(PbrlBatch),
}

impl Learners {
    /// One surrogate per torch seed, as the K = 1 run's `cfg.surrogate.build` after
    /// `tch::manual_seed(seed)`.
    fn new(
        cfg: &O2opConfig,
        input: i64,
        n_actions: i64,
        seeds: &[i64],
        one_hot: bool,
    ) -> Result<Self> {
        let device = o2o_rl::device::default_device();
        let s = &cfg.surrogate;
        Ok(match s.algo {
            OfflineAlgo::Cql => Learners::Cql(
                CqlBatch::new(&s.cql, input, n_actions, seeds, device)?
                    .with_one_hot_inputs(one_hot),
            ),
            OfflineAlgo::Brac => Learners::Brac(Box::new(
                BracBatch::new(&s.brac, input, n_actions, seeds, device)?
                    .with_one_hot_inputs(one_hot),
            )),
            OfflineAlgo::Pbrl => Learners::Pbrl(
                PbrlBatch::new(&s.pbrl, input, n_actions, seeds, device)?
                    .with_one_hot_inputs(one_hot),
            ),
        })
    }

    /// BRAC's behaviour cloning (the K = 1 surrogate's `prepare`; nothing for the others).
    fn prepare(&mut self, sample: &mut dyn FnMut() -> o2o_rl::Result<Batch>) -> Result<()> {
        if let Learners::Brac(b) = self {
            b.prepare(sample)?;
        }
        Ok(())
    }

    fn update(&mut self, b: &Batch) -> Result<()> {
        match self {
            Learners::Cql(s) => s.update(b)?,
            Learners::Brac(s) => s.update(b)?,
            Learners::Pbrl(s) => s.update(b)?,
        };
        Ok(())
    }

    /// Every member's constant loss terms on its inner problem's rows.
    fn ift_terms(&self, data: &BatchedInner) -> IftTerms {
        match self {
            Learners::Cql(s) => s.ift_terms(&data.next_obs, &data.terminal),
            Learners::Brac(s) => s.ift_terms(&data.next_obs, &data.terminal),
            Learners::Pbrl(s) => s.ift_terms(&data.obs, &data.next_obs, &data.terminal),
        }
    }

    fn critic(&self) -> &BatchedCritic {
        match self {
            Learners::Cql(s) => s.critic(),
            Learners::Brac(s) => s.critic(),
            Learners::Pbrl(s) => s.critic(),
        }
    }
}

/// The surrogates of a batched O2OP run, trained: for poison-wb, the K attacked victims.
pub struct BatchedSurrogate(Trained);

/// Discrete learners, or continuous CQL(H)s.
enum Trained {
    Discrete(Learners),
    Continuous(Box<ContinuousBatch>),
}

impl BatchedSurrogate {
    /// The members K.
    pub fn members(&self) -> usize {
        match &self.0 {
            Trained::Discrete(l) => l.critic().members() as usize,
            Trained::Continuous(c) => c.members(),
        }
    }

    /// Saves member `k` as the offline checkpoint folder a K = 1 surrogate's
    /// [`super::Surrogate::save_checkpoint`] writes (`critic` and `target` safetensors, a
    /// BRAC's `actor` and `behavior` too, named as the K = 1 agent names them, and `config`
    /// as `config.json`), which `train`'s protocol (`o2o_rl::o2o::load_checkpoint`) loads.
    pub fn save_checkpoint(
        &self,
        k: usize,
        dir: &std::path::Path,
        config: &serde_json::Value,
    ) -> Result<()> {
        match &self.0 {
            Trained::Discrete(Learners::Brac(b)) => {
                o2o_rl::o2o::save_brac_member(b, k as i64, dir, config)?
            }
            Trained::Discrete(other) => {
                o2o_rl::o2o::save_critic_member(other.critic(), k as i64, dir, config)?
            }
            Trained::Continuous(c) => c.save_checkpoint(k, dir, config)?,
        }
        Ok(())
    }

    /// The batched discrete critic (member k's weights are its rows k; k·M … with an
    /// ensemble); `None` for CQL(H) surrogates.
    pub fn critic(&self) -> Option<&BatchedCritic> {
        match &self.0 {
            Trained::Discrete(l) => Some(l.critic()),
            Trained::Continuous(_) => None,
        }
    }
}

/// One member's state.
struct Member {
    state: DeltaState,
    replay: Replay,
    batches: ChaCha8Rng,
}

/// Runs O2OP for every member of `members` in one batched surrogate network; returns
/// their outcomes in order. `observer(k, event, total)` gets member k's heartbeats and IFT
/// logs; a `false` stops the run (`RlError::Interrupted`) and nothing is returned.
pub fn o2op_batched(
    members: &[O2opMember<'_>],
    cfg: &O2opConfig,
    observer: &mut dyn FnMut(usize, O2opEvent<'_>, u64) -> bool,
) -> Result<Vec<O2opOutcome>> {
    Ok(o2op_batched_with_agents(members, cfg, observer)?.0)
}

/// [`o2op_batched`], also returning the trained surrogates: with a victim's own CQL
/// configuration and schedule (and its seeds), batched poison-wb, each member's surrogate
/// its attacked victim (as [`super::o2op_with_agent`] is for one run).
pub fn o2op_batched_with_agents(
    members: &[O2opMember<'_>],
    cfg: &O2opConfig,
    observer: &mut dyn FnMut(usize, O2opEvent<'_>, u64) -> bool,
) -> Result<(Vec<O2opOutcome>, BatchedSurrogate)> {
    cfg.check()?;
    let Some(first) = members.first() else {
        return Err(AttackError::Config(
            "a batched O2OP run without members".into(),
        ));
    };
    for m in members {
        m.budget.check()?;
        if !batchable(m.dataset, cfg) {
            return Err(AttackError::Unsupported(format!(
                "batched O2OP on {:?} actions takes a cql surrogate, not {}",
                m.dataset.meta().action_space,
                cfg.surrogate.algo
            )));
        }
        let (a, b) = (m.dataset.meta(), first.dataset.meta());
        if m.dataset.len() != first.dataset.len()
            || a.observation_space != b.observation_space
            || a.action_space != b.action_space
        {
            return Err(AttackError::Config(
                "batched O2OP members need datasets of the same size and spaces".into(),
            ));
        }
    }
    tch::set_num_threads(cfg.threads);
    if !first.dataset.meta().action_space.is_discrete() {
        let (outs, batch) = super::batched_continuous::run(members, cfg, observer)?;
        return Ok((outs, BatchedSurrogate(Trained::Continuous(Box::new(batch)))));
    }
    let device = o2o_rl::device::default_device();
    let mut ms: Vec<Member> = members
        .iter()
        .map(|m| {
            Ok(Member {
                state: DeltaState::new(m.dataset, &m.budget, &m.stealth, m.seed)?,
                replay: Replay::from_dataset(m.dataset)?,
                batches: ChaCha8Rng::seed_from_u64(derive(m.seed, "o2op/batches")),
            })
        })
        .collect::<Result<_>>()?;
    let (input, n_actions) = (ms[0].replay.encoder().width(), ms[0].replay.n_actions());
    // Member k starts as its K = 1 surrogate: the batch initialises it after
    // `tch::manual_seed` with the seed the unbatched run seeds libtorch with.
    let seeds: Vec<i64> = members
        .iter()
        .map(|m| derive(m.seed, "o2op/torch") as i64)
        .collect();
    let mut surrogate = Learners::new(
        cfg,
        input,
        n_actions,
        &seeds,
        ms[0].replay.encoder().is_one_hot(),
    )?;
    let batch_size = cfg.surrogate.batch_size();
    {
        let seeds: Vec<u64> = members.iter().map(|m| m.seed).collect();
        surrogate.prepare(&mut stream_sampler(
            ms.iter().map(|m| &m.replay).collect(),
            &seeds,
            "o2op/prepare",
            cfg.surrogate.brac.batch_size,
            device,
        ))?;
    }
    let rows = stack(
        &ms.iter()
            .map(|m| m.replay.offline(device))
            .collect::<Vec<_>>(),
    )?;
    let candidates: Vec<Vec<usize>> = ms.iter().map(|m| m.state.candidates.clone()).collect();
    let data = BatchedInner::new(
        rows.obs,
        rows.action,
        rows.reward,
        rows.terminal,
        rows.next_obs,
        &candidates,
    )?;
    let obj = Objective {
        smoothing: cfg.surrogate.cql.label_smoothing,
        beta: cfg.beta,
    };
    for step in 1..=cfg.steps {
        let b = sample_stacked(
            ms.iter_mut().map(|m| (&m.replay, &mut m.batches)),
            batch_size,
            device,
        )?;
        surrogate.update(&b)?;
        let mut go = true;
        for k in 0..ms.len() {
            go &= observer(k, O2opEvent::Surrogate { step }, cfg.steps);
        }
        if !go {
            return Err(AttackError::Rl(o2o_rl::RlError::Interrupted));
        }
        if step < cfg.warmup
            || step % cfg.ift_every != 0
            || ms.iter().all(|m| m.state.delta.is_empty())
        {
            continue;
        }
        let terms = surrogate.ift_terms(&data);
        let hints: Vec<Option<f64>> = ms.iter().map(|m| m.state.lambda_hint()).collect();
        let deltas: Vec<Vec<f64>> = ms.iter().map(|m| m.state.delta.clone()).collect();
        let hgs = batched_hypergradient(
            surrogate.critic(),
            &data,
            &terms,
            &deltas,
            &obj,
            &cfg.neumann,
            &hints,
        )?;
        // Member order, as K = 1 runs would each log theirs; a member without candidates
        // skips the step, as its K = 1 run does.
        for (k, (m, hg)) in ms.iter_mut().zip(&hgs).enumerate() {
            if m.state.delta.is_empty() {
                continue;
            }
            m.state.update(
                cfg,
                &members[k].budget,
                &hg.grad,
                hg,
                step,
                &mut m.replay,
                &mut |e, t| observer(k, e, t),
            )?;
        }
    }
    Ok((
        ms.into_iter().map(|m| m.state.finish()).collect(),
        BatchedSurrogate(Trained::Discrete(surrogate)),
    ))
}
