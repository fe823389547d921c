//! Statistics for success rates: a 95 % Wilson score interval per row, and McNemar's exact
//! test for two policies run on the same scenes (paired outcomes).

/// z for a two-sided 95 % interval.
const Z95: f64 = 1.959_963_984_540_054;

/// The 95 % Wilson score interval of `successes` out of `n` (`[0, 1]` for `n = 0`). Unlike
/// the normal approximation it stays inside [0, 1] and is sound at 0 % and 100 %.
pub fn wilson95(successes: u32, n: u32) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (s, n) = (f64::from(successes.min(n)), f64::from(n));
    let p = s / n;
    let z2 = Z95 * Z95;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = Z95 * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denom;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// McNemar's exact test on paired outcomes: `a[i]` and `b[i]` are the same scene under two
/// policies. Returns (scenes only `a` solved, scenes only `b` solved, two-sided p-value:
/// the binomial probability, at p = ½, of a split at least this uneven among the discordant
/// scenes). Pairs beyond the shorter list are ignored.
pub fn mcnemar_exact(a: &[bool], b: &[bool]) -> (u32, u32, f64) {
    let (mut only_a, mut only_b) = (0u32, 0u32);
    for (&x, &y) in a.iter().zip(b) {
        match (x, y) {
            (true, false) => only_a += 1,
            (false, true) => only_b += 1,
            _ => {}
        }
    }
    let n = only_a + only_b;
    if n == 0 {
        return (only_a, only_b, 1.0);
    }
    // Sum of C(n, i) / 2^n for i <= min, in log space (no overflow for large n).
    let k = only_a.min(only_b);
    let mut log_term = -f64::from(n) * std::f64::consts::LN_2;
    let mut tail = 0.0;
    for i in 0..=k {
        tail += log_term.exp();
        log_term += (f64::from(n - i) / f64::from(i + 1)).ln();
    }
    (only_a, only_b, (2.0 * tail).min(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_the_textbook_values() {
        // 65 of 100: 0.5525 to 0.7364 (worked by hand: centre 0.6445, half-width 0.0919).
        let [lo, hi] = wilson95(65, 100);
        assert!(
            (lo - 0.5525).abs() < 5e-4 && (hi - 0.7364).abs() < 5e-4,
            "{lo} {hi}"
        );
        // All or nothing stays inside [0, 1] with a real width.
        let [lo, hi] = wilson95(20, 20);
        assert!(
            (hi - 1.0).abs() < 1e-12 && (lo - 0.8389).abs() < 5e-4,
            "{lo} {hi}"
        );
        assert_eq!(wilson95(0, 0), [0.0, 1.0]);
        assert!(wilson95(0, 10)[0] == 0.0 && wilson95(0, 10)[1] > 0.2);
    }

    #[test]
    fn mcnemar_exact_matches_the_binomial_tail() {
        // 1 vs 9 discordant: 2 * (C(10,0) + C(10,1)) / 1024 = 22 / 1024.
        let a: Vec<bool> = (0..20).map(|i| !(9..15).contains(&i)).collect();
        let b: Vec<bool> = (0..20).map(|i| (9..10).contains(&i) || i >= 15).collect();
        let (only_a, only_b, p) = mcnemar_exact(&a, &b);
        assert_eq!((only_a, only_b), (9, 1));
        assert!((p - 22.0 / 1024.0).abs() < 1e-12, "{p}");
        // Balanced or no discordant pairs: no evidence either way.
        assert_eq!(mcnemar_exact(&[true, false], &[false, true]).2, 1.0);
        assert_eq!(mcnemar_exact(&[true, true], &[true, true]), (0, 0, 1.0));
        // Large n does not overflow: 600 vs 400 discordant is very significant.
        let a: Vec<bool> = (0..1000).map(|i| i < 600).collect();
        let b: Vec<bool> = (0..1000).map(|i| i >= 600).collect();
        let p = mcnemar_exact(&a, &b).2;
        assert!(p > 0.0 && p < 1e-9, "{p}");
    }
}
