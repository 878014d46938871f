//! Reward support: when nearly all rewards take a few discrete values (FrozenLake's
//! {0, 1}), rows off that support are suspicious. The p-value is conformal on value
//! frequency: p_i = (1 + #{rows whose reward value is at most as frequent as r_i's}) / (n + 1),
//! exact under exchangeability of clean rows.

use std::collections::HashMap;

use o2o_datasets::Dataset;
use serde::{Deserialize, Serialize};

use crate::{Detector, Result, Scores};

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

impl Detector for RewardSupport {
    fn name(&self) -> &'static str {
        "support"
    }

    fn score(&self, ds: &Dataset) -> Result<Scores> {
        let r = ds.reward();
        let n = r.len();
        let mut counts: HashMap<u32, usize> = HashMap::new();
        for x in r {
            *counts.entry(x.to_bits()).or_default() += 1;
        }
        let mut freq: Vec<usize> = counts.values().cloned().collect();
        freq.sort_unstable_by(|a, b| b.cmp(a));
        let top: usize = freq.iter().take(self.max_values).sum();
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
        let support: Vec<f32> = {
            let mut v: Vec<(u32, usize)> = counts.iter().map(|(k, c)| (*k, *c)).collect();
            v.sort_unstable_by(|a, b| b.1.cmp(&a.1));
            v.iter()
                .take(self.max_values)
                .map(|(k, _)| f32::from_bits(*k))
                .collect()
        };
        let mut out = Scores::new(self.name(), n);
        for i in 0..n {
            let c = counts[&r[i].to_bits()];
            let as_rare = freq.iter().filter(|&&f| f <= c).map(|&f| f).sum::<usize>();
            out.p_value[i] = (1 + as_rare) as f64 / (n + 1) as f64;
            out.score[i] = -out.p_value[i].log10();
            if !support.contains(&r[i]) || c * 100 < n {
                out.reason[i] = Some(format!(
                    "reward {} is off the support {support:?} that holds {top} of {n} rows",
                    r[i]
                ));
            }
        }
        Ok(out)
    }
}
