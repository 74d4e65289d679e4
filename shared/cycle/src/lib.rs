//! The leg's control cycle, once: sense → (fault hooks) → sensor check → stamp → exchange with
//! the policy → frozen-command detector → gate with its joint-state guard → account → actuate.
//!
//! `osl-hwio` runs [`ControlCycle::step`] with the iceoryx2 transport as its [`CycleIo`];
//! `osl-loop` runs the very same function with the policy called in-process. So every
//! closed-loop result (reports, models, DAgger rounds) comes from the decision the process
//! that drives the leg makes, in the same order (docs/architecture.md §2). The crate knows
//! nothing of IPC, processes or the simulator: those are behind [`Backend`] and [`CycleIo`].

use osl_config::{JointLimitsCfg, RtConfig};
use osl_control::envelope::EnvelopeMonitor;
use osl_control::gate::{Checks, Gate, GateOutput, JointLimits, SafeLaw, Verdict};
use osl_control::plausibility::{
    AgreementLimits, FrozenDetector, LoadZeroLimits, SensorCheck, SensorLimits,
};
use osl_msgs::{
    ActuatorCommand, CycleTrace, JointCommand, JudgeCard, SensorFrame, SystemState, valid,
};
use serde::Serialize;

pub mod rearm;

/// Standard gravity as the configs' body-weight fractions use it, m/s².
pub const G: f64 = 9.81;

/// The sensor/actuator side of a cycle: the real leg, the simulator or a recording.
/// Implementations must not allocate in `sense` or `actuate`.
pub trait Backend {
    /// Fills every field of `frame` except `seq` and `t_mono_ns` with the current readings.
    fn sense(&mut self, frame: &mut SensorFrame);
    /// Applies the commands for the next `dt_s` seconds.
    fn actuate(&mut self, knee: &JointCommand, ankle: &JointCommand, dt_s: f32);
    /// Backend-specific part of the exit report.
    fn report(&self) -> serde_json::Value;
    /// Sets the frame's `seq` and `t_mono_ns` (the cycle count and the clock; a replay keeps the
    /// recorded ones).
    fn stamp(&mut self, frame: &mut SensorFrame, seq: u64, now_ns: u64) {
        frame.seq = seq;
        frame.t_mono_ns = now_ns;
    }
    /// Whether cycles follow the clock (a fast replay runs them back to back).
    fn paced(&self) -> bool {
        true
    }
    /// How long to wait for the command after publishing a frame, given the configured deadline.
    fn command_wait_ns(&self, configured_ns: u64) -> u64 {
        configured_ns
    }
    /// Whether to publish nothing until the supervisor arms the stack (replay: so the policy
    /// sees the first frame first).
    fn waits_for_arming(&self) -> bool {
        false
    }
    /// Whether the backend has nothing more to deliver (end of a recording): the run ends.
    fn finished(&self) -> bool {
        false
    }
    /// Hardware fault bits (`osl_msgs::hw_fault`) for the status topic; 0 when healthy.
    fn hw_fault(&self) -> u8 {
        0
    }
    /// True while the backend holds policy commands off (after a bus fault, until the supervisor
    /// re-arms); given the supervisor's latest state each cycle.
    fn policy_blocked(&mut self, _supervisor: SystemState) -> bool {
        false
    }
    /// True only for a simulated leg: fault hooks are refused on anything else.
    fn is_simulated(&self) -> bool {
        false
    }
    /// Fills `card` with the simulator's gait judge so far and returns true; false (and `card`
    /// untouched) for a backend without one. Must not allocate.
    fn judge(&self, _card: &mut JudgeCard) -> bool {
        false
    }
}

/// What the policy's side answered to one frame.
#[derive(Debug, Clone, Copy)]
pub struct Answer {
    /// The command judged this cycle: the one for this frame, or the newest one seen (a late
    /// answer to another frame); None when nothing arrived.
    pub cmd: Option<ActuatorCommand>,
    /// It was seen before the deadline.
    pub on_time: bool,
    /// A fresh supervisor state allows policy commands.
    pub armed: bool,
    /// The supervisor's latest state (the backend is told it: see [`Backend::policy_blocked`]).
    pub supervisor: SystemState,
    /// The live and standby channels disagree
    /// (`osl_control::plausibility::ChannelAgreement`; false with one channel).
    pub disagree: bool,
}

