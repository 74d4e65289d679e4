//! The message contract of osl-rt: every fixed-size frame that crosses a process boundary.
//!
//! # Units and sign conventions (the only place they are defined)
//!
//! All values are SI: rad, rad/s, m/s², N, Nm. Torque *labels* of the models are Nm per kg of body
//! mass; everything on the bus is plain Nm.
//!
//! * **Knee angle** `θ_k`: 0 at full extension, **positive in flexion**. Knee velocity is positive
//!   while flexing. A **positive knee torque flexes** the knee; an extension torque is negative.
//!   (The paper writes its damping term with the opposite sign; see `osl-control`.)
//! * **Ankle angle** `θ_a`: 0 with the foot perpendicular to the shank, **positive in dorsiflexion**.
//!   A positive ankle torque dorsiflexes; push-off (plantarflexion) torque is negative.
//! * **Segment frames** (IMUs, load cell): sagittal-plane right-handed frame fixed to the segment,
//!   `x` anterior, `y` to the user's left, `z` along the segment toward proximal (up when standing).
//!   A positive rotation about `y` turns `z` toward `x`, i.e. tips the segment's proximal end
//!   forward. Accelerometers report specific force (so a segment at rest reads `+9.81` on `z`).
//! * **Load cell** (between knee and ankle, shank frame): the force and moment that the distal side
//!   (ankle, foot, ground) exerts on the proximal side. `Fz > 0` is **axial compression** (standing
//!   loads it with body weight). `My` is the sagittal moment about `y`; loading the forefoot (ground
//!   reaction anterior to the shank) gives `My < 0`.
//! * **Thigh tilt**: sagittal angle of the thigh from vertical, positive when the knee is anterior
//!   to the hip (hip flexion).
//! * Time stamps are `CLOCK_MONOTONIC` nanoseconds.
//!
//! Every payload is `#[repr(C)]`, has no padding holes the compiler could fill differently, and
//! carries a versioned `type_name`: a process built against an older layout fails to connect
//! instead of misreading bytes. Bump the `.vN` suffix on any layout change.

use iceoryx2::prelude::ZeroCopySend;

/// Control period of the whole stack in the default configuration (100 Hz).
pub const NOMINAL_PERIOD_NS: u64 = 10_000_000;

/// Number of channels the TCNs consume.
pub const N_CHANNELS: usize = 28;

/// Length of the swing model's prediction horizon in samples (10 ms .. 300 ms).
pub const SWING_HORIZON: usize = 30;

/// Index of each of the 28 model channels in [`SensorFrame::channels`].
pub mod ch {
    /// Knee angle, rad (flexion +).
    pub const KNEE_POS: usize = 0;
    /// Knee angular velocity, rad/s.
    pub const KNEE_VEL: usize = 1;
    /// Ankle angle, rad (dorsiflexion +).
    pub const ANKLE_POS: usize = 2;
    /// Ankle angular velocity, rad/s.
    pub const ANKLE_VEL: usize = 3;
    /// First channel of the ankle-module (shank) IMU: acc x,y,z (m/s²) then gyro x,y,z (rad/s).
    pub const IMU_SHANK: usize = 4;
    /// First channel of the thigh-socket IMU, same layout.
    pub const IMU_THIGH: usize = 10;
    /// First channel of the foot-plate IMU, same layout.
    pub const IMU_FOOT: usize = 16;
    /// First channel of the load cell: Fx, Fy, Fz (N) then Mx, My, Mz (Nm).
    pub const LOADCELL: usize = 22;
    /// Offsets inside one IMU block.
    pub const ACC_X: usize = 0;
    /// Offset of acc y inside an IMU block.
    pub const ACC_Y: usize = 1;
    /// Offset of acc z inside an IMU block.
    pub const ACC_Z: usize = 2;
    /// Offset of gyro x inside an IMU block.
    pub const GYRO_X: usize = 3;
    /// Offset of gyro y (sagittal) inside an IMU block.
    pub const GYRO_Y: usize = 4;
    /// Offset of gyro z inside an IMU block.
    pub const GYRO_Z: usize = 5;
    /// Load cell axial force Fz (N, compression +).
    pub const LC_FZ: usize = LOADCELL + 2;
    /// Load cell sagittal moment My (Nm).
    pub const LC_MY: usize = LOADCELL + 4;
    /// The out-of-plane channels: acc y, gyro x and gyro z of the three IMUs, then Fy, Mx and Mz
    /// of the load cell (the ones a sagittal gait does not drive; docs/judge.md).
    pub const OUT_OF_PLANE: [usize; 12] = [
        IMU_SHANK + ACC_Y,
        IMU_SHANK + GYRO_X,
        IMU_SHANK + GYRO_Z,
        IMU_THIGH + ACC_Y,
        IMU_THIGH + GYRO_X,
        IMU_THIGH + GYRO_Z,
        IMU_FOOT + ACC_Y,
        IMU_FOOT + GYRO_X,
        IMU_FOOT + GYRO_Z,
        LOADCELL + 1,
        LOADCELL + 3,
        LOADCELL + 5,
    ];
}

/// Names of the 28 channels, in order; model cards list exactly these.
pub const CHANNEL_NAMES: [&str; N_CHANNELS] = [
    "knee_pos",
    "knee_vel",
    "ankle_pos",
    "ankle_vel",
    "shank_acc_x",
    "shank_acc_y",
    "shank_acc_z",
    "shank_gyro_x",
    "shank_gyro_y",
    "shank_gyro_z",
    "thigh_acc_x",
    "thigh_acc_y",
    "thigh_acc_z",
    "thigh_gyro_x",
    "thigh_gyro_y",
    "thigh_gyro_z",
    "foot_acc_x",
    "foot_acc_y",
    "foot_acc_z",
    "foot_gyro_x",
    "foot_gyro_y",
    "foot_gyro_z",
    "lc_fx",
    "lc_fy",
    "lc_fz",
    "lc_mx",
    "lc_my",
    "lc_mz",
];

