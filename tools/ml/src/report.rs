//! The evaluation report: `REPORT.md` with the paper's Table I layout, the baseline comparison,
//! and PNG plots (plotters).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;

use crate::eval::{EvalReport, MODE_NAMES};

const COLORS: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
];

/// Draws the series legend of one report panel at `pos`, on a translucent white box with a black
/// border: one legend style for every report plot.
fn draw_legend<'a, 'b: 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, BitMapBackend<'b>, CT>,
    pos: SeriesLabelPosition,
) -> anyhow::Result<()> {
    chart
        .configure_series_labels()
        .position(pos)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    Ok(())
}

/// Swing R² against prediction horizon, one panel per joint, one colour per mode; the TCN
/// solid, the no-history baseline dashed.
pub fn swing_horizon_png(rep: &EvalReport, path: &Path) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (1200, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, 2));
    let all: Vec<f64> = ["tcn", "baseline"]
        .iter()
        .flat_map(|m| {
            MODE_NAMES.iter().flat_map(move |mode| {
                ["knee", "ankle"]
                    .iter()
                    .flat_map(move |j| rep.swing_curve(m, mode, j))
            })
        })
        .filter(|v| v.is_finite())
        .collect();
    let lo = all.iter().copied().fold(1.0f64, f64::min).clamp(-1.0, 0.9) - 0.05;
    for (panel, joint) in panels.iter().zip(["knee", "ankle"]) {
        let mut chart = ChartBuilder::on(panel)
            .caption(
                format!("Swing {joint} position R² vs horizon ({} folds)", rep.folds),
                ("sans-serif", 22),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0f64..310f64, lo..1.02f64)?;
        chart
            .configure_mesh()
            .x_desc("prediction horizon (ms)")
            .y_desc("R²")
            .draw()?;
        for (i, mode) in MODE_NAMES.iter().enumerate() {
            let c = COLORS[i];
            let pts = |m: &str| -> Vec<(f64, f64)> {
                rep.swing_curve(m, mode, joint)
                    .into_iter()
                    .enumerate()
                    .filter(|(_, v)| v.is_finite())
                    .map(|(k, v)| ((k + 1) as f64 * 10.0, v))
                    .collect()
            };
            chart
                .draw_series(LineSeries::new(pts("tcn"), c.stroke_width(2)))?
                .label(format!("{mode} TCN"))
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], c.stroke_width(2)));
            chart.draw_series(DashedLineSeries::new(
                pts("baseline"),
                6,
                4,
                c.stroke_width(1),
            ))?;
        }
        draw_legend(&mut chart, SeriesLabelPosition::LowerLeft)?;
    }
    root.present()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Stance R² by mode, TCN vs no-history baseline, one panel per joint (bars with ±sd whiskers).
pub fn stance_bars_png(rep: &EvalReport, path: &Path) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (1200, 450)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, 2));
    for (panel, joint) in panels.iter().zip(["knee", "ankle"]) {
        let mut lo = 0.0f64;
        for m in ["tcn", "baseline"] {
            for mode in MODE_NAMES {
                if let Some(v) = rep.stance_cell(m, mode, joint) {
                    lo = lo.min(v.mean - v.sd);
                }
            }
        }
        let mut chart = ChartBuilder::on(panel)
            .caption(
                format!("Stance {joint} torque R² by mode"),
                ("sans-serif", 22),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0f64..5f64, (lo - 0.05).max(-1.0)..1.05f64)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(5)
            .x_label_formatter(&|x| {
                MODE_NAMES
                    .get(x.floor() as usize)
                    .map_or(String::new(), |s| s.to_string())
            })
            .y_desc("R² (mean ± sd over held-out subjects)")
            .draw()?;
        for (k, (m, c)) in [("tcn", COLORS[0]), ("baseline", RGBColor(150, 150, 150))]
            .into_iter()
            .enumerate()
        {
            let mut bars = Vec::new();
            let mut whiskers = Vec::new();
            for (i, mode) in MODE_NAMES.iter().enumerate() {
                if let Some(v) = rep.stance_cell(m, mode, joint) {
                    let x0 = i as f64 + 0.1 + 0.4 * k as f64;
                    bars.push(Rectangle::new([(x0, 0.0), (x0 + 0.38, v.mean)], c.filled()));
                    let xm = x0 + 0.19;
                    whiskers.push(PathElement::new(
                        [(xm, v.mean - v.sd), (xm, v.mean + v.sd)],
                        BLACK.stroke_width(1),
                    ));
                }
            }
            chart
                .draw_series(bars)?
                .label(if m == "tcn" {
                    "TCN (187 samples of history)"
                } else {
                    "ridge on the current frame"
                })
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], c.filled()));
            chart.draw_series(whiskers)?;
        }
        draw_legend(&mut chart, SeriesLabelPosition::LowerRight)?;
    }
    root.present()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn cell(rep: &EvalReport, method: &str, mode: &str, joint: &str) -> String {
    // One held-out subject has no spread across subjects: print no sd rather than a false 0.
    rep.stance_cell(method, mode, joint)
        .map_or("–".into(), |v| {
            if rep.folds > 1 {
                format!("{:.2} ± {:.2}", v.mean, v.sd)
            } else {
                format!("{:.2}", v.mean)
            }
        })
}

