//! The report's figures from the trials (the drawing itself is the crate's [`crate::figures`]).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use osl_msgs::Mode;
use osl_sim::protocol::Condition;

use super::attribution::AblationRow;
use super::results::IgSummary;
use super::statistics::{CONTRAST_LW_SPEED, mean};
use crate::protocol::{StrideMetrics, Trial};

/// x–y points of a figure.
pub type Points = Vec<(f64, f64)>;

/// Mean of `y` over the strides of `mode` for each (subject, condition key), then the mean over
/// subjects per key: (per-subject points, cohort mean line).
pub fn by_condition(
    trials: &[Trial],
    mode: Mode,
    key: fn(&Condition) -> Option<f32>,
    y: fn(&StrideMetrics) -> f32,
) -> (BTreeMap<u32, Points>, Points) {
    let mut subj: BTreeMap<u32, Vec<(f64, f64)>> = BTreeMap::new();
    let mut per_key: BTreeMap<i64, Vec<f64>> = BTreeMap::new();
    for t in trials {
        let Some(x) = key(&t.condition) else { continue };
        let v: Vec<f64> = t
            .strides
            .iter()
            .filter(|s| s.mode == mode)
            .map(|s| f64::from(y(s)))
            .filter(|v| v.is_finite())
            .collect();
        if v.is_empty() {
            continue;
        }
        let m = mean(&v);
        subj.entry(t.walker.index)
            .or_default()
            .push((f64::from(x), m));
        per_key
            .entry((x * 100.0).round() as i64)
            .or_default()
            .push(m);
    }
    let line = per_key
        .into_iter()
        .map(|(k, v)| (k as f64 / 100.0, mean(&v)))
        .collect();
    (subj, line)
}

fn lw_speed(c: &Condition) -> Option<f32> {
    match c {
        Condition::Level(v) => Some(*v),
        _ => None,
    }
}

fn ra_grade(c: &Condition) -> Option<f32> {
    match c {
        Condition::RampAscent(g) => Some(*g),
        _ => None,
    }
}

