//! Linear mixed models for the evaluation: one fixed effect with its Satterthwaite t-test, from
//! repeated measures nested in subjects (strides of each user).
//!
//! Repeated strides of one subject are not independent, so a plain regression or t-test over
//! strides overstates the evidence; a model with by-subject random intercepts and slopes (lme4's
//! `y ~ 1 + x + (1 + x | subject)`) tests the fixed effect against the between-subject spread,
//! and Satterthwaite's degrees of freedom make the t-test honest for the few subjects we have
//! (the same numbers as R's lmerTest). The fitting is done by mixeff-rs, by REML.
//!
//! The maximal model is often not supported by small data: when a random-effect variance
//! estimate sits on its boundary (a singular fit) or the optimiser does not converge, its
//! standard errors and df are not trustworthy. The functions then drop the random-effect
//! correlation, then the random slope (the usual simplification order), and record in
//! [`Effect::formula`] which model gave the numbers.

use std::collections::BTreeSet;

use mixeff_rs::compiler::estimability::FixedEffectTestMethod;
use mixeff_rs::formula::parse_formula;
use mixeff_rs::model::{DataFrame, FitOptions, LinearMixedModelBuilder, MixedModelFit};
use mixeff_rs::stats::CoefTable;
use serde::Serialize;
use statrs::distribution::{ContinuousCDF, StudentsT};

/// A model needs this many subjects before a between-subject variance means anything.
const MIN_SUBJECTS: usize = 3;

/// One fixed effect of a fitted linear mixed model, with what a report needs to quote it.
#[derive(Debug, Clone, Serialize)]
pub struct Effect {
    /// REML estimate of the fixed effect (a slope per unit of x, or B − A).
    pub estimate: f64,
    /// Its standard error.
    pub se: f64,
    /// 95 % interval: estimate ± t(0.975, df) · se, with the Satterthwaite df rather than a
    /// normal quantile, so that it agrees with the test below.
    pub ci: [f64; 2],
    /// Satterthwaite denominator degrees of freedom.
    pub df: f64,
    /// estimate / se.
    pub t: f64,
    /// Two-sided p-value of t against Student's t with `df`.
    pub p: f64,
    /// The lme4-style formula of the model that was actually fitted, which is not the maximal
    /// one when the fallback was needed (a report must say so).
    pub formula: String,
    /// Observations in the fit.
    pub n_obs: usize,
    /// Distinct subjects in the fit.
    pub n_subjects: usize,
}

/// Why no effect could be estimated: bad input is refused before fitting, so that what reaches
/// mixeff-rs can only fail for statistical reasons.
#[derive(Debug, thiserror::Error)]
pub enum StatsError {
    /// Two input slices that describe the same observations differ in length.
    #[error("length mismatch: `{first}` has {first_len} values but `{second}` has {second_len}")]
    LengthMismatch {
        /// Name of the reference slice (the response).
        first: &'static str,
        /// Its length.
        first_len: usize,
        /// Name of the slice that disagrees.
        second: &'static str,
        /// Its length.
        second_len: usize,
    },
    /// Too few subjects to estimate a between-subject variance.
    #[error("{found} distinct subject(s); a by-subject mixed model needs at least {MIN_SUBJECTS}")]
    TooFewSubjects {
        /// Distinct subject ids found.
        found: usize,
    },
    /// A NaN or infinity in the data.
    #[error("`{slice}[{index}]` is not finite ({value})")]
    NonFinite {
        /// Which slice.
        slice: &'static str,
        /// Position in it.
        index: usize,
        /// The offending value.
        value: f64,
    },
    /// The predictor is the same for every observation, so its effect is not identified.
    #[error("predictor `{predictor}` has no variation (every value is {value})")]
    NoVariation {
        /// Which slice.
        predictor: &'static str,
        /// The single value it takes, as text.
        value: String,
    },
    /// No model of the fallback chain gave a usable fit.
    #[error("every model failed: {}", render_attempts(.attempts))]
    FitFailed {
        /// Each formula tried, with why it was rejected (mixeff-rs's own message for errors).
        attempts: Vec<(String, String)>,
    },
}

fn render_attempts(attempts: &[(String, String)]) -> String {
    attempts
        .iter()
        .map(|(formula, why)| format!("`{formula}`: {why}"))
        .collect::<Vec<_>>()
        .join("; ")
}