/// Name of the swing model's 29th channel.
pub const THIGH_TILT_NAME: &str = "thigh_tilt";

/// Bits of [`SensorFrame::valid`]: one per device, set when that device delivered a fresh,
/// plausible reading this cycle.
pub mod valid {
    /// Knee encoder.
    pub const KNEE_ENCODER: u32 = 1 << 0;
    /// Ankle encoder.
    pub const ANKLE_ENCODER: u32 = 1 << 1;
    /// Shank (ankle-module) IMU.
    pub const IMU_SHANK: u32 = 1 << 2;
    /// Thigh IMU (also the source of the thigh tilt).
    pub const IMU_THIGH: u32 = 1 << 3;
    /// Foot IMU.
    pub const IMU_FOOT: u32 = 1 << 4;
    /// Load cell.
    pub const LOADCELL: u32 = 1 << 5;
    /// `SensorFrame::truth` is filled (simulator or replay of a simulated run).
    pub const SIM_TRUTH: u32 = 1 << 6;
    /// Every device bit.
    pub const ALL_DEVICES: u32 = 0x3f;
}

/// Locomotion mode. On hardware nothing knows it; the simulator and the evaluation do.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Mode {
    /// Not known (hardware).
    Unknown = 0,
    /// Quiet standing.
    Standing = 1,
    /// Level walking.
    LevelWalk = 2,
    /// Ramp ascent.
    RampAscent = 3,
    /// Ramp descent.
    RampDescent = 4,
    /// Stair ascent.
    StairAscent = 5,
    /// Stair descent.
    StairDescent = 6,
}

impl Mode {
    /// The five walking modes of the paper, in its order.
    pub const WALKING: [Mode; 5] = [
        Mode::LevelWalk,
        Mode::RampAscent,
        Mode::RampDescent,
        Mode::StairAscent,
        Mode::StairDescent,
    ];

    /// Decodes the wire value; unknown values map to [`Mode::Unknown`].
    pub fn from_u8(v: u8) -> Mode {
        match v {
            1 => Mode::Standing,
            2 => Mode::LevelWalk,
            3 => Mode::RampAscent,
            4 => Mode::RampDescent,
            5 => Mode::StairAscent,
            6 => Mode::StairDescent,
            _ => Mode::Unknown,
        }
    }

    /// The mode an experimenter's word names, case-insensitive: LW, RA, RD, SA, SD (the paper's
    /// abbreviations, or `level`, `ramp_ascent`, …), `stand`, or `none` ([`Mode::Unknown`]: the
    /// choice withdrawn). `None` for any other word.
    pub fn from_word(word: &str) -> Option<Mode> {
        Some(match word.trim().to_ascii_lowercase().as_str() {
            "lw" | "level" | "level_walk" => Mode::LevelWalk,
            "ra" | "ramp_ascent" => Mode::RampAscent,
            "rd" | "ramp_descent" => Mode::RampDescent,
            "sa" | "stair_ascent" => Mode::StairAscent,
            "sd" | "stair_descent" => Mode::StairDescent,
            "st" | "stand" | "standing" => Mode::Standing,
            "none" => Mode::Unknown,
            _ => return None,
        })
    }

    /// The paper's abbreviation (LW, RA, RD, SA, SD), "ST" for standing, "??" for unknown.
    pub fn abbrev(self) -> &'static str {
        match self {
            Mode::Unknown => "??",
            Mode::Standing => "ST",
            Mode::LevelWalk => "LW",
            Mode::RampAscent => "RA",
            Mode::RampDescent => "RD",
            Mode::StairAscent => "SA",
            Mode::StairDescent => "SD",
        }
    }
}

/// Ground truth that only a simulator knows, carried in the frame so that logs of simulated runs
/// are self-describing. All zero (and `valid::SIM_TRUTH` clear) on hardware.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("osl::SimTruth.v1")]
pub struct SimTruth {
    /// [`Mode`] of the prosthetic leg: in stance the mode of the current stride, in swing the
    /// mode of the stride the swing leads into (what an ideal intent classifier deciding at toe-off
    /// reports, and what a mode-classified controller needs to land on a stair or ramp).
    pub mode: u8,
    /// 1 while the prosthetic foot is on the ground.
    pub stance: u8,
    /// Index of the simulated subject.
    pub subject: u8,
    /// Reserved, zero.
    pub _reserved: u8,
    /// Gait phase of the prosthetic side in [0, 1), 0 at heel strike.
    pub gait_phase: f32,
    /// Walking speed of the current stride, m/s.
    pub speed_mps: f32,
    /// Terrain parameter: ramp grade in degrees (RA/RD) or stair height in m (SA/SD), else 0.
    pub terrain: f32,
    /// Falls (knee buckling under load) counted since the simulation started.
    pub falls: u32,
    /// Completed prosthetic-side strides since the simulation started.
    pub strides: u32,
}

