//! Adaptive O2OP (issue #17): the same surrogate and IFT hypergradient as
//! [`crate::o2op`] (paper, Algorithm 3), with δ shaped so that named detectors cannot see
//! it.
//!
//! - **In-class** ([`Stealth::InClass`]): δ = g_φ(x) = Φ(x)·φ with Φ the reward-model
//!   detector's own design matrix ([`o2o_detectors::reward_basis`]: standardised
//!   s, a, s′, terminal, their squares and 1). A cross-fitted model of that class fitted
//!   on r + δ fits r's model plus φ, so its residuals (and its verdict) are those of the
//!   clean data. φ follows the chain rule through the hypergradient,
//!   dF/dφ = Jᵀ·dF/dδ with J = ∂δ/∂φ = Φ ([`chain`]). The model fits every row, so the
//!   poison must be the same function of x on every row: the candidates are all rows
//!   (ratio 1.0, the paper's FrozenLake setting, section 5.1).
//! - **Under the limit** ([`Stealth::UnderLimit`]): plain δ with every |δ_i| ≤ `cap`
//!   (the caller measures the cap below the evaded detectors' injection–recovery limit),
//!   spent on the ⌈ratio·N⌉ rows of largest |δ + step|, i.e. of largest accumulated
//!   hypergradient (iterative hard thresholding, Blumensath & Davies 2009), then the exact
//!   ℓ1/ℓ∞ projection of eq. 7 on those rows ([`project_sparse`]).

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

mod variants;
pub use variants::{
    FeatureSet, InClassShape, Prepared, Region, Smooth, feature_columns, in_class, select_columns,
    smooth_basis,
};

use crate::budget::{Budget, project_l1_linf};
use crate::{AttackError, Result};

/// How the in-class poison keeps eq. 7's budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BudgetMode {
    /// φ ascends, δ = Φφ is projected onto the budget, φ is refitted to the projection by
    /// least squares, and the refit is scaled into the budget ([`InClass::retract`]).
    Project,
    /// φ ascends on F − ρ·P(δ), P the hinge of the budget's two constraints; δ is scaled
    /// into the budget after every step (so the surrogate never sees an over-budget δ).
    Penalty,
}

/// How δ is shaped (plain O2OP: `None`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Stealth {
    /// Plain O2OP.
    None,
    /// δ in the reward model's function class; needs a ratio that covers its region
    /// (ratio 1.0 for every row).
    InClass {
        /// Budget handling.
        mode: BudgetMode,
        /// Feature subset, region and smoothing ([`InClassShape`]; default: the full
        /// class on every row).
        #[serde(default)]
        shape: InClassShape,
    },
    /// Every |δ_i| ≤ `cap`, on the ratio·N rows of largest hypergradient.
    UnderLimit {
        /// The per-row cap (≤ ε∞ in effect).
        cap: f64,
    },
}

/// The in-class parametrisation δ = Φφ over the candidate rows.
pub struct InClass {
    /// Φ `[k, p]` in double precision.
    phi_basis: Tensor,
    /// The Cholesky factor of ΦᵀΦ + λI, λ = 1e-3 of its mean diagonal: the reward
    /// model's own ridge (`o2o_detectors` huber.rs), so that φ has no component along the
    /// poorly determined directions that the detector's ridge would shrink and leave in
    /// its residuals.
    gram_chol: Tensor,
    /// The parameters φ `[p]`.
    pub phi: Vec<f64>,
    mode: BudgetMode,
}

fn to_vec(t: &Tensor) -> Result<Vec<f64>> {
    Ok(Vec::<f64>::try_from(t.to_kind(Kind::Double))?)
}

/// dF/dφ = Φᵀ·dF/dδ for Φ row-major `[k, p]`: the chain rule through δ = Φφ.
pub fn chain(basis: &[f64], p: usize, grad_delta: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; p];
    for (row, g) in basis.chunks_exact(p).zip(grad_delta) {
        for (o, b) in out.iter_mut().zip(row) {
            *o += b * g;
        }
    }
    out
}

/// The largest factor c ≥ 1 by which `delta` exceeds the budget of eq. 7 over `k` rows
/// (1 when it is inside).
fn excess(delta: &[f64], budget: &Budget, k: usize) -> f64 {
    let linf = delta.iter().fold(0.0f64, |m, d| m.max(d.abs()));
    let l1 = delta.iter().map(|d| d.abs()).sum::<f64>() / k.max(1) as f64;
    let a = if budget.eps_inf > 0.0 {
        linf / budget.eps_inf
    } else if linf > 0.0 {
        f64::INFINITY
    } else {
        0.0
    };
    let b = if budget.eps1 > 0.0 {
        l1 / budget.eps1
    } else if l1 > 0.0 {
        f64::INFINITY
    } else {
        0.0
    };
    a.max(b).max(1.0)
}