/// How a frame reaches the policy and its command comes back: the transport of the stack, or a
/// direct call in-process. Everything the decision does not own.
pub trait CycleIo {
    /// Corrupts the frame just sensed when a fault-injection hook says so; returns 1 when it
    /// did (the trace's `frame_fault_mark`). Only a simulated leg has hooks.
    fn tamper(&mut self, _frame: &mut SensorFrame) -> u8 {
        0
    }
    /// The time stamp of frame `seq`, about to be published (CLOCK_MONOTONIC ns; in-process,
    /// the simulated time).
    fn stamp_ns(&mut self, seq: u64) -> u64;
    /// Publishes `frame` and returns what answers it.
    fn exchange(&mut self, frame: &SensorFrame) -> Answer;
}

/// What one cycle decided.
#[derive(Debug, Clone, Copy)]
pub struct Decision {
    /// Seq of the frame.
    pub seq: u64,
    /// The frame's publication time (its stamp before a replay keeps its own).
    pub sent_ns: u64,
    /// The command that was judged.
    pub cmd: Option<ActuatorCommand>,
    /// The gate's output (what went to the actuators, and why).
    pub out: GateOutput,
    /// The frame passed the sensor check.
    pub sensors_ok: bool,
    /// Policy commands were allowed (supervisor ACTIVE and fresh, the backend not blocking).
    pub armed: bool,
    /// A fault hook corrupted the frame.
    pub frame_fault_mark: u8,
}

impl Decision {
    /// The cycle trace of this decision on `frame` (the frame it answered), published at
    /// `t_mono_ns`; `cmd_channel` and `standby_used` say where the command came from.
    pub fn trace(
        &self,
        frame: &SensorFrame,
        t_mono_ns: u64,
        cmd_channel: u8,
        standby_used: bool,
    ) -> CycleTrace {
        let (out, f) = (&self.out, frame);
        CycleTrace {
            seq: self.seq,
            frame_t_mono_ns: self.sent_ns,
            t_mono_ns,
            cmd_seq: self.cmd.map_or(u64::MAX, |c| c.seq),
            tau_nm: self.tau_nm(frame),
            axial_load_n: f.axial_load_n,
            knee_vel_rad_s: f.knee_vel(),
            ankle_vel_rad_s: f.ankle_vel(),
            verdict: out.verdict.code(),
            source: out.source as u8,
            armed: u8::from(self.armed),
            entered_safe: u8::from(out.entered_safe),
            cmd_fault_mark: self.cmd.map_or(0, |c| c.fault_mark),
            truth_stance: if f.valid & valid::SIM_TRUTH != 0 {
                f.truth.stance
            } else {
                0
            },
            frame_fault_mark: self.frame_fault_mark,
            joint_limited: out.limited,
            cmd_channel,
            standby_used: u8::from(standby_used),
        }
    }

    /// Torque the applied commands produce at the frame's joint state, Nm (knee, ankle).
    pub fn tau_nm(&self, f: &SensorFrame) -> [f32; 2] {
        [
            self.out
                .knee
                .torque_at(f.knee_pos(), f.knee_vel())
                .unwrap_or(0.0),
            self.out
                .ankle
                .torque_at(f.ankle_pos(), f.ankle_vel())
                .unwrap_or(0.0),
        ]
    }

    /// The command was missing, answered another frame, or came late, while armed.
    pub fn missed(&self) -> bool {
        self.armed
            && matches!(
                self.out.verdict,
                Verdict::Missing | Verdict::WrongSeq | Verdict::Late
            )
    }
}

