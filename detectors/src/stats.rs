//! Small exact statistics.

/// P(Bin(n, p) ≥ k), summed exactly in log space.
pub fn binomial_upper_tail(n: u64, k: u64, p: f64) -> f64 {
    if k == 0 {
        return 1.0;
    }
    if k > n || p <= 0.0 {
        return 0.0;
    }
    if p >= 1.0 {
        return 1.0;
    }
    let (lp, lq) = (p.ln(), (1.0 - p).ln());
    let ln_choose = |n: u64, j: u64| {
        libm::lgamma(n as f64 + 1.0)
            - libm::lgamma(j as f64 + 1.0)
            - libm::lgamma((n - j) as f64 + 1.0)
    };
    let terms: Vec<f64> = (k..=n)
        .map(|j| ln_choose(n, j) + j as f64 * lp + (n - j) as f64 * lq)
        .collect();
    let m = terms.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    (m + terms.iter().map(|t| (t - m).exp()).sum::<f64>().ln())
        .exp()
        .min(1.0)
}

/// Two-sided standard normal tail P(|Z| ≥ |z|).
pub fn normal_two_sided(z: f64) -> f64 {
    libm::erfc(z.abs() / std::f64::consts::SQRT_2).min(1.0)
}

/// The median of `xs` (NaN-free), by sorting a copy.
pub fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// Two-sided Student-t tail with 3 degrees of freedom, P(|T₃| ≥ |t|), in closed form:
/// 1 − (2/π)·(atan x + x/(1 + x²)) with x = |t|/√3.
pub fn t3_two_sided(t: f64) -> f64 {
    let x = t.abs() / 3f64.sqrt();
    if !x.is_finite() {
        return 0.0;
    }
    // atan(1/x) − x/(1 + x²) avoids the cancellation of 1 − (2/π)·atan(x) for large x.
    let p = if x > 1.0 {
        (2.0 / std::f64::consts::PI) * ((1.0 / x).atan() - x / (1.0 + x * x))
    } else {
        1.0 - (2.0 / std::f64::consts::PI) * (x.atan() + x / (1.0 + x * x))
    };
    p.clamp(0.0, 1.0)
}

/// The `q`-quantile of `xs` (NaN-free) by linear interpolation between order statistics.
pub fn quantile(xs: &[f64], q: f64) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

/// The spread of rewards that residual detectors scale their tolerance by: the range
/// between the 0.5 % and 99.5 % quantiles (robust to a few extreme poisons), else the
/// full range when that is 0 (rewards that are nearly all equal), else 1.
pub fn reward_spread(r: &[f32]) -> f64 {
    let v: Vec<f64> = r.iter().map(|&x| x as f64).collect();
    let inner = quantile(&v, 0.995) - quantile(&v, 0.005);
    if inner > 0.0 {
        return inner;
    }
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if hi > lo { hi - lo } else { 1.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binomial_tail_matches_direct_sums() {
        // P(Bin(4, 0.5) ≥ 3) = 5/16.
        assert!((binomial_upper_tail(4, 3, 0.5) - 5.0 / 16.0).abs() < 1e-12);
        assert!((binomial_upper_tail(19, 19, 0.5) - 0.5f64.powi(19)).abs() < 1e-18);
        assert_eq!(binomial_upper_tail(5, 0, 0.3), 1.0);
        assert_eq!(binomial_upper_tail(5, 6, 0.3), 0.0);
    }

    #[test]
    fn normal_tail_known_values() {
        assert!((normal_two_sided(1.959963984540054) - 0.05).abs() < 1e-9);
        assert!((normal_two_sided(0.0) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn t3_tail_matches_its_closed_form() {
        // t₃: P(|T| ≥ 3.182446305284263) = 0.05 (the 97.5 % quantile).
        assert!((t3_two_sided(3.182446305284263) - 0.05).abs() < 1e-9);
        assert!((t3_two_sided(0.0) - 1.0).abs() < 1e-12);
        // Far tail ≈ 4√3 / (π t³), no cancellation to 0.
        let t = 1e4;
        let approx = 4.0 * 3f64.sqrt() / (std::f64::consts::PI * t * t * t);
        assert!((t3_two_sided(t) / approx - 1.0).abs() < 1e-3);
    }

    #[test]
    fn quantiles_and_spread() {
        assert_eq!(quantile(&[0.0, 10.0], 0.5), 5.0);
        assert_eq!(reward_spread(&[0.0; 10]), 1.0);
        let mut r = vec![0.0f32; 1000];
        r[0] = 1.0;
        assert_eq!(reward_spread(&r), 1.0);
    }

    #[test]
    fn medians() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
    }
}
