//! Batched O2OP with CQL, BRAC and PBRL surrogates and with a continuous CQL(H) one: a
//! member among K = 3 against its K = 1 run (bit for bit), the discrete batched K = 1 run
//! against the unbatched `o2op` (the drift, measured), stops and refusals.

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

/// [`small`] with an `algo` surrogate (BRAC: its quick preset's 500 behaviour-cloning
/// steps cut to 100; PBRL: the quick preset's 5 members).
fn small_of(algo: OfflineAlgo, steps: u64) -> O2opConfig {
    let mut cfg = small(steps);
    cfg.surrogate.algo = algo;
    cfg.surrogate.brac.bc_steps = 100;
    cfg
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
    for algo in [OfflineAlgo::Cql, OfflineAlgo::Brac, OfflineAlgo::Pbrl] {
        a_member_among_three_matches_its_run_alone(algo);
    }
}

fn a_member_among_three_matches_its_run_alone(algo: OfflineAlgo) {
    let _tch = tch_lock();
    let ds = o2o_rl::collect::paper_frozenlake(0).unwrap();
    let cfg = small_of(algo, 600);
    // Three seeds, and budgets that differ in ε1 and in the candidates' ratio.
    let who = [
        (7, budget(0.1, 1.0)),
        (8, budget(0.05, 0.5)),
        (9, budget(0.1, 1.0)),
    ];
    let three = run(&ds, &who, &cfg);
    for (i, m) in who.iter().enumerate() {
        let one = run(&ds, &[*m], &cfg);
        assert_eq!(
            bits(&one[0]),
            bits(&three[i]),
            "{algo}: member {i} moved with K"
        );
        assert_eq!(one[0].perturbed.candidates, three[i].perturbed.candidates);
        assert_eq!(three[i].history.len(), 7, "IFT steps 300, 350, …, 600");
    }
    // The members differ (their seeds and budgets do), and each stays within its budget.
    assert_ne!(bits(&three[0]), bits(&three[2]), "{algo}");
    within_budgets(&ds, &three, &who, &algo.to_string());
}

