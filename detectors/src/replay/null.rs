//! The null model of a replay residual, fitted on the dataset itself.
//!
//! A row's residual is measured in its own noise units, u = |Δ| / (ε₃₂·(1 + |x|) + s):
//! the float32 rounding of the stored value x, plus s, how far float32 rounding of the
//! observation the replay started from moves the outcome (the replay from a corner of
//! the rounding cell, [`super::mujoco`]; 0 when the row replays from its `qpos`/`qvel`).
//! Measured against Gymnasium 1.4.0's own stepping (random policy, replay from the
//! float32 observation): Hopper-v5, 11 331 rows: u ≤ 0.72 on the reward, ≤ 1.2 on the
//! next observation; HalfCheetah-v5, 10 000 rows: ≤ 7.8 and ≤ 42 (without s: 47 and
//! 836, its contacts amplify rounding up to 200× the median). Data from another
//! simulator (a 2 % heavier Hopper torso: reward |Δ| ~ 1e-3, u ~ 3000) are off by the
//! mismatch on every row.
//!
//! The noise scale is fitted robustly, σ = max(1, 1.4826 · median(u)) (the median has a
//! 50 % breakdown point, so a poisoned minority cannot move it; 1.4826 makes it the
//! standard deviation of a normal), floored at one noise unit. The tail is Student-t
//! with 3 degrees of freedom, P(|T₃| ≥ u/σ): the residuals are heavier-tailed than a
//! normal (contacts; HalfCheetah's max is 40 σ), and a widened null must not flag clean
//! rows. A version mismatch thus widens σ instead of flagging rows; the price is power:
//! at n rows a single poisoned row needs u/σ ≳ (3.3 n / q)^(1/3) to pass Benjamini–
//! Hochberg at level q (≈ 690 at a million rows and q = 1 %), many poisoned rows far less.
//!
//! **A poison on most rows** moves the median too, and would widen the reward's null
//! until nothing is flagged. What tells it from another simulator is the next
//! observation: a simulator mismatch moves both residuals (the reward pays Δx / dt,
//! whose error is the velocity error the next observation shows, in the same float32
//! units), while a reward poison leaves the next observations at float noise. So when
//! the next observation's fitted scale is at most [`AT_FLOAT_NOISE`] units and the
//! reward's is at least [`TAMPER_FACTOR`] times it, the data are the simulator's and
//! their rewards are not: the detector reports a dataset-level finding ([`tampering`]),
//! and judges every row's reward against the float-noise null (σ = the next
//! observation's fitted scale, floored at one unit) instead of the fitted one, so that
//! each row whose reward is off the replay beyond rounding is flagged.
//!
//! **A row reproduced from its state.** The t₃ tail is for residuals that simulation
//! can amplify (contacts, a rounded starting state, another simulator). A row replayed
//! from its own `qpos`/`qvel` whose next observation comes back within
//! [`REPRODUCED_NEXT_UNITS`] of the stored one has no such noise left: the step was
//! simulated again from the same state, and the stored reward differs from the replayed
//! one only by its float32 rounding: at most half a unit (ulp(r)/2 ≤ ε₃₂·|r|/2; measured
//! on the tool's own random data, every row: 0.33 on Hopper-v5's 21 788, 0.30 on
//! Walker2d-v5's 21 150, 0.33 on HalfCheetah-v5's 50 000; next observations ≤ 0.47).
//! While the null is at its one-unit floor (the rewards of the data replay to rounding,
//! or [`tampering`] put them on the float-noise null), such a row's reward is judged by
//! a normal whose σ is that bound, [`ROUNDING_BOUND_UNITS`] ([`Null::reward_p_value`]):
//! every residual the rounding can leave has p ≥ 0.32, so the p-value is valid whatever
//! the rounding's distribution under the bound. A single row is then flagged from about
//! 3 units at 20 000 rows' Benjamini–Hochberg cut (≈ 1e-6 on Hopper's rewards, against
//! the t₃ tail's ≈ 190 units). A simulator mismatch moves the next observation of every
//! step it touches, which puts that row back on the t₃ tail.

use serde_json::json;

use crate::stats::{median, normal_two_sided, quantile, t3_two_sided};

/// Rows whose p-value under a null is below this get a reason.
pub(super) const REASON_P: f64 = 1e-3;

/// A fitted null: the scale of the residual in float32 units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Null {
    /// σ in float32 units (≥ 1).
    pub scale: f64,
    /// 1.4826 · median(u) before the floor.
    pub fitted: f64,
}

/// Fits the null on the residuals `units` (float32 units, finite, ≥ 0).
pub(super) fn fit(units: &[f64]) -> Null {
    let fitted = 1.4826 * median(units);
    let fitted = if fitted.is_finite() { fitted } else { 0.0 };
    Null {
        scale: fitted.max(1.0),
        fitted,
    }
}

/// The next observation's fitted scale, in float32 units, up to which it "replays to
/// float noise": 10. Measured: the tool's own Hopper-v5 data give 0.27 from the state
/// columns, and Gymnasium's data replayed from observations stay below 1.2 units on every
/// row (HalfCheetah's contacts: 42 at the largest, far less at the median), while a 2 %
/// heavier torso gives thousands.
pub(super) const AT_FLOAT_NOISE: f64 = 10.0;

/// How many times the next observation's scale (floored at one unit) the reward's fitted
/// scale must be for a finding: 100. On the simulator's own data the two agree within a
/// few times (reward 0.1, next observation 0.27 units on Hopper-v5), and a simulator
/// mismatch moves both; O2OP on every Hopper-v5 row gives 3.9e5.
pub(super) const TAMPER_FACTOR: f64 = 100.0;

