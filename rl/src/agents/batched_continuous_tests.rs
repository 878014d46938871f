//! Batched CQL(H) and SAC members against K = 1 runs (bit for bit), and a K = 1 batch
//! against the unbatched agents (to rounding, fed the same libtorch draws).

use tch::{Device, Kind};

use super::*;
use crate::agents::batched::stack;
use crate::agents::continuous::Sac;
use crate::nets::Hidden;

const OBS: i64 = 11;
const ACT: i64 = 3;
const B: i64 = 32;

fn cfg() -> ContinuousCqlConfig {
    ContinuousCqlConfig {
        critic_hidden: Hidden(vec![32, 32]),
        actor_hidden: Hidden(vec![32, 32]),
        critic_learning_rate: 1e-3,
        actor_learning_rate: 1e-3,
        temp_learning_rate: 1e-3,
        alpha_learning_rate: 1e-3,
        batch_size: B as usize,
        // 32 × 3 × 11 = 1056 conservative rows per critic: oneDNN's products
        // (`nets::ONEDNN_MIN_ROWS`), as at Hopper size.
        action_samples: 11,
        ..ContinuousCqlConfig::default()
    }
}

/// Hopper-shaped rows of one member from its own stream: `[B, …]`.
fn rows(data: &mut MemberStreams) -> Batch {
    let obs = data.normal(&[1, B, OBS], Device::Cpu).squeeze_dim(0);
    let next_obs = data.normal(&[1, B, OBS], Device::Cpu).squeeze_dim(0);
    let action = data.uniform(&[1, B, ACT], Device::Cpu).squeeze_dim(0) * 2.0 - 1.0;
    let reward = data.normal(&[1, B], Device::Cpu).squeeze_dim(0);
    let terminal = data
        .uniform(&[1, B], Device::Cpu)
        .squeeze_dim(0)
        .lt(0.1)
        .to_kind(Kind::Float);
    Batch {
        obs,
        action,
        reward,
        next_obs,
        terminal,
    }
}

/// A member: torch seed, noise stream seed, data stream.
struct Member {
    seed: i64,
    noise: u64,
    data: MemberStreams,
}

fn member(m: u64) -> Member {
    Member {
        seed: 100 + m as i64,
        noise: 200 + m,
        data: MemberStreams::new(&[300 + m]),
    }
}

fn bits(m: &UpdateMetrics) -> [u64; 4] {
    [
        m.loss.to_bits(),
        m.td_loss.to_bits(),
        m.regularizer.to_bits(),
        m.actor_loss.to_bits(),
    ]
}

