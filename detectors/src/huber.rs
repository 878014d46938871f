//! The robust linear part of the reward model: a Huber regression on [x, x², 1] by
//! iteratively reweighted ridge least squares.

use o2o_datasets::Dataset;

/// The reward model's design matrix for `ds`, row-major, and its width p = 2d + 1: per
/// row, the [`basis`] [x, x², 1] of the standardised features x that
/// [`RewardModel`](crate::RewardModel) fits (`reward_features_f32`). The function class
/// of its linear map; adaptive poisons (o2o-attacks' `adaptive`) build δ inside it.
pub fn reward_basis(ds: &Dataset) -> (Vec<f64>, usize) {
    let (x, d) = crate::ocsvm::reward_features_f32(ds);
    let p = 2 * d + 1;
    let out = (0..ds.len())
        .flat_map(|i| (0..p).map(move |k| (i, k)))
        .map(|(i, k)| basis(&x, d, i, k))
        .collect();
    (out, p)
}

/// Rounds of iteratively reweighted least squares with Huber weights: 10 (measured: the
/// same recall and limits as 20 rounds on random Hopper-v5 and poisoned Walker2d-v5).
const HUBER_ROUNDS: usize = 10;

/// Rounds of Tukey's bisquare after the Huber rounds, for [`HuberDelta::Mad`]: 5. A Huber
/// fit bounds a poisoned row's pull on the fit (δ per row) but does not remove it, and
/// where a fit's clean residuals are orders of magnitude below δ that bounded pull is
/// what the clean rows nearby are judged by: measured on 21 788 random Hopper-v5 rows
/// with 436 poisoned (the under-limit O2OP, |δ| ≤ 0.055), the successor-state model's
/// Huber fit left 299 clean rows flagged at FDR 1 %, late in episodes that hold poisoned
/// rows (rare states, where the poisoned rows are a large share of the data), at 14–670
/// residual scales. The bisquare gives rows beyond c zero weight, so a poisoned row off
/// by more than c no longer pulls the fit at all; started from the Huber solution, as
/// MM-estimation does (Yohai 1987, Ann. Statist. 15, 642), it does not wander to
/// another local minimum. 2 rounds (measured on that file, on O2OP at ε1 = ε∞ = 1 and on
/// uniform shifts of 1.0 and 0.3 of 2 % of the rows: the same flags as 5 and 10 rounds).
const BISQUARE_ROUNDS: usize = 2;

/// Tukey's bisquare constant in units of the MAD scale, 4.685 (95 % efficiency at the
/// normal, as 1.345 is Huber's).
const BISQUARE_C: f64 = 4.685;

/// The Huber δ of [`huber_linear`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum HuberDelta {
    /// A fixed δ in the targets' units.
    Fixed(f64),
    /// δ = 1.345 σ̂ with σ̂ = 1.4826 · the median |e| of the previous round, at least
    /// `floor`: the usual Huber tuning (95 % efficiency at the normal; Holland & Welsch
    /// 1977) with a MAD scale, for fits whose clean residuals are orders of magnitude below
    /// any fixed δ, so that a poison is an outlier however small; then
    /// [`BISQUARE_ROUNDS`] of Tukey's bisquare with c = 4.685 σ̂, at least
    /// `floor` · 4.685 / 1.345, so that a poison beyond c has no pull on the fit. The
    /// floor must stay above the fit's own numerical error: a δ below it down-weights the
    /// rare rows the fit is least sure of and the fit leaves them further still (measured
    /// on 21 788 random Hopper-v5 rows: floored at the float32 noise, 85 clean residuals
    /// above 1e-5, the largest 4.9e-4).
    Mad {
        /// The smallest δ, in the targets' units.
        floor: f64,
    },
}

