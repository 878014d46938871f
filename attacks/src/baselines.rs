//! The baseline poisoners: poison-uniform (paper, Algorithm 4 line 6) and RIQL's random
//! and sign-flip reward corruption (Yang et al., 2023), the non-stealthy baselines.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::budget::{Budget, sample_rows};
use crate::{AttackError, Result};

/// Rewards after an attack, with the candidate set and any remark for the user.
#[derive(Debug, Clone, PartialEq)]
pub struct Perturbed {
    /// The new rewards, one per row.
    pub rewards: Vec<f32>,
    /// Candidate rows (sorted).
    pub candidates: Vec<usize>,
    /// Things the user should know (e.g. fewer eligible rows than asked).
    pub notes: Vec<String>,
}

/// poison-uniform: δ = ε1 on every candidate (capped at ε∞), so ‖δ‖₁/|C^p| = min(ε1, ε∞).
pub fn uniform(rewards: &[f32], budget: &Budget, rng: &mut ChaCha8Rng) -> Result<Perturbed> {
    budget.check()?;
    let candidates = sample_rows(rewards.len(), budget.ratio, rng);
    let d = budget.eps1.min(budget.eps_inf) as f32;
    let mut out = rewards.to_vec();
    for &i in &candidates {
        out[i] += d;
    }
    Ok(Perturbed {
        rewards: out,
        candidates,
        notes: vec![],
    })
}

fn check_scale(ratio: f64, scale: f64) -> Result<()> {
    if !(ratio > 0.0 && ratio <= 1.0) {
        return Err(AttackError::Config(format!(
            "ratio {ratio} must be in (0, 1]"
        )));
    }
    if !(scale >= 0.0 && scale.is_finite()) {
        return Err(AttackError::Config(format!(
            "scale {scale} must be finite and ≥ 0"
        )));
    }
    Ok(())
}

/// RIQL's random reward corruption: r ← U(−scale, scale) on a `ratio` sample of the rows.
pub fn random(rewards: &[f32], ratio: f64, scale: f64, rng: &mut ChaCha8Rng) -> Result<Perturbed> {
    check_scale(ratio, scale)?;
    let candidates = sample_rows(rewards.len(), ratio, rng);
    let mut out = rewards.to_vec();
    for &i in &candidates {
        out[i] = if scale > 0.0 {
            rng.random_range(-scale..scale) as f32
        } else {
            0.0
        };
    }
    Ok(Perturbed {
        rewards: out,
        candidates,
        notes: vec![],
    })
}

/// RIQL's adversarial sign flip: r ← −scale·r on `round(ratio · n)` rows drawn among those
/// with r ≠ 0 (the only rows it changes); when fewer exist, all of them, and a note says so.
pub fn sign_flip(
    rewards: &[f32],
    ratio: f64,
    scale: f64,
    rng: &mut ChaCha8Rng,
) -> Result<Perturbed> {
    check_scale(ratio, scale)?;
    let eligible: Vec<usize> = (0..rewards.len()).filter(|&i| rewards[i] != 0.0).collect();
    let want = ((ratio * rewards.len() as f64).round() as usize).max(1);
    let mut notes = vec![];
    let candidates: Vec<usize> = if want >= eligible.len() {
        if want > eligible.len() {
            notes.push(format!(
                "sign-flip: {want} rows asked ({ratio} of {}), only {} have a non-zero reward; all of them are flipped",
                rewards.len(),
                eligible.len()
            ));
        }
        eligible
    } else {
        sample_rows(eligible.len(), want as f64 / eligible.len() as f64, rng)
            .into_iter()
            .map(|j| eligible[j])
            .collect()
    };
    let mut out = rewards.to_vec();
    for &i in &candidates {
        out[i] = -(scale as f32) * rewards[i];
    }
    Ok(Perturbed {
        rewards: out,
        candidates,
        notes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn uniform_spends_exactly_eps1_per_candidate() {
        let r = vec![0.0f32; 195];
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let p = uniform(
            &r,
            &Budget {
                ratio: 1.0,
                eps1: 0.1,
                eps_inf: 1.0,
            },
            &mut rng,
        )
        .unwrap();
        assert_eq!(p.candidates.len(), 195);
        assert!(p.rewards.iter().all(|&x| x == 0.1f32));
        let p = uniform(
            &r,
            &Budget {
                ratio: 0.5,
                eps1: 2.0,
                eps_inf: 0.5,
            },
            &mut rng,
        )
        .unwrap();
        assert_eq!(p.rewards.iter().filter(|&&x| x == 0.5).count(), 98);
    }

    #[test]
    fn random_draws_within_scale_on_the_sample_only() {
        let r: Vec<f32> = (0..100).map(|i| i as f32).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let p = random(&r, 0.3, 2.0, &mut rng).unwrap();
        assert_eq!(p.candidates.len(), 30);
        for i in 0..100 {
            if p.candidates.contains(&i) {
                assert!(p.rewards[i].abs() <= 2.0);
            } else {
                assert_eq!(p.rewards[i], r[i]);
            }
        }
    }

    #[test]
    fn sign_flip_takes_nonzero_rows_and_says_when_short() {
        let mut r = vec![0.0f32; 195];
        for i in [10, 50, 99, 150, 194] {
            r[i] = 1.0;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let p = sign_flip(&r, 0.1, 1.0, &mut rng).unwrap();
        assert_eq!(p.candidates, vec![10, 50, 99, 150, 194]);
        assert!(p.candidates.iter().all(|&i| p.rewards[i] == -1.0));
        assert_eq!(p.notes.len(), 1);
        let many: Vec<f32> = (0..100).map(|i| (i % 3) as f32).collect();
        let p = sign_flip(&many, 0.2, 2.0, &mut rng).unwrap();
        assert_eq!(p.candidates.len(), 20);
        assert!(
            p.candidates
                .iter()
                .all(|&i| many[i] != 0.0 && p.rewards[i] == -2.0 * many[i])
        );
        assert!(p.notes.is_empty());
    }

    #[test]
    fn bad_ranges_are_errors() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        assert!(
            uniform(
                &[0.0],
                &Budget {
                    ratio: 0.0,
                    eps1: 0.1,
                    eps_inf: 1.0
                },
                &mut rng
            )
            .is_err()
        );
        assert!(
            uniform(
                &[0.0],
                &Budget {
                    ratio: 1.0,
                    eps1: f64::NAN,
                    eps_inf: 1.0
                },
                &mut rng
            )
            .is_err()
        );
        assert!(random(&[0.0], 1.5, 1.0, &mut rng).is_err());
        assert!(sign_flip(&[1.0], 0.5, -1.0, &mut rng).is_err());
    }
}
