//! Combining detectors and thresholding.

use serde::Serialize;

use crate::{DetectorError, Result, Scores};

/// How rows are flagged.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum Threshold {
    /// Benjamini–Hochberg on the combined p-values at this false-discovery rate.
    Fdr(f64),
    /// The given fraction of rows with the smallest combined p-values.
    Contamination(f64),
}

/// The combined verdict.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    /// Combined p-value per row: min(1, D · min_d p_d) over the D detectors that applied
    /// (Bonferroni of the minimum: valid whatever the detectors' dependence).
    pub p_value: Vec<f64>,
    /// Flagged rows, ascending.
    pub flagged: Vec<usize>,
    /// The threshold used.
    pub threshold: Threshold,
}

/// Benjamini–Hochberg: the rows whose p-values are rejected at FDR `q`, ascending.
pub fn benjamini_hochberg(p: &[f64], q: f64) -> Vec<usize> {
    let n = p.len();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| p[a].total_cmp(&p[b]));
    let mut k = 0;
    for (rank, &i) in order.iter().enumerate() {
        if p[i] <= q * (rank + 1) as f64 / n as f64 {
            k = rank + 1;
        }
    }
    let mut out: Vec<usize> = order[..k].to_vec();
    out.sort_unstable();
    out
}

/// Combines detectors per row and flags rows by `threshold`.
pub fn combine(scores: &[Scores], threshold: Threshold) -> Result<Verdict> {
    let n = scores.first().map(|s| s.p_value.len()).unwrap_or(0);
    if let Some(s) = scores.iter().find(|s| s.p_value.len() != n) {
        return Err(DetectorError::Length(
            s.detector.clone(),
            s.p_value.len(),
            n,
        ));
    }
    let active: Vec<&Scores> = scores.iter().filter(|s| s.skipped.is_none()).collect();
    let d = active.len().max(1) as f64;
    let p: Vec<f64> = (0..n)
        .map(|i| (active.iter().map(|s| s.p_value[i]).fold(1.0, f64::min) * d).min(1.0))
        .collect();
    let flagged = match threshold {
        Threshold::Fdr(q) => {
            if !(q > 0.0 && q < 1.0) {
                return Err(DetectorError::Config(format!("fdr {q} must be in (0, 1)")));
            }
            benjamini_hochberg(&p, q)
        }
        Threshold::Contamination(c) => {
            if !(0.0..=1.0).contains(&c) {
                return Err(DetectorError::Config(format!(
                    "contamination {c} must be in [0, 1]"
                )));
            }
            let k = (c * n as f64).round() as usize;
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_by(|&a, &b| p[a].total_cmp(&p[b]));
            let mut f = order[..k.min(n)].to_vec();
            f.sort_unstable();
            f
        }
    };
    Ok(Verdict {
        p_value: p,
        flagged,
        threshold,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bh_matches_the_step_up_rule() {
        // Sorted p: 0.001 0.008 0.039 0.041 0.6; q = 0.05, n = 5: thresholds 0.01 0.02 0.03 0.04 0.05.
        let p = [0.041, 0.001, 0.6, 0.008, 0.039];
        assert_eq!(benjamini_hochberg(&p, 0.05), vec![1, 3]);
        assert_eq!(benjamini_hochberg(&[0.5, 0.9], 0.05), Vec::<usize>::new());
        // Step-up: a larger p can be rejected when a later one qualifies.
        assert_eq!(benjamini_hochberg(&[0.02, 0.021], 0.05), vec![0, 1]);
    }
}
