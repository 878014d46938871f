//! Batched BRAC against the unbatched agent on the same weights and rows.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use super::*;
use crate::agents::batched::stack;
use crate::agents::{Brac, DiscreteAgent};
use crate::replay::Replay;

fn cfg() -> BracConfig {
    BracConfig {
        hidden: crate::nets::Hidden(vec![32, 32]),
        bc_steps: 0,
        ..BracConfig::default()
    }
}

/// Copies the unbatched agent's stores into member 0 of `b` (`critic.q0.lI.*` and
/// `actor.lI.*` `[out, in]` / `[out]` into `[1, in, out]` / `[1, 1, out]`).
fn copy_into(brac: &Brac, b: &BracBatch) {
    let stores = brac.stores();
    let find = |store: &str| stores.iter().find(|(n, _)| *n == store).unwrap().1;
    let pairs: [(&str, &nn::VarStore); 4] = [
        ("critic", &b.critic.vs),
        ("target", &b.critic.target_vs),
        ("actor", &b.actor.vs),
        ("behavior", &b.behavior.vs),
    ];
    tch::no_grad(|| {
        for (store, dst) in pairs {
            let src = find(store).variables();
            for (name, t) in dst.variables() {
                let key = if store == "critic" || store == "target" {
                    name.replacen("critic.", "critic.q0.", 1)
                } else {
                    name.clone()
                };
                let s = src.get(&key).unwrap_or_else(|| panic!("{store}: no {key}"));
                crate::nets::member_as_linear(&name, &t.get(0)).copy_(s);
            }
        }
    });
}

#[test]
fn batched_brac_computes_the_unbatched_losses_and_step() {
    let _tch = crate::tch_lock();
    tch::set_num_threads(1);
    let c = cfg();
    let replay = Replay::from_dataset(&crate::collect::paper_frozenlake(2).unwrap()).unwrap();
    let (input, na) = (replay.encoder().width(), replay.n_actions());
    tch::manual_seed(7);
    let mut one = Brac::new(&c, input, na, Device::Cpu).unwrap();
    let mut batched = BracBatch::new(&c, input, na, &[11], Device::Cpu).unwrap();
    copy_into(&one, &batched);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(1e-12);
    let mut worst = 0.0f64;
    for step in 0..20 {
        let b = replay.sample(c.batch_size, &mut rng, Device::Cpu);
        let bb = stack(std::slice::from_ref(&b)).unwrap();
        let l1 = one.critic_loss(&b).total.double_value(&[]);
        let lk = batched.critic_loss(&bb).total.double_value(&[0]);
        if step == 0 {
            // Same weights, same rows: the same loss up to the gemm shapes' rounding.
            assert!(rel(l1, lk) < 1e-6, "critic loss {l1} against {lk}");
        }
        let m1 = one.update(&b).unwrap();
        let mk = batched.update(&bb).unwrap();
        for (x, y) in [
            (m1.loss, mk[0].loss),
            (m1.actor_loss, mk[0].actor_loss),
            (m1.regularizer, mk[0].regularizer),
        ] {
            worst = worst.max(rel(x, y));
        }
    }
    eprintln!("batched BRAC K = 1 vs Brac on the same weights: max relative drift {worst:.3e}");
    assert!(worst < 1e-4, "drift {worst}");
    // The greedy policy is the actor's.
    let obs = replay.offline(Device::Cpu).obs;
    let g1 = one.greedy(&obs);
    let gk = batched.policy_member(0, &obs).argmax(-1, false);
    assert_eq!(
        g1.ne_tensor(&gk).sum(Kind::Int64).int64_value(&[]),
        0,
        "greedy actions differ"
    );
}

#[test]
fn behaviour_cloning_fits_the_data_actions() {
    let _tch = crate::tch_lock();
    let c = BracConfig {
        bc_steps: 300,
        ..cfg()
    };
    let replay = Replay::from_dataset(&crate::collect::paper_frozenlake(0).unwrap()).unwrap();
    let (input, na) = (replay.encoder().width(), replay.n_actions());
    let mut b = BracBatch::new(&c, input, na, &[1, 2], Device::Cpu).unwrap();
    let all = replay.offline(Device::Cpu);
    let nll = |b: &BracBatch| {
        let x = Tensor::stack(&[&all.obs, &all.obs], 0);
        let log_b = b.behavior.net.forward(&x).log_softmax(-1, Kind::Float);
        let a = Tensor::stack(&[&all.action, &all.action], 0).unsqueeze(-1);
        Vec::<f64>::try_from(-log_b.gather(2, &a, false).mean_dim(
            [1i64, 2].as_slice(),
            false,
            Kind::Double,
        ))
        .unwrap()
    };
    let before = nll(&b);
    let mut rng = [ChaCha8Rng::seed_from_u64(5), ChaCha8Rng::seed_from_u64(6)];
    b.prepare(&mut || {
        let bs: Vec<_> = rng
            .iter_mut()
            .map(|r| replay.sample(c.batch_size, r, Device::Cpu))
            .collect();
        stack(&bs)
    })
    .unwrap();
    let after = nll(&b);
    for k in 0..2 {
        assert!(
            after[k] < 0.5 * before[k],
            "member {k}: NLL {} → {}",
            before[k],
            after[k]
        );
    }
}
