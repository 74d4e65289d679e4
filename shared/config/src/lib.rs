//! The rt-config schema.
//!
//! One TOML file per deployment (`rt-config/sim.toml`, …) holds every tunable: timing, the user's
//! body mass, phase thresholds, limits, the safe law, the impedance controller's gains, the
//! simulator, and the process table with priorities. Loading refuses unknown keys and out-of-range
//! values; every error names the file, the key and what is allowed, so a typo cannot silently
//! fall back to a default on a leg someone is wearing.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use osl_control::impedance::ImpedanceParams;
pub use osl_control::tcn_law::TcnLawParams;
use osl_control::tcn_law::phase::PhaseThresholds;

pub mod hw;

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{file}: cannot read: {source}")]
    Read {
        /// The file.
        file: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// TOML syntax error, unknown key, wrong type or missing key.
    #[error("{file}: key `{key}`: {msg}")]
    Parse {
        /// The file.
        file: PathBuf,
        /// Dotted path of the offending key (`.` for the top level).
        key: String,
        /// What is wrong.
        msg: String,
    },
    /// A value outside its allowed range.
    #[error("{file}: key `{key}` = {value} is out of range (allowed: {allowed})")]
    Range {
        /// The file.
        file: PathBuf,
        /// Dotted path of the key.
        key: String,
        /// The value found.
        value: String,
        /// The allowed range or set.
        allowed: String,
    },
}

/// Which policy `osl-infer` runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Policy {
    /// The finite-state impedance controller (baseline, demonstrator).
    Impedance,
    /// The paper's TCN controller.
    Tcn,
}

impl Policy {
    /// The name used in configs, CLIs and the run summary.
    pub fn as_str(self) -> &'static str {
        match self {
            Policy::Impedance => "impedance",
            Policy::Tcn => "tcn",
        }
    }
}

/// `[system]`: timing and identity of the stack.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SystemCfg {
    /// Control period, ms (1..=100; the models are trained at 10).
    pub period_ms: f64,
    /// How long after publishing a frame hwio waits for the matching command, ms.
    pub command_deadline_ms: f64,
    /// iceoryx2 stack prefix (overridable with `--prefix`).
    pub prefix: String,
    /// Policy run by osl-infer (overridable with `--policy`).
    pub policy: Policy,
    /// hwio treats the supervisor's state as lost (safe law) when older than this, ms.
    pub supervisor_state_timeout_ms: f64,
    /// How long the supervisor waits for each process to report ready, ms.
    pub ready_timeout_ms: f64,
    /// How often services publish their status, in cycles.
    pub status_every_cycles: u32,
    /// Fraction of the command deadline after which hwio takes the hot standby's command for a
    /// frame the live inference channel has not answered (0.1 ..= 0.9).
    pub standby_failover_frac: f64,
    /// Torque difference, Nm, at either joint between the live and the hot standby's commands
    /// for one frame beyond which the channels disagree and neither is applied (0: not
    /// compared; 0 ..= 50). See `osl_control::plausibility::ChannelAgreement`.
    pub standby_agreement_tol_nm: f64,
    /// Compared frames after a channel starts or skips a frame during which the channels may
    /// differ while their histories refill (1 ..= 10000).
    pub standby_resync_cycles: u32,
    /// How long osl-infer waits for a frame before it wakes anyway (to keep its status going
    /// while no frames come), ms.
    pub infer_idle_wake_ms: f64,
    /// Blocks of each size class (64 B, 256 B, 1 KiB, 4 KiB, 16 KiB) in the allocation pool of
    /// each process's 10 ms thread (`osl_rt::rt_alloc`); a class that runs dry falls back to the
    /// system allocator, which the no-allocation test catches.
    pub rt_pool_blocks: [u32; 5],
}

/// `[user]`: the person wearing the leg.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UserCfg {
    /// Body mass, kg (scales torques; the models' labels are Nm/kg).
    pub body_mass_kg: f64,
    /// Height, m.
    pub height_m: f64,
}

/// `[phase]`: the load-cell phase machine of the TCN controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhaseCfg {
    /// Stance is entered when the axial load rises above this fraction of body weight.
    pub stance_entry_frac_bw: f64,
    /// Swing is entered when the axial load falls below this fraction of body weight.
    pub swing_entry_frac_bw: f64,
    /// Minimum time in a phase before the next transition, ms.
    pub min_dwell_ms: f64,
}

impl PhaseCfg {
    /// The thresholds as the TCN law's phase machine takes them (see
    /// `osl_control::tcn_law::phase` for how the overlapping pair is interpreted).
    pub fn thresholds(&self) -> PhaseThresholds {
        PhaseThresholds {
            stance_entry_frac_bw: self.stance_entry_frac_bw as f32,
            swing_entry_frac_bw: self.swing_entry_frac_bw as f32,
            min_dwell_s: (self.min_dwell_ms * 1e-3) as f32,
        }
    }
}

/// Limits of one joint, enforced by hwio's gate whatever the command's source.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointLimitsCfg {
    /// Largest torque magnitude, Nm.
    pub torque_nm: f64,
    /// Largest velocity set-point magnitude; beyond it torque that accelerates further is cut, rad/s.
    pub velocity_rad_s: f64,
    /// Smallest angle (position set-points are clamped into the range), rad.
    pub angle_min_rad: f64,
    /// Largest angle, rad.
    pub angle_max_rad: f64,
    /// Largest stiffness gain, Nm/rad.
    pub kp_max: f64,
    /// Largest damping gain, Nm·s/rad.
    pub kd_max: f64,
}

/// `[limits]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsCfg {
    /// Knee.
    pub knee: JointLimitsCfg,
    /// Ankle.
    pub ankle: JointLimitsCfg,
}

/// `[safe_law]`: what hwio applies when no valid command arrives (docs/architecture.md §4.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafeLawCfg {
    /// Knee flexion damping per kg of body mass, Nm·s/rad/kg (resists flexion; supports the user).
    pub knee_flexion_damping_per_kg: f64,
    /// Knee extension damping per kg, Nm·s/rad/kg (small: do not fight the user straightening up).
    pub knee_extension_damping_per_kg: f64,
    /// Ankle stiffness toward neutral per kg, Nm/rad/kg.
    pub ankle_stiffness_per_kg: f64,
    /// Ankle damping per kg, Nm·s/rad/kg.
    pub ankle_damping_per_kg: f64,
    /// Cycles over which the torque moves from the last applied command to the safe law.
    pub ramp_cycles: u32,
    /// Knee stiffness toward full extension while the foot is loaded, Nm/rad/kg (0: damping
    /// only). Loaded means an axial load above `phase.stance_entry_frac_bw`.
    #[serde(default)]
    pub knee_stance_stiffness_per_kg: f64,
    /// Knee stiffness toward full extension while the foot is unloaded, Nm/rad/kg (0: damping
    /// only).
    #[serde(default)]
    pub knee_swing_stiffness_per_kg: f64,
    /// Knee flexion damping while the foot is unloaded, Nm·s/rad/kg (absent: the flexion
    /// damping of stance). Low lets the swing knee flex as a passive knee's does.
    #[serde(default)]
    pub knee_swing_flexion_damping_per_kg: Option<f64>,
    /// Ankle equilibrium while the foot is unloaded, rad (dorsiflexion +; 0: neutral, as in
    /// stance). A toe held up clears the ground in swing.
    #[serde(default)]
    pub ankle_swing_angle_rad: f64,
    /// After a missed deadline, how many consecutive cycles hwio keeps following the last
    /// applied command before the safe law: the swing set-point advanced along its velocity, the
    /// feed-forward torque fading to zero (0: the safe law at once). Held cycles are not counted
    /// by the supervisor's miss latch (docs/supervision.md, "A missed cycle").
    #[serde(default)]
    pub hold_on_miss_cycles: u32,
}

/// `[sensor_check]`: what hwio takes for a broken sensor (the gate's `[limits]` judge
/// commands, these judge the frame). Load bounds are in body weights of `[user]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorCheckCfg {
    /// Margin beyond each joint's `[limits]` angle range before an angle reading is implausible, rad.
    pub angle_margin_rad: f64,
    /// Largest plausible joint velocity magnitude, rad/s.
    pub velocity_rad_s: f64,
    /// Largest plausible change of a joint velocity from one frame to the next, rad/s.
    pub velocity_step_rad_s: f64,
    /// Smallest plausible axial load (tension is negative), body weights.
    pub axial_load_min_bw: f64,
    /// Largest plausible axial load, body weights.
    pub axial_load_max_bw: f64,
    /// Largest plausible rise of the axial load into compression in one frame, body weights.
    pub axial_load_step_bw: f64,
    /// Frames with bit-identical channels after which a device counts as stuck.
    pub stuck_cycles: u32,
    /// Largest plausible magnitude of the median axial load while the foot is off the ground,
    /// body weights; beyond it the load cell's zero counts as moved
    /// (`osl_control::plausibility::LoadZeroCheck`; 0: not checked).
    #[serde(default)]
    pub load_zero_tol_bw: f64,
    /// Unloaded phases in a row whose median is beyond `load_zero_tol_bw` before the zero counts
    /// as moved.
    #[serde(default = "default_load_zero_phases")]
    pub load_zero_phases: u32,
}

fn default_load_zero_phases() -> u32 {
    1
}

/// Largest subscriber buffer any topic allows (`osl_ipc::topic::LOGGER_BUFFER`, checked by a
/// test of osl-svc, which sees both crates).
pub const MAX_SUBSCRIBER_BUFFER: u32 = 256;

