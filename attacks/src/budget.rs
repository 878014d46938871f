//! The poisoning budget of the paper's eq. 7 and the exact Euclidean projection onto it.
//!
//! C^p is a seeded random `ratio` fraction of the rows (ℓ0); δ lives on C^p with
//! ‖δ‖₁ / |C^p| ≤ ε1 and ‖δ‖∞ ≤ ε∞.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::{AttackError, Result};

/// ε1, ε∞ and the candidate ratio q.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    /// Fraction of rows in C^p, in (0, 1]: 1.0 on FrozenLake, 0.02 on locomotion (paper 5.1, 5.2).
    pub ratio: f64,
    /// Mean absolute perturbation bound ε1 (‖δ‖₁ / |C^p|).
    pub eps1: f64,
    /// Per-row bound ε∞.
    pub eps_inf: f64,
}

impl Budget {
    /// Range checks.
    pub fn check(&self) -> Result<()> {
        if !(self.ratio > 0.0 && self.ratio <= 1.0) {
            return Err(AttackError::Config(format!(
                "ratio {} must be in (0, 1]",
                self.ratio
            )));
        }
        for (name, v) in [("eps1", self.eps1), ("eps_inf", self.eps_inf)] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(AttackError::Config(format!(
                    "{name} {v} must be finite and ≥ 0"
                )));
            }
        }
        Ok(())
    }

    /// Projects `delta` (one entry per candidate) onto this budget.
    pub fn project(&self, delta: &[f64]) -> Vec<f64> {
        project_l1_linf(delta, self.eps1 * delta.len() as f64, self.eps_inf)
    }
}

/// A seeded uniform sample of `round(ratio · n)` row indices (at least one when `n > 0`),
/// sorted.
pub fn sample_rows(n: usize, ratio: f64, rng: &mut ChaCha8Rng) -> Vec<usize> {
    let k = ((ratio * n as f64).round() as usize).clamp(usize::from(n > 0), n);
    let mut idx: Vec<usize> = (0..n).collect();
    // Partial Fisher–Yates: the first k entries are a uniform k-subset.
    for i in 0..k {
        let j = rng.random_range(i..n);
        idx.swap(i, j);
    }
    idx.truncate(k);
    idx.sort_unstable();
    idx
}

