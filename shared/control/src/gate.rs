//! hwio's command gate and the local safe law: the small trusted core between an untrusted policy
//! and the actuators.
//!
//! Every cycle the gate gets the command that arrived for this cycle's frame (or nothing by the
//! deadline) and whether the supervisor allows policy commands. It applies a command only when it
//! answers this frame's `seq`, every value is finite, its joint modes are known, and the system is
//! armed; otherwise it applies the safe law, computed here from the current frame. Whatever is
//! applied is first clamped to the joint limits. When the gate falls back to the safe law, the
//! torque moves from the last applied torque to the safe law's over `ramp_cycles` cycles, so a
//! dropped network never causes a torque step.
//!
//! The safe law (DESIGN.md §4): knee flexion damping, small extension damping (never zero torque
//! in stance, never a locked position); ankle a soft spring-damper toward neutral.

use osl_msgs::{ActuatorCommand, CommandSource, JointCommand, JointMode, SensorFrame};

/// Limits of one joint, applied to every command whatever its source.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    /// Largest feed-forward torque magnitude, Nm (the actuator's own torque limit bounds the total).
    pub torque_nm: f32,
    /// Largest velocity set-point magnitude, rad/s.
    pub velocity_rad_s: f32,
    /// Position set-points are clamped into `[angle_min_rad, angle_max_rad]`.
    pub angle_min_rad: f32,
    /// Upper end of the position range, rad.
    pub angle_max_rad: f32,
    /// Largest stiffness, Nm/rad.
    pub kp_max: f32,
    /// Largest damping, Nm·s/rad.
    pub kd_max: f32,
}

impl JointLimits {
    /// `cmd` with every set-point and gain clamped into the limits. Gains below zero become zero:
    /// a negative gain would make the joint unstable.
    pub fn clamp(&self, cmd: &JointCommand) -> JointCommand {
        JointCommand {
            mode: cmd.mode,
            _reserved: [0; 3],
            tau_ff_nm: cmd.tau_ff_nm.clamp(-self.torque_nm, self.torque_nm),
            pos_rad: cmd.pos_rad.clamp(self.angle_min_rad, self.angle_max_rad),
            vel_rad_s: cmd
                .vel_rad_s
                .clamp(-self.velocity_rad_s, self.velocity_rad_s),
            kp: cmd.kp.clamp(0.0, self.kp_max),
            kd: cmd.kd.clamp(0.0, self.kd_max),
        }
    }
}

/// Safe-law gains in absolute units (already scaled by body mass).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafeLaw {
    /// Knee damping while flexing, Nm·s/rad.
    pub knee_flexion_damping: f32,
    /// Knee damping while extending, Nm·s/rad.
    pub knee_extension_damping: f32,
    /// Ankle stiffness toward 0 rad, Nm/rad.
    pub ankle_stiffness: f32,
    /// Ankle damping, Nm·s/rad.
    pub ankle_damping: f32,
}

impl SafeLaw {
    /// The safe commands for the joint state in `frame`.
    ///
    /// The knee's damping depends on the direction of motion; the actuator evaluates one `kd`, so
    /// the direction is chosen from the velocity at this cycle.
    pub fn commands(&self, frame: &SensorFrame) -> (JointCommand, JointCommand) {
        let kd = if frame.knee_vel() >= 0.0 {
            self.knee_flexion_damping
        } else {
            self.knee_extension_damping
        };
        (
            JointCommand::impedance(0.0, 0.0, 0.0, kd, 0.0),
            JointCommand::impedance(0.0, 0.0, self.ankle_stiffness, self.ankle_damping, 0.0),
        )
    }
}

/// Why the gate did what it did this cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// The policy's command was applied.
    Applied,
    /// No command for this frame arrived before the deadline.
    Missing,
    /// A command arrived but answers another frame.
    WrongSeq,
    /// The command for this frame was only seen after the deadline.
    Late,
    /// A value is NaN or infinite.
    NotFinite,
    /// A joint mode no actuator knows.
    UnknownMode,
    /// The supervisor does not allow policy commands (standby, safe, fault, or its state is stale).
    NotArmed,
}

/// What to send to the actuators this cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateOutput {
    /// Knee command (limited).
    pub knee: JointCommand,
    /// Ankle command (limited).
    pub ankle: JointCommand,
    /// Who it came from.
    pub source: CommandSource,
    /// Why.
    pub verdict: Verdict,
    /// True on the cycle the gate switched from a policy command to the safe law.
    pub entered_safe: bool,
}

/// The command gate. Pure: no I/O, no allocation.
#[derive(Debug, Clone)]
pub struct Gate {
    knee: JointLimits,
    ankle: JointLimits,
    safe: SafeLaw,
    ramp_cycles: u32,
    in_safe: bool,
    ramp_left: u32,
    ramp_offset: [f32; 2],
    last_tau: [f32; 2],
}

