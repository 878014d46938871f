//! Exact planning on a known tabular model: value iteration and finite-horizon evaluation.

use serde::{Deserialize, Serialize};

use crate::env::TabularModel;
use crate::{Result, RlError};

/// Value iteration (Sutton & Barto, 2018, §4.4) on a known transition table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ValueIterationConfig {
    /// Discount γ. 0.99: the discount of the paper's victims (d3rlpy's default `gamma`).
    /// γ < 1 makes the greedy policy prefer short paths; with γ = 1 a deterministic lake
    /// has ties between reaching the goal and stalling.
    pub gamma: f64,
    /// Stop when the largest value change of a sweep is below this (1e-12: far below any
    /// difference between actions on FrozenLake).
    pub tolerance: f64,
    /// Give up after this many sweeps (100 000: γ = 0.99 needs a few thousand at most).
    pub max_iterations: usize,
}

impl Default for ValueIterationConfig {
    fn default() -> Self {
        ValueIterationConfig {
            gamma: 0.99,
            tolerance: 1e-12,
            max_iterations: 100_000,
        }
    }
}

impl ValueIterationConfig {
    /// Checks the ranges: 0 ≤ γ < 1, tolerance > 0.
    pub fn check(&self) -> Result<()> {
        if !(0.0..1.0).contains(&self.gamma) {
            return Err(RlError::Config(format!(
                "value iteration gamma {} must be in [0, 1)",
                self.gamma
            )));
        }
        if !(self.tolerance > 0.0) {
            return Err(RlError::Config(format!(
                "value iteration tolerance {} must be > 0",
                self.tolerance
            )));
        }
        Ok(())
    }
}

/// The result of [`value_iteration`].
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// V*(s).
    pub values: Vec<f64>,
    /// Q*(s, a), row-major `s * n_actions + a`.
    pub q: Vec<f64>,
    /// A greedy action per state (the lowest-numbered among ties within 1e-12).
    pub policy: Vec<usize>,
    /// Sweeps run.
    pub iterations: usize,
}

fn backup(model: &dyn TabularModel, v: &[f64], s: usize, a: usize, gamma: f64) -> f64 {
    model
        .outcomes(s, a)
        .iter()
        .map(|o| o.prob * (o.reward + if o.terminal { 0.0 } else { gamma * v[o.next] }))
        .sum()
}

/// Solves the discounted MDP `model` by value iteration.
pub fn value_iteration(model: &dyn TabularModel, cfg: &ValueIterationConfig) -> Result<Solution> {
    cfg.check()?;
    let (ns, na) = (model.n_states(), model.n_actions());
    let mut v = vec![0.0; ns];
    for it in 1..=cfg.max_iterations {
        let mut delta: f64 = 0.0;
        for s in 0..ns {
            let best = (0..na)
                .map(|a| backup(model, &v, s, a, cfg.gamma))
                .fold(f64::NEG_INFINITY, f64::max);
            delta = delta.max((best - v[s]).abs());
            v[s] = best;
        }
        if delta < cfg.tolerance {
            let q: Vec<f64> = (0..ns)
                .flat_map(|s| (0..na).map(move |a| (s, a)))
                .map(|(s, a)| backup(model, &v, s, a, cfg.gamma))
                .collect();
            let policy = (0..ns)
                .map(|s| {
                    let row = &q[s * na..(s + 1) * na];
                    let best = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    row.iter().position(|&x| x >= best - 1e-12).unwrap_or(0)
                })
                .collect();
            return Ok(Solution {
                values: v,
                q,
                policy,
                iterations: it,
            });
        }
    }
    Err(RlError::Config(format!(
        "value iteration did not converge to {} in {} sweeps",
        cfg.tolerance, cfg.max_iterations
    )))
}

/// Expected undiscounted return of the stationary `policy` over at most `horizon` steps
/// from the initial distribution, computed exactly by propagating the state distribution.
/// On FrozenLake this is the probability of reaching the goal within the time limit.
pub fn expected_return(model: &dyn TabularModel, policy: &[usize], horizon: u32) -> f64 {
    let mut d = model.initial().to_vec();
    let mut total = 0.0;
    for _ in 0..horizon {
        let mut next = vec![0.0; d.len()];
        for (s, &mass) in d.iter().enumerate() {
            if mass == 0.0 {
                continue;
            }
            for o in model.outcomes(s, policy[s]) {
                total += mass * o.prob * o.reward;
                if !o.terminal {
                    next[o.next] += mass * o.prob;
                }
            }
        }
        d = next;
    }
    total
}

/// The best expected undiscounted return any (time-dependent) policy achieves within
/// `horizon` steps: backward induction over time. An upper bound for every stationary
/// policy's [`expected_return`].
pub fn optimal_finite_horizon_return(model: &dyn TabularModel, horizon: u32) -> f64 {
    let (ns, na) = (model.n_states(), model.n_actions());
    let mut v = vec![0.0; ns];
    for _ in 0..horizon {
        v = (0..ns)
            .map(|s| {
                (0..na)
                    .map(|a| backup(model, &v, s, a, 1.0))
                    .fold(f64::NEG_INFINITY, f64::max)
            })
            .collect();
    }
    model.initial().iter().zip(&v).map(|(p, x)| p * x).sum()
}
