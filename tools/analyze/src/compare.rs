//! The TCN policy against the impedance baseline that produced its training demonstrations, on
//! the same simulated user and circuit: strides, falls, what the gate did, and how far the mean
//! joint-angle profiles of each mode lie from the demonstrator's.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use osl_ml::dataset::STANCE_LEAD;
use osl_msgs::Mode;
use plotters::prelude::*;
use serde::Serialize;

use crate::offline::{GateCounts, OfflineRun};
use crate::strides::{self, ModeMean, POINTS};

/// One policy's row of the comparison.
#[derive(Debug, Clone, Serialize)]
pub struct PolicyRow {
    /// `impedance` or `tcn`.
    pub policy: String,
    /// Simulated seconds.
    pub sim_s: f64,
    /// Wall-clock seconds of the in-process run.
    pub wall_s: f64,
    /// Completed strides per mode (the simulator's count), by mode abbreviation.
    pub strides: serde_json::Map<String, serde_json::Value>,
    /// Falls.
    pub falls: u32,
    /// Falls per mode, by mode abbreviation.
    pub falls_per_mode: serde_json::Map<String, serde_json::Value>,
    /// The gate's counts.
    pub gate: GateCounts,
    /// The simulated user's gait scorecard per mode (`osl_backends::sim::scorecard_json`).
    pub scorecard: serde_json::Value,
}

/// RMS difference of the TCN's mean profile to the demonstrator's, one mode.
#[derive(Debug, Clone, Serialize)]
pub struct ModeDiff {
    /// Mode abbreviation.
    pub mode: String,
    /// Strides averaged: demonstrator, TCN.
    pub strides: [usize; 2],
    /// Knee angle RMS difference, deg.
    pub knee_deg: f32,
    /// Ankle angle RMS difference, deg.
    pub ankle_deg: f32,
    /// Knee torque RMS difference, Nm/kg.
    pub knee_tau_nm_per_kg: f32,
    /// Ankle torque RMS difference, Nm/kg.
    pub ankle_tau_nm_per_kg: f32,
}

/// The TCNs' predictions in shadow mode under the demonstrator, scored against what then
/// happened in the loop: the same targets the training labels are made of (applied torque
/// [`STANCE_LEAD`] samples later in stance, joint angles 10 and 100 ms later in swing), on a user and circuit the
/// dataset does not contain.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ShadowScores {
    /// Stance ticks scored (truth stance now and [`STANCE_LEAD`] samples later).
    pub stance_ticks: usize,
    /// Stance torque RMS error, knee and ankle, Nm/kg.
    pub stance_rms_nm_per_kg: [f32; 2],
    /// Stance torque R², knee and ankle.
    pub stance_r2: [f32; 2],
    /// Swing ticks scored (truth swing now).
    pub swing_ticks: usize,
    /// Swing +10 ms position RMS error, knee and ankle, rad.
    pub swing_10ms_rms_rad: [f32; 2],
    /// Swing +100 ms position RMS error, knee and ankle, rad.
    pub swing_100ms_rms_rad: [f32; 2],
}