/// The paper's Table I (Shim et al.): stance torque R², mean ± SD over its 18 held-out subjects,
/// knee then ankle, modes in the table's order LW SA SD RA RD.
pub const PAPER_TABLE_I: [[(f64, f64); 5]; 2] = [
    [
        (0.53, 0.21),
        (0.56, 0.18),
        (0.48, 0.23),
        (0.58, 0.22),
        (0.47, 0.19),
    ],
    [
        (0.47, 0.18),
        (0.49, 0.15),
        (0.59, 0.16),
        (0.37, 0.16),
        (0.43, 0.20),
    ],
];

/// The stance table in the paper's layout (modes LW SA SD RA RD as columns); with `paper`, the
/// paper's Table I rows beside ours.
pub fn stance_table(rep: &EvalReport, method: &str, paper: bool) -> String {
    let order = ["LW", "SA", "SD", "RA", "RD"];
    let mut s = String::from("| | LW | SA | SD | RA | RD |\n|---|---|---|---|---|---|\n");
    for (j, joint) in ["knee", "ankle"].into_iter().enumerate() {
        let name = if joint == "knee" { "Knee" } else { "Ankle" };
        let _ = write!(s, "| {name} |");
        for m in order {
            let _ = write!(s, " {} |", cell(rep, method, m, joint));
        }
        s.push('\n');
        if paper {
            let _ = write!(s, "| {name}, paper |");
            for (m, sd) in PAPER_TABLE_I[j] {
                let _ = write!(s, " {m:.2} ± {sd:.2} |");
            }
            s.push('\n');
        }
    }
    s
}

/// How our stance R² compares with the paper's Table I, cell by cell, and why they differ.
pub fn table_i_gap(rep: &EvalReport) -> String {
    let order = ["LW", "SA", "SD", "RA", "RD"];
    let (mut above, mut inside, mut below, mut n) = (0, 0, 0, 0);
    for (j, joint) in ["knee", "ankle"].into_iter().enumerate() {
        for (m, (pm, psd)) in order.iter().zip(PAPER_TABLE_I[j]) {
            let Some(v) = rep.stance_cell("tcn", m, joint) else {
                continue;
            };
            n += 1;
            // Inside the paper's spread across its held-out subjects (± 1 SD).
            if v.mean > pm + psd {
                above += 1;
            } else if v.mean < pm - psd {
                below += 1;
            } else {
                inside += 1;
            }
        }
    }
    let mut s = format!(
        "\nOf the {n} cells, {above} lie above the paper's mean + 1 SD, {inside} within ± 1 SD and \
         {below} below it.\n"
    );
    if above > 0 {
        s.push_str(
            "Why ours are higher: our stance label is the torque the demonstrator computed from \
             the same sensed joint angles, velocities and load cell the network reads (its \
             impedance law of this subject's table), so the window determines the label up to \
             the subject's tuning, which the held-out subject's own calibration changes \
             (docs/training.md). The paper's labels are the actuator signals of hand-tuned \
             controllers on real legs, which can carry what a sensor window does not determine \
             (for instance friction, or tuning changed between sessions), from people who may \
             differ more than our simulated ones.\n",
        );
    }
    s
}