/// Fixed slope of `y` on `x` with by-subject random intercepts and slopes,
/// `y ~ 1 + x + (1 + x | subject)`, fitted by REML, with the Satterthwaite t-test of the slope.
///
/// Falls back to `(1 + x || subject)` and then to `(1 | subject)` when a fit is singular, does
/// not converge, fails, or gives no Satterthwaite df; [`Effect::formula`] says which was used.
pub fn slope(y: &[f64], x: &[f64], subject: &[u32]) -> Result<Effect, StatsError> {
    let n_subjects = validate(y, ("x", x.len()), subject)?;
    check_finite("x", x)?;
    if let Some(&first) = x.first()
        && x.iter().all(|&v| v == first)
    {
        return Err(StatsError::NoVariation {
            predictor: "x",
            value: first.to_string(),
        });
    }
    let df = slope_frame(y, x, subject);
    let fit = fit_first(&df, &SLOPE_MODELS, "x")?;
    Ok(fit.effect(y.len(), n_subjects))
}

/// Difference B − A between two conditions measured within subjects: a two-level factor `mode`
/// (A where `in_b` is false, the reference; B where it is true), `y ~ mode + (mode | subject)`,
/// REML, Satterthwaite t-test of the B − A coefficient.
///
/// The same fallback as [`slope`]: `(1 + mode || subject)`, then `(1 | subject)`.
pub fn contrast(y: &[f64], in_b: &[bool], subject: &[u32]) -> Result<Effect, StatsError> {
    let n_subjects = validate(y, ("in_b", in_b.len()), subject)?;
    if let Some(&first) = in_b.first()
        && in_b.iter().all(|&v| v == first)
    {
        return Err(StatsError::NoVariation {
            predictor: "in_b",
            value: first.to_string(),
        });
    }
    let df = contrast_frame(y, in_b, subject);
    let fit = fit_first(&df, &CONTRAST_MODELS, CONTRAST_COEF)?;
    Ok(fit.effect(y.len(), n_subjects))
}

/// The maximal model first, then the usual simplifications of its random part.
const SLOPE_MODELS: [&str; 3] = [
    "y ~ 1 + x + (1 + x | subject)",
    "y ~ 1 + x + (1 + x || subject)",
    "y ~ 1 + x + (1 | subject)",
];

const CONTRAST_MODELS: [&str; 3] = [
    "y ~ 1 + mode + (1 + mode | subject)",
    "y ~ 1 + mode + (1 + mode || subject)",
    "y ~ 1 + mode + (1 | subject)",
];

/// mixeff-rs's name for the treatment-coded B column (B − A, A being the first level).
const CONTRAST_COEF: &str = "mode: B";

/// Checks shared by both entry points; returns the number of distinct subjects.
fn validate(
    y: &[f64],
    (name, len): (&'static str, usize),
    subject: &[u32],
) -> Result<usize, StatsError> {
    for (second, second_len) in [(name, len), ("subject", subject.len())] {
        if second_len != y.len() {
            return Err(StatsError::LengthMismatch {
                first: "y",
                first_len: y.len(),
                second,
                second_len,
            });
        }
    }
    check_finite("y", y)?;
    let n_subjects = subject.iter().collect::<BTreeSet<_>>().len();
    if n_subjects < MIN_SUBJECTS {
        return Err(StatsError::TooFewSubjects { found: n_subjects });
    }
    Ok(n_subjects)
}

fn check_finite(slice: &'static str, values: &[f64]) -> Result<(), StatsError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(StatsError::NonFinite {
            slice,
            index,
            value: values[index],
        }),
        None => Ok(()),
    }
}

fn subject_labels(subject: &[u32]) -> Vec<String> {
    subject.iter().map(|s| format!("s{s}")).collect()
}

fn slope_frame(y: &[f64], x: &[f64], subject: &[u32]) -> DataFrame {
    let mut df = DataFrame::new();
    // Inputs are validated (lengths, finiteness) before this, the only ways these can fail.
    df.add_numeric("y", y.to_vec())
        .and_then(|df| df.add_numeric("x", x.to_vec()))
        .and_then(|df| df.add_categorical("subject", subject_labels(subject)))
        .expect("validated columns");
    df
}

fn contrast_frame(y: &[f64], in_b: &[bool], subject: &[u32]) -> DataFrame {
    let mode = in_b
        .iter()
        .map(|&b| if b { "B" } else { "A" }.to_string())
        .collect();
    let mut df = DataFrame::new();
    // Explicit levels: with first-seen order, data starting with a B row would make B the
    // reference and flip the sign of the effect.
    df.add_numeric("y", y.to_vec())
        .and_then(|df| df.add_categorical_with_levels("mode", mode, vec!["A".into(), "B".into()]))
        .and_then(|df| df.add_categorical("subject", subject_labels(subject)))
        .expect("validated columns");
    df
}

