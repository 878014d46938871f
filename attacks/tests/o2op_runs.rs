//! O2OP end to end on the paper's FrozenLake data (small schedule).

use o2o_attacks::budget::Budget;
use o2o_attacks::o2op::{O2opConfig, o2op};

/// Serialises the tests that seed or draw from libtorch's process-global RNG: the
/// harness runs tests on parallel threads, and two O2OP runs interleaving their draws
/// would each see the other's numbers (a same-seed comparison then fails at random).
fn tch_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

fn data() -> o2o_datasets::Dataset {
    o2o_rl::collect::paper_frozenlake(0).unwrap()
}

/// The paper's data, budget (ratio 1, ε1 0.1, ε∞ 1) and a short schedule of `steps`
/// surrogate steps: warm-up 300, an IFT update every 50.
fn small(steps: u64) -> (o2o_datasets::Dataset, Budget, O2opConfig) {
    let budget = Budget {
        ratio: 1.0,
        eps1: 0.1,
        eps_inf: 1.0,
    };
    let cfg = O2opConfig {
        steps,
        warmup: 300,
        ift_every: 50,
        ..O2opConfig::quick()
    };
    (data(), budget, cfg)
}

#[test]
fn o2op_is_seeded_within_budget_raises_f_and_is_not_uniform() {
    let _tch = tch_lock();
    let (ds, budget, cfg) = small(1500);
    let a = o2op(&ds, &budget, &cfg, 7, &mut |_, _| true).unwrap();
    let b = o2op(&ds, &budget, &cfg, 7, &mut |_, _| true).unwrap();
    assert_eq!(
        a.perturbed.rewards, b.perturbed.rewards,
        "same seed, same poison"
    );
    let delta: Vec<f64> = a
        .perturbed
        .rewards
        .iter()
        .zip(ds.reward())
        .map(|(p, c)| (*p - *c) as f64)
        .collect();
    let n = delta.len() as f64;
    let l1 = delta.iter().map(|d| d.abs()).sum::<f64>() / n;
    let linf = delta.iter().fold(0.0f64, |m, d| m.max(d.abs()));
    assert!(l1 <= 0.1 + 1e-6 && linf <= 1.0 + 1e-6, "{l1} {linf}");
    let first = a.history.first().unwrap().f;
    let last = a.history.last().unwrap().f;
    assert!(last > first, "F {first} → {last}");
    // Concentrated where the hypergradient is largest, unlike poison-uniform.
    let spread = delta.iter().map(|d| (d - l1).powi(2)).sum::<f64>() / n;
    assert!(
        spread.sqrt() > 0.02,
        "δ is nearly uniform (std {})",
        spread.sqrt()
    );
    let c = o2op(&ds, &budget, &cfg, 8, &mut |_, _| true).unwrap();
    assert_ne!(a.perturbed.rewards, c.perturbed.rewards);
}

#[test]
fn a_stop_during_the_warm_up_is_noticed_at_once_and_heartbeats_change_nothing() {
    let _tch = tch_lock();
    use o2o_attacks::adaptive::Stealth;
    use o2o_attacks::o2op::{O2opEvent, o2op_shaped};
    let (ds, budget, cfg) = small(400);
    // Stop at the 5th warm-up step: the run ends there, before any IFT update.
    let mut seen = Vec::new();
    let r = o2op_shaped(&ds, &budget, &cfg, &Stealth::None, 7, &mut |e, total| {
        assert_eq!(total, 400);
        match e {
            O2opEvent::Surrogate { step } => {
                seen.push(step);
                step < 5
            }
            O2opEvent::Ift(_) => panic!("an IFT update ran after the stop"),
        }
    });
    assert!(
        matches!(
            r,
            Err(o2o_attacks::AttackError::Rl(o2o_rl::RlError::Interrupted))
        ),
        "{:?}",
        r.err()
    );
    assert_eq!(seen, vec![1, 2, 3, 4, 5]);
    // A heartbeat every step, an IFT log every `ift_every` after the warm-up, and the same
    // poison as the plain entry point.
    let (mut beats, mut ifts) = (0u64, 0u64);
    let (watched, _) = o2op_shaped(&ds, &budget, &cfg, &Stealth::None, 7, &mut |e, _| {
        match e {
            O2opEvent::Surrogate { .. } => beats += 1,
            O2opEvent::Ift(log) => {
                assert!(log.step >= 300 && log.step % 50 == 0);
                ifts += 1
            }
        }
        true
    })
    .unwrap();
    assert_eq!((beats, ifts), (400, 3)); // steps 300, 350, 400
    let plain = o2op(&ds, &budget, &cfg, 7, &mut |_, _| true).unwrap();
    assert_eq!(watched.perturbed.rewards, plain.perturbed.rewards);
}

/// The attack's effect on F is its gain over the δ = 0 reference (the same surrogate, seed
/// and schedule on the clean rewards): exactly 0 for a δ of 0, positive for O2OP's poison,
/// and next to nothing for a poison capped 10⁴ times smaller (on Hopper, F's rise over a
/// run is mostly the surrogate's own training: the README's adaptive figures).
#[test]
fn the_f_gain_over_the_clean_reference_measures_delta_not_the_training() {
    let _tch = tch_lock();
    use o2o_attacks::adaptive::Stealth;
    use o2o_attacks::o2op::{f_gain, o2op_reference, o2op_shaped};
    let (ds, budget, cfg) = small(800);
    let reference = o2op_reference(&ds, &cfg, 7, &mut |_, _| true).unwrap();
    assert_eq!(
        reference.iter().map(|l| l.step).collect::<Vec<_>>(),
        (300..=800).step_by(50).collect::<Vec<u64>>()
    );
    // δ ≡ 0 (ε∞ = 0) on half of the rows: the reference's F at every step, bit for bit.
    let zero = Budget {
        ratio: 0.5,
        eps_inf: 0.0,
        ..budget
    };
    let (z, _) = o2op_shaped(&ds, &zero, &cfg, &Stealth::None, 7, &mut |_, _| true).unwrap();
    assert_eq!(z.perturbed.rewards, ds.reward());
    let fs = |h: &[o2o_attacks::o2op::IftLog]| h.iter().map(|l| (l.step, l.f)).collect::<Vec<_>>();
    assert_eq!(fs(&z.history), fs(&reference));
    assert_eq!(f_gain(&z.history, &reference).unwrap().gain, 0.0);

    let plain = o2op(&ds, &budget, &cfg, 7, &mut |_, _| true).unwrap();
    let gp = f_gain(&plain.history, &reference).unwrap();
    assert_eq!((gp.step, gp.f), (800, plain.history.last().unwrap().f));
    assert!(gp.gain > 0.0, "{gp:?}");

    let tiny = Budget {
        ratio: 0.1,
        eps1: 1.0,
        eps_inf: 1.0,
    };
    let stealth = Stealth::UnderLimit { cap: 1e-4 };
    let (t, _) = o2op_shaped(&ds, &tiny, &cfg, &stealth, 7, &mut |_, _| true).unwrap();
    assert!(t.history.iter().all(|l| l.linf <= 1e-4 + 1e-12));
    let gt = f_gain(&t.history, &reference).unwrap();
    assert!(gt.gain.abs() < 0.05 * gp.gain, "{gt:?} vs plain {gp:?}");
}
