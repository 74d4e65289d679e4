//! `osl-analyze relations`: the training column of the paper's statistics alone, beside the
//! paper's training data, with the demonstrator's falls per condition. What issue-style goals
//! for the demonstrator ("the RA pre-flexion slope inside the paper's CI, falls below 1 %") are
//! checked with, in a few minutes instead of the whole evaluation.

use std::collections::BTreeMap;

use osl_msgs::Mode;

use super::results::{Fit, Results, SideBySide};
use crate::protocol::Trial;

/// One relation of the paper's training data (Shim et al., Results; the numbers the paper
/// report prints in its "paper" columns).
pub struct Published {
    /// What is fitted.
    pub name: &'static str,
    /// Unit of the estimate.
    pub unit: &'static str,
    /// The paper's estimate.
    pub estimate: f64,
    /// Its 95 % CI, where published.
    pub ci: Option<[f64; 2]>,
}

/// The training-data relations the paper reports, in the order of [`fits`].
pub const PAPER_TRAINING: [Published; 4] = [
    Published {
        name: "LW peak ankle torque vs speed",
        unit: "Nm/kg per m/s",
        estimate: 0.96,
        ci: Some([0.42, 1.50]),
    },
    Published {
        name: "RA pre-flexion vs grade",
        unit: "deg per deg",
        estimate: 3.30,
        ci: Some([1.83, 4.77]),
    },
    Published {
        name: "RD − LW peak resistive knee torque (0.4 m/s)",
        unit: "Nm/kg",
        estimate: 0.164,
        ci: Some([0.051, 0.277]),
    },
    Published {
        name: "RD peak resistive knee torque vs grade",
        unit: "Nm/kg per deg",
        estimate: 0.014,
        ci: None,
    },
];

/// The paper's deployed results for the relations of [`PAPER_TRAINING`] (estimate, p; the RD −
/// LW p is published as < 0.001), where it reports one.
pub const PAPER_DEPLOYED: [Option<(f64, f64)>; 4] = [
    Some((0.85, 0.001)),
    Some((2.92, 0.027)),
    Some((0.162, 0.001)),
    None,
];

/// Whether the deployed fit keeps the training fit's relation: the first hypothesis, tested
/// against our own training data (not the paper's). A relation without a significant training
/// effect has nothing to keep.
pub fn kept(training: Option<&Fit>, deployed: Option<&Fit>) -> &'static str {
    let (Some(t), Some(d)) = (training, deployed) else {
        return "not testable: no fit (see the notes in `results.json`)";
    };
    if t.p >= 0.05 {
        return "no significant training effect to keep";
    }
    let same_sign = t.beta.signum() == d.beta.signum();
    match (same_sign, d.p < 0.05) {
        (true, true) if (t.ci[0]..=t.ci[1]).contains(&d.beta) => {
            "**kept**: same sign, significant, inside the training CI"
        }
        (true, true) => "kept in sign and significance, not in size (outside the training CI)",
        (true, false) => "same sign, not significant",
        (false, _) => "**not kept**: opposite sign",
    }
}

/// The training fits of `r`, in the order of [`PAPER_TRAINING`].
pub fn fits(r: &Results) -> [&SideBySide; 4] {
    [
        &r.lw_speed_slope,
        &r.ra_grade_slope,
        &r.rd_minus_lw_knee,
        &r.rd_grade_slope,
    ]
}

/// Whether `fit`'s estimate lies in the published CI (`None` without a fit or a CI).
pub fn inside_paper_ci(fit: Option<&Fit>, p: &Published) -> Option<bool> {
    let (f, ci) = (fit?, p.ci?);
    Some((ci[0]..=ci[1]).contains(&f.beta))
}

