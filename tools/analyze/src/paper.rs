//! `osl-analyze paper`: the paper's evaluation re-run on our loop (statistics, integrated
//! gradients, the M_y ablation) and its report.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use osl_config::{ModelsCfg, RtConfig};
use osl_model::{ExecMode, Model, Requirements, Role};
use osl_msgs::{Mode, N_CHANNELS, ch};
use osl_sim::protocol::{Condition, RAMP_SPEED_MPS};
use osl_stats::Effect;
use serde::Serialize;

use crate::protocol::{StrideMetrics, Trial};

/// The LW speed whose strides the ramp contrasts use ("LW restricted to 0.4 m/s").
const CONTRAST_LW_SPEED: f32 = RAMP_SPEED_MPS;
/// IG windows taken per LW trial (strides spread over the trial).
pub const IG_STRIDES_PER_TRIAL: usize = 3;
/// IG Riemann steps (the paper's 100).
pub const IG_STEPS: usize = 100;

/// A fixed-effect result in the shape of `results.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Fit {
    /// Estimate.
    pub beta: f64,
    /// 95 % confidence interval.
    pub ci: [f64; 2],
    /// Satterthwaite denominator degrees of freedom.
    pub df: f64,
    /// p value of the two-sided t test.
    pub p: f64,
    /// The model that was fitted (a simpler one when the random-slope model was singular).
    pub formula: String,
    /// Strides.
    pub n_obs: usize,
    /// Subjects.
    pub n_subjects: usize,
}

impl From<Effect> for Fit {
    fn from(e: Effect) -> Self {
        Fit {
            beta: e.estimate,
            ci: e.ci,
            df: e.df,
            p: e.p,
            formula: e.formula,
            n_obs: e.n_obs,
            n_subjects: e.n_subjects,
        }
    }
}

/// A model fitted to the training data and to the deployed data.
#[derive(Debug, Clone, Serialize, Default)]
pub struct SideBySide {
    /// Training subjects under the demonstrator.
    pub training: Option<Fit>,
    /// Deployed participants under the TCN.
    pub deployed: Option<Fit>,
    /// Deployed participants without the atypical one.
    pub deployed_excl_atypical: Option<Fit>,
    /// Why a fit is missing (a failed fit, or a deployed test skipped because training shows no
    /// effect).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub notes: Vec<String>,
}

/// The integrated-gradients summary.
#[derive(Debug, Clone, Serialize)]
pub struct IgSummary {
    /// Largest completeness error over the windows, relative.
    pub completeness_error: f64,
    /// Mean completeness error over the windows, relative.
    pub completeness_error_mean: f64,
    /// Windows attributed.
    pub windows: usize,
    /// Mean rise of the predicted peak plantarflexion torque above the baseline, Nm/kg.
    pub mean_rise_nm_per_kg: f64,
    /// The ten channels with the largest mean |signed IG|, Nm/kg of plantarflexion torque.
    pub top10: Vec<ChannelShare>,
    /// M_y's mean signed IG as a share of the mean rise.
    pub my_share: f64,
    /// Largest |burn − tract| over the attributed windows' outputs (same weights check), Nm/kg.
    pub burn_vs_tract_max_abs: f64,
    /// Wall time per window, s.
    pub seconds_per_window: f64,
}

/// One channel's attribution.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelShare {
    /// Channel name (card order).
    pub channel: String,
    /// Mean signed IG, Nm/kg of plantarflexion torque.
    pub ig: f64,
}

/// `results.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Results {
    /// Schema tag.
    pub schema: &'static str,
    /// Peak ankle torque ~ speed + (speed | subject), level walking.
    pub lw_speed_slope: SideBySide,
    /// Pre-flexion ~ grade + (grade | subject), ramp ascent.
    pub ra_grade_slope: SideBySide,
    /// Peak resistive knee torque ~ grade + (grade | subject), ramp descent.
    pub rd_grade_slope: SideBySide,
    /// Peak resistive knee torque, RD − LW (0.4 m/s), `~ mode + (mode | subject)`.
    pub rd_minus_lw_knee: SideBySide,
    /// Pre-flexion, RA − LW (0.4 m/s).
    pub ra_minus_lw_preflex: SideBySide,
    /// Integrated gradients on the stance model.
    pub ig: Option<IgSummary>,
    /// Relative drop of the mean predicted peak plantarflexion torque with M_y zeroed.
    pub my_zeroing_drop: Option<f64>,
    /// The zeroing replay reproduced the loop's own predictions bit for bit (with M_y intact).
    pub my_replay_bit_identical: bool,
    /// Falls per cohort and mode.
    pub falls: BTreeMap<String, BTreeMap<String, u32>>,
    /// Completed strides per cohort and mode.
    pub strides: BTreeMap<String, BTreeMap<String, usize>>,
    /// Falls per cohort and condition (conditions without a fall left out).
    pub falls_by_condition: BTreeMap<String, BTreeMap<String, u32>>,
    /// Falls per cohort, participant and condition (participants and conditions without a fall
    /// left out): whether a condition's falls are everyone's or one person's.
    pub falls_by_participant: BTreeMap<String, BTreeMap<String, BTreeMap<String, u32>>>,
}

/// One observation for a model: outcome, predictor or group, subject.
struct Obs {
    y: Vec<f64>,
    x: Vec<f64>,
    b: Vec<bool>,
    s: Vec<u32>,
}

impl Obs {
    fn new() -> Self {
        Obs {
            y: vec![],
            x: vec![],
            b: vec![],
            s: vec![],
        }
    }
    fn push(&mut self, y: f32, x: f32, b: bool, s: u32) {
        if y.is_finite() {
            self.y.push(f64::from(y));
            self.x.push(f64::from(x));
            self.b.push(b);
            self.s.push(s);
        }
    }
}

fn strides_of<'a>(
    trials: &'a [Trial],
    keep: &'a dyn Fn(&Trial) -> bool,
    mode: Mode,
) -> impl Iterator<Item = (&'a Trial, &'a StrideMetrics)> + 'a {
    trials.iter().filter(move |t| keep(t)).flat_map(move |t| {
        t.strides
            .iter()
            .filter(move |s| s.mode == mode)
            .map(move |s| (t, s))
    })
}

fn slope_obs(
    trials: &[Trial],
    keep: &dyn Fn(&Trial) -> bool,
    mode: Mode,
    y: fn(&StrideMetrics) -> f32,
) -> Obs {
    let mut o = Obs::new();
    for (t, s) in strides_of(trials, keep, mode) {
        let x = match t.condition {
            Condition::Level(v) => v,
            Condition::RampAscent(g) | Condition::RampDescent(g) => g,
            Condition::Stairs { .. } => continue,
        };
        o.push(y(s), x, false, t.walker.index);
    }
    o
}