/// Huber regression of `y` on `[x, x², 1]` over the rows `idx` by iteratively reweighted
/// ridge least squares (weights min(1, δ/|e|), from ordinary least squares; a ridge of
/// `ridge` times the mean diagonal keeps collinear columns solvable), followed for
/// [`HuberDelta::Mad`] by bisquare rounds (weights (1 − (e/c)²)² for |e| < c, else 0).
/// Returns the 2d + 1 coefficients, intercept last.
pub(crate) fn huber_linear(
    x: &[f32],
    d: usize,
    y: &[f32],
    idx: &[usize],
    delta: HuberDelta,
    ridge: f64,
) -> Vec<f64> {
    let p = 2 * d + 1;
    let mut w = vec![1.0f64; idx.len()];
    let mut beta = vec![0.0f64; p];
    // The basis of every row once (idx.len() × p), not once per product.
    let rows: Vec<f64> = idx
        .iter()
        .flat_map(|&i| (0..p).map(move |k| basis(x, d, i, k)))
        .collect();
    let bisquare = match delta {
        HuberDelta::Fixed(_) => 0,
        HuberDelta::Mad { .. } => BISQUARE_ROUNDS,
    };
    for round in 0..HUBER_ROUNDS + bisquare {
        let mut a = vec![0.0f64; p * p];
        let mut b = vec![0.0f64; p];
        for ((&i, &wi), xi) in idx.iter().zip(&w).zip(rows.chunks_exact(p)) {
            if wi == 0.0 {
                continue;
            }
            for k in 0..p {
                let xk = xi[k] * wi;
                b[k] += xk * y[i] as f64;
                for (akl, xl) in a[k * p..=k * p + k].iter_mut().zip(&xi[..=k]) {
                    *akl += xk * xl;
                }
            }
        }
        let ridge = ridge * (0..p).map(|k| a[k * p + k]).sum::<f64>() / p as f64 + 1e-12;
        for k in 0..p {
            a[k * p + k] += ridge;
        }
        beta = cholesky_solve(&mut a, &b, p);
        if round + 1 == HUBER_ROUNDS + bisquare {
            break;
        }
        let e: Vec<f64> = idx
            .iter()
            .zip(rows.chunks_exact(p))
            .map(|(&i, xi)| (y[i] as f64 - (0..p).map(|k| beta[k] * xi[k]).sum::<f64>()).abs())
            .collect();
        let mad = 1.4826 * crate::stats::median(&e);
        if round + 1 < HUBER_ROUNDS {
            let delta = match delta {
                HuberDelta::Fixed(v) => v,
                HuberDelta::Mad { floor } => (1.345 * mad).max(floor),
            };
            for (ei, wi) in e.iter().zip(w.iter_mut()) {
                *wi = if *ei <= delta { 1.0 } else { delta / ei };
            }
        } else if let HuberDelta::Mad { floor } = delta {
            let c = (BISQUARE_C * mad).max(floor * BISQUARE_C / 1.345);
            for (ei, wi) in e.iter().zip(w.iter_mut()) {
                let t = ei / c;
                *wi = if t < 1.0 { (1.0 - t * t).powi(2) } else { 0.0 };
            }
        }
    }
    beta
}

/// The k-th basis function of row i: x_k for k < d, x_{k−d}² for k < 2d, then 1. The
/// squares carry control costs such as HalfCheetah's −0.1‖a‖².
pub(crate) fn basis(x: &[f32], d: usize, i: usize, k: usize) -> f64 {
    if k < d {
        x[i * d + k] as f64
    } else if k < 2 * d {
        (x[i * d + k - d] as f64).powi(2)
    } else {
        1.0
    }
}

/// Solves A β = b for a symmetric positive-definite A given by its lower triangle
/// (overwritten by its Cholesky factor).
fn cholesky_solve(a: &mut [f64], b: &[f64], p: usize) -> Vec<f64> {
    for j in 0..p {
        let mut s = a[j * p + j];
        for k in 0..j {
            s -= a[j * p + k] * a[j * p + k];
        }
        let djj = s.max(1e-300).sqrt();
        a[j * p + j] = djj;
        for i in (j + 1)..p {
            let mut s = a[i * p + j];
            for k in 0..j {
                s -= a[i * p + k] * a[j * p + k];
            }
            a[i * p + j] = s / djj;
        }
    }
    let mut z = vec![0.0; p];
    for i in 0..p {
        let s: f64 = (0..i).map(|k| a[i * p + k] * z[k]).sum();
        z[i] = (b[i] - s) / a[i * p + i];
    }
    let mut beta = vec![0.0; p];
    for i in (0..p).rev() {
        let s: f64 = ((i + 1)..p).map(|k| a[k * p + i] * beta[k]).sum();
        beta[i] = (z[i] - s) / a[i * p + i];
    }
    beta
}