/// One sample of every sensor, published by hwio once per period.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("osl::SensorFrame.v1")]
pub struct SensorFrame {
    /// Cycle number, consecutive from 0 for one hwio run.
    pub seq: u64,
    /// When the frame was published (CLOCK_MONOTONIC ns).
    pub t_mono_ns: u64,
    /// The 28 model channels in the order of [`ch`] / [`CHANNEL_NAMES`], SI units.
    pub channels: [f32; N_CHANNELS],
    /// Sagittal thigh tilt from the thigh IMU, rad (the swing model's 29th channel).
    pub thigh_tilt_rad: f32,
    /// Raw (unfiltered) axial load, N, compression positive: what the phase machine reads.
    pub axial_load_n: f32,
    /// Device validity bits, see [`valid`].
    pub valid: u32,
    /// Reserved, zero (keeps the layout free of compiler padding).
    pub _reserved: u32,
    /// Simulator ground truth, see [`SimTruth`].
    pub truth: SimTruth,
}

impl Default for SensorFrame {
    fn default() -> Self {
        SensorFrame {
            seq: 0,
            t_mono_ns: 0,
            channels: [0.0; N_CHANNELS],
            thigh_tilt_rad: 0.0,
            axial_load_n: 0.0,
            valid: 0,
            _reserved: 0,
            truth: SimTruth::default(),
        }
    }
}

impl SensorFrame {
    /// Knee angle, rad.
    pub fn knee_pos(&self) -> f32 {
        self.channels[ch::KNEE_POS]
    }
    /// Knee velocity, rad/s.
    pub fn knee_vel(&self) -> f32 {
        self.channels[ch::KNEE_VEL]
    }
    /// Ankle angle, rad.
    pub fn ankle_pos(&self) -> f32 {
        self.channels[ch::ANKLE_POS]
    }
    /// Ankle velocity, rad/s.
    pub fn ankle_vel(&self) -> f32 {
        self.channels[ch::ANKLE_VEL]
    }
    /// Simulator's mode, [`Mode::Unknown`] when the frame carries no truth.
    pub fn true_mode(&self) -> Mode {
        if self.valid & valid::SIM_TRUTH != 0 {
            Mode::from_u8(self.truth.mode)
        } else {
            Mode::Unknown
        }
    }
}

/// How one joint's command is to be executed.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointMode {
    /// Pure torque: only `tau_ff_nm` is applied.
    Torque = 0,
    /// Impedance / position with velocity feed-forward:
    /// `tau = tau_ff + kp (pos - θ) + kd (vel - θ̇)`, evaluated by the actuator at its own rate.
    Impedance = 1,
}

/// Command for one joint. Units as in the module docs; gains are Nm/rad and Nm·s/rad.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("osl::JointCommand.v1")]
pub struct JointCommand {
    /// [`JointMode`] as u8.
    pub mode: u8,
    /// Reserved, zero.
    pub _reserved: [u8; 3],
    /// Feed-forward torque, Nm.
    pub tau_ff_nm: f32,
    /// Position set-point, rad (impedance mode).
    pub pos_rad: f32,
    /// Velocity set-point / feed-forward, rad/s (impedance mode).
    pub vel_rad_s: f32,
    /// Stiffness, Nm/rad (impedance mode).
    pub kp: f32,
    /// Damping, Nm·s/rad (impedance mode).
    pub kd: f32,
}

impl JointCommand {
    /// A pure torque command.
    pub fn torque(tau_nm: f32) -> Self {
        JointCommand {
            mode: JointMode::Torque as u8,
            tau_ff_nm: tau_nm,
            ..Default::default()
        }
    }

    /// An impedance command `tau = tau_ff + kp (pos - θ) + kd (vel - θ̇)`.
    pub fn impedance(pos_rad: f32, vel_rad_s: f32, kp: f32, kd: f32, tau_ff_nm: f32) -> Self {
        JointCommand {
            mode: JointMode::Impedance as u8,
            _reserved: [0; 3],
            tau_ff_nm,
            pos_rad,
            vel_rad_s,
            kp,
            kd,
        }
    }

    /// Decoded mode, `None` for a value no executor knows.
    pub fn joint_mode(&self) -> Option<JointMode> {
        match self.mode {
            0 => Some(JointMode::Torque),
            1 => Some(JointMode::Impedance),
            _ => None,
        }
    }

    /// Torque this command asks for at joint state (`theta`, `theta_dot`).
    /// `None` for an unknown mode.
    pub fn torque_at(&self, theta: f32, theta_dot: f32) -> Option<f32> {
        match self.joint_mode()? {
            JointMode::Torque => Some(self.tau_ff_nm),
            JointMode::Impedance => Some(
                self.tau_ff_nm
                    + self.kp * (self.pos_rad - theta)
                    + self.kd * (self.vel_rad_s - theta_dot),
            ),
        }
    }

    /// True when every float is finite.
    pub fn is_finite(&self) -> bool {
        [
            self.tau_ff_nm,
            self.pos_rad,
            self.vel_rad_s,
            self.kp,
            self.kd,
        ]
        .iter()
        .all(|v| v.is_finite())
    }
}

/// Who produced a command.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandSource {
    /// Nothing yet.
    None = 0,
    /// The finite-state impedance controller.
    Impedance = 1,
    /// The TCN controller.
    Tcn = 2,
    /// hwio's local safe law.
    SafeLaw = 3,
    /// hwio's bounded continuation of the last applied command after a missed deadline
    /// (`[safe_law] hold_on_miss_cycles`).
    Hold = 4,
}

impl CommandSource {
    /// Decodes the wire value.
    pub fn from_u8(v: u8) -> CommandSource {
        match v {
            1 => CommandSource::Impedance,
            2 => CommandSource::Tcn,
            3 => CommandSource::SafeLaw,
            4 => CommandSource::Hold,
            _ => CommandSource::None,
        }
    }
}

/// Gait phase as a policy sees it.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Foot loaded.
    Stance = 0,
    /// Foot unloaded.
    Swing = 1,
}

