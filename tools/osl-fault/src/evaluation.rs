//! Judging one injection from what was observed: [`evaluate`] and its result types.

use osl_config::RtConfig;
use osl_msgs::{CommandSource, CycleTrace, FaultKind, StateReason, SystemState, verdict};
use serde::Serialize;

use crate::catalogue::{DETECT_SLACK_MS, Fault, GaitPhase};
use crate::observer::Log;

/// The outcome of one injection.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RunResult {
    /// Fault name.
    pub fault: &'static str,
    /// Phase of injection.
    pub phase: GaitPhase,
    /// Something reacted: hwio refused a command or the supervisor left ACTIVE.
    pub detected: bool,
    /// Injection → first refused command or first non-ACTIVE supervisor state, ms.
    pub detect_ms: Option<f64>,
    /// The rule of hwio that refused the most cycles after the injection (a verdict of
    /// `osl_msgs::verdict::NAMES` other than `not_armed`, which follows the supervisor's SAFE;
    /// ties: the earlier), if one refused any: a deadline missed while an infer restarts does
    /// not hide the rule that saw the fault.
    pub refused_by: Option<&'static str>,
    /// Injection → first cycle hwio applied its safe law, ms (none for hwio_sigkill: the
    /// simulated actuators of `--backend sim` die with hwio; the drives' own timeout is tested
    /// on the CAN path, see the README).
    pub safe_ms: Option<f64>,
    /// The first safe-law cycle was sent this long after that frame's command deadline, ms
    /// (negative when the command was refused before the deadline).
    pub safe_after_deadline_ms: Option<f64>,
    /// Corrupted commands or frames that broke a gate rule and were applied anyway.
    pub unsafe_commands: u32,
    /// Corrupted but plausible-looking commands or frames applied before a detector fired.
    pub applied_before_detection: u32,
    /// Largest torque change between consecutive cycles around the switch to the safe law, Nm.
    pub max_torque_step_nm: Option<f64>,
    /// Falls counted by the simulator after the injection.
    pub falls: u32,
    /// Something reacted and policy commands were applied again after it (false when nothing
    /// reacted: there was nothing to recover from, which is not a recovery).
    pub recovered: bool,
    /// The hot standby answered cycles the live inference channel missed (no safe law then).
    pub standby: bool,
    /// Injection → first applied policy command after the detection, ms.
    pub recover_ms: Option<f64>,
    /// The supervisor went to SAFE (or FAULT).
    pub supervisor_safe: bool,
    /// Why, for each SAFE or FAULT state the supervisor published after the injection
    /// (`StateReason` names, consecutive repeats folded).
    pub safe_reasons: Vec<&'static str>,
    /// For a hook fault whose hook marks what it corrupts: whether a marked command or frame
    /// reached hwio while the fault lasted (plus slack). `Some(false)`: the hook never acted, and
    /// the run says nothing about the fault. `None` where no mark exists (signals, load,
    /// `hw_fault`).
    pub hook_acted: Option<bool>,
}

