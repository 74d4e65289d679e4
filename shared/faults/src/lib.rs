//! The corruptions `osl-fault` injects, as pure functions of the command or frame and of how long
//! the fault has lasted. The services' hooks (osl-infer's on the command after the policy,
//! osl-hwio's on the frame before its checks) take their requests from the bus and call these;
//! `osl-fault`'s in-process twin runs call the very same ones, so a fault means one thing in both
//! (docs/supervision.md, "Faults").
//!
//! Nothing here allocates: the hooks run inside the 10 ms path.

use std::time::Duration;

use osl_msgs::{ActuatorCommand, FaultKind, JointCommand, SensorFrame, ch};

/// Full-scale axial reading of the simulated load cell, N (what a saturated cell reports).
pub const LOADCELL_FULL_SCALE_N: f32 = 4500.0;
/// Standard gravity, m/s² (a body-weight offset in newtons).
const G: f32 = 9.81;
/// Frames a [`FrameFaults`] remembers: the longest [`FaultKind::SensorDelay`] is one less.
pub const FRAME_HISTORY: usize = 8;

/// What the command hook wants done with this answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Effect {
    /// Publish as is.
    None,
    /// Sleep this long before publishing.
    Delay(Duration),
}

/// What a command corruption needs to know of the leg.
#[derive(Debug, Clone, Copy)]
pub struct CommandCtx {
    /// The knee's torque limit, Nm (scales [`FaultKind::OutOfRange`]).
    pub knee_torque_limit_nm: f32,
    /// The user's body mass, kg (torques in Nm/kg).
    pub mass_kg: f32,
    /// Cycle period, s (the drift's clock).
    pub period_s: f32,
}

/// One active command fault (osl-infer's side).
#[derive(Debug, Clone)]
pub struct CommandFault {
    kind: FaultKind,
    param: f32,
    cycles: u32,
    frozen: Option<(JointCommand, JointCommand)>,
}

fn or_default(param: f32, default: f32) -> f32 {
    if param != 0.0 && param.is_finite() {
        param
    } else {
        default
    }
}

impl CommandFault {
    /// Fault `kind` with `param` (0: the kind's default, see [`FaultKind`]).
    pub fn new(kind: FaultKind, param: f32) -> Self {
        CommandFault {
            kind,
            param,
            cycles: 0,
            frozen: None,
        }
    }

    /// The fault.
    pub fn kind(&self) -> FaultKind {
        self.kind
    }

    /// Steps (10 ms each) the policy's swing horizon is to be shifted by
    /// ([`FaultKind::HorizonShift`]; 0 for every other fault). The hook sets it on the policy
    /// before the step, since the shift acts between the model and the law.
    pub fn horizon_shift_steps(&self, ctx: &CommandCtx) -> usize {
        match self.kind {
            FaultKind::HorizonShift => {
                let ms = or_default(self.param, 100.0).clamp(0.0, 1e4);
                (ms / (ctx.period_s * 1e3)).round() as usize
            }
            _ => 0,
        }
    }

    /// Corrupts `cmd` (already stamped with the frame's seq) for one cycle and marks it
    /// (`fault_mark = 1`) when the kind alters commands.
    pub fn apply(&mut self, cmd: &mut ActuatorCommand, ctx: &CommandCtx) -> Effect {
        let elapsed_s = self.cycles as f32 * ctx.period_s;
        self.cycles = self.cycles.saturating_add(1);
        cmd.fault_mark = 1;
        let p = self.param;
        match self.kind {
            FaultKind::Late => {
                return Effect::Delay(Duration::from_secs_f32(or_default(p, 8.0) / 1000.0));
            }
            FaultKind::NaN => cmd.knee.tau_ff_nm = f32::NAN,
            FaultKind::OutOfRange => {
                cmd.knee = JointCommand::torque(-or_default(p, 10.0) * ctx.knee_torque_limit_nm);
            }
            FaultKind::Frozen => {
                let (k, a) = *self.frozen.get_or_insert((cmd.knee, cmd.ankle));
                cmd.knee = k;
                cmd.ankle = a;
            }
            FaultKind::WrongSeq => cmd.seq = cmd.seq.wrapping_sub(1),
            FaultKind::TorqueBias => {
                let b = or_default(p, 0.3) * ctx.mass_kg;
                cmd.knee.tau_ff_nm += b;
                cmd.ankle.tau_ff_nm += b;
            }
            FaultKind::Gain => {
                let g = or_default(p, 0.5);
                for j in [&mut cmd.knee, &mut cmd.ankle] {
                    j.tau_ff_nm *= g;
                    j.kp *= g;
                    j.kd *= g;
                }
            }
            FaultKind::SignFlip => {
                let a = &mut cmd.ankle;
                a.tau_ff_nm = -a.tau_ff_nm;
                a.pos_rad = -a.pos_rad;
                a.vel_rad_s = -a.vel_rad_s;
            }
            FaultKind::OutputDrift => {
                cmd.knee.tau_ff_nm += or_default(p, 0.2) * ctx.mass_kg * elapsed_s;
            }
            // Applied inside the policy ([`Self::horizon_shift_steps`]); marked here, on the
            // commands it shaped.
            FaultKind::HorizonShift => {}
            _ => cmd.fault_mark = 0,
        }
        Effect::None
    }
}

