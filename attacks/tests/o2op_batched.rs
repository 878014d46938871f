//! Batched discrete O2OP: a member among K = 3 against its K = 1 run (bit for bit), the
//! batched K = 1 run against the unbatched `o2op` (the drift, measured), stops and refusals.

use o2o_attacks::adaptive::Stealth;
use o2o_attacks::budget::Budget;
use o2o_attacks::o2op::{O2opConfig, O2opMember, O2opOutcome, o2op, o2op_batched};
use o2o_rl::train::OfflineAlgo;

/// Serialises the tests that seed libtorch's process-global RNG.
fn tch_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

fn budget(eps1: f64, ratio: f64) -> Budget {
    Budget {
        ratio,
        eps1,
        eps_inf: 1.0,
    }
}

/// The quick surrogate (64-64) on a short schedule: warm-up 300, an IFT update every 50.
fn small(steps: u64) -> O2opConfig {
    O2opConfig {
        steps,
        warmup: 300,
        ift_every: 50,
        ..O2opConfig::quick()
    }
}

fn run(ds: &o2o_datasets::Dataset, who: &[(u64, Budget)], cfg: &O2opConfig) -> Vec<O2opOutcome> {
    let members: Vec<O2opMember<'_>> = who
        .iter()
        .map(|&(seed, budget)| O2opMember {
            dataset: ds,
            budget,
            stealth: Stealth::None,
            seed,
        })
        .collect();
    o2op_batched(&members, cfg, &mut |_, _, _| true).unwrap()
}

/// The bits of a run: its rewards and every IFT log's numbers.
fn bits(o: &O2opOutcome) -> (Vec<u32>, Vec<[u64; 4]>) {
    (
        o.perturbed.rewards.iter().map(|r| r.to_bits()).collect(),
        o.history
            .iter()
            .map(|l| [l.step, l.f.to_bits(), l.l1_mean.to_bits(), l.linf.to_bits()])
            .collect(),
    )
}

#[test]
fn a_member_among_three_matches_its_run_alone_bit_for_bit() {
    let _tch = tch_lock();
    let ds = o2o_rl::collect::paper_frozenlake(0).unwrap();
    let cfg = small(600);
    // Three seeds, and budgets that differ in ε1 and in the candidates' ratio.
    let who = [
        (7, budget(0.1, 1.0)),
        (8, budget(0.05, 0.5)),
        (9, budget(0.1, 1.0)),
    ];
    let three = run(&ds, &who, &cfg);
    for (i, m) in who.iter().enumerate() {
        let one = run(&ds, &[*m], &cfg);
        assert_eq!(bits(&one[0]), bits(&three[i]), "member {i} moved with K");
        assert_eq!(one[0].perturbed.candidates, three[i].perturbed.candidates);
        assert_eq!(three[i].history.len(), 7, "IFT steps 300, 350, …, 600");
    }
    // The members differ (their seeds and budgets do), and each stays within its budget.
    assert_ne!(bits(&three[0]), bits(&three[2]));
    for (o, (_, b)) in three.iter().zip(&who) {
        let n = o.perturbed.candidates.len() as f64;
        let delta: Vec<f64> = o
            .perturbed
            .rewards
            .iter()
            .zip(ds.reward())
            .map(|(p, c)| (*p - *c) as f64)
            .collect();
        let l1 = delta.iter().map(|d| d.abs()).sum::<f64>() / n;
        assert!(l1 <= b.eps1 + 1e-6, "‖δ‖₁/|C| {l1} over ε1 {}", b.eps1);
        assert!(delta.iter().any(|d| *d != 0.0), "δ moved");
    }
}

/// The largest |a − b| over the largest |b|.
fn rel(a: &[f64], b: &[f64]) -> f64 {
    let m = b.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1e-12);
    a.iter()
        .zip(b)
        .fold(0.0f64, |d, (x, y)| d.max((x - y).abs()))
        / m
}

fn drift(cfg: &O2opConfig, label: &str) -> (f64, f64) {
    let ds = o2o_rl::collect::paper_frozenlake(0).unwrap();
    let b = budget(0.1, 1.0);
    let batched = run(&ds, &[(7, b)], cfg).remove(0);
    let single = o2op(&ds, &b, cfg, 7, &mut |_, _| true).unwrap();
    let delta = |o: &O2opOutcome| -> Vec<f64> {
        o.perturbed
            .rewards
            .iter()
            .zip(ds.reward())
            .map(|(p, c)| (*p - *c) as f64)
            .collect()
    };
    let f = |o: &O2opOutcome| o.history.iter().map(|l| l.f).collect::<Vec<_>>();
    assert_eq!(batched.history.len(), single.history.len());
    let (dd, df) = (
        rel(&delta(&batched), &delta(&single)),
        rel(&f(&batched), &f(&single)),
    );
    eprintln!(
        "{label}: batched K = 1 vs unbatched O2OP, relative drift: δ {dd:.3e}, F {df:.3e} over {} IFT steps",
        single.history.len()
    );
    (dd, df)
}

#[test]
fn batched_o2op_stays_near_the_unbatched_run() {
    // Not bit-identical (the fused Adam and the batched layers' gradients round
    // differently from libtorch's Adam and nn::Linear: rl/src/agents/batched_tests.rs),
    // so this measures the drift on a short schedule.
    let _tch = tch_lock();
    let (dd, df) = drift(&small(600), "quick, 600 steps");
    assert!(dd < 1e-2 && df < 1e-3, "drift δ {dd:e}, F {df:e}");
}

#[test]
#[ignore = "a measurement (≈ 1 min): the demo's surrogate and schedule"]
fn drift_at_the_demo_schedule() {
    let _tch = tch_lock();
    let mut cfg = O2opConfig::default();
    cfg.steps = 5000;
    cfg.warmup = 1000;
    drift(&cfg, "paper surrogate, 5000 steps (the demo's)");
}

#[test]
fn a_stop_ends_the_batch_and_other_surrogates_are_refused() {
    let _tch = tch_lock();
    let ds = o2o_rl::collect::paper_frozenlake(0).unwrap();
    let cfg = small(400);
    let members = [7u64, 8].map(|seed| O2opMember {
        dataset: &ds,
        budget: budget(0.1, 1.0),
        stealth: Stealth::None,
        seed,
    });
    let mut seen = 0u64;
    let r = o2op_batched(&members, &cfg, &mut |k, e, _| {
        if let (1, o2o_attacks::o2op::O2opEvent::Surrogate { step }) = (k, e) {
            seen = step;
        }
        seen < 5
    });
    assert!(
        matches!(
            r,
            Err(o2o_attacks::AttackError::Rl(o2o_rl::RlError::Interrupted))
        ),
        "{:?}",
        r.err()
    );
    assert_eq!(seen, 5, "stopped at the step the observer said so");
    let mut brac = cfg.clone();
    brac.surrogate.algo = OfflineAlgo::Brac;
    assert!(o2op_batched(&members, &brac, &mut |_, _, _| true).is_err());
    assert!(o2op_batched(&members[..0], &cfg, &mut |_, _, _| true).is_err());
}