fn contrast_obs(
    trials: &[Trial],
    keep: &dyn Fn(&Trial) -> bool,
    mode_b: Mode,
    y: fn(&StrideMetrics) -> f32,
) -> Obs {
    let mut o = Obs::new();
    let lw = |t: &Trial| keep(t) && t.condition == Condition::Level(CONTRAST_LW_SPEED);
    for (t, s) in strides_of(trials, &lw, Mode::LevelWalk) {
        o.push(y(s), 0.0, false, t.walker.index);
    }
    let b = |t: &Trial| keep(t) && t.condition.mode() == mode_b;
    for (t, s) in strides_of(trials, &b, mode_b) {
        o.push(y(s), 0.0, true, t.walker.index);
    }
    o
}

fn note_err(
    notes: &mut Vec<String>,
    what: &str,
    r: Result<Effect, osl_stats::StatsError>,
) -> Option<Fit> {
    match r {
        Ok(e) => Some(e.into()),
        Err(e) => {
            notes.push(format!("{what}: {e}"));
            None
        }
    }
}

/// Slope fits on training, deployed and deployed without the atypical participant. With
/// `gate_on_training`, the deployed fits run only where training shows the effect (p < 0.05), as
/// in the paper.
fn slopes(
    training: &[Trial],
    deployed: &[Trial],
    mode: Mode,
    y: fn(&StrideMetrics) -> f32,
    gate_on_training: bool,
    deployed_too: bool,
) -> SideBySide {
    let all = |_: &Trial| true;
    let typical = |t: &Trial| !t.walker.atypical;
    let mut r = SideBySide::default();
    let fit = |trials: &[Trial], keep: &dyn Fn(&Trial) -> bool| {
        let o = slope_obs(trials, keep, mode, y);
        osl_stats::slope(&o.y, &o.x, &o.s)
    };
    r.training = note_err(&mut r.notes, "training", fit(training, &all));
    if !deployed_too {
        return r;
    }
    if gate_on_training && !r.training.as_ref().is_some_and(|f| f.p < 0.05) {
        r.notes.push(
            "deployed test omitted: the training data show no significant effect (as in the paper)"
                .into(),
        );
        return r;
    }
    r.deployed = note_err(&mut r.notes, "deployed", fit(deployed, &all));
    r.deployed_excl_atypical = note_err(
        &mut r.notes,
        "deployed_excl_atypical",
        fit(deployed, &typical),
    );
    r
}

fn contrasts(
    training: &[Trial],
    deployed: &[Trial],
    mode_b: Mode,
    y: fn(&StrideMetrics) -> f32,
) -> SideBySide {
    let all = |_: &Trial| true;
    let typical = |t: &Trial| !t.walker.atypical;
    let mut r = SideBySide::default();
    let fit = |trials: &[Trial], keep: &dyn Fn(&Trial) -> bool| {
        let o = contrast_obs(trials, keep, mode_b, y);
        osl_stats::contrast(&o.y, &o.b, &o.s)
    };
    r.training = note_err(&mut r.notes, "training", fit(training, &all));
    r.deployed = note_err(&mut r.notes, "deployed", fit(deployed, &all));
    r.deployed_excl_atypical = note_err(
        &mut r.notes,
        "deployed_excl_atypical",
        fit(deployed, &typical),
    );
    r
}

/// Every model of the paper's statistical analysis.
pub fn statistics(training: &[Trial], deployed: &[Trial]) -> Results {
    let ankle = |s: &StrideMetrics| s.peak_ankle_nm_per_kg;
    let preflex = |s: &StrideMetrics| s.preflexion_deg;
    let knee = |s: &StrideMetrics| s.peak_knee_resist_nm_per_kg;
    let count = |trials: &[Trial]| {
        let mut falls = BTreeMap::new();
        let mut strides = BTreeMap::new();
        for t in trials {
            for m in Mode::WALKING {
                *falls.entry(m.abbrev().to_string()).or_insert(0) +=
                    t.run.stats.falls_per_mode[m as usize];
                *strides.entry(m.abbrev().to_string()).or_insert(0) +=
                    t.strides.iter().filter(|s| s.mode == m).count();
            }
        }
        (falls, strides)
    };
    let (tf, ts) = count(training);
    let (df, ds) = count(deployed);
    let by_condition = |trials: &[Trial]| {
        let mut m: BTreeMap<String, u32> = BTreeMap::new();
        for t in trials.iter().filter(|t| t.run.stats.falls > 0) {
            *m.entry(t.condition.name()).or_insert(0) += t.run.stats.falls;
        }
        m
    };
    let by_participant = |trials: &[Trial]| {
        let mut m: BTreeMap<String, BTreeMap<String, u32>> = BTreeMap::new();
        for t in trials.iter().filter(|t| t.run.stats.falls > 0) {
            *m.entry(t.walker.name.to_string())
                .or_default()
                .entry(t.condition.name())
                .or_insert(0) += t.run.stats.falls;
        }
        m
    };
    Results {
        schema: "osl-paper/1",
        lw_speed_slope: slopes(training, deployed, Mode::LevelWalk, ankle, false, true),
        ra_grade_slope: slopes(training, deployed, Mode::RampAscent, preflex, true, true),
        rd_grade_slope: slopes(training, deployed, Mode::RampDescent, knee, true, true),
        rd_minus_lw_knee: contrasts(training, deployed, Mode::RampDescent, knee),
        ra_minus_lw_preflex: contrasts(training, deployed, Mode::RampAscent, preflex),
        ig: None,
        my_zeroing_drop: None,
        my_replay_bit_identical: false,
        falls: BTreeMap::from([("training".into(), tf), ("deployed".into(), df)]),
        strides: BTreeMap::from([("training".into(), ts), ("deployed".into(), ds)]),
        falls_by_condition: BTreeMap::from([
            ("training".into(), by_condition(training)),
            ("deployed".into(), by_condition(deployed)),
        ]),
        falls_by_participant: BTreeMap::from([
            ("training".into(), by_participant(training)),
            ("deployed".into(), by_participant(deployed)),
        ]),
    }
}

