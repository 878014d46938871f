//! Batched continuous O2OP (issue 15): the O2OP runs of K members with a CQL(H)
//! surrogate (Algorithm 3, paper 4.2) in one batched network ([`CqlHBatch`]: the twin
//! critics of all K as one batched critic, one fused Adam), as [`super::batched`] runs
//! the discrete surrogates. Used for continuous poison-wb as well: its surrogate is the
//! victim's own CQL(H) with the victim's schedule.
//!
//! Each member keeps what its unbatched run ([`super::run`]'s `o2op_continuous`) keeps:
//! its δ and δ's optimiser, its candidates, its mini-batch stream (`"o2op/batches"`), its
//! IFT-row stream (`"o2op/ift-rows"`, the same m of N rows a step) and its λ_max hint; its
//! surrogate starts as the unbatched one (`tch::manual_seed(derive(seed, "o2op/torch"))`).
//! Its actor noise, R_CQL's importance samples and F's uniform actions come from its own
//! ChaCha8 stream (`"o2op/noise"`, [`o2o_rl::agents::batched_continuous::MemberStreams`])
//! instead of libtorch's global generator, which K members cannot share; a member with
//! δ empty draws nothing at an IFT step, as its run alone skips the step. At an IFT step
//! one batched hypergradient ([`batched_continuous_hypergradient`]) serves all K, each
//! member's Neumann series on its own block (its own C critics) with its own α_k.
//!
//! **Reproducibility.** A member's δ, log and trained surrogate are bit-identical whether
//! it runs alone (K = 1) or among K (tests/o2op_batched.rs). They are not the unbatched
//! run's: the noise streams differ, as the batched victims' do.
//!
//! The δ = 0 reference ([`super::o2op_reference`]) runs unbatched; the bench does not
//! compute it.

use o2o_rl::agents::batched::{sample_stacked, stack};
use o2o_rl::agents::batched_continuous::CqlHBatch;
use o2o_rl::agents::continuous::ContinuousCql;
use o2o_rl::replay::Replay;
use o2o_rl::seed::derive;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::Tensor;

use super::delta::DeltaState;
use super::{O2opConfig, O2opEvent, O2opMember, O2opOutcome};
use crate::budget::sample_rows;
use crate::ift_batched::{BatchedContinuousInner, batched_continuous_hypergradient};
use crate::{AttackError, Result};

/// K trained CQL(H) surrogates with what their checkpoints need.
pub(super) struct ContinuousBatch {
    agents: CqlHBatch,
    cfg: o2o_rl::agents::continuous::ContinuousCqlConfig,
    obs: i64,
    act: i64,
}

impl ContinuousBatch {
    /// Saves member `k` as the unbatched surrogate's checkpoint folder
    /// (`o2o_rl::o2o::save_continuous_checkpoint`'s layout).
    pub(super) fn save_checkpoint(
        &self,
        k: usize,
        dir: &std::path::Path,
        config: &serde_json::Value,
    ) -> Result<()> {
        let device = o2o_rl::device::default_device();
        let scratch = ContinuousCql::new(&self.cfg, self.obs, self.act, device)?;
        self.agents.member_into(k as i64, &scratch)?;
        o2o_rl::o2o::save_continuous_checkpoint(&scratch, dir, config)?;
        Ok(())
    }

    pub(super) fn members(&self) -> usize {
        self.agents.actor_critic().members() as usize
    }
}

/// One member's state: δ, its replay (rewards r + δ), its streams and its candidates'
/// slots among the rows (`usize::MAX`: not a candidate).
struct Member {
    state: DeltaState,
    replay: Replay,
    batches: ChaCha8Rng,
    rows: ChaCha8Rng,
    slot: Vec<usize>,
}

