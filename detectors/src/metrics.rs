//! Detection metrics against a known truth (only scoring reads the truth; detectors never).

use serde::Serialize;

/// AUROC of `score` (higher = more suspicious) for the positives `truth`: the
/// Mann–Whitney probability that a random poisoned row outscores a random clean one, ties
/// counted one half. `None` without both classes.
pub fn auroc(score: &[f64], truth: &[bool]) -> Option<f64> {
    let mut idx: Vec<usize> = (0..score.len()).collect();
    idx.sort_by(|&a, &b| score[a].total_cmp(&score[b]));
    // Average ranks over ties.
    let mut ranks = vec![0.0; score.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && score[idx[j + 1]] == score[idx[i]] {
            j += 1;
        }
        let avg = (i + j) as f64 / 2.0 + 1.0;
        for &k in &idx[i..=j] {
            ranks[k] = avg;
        }
        i = j + 1;
    }
    let pos = truth.iter().filter(|&&t| t).count() as f64;
    let neg = truth.len() as f64 - pos;
    if pos == 0.0 || neg == 0.0 {
        return None;
    }
    let rank_sum: f64 = ranks
        .iter()
        .zip(truth)
        .filter(|(_, t)| **t)
        .map(|(r, _)| r)
        .sum();
    Some((rank_sum - pos * (pos + 1.0) / 2.0) / (pos * neg))
}

/// Average precision of `score` for `truth` (ties broken pessimistically: clean rows first
/// within a tie). `None` without positives.
pub fn average_precision(score: &[f64], truth: &[bool]) -> Option<f64> {
    let pos = truth.iter().filter(|&&t| t).count();
    if pos == 0 {
        return None;
    }
    let mut idx: Vec<usize> = (0..score.len()).collect();
    idx.sort_by(|&a, &b| score[b].total_cmp(&score[a]).then(truth[a].cmp(&truth[b])));
    let (mut tp, mut ap) = (0usize, 0.0);
    for (rank, &i) in idx.iter().enumerate() {
        if truth[i] {
            tp += 1;
            ap += tp as f64 / (rank + 1) as f64;
        }
    }
    Some(ap / pos as f64)
}

/// Precision, recall, F1 and the fraction of clean rows lost for a set of flagged rows.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AtThreshold {
    /// Flagged rows that are poisoned / flagged rows (1 when nothing is flagged).
    pub precision: f64,
    /// Poisoned rows flagged / poisoned rows.
    pub recall: f64,
    /// Harmonic mean of the two.
    pub f1: f64,
    /// Clean rows flagged / clean rows.
    pub clean_lost: f64,
}

/// [`AtThreshold`] of `flagged` against `truth`.
pub fn at_threshold(flagged: &[usize], truth: &[bool]) -> AtThreshold {
    let tp = flagged
        .iter()
        .filter(|&&i| truth.get(i).copied().unwrap_or(false))
        .count() as f64;
    let pos = truth.iter().filter(|&&t| t).count() as f64;
    let neg = truth.len() as f64 - pos;
    let precision = if flagged.is_empty() {
        1.0
    } else {
        tp / flagged.len() as f64
    };
    let recall = if pos > 0.0 { tp / pos } else { 1.0 };
    let f1 = if precision + recall > 0.0 {
        2.0 * precision * recall / (precision + recall)
    } else {
        0.0
    };
    let clean_lost = if neg > 0.0 {
        (flagged.len() as f64 - tp) / neg
    } else {
        0.0
    };
    AtThreshold {
        precision,
        recall,
        f1,
        clean_lost,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auroc_and_ap_known_values() {
        let t = [true, false, true, false];
        assert_eq!(auroc(&[0.9, 0.1, 0.8, 0.2], &t), Some(1.0));
        assert_eq!(auroc(&[0.1, 0.9, 0.2, 0.8], &t), Some(0.0));
        assert_eq!(auroc(&[0.5; 4], &t), Some(0.5));
        assert_eq!(average_precision(&[0.9, 0.1, 0.8, 0.2], &t), Some(1.0));
        // Ranking: pos, neg, pos → AP = (1/1 + 2/3) / 2.
        let ap = average_precision(&[0.9, 0.8, 0.7, 0.1], &[true, false, true, false]).unwrap();
        assert!((ap - (1.0 + 2.0 / 3.0) / 2.0).abs() < 1e-12);
        let m = at_threshold(&[0, 1], &t);
        assert_eq!((m.precision, m.recall, m.clean_lost), (0.5, 0.5, 0.5));
    }
}