/// The `osl-supervisor` beside this executable, which the real-time check runs; an error saying
/// how to build it when it is not there (checked before the protocol starts, so that two minutes
/// of simulation are not lost to it).
pub fn supervisor_exe() -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let sup = exe
        .parent()
        .context("executable directory")?
        .join("osl-supervisor");
    anyhow::ensure!(
        sup.exists(),
        "{} not found: the real-time check runs the stack's own binaries. Build them with \
         `cargo build --release --workspace --all-targets`, or pass --no-realtime-check",
        sup.display()
    );
    Ok(sup)
}

/// The stance model of `cfg` for offline replays (full-window execution is not needed: the
/// streaming plan is what ran in the loop).
pub fn stance_model(cfg: &RtConfig, config_file: &Path) -> anyhow::Result<Model> {
    let m = &cfg.models;
    let onnx = ModelsCfg::resolve(config_file, &m.stance_onnx);
    let card = ModelsCfg::resolve(config_file, &m.stance_card);
    Model::load(
        &onnx,
        &card,
        &Requirements::paper(Role::Stance),
        ExecMode::Streaming,
    )
    .with_context(|| format!("stance model {}", onnx.display()))
}

/// Replays a deployed LW trial's frames through the stance model, once as recorded and once
/// with M_y zeroed (0 Nm, i.e. no sagittal moment), and returns per stride (real, zeroed) peak
/// predicted plantarflexion torque, plus whether the as-recorded replay reproduced the loop's
/// predictions exactly.
pub fn my_ablation(model: &mut Model, trial: &Trial) -> anyhow::Result<(Vec<(f32, f32)>, bool)> {
    let mut replay = |zero: bool| -> anyhow::Result<Vec<f32>> {
        model.reset()?;
        let mut out = Vec::with_capacity(trial.run.frames.len());
        let mut x = [0f32; N_CHANNELS];
        for f in &trial.run.frames {
            x.copy_from_slice(f);
            if zero {
                x[ch::LC_MY] = 0.0;
            }
            out.push(model.step(&x)?[1]);
        }
        Ok(out)
    };
    let real = replay(false)?;
    let zeroed = replay(true)?;
    let identical = real
        .iter()
        .zip(&trial.run.ticks)
        .all(|(r, t)| r.to_bits() == t.predicted_tau_nm_per_kg[1].to_bits());
    let peaks = trial
        .strides
        .iter()
        .map(|s| {
            let r = s.start..s.start + s.stance_len;
            let peak = |v: &[f32]| v[r.clone()].iter().map(|a| -a).fold(f32::MIN, f32::max);
            (peak(&real), peak(&zeroed))
        })
        .collect();
    Ok((peaks, identical))
}

/// Mean of a slice (NaN when empty).
pub fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// The cross-subject mean raw sensor reading during quiet standing (the paper's IG baseline):
/// each participant's mean over the standing phase before their trials' first step, then the
/// mean over participants.
pub fn standing_baseline(deployed: &[Trial]) -> anyhow::Result<[f32; N_CHANNELS]> {
    let mut per_subject: BTreeMap<u32, (Vec<f64>, usize)> = BTreeMap::new();
    for t in deployed {
        let e = per_subject
            .entry(t.walker.index)
            .or_insert_with(|| (vec![0.0; N_CHANNELS], 0));
        // Skip the first half second (the simulator settles), stop before gait initiation.
        for (tick, f) in t.run.ticks.iter().zip(&t.run.frames).skip(50) {
            if tick.mode != Mode::Standing || tick.t_s > 1.5 {
                break;
            }
            for (acc, v) in e.0.iter_mut().zip(f) {
                *acc += f64::from(*v);
            }
            e.1 += 1;
        }
    }
    anyhow::ensure!(
        per_subject.values().all(|(_, n)| *n > 0) && !per_subject.is_empty(),
        "no quiet standing recorded for the IG baseline"
    );
    let k = per_subject.len() as f64;
    let mut out = [0f32; N_CHANNELS];
    for (c, o) in out.iter_mut().enumerate() {
        *o = (per_subject
            .values()
            .map(|(s, n)| s[c] / *n as f64)
            .sum::<f64>()
            / k) as f32;
    }
    Ok(out)
}

/// Integrated gradients of the predicted peak plantarflexion torque on `IG_STRIDES_PER_TRIAL`
/// strides of every deployed level-walking trial, with the standing baseline; the burn network
/// is rebuilt from the shipped ONNX and its output compared with what tract computed in the loop.
pub fn attribution(
    cfg: &RtConfig,
    config_file: &Path,
    deployed: &[Trial],
    progress: &dyn Fn(usize, usize),
) -> anyhow::Result<IgSummary> {
    let m = &cfg.models;
    let onnx_path = ModelsCfg::resolve(config_file, &m.stance_onnx);
    let card_path = ModelsCfg::resolve(config_file, &m.stance_card);
    let card = osl_model::ModelCard::read(&card_path)?;
    let bytes =
        std::fs::read(&onnx_path).with_context(|| format!("reading {}", onnx_path.display()))?;
    let weights = osl_model::read_tcn_weights(&bytes)
        .with_context(|| format!("weights of {}", onnx_path.display()))?;
    let net = osl_ml::tcn::Tcn::from_weights(&weights, &Default::default())?;
    let rf = card.receptive_field;
    let (mu, std) = (&card.input.mean, &card.input.std);
    let z = |c: usize, v: f32| (v - mu[c]) / std[c];
    let base_raw = standing_baseline(deployed)?;
    let baseline: Vec<Vec<f32>> = (0..N_CHANNELS)
        .map(|c| vec![z(c, base_raw[c]); rf])
        .collect();
    let lw: Vec<&Trial> = deployed
        .iter()
        .filter(|t| matches!(t.condition, Condition::Level(_)))
        .collect();
    let mut per_trial: Vec<(Vec<f64>, f64)> = Vec::new();
    let (mut errs, mut max_diff, mut windows) = (Vec::new(), 0f64, 0usize);
    let t0 = std::time::Instant::now();
    for (k, t) in lw.iter().enumerate() {
        progress(k, lw.len());
        let picks: Vec<&StrideMetrics> = t
            .strides
            .iter()
            .filter(|s| s.mode == Mode::LevelWalk && s.peak_pred_tick + 1 >= rf)
            .collect();
        anyhow::ensure!(
            !picks.is_empty(),
            "{} {}: no level strides",
            t.walker.name,
            t.condition.name()
        );
        let step = (picks.len() / IG_STRIDES_PER_TRIAL).max(1);
        let (mut sums, mut rise, mut n) = (vec![0f64; N_CHANNELS], 0f64, 0usize);
        for s in picks.iter().step_by(step).take(IG_STRIDES_PER_TRIAL) {
            let end = s.peak_pred_tick;
            let x: Vec<Vec<f32>> = (0..N_CHANNELS)
                .map(|c| {
                    t.run.frames[end + 1 - rf..=end]
                        .iter()
                        .map(|f| z(c, f[c]))
                        .collect()
                })
                .collect();
            let r = osl_ml::ig::integrated_gradients(&net, &x, &baseline, 1, IG_STEPS)?;
            let recorded = t.run.ticks[end].predicted_tau_nm_per_kg[1];
            max_diff = max_diff.max(f64::from((r.f_x - recorded).abs()));
            errs.push(f64::from(r.completeness_error));
            // Plantarflexion is negative ankle torque: attribute its magnitude's rise.
            for (acc, v) in sums.iter_mut().zip(r.channel_sums()) {
                *acc -= f64::from(v);
            }
            rise += f64::from(r.f_baseline - r.f_x);
            n += 1;
            windows += 1;
        }
        per_trial.push((sums.iter().map(|v| v / n as f64).collect(), rise / n as f64));
    }
    progress(lw.len(), lw.len());
    let k = per_trial.len() as f64;
    let mean_ig: Vec<f64> = (0..N_CHANNELS)
        .map(|c| per_trial.iter().map(|(s, _)| s[c]).sum::<f64>() / k)
        .collect();
    let rise = per_trial.iter().map(|(_, r)| r).sum::<f64>() / k;
    let mut order: Vec<usize> = (0..N_CHANNELS).collect();
    order.sort_by(|&a, &b| mean_ig[b].abs().total_cmp(&mean_ig[a].abs()));
    Ok(IgSummary {
        completeness_error: errs.iter().copied().fold(0.0, f64::max),
        completeness_error_mean: mean(&errs),
        windows,
        mean_rise_nm_per_kg: rise,
        top10: order[..10]
            .iter()
            .map(|&c| ChannelShare {
                channel: card.input.channels[c].clone(),
                ig: mean_ig[c],
            })
            .collect(),
        my_share: mean_ig[ch::LC_MY] / rise,
        burn_vs_tract_max_abs: max_diff,
        seconds_per_window: t0.elapsed().as_secs_f64() / windows.max(1) as f64,
    })
}