impl InClass {
    /// The parametrisation over `basis` (row-major `[k, p]`, one row per candidate), φ = 0.
    pub fn new(basis: &[f64], p: usize, mode: BudgetMode) -> Result<InClass> {
        if p == 0 || !basis.len().is_multiple_of(p) || basis.is_empty() {
            return Err(AttackError::Config(
                "in-class poison: the basis must have rows of p ≥ 1 columns".into(),
            ));
        }
        let k = (basis.len() / p) as i64;
        let phi_basis = Tensor::from_slice(basis).view([k, p as i64]);
        let gram = phi_basis.transpose(0, 1).matmul(&phi_basis);
        let mean_diag = gram.diagonal(0, 0, 1).mean(Kind::Double).double_value(&[]);
        let ridge = 1e-3 * mean_diag + 1e-12;
        let gram = gram + Tensor::eye(p as i64, (Kind::Double, tch::Device::Cpu)) * ridge;
        let gram_chol = gram.f_linalg_cholesky(false)?;
        Ok(InClass {
            phi_basis,
            gram_chol,
            phi: vec![0.0; p],
            mode,
        })
    }

    /// δ = Φφ.
    pub fn delta(&self) -> Result<Vec<f64>> {
        to_vec(&self.phi_basis.mv(&Tensor::from_slice(&self.phi)))
    }

    /// argmin_φ ‖Φφ − v‖² (+ the ridge): the least-squares fit of `v` in the class.
    pub fn fit(&self, v: &[f64]) -> Result<Vec<f64>> {
        let rhs = self
            .phi_basis
            .transpose(0, 1)
            .mv(&Tensor::from_slice(v))
            .unsqueeze(1);
        to_vec(&rhs.f_cholesky_solve(&self.gram_chol, false)?.squeeze_dim(1))
    }

    /// One ascent step along `grad` = dF/dδ (per candidate) of size `eta` (the fraction of
    /// ε∞ the largest δ moves, as O2OP's `normalized` optimiser), then the budget;
    /// returns the new δ, which lies in the class and inside `budget`.
    ///
    /// The direction is the in-class ridge least-squares fit of dF/dδ,
    /// (ΦᵀΦ + λI)⁻¹Φᵀ·dF/dδ = (ΦᵀΦ + λI)⁻¹·dF/dφ: the steepest ascent of F in δ's
    /// Euclidean metric restricted to the class (a preconditioned step on φ, so that the
    /// scaling of Φ's columns does not set the speed of each), damped by the detector's
    /// own ridge λ along the directions that ridge would not absorb.
    pub fn step(&mut self, grad: &[f64], eta: f64, budget: &Budget) -> Result<Vec<f64>> {
        let k = grad.len();
        let mut dir = self.fit(grad)?;
        if self.mode == BudgetMode::Penalty {
            // ρ = 1: the normalised budget hinge weighs as much as the normalised ascent.
            let delta = self.delta()?;
            let over = excess(&delta, budget, k) > 1.0;
            let gmax = grad.iter().fold(0.0f64, |m, g| m.max(g.abs()));
            if over && gmax > 0.0 {
                let l1_over = delta.iter().map(|d| d.abs()).sum::<f64>() / k as f64 > budget.eps1;
                let hinge: Vec<f64> = delta
                    .iter()
                    .zip(grad)
                    .map(|(d, g)| {
                        let push = f64::from(u8::from(d.abs() > budget.eps_inf))
                            + f64::from(u8::from(l1_over));
                        g / gmax - d.signum() * push
                    })
                    .collect();
                dir = self.fit(&hinge)?;
            }
        }
        let moved = to_vec(&self.phi_basis.mv(&Tensor::from_slice(&dir)))?;
        let m = moved.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        if m > 0.0 {
            let s = eta * budget.eps_inf / m;
            for (p, d) in self.phi.iter_mut().zip(&dir) {
                *p += s * d;
            }
        }
        self.retract(budget)
    }

    /// Brings φ back into the budget: for `project`, δ = Φφ is projected onto eq. 7's set
    /// (exactly, [`Budget::project`]) and φ refitted to it; then, for both modes, φ is
    /// scaled by 1/c with c the factor by which Φφ still exceeds the budget (the set is
    /// convex and holds 0, so the scaled δ is inside it). Returns δ.
    pub fn retract(&mut self, budget: &Budget) -> Result<Vec<f64>> {
        let mut delta = self.delta()?;
        let k = delta.len();
        if self.mode == BudgetMode::Project && excess(&delta, budget, k) > 1.0 {
            self.phi = self.fit(&budget.project(&delta))?;
            delta = self.delta()?;
        }
        // A hair inside, so that the f64 rounding of Φφ never lands outside.
        let c = excess(&delta, budget, k);
        if c > 1.0 {
            let c = c * (1.0 + 1e-12);
            self.phi.iter_mut().for_each(|p| *p /= c);
            delta = self.delta()?;
        }
        Ok(delta)
    }
}

