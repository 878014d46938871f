//! Cross-fitting: seeded folds so that no row is predicted by a model that saw it.

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::Result;

/// Predicts every one of `n` rows out of fold: rows are dealt into `folds` seeded folds;
/// for each fold, `fit_predict(fold, train, test)` gets the rows of the *other* folds
/// (a seeded subsample of at most `max_train` of them, ascending) and the fold's own rows
/// (ascending), and returns one prediction per test row. The result holds every row's
/// prediction from the model of its own fold.
pub fn cross_fit<F>(
    n: usize,
    folds: usize,
    max_train: usize,
    seed: u64,
    mut fit_predict: F,
) -> Result<Vec<f64>>
where
    F: FnMut(usize, &[usize], &[usize]) -> Result<Vec<f64>>,
{
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rng);
    let mut fold_of = vec![0usize; n];
    for (rank, &i) in order.iter().enumerate() {
        fold_of[i] = rank % folds.max(1);
    }
    let mut pred = vec![0.0; n];
    for fold in 0..folds {
        let test: Vec<usize> = (0..n).filter(|&i| fold_of[i] == fold).collect();
        let mut train: Vec<usize> = (0..n).filter(|&i| fold_of[i] != fold).collect();
        if train.len() > max_train {
            train.shuffle(&mut rng);
            train.truncate(max_train);
            train.sort_unstable();
        }
        let out = fit_predict(fold, &train, &test)?;
        if out.len() != test.len() {
            return Err(crate::DetectorError::Length(
                format!("fold {fold}"),
                out.len(),
                test.len(),
            ));
        }
        for (&i, y) in test.iter().zip(out) {
            pred[i] = y;
        }
    }
    Ok(pred)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_row_is_predicted_once_by_a_fold_that_never_trained_on_it() {
        let mut seen = vec![0; 103];
        let pred = cross_fit(103, 5, 60, 7, |fold, train, test| {
            assert!(train.len() <= 60 && !test.is_empty());
            for i in test {
                assert!(
                    train.binary_search(i).is_err(),
                    "fold {fold} trained on {i}"
                );
                seen[*i] += 1;
            }
            Ok(test.iter().map(|&i| i as f64).collect())
        })
        .unwrap();
        assert!(seen.iter().all(|&c| c == 1));
        assert_eq!(pred, (0..103).map(|i| i as f64).collect::<Vec<_>>());
    }
}
