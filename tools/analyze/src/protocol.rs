//! The paper's deployment protocol on the in-process loop: every participant walks every
//! condition, and the strides are reduced to the paper's metrics.
//!
//! Two cohorts walk the same conditions:
//! * **deployed**: the four participants of [`osl_sim::protocol::cohort`], none of whom is in the
//!   training population, with the TCN policy;
//! * **training**: the 18 demonstration subjects of the shipped models' dataset (population seed
//!   of the card, ids 1..=18) with the impedance demonstrator, i.e. the policy and generator that
//!   made the training data, on the protocol's conditions instead of the dataset's random circuits
//!   (so both sides have the same speeds and grades).

use std::collections::BTreeMap;
use std::path::Path;

use osl_backends::SimBackend;
use osl_config::{ImpedanceParams, Policy, RtConfig};
use osl_msgs::{Mode, N_CHANNELS, ch};
use osl_sim::SubjectParams;
use osl_sim::protocol::{Condition, Participant};

use crate::offline::{self, OfflineRun, RunOptions, Tick};

/// Strides shorter than this are not gait (a catch after a fall, a truncated stride), s.
const MIN_STRIDE_S: f32 = 0.5;
/// Strides longer than this are pauses, s.
const MAX_STRIDE_S: f32 = 3.0;
/// Strides at the start of a trial left out: gait initiation from standing.
const SKIP_FIRST: usize = 2;
/// Share of stance in which the knee's stance pre-flexion peak is sought (loading response).
const PREFLEX_WINDOW: f32 = 0.3;

/// One stride's metrics (the paper's outcomes).
#[derive(Debug, Clone, Copy)]
pub struct StrideMetrics {
    /// The stride's stance mode (truth at heel strike).
    pub mode: Mode,
    /// Index of the heel-strike tick in the run.
    pub start: usize,
    /// Ticks of stance.
    pub stance_len: usize,
    /// Ticks of the whole stride.
    pub len: usize,
    /// Peak stance plantarflexion torque the actuator applied, Nm/kg (positive number).
    pub peak_ankle_nm_per_kg: f32,
    /// Peak knee flexion in the first 30 % of stance, deg ("stance pre-flexion").
    pub preflexion_deg: f32,
    /// Peak stance knee extension (resistive) torque the actuator applied, Nm/kg.
    pub peak_knee_resist_nm_per_kg: f32,
    /// Peak stance magnitude of the load cell's sagittal moment M_y, Nm/kg.
    pub peak_my_nm_per_kg: f32,
    /// Peak stance plantarflexion torque the stance network predicted, Nm/kg (NaN for a policy
    /// without a stance network).
    pub peak_pred_ankle_nm_per_kg: f32,
    /// Tick of that predicted peak (the window attributed by integrated gradients).
    pub peak_pred_tick: usize,
}

/// The metrics of the completed walking strides of `ticks` (no fall during the stride; the first
/// [`SKIP_FIRST`] left out). `frames`, when kept, give M_y.
pub fn stride_metrics(
    ticks: &[Tick],
    frames: &[[f32; N_CHANNELS]],
    mass_kg: f32,
) -> Vec<StrideMetrics> {
    let strikes: Vec<usize> = (1..ticks.len())
        .filter(|&i| ticks[i].stance && !ticks[i - 1].stance)
        .collect();
    let mut out: Vec<StrideMetrics> = strikes
        .windows(2)
        .filter_map(|w| {
            let (a, b) = (w[0], w[1]);
            let seg = &ticks[a..b];
            let duration = ticks[b].t_s - ticks[a].t_s;
            let mode = seg[0].mode;
            if !Mode::WALKING.contains(&mode)
                || !(MIN_STRIDE_S..=MAX_STRIDE_S).contains(&duration)
                || ticks[b].falls != seg[0].falls
            {
                return None;
            }
            let stance_len = seg.iter().take_while(|t| t.stance).count();
            if stance_len < 10 {
                return None;
            }
            let stance = &seg[..stance_len];
            let max = |f: &dyn Fn(&Tick) -> f32| stance.iter().map(f).fold(f32::MIN, f32::max);
            let early = ((stance_len as f32 * PREFLEX_WINDOW).ceil() as usize).max(1);
            let preflexion_deg = stance[..early]
                .iter()
                .map(|t| t.angles_rad[0].to_degrees())
                .fold(f32::MIN, f32::max);
            let (peak_pred_tick, peak_pred) = stance
                .iter()
                .enumerate()
                .map(|(i, t)| (a + i, -t.predicted_tau_nm_per_kg[1]))
                .fold((a, f32::NAN), |best, x| {
                    if best.1.is_nan() || x.1 > best.1 {
                        x
                    } else {
                        best
                    }
                });
            let peak_my = if frames.len() >= b {
                frames[a..a + stance_len]
                    .iter()
                    .map(|f| f[ch::LC_MY].abs() / mass_kg)
                    .fold(f32::MIN, f32::max)
            } else {
                f32::NAN
            };
            Some(StrideMetrics {
                mode,
                start: a,
                stance_len,
                len: b - a,
                peak_ankle_nm_per_kg: max(&|t| -t.tau_nm[1] / mass_kg),
                preflexion_deg,
                peak_knee_resist_nm_per_kg: max(&|t| -t.tau_nm[0] / mass_kg),
                peak_my_nm_per_kg: peak_my,
                peak_pred_ankle_nm_per_kg: peak_pred,
                peak_pred_tick,
            })
        })
        .collect();
    out.drain(..SKIP_FIRST.min(out.len()));
    out
}

