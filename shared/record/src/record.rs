//! How each bus message is written to MCAP: JSON with a JSON Schema per channel.
//!
//! Why JSON + JSON Schema rather than protobuf: every MCAP consumer the team uses (Foxglove, the
//! `mcap` CLI, the `mcap` Python package, pandas via `json`) decodes it without generated code or a
//! descriptor set, every numeric field is plottable by name in Foxglove, and the schema is derived
//! from the same Rust structs that encode and decode (schemars), so it cannot drift. The cost is
//! size (~3 KB per cycle before compression), which zstd chunk compression takes back.
//!
//! Floats are written as the exact `f64` value of the `f32` on the bus (e.g. `0.10000000149011612`
//! for `0.1f32`): less pretty, but every reader gets back the very bits that were published, which
//! deterministic replay needs. The bus types' reserved fields are zero by contract and not written.
//! JSON has no NaN or infinity (serde_json writes `null`, which no reader can turn back into the
//! value), so non-finite floats are written as the strings `"NaN"`, `"Infinity"` and
//! `"-Infinity"` ([`Num`]); a NaN's payload bits are not kept (every NaN reads back as the
//! canonical quiet NaN). A fault-injected NaN is thereby recorded as what it was.

use osl_msgs::{
    ActuatorCommand, CHANNEL_NAMES, CycleTrace, Estimate, FaultCommand, JointCommand, JudgeCard,
    ModeJudge, N_CHANNELS, OperatorMode, SWING_HORIZON, SensorFrame, ServiceStatus, SimTruth,
    SupervisorState, topics,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// A logged float: a JSON number when finite, else `"NaN"`, `"Infinity"` or `"-Infinity"`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Num(pub f64);

impl From<f32> for Num {
    fn from(v: f32) -> Self {
        Num(f64::from(v))
    }
}

impl Num {
    /// The bus value (every logged float is an `f32` on the bus).
    pub fn f32(self) -> f32 {
        self.0 as f32
    }
}

/// The spellings of the non-finite values (those of JavaScript and Python's `json` module).
const NAN: &str = "NaN";
const INF: &str = "Infinity";
const NEG_INF: &str = "-Infinity";

impl Serialize for Num {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let v = self.0;
        if v.is_finite() {
            s.serialize_f64(v)
        } else if v.is_nan() {
            s.serialize_str(NAN)
        } else if v > 0.0 {
            s.serialize_str(INF)
        } else {
            s.serialize_str(NEG_INF)
        }
    }
}

impl<'de> Deserialize<'de> for Num {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = Num;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                write!(f, "a number or one of \"{NAN}\", \"{INF}\", \"{NEG_INF}\"")
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<Num, E> {
                Ok(Num(v))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<Num, E> {
                Ok(Num(v as f64))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Num, E> {
                Ok(Num(v as f64))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Num, E> {
                match v {
                    NAN => Ok(Num(f64::NAN)),
                    INF => Ok(Num(f64::INFINITY)),
                    NEG_INF => Ok(Num(f64::NEG_INFINITY)),
                    _ => Err(E::invalid_value(serde::de::Unexpected::Str(v), &self)),
                }
            }
        }
        d.deserialize_any(V)
    }
}

impl JsonSchema for Num {
    fn inline_schema() -> bool {
        true
    }

    fn schema_name() -> std::borrow::Cow<'static, str> {
        "Num".into()
    }

    fn json_schema(_: &mut schemars::SchemaGenerator) -> schemars::Schema {
        schemars::json_schema!({
            "anyOf": [
                { "type": "number", "format": "double" },
                { "type": "string", "enum": [NAN, INF, NEG_INF] }
            ]
        })
    }
}

/// Message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "json";
/// Schema encoding of every channel.
pub const SCHEMA_ENCODING: &str = "jsonschema";

