//! The null model of a replay residual, fitted on the dataset itself.
//!
//! Residuals are measured in float32 units of the stored value, u = |Δ| / (ε₃₂·(1 + |x|)):
//! a row of the tool's own data replayed from its `f32` observation is off by rounding
//! only (measured on 7011 random Hopper-v5 rows against Gymnasium 1.4.0's own stepping:
//! reward |Δ| ≤ 2.2e-7, next observation ≤ 1.0e-6, i.e. u ≲ 1), while data from another
//! simulator (another MuJoCo version, a 2 % heavier torso: reward |Δ| ~ 1e-3) is off by
//! the model mismatch on every row.
//!
//! The noise scale is fitted robustly, σ = max(1, 1.4826 · median(u)) (the median has a
//! 50 % breakdown point, so the poisoned minority cannot move it; 1.4826 makes it the
//! standard deviation of a normal), floored at one float32 unit. The tail is Student-t
//! with 3 degrees of freedom, P(|T₃| ≥ u/σ): the residual of a mismatched simulator is
//! heavier-tailed than a normal one (contacts), and a widened null must not flag clean
//! rows. A version mismatch thus widens σ instead of flagging rows.

use serde_json::json;

use crate::stats::{median, quantile, t3_two_sided};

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

impl Null {
    /// P(|T₃| ≥ u/σ).
    pub fn p_value(&self, units: f64) -> f64 {
        t3_two_sided(units / self.scale)
    }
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
}
