//! The neighbourhood graph of the `knn` detector ([`crate::KnnResidual`]), for attacks
//! that shape δ to vary slowly over it (o2o-attacks' `adaptive`, issue #17), and the
//! reward model's feature groups, for attacks that restrict δ to some of them.

use o2o_datasets::{Column, Dataset, Space};

use crate::knn::{correlation_weights, knn_features};
use crate::{DetectorError, Result};

/// For every row of `ds`, its `k` nearest other rows with the same terminal flag (all
/// rows when fewer than `k` share it) in the `knn` detector's own metric: standardised
/// (s, a, s′), each feature weighted by its squared correlation with the reward over all
/// rows. Row-major `[n, k]`, nearest first, ties to the lower index.
///
/// The detector itself draws a row's neighbours from the other cross-fitting folds and
/// weighs the features over those, on the rewards it is given; this graph is over all
/// rows on `ds`'s rewards (the attacker's clean ones), which is the graph the detector
/// sees up to the one fold in five that it leaves out. Brute force on two threads:
/// n² × features (seconds on 21 788 Hopper rows).
pub fn knn_graph(ds: &Dataset, k: usize) -> Result<Vec<usize>> {
    if !matches!(ds.observation(), Column::Box { .. }) {
        return Err(DetectorError::Config(
            "knn graph: discrete observations (knn does not score them)".into(),
        ));
    }
    let n = ds.len();
    if k == 0 || n <= k {
        return Err(DetectorError::Config(format!(
            "knn graph: k = {k} needs 1 ≤ k < rows ({n})"
        )));
    }
    let x = knn_features(ds);
    let all: Vec<usize> = (0..n).collect();
    let w2 = correlation_weights(&x, ds.reward(), &all);
    let term = ds.terminal();
    let by_flag: [Vec<usize>; 2] = [
        all.iter().copied().filter(|&j| !term[j]).collect(),
        all.iter().copied().filter(|&j| term[j]).collect(),
    ];
    let neighbours = |i: usize| -> Vec<usize> {
        let same = &by_flag[term[i] as usize];
        let reference = if same.len() > k { same } else { &all };
        let xi = x.row(i);
        let mut d: Vec<(f64, usize)> = reference
            .iter()
            .filter(|&&j| j != i)
            .map(|&j| {
                let dist = xi
                    .iter()
                    .zip(x.row(j).iter())
                    .zip(&w2)
                    .map(|((a, b), w)| w * (a - b).powi(2))
                    .sum::<f64>();
                (dist, j)
            })
            .collect();
        let cmp = |a: &(f64, usize), b: &(f64, usize)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        d.select_nth_unstable_by(k - 1, cmp);
        d.truncate(k);
        d.sort_unstable_by(cmp);
        d.into_iter().map(|(_, j)| j).collect()
    };
    let half = n.div_ceil(2);
    let (a, b) = std::thread::scope(|s| {
        let h = s.spawn(|| (half..n).flat_map(neighbours).collect::<Vec<_>>());
        let a: Vec<usize> = (0..half).flat_map(neighbours).collect();
        (a, h.join())
    });
    let mut out = a;
    out.extend(b.map_err(|_| DetectorError::Config("knn graph: a worker thread panicked".into()))?);
    Ok(out)
}

/// The widths of the reward model's feature groups in its basis
/// ([`crate::reward_basis`]): s, a, s′ (one column per Box dimension or per Discrete
/// value) and the terminal flag (1). The basis of width p = 2d + 1 holds the d features
/// in this order, then their squares in the same order, then 1.
pub fn reward_feature_widths(ds: &Dataset) -> [usize; 4] {
    let meta = ds.meta();
    // As `push_values` lays them out.
    let width = |col: &Column, space: &Space| match (col, space) {
        (Column::Discrete(_), Space::Discrete { n, .. }) => *n as usize,
        (Column::Box { width, .. }, _) => *width,
        _ => 0,
    };
    [
        width(ds.observation(), &meta.observation_space),
        width(ds.action(), &meta.action_space),
        width(ds.next_observation(), &meta.observation_space),
        1,
    ]
}