/// Per deployed LW trial: (participant index, speed, mean real, mean M_y-zeroed predicted peak
/// plantarflexion torque), Nm/kg.
pub type AblationRow = (u32, f32, f64, f64);

/// Runs the M_y ablation on every deployed level-walking trial.
pub fn ablation(
    cfg: &RtConfig,
    config_file: &Path,
    deployed: &[Trial],
) -> anyhow::Result<(Vec<AblationRow>, bool)> {
    let mut model = stance_model(cfg, config_file)?;
    let mut rows = Vec::new();
    let mut identical = true;
    for t in deployed {
        let Condition::Level(v) = t.condition else {
            continue;
        };
        let (peaks, same) = my_ablation(&mut model, t)?;
        identical &= same;
        let real: Vec<f64> = peaks.iter().map(|p| f64::from(p.0)).collect();
        let zero: Vec<f64> = peaks.iter().map(|p| f64::from(p.1)).collect();
        rows.push((t.walker.index, v, mean(&real), mean(&zero)));
    }
    Ok((rows, identical))
}

/// Relative drop of the subject-averaged mean predicted peak torque with M_y zeroed.
pub fn zeroing_drop(rows: &[AblationRow]) -> f64 {
    let real: Vec<f64> = rows.iter().map(|r| r.2).collect();
    let zero: Vec<f64> = rows.iter().map(|r| r.3).collect();
    1.0 - mean(&zero) / mean(&real)
}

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
    // (a) peak ankle torque vs speed.
    let ankle = |s: &StrideMetrics| s.peak_ankle_nm_per_kg;
    let (subj, line) = by_condition(deployed, Mode::LevelWalk, lw_speed, ankle);
    let (_, train) = by_condition(training, Mode::LevelWalk, lw_speed, ankle);
    let mut s = subject_series(&subj);
    s.push(mean_series("deployed mean", black, Style::Line, line));
    s.push(mean_series("training mean", GREY, Style::Reference, train));
    crate::figures::xy_png(
        &out.join("ankle_speed.png"),
        "Peak stance ankle torque vs walking speed",
        "speed (m/s)",
        "peak plantarflexion torque (Nm/kg)",
        &s,
    )?;
    // (c) peak M_y vs speed.
    let (subj, line) = by_condition(deployed, Mode::LevelWalk, lw_speed, |s| s.peak_my_nm_per_kg);
    let mut s = subject_series(&subj);
    s.push(mean_series("deployed mean", black, Style::Line, line));
    crate::figures::xy_png(
        &out.join("my_speed.png"),
        "Peak load-cell sagittal moment M_y vs speed",
        "speed (m/s)",
        "peak |M_y| (Nm/kg)",
        &s,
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
    let pre = |s: &StrideMetrics| s.preflexion_deg;
    let (subj, line) = by_condition(deployed, Mode::RampAscent, ra_grade, pre);
    let (_, train) = by_condition(training, Mode::RampAscent, ra_grade, pre);
    let mut s = subject_series(&subj);
    s.push(mean_series("deployed mean", black, Style::Line, line));
    s.push(mean_series("training mean", GREY, Style::Reference, train));
    crate::figures::xy_png(
        &out.join("ra_preflexion.png"),
        "Ramp ascent: knee stance pre-flexion vs grade",
        "grade (deg)",
        "peak knee flexion, first 30 % of stance (deg)",
        &s,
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

/// A published number for the side-by-side tables.
struct Published {
    beta: &'static str,
    ci: &'static str,
    df: &'static str,
    p: &'static str,
}

const fn published(
    beta: &'static str,
    ci: &'static str,
    df: &'static str,
    p: &'static str,
) -> Published {
    Published { beta, ci, df, p }
}

const NONE: Published = published("—", "—", "—", "—");

fn fit_cells(f: Option<&Fit>, digits: usize) -> String {
    match f {
        Some(f) => format!(
            "{:.d$} | [{:.d$}, {:.d$}] | {:.1} | {} | {}",
            f.beta,
            f.ci[0],
            f.ci[1],
            f.df,
            p_text(f.p),
            f.n_subjects,
            d = digits
        ),
        None => "— | — | — | — | —".to_string(),
    }
}

fn p_text(p: f64) -> String {
    if p < 0.001 {
        "< 0.001".to_string()
    } else {
        format!("{p:.3}")
    }
}

/// Whether our fit agrees with the paper's finding: same sign, and significant exactly when the
/// paper's is.
fn agreement(ours: Option<&Fit>, paper_positive: bool, paper_significant: bool) -> &'static str {
    match ours {
        None => "not fitted",
        Some(f) => {
            let sign = (f.beta > 0.0) == paper_positive;
            let sig = (f.p < 0.05) == paper_significant;
            match (sign, sig) {
                (true, true) => "agrees",
                (true, false) if paper_significant => "same direction, not significant here",
                (true, false) => "same direction, significant here but not in the paper",
                (false, _) => "opposite direction",
            }
        }
    }
}

fn side_table(
    title: &str,
    unit: &str,
    r: &SideBySide,
    digits: usize,
    paper: [&Published; 3],
    paper_positive: bool,
    paper_significant: [bool; 3],
) -> String {
    let mut s = format!(
        "**{title}** ({unit})\n\n| data | estimate | 95 % CI | df | p | subjects | paper: estimate | 95 % CI | df | p | sign and p < 0.05 as the paper? |\n|---|---|---|---|---|---|---|---|---|---|---|\n"
    );
    for (i, (label, f)) in [
        ("training", r.training.as_ref()),
        ("deployed", r.deployed.as_ref()),
        ("deployed, AB02 excluded", r.deployed_excl_atypical.as_ref()),
    ]
    .into_iter()
    .enumerate()
    {
        let p = paper[i];
        s += &format!(
            "| {label} | {} | {} | {} | {} | {} | {} |\n",
            fit_cells(f, digits),
            p.beta,
            p.ci,
            p.df,
            p.p,
            if p.beta == "—" {
                "(no published number)"
            } else {
                agreement(f, paper_positive, paper_significant[i])
            }
        );
    }
    let formulas: Vec<String> = [&r.training, &r.deployed, &r.deployed_excl_atypical]
        .iter()
        .filter_map(|f| f.as_ref().map(|f| f.formula.clone()))
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    if !formulas.is_empty() {
        s += &format!("\nModels fitted: `{}`.", formulas.join("`, `"));
    }
    for n in &r.notes {
        s += &format!(" {n}.");
    }
    s + "\n\n"
}

/// What the report needs besides `results.json`.
pub struct ReportInputs<'a> {
    /// The command line that made the report.
    pub command: String,
    /// The results.
    pub results: &'a Results,
    /// Wall time of the whole command, s.
    pub wall_s: f64,
    /// Simulated seconds (deployed, training).
    pub simulated_s: (f64, f64),
    /// The real-time check, if it ran.
    pub rt_check: Option<RtCheck>,
}