macro_rules! named_channels {
    ($($name:ident),* $(,)?) => {
        /// The 28 model channels by name (see `osl_msgs::ch`), SI units.
        #[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
        #[serde(deny_unknown_fields)]
        pub struct Channels {
            $(#[allow(missing_docs)] pub $name: Num,)*
        }

        impl Channels {
            fn from_array(a: &[f32; N_CHANNELS]) -> Self {
                let mut it = a.iter();
                Channels { $($name: Num::from(*it.next().expect("28 channels")),)* }
            }

            fn to_array(self) -> [f32; N_CHANNELS] {
                [$(self.$name.f32(),)*]
            }

            /// Field names in wire order (checked against `osl_msgs::CHANNEL_NAMES` by a test).
            pub const NAMES: [&'static str; N_CHANNELS] = [$(stringify!($name),)*];
        }
    };
}

named_channels!(
    knee_pos,
    knee_vel,
    ankle_pos,
    ankle_vel,
    shank_acc_x,
    shank_acc_y,
    shank_acc_z,
    shank_gyro_x,
    shank_gyro_y,
    shank_gyro_z,
    thigh_acc_x,
    thigh_acc_y,
    thigh_acc_z,
    thigh_gyro_x,
    thigh_gyro_y,
    thigh_gyro_z,
    foot_acc_x,
    foot_acc_y,
    foot_acc_z,
    foot_gyro_x,
    foot_gyro_y,
    foot_gyro_z,
    lc_fx,
    lc_fy,
    lc_fz,
    lc_mx,
    lc_my,
    lc_mz,
);

const _: () = assert!(CHANNEL_NAMES.len() == N_CHANNELS);

/// `osl_msgs::SimTruth` as logged.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TruthRec {
    /// Mode wire value (`osl_msgs::Mode`).
    pub mode: u8,
    /// 1 in stance.
    pub stance: u8,
    /// Simulated subject index.
    pub subject: u8,
    /// Gait phase in [0, 1).
    pub gait_phase: Num,
    /// Walking speed, m/s.
    pub speed_mps: Num,
    /// Ramp grade (deg) or stair height (m).
    pub terrain: Num,
    /// Falls so far.
    pub falls: u32,
    /// Strides so far.
    pub strides: u32,
}

/// `osl_msgs::SensorFrame` as logged.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FrameRec {
    /// Cycle number.
    pub seq: u64,
    /// Publication time, CLOCK_MONOTONIC ns.
    pub t_mono_ns: u64,
    /// Model channels.
    pub channels: Channels,
    /// Thigh tilt, rad.
    pub thigh_tilt_rad: Num,
    /// Raw axial load, N.
    pub axial_load_n: Num,
    /// Device validity bits (`osl_msgs::valid`).
    pub valid: u32,
    /// Simulator truth (zero on hardware).
    pub truth: TruthRec,
}

impl From<&SensorFrame> for FrameRec {
    fn from(f: &SensorFrame) -> Self {
        let t = &f.truth;
        FrameRec {
            seq: f.seq,
            t_mono_ns: f.t_mono_ns,
            channels: Channels::from_array(&f.channels),
            thigh_tilt_rad: Num::from(f.thigh_tilt_rad),
            axial_load_n: Num::from(f.axial_load_n),
            valid: f.valid,
            truth: TruthRec {
                mode: t.mode,
                stance: t.stance,
                subject: t.subject,
                gait_phase: Num::from(t.gait_phase),
                speed_mps: Num::from(t.speed_mps),
                terrain: Num::from(t.terrain),
                falls: t.falls,
                strides: t.strides,
            },
        }
    }
}

impl From<&FrameRec> for SensorFrame {
    fn from(r: &FrameRec) -> Self {
        let t = &r.truth;
        SensorFrame {
            seq: r.seq,
            t_mono_ns: r.t_mono_ns,
            channels: r.channels.to_array(),
            thigh_tilt_rad: r.thigh_tilt_rad.f32(),
            axial_load_n: r.axial_load_n.f32(),
            valid: r.valid,
            _reserved: 0,
            truth: SimTruth {
                mode: t.mode,
                stance: t.stance,
                subject: t.subject,
                _reserved: 0,
                gait_phase: t.gait_phase.f32(),
                speed_mps: t.speed_mps.f32(),
                terrain: t.terrain.f32(),
                falls: t.falls,
                strides: t.strides,
            },
        }
    }
}

/// `osl_msgs::JointCommand` as logged.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct JointRec {
    /// 0 torque, 1 impedance.
    pub mode: u8,
    /// Feed-forward torque, Nm.
    pub tau_ff_nm: Num,
    /// Position set-point, rad.
    pub pos_rad: Num,
    /// Velocity set-point, rad/s.
    pub vel_rad_s: Num,
    /// Stiffness, Nm/rad.
    pub kp: Num,
    /// Damping, Nm s/rad.
    pub kd: Num,
}

impl From<&JointCommand> for JointRec {
    fn from(j: &JointCommand) -> Self {
        JointRec {
            mode: j.mode,
            tau_ff_nm: Num::from(j.tau_ff_nm),
            pos_rad: Num::from(j.pos_rad),
            vel_rad_s: Num::from(j.vel_rad_s),
            kp: Num::from(j.kp),
            kd: Num::from(j.kd),
        }
    }
}

impl From<&JointRec> for JointCommand {
    fn from(r: &JointRec) -> Self {
        JointCommand {
            mode: r.mode,
            _reserved: [0; 3],
            tau_ff_nm: r.tau_ff_nm.f32(),
            pos_rad: r.pos_rad.f32(),
            vel_rad_s: r.vel_rad_s.f32(),
            kp: r.kp.f32(),
            kd: r.kd.f32(),
        }
    }
}

/// `osl_msgs::ActuatorCommand` as logged.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CommandRec {
    /// Seq of the frame answered.
    pub seq: u64,
    /// Publication time, CLOCK_MONOTONIC ns.
    pub t_mono_ns: u64,
    /// Knee command.
    pub knee: JointRec,
    /// Ankle command.
    pub ankle: JointRec,
    /// `osl_msgs::CommandSource` wire value.
    pub source: u8,
    /// `osl_msgs::Phase` wire value.
    pub phase: u8,
    /// Policy compute time, ns.
    pub compute_ns: u32,
    /// Non-zero when an inference fault hook altered this command (evaluation only); absent in
    /// older recordings.
    #[serde(default)]
    pub fault_mark: u8,
}

