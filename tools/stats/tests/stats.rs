//! osl-stats against published numbers (lmerTest on sleepstudy), against data with a known
//! answer, and on every way it can refuse.

use osl_stats::{StatsError, contrast, slope};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

mod sleepstudy;
use sleepstudy::sleepstudy;

/// `summary(lmer(Reaction ~ 1 + Days + (1 + Days | Subject), sleepstudy))` with lmerTest:
/// Days 10.467, SE 1.546, df 17.000, t 6.771, p 3.26e-06.
#[test]
fn sleepstudy_slope_matches_lmertest() {
    let (y, x, s) = sleepstudy();
    let start = std::time::Instant::now();
    let e = slope(&y, &x, &s).expect("sleepstudy fits");
    eprintln!("sleepstudy fit + Satterthwaite: {:?}", start.elapsed());
    eprintln!("{e:?}");
    assert_eq!(
        e.formula, "y ~ 1 + x + (1 + x | subject)",
        "no fallback on sleepstudy"
    );
    assert!((e.estimate / 10.467 - 1.0).abs() < 1e-3, "{e:?}");
    assert!((e.se / 1.546 - 1.0).abs() < 1e-3, "{e:?}");
    assert!((e.df - 17.0).abs() < 0.1, "{e:?}");
    assert!((e.t - 6.771).abs() < 1e-3, "{e:?}");
    assert!((e.p - 3.26e-6).abs() < 1e-7, "{e:?}");
    // t(0.975, 17) = 2.1098: the interval uses the Satterthwaite df, not 1.96.
    let half = (e.ci[1] - e.ci[0]) / 2.0;
    assert!((half / e.se - 2.1098).abs() < 2e-3, "{e:?}");
    assert!((e.ci[0] + e.ci[1]) / 2.0 - e.estimate < 1e-9);
    assert_eq!((e.n_obs, e.n_subjects), (180, 18));
}

/// 8 subjects × 2 modes × 10 strides: y = 100 + u_s + in_b · (delta + v_s) + noise, with a
/// per-subject offset u_s ~ N(0, 5²), a per-subject mode effect v_s ~ N(0, 1.5²) and stride
/// noise N(0, 1). Each subject's B strides come first, so a first-seen level order would make
/// B the reference and flip the sign.
fn two_modes(seed: u64, delta: f64) -> (Vec<f64>, Vec<bool>, Vec<u32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let offset = Normal::new(0.0, 5.0).expect("sd");
    let mode_effect = Normal::new(0.0, 1.5).expect("sd");
    let noise = Normal::new(0.0, 1.0).expect("sd");
    let (mut y, mut b, mut s) = (Vec::new(), Vec::new(), Vec::new());
    for subject in 0..8 {
        let u = offset.sample(&mut rng);
        let v = mode_effect.sample(&mut rng);
        for in_b in [true, false] {
            for _ in 0..10 {
                let shift = if in_b { delta + v } else { 0.0 };
                y.push(100.0 + u + shift + noise.sample(&mut rng));
                b.push(in_b);
                s.push(subject);
            }
        }
    }
    (y, b, s)
}

#[test]
fn contrast_recovers_a_known_difference() {
    let (y, b, s) = two_modes(7, 3.0);
    let e = contrast(&y, &b, &s).expect("fits");
    eprintln!("{e:?}");
    assert_eq!(e.formula, "y ~ 1 + mode + (1 + mode | subject)");
    assert!(
        e.ci[0] < 3.0 && 3.0 < e.ci[1],
        "true B - A = 3 outside the CI: {e:?}"
    );
    assert!(e.estimate > 0.0, "B - A, not A - B: {e:?}");
    assert!(e.p < 0.05, "{e:?}");
    // Eight subjects: the between-subject spread of the mode effect sets the df (about 7),
    // not the 160 strides.
    assert!(e.df > 5.0 && e.df < 9.0, "{e:?}");
    assert_eq!((e.n_obs, e.n_subjects), (160, 8));
}

#[test]
fn contrast_without_a_difference_is_not_significant() {
    // Another seed than above (not the same noise shifted by 3). Seed 11 would give p = 0.02:
    // a null data set is significant 5 % of the time, which the next test bounds.
    let (y, b, s) = two_modes(12, 0.0);
    let e = contrast(&y, &b, &s).expect("fits");
    eprintln!("{e:?}");
    assert!(e.p > 0.05, "{e:?}");
    assert!(e.ci[0] < 0.0 && 0.0 < e.ci[1], "{e:?}");
}

/// Over 100 seeds the 5 % test rejects a true null and the 95 % interval misses the true
/// difference about 5 times each (once each with these seeds). The loose bounds catch a test
/// that is badly off, such as one counting the 160 strides as independent observations.
#[test]
fn contrast_is_calibrated_over_seeds() {
    let (mut rejected, mut missed) = (0, 0);
    for seed in 0..100 {
        let (y, b, s) = two_modes(seed, 0.0);
        rejected += usize::from(contrast(&y, &b, &s).expect("fits").p < 0.05);
        let (y, b, s) = two_modes(seed, 3.0);
        let e = contrast(&y, &b, &s).expect("fits");
        missed += usize::from(!(e.ci[0] < 3.0 && 3.0 < e.ci[1]));
    }
    assert!(rejected <= 10, "{rejected} of 100 null data sets rejected");
    assert!(
        missed <= 10,
        "{missed} of 100 intervals miss the true difference"
    );
}