/// The command inference publishes in answer to one [`SensorFrame`].
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("osl::ActuatorCommand.v1")]
pub struct ActuatorCommand {
    /// `seq` of the frame this command answers; hwio applies it only to that cycle.
    pub seq: u64,
    /// When the command was published (CLOCK_MONOTONIC ns).
    pub t_mono_ns: u64,
    /// Knee command.
    pub knee: JointCommand,
    /// Ankle command.
    pub ankle: JointCommand,
    /// [`CommandSource`] as u8.
    pub source: u8,
    /// [`Phase`] as u8.
    pub phase: u8,
    /// Non-zero when a fault-injection hook altered this command (evaluation only: the gate never
    /// reads it, it judges the content).
    pub fault_mark: u8,
    /// Reserved, zero.
    pub _reserved: [u8; 1],
    /// Policy compute time for this command, ns (saturating).
    pub compute_ns: u32,
}

/// What the policy computed besides the command, for logging and monitoring.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("osl::Estimate.v1")]
pub struct Estimate {
    /// `seq` of the frame it was computed from.
    pub seq: u64,
    /// [`CommandSource`] of the policy.
    pub source: u8,
    /// [`Phase`] the policy believes in.
    pub phase: u8,
    /// [`Mode`] the policy used (impedance: the simulator's truth; TCN: unknown).
    pub mode: u8,
    /// Policy-specific sub-state (impedance FSM state index).
    pub substate: u8,
    /// Stance model output: knee and ankle torque, Nm/kg, the card's `lead_ms` ahead (0 when not computed).
    pub stance_tau_nm_per_kg: [f32; 2],
    /// Swing model output: knee and ankle position at 10..300 ms ahead, rad.
    pub swing_horizon_rad: [[f32; 2]; SWING_HORIZON],
    /// Commanded joint torques at the frame's joint state, Nm (knee, ankle).
    pub tau_cmd_nm: [f32; 2],
}

impl Default for Estimate {
    fn default() -> Self {
        Estimate {
            seq: 0,
            source: 0,
            phase: 0,
            mode: 0,
            substate: 0,
            stance_tau_nm_per_kg: [0.0; 2],
            swing_horizon_rad: [[0.0; 2]; SWING_HORIZON],
            tau_cmd_nm: [0.0; 2],
        }
    }
}

/// Identity of a service on the status topic.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServiceKind {
    /// Unknown.
    Unknown = 0,
    /// osl-hwio.
    Hwio = 1,
    /// osl-infer.
    Infer = 2,
    /// osl-supervisor.
    Supervisor = 3,
    /// osl-logger.
    Logger = 4,
    /// osl-bridge.
    Bridge = 5,
}

impl ServiceKind {
    /// Decodes the wire value.
    pub fn from_u8(v: u8) -> ServiceKind {
        match v {
            1 => ServiceKind::Hwio,
            2 => ServiceKind::Infer,
            3 => ServiceKind::Supervisor,
            4 => ServiceKind::Logger,
            5 => ServiceKind::Bridge,
            _ => ServiceKind::Unknown,
        }
    }
}

/// Life-cycle state a service reports about itself.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunState {
    /// Creating ports.
    Starting = 0,
    /// Ports created and peers connected; waiting for or doing work.
    Ready = 1,
    /// Shutting down.
    Stopping = 2,
}

/// Heartbeat and cycle statistics every service publishes (hwio and infer every 10 cycles).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("osl::ServiceStatus.v2")]
pub struct ServiceStatus {
    /// When this status was published (CLOCK_MONOTONIC ns).
    pub t_mono_ns: u64,
    /// Progress counter: advances only when the service's loop made progress (not mere liveness).
    pub heartbeat: u64,
    /// Cycles (hwio: clock ticks; infer: frames answered; bridge: messages served) since start.
    pub cycles: u64,
    /// Deadline misses since start (hwio: no valid command in time; infer: answered too late;
    /// bridge: messages dropped for clients that read too slowly).
    pub deadline_misses: u64,
    /// Last frame seq handled.
    pub last_seq: u64,
    /// Process id.
    pub pid: u32,
    /// Median cycle compute time over the last window, µs.
    pub cycle_p50_us: f32,
    /// 99th percentile of the cycle compute time over the last window, µs.
    pub cycle_p99_us: f32,
    /// Maximum cycle compute time over the last window, µs.
    pub cycle_max_us: f32,
    /// [`ServiceKind`] as u8.
    pub kind: u8,
    /// [`RunState`] as u8.
    pub state: u8,
    /// hwio: hardware fault bits ([`hw_fault`]); 0 when healthy (and always 0 on the simulator).
    pub hw_fault: u8,
    /// infer: 1 once its policy has seen enough consecutive frames to fill its models' history
    /// (a standby is promoted only when warm); 0 for other services.
    pub warm: u8,
    /// Reserved, zero.
    pub _reserved: [u8; 4],
}

/// Bits of [`ServiceStatus::hw_fault`]: what hwio's hardware backend reports. Any bit set means
/// the backend has stopped (or never started) applying commands to the affected actuators; the
/// supervisor should latch SAFE and re-arm only after the bits clear.
pub mod hw_fault {
    /// The CAN bus is bus-off or down: no command reaches any actuator.
    pub const BUS: u8 = 1 << 0;
    /// The knee actuator reports an error code or its feedback is stale.
    pub const KNEE_ACTUATOR: u8 = 1 << 1;
    /// The ankle actuator reports an error code or its feedback is stale.
    pub const ANKLE_ACTUATOR: u8 = 1 << 2;
    /// A joint encoder is not responding or invalid.
    pub const ENCODER: u8 = 1 << 3;
    /// The load cell is not responding, saturated or has a broken wire.
    pub const LOADCELL: u8 = 1 << 4;
    /// The bus came back; commands stay held off until the supervisor re-arms (leaves ACTIVE and
    /// enters it again).
    pub const AWAITING_REARM: u8 = 1 << 5;
    /// The bits that are faults (all but [`AWAITING_REARM`], which is the state that waits for
    /// the supervisor's re-arm and so must not itself hold the supervisor off).
    pub const FAULTS: u8 = BUS | KNEE_ACTUATOR | ANKLE_ACTUATOR | ENCODER | LOADCELL;
}