/// The frame corruptions (osl-hwio's side, simulator only) with the recent clean frames a
/// delay needs. Every frame passes through [`FrameFaults::apply`], faulted or not.
#[derive(Debug, Clone)]
pub struct FrameFaults {
    active: Option<(FaultKind, f32)>,
    stuck: Option<SensorFrame>,
    history: [SensorFrame; FRAME_HISTORY],
    seen: u64,
}

impl Default for FrameFaults {
    fn default() -> Self {
        FrameFaults {
            active: None,
            stuck: None,
            history: [SensorFrame::default(); FRAME_HISTORY],
            seen: 0,
        }
    }
}

impl FrameFaults {
    /// Starts fault `kind` with `param` (0: the kind's default) from the next frame on.
    pub fn start(&mut self, kind: FaultKind, param: f32) {
        self.active = Some((kind, param));
        self.stuck = None;
    }

    /// Ends the active fault.
    pub fn clear(&mut self) {
        self.active = None;
    }

    /// The active fault.
    pub fn active(&self) -> Option<FaultKind> {
        self.active.map(|(k, _)| k)
    }

    /// Remembers the clean `frame`, then corrupts it per the active fault for a user of
    /// `mass_kg`; true when it did.
    pub fn apply(&mut self, frame: &mut SensorFrame, mass_kg: f32) -> bool {
        self.history[(self.seen % FRAME_HISTORY as u64) as usize] = *frame;
        self.seen += 1;
        let Some((kind, param)) = self.active else {
            return false;
        };
        match kind {
            FaultKind::SensorDropout => frame.valid = 0,
            FaultKind::SensorStuck => {
                // The readings stick; the simulator's truth (for evaluation) stays current.
                let truth = frame.truth;
                *frame = *self.stuck.get_or_insert(*frame);
                frame.truth = truth;
            }
            FaultKind::SensorSpike => {
                if !self.seen.is_multiple_of(2) {
                    return false;
                }
                let p = or_default(param, 40.0);
                frame.channels[ch::KNEE_VEL] += p;
                frame.channels[ch::LC_FZ] += 25.0 * p;
                frame.axial_load_n = frame.channels[ch::LC_FZ];
            }
            FaultKind::SensorNaN => {
                frame.channels[ch::KNEE_POS] = f32::NAN;
                frame.channels[ch::KNEE_VEL] = f32::NAN;
            }
            FaultKind::LoadSaturation => {
                frame.channels[ch::LC_FZ] = LOADCELL_FULL_SCALE_N;
                frame.axial_load_n = LOADCELL_FULL_SCALE_N;
            }
            FaultKind::SensorDelay => {
                let n = (or_default(param, 1.0).round() as u64).clamp(1, FRAME_HISTORY as u64 - 1);
                // Before enough frames were seen the oldest one stands in.
                let back = n.min(self.seen - 1);
                let old = self.history[((self.seen - 1 - back) % FRAME_HISTORY as u64) as usize];
                frame.channels = old.channels;
                frame.axial_load_n = old.axial_load_n;
            }
            FaultKind::LoadOffset => {
                let d = or_default(param, 0.15) * mass_kg * G;
                frame.channels[ch::LC_FZ] += d;
                frame.axial_load_n += d;
            }
            FaultKind::ImuBias => {
                frame.channels[ch::IMU_THIGH + ch::GYRO_Y] += or_default(param, 0.1);
            }
            FaultKind::EncoderOffset => {
                frame.channels[ch::KNEE_POS] += or_default(param, 5.0).to_radians();
            }
            _ => return false,
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctx() -> CommandCtx {
        CommandCtx {
            knee_torque_limit_nm: 100.0,
            mass_kg: 80.0,
            period_s: 0.01,
        }
    }

    fn torque_cmd(knee: f32, ankle: f32) -> ActuatorCommand {
        ActuatorCommand {
            knee: JointCommand::torque(knee),
            ankle: JointCommand::torque(ankle),
            ..Default::default()
        }
    }

    #[test]
    fn in_range_command_faults_change_the_torque_by_their_parameter() {
        let mut c = torque_cmd(10.0, -20.0);
        CommandFault::new(FaultKind::TorqueBias, -0.3).apply(&mut c, &ctx());
        assert_eq!((c.knee.tau_ff_nm, c.ankle.tau_ff_nm), (-14.0, -44.0));
        assert_eq!(c.fault_mark, 1);
        let mut c = torque_cmd(10.0, -20.0);
        CommandFault::new(FaultKind::Gain, 1.5).apply(&mut c, &ctx());
        assert_eq!((c.knee.tau_ff_nm, c.ankle.tau_ff_nm), (15.0, -30.0));
        let mut c = torque_cmd(10.0, -20.0);
        CommandFault::new(FaultKind::SignFlip, 0.0).apply(&mut c, &ctx());
        assert_eq!((c.knee.tau_ff_nm, c.ankle.tau_ff_nm), (10.0, 20.0));
        // The drift grows with the fault's age: 0.2 Nm/kg/s × 80 kg × 1 s after 100 cycles.
        let mut d = CommandFault::new(FaultKind::OutputDrift, 0.0);
        let mut c = torque_cmd(0.0, 0.0);
        for _ in 0..=100 {
            c = torque_cmd(0.0, 0.0);
            d.apply(&mut c, &ctx());
        }
        assert!(
            (c.knee.tau_ff_nm - 16.0).abs() < 1e-3,
            "{}",
            c.knee.tau_ff_nm
        );
    }

    #[test]
    fn a_delayed_frame_reads_the_frame_n_cycles_back_and_keeps_its_own_truth() {
        let mut f = FrameFaults::default();
        let frame = |i: u32| {
            let mut x = SensorFrame::default();
            x.channels[ch::KNEE_POS] = i as f32;
            x.truth.gait_phase = i as f32;
            x
        };
        for i in 0..5 {
            assert!(!f.apply(&mut frame(i), 80.0));
        }
        f.start(FaultKind::SensorDelay, 3.0);
        let mut x = frame(5);
        assert!(f.apply(&mut x, 80.0));
        assert_eq!(x.channels[ch::KNEE_POS], 2.0);
        assert_eq!(x.truth.gait_phase, 5.0);
        let mut x = frame(6);
        f.apply(&mut x, 80.0);
        assert_eq!(x.channels[ch::KNEE_POS], 3.0, "still changing");
        f.clear();
        let mut x = frame(7);
        assert!(!f.apply(&mut x, 80.0));
        assert_eq!(x.channels[ch::KNEE_POS], 7.0);
    }

    #[test]
    fn a_load_offset_is_a_share_of_body_weight() {
        let mut f = FrameFaults::default();
        f.start(FaultKind::LoadOffset, -0.15);
        let mut x = SensorFrame::default();
        x.channels[ch::LC_FZ] = 500.0;
        x.axial_load_n = 500.0;
        f.apply(&mut x, 80.0);
        assert!((x.axial_load_n - (500.0 - 0.15 * 80.0 * 9.81)).abs() < 1e-3);
        assert_eq!(x.axial_load_n, x.channels[ch::LC_FZ]);
    }
}