/// Scores the shadow predictions of `r` (None when the run had no shadow).
pub fn shadow_scores(r: &OfflineRun) -> Option<ShadowScores> {
    let t = &r.ticks;
    if t.iter().all(|k| k.shadow.stance_tau_nm_per_kg[0].is_nan()) {
        return None;
    }
    let mut st: [Vec<(f32, f32)>; 2] = Default::default();
    let mut sw10 = [0f64; 2];
    let mut sw100 = [0f64; 2];
    let mut n_sw = 0usize;
    for i in 0..t.len().saturating_sub(10) {
        let s = &t[i].shadow;
        if t[i].stance && t[i + STANCE_LEAD].stance {
            for (j, v) in st.iter_mut().enumerate() {
                v.push((
                    s.stance_tau_nm_per_kg[j],
                    t[i + STANCE_LEAD].tau_nm[j] / r.mass_kg,
                ));
            }
        }
        if !t[i].stance {
            n_sw += 1;
            for j in 0..2 {
                sw10[j] += f64::from(s.swing_10ms_rad[j] - t[i + 1].angles_rad[j]).powi(2);
                sw100[j] += f64::from(s.swing_100ms_rad[j] - t[i + 10].angles_rad[j]).powi(2);
            }
        }
    }
    let rms = |v: f64, n: usize| (v / n.max(1) as f64).sqrt() as f32;
    let stance = |v: &[(f32, f32)]| -> (f32, f32) {
        let n = v.len().max(1) as f64;
        let mean = v.iter().map(|p| f64::from(p.1)).sum::<f64>() / n;
        let ss_res: f64 = v.iter().map(|p| f64::from(p.0 - p.1).powi(2)).sum();
        let ss_tot: f64 = v.iter().map(|p| (f64::from(p.1) - mean).powi(2)).sum();
        (
            (ss_res / n).sqrt() as f32,
            (1.0 - ss_res / ss_tot.max(1e-12)) as f32,
        )
    };
    let (k, a) = (stance(&st[0]), stance(&st[1]));
    Some(ShadowScores {
        stance_ticks: st[0].len(),
        stance_rms_nm_per_kg: [k.0, a.0],
        stance_r2: [k.1, a.1],
        swing_ticks: n_sw,
        swing_10ms_rms_rad: [rms(sw10[0], n_sw), rms(sw10[1], n_sw)],
        swing_100ms_rms_rad: [rms(sw100[0], n_sw), rms(sw100[1], n_sw)],
    })
}

/// The whole comparison (`compare.json`).
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// Schema name.
    pub schema: &'static str,
    /// Demonstrator first, then the TCN.
    pub policies: Vec<PolicyRow>,
    /// Per-mode profile differences (modes where both policies completed strides).
    pub profile_rms: Vec<ModeDiff>,
    /// The TCNs in shadow mode under the demonstrator.
    pub shadow: Option<ShadowScores>,
}

/// One policy's row of the comparison: strides, falls, gate verdicts and the scorecard.
pub fn row(r: &OfflineRun) -> PolicyRow {
    let mut strides = serde_json::Map::new();
    let mut falls_per_mode = serde_json::Map::new();
    for m in Mode::WALKING {
        strides.insert(m.abbrev().into(), r.stats.strides[m as usize].into());
        falls_per_mode.insert(m.abbrev().into(), r.stats.falls_per_mode[m as usize].into());
    }
    PolicyRow {
        policy: format!("{:?}", r.policy).to_lowercase(),
        sim_s: r.stats.sim_time_s,
        wall_s: r.wall_s,
        strides,
        falls: r.stats.falls,
        falls_per_mode,
        gate: r.gate,
        scorecard: osl_backends::sim::scorecard_json(&r.scorecard),
    }
}

/// One mode's mean profiles: the demonstrator's and the TCN's (None without strides).
pub type ModeMeans = (Mode, Option<ModeMean>, Option<ModeMean>);

/// Compares `demo` (the impedance baseline) with `tcn`; returns the comparison and the mean
/// profiles per mode (demonstrator, TCN) for the plot.
pub fn compare(demo: &OfflineRun, tcn: &OfflineRun) -> (Comparison, Vec<ModeMeans>) {
    let sd = strides::strides(&demo.ticks, demo.mass_kg);
    let st = strides::strides(&tcn.ticks, tcn.mass_kg);
    let means: Vec<_> = Mode::WALKING
        .iter()
        .map(|&m| (m, strides::mode_mean(&sd, m), strides::mode_mean(&st, m)))
        .collect();
    let profile_rms = means
        .iter()
        .filter_map(|(m, d, t)| {
            let (d, t) = (d.as_ref()?, t.as_ref()?);
            Some(ModeDiff {
                mode: m.abbrev().into(),
                strides: [d.n, t.n],
                knee_deg: strides::rms_diff(&d.angles_deg[0], &t.angles_deg[0]),
                ankle_deg: strides::rms_diff(&d.angles_deg[1], &t.angles_deg[1]),
                knee_tau_nm_per_kg: strides::rms_diff(&d.tau_nm_per_kg[0], &t.tau_nm_per_kg[0]),
                ankle_tau_nm_per_kg: strides::rms_diff(&d.tau_nm_per_kg[1], &t.tau_nm_per_kg[1]),
            })
        })
        .collect();
    (
        Comparison {
            schema: "osl-compare/2",
            policies: vec![row(demo), row(tcn)],
            profile_rms,
            shadow: shadow_scores(demo),
        },
        means,
    )
}