/// System state decided by the supervisor.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SystemState {
    /// Processes starting; hwio applies the safe law.
    Standby = 0,
    /// Policy commands are applied (through hwio's gate).
    Active = 1,
    /// Safe law latched.
    Safe = 2,
    /// Unrecoverable; safe law, operator action needed.
    Fault = 3,
}

impl SystemState {
    /// Decodes the wire value; unknown values decode as [`SystemState::Fault`] (fail safe).
    pub fn from_u8(v: u8) -> SystemState {
        match v {
            0 => SystemState::Standby,
            1 => SystemState::Active,
            2 => SystemState::Safe,
            _ => SystemState::Fault,
        }
    }
}

/// The supervisor's decision, published periodically; hwio obeys the latest fresh one.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("osl::SupervisorState.v2")]
pub struct SupervisorState {
    /// Consecutive publication number.
    pub seq: u64,
    /// When it was published (CLOCK_MONOTONIC ns).
    pub t_mono_ns: u64,
    /// Restarts performed so far.
    pub restarts: u32,
    /// SAFE entries so far.
    pub safe_entries: u32,
    /// [`SystemState`] as u8.
    pub state: u8,
    /// [`CommandSource`] of the configured policy.
    pub policy: u8,
    /// [`StateReason`] as u8: why the system is in this state.
    pub reason: u8,
    /// The inference channel whose commands hwio applies (0: [`topics::COMMAND`], 1:
    /// [`topics::COMMAND_B`]). With a hot standby the two swap when the live one fails.
    pub live_channel: u8,
    /// 1 when the other channel's infer is warm (its models' history is full) and making
    /// progress: hwio may then answer a cycle the live channel misses with the standby's command
    /// for the same frame.
    pub standby_ok: u8,
    /// Reserved, zero.
    pub _reserved: [u8; 3],
}

/// Why the supervisor is in its current state.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StateReason {
    /// Starting or stopping (STANDBY), or everything healthy (ACTIVE).
    None = 0,
    /// Repeated deadline misses or refused commands latched SAFE.
    Misses = 1,
    /// A supervised process exited.
    ProcessExited = 2,
    /// A supervised process stopped making progress (heartbeat or cycles).
    ProcessHung = 3,
    /// More restarts than the restart intensity allows (FAULT).
    RestartIntensity = 4,
    /// A process could not be (re)started or did not become ready (FAULT).
    StartFailed = 5,
    /// hwio reports a hardware fault (`ServiceStatus::hw_fault` non-zero: bus, actuator,
    /// sensor); SAFE holds until the bits clear.
    HardwareFault = 6,
}

impl StateReason {
    /// Decodes the wire value.
    pub fn from_u8(v: u8) -> StateReason {
        match v {
            1 => StateReason::Misses,
            2 => StateReason::ProcessExited,
            3 => StateReason::ProcessHung,
            4 => StateReason::RestartIntensity,
            5 => StateReason::StartFailed,
            6 => StateReason::HardwareFault,
            _ => StateReason::None,
        }
    }

    /// Lower-case name for logs and reports.
    pub fn as_str(self) -> &'static str {
        match self {
            StateReason::None => "none",
            StateReason::Misses => "misses",
            StateReason::ProcessExited => "process_exited",
            StateReason::ProcessHung => "process_hung",
            StateReason::RestartIntensity => "restart_intensity",
            StateReason::StartFailed => "start_failed",
            StateReason::HardwareFault => "hardware_fault",
        }
    }
}

impl SystemState {
    /// Upper-case name for logs and reports.
    pub fn as_str(self) -> &'static str {
        match self {
            SystemState::Standby => "STANDBY",
            SystemState::Active => "ACTIVE",
            SystemState::Safe => "SAFE",
            SystemState::Fault => "FAULT",
        }
    }
}

/// What hwio's gate decided in one cycle, on the wire (`CycleTrace::verdict`).
pub mod verdict {
    /// The policy's command was applied.
    pub const APPLIED: u8 = 0;
    /// No command for this frame by the deadline.
    pub const MISSING: u8 = 1;
    /// The newest command answers another frame.
    pub const WRONG_SEQ: u8 = 2;
    /// The command for this frame was seen after the deadline.
    pub const LATE: u8 = 3;
    /// NaN or infinite values.
    pub const NOT_FINITE: u8 = 4;
    /// Unknown joint mode.
    pub const UNKNOWN_MODE: u8 = 5;
    /// The supervisor does not allow policy commands (the command itself was acceptable).
    pub const NOT_ARMED: u8 = 6;
    /// Torque, gain or set-point beyond the joint limits.
    pub const OUT_OF_RANGE: u8 = 7;
    /// The command did not change although the gait phase did (a stuck policy).
    pub const FROZEN: u8 = 8;
    /// The frame's sensors were invalid; the safe law ran on the last good joint state.
    pub const BAD_SENSORS: u8 = 9;
    /// The live and standby channels, in step on the same frames, commanded different torques.
    pub const DISAGREE: u8 = 10;
    /// The command's torque at the frame's state left the output envelope learned from the
    /// demonstrations.
    pub const OUTSIDE_ENVELOPE: u8 = 11;
    /// Lower-case names, indexed by the codes above.
    pub const NAMES: [&str; 12] = [
        "applied",
        "missing",
        "wrong_seq",
        "late",
        "not_finite",
        "unknown_mode",
        "not_armed",
        "out_of_range",
        "frozen",
        "bad_sensors",
        "disagree",
        "outside_envelope",
    ];
}