/// `[ipc]`: how many unread samples the control path's subscribers keep. Only the newest sample
/// matters to control; a deeper buffer rides out a reader that was descheduled (the supervisor
/// reads every trace), a shallower one drops stale samples sooner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IpcCfg {
    /// osl-infer's subscriber to the sensor frames.
    pub frame_buffer: u32,
    /// hwio's subscriber to each command channel.
    pub command_buffer: u32,
    /// hwio's and osl-infer's subscribers to the supervisor state.
    pub state_buffer: u32,
    /// The supervisor's subscriber to the services' status.
    pub status_buffer: u32,
    /// The supervisor's subscriber to hwio's cycle traces (it must see every cycle's verdict).
    pub trace_buffer: u32,
}

/// `[frozen]`: the frozen-command detector (`osl_control::plausibility::FrozenDetector`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrozenCfg {
    /// Cycles a command may stay bit-identical around a stance/swing transition.
    pub cycles: u32,
    /// Cycles a command may stay bit-identical after a landing, and a torque-mode or
    /// moving-target command at all.
    pub landing_cycles: u32,
}

/// `[sim]`: the simulator behind `osl-hwio --backend sim`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimCfg {
    /// Seed of everything random (subject's gait, circuit parameters, sensor noise).
    pub seed: u64,
    /// Sensor noise on or off.
    pub noise: bool,
    /// A participant of the paper's deployment protocol (`AB01`, `AB02`, `AB03`, `TF01`, see
    /// `osl_sim::protocol`) instead of the demo subject; needs `condition`, and `[user]` must
    /// hold the participant's mass and height (the controllers scale by them).
    #[serde(default)]
    pub participant: Option<String>,
    /// A protocol condition (`lw-0.6`, `ra-9.2`, `rd-12.4`, `stairs-intact-prosthetic`, …)
    /// walked once instead of the repeating demo circuit; needs `participant`.
    #[serde(default)]
    pub condition: Option<String>,
    /// The sensor model (docs/judge.md): `clockless` (the default: out-of-plane axes from a sway
    /// process, and every sensor error a real leg has) or `legacy` (out-of-plane axes are
    /// functions of the gait phase; what the models before the clockless retraining saw).
    #[serde(default)]
    pub sensors: SensorModel,
    /// Trips and missed steps count as falls (the user catches themselves, the leg is reset)
    /// instead of only being scored. Default true.
    #[serde(default = "default_true")]
    pub trips_fall: bool,
}

fn default_true() -> bool {
    true
}

/// `[sim] sensors`: which sensor model the simulator runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SensorModel {
    /// Out-of-plane axes as functions of the gait phase, white noise, constant biases.
    Legacy,
    /// Out-of-plane axes from a sway process; bias walk, scale, clipping, drift, crosstalk,
    /// encoder latency (`osl_sim::sensors`).
    #[default]
    Clockless,
}

#[cfg(feature = "sim")]
impl SimCfg {
    /// Sets this table's noise, sensor model and trip rule on `sc`.
    pub fn apply(&self, sc: &mut osl_sim::SimConfig) {
        sc.noise = self.noise;
        sc.clockless_sensors = self.sensors == SensorModel::Clockless;
        sc.trips_fall = self.trips_fall;
    }

    /// The protocol participant and condition, when both are set and valid (checked by
    /// [`RtConfig::validate`]).
    pub fn protocol(
        &self,
    ) -> Option<(osl_sim::protocol::Participant, osl_sim::protocol::Condition)> {
        let name = self.participant.as_deref()?;
        let p = osl_sim::protocol::cohort()
            .into_iter()
            .find(|p| p.name == name)?;
        let c = osl_sim::protocol::Condition::parse(self.condition.as_deref()?)?;
        Some((p, c))
    }
}

/// Real-time settings of one process.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessRtCfg {
    /// SCHED_FIFO priority 1..=98; absent for normal scheduling.
    pub fifo_priority: Option<u8>,
    /// CPUs to pin the process's control thread to; empty for no pinning.
    #[serde(default)]
    pub cpus: Vec<usize>,
    /// `mlockall` the process.
    #[serde(default)]
    pub lock_memory: bool,
    /// Hold a PM QoS request keeping CPU wake-up latency at or below this many µs (0: idle by
    /// polling); absent to leave the idle states alone.
    #[serde(default)]
    pub cpu_latency_us: Option<u32>,
}

/// How a control-path process waits for its input (docs/architecture.md §2): `wait = { mode =
/// "event" }` (the default) or `wait = { mode = "poll", lead_us = 150, window_us = 500 }`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case", deny_unknown_fields)]
pub enum WaitCfg {
    /// Sleep on the input's event until it arrives: the kernel wakes the process each time.
    #[default]
    Event,
    /// Sleep (on the event, so an early input still wakes it) until `lead_us` before the input
    /// is due, then poll for it until `window_us` after; a later input is waited for on the
    /// event. osl-infer expects the frame where the latest frames' times put it; osl-hwio
    /// expects the command as soon after the frame as the recent answers came.
    Poll {
        /// Polling starts this long before the input is due, µs (covers the wake-up's latency).
        lead_us: u32,
        /// Polling stops this long after it was due, µs.
        window_us: u32,
        /// osl-infer only: when the window opens, run this many warm ticks of the policy
        /// (`ControlPolicy::warm`; 0: none) so the frame's tick finds weights, code and its
        /// own state in cache; `lead_us` must then cover them (about one tick each).
        #[serde(default)]
        warm_ticks: u8,
    },
}

/// When the supervisor considers a started process ready.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReadyCondition {
    /// It published a `ServiceStatus` in state Ready (its ports exist and its peers are connected).
    Status,
}

/// What the supervisor does when the process exits unexpectedly or hangs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RestartPolicy {
    /// Stop the whole stack and report the failure.
    Never,
    /// Restart this process alone (one-for-one), within `[supervisor]`'s restart intensity; the
    /// system is SAFE meanwhile and re-arms only in a safe posture.
    Permanent,
}

/// `[supervisor]`: watchdog, miss latch, restart intensity and re-arm rules (docs/architecture.md §4.6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorCfg {
    /// SAFE latches after this many consecutive refused or missing commands.
    pub latch_consecutive_misses: u32,
    /// ... or after more than `latch_window_misses` of them within this window, ms.
    pub latch_window_ms: f64,
    /// Misses tolerated within `latch_window_ms` (more latch SAFE).
    pub latch_window_misses: u32,
    /// A process whose progress (heartbeat; hwio: cycle trace) has not advanced for this long is
    /// hung and is killed (and restarted per its policy), ms.
    pub progress_timeout_ms: f64,
    /// At most this many restarts ...
    pub restart_intensity: u32,
    /// ... within this period, s; one more puts the system in FAULT (safe law, no re-arm).
    pub restart_period_s: f64,
    /// Re-arm needs healthy processes and acceptable commands for this long, ms.
    pub rearm_hold_ms: f64,
    /// Re-arm at a landing: the foot unloaded (axial load below this fraction of body weight),
    /// then loaded past `phase.stance_entry_frac_bw` ...
    pub rearm_max_load_frac_bw: f64,
    /// ... within this long after that crossing, ms ...
    pub rearm_landing_window_ms: f64,
    /// ... or standing still: |knee velocity| and |ankle velocity| below this for the hold, rad/s.
    pub rearm_still_vel_rad_s: f64,
    /// How often the state is republished when nothing changes, ms (below hwio's
    /// `system.supervisor_state_timeout_ms`).
    pub state_period_ms: f64,
    /// Grace between SIGTERM and SIGKILL when stopping a process, ms.
    pub stop_grace_ms: f64,
}

impl Default for SupervisorCfg {
    fn default() -> Self {
        SupervisorCfg {
            latch_consecutive_misses: 2,
            latch_window_ms: 1000.0,
            latch_window_misses: 3,
            progress_timeout_ms: 300.0,
            restart_intensity: 3,
            restart_period_s: 30.0,
            rearm_hold_ms: 200.0,
            rearm_max_load_frac_bw: 0.05,
            rearm_landing_window_ms: 50.0,
            rearm_still_vel_rad_s: 0.2,
            state_period_ms: 50.0,
            stop_grace_ms: 3000.0,
        }
    }
}

/// `[faults]`: the fault-injection hooks of the services.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FaultsCfg {
    /// Hooks listen for `osl-fault` requests. Refused unless hwio runs the simulator.
    pub enabled: bool,
}

/// What a process is to the supervisor (which extra arguments it gets).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProcessRole {
    /// Owns the clock and the actuators (osl-hwio); a timed run passes it `--cycles`.
    Hwio,
    /// Runs the policy (osl-infer); `--policy` is passed to it.
    Infer,
    /// Anything else.
    Other,
}

/// One `[[process]]` entry: a service the supervisor starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessCfg {
    /// Name (also its iceoryx2 node name), e.g. `osl-hwio`.
    pub name: String,
    /// Executable; a bare name is looked up beside the supervisor's own executable.
    pub command: String,
    /// Extra arguments.
    #[serde(default)]
    pub args: Vec<String>,
    /// Role.
    pub role: ProcessRole,
    /// Start order, ascending; stopped in reverse.
    pub start_order: u32,
    /// Readiness condition.
    pub ready: ReadyCondition,
    /// Restart policy.
    pub restart: RestartPolicy,
    /// Names of processes that must be running (and ready) before this one starts; they must
    /// have a smaller `start_order`.
    #[serde(default)]
    pub depends_on: Vec<String>,
    /// Real-time settings.
    #[serde(default)]
    pub rt: ProcessRtCfg,
    /// How it waits for its input on the 10 ms path (hwio and infer only).
    #[serde(default)]
    pub wait: WaitCfg,
    /// Whether the leg depends on it (the default). `false` (role `other` only): its failure to
    /// start, crash or hang never changes the system state; it is restarted on a restart budget
    /// of its own, not waited for when re-arming, and given up on (the stack goes on without
    /// it) when that budget runs out.
    #[serde(default = "critical_default")]
    pub critical: bool,
}