/// Swing R² at a few horizons per mode and joint, TCN and baseline.
pub fn swing_table(rep: &EvalReport) -> String {
    let hs = [1usize, 5, 10, 20, 30];
    let mut s = String::from("| mode | joint | method |");
    for h in hs {
        let _ = write!(s, " {} ms |", h * 10);
    }
    s.push_str("\n|---|---|---|");
    for _ in hs {
        s.push_str("---|");
    }
    s.push('\n');
    for mode in MODE_NAMES {
        for joint in ["knee", "ankle"] {
            for method in ["tcn", "baseline"] {
                let curve = rep.swing_curve(method, mode, joint);
                let _ = write!(s, "| {mode} | {joint} | {method} |");
                for h in hs {
                    let v = curve[h - 1];
                    if v.is_finite() {
                        let _ = write!(s, " {v:.2} |");
                    } else {
                        s.push_str(" – |");
                    }
                }
                s.push('\n');
            }
        }
    }
    s
}

/// One shipped network, as the report describes it.
pub struct ShippedSummary {
    /// Role.
    pub role: osl_model::Role,
    /// Per-epoch log.
    pub epochs: Vec<crate::train::EpochLog>,
    /// Epoch kept.
    pub best_epoch: usize,
    /// Training wall time, s.
    pub wall_s: f64,
    /// tract vs burn parity on a validation subject.
    pub parity: crate::export::Parity,
    /// SHA-256 of the ONNX file.
    pub sha256: String,
}

/// Everything `REPORT.md` is written from.
pub struct ReportInputs<'a> {
    /// Evaluation results.
    pub rep: &'a EvalReport,
    /// Stance steps per mode (LW, RA, RD, SA, SD).
    pub stance_steps: [u64; 5],
    /// Swing steps per mode.
    pub swing_steps: [u64; 5],
    /// Samples in the dataset.
    pub samples: usize,
    /// Subjects in the dataset.
    pub subjects: usize,
    /// Walking strides per subject.
    pub strides: u32,
    /// Wall time of dataset generation, s.
    pub dataset_s: f64,
    /// Wall time of training both shipped models, s.
    pub train_s: f64,
    /// Wall time of the evaluation's folds, s (a fold kept from an interrupted run counts with
    /// the time it took then).
    pub eval_s: f64,
    /// The shipped models.
    pub shipped: Vec<ShippedSummary>,
    /// The arguments `osl-ml` was run with.
    pub command: String,
    /// The on-policy rounds (empty: demonstrations only).
    pub rounds: &'a [crate::dagger::RoundSummary],
    /// Largest number of epochs of each round's fine-tuning.
    pub finetune_epochs: usize,
    /// Mean time between the SAFE episodes forced on every on-policy and validation walk, s
    /// (0: none).
    pub safe_gap_s: f64,
    /// Each candidate pair (0: demonstrations only, k: after round k) walked by the validation
    /// subjects (empty without rounds).
    pub validation: &'a [crate::dagger::RoundSummary],
    /// The candidate shipped.
    pub selected: usize,
}