/// Every variable of an unbatched agent's stores, by store and name, as f32 bits.
fn weights(stores: Vec<(&'static str, &nn::VarStore)>) -> Vec<(String, Vec<u32>)> {
    let mut out: Vec<(String, Vec<u32>)> = stores
        .into_iter()
        .flat_map(|(s, vs)| {
            vs.variables().into_iter().map(move |(n, t)| {
                let v = Vec::<f32>::try_from(t.reshape([-1])).unwrap();
                (format!("{s}/{n}"), v.iter().map(|x| x.to_bits()).collect())
            })
        })
        .collect();
    out.sort();
    out
}

/// Curves `[member][step]` of `offline` CQL(H) then `online` SAC steps, and each member's
/// networks at the end (read back into unbatched agents).
type Run = (Vec<Vec<[u64; 4]>>, Vec<Vec<(String, Vec<u32>)>>);

fn run_batched(ids: &[u64], offline: usize, online: usize) -> Run {
    let cfg = cfg();
    let mut ms: Vec<Member> = ids.iter().map(|&m| member(m)).collect();
    let seeds: Vec<i64> = ms.iter().map(|m| m.seed).collect();
    let noise: Vec<u64> = ms.iter().map(|m| m.noise).collect();
    let mut cql = CqlHBatch::new(&cfg, OBS, ACT, &seeds, &noise, Device::Cpu).unwrap();
    let mut curves = vec![Vec::new(); ids.len()];
    let batch = |ms: &mut Vec<Member>| {
        stack(&ms.iter_mut().map(|m| rows(&mut m.data)).collect::<Vec<_>>()).unwrap()
    };
    for _ in 0..offline {
        let b = batch(&mut ms);
        for (k, m) in cql.update(&b).unwrap().iter().enumerate() {
            curves[k].push(bits(m));
        }
    }
    let online_noise: Vec<u64> = noise.iter().map(|n| n + 1000).collect();
    let mut sac = SacBatch::from_offline(&SacConfig::default(), &cql, &online_noise).unwrap();
    for _ in 0..online {
        let b = batch(&mut ms);
        for (k, m) in sac.update(&b).unwrap().iter().enumerate() {
            curves[k].push(bits(m));
        }
    }
    let nets = (0..ids.len() as i64)
        .map(|k| {
            let single = ContinuousCql::new(&cfg, OBS, ACT, Device::Cpu).unwrap();
            cql.member_into(k, &single).unwrap();
            let mut w = weights(single.stores());
            sac.member_into(k, single.actor_critic()).unwrap();
            w.extend(weights(single.actor_critic().stores()));
            w
        })
        .collect();
    (curves, nets)
}

/// Issue 15's reproducibility requirement for the continuous learners: a member's CQL(H)
/// and SAC curves and weights are the same bit for bit alone and among three.
#[test]
fn a_continuous_member_among_three_matches_its_run_alone_bit_for_bit() {
    let _tch = crate::tch_lock();
    // At the runners' thread count (`TrainConfig::threads`, `O2opConfig::threads`: 1).
    // The networks run member by member on the CPU (`nets::Gemm::OneDnn`), so their
    // products cannot see K. What can is libtorch's element-wise kernels: they run a
    // tensor's last partial chunk of two vectors (32 f32 under AVX-512) through scalar
    // code, and softplus's scalar code rounds otherwise than its vector code (session 21,
    // torch 2.13 on a Zen 5: softplus of 48 values alone and as the first 48 of 96 differed
    // in 612 of 14,400 elements; exp and tanh in none). At B = 16 a member's SAC
    // log-density (softplus of [B, 1, 3]: 48 elements, a scalar tail at K = 1, vector
    // lanes among more) came out one f32 ulp apart alone and among two. Per-member blocks
    // of a multiple of 32 elements, as here (B = 32) and at paper size (B = 256), never
    // start a tail, and neither do two threads' halves of them; session 19's 2-thread
    // failures at B = 16 were presumably such tails at the threads' split.
    tch::set_num_threads(1);
    let (alone, alone_w) = run_batched(&[7], 4, 3);
    let (among, among_w) = run_batched(&[3, 7, 11], 4, 3);
    assert_eq!(alone[0].len(), 7);
    assert_eq!(alone[0], among[1], "member 7's curve differs among three");
    assert_eq!(
        alone_w[0], among_w[1],
        "member 7's weights differ among three"
    );
    // The others are other runs (so the comparison above could fail).
    assert_ne!(among[0], among[1]);
    assert_ne!(among_w[0], among_w[2]);
}

/// Metrics within `tol` relative (or absolute below 1); returns the largest difference.
fn close(a: &UpdateMetrics, b: &UpdateMetrics, tol: f64, what: &str) -> f64 {
    let mut worst = 0f64;
    for (x, y, n) in [
        (a.loss, b.loss, "loss"),
        (a.td_loss, b.td_loss, "td"),
        (a.regularizer, b.regularizer, "regularizer"),
        (a.actor_loss, b.actor_loss, "actor"),
    ] {
        if x.is_nan() && y.is_nan() {
            continue;
        }
        let err = (x - y).abs() / x.abs().max(1.0);
        assert!(
            err < tol,
            "{what} {n}: batched {x} against unbatched {y} ({err:e})"
        );
        worst = worst.max(err);
    }
    worst
}

/// A K = 1 batch starts from the unbatched agent's weights and, fed the same libtorch
/// draws, computes its losses and steps to rounding: CQL(H), then SAC after the hand-over
/// (each metric within 1e-4 relative over 5 steps of each; the rest is the products'
/// blocking and FusedAdam's rounding against libtorch's Adam).
#[test]
fn a_k1_batch_follows_the_unbatched_agents_to_rounding() {
    let _tch = crate::tch_lock();
    let cfg = cfg();
    tch::manual_seed(41);
    let mut single = ContinuousCql::new(&cfg, OBS, ACT, Device::Cpu).unwrap();
    let mut batched = CqlHBatch::new(&cfg, OBS, ACT, &[41], &[0], Device::Cpu).unwrap();
    let start = ContinuousCql::new(&cfg, OBS, ACT, Device::Cpu).unwrap();
    batched.member_into(0, &start).unwrap();
    assert_eq!(weights(start.stores()), weights(single.stores()));
    let mut data = MemberStreams::new(&[5]);
    let mut worst = 0f64;
    for step in 0..5 {
        let b = rows(&mut data);
        tch::manual_seed(1000 + step);
        let u = single.update(&b).unwrap();
        tch::manual_seed(1000 + step);
        let v = batched
            .update_with(&stack(&[b]).unwrap(), &mut TorchGlobal)
            .unwrap();
        worst = worst.max(close(&v[0], &u, 1e-4, &format!("CQL(H) step {step}")));
    }
    let alphas = batched.alphas().unwrap();
    assert!((alphas[0] - single.alpha()).abs() < 1e-5 * single.alpha());
    let mut sac1 = Sac::from_offline(&SacConfig::default(), &single).unwrap();
    let mut sac = SacBatch::from_offline(&SacConfig::default(), &batched, &[0]).unwrap();
    for step in 0..5 {
        let b = rows(&mut data);
        tch::manual_seed(2000 + step);
        let u = sac1.update(&b).unwrap();
        tch::manual_seed(2000 + step);
        let v = sac
            .update_with(&stack(&[b]).unwrap(), &mut TorchGlobal)
            .unwrap();
        worst = worst.max(close(&v[0], &u, 1e-4, &format!("SAC step {step}")));
    }
    let t = sac.actor_critic().temperatures().unwrap()[0];
    assert!((t - sac1.actor_critic().temperature()).abs() < 1e-5);
    // Measured: 3.5e-7 at most (session 18).
    eprintln!("largest metric drift over 5 CQL(H) and 5 SAC steps: {worst:e}");
}

/// The Box–Muller streams are standard normal and uniform (moments of 20 000 draws), and
/// member k's block is its own stream's whatever K.
#[test]
fn member_streams_are_per_member_and_have_the_right_moments() {
    let mut one = MemberStreams::new(&[9]);
    let mut three = MemberStreams::new(&[1, 9, 2]);
    let a = one.normal(&[1, 20_000], Device::Cpu);
    let b = three.normal(&[3, 20_000], Device::Cpu);
    assert!(a.get(0).equal(&b.get(1)));
    let mean = a.mean(Kind::Double).double_value(&[]);
    let var = a.var(false).double_value(&[]);
    assert!(
        mean.abs() < 0.03 && (var - 1.0).abs() < 0.04,
        "{mean} {var}"
    );
    let u = one.uniform(&[1, 20_000], Device::Cpu);
    let (lo, hi) = (u.min().double_value(&[]), u.max().double_value(&[]));
    assert!(lo >= 0.0 && hi < 1.0);
    assert!((u.mean(Kind::Double).double_value(&[]) - 0.5).abs() < 0.01);
    // An odd block length uses the last pair's first value.
    assert_eq!(
        MemberStreams::new(&[4])
            .normal(&[1, 7], Device::Cpu)
            .numel(),
        7
    );
}

/// A batch of the wrong member count is an error, not a panic.
#[test]
fn a_batch_of_another_member_count_is_refused() {
    let _tch = crate::tch_lock();
    let mut cql = CqlHBatch::new(&cfg(), OBS, ACT, &[1, 2], &[1, 2], Device::Cpu).unwrap();
    let mut data = MemberStreams::new(&[5]);
    let b = stack(&[rows(&mut data)]).unwrap();
    assert!(cql.update(&b).is_err());
    assert!(CqlHBatch::new(&cfg(), OBS, ACT, &[1, 2], &[1], Device::Cpu).is_err());
}

/// Issue 15's one loss per learner, batched CQL(H): the IFT inner loss on a batch with the
/// update's draws is the loss the update steps on, bit for bit (α held fixed, so that the
/// Lagrange step does not move it between the two), and the unbatched agent's IFT loss on
/// the same weights and draws to rounding.
#[test]
fn the_batched_ift_loss_is_the_training_loss() {
    let _tch = crate::tch_lock();
    tch::set_num_threads(1);
    let cfg = ContinuousCqlConfig {
        alpha_learning_rate: 0.0,
        ..cfg()
    };
    let b = stack(&[rows(&mut MemberStreams::new(&[5]))]).unwrap();
    tch::manual_seed(41);
    let single = ContinuousCql::new(&cfg, OBS, ACT, Device::Cpu).unwrap();
    let mut batched = CqlHBatch::new(&cfg, OBS, ACT, &[41], &[0], Device::Cpu).unwrap();
    tch::manual_seed(7);
    let terms = batched.terms(&b.obs, &b.next_obs, &b.terminal, &mut TorchGlobal);
    let ift = batched
        .ift_loss(&terms, &b.obs, &b.action, &b.reward)
        .double_value(&[0]);
    tch::manual_seed(7);
    let (obs, action) = (b.obs.get(0), b.action.get(0));
    let alone = single
        .ift_terms(&obs, &b.next_obs.get(0), &b.terminal.get(0))
        .loss(
            &single.actor_critic().critic,
            &obs,
            &action,
            &b.reward.get(0),
        )
        .double_value(&[]);
    tch::manual_seed(7);
    let step = batched.update_with(&b, &mut TorchGlobal).unwrap();
    assert_eq!(
        step[0].loss.to_bits(),
        ift.to_bits(),
        "{} vs {ift}",
        step[0].loss
    );
    assert!(
        (ift - alone).abs() <= 1e-5 * alone.abs(),
        "batched {ift} vs unbatched {alone}"
    );
    assert!(ift.is_finite() && ift != 0.0);
}
