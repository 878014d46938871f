//! FrozenLake and data collection against exact computations.

use std::collections::HashMap;

use o2o_datasets::{Column, validate};

use crate::RlError;
use crate::collect::{CollectConfig, collect};
use crate::env::make;
use crate::policy::PolicySpec;
use crate::tabular::{
    ValueIterationConfig, expected_return, optimal_finite_horizon_return, value_iteration,
};

fn cfg(policy: PolicySpec, episodes: u32, successful_only: bool, seed: u64) -> CollectConfig {
    CollectConfig {
        episodes,
        successful_only,
        max_attempts: None,
        seed,
        policy,
    }
}

fn optimal() -> PolicySpec {
    PolicySpec::Optimal {
        value_iteration: ValueIterationConfig::default(),
    }
}

fn discrete(c: &Column) -> &[i64] {
    match c {
        Column::Discrete(v) => v,
        Column::Box { .. } => panic!("expected a discrete column"),
    }
}

/// The random dataset's empirical P(s'|s,a) matches the analytic table (itself checked
/// against Gymnasium's facts in `env::frozen_lake`), cell by cell within 5 binomial σ.
#[test]
fn random_data_transition_frequencies_match_the_analytic_table() {
    let mut env = make("FrozenLake-v1:4x4:slippery").unwrap();
    let out = collect(
        env.as_mut(),
        &cfg(PolicySpec::Random, 3000, false, 1),
        Default::default(),
        &mut |_| true,
    )
    .unwrap();
    let ds = &out.dataset;
    assert!(validate(ds).issues.is_empty(), "{:?}", validate(ds));
    let (s, a, s2) = (
        discrete(ds.observation()),
        discrete(ds.action()),
        discrete(ds.next_observation()),
    );
    let mut counts: HashMap<(i64, i64), HashMap<i64, u64>> = HashMap::new();
    for i in 0..ds.len() {
        *counts
            .entry((s[i], a[i]))
            .or_default()
            .entry(s2[i])
            .or_default() += 1;
    }
    let model = env.tabular().unwrap();
    let mut checked = 0;
    for ((st, ac), next) in &counts {
        let n: u64 = next.values().sum();
        let mut p: HashMap<i64, f64> = HashMap::new();
        for o in model.outcomes(*st as usize, *ac as usize) {
            *p.entry(o.next as i64).or_default() += o.prob;
        }
        for sn in next.keys() {
            assert!(
                p.contains_key(sn),
                "impossible transition {st} -{ac}-> {sn}"
            );
        }
        if n < 100 {
            continue;
        }
        for (sn, prob) in &p {
            let freq = *next.get(sn).unwrap_or(&0) as f64 / n as f64;
            let sigma = (prob * (1.0 - prob) / n as f64).sqrt();
            assert!(
                (freq - prob).abs() <= 5.0 * sigma + 1e-12,
                "P({sn}|{st},{ac}) = {prob}, seen {freq} over {n}"
            );
            checked += 1;
        }
    }
    assert!(checked >= 60, "only {checked} cells had enough data");
    // Rewards and flags: 1 exactly on entering the goal; every episode ends once.
    for i in 0..ds.len() {
        assert_eq!(ds.reward()[i], if s2[i] == 15 { 1.0 } else { 0.0 });
        assert_eq!(ds.terminal()[i], [5, 7, 11, 12, 15].contains(&s2[i]));
        assert!(!(ds.terminal()[i] && ds.timeout()[i]));
    }
    for ep in ds.episodes() {
        let last = ep.end - 1;
        assert!(ds.terminal()[last] ^ ds.timeout()[last]);
        if ds.timeout()[last] {
            assert_eq!(ep.len(), 100);
        }
    }
}

/// Value iteration's greedy policy: its exact success probability within 100 steps
/// (distribution propagation) matches the simulated rate within a binomial tolerance,
/// and is within 3 % of the best any time-dependent policy can do.
#[test]
fn optimal_policy_success_rate_is_exact_and_near_the_finite_horizon_optimum() {
    let mut env = make("FrozenLake-v1:4x4:slippery").unwrap();
    let model = env.tabular().unwrap();
    let sol = value_iteration(model, &ValueIterationConfig::default()).unwrap();
    let exact = expected_return(model, &sol.policy, 100);
    let best = optimal_finite_horizon_return(model, 100);
    eprintln!(
        "greedy policy success within 100 steps: {exact:.6}; finite-horizon optimum {best:.6}"
    );
    assert!(
        exact <= best + 1e-12 && exact >= 0.97 * best,
        "policy {exact} vs optimum {best}"
    );
    assert!((0.6..0.9).contains(&exact), "success probability {exact}");

    let n = 20_000u32;
    let out = collect(
        env.as_mut(),
        &cfg(optimal(), n, false, 3),
        Default::default(),
        &mut |_| true,
    )
    .unwrap();
    let successes = out
        .dataset
        .episode_returns()
        .iter()
        .filter(|&&r| r > 0.0)
        .count() as f64;
    let rate = successes / n as f64;
    let sigma = (exact * (1.0 - exact) / n as f64).sqrt();
    assert!(
        (rate - exact).abs() < 4.0 * sigma,
        "simulated {rate} vs exact {exact} (σ {sigma})"
    );
}