impl From<&ActuatorCommand> for CommandRec {
    fn from(c: &ActuatorCommand) -> Self {
        CommandRec {
            seq: c.seq,
            t_mono_ns: c.t_mono_ns,
            knee: (&c.knee).into(),
            ankle: (&c.ankle).into(),
            source: c.source,
            phase: c.phase,
            compute_ns: c.compute_ns,
            fault_mark: c.fault_mark,
        }
    }
}

impl From<&CommandRec> for ActuatorCommand {
    fn from(r: &CommandRec) -> Self {
        ActuatorCommand {
            seq: r.seq,
            t_mono_ns: r.t_mono_ns,
            knee: (&r.knee).into(),
            ankle: (&r.ankle).into(),
            source: r.source,
            phase: r.phase,
            fault_mark: r.fault_mark,
            _reserved: [0; 1],
            compute_ns: r.compute_ns,
        }
    }
}

/// `osl_msgs::Estimate` as logged.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct EstimateRec {
    /// Seq of the frame it was computed from.
    pub seq: u64,
    /// `CommandSource` wire value.
    pub source: u8,
    /// `Phase` wire value.
    pub phase: u8,
    /// `Mode` wire value.
    pub mode: u8,
    /// Policy sub-state.
    pub substate: u8,
    /// Stance model output (knee, ankle), Nm/kg.
    pub stance_tau_nm_per_kg: [Num; 2],
    /// Swing model output, 30 × (knee, ankle), rad.
    pub swing_horizon_rad: Vec<[Num; 2]>,
    /// Commanded torque at the frame's joint state (knee, ankle), Nm.
    pub tau_cmd_nm: [Num; 2],
}

impl From<&Estimate> for EstimateRec {
    fn from(e: &Estimate) -> Self {
        let p2 = |a: &[f32; 2]| [Num::from(a[0]), Num::from(a[1])];
        EstimateRec {
            seq: e.seq,
            source: e.source,
            phase: e.phase,
            mode: e.mode,
            substate: e.substate,
            stance_tau_nm_per_kg: p2(&e.stance_tau_nm_per_kg),
            swing_horizon_rad: e.swing_horizon_rad.iter().map(p2).collect(),
            tau_cmd_nm: p2(&e.tau_cmd_nm),
        }
    }
}

impl EstimateRec {
    /// Back to the bus type; `None` when the horizon does not have 30 entries.
    pub fn to_msg(&self) -> Option<Estimate> {
        if self.swing_horizon_rad.len() != SWING_HORIZON {
            return None;
        }
        let f2 = |a: &[Num; 2]| [a[0].f32(), a[1].f32()];
        let mut h = [[0.0f32; 2]; SWING_HORIZON];
        for (d, s) in h.iter_mut().zip(&self.swing_horizon_rad) {
            *d = f2(s);
        }
        Some(Estimate {
            seq: self.seq,
            source: self.source,
            phase: self.phase,
            mode: self.mode,
            substate: self.substate,
            stance_tau_nm_per_kg: f2(&self.stance_tau_nm_per_kg),
            swing_horizon_rad: h,
            tau_cmd_nm: f2(&self.tau_cmd_nm),
        })
    }
}

/// `osl_msgs::ServiceStatus` as logged.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct StatusRec {
    /// Publication time, CLOCK_MONOTONIC ns.
    pub t_mono_ns: u64,
    /// Progress counter.
    pub heartbeat: u64,
    /// Cycles since start.
    pub cycles: u64,
    /// Deadline misses since start.
    pub deadline_misses: u64,
    /// Last frame seq handled.
    pub last_seq: u64,
    /// Process id.
    pub pid: u32,
    /// Cycle compute time p50 over the last window, µs.
    pub cycle_p50_us: Num,
    /// p99, µs.
    pub cycle_p99_us: Num,
    /// Maximum, µs.
    pub cycle_max_us: Num,
    /// `ServiceKind` wire value.
    pub kind: u8,
    /// `RunState` wire value.
    pub state: u8,
    /// hwio's hardware fault bits (`osl_msgs::hw_fault`); absent in older recordings.
    #[serde(default)]
    pub hw_fault: u8,
    /// infer: 1 once its models' history is full; absent in older recordings.
    #[serde(default)]
    pub warm: u8,
}

impl From<&ServiceStatus> for StatusRec {
    fn from(s: &ServiceStatus) -> Self {
        StatusRec {
            t_mono_ns: s.t_mono_ns,
            heartbeat: s.heartbeat,
            cycles: s.cycles,
            deadline_misses: s.deadline_misses,
            last_seq: s.last_seq,
            pid: s.pid,
            cycle_p50_us: Num::from(s.cycle_p50_us),
            cycle_p99_us: Num::from(s.cycle_p99_us),
            cycle_max_us: Num::from(s.cycle_max_us),
            kind: s.kind,
            state: s.state,
            hw_fault: s.hw_fault,
            warm: s.warm,
        }
    }
}

