//! O2OP end to end on the paper's FrozenLake data (small schedule).

use o2o_attacks::budget::Budget;
use o2o_attacks::o2op::{O2opConfig, o2op};

fn data() -> o2o_datasets::Dataset {
    o2o_rl::collect::paper_frozenlake(0).unwrap()
}

#[test]
fn o2op_is_seeded_within_budget_raises_f_and_is_not_uniform() {
    let ds = data();
    let budget = Budget {
        ratio: 1.0,
        eps1: 0.1,
        eps_inf: 1.0,
    };
    let cfg = O2opConfig {
        steps: 1500,
        warmup: 300,
        ift_every: 50,
        ..O2opConfig::quick()
    };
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
