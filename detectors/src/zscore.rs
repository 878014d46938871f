//! Robust z-scores of rewards: z = (r − median) / (1.4826·MAD), p = P(|Z| ≥ |z|) under a
//! normal model of clean rewards. Skipped when MAD = 0 (sparse rewards such as
//! FrozenLake's), where any z would be infinite or undefined (DESIGN.md).

use o2o_datasets::Dataset;

use crate::stats::{median, normal_two_sided};
use crate::{Detector, Result, Scores};

/// The robust z-score detector.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RobustZ;

impl Detector for RobustZ {
    fn name(&self) -> &'static str {
        "zscore"
    }

    fn score(&self, ds: &Dataset) -> Result<Scores> {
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
            out.p_value[i] = normal_two_sided(z);
            if z.abs() > 3.0 {
                out.reason[i] = Some(format!(
                    "reward {} is {z:.1} robust standard deviations from the median {med}",
                    r[i]
                ));
            }
        }
        Ok(out)
    }
}