/// Falls and walked strides of the demonstrator per condition (all trials of that condition):
/// the simulator's prosthetic-side strides in walking modes, the fallen ones included.
pub fn falls_by_condition(trials: &[Trial]) -> BTreeMap<String, (u32, u32)> {
    let mut m: BTreeMap<String, (u32, u32)> = BTreeMap::new();
    for t in trials {
        let e = m.entry(t.condition.name()).or_default();
        e.0 += t.run.stats.falls;
        // The simulator counts completed strides; a fallen one is counted as a fall only.
        e.1 += t.run.stats.falls
            + Mode::WALKING
                .iter()
                .map(|&w| t.run.stats.strides[w as usize])
                .sum::<u32>();
    }
    m
}

/// Falls and walked strides (the fallen ones included) of the demonstrator per walking mode,
/// over every trial.
pub fn falls_by_mode(trials: &[Trial]) -> Vec<(Mode, u32, u32)> {
    Mode::WALKING
        .iter()
        .map(|&m| {
            let (f, n) = trials.iter().fold((0, 0), |(f, n), t| {
                (
                    f + t.run.stats.falls_per_mode[m as usize],
                    n + t.run.stats.strides[m as usize] + t.run.stats.falls_per_mode[m as usize],
                )
            });
            (m, f, n)
        })
        .collect()
}

/// The relations and falls as Markdown.
pub fn markdown(r: &Results, trials: &[Trial]) -> String {
    let mut s = String::from(
        "| relation (training data) | ours | 95 % CI | p | paper | paper's 95 % CI | ours inside the paper's CI |\n|---|---|---|---|---|---|---|\n",
    );
    for (p, f) in PAPER_TRAINING.iter().zip(fits(r)) {
        let t = f.training.as_ref();
        let (est, ci, pv) = match t {
            Some(f) => (
                format!("{:.3}", f.beta),
                format!("[{:.3}, {:.3}]", f.ci[0], f.ci[1]),
                if f.p < 0.001 {
                    "< 0.001".to_string()
                } else {
                    format!("{:.3}", f.p)
                },
            ),
            None => ("not fitted".into(), "—".into(), "—".into()),
        };
        let inside = match inside_paper_ci(t, p) {
            Some(true) => "yes",
            Some(false) => "**no**",
            None => "—",
        };
        s += &format!(
            "| {} ({}) | {est} | {ci} | {pv} | {} | {} | {inside} |\n",
            p.name,
            p.unit,
            p.estimate,
            p.ci.map_or("—".to_string(), |c| format!("[{}, {}]", c[0], c[1]))
        );
    }
    s += "\n| mode | strides (fallen ones included) | falls | falls per stride |\n|---|---|---|---|\n";
    for (m, falls, strides) in falls_by_mode(trials) {
        s += &format!(
            "| {} | {strides} | {falls} | {:.2} % |\n",
            m.abbrev(),
            100.0 * f64::from(falls) / f64::from(strides.max(1))
        );
    }
    s += "\n| condition | strides (fallen ones included) | falls | falls per stride |\n|---|---|---|---|\n";
    for (c, (falls, strides)) in falls_by_condition(trials) {
        s += &format!(
            "| {c} | {strides} | {falls} | {:.2} % |\n",
            100.0 * f64::from(falls) / f64::from(strides.max(1))
        );
    }
    s
}

/// One state's parameters out of a mode's table.
type StateOf = fn(&osl_control::impedance::ModeParams) -> osl_control::impedance::StateParams;

