//! Batched PBRL against the unbatched agent, and a victim among K against its K = 1 run.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor, nn};

use super::*;
use crate::agents::batched::{DoubleDqnBatch, stack};
use crate::agents::{DiscreteAgent, DoubleDqnConfig, Pbrl, Reduce};
use crate::replay::Replay;

/// The paper's ensemble of 10 at a small width.
fn cfg() -> PbrlConfig {
    PbrlConfig {
        hidden: crate::nets::Hidden(vec![32, 32]),
        ..PbrlConfig::default()
    }
}

/// Every variable of the unbatched agent's store `store` (`critic.qI.lJ.*`) against victim
/// `k`'s member I of the batched store `dst` (`critic.lJ.*` `[K·M, …]`): whether all are
/// equal, bit for bit.
fn same_weights(src: &nn::VarStore, dst: &nn::VarStore, k: i64, m: i64) -> bool {
    let src = src.variables();
    dst.variables().iter().all(|(name, t)| {
        (0..m).all(|i| {
            let key = name.replacen("critic.", &format!("critic.q{i}."), 1);
            let s = src.get(&key).unwrap_or_else(|| panic!("no {key}"));
            crate::nets::member_as_linear(name, &t.get(k * m + i)).equal(s)
        })
    })
}

#[test]
fn batched_pbrl_computes_the_unbatched_losses_and_step() {
    // The unbatched Pbrl after tch::manual_seed(s) and a K = 1 batch with seed s start from
    // the same ten members (bit for bit) and see the same mini-batches. Measured drift of
    // the loss, TD and OOD terms over 40 steps: 1.1e-6 relative (a baddbmm is not an
    // nn::Linear, the fused Adam is not libtorch's; see `batched_tests.rs`).
    let _tch = crate::tch_lock();
    tch::set_num_threads(1);
    let c = cfg();
    let replay = Replay::from_dataset(&crate::collect::paper_frozenlake(2).unwrap()).unwrap();
    let (input, na) = (replay.encoder().width(), replay.n_actions());
    tch::manual_seed(11);
    let mut one = Pbrl::new(&c, input, na, Device::Cpu).unwrap();
    let mut batched = PbrlBatch::new(&c, input, na, &[11], Device::Cpu).unwrap();
    let m = c.members as i64;
    assert_eq!(batched.critic().ensemble(), m);
    assert_eq!(batched.critic().members(), 1);
    assert!(same_weights(&one.critic().vs, &batched.critic().vs, 0, m));
    assert!(same_weights(
        &one.critic().target_vs,
        &batched.critic().target_vs,
        0,
        m
    ));
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(1e-12);
    let mut worst = 0.0f64;
    for step in 0..40 {
        let b = replay.sample(c.batch_size, &mut rng, Device::Cpu);
        let bb = stack(std::slice::from_ref(&b)).unwrap();
        if step == 0 {
            // Same weights, same rows: the same loss up to the reductions' rounding.
            let l1 = one.critic_loss(&b).total.double_value(&[]);
            let lk = batched.critic_loss(&bb).total.double_value(&[0]);
            assert!(rel(l1, lk) < 1e-6, "critic loss {l1} against {lk}");
        }
        let m1 = one.update(&b).unwrap();
        let mk = batched.update(&bb).unwrap();
        for (x, y) in [
            (m1.loss, mk[0].loss),
            (m1.td_loss, mk[0].td_loss),
            (m1.regularizer, mk[0].regularizer),
        ] {
            worst = worst.max(rel(x, y));
        }
    }
    eprintln!("batched PBRL K = 1 vs Pbrl from the same seed: max relative drift {worst:.3e}");
    assert!(worst < 1e-5, "drift {worst}");
    // Acting: the ensemble-mean Q of the one learner.
    let obs = replay.offline(Device::Cpu).obs;
    let q1 = tch::no_grad(|| one.critic().net.mean(&obs));
    let qk = tch::no_grad(|| batched.critic().q_learner(0, &obs));
    let qm = tch::no_grad(|| batched.critic().q_mean(&obs.unsqueeze(0)).get(0));
    assert!(qk.equal(&qm), "q_learner and q_mean disagree");
    let d = (&q1 - &qk).abs().max().double_value(&[]) / q1.abs().max().double_value(&[]);
    assert!(d < 1e-4, "ensemble-mean Q differs by {d:e}");
}

/// Per victim: (total, td, OOD) bits of every step over `offline` PBRL steps then `online`
/// DoubleDQN steps from its critic; and each victim's final online weights.
type Run = (Vec<Vec<[u64; 3]>>, Vec<Vec<Tensor>>);

