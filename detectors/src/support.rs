//! Reward support: when nearly all rewards take a few discrete values (FrozenLake's
//! {0, 1}), rows off that support are suspicious.
//!
//! Null model of a clean row (model-based p-value, DESIGN.md): a few-valued reward is a
//! designer's constant, and designer constants are short decimals (0, 1, −1, 0.5, −100).
//! Let D be the most significant digits any support value needs (1 for {0, 1}). A clean
//! reward needing k > D + 1 significant digits (the shortest decimal that reads back as
//! the same f32) has probability at most 10^−(k − D − 1) under the model: each further
//! digit a constant would need is ten times less likely. A poison δ drawn from a
//! continuous range gives a value that needs 7–9 digits, hence p ≈ 1e-6 … 1e-8, below the
//! Benjamini–Hochberg threshold even on a 195-row dataset; rows on the support and
//! off-support short decimals (a sign-flipped −1) get p = 1 (the latter with a reason).
//! A task whose rare rewards are long decimals by design (a shaped bonus on ≤ 10 % of the
//! rows) breaks the model: leave `support` out for it.

use std::collections::HashMap;

use o2o_datasets::Dataset;
use serde::{Deserialize, Serialize};

use crate::{Detector, Progress, Result, Scores};

/// Settings of [`RewardSupport`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardSupport {
    /// At most this many values form a "discrete support": 8 (sparse-reward tasks have 2–3).
    pub max_values: usize,
    /// The support must hold at least this fraction of the rows: 0.9.
    pub coverage: f64,
}

impl Default for RewardSupport {
    fn default() -> Self {
        RewardSupport {
            max_values: 8,
            coverage: 0.9,
        }
    }
}

/// Significant decimal digits of the shortest decimal that reads back as `x` (Rust's
/// `{:e}` prints exactly that): 1 for 0, 1, −100; 2 for 0.25; 7–9 for most of the rest.
pub fn significant_digits(x: f32) -> u32 {
    let s = format!("{:e}", x.abs());
    let mantissa = s.split('e').next().unwrap_or("");
    mantissa
        .chars()
        .filter(|c| c.is_ascii_digit())
        .count()
        .max(1) as u32
}

impl Detector for RewardSupport {
    fn name(&self) -> &'static str {
        "support"
    }

    fn score_with_progress(&self, ds: &Dataset, _progress: Progress<'_>) -> Result<Scores> {
        let r = ds.reward();
        let n = r.len();
        let mut counts: HashMap<u32, usize> = HashMap::new();
        for x in r {
            *counts.entry(x.to_bits()).or_default() += 1;
        }
        let mut by_count: Vec<(u32, usize)> = counts.iter().map(|(k, c)| (*k, *c)).collect();
        // Most frequent first; ties by value so that the support does not depend on hashing.
        by_count.sort_unstable_by(|a, b| {
            b.1.cmp(&a.1)
                .then(f32::from_bits(a.0).total_cmp(&f32::from_bits(b.0)))
        });
        let top: usize = by_count.iter().take(self.max_values).map(|v| v.1).sum();
        if n == 0 || (top as f64) < self.coverage * n as f64 {
            return Ok(Scores::skipped(
                self.name(),
                n,
                format!(
                    "rewards are not concentrated on ≤ {} values",
                    self.max_values
                ),
            ));
        }
        // The support: the most frequent values up to the coverage (a value seen once
        // outside them is not part of it).
        let mut support: Vec<f32> = Vec::new();
        let mut held = 0usize;
        for &(bits, c) in by_count.iter().take(self.max_values) {
            if held as f64 >= self.coverage * n as f64 && c < 2 {
                break;
            }
            support.push(f32::from_bits(bits));
            held += c;
        }
        let digits = support
            .iter()
            .map(|&v| significant_digits(v))
            .max()
            .unwrap_or(1);
        let mut out = Scores::new(self.name(), n);
        for i in 0..n {
            if support.contains(&r[i]) {
                continue;
            }
            let k = significant_digits(r[i]);
            let excess = k.saturating_sub(digits + 1);
            out.p_value[i] = 10f64.powi(-(excess as i32));
            out.score[i] = excess as f64;
            out.reason[i] = Some(format!(
                "reward {} is off the support {support:?} that holds {held} of {n} rows{}",
                r[i],
                if excess > 0 {
                    format!(" and needs {k} significant digits where the support needs {digits}")
                } else {
                    String::new()
                }
            ));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn digits_of_designer_constants_and_of_perturbed_values() {
        assert_eq!(significant_digits(0.0), 1);
        assert_eq!(significant_digits(1.0), 1);
        assert_eq!(significant_digits(-100.0), 1);
        assert_eq!(significant_digits(0.25), 2);
        assert!(significant_digits(1.0 + 0.0731) >= 5);
        assert!(significant_digits(1.0 + 0.073_123_4) >= 7);
    }
}
