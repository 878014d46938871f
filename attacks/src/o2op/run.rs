//! O2OP's surrogate loops: discrete (Algorithm 3 with a discrete CQL/BRAC/PBRL
//! surrogate) and continuous (a CQL(H) surrogate).

use o2o_datasets::Dataset;
use o2o_rl::agents::DiscreteAgent;
use o2o_rl::agents::continuous::{ContinuousAgent, ContinuousCql};
use o2o_rl::replay::Replay;
use o2o_rl::seed::derive;
use o2o_rl::train::OfflineAlgo;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::Tensor;

use super::delta::DeltaState;
use super::{O2opConfig, O2opEvent, O2opOutcome};
use crate::adaptive::Stealth;
use crate::budget::{Budget, sample_rows};
use crate::ift::{
    ContinuousInner, InnerData, Objective, continuous_hypergradient, continuous_outer,
    hypergradient, outer,
};
use crate::{AttackError, Result};

/// The checks and the seeding both loops start from: the budget and the configuration
/// valid (a CQL surrogate for Box actions), libtorch's threads set and its global RNG
/// seeded from `seed` (network initialisation; the rest uses owned ChaCha streams).
pub(super) fn start(ds: &Dataset, budget: &Budget, cfg: &O2opConfig, seed: u64) -> Result<()> {
    budget.check()?;
    cfg.check()?;
    if !ds.meta().action_space.is_discrete() && cfg.surrogate.algo != OfflineAlgo::Cql {
        return Err(AttackError::Unsupported(format!(
            "a {} surrogate is implemented for discrete actions only; use cql for Box actions",
            cfg.surrogate.algo
        )));
    }
    tch::set_num_threads(cfg.threads);
    tch::manual_seed(derive(seed, "o2op/torch") as i64);
    Ok(())
}

/// What a loop does at an IFT step: the attack's update of δ, or (the δ = 0 reference of
/// [`super::o2op_reference`]) F alone, with δ left at 0 and the rewards clean. Both draw
/// the same random numbers in the same order (the IFT rows, R_CQL's importance samples,
/// F's uniform actions), and the hypergradient draws none, so the reference's surrogate
/// is the attacked one's bit for bit up to δ's effect.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Mode {
    Attack,
    Reference,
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

#[allow(clippy::too_many_arguments)]
pub(super) fn o2op_discrete(
    ds: &Dataset,
    budget: &Budget,
    cfg: &O2opConfig,
    stealth: &Stealth,
    mode: Mode,
    seed: u64,
    observer: &mut dyn FnMut(O2opEvent<'_>, u64) -> bool,
) -> Result<(O2opOutcome, Box<dyn DiscreteAgent>)> {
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
            if mode == Mode::Reference {
                // F as `hypergradient` computes it (the same graph, the same conversion).
                let f = outer(critic, &data, &obj).to_kind(tch::Kind::Double);
                state.record_clean(cfg, f.double_value(&[]), step, observer)?;
                continue;
            }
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
#[allow(clippy::too_many_arguments)]
pub(super) fn o2op_continuous(
    ds: &Dataset,
    budget: &Budget,
    cfg: &O2opConfig,
    stealth: &Stealth,
    mode: Mode,
    seed: u64,
    observer: &mut dyn FnMut(O2opEvent<'_>, u64) -> bool,
) -> Result<(O2opOutcome, ContinuousCql)> {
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
        // The step's draws from libtorch's global RNG (R_CQL's importance samples, F's
        // uniform actions) come before the test for candidates in the sample, so that a
        // step without any still draws them and every run of this seed (any budget, the
        // δ = 0 reference) sees the same numbers at the same steps.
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
        if mode == Mode::Reference {
            // F as `continuous_hypergradient` computes it.
            let f = continuous_outer(&surrogate.actor_critic().critic, &data, &terms, cfg.beta)
                .to_kind(tch::Kind::Double);
            state.record_clean(cfg, f.double_value(&[]), step, observer)?;
            continue;
        }
        if ids.is_empty() {
            continue;
        }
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