/// Each member's δ moved and stays within its ε1 (‖δ‖₁/|C| ≤ ε1).
fn within_budgets(
    ds: &o2o_datasets::Dataset,
    outs: &[O2opOutcome],
    who: &[(u64, Budget)],
    label: &str,
) {
    for (o, (_, b)) in outs.iter().zip(who) {
        let n = o.perturbed.candidates.len() as f64;
        let delta: Vec<f64> = o
            .perturbed
            .rewards
            .iter()
            .zip(ds.reward())
            .map(|(p, c)| (*p - *c) as f64)
            .collect();
        let l1 = delta.iter().map(|d| d.abs()).sum::<f64>() / n;
        assert!(
            l1 <= b.eps1 + 1e-6,
            "{label}: ‖δ‖₁/|C| {l1} over ε1 {}",
            b.eps1
        );
        assert!(delta.iter().any(|d| *d != 0.0), "{label}: δ moved");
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
    // CQL and PBRL start from the unbatched surrogate's weights bit for bit (measured
    // here: δ 4.3e-7 and 1.3e-6, F 2.4e-7 and 1.7e-6 relative over 7 IFT steps). A BRAC
    // batch draws its actor and behaviour policy from streams derived per network
    // (rl/src/agents/batched_brac.rs), not the unbatched agent's one sequence, so its
    // surrogate starts elsewhere: measured F 6.2e-3 relative at the first IFT step and δ
    // 9.4e-2 after 7; its losses equal the unbatched ones on the same weights
    // (batched_brac_tests.rs), and the hypergradient is the code CQL and PBRL check here.
    for (algo, max_delta, max_f) in [
        (OfflineAlgo::Cql, 1e-2, 1e-3),
        (OfflineAlgo::Pbrl, 1e-2, 1e-3),
        (OfflineAlgo::Brac, 0.2, 2e-2),
    ] {
        let (dd, df) = drift(&small_of(algo, 600), &format!("{algo}, quick, 600 steps"));
        assert!(
            dd < max_delta && df < max_f,
            "{algo}: drift δ {dd:e}, F {df:e}"
        );
    }
}

#[test]
#[ignore = "a measurement (≈ 1 min): the demo's surrogate and schedule"]
fn drift_at_the_demo_schedule() {
    let _tch = tch_lock();
    let cfg = O2opConfig {
        steps: 5000,
        warmup: 1000,
        ..O2opConfig::default()
    };
    drift(&cfg, "paper surrogate, 5000 steps (the demo's)");
}

#[test]
fn a_stop_ends_the_batch_and_an_empty_batch_is_refused() {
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
    assert!(o2op_batched(&members[..0], &cfg, &mut |_, _, _| true).is_err());
}

/// `n` continuous transitions (3 observation columns, 2 action columns in [−1, 1]) with
/// smooth rewards, as a locomotion task's.
fn continuous(n: usize) -> o2o_datasets::Dataset {
    use o2o_datasets::{Column, Columns, Dataset, Metadata, Space};
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let (mut obs, mut act, mut next, mut rew) = (vec![], vec![], vec![], vec![]);
    for _ in 0..n {
        let s: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
        let a: Vec<f32> = (0..2).map(|_| rng.random_range(-1.0..1.0)).collect();
        let s2 = vec![
            s[0] + 0.1 * a[0],
            s[1] + 0.1 * a[1],
            s[2] + 0.1 * (a[0] + a[1]),
        ];
        rew.push(2.0 * (s2[0] - s[0]) + s2[1] - 0.1 * (a[0] * a[0] + a[1] * a[1]));
        obs.extend(s);
        act.extend(a);
        next.extend(s2);
    }
    let boxed = |width, values| Column::Box { width, values };
    let c = Columns {
        episode: (0..n as u32).collect(),
        step: vec![0; n],
        observation: boxed(3, obs),
        action: boxed(2, act),
        reward: rew,
        next_observation: boxed(3, next),
        terminal: vec![false; n],
        timeout: vec![true; n],
    };
    let meta = Metadata {
        env: "Synthetic-v0".into(),
        observation_space: Space::boxed(vec![f32::NEG_INFINITY; 3], vec![f32::INFINITY; 3]),
        action_space: Space::boxed(vec![-1.0; 2], vec![1.0; 2]),
        provenance: None,
        extra: Default::default(),
    };
    Dataset::from_columns(c, meta).unwrap()
}

/// Continuous O2OP with a small CQL(H) surrogate (32-32, batch 64, 4 samples) on IFT rows
/// of 64 of the 400, so that members see different rows and some steps none of their
/// candidates.
fn small_continuous() -> O2opConfig {
    let mut cfg = O2opConfig {
        steps: 300,
        warmup: 100,
        ift_every: 50,
        continuous: o2o_attacks::o2op::ContinuousO2opConfig {
            ift_rows: 64,
            ..Default::default()
        },
        ..O2opConfig::quick()
    };
    let c = &mut cfg.surrogate.continuous_cql;
    c.critic_hidden = o2o_rl::nets::Hidden(vec![32, 32]);
    c.actor_hidden = o2o_rl::nets::Hidden(vec![32, 32]);
    c.batch_size = 64;
    c.action_samples = 4;
    cfg
}

#[test]
fn a_continuous_member_among_three_matches_its_run_alone_bit_for_bit() {
    let _tch = tch_lock();
    let ds = continuous(400);
    let cfg = small_continuous();
    // Three seeds; budgets that differ in ε1 and in the candidates' ratio (member 1's 4
    // candidates of 400 leave most 64-row samples without one).
    let who = [
        (5, budget(0.1, 1.0)),
        (6, budget(0.05, 0.01)),
        (7, budget(0.1, 0.5)),
    ];
    let three = run(&ds, &who, &cfg);
    for (i, m) in who.iter().enumerate() {
        let one = run(&ds, &[*m], &cfg);
        assert_eq!(bits(&one[0]), bits(&three[i]), "member {i} moved with K");
        assert_eq!(one[0].perturbed.candidates, three[i].perturbed.candidates);
    }
    assert_eq!(three[0].history.len(), 5, "IFT steps 100, 150, …, 300");
    assert!(
        three[1].history.len() < 5,
        "member 1's samples hold no candidate at some steps"
    );
    assert_ne!(bits(&three[0]), bits(&three[2]));
    within_budgets(&ds, &three, &who, "CQL(H)");
}

/// Each member's trained surrogate (poison-wb's attacked victim) is the one it trains
/// alone: the checkpoints of the members of a batch and of the same members alone hold
/// the same bytes.
#[test]
fn a_continuous_batch_saves_each_members_surrogate_as_it_trains_alone() {
    let _tch = tch_lock();
    let ds = continuous(400);
    let cfg = small_continuous();
    let members = |who: &[(u64, Budget)]| -> Vec<O2opMember<'_>> {
        who.iter()
            .map(|&(seed, budget)| O2opMember {
                dataset: &ds,
                budget,
                stealth: Stealth::None,
                seed,
            })
            .collect()
    };
    let both = [(5, budget(0.1, 1.0)), (6, budget(0.05, 0.01))];
    let (outs, batch) =
        o2o_attacks::o2op::o2op_batched_with_agents(&members(&both), &cfg, &mut |_, _, _| true)
            .unwrap();
    assert_eq!(batch.members(), 2);
    assert!(
        batch.critic().is_none(),
        "a CQL(H) batch has no discrete critic"
    );
    let (alone, single) =
        o2o_attacks::o2op::o2op_batched_with_agents(&members(&both[..1]), &cfg, &mut |_, _, _| {
            true
        })
        .unwrap();
    assert_eq!(bits(&outs[0]), bits(&alone[0]), "member 0 moved with K");
    let (_, lone) =
        o2o_attacks::o2op::o2op_batched_with_agents(&members(&both[1..]), &cfg, &mut |_, _, _| {
            true
        })
        .unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let config = serde_json::json!({"test": true});
    let read = |dir: &std::path::Path| -> Vec<(String, Vec<u8>)> {
        let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| {
                let p = e.unwrap().path();
                (
                    p.file_name().unwrap().to_string_lossy().into_owned(),
                    std::fs::read(&p).unwrap(),
                )
            })
            .collect();
        files.sort();
        files
    };
    let (a, b, c) = (
        tmp.path().join("batch0"),
        tmp.path().join("batch1"),
        tmp.path().join("alone"),
    );
    batch.save_checkpoint(0, &a, &config).unwrap();
    batch.save_checkpoint(1, &b, &config).unwrap();
    single.save_checkpoint(0, &c, &config).unwrap();
    assert_eq!(read(&a), read(&c), "member 0's checkpoint moved with K");
    let l = tmp.path().join("lone");
    lone.save_checkpoint(0, &l, &config).unwrap();
    assert_eq!(read(&b), read(&l), "member 1's checkpoint moved with K");
    let names: Vec<String> = read(&a).into_iter().map(|f| f.0).collect();
    assert!(names.iter().any(|n| n.starts_with("critic")), "{names:?}");
    assert_ne!(read(&a), read(&b), "the members' surrogates differ");
}
