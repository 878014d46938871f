//! Mean and 95 % interval over seeds.

use serde::Serialize;

/// Two-sided 97.5 % quantiles of Student's t for 1–30 degrees of freedom (standard
/// tables, e.g. NIST/SEMATECH e-Handbook 1.3.6.7.2); 1.96 beyond.
const T975: [f64; 30] = [
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
    2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
    2.052, 2.048, 2.045, 2.042,
];

/// A mean with its 95 % t-interval over `n` finite values (NaN values are left out).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Interval {
    /// Mean (NaN when no value is finite).
    pub mean: f64,
    /// Lower end of the 95 % interval (= mean when n = 1).
    pub low: f64,
    /// Upper end.
    pub high: f64,
    /// Finite values used.
    pub n: usize,
}

impl Interval {
    /// The mean and 95 % interval of the finite `xs`.
    pub fn of(xs: &[f64]) -> Interval {
        let v: Vec<f64> = xs.iter().copied().filter(|x| x.is_finite()).collect();
        let n = v.len();
        if n == 0 {
            return Interval {
                mean: f64::NAN,
                low: f64::NAN,
                high: f64::NAN,
                n,
            };
        }
        let mean = v.iter().sum::<f64>() / n as f64;
        if n == 1 {
            return Interval {
                mean,
                low: mean,
                high: mean,
                n,
            };
        }
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        let t = T975.get(n - 2).copied().unwrap_or(1.96);
        let h = t * (var / n as f64).sqrt();
        Interval {
            mean,
            low: mean - h,
            high: mean + h,
            n,
        }
    }

    /// `0.700 ± 0.030`, `0.700` for one value, `–` for none.
    pub fn show(&self) -> String {
        if !self.mean.is_finite() {
            "–".into()
        } else if self.n <= 1 {
            format!("{:.3}", self.mean)
        } else {
            format!("{:.3} ± {:.3}", self.mean, (self.high - self.mean).abs())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interval_matches_hand_computation() {
        // mean 2, sd 1, n 3: half-width t(2) · 1/√3 = 4.303 / 1.732.
        let i = Interval::of(&[1.0, 2.0, 3.0, f64::NAN]);
        assert_eq!(i.n, 3);
        assert!((i.mean - 2.0).abs() < 1e-12);
        assert!((i.high - 2.0 - 4.303 / 3f64.sqrt()).abs() < 1e-9);
        assert_eq!(Interval::of(&[5.0]).low, 5.0);
        assert!(Interval::of(&[]).mean.is_nan());
        assert_eq!(Interval::of(&[]).show(), "–");
    }
}