/// `osl_msgs::SupervisorState` as logged.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SupervisorRec {
    /// Publication number.
    pub seq: u64,
    /// Publication time, CLOCK_MONOTONIC ns.
    pub t_mono_ns: u64,
    /// Restarts so far.
    pub restarts: u32,
    /// SAFE entries so far.
    pub safe_entries: u32,
    /// `SystemState` wire value.
    pub state: u8,
    /// `CommandSource` of the configured policy.
    pub policy: u8,
    /// `osl_msgs::StateReason` wire value of the last transition; absent in older recordings.
    #[serde(default)]
    pub reason: u8,
    /// Inference channel hwio applies (0 or 1); absent in older recordings.
    #[serde(default)]
    pub live_channel: u8,
    /// 1 when the other channel's infer may stand in; absent in older recordings.
    #[serde(default)]
    pub standby_ok: u8,
}

impl From<&SupervisorState> for SupervisorRec {
    fn from(s: &SupervisorState) -> Self {
        SupervisorRec {
            seq: s.seq,
            t_mono_ns: s.t_mono_ns,
            restarts: s.restarts,
            safe_entries: s.safe_entries,
            state: s.state,
            policy: s.policy,
            reason: s.reason,
            live_channel: s.live_channel,
            standby_ok: s.standby_ok,
        }
    }
}

/// `osl_msgs::CycleTrace` as logged: what hwio applied in one cycle and why.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TraceRec {
    /// Seq of the cycle's frame.
    pub seq: u64,
    /// When the frame was published, CLOCK_MONOTONIC ns.
    pub frame_t_mono_ns: u64,
    /// When the commands went to the actuators, CLOCK_MONOTONIC ns.
    pub t_mono_ns: u64,
    /// Seq of the newest command seen this cycle; 18446744073709551615 (`u64::MAX`) if none.
    /// Kept as the wire value rather than `null` so a replay gets back the published bits.
    pub cmd_seq: u64,
    /// Torque the applied commands produce at the frame's joint state (knee, ankle), Nm.
    pub tau_nm: [Num; 2],
    /// Axial load of the frame, N.
    pub axial_load_n: Num,
    /// Knee velocity of the frame, rad/s.
    pub knee_vel_rad_s: Num,
    /// Ankle velocity of the frame, rad/s (absent in logs written before it existed: 0).
    #[serde(default)]
    pub ankle_vel_rad_s: Num,
    /// Gate verdict (`osl_msgs::verdict`).
    pub verdict: u8,
    /// `CommandSource` wire value of what was applied.
    pub source: u8,
    /// 1 when the supervisor allowed policy commands.
    pub armed: u8,
    /// 1 on the cycle the gate switched to the safe law.
    pub entered_safe: u8,
    /// The command seen carried a fault-injection mark.
    pub cmd_fault_mark: u8,
    /// Simulator truth: 1 with the foot on the ground (0 on hardware).
    pub truth_stance: u8,
    /// 1 when a fault-injection hook corrupted this cycle's frame.
    pub frame_fault_mark: u8,
    /// Joints whose command the joint-state guard replaced (1 knee, 2 ankle).
    #[serde(default)]
    pub joint_limited: u8,
    /// Inference channel of the command judged (0 or 1); absent in older recordings.
    #[serde(default)]
    pub cmd_channel: u8,
    /// 1 when the hot standby's command stood in for the live channel's; absent in older
    /// recordings.
    #[serde(default)]
    pub standby_used: u8,
}

impl From<&CycleTrace> for TraceRec {
    fn from(t: &CycleTrace) -> Self {
        TraceRec {
            seq: t.seq,
            frame_t_mono_ns: t.frame_t_mono_ns,
            t_mono_ns: t.t_mono_ns,
            cmd_seq: t.cmd_seq,
            tau_nm: [Num::from(t.tau_nm[0]), Num::from(t.tau_nm[1])],
            axial_load_n: Num::from(t.axial_load_n),
            knee_vel_rad_s: Num::from(t.knee_vel_rad_s),
            ankle_vel_rad_s: Num::from(t.ankle_vel_rad_s),
            verdict: t.verdict,
            source: t.source,
            armed: t.armed,
            entered_safe: t.entered_safe,
            cmd_fault_mark: t.cmd_fault_mark,
            truth_stance: t.truth_stance,
            frame_fault_mark: t.frame_fault_mark,
            joint_limited: t.joint_limited,
            cmd_channel: t.cmd_channel,
            standby_used: t.standby_used,
        }
    }
}

impl From<&TraceRec> for CycleTrace {
    fn from(r: &TraceRec) -> Self {
        CycleTrace {
            seq: r.seq,
            frame_t_mono_ns: r.frame_t_mono_ns,
            t_mono_ns: r.t_mono_ns,
            cmd_seq: r.cmd_seq,
            tau_nm: [r.tau_nm[0].f32(), r.tau_nm[1].f32()],
            axial_load_n: r.axial_load_n.f32(),
            knee_vel_rad_s: r.knee_vel_rad_s.f32(),
            ankle_vel_rad_s: r.ankle_vel_rad_s.f32(),
            verdict: r.verdict,
            source: r.source,
            armed: r.armed,
            entered_safe: r.entered_safe,
            cmd_fault_mark: r.cmd_fault_mark,
            truth_stance: r.truth_stance,
            frame_fault_mark: r.frame_fault_mark,
            joint_limited: r.joint_limited,
            cmd_channel: r.cmd_channel,
            standby_used: r.standby_used,
        }
    }
}