/// Six subjects with different intercepts and exactly the same slope 3: within each subject the
/// noise is symmetric in x (so orthogonal to it), which makes every subject's own slope exactly
/// 3 and the random-slope variance estimate zero.
#[test]
fn identical_slopes_fall_back_to_random_intercepts() {
    let pattern = [0.8, -1.1, 0.3, 1.4, -0.6];
    let (mut y, mut x, mut s) = (Vec::new(), Vec::new(), Vec::new());
    for subject in 0..6u32 {
        let intercept = 200.0 + 7.0 * f64::from(subject) - 12.0 * f64::from(subject % 2);
        let scale = 1.0 + 0.3 * f64::from(subject);
        for k in 0..10usize {
            let noise = scale * pattern[k.min(9 - k)];
            y.push(intercept + 3.0 * k as f64 + noise);
            x.push(k as f64);
            s.push(subject);
        }
    }
    let e = slope(&y, &x, &s).expect("a simpler model fits");
    eprintln!("{e:?}");
    assert_eq!(e.formula, "y ~ 1 + x + (1 | subject)");
    assert!((e.estimate - 3.0).abs() < 1e-9, "{e:?}");
    assert!(e.se > 0.0 && e.df.is_finite() && e.p < 1e-6, "{e:?}");
}

#[test]
fn length_mismatch_names_both_slices() {
    let err = slope(&[1.0, 2.0, 3.0], &[1.0, 2.0], &[0, 1, 2]).expect_err("mismatch");
    assert!(matches!(err, StatsError::LengthMismatch { .. }));
    assert_eq!(
        err.to_string(),
        "length mismatch: `y` has 3 values but `x` has 2"
    );
    let err = contrast(&[1.0, 2.0, 3.0], &[false, true, true], &[0, 1]).expect_err("mismatch");
    assert_eq!(
        err.to_string(),
        "length mismatch: `y` has 3 values but `subject` has 2"
    );
}

#[test]
fn two_subjects_are_too_few() {
    let err = slope(&[1.0, 2.0, 3.0, 5.0], &[0.0, 1.0, 0.0, 1.0], &[4, 4, 9, 9]).expect_err("few");
    assert!(matches!(err, StatsError::TooFewSubjects { found: 2 }));
    assert_eq!(
        err.to_string(),
        "2 distinct subject(s); a by-subject mixed model needs at least 3"
    );
}

#[test]
fn non_finite_values_are_located() {
    let y = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    let s = [0, 0, 1, 1, 2, 2];
    let err = slope(&y, &[0.0, 1.0, 0.0, f64::NAN, 0.0, 1.0], &s).expect_err("NaN");
    assert!(matches!(err, StatsError::NonFinite { index: 3, .. }));
    assert_eq!(err.to_string(), "`x[3]` is not finite (NaN)");
    let mut y_inf = y;
    y_inf[5] = f64::INFINITY;
    let err = contrast(&y_inf, &[false, true, false, true, false, true], &s).expect_err("inf");
    assert_eq!(err.to_string(), "`y[5]` is not finite (inf)");
}

#[test]
fn a_constant_predictor_is_refused() {
    let y = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    let s = [0, 0, 1, 1, 2, 2];
    let err = slope(&y, &[2.5; 6], &s).expect_err("constant x");
    assert!(matches!(
        err,
        StatsError::NoVariation { predictor: "x", .. }
    ));
    assert_eq!(
        err.to_string(),
        "predictor `x` has no variation (every value is 2.5)"
    );
    let err = contrast(&y, &[true; 6], &s).expect_err("only B");
    assert_eq!(
        err.to_string(),
        "predictor `in_b` has no variation (every value is true)"
    );
}

/// A constant response is valid input but no model can be fitted to it: every model of the
/// chain is tried and reported with mixeff-rs's reason.
#[test]
fn a_fit_failing_everywhere_reports_each_model() {
    let y = [4.0; 6];
    let err = slope(&y, &[0.0, 1.0, 0.0, 1.0, 0.0, 1.0], &[0, 0, 1, 1, 2, 2]).expect_err("fails");
    let StatsError::FitFailed { attempts } = &err else {
        panic!("expected FitFailed, got {err:?}");
    };
    let tried: Vec<&str> = attempts.iter().map(|(f, _)| f.as_str()).collect();
    assert_eq!(
        tried,
        [
            "y ~ 1 + x + (1 + x | subject)",
            "y ~ 1 + x + (1 + x || subject)",
            "y ~ 1 + x + (1 | subject)",
        ]
    );
    let why = "Constant response: model fitting failed";
    assert_eq!(
        err.to_string(),
        format!(
            "every model failed: `y ~ 1 + x + (1 + x | subject)`: {why}; \
             `y ~ 1 + x + (1 + x || subject)`: {why}; `y ~ 1 + x + (1 | subject)`: {why}"
        )
    );
}