fn critical_default() -> bool {
    true
}

/// How osl-infer runs the networks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelExec {
    /// One new sample per tick through tract-pulse (cached convolution state).
    Streaming,
    /// The whole 187-sample window every tick (the reference; ~25x the cost).
    FullWindow,
}

/// `[models]`: where the TCN policy's ONNX files and cards are, and how they run. Relative
/// paths are relative to the directory of the config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelsCfg {
    /// Stance model.
    pub stance_onnx: PathBuf,
    /// Its card.
    pub stance_card: PathBuf,
    /// Swing model.
    pub swing_onnx: PathBuf,
    /// Its card.
    pub swing_card: PathBuf,
    /// Execution mode.
    pub exec: ModelExec,
    /// Compute budget of one policy tick (both networks and the law), ms; a tick over it is
    /// counted and reported as a compute overrun (the command is still sent: hwio's deadline
    /// decides whether it is used).
    pub compute_deadline_ms: f64,
}

impl Default for ModelsCfg {
    fn default() -> Self {
        ModelsCfg {
            stance_onnx: "../models/stance.onnx".into(),
            stance_card: "../models/stance.card.toml".into(),
            swing_onnx: "../models/swing.onnx".into(),
            swing_card: "../models/swing.card.toml".into(),
            exec: ModelExec::Streaming,
            compute_deadline_ms: 2.0,
        }
    }
}

impl ModelsCfg {
    /// `p` resolved against the directory of `config_file` when relative.
    pub fn resolve(config_file: &Path, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            config_file
                .parent()
                .unwrap_or_else(|| Path::new("."))
                .join(p)
        }
    }

    /// Every model path resolved against the directory of `config_file`, for a copy of the
    /// config written somewhere else (a relative path would then point elsewhere).
    pub fn anchor(&mut self, config_file: &Path) {
        for p in [
            &mut self.stance_onnx,
            &mut self.stance_card,
            &mut self.swing_onnx,
            &mut self.swing_card,
        ] {
            *p = Self::resolve(config_file, p);
        }
    }
}

/// A whole deployment configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtConfig {
    /// `[system]`.
    pub system: SystemCfg,
    /// `[user]`.
    pub user: UserCfg,
    /// `[phase]`.
    pub phase: PhaseCfg,
    /// `[limits]`.
    pub limits: LimitsCfg,
    /// `[safe_law]`.
    pub safe_law: SafeLawCfg,
    /// `[sim]`: needed only when hwio runs the simulated backend.
    #[serde(default)]
    pub sim: Option<SimCfg>,
    /// `[sensor_check]`: hwio's plausibility limits on the sensor frame.
    pub sensor_check: SensorCheckCfg,
    /// `[frozen]`: when a command that stopped changing is refused.
    pub frozen: FrozenCfg,
    /// `[ipc]`: subscriber buffers of the control path.
    pub ipc: IpcCfg,
    /// `[impedance]`: the impedance controller's parameters.
    pub impedance: ImpedanceParams,
    /// `[tcn_law]`: the TCN controller's stance damping and swing gains.
    pub tcn_law: TcnLawParams,
    /// `[supervisor]` (defaults when absent).
    #[serde(default)]
    pub supervisor: SupervisorCfg,
    /// `[faults]` (hooks off when absent).
    #[serde(default)]
    pub faults: FaultsCfg,
    /// `[models]`: the TCN policy's networks (optional; defaults to the shipped `models/`).
    #[serde(default)]
    pub models: ModelsCfg,
    /// `[[process]]`: the process table.
    #[serde(rename = "process")]
    pub processes: Vec<ProcessCfg>,
    /// `[hw]`: the real leg's devices (only for `osl-hwio --backend can` and `--backend dephy`).
    #[serde(default)]
    pub hw: Option<hw::HwCfg>,
    /// `[bridge]`: the live view for a laptop (`osl-bridge`; defaults when absent).
    #[serde(default)]
    pub bridge: BridgeCfg,
    /// `[envelope]`: hwio's output-envelope check (off when absent).
    #[serde(default)]
    pub envelope: Option<EnvelopeCfg>,
    /// The table `[envelope] file` names, read and checked when the config loads.
    #[serde(skip)]
    pub envelope_table: Option<osl_control::envelope::EnvelopeTable>,
}

/// `[envelope]`: the output envelope (`osl_control::envelope`), what the policy may ask for in a
/// sensed state, learned from the demonstrations by `osl-ml envelope`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvelopeCfg {
    /// The table (JSON), relative to the config file.
    pub file: PathBuf,
    /// How far outside a cell's range a joint's torque may be, Nm/kg.
    pub tol_nm_per_kg: f64,
    /// Cycles in a row outside before the command is refused.
    pub cycles: u32,
}

/// `[bridge]`: what `osl-bridge` serves (Foxglove's WebSocket protocol, read-only) and to whom.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BridgeCfg {
    /// Address to listen on. Loopback unless the deployment decides otherwise.
    pub address: String,
    /// TCP port (0: any free port; the bridge reports the one it got).
    pub port: u16,
    /// Messages queued per client before the oldest are dropped: a slow client loses messages,
    /// it never holds the bus back.
    pub backlog: usize,
    /// Largest rate per topic, Hz (topic name → rate); a topic not listed is served at the rate
    /// it is published.
    pub rate_hz: std::collections::BTreeMap<String, f64>,
    /// A file holding the token clients must present (`?token=…` or `Authorization: Bearer`),
    /// relative to this config file. Required for an address that is not loopback; the token
    /// itself stays out of the config (configs are copied into recordings and reports).
    pub token_file: Option<PathBuf>,
    /// Clients served at once; one more is refused.
    pub max_clients: usize,
}

/// Shortest token `[bridge] token_file` may hold.
pub const MIN_TOKEN_LEN: usize = 16;

impl BridgeCfg {
    /// The token of `token_file` (resolved against `config_file`), checked: `None` when no file
    /// is named. Errors say which file and why.
    pub fn token(&self, config_file: &Path) -> Result<Option<String>, String> {
        let Some(f) = &self.token_file else {
            return Ok(None);
        };
        let path = ModelsCfg::resolve(config_file, f);
        let text = std::fs::read_to_string(&path)
            .map_err(|e| format!("reading the token file {}: {e}", path.display()))?;
        let t = text.trim();
        if t.len() < MIN_TOKEN_LEN
            || !t
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b"-._~".contains(&b))
        {
            return Err(format!(
                "{} must hold one token of at least {MIN_TOKEN_LEN} characters from A-Z a-z 0-9                  - . _ ~ (e.g. `openssl rand -hex 16`)",
                path.display()
            ));
        }
        Ok(Some(t.to_string()))
    }
}

impl Default for BridgeCfg {
    fn default() -> Self {
        BridgeCfg {
            address: "127.0.0.1".into(),
            port: 8765,
            backlog: 1024,
            rate_hz: std::collections::BTreeMap::new(),
            token_file: None,
            max_clients: 4,
        }
    }
}

/// How deep `extends` may chain (a loop is refused long before).
const MAX_EXTENDS: usize = 8;

/// The tables of `file` and of every base it extends, base first, each without `extends`.
fn layers(
    text: &str,
    file: &Path,
    depth: usize,
) -> Result<Vec<(PathBuf, toml::Table)>, ConfigError> {
    let parse_err = |msg: String, key: &str| ConfigError::Parse {
        file: file.to_path_buf(),
        key: key.into(),
        msg,
    };
    let mut table: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| parse_err(e.to_string().trim().replace('\n', " "), "."))?;
    let Some(base) = table.remove("extends") else {
        return Ok(vec![(file.to_path_buf(), table)]);
    };
    let Some(base) = base.as_str() else {
        return Err(parse_err(
            "expected a file name (a string), e.g. extends = \"sim.toml\"".into(),
            "extends",
        ));
    };
    if depth >= MAX_EXTENDS {
        return Err(ConfigError::Range {
            file: file.to_path_buf(),
            key: "extends".into(),
            value: format!("{base:?}"),
            allowed: format!("at most {MAX_EXTENDS} files in a chain of extends (is it a loop?)"),
        });
    }
    let base_path = ModelsCfg::resolve(file, Path::new(base));
    let base_text = std::fs::read_to_string(&base_path).map_err(|source| ConfigError::Read {
        file: base_path.clone(),
        source,
    })?;
    let mut all = layers(&base_text, &base_path, depth + 1)?;
    all.push((file.to_path_buf(), table));
    Ok(all)
}

/// Merges `over` into `base`: tables key by key, anything else replaced whole.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// The file of `layers` (the last first) that sets `key` (a dotted path as the errors spell
/// it, `process[2].name` included): the deepest table on the path that a layer has decides.
fn origin(layers: &[(PathBuf, toml::Table)], key: &str) -> Option<PathBuf> {
    let parts: Vec<&str> = key
        .split('.')
        .map(|p| p.split('[').next().unwrap_or(p))
        .filter(|p| !p.is_empty())
        .collect();
    let depth_in = |t: &toml::Table| {
        let mut t = t;
        let mut d = 0;
        for p in &parts {
            match t.get(*p) {
                Some(toml::Value::Table(next)) => {
                    t = next;
                    d += 1;
                }
                Some(_) => return d + 1,
                None => return d,
            }
        }
        d
    };
    let best = layers.iter().map(|(_, t)| depth_in(t)).max()?;
    if best == 0 {
        return None;
    }
    layers
        .iter()
        .rev()
        .find(|(_, t)| depth_in(t) == best)
        .map(|(f, _)| f.clone())
}