/// Subject-mean ± 1.96 SE across subjects of `y` over the strides of `mode` in trials that
/// `keep` selects: (mean, lo, hi).
fn subject_mean_ci(
    trials: &[Trial],
    keep: &dyn Fn(&Trial) -> bool,
    mode: Mode,
    y: fn(&StrideMetrics) -> f32,
) -> (f64, f64, f64) {
    let mut subj: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
    for t in trials.iter().filter(|t| keep(t)) {
        for s in t.strides.iter().filter(|s| s.mode == mode) {
            subj.entry(t.walker.index)
                .or_default()
                .push(f64::from(y(s)));
        }
    }
    let means: Vec<f64> = subj.values().map(|v| mean(v)).collect();
    let m = mean(&means);
    let n = means.len() as f64;
    let sd = (means.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
    let h = 1.96 * sd / n.sqrt();
    (m, m - h, m + h)
}

/// Draws every figure of the report into `out`.
pub fn figures(
    out: &Path,
    training: &[Trial],
    deployed: &[Trial],
    names: &BTreeMap<u32, &'static str>,
    ablation_rows: &[AblationRow],
    ig: Option<&IgSummary>,
) -> anyhow::Result<()> {
    use crate::figures::{GREY, PALETTE, Series, Style};
    let subject_series = |subj: &BTreeMap<u32, Vec<(f64, f64)>>| -> Vec<Series> {
        subj.iter()
            .enumerate()
            .map(|(i, (k, pts))| Series {
                name: names.get(k).copied().unwrap_or("?").to_string(),
                color: PALETTE[i % PALETTE.len()],
                style: Style::Points,
                points: pts.clone(),
            })
            .collect()
    };
    let mean_series = |name: &str, color, style, pts: Vec<(f64, f64)>| Series {
        name: name.to_string(),
        color,
        style,
        points: pts,
    };
    let black = plotters::style::RGBColor(0, 0, 0);
    // The figures of a stride metric over a condition axis share one layout: each subject's mean
    // per condition as points, the deployed cohort's mean as a line and, with `reference`, the
    // training cohort's mean as a grey line. `labels` are the title and the x and y axes.
    let condition_png = |file: &str,
                         labels: [&str; 3],
                         mode: Mode,
                         key: fn(&Condition) -> Option<f32>,
                         y: fn(&StrideMetrics) -> f32,
                         reference: Option<&[Trial]>|
     -> anyhow::Result<()> {
        let (subj, line) = by_condition(deployed, mode, key, y);
        let mut s = subject_series(&subj);
        s.push(mean_series("deployed mean", black, Style::Line, line));
        if let Some(training) = reference {
            let (_, train) = by_condition(training, mode, key, y);
            s.push(mean_series("training mean", GREY, Style::Reference, train));
        }
        let [title, x_desc, y_desc] = labels;
        crate::figures::xy_png(&out.join(file), title, x_desc, y_desc, &s)
    };
    // (a) peak ankle torque vs speed.
    condition_png(
        "ankle_speed.png",
        [
            "Peak stance ankle torque vs walking speed",
            "speed (m/s)",
            "peak plantarflexion torque (Nm/kg)",
        ],
        Mode::LevelWalk,
        lw_speed,
        |s| s.peak_ankle_nm_per_kg,
        Some(training),
    )?;
    // (c) peak M_y vs speed.
    condition_png(
        "my_speed.png",
        [
            "Peak load-cell sagittal moment M_y vs speed",
            "speed (m/s)",
            "peak |M_y| (Nm/kg)",
        ],
        Mode::LevelWalk,
        lw_speed,
        |s| s.peak_my_nm_per_kg,
        None,
    )?;
    // (d) real vs M_y-zeroed prediction.
    let by_speed = |f: fn(&AblationRow) -> f64| -> Vec<(f64, f64)> {
        let mut m: BTreeMap<i64, Vec<f64>> = BTreeMap::new();
        for r in ablation_rows {
            m.entry((r.1 * 100.0).round() as i64)
                .or_default()
                .push(f(r));
        }
        m.into_iter()
            .map(|(k, v)| (k as f64 / 100.0, mean(&v)))
            .collect()
    };
    crate::figures::xy_png(
        &out.join("my_zeroed.png"),
        "Predicted peak ankle torque: real vs M_y zeroed",
        "speed (m/s)",
        "predicted peak plantarflexion torque (Nm/kg)",
        &[
            mean_series("real (as deployed)", black, Style::Line, by_speed(|r| r.2)),
            mean_series("M_y zeroed", PALETTE[3], Style::Line, by_speed(|r| r.3)),
        ],
    )?;
    // Ramp ascent pre-flexion vs grade.
    condition_png(
        "ra_preflexion.png",
        [
            "Ramp ascent: knee stance pre-flexion vs grade",
            "grade (deg)",
            "peak knee flexion, first 30 % of stance (deg)",
        ],
        Mode::RampAscent,
        ra_grade,
        |s| s.preflexion_deg,
        Some(training),
    )?;
    // LW (0.4 m/s) vs RD peak resistive knee torque.
    let knee = |s: &StrideMetrics| s.peak_knee_resist_nm_per_kg;
    let lw = |t: &Trial| t.condition == Condition::Level(CONTRAST_LW_SPEED);
    let rd = |t: &Trial| matches!(t.condition, Condition::RampDescent(_));
    let group = |trials: &[Trial]| {
        let (a, al, ah) = subject_mean_ci(trials, &lw, Mode::LevelWalk, knee);
        let (b, bl, bh) = subject_mean_ci(trials, &rd, Mode::RampDescent, knee);
        vec![
            ("LW 0.4".to_string(), a, al, ah),
            ("RD".to_string(), b, bl, bh),
        ]
    };
    crate::figures::means_png(
        &out.join("rd_lw_knee.png"),
        "peak resistive knee torque (Nm/kg)",
        &[
            ("training".to_string(), group(training)),
            ("deployed".to_string(), group(deployed)),
        ],
    )?;
    // IG top 10.
    if let Some(ig) = ig {
        let bars: Vec<(String, f64)> = ig.top10.iter().map(|c| (c.channel.clone(), c.ig)).collect();
        crate::figures::bars_png(
            &out.join("ig_top10.png"),
            "Integrated gradients: predicted peak ankle torque, LW (top 10 channels)",
            "mean signed IG (Nm/kg)",
            &bars,
        )?;
    }
    stairs_png(out, training, deployed, names)
}

/// Stair strides of the transfemoral participant for both leading-limb circuits, mean stride
/// profiles per stair mode, against the training subjects' mean on the training circuit.
fn stairs_png(
    out: &Path,
    training: &[Trial],
    deployed: &[Trial],
    names: &BTreeMap<u32, &'static str>,
) -> anyhow::Result<()> {
    use crate::figures::{GREY, PALETTE, Series, Style};
    use crate::strides::{POINTS, mode_mean, strides};
    let tf = names
        .iter()
        .find(|(_, n)| n.starts_with("TF"))
        .map(|(k, _)| *k)
        .context("no transfemoral participant")?;
    let training_strides: Vec<_> = training
        .iter()
        .filter(|t| matches!(t.condition, Condition::Stairs { .. }))
        .flat_map(|t| strides(&t.run.ticks, t.walker.subject.mass_kg))
        .collect();
    let mut panels = Vec::new();
    for t in deployed
        .iter()
        .filter(|t| t.walker.index == tf && matches!(t.condition, Condition::Stairs { .. }))
    {
        let st = strides(&t.run.ticks, t.walker.subject.mass_kg);
        for mode in [Mode::StairAscent, Mode::StairDescent] {
            let (Some(m), reference) = (mode_mean(&st, mode), mode_mean(&training_strides, mode))
            else {
                continue;
            };
            let pct = |v: &[f32; POINTS]| -> Vec<(f64, f64)> {
                v.iter()
                    .enumerate()
                    .map(|(k, y)| (k as f64, f64::from(*y)))
                    .collect()
            };
            for (quantity, unit, pick) in [("angle", "deg", 0usize), ("torque", "Nm/kg", 1usize)] {
                let mut s = Vec::new();
                for (j, joint) in ["knee", "ankle"].iter().enumerate() {
                    let of = |mm: &crate::strides::ModeMean| {
                        if pick == 0 {
                            pct(&mm.angles_deg[j])
                        } else {
                            pct(&mm.tau_nm_per_kg[j])
                        }
                    };
                    s.push(Series {
                        name: format!("{joint} ({} strides)", m.n),
                        color: PALETTE[if j == 0 { 2 } else { 0 }],
                        style: Style::Reference,
                        points: of(&m),
                    });
                    if let Some(r) = reference.as_ref() {
                        s.push(Series {
                            name: format!("{joint}, training mean"),
                            color: GREY,
                            style: Style::Reference,
                            points: of(r),
                        });
                    }
                }
                panels.push((
                    format!(
                        "{} {}: {} {quantity}",
                        names[&tf],
                        t.condition.name(),
                        mode.abbrev()
                    ),
                    "% stride",
                    unit,
                    s,
                ));
            }
        }
    }
    let rows = panels.len().div_ceil(2).max(1);
    crate::figures::grid_png(&out.join("stairs.png"), rows, 2, &panels)
}