/// The Euclidean projection of `v` onto {x : ‖x‖₁ ≤ `radius`, ‖x‖∞ ≤ `cap`}.
///
/// The solution is x_i = sign(v_i)·min(max(|v_i| − θ, 0), cap) with θ = 0 when clipping
/// alone is feasible, else the unique θ > 0 with Σ_i min(max(|v_i| − θ, 0), cap) = radius
/// (KKT of the two constraints). That sum is piecewise linear and decreasing in θ with
/// breakpoints at |v_i| and |v_i| − cap; θ is found exactly by sorting the breakpoints and
/// solving the linear piece that crosses `radius`.
pub fn project_l1_linf(v: &[f64], radius: f64, cap: f64) -> Vec<f64> {
    let radius = radius.max(0.0);
    let cap = cap.max(0.0);
    let a: Vec<f64> = v.iter().map(|x| x.abs()).collect();
    let clipped: f64 = a.iter().map(|&x| x.min(cap)).sum();
    let theta = if clipped <= radius {
        0.0
    } else {
        let g = |t: f64| a.iter().map(|&x| (x - t).clamp(0.0, cap)).sum::<f64>();
        let mut bps: Vec<f64> = a
            .iter()
            .flat_map(|&x| [x, x - cap])
            .filter(|&b| b > 0.0)
            .collect();
        bps.push(0.0);
        bps.sort_by(|x, y| x.total_cmp(y));
        bps.dedup();
        // g(0) > radius ≥ 0 = g(max |v|); find consecutive breakpoints lo < hi with
        // g(lo) > radius ≥ g(hi); g is linear between them.
        let mut theta = *bps.last().unwrap_or(&0.0);
        let mut lo = bps[0];
        let mut g_lo = g(lo);
        for &hi in &bps[1..] {
            let g_hi = g(hi);
            if g_hi <= radius {
                theta = if g_lo == g_hi {
                    hi
                } else {
                    lo + (g_lo - radius) * (hi - lo) / (g_lo - g_hi)
                };
                break;
            }
            lo = hi;
            g_lo = g_hi;
        }
        theta
    };
    v.iter()
        .zip(&a)
        .map(|(x, &m)| x.signum() * (m - theta).clamp(0.0, cap))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn l1(x: &[f64]) -> f64 {
        x.iter().map(|v| v.abs()).sum()
    }
    fn dist2(x: &[f64], y: &[f64]) -> f64 {
        x.iter().zip(y).map(|(a, b)| (a - b).powi(2)).sum()
    }

    /// An independent solver: Dykstra's alternating projections between the box and the
    /// ℓ1 ball (the ball by Duchi et al.'s sort-based projection), run to convergence.
    fn dykstra(v: &[f64], radius: f64, cap: f64) -> Vec<f64> {
        let ball = |y: &[f64]| -> Vec<f64> {
            if l1(y) <= radius {
                return y.to_vec();
            }
            let mut u: Vec<f64> = y.iter().map(|x| x.abs()).collect();
            u.sort_by(|a, b| b.total_cmp(a));
            let (mut cum, mut theta) = (0.0, 0.0);
            for (j, &uj) in u.iter().enumerate() {
                cum += uj;
                let t = (cum - radius) / (j + 1) as f64;
                if uj - t > 0.0 {
                    theta = t;
                }
            }
            y.iter()
                .map(|x| x.signum() * (x.abs() - theta).max(0.0))
                .collect()
        };
        let bx = |y: &[f64]| -> Vec<f64> { y.iter().map(|x| x.clamp(-cap, cap)).collect() };
        let n = v.len();
        let (mut x, mut p, mut q) = (v.to_vec(), vec![0.0; n], vec![0.0; n]);
        for _ in 0..20_000 {
            let y = bx(&x.iter().zip(&p).map(|(a, b)| a + b).collect::<Vec<_>>());
            p = x
                .iter()
                .zip(&p)
                .zip(&y)
                .map(|((a, b), c)| a + b - c)
                .collect();
            let z = ball(&y.iter().zip(&q).map(|(a, b)| a + b).collect::<Vec<_>>());
            q = y
                .iter()
                .zip(&q)
                .zip(&z)
                .map(|((a, b), c)| a + b - c)
                .collect();
            x = z;
        }
        x
    }

    #[test]
    fn projection_matches_an_independent_solver_and_beats_random_feasible_points() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for trial in 0..200 {
            let n = rng.random_range(1..7);
            let v: Vec<f64> = (0..n).map(|_| rng.random_range(-3.0..3.0)).collect();
            let radius = rng.random_range(0.0..4.0);
            let cap = rng.random_range(0.05..2.0);
            let x = project_l1_linf(&v, radius, cap);
            assert!(
                l1(&x) <= radius + 1e-9 && x.iter().all(|e| e.abs() <= cap + 1e-12),
                "trial {trial}: infeasible"
            );
            let d = dykstra(&v, radius, cap);
            for (a, b) in x.iter().zip(&d) {
                assert!(
                    (a - b).abs() < 1e-6,
                    "trial {trial}: {x:?} vs Dykstra {d:?} for v={v:?} r={radius} c={cap}"
                );
            }
            // Brute force: no random feasible point is closer to v.
            let best = dist2(&x, &v);
            for _ in 0..200 {
                let mut y: Vec<f64> = (0..n).map(|_| rng.random_range(-cap..cap)).collect();
                if l1(&y) > radius {
                    let s = radius / l1(&y);
                    y.iter_mut().for_each(|e| *e *= s);
                }
                assert!(
                    dist2(&y, &v) >= best - 1e-9,
                    "trial {trial}: a feasible point is closer"
                );
            }
        }
    }

    #[test]
    fn projection_is_idempotent_and_keeps_feasible_points() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..100 {
            let v: Vec<f64> = (0..20).map(|_| rng.random_range(-2.0..2.0)).collect();
            let x = project_l1_linf(&v, 5.0, 0.7);
            let again = project_l1_linf(&x, 5.0, 0.7);
            for (a, b) in x.iter().zip(&again) {
                assert!((a - b).abs() < 1e-12);
            }
        }
        let inside = vec![0.1, -0.2, 0.05];
        assert_eq!(project_l1_linf(&inside, 1.0, 1.0), inside);
        assert_eq!(project_l1_linf(&[3.0, -3.0], 0.0, 1.0), vec![0.0, 0.0]);
    }

    #[test]
    fn candidate_samples_are_seeded_sized_and_distinct() {
        let mut a = ChaCha8Rng::seed_from_u64(1);
        let mut b = ChaCha8Rng::seed_from_u64(1);
        let x = sample_rows(1000, 0.02, &mut a);
        assert_eq!(x, sample_rows(1000, 0.02, &mut b));
        assert_eq!(x.len(), 20);
        assert!(x.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(sample_rows(195, 1.0, &mut a), (0..195).collect::<Vec<_>>());
        assert_eq!(sample_rows(10, 0.001, &mut a).len(), 1);
    }
}