/// The real-time multi-process run of one condition next to the in-process run.
#[derive(Debug, Clone, Serialize)]
pub struct RtCheck {
    /// Participant.
    pub participant: String,
    /// Condition.
    pub condition: String,
    /// Completed strides per mode in-process.
    pub offline_strides: BTreeMap<String, u64>,
    /// Completed strides per mode in the real-time run.
    pub realtime_strides: BTreeMap<String, u64>,
    /// Falls in-process / in real time.
    pub falls: [u64; 2],
    /// Deadline misses of the real-time run.
    pub deadline_misses: u64,
    /// Gate safe entries of the real-time run.
    pub safe_entries: u64,
}

/// `REPORT.md`.
pub fn markdown(inp: &ReportInputs<'_>) -> String {
    let r = inp.results;
    let mut s = String::new();
    s += "# The paper's evaluation on our closed loop\n\n";
    s += &format!(
        "Made by `{}` in {:.0} s ({:.0} s simulated with the TCN policy, {:.0} s with the \
         demonstrator). Every number here comes from `results.json` next to this file.\n\n",
        inp.command, inp.wall_s, inp.simulated_s.0, inp.simulated_s.1
    );
    s += "## Protocol\n\n";
    s += "Shim et al.'s deployment protocol in the simulator (`osl_sim::protocol`), in-process \
          (hwio's simulated backend, sensor check, frozen-command detector and command gate, \
          osl-infer's TCN policy and law; no transport, every command on time):\n\n";
    s += "* **Participants** (none in the training population): AB01–AB03 are able-bodied on a \
          bypass adapter, modelled as loading parameters past the ends of the training \
          population's ranges (12 % more prosthetic-side load than its heaviest loader, 3 % \
          longer stance, a stronger hip, more weight on the prosthesis when standing); AB02 \
          also offloads the prosthesis by 150 % per m/s of speed (the paper's atypical \
          loading); TF01 is a fresh draw of the transfemoral population (65.7 kg, 1.65 m).\n";
    s += "* **Conditions**: level walking 0.4–0.8 m/s in 0.1 steps, 60 s each; ramps 7.8, 9.2, \
          10.8, 12.4° up and down at 0.4 m/s, 30 s each; three stair circuits (12.7 cm rise: \
          level → ascent with the intact side leading → turn in place → descent with the \
          prosthetic side leading → level) and three of the reverse leading limbs.\n";
    s += "* **Training data**: the 18 demonstration subjects of the shipped models' dataset \
          under the impedance demonstrator (the policy that made the dataset) walking the same \
          conditions, stairs only with the training data's leading limbs.\n";
    s += "* **Stride metrics** (completed strides without a fall; the first two strides of a \
          trial left out): peak stance plantarflexion torque the actuator applied; knee stance \
          pre-flexion = peak knee flexion in the first 30 % of stance; peak stance knee \
          extension (resistive) torque; peak |M_y| in stance; all per kg of body mass.\n\n";
    s += "| cohort | strides LW | RA | RD | SA | SD | falls LW | RA | RD | SA | SD |\n|---|---|---|---|---|---|---|---|---|---|---|\n";
    for cohort in ["training", "deployed"] {
        let st = &r.strides[cohort];
        let fa = &r.falls[cohort];
        let m = ["LW", "RA", "RD", "SA", "SD"];
        s += &format!(
            "| {cohort} | {} | {} |\n",
            m.map(|k| st.get(k).copied().unwrap_or(0).to_string())
                .join(" | "),
            m.map(|k| fa.get(k).copied().unwrap_or(0).to_string())
                .join(" | ")
        );
    }
    s += "\n## Level walking: peak ankle torque scales with speed\n\n";
    s += &side_table(
        "peak ankle torque ~ speed + (speed | subject)",
        "Nm/kg per m/s",
        &r.lw_speed_slope,
        2,
        [
            &published("0.96", "[0.42, 1.50]", "15.0", "0.002"),
            &published("0.52", "[−0.29, 1.33]", "3.0", "0.076"),
            &published("0.85", "[0.63, 1.07]", "3.1", "0.001"),
        ],
        true,
        [true, false, true],
    );
    s += "![peak ankle torque vs speed](ankle_speed.png)\n\n";
    s += "## Why: integrated gradients and the M_y ablation\n\n";
    match &r.ig {
        Some(ig) => {
            s += &format!(
                "{} windows (the predicted peak plantarflexion of {IG_STRIDES_PER_TRIAL} strides \
                 in each of the deployed LW trials; 187 samples each), baseline = the \
                 cross-participant mean of quiet standing, {IG_STEPS}-step midpoint Riemann sum \
                 on the burn network rebuilt from `models/stance.onnx` (its output equals \
                 tract's in-loop prediction within {:.1e} Nm/kg). Completeness error: mean \
                 {:.3} %, max {:.3} % (goal < 1 %). {:.2} s per window.\n\n",
                ig.windows,
                ig.burn_vs_tract_max_abs,
                ig.completeness_error_mean * 100.0,
                ig.completeness_error * 100.0,
                ig.seconds_per_window
            );
            s += &format!(
                "Predicted peak plantarflexion rose by **{:.3} Nm/kg** above the baseline \
                 (paper: 0.714). M_y's share: **{:.0} %** (paper: ~72 %, mean signed IG 0.51 \
                 Nm/kg; ankle angle next with 0.26).\n\n| rank | channel | mean signed IG (Nm/kg) |\n|---|---|---|\n",
                ig.mean_rise_nm_per_kg,
                ig.my_share * 100.0
            );
            for (i, c) in ig.top10.iter().enumerate() {
                s += &format!("| {} | `{}` | {:.3} |\n", i + 1, c.channel, c.ig);
            }
            s += "\n![IG top 10](ig_top10.png)\n\n";
        }
        None => s += "Integrated gradients did not run.\n\n",
    }
    if let Some(d) = r.my_zeroing_drop {
        s += &format!(
            "Zeroing M_y (0 Nm) in an offline replay of the deployed LW frames through the \
             stance model lowers the mean predicted peak plantarflexion torque by **{:.0} %** \
             (paper: 76 %). The replay with M_y intact reproduces the loop's predictions bit \
             for bit: {}.\n\n![M_y vs speed](my_speed.png)\n![real vs M_y zeroed](my_zeroed.png)\n\n",
            d * 100.0,
            if r.my_replay_bit_identical {
                "yes"
            } else {
                "**no**"
            }
        );
    }
    s += "## Ramps\n\n";
    s += &side_table(
        "pre-flexion, RA − LW (0.4 m/s): outcome ~ mode + (mode | subject)",
        "deg",
        &r.ra_minus_lw_preflex,
        2,
        [
            &NONE,
            &published("5.03", "[1.25, 8.81]", "5.0", "0.019"),
            &NONE,
        ],
        true,
        [true, true, true],
    );
    s += &side_table(
        "pre-flexion ~ grade + (grade | subject), RA",
        "deg per deg",
        &r.ra_grade_slope,
        2,
        [
            &published("3.30", "[1.83, 4.77]", "7.5", "< 0.001"),
            &published("2.92", "[0.53, 5.30]", "4.0", "0.027"),
            &NONE,
        ],
        true,
        [true, true, true],
    );
    s += "![RA pre-flexion vs grade](ra_preflexion.png)\n\n";
    s += &side_table(
        "peak resistive knee torque ~ grade + (grade | subject), RD",
        "Nm/kg per deg",
        &r.rd_grade_slope,
        3,
        [&published("0.014", "—", "9.8", "0.097"), &NONE, &NONE],
        true,
        [false, false, false],
    );
    s += &side_table(
        "peak resistive knee torque, RD − LW (0.4 m/s): outcome ~ mode + (mode | subject)",
        "Nm/kg",
        &r.rd_minus_lw_knee,
        3,
        [
            &published("0.164", "[0.051, 0.277]", "12.7", "0.008"),
            &published("0.162", "[0.137, 0.187]", "4.3", "< 0.001"),
            &NONE,
        ],
        true,
        [true, true, true],
    );
    s += "![LW vs RD knee torque (subject means ± 1.96 SE)](rd_lw_knee.png)\n\n";
    s += "## Stair transitions, both leading limbs\n\n";
    s += "TF01's mean stair strides (angles over the whole stride, torques as applied) in the \
          circuit the training data has (intact side leads the ascent, prosthetic side the \
          descent) and in the reverse one the training data never shows, against the training \
          subjects' mean stair strides (grey).\n\n![stairs](stairs.png)\n\n";
    s += &discussion(r);
    if let Some(c) = &inp.rt_check {
        let fmt = |m: &BTreeMap<String, u64>| {
            m.iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        s += &format!(
            "## Real time vs in-process\n\n{} walking `{}` as a real-time multi-process run \
             (`osl-supervisor`, iceoryx2, 100 Hz): strides {} (in-process: {}), falls {} \
             (in-process {}), deadline misses {}, safe entries {}.\n\n",
            c.participant,
            c.condition,
            fmt(&c.realtime_strides),
            fmt(&c.offline_strides),
            c.falls[1],
            c.falls[0],
            c.deadline_misses,
            c.safe_entries
        );
    }
    s
}

/// Runs `condition` with `participant` as a real-time multi-process run (`osl-supervisor` next
/// to this executable, a unique iceoryx2 prefix, logger recording into `work`), and returns the
/// run summary.
pub fn realtime_run(
    config_file: &Path,
    participant: &osl_sim::protocol::Participant,
    condition: Condition,
    work: &Path,
) -> anyhow::Result<serde_json::Value> {
    let text = std::fs::read_to_string(config_file)
        .with_context(|| format!("reading {}", config_file.display()))?;
    let mut doc: toml::Table =
        toml::from_str(&text).with_context(|| format!("parsing {}", config_file.display()))?;
    let base = config_file.parent().unwrap_or(Path::new("."));
    let base = std::fs::canonicalize(base).unwrap_or(base.to_path_buf());
    let set = |doc: &mut toml::Table, table: &str, key: &str, v: toml::Value| {
        if let Some(toml::Value::Table(t)) = doc.get_mut(table) {
            t.insert(key.to_string(), v);
        }
    };
    if let Some(toml::Value::Table(models)) = doc.get_mut("models") {
        for key in ["stance_onnx", "stance_card", "swing_onnx", "swing_card"] {
            if let Some(toml::Value::String(p)) = models.get(key).cloned() {
                let abs = base.join(p);
                models.insert(key.into(), toml::Value::String(abs.display().to_string()));
            }
        }
    }
    let s = &participant.subject;
    set(&mut doc, "system", "policy", "tcn".into());
    set(
        &mut doc,
        "user",
        "body_mass_kg",
        f64::from(s.mass_kg).into(),
    );
    set(&mut doc, "user", "height_m", f64::from(s.height_m).into());
    set(&mut doc, "sim", "participant", participant.name.into());
    set(&mut doc, "sim", "condition", condition.name().into());
    std::fs::create_dir_all(work)?;
    let cfg_path = work.join("rt-check.toml");
    std::fs::write(&cfg_path, toml::to_string(&doc)?)?;
    let sup = supervisor_exe()?;
    let summary = work.join("rt-check.json");
    let prefix = format!("paper{}", std::process::id());
    let status = std::process::Command::new(&sup)
        .arg("--config")
        .arg(&cfg_path)
        .arg("--duration")
        .arg(format!("{}s", condition.duration_s().ceil()))
        .arg("--prefix")
        .arg(&prefix)
        .arg("--log-dir")
        .arg(work.join("logs"))
        .arg("--summary-json")
        .arg(&summary)
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(work.join("rt-check.log"))?)
        .status()
        .with_context(|| format!("running {}", sup.display()))?;
    let text = std::fs::read_to_string(&summary)
        .with_context(|| format!("osl-supervisor ({status}) wrote no summary"))?;
    Ok(serde_json::from_str(&text)?)
}

