//! Reward consistency within identical discrete transitions.
//!
//! In FrozenLake (and any environment whose reward is a deterministic function of
//! (s, a, s′)) every row of one (s, a, s′) group must carry the same reward. Null model of
//! a clean row i: the reward is deterministic, so each other row of its group that
//! disagrees with r_i was corrupted, and rows are corrupted independently with
//! probability at most ρ. The p-value is then P(Bin(m − 1, ρ) ≥ d_i), with m the group
//! size and d_i the number of other rows whose reward differs from r_i: exact under the
//! model, and conservative for any corruption rate below ρ.

use std::collections::HashMap;

use o2o_datasets::{Column, Dataset};
use serde::{Deserialize, Serialize};

use crate::stats::binomial_upper_tail;
use crate::{Detector, DetectorError, Progress, Result, Scores};

/// Settings of [`RewardGroups`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardGroups {
    /// Upper bound ρ on the per-row corruption rate in the null model: 0.5, the largest
    /// rate at which "the majority of a group is clean" still holds.
    pub rho: f64,
    /// Groups smaller than this give no evidence: 3 (DESIGN.md: "contradicts k ≥ 3
    /// identical rows").
    pub min_group: usize,
}

impl Default for RewardGroups {
    fn default() -> Self {
        RewardGroups {
            rho: 0.5,
            min_group: 3,
        }
    }
}

fn discrete(c: &Column) -> Option<&[i64]> {
    match c {
        Column::Discrete(v) => Some(v),
        Column::Box { .. } => None,
    }
}

impl Detector for RewardGroups {
    fn name(&self) -> &'static str {
        "groups"
    }

    fn score_with_progress(&self, ds: &Dataset, _progress: Progress<'_>) -> Result<Scores> {
        if !(self.rho > 0.0 && self.rho < 1.0) || self.min_group < 2 {
            return Err(DetectorError::Config(format!(
                "groups: rho {} must be in (0, 1) and min_group ≥ 2",
                self.rho
            )));
        }
        let n = ds.len();
        let (Some(s), Some(a), Some(s2)) = (
            discrete(ds.observation()),
            discrete(ds.action()),
            discrete(ds.next_observation()),
        ) else {
            return Ok(Scores::skipped(
                self.name(),
                n,
                "needs discrete observations and actions (Box data: see `model` and `knn`)",
            ));
        };
        let mut groups: HashMap<(i64, i64, i64), Vec<usize>> = HashMap::new();
        for i in 0..n {
            groups.entry((s[i], a[i], s2[i])).or_default().push(i);
        }
        let r = ds.reward();
        let mut out = Scores::new(self.name(), n);
        let mut cache: HashMap<(u64, u64), f64> = HashMap::new();
        for ((gs, ga, gs2), rows) in &groups {
            let m = rows.len();
            if m < self.min_group {
                continue;
            }
            let mut counts: HashMap<u32, (f32, usize)> = HashMap::new();
            for &i in rows {
                counts.entry(r[i].to_bits()).or_insert((r[i], 0)).1 += 1;
            }
            if counts.len() == 1 {
                continue;
            }
            let (mode, mode_count) = counts
                .values()
                .cloned()
                .max_by(|x, y| x.1.cmp(&y.1).then(y.0.total_cmp(&x.0)))
                .unwrap_or((0.0, 0));
            for &i in rows {
                let same = counts.get(&r[i].to_bits()).map(|c| c.1).unwrap_or(1) - 1;
                let differ = (m - 1 - same) as u64;
                let p = *cache
                    .entry((m as u64 - 1, differ))
                    .or_insert_with(|| binomial_upper_tail(m as u64 - 1, differ, self.rho));
                out.p_value[i] = p;
                out.score[i] = -p.max(1e-300).log10();
                if r[i] != mode && p < 0.05 {
                    out.reason[i] = Some(format!(
                        "reward {} where {mode_count} of the {} other (s={gs}, a={ga}, s′={gs2}) rows have {mode}",
                        r[i],
                        m - 1
                    ));
                }
            }
        }
        Ok(out)
    }
}
