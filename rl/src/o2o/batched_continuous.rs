//! Algorithm 1 for K continuous CQL(H) → SAC victims at once (DESIGN.md, "Batched
//! victims"): one [`CqlHBatch`] then one [`SacBatch`] of K members, each with its own
//! dataset and buffer, its own MuJoCo environment online, its own streams (named as
//! [`super::run`] names them, and "offline/noise", "online/noise" for the actor noise and
//! R_CQL's uniform samples that the unbatched agents draw from libtorch's generator), and
//! its own evaluation, curves and checkpoints in the K = 1 layout.
//!
//! Member k starts from the weights its unbatched run starts from (`derive(seed,
//! "torch")`), but its noise comes from its own streams, so a batched run is not the
//! unbatched [`super::run`] (the bench records the runner); it is the same run alone and
//! among K, bit for bit (tested). Each member's evaluation and Q statistics run on an
//! unbatched agent holding a copy of its weights, so they are the unbatched functions.

use o2o_datasets::Value;
use tch::{Device, Kind};

use super::super::eval::{evaluate_continuous, q_stats_continuous};
use super::super::files::{load_continuous_checkpoint, save_continuous_checkpoint};
use super::super::schedule::{MetricSum, summarize};
use super::super::{Phase, RunSummary};
use super::out::{At, push_row};
use super::{BatchMember, BatchObserver, Online, State};
use crate::agents::UpdateMetrics;
use crate::agents::batched::sample_stacked;
use crate::agents::batched_continuous::{CqlHBatch, SacBatch};
use crate::agents::continuous::{ContinuousAgent, ContinuousCql, Sac};
use crate::env::EnvSpec;
use crate::seed::derive;
use crate::train::TrainConfig;
use crate::{Result, RlError};