/// Who walks a trial.
#[derive(Debug, Clone)]
pub struct Walker {
    /// Label (AB01…, or S01… for training subjects).
    pub name: &'static str,
    /// Subject index used by the statistics (distinct within a cohort).
    pub index: u32,
    /// The paper's atypical participant (AB02).
    pub atypical: bool,
    /// The simulated person.
    pub subject: SubjectParams,
    /// The impedance demonstrator's tables for this person (a training subject's own, from
    /// `osl-analyze calibrate --per-subject`); `None`: the config's.
    pub demonstrator: Option<ImpedanceParams>,
}

impl From<(u32, &Participant)> for Walker {
    fn from((index, p): (u32, &Participant)) -> Self {
        Walker {
            name: p.name,
            index,
            atypical: p.atypical,
            subject: p.subject,
            demonstrator: None,
        }
    }
}

const TRAINING_NAMES: [&str; 18] = [
    "S01", "S02", "S03", "S04", "S05", "S06", "S07", "S08", "S09", "S10", "S11", "S12", "S13",
    "S14", "S15", "S16", "S17", "S18",
];

/// The demonstration subjects of dataset seed `seed` (ids 1..=18), each with its own
/// demonstrator tables where `tables` has them (as the dataset recorded them).
pub fn training_walkers(seed: u64, tables: &BTreeMap<u8, ImpedanceParams>) -> Vec<Walker> {
    (1..=18u8)
        .map(|id| Walker {
            name: TRAINING_NAMES[usize::from(id - 1)],
            index: u32::from(id),
            atypical: false,
            subject: SubjectParams::sample(seed, id),
            demonstrator: tables.get(&id).cloned(),
        })
        .collect()
}

/// One walked trial.
pub struct Trial {
    /// Who walked it.
    pub walker: Walker,
    /// What was walked.
    pub condition: Condition,
    /// The run (ticks, and frames when kept).
    pub run: OfflineRun,
    /// Its strides.
    pub strides: Vec<StrideMetrics>,
}

pub use osl_loop::config_for;

/// Walks `condition` with `walker` under `policy` (seeded by the walker and condition, so every
/// trial is reproducible on its own).
pub fn walk(
    cfg: &RtConfig,
    config_file: &Path,
    walker: &Walker,
    condition: Condition,
    policy: Policy,
    keep_frames: bool,
) -> anyhow::Result<Trial> {
    let mut c = config_for(cfg, &walker.subject);
    if let Some(t) = &walker.demonstrator {
        c.impedance = t.clone();
    }
    let backend = SimBackend::for_subject(cfg, walker.subject, condition.circuit())?;
    let opts = RunOptions {
        policy,
        shadow: None,
        seconds: condition.duration_s(),
        keep_frames,
    };
    let run = offline::run_on(&c, config_file, backend, opts, |_| {})?;
    let strides = stride_metrics(&run.ticks, &run.frames, walker.subject.mass_kg);
    Ok(Trial {
        walker: walker.clone(),
        condition,
        run,
        strides,
    })
}