fn check(cmd: Option<&ActuatorCommand>, seq: u64, on_time: bool, armed: bool) -> Verdict {
    let Some(c) = cmd else {
        return Verdict::Missing;
    };
    if c.seq != seq {
        Verdict::WrongSeq
    } else if !on_time {
        Verdict::Late
    } else if !(c.knee.is_finite() && c.ankle.is_finite()) {
        Verdict::NotFinite
    } else if c.knee.joint_mode().is_none() || c.ankle.joint_mode().is_none() {
        Verdict::UnknownMode
    } else if !armed {
        Verdict::NotArmed
    } else {
        Verdict::Applied
    }
}

impl Gate {
    /// A gate that starts in the safe law (nothing is trusted before the first good command).
    pub fn new(knee: JointLimits, ankle: JointLimits, safe: SafeLaw, ramp_cycles: u32) -> Self {
        Gate {
            knee,
            ankle,
            safe,
            ramp_cycles: ramp_cycles.max(1),
            in_safe: true,
            ramp_left: 0,
            ramp_offset: [0.0; 2],
            last_tau: [0.0; 2],
        }
    }

    /// True while the safe law is applied.
    pub fn in_safe(&self) -> bool {
        self.in_safe
    }

    /// Decides this cycle's actuator commands.
    ///
    /// `cmd` is the newest command received for this cycle (None if nothing arrived),
    /// `on_time` whether it was seen before the deadline, `armed` whether a fresh supervisor state
    /// allows policy commands.
    pub fn decide(
        &mut self,
        frame: &SensorFrame,
        cmd: Option<&ActuatorCommand>,
        on_time: bool,
        armed: bool,
    ) -> GateOutput {
        let verdict = check(cmd, frame.seq, on_time, armed);
        let (th, thd) = (
            [frame.knee_pos(), frame.ankle_pos()],
            [frame.knee_vel(), frame.ankle_vel()],
        );
        let mut out = match (verdict, cmd) {
            (Verdict::Applied, Some(c)) => {
                self.in_safe = false;
                self.ramp_left = 0;
                GateOutput {
                    knee: self.knee.clamp(&c.knee),
                    ankle: self.ankle.clamp(&c.ankle),
                    source: CommandSource::from_u8(c.source),
                    verdict,
                    entered_safe: false,
                }
            }
            _ => {
                let (mut knee, mut ankle) = self.safe.commands(frame);
                let entered = !self.in_safe;
                if entered {
                    // Start the ramp from the torque the last policy command produced here.
                    self.ramp_left = self.ramp_cycles;
                    for (j, jc) in [&knee, &ankle].into_iter().enumerate() {
                        let safe_tau = jc.torque_at(th[j], thd[j]).unwrap_or(0.0);
                        self.ramp_offset[j] = self.last_tau[j] - safe_tau;
                    }
                }
                self.in_safe = true;
                if self.ramp_left > 0 {
                    let w = self.ramp_left as f32 / (self.ramp_cycles + 1) as f32;
                    knee.tau_ff_nm = self.ramp_offset[0] * w;
                    ankle.tau_ff_nm = self.ramp_offset[1] * w;
                    self.ramp_left -= 1;
                }
                GateOutput {
                    knee: self.knee.clamp(&knee),
                    ankle: self.ankle.clamp(&ankle),
                    source: CommandSource::SafeLaw,
                    verdict,
                    entered_safe: entered,
                }
            }
        };
        for (j, jc) in [&mut out.knee, &mut out.ankle].into_iter().enumerate() {
            if jc.joint_mode() == Some(JointMode::Torque) {
                jc.kp = 0.0;
                jc.kd = 0.0;
            }
            self.last_tau[j] = jc.torque_at(th[j], thd[j]).unwrap_or(0.0);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> JointLimits {
        JointLimits {
            torque_nm: 100.0,
            velocity_rad_s: 10.0,
            angle_min_rad: -0.05,
            angle_max_rad: 2.0,
            kp_max: 1000.0,
            kd_max: 50.0,
        }
    }

    fn gate() -> Gate {
        let safe = SafeLaw {
            knee_flexion_damping: 20.0,
            knee_extension_damping: 2.0,
            ankle_stiffness: 100.0,
            ankle_damping: 5.0,
        };
        Gate::new(limits(), limits(), safe, 4)
    }

    fn frame(seq: u64, knee_vel: f32) -> SensorFrame {
        let mut f = SensorFrame {
            seq,
            ..Default::default()
        };
        f.channels[osl_msgs::ch::KNEE_POS] = 0.3;
        f.channels[osl_msgs::ch::KNEE_VEL] = knee_vel;
        f
    }

    fn torque_cmd(seq: u64, knee: f32) -> ActuatorCommand {
        ActuatorCommand {
            seq,
            knee: JointCommand::torque(knee),
            ankle: JointCommand::torque(0.0),
            source: CommandSource::Impedance as u8,
            ..Default::default()
        }
    }

    #[test]
    fn applies_a_fresh_valid_armed_command() {
        let mut g = gate();
        let o = g.decide(&frame(5, 0.0), Some(&torque_cmd(5, -30.0)), true, true);
        assert_eq!(
            (o.verdict, o.source),
            (Verdict::Applied, CommandSource::Impedance)
        );
        assert_eq!(o.knee.tau_ff_nm, -30.0);
        assert!(!g.in_safe());
    }

    #[test]
    fn refuses_stale_garbage_and_unarmed_commands() {
        let cases: [(Option<ActuatorCommand>, bool, Verdict); 5] = [
            (None, true, Verdict::Missing),
            (Some(torque_cmd(4, 1.0)), true, Verdict::WrongSeq),
            (Some(torque_cmd(5, f32::NAN)), true, Verdict::NotFinite),
            (
                Some(ActuatorCommand {
                    knee: JointCommand {
                        mode: 7,
                        ..Default::default()
                    },
                    ..torque_cmd(5, 0.0)
                }),
                true,
                Verdict::UnknownMode,
            ),
            (Some(torque_cmd(5, 1.0)), false, Verdict::NotArmed),
        ];
        let mut g = gate();
        let late = g.decide(&frame(5, 0.5), Some(&torque_cmd(5, 1.0)), false, true);
        assert_eq!(
            (late.verdict, late.source),
            (Verdict::Late, CommandSource::SafeLaw)
        );
        for (cmd, armed, want) in cases {
            let mut g = gate();
            let o = g.decide(&frame(5, 0.5), cmd.as_ref(), true, armed);
            assert_eq!(o.verdict, want);
            assert_eq!(o.source, CommandSource::SafeLaw);
            // Flexing knee under the safe law: extension (negative) torque, never zero.
            let tau = o.knee.torque_at(0.3, 0.5).expect("known mode");
            assert!(tau < 0.0, "{want:?}: knee torque {tau}");
        }
    }

    #[test]
    fn falling_back_ramps_without_a_torque_step() {
        let mut g = gate();
        let f = frame(1, 0.0);
        g.decide(&f, Some(&torque_cmd(1, -60.0)), true, true);
        let mut prev = -60.0f32;
        let mut taus = Vec::new();
        for seq in 2..10 {
            let o = g.decide(&frame(seq, 0.0), None, true, true);
            assert_eq!(o.entered_safe, seq == 2);
            let tau = o.knee.torque_at(0.3, 0.0).expect("mode");
            assert!(
                (tau - prev).abs() <= 60.0 / 4.0 + 1e-3,
                "step {prev} -> {tau}"
            );
            prev = tau;
            taus.push(tau);
        }
        // After the ramp, pure safe law: zero torque at zero velocity.
        assert_eq!(*taus.last().expect("taus"), 0.0);
    }

    #[test]
    fn limits_clamp_every_source() {
        let mut g = gate();
        let cmd = ActuatorCommand {
            seq: 3,
            knee: JointCommand::impedance(5.0, 50.0, 9000.0, -3.0, 500.0),
            ankle: JointCommand::torque(-1000.0),
            ..Default::default()
        };
        let o = g.decide(&frame(3, 0.0), Some(&cmd), true, true);
        assert_eq!(o.knee.pos_rad, 2.0);
        assert_eq!(o.knee.vel_rad_s, 10.0);
        assert_eq!(o.knee.kp, 1000.0);
        assert_eq!(o.knee.kd, 0.0);
        assert_eq!(o.knee.tau_ff_nm, 100.0);
        assert_eq!(o.ankle.tau_ff_nm, -100.0);
    }

    #[test]
    fn safe_knee_damping_resists_flexion_more_than_extension() {
        let s = SafeLaw {
            knee_flexion_damping: 20.0,
            knee_extension_damping: 2.0,
            ankle_stiffness: 100.0,
            ankle_damping: 5.0,
        };
        let (k, a) = s.commands(&frame(0, 1.0));
        assert_eq!(k.torque_at(0.3, 1.0), Some(-20.0));
        let (k2, _) = s.commands(&frame(0, -1.0));
        assert_eq!(k2.torque_at(0.3, -1.0), Some(2.0));
        // Ankle pulled back toward neutral.
        assert_eq!(a.torque_at(0.1, 0.0), Some(-10.0));
    }
}