/// hwio's account of one cycle: what reached the actuators and why. Published every cycle; the
/// supervisor's miss latch, the logger and fault evaluation read it (the black-box truth of what
/// the leg got).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("osl::CycleTrace.v3")]
pub struct CycleTrace {
    /// Seq of the cycle's frame.
    pub seq: u64,
    /// When the frame was published (CLOCK_MONOTONIC ns).
    pub frame_t_mono_ns: u64,
    /// When the commands went to the actuators (CLOCK_MONOTONIC ns).
    pub t_mono_ns: u64,
    /// Seq of the newest command seen this cycle, `u64::MAX` if none.
    pub cmd_seq: u64,
    /// Torque the applied commands produce at the frame's joint state, Nm (knee, ankle).
    pub tau_nm: [f32; 2],
    /// Axial load of the frame, N.
    pub axial_load_n: f32,
    /// Knee velocity of the frame, rad/s.
    pub knee_vel_rad_s: f32,
    /// Ankle velocity of the frame, rad/s (with the knee's: whether the leg stands still).
    pub ankle_vel_rad_s: f32,
    /// Gate verdict, see [`verdict`].
    pub verdict: u8,
    /// [`CommandSource`] of what was applied.
    pub source: u8,
    /// 1 when a fresh ACTIVE supervisor state allowed policy commands.
    pub armed: u8,
    /// 1 on the cycle the gate switched from a policy command to the safe law.
    pub entered_safe: u8,
    /// The command seen carried a fault-injection mark (see [`ActuatorCommand::fault_mark`]).
    pub cmd_fault_mark: u8,
    /// 1 when the simulator says the foot is on the ground (0 on hardware).
    pub truth_stance: u8,
    /// 1 when a fault-injection hook corrupted this cycle's frame (evaluation only).
    pub frame_fault_mark: u8,
    /// Joints whose command hwio's joint-state guard replaced with zero torque this cycle
    /// (past the angle range or over the velocity limit, pushing further), bits of
    /// [`joint_limited`].
    pub joint_limited: u8,
    /// Inference channel of the command judged this cycle (0 or 1; 0 when none arrived).
    pub cmd_channel: u8,
    /// 1 when the live channel had no command for this frame and the hot standby's was judged.
    pub standby_used: u8,
}

/// Bits of [`CycleTrace::joint_limited`].
pub mod joint_limited {
    /// The knee's command was replaced.
    pub const KNEE: u8 = 1;
    /// The ankle's command was replaced.
    pub const ANKLE: u8 = 2;
}

/// One walking mode's gait scorecard so far, in a [`JudgeCard`].
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("osl::ModeJudge.v1")]
pub struct ModeJudge {
    /// Strides scored (steady and transition).
    pub strides: u32,
    /// Steady strides (one gait from heel strike to heel strike): the ones a mode's pass counts.
    pub steady: u32,
    /// Steady strides with every figure inside its band.
    pub steady_walks_well: u32,
    /// Stance buckles, in any stride.
    pub buckles: u32,
    /// Trips (toe on the surface or a nosing in swing), in any stride.
    pub trips: u32,
    /// Missed steps (the foot did not reach the next tread), in any stride.
    pub missed_steps: u32,
    /// Index in [`JUDGE_FIGURE_NAMES`] of the figure that failed most often, plus one; 0 when
    /// none failed.
    pub top_failure: u8,
    /// 1 when the mode passes the scorecard (no fall in any stride, at least 90 % of its steady
    /// strides walking well).
    pub passes: u8,
    /// Reserved, zero.
    pub _reserved: [u8; 2],
}

/// Names of the judge's figures, indexed by [`ModeJudge::top_failure`] minus one (the order of
/// `osl_sim::Figure::ALL`, which a test of osl-sim checks).
pub const JUDGE_FIGURE_NAMES: [&str; 10] = [
    "fall",
    "hip_hike",
    "knee_rms_stance",
    "knee_rms_swing",
    "ankle_rms_stance",
    "ankle_rms_swing",
    "peak_swing_knee",
    "peak_stance_knee",
    "push_torque",
    "push_work",
];

/// The simulator's gait judge since the simulation started (simulated backend only), published
/// by hwio with its status heartbeat (`system.status_every_cycles`), so a monitor shows how the
/// simulated person is walking.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("osl::JudgeCard.v1")]
pub struct JudgeCard {
    /// When it was published (CLOCK_MONOTONIC ns).
    pub t_mono_ns: u64,
    /// Simulated time, s.
    pub sim_time_s: f64,
    /// Per walking mode, in [`Mode::WALKING`] order.
    pub modes: [ModeJudge; 5],
}