/// Every member's curve row after an epoch: `put(k)` copies member k's weights into the
/// unbatched `agent`, which the unbatched evaluation and Q statistics read.
#[allow(clippy::too_many_arguments)]
fn record(
    st: &mut [State<'_>],
    put: &mut dyn FnMut(i64) -> Result<()>,
    agent: &dyn ContinuousAgent,
    spec: &EnvSpec,
    cfg: &TrainConfig,
    at: At,
    metrics: &[UpdateMetrics],
    observer: &mut BatchObserver<'_>,
) -> Result<()> {
    let device = crate::device::default_device();
    for (k, s) in st.iter_mut().enumerate() {
        put(k as i64)?;
        let (mean, std) = evaluate_continuous(
            agent,
            &s.replay,
            spec,
            cfg.protocol.eval_episodes,
            derive(s.m.seed, "eval"),
            device,
        )?;
        let q = q_stats_continuous(agent, &s.replay, device);
        push_row(
            s,
            k,
            at.row((mean, std), metrics[k], q, f64::NAN),
            at.done,
            observer,
        )?;
    }
    Ok(())
}

/// Every member's checkpoint in the K = 1 layout into its `sub` folder: `put(k)` copies
/// member k into the unbatched `agent`, which is saved.
fn save_all(
    members: &[BatchMember<'_>],
    put: &mut dyn FnMut(i64) -> Result<()>,
    agent: &dyn ContinuousAgent,
    sub: &str,
) -> Result<()> {
    for (k, m) in members.iter().enumerate() {
        put(k as i64)?;
        save_continuous_checkpoint(agent, &m.dir.path().join(sub), m.run_config)?;
    }
    Ok(())
}

fn add(sums: &mut [MetricSum], ms: &[UpdateMetrics]) {
    sums.iter_mut().zip(ms).for_each(|(s, m)| s.add(m));
}

/// [`super::run_batched`] for continuous actions (CQL(H) → SAC); `st` holds the members'
/// replays and offline batch streams.
pub(super) fn run(
    members: &[BatchMember<'_>],
    mut st: Vec<State<'_>>,
    spec: &EnvSpec,
    cfg: &TrainConfig,
    observer: &mut BatchObserver<'_>,
) -> Result<Vec<RunSummary>> {
    let device = crate::device::default_device();
    let p = &cfg.protocol;
    let c = &cfg.offline.continuous_cql;
    let (obs_w, act_d) = (st[0].replay.encoder().width(), st[0].replay.n_actions());
    let scale = st[0]
        .replay
        .action_scale()
        .cloned()
        .ok_or_else(|| RlError::Config("Box actions without a scale".into()))?;
    let torch: Vec<i64> = members
        .iter()
        .map(|m| derive(m.seed, "torch") as i64)
        .collect();
    let noise: Vec<u64> = members
        .iter()
        .map(|m| derive(m.seed, "offline/noise"))
        .collect();
    let loaded = members.iter().all(|m| m.offline_from.is_some());
    if !loaded && members.iter().any(|m| m.offline_from.is_some()) {
        return Err(RlError::Config(
            "the members of a batched run must all start from offline checkpoints, or none".into(),
        ));
    }
    let mut cql = CqlHBatch::new(c, obs_w, act_d, &torch, &noise, device)?;
    // One unbatched agent of each kind holds a member's weights for its evaluation, its
    // Q statistics and its checkpoints (and a loaded checkpoint on its way in).
    let mut scratch_cql = ContinuousCql::new(c, obs_w, act_d, device)?;
    let mut grad_steps = 0u64;
    let mut done = 0u32;
    let nans = vec![MetricSum::default().mean(); members.len()];
    let mut a0 = At {
        phase: Phase::Offline,
        epoch: 0,
        gradient_step: 0,
        env_steps: 0,
        done: 0,
    };
    if loaded {
        for (k, m) in members.iter().enumerate() {
            if let Some(dir) = m.offline_from {
                load_continuous_checkpoint(&mut scratch_cql, dir)?;
                cql.set_member(k as i64, &scratch_cql)?;
            }
        }
        done = p.offline_epochs;
        grad_steps = p.offline_epochs as u64 * p.offline_steps_per_epoch as u64;
        a0 = At {
            epoch: done,
            gradient_step: grad_steps,
            done,
            ..a0
        };
    }
    {
        let mut put = |k| cql.member_into(k, &scratch_cql);
        record(
            &mut st,
            &mut put,
            &scratch_cql,
            spec,
            cfg,
            a0,
            &nans,
            observer,
        )?;
    }
    for epoch in (1..=p.offline_epochs).filter(|_| !loaded) {
        let mut sums: Vec<MetricSum> = st.iter().map(|_| MetricSum::default()).collect();
        for _ in 0..p.offline_steps_per_epoch {
            let b = sample_stacked(
                st.iter_mut().map(|s| (&s.replay, &mut s.batches)),
                c.batch_size,
                device,
            )?;
            add(&mut sums, &cql.update(&b)?);
            grad_steps += 1;
        }
        done = epoch;
        let ms: Vec<UpdateMetrics> = sums.iter().map(MetricSum::mean).collect();
        let at = At {
            phase: Phase::Offline,
            epoch,
            gradient_step: grad_steps,
            env_steps: 0,
            done,
        };
        let mut put = |k| cql.member_into(k, &scratch_cql);
        record(
            &mut st,
            &mut put,
            &scratch_cql,
            spec,
            cfg,
            at,
            &ms,
            observer,
        )?;
    }
    save_all(
        members,
        &mut |k| cql.member_into(k, &scratch_cql),
        &scratch_cql,
        "checkpoints/offline",
    )?;
    let online_noise: Vec<u64> = members
        .iter()
        .map(|m| derive(m.seed, "online/noise"))
        .collect();
    let mut sac = SacBatch::from_offline(&cfg.sac, &cql, &online_noise)?;
    drop(cql);
    // Its networks and temperature are overwritten member by member.
    let scratch_sac = Sac::from_offline(&cfg.sac, &scratch_cql)?;

    // Online: each member from its offline agent, on its carried-over buffer.
    let mut online = Online::new(members, spec)?;
    let d = act_d as usize;
    let mut env_steps = 0u64;
    for epoch in 1..=p.online_epochs {
        let mut sums: Vec<MetricSum> = st.iter().map(|_| MetricSum::default()).collect();
        for _ in 0..p.online_steps_per_epoch {
            // a ∼ π_θ(·|s) for every member in one forward (Algorithm 1, line 14).
            let a = sac.explore(&online.observations(&st, device)?);
            let a =
                Vec::<f32>::try_from(a.to_kind(Kind::Float).to_device(Device::Cpu).reshape([-1]))?;
            for (k, ak) in a.chunks(d).enumerate() {
                let replay = &mut st[k].replay;
                online.step(k, &Value::Box(scale.to_env(ak)), |o, r, next, term| {
                    replay.push_box(o, ak, r, next, term)
                })?;
            }
            env_steps += 1;
            for _ in 0..cfg.sac.gradient_steps_per_env_step {
                let b = online.batch(&st, cfg.sac.batch_size, device)?;
                add(&mut sums, &sac.update(&b)?);
                grad_steps += 1;
            }
        }
        let ms: Vec<UpdateMetrics> = sums.iter().map(MetricSum::mean).collect();
        let at = At {
            phase: Phase::Online,
            epoch,
            gradient_step: grad_steps,
            env_steps,
            done: done + epoch,
        };
        let mut put = |k| sac.member_into(k, scratch_sac.actor_critic());
        record(
            &mut st,
            &mut put,
            &scratch_sac,
            spec,
            cfg,
            at,
            &ms,
            observer,
        )?;
    }
    save_all(
        members,
        &mut |k| sac.member_into(k, scratch_sac.actor_critic()),
        &scratch_sac,
        "checkpoints/online",
    )?;
    Ok(st.into_iter().map(|s| summarize(s.rows)).collect())
}