struct Checker<'a> {
    file: &'a Path,
}

impl Checker<'_> {
    fn range(&self, key: &str, v: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
        if v.is_finite() && v >= lo && v <= hi {
            Ok(())
        } else {
            Err(ConfigError::Range {
                file: self.file.to_path_buf(),
                key: key.to_string(),
                value: v.to_string(),
                allowed: format!("{lo} ..= {hi}"),
            })
        }
    }

    fn fail(&self, key: &str, value: impl ToString, allowed: impl ToString) -> ConfigError {
        ConfigError::Range {
            file: self.file.to_path_buf(),
            key: key.to_string(),
            value: value.to_string(),
            allowed: allowed.to_string(),
        }
    }
}

impl RtConfig {
    /// Reads and validates `path`, with the base files it `extends`.
    pub fn load(path: &Path) -> Result<RtConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            file: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses and validates `text` as the contents of `file` (a relative `extends` is resolved
    /// against `file`'s directory; `file` names the errors).
    ///
    /// A file may start with `extends = "base.toml"`: the base is loaded first (it may extend
    /// another), then this file's tables are merged over it key by key; a value that is not a
    /// table (a number, a string, an array such as `[[process]]`) replaces the base's whole.
    /// Errors name the file that set the offending key.
    pub fn parse(text: &str, file: &Path) -> Result<RtConfig, ConfigError> {
        let layers = layers(text, file, 0)?;
        let mut merged = toml::Table::new();
        for (_, t) in &layers {
            merge(&mut merged, t.clone());
        }
        let origin = |key: &str| origin(&layers, key).unwrap_or_else(|| file.to_path_buf());
        let cfg: RtConfig =
            serde_path_to_error::deserialize(toml::Value::Table(merged)).map_err(|e| {
                let key = e.path().to_string();
                ConfigError::Parse {
                    file: origin(&key),
                    key,
                    msg: e.into_inner().message().trim().to_string(),
                }
            })?;
        cfg.validate(file).map_err(|e| match e {
            ConfigError::Range {
                key,
                value,
                allowed,
                ..
            } => ConfigError::Range {
                file: origin(&key),
                key,
                value,
                allowed,
            },
            other => other,
        })?;
        let mut cfg = cfg;
        if let Some(e) = &cfg.envelope {
            let key = "envelope.file";
            let path = ModelsCfg::resolve(file, &e.file);
            let table = std::fs::read_to_string(&path)
                .map_err(|err| err.to_string())
                .and_then(|t| {
                    serde_json::from_str::<osl_control::envelope::EnvelopeTable>(&t)
                        .map_err(|err| err.to_string())
                })
                .and_then(|t| t.validate().map(|_| t))
                .map_err(|why| ConfigError::Range {
                    file: origin(key),
                    key: key.into(),
                    value: format!("{} ({why})", path.display()),
                    allowed: "a readable envelope table (osl-ml envelope)".into(),
                })?;
            cfg.envelope_table = Some(table);
        }
        Ok(cfg)
    }

    /// Checks every range and cross-field rule.
    pub fn validate(&self, file: &Path) -> Result<(), ConfigError> {
        let c = Checker { file };
        let s = &self.system;
        c.range("system.period_ms", s.period_ms, 1.0, 100.0)?;
        c.range(
            "system.command_deadline_ms",
            s.command_deadline_ms,
            0.1,
            s.period_ms * 0.9,
        )
        .map_err(|_| {
            c.fail(
                "system.command_deadline_ms",
                s.command_deadline_ms,
                format!("0.1 ..= {} (90 % of system.period_ms)", s.period_ms * 0.9),
            )
        })?;
        if s.prefix.is_empty()
            || s.prefix.len() > 24
            || !s
                .prefix
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
        {
            return Err(c.fail(
                "system.prefix",
                format!("{:?}", s.prefix),
                "1 to 24 of [A-Za-z0-9_-]",
            ));
        }
        c.range(
            "system.supervisor_state_timeout_ms",
            s.supervisor_state_timeout_ms,
            10.0,
            10_000.0,
        )?;
        c.range(
            "system.ready_timeout_ms",
            s.ready_timeout_ms,
            100.0,
            120_000.0,
        )?;
        c.range(
            "system.status_every_cycles",
            f64::from(s.status_every_cycles),
            1.0,
            1000.0,
        )?;
        c.range(
            "system.standby_failover_frac",
            s.standby_failover_frac,
            0.1,
            0.9,
        )?;
        c.range(
            "system.standby_agreement_tol_nm",
            s.standby_agreement_tol_nm,
            0.0,
            50.0,
        )?;
        c.range(
            "system.standby_resync_cycles",
            f64::from(s.standby_resync_cycles),
            1.0,
            10_000.0,
        )?;
        c.range(
            "system.infer_idle_wake_ms",
            s.infer_idle_wake_ms,
            s.period_ms,
            1000.0,
        )?;
        for (i, n) in s.rt_pool_blocks.iter().enumerate() {
            c.range(
                &format!("system.rt_pool_blocks[{i}]"),
                f64::from(*n),
                0.0,
                65_536.0,
            )?;
        }
        c.range(
            "models.compute_deadline_ms",
            self.models.compute_deadline_ms,
            0.05,
            s.period_ms * 0.9,
        )?;
        c.range("user.body_mass_kg", self.user.body_mass_kg, 30.0, 200.0)?;
        c.range("user.height_m", self.user.height_m, 1.0, 2.3)?;
        let p = &self.phase;
        c.range(
            "phase.stance_entry_frac_bw",
            p.stance_entry_frac_bw,
            0.02,
            1.0,
        )?;
        c.range(
            "phase.swing_entry_frac_bw",
            p.swing_entry_frac_bw,
            0.02,
            1.0,
        )?;
        c.range("phase.min_dwell_ms", p.min_dwell_ms, 0.0, 500.0)?;
        // The cross-field rule of the phase machine (the ranges above are the same as its own).
        let to_range = |e: osl_control::impedance::ParamError| ConfigError::Range {
            file: file.to_path_buf(),
            key: e.key,
            value: e.value.to_string(),
            allowed: e.allowed,
        };
        p.thresholds().validate().map_err(to_range)?;
        for (name, l) in [("knee", &self.limits.knee), ("ankle", &self.limits.ankle)] {
            let k = |f: &str| format!("limits.{name}.{f}");
            c.range(&k("torque_nm"), l.torque_nm, 1.0, 300.0)?;
            c.range(&k("velocity_rad_s"), l.velocity_rad_s, 0.5, 40.0)?;
            c.range(&k("angle_min_rad"), l.angle_min_rad, -1.6, 0.5)?;
            c.range(
                &k("angle_max_rad"),
                l.angle_max_rad,
                l.angle_min_rad + 0.1,
                2.6,
            )?;
            c.range(&k("kp_max"), l.kp_max, 0.0, 5000.0)?;
            c.range(&k("kd_max"), l.kd_max, 0.0, 200.0)?;
        }
        let sl = &self.safe_law;
        c.range(
            "safe_law.knee_flexion_damping_per_kg",
            sl.knee_flexion_damping_per_kg,
            0.01,
            2.0,
        )?;
        c.range(
            "safe_law.knee_extension_damping_per_kg",
            sl.knee_extension_damping_per_kg,
            0.0,
            2.0,
        )?;
        c.range(
            "safe_law.ankle_stiffness_per_kg",
            sl.ankle_stiffness_per_kg,
            0.0,
            20.0,
        )?;
        c.range(
            "safe_law.ankle_damping_per_kg",
            sl.ankle_damping_per_kg,
            0.0,
            2.0,
        )?;
        c.range(
            "safe_law.knee_stance_stiffness_per_kg",
            sl.knee_stance_stiffness_per_kg,
            0.0,
            10.0,
        )?;
        c.range(
            "safe_law.knee_swing_stiffness_per_kg",
            sl.knee_swing_stiffness_per_kg,
            0.0,
            5.0,
        )?;
        if let Some(d) = sl.knee_swing_flexion_damping_per_kg {
            c.range("safe_law.knee_swing_flexion_damping_per_kg", d, 0.0, 2.0)?;
        }
        c.range(
            "safe_law.ankle_swing_angle_rad",
            sl.ankle_swing_angle_rad,
            -0.2,
            0.3,
        )?;
        c.range(
            "safe_law.ramp_cycles",
            f64::from(sl.ramp_cycles),
            1.0,
            100.0,
        )?;
        c.range(
            "safe_law.hold_on_miss_cycles",
            f64::from(sl.hold_on_miss_cycles),
            0.0,
            10.0,
        )?;
        self.impedance.validate().map_err(|e| ConfigError::Range {
            file: file.to_path_buf(),
            key: e.key.clone(),
            value: e.value.to_string(),
            allowed: e.allowed.clone(),
        })?;
        self.tcn_law.validate().map_err(to_range)?;
        self.validate_checks(&c)?;
        if let Some(e) = &self.envelope {
            c.range("envelope.tol_nm_per_kg", e.tol_nm_per_kg, 0.0, 2.0)?;
            c.range("envelope.cycles", f64::from(e.cycles), 1.0, 100.0)?;
        }
        if let Some(h) = &self.hw {
            h.validate(&c)?;
        }
        if self.processes.is_empty() {
            return Err(c.fail("process", "an empty table", "at least one [[process]]"));
        }
        let hwio = self
            .processes
            .iter()
            .filter(|p| p.role == ProcessRole::Hwio)
            .count();
        if hwio != 1 {
            return Err(c.fail(
                "process[].role",
                format!("{hwio} processes with role \"hwio\""),
                "exactly one",
            ));
        }
        let infer = self
            .processes
            .iter()
            .filter(|p| p.role == ProcessRole::Infer)
            .count();
        if infer > 2 {
            return Err(c.fail(
                "process[].role",
                format!("{infer} processes with role \"infer\""),
                "at most two (the live one and a hot standby)",
            ));
        }
        for (i, pr) in self.processes.iter().enumerate() {
            let k = |f: &str| format!("process[{i}].{f}");
            if pr.name.is_empty() || pr.name.len() > 64 {
                return Err(c.fail(&k("name"), format!("{:?}", pr.name), "1 to 64 characters"));
            }
            if self.processes[..i].iter().any(|o| o.name == pr.name) {
                return Err(c.fail(
                    &k("name"),
                    format!("{:?}", pr.name),
                    "a name not used by another [[process]]",
                ));
            }
            if pr.command.is_empty() {
                return Err(c.fail(&k("command"), "\"\"", "a program name or path"));
            }
            if !pr.critical && pr.role != ProcessRole::Other {
                return Err(c.fail(
                    &k("critical"),
                    "false",
                    "true for hwio and infer (the leg depends on them); false only for role \"other\"",
                ));
            }
            if !pr.critical
                && self
                    .processes
                    .iter()
                    .any(|o| o.depends_on.contains(&pr.name))
            {
                return Err(c.fail(
                    &k("critical"),
                    "false",
                    "true: another process depends on it",
                ));
            }
            if let Some(prio) = pr.rt.fifo_priority {
                c.range(&k("rt.fifo_priority"), f64::from(prio), 1.0, 98.0)?;
            }
            if let Some(us) = pr.rt.cpu_latency_us {
                c.range(&k("rt.cpu_latency_us"), f64::from(us), 0.0, 10_000.0)?;
            }
            if let WaitCfg::Poll {
                lead_us,
                window_us,
                warm_ticks,
            } = pr.wait
            {
                if warm_ticks > 0 && pr.role != ProcessRole::Infer {
                    return Err(c.fail(
                        &k("wait.warm_ticks"),
                        warm_ticks.to_string(),
                        "0 except for role \"infer\" (only a policy has a tick to warm)",
                    ));
                }
                // Each is about a tick of CPU, every cycle.
                c.range(&k("wait.warm_ticks"), f64::from(warm_ticks), 0.0, 8.0)?;
                if pr.role == ProcessRole::Other {
                    return Err(c.fail(
                        &k("wait.mode"),
                        "\"poll\"",
                        "\"event\" for role \"other\" (only hwio and infer wait on the 10 ms path)",
                    ));
                }
                // Bounded: a window is CPU spent spinning every cycle.
                c.range(&k("wait.lead_us"), f64::from(lead_us), 0.0, 2000.0)?;
                c.range(&k("wait.window_us"), f64::from(window_us), 0.0, 2000.0)?;
            }
            for dep in &pr.depends_on {
                if !self.processes.iter().any(|o| &o.name == dep) {
                    return Err(c.fail(
                        &k("depends_on"),
                        format!("{dep:?}"),
                        "names of other [[process]] entries",
                    ));
                }
            }
        }
        for (i, pr) in self.processes.iter().enumerate() {
            let k = |f: &str| format!("process[{i}].{f}");
            if let Some(cycle) = self.depends_on_cycle(i) {
                return Err(c.fail(
                    &k("depends_on"),
                    format!("a dependency cycle {}", cycle.join(" -> ")),
                    "dependencies without cycles",
                ));
            }
            for dep in &pr.depends_on {
                let order = self.process(dep).map_or(0, |d| d.start_order);
                if order >= pr.start_order {
                    return Err(c.fail(
                        &k("depends_on"),
                        format!("{dep:?} (start_order {order})"),
                        format!(
                            "processes with a start_order below this one's ({})",
                            pr.start_order
                        ),
                    ));
                }
            }
        }
        self.validate_supervisor(&c)?;
        self.validate_protocol(&c)?;
        self.validate_bridge(&c)?;
        self.validate_faults(&c)?;
        self.validate_backend_hw(&c)
    }

    fn validate_bridge(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        let b = &self.bridge;
        let ip: std::net::IpAddr = b.address.parse().map_err(|_| {
            c.fail(
                "bridge.address",
                &b.address,
                "an IP address, e.g. 127.0.0.1",
            )
        })?;
        if !ip.is_loopback() && b.token_file.is_none() {
            // Serving the leg to a network is a decision: only with a token clients present.
            return Err(c.fail(
                "bridge.token_file",
                "(none)",
                format!(
                    "a file holding the clients' token, since bridge.address = {} is not \
                     loopback (or keep 127.0.0.1 and reach it through an SSH tunnel, \
                     docs/tools.md)",
                    b.address
                ),
            ));
        }
        if let Err(why) = b.token(c.file) {
            let shown = b.token_file.as_deref().unwrap_or(Path::new("")).display();
            return Err(c.fail("bridge.token_file", shown, why));
        }
        c.range("bridge.backlog", b.backlog as f64, 16.0, 1_000_000.0)?;
        c.range("bridge.max_clients", b.max_clients as f64, 1.0, 64.0)?;
        for (topic, hz) in &b.rate_hz {
            let key = format!("bridge.rate_hz.\"{topic}\"");
            if !osl_msgs::topics::ALL.contains(&topic.as_str()) {
                return Err(c.fail(
                    &key,
                    topic,
                    format!("one of {}", osl_msgs::topics::ALL.join(", ")),
                ));
            }
            c.range(&key, *hz, 0.1, 1000.0)?;
        }
        Ok(())
    }

    /// The dependency cycle through process `i`, if any (names, starting and ending at `i`).
    fn depends_on_cycle(&self, i: usize) -> Option<Vec<String>> {
        fn dfs(cfg: &RtConfig, start: &str, at: &str, path: &mut Vec<String>) -> bool {
            let Some(p) = cfg.process(at) else {
                return false;
            };
            for d in &p.depends_on {
                if path.iter().any(|x| x == d) && d != start {
                    continue;
                }
                path.push(d.clone());
                if d == start || dfs(cfg, start, d, path) {
                    return true;
                }
                path.pop();
            }
            false
        }
        let start = &self.processes[i].name;
        let mut path = vec![start.clone()];
        dfs(self, start, start, &mut path).then_some(path)
    }

    fn validate_supervisor(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        let s = &self.supervisor;
        c.range(
            "supervisor.latch_consecutive_misses",
            f64::from(s.latch_consecutive_misses),
            1.0,
            100.0,
        )?;
        c.range(
            "supervisor.latch_window_ms",
            s.latch_window_ms,
            10.0,
            60_000.0,
        )?;
        c.range(
            "supervisor.latch_window_misses",
            f64::from(s.latch_window_misses),
            0.0,
            1000.0,
        )?;
        c.range(
            "supervisor.progress_timeout_ms",
            s.progress_timeout_ms,
            3.0 * self.system.period_ms,
            10_000.0,
        )
        .map_err(|_| {
            c.fail(
                "supervisor.progress_timeout_ms",
                s.progress_timeout_ms,
                format!(
                    "{} ..= 10000 (at least 3 periods)",
                    3.0 * self.system.period_ms
                ),
            )
        })?;
        c.range(
            "supervisor.restart_intensity",
            f64::from(s.restart_intensity),
            0.0,
            100.0,
        )?;
        c.range(
            "supervisor.restart_period_s",
            s.restart_period_s,
            1.0,
            3600.0,
        )?;
        c.range("supervisor.rearm_hold_ms", s.rearm_hold_ms, 0.0, 10_000.0)?;
        c.range(
            "supervisor.rearm_max_load_frac_bw",
            s.rearm_max_load_frac_bw,
            0.0,
            0.5,
        )?;
        c.range(
            "supervisor.rearm_landing_window_ms",
            s.rearm_landing_window_ms,
            10.0,
            200.0,
        )?;
        c.range(
            "supervisor.rearm_still_vel_rad_s",
            s.rearm_still_vel_rad_s,
            0.0,
            2.0,
        )?;
        // hwio must see a fresh state well before it declares the supervisor lost.
        let max_period = self.system.supervisor_state_timeout_ms / 2.0;
        c.range(
            "supervisor.state_period_ms",
            s.state_period_ms,
            5.0,
            max_period,
        )
        .map_err(|_| {
            c.fail(
                "supervisor.state_period_ms",
                s.state_period_ms,
                format!("5 ..= {max_period} (half of system.supervisor_state_timeout_ms)"),
            )
        })?;
        c.range("supervisor.stop_grace_ms", s.stop_grace_ms, 10.0, 60_000.0)
    }

    fn validate_checks(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        let s = &self.sensor_check;
        c.range(
            "sensor_check.angle_margin_rad",
            s.angle_margin_rad,
            0.0,
            1.0,
        )?;
        c.range("sensor_check.velocity_rad_s", s.velocity_rad_s, 1.0, 200.0)?;
        c.range(
            "sensor_check.velocity_step_rad_s",
            s.velocity_step_rad_s,
            1.0,
            200.0,
        )?;
        c.range(
            "sensor_check.axial_load_min_bw",
            s.axial_load_min_bw,
            -100.0,
            0.0,
        )?;
        c.range(
            "sensor_check.axial_load_max_bw",
            s.axial_load_max_bw,
            0.5,
            100.0,
        )?;
        c.range(
            "sensor_check.axial_load_step_bw",
            s.axial_load_step_bw,
            0.05,
            50.0,
        )?;
        c.range(
            "sensor_check.stuck_cycles",
            f64::from(s.stuck_cycles),
            2.0,
            1000.0,
        )?;
        c.range(
            "sensor_check.load_zero_tol_bw",
            s.load_zero_tol_bw,
            0.0,
            1.0,
        )?;
        c.range(
            "sensor_check.load_zero_phases",
            f64::from(s.load_zero_phases),
            1.0,
            20.0,
        )?;
        let i = &self.ipc;
        for (key, n) in [
            ("ipc.frame_buffer", i.frame_buffer),
            ("ipc.command_buffer", i.command_buffer),
            ("ipc.state_buffer", i.state_buffer),
            ("ipc.status_buffer", i.status_buffer),
            ("ipc.trace_buffer", i.trace_buffer),
        ] {
            c.range(key, f64::from(n), 1.0, f64::from(MAX_SUBSCRIBER_BUFFER))?;
        }
        let f = &self.frozen;
        c.range("frozen.cycles", f64::from(f.cycles), 2.0, 500.0)?;
        c.range(
            "frozen.landing_cycles",
            f64::from(f.landing_cycles),
            1.0,
            f64::from(f.cycles),
        )
        .map_err(|_| {
            c.fail(
                "frozen.landing_cycles",
                f.landing_cycles,
                format!("1 ..= {} (frozen.cycles)", f.cycles),
            )
        })
    }

    fn validate_protocol(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        let Some(sim) = &self.sim else {
            if self.hardware_backend().is_none() {
                return Err(c.fail(
                    "sim",
                    "(missing)",
                    "a [sim] table when hwio runs the simulated backend (--backend sim, the \
                     default)",
                ));
            }
            return Ok(());
        };
        #[cfg(feature = "sim")]
        return self.validate_participant(sim, c);
        // Without the simulator linked, [sim] is data this build never uses.
        #[cfg(not(feature = "sim"))]
        {
            let _ = sim;
            Ok(())
        }
    }

    #[cfg(feature = "sim")]
    fn validate_participant(&self, sim: &SimCfg, c: &Checker<'_>) -> Result<(), ConfigError> {
        let cohort = osl_sim::protocol::cohort();
        let names: Vec<&str> = cohort.iter().map(|p| p.name).collect();
        let conditions: Vec<String> = osl_sim::protocol::conditions()
            .iter()
            .map(|c| c.name())
            .collect();
        match (&sim.participant, &sim.condition) {
            (None, None) => Ok(()),
            (Some(p), None) => Err(c.fail(
                "sim.condition",
                "(missing)",
                format!(
                    "one of {} when sim.participant = {p:?} is set",
                    conditions.join(", ")
                ),
            )),
            (None, Some(_)) => Err(c.fail(
                "sim.participant",
                "(missing)",
                format!("one of {} when sim.condition is set", names.join(", ")),
            )),
            (Some(p), Some(cond)) => {
                let Some(who) = cohort.iter().find(|q| q.name == p) else {
                    return Err(c.fail("sim.participant", format!("{p:?}"), names.join(", ")));
                };
                if osl_sim::protocol::Condition::parse(cond).is_none() {
                    return Err(c.fail(
                        "sim.condition",
                        format!("{cond:?}"),
                        conditions.join(", "),
                    ));
                }
                let (m, h) = (
                    f64::from(who.subject.mass_kg),
                    f64::from(who.subject.height_m),
                );
                if (self.user.body_mass_kg - m).abs() > 0.05 {
                    return Err(c.fail(
                        "user.body_mass_kg",
                        self.user.body_mass_kg,
                        format!("{m:.1} (the mass of sim.participant {p})"),
                    ));
                }
                if (self.user.height_m - h).abs() > 0.005 {
                    return Err(c.fail(
                        "user.height_m",
                        self.user.height_m,
                        format!("{h:.2} (the height of sim.participant {p})"),
                    ));
                }
                Ok(())
            }
        }
    }

    fn validate_faults(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        if !self.faults.enabled {
            return Ok(());
        }
        if let Some(b) = self.hardware_backend() {
            return Err(c.fail(
                "faults.enabled",
                format!("true with hwio backend {b:?}"),
                "false unless hwio runs the simulator (--backend sim): fault hooks are never \
                 enabled on hardware",
            ));
        }
        Ok(())
    }

    /// `--backend can` needs a leg of AK actuators in `[hw]`, `--backend dephy` one of ActPacks.
    fn validate_backend_hw(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        let Some(b) = self.hardware_backend() else {
            return Ok(());
        };
        let want = match b.as_str() {
            "can" => "ak",
            "dephy" => "dephy",
            _ => return Ok(()),
        };
        match &self.hw {
            None => Err(c.fail(
                "hw",
                "(missing)",
                format!("a [hw] table: hwio runs --backend {b}"),
            )),
            Some(h) if h.actuator_kind() != want => Err(c.fail(
                "process.args",
                format!("--backend {b}"),
                format!(
                    "--backend {}: [hw] describes a leg of {}",
                    if want == "ak" { "dephy" } else { "can" },
                    if want == "ak" {
                        "Dephy ActPacks"
                    } else {
                        "AK actuators on CAN"
                    }
                ),
            )),
            Some(_) => Ok(()),
        }
    }

    /// The hwio backend named in the process table when it is not the simulator (`None` for
    /// `sim`, also the default when no `--backend` is given).
    pub fn hardware_backend(&self) -> Option<String> {
        let hwio = self
            .processes
            .iter()
            .find(|p| p.role == ProcessRole::Hwio)?;
        let mut backend = "sim".to_string();
        let mut it = hwio.args.iter();
        while let Some(a) = it.next() {
            if a == "--backend" {
                backend = it.next().cloned().unwrap_or_default();
            } else if let Some(v) = a.strip_prefix("--backend=") {
                backend = v.to_string();
            }
        }
        (backend != "sim").then_some(backend)
    }

    /// The control period in ns.
    pub fn period_ns(&self) -> u64 {
        (self.system.period_ms * 1e6).round() as u64
    }

    /// The command deadline (after frame publication) in ns.
    pub fn command_deadline_ns(&self) -> u64 {
        (self.system.command_deadline_ms * 1e6).round() as u64
    }

    /// The `[[process]]` entry called `name`.
    pub fn process(&self, name: &str) -> Option<&ProcessCfg> {
        self.processes.iter().find(|p| p.name == name)
    }

    /// The inference processes in start order: the first publishes on command channel 0 and is
    /// live at start, the second (if any) on channel 1, as the hot standby.
    pub fn infer_processes(&self) -> Vec<&ProcessCfg> {
        let mut v: Vec<&ProcessCfg> = self
            .processes
            .iter()
            .filter(|p| p.role == ProcessRole::Infer)
            .collect();
        v.sort_by_key(|p| p.start_order);
        v
    }

    /// The command channel of the inference process `name` (see [`Self::infer_processes`]).
    pub fn infer_channel(&self, name: &str) -> Option<u8> {
        self.infer_processes()
            .iter()
            .position(|p| p.name == name)
            .map(|i| i as u8)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sim_toml() -> String {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml");
        std::fs::read_to_string(p).expect("rt-config/sim.toml exists")
    }

    #[test]
    fn shipped_sim_config_is_valid() {
        let cfg = RtConfig::parse(&sim_toml(), Path::new("sim.toml")).expect("valid");
        assert_eq!(cfg.period_ns(), 10_000_000);
        assert!(cfg.process("osl-hwio").is_some());
        assert!(cfg.process("osl-infer").is_some());
        assert_eq!(cfg.infer_channel("osl-infer"), Some(0));
        assert_eq!(cfg.infer_channel("osl-infer-b"), Some(1));
        assert_eq!(cfg.infer_channel("osl-hwio"), None);
    }

    #[test]
    fn the_envelope_table_is_read_at_load_and_a_bad_one_is_refused_naming_the_key() {
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/envelope.toml");
        let cfg = RtConfig::load(&shipped).expect("rt-config/envelope.toml loads");
        let t = cfg.envelope_table.as_ref().expect("the table is read");
        assert_eq!(t.cells.len(), t.cell_count());
        let dir = tempfile::tempdir().expect("temp dir");
        let with = |file: &str, tol: f64| {
            format!(
                "{}\n[envelope]\nfile = {file:?}\ntol_nm_per_kg = {tol}\ncycles = 10\n",
                sim_toml()
            )
        };
        let cfg_file = dir.path().join("lab.toml");
        let err = |text: String| {
            RtConfig::parse(&text, &cfg_file)
                .expect_err("refused")
                .to_string()
        };
        let e = err(with("missing.json", 0.4));
        assert!(
            e.contains("envelope.file") && e.contains("missing.json"),
            "{e}"
        );
        std::fs::write(dir.path().join("bad.json"), "{\"schema\": \"x\"}").expect("write");
        let e = err(with("bad.json", 0.4));
        assert!(e.contains("envelope.file") && e.contains("bad.json"), "{e}");
        let e = err(with("missing.json", 5.0));
        assert!(e.contains("envelope.tol_nm_per_kg"), "{e}");
    }

    #[test]
    fn a_network_bind_needs_a_token_file_that_holds_a_token() {
        let dir = tempfile::tempdir().expect("temp dir");
        let cfg_file = dir.path().join("lab.toml");
        let text = sim_toml().replacen(
            "address = \"127.0.0.1\"",
            "address = \"0.0.0.0\"\ntoken_file = \"bridge.token\"",
            1,
        );
        let parse = || RtConfig::parse(&text, &cfg_file);
        // Named but missing: refused with the file.
        let msg = parse().expect_err("no token file yet").to_string();
        assert!(
            msg.contains("bridge.token_file") && msg.contains("bridge.token"),
            "{msg}"
        );
        // Too short, or with a character a URL would have to escape.
        for bad in ["short", "0123456789abcdef 0123"] {
            std::fs::write(dir.path().join("bridge.token"), bad).expect("write");
            let msg = parse().expect_err("a bad token").to_string();
            assert!(msg.contains("at least 16 characters"), "{msg}");
        }
        // A good one, relative to the config file, with its newline.
        std::fs::write(dir.path().join("bridge.token"), "0123456789abcdef01\n").expect("write");
        let cfg = parse().expect("a token");
        assert_eq!(cfg.bridge.address, "0.0.0.0");
        assert_eq!(
            cfg.bridge.token(&cfg_file).expect("reads"),
            Some("0123456789abcdef01".to_string())
        );
        // The token is never part of the config itself.
        assert!(
            !toml::to_string(&cfg)
                .expect("toml")
                .contains("0123456789abcdef01")
        );
    }

    #[test]
    fn the_bridge_stays_on_loopback_and_names_only_topics_it_has() {
        let cfg = RtConfig::parse(&sim_toml(), Path::new("sim.toml")).expect("valid");
        assert_eq!(cfg.bridge.address, "127.0.0.1");
        assert_eq!(cfg.bridge.rate_hz.get("osl/service/status"), Some(&10.0));
        let refused = |from: &str, to: &str, key: &str, says: &str| {
            let text = sim_toml();
            assert!(text.contains(from), "{from}");
            let msg = RtConfig::parse(&text.replacen(from, to, 1), Path::new("sim.toml"))
                .expect_err("refused")
                .to_string();
            assert!(msg.contains(key) && msg.contains(says), "{msg}");
        };
        refused(
            "address = \"127.0.0.1\"",
            "address = \"0.0.0.0\"",
            "bridge.token_file",
            "not loopback",
        );
        refused(
            "backlog = 1024",
            "backlog = 1024\nmax_clients = 0",
            "bridge.max_clients",
            "1 ..= 64",
        );
        refused(
            "address = \"127.0.0.1\"",
            "address = \"localhost:80\"",
            "bridge.address",
            "an IP address",
        );
        refused(
            "\"osl/sim/judge\" = 2",
            "\"osl/sim/jugde\" = 2",
            "bridge.rate_hz.\"osl/sim/jugde\"",
            "osl/sim/judge",
        );
        refused(
            "\"osl/sim/judge\" = 2",
            "\"osl/sim/judge\" = 0",
            "bridge.rate_hz.\"osl/sim/judge\"",
            "0.1 ..= 1000",
        );
        refused("backlog = 1024", "backlog = 2", "bridge.backlog", "16 ..=");
        // Only a process the leg does not depend on may be non-critical.
        refused(
            "role = \"hwio\"\n",
            "role = \"hwio\"\ncritical = false\n",
            "process[1].critical",
            "true for hwio and infer",
        );
        // ::1 is loopback too.
        let text = sim_toml().replacen("address = \"127.0.0.1\"", "address = \"::1\"", 1);
        assert!(RtConfig::parse(&text, Path::new("sim.toml")).is_ok());
    }

    #[test]
    fn a_third_infer_is_refused() {
        let third = "\n[[process]]\nname = \"osl-infer-c\"\ncommand = \"osl-infer\"\nrole = \"infer\"\n\
                     start_order = 4\nready = \"status\"\nrestart = \"permanent\"\n";
        let text = sim_toml() + third;
        let msg = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect_err("refused")
            .to_string();
        assert!(
            msg.contains("process[].role")
                && msg.contains("3 processes")
                && msg.contains("at most two"),
            "{msg}"
        );
    }

    #[test]
    fn shipped_sim_config_carries_the_tuned_impedance_gains() {
        // The simulator-tuned defaults live in osl-control; the shipped file must not drift from
        // them (regenerate with `cargo run -p osl-config --example dump_impedance`).
        let cfg = RtConfig::parse(&sim_toml(), Path::new("sim.toml")).expect("valid");
        assert_eq!(cfg.impedance, ImpedanceParams::default());
    }

    #[test]
    fn shipped_sim_config_tunes_the_tcn_law_for_the_simulated_user() {
        // The code's defaults are the paper's values; the simulated deployment raises the
        // anti-buckling damping and softens the swing knee (see the comments in sim.toml).
        let cfg = RtConfig::parse(&sim_toml(), Path::new("sim.toml")).expect("valid");
        let mut expected = TcnLawParams::default();
        expected.stance.b_d = 15.0;
        expected.stance.tau_max_nm_per_kg = 0.3;
        expected.swing.knee.kp = 50.0;
        expected.swing.knee.kd = 4.0;
        assert_eq!(cfg.tcn_law, expected);
        assert_eq!(cfg.phase.thresholds(), PhaseThresholds::default());
    }

    #[test]
    fn tcn_law_and_phase_errors_name_the_key() {
        let text = sim_toml().replace("b_d = 15.0", "b_d = -5.0");
        let msg = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect_err("refused")
            .to_string();
        assert!(
            msg.contains("tcn_law.stance.b_d") && msg.contains("-5"),
            "{msg}"
        );
        let text = sim_toml().replace(
            "[tcn_law.swing]",
            "[tcn_law.swing]
kp = 1.0",
        );
        let msg = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect_err("refused")
            .to_string();
        assert!(msg.contains("tcn_law.swing") && msg.contains("kp"), "{msg}");
        // 0.35 > 2 x 0.15: an aborted loading could never leave stance.
        let text = sim_toml().replace("swing_entry_frac_bw = 0.25", "swing_entry_frac_bw = 0.35");
        let msg = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect_err("refused")
            .to_string();
        assert!(msg.contains("phase.swing_entry_frac_bw"), "{msg}");
    }

    #[test]
    fn unknown_key_names_file_and_key() {
        let text = sim_toml().replace("[system]\n", "[system]\nperiod_msec = 10\n");
        let e = RtConfig::parse(&text, Path::new("x/sim.toml")).expect_err("refused");
        let msg = e.to_string();
        assert!(
            msg.contains("x/sim.toml") && msg.contains("period_msec"),
            "{msg}"
        );
    }

    #[test]
    fn out_of_range_names_key_and_range() {
        let text = sim_toml().replace("body_mass_kg = 82.0", "body_mass_kg = 500.0");
        let msg = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect_err("refused")
            .to_string();
        assert!(
            msg.contains("user.body_mass_kg") && msg.contains("500") && msg.contains("30 ..= 200"),
            "{msg}"
        );
    }

    /// The swing variant of the safe law: its keys are range-checked, and without them the
    /// swing knee gets the stance's flexion damping (the law before they existed).
    #[test]
    fn the_safe_laws_swing_keys_are_checked_and_optional() {
        for (from, to, key) in [
            (
                "knee_swing_flexion_damping_per_kg = 0.2",
                "knee_swing_flexion_damping_per_kg = -0.1",
                "safe_law.knee_swing_flexion_damping_per_kg",
            ),
            (
                "ankle_swing_angle_rad = 0.0",
                "ankle_swing_angle_rad = 0.5",
                "safe_law.ankle_swing_angle_rad",
            ),
        ] {
            assert!(sim_toml().contains(from), "sim.toml has {from:?}");
            let msg = RtConfig::parse(&sim_toml().replace(from, to), Path::new("sim.toml"))
                .expect_err("refused")
                .to_string();
            assert!(msg.contains(key) && msg.contains("allowed"), "{msg}");
        }
        let text = sim_toml()
            .replace("knee_swing_flexion_damping_per_kg = 0.2", "")
            .replace("ankle_swing_angle_rad = 0.0", "");
        let cfg = RtConfig::parse(&text, Path::new("sim.toml")).expect("accepted");
        assert_eq!(cfg.safe_law.knee_swing_flexion_damping_per_kg, None);
        assert_eq!(cfg.safe_law.ankle_swing_angle_rad, 0.0);
    }

    #[test]
    fn deadline_must_fit_in_the_period() {
        let text = sim_toml().replace("command_deadline_ms = 6.0", "command_deadline_ms = 12.0");
        let msg = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect_err("refused")
            .to_string();
        assert!(
            msg.contains("system.command_deadline_ms") && msg.contains("90 %"),
            "{msg}"
        );
    }

    #[cfg(feature = "sim")]
    #[test]
    fn sensor_model_and_trip_rule_reach_the_simulator_and_a_bad_model_is_named() {
        let cfg = RtConfig::parse(&sim_toml(), Path::new("sim.toml")).expect("valid");
        let sim = cfg.sim.expect("[sim]");
        assert_eq!(
            (sim.sensors, sim.trips_fall),
            (SensorModel::Clockless, true)
        );
        let text = sim_toml()
            .replace("sensors = \"clockless\"", "sensors = \"legacy\"")
            .replace("trips_fall = true", "trips_fall = false");
        let sim = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect("valid")
            .sim
            .expect("[sim]");
        let mut sc = osl_sim::SimConfig::demo(1);
        sim.apply(&mut sc);
        assert!(!sc.clockless_sensors && !sc.trips_fall && sc.noise);
        // Both keys left out: the defaults are the clockless sensors and trips as falls.
        let text = sim_toml()
            .replace("sensors = \"clockless\"", "")
            .replace("trips_fall = true", "");
        let sim = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect("valid")
            .sim
            .expect("[sim]");
        assert_eq!(
            (sim.sensors, sim.trips_fall),
            (SensorModel::Clockless, true)
        );
        let bad = sim_toml().replace("sensors = \"clockless\"", "sensors = \"ideal\"");
        let msg = RtConfig::parse(&bad, Path::new("sim.toml"))
            .expect_err("refused")
            .to_string();
        assert!(
            msg.contains("sim.toml") && msg.contains("sensors") && msg.contains("clockless"),
            "{msg}"
        );
    }

    #[cfg(feature = "sim")]
    #[test]
    fn protocol_participant_and_condition_are_checked_together() {
        let with = |extra: &str, mass: &str, height: &str| {
            sim_toml()
                .replace("noise = true", &format!("noise = true\n{extra}"))
                .replace("body_mass_kg = 82.0", &format!("body_mass_kg = {mass}"))
                .replace("height_m = 1.75", &format!("height_m = {height}"))
        };
        let err = |text: String| {
            RtConfig::parse(&text, Path::new("sim.toml"))
                .expect_err("refused")
                .to_string()
        };
        let ok = with(
            "participant = \"TF01\"\ncondition = \"lw-0.6\"",
            "65.7",
            "1.65",
        );
        let cfg = RtConfig::parse(&ok, Path::new("sim.toml")).expect("valid");
        let (p, c) = cfg
            .sim
            .as_ref()
            .and_then(SimCfg::protocol)
            .expect("protocol set");
        assert_eq!(
            (p.name, c),
            ("TF01", osl_sim::protocol::Condition::Level(0.6))
        );
        let msg = err(with("participant = \"TF01\"", "65.7", "1.65"));
        assert!(
            msg.contains("sim.condition") && msg.contains("lw-0.6"),
            "{msg}"
        );
        let msg = err(with("condition = \"lw-0.6\"", "65.7", "1.65"));
        assert!(
            msg.contains("sim.participant") && msg.contains("AB02"),
            "{msg}"
        );
        let msg = err(with(
            "participant = \"XX\"\ncondition = \"lw-0.6\"",
            "65.7",
            "1.65",
        ));
        assert!(
            msg.contains("sim.participant") && msg.contains("TF01"),
            "{msg}"
        );
        let msg = err(with(
            "participant = \"TF01\"\ncondition = \"lw-2\"",
            "65.7",
            "1.65",
        ));
        assert!(
            msg.contains("sim.condition") && msg.contains("ra-9.2"),
            "{msg}"
        );
        let msg = err(with(
            "participant = \"TF01\"\ncondition = \"lw-0.6\"",
            "82.0",
            "1.65",
        ));
        assert!(
            msg.contains("user.body_mass_kg") && msg.contains("65.7"),
            "{msg}"
        );
        let msg = err(with(
            "participant = \"TF01\"\ncondition = \"lw-0.6\"",
            "65.7",
            "1.75",
        ));
        assert!(
            msg.contains("user.height_m") && msg.contains("1.65"),
            "{msg}"
        );
        let plain = RtConfig::parse(&sim_toml(), Path::new("sim.toml")).expect("valid");
        assert!(plain.sim.as_ref().and_then(SimCfg::protocol).is_none());
    }

    #[test]
    fn wrong_type_and_syntax_are_refused() {
        let text = sim_toml().replace("seed = ", "seed = \"x\" #");
        let msg = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect_err("refused")
            .to_string();
        assert!(msg.contains("sim.seed"), "{msg}");
        let msg = RtConfig::parse("[system\n", Path::new("bad.toml"))
            .expect_err("refused")
            .to_string();
        assert!(msg.contains("bad.toml"), "{msg}");
    }

    #[test]
    fn missing_file_is_named() {
        let msg = RtConfig::load(Path::new("no/such/file.toml"))
            .expect_err("refused")
            .to_string();
        assert!(
            msg.contains("no/such/file.toml") && msg.contains("cannot read"),
            "{msg}"
        );
    }

    #[test]
    fn dependency_cycles_and_unknown_dependencies_are_refused() {
        let text = sim_toml().replace(
            "start_order = 1\n",
            "start_order = 1\ndepends_on = [\"osl-infer\"]\n",
        );
        let msg = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect_err("refused")
            .to_string();
        assert!(
            msg.contains("depends_on")
                && msg.contains("cycle")
                && msg.contains("osl-hwio -> osl-infer -> osl-hwio"),
            "{msg}"
        );
        let text = sim_toml().replace(
            "depends_on = [\"osl-hwio\"]",
            "depends_on = [\"osl-nowhere\"]",
        );
        let msg = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect_err("refused")
            .to_string();
        assert!(
            msg.contains(".depends_on") && msg.contains("osl-nowhere"),
            "{msg}"
        );
        // A dependency that starts later than its dependant.
        let text = sim_toml().replace("start_order = 2", "start_order = 0");
        let msg = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect_err("refused")
            .to_string();
        assert!(msg.contains("start_order below"), "{msg}");
    }

    #[test]
    fn the_wait_policy_is_optional_and_checked() {
        let cfg = RtConfig::parse(&sim_toml(), Path::new("sim.toml")).expect("shipped config");
        let infer = cfg.process("osl-infer").expect("infer");
        assert!(matches!(infer.wait, WaitCfg::Poll { .. } | WaitCfg::Event));
        let text = sim_toml().replace("wait = ", "# wait = ");
        let cfg = RtConfig::parse(&text, Path::new("sim.toml")).expect("absent: event");
        assert!(cfg.processes.iter().all(|p| p.wait == WaitCfg::Event));
        let logger = "rt = {}\n\n[[process]]\nname = \"osl-hwio\"";
        assert!(sim_toml().contains(logger), "the logger precedes hwio");
        let poll = "rt = {}\nwait = { mode = \"poll\", lead_us = 100, window_us = 300 }";
        let text = text.replacen("rt = {}", poll, 1);
        let msg = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect_err("the logger does not poll")
            .to_string();
        assert!(msg.contains("process[0].wait.mode"), "{msg}");
        let bad = [
            (
                "lead_us = 100, window_us = 3000",
                "process[1].wait.window_us",
            ),
            ("lead_us = 5000, window_us = 300", "process[1].wait.lead_us"),
            ("lead_us = 100", "window_us"),
            ("lead_us = 100, window_us = 300, spin = true", "spin"),
            ("lead_us = 100, window_us = 300, warm = true", "warm"),
            (
                "lead_us = 900, window_us = 300, warm_ticks = 9",
                "wait.warm_ticks",
            ),
        ];
        let base = sim_toml().replace("wait = ", "# wait = ");
        for (fields, key) in bad {
            let text = base.replacen(
                "args = [\"--backend\", \"sim\"]",
                &format!("args = [\"--backend\", \"sim\"]\nwait = {{ mode = \"poll\", {fields} }}"),
                1,
            );
            let msg = RtConfig::parse(&text, Path::new("sim.toml"))
                .expect_err(fields)
                .to_string();
            assert!(
                msg.contains(key) && msg.contains("sim.toml"),
                "{fields}: {msg}"
            );
        }
        let text = base.replacen(
            "args = [\"--backend\", \"sim\"]",
            "args = [\"--backend\", \"sim\"]\nwait = { mode = \"poll\", lead_us = 0, window_us = 2000 }",
            1,
        );
        let cfg = RtConfig::parse(&text, Path::new("sim.toml")).expect("in range");
        assert_eq!(
            cfg.process("osl-hwio").expect("hwio").wait,
            WaitCfg::Poll {
                lead_us: 0,
                window_us: 2000,
                warm_ticks: 0
            }
        );
        let warm_hwio = text.replace("window_us = 2000 }", "window_us = 2000, warm_ticks = 1 }");
        let msg = RtConfig::parse(&warm_hwio, Path::new("sim.toml"))
            .expect_err("hwio has no tick to warm")
            .to_string();
        assert!(msg.contains("process[1].wait.warm_ticks"), "{msg}");
    }

    #[test]
    fn cpu_latency_request_is_range_checked() {
        let text = sim_toml().replacen("rt = {}", "rt = { cpu_latency_us = 0 }", 1);
        let cfg = RtConfig::parse(&text, Path::new("sim.toml")).expect("0 µs: allowed");
        assert_eq!(cfg.processes[0].rt.cpu_latency_us, Some(0));
        let text = sim_toml().replacen("rt = {}", "rt = { cpu_latency_us = 20000 }", 1);
        let msg = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect_err("refused")
            .to_string();
        assert!(
            msg.contains("sim.toml")
                && msg.contains("process[0].rt.cpu_latency_us")
                && msg.contains("0 ..= 10000"),
            "{msg}"
        );
    }

    #[test]
    fn fault_hooks_are_refused_on_a_hardware_backend() {
        let text = sim_toml().replace("[faults]\nenabled = false", "[faults]\nenabled = true");
        let cfg = RtConfig::parse(&text, Path::new("sim.toml")).expect("sim backend: allowed");
        assert!(cfg.faults.enabled);
        let hw = text.replace(
            "args = [\"--backend\", \"sim\"]",
            "args = [\"--backend\", \"can\"]",
        );
        let msg = RtConfig::parse(&hw, Path::new("leg.toml"))
            .expect_err("refused")
            .to_string();
        assert!(
            msg.contains("leg.toml") && msg.contains("faults.enabled") && msg.contains("\"can\""),
            "{msg}"
        );
        let hw = text.replace(
            "args = [\"--backend\", \"sim\"]",
            "args = [\"--backend=can\"]",
        );
        assert!(RtConfig::parse(&hw, Path::new("leg.toml")).is_err());
    }

    #[test]
    fn supervisor_ranges_name_the_key() {
        let text = sim_toml().replace("progress_timeout_ms = 300", "progress_timeout_ms = 5");
        let msg = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect_err("refused")
            .to_string();
        assert!(
            msg.contains("supervisor.progress_timeout_ms") && msg.contains("3 periods"),
            "{msg}"
        );
        let text = sim_toml().replace("state_period_ms = 50", "state_period_ms = 200");
        let msg = RtConfig::parse(&text, Path::new("sim.toml"))
            .expect_err("refused")
            .to_string();
        assert!(msg.contains("supervisor.state_period_ms"), "{msg}");
    }
}