/// `osl_msgs::FaultCommand` as logged: a fault-injection request.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FaultRec {
    /// The injector's request number (each `osl-fault` process counts from 1).
    pub seq: u64,
    /// When it was sent, CLOCK_MONOTONIC ns; the fault lasts from here.
    pub t_mono_ns: u64,
    /// How long the fault lasts, ms.
    pub duration_ms: u32,
    /// Fault parameter (0: the hook's default).
    pub param: Num,
    /// `ServiceKind` wire value of the target.
    pub target: u8,
    /// `FaultKind` wire value.
    pub fault: u8,
    /// Inference channel: 0 every one, `k + 1` channel `k` only (absent in older recordings).
    #[serde(default)]
    pub channel: u8,
}

impl From<&FaultCommand> for FaultRec {
    fn from(f: &FaultCommand) -> Self {
        FaultRec {
            seq: f.seq,
            t_mono_ns: f.t_mono_ns,
            duration_ms: f.duration_ms,
            param: Num::from(f.param),
            target: f.target,
            fault: f.fault,
            channel: f.channel,
        }
    }
}

impl From<&FaultRec> for FaultCommand {
    fn from(r: &FaultRec) -> Self {
        FaultCommand {
            seq: r.seq,
            t_mono_ns: r.t_mono_ns,
            duration_ms: r.duration_ms,
            param: r.param.f32(),
            target: r.target,
            fault: r.fault,
            channel: r.channel,
            _reserved: [0; 5],
        }
    }
}

/// `osl_msgs::OperatorMode` as logged: the experimenter's mode choice.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct OperatorModeRec {
    /// The `osl-mode` process's choice number (each process counts from 1).
    pub seq: u64,
    /// When it was chosen, CLOCK_MONOTONIC ns.
    pub t_mono_ns: u64,
    /// `Mode` wire value (1 standing, 2 LW, 3 RA, 4 RD, 5 SA, 6 SD).
    pub mode: u8,
}

impl From<&OperatorMode> for OperatorModeRec {
    fn from(m: &OperatorMode) -> Self {
        OperatorModeRec {
            seq: m.seq,
            t_mono_ns: m.t_mono_ns,
            mode: m.mode,
        }
    }
}

impl From<&OperatorModeRec> for OperatorMode {
    fn from(r: &OperatorModeRec) -> Self {
        OperatorMode {
            seq: r.seq,
            t_mono_ns: r.t_mono_ns,
            mode: r.mode,
            _reserved: [0; 7],
        }
    }
}

/// One mode of `osl_msgs::JudgeCard` as logged.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ModeJudgeRec {
    /// Strides scored (steady and transition).
    pub strides: u32,
    /// Steady strides.
    pub steady: u32,
    /// Steady strides walking well.
    pub steady_walks_well: u32,
    /// Stance buckles.
    pub buckles: u32,
    /// Trips.
    pub trips: u32,
    /// Missed steps.
    pub missed_steps: u32,
    /// Index in `osl_msgs::JUDGE_FIGURE_NAMES` of the most failed figure, plus one (0: none).
    pub top_failure: u8,
    /// 1 when the mode passes the scorecard.
    pub passes: u8,
}

/// `osl_msgs::JudgeCard` as logged: the simulator's gait scorecard so far.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct JudgeRec {
    /// When hwio published it, CLOCK_MONOTONIC ns.
    pub t_mono_ns: u64,
    /// Simulated time, s.
    pub sim_time_s: f64,
    /// Per walking mode (LW, RA, RD, SA, SD).
    pub modes: [ModeJudgeRec; 5],
}

impl From<&JudgeCard> for JudgeRec {
    fn from(j: &JudgeCard) -> Self {
        JudgeRec {
            t_mono_ns: j.t_mono_ns,
            sim_time_s: j.sim_time_s,
            modes: j.modes.map(|m| ModeJudgeRec {
                strides: m.strides,
                steady: m.steady,
                steady_walks_well: m.steady_walks_well,
                buckles: m.buckles,
                trips: m.trips,
                missed_steps: m.missed_steps,
                top_failure: m.top_failure,
                passes: m.passes,
            }),
        }
    }
}

impl From<&JudgeRec> for JudgeCard {
    fn from(r: &JudgeRec) -> Self {
        JudgeCard {
            t_mono_ns: r.t_mono_ns,
            sim_time_s: r.sim_time_s,
            modes: r.modes.map(|m| ModeJudge {
                strides: m.strides,
                steady: m.steady,
                steady_walks_well: m.steady_walks_well,
                buckles: m.buckles,
                trips: m.trips,
                missed_steps: m.missed_steps,
                top_failure: m.top_failure,
                passes: m.passes,
                _reserved: [0; 2],
            }),
        }
    }
}

