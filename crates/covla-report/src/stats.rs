//! Interval estimates for reported results: success rates over episodes (Wilson score
//! interval) and the spread of a metric over seeds.

/// z of a two-sided 95% normal interval.
pub const Z95: f64 = 1.959_963_984_540_054;

/// The Wilson score interval of `successes` out of `trials` at normal quantile `z`, as
/// (low, high) rates; (0, 1) for no trials. Unlike the normal approximation it stays inside
/// [0, 1] and is not degenerate at 0 or all successes, which small evaluation budgets hit.
pub fn wilson(successes: u64, trials: u64, z: f64) -> (f64, f64) {
    if trials == 0 {
        return (0.0, 1.0);
    }
    let n = trials as f64;
    let p = successes.min(trials) as f64 / n;
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// Mean and sample standard deviation (n − 1; 0 for fewer than two values).
pub fn mean_sd(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (f64::NAN, 0.0);
    }
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (mean, 0.0);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

/// Whether two intervals are disjoint (a difference the report may claim).
pub fn separated(a: (f64, f64), b: (f64, f64)) -> bool {
    a.1 < b.0 || b.1 < a.0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: (f64, f64), b: (f64, f64)) -> bool {
        (a.0 - b.0).abs() < 5e-5 && (a.1 - b.1).abs() < 5e-5
    }

    #[test]
    fn wilson_matches_published_values() {
        // Newcombe (1998), Table I: 0/10, 1/10 and 81/263 at 95%.
        assert!(close(wilson(0, 10, Z95), (0.0, 0.2775)), "{:?}", wilson(0, 10, Z95));
        assert!(close(wilson(1, 10, Z95), (0.0179, 0.4042)), "{:?}", wilson(1, 10, Z95));
        assert!(close(wilson(81, 263, Z95), (0.2553, 0.3662)), "{:?}", wilson(81, 263, Z95));
        // Symmetric around one half, and all successes mirrors none.
        let (lo, hi) = wilson(5, 10, Z95);
        assert!((lo + hi - 1.0).abs() < 1e-12);
        let (a, b) = wilson(10, 10, Z95);
        assert!((a - (1.0 - 0.2775)).abs() < 5e-5 && (b - 1.0).abs() < 1e-12);
        assert_eq!(wilson(3, 0, Z95), (0.0, 1.0));
    }

    #[test]
    fn spread_and_separation() {
        let (m, s) = mean_sd(&[1.0, 2.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12 && (s - 1.0).abs() < 1e-12);
        assert_eq!(mean_sd(&[4.0]), (4.0, 0.0));
        assert!(separated((0.1, 0.2), (0.3, 0.4)));
        assert!(!separated((0.1, 0.35), (0.3, 0.4)));
    }
}
