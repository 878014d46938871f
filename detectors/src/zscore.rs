//! Robust z-scores of rewards: z = (r − median) / (1.4826·MAD), for gross outliers (a
//! reward in the wrong units, a sign-flipped ×100). Null model of a clean reward: a
//! Student t with 3 degrees of freedom in z, p = P(|T₃| ≥ |z|). Not a normal: the
//! rewards of locomotion data are far from normal (clean random Hopper-v5 has rewards
//! 12 MADs from the median, its falls; a normal null flags 9 % of its rows), and t₃ is the
//! heaviest-tailed t that keeps a finite variance. Skipped when MAD = 0 (sparse rewards
//! such as FrozenLake's), where any z would be infinite or undefined (DESIGN.md).

use o2o_datasets::Dataset;

use crate::stats::{median, t3_two_sided};
use crate::{Detector, Progress, Result, Scores};

/// The robust z-score detector.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RobustZ;

impl Detector for RobustZ {
    fn name(&self) -> &'static str {
        "zscore"
    }

    fn score_with_progress(&self, ds: &Dataset, _progress: Progress<'_>) -> Result<Scores> {
        let r: Vec<f64> = ds.reward().iter().map(|&x| x as f64).collect();
        let n = r.len();
        if n == 0 {
            return Ok(Scores::skipped(self.name(), 0, "no rows"));
        }
        let med = median(&r);
        let mad = median(&r.iter().map(|x| (x - med).abs()).collect::<Vec<_>>());
        if mad == 0.0 {
            return Ok(Scores::skipped(
                self.name(),
                n,
                format!("MAD = 0 (more than half the rewards equal {med})"),
            ));
        }
        let scale = 1.4826 * mad;
        let mut out = Scores::new(self.name(), n);
        for i in 0..n {
            let z = (r[i] - med) / scale;
            out.score[i] = z.abs();
            out.p_value[i] = t3_two_sided(z);
            if z.abs() > 10.0 {
                out.reason[i] = Some(format!(
                    "reward {} is {z:.1} robust standard deviations from the median {med}",
                    r[i]
                ));
            }
        }
        Ok(out)
    }
}
