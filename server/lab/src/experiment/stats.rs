//! Means, spreads and the paired t-test over runs.

use serde::{Deserialize, Serialize};

/// The mean (NaN when empty).
pub fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { f64::NAN } else { sum / n as f64 }
}

/// The population standard deviation.
pub fn std(values: &[f64]) -> f64 {
    let m = mean(values.iter().copied());
    mean(values.iter().map(|v| (v - m).powi(2))).sqrt()
}

/// The standard error of the mean: the sample standard deviation (n − 1) over √n (NaN
/// below two values).
pub fn standard_error(values: &[f64]) -> f64 {
    let n = values.len();
    if n < 2 {
        return f64::NAN;
    }
    let m = mean(values.iter().copied());
    let variance = values.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1) as f64;
    (variance / n as f64).sqrt()
}

/// Reads a number that JSON wrote as `null` because it was NaN (a standard error below two
/// runs): `#[serde(deserialize_with = "nan_from_null")]`.
pub fn nan_from_null<'de, D: serde::Deserializer<'de>>(deserializer: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(deserializer)?.unwrap_or(f64::NAN))
}

/// A paired comparison of two models over the same runs (the same seeds, so the same start
/// trays): `a − b` per run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PairedTest {
    /// Mean of `a − b`.
    pub mean_diff: f64,
    /// Its standard error.
    pub se: f64,
    /// `mean_diff / se`, and its degrees of freedom (pairs − 1).
    pub t: f64,
    pub df: usize,
    /// Two-sided p-value of Student's t with `df` degrees of freedom (1 when the two agree
    /// in every run).
    pub p: f64,
}

/// Student's paired t-test of `a` against `b` (pairs by index; `None` below two pairs or
/// with non-finite values).
pub fn paired_t_test(a: &[f64], b: &[f64]) -> Option<PairedTest> {
    let diffs: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    if diffs.len() < 2 || diffs.iter().any(|d| !d.is_finite()) {
        return None;
    }
    let mean_diff = mean(diffs.iter().copied());
    let se = standard_error(&diffs);
    let df = diffs.len() - 1;
    let (t, p) = if se > 0.0 {
        let t = mean_diff / se;
        (t, student_t_two_sided_p(t, df as f64))
    } else if mean_diff == 0.0 {
        (0.0, 1.0)
    } else {
        (mean_diff.signum() * f64::INFINITY, 0.0)
    };
    Some(PairedTest {
        mean_diff,
        se,
        t,
        df,
        p,
    })
}

/// P(|T| ≥ |t|) for Student's t with `df` degrees of freedom:
/// I_{df / (df + t²)}(df / 2, 1 / 2).
pub fn student_t_two_sided_p(t: f64, df: f64) -> f64 {
    regularized_incomplete_beta(df / (df + t * t), df / 2.0, 0.5)
}

/// I_x(a, b) by its continued fraction (Lentz's method), accurate to ~1e-12.
fn regularized_incomplete_beta(x: f64, a: f64, b: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let ln_front = ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln();
    // The fraction converges fast for x < (a + 1) / (a + b + 2); use the symmetry otherwise.
    if x < (a + 1.0) / (a + b + 2.0) {
        ln_front.exp() * beta_fraction(x, a, b) / a
    } else {
        1.0 - ln_front.exp() * beta_fraction(1.0 - x, b, a) / b
    }
}

fn beta_fraction(x: f64, a: f64, b: f64) -> f64 {
    const TINY: f64 = 1e-300;
    let mut c = 1.0;
    let mut d = 1.0 - (a + b) * x / (a + 1.0);
    d = if d.abs() < TINY { TINY } else { d }.recip();
    let mut h = d;
    for m in 1..300 {
        let m = f64::from(m);
        let step = |coefficient: f64, c: &mut f64, d: &mut f64| {
            *d = 1.0 + coefficient * *d;
            *d = if d.abs() < TINY { TINY } else { *d }.recip();
            *c = 1.0 + coefficient / *c;
            if c.abs() < TINY {
                *c = TINY;
            }
            *c * *d
        };
        let even = m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m));
        h *= step(even, &mut c, &mut d);
        let odd = -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0));
        let delta = step(odd, &mut c, &mut d);
        h *= delta;
        if (delta - 1.0).abs() < 1e-14 {
            break;
        }
    }
    h
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7, nine terms).
fn ln_gamma(x: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection: Γ(x) Γ(1 − x) = π / sin(πx).
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let t = x + 7.5;
    let series = G[1..]
        .iter()
        .enumerate()
        .fold(G[0], |s, (i, g)| s + g / (x + i as f64 + 1.0));
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + series.ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_t_test_matches_student_s_tables() {
        // Two-sided 5 % critical values: df 4 → 2.776, df 1 → 12.706, df 30 → 2.042.
        for (t, df) in [(2.776_445, 4.0), (12.706_2, 1.0), (2.042_27, 30.0)] {
            let p = student_t_two_sided_p(t, df);
            assert!((p - 0.05).abs() < 1e-4, "t {t}, df {df}: p {p}");
        }
        assert!((student_t_two_sided_p(0.0, 4.0) - 1.0).abs() < 1e-12);
        // df 1 is the Cauchy distribution: P(|T| ≥ 1) = 1/2.
        assert!((student_t_two_sided_p(1.0, 1.0) - 0.5).abs() < 1e-10);
        assert!((ln_gamma(5.0) - 24f64.ln()).abs() < 1e-12);
    }

    #[test]
    fn paired_tests_see_a_consistent_difference_that_unpaired_spreads_hide() {
        // Runs differ a lot from each other, but a is always 0.3 below b.
        let b = [10.0, 14.0, 9.0, 12.5, 11.0];
        let a: Vec<f64> = b
            .iter()
            .zip([0.29, 0.31, 0.30, 0.28, 0.32])
            .map(|(x, d)| x - d)
            .collect();
        let test = paired_t_test(&a, &b).unwrap();
        assert!((test.mean_diff + 0.3).abs() < 1e-12);
        assert_eq!(test.df, 4);
        assert!(test.p < 1e-5, "{test:?}");
        // The same values in a shuffled order are no longer a consistent difference.
        let shuffled = [a[2], a[4], a[0], a[3], a[1]];
        assert!(paired_t_test(&shuffled, &b).unwrap().p > 0.2);
        assert!(paired_t_test(&[1.0], &[2.0]).is_none());
        assert!(
            (standard_error(&[1.0, 2.0, 3.0, 4.0]) - (5.0f64 / 3.0 / 4.0).sqrt()).abs() < 1e-12
        );
    }
}