/// `models/REPORT.md`.
pub fn markdown(i: &ReportInputs) -> String {
    let rep = i.rep;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Stance and swing TCNs: training and offline evaluation\n"
    );
    let _ = writeln!(
        s,
        "Generated by `cargo run --release -p osl-ml -- {}` (do not edit by hand; rerun the command).\n",
        i.command
    );
    let _ = writeln!(s, "## Data\n");
    let _ = writeln!(
        s,
        "{} simulated subjects with a transfemoral amputation (mass and height drawn from the paper's \
         82.0 ± 16 kg, 1.75 ± 0.11 m; cadence, loading, step length, push-off and knee-moment scales \
         vary per subject), {} walking strides each under the impedance controller, with sensor noise: \
         {} samples ({:.1} h at 100 Hz).\n",
        i.subjects,
        i.strides,
        i.samples,
        i.samples as f64 / 360_000.0
    );
    s.push_str("| | LW | RA | RD | SA | SD | total |\n|---|---|---|---|---|---|---|\n");
    for (name, v) in [
        ("stance steps", i.stance_steps),
        ("swing steps", i.swing_steps),
    ] {
        let _ = write!(s, "| {name} |");
        for x in v {
            let _ = write!(s, " {x} |");
        }
        let _ = writeln!(s, " {} |", v.iter().sum::<u64>());
    }
    let _ = writeln!(
        s,
        "\n(The paper: 29,727 stance and 29,339 swing steps from 18 people.) Steps are counted from \
         the load-cell phase machine's transitions, by the mode of the step.\n"
    );
    let _ = writeln!(s, "## Shipped models\n");
    let _ = writeln!(
        s,
        "Trained on all subjects but the last two, which are the early-stopping validation set. \
         Wall time of training both: **{:.1} min** (dataset generation {:.1} min, evaluation {:.1} min).\n",
        i.train_s / 60.0,
        i.dataset_s / 60.0,
        i.eval_s / 60.0
    );
    s.push_str("| model | epochs (best) | best val MSE (z-scored labels) | wall time | tract streaming vs burn, max abs diff (t ≥ 186) | onnx sha256 |\n|---|---|---|---|---|---|\n");
    for m in &i.shipped {
        let best = m
            .epochs
            .get(m.best_epoch.saturating_sub(1))
            .map_or(f64::NAN, |e| e.val_loss);
        let _ = writeln!(
            s,
            "| {:?} | {} ({}) | {:.5} | {:.1} min | {:.1e} over {} steps | `{}` |",
            m.role,
            m.epochs.len(),
            m.best_epoch,
            best,
            m.wall_s / 60.0,
            m.parity.max_abs_diff,
            m.parity.steps,
            &m.sha256[..16]
        );
    }
    if !i.rounds.is_empty() {
        let _ = writeln!(
            s,
            "\nBoth models then went through {} on-policy rounds (DAgger, `osl_ml::dagger`): \
             the training subjects walked new circuits with the TCN pair and hwio's gate in the \
             loop; every visited state was labelled with the demonstrator's torque there \
             (stance) and, in swing, with the joint angles the demonstrator reaches over the \
             next 300 ms when it takes over a fork of the simulated world at that state; and \
             each model was fine-tuned from the previous round's on the demonstrations plus \
             all rounds so far, for at most {} epochs (counted in the epochs above). Falls in \
             each round are those of the previous round's pair (round 1: the \
             demonstration-only models).\n",
            i.rounds.len(),
            i.finetune_epochs
        );
        if i.safe_gap_s > 0.0 {
            let _ = writeln!(
                s,
                "Every on-policy and validation walk had SAFE episodes forced on it \
                 (`osl_loop::SafeEpisodes`), one {:.1}–{:.1} s after each re-arm: a miss burst of \
                 20 ms to 1 s, the safe law on the leg, and the supervisor's re-arm rule deciding \
                 when the TCN pair takes the leg back; so the rounds hold the states after a \
                 re-arm too, and the validation falls include those after one.\n",
                i.safe_gap_s * 0.5,
                i.safe_gap_s * 1.5
            );
        }
        s.push_str("| round | strides LW / RA / RD / SA / SD | falls LW / RA / RD / SA / SD | falls standing | samples | wall time |\n|---|---|---|---|---|---|\n");
        let j = |v: &[u32; 5]| v.map(|x| x.to_string()).join(" / ");
        for r in i.rounds {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {:.1} min |",
                r.round,
                j(&r.strides),
                j(&r.falls),
                r.standing_falls,
                r.samples,
                r.wall_s / 60.0
            );
        }
        let _ = writeln!(
            s,
            "\nEvery candidate pair (0: demonstrations only, k: after round k) then walked the \
             two validation subjects over the same circuits; the gait judge chooses (docs/judge.md): \
             the fewest falls (buckles, trips, missed steps), then the largest share of steady \
             strides walking well, the later one on a full tie. Shipped: **candidate {}**. The \
             validation loss of a model does not predict how it walks, so the closed loop \
             chooses.\n",
            i.selected
        );
        s.push_str("| candidate | strides LW / RA / RD / SA / SD | falls LW / RA / RD / SA / SD | falls standing | total falls | steady strides walking well LW / RA / RD / SA / SD |\n|---|---|---|---|---|---|\n");
        for (k, v) in i.validation.iter().enumerate() {
            let mark = if k == i.selected { " (shipped)" } else { "" };
            let _ = writeln!(
                s,
                "| {k}{mark} | {} | {} | {} | {} | {} |",
                j(&v.strides),
                j(&v.falls),
                v.standing_falls,
                v.total_falls(),
                (0..5)
                    .map(|m| format!("{}/{}", v.steady_walks_well[m], v.steady[m]))
                    .collect::<Vec<_>>()
                    .join(" / ")
            );
        }
    }
    let c = &rep.train_config;
    let _ = writeln!(
        s,
        "\nSettings: Adam (lr {}), MSE, batch {} sequences of 186 + {} samples (loss on the last {}), \
         {} batches per epoch, at most {} epochs, early stopping with patience {}, dropout {}, \
         each epoch's sequences drawn {:.0} % LW and {:.0} % each other mode.\n",
        c.lr,
        c.batch,
        c.loss_steps,
        c.loss_steps,
        c.steps_per_epoch,
        c.max_epochs,
        c.patience,
        c.dropout,
        c.mode_mix[0] * 100.0,
        c.mode_mix[1] * 100.0
    );
    let _ = writeln!(
        s,
        "## Offline evaluation ({} of 18 leave-one-subject-out folds: held-out subjects {:?})\n",
        rep.folds, rep.held_out
    );
    if rep.folds < 18 {
        // Each fold trains both networks from scratch, so the full evaluation costs 18 trainings.
        let per_fold = i.eval_s / rep.folds.max(1) as f64;
        let _ = writeln!(
            s,
            "Why not all 18: each fold trains both networks from scratch, {:.1} min per fold in \
             this run, so all 18 (`osl-ml eval --folds 18`, the same code) would take about \
             {:.1} h on this 2-core machine, beyond the budget of one regeneration.{}\n",
            per_fold / 60.0,
            18.0 * per_fold / 3600.0,
            if rep.folds == 1 {
                " With one held-out subject there is no spread across subjects, so the tables \
                 give the mean only."
            } else {
                ""
            }
        );
    }
    let _ = writeln!(
        s,
        "### Stance torque R² by mode (the paper's Table I layout), TCN\n"
    );
    s.push_str(&stance_table(rep, "tcn", true));
    s.push_str(&table_i_gap(rep));
    let _ = writeln!(
        s,
        "\n### Same, ridge regression on the current frame only (no history)\n"
    );
    s.push_str(&stance_table(rep, "baseline", false));
    s.push_str("\n![stance R²](stance_r2.png)\n\n");
    let _ = writeln!(s, "### Swing position R² against horizon\n");
    s.push_str("![swing R² vs horizon](swing_horizon.png)\n\n");
    s.push_str(&swing_table(rep));
    s.push_str(
        "\nR² is computed per held-out subject over its samples of the model's phase (load-cell phase \
         machine) and mode, t ≥ 186, then averaged over subjects (± sample sd), as the paper's Table I \
         (its rows above: knee 0.47–0.58, ankle 0.37–0.59).\n",
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::FoldResult;
    use crate::train::TrainConfig;

    fn report(stance: f64) -> EvalReport {
        let fold = |subject| FoldResult {
            subject,
            stance_tcn: vec![vec![Some(stance); 2]; 5],
            stance_base: vec![vec![Some(0.0); 2]; 5],
            swing_tcn: vec![vec![Some(0.5); 2 * 30]; 5],
            swing_base: vec![vec![Some(0.0); 2 * 30]; 5],
            epochs: (1, 1),
            wall_s: 1.0,
        };
        EvalReport::new(&[fold(1), fold(2)], &TrainConfig::shipped(1))
    }

    #[test]
    fn the_table_i_comparison_counts_cells_and_explains_only_a_gap() {
        let high = table_i_gap(&report(0.95));
        assert!(
            high.contains("10 lie above") && high.contains("Why ours are higher"),
            "{high}"
        );
        let like = table_i_gap(&report(0.5));
        assert!(
            like.contains("10 within") && !like.contains("Why"),
            "{like}"
        );
        let table = stance_table(&report(0.5), "tcn", true);
        assert!(table.contains("| Knee, paper | 0.53 ± 0.21 |"), "{table}");
    }
}