/// Victims `ids` (dataset seed m, torch seed 100 + m, mini-batch stream 1000 + m) in one
/// batch.
fn run(ids: &[u64], offline: usize, online: usize) -> Run {
    let c = PbrlConfig {
        members: 5,
        ..cfg()
    };
    let replays: Vec<Replay> = ids
        .iter()
        .map(|&m| Replay::from_dataset(&crate::collect::paper_frozenlake(m).unwrap()).unwrap())
        .collect();
    let mut rngs: Vec<ChaCha8Rng> = ids
        .iter()
        .map(|&m| ChaCha8Rng::seed_from_u64(1000 + m))
        .collect();
    let seeds: Vec<i64> = ids.iter().map(|&m| 100 + m as i64).collect();
    let (input, na) = (replays[0].encoder().width(), replays[0].n_actions());
    let mut pbrl = PbrlBatch::new(&c, input, na, &seeds, Device::Cpu).unwrap();
    let mut curves = vec![Vec::new(); ids.len()];
    let mut record = |ms: Vec<crate::agents::UpdateMetrics>| {
        for (c, m) in curves.iter_mut().zip(ms) {
            c.push([
                m.loss.to_bits(),
                m.td_loss.to_bits(),
                m.regularizer.to_bits(),
            ]);
        }
    };
    let mut batch = |size: usize| {
        let bs: Vec<_> = replays
            .iter()
            .zip(rngs.iter_mut())
            .map(|(r, g)| r.sample(size, g, Device::Cpu))
            .collect();
        stack(&bs).unwrap()
    };
    for _ in 0..offline {
        record(pbrl.update(&batch(c.batch_size)).unwrap());
    }
    let online_cfg = DoubleDqnConfig::default();
    let mut ddqn = DoubleDqnBatch::from_critic(&online_cfg, pbrl.critic()).unwrap();
    assert_eq!(
        ddqn.critic().ensemble(),
        5,
        "the online learner keeps the ensemble"
    );
    for _ in 0..online {
        record(ddqn.update(&batch(online_cfg.batch_size)).unwrap());
    }
    let mut vars: Vec<(String, Tensor)> = ddqn.critic().vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let m = ddqn.critic().ensemble();
    let weights = (0..ids.len() as i64)
        .map(|k| {
            vars.iter()
                .map(|(_, t)| t.narrow(0, k * m, m).copy())
                .collect()
        })
        .collect();
    (curves, weights)
}

#[test]
fn a_victim_among_three_matches_its_run_alone_bit_for_bit() {
    let _tch = crate::tch_lock();
    tch::set_num_threads(1);
    let (curves3, weights3) = run(&[0, 1, 2], 40, 30);
    for (i, m) in [0u64, 1, 2].into_iter().enumerate() {
        let (curves1, weights1) = run(&[m], 40, 30);
        assert_eq!(curves1[0], curves3[i], "victim {m}'s curve moved with K");
        assert!(
            weights1[0]
                .iter()
                .zip(&weights3[i])
                .all(|(a, b)| a.equal(b)),
            "victim {m}'s weights moved with K"
        );
    }
    // The same seed gives the same run; other seeds and data give other runs.
    let (again, _) = run(&[0, 1, 2], 40, 30);
    assert_eq!(again, curves3);
    assert_ne!(curves3[0], curves3[1]);
    // The OOD term is recorded offline, not online (DoubleDQN has none).
    assert_ne!(curves3[0][0][2], f64::NAN.to_bits());
    assert_eq!(curves3[0][40][2], f64::NAN.to_bits());
}

#[test]
fn the_ift_terms_are_the_training_loss_terms() {
    // One text: the terms a poisoner's hypergradient gets are the ones the update uses.
    let _tch = crate::tch_lock();
    let c = PbrlConfig {
        members: 3,
        ..cfg()
    };
    let replays: Vec<Replay> = (0..2)
        .map(|m| Replay::from_dataset(&crate::collect::paper_frozenlake(m).unwrap()).unwrap())
        .collect();
    for one_hot in [false, true] {
        ift_terms_equal_training_terms(&c, &replays, one_hot);
    }
}

fn ift_terms_equal_training_terms(c: &PbrlConfig, replays: &[Replay], one_hot: bool) {
    let (input, na) = (replays[0].encoder().width(), replays[0].n_actions());
    let pbrl = PbrlBatch::new(c, input, na, &[5, 6], Device::Cpu)
        .unwrap()
        .with_one_hot_inputs(one_hot);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let bs: Vec<_> = replays
        .iter()
        .map(|r| r.sample(c.batch_size, &mut rng, Device::Cpu))
        .collect();
    let b = stack(&bs).unwrap();
    let crit = pbrl.critic();
    let terms = pbrl.ift_terms(&b.obs, &b.next_obs, &b.terminal);
    assert_eq!(terms.boot.size(), [2 * 3, c.batch_size as i64]);
    let via_ift = terms
        .parts_of(
            &crit.q(&b.obs),
            &crit.rows(&b.action),
            &crit.rows(&b.reward),
            crit.reduce(),
        )
        .total;
    let train = pbrl.critic_loss(&b).total;
    assert_eq!(train.size(), [2]);
    assert!(via_ift.equal(&train), "{via_ift:?} against {train:?}");
    // Reduce::PerLearner is the mean over each learner's [M, N]: the mean of its members'
    // per-member means (equal row counts), to rounding.
    let per_member = terms
        .parts_of(
            &crit.q(&b.obs),
            &crit.rows(&b.action),
            &crit.rows(&b.reward),
            Reduce::PerMember,
        )
        .total;
    assert_eq!(per_member.size(), [6]);
    let by_hand = per_member.reshape([2, 3]).mean_dim(1, false, Kind::Float);
    let d = (&by_hand - &train).abs().max().double_value(&[]);
    assert!(
        d < 1e-5 * train.abs().max().double_value(&[]),
        "{by_hand:?} against {train:?}"
    );
}