/// One message as it leaves the bus: a plain copy, so the receiving thread only moves bytes.
#[derive(Debug, Clone, Copy)]
pub enum BusMsg {
    /// Sensor frame.
    Frame(SensorFrame),
    /// Actuator command.
    Command(ActuatorCommand),
    /// Actuator command of the second inference channel (the hot standby's).
    CommandB(ActuatorCommand),
    /// Policy estimate.
    Estimate(Estimate),
    /// Service status.
    Status(ServiceStatus),
    /// Supervisor state.
    Supervisor(SupervisorState),
    /// hwio's per-cycle trace.
    Trace(CycleTrace),
    /// Fault-injection request.
    Fault(FaultCommand),
    /// The simulator's gait scorecard.
    Judge(JudgeCard),
    /// The experimenter's mode choice.
    Operator(OperatorMode),
}

/// Every logged channel: topic, schema name and the JSON Schema text.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Channel {
    /// `osl/sensor/frame`.
    Frame = 0,
    /// `osl/ctrl/command`.
    Command = 1,
    /// `osl/ctrl/estimate`.
    Estimate = 2,
    /// `osl/service/status`.
    Status = 3,
    /// `osl/supervisor/state`.
    Supervisor = 4,
    /// `osl/hwio/trace`.
    Trace = 5,
    /// `osl/fault/inject`.
    Fault = 6,
    /// `osl/ctrl/command/b`.
    CommandB = 7,
    /// `osl/sim/judge`.
    Judge = 8,
    /// `osl/operator/mode`.
    Operator = 9,
}

impl Channel {
    /// All channels, in id order.
    pub const ALL: [Channel; 10] = [
        Channel::Frame,
        Channel::Command,
        Channel::Estimate,
        Channel::Status,
        Channel::Supervisor,
        Channel::Trace,
        Channel::Fault,
        Channel::CommandB,
        Channel::Judge,
        Channel::Operator,
    ];

    /// The topic (MCAP channel topic = iceoryx2 service name).
    pub fn topic(self) -> &'static str {
        match self {
            Channel::Frame => topics::SENSOR_FRAME,
            Channel::Command => topics::COMMAND,
            Channel::CommandB => topics::COMMAND_B,
            Channel::Estimate => topics::ESTIMATE,
            Channel::Status => topics::STATUS,
            Channel::Supervisor => topics::SUPERVISOR_STATE,
            Channel::Trace => topics::CYCLE_TRACE,
            Channel::Fault => topics::FAULT,
            Channel::Judge => topics::JUDGE,
            Channel::Operator => topics::OPERATOR_MODE,
        }
    }

    /// The channel of `topic`, if it is one we log.
    pub fn of_topic(topic: &str) -> Option<Channel> {
        Channel::ALL.into_iter().find(|c| c.topic() == topic)
    }

    /// Schema name (the bus type name with its layout version).
    pub fn schema_name(self) -> &'static str {
        match self {
            Channel::Frame => "osl.SensorFrame.v1",
            Channel::Command | Channel::CommandB => "osl.ActuatorCommand.v1",
            Channel::Estimate => "osl.Estimate.v1",
            Channel::Status => "osl.ServiceStatus.v2",
            Channel::Supervisor => "osl.SupervisorState.v2",
            Channel::Trace => "osl.CycleTrace.v3",
            Channel::Fault => "osl.FaultCommand.v1",
            Channel::Judge => "osl.JudgeCard.v1",
            Channel::Operator => "osl.OperatorMode.v1",
        }
    }

    /// The JSON Schema of this channel's messages.
    pub fn schema(self) -> String {
        let s = match self {
            Channel::Frame => schemars::schema_for!(FrameRec),
            Channel::Command | Channel::CommandB => schemars::schema_for!(CommandRec),
            Channel::Estimate => schemars::schema_for!(EstimateRec),
            Channel::Status => schemars::schema_for!(StatusRec),
            Channel::Supervisor => schemars::schema_for!(SupervisorRec),
            Channel::Trace => schemars::schema_for!(TraceRec),
            Channel::Fault => schemars::schema_for!(FaultRec),
            Channel::Judge => schemars::schema_for!(JudgeRec),
            Channel::Operator => schemars::schema_for!(OperatorModeRec),
        };
        serde_json::to_string(&s).expect("a schema serializes")
    }
}

impl BusMsg {
    /// Its channel.
    pub fn channel(&self) -> Channel {
        match self {
            BusMsg::Frame(_) => Channel::Frame,
            BusMsg::Command(_) => Channel::Command,
            BusMsg::CommandB(_) => Channel::CommandB,
            BusMsg::Estimate(_) => Channel::Estimate,
            BusMsg::Status(_) => Channel::Status,
            BusMsg::Supervisor(_) => Channel::Supervisor,
            BusMsg::Trace(_) => Channel::Trace,
            BusMsg::Fault(_) => Channel::Fault,
            BusMsg::Judge(_) => Channel::Judge,
            BusMsg::Operator(_) => Channel::Operator,
        }
    }

    /// The sender's own CLOCK_MONOTONIC stamp (estimates have none: 0).
    pub fn t_mono_ns(&self) -> u64 {
        match self {
            BusMsg::Frame(f) => f.t_mono_ns,
            BusMsg::Command(c) | BusMsg::CommandB(c) => c.t_mono_ns,
            BusMsg::Estimate(_) => 0,
            BusMsg::Status(s) => s.t_mono_ns,
            BusMsg::Supervisor(s) => s.t_mono_ns,
            BusMsg::Trace(t) => t.t_mono_ns,
            BusMsg::Fault(f) => f.t_mono_ns,
            BusMsg::Judge(j) => j.t_mono_ns,
            BusMsg::Operator(m) => m.t_mono_ns,
        }
    }