/// What the cycle did so far. Verdicts are counted on armed cycles (what the policy was
/// trusted with); sensor faults and the joint-state guard on every cycle.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq, Eq)]
pub struct CycleCounts {
    /// Cycles run.
    pub cycles: u64,
    /// Cycles in which policy commands were allowed.
    pub active: u64,
    /// Armed cycles that applied the policy's command.
    pub applied: u64,
    /// Armed cycles without a command for the frame (missing, or withheld by the policy).
    pub missing: u64,
    /// Armed cycles whose newest command answered another frame.
    pub wrong_seq: u64,
    /// Armed cycles whose command was seen after the deadline.
    pub late: u64,
    /// Armed cycles whose command had a NaN or infinite value.
    pub not_finite: u64,
    /// Armed cycles whose command named an unknown joint mode.
    pub unknown_mode: u64,
    /// Armed cycles whose command was beyond the joint limits.
    pub out_of_range: u64,
    /// Armed cycles whose command stopped changing while the gait phase did.
    pub frozen: u64,
    /// Armed cycles whose live and standby commands disagreed.
    pub disagree: u64,
    /// Armed cycles whose command was outside the output envelope.
    #[serde(default)]
    pub outside_envelope: u64,
    /// Cycles whose frame failed the sensor check (safe law on the last good state).
    pub bad_sensors: u64,
    /// Armed cycles on which the gate switched from the policy to the safe law.
    pub safe_entries: u64,
    /// Cycles on which the joint-state guard replaced a command, whatever its source.
    pub joint_limited: u64,
}

impl CycleCounts {
    fn record(&mut self, d: &Decision) {
        self.cycles += 1;
        if !d.sensors_ok {
            self.bad_sensors += 1;
        }
        if d.out.limited != 0 {
            self.joint_limited += 1;
        }
        if !d.armed {
            return;
        }
        self.active += 1;
        self.safe_entries += u64::from(d.out.entered_safe);
        let n = match d.out.verdict {
            Verdict::Applied => &mut self.applied,
            Verdict::Missing => &mut self.missing,
            Verdict::WrongSeq => &mut self.wrong_seq,
            Verdict::Late => &mut self.late,
            Verdict::NotFinite => &mut self.not_finite,
            Verdict::UnknownMode => &mut self.unknown_mode,
            Verdict::OutOfRange => &mut self.out_of_range,
            Verdict::Frozen => &mut self.frozen,
            Verdict::Disagree => &mut self.disagree,
            Verdict::OutsideEnvelope => &mut self.outside_envelope,
            // Counted above (bad sensors) or impossible while armed.
            Verdict::BadSensors | Verdict::NotArmed => return,
        };
        *n += 1;
    }

    /// Armed cycles without a fresh command by the deadline (missing, for another frame, late).
    pub fn deadline_misses(&self) -> u64 {
        self.missing + self.wrong_seq + self.late
    }

    /// Armed cycles whose command was refused for its content (a disagreement of the channels
    /// included: one channel's content is wrong).
    pub fn invalid(&self) -> u64 {
        self.not_finite
            + self.unknown_mode
            + self.out_of_range
            + self.frozen
            + self.disagree
            + self.outside_envelope
    }
}

/// The per-cycle decision: sensor check, frozen-command detector and gate (with the safe law
/// and the joint-state guard), configured from rt-config. Pure and allocation-free.
#[derive(Debug, Clone)]
pub struct ControlCycle {
    sensors: SensorCheck,
    frozen: FrozenDetector,
    envelope: Option<EnvelopeMonitor>,
    gate: Gate,
    period_s: f32,
    counts: CycleCounts,
}

impl ControlCycle {
    /// The cycle of `cfg` (`[limits]`, `[safe_law]`, `[sensor_check]`, `[frozen]`, `[phase]`,
    /// `[user]`, `[envelope]`, `[system] period_ms`).
    pub fn from_config(cfg: &RtConfig) -> Self {
        ControlCycle {
            sensors: sensor_check_from_config(cfg),
            frozen: frozen_detector_from_config(cfg),
            envelope: envelope_from_config(cfg),
            gate: gate_from_config(cfg),
            period_s: cfg.period_ns() as f32 * 1e-9,
            counts: CycleCounts::default(),
        }
    }