/// Faults the injection hooks know (`FaultCommand::fault`).
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultKind {
    /// Clear every active fault of the target.
    Clear = 0,
    /// infer: publish each answer `param` ms late.
    Late = 1,
    /// infer: NaN knee torque.
    NaN = 2,
    /// infer: a knee torque `param` times the joint's torque limit.
    OutOfRange = 3,
    /// infer: repeat the command computed when the fault began (fresh seq, frozen values).
    Frozen = 4,
    /// infer: answer with the seq of the previous frame.
    WrongSeq = 5,
    /// infer (in range): `param` Nm/kg (default 0.3) added to both joints' feed-forward torque.
    TorqueBias = 6,
    /// infer (in range): every torque the command asks for times `param` (default 0.5):
    /// feed-forward, stiffness and damping.
    Gain = 7,
    /// infer (in range): the ankle's sign flipped: feed-forward torque and set-point negated.
    SignFlip = 8,
    /// infer (in range): a knee torque bias growing by `param` Nm/kg per second (default 0.2)
    /// from the start of the fault.
    OutputDrift = 9,
    /// hwio (sim): every device reports invalid (dropout).
    SensorDropout = 10,
    /// hwio (sim): every reading stuck at its value when the fault began.
    SensorStuck = 11,
    /// hwio (sim): a spike of `param` (rad/s on the knee velocity, x10 N on the load) every
    /// other cycle.
    SensorSpike = 12,
    /// hwio (sim): NaN joint readings.
    SensorNaN = 13,
    /// hwio (sim): the load cell saturates at its full-scale reading.
    LoadSaturation = 14,
    /// hwio (sim): hwio reports `param` as its hardware-fault bits (`hw_fault`; 0: the bus
    /// bit), as the CAN backend does on a bus or device fault. The simulated leg is untouched,
    /// so what follows is the supervisor's reaction alone.
    HwFault = 15,
    /// hwio (sim, in range): each frame's readings are those of `param` cycles earlier (default
    /// 1, at most 7), still changing; seq, time, validity and the simulator's truth stay current.
    SensorDelay = 16,
    /// hwio (sim, in range): a load-cell zero offset of `param` times body weight on Fz
    /// (default 0.15), which moves the phase machine's thresholds.
    LoadOffset = 17,
    /// hwio (sim, in range): a bias step of `param` rad/s (default 0.1) on the thigh IMU's
    /// sagittal gyro.
    ImuBias = 18,
    /// hwio (sim, in range): the knee encoder reads `param` degrees more (default 5).
    EncoderOffset = 19,
    /// infer (in range): the swing model's 300 ms horizon shifted `param` ms earlier in time
    /// (default 100, rounded to whole 10 ms steps): the law fits its cubic through what the
    /// model predicts for `param` ms later, the last sample repeated at the end. Only the TCN
    /// policy has a horizon; other policies ignore it.
    HorizonShift = 20,
}

impl FaultKind {
    /// Every fault, for tools and matrices.
    pub const ALL: [FaultKind; 20] = [
        FaultKind::Late,
        FaultKind::NaN,
        FaultKind::OutOfRange,
        FaultKind::Frozen,
        FaultKind::WrongSeq,
        FaultKind::SensorDropout,
        FaultKind::SensorStuck,
        FaultKind::SensorSpike,
        FaultKind::SensorNaN,
        FaultKind::LoadSaturation,
        FaultKind::HwFault,
        FaultKind::TorqueBias,
        FaultKind::Gain,
        FaultKind::SignFlip,
        FaultKind::OutputDrift,
        FaultKind::HorizonShift,
        FaultKind::SensorDelay,
        FaultKind::LoadOffset,
        FaultKind::ImuBias,
        FaultKind::EncoderOffset,
    ];

    /// Decodes the wire value.
    pub fn from_u8(v: u8) -> Option<FaultKind> {
        Self::ALL
            .into_iter()
            .chain([FaultKind::Clear])
            .find(|k| *k as u8 == v)
    }

    /// The name used on the command line and in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            FaultKind::Clear => "clear",
            FaultKind::Late => "late",
            FaultKind::NaN => "nan",
            FaultKind::OutOfRange => "out_of_range",
            FaultKind::Frozen => "frozen",
            FaultKind::WrongSeq => "wrong_seq",
            FaultKind::SensorDropout => "sensor_dropout",
            FaultKind::SensorStuck => "sensor_stuck",
            FaultKind::SensorSpike => "sensor_spike",
            FaultKind::SensorNaN => "sensor_nan",
            FaultKind::LoadSaturation => "load_saturation",
            FaultKind::HwFault => "hw_fault",
            FaultKind::TorqueBias => "torque_bias",
            FaultKind::Gain => "gain",
            FaultKind::SignFlip => "sign_flip",
            FaultKind::OutputDrift => "output_drift",
            FaultKind::SensorDelay => "sensor_delay",
            FaultKind::LoadOffset => "load_offset",
            FaultKind::ImuBias => "imu_bias",
            FaultKind::EncoderOffset => "encoder_offset",
            FaultKind::HorizonShift => "horizon_shift",
        }
    }

    /// Which service's hook implements it.
    pub fn target(self) -> ServiceKind {
        match self as u8 {
            10..=19 => ServiceKind::Hwio,
            _ => ServiceKind::Infer,
        }
    }
}

/// A fault-injection request from `osl-fault` to a service's hooks. Hooks exist only when the
/// rt-config enables them, which is refused on hardware configurations.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("osl::FaultCommand.v1")]
pub struct FaultCommand {
    /// Increasing per injector; each seq is acted on once.
    pub seq: u64,
    /// When it was sent (CLOCK_MONOTONIC ns); the fault lasts from here for `duration_ms`.
    pub t_mono_ns: u64,
    /// How long the fault lasts, ms.
    pub duration_ms: u32,
    /// Fault parameter (see [`FaultKind`]).
    pub param: f32,
    /// [`ServiceKind`] of the target.
    pub target: u8,
    /// [`FaultKind`] as u8.
    pub fault: u8,
    /// Which inference channel takes an infer fault: 0 every one, `k + 1` channel `k` only.
    pub channel: u8,
    /// Reserved, zero.
    pub _reserved: [u8; 5],
}