/// A usable fit: the formula and its Satterthwaite coefficient table.
struct Fit {
    formula: String,
    table: CoefTable,
    row: usize,
}

impl Fit {
    fn effect(&self, n_obs: usize, n_subjects: usize) -> Effect {
        let (estimate, se, df) = (
            self.table.estimates[self.row],
            self.table.std_errors[self.row],
            self.table.df[self.row].unwrap_or(f64::NAN),
        );
        // `fit_first` only accepts rows with finite df > 0, which StudentsT accepts.
        let q = StudentsT::new(0.0, 1.0, df)
            .map(|t| t.inverse_cdf(0.975))
            .unwrap_or(f64::NAN);
        Effect {
            estimate,
            se,
            ci: [estimate - q * se, estimate + q * se],
            df,
            t: self.table.z_values[self.row],
            p: self.table.p_values[self.row],
            formula: self.formula.clone(),
            n_obs,
            n_subjects,
        }
    }
}

/// Fits the formulas in order and keeps the first one mixeff-rs reports as converged,
/// non-singular, and with a finite Satterthwaite test of `coef`.
fn fit_first(df: &DataFrame, formulas: &[&str], coef: &str) -> Result<Fit, StatsError> {
    let mut attempts = Vec::new();
    for &formula in formulas {
        match fit_one(df, formula, coef) {
            Ok(fit) => return Ok(fit),
            Err(why) => attempts.push((formula.to_string(), why)),
        }
    }
    Err(StatsError::FitFailed { attempts })
}

fn fit_one(df: &DataFrame, formula: &str, coef: &str) -> Result<Fit, String> {
    let parsed = parse_formula(formula).map_err(|e| e.to_string())?;
    let model = LinearMixedModelBuilder::new(parsed, df)
        .fit(FitOptions::reml())
        .map_err(|e| e.to_string())?;
    if !model.converged() {
        return Err(format!(
            "did not converge ({:?}, optimiser status {})",
            model.convergence_status(),
            model.opt_summary().return_value
        ));
    }
    if model.is_singular() {
        return Err(format!(
            "singular fit (a random-effect variance on its boundary, theta {:?})",
            model.theta()
        ));
    }
    let table = model.coeftable_with_method(FixedEffectTestMethod::Satterthwaite);
    let row = table
        .names
        .iter()
        .position(|n| n == coef)
        .ok_or_else(|| format!("no coefficient `{coef}` among {:?}", table.names))?;
    if let Some(reason) = &table.p_value_reasons[row] {
        return Err(format!("no Satterthwaite test: {reason}"));
    }
    let usable = |v: f64| v.is_finite();
    let df_ok = table.df[row].is_some_and(|d| usable(d) && d > 0.0);
    let se_ok = usable(table.std_errors[row]) && table.std_errors[row] > 0.0;
    if !(df_ok && se_ok && usable(table.p_values[row]) && usable(table.estimates[row])) {
        return Err(format!(
            "unusable Satterthwaite test (estimate {}, se {}, df {:?}, p {})",
            table.estimates[row], table.std_errors[row], table.df[row], table.p_values[row]
        ));
    }
    Ok(Fit {
        formula: formula.to_string(),
        table,
        row,
    })
}

// The sleepstudy reader of the integration tests: only the crate itself can reach the intercept
// row of the fitted table, so that test stays here and shares the reader.
#[cfg(test)]
#[path = "../tests/sleepstudy/mod.rs"]
mod sleepstudy;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sleepstudy::sleepstudy;

    /// lmerTest: `(Intercept)` 251.405, SE 6.825, df 17.000 (the slope is in the integration
    /// tests, through the public function).
    #[test]
    fn sleepstudy_intercept_matches_lmertest() {
        let (y, x, s) = sleepstudy();
        let fit = fit_first(&slope_frame(&y, &x, &s), &SLOPE_MODELS[..1], "(Intercept)")
            .expect("the maximal model fits sleepstudy");
        let e = fit.effect(y.len(), 18);
        assert!((e.estimate / 251.405 - 1.0).abs() < 1e-3, "{e:?}");
        assert!((e.se / 6.825 - 1.0).abs() < 1e-3, "{e:?}");
        assert!((e.df - 17.0).abs() < 0.1, "{e:?}");
    }
}