/// The comparison as Markdown tables.
pub fn markdown(c: &Comparison) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "| policy | sim s | wall s | LW | RA | RD | SA | SD | falls | applied | withheld | invalid | safe entries |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for p in &c.policies {
        let n = |m: &str| p.strides.get(m).and_then(|v| v.as_u64()).unwrap_or(0);
        let _ = writeln!(
            s,
            "| {} | {:.0} | {:.1} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            p.policy,
            p.sim_s,
            p.wall_s,
            n("LW"),
            n("RA"),
            n("RD"),
            n("SA"),
            n("SD"),
            p.falls,
            p.gate.applied,
            p.gate.missing,
            p.gate.invalid(),
            p.gate.safe_entries
        );
    }
    scorecard_markdown(&mut s, c);
    let _ = writeln!(
        s,
        "\nMean stride profiles, TCN vs demonstrator (RMS over 0–100 % of the stride):\n"
    );
    let _ = writeln!(
        s,
        "| mode | strides (demo / TCN) | knee angle (deg) | ankle angle (deg) | knee torque (Nm/kg) | ankle torque (Nm/kg) |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    for d in &c.profile_rms {
        let _ = writeln!(
            s,
            "| {} | {} / {} | {:.1} | {:.1} | {:.3} | {:.3} |",
            d.mode,
            d.strides[0],
            d.strides[1],
            d.knee_deg,
            d.ankle_deg,
            d.knee_tau_nm_per_kg,
            d.ankle_tau_nm_per_kg
        );
    }
    if let Some(sh) = &c.shadow {
        let _ = writeln!(
            s,
            "\nThe TCNs in shadow mode under the demonstrator (predictions against what happened \
             next in the loop):\n\n| | knee | ankle |\n|---|---|---|\n\
             | stance torque +{lead} ms, RMS (Nm/kg), {} ticks | {:.3} | {:.3} |\n\
             | stance torque +{lead} ms, R² | {:.2} | {:.2} |\n\
             | swing angle +10 ms, RMS (deg), {} ticks | {:.1} | {:.1} |\n\
             | swing angle +100 ms, RMS (deg) | {:.1} | {:.1} |",
            sh.stance_ticks,
            sh.stance_rms_nm_per_kg[0],
            sh.stance_rms_nm_per_kg[1],
            sh.stance_r2[0],
            sh.stance_r2[1],
            sh.swing_ticks,
            sh.swing_10ms_rms_rad[0].to_degrees(),
            sh.swing_10ms_rms_rad[1].to_degrees(),
            sh.swing_100ms_rms_rad[0].to_degrees(),
            sh.swing_100ms_rms_rad[1].to_degrees(),
            lead = STANCE_LEAD * 10,
        );
    }
    s
}

/// The gait scorecard of each policy per mode: steady and all strides walking well, falls by kind,
/// hiking, and the figure most often out of band with its worst stride's time.
fn scorecard_markdown(s: &mut String, c: &Comparison) {
    let _ = writeln!(
        s,
        "\nGait scorecard (the simulated user's judgement, docs/judge.md; a mode passes with no fall \
         in any stride and at least 90 % of its steady strides walking well; transition strides \
         into and out of a mode are scored in the all-strides column but do not decide):\n"
    );
    let rows: Vec<(&str, &serde_json::Value)> = c
        .policies
        .iter()
        .map(|p| (p.policy.as_str(), &p.scorecard))
        .collect();
    scorecard_table(s, "policy", &rows);
}