/// Whether the fitted nulls say "rewards tampered on most rows": next observations at
/// float noise, rewards [`TAMPER_FACTOR`] times further off.
pub(super) fn tampering(reward: Null, next: Null) -> bool {
    next.fitted <= AT_FLOAT_NOISE && reward.fitted >= TAMPER_FACTOR * next.fitted.max(1.0)
}

/// The reward's null under [`tampering`]: the float-noise scale the next observations
/// replay to (at least one unit); `fitted` keeps the reward's own fitted scale.
pub(super) fn float_noise_null(reward: Null, next: Null) -> Null {
    Null {
        scale: next.fitted.max(1.0),
        fitted: reward.fitted,
    }
}

/// Next-observation residual, in float32 units, up to which a row replayed from its
/// state columns counts as reproduced (see the module documentation): 2, four times the
/// half unit of float32 rounding that an exact replay leaves (the tool's own data on the
/// three tasks: every row ≤ 0.47).
pub(super) const REPRODUCED_NEXT_UNITS: f64 = 2.0;

/// The most float32 rounding can move a stored value, in float32 units (ulp(x)/2 ≤
/// ε₃₂·|x|/2 < ε₃₂·(1 + |x|)/2): the σ of a reproduced row's reward null.
pub(super) const ROUNDING_BOUND_UNITS: f64 = 0.5;

impl Null {
    /// P(|T₃| ≥ u/σ).
    pub fn p_value(&self, units: f64) -> f64 {
        t3_two_sided(units / self.scale)
    }

    /// The p-value of a reward residual of `units`: for a row `reproduced` from its state
    /// while this null is at the one-unit floor, P(|Z| ≥ u / [`ROUNDING_BOUND_UNITS`])
    /// (its only noise is the float32 rounding of the stored reward); else
    /// [`Null::p_value`].
    pub fn reward_p_value(&self, units: f64, reproduced: bool) -> f64 {
        if self.rounding_tail(reproduced) {
            normal_two_sided(units / ROUNDING_BOUND_UNITS)
        } else {
            self.p_value(units)
        }
    }

    /// Whether [`Null::reward_p_value`] judges a row (`reproduced` or not) by the float32
    /// rounding bound rather than by this null's t₃ tail.
    pub fn rounding_tail(&self, reproduced: bool) -> bool {
        reproduced && self.scale <= 1.0
    }
}

/// Whether a row replayed `from_state` with its next observation `next_units` off the
/// replay was reproduced (see the module documentation).
pub(super) fn reproduced(from_state: bool, next_units: f64) -> bool {
    from_state && next_units <= REPRODUCED_NEXT_UNITS
}

/// p50, p99 and max of the absolute residuals `abs`, with the fitted scale.
pub(super) fn quantiles(abs: &[f64], fitted: Option<Null>) -> serde_json::Value {
    if abs.is_empty() {
        return serde_json::Value::Null;
    }
    let max = abs.iter().copied().fold(0.0f64, f64::max);
    let (scale, fit) = (fitted.map(|n| n.scale), fitted.map(|n| n.fitted));
    json!({
        "p50": quantile(abs, 0.5),
        "p99": quantile(abs, 0.99),
        "max": max,
        "noise_scale_f32_units": scale,
        "fitted_f32_units": fit,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_scale_ignores_a_poisoned_minority_and_is_floored_at_one_unit() {
        let mut u: Vec<f64> = (0..1000).map(|i| 100.0 + (i % 7) as f64).collect();
        let clean = fit(&u).scale;
        for x in u.iter_mut().take(300) {
            *x = 1e6;
        }
        let poisoned = fit(&u).scale;
        // 30 % of rows moved by 1e4 σ: the median moves to another clean order statistic.
        assert!((poisoned / clean - 1.0).abs() < 0.1, "{clean} {poisoned}");
        assert_eq!(fit(&[0.0, 0.1, 0.2]).scale, 1.0);
        let n = fit(&[0.0, 0.1, 0.2]);
        assert!(n.p_value(1e4) < 1e-11 && n.p_value(0.5) > 0.5);
    }

    #[test]
    fn only_rewards_far_off_with_next_observations_at_float_noise_are_tampering() {
        let null = |fitted: f64| Null {
            scale: fitted.max(1.0),
            fitted,
        };
        // The tool's own data; a poison on every row; another simulator (both moved).
        assert!(!tampering(null(0.1), null(0.27)));
        assert!(tampering(null(3.9e5), null(0.27)));
        assert!(!tampering(null(3000.0), null(2e4)));
        // Next observations a little off: the reward must be 100× further.
        assert!(!tampering(null(500.0), null(8.0)));
        assert!(tampering(null(900.0), null(8.0)));
        let f = float_noise_null(null(3.9e5), null(0.27));
        assert_eq!((f.scale, f.fitted), (1.0, 3.9e5));
    }

    #[test]
    fn a_reproduced_row_at_the_floor_is_judged_by_the_rounding_tail() {
        let floor = fit(&[0.1, 0.2, 0.3]);
        let wide = fit(&[30.0, 40.0, 50.0]);
        assert!(reproduced(true, 0.4) && !reproduced(true, 3.0) && !reproduced(false, 0.0));
        // Rounding (≤ 0.5 unit) is no evidence on either tail.
        assert!(floor.reward_p_value(0.5, true) > 0.31 && floor.p_value(0.5) > 0.6);
        // Four units: far out for a reproduced row, not for the heavy tail.
        assert!(floor.reward_p_value(4.0, true) < 1e-14);
        assert!(floor.reward_p_value(4.0, false) > 0.02);
        assert_eq!(floor.reward_p_value(4.0, false), floor.p_value(4.0));
        // A widened null keeps the heavy tail, reproduced or not.
        assert_eq!(wide.reward_p_value(600.0, true), wide.p_value(600.0));
    }
}
