//! Why the stance network predicts its peak: integrated gradients and the M_y ablation.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use osl_config::{ModelsCfg, RtConfig};
use osl_model::{ExecMode, Model, Requirements, Role};
use osl_msgs::{Mode, N_CHANNELS, ch};
use osl_sim::protocol::Condition;

use super::results::{ChannelShare, IgSummary};
use super::statistics::mean;
use crate::protocol::{StrideMetrics, Trial};

/// IG windows taken per LW trial (strides spread over the trial).
pub const IG_STRIDES_PER_TRIAL: usize = 3;
/// IG Riemann steps (the paper's 100).
pub const IG_STEPS: usize = 100;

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
        out_of_plane_share: ch::OUT_OF_PLANE
            .iter()
            .map(|&c| mean_ig[c].abs())
            .sum::<f64>()
            / mean_ig.iter().map(|v| v.abs()).sum::<f64>(),
        out_of_plane_in_top10: order[..10]
            .iter()
            .filter(|c| ch::OUT_OF_PLANE.contains(c))
            .count(),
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