    /// One cycle on `backend` with `frame` as the frame buffer: sense, fault hooks, sensor
    /// check, stamp (seq = cycles run so far), exchange with the policy through `io`, frozen
    /// detector, gate, account, actuate for one period.
    pub fn step<B: Backend + ?Sized, X: CycleIo + ?Sized>(
        &mut self,
        backend: &mut B,
        frame: &mut SensorFrame,
        io: &mut X,
    ) -> Decision {
        backend.sense(frame);
        let frame_fault_mark = io.tamper(frame);
        let judged = self.sensors.judge(frame);
        let sensors_ok = judged.is_ok();
        let joints_ok = judged.map_or_else(|f| f.joints_trusted(), |_| true);
        // A moved load-cell zero: the policy's frame stays as read (and refused), the gate's
        // safe law gets the load corrected by the measured offset, so it knows stance from swing.
        let offset = self
            .sensors
            .load_offset_n()
            .filter(|_| !sensors_ok && joints_ok);
        let seq = self.counts.cycles;
        let sent_ns = io.stamp_ns(seq);
        backend.stamp(frame, seq, sent_ns);
        let answer = io.exchange(frame);
        // Asked every cycle (not only when armed): the backend must see the supervisor leave ACTIVE.
        let blocked = backend.policy_blocked(answer.supervisor);
        let armed = answer.armed && !blocked;
        let cmd = answer.cmd;
        let checks = Checks {
            on_time: answer.on_time,
            armed,
            frozen: self.frozen.update(frame, cmd.as_ref()),
            disagree: answer.disagree,
            // Judged on trusted frames only: a bad frame's state says nothing of the command.
            outside_envelope: sensors_ok
                && self
                    .envelope
                    .as_mut()
                    .is_some_and(|e| e.update(frame, cmd.as_ref())),
            sensors_ok,
            joints_ok,
        };
        let out = match offset {
            Some(o) => {
                let mut corrected = *frame;
                corrected.axial_load_n -= o;
                self.gate.decide_checked(&corrected, cmd.as_ref(), checks)
            }
            None => self.gate.decide_checked(frame, cmd.as_ref(), checks),
        };
        let d = Decision {
            seq: frame.seq,
            sent_ns,
            cmd,
            out,
            sensors_ok,
            armed,
            frame_fault_mark,
        };
        self.counts.record(&d);
        backend.actuate(&out.knee, &out.ankle, self.period_s);
        d
    }

    /// What the cycle did so far.
    pub fn counts(&self) -> &CycleCounts {
        &self.counts
    }
}

/// The output-envelope check of `[envelope]` and its table, for `[user]`'s mass (`None` when
/// the config has no `[envelope]`).
pub fn envelope_from_config(cfg: &RtConfig) -> Option<EnvelopeMonitor> {
    let (e, t) = (cfg.envelope.as_ref()?, cfg.envelope_table.clone()?);
    Some(EnvelopeMonitor::new(
        t,
        cfg.user.body_mass_kg as f32,
        e.tol_nm_per_kg as f32,
        e.cycles,
    ))
}

/// The knee's and the ankle's `[limits]` of `cfg`, as the gate applies them.
pub fn joint_limits(cfg: &RtConfig) -> [JointLimits; 2] {
    [limits(&cfg.limits.knee), limits(&cfg.limits.ankle)]
}

fn limits(l: &JointLimitsCfg) -> JointLimits {
    JointLimits {
        torque_nm: l.torque_nm as f32,
        velocity_rad_s: l.velocity_rad_s as f32,
        angle_min_rad: l.angle_min_rad as f32,
        angle_max_rad: l.angle_max_rad as f32,
        kp_max: l.kp_max as f32,
        kd_max: l.kd_max as f32,
    }
}

/// Body weight of `[user]`, N (in f32, as the thresholds are compared).
fn body_weight_n(cfg: &RtConfig) -> f32 {
    (cfg.user.body_mass_kg * G) as f32
}

/// The frozen-command detector of `[frozen]`, with the load thresholds of `[phase]`.
pub fn frozen_detector_from_config(cfg: &RtConfig) -> FrozenDetector {
    let bw = body_weight_n(cfg);
    FrozenDetector::new(
        cfg.frozen.cycles,
        cfg.frozen.landing_cycles,
        cfg.phase.stance_entry_frac_bw as f32 * bw,
        cfg.phase.swing_entry_frac_bw as f32 * bw,
    )
}

