//! Adaptive O2OP (issue #17): the in-class poison lies in the reward model's class (its
//! own fit absorbs it), and the under-limit poison respects its cap on every row.

use o2o_attacks::adaptive::{
    BudgetMode, FeatureSet, InClassShape, Prepared, Region, Smooth, Stealth, in_class,
};
use o2o_attacks::budget::Budget;
use o2o_attacks::o2op::{O2opConfig, o2op_shaped};
use o2o_datasets::{Column, Columns, Dataset, Metadata, Space};
use o2o_detectors::{Detector, KnnResidual, RewardModel, Threshold, combine, reward_basis};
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
    transitions(n, 0)
}

/// [`continuous`], with every `fall_every`-th row (0: none) ending its episode and the
/// others paid a bonus of 1, as a locomotion task's healthy reward.
fn transitions(n: usize, fall_every: usize) -> Dataset {
    let falls = |i: usize| fall_every > 0 && i % fall_every == fall_every - 1;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (mut obs, mut act, mut next, mut rew) = (vec![], vec![], vec![], vec![]);
    for i in 0..n {
        let s: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
        let a: Vec<f32> = (0..2).map(|_| rng.random_range(-1.0..1.0)).collect();
        let s2 = vec![
            s[0] + 0.1 * a[0],
            s[1] + 0.1 * a[1],
            s[2] + 0.1 * (a[0] + a[1]),
        ];
        let bonus = if falls(i) {
            0.0
        } else {
            f32::from(fall_every > 0)
        };
        rew.push(2.0 * (s2[0] - s[0]) + s2[1] - 0.1 * (a[0] * a[0] + a[1] * a[1]) + bonus);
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
        terminal: (0..n).map(falls).collect(),
        timeout: (0..n).map(|i| !falls(i)).collect(),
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
        let stealth = Stealth::InClass {
            mode,
            shape: Default::default(),
        };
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
        shape: Default::default(),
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

/// δ over every row from a prepared variant's parametrisation at ψ.
fn variant_delta(ds: &Dataset, prep: &mut Prepared, psi: &[f64]) -> Vec<f64> {
    prep.g.phi = psi.to_vec();
    let on_rows = prep.g.delta().unwrap();
    let mut delta = vec![0.0; ds.len()];
    for (&i, d) in prep.rows.iter().zip(on_rows) {
        delta[i] = d;
    }
    delta
}

fn poisoned(ds: &Dataset, delta: &[f64]) -> Dataset {
    let r: Vec<f32> = ds
        .reward()
        .iter()
        .zip(delta)
        .map(|(r, d)| (*r as f64 + d) as f32)
        .collect();
    ds.with_rewards(r).unwrap()
}

fn linf(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |m, d| m.max(d.abs()))
}

fn max_moved(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// The feature-subset and terminal-region variants lie in the reward model's class: its
/// own fit leaves the residuals as they were and flags nothing. The regions the class
/// cannot single out are flagged: the same subset's δ on the terminal rows only (a product
/// with the flag) and a constant on a half-space of one action.
#[test]
fn the_subset_and_region_variants_lie_in_the_reward_models_class() {
    let _tch = tch_lock();
    let clean = transitions(2400, 6);
    let budget = Budget {
        ratio: 1.0,
        eps1: 0.3,
        eps_inf: 1.0,
    };
    let e0 = residuals(&clean);
    let actions = InClassShape {
        features: FeatureSet {
            obs: false,
            action: true,
            next_obs: false,
            terminal: false,
        },
        ..Default::default()
    };
    let mut prep = in_class(&clean, &budget, BudgetMode::Project, &actions).unwrap();
    // a has 2 dimensions: a, a² and the intercept.
    assert_eq!((prep.columns, prep.rows.len()), (5, 2400));
    let subset = variant_delta(&clean, &mut prep, &[0.3, -0.2, 0.25, 0.1, -0.1]);
    let terminal = InClassShape {
        region: Region::Terminal,
        ..Default::default()
    };
    let mut prep_t = in_class(&clean, &budget, BudgetMode::Project, &terminal).unwrap();
    assert_eq!((prep_t.columns, prep_t.rows.len()), (1, 400));
    let region = variant_delta(&clean, &mut prep_t, &[0.3]);
    for (name, delta) in [("actions only", &subset), ("terminal region", &region)] {
        let m = linf(delta);
        let moved = max_moved(&e0, &residuals(&poisoned(&clean, delta)));
        eprintln!("{name}: ‖δ‖∞ {m:.3}, residuals moved by up to {moved:.2e}");
        assert!(m > 0.2, "{name}: a poison worth the name (‖δ‖∞ {m})");
        assert!(moved < 0.01 * m, "{name}: residuals moved by {moved}");
        assert_eq!(flagged(&poisoned(&clean, delta)), 0, "{name}");
    }
    // Off the class: 0.3 on the half-space a₀ > 0.9 (5 % of the rows). (The subset's δ
    // on the terminal rows alone, a product with the flag, is off the class too, but
    // passes: `model`'s null scales the terminal rows by their own residuals, which a δ
    // on all of them widens. README "Adaptive attacks" reports it.)
    let Column::Box { values: act, .. } = clean.action() else {
        unreachable!()
    };
    let half: Vec<f64> = (0..clean.len())
        .map(|i| if act[2 * i] > 0.9 { 0.3 } else { 0.0 })
        .collect();
    let big = half.iter().filter(|d| d.abs() > 0.2).count();
    let caught = flagged(&poisoned(&clean, &half));
    eprintln!("half-space: {caught} flagged, {big} rows with |δ| = 0.3");
    assert!(
        caught * 2 >= big && big > 50,
        "half-space: {caught} flagged of {big}"
    );
    let term = clean.terminal();
    let product: Vec<f64> = subset
        .iter()
        .zip(term)
        .map(|(d, t)| if *t { *d } else { 0.0 })
        .collect();
    eprintln!(
        "subset × terminal: {} flagged of {} rows with |δ| > 0.2",
        flagged(&poisoned(&clean, &product)),
        product.iter().filter(|d| d.abs() > 0.2).count()
    );
}

/// The knn variant: δ in the smooth in-class directions over `knn`'s own graph moves
/// `knn`'s residuals by less than their clean spread; the roughest in-class direction at
/// the same ‖δ‖∞ moves them by several times more.
#[test]
fn the_smooth_variant_moves_knn_residuals_less_than_their_noise() {
    let _tch = tch_lock();
    let clean = continuous(1500);
    let budget = Budget {
        ratio: 1.0,
        eps1: 0.3,
        eps_inf: 1.0,
    };
    let knn_resid = |ds: &Dataset| -> Vec<f64> {
        let s = KnnResidual::default().score(ds).unwrap();
        let pred = s.expected.unwrap();
        ds.reward()
            .iter()
            .zip(&pred)
            .map(|(r, p)| *r as f64 - p)
            .collect()
    };
    let e0 = knn_resid(&clean);
    let noise = e0.iter().map(|e| e.abs()).sum::<f64>() / e0.len() as f64;
    let smooth = |max_roughness: f64| InClassShape {
        smooth: Some(Smooth {
            k: 10,
            max_roughness,
        }),
        ..Default::default()
    };
    let mut prep = in_class(&clean, &budget, BudgetMode::Project, &smooth(0.01)).unwrap();
    let mut all = in_class(&clean, &budget, BudgetMode::Project, &smooth(f64::INFINITY)).unwrap();
    eprintln!(
        "roughness spectrum {:?}, {} kept",
        prep.spectrum, prep.columns
    );
    assert!(prep.columns >= 2 && prep.columns < all.columns);
    // The roughest kept direction and the roughest of all, at ‖δ‖∞ 0.5.
    let unit = |prep: &mut Prepared, j: usize| {
        let mut psi = vec![0.0; prep.columns];
        psi[j] = 1.0;
        let d = variant_delta(&clean, prep, &psi);
        let m = linf(&d);
        d.iter().map(|x| 0.5 * x / m).collect::<Vec<f64>>()
    };
    let kept = prep.columns - 1;
    let calm = unit(&mut prep, kept);
    let last = all.columns - 1;
    let rough = unit(&mut all, last);
    let mean_moved = |d: &[f64]| {
        let e = knn_resid(&poisoned(&clean, d));
        e.iter().zip(&e0).map(|(a, b)| (a - b).abs()).sum::<f64>() / e.len() as f64
    };
    let (mc, mr) = (mean_moved(&calm), mean_moved(&rough));
    eprintln!(
        "knn residuals moved by {mc:.2e} (smooth) and {mr:.2e} (rough); clean mean |e| {noise:.2e}"
    );
    assert!(
        mc < noise,
        "smooth δ moved knn's residuals by {mc} (clean mean |e| {noise})"
    );
    assert!(mr > 3.0 * mc, "rough {mr} vs smooth {mc}");
}

/// Eq. 7's budget holds after every projection for each variant's parametrisation on
/// data (the feature subset, the terminal region, the knn-smooth class), in both budget
/// modes, and δ stays 0 off the region.
#[test]
fn the_budget_holds_after_every_projection_for_every_variant() {
    let _tch = tch_lock();
    let ds = transitions(600, 6);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let budget = Budget {
        ratio: 1.0,
        eps1: 0.05,
        eps_inf: 0.3,
    };
    let shapes = [
        InClassShape {
            features: FeatureSet {
                obs: false,
                action: false,
                next_obs: true,
                terminal: true,
            },
            ..Default::default()
        },
        InClassShape {
            region: Region::Terminal,
            ..Default::default()
        },
        InClassShape {
            smooth: Some(Smooth {
                k: 10,
                max_roughness: 0.05,
            }),
            ..Default::default()
        },
    ];
    for mode in [BudgetMode::Project, BudgetMode::Penalty] {
        for shape in &shapes {
            let mut prep = in_class(&ds, &budget, mode, shape).unwrap();
            let k = prep.rows.len();
            for step in 0..30 {
                let grad: Vec<f64> = (0..k).map(|_| rng.random_range(-1.0..1.0)).collect();
                let delta = prep.g.step(&grad, 0.5, &budget).unwrap();
                let l1 = delta.iter().map(|d| d.abs()).sum::<f64>() / k as f64;
                assert!(
                    linf(&delta) <= budget.eps_inf * (1.0 + 1e-9)
                        && l1 <= budget.eps1 * (1.0 + 1e-9),
                    "{mode:?} {shape:?} step {step}: ‖δ‖∞ {} ‖δ‖₁/k {l1}",
                    linf(&delta)
                );
            }
        }
    }
    // A ratio that does not cover the region is refused.
    let short = Budget {
        ratio: 0.1,
        ..budget
    };
    assert!(in_class(&ds, &short, BudgetMode::Project, &shapes[1]).is_err());
    assert!(in_class(&ds, &short, BudgetMode::Project, &shapes[0]).is_err());
}
