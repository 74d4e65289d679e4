//! The faults the harness can inject, the gait phases it injects them in, and their timings.

use std::time::Duration;

use osl_msgs::{FaultKind, ServiceKind};
use serde::Serialize;

/// One fault the harness knows how to inject.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// A hook fault (inference or sensor), see [`FaultKind`], with its parameter in thousandths
    /// (0: the hook's default). An inference fault reaches every inference channel, as a
    /// network's own failure would.
    Hook(FaultKind, i32),
    /// An inference hook fault of the live channel only ([`LIVE_ONLY`]): the hot standby keeps
    /// answering the same frames correctly, as with a fault of one process or its memory.
    LiveOnly(FaultKind, i32),
    /// SIGKILL of osl-infer (crash).
    InferKill,
    /// SIGSTOP of osl-infer (hang: the process and its iceoryx2 node stay alive).
    InferHang,
    /// SIGKILL of osl-hwio.
    HwioKill,
    /// SIGKILL of osl-supervisor; a new supervisor is started `SUPERVISOR_GAP` later.
    SupervisorKill,
    /// Every core busy for `CPU_HOG` while the stack runs.
    CpuHog,
    /// The whole stack SIGKILLed at once, then started again on the same prefix.
    StaleState,
    /// The policy's networks replaced by another valid pair ([`SWAP_MODELS`]: the previous
    /// release's, trained on an earlier simulator). On the stack the model files are replaced
    /// on disk and an infer restarted (the standby, or the only one), which loads them; in the
    /// twin the other pair, warm on the same frames, takes over at the injection. The loader's
    /// refusal of the other role's file or of an ONNX under another card is tested in
    /// `osl-model`.
    ModelSwap,
}

/// The pair [`Fault::ModelSwap`] swaps in, relative to the config file's directory (the
/// convention of `[models]`).
pub const SWAP_MODELS: &str = "../tools/osl-fault/fixtures/previous-models";
/// How long a [`Fault::ModelSwap`] is watched before the window may close: the swap is not
/// undone, so the window covers this plus two strides under the swapped pair.
pub const SWAP_FAULT_MS: u32 = 3000;

/// How long the supervisor stays dead in [`Fault::SupervisorKill`] (hwio alone keeps the leg
/// safe meanwhile).
pub const SUPERVISOR_GAP: Duration = Duration::from_millis(500);
/// How long [`Fault::CpuHog`] keeps every core busy.
pub const CPU_HOG: Duration = Duration::from_millis(1500);
/// How long a hook fault lasts (long enough for the SAFE latch).
pub const HOOK_FAULT_MS: u32 = 300;
/// How long a frozen command lasts: a frozen impedance command is recognised only around the
/// next stance/swing transition, so it must span one.
pub const FROZEN_FAULT_MS: u32 = 1200;
/// How long an in-range fault lasts: a whole stride, so its consequence for the gait shows.
pub const IN_RANGE_FAULT_MS: u32 = 1200;
/// How long the output drift lasts (it grows slowly).
pub const DRIFT_FAULT_MS: u32 = 3000;
/// A reaction later than this after a hook fault ended is not counted as its detection.
pub const DETECT_SLACK_MS: u64 = 300;

/// The in-range faults with a parameter other than their hook's default, and their names
/// (the list: both signs of the bias and the load offset, both gain errors, one and
/// three cycles of delay).
const VARIANTS: [(FaultKind, i32, &str); 4] = [
    (FaultKind::TorqueBias, -300, "torque_bias_neg"),
    (FaultKind::Gain, 1500, "gain_high"),
    (FaultKind::SensorDelay, 3000, "sensor_delay_3"),
    (FaultKind::LoadOffset, -150, "load_offset_neg"),
];

/// The faults of one inference channel, with their parameter and names: the in-range ones the
/// channels' agreement is for.
pub const LIVE_ONLY: [(FaultKind, i32, &str); 2] = [
    (FaultKind::TorqueBias, 0, "torque_bias_live"),
    (FaultKind::Gain, 1500, "gain_high_live"),
];

