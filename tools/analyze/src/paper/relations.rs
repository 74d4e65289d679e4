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