/// How much the subjects' own tables differ, as Markdown: per mode and state, each joint's
/// stiffness (mean and coefficient of variation across subjects) and equilibrium angle (mean ±
/// SD), in the config's units (`k` Nm/rad per kg). Each subject's table is tuned on that
/// subject's own walk (`osl-analyze calibrate --per-subject`), so this is the tuning spread the
/// labels carry from person to person.
pub fn tuning_spread(tables: &BTreeMap<u8, osl_config::ImpedanceParams>) -> String {
    fn mean_sd(v: &[f64]) -> (f64, f64) {
        let n = v.len().max(1) as f64;
        let m = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
        (m, var.sqrt())
    }
    let mut s = format!(
        "Tuning spread across the {} subjects' tables (k: mean, coefficient of variation; \
         θeq: mean ± SD, at each mode's reference condition):\n\n\
         | mode | state | knee k | knee θeq, ° | ankle k | ankle θeq, ° |\n|---|---|---|---|---|---|\n",
        tables.len()
    );
    if tables.is_empty() {
        return s;
    }
    for &mode in &crate::calibrate::MODES {
        let states: [(&str, StateOf); 4] = [
            ("early stance", |m| m.early_stance),
            ("late stance", |m| m.late_stance),
            ("swing flexion", |m| m.swing_flexion),
            ("swing extension", |m| m.swing_extension),
        ];
        for (name, state) in states {
            let mut cells = Vec::new();
            for joint in [0, 1] {
                let j = |t: &osl_config::ImpedanceParams| {
                    let st = state(t.for_mode(mode));
                    if joint == 0 { st.knee } else { st.ankle }
                };
                let (km, ksd) = mean_sd(
                    &tables
                        .values()
                        .map(|t| f64::from(j(t).k))
                        .collect::<Vec<_>>(),
                );
                let (tm, tsd) = mean_sd(
                    &tables
                        .values()
                        .map(|t| f64::from(j(t).theta_eq_deg))
                        .collect::<Vec<_>>(),
                );
                cells.push(format!(
                    "{km:.2} ({:.0} %)",
                    100.0 * ksd / km.abs().max(1e-9)
                ));
                cells.push(format!("{tm:.1} ± {tsd:.1}"));
            }
            s += &format!("| {} | {name} | {} |\n", mode.abbrev(), cells.join(" | "));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fit(beta: f64, ci: [f64; 2], p: f64) -> Fit {
        Fit {
            beta,
            ci,
            df: 10.0,
            p,
            formula: String::new(),
            n_obs: 100,
            n_subjects: 4,
        }
    }

    #[test]
    fn a_relation_is_kept_only_with_the_same_sign_significance_and_size() {
        let t = fit(1.0, [0.8, 1.2], 0.001);
        assert!(kept(Some(&t), Some(&fit(0.9, [0.5, 1.3], 0.01))).starts_with("**kept**"));
        assert!(kept(Some(&t), Some(&fit(0.4, [0.1, 0.7], 0.01))).contains("not in size"));
        assert!(kept(Some(&t), Some(&fit(0.9, [-0.5, 2.3], 0.2))).contains("not significant"));
        assert!(kept(Some(&t), Some(&fit(-0.9, [-1.3, -0.5], 0.01))).contains("not kept"));
        assert!(kept(Some(&t), None).starts_with("not testable"));
        let flat = fit(0.1, [-0.3, 0.5], 0.6);
        assert!(kept(Some(&flat), Some(&t)).starts_with("no significant training effect"));
    }

    #[test]
    fn the_tuning_spread_is_zero_for_one_table_and_shows_a_difference() {
        let base = osl_config::ImpedanceParams::default();
        let same: BTreeMap<u8, _> = [(1, base.clone()), (2, base.clone())].into();
        let row = |s: &str| {
            s.lines()
                .find(|l| l.starts_with("| SA | late stance |"))
                .map(str::to_string)
                .expect("row")
        };
        let k = base.stair_ascent.late_stance.knee.k;
        assert!(row(&tuning_spread(&same)).contains(&format!("{k:.2} (0 %)")));
        let mut other = base.clone();
        other.stair_ascent.late_stance.knee.k = 2.0 * k;
        other.stair_ascent.late_stance.knee.theta_eq_deg += 2.0;
        let two: BTreeMap<u8, _> = [(1, base), (2, other)].into();
        let r = row(&tuning_spread(&two));
        // Two values k and 2k: mean 1.5 k, sample SD k / sqrt 2, CV 47 %; θeq SD sqrt 2.
        assert!(r.contains(&format!("{:.2} (47 %)", 1.5 * k)), "{r}");
        assert!(r.contains("± 1.4"), "{r}");
    }
}