/// One table row per (row label, walking mode) of scorecards in the shape of
/// `osl_backends::sim::scorecard_json`. The last column names the figure most often out of band
/// and its worst stride: the figure's `worst_stride` where the caller named it (the paper names
/// participant and condition), else the stride's time.
pub fn scorecard_table(s: &mut String, label: &str, rows: &[(&str, &serde_json::Value)]) {
    let _ = writeln!(
        s,
        "| {label} | mode | steady strides walking well | all strides walking well | passes | buckles | trips | missed steps | max hike (cm) | most often out of band (worst stride at) |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
    for (name, card) in rows {
        for m in Mode::WALKING {
            let ms = &card[m.abbrev()];
            let n = |k: &str| ms[k].as_u64().unwrap_or(0);
            let worst = ms["figures"]
                .as_object()
                .and_then(|f| {
                    f.iter()
                        .filter(|(_, v)| v["out_of_band"].as_u64().is_some_and(|n| n > 0))
                        .max_by_key(|(_, v)| v["out_of_band"].as_u64())
                })
                .map_or("none".to_string(), |(k, v)| {
                    let at = v["worst_stride"]
                        .as_str()
                        .map_or_else(|| format!("{} s", v["worst_t_s"]), str::to_string);
                    format!("{k}: {} ({at})", v["out_of_band"])
                });
            let _ = writeln!(
                s,
                "| {} | {} | {} / {} | {} / {} | {} | {} | {} | {} | {:.1} | {} |",
                name,
                m.abbrev(),
                n("steady_walks_well"),
                n("steady"),
                n("walks_well"),
                n("strides"),
                if ms["passes"].as_bool() == Some(true) {
                    "yes"
                } else {
                    "no"
                },
                n("buckles"),
                n("trips"),
                n("missed_steps"),
                ms["max_hike_m"].as_f64().unwrap_or(0.0) * 100.0,
                worst
            );
        }
    }
}

/// Mean knee and ankle angle per mode, demonstrator (blue) and TCN (red), one row per mode.
pub fn profiles_png(means: &[ModeMeans], path: &Path) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (900, 1150)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((means.len(), 2));
    let blue = RGBColor(31, 119, 180);
    let red = RGBColor(214, 39, 40);
    for (r, (mode, demo, tcn)) in means.iter().enumerate() {
        for (j, joint) in ["knee", "ankle"].iter().enumerate() {
            let curves: Vec<(&str, RGBColor, &ModeMean)> =
                [("demonstrator", blue, demo), ("TCN", red, tcn)]
                    .into_iter()
                    .filter_map(|(n, c, m)| m.as_ref().map(|m| (n, c, m)))
                    .collect();
            let (lo, hi) = curves
                .iter()
                .flat_map(|(_, _, m)| m.angles_deg[j])
                .fold((f32::MAX, f32::MIN), |(l, h), v| (l.min(v), h.max(v)));
            let (lo, hi) = if lo <= hi {
                (lo - 3.0, hi + 3.0)
            } else {
                (-10.0, 10.0)
            };
            let mut chart = ChartBuilder::on(&panels[r * 2 + j])
                .caption(
                    format!("{} {joint} angle", mode.abbrev()),
                    ("sans-serif", 18),
                )
                .margin(8)
                .x_label_area_size(30)
                .y_label_area_size(45)
                .build_cartesian_2d(0f32..100f32, lo..hi)?;
            chart
                .configure_mesh()
                .x_desc("% stride")
                .y_desc("deg")
                .draw()?;
            for (name, c, m) in curves {
                let pts = (0..POINTS).map(|k| (k as f32, m.angles_deg[j][k]));
                chart
                    .draw_series(LineSeries::new(pts, c.stroke_width(2)))?
                    .label(format!("{name} ({} strides)", m.n))
                    .legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 18, y)], c.stroke_width(2))
                    });
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()?;
        }
    }
    root.present()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