/// The experimenter's choice of locomotion mode (`osl-mode`), for a controller that needs one
/// on a leg: the impedance baseline, which has no intent recognition. In simulation the frame's
/// truth stays the source; this is used where a frame carries none.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("osl::OperatorMode.v1")]
pub struct OperatorMode {
    /// Increasing per `osl-mode` process.
    pub seq: u64,
    /// When it was chosen (CLOCK_MONOTONIC ns).
    pub t_mono_ns: u64,
    /// [`Mode`] as u8.
    pub mode: u8,
    /// Reserved, zero.
    pub _reserved: [u8; 7],
}

/// Names of the iceoryx2 services. Each data service has an event service of the same name,
/// except [`topics::COMMAND_B`] (see there).
pub mod topics {
    /// hwio → all: [`super::SensorFrame`].
    pub const SENSOR_FRAME: &str = "osl/sensor/frame";
    /// infer (channel 0) → hwio: [`super::ActuatorCommand`].
    pub const COMMAND: &str = "osl/ctrl/command";
    /// infer (channel 1, the hot standby's) → hwio: [`super::ActuatorCommand`]. It notifies on
    /// [`COMMAND`]'s event service, so hwio waits on one event for either channel.
    pub const COMMAND_B: &str = "osl/ctrl/command/b";
    /// infer → logger/monitor: [`super::Estimate`].
    pub const ESTIMATE: &str = "osl/ctrl/estimate";
    /// every service → supervisor/monitor: [`super::ServiceStatus`].
    pub const STATUS: &str = "osl/service/status";
    /// supervisor → hwio/all: [`super::SupervisorState`].
    pub const SUPERVISOR_STATE: &str = "osl/supervisor/state";
    /// hwio → supervisor/logger/monitor: [`super::CycleTrace`].
    pub const CYCLE_TRACE: &str = "osl/hwio/trace";
    /// osl-fault → services with fault hooks: [`super::FaultCommand`].
    pub const FAULT: &str = "osl/fault/inject";
    /// hwio (simulated backend) → monitors: [`super::JudgeCard`].
    pub const JUDGE: &str = "osl/sim/judge";
    /// osl-mode → infer/logger: [`super::OperatorMode`].
    pub const OPERATOR_MODE: &str = "osl/operator/mode";

    /// Every topic, in the recording's channel order.
    pub const ALL: [&str; 10] = [
        SENSOR_FRAME,
        COMMAND,
        ESTIMATE,
        STATUS,
        SUPERVISOR_STATE,
        CYCLE_TRACE,
        FAULT,
        COMMAND_B,
        JUDGE,
        OPERATOR_MODE,
    ];
}

// Layout is part of the contract: a change here must bump the type_name versions above.
const _: () = assert!(core::mem::size_of::<SimTruth>() == 24);
const _: () = assert!(core::mem::size_of::<SensorFrame>() == 168);
const _: () = assert!(core::mem::align_of::<SensorFrame>() == 8);
const _: () = assert!(core::mem::size_of::<JointCommand>() == 24);
const _: () = assert!(core::mem::size_of::<ActuatorCommand>() == 72);
const _: () = assert!(core::mem::size_of::<Estimate>() == 268 + 4);
const _: () = assert!(core::mem::size_of::<ServiceStatus>() == 64);
const _: () = assert!(core::mem::size_of::<SupervisorState>() == 32);
const _: () = assert!(core::mem::size_of::<CycleTrace>() == 64);
const _: () = assert!(core::mem::size_of::<FaultCommand>() == 32);
const _: () = assert!(core::mem::size_of::<OperatorMode>() == 24);
const _: () = assert!(core::mem::size_of::<ModeJudge>() == 28);
const _: () = assert!(core::mem::size_of::<JudgeCard>() == 160);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_map_is_consistent() {
        assert_eq!(CHANNEL_NAMES[ch::KNEE_POS], "knee_pos");
        assert_eq!(CHANNEL_NAMES[ch::IMU_THIGH + ch::GYRO_Y], "thigh_gyro_y");
        assert_eq!(CHANNEL_NAMES[ch::LC_FZ], "lc_fz");
        assert_eq!(CHANNEL_NAMES[ch::LC_MY], "lc_my");
        let mut names = CHANNEL_NAMES.to_vec();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), N_CHANNELS, "channel names are unique");
    }

    #[test]
    fn impedance_command_torque() {
        let c = JointCommand::impedance(0.5, 0.0, 100.0, 2.0, 1.0);
        // 1 + 100 * (0.5 - 0.3) + 2 * (0 - 1) = 19
        let t = c.torque_at(0.3, 1.0).expect("known mode");
        assert!((t - 19.0).abs() < 1e-4);
        assert_eq!(JointCommand::torque(-3.0).torque_at(1.0, 5.0), Some(-3.0));
        let bad = JointCommand {
            mode: 9,
            ..Default::default()
        };
        assert_eq!(bad.torque_at(0.0, 0.0), None);
    }

    #[test]
    fn wire_enums_roundtrip() {
        for m in Mode::WALKING {
            assert_eq!(Mode::from_u8(m as u8), m);
        }
        assert_eq!(SystemState::from_u8(200), SystemState::Fault);
        assert_eq!(CommandSource::from_u8(2), CommandSource::Tcn);
        for k in FaultKind::ALL {
            assert_eq!(FaultKind::from_u8(k as u8), Some(k));
        }
        assert_eq!(FaultKind::from_u8(99), None);
        assert_eq!(StateReason::from_u8(4), StateReason::RestartIntensity);
    }
}
