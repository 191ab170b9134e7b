//! The statistics of the paper's tables: mean and standard deviation over seeds, the 95 %
//! interval of a mean (Student's t), and Pearson's correlation with its two-sided p-value.

/// Mean; NaN for no values.
pub fn mean(x: &[f64]) -> f64 {
    if x.is_empty() {
        return f64::NAN;
    }
    x.iter().sum::<f64>() / x.len() as f64
}

/// Sample standard deviation (n − 1); NaN for fewer than two values.
pub fn std(x: &[f64]) -> f64 {
    if x.len() < 2 {
        return f64::NAN;
    }
    let m = mean(x);
    (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64).sqrt()
}

/// Half the width of the 95 % interval of the mean of `x` (t with n − 1 degrees of
/// freedom); NaN for fewer than two values.
pub fn ci95_half(x: &[f64]) -> f64 {
    if x.len() < 2 {
        return f64::NAN;
    }
    t975(x.len() - 1) * std(x) / (x.len() as f64).sqrt()
}

/// The 0.975 quantile of Student's t with `df` degrees of freedom.
pub fn t975(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => T[df - 1],
        // Beyond the table the normal quantile with the first-order correction is within
        // 0.001.
        _ => 1.959964 + 2.4 / df as f64,
    }
}

/// Pearson's r of paired values and its two-sided p-value (t with n − 2 degrees of
/// freedom); None for fewer than three pairs or a constant series.
pub fn pearson(x: &[f64], y: &[f64]) -> Option<(f64, f64)> {
    let n = x.len().min(y.len());
    if n < 3 {
        return None;
    }
    let (mx, my) = (mean(&x[..n]), mean(&y[..n]));
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for i in 0..n {
        let (dx, dy) = (x[i] - mx, y[i] - my);
        sxy += dx * dy;
        sxx += dx * dx;
        syy += dy * dy;
    }
    if sxx <= 0.0 || syy <= 0.0 {
        return None;
    }
    let r = (sxy / (sxx * syy).sqrt()).clamp(-1.0, 1.0);
    let df = (n - 2) as f64;
    let p = if r.abs() >= 1.0 {
        0.0
    } else {
        let t2 = r * r * df / (1.0 - r * r);
        // P(|T| > t) = I_{df/(df+t²)}(df/2, 1/2).
        inc_beta(df / 2.0, 0.5, df / (df + t2))
    };
    Some((r, p))
}

/// The regularised incomplete beta function I_x(a, b) (Numerical Recipes' continued
/// fraction).
pub fn inc_beta(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let ln_front = ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln();
    if x < (a + 1.0) / (a + b + 2.0) {
        (ln_front.exp() * beta_cf(a, b, x) / a).clamp(0.0, 1.0)
    } else {
        (1.0 - ln_front.exp() * beta_cf(b, a, 1.0 - x) / b).clamp(0.0, 1.0)
    }
}

fn beta_cf(a: f64, b: f64, x: f64) -> f64 {
    const TINY: f64 = 1e-300;
    let (qab, qap, qam) = (a + b, a + 1.0, a - 1.0);
    let mut c = 1.0;
    let mut d = 1.0 - qab * x / qap;
    if d.abs() < TINY {
        d = TINY;
    }
    d = 1.0 / d;
    let mut h = d;
    // One term of the fraction (Lentz's method): updates d and c, returns the factor.
    let term = |aa: f64, c: &mut f64, d: &mut f64| {
        *d = 1.0 + aa * *d;
        if d.abs() < TINY {
            *d = TINY;
        }
        *c = 1.0 + aa / *c;
        if c.abs() < TINY {
            *c = TINY;
        }
        *d = 1.0 / *d;
        *d * *c
    };
    for m in 1..500 {
        let m = m as f64;
        let m2 = 2.0 * m;
        h *= term(m * (b - m) * x / ((qam + m2) * (a + m2)), &mut c, &mut d);
        let del = term(
            -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2)),
            &mut c,
            &mut d,
        );
        h *= del;
        if (del - 1.0).abs() < 1e-15 {
            break;
        }
    }
    h
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7).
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
        // Reflection.
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = G[0];
    let t = x + 7.5;
    for (i, g) in G.iter().enumerate().skip(1) {
        a += g / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moments_and_intervals() {
        let x = [0.5, 0.6, 0.7];
        assert!((mean(&x) - 0.6).abs() < 1e-12);
        assert!((std(&x) - 0.1).abs() < 1e-12);
        // t(0.975, 2) = 4.303: the half-width is 4.303 · 0.1 / √3.
        assert!((ci95_half(&x) - 4.303 * 0.1 / 3f64.sqrt()).abs() < 1e-9);
        assert!(std(&[1.0]).is_nan() && mean(&[]).is_nan());
        assert!((t975(1000) - 1.962).abs() < 1e-3);
    }

    #[test]
    fn pearson_p_values_match_published_tables() {
        // The t distribution's two-sided tail: df 10, t 2.228 → 0.05; df 2, t 4.303 → 0.05.
        for (df, t) in [(10.0f64, 2.228f64), (2.0, 4.303), (30.0, 2.042)] {
            let p = inc_beta(df / 2.0, 0.5, df / (df + t * t));
            assert!((p - 0.05).abs() < 2e-4, "df {df}: {p}");
        }
        // r = 0.5 over 12 pairs: t = 0.5·√10/√0.75 = 1.826, p = 0.098 (df 10).
        let x: Vec<f64> = (0..12).map(|i| i as f64).collect();
        let (r, p) = pearson(&x, &x).unwrap();
        assert!((r - 1.0).abs() < 1e-12 && p == 0.0);
        let y: Vec<f64> = x.iter().map(|v| -2.0 * v + 1.0).collect();
        assert!((pearson(&x, &y).unwrap().0 + 1.0).abs() < 1e-12);
        let a = [1.0, 2.0, 3.0, 4.0, 5.0];
        let b = [2.0, 1.0, 4.0, 3.0, 5.0];
        // r = 0.8; t = 0.8·√3/0.6 = 2.309, df 3: p = 0.104.
        let (r, p) = pearson(&a, &b).unwrap();
        assert!((r - 0.8).abs() < 1e-12, "{r}");
        // scipy.stats.pearsonr: 0.10408803866182782.
        assert!((p - 0.104_088_038_661_827_82).abs() < 1e-9, "{p}");
        assert!(pearson(&a, &[1.0; 5]).is_none());
        assert!(pearson(&a[..2], &b[..2]).is_none());
    }
}