/// What `osl-analyze paper` runs.
pub struct PaperOptions<'a> {
    /// rt-config (limits, law, models, sim seed and noise).
    pub config_file: &'a Path,
    /// Output directory.
    pub out: &'a Path,
    /// Population seed of the training subjects (the shipped models' dataset seed).
    pub training_seed: u64,
    /// Worker threads for the simulations.
    pub threads: usize,
    /// Also run one condition in real time through `osl-supervisor`.
    pub realtime_check: bool,
    /// The command line, for the report.
    pub command: String,
}

/// The whole evaluation: simulate, fit, attribute, draw, write `REPORT.md` and `results.json`.
pub fn run_paper(
    o: &PaperOptions<'_>,
    progress: &(dyn Fn(&str, usize, usize) + Sync),
) -> anyhow::Result<Results> {
    use crate::protocol::{Walker, training_walkers, walk_all};
    let t0 = std::time::Instant::now();
    let cfg = RtConfig::load(o.config_file)?;
    std::fs::create_dir_all(o.out).with_context(|| format!("creating {}", o.out.display()))?;
    let cohort = osl_sim::protocol::cohort();
    let walkers: Vec<Walker> = cohort
        .iter()
        .enumerate()
        .map(|(i, p)| Walker::from((i as u32 + 1, p)))
        .collect();
    let names: BTreeMap<u32, &'static str> = walkers.iter().map(|w| (w.index, w.name)).collect();
    let conditions = osl_sim::protocol::conditions();
    let deployed = walk_all(
        &cfg,
        o.config_file,
        &walkers,
        &conditions,
        osl_config::Policy::Tcn,
        true,
        o.threads,
        false,
        &|d, n| progress("deployed (TCN)", d, n),
    )?;
    // The training data never has the reverse stair leads.
    let training_conditions: Vec<Condition> = conditions
        .iter()
        .copied()
        .filter(|c| {
            !matches!(
                c,
                Condition::Stairs {
                    ascent: osl_sim::Lead::Prosthetic,
                    ..
                }
            )
        })
        .collect();
    let training = walk_all(
        &cfg,
        o.config_file,
        &training_walkers(o.training_seed),
        &training_conditions,
        osl_config::Policy::Impedance,
        false,
        o.threads,
        true,
        &|d, n| progress("training (demonstrator)", d, n),
    )?;
    let mut results = statistics(&training, &deployed);
    let (rows, identical) = ablation(&cfg, o.config_file, &deployed)?;
    results.my_zeroing_drop = Some(zeroing_drop(&rows));
    results.my_replay_bit_identical = identical;
    let ig = attribution(&cfg, o.config_file, &deployed, &|d, n| {
        progress("integrated gradients", d, n)
    })?;
    results.ig = Some(ig);
    figures(
        o.out,
        &training,
        &deployed,
        &names,
        &rows,
        results.ig.as_ref(),
    )?;
    let rt_check = if o.realtime_check {
        let p = &cohort[3];
        let c = Condition::Level(0.6);
        progress("real-time check", 0, 1);
        let work = o.out.join(".rt-check");
        let j = realtime_run(o.config_file, p, c, &work)?;
        let _ = std::fs::remove_dir_all(&work);
        progress("real-time check", 1, 1);
        let off = deployed
            .iter()
            .find(|t| t.walker.name == p.name && t.condition == c)
            .context("the in-process trial of the real-time check")?;
        let offline_strides = Mode::WALKING
            .iter()
            .map(|m| {
                (
                    m.abbrev().to_string(),
                    u64::from(off.run.stats.strides[*m as usize]),
                )
            })
            .collect();
        let realtime_strides = j["strides"]
            .as_object()
            .map(|m| {
                m.iter()
                    .map(|(k, v)| (k.clone(), v.as_u64().unwrap_or(0)))
                    .collect()
            })
            .unwrap_or_default();
        Some(RtCheck {
            participant: p.name.to_string(),
            condition: c.name(),
            offline_strides,
            realtime_strides,
            falls: [
                u64::from(off.run.stats.falls),
                j["falls"].as_u64().unwrap_or(0),
            ],
            deadline_misses: j["deadline_misses"].as_u64().unwrap_or(0),
            safe_entries: j["safe_entries"].as_u64().unwrap_or(0),
        })
    } else {
        None
    };
    let simulated = |t: &[Trial]| t.iter().map(|t| t.condition.duration_s()).sum::<f64>();
    let json = o.out.join("results.json");
    let mut value = serde_json::to_value(&results)?;
    if let Some(c) = &rt_check {
        value["realtime_check"] = serde_json::to_value(c)?;
    }
    std::fs::write(&json, serde_json::to_string_pretty(&value)?)
        .with_context(|| format!("writing {}", json.display()))?;
    let md = markdown(&ReportInputs {
        command: o.command.clone(),
        results: &results,
        wall_s: t0.elapsed().as_secs_f64(),
        simulated_s: (simulated(&deployed), simulated(&training)),
        rt_check,
    });
    let path = o.out.join("REPORT.md");
    std::fs::write(&path, md).with_context(|| format!("writing {}", path.display()))?;
    Ok(results)
}