#[test]
fn deterministic_lake_is_solved_in_the_shortest_path() {
    let mut env = make("FrozenLake-v1:4x4:deterministic").unwrap();
    let out = collect(
        env.as_mut(),
        &cfg(optimal(), 3, false, 0),
        Default::default(),
        &mut |_| true,
    )
    .unwrap();
    for ep in out.dataset.episodes() {
        assert_eq!(ep.len(), 6);
    }
    assert_eq!(out.dataset.episode_returns(), vec![1.0; 3]);
    let model = env.tabular().unwrap();
    let sol = value_iteration(model, &ValueIterationConfig::default()).unwrap();
    assert!(
        (sol.values[0] - 0.99f64.powi(5)).abs() < 1e-9,
        "V(start) = {}",
        sol.values[0]
    );
}

#[test]
fn the_paper_recipe_gives_five_successful_episodes() {
    let mut env = make("FrozenLake-v1:4x4:slippery").unwrap();
    let out = collect(
        env.as_mut(),
        &cfg(optimal(), 5, true, 0),
        Default::default(),
        &mut |_| true,
    )
    .unwrap();
    let ds = &out.dataset;
    assert_eq!(ds.episodes().len(), 5);
    assert_eq!(ds.episode_returns(), vec![1.0; 5]);
    assert!((30..=500).contains(&ds.len()), "{} rows", ds.len());
    assert!(out.attempts >= 5);
    assert_eq!(ds.meta().env, "FrozenLake-v1:4x4:slippery");
    assert_eq!(ds.meta().provenance.as_ref().unwrap().seed, Some(0));
}

#[test]
fn same_seed_same_dataset_other_seed_other_dataset() {
    let run = |seed| {
        let mut env = make("FrozenLake-v1:4x4:slippery").unwrap();
        let c = cfg(
            PolicySpec::Epsilon {
                epsilon: 0.3,
                value_iteration: Default::default(),
            },
            50,
            false,
            seed,
        );
        collect(env.as_mut(), &c, Default::default(), &mut |_| true)
            .unwrap()
            .dataset
    };
    assert_eq!(run(9), run(9));
    assert_ne!(run(9), run(10));
}

#[test]
fn hopeless_successful_only_collection_gives_up_with_a_clear_error() {
    let mut env = make("FrozenLake-v1:8x8:slippery").unwrap();
    let mut c = cfg(PolicySpec::Random, 5, true, 0);
    c.max_attempts = Some(5);
    let e = collect(env.as_mut(), &c, Default::default(), &mut |_| true)
        .unwrap_err()
        .to_string();
    assert!(e.contains("attempts") && e.contains("max_attempts"), "{e}");
}

#[test]
fn observer_can_interrupt() {
    let mut env = make("FrozenLake-v1:4x4:slippery").unwrap();
    let mut calls = 0;
    let r = collect(
        env.as_mut(),
        &cfg(PolicySpec::Random, 100, false, 0),
        Default::default(),
        &mut |_| {
            calls += 1;
            calls < 3
        },
    );
    assert!(matches!(r, Err(RlError::Interrupted)));
    assert_eq!(calls, 3);
}

#[test]
fn bad_configs_are_refused() {
    let mut env = make("FrozenLake-v1:4x4:slippery").unwrap();
    for c in [
        cfg(PolicySpec::Random, 0, false, 0),
        cfg(
            PolicySpec::Epsilon {
                epsilon: 1.5,
                value_iteration: Default::default(),
            },
            1,
            false,
            0,
        ),
        cfg(
            PolicySpec::Optimal {
                value_iteration: ValueIterationConfig {
                    gamma: 1.0,
                    ..Default::default()
                },
            },
            1,
            false,
            0,
        ),
    ] {
        assert!(matches!(
            collect(env.as_mut(), &c, Default::default(), &mut |_| true),
            Err(RlError::Config(_))
        ));
    }
}

#[test]
fn training_on_an_empty_dataset_is_an_error_not_a_panic() {
    // A bench defense that drops every row used to reach `Replay::sample` and panic on
    // an empty range.
    let ds = crate::collect::paper_frozenlake(0).unwrap();
    let meta = ds.meta().clone();
    let cols = o2o_datasets::Columns::with_capacity(&meta.observation_space, &meta.action_space, 0);
    let empty = o2o_datasets::Dataset::from_columns(cols, meta).unwrap();
    assert!(empty.is_empty());
    let tmp = tempfile::tempdir().unwrap();
    let dir = crate::o2o::RunDir::create(&tmp.path().join("run")).unwrap();
    let spec = crate::env::EnvSpec::parse("FrozenLake-v1:4x4:slippery").unwrap();
    let cfg = crate::train::TrainConfig::preset(
        crate::train::Preset::Quick,
        crate::train::OfflineAlgo::Cql,
    );
    let r = crate::o2o::run(
        &empty,
        &spec,
        &cfg,
        0,
        &dir,
        &serde_json::json!({}),
        &mut |_, _| true,
    );
    match r {
        Err(RlError::Config(m)) => assert!(m.contains("no rows"), "{m}"),
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("an empty dataset was trained on"),
    }
}