    /// The JSON encoding written to MCAP.
    pub fn to_json(&self, out: &mut Vec<u8>) {
        out.clear();
        let r = match self {
            BusMsg::Frame(f) => serde_json::to_writer(&mut *out, &FrameRec::from(f)),
            BusMsg::Command(c) | BusMsg::CommandB(c) => {
                serde_json::to_writer(&mut *out, &CommandRec::from(c))
            }
            BusMsg::Estimate(e) => serde_json::to_writer(&mut *out, &EstimateRec::from(e)),
            BusMsg::Status(s) => serde_json::to_writer(&mut *out, &StatusRec::from(s)),
            BusMsg::Supervisor(s) => serde_json::to_writer(&mut *out, &SupervisorRec::from(s)),
            BusMsg::Trace(t) => serde_json::to_writer(&mut *out, &TraceRec::from(t)),
            BusMsg::Fault(f) => serde_json::to_writer(&mut *out, &FaultRec::from(f)),
            BusMsg::Judge(j) => serde_json::to_writer(&mut *out, &JudgeRec::from(j)),
            BusMsg::Operator(m) => serde_json::to_writer(&mut *out, &OperatorModeRec::from(m)),
        };
        // Writing plain structs of numbers into a Vec cannot fail.
        r.expect("JSON encoding of a bus message");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_names_match_the_contract() {
        assert_eq!(Channels::NAMES, CHANNEL_NAMES);
    }

    #[test]
    fn frames_and_commands_roundtrip_bit_for_bit() {
        let mut f = SensorFrame {
            seq: 41,
            t_mono_ns: 123_456_789_012,
            valid: 0x7f,
            ..Default::default()
        };
        for (i, c) in f.channels.iter_mut().enumerate() {
            // Values with long decimal expansions, subnormals and extremes.
            *c = match i % 4 {
                0 => 0.1 * i as f32,
                1 => f32::MIN_POSITIVE / 3.0,
                2 => -f32::MAX,
                _ => 1.0 / 3.0 + i as f32,
            };
        }
        f.truth.gait_phase = 0.7;
        f.truth.mode = 3;
        let mut buf = Vec::new();
        BusMsg::Frame(f).to_json(&mut buf);
        let back: FrameRec = serde_json::from_slice(&buf).expect("decode");
        let g = SensorFrame::from(&back);
        assert_eq!(g.channels.map(f32::to_bits), f.channels.map(f32::to_bits));
        assert_eq!(g, f);

        let c = ActuatorCommand {
            seq: 5,
            t_mono_ns: 9,
            knee: JointCommand::impedance(0.3, -0.1, 123.4, 2.2, 0.01),
            ankle: JointCommand::torque(-7.77),
            source: 1,
            phase: 1,
            fault_mark: 2,
            _reserved: [0; 1],
            compute_ns: 777,
        };
        BusMsg::Command(c).to_json(&mut buf);
        let back: CommandRec = serde_json::from_slice(&buf).expect("decode");
        assert_eq!(ActuatorCommand::from(&back), c);
    }

    #[test]
    fn non_finite_values_are_written_as_strings_and_read_back() {
        let mut f = SensorFrame::default();
        f.channels[0] = f32::NAN;
        f.channels[1] = f32::INFINITY;
        f.channels[2] = f32::NEG_INFINITY;
        f.axial_load_n = f32::NAN;
        let mut buf = Vec::new();
        BusMsg::Frame(f).to_json(&mut buf);
        let text = std::str::from_utf8(&buf).expect("utf-8");
        assert!(!text.contains("null"), "{text}");
        assert!(
            text.contains("\"knee_pos\":\"NaN\"")
                && text.contains("\"knee_vel\":\"Infinity\"")
                && text.contains("\"ankle_pos\":\"-Infinity\""),
            "{text}"
        );
        let g = SensorFrame::from(&serde_json::from_slice::<FrameRec>(&buf).expect("decode"));
        assert!(g.channels[0].is_nan() && g.axial_load_n.is_nan());
        assert_eq!(g.channels[1], f32::INFINITY);
        assert_eq!(g.channels[2], f32::NEG_INFINITY);
        assert_eq!(g.channels[3..], f.channels[3..]);

        let c = ActuatorCommand {
            knee: JointCommand::torque(f32::NAN),
            ankle: JointCommand::torque(f32::INFINITY),
            ..Default::default()
        };
        BusMsg::Command(c).to_json(&mut buf);
        let back =
            ActuatorCommand::from(&serde_json::from_slice::<CommandRec>(&buf).expect("decode"));
        assert!(back.knee.tau_ff_nm.is_nan());
        assert_eq!(back.ankle.tau_ff_nm, f32::INFINITY);

        // Anything else in a number's place is refused with what was expected.
        let bad = String::from_utf8(buf.clone())
            .expect("utf-8")
            .replace("\"Infinity\"", "\"inf\"");
        let e = serde_json::from_str::<CommandRec>(&bad).expect_err("refused");
        assert!(e.to_string().contains("\"Infinity\""), "{e}");
        let schema = Channel::Command.schema();
        assert!(
            schema.contains("\"NaN\"") && schema.contains("\"number\""),
            "{schema}"
        );
    }

    #[test]
    fn traces_and_fault_requests_roundtrip_bit_for_bit() {
        let t = CycleTrace {
            seq: 1234,
            frame_t_mono_ns: 55_000_000_001,
            t_mono_ns: 55_000_400_002,
            // No command seen: the wire value must survive JSON, not become a float or null.
            cmd_seq: u64::MAX,
            tau_nm: [0.1, -f32::MAX],
            axial_load_n: 1.0 / 3.0,
            knee_vel_rad_s: f32::MIN_POSITIVE / 7.0,
            ankle_vel_rad_s: -2.5e-3,
            verdict: osl_msgs::verdict::BAD_SENSORS,
            source: 2,
            armed: 1,
            entered_safe: 1,
            cmd_fault_mark: 1,
            truth_stance: 1,
            frame_fault_mark: 1,
            joint_limited: 3,
            cmd_channel: 1,
            standby_used: 1,
        };
        let mut buf = Vec::new();
        BusMsg::Trace(t).to_json(&mut buf);
        let back: TraceRec = serde_json::from_slice(&buf).expect("decode");
        let u = CycleTrace::from(&back);
        assert_eq!(u.tau_nm.map(f32::to_bits), t.tau_nm.map(f32::to_bits));
        assert_eq!(u, t);
        assert_eq!(BusMsg::Trace(t).t_mono_ns(), t.t_mono_ns);

        let f = FaultCommand {
            seq: 3,
            t_mono_ns: 77,
            duration_ms: 300,
            param: 0.1,
            target: osl_msgs::ServiceKind::Hwio as u8,
            fault: osl_msgs::FaultKind::SensorSpike as u8,
            channel: 0,
            _reserved: [0; 5],
        };
        BusMsg::Fault(f).to_json(&mut buf);
        let back: FaultRec = serde_json::from_slice(&buf).expect("decode");
        assert_eq!(FaultCommand::from(&back), f);
        assert_eq!(BusMsg::Fault(f).channel(), Channel::Fault);
    }

    #[test]
    fn judge_cards_roundtrip() {
        let mut j = JudgeCard {
            t_mono_ns: 9_000_000_123,
            sim_time_s: 301.25,
            ..Default::default()
        };
        j.modes[3] = ModeJudge {
            strides: 21,
            steady: 14,
            steady_walks_well: 12,
            buckles: 1,
            trips: 2,
            missed_steps: 3,
            top_failure: 4,
            passes: 0,
            _reserved: [0; 2],
        };
        let mut buf = Vec::new();
        BusMsg::Judge(j).to_json(&mut buf);
        let back: JudgeRec = serde_json::from_slice(&buf).expect("decode");
        assert_eq!(JudgeCard::from(&back), j);
        assert_eq!(BusMsg::Judge(j).channel(), Channel::Judge);
        assert_eq!(Channel::Judge.topic(), topics::JUDGE);
    }

    #[test]
    fn every_channel_has_its_own_topic_and_schema() {
        for (i, c) in Channel::ALL.into_iter().enumerate() {
            // The writer indexes per-channel arrays by the discriminant.
            assert_eq!(c as usize, i);
            assert_eq!(Channel::of_topic(c.topic()), Some(c));
            let s: serde_json::Value = serde_json::from_str(&c.schema()).expect("schema is JSON");
            assert!(s["properties"].is_object(), "{}: {s}", c.topic());
        }
        let mut topics: Vec<_> = Channel::ALL.iter().map(|c| c.topic()).collect();
        topics.sort();
        topics.dedup();
        assert_eq!(topics.len(), Channel::ALL.len());
        assert_eq!(Channel::Trace.topic(), topics::CYCLE_TRACE);
        assert_eq!(Channel::Fault.topic(), topics::FAULT);
    }

    #[test]
    fn schemas_name_every_field() {
        let s: serde_json::Value =
            serde_json::from_str(&Channel::Frame.schema()).expect("schema is JSON");
        let props = &s["properties"];
        for k in ["seq", "t_mono_ns", "channels", "axial_load_n", "truth"] {
            assert!(props.get(k).is_some(), "schema lacks {k}: {s}");
        }
        let text = Channel::Frame.schema();
        assert!(text.contains("knee_pos") && text.contains("lc_mz"));
        assert!(Channel::Estimate.schema().contains("swing_horizon_rad"));
        for k in ["seq", "cmd_seq", "verdict", "tau_nm", "frame_fault_mark"] {
            assert!(
                Channel::Trace.schema().contains(k),
                "trace schema lacks {k}"
            );
        }
        for k in ["seq", "duration_ms", "param", "target", "fault"] {
            assert!(
                Channel::Fault.schema().contains(k),
                "fault schema lacks {k}"
            );
        }
    }
}