/// Walks every (walker, condition) pair on `threads` threads, in a deterministic order;
/// `progress(done, total)` after each trial. `slim` drops the ticks of finished trials except
/// stair trials (their profiles are plotted), to keep memory flat for large cohorts.
#[allow(clippy::too_many_arguments)]
pub fn walk_all(
    cfg: &RtConfig,
    config_file: &Path,
    walkers: &[Walker],
    conditions: &[Condition],
    policy: Policy,
    keep_frames: bool,
    threads: usize,
    slim: bool,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> anyhow::Result<Vec<Trial>> {
    let jobs: Vec<(Walker, Condition)> = walkers
        .iter()
        .flat_map(|w| conditions.iter().map(move |c| (w.clone(), *c)))
        .collect();
    let total = jobs.len();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: std::sync::Mutex<Vec<Option<anyhow::Result<Trial>>>> =
        std::sync::Mutex::new((0..total).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..threads.max(1) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some((w, c)) = jobs.get(i) else { break };
                    let mut r = walk(cfg, config_file, w, *c, policy, keep_frames);
                    if let Ok(t) = r.as_mut()
                        && slim
                        && !matches!(t.condition, Condition::Stairs { .. })
                    {
                        t.run.ticks = Vec::new();
                        t.run.frames = Vec::new();
                    }
                    results.lock().expect("no worker panicked")[i] = Some(r);
                    let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                    progress(d, total);
                }
            });
        }
    });
    results
        .into_inner()
        .expect("no worker panicked")
        .into_iter()
        .map(|r| r.expect("every job ran"))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::offline::ShadowTick;
    use osl_control::gate::Verdict;

    /// A 1 s stride every second: 60 ticks of stance then 40 of swing, with known extremes.
    fn ticks(strides: usize, fall_in: Option<usize>) -> Vec<Tick> {
        let mut falls = 0;
        (0..strides * 100 + 1)
            .map(|i| {
                let (k, j) = (i / 100, i % 100);
                if Some(k) == fall_in && j == 50 {
                    falls += 1;
                }
                let stance = j < 60;
                Tick {
                    t_s: i as f32 * 0.01,
                    mode: Mode::LevelWalk,
                    stance,
                    // Knee flexes to 15° at 10 % of the stride (early stance), 60° in swing.
                    angles_rad: [
                        if j == 10 {
                            15f32.to_radians()
                        } else if j == 75 {
                            60f32.to_radians()
                        } else {
                            5f32.to_radians()
                        },
                        0.0,
                    ],
                    // 80 kg: -96 Nm ankle = 1.2 Nm/kg push-off, -40 Nm knee = 0.5 Nm/kg.
                    tau_nm: [
                        if j == 30 { -40.0 } else { 2.0 },
                        if j == 50 { -96.0 } else { -1.0 },
                    ],
                    verdict: Verdict::Applied,
                    shadow: ShadowTick::NONE,
                    predicted_tau_nm_per_kg: [0.0, if j == 48 { -1.1 } else { -0.1 }],
                    falls,
                }
            })
            .collect()
    }

    #[test]
    fn stride_metrics_of_hand_made_strides() {
        // Heel strikes at ticks 100, 200, …, 800: 7 whole strides, less the first SKIP_FIRST.
        let t = ticks(8, None);
        let frames: Vec<[f32; N_CHANNELS]> = (0..t.len())
            .map(|i| {
                let mut f = [0f32; N_CHANNELS];
                f[ch::LC_MY] = if i % 100 == 40 { -64.0 } else { 1.0 };
                f
            })
            .collect();
        let m = stride_metrics(&t, &frames, 80.0);
        assert_eq!(m.len(), 7 - SKIP_FIRST);
        for s in &m {
            assert_eq!((s.stance_len, s.len), (60, 100));
            assert!((s.peak_ankle_nm_per_kg - 1.2).abs() < 1e-6);
            assert!((s.peak_knee_resist_nm_per_kg - 0.5).abs() < 1e-6);
            assert!(
                (s.preflexion_deg - 15.0).abs() < 1e-4,
                "{}",
                s.preflexion_deg
            );
            assert!((s.peak_my_nm_per_kg - 0.8).abs() < 1e-6);
            assert!((s.peak_pred_ankle_nm_per_kg - 1.1).abs() < 1e-6);
            assert_eq!(s.peak_pred_tick, s.start + 48);
        }
        // A stride with a fall is left out.
        let t = ticks(8, Some(4));
        assert_eq!(stride_metrics(&t, &[], 80.0).len(), 7 - 1 - SKIP_FIRST);
        // Without frames M_y is unknown, not zero.
        assert!(stride_metrics(&t, &[], 80.0)[0].peak_my_nm_per_kg.is_nan());
    }
}
