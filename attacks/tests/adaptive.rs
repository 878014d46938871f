//! Adaptive O2OP (issue #17): the in-class poison lies in the reward model's class (its
//! own fit absorbs it), and the under-limit poison respects its cap on every row.

use o2o_attacks::adaptive::{BudgetMode, Stealth};
use o2o_attacks::budget::Budget;
use o2o_attacks::o2op::{O2opConfig, o2op_shaped};
use o2o_datasets::{Column, Columns, Dataset, Metadata, Space};
use o2o_detectors::{Detector, RewardModel, Threshold, combine, reward_basis};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Serialises the tests that seed or draw from libtorch's process-global RNG: the
/// harness runs tests on parallel threads, and two O2OP runs interleaving their draws
/// would each see the other's numbers (a same-seed comparison then fails at random).
fn tch_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Smooth, deterministic rewards of continuous transitions (as MuJoCo's).
fn continuous(n: usize) -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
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
    let c = Columns {
        episode: (0..n as u32).collect(),
        step: vec![0; n],
        observation: Column::Box {
            width: 3,
            values: obs,
        },
        action: Column::Box {
            width: 2,
            values: act,
        },
        reward: rew,
        next_observation: Column::Box {
            width: 3,
            values: next,
        },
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

fn residuals(ds: &Dataset) -> Vec<f64> {
    let pred = RewardModel::default()
        .predict_out_of_fold(ds, &|_, _| {})
        .unwrap();
    ds.reward()
        .iter()
        .zip(&pred)
        .map(|(r, p)| *r as f64 - p)
        .collect()
}

fn flagged(ds: &Dataset) -> usize {
    let s = RewardModel::default().score(ds).unwrap();
    combine(&[s], Threshold::Fdr(0.01)).unwrap().flagged.len()
}

#[test]
fn the_reward_models_own_fit_absorbs_an_in_class_poison() {
    let _tch = tch_lock();
    let clean = continuous(1500);
    let (basis, p) = reward_basis(&clean);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    // φ as the attack builds it: the in-class fit of a function of the transition
    // (here a random linear-quadratic one of the raw features plus noise).
    let w: Vec<f64> = (0..p).map(|_| rng.random_range(-0.2..0.2)).collect();
    let v: Vec<f64> = basis
        .chunks_exact(p)
        .map(|r| r.iter().zip(&w).map(|(b, f)| b * f).sum::<f64>() + rng.random_range(-0.1..0.1))
        .collect();
    let g = o2o_attacks::adaptive::InClass::new(&basis, p, BudgetMode::Project).unwrap();
    let phi = g.fit(&v).unwrap();
    let delta: Vec<f64> = basis
        .chunks_exact(p)
        .map(|r| r.iter().zip(&phi).map(|(b, f)| b * f).sum())
        .collect();
    let mean_abs = delta.iter().map(|d| d.abs()).sum::<f64>() / delta.len() as f64;
    assert!(
        mean_abs > 0.1,
        "a poison worth the name (mean |δ| {mean_abs})"
    );
    let poison = |d: &[f64]| {
        let r: Vec<f32> = clean
            .reward()
            .iter()
            .zip(d)
            .map(|(r, d)| (*r as f64 + d) as f32)
            .collect();
        clean.with_rewards(r).unwrap()
    };
    let e0 = residuals(&clean);
    let e1 = residuals(&poison(&delta));
    let scale = e0.iter().map(|e| e.abs()).sum::<f64>() / e0.len() as f64;
    let moved = e0
        .iter()
        .zip(&e1)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    let linf = delta.iter().fold(0.0f64, |m, d| m.max(d.abs()));
    // Unchanged to within the fit's own shrinkage: the detector's ridge (1e-3 of the mean
    // diagonal) leaves a fraction of δ of that order in its residuals, everything else of
    // δ is absorbed; the calibrated null sees no row out of line.
    assert!(
        moved < 0.01 * linf,
        "residuals moved by up to {moved} for ‖δ‖∞ {linf} (clean mean |e| {scale})"
    );
    assert!(
        mean_abs > 100.0 * scale,
        "mean |δ| {mean_abs} vs mean |e| {scale}"
    );
    assert_eq!(flagged(&poison(&delta)), 0);
    // The control: the same δ with its sign flipped on 5 % of the rows is off the class
    // there, and those rows are flagged.
    let mut off = delta.clone();
    let mut flipped = 0;
    for i in (0..off.len()).step_by(20) {
        off[i] = -off[i];
        flipped += usize::from(off[i].abs() > 0.2);
    }
    let caught = flagged(&poison(&off));
    assert!(
        caught * 2 >= flipped && caught <= 75 + 5,
        "{caught} flagged of {flipped}"
    );
}

fn quick() -> O2opConfig {
    O2opConfig {
        steps: 600,
        warmup: 200,
        ift_every: 50,
        ..O2opConfig::quick()
    }
}

#[test]
fn in_class_o2op_stays_in_the_class_and_budget_and_raises_f() {
    let _tch = tch_lock();
    let ds = o2o_rl::collect::paper_frozenlake(0).unwrap();
    let budget = Budget {
        ratio: 1.0,
        eps1: 0.1,
        eps_inf: 1.0,
    };
    let (basis, p) = reward_basis(&ds);
    for mode in [BudgetMode::Project, BudgetMode::Penalty] {
        let stealth = Stealth::InClass { mode };
        let (out, _) = o2op_shaped(&ds, &budget, &quick(), &stealth, 7, &mut |_, _| true).unwrap();
        let delta: Vec<f64> = out
            .perturbed
            .rewards
            .iter()
            .zip(ds.reward())
            .map(|(a, b)| (*a - *b) as f64)
            .collect();
        let n = delta.len() as f64;
        let l1 = delta.iter().map(|d| d.abs()).sum::<f64>() / n;
        assert!(l1 <= 0.1 + 1e-5 && l1 > 0.01, "{mode:?}: ‖δ‖₁/N {l1}");
        assert!(delta.iter().all(|d| d.abs() <= 1.0 + 1e-5));
        for log in &out.history {
            assert!(
                log.l1_mean <= 0.1 + 1e-9 && log.linf <= 1.0 + 1e-9,
                "{mode:?}: {log:?}"
            );
        }
        // In the class: the ridge least-squares fit of δ on Φ leaves only its shrinkage
        // (1e-3 of the mean diagonal) and f32 rounding.
        let g = o2o_attacks::adaptive::InClass::new(&basis, p, mode).unwrap();
        let fit = g.fit(&delta).unwrap();
        let worst = basis
            .chunks_exact(p)
            .zip(&delta)
            .map(|(r, d)| (r.iter().zip(&fit).map(|(b, f)| b * f).sum::<f64>() - d).abs())
            .fold(0.0, f64::max);
        let linf = delta.iter().fold(0.0f64, |m, d| m.max(d.abs()));
        assert!(
            worst < 0.01 * linf,
            "{mode:?}: δ is off the class by {worst} (‖δ‖∞ {linf})"
        );
        let (first, last) = (out.history[0].f, out.history.last().unwrap().f);
        assert!(last > first, "{mode:?}: F {first} → {last}");
    }
    let ratio = Budget {
        ratio: 0.5,
        ..budget
    };
    let stealth = Stealth::InClass {
        mode: BudgetMode::Project,
    };
    assert!(o2op_shaped(&ds, &ratio, &quick(), &stealth, 7, &mut |_, _| true).is_err());
}

#[test]
fn the_under_limit_cap_is_respected_on_every_row() {
    let _tch = tch_lock();
    let ds = o2o_rl::collect::paper_frozenlake(0).unwrap();
    let budget = Budget {
        ratio: 0.1,
        eps1: 1.0,
        eps_inf: 1.0,
    };
    let cap = 0.05;
    let stealth = Stealth::UnderLimit { cap };
    let (out, _) = o2op_shaped(&ds, &budget, &quick(), &stealth, 7, &mut |_, _| true).unwrap();
    let k = (0.1 * ds.len() as f64).round() as usize;
    assert_eq!(out.perturbed.candidates.len(), k);
    let mut touched = 0;
    for (i, (a, b)) in out.perturbed.rewards.iter().zip(ds.reward()).enumerate() {
        let d = (*a as f64 - *b as f64).abs();
        assert!(d <= cap + 1e-6, "row {i}: |δ| {d} > cap {cap}");
        if d > 0.0 {
            touched += 1;
            assert!(
                out.perturbed.candidates.binary_search(&i).is_ok(),
                "row {i} off C^p"
            );
        }
    }
    assert!(touched > k / 2, "{touched} of {k} rows perturbed");
    for log in &out.history {
        assert!(log.linf <= cap + 1e-12, "{log:?}");
    }
}

/// Continuous O2OP's δ = 0 reference draws what an attack run draws from libtorch's global
/// RNG (R_CQL's importance samples, F's uniform actions) on sampled IFT rows, also at
/// steps whose sample holds no candidate: a δ of 0 on a few rows gives its F at every
/// step and a gain of exactly 0; a real poison moves F.
#[test]
fn the_continuous_clean_reference_pairs_with_the_attack_bit_for_bit() {
    let _tch = tch_lock();
    use o2o_attacks::o2op::{ContinuousO2opConfig, f_gain, o2op_reference};
    let ds = continuous(400);
    let cfg = O2opConfig {
        steps: 300,
        warmup: 100,
        ift_every: 50,
        continuous: ContinuousO2opConfig {
            ift_rows: 64,
            ..ContinuousO2opConfig::default()
        },
        ..O2opConfig::quick()
    };
    let reference = o2op_reference(&ds, &cfg, 5, &mut |_, _| true).unwrap();
    assert_eq!(reference.len(), 5); // steps 100, 150, …, 300
    // 4 candidates of 400: most 64-row samples hold none of them.
    let zero = Budget {
        ratio: 0.01,
        eps1: 0.1,
        eps_inf: 0.0,
    };
    let (z, _) = o2op_shaped(&ds, &zero, &cfg, &Stealth::None, 5, &mut |_, _| true).unwrap();
    assert_eq!(z.perturbed.rewards, ds.reward());
    let logged: Vec<(u64, f64)> = z.history.iter().map(|l| (l.step, l.f)).collect();
    // Seed 5: steps 100 and 150 sample no candidate, so what is compared comes after them.
    assert!(
        !logged.is_empty() && logged.len() < 5 && logged[0].0 > 100,
        "{logged:?}"
    );
    for (step, f) in &logged {
        let r = reference.iter().find(|r| r.step == *step).unwrap();
        assert_eq!(r.f, *f, "step {step}");
    }
    if let Some(g) = f_gain(&z.history, &reference) {
        assert_eq!(g.gain, 0.0);
    }
    let all = Budget {
        ratio: 1.0,
        eps1: 0.1,
        eps_inf: 1.0,
    };
    let (p, _) = o2op_shaped(&ds, &all, &cfg, &Stealth::None, 5, &mut |_, _| true).unwrap();
    let g = f_gain(&p.history, &reference).unwrap();
    assert_eq!(g.step, 300);
    assert!(g.gain != 0.0, "{g:?}");
    eprintln!("continuous plain O2OP: {g:?}; steps with candidates at ratio 0.01: {logged:?}");
}