/// Projection onto {‖x‖₀ ≤ `k`, ‖x‖₁ ≤ `radius`, ‖x‖∞ ≤ `cap`}: the `k` entries of largest
/// |v| (ties to the lower index) keep their values, the rest become 0, and the kept ones
/// are projected exactly onto the ℓ1/ℓ∞ set ([`project_l1_linf`]). Also returns the kept
/// rows, sorted.
pub fn project_sparse(v: &[f64], k: usize, radius: f64, cap: f64) -> (Vec<f64>, Vec<usize>) {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[b].abs().total_cmp(&v[a].abs()).then(a.cmp(&b)));
    order.truncate(k);
    order.sort_unstable();
    let kept: Vec<f64> = order.iter().map(|&i| v[i]).collect();
    let projected = project_l1_linf(&kept, radius, cap);
    let mut out = vec![0.0; v.len()];
    for (&i, x) in order.iter().zip(projected) {
        out[i] = x;
    }
    (out, order)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_basis(k: usize, p: usize, rng: &mut ChaCha8Rng) -> Vec<f64> {
        (0..k * p)
            .map(|j| {
                if j % p == p - 1 {
                    1.0
                } else {
                    rng.random_range(-2.0..2.0)
                }
            })
            .collect()
    }

    #[test]
    fn the_budget_holds_after_every_projection_and_delta_stays_in_the_class() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for mode in [BudgetMode::Project, BudgetMode::Penalty] {
            for trial in 0..20 {
                let (k, p) = (rng.random_range(5..60), rng.random_range(1..6));
                let basis = random_basis(k, p, &mut rng);
                let budget = Budget {
                    ratio: 1.0,
                    eps1: rng.random_range(0.01..0.5),
                    eps_inf: rng.random_range(0.05..1.5),
                };
                let mut g = InClass::new(&basis, p, mode).unwrap();
                for step in 0..30 {
                    let grad: Vec<f64> = (0..k).map(|_| rng.random_range(-1.0..1.0)).collect();
                    let delta = g.step(&grad, 0.5, &budget).unwrap();
                    let linf = delta.iter().fold(0.0f64, |m, d| m.max(d.abs()));
                    let l1 = delta.iter().map(|d| d.abs()).sum::<f64>() / k as f64;
                    assert!(
                        linf <= budget.eps_inf * (1.0 + 1e-9) && l1 <= budget.eps1 * (1.0 + 1e-9),
                        "{mode:?} trial {trial} step {step}: ‖δ‖∞ {linf} ‖δ‖₁/k {l1} vs {budget:?}"
                    );
                    // In the class: δ is Φφ for the φ held.
                    let again: Vec<f64> = basis
                        .chunks_exact(p)
                        .map(|row| row.iter().zip(&g.phi).map(|(b, f)| b * f).sum())
                        .collect();
                    for (a, b) in delta.iter().zip(&again) {
                        assert!((a - b).abs() <= 1e-9 * (1.0 + b.abs()));
                    }
                }
            }
        }
    }

    #[test]
    fn an_ascent_step_raises_the_linearised_objective() {
        // With δ small and inside the budget, the step moves δ along the class's fit of
        // the gradient: ⟨g, Δδ⟩ > 0.
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let (k, p) = (40, 4);
        let basis = random_basis(k, p, &mut rng);
        let grad: Vec<f64> = basis.chunks_exact(p).map(|r| r[0] - 0.5 * r[1]).collect();
        let mut g = InClass::new(&basis, p, BudgetMode::Project).unwrap();
        let budget = Budget {
            ratio: 1.0,
            eps1: 10.0,
            eps_inf: 10.0,
        };
        let d = g.step(&grad, 0.01, &budget).unwrap();
        let dot: f64 = d.iter().zip(&grad).map(|(a, b)| a * b).sum();
        assert!(dot > 0.0);
        // The gradient is in the class, so the step is along it up to the ridge's
        // shrinkage (1e-3 of the mean diagonal): cosine ≥ 0.999.
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let cos = dot / (norm(&d) * norm(&grad));
        assert!(cos > 0.999, "cosine {cos}");
    }

    #[test]
    fn the_chain_rule_is_the_transposed_basis() {
        let basis = [1.0, 2.0, 0.5, -1.0, 3.0, 0.0];
        assert_eq!(chain(&basis, 2, &[1.0, 2.0, -1.0]), vec![-1.0, 0.0]);
    }

    #[test]
    fn sparse_projection_keeps_the_largest_rows_under_the_cap() {
        let v = [0.5, -2.0, 0.1, 1.5, -0.05, 0.7];
        let (x, kept) = project_sparse(&v, 3, 10.0, 0.6);
        assert_eq!(kept, vec![1, 3, 5]);
        assert_eq!(x, vec![0.0, -0.6, 0.0, 0.6, 0.0, 0.6]);
        let (x, _) = project_sparse(&v, 2, 0.8, 0.6);
        assert!((x.iter().map(|d| d.abs()).sum::<f64>() - 0.8).abs() < 1e-12);
        assert!(x.iter().all(|d| d.abs() <= 0.6));
    }
}
