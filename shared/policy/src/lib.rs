//! The control policies: one sensor frame in, one actuator command (and estimate) out. The
//! impedance baseline and the paper's TCN controller, and [`make_policy`] that builds the one
//! rt-config names. osl-infer runs them behind the bus; the in-process loop calls them directly.
//! `examples/custom_policy.rs` plugs in a policy of one's own.

use std::path::Path;

use osl_config::{Policy, RtConfig};
use osl_control::impedance::ImpedanceController;
use osl_msgs::{ActuatorCommand, CommandSource, Estimate, Mode, SensorFrame};

pub mod tcn;

pub use tcn::TcnPolicy;

/// A control policy: one frame in, one command (and estimate) out. Must not allocate.
pub trait ControlPolicy {
    /// Computes the command answering `frame` into `cmd` (everything but seq/timestamps) and
    /// fills `est`. Returns false when the policy has no usable command for this frame (a sample
    /// its models refused, a non-finite network output): infer then publishes the estimate but
    /// no command, so nothing a broken network produced reaches hwio, whose gate applies its
    /// safe law for that cycle at the command deadline.
    fn step(&mut self, frame: &SensorFrame, cmd: &mut ActuatorCommand, est: &mut Estimate) -> bool;

    /// Consecutive frames the policy must have seen before its commands depend on a full
    /// history (a TCN's receptive field); a hot standby is promoted only after as many.
    fn warmup_frames(&self) -> u64 {
        0
    }

    /// Frames whose sample the policy's models refused (a non-finite channel).
    fn refused_samples(&self) -> u64 {
        0
    }

    /// Frames on which a model produced a NaN or infinite output.
    fn nonfinite_outputs(&self) -> u64 {
        0
    }

    /// Fault injection only (`osl_msgs::FaultKind::HorizonShift`, simulator): from the next
    /// step on, shift the swing model's horizon `steps` samples earlier in time (0: none).
    /// Policies without a horizon ignore it.
    fn set_horizon_shift(&mut self, _steps: usize) {}

    /// The experimenter's latest mode choice (`osl-mode`; [`Mode::Unknown`] when none), given
    /// before every step. Policies that need no mode (the TCN's point) ignore it.
    fn set_operator_mode(&mut self, _mode: Mode) {}

    /// The part of [`ControlPolicy::step`] that the command depends on: `cmd` is final when it
    /// returns, and infer publishes it at once. [`ControlPolicy::finish`] must follow before the
    /// next frame, with the same frame; together they do what `step` does, bit for bit. The
    /// default is the whole step.
    fn step_command(
        &mut self,
        frame: &SensorFrame,
        cmd: &mut ActuatorCommand,
        est: &mut Estimate,
    ) -> bool {
        self.step(frame, cmd, est)
    }

    /// The rest of the step after [`ControlPolicy::step_command`] (the TCN: the model whose output
    /// this frame's command does not use steps its history), completing `est`. The default
    /// does nothing.
    fn finish(&mut self, _frame: &SensorFrame, _est: &mut Estimate) {}

    /// One warm tick, called shortly before the next frame is due (`[[process]].wait`
    /// `warm_ticks`, `last` for the final one before the frame): bring what the next step needs
    /// into cache without changing what it will compute. Must not allocate from the system.
    /// The default does nothing.
    fn warm(&mut self, _last: bool) {}
}

/// The impedance baseline as a [`ControlPolicy`].
#[derive(Clone)]
pub struct ImpedancePolicy(pub ImpedanceController);

impl ControlPolicy for ImpedancePolicy {
    fn set_operator_mode(&mut self, mode: Mode) {
        self.0.set_operator_mode(mode);
    }

    fn step(&mut self, frame: &SensorFrame, cmd: &mut ActuatorCommand, est: &mut Estimate) -> bool {
        let out = self.0.step(frame);
        cmd.knee = out.knee;
        cmd.ankle = out.ankle;
        cmd.source = CommandSource::Impedance as u8;
        cmd.phase = out.phase as u8;
        est.source = CommandSource::Impedance as u8;
        est.phase = out.phase as u8;
        est.mode = out.mode as u8;
        est.substate = out.state;
        est.tau_cmd_nm = [
            out.knee
                .torque_at(frame.knee_pos(), frame.knee_vel())
                .unwrap_or(0.0),
            out.ankle
                .torque_at(frame.ankle_pos(), frame.ankle_vel())
                .unwrap_or(0.0),
        ];
        true
    }
}

/// Builds the configured policy, or explains why it cannot run (for the TCN: which model file
/// or card field is wrong). `config_file` anchors the relative paths of `[models]`.
pub fn make_policy(
    cfg: &RtConfig,
    config_file: &Path,
    policy: Policy,
) -> anyhow::Result<Box<dyn ControlPolicy>> {
    match policy {
        Policy::Impedance => Ok(Box::new(ImpedancePolicy(ImpedanceController::new(
            cfg.impedance.clone(),
            cfg.user.body_mass_kg as f32,
        )))),
        Policy::Tcn => Ok(Box::new(tcn::TcnPolicy::load(cfg, config_file)?)),
    }
}