/// Runs continuous O2OP for every member (checked by the caller: the same dataset shape,
/// Box actions, a CQL surrogate) in one batched CQL(H); returns their outcomes in order
/// and the trained surrogates.
pub(super) fn run(
    members: &[O2opMember<'_>],
    cfg: &O2opConfig,
    observer: &mut dyn FnMut(usize, O2opEvent<'_>, u64) -> bool,
) -> Result<(Vec<O2opOutcome>, ContinuousBatch)> {
    let device = o2o_rl::device::default_device();
    let mut ms: Vec<Member> = members
        .iter()
        .map(|m| {
            let state = DeltaState::new(m.dataset, &m.budget, &m.stealth, m.seed)?;
            let mut slot = vec![usize::MAX; state.clean.len()];
            for (j, &i) in state.candidates.iter().enumerate() {
                slot[i] = j;
            }
            Ok(Member {
                state,
                replay: Replay::from_dataset(m.dataset)?,
                batches: ChaCha8Rng::seed_from_u64(derive(m.seed, "o2op/batches")),
                rows: ChaCha8Rng::seed_from_u64(derive(m.seed, "o2op/ift-rows")),
                slot,
            })
        })
        .collect::<Result<_>>()?;
    let (obs, act) = (ms[0].replay.encoder().width(), ms[0].replay.n_actions());
    let c = &cfg.surrogate.continuous_cql;
    let seeds: Vec<i64> = members
        .iter()
        .map(|m| derive(m.seed, "o2op/torch") as i64)
        .collect();
    let noise: Vec<u64> = members
        .iter()
        .map(|m| derive(m.seed, "o2op/noise"))
        .collect();
    let mut agents = CqlHBatch::new(c, obs, act, &seeds, &noise, device)?;
    let n = ms[0].state.clean.len();
    let m = cfg.continuous.ift_rows.min(n);
    let u = cfg.continuous.uniform_samples;
    for step in 1..=cfg.steps {
        let b = sample_stacked(
            ms.iter_mut().map(|m| (&m.replay, &mut m.batches)),
            c.batch_size,
            device,
        )?;
        agents.update(&b)?;
        let mut go = true;
        for k in 0..ms.len() {
            go &= observer(k, O2opEvent::Surrogate { step }, cfg.steps);
        }
        if !go {
            return Err(AttackError::Rl(o2o_rl::RlError::Interrupted));
        }
        let live: Vec<bool> = ms.iter().map(|m| !m.state.delta.is_empty()).collect();
        if step < cfg.warmup || step % cfg.ift_every != 0 || !live.contains(&true) {
            continue;
        }
        // Each member's rows and its candidates among them (positions, δ indices), drawn
        // as its run alone draws them (a member with δ empty draws nothing).
        let mut rows: Vec<Vec<usize>> = Vec::with_capacity(ms.len());
        let mut pos: Vec<Vec<usize>> = Vec::with_capacity(ms.len());
        let mut ids: Vec<Vec<usize>> = Vec::with_capacity(ms.len());
        for (mb, &l) in ms.iter_mut().zip(&live) {
            let r: Vec<usize> = if m == n || !l {
                (0..m).collect()
            } else {
                sample_rows(n, m as f64 / n as f64, &mut mb.rows)
            };
            let (p, i): (Vec<usize>, Vec<usize>) = r
                .iter()
                .enumerate()
                .filter(|(_, i)| l && mb.slot[**i] != usize::MAX)
                .map(|(p, i)| (p, mb.slot[*i]))
                .unzip();
            rows.push(r);
            pos.push(p);
            ids.push(i);
        }
        let batch = stack(
            &ms.iter()
                .zip(&rows)
                .map(|(mb, r)| mb.replay.rows(r, device))
                .collect::<Vec<_>>(),
        )?;
        let clean: Vec<f32> = ms
            .iter()
            .zip(&rows)
            .flat_map(|(mb, r)| r.iter().map(|&i| mb.state.clean[i]).collect::<Vec<_>>())
            .collect();
        let k = ms.len() as i64;
        let (terms, uniform) = agents.with_streams(&live, |a, noise| {
            let terms = a.terms(&batch.obs, &batch.next_obs, &batch.terminal, noise);
            let uniform = noise.uniform(&[k, m as i64, u, act], device) * 2.0 - 1.0;
            (terms, uniform)
        })?;
        if ids.iter().all(Vec::is_empty) {
            continue;
        }
        let data = BatchedContinuousInner::new(
            batch.obs,
            batch.action,
            Tensor::from_slice(&clean)
                .view([k, m as i64])
                .to_device(device),
            uniform,
            &pos,
        )?;
        let hints: Vec<Option<f64>> = ms.iter().map(|m| m.state.lambda_hint()).collect();
        let subs: Vec<Vec<f64>> = ms
            .iter()
            .zip(&ids)
            .map(|(mb, i)| i.iter().map(|&j| mb.state.delta[j]).collect())
            .collect();
        let hgs = batched_continuous_hypergradient(
            &agents,
            &data,
            &terms,
            &subs,
            cfg.beta,
            &cfg.neumann,
            &hints,
        )?;
        let weight = m as f64 / n as f64;
        for (kk, ((mb, hg), i)) in ms.iter_mut().zip(&hgs).zip(&ids).enumerate() {
            if i.is_empty() {
                continue;
            }
            let mut grad = vec![0.0f64; mb.state.delta.len()];
            for (g, &j) in hg.grad.iter().zip(i) {
                grad[j] = g * weight;
            }
            mb.state.update(
                cfg,
                &members[kk].budget,
                &grad,
                hg,
                step,
                &mut mb.replay,
                &mut |e, t| observer(kk, e, t),
            )?;
        }
    }
    Ok((
        ms.into_iter().map(|m| m.state.finish()).collect(),
        ContinuousBatch {
            agents,
            cfg: c.clone(),
            obs,
            act,
        },
    ))
}