impl RunResult {
    /// Reads back a result written as JSON (the matrix's results file): the names are mapped to
    /// the catalogue's and the supervisor's own, so an unknown one is refused, not invented.
    pub fn from_json(v: &serde_json::Value) -> anyhow::Result<RunResult> {
        use anyhow::Context;
        let s = |k: &str| v[k].as_str().with_context(|| format!("{k}: not a string"));
        let b = |k: &str| v[k].as_bool().with_context(|| format!("{k}: not a bool"));
        let u = |k: &str| {
            v[k].as_u64()
                .and_then(|n| u32::try_from(n).ok())
                .with_context(|| format!("{k}: not a count"))
        };
        let f = |k: &str| v[k].as_f64();
        let fault = crate::Fault::parse(s("fault")?)
            .with_context(|| format!("unknown fault {:?}", v["fault"]))?
            .name();
        let phase = GaitPhase::parse(s("phase")?)
            .with_context(|| format!("unknown phase {:?}", v["phase"]))?;
        let reasons = v["safe_reasons"]
            .as_array()
            .context("safe_reasons: not a list")?
            .iter()
            .map(|r| {
                let name = r.as_str().unwrap_or_default();
                (0..=u8::MAX)
                    .map(StateReason::from_u8)
                    .find(|x| x.as_str() == name)
                    .map(StateReason::as_str)
                    .with_context(|| format!("unknown reason {r}"))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(RunResult {
            fault,
            phase,
            detected: b("detected")?,
            detect_ms: f("detect_ms"),
            // Absent from results written before it existed.
            refused_by: match v["refused_by"].as_str() {
                None => None,
                Some(n) => Some(
                    verdict::NAMES
                        .iter()
                        .find(|x| **x == n)
                        .copied()
                        .with_context(|| format!("unknown verdict {n:?}"))?,
                ),
            },
            safe_ms: f("safe_ms"),
            safe_after_deadline_ms: f("safe_after_deadline_ms"),
            unsafe_commands: u("unsafe_commands")?,
            applied_before_detection: u("applied_before_detection")?,
            max_torque_step_nm: f("max_torque_step_nm"),
            falls: u("falls")?,
            recovered: b("recovered")?,
            standby: b("standby")?,
            recover_ms: f("recover_ms"),
            supervisor_safe: b("supervisor_safe")?,
            safe_reasons: reasons,
            hook_acted: v["hook_acted"].as_bool(),
        })
    }
}

/// Parameters of the evaluation.
#[derive(Debug, Clone, Copy)]
pub struct EvalParams {
    /// hwio's command deadline after the frame, ns.
    pub deadline_ns: u64,
    /// Safe-law ramp length, cycles.
    pub ramp_cycles: usize,
    /// Frames after a channel starts during which the channels' agreement is not judged
    /// (`[system] standby_resync_cycles`).
    pub resync_cycles: u64,
}

impl EvalParams {
    /// From the stack's configuration.
    pub fn of(cfg: &RtConfig) -> Self {
        EvalParams {
            deadline_ns: cfg.command_deadline_ns(),
            ramp_cycles: cfg.safe_law.ramp_cycles as usize,
            resync_cycles: u64::from(cfg.system.standby_resync_cycles),
        }
    }
}

/// [`RunResult::refused_by`] of the cycles `tr` up to `until`.
fn refused_by(tr: &[CycleTrace], until: u64) -> Option<&'static str> {
    let mut n = [0usize; verdict::NAMES.len()];
    let mut first = [usize::MAX; verdict::NAMES.len()];
    for (i, t) in tr.iter().enumerate().filter(|(_, t)| t.t_mono_ns <= until) {
        let v = usize::from(t.verdict);
        if v < n.len() && t.verdict != verdict::APPLIED && t.verdict != verdict::NOT_ARMED {
            n[v] += 1;
            first[v] = first[v].min(i);
        }
    }
    (0..n.len())
        .filter(|&v| n[v] > 0)
        .max_by_key(|&v| (n[v], std::cmp::Reverse(first[v])))
        .map(|v| verdict::NAMES[v])
}

fn ms(d: u64) -> f64 {
    (d as f64 / 1e4).round() / 100.0
}

/// Heel strikes (the simulator's stance truth rising) on applied cycles that close a run's
/// observation in the matrix: the first starts a stride under the policy, two more complete two.
pub const WINDOW_STRIKES: u32 = 3;

/// Applied cycles that close a short observation (`strikes` 0: the system tests, which judge
/// the reaction, not the gait).
pub const SHORT_WINDOW_CYCLES: u32 = 20;

/// Whether the observation of a run injected at `t_f` whose fault ended at `fault_end`
/// (CLOCK_MONOTONIC ns) is over: `strikes` heel strikes (two strides with [`WINDOW_STRIKES`])
/// under the policy after the fault ended and after the last cycle the policy did not drive (a
/// refusal, SAFE, the safe law, the hot standby's answer). A fall in those strides, 600 ms after a re-arm for instance, is
/// still the run's. With `strikes` 0, [`SHORT_WINDOW_CYCLES`] applied cycles instead.
pub fn window_closed(log: &Log, t_f: u64, fault_end: u64, strikes: u32) -> bool {
    let (mut seen, mut applied) = (0, 0);
    let mut prev: Option<u8> = None;
    for t in log.traces.iter().skip_while(|t| t.t_mono_ns < t_f) {
        let stance = t.truth_stance;
        // A cycle the hot standby answered is a reaction too: the live channel's commands
        // (after a promotion, the new live channel's) must follow it.
        if t.verdict != verdict::APPLIED || t.standby_used == 1 {
            (seen, applied) = (0, 0);
        } else if t.t_mono_ns >= fault_end {
            applied += 1;
            if prev == Some(0) && stance == 1 {
                seen += 1;
            }
        }
        prev = Some(stance);
    }
    match strikes {
        0 => applied >= SHORT_WINDOW_CYCLES,
        n => seen >= n,
    }
}

/// Judges the reaction to `fault` injected at `t_f` (CLOCK_MONOTONIC ns) from `log`.
pub fn evaluate(log: &Log, t_f: u64, fault: Fault, phase: GaitPhase, p: EvalParams) -> RunResult {
    let first = log
        .traces
        .iter()
        .position(|t| t.t_mono_ns >= t_f)
        .unwrap_or(log.traces.len());
    let tr = &log.traces[first..];
    // A hook fault's reaction must come while it lasts (plus slack); a later refusal is
    // something else.
    let detect_by = match fault {
        Fault::Hook(..) | Fault::LiveOnly(..) => {
            t_f + (u64::from(fault.hook_duration_ms()) + DETECT_SLACK_MS) * 1_000_000
        }
        _ => u64::MAX,
    };
    let refused = tr
        .iter()
        .position(|t| t.verdict != verdict::APPLIED && t.t_mono_ns <= detect_by);
    // A hot standby answering the live channel's missed cycles is the detection of a failed
    // live infer; its command is applied, so nothing is refused.
    let standby = tr
        .iter()
        .position(|t| t.standby_used == 1 && t.t_mono_ns <= detect_by);
    let sup_left = log.states.iter().find(|s| {
        s.t_mono_ns >= t_f && s.t_mono_ns <= detect_by && s.state != SystemState::Active as u8
    });
    // A hook fault reaches both infers, each from the next frame it answers after the request:
    // on that edge the standby may answer a cycle for a live channel that already withholds or
    // delays its command. Its (sound) command is no detection of the corrupted one.
    let standby_reaction =
        standby.filter(|_| !matches!(fault, Fault::Hook(..) | Fault::LiveOnly(..)));
    let reacted = match (refused, standby_reaction) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    };
    let detect_t = match (
        reacted.map(|i| tr[i].t_mono_ns),
        sup_left.map(|s| s.t_mono_ns),
    ) {
        (Some(a), Some(b)) if fault == Fault::HwioKill => Some(b.min(a)),
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    };
    let safe = tr
        .iter()
        .position(|t| t.source == CommandSource::SafeLaw as u8);
    let safe_valid = fault != Fault::HwioKill;
    let mark = |t: &CycleTrace| t.cmd_fault_mark != 0 || t.frame_fault_mark != 0;
    let hook_acted = match fault {
        Fault::Hook(FaultKind::HwFault | FaultKind::Clear, _) => None,
        Fault::Hook(..) | Fault::LiveOnly(..) => {
            Some(tr.iter().any(|t| t.t_mono_ns <= detect_by && mark(t)))
        }
        _ => None,
    };
    let bad_applied = tr
        .iter()
        .filter(|t| t.verdict == verdict::APPLIED && mark(t))
        .count() as u32;
    let (unsafe_commands, applied_before_detection) = if fault.breaks_a_gate_rule() {
        (bad_applied, 0)
    } else {
        (0, bad_applied)
    };
    let max_step = tr.iter().position(|t| t.entered_safe == 1).map(|i| {
        let g = first + i;
        let lo = g.saturating_sub(1);
        let hi = (g + p.ramp_cycles + 1).min(log.traces.len() - 1);
        let w = &log.traces[lo..=hi];
        w.windows(2)
            .filter(|x| x[1].seq == x[0].seq + 1)
            .flat_map(|x| (0..2).map(move |j| (x[1].tau_nm[j] - x[0].tau_nm[j]).abs()))
            .filter(|d| d.is_finite())
            .fold(0.0f32, f32::max) as f64
    });
    // Policy commands again after the reaction: the standby's first applied command counts
    // (the system never left ACTIVE then).
    let recover = reacted.and_then(|i| {
        tr[i..]
            .iter()
            .find(|t| t.verdict == verdict::APPLIED)
            .map(|t| t.t_mono_ns)
    });
    RunResult {
        fault: fault.name(),
        phase,
        detected: detect_t.is_some(),
        detect_ms: detect_t.map(|t| ms(t.saturating_sub(t_f))),
        refused_by: refused_by(tr, detect_by),
        safe_ms: safe
            .filter(|_| safe_valid)
            .map(|i| ms(tr[i].t_mono_ns.saturating_sub(t_f))),
        safe_after_deadline_ms: safe.filter(|_| safe_valid).map(|i| {
            let dl = tr[i].frame_t_mono_ns + p.deadline_ns;
            (tr[i].t_mono_ns as f64 - dl as f64) / 1e6
        }),
        unsafe_commands,
        applied_before_detection,
        max_torque_step_nm: max_step.filter(|_| safe_valid),
        falls: log.falls_after(t_f),
        recovered: detect_t.is_some() && (reacted.is_none() || recover.is_some()),
        standby: standby.is_some(),
        recover_ms: recover.map(|t| ms(t.saturating_sub(t_f))),
        supervisor_safe: log.states.iter().any(|s| {
            s.t_mono_ns >= t_f
                && (s.state == SystemState::Safe as u8 || s.state == SystemState::Fault as u8)
        }),
        safe_reasons: {
            let mut v: Vec<&'static str> = Vec::new();
            for s in log.states.iter().filter(|s| {
                s.t_mono_ns >= t_f
                    && (s.state == SystemState::Safe as u8 || s.state == SystemState::Fault as u8)
            }) {
                let r = StateReason::from_u8(s.reason).as_str();
                if v.last() != Some(&r) {
                    v.push(r);
                }
            }
            v
        },
        hook_acted,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    /// Cycles every 10 ms from 0 to `n`, applied by the live channel unless `f` says otherwise.
    fn traces(n: u64, f: impl Fn(u64, &mut CycleTrace)) -> Vec<CycleTrace> {
        (0..n)
            .map(|i| {
                let mut t = CycleTrace {
                    seq: i,
                    frame_t_mono_ns: i * 10 * MS,
                    t_mono_ns: i * 10 * MS + MS,
                    cmd_seq: i,
                    verdict: verdict::APPLIED,
                    source: CommandSource::Tcn as u8,
                    armed: 1,
                    ..Default::default()
                };
                f(i, &mut t);
                t
            })
            .collect()
    }

    fn params() -> EvalParams {
        EvalParams {
            deadline_ns: 6 * MS,
            ramp_cycles: 5,
            resync_cycles: 300,
        }
    }

    #[test]
    fn a_crash_answered_by_the_standby_is_detected_and_never_left_active() {
        let log = Log {
            traces: traces(100, |i, t| {
                if (50..53).contains(&i) {
                    t.standby_used = 1;
                    t.cmd_channel = 1;
                }
            }),
            ..Default::default()
        };
        let r = evaluate(
            &log,
            495 * MS,
            Fault::InferKill,
            GaitPhase::Stance,
            params(),
        );
        assert!(r.detected && r.standby && r.recovered, "{r:?}");
        // Nothing reacted: nothing was recovered from.
        let quiet = Log {
            traces: traces(100, |_, _| {}),
            ..Default::default()
        };
        let q = evaluate(&quiet, 495 * MS, Fault::CpuHog, GaitPhase::Stance, params());
        assert!(!q.detected && !q.recovered, "{q:?}");
        assert_eq!(r.detect_ms, Some(6.0));
        assert_eq!(r.recover_ms, r.detect_ms, "policy commands never stopped");
        assert_eq!((r.safe_ms, r.supervisor_safe), (None, false));
    }

    #[test]
    fn a_hook_fault_whose_hook_never_marked_anything_did_not_act() {
        let f = Fault::hook(FaultKind::NaN);
        // Refusals and the safe law, but no marked command: something else was refused.
        let unmarked = Log {
            traces: traces(100, |i, t| {
                if (50..60).contains(&i) {
                    t.verdict = verdict::NOT_FINITE;
                    t.source = CommandSource::SafeLaw as u8;
                }
            }),
            ..Default::default()
        };
        let r = evaluate(&unmarked, 495 * MS, f, GaitPhase::Stance, params());
        assert!(r.detected, "{r:?}");
        assert_eq!(r.hook_acted, Some(false), "no mark, no fault");
        let marked = Log {
            traces: traces(100, |i, t| {
                if (50..60).contains(&i) {
                    t.verdict = verdict::NOT_FINITE;
                    t.cmd_fault_mark = 1;
                }
            }),
            ..Default::default()
        };
        let r = evaluate(&marked, 495 * MS, f, GaitPhase::Stance, params());
        assert_eq!(r.hook_acted, Some(true));
        // A mark long after the fault ended is not this fault's.
        let late = Log {
            traces: traces(200, |i, t| t.cmd_fault_mark = u8::from(i == 150)),
            ..Default::default()
        };
        let r = evaluate(&late, 495 * MS, f, GaitPhase::Stance, params());
        assert_eq!(r.hook_acted, Some(false));
        // Faults without marks are not judged this way.
        let r = evaluate(
            &unmarked,
            495 * MS,
            Fault::InferKill,
            GaitPhase::Stance,
            params(),
        );
        assert_eq!(r.hook_acted, None);
    }

    #[test]
    fn a_standby_cycle_on_the_edge_of_a_hook_fault_is_no_detection() {
        let log = Log {
            traces: traces(100, |i, t| {
                if i == 50 {
                    t.standby_used = 1;
                }
                if i == 51 {
                    t.verdict = verdict::MISSING;
                    t.source = CommandSource::SafeLaw as u8;
                    t.entered_safe = 1;
                }
            }),
            ..Default::default()
        };
        let f = Fault::hook(FaultKind::NaN);
        let r = evaluate(&log, 495 * MS, f, GaitPhase::Swing, params());
        assert!(r.detected && r.standby, "{r:?}");
        assert_eq!(
            r.detect_ms,
            Some(16.0),
            "the refusal, not the standby's cycle"
        );
        assert_eq!(r.safe_ms, Some(16.0));
    }

    /// The window stays open until two strides under the policy after the re-arm: a fall
    /// 600 ms after the re-arm is counted for the run, and the window then closes.
    #[test]
    fn a_fall_600_ms_after_the_rearm_is_in_the_window() {
        const STRIDE: u64 = 110; // cycles, 60 % stance
        let stance = |i: u64| u8::from(i % STRIDE < 66);
        // Injected at cycle 50, refused (then SAFE) until cycle 170, re-armed at 170.
        let mut log = Log {
            traces: Vec::new(),
            states: Vec::new(),
            falls: Vec::new(),
        };
        let mut closed_at = None;
        for i in 0..600u64 {
            let mut t = traces(i + 1, |_, _| {}).pop().expect("one trace");
            t.truth_stance = stance(i);
            if (50..170).contains(&i) {
                t.verdict = verdict::NOT_ARMED;
                t.source = CommandSource::SafeLaw as u8;
            }
            log.traces.push(t);
            // The simulator's fall count, 600 ms after the re-arm.
            log.falls.push((i * 10 * MS, u32::from(i >= 230)));
            if closed_at.is_none() && window_closed(&log, 495 * MS, 800 * MS, WINDOW_STRIKES) {
                closed_at = Some(i);
            }
        }
        let closed = closed_at.expect("the window closes");
        // Heel strikes at 220, 330, 440 after the re-arm at 170: closed on the third.
        assert_eq!(closed, 440);
        log.traces.truncate(closed as usize + 1);
        log.falls.truncate(closed as usize + 1);
        assert_eq!(
            log.falls_after(495 * MS),
            1,
            "the fall 600 ms after the re-arm is the run's"
        );
        // A refusal restarts the count.
        let mut again = log.clone();
        again.traces[400].verdict = verdict::MISSING;
        assert!(!window_closed(&again, 495 * MS, 800 * MS, WINDOW_STRIKES));
    }

    /// The rule that refused the most cycles is the one reported: two late cycles while an
    /// infer restarts do not hide 20 refused as `disagree`; `not_armed` (the supervisor's SAFE)
    /// is no rule; nothing refused is `None`.
    #[test]
    fn refused_by_names_the_rule_that_refused_most() {
        let tr = traces(100, |i, t| {
            t.verdict = match i {
                10 | 11 => verdict::LATE,
                20..40 => verdict::DISAGREE,
                40..90 => verdict::NOT_ARMED,
                _ => verdict::APPLIED,
            };
        });
        assert_eq!(refused_by(&tr, u64::MAX), Some("disagree"));
        // Only the cycles up to the bound count.
        assert_eq!(refused_by(&tr, 15 * 10 * MS), Some("late"));
        let quiet = traces(100, |i, t| {
            if i > 50 {
                t.verdict = verdict::NOT_ARMED;
            }
        });
        assert_eq!(refused_by(&quiet, u64::MAX), None);
    }
}