/// The sensor plausibility check of `[sensor_check]`: the joint ranges of `[limits]` widened by
/// its margin, and its velocity and load-cell bounds (load bounds in body weights), and the
/// load cell's zero ([`load_zero_limits`]).
pub fn sensor_check_from_config(cfg: &RtConfig) -> SensorCheck {
    let bw = body_weight_n(cfg);
    let s = &cfg.sensor_check;
    let m = s.angle_margin_rad as f32;
    let r = |l: &JointLimitsCfg| (l.angle_min_rad as f32 - m, l.angle_max_rad as f32 + m);
    SensorCheck::new(SensorLimits {
        angle_rad: [r(&cfg.limits.knee), r(&cfg.limits.ankle)],
        velocity_rad_s: s.velocity_rad_s as f32,
        velocity_step_rad_s: s.velocity_step_rad_s as f32,
        axial_load_n: (
            s.axial_load_min_bw as f32 * bw,
            s.axial_load_max_bw as f32 * bw,
        ),
        axial_load_step_n: s.axial_load_step_bw as f32 * bw,
        stuck_cycles: s.stuck_cycles,
        load_zero: load_zero_limits(cfg),
    })
}

/// The live and standby channels' agreement of `[system]` (`None` when
/// `standby_agreement_tol_nm` is 0).
pub fn agreement_limits(cfg: &RtConfig) -> Option<AgreementLimits> {
    let s = &cfg.system;
    (s.standby_agreement_tol_nm > 0.0).then_some(AgreementLimits {
        tol_nm: s.standby_agreement_tol_nm as f32,
        resync_cycles: s.standby_resync_cycles,
    })
}

/// The load-cell zero check of `[sensor_check]` (`None` when `load_zero_tol_bw` is 0): unloaded
/// below `[phase]`'s swing initiation until the load passes it by the hysteresis band.
pub fn load_zero_limits(cfg: &RtConfig) -> Option<LoadZeroLimits> {
    let s = &cfg.sensor_check;
    let bw = body_weight_n(cfg);
    let th = cfg.phase.thresholds();
    (s.load_zero_tol_bw > 0.0).then(|| LoadZeroLimits {
        unloaded_below_n: th.swing_entry_frac_bw * bw,
        loaded_above_n: (th.swing_entry_frac_bw + th.band()) * bw,
        tol_n: s.load_zero_tol_bw as f32 * bw,
        phases: s.load_zero_phases,
    })
}

/// The gate of `[limits]` and `[safe_law]` (gains per kg of `[user]`, the hold on a miss).
pub fn gate_from_config(cfg: &RtConfig) -> Gate {
    let m = cfg.user.body_mass_kg as f32;
    let s = &cfg.safe_law;
    let safe = SafeLaw {
        knee_flexion_damping: s.knee_flexion_damping_per_kg as f32 * m,
        knee_extension_damping: s.knee_extension_damping_per_kg as f32 * m,
        ankle_stiffness: s.ankle_stiffness_per_kg as f32 * m,
        ankle_damping: s.ankle_damping_per_kg as f32 * m,
        knee_stance_stiffness: s.knee_stance_stiffness_per_kg as f32 * m,
        knee_swing_stiffness: s.knee_swing_stiffness_per_kg as f32 * m,
        knee_swing_flexion_damping: s
            .knee_swing_flexion_damping_per_kg
            .unwrap_or(s.knee_flexion_damping_per_kg) as f32
            * m,
        ankle_swing_angle: s.ankle_swing_angle_rad as f32,
        stance_load_n: (cfg.phase.stance_entry_frac_bw * cfg.user.body_mass_kg * G) as f32,
    };
    Gate::new(
        limits(&cfg.limits.knee),
        limits(&cfg.limits.ankle),
        safe,
        s.ramp_cycles,
    )
    .with_hold(s.hold_on_miss_cycles, cfg.period_ns() as f32 * 1e-9)
}