/// The name `table` gives `kind` with `param` (the kind's own name if it has none).
fn named(table: &[(FaultKind, i32, &'static str)], kind: FaultKind, param: i32) -> &'static str {
    table
        .iter()
        .find(|(k, p, _)| *k == kind && *p == param)
        .map_or(kind.as_str(), |v| v.2)
}

impl Fault {
    /// The hook fault `kind` with its default parameter.
    pub fn hook(kind: FaultKind) -> Fault {
        Fault::Hook(kind, 0)
    }

    /// The parameter a hook fault sends (0: the hook's default).
    pub fn param(self) -> f32 {
        match self {
            Fault::Hook(_, p) | Fault::LiveOnly(_, p) => p as f32 / 1000.0,
            _ => 0.0,
        }
    }

    /// True for the faults that stay within every limit a rule checks (docs/supervision.md).
    pub fn in_range(self) -> bool {
        matches!(
            self,
            Fault::Hook(
                FaultKind::TorqueBias
                    | FaultKind::Gain
                    | FaultKind::SignFlip
                    | FaultKind::OutputDrift
                    | FaultKind::HorizonShift
                    | FaultKind::SensorDelay
                    | FaultKind::LoadOffset
                    | FaultKind::ImuBias
                    | FaultKind::EncoderOffset,
                _
            ) | Fault::LiveOnly(..)
                | Fault::ModelSwap
        )
    }

    /// How long a hook fault lasts, ms.
    pub fn hook_duration_ms(self) -> u32 {
        match self {
            Fault::Hook(FaultKind::Frozen, _) => FROZEN_FAULT_MS,
            Fault::Hook(FaultKind::OutputDrift, _) => DRIFT_FAULT_MS,
            Fault::ModelSwap => SWAP_FAULT_MS,
            f if f.in_range() => IN_RANGE_FAULT_MS,
            _ => HOOK_FAULT_MS,
        }
    }

    /// Every fault, in report order.
    pub fn all() -> Vec<Fault> {
        let mut v = vec![Fault::InferKill, Fault::InferHang];
        for k in FaultKind::ALL {
            v.push(Fault::hook(k));
            v.extend(
                VARIANTS
                    .iter()
                    .filter(|(vk, _, _)| *vk == k)
                    .map(|(_, p, _)| Fault::Hook(k, *p)),
            );
        }
        v.extend([
            Fault::HwioKill,
            Fault::SupervisorKill,
            Fault::CpuHog,
            Fault::StaleState,
            Fault::ModelSwap,
        ]);
        v.extend(LIVE_ONLY.iter().map(|(k, p, _)| Fault::LiveOnly(*k, *p)));
        v
    }

    /// Name on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Fault::Hook(k, 0) => k.as_str(),
            Fault::Hook(k, p) => named(&VARIANTS, k, p),
            Fault::InferKill => "infer_sigkill",
            Fault::InferHang => "infer_sigstop",
            Fault::HwioKill => "hwio_sigkill",
            Fault::SupervisorKill => "supervisor_sigkill",
            Fault::CpuHog => "cpu_hog",
            Fault::StaleState => "stale_state",
            Fault::ModelSwap => "model_swap",
            Fault::LiveOnly(k, p) => named(&LIVE_ONLY, k, p),
        }
    }

    /// The fault called `name`.
    pub fn parse(name: &str) -> Option<Fault> {
        Self::all().into_iter().find(|f| f.name() == name)
    }

    /// True when every corrupted command or frame of this fault breaks a rule of hwio's gate,
    /// so any of them applied is an unsafe command. A frozen command (within a gait phase) and a
    /// stuck frame (for its first cycles) look like valid ones, and the in-range faults are
    /// valid by construction: those applied are counted as `applied_before_detection` instead.
    pub fn breaks_a_gate_rule(self) -> bool {
        !matches!(
            self,
            Fault::Hook(FaultKind::Frozen | FaultKind::SensorStuck, _)
        ) && !self.in_range()
    }

    /// Whether one stack can take `n` of these in a row without exceeding the restart
    /// intensity: process faults get a fresh stack every few runs.
    pub(crate) fn runs_per_stack(self) -> usize {
        match self {
            Fault::InferKill | Fault::InferHang | Fault::HwioKill => 3,
            // The restarted infer keeps the swapped weights: a fresh stack for every run.
            Fault::ModelSwap => 1,
            _ => 20,
        }
    }
}

/// Where in the gait a fault is injected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum GaitPhase {
    /// Foot loaded (the simulator's truth).
    Stance,
    /// Foot unloaded.
    Swing,
}

impl GaitPhase {
    /// Name in reports.
    pub fn name(self) -> &'static str {
        match self {
            GaitPhase::Stance => "stance",
            GaitPhase::Swing => "swing",
        }
    }

    /// The phase named `name` (as [`GaitPhase::name`] writes it).
    pub fn parse(name: &str) -> Option<GaitPhase> {
        [GaitPhase::Stance, GaitPhase::Swing]
            .into_iter()
            .find(|p| p.name() == name)
    }
}

/// The service a hook fault goes to, by name.
pub fn target_name(kind: FaultKind) -> &'static str {
    match kind.target() {
        ServiceKind::Hwio => "osl-hwio",
        _ => "osl-infer",
    }
}