fn ci_within(inner: &Fit, outer: &Fit) -> bool {
    inner.ci[0] >= outer.ci[0] && inner.ci[1] <= outer.ci[1]
}

fn fit_short(f: Option<&Fit>, digits: usize) -> String {
    f.map_or("not fitted".to_string(), |f| {
        format!(
            "{:.d$} [{:.d$}, {:.d$}], p {}",
            f.beta,
            f.ci[0],
            f.ci[1],
            p_text(f.p),
            d = digits
        )
    })
}

/// The section saying where our loop reproduces the paper's relations and where not, from the
/// numbers, followed by what the simulation can and cannot show.
pub fn discussion(r: &Results) -> String {
    let mut s = "## Where our loop agrees with the paper, and where it does not\n\n".to_string();
    let lw = &r.lw_speed_slope;
    if let (Some(t), Some(d)) = (lw.training.as_ref(), lw.deployed.as_ref()) {
        s += &format!(
            "* **Speed scaling.** Training {}; deployed {}{}. ",
            fit_short(Some(t), 2),
            fit_short(Some(d), 2),
            lw.deployed_excl_atypical
                .as_ref()
                .map_or(String::new(), |e| format!(
                    "; without AB02 {}",
                    fit_short(Some(e), 2)
                ))
        );
        s += if d.beta > 0.0 && d.p < 0.05 {
            "The deployed controller reproduces a positive, significant speed scaling"
        } else if d.beta > 0.0 {
            "The deployed slope is positive but not significant"
        } else {
            "The deployed slope does **not** reproduce the training scaling"
        };
        if let Some(e) = lw.deployed_excl_atypical.as_ref() {
            s += if ci_within(e, t) {
                "; without AB02 its CI lies inside the training CI, as in the paper. "
            } else {
                "; without AB02 its CI is not inside the training CI (the paper's was). "
            };
            s += if e.beta > d.beta {
                "Excluding AB02 raises the slope, as in the paper: our AB02 offloads the \
                 prosthesis as speed rises, and the network follows the load.\n"
            } else {
                "Excluding AB02 does not raise the slope here, unlike the paper.\n"
            };
        } else {
            s += ".\n";
        }
    }
    if let Some(ig) = &r.ig {
        s += &format!(
            "* **Attribution.** M_y carries {:.0} % of the predicted peak-torque rise (paper ~72 %); \
             the top channel is `{}`. ",
            ig.my_share * 100.0,
            ig.top10.first().map_or("?", |c| c.channel.as_str())
        );
        if let Some(d) = r.my_zeroing_drop {
            s += &format!(
                "Zeroing M_y removes {:.0} % of the predicted peak (paper 76 %){}.\n",
                d * 100.0,
                if (d - ig.my_share).abs() < 0.15 {
                    ", close to the IG share, as in the paper"
                } else {
                    "; here the ablation and the IG share differ by more than 15 points \
                     (zeroing M_y is a large move off the training distribution, so the \
                     network's response to it is not the path integral IG measures)"
                }
            );
        } else {
            s += "\n";
        }
    }
    let pre = &r.ra_minus_lw_preflex;
    s += &format!(
        "* **Ramp ascent pre-flexion.** RA − LW: training {}, deployed {} (paper: deployed 5.03°, \
         p 0.019). Grade slope: training {}, deployed {} (paper 3.30 training, 2.92 deployed).\n",
        fit_short(pre.training.as_ref(), 2),
        fit_short(pre.deployed.as_ref(), 2),
        fit_short(r.ra_grade_slope.training.as_ref(), 2),
        fit_short(r.ra_grade_slope.deployed.as_ref(), 2)
    );
    let rd = &r.rd_minus_lw_knee;
    s += &format!(
        "* **Ramp descent knee torque.** RD − LW: training {}, deployed {} (paper 0.164 and \
         0.162 Nm/kg). Within-RD grade slope (training): {} (paper 0.014, p 0.097, not \
         significant).\n",
        fit_short(rd.training.as_ref(), 3),
        fit_short(rd.deployed.as_ref(), 3),
        fit_short(r.rd_grade_slope.training.as_ref(), 3)
    );
    let dep_falls: u32 = r.falls.get("deployed").map_or(0, |m| m.values().sum());
    let list = |cohort: &str| {
        r.falls_by_condition.get(cohort).map_or(String::new(), |m| {
            m.iter()
                .map(|(k, v)| format!("`{k}` {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        })
    };
    let who = |cohort: &str| {
        r.falls_by_participant
            .get(cohort)
            .map_or(String::new(), |m| {
                m.iter()
                    .map(|(name, conds)| {
                        let n: u32 = conds.values().sum();
                        let c = conds
                            .iter()
                            .map(|(k, v)| format!("`{k}` {v}"))
                            .collect::<Vec<_>>()
                            .join(", ");
                        format!("{name} {n} ({c})")
                    })
                    .collect::<Vec<_>>()
                    .join("; ")
            })
    };
    s += &format!(
        "* **Falls.** The deployed TCN fell {dep_falls} times over the protocol (by condition, \
         all participants: {}; by participant: {}); the paper reports none. The demonstrator \
         fell too ({}; by participant: {}). Falls \
         are simulator events (knee flexion 25° past the user's expectation under load), and \
         strides with a fall are in no statistic, so a condition where nearly every stride \
         falls has no strides to fit: where a table above says *not fitted* for lack of \
         subjects, that is the reason.\n\n",
        list("deployed"),
        who("deployed"),
        list("training"),
        who("training")
    );
    s += "What this can and cannot show. The simulated user's gait (thigh motion, ground \
          reaction, the joint moments that hold the expected posture) is prescribed by templates \
          whose speed, grade and mode relations were set from the paper and the literature \
          (`osl_sim` docs): the *training* column reproducing the paper is a check of the \
          generator, not a finding. The *deployed* column is a real closed-loop result: the \
          joint torques and angles there are what the TCN policy and its law produced on a \
          physical plant, for people the networks never saw. The bypass fitting is a shift of \
          loading parameters, not a model of a bypass adapter's mechanics, and four simulated \
          participants give the same few degrees of freedom as the paper's four people.\n\n";
    s
}
