//! hwio's command gate and the local safe law: the small trusted core between an untrusted policy
//! and the actuators.
//!
//! Every cycle the gate gets the command that arrived for this cycle's frame (or nothing by the
//! deadline) and whether the supervisor allows policy commands. It applies a command only when it
//! answers this frame's `seq`, every value is finite, its joint modes are known, and the system is
//! armed; otherwise it applies the safe law, computed here from the current frame. Whatever is
//! applied is first clamped to the joint limits. When the gate falls back to the safe law, the
//! torque moves from the last applied torque to the safe law's over `ramp_cycles` cycles, so a
//! dropped network never causes a torque step. With a hold ([`Gate::with_hold`]) a missed
//! deadline right after an applied command first follows that command for a few cycles: a stalled
//! machine is bridged instead of answered by the safe law (docs/supervision.md, "A missed cycle").
//!
//! The safe law (docs/architecture.md §4.2): knee flexion damping, small extension damping (never zero torque
//! in stance, never a locked position) plus soft springs toward extension, stiffer while the foot
//! is loaded (damping only slows a loaded flexed knee, it cannot hold it) and softer in swing (so
//! the next landing is on an extended knee), where the knee flexes against a damping of its own
//! (the stance's held the swing knee straight); ankle a soft spring-damper toward neutral, or
//! toward a swing angle while unloaded. Every term is passive: a spring-damper toward a fixed
//! posture stores and dissipates energy, it never drives the leg.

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
    /// True when `cmd` asks for nothing beyond these limits (torque, gains, velocity set-point;
    /// position set-points are only clamped: a target just past the range is harmless).
    pub fn admits(&self, cmd: &JointCommand) -> bool {
        cmd.tau_ff_nm.abs() <= self.torque_nm
            && (0.0..=self.kp_max).contains(&cmd.kp)
            && (0.0..=self.kd_max).contains(&cmd.kd)
            && cmd.vel_rad_s.abs() <= self.velocity_rad_s
    }

    /// The joint-state guard, applied to every command whatever its source: `None` when `cmd`
    /// may act at joint state (`theta`, `theta_dot`); otherwise zero torque, because the
    /// command's torque there would push the joint further past its angle range (above
    /// `angle_max_rad` with a positive torque, below `angle_min_rad` with a negative one) or
    /// accelerate it further while it already moves faster than `velocity_rad_s`. Torque back
    /// into the range or against the motion is left alone.
    pub fn guard(&self, cmd: &JointCommand, theta: f32, theta_dot: f32) -> Option<JointCommand> {
        let tau = cmd.torque_at(theta, theta_dot)?;
        let outward =
            (theta > self.angle_max_rad && tau > 0.0) || (theta < self.angle_min_rad && tau < 0.0);
        let overspeed = theta_dot.abs() > self.velocity_rad_s && tau * theta_dot > 0.0;
        (outward || overspeed).then(|| JointCommand::torque(0.0))
    }

    /// What the gate applies of an accepted policy command `cmd` at joint state (`theta`,
    /// `theta_dot`) with good sensors: [`JointLimits::clamp`], then [`JointLimits::guard`].
    pub fn accept(&self, cmd: &JointCommand, theta: f32, theta_dot: f32) -> JointCommand {
        let c = self.clamp(cmd);
        self.guard(&c, theta, theta_dot).unwrap_or(c)
    }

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
    /// Knee stiffness toward full extension while the foot is loaded, Nm/rad: damping alone
    /// only slows a loaded flexed knee (stair ascent, a landing on a flexed knee) on its way to
    /// buckling; a soft spring holds it. 0 for damping only.
    pub knee_stance_stiffness: f32,
    /// Knee stiffness toward full extension while the foot is unloaded, Nm/rad: brings the knee
    /// out of swing flexion before the next landing (landing on a flexed knee buckles it). 0 for
    /// damping only.
    pub knee_swing_stiffness: f32,
    /// Knee damping while flexing with the foot unloaded, Nm·s/rad: a swing whose knee the
    /// flexion damping held straight cannot clear the ground (the user hikes the hip or trips),
    /// so in swing the knee may flex as a passive knee's does.
    pub knee_swing_flexion_damping: f32,
    /// Ankle equilibrium while the foot is unloaded, rad (dorsiflexion +): a toe held up clears
    /// the ground and the stair nosings; loaded, the ankle springs toward neutral.
    pub ankle_swing_angle: f32,
    /// Axial load above which the foot counts as loaded, N.
    pub stance_load_n: f32,
}

impl SafeLaw {
    /// The safe commands for the joint state in `frame`.
    ///
    /// The knee's damping depends on the direction of motion; the actuator evaluates one `kd`, so
    /// the direction is chosen from the velocity at this cycle.
    pub fn commands(&self, frame: &SensorFrame) -> (JointCommand, JointCommand) {
        self.commands_at(frame.knee_vel(), frame.axial_load_n)
    }

    /// The safe commands for knee velocity `knee_vel` and axial load `load_n`; an unknown
    /// (non-finite) velocity or load gets the flexion damping and the stance spring, the ones
    /// that support the user.
    pub fn commands_at(&self, knee_vel: f32, load_n: f32) -> (JointCommand, JointCommand) {
        let loaded = load_n > self.stance_load_n || !load_n.is_finite();
        let kd = if knee_vel < 0.0 && knee_vel.is_finite() {
            self.knee_extension_damping
        } else if loaded || !knee_vel.is_finite() {
            self.knee_flexion_damping
        } else {
            self.knee_swing_flexion_damping
        };
        let (kp, ankle_eq) = if loaded {
            (self.knee_stance_stiffness, 0.0)
        } else {
            (self.knee_swing_stiffness, self.ankle_swing_angle)
        };
        (
            JointCommand::impedance(0.0, 0.0, kp, kd, 0.0),
            JointCommand::impedance(ankle_eq, 0.0, self.ankle_stiffness, self.ankle_damping, 0.0),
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
    /// A torque, gain or velocity set-point beyond the joint limits, or a negative gain: a policy
    /// asking for that is broken, so none of its values are trusted (clamping is for what is
    /// applied, not a repair of garbage).
    OutOfRange,
    /// The command stopped changing although the gait phase did (see [`crate::plausibility::FrozenDetector`]).
    Frozen,
    /// The frame's sensors are invalid; the safe law runs on the last good joint state.
    BadSensors,
    /// The live and standby inference channels, in step on the same frames, asked for
    /// different torques ([`crate::plausibility::ChannelAgreement`]): one of them is wrong and
    /// which one is not known, so neither is applied.
    Disagree,
    /// The command's torque at the frame's state lasted outside the output envelope
    /// ([`crate::envelope::EnvelopeMonitor`]): plausible values, but not what a policy of this
    /// training asks for there.
    OutsideEnvelope,
}

impl Verdict {
    /// The wire code (`osl_msgs::verdict`).
    pub fn code(self) -> u8 {
        use osl_msgs::verdict as v;
        match self {
            Verdict::Applied => v::APPLIED,
            Verdict::Missing => v::MISSING,
            Verdict::WrongSeq => v::WRONG_SEQ,
            Verdict::Late => v::LATE,
            Verdict::NotFinite => v::NOT_FINITE,
            Verdict::UnknownMode => v::UNKNOWN_MODE,
            Verdict::NotArmed => v::NOT_ARMED,
            Verdict::OutOfRange => v::OUT_OF_RANGE,
            Verdict::Frozen => v::FROZEN,
            Verdict::BadSensors => v::BAD_SENSORS,
            Verdict::Disagree => v::DISAGREE,
            Verdict::OutsideEnvelope => v::OUTSIDE_ENVELOPE,
        }
    }
}

/// What the gate knows about a cycle besides the frame and the command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Checks {
    /// The command was seen before the deadline.
    pub on_time: bool,
    /// A fresh supervisor state allows policy commands.
    pub armed: bool,
    /// The command is frozen ([`crate::plausibility::FrozenDetector`]).
    pub frozen: bool,
    /// The inference channels disagree ([`crate::plausibility::ChannelAgreement`]).
    pub disagree: bool,
    /// The command is outside the output envelope ([`crate::envelope::EnvelopeMonitor`]).
    pub outside_envelope: bool,
    /// The frame's sensors passed hwio's plausibility checks (the policy's frame is trusted).
    pub sensors_ok: bool,
    /// The frame given to the gate describes the leg (implied by `sensors_ok`; also when only
    /// the load cell's zero moved, and the cycle corrected the gate's copy of the load by the
    /// offset it measured): the safe law and the joint-state guard use its joint state and load,
    /// though the policy's frame did not pass.
    pub joints_ok: bool,
}

impl Checks {
    /// Every check passed: on time, armed, nothing frozen or disagreeing, good sensors.
    pub const PASSED: Checks = Checks {
        on_time: true,
        armed: true,
        frozen: false,
        disagree: false,
        outside_envelope: false,
        sensors_ok: true,
        joints_ok: true,
    };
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
    /// Joints whose command the joint-state guard replaced ([`JointLimits::guard`]), bits of
    /// [`osl_msgs::joint_limited`].
    pub limited: u8,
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
    /// Joint state (angle, velocity of knee and ankle) and axial load of the last frame with
    /// good sensors.
    last_good: [f32; 5],
    hold: Hold,
}

/// The bounded continuation after a missed deadline ([`Gate::with_hold`]).
#[derive(Debug, Clone, Copy, Default)]
struct Hold {
    /// Longest run of consecutive missed cycles held; 0: none.
    cycles: u32,
    /// Control period, s (the set-point advances by its velocity times this per held cycle).
    period_s: f32,
    /// Missed cycles held since the last applied command.
    held: u32,
    /// The last applied commands, knee and ankle (limited, before the joint-state guard).
    last: Option<(JointCommand, JointCommand)>,
}

impl Hold {
    /// The `k`-th held cycle (1-based) of joint command `c`: an impedance set-point moved on
    /// along its own velocity, the feed-forward torque faded linearly so that it would reach
    /// zero one cycle after the hold; gains unchanged.
    fn continue_cmd(&self, c: &JointCommand, k: u32) -> JointCommand {
        let mut out = *c;
        if c.joint_mode() == Some(JointMode::Impedance) {
            out.pos_rad = c.pos_rad + c.vel_rad_s * self.period_s * k as f32;
        }
        out.tau_ff_nm = c.tau_ff_nm * (1.0 - k as f32 / (self.cycles + 1) as f32);
        out
    }
}

impl Gate {
    fn check(&self, cmd: Option<&ActuatorCommand>, seq: u64, k: Checks) -> Verdict {
        if !k.sensors_ok {
            return Verdict::BadSensors;
        }
        let Some(c) = cmd else {
            return Verdict::Missing;
        };
        if c.seq != seq {
            Verdict::WrongSeq
        } else if !k.on_time {
            Verdict::Late
        } else if !(c.knee.is_finite() && c.ankle.is_finite()) {
            Verdict::NotFinite
        } else if c.knee.joint_mode().is_none() || c.ankle.joint_mode().is_none() {
            Verdict::UnknownMode
        } else if !(self.knee.admits(&c.knee) && self.ankle.admits(&c.ankle)) {
            Verdict::OutOfRange
        } else if k.frozen {
            Verdict::Frozen
        } else if k.disagree {
            Verdict::Disagree
        } else if k.outside_envelope {
            Verdict::OutsideEnvelope
        } else if !k.armed {
            Verdict::NotArmed
        } else {
            Verdict::Applied
        }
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
            last_good: [0.0; 5],
            hold: Hold::default(),
        }
    }

    /// This gate with a bounded continuation: after a missed deadline (no command for the frame,
    /// one for another frame, or a late one) while armed, with good sensors, and the previous
    /// cycle under the policy, it keeps following the last applied command for at most `cycles`
    /// consecutive cycles ([`CommandSource::Hold`]; the verdict stays the miss), then the safe
    /// law ramps in from the held torque. A refused command, bad sensors or the supervisor
    /// leaving ACTIVE go to the safe law at once. `period_s` is the control period.
    pub fn with_hold(mut self, cycles: u32, period_s: f32) -> Self {
        self.hold = Hold {
            cycles,
            period_s,
            ..Hold::default()
        };
        self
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
        let checks = Checks {
            on_time,
            armed,
            ..Checks::PASSED
        };
        self.decide_checked(frame, cmd, checks)
    }

    /// [`Gate::decide`] with hwio's frozen-command and sensor verdicts. With bad sensors the
    /// safe law takes its supporting variant (flexion damping, stance spring) and ramps from the
    /// joint state of the last good frame (the actuator closes its impedance loop on its own
    /// encoder; the frame only picks the variant and the ramp).
    pub fn decide_checked(
        &mut self,
        frame: &SensorFrame,
        cmd: Option<&ActuatorCommand>,
        checks: Checks,
    ) -> GateOutput {
        let verdict = self.check(cmd, frame.seq, checks);
        // Good sensors include good joint readings.
        let joints_ok = checks.sensors_ok || checks.joints_ok;
        if joints_ok {
            self.last_good = [
                frame.knee_pos(),
                frame.knee_vel(),
                frame.ankle_pos(),
                frame.ankle_vel(),
                frame.axial_load_n,
            ];
        }
        let g = self.last_good;
        let (th, thd) = ([g[0], g[2]], [g[1], g[3]]);
        // A deadline miss right after policy commands, within the hold: follow the last one.
        let held = if matches!(
            verdict,
            Verdict::Missing | Verdict::WrongSeq | Verdict::Late
        ) && checks.armed
            && !self.in_safe
            && self.hold.held < self.hold.cycles
        {
            self.hold.last
        } else {
            None
        };
        let mut out = match (verdict, cmd, held) {
            (Verdict::Applied, Some(c), _) => {
                self.in_safe = false;
                self.ramp_left = 0;
                let (knee, ankle) = (self.knee.clamp(&c.knee), self.ankle.clamp(&c.ankle));
                let source = CommandSource::from_u8(c.source);
                self.hold.held = 0;
                self.hold.last = Some((knee, ankle));
                GateOutput {
                    knee,
                    ankle,
                    source,
                    verdict,
                    entered_safe: false,
                    limited: 0,
                }
            }
            (_, _, Some((knee, ankle))) => {
                self.hold.held += 1;
                let k = self.hold.held;
                GateOutput {
                    knee: self.knee.clamp(&self.hold.continue_cmd(&knee, k)),
                    ankle: self.ankle.clamp(&self.hold.continue_cmd(&ankle, k)),
                    source: CommandSource::Hold,
                    verdict,
                    entered_safe: false,
                    limited: 0,
                }
            }
            _ => {
                // With bad sensors the load and velocity are unknown: take the supporting choice
                // (flexion damping and the stance spring), the foot may have landed meanwhile.
                // With only the policy's frame refused (a moved load-cell zero, the gate's load
                // corrected), the frame's state picks both.
                let (mut knee, mut ankle) = if joints_ok {
                    self.safe.commands_at(thd[0], g[4])
                } else {
                    self.safe.commands_at(f32::NAN, f32::NAN)
                };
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
                    limited: 0,
                }
            }
        };
        // The frame's joint state is only known with good joint readings; otherwise the
        // actuator's own end stops and the safe law's damping are what is left.
        if joints_ok {
            let bits = [
                osl_msgs::joint_limited::KNEE,
                osl_msgs::joint_limited::ANKLE,
            ];
            for (j, (jc, lim)) in [(&mut out.knee, &self.knee), (&mut out.ankle, &self.ankle)]
                .into_iter()
                .enumerate()
            {
                if let Some(g) = lim.guard(jc, th[j], thd[j]) {
                    *jc = g;
                    out.limited |= bits[j];
                }
            }
        }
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

    /// The safe law of the tests: damping that resists flexion ten times more than extension,
    /// a sprung ankle, no knee stiffness (the gate's tests and the law's own test use the same).
    fn safe_law() -> SafeLaw {
        SafeLaw {
            knee_flexion_damping: 20.0,
            knee_extension_damping: 2.0,
            ankle_stiffness: 100.0,
            ankle_damping: 5.0,
            knee_stance_stiffness: 0.0,
            knee_swing_stiffness: 0.0,
            knee_swing_flexion_damping: 20.0,
            ankle_swing_angle: 0.0,
            stance_load_n: 100.0,
        }
    }

    fn gate() -> Gate {
        Gate::new(limits(), limits(), safe_law(), 4)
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

    /// Unloaded, the knee flexes against the swing's own damping and the ankle springs toward
    /// its swing angle; loaded, or with a load or velocity not known, the supporting variant.
    #[test]
    fn the_safe_law_lets_the_swing_knee_flex_and_holds_the_toe_up() {
        let law = SafeLaw {
            knee_swing_flexion_damping: 3.0,
            ankle_swing_angle: 0.1,
            knee_stance_stiffness: 50.0,
            knee_swing_stiffness: 10.0,
            ..safe_law()
        };
        // (knee velocity, load) -> (knee kp, knee kd, ankle set-point)
        let cases = [
            ((1.0, 0.0), (10.0, 3.0, 0.1)),
            ((-1.0, 0.0), (10.0, 2.0, 0.1)),
            ((1.0, 500.0), (50.0, 20.0, 0.0)),
            ((-1.0, 500.0), (50.0, 2.0, 0.0)),
            ((f32::NAN, 0.0), (10.0, 20.0, 0.1)),
            ((1.0, f32::NAN), (50.0, 20.0, 0.0)),
        ];
        for ((vel, load), (kp, kd, ankle)) in cases {
            let (k, a) = law.commands_at(vel, load);
            assert_eq!(
                (k.kp, k.kd, a.pos_rad),
                (kp, kd, ankle),
                "vel {vel}, load {load}"
            );
            assert_eq!((k.pos_rad, a.kp, a.kd), (0.0, 100.0, 5.0));
        }
    }

    /// The guard by hand: only torque that drives the joint further past its range (or
    /// accelerates it past the velocity limit) is replaced, and it is replaced by zero torque.
    #[test]
    fn the_joint_state_guard_removes_only_outward_torque() {
        let l = limits();
        let push = |t: f32| JointCommand::torque(t);
        // Inside the range: anything goes.
        assert_eq!(l.guard(&push(50.0), 1.0, 0.0), None);
        // Past the upper end (2.0 rad): flexion torque refused, extension torque kept.
        assert_eq!(
            l.guard(&push(5.0), 2.1, 0.0),
            Some(JointCommand::torque(0.0))
        );
        assert_eq!(l.guard(&push(-5.0), 2.1, 0.0), None);
        // Past the lower end (-0.05 rad): the other way round.
        assert_eq!(
            l.guard(&push(-5.0), -0.1, 0.0),
            Some(JointCommand::torque(0.0))
        );
        assert_eq!(l.guard(&push(5.0), -0.1, 0.0), None);
        // An impedance command is judged by the torque it makes at the state: a set-point past
        // the end pulls outward (kp 100 × 0.3 rad = +30 Nm at 2.1 rad).
        let imp = JointCommand::impedance(2.4, 0.0, 100.0, 0.0, 0.0);
        assert_eq!(l.guard(&imp, 2.1, 0.0), Some(JointCommand::torque(0.0)));
        assert_eq!(l.guard(&imp, 1.0, 0.0), None);
        // Over the velocity limit (10 rad/s): torque along the motion refused, braking kept.
        assert_eq!(
            l.guard(&push(5.0), 1.0, 11.0),
            Some(JointCommand::torque(0.0))
        );
        assert_eq!(l.guard(&push(-5.0), 1.0, 11.0), None);
        assert_eq!(
            l.guard(&push(-5.0), 1.0, -11.0),
            Some(JointCommand::torque(0.0))
        );
        // At the limit exactly, nothing happens (strictly past it does).
        assert_eq!(l.guard(&push(5.0), 2.0, 10.0), None);
    }

    /// The guard acts on the policy's command and on the safe law alike, and says so.
    #[test]
    fn the_guard_applies_whatever_the_source() {
        let mut g = gate();
        let mut f = frame(1, 0.0);
        f.channels[osl_msgs::ch::KNEE_POS] = 2.2;
        let o = g.decide(&f, Some(&torque_cmd(1, 40.0)), true, true);
        assert_eq!(o.verdict, Verdict::Applied);
        assert_eq!(o.knee, JointCommand::torque(0.0));
        assert_eq!(o.limited, osl_msgs::joint_limited::KNEE);
        // The ankle (at 0 rad) keeps its command.
        assert_eq!(o.ankle.tau_ff_nm, 0.0);
        // Safe law, knee flexing fast past the velocity limit: its damping brakes (kept)...
        let mut f = frame(2, 12.0);
        f.channels[osl_msgs::ch::KNEE_POS] = 1.0;
        let o = g.decide(&f, None, true, true);
        assert_eq!(o.source, CommandSource::SafeLaw);
        assert_eq!(o.limited, 0, "{o:?}");
        // ...but a policy torque along that motion is removed.
        let o = g.decide(&frame(3, 12.0), Some(&torque_cmd(3, 40.0)), true, true);
        assert_eq!(o.limited, osl_msgs::joint_limited::KNEE);
        assert_eq!(o.knee, JointCommand::torque(0.0));
        // In range and slow: untouched.
        let o = g.decide(&frame(4, 0.0), Some(&torque_cmd(4, 40.0)), true, true);
        assert_eq!((o.limited, o.knee.tau_ff_nm), (0, 40.0));
    }

    /// The hold by hand: after an applied swing set-point and a stance torque, up to `cycles`
    /// missed deadlines follow them (set-point moved along its velocity, torque fading), then the
    /// safe law ramps in from the held torque; a refused command or a disarm never holds.
    #[test]
    fn a_missed_cycle_is_held_within_the_bound_and_then_the_safe_law_takes_over() {
        let mut g = gate().with_hold(2, 0.01);
        let mut c = torque_cmd(1, 30.0);
        c.ankle = JointCommand::impedance(0.1, 2.0, 50.0, 1.0, 0.0);
        assert_eq!(
            g.decide(&frame(1, 0.0), Some(&c), true, true).verdict,
            Verdict::Applied
        );
        // First miss: held, 2/3 of the torque, the set-point 20 ms/s × 1 cycle on.
        let o = g.decide(&frame(2, 0.0), None, true, true);
        assert_eq!(
            (o.verdict, o.source),
            (Verdict::Missing, CommandSource::Hold)
        );
        assert!(!o.entered_safe && !g.in_safe());
        assert!((o.knee.tau_ff_nm - 20.0).abs() < 1e-4, "{o:?}");
        assert!((o.ankle.pos_rad - 0.12).abs() < 1e-6, "{o:?}");
        assert_eq!((o.ankle.kp, o.ankle.kd), (50.0, 1.0));
        // A late command for another frame is a miss like any other: second held cycle.
        let o = g.decide(&frame(3, 0.0), Some(&torque_cmd(2, 30.0)), true, true);
        assert_eq!(
            (o.verdict, o.source),
            (Verdict::WrongSeq, CommandSource::Hold)
        );
        assert!((o.knee.tau_ff_nm - 10.0).abs() < 1e-4);
        assert!((o.ankle.pos_rad - 0.14).abs() < 1e-6);
        // Third miss: past the bound, the safe law, ramping from the held 10 Nm (4 cycles).
        let o = g.decide(&frame(4, 0.0), None, true, true);
        assert_eq!(o.source, CommandSource::SafeLaw);
        assert!(o.entered_safe);
        assert!((o.knee.tau_ff_nm - 10.0 * 4.0 / 5.0).abs() < 1e-4, "{o:?}");
        // Back under the policy, the count starts again.
        g.decide(&frame(5, 0.0), Some(&torque_cmd(5, 30.0)), true, true);
        let o = g.decide(&frame(6, 0.0), None, true, true);
        assert_eq!(o.source, CommandSource::Hold);
        // A refused command is no miss: the safe law at once.
        g.decide(&frame(7, 0.0), Some(&torque_cmd(7, 30.0)), true, true);
        let o = g.decide(&frame(8, 0.0), Some(&torque_cmd(8, f32::NAN)), true, true);
        assert_eq!(
            (o.verdict, o.source),
            (Verdict::NotFinite, CommandSource::SafeLaw)
        );
        // Nor is a miss held when the supervisor does not allow policy commands.
        g.decide(&frame(9, 0.0), Some(&torque_cmd(9, 30.0)), true, true);
        let o = g.decide(&frame(10, 0.0), None, true, false);
        assert_eq!(o.source, CommandSource::SafeLaw);
        // Without a hold (the default gate) the first miss is the safe law.
        let mut g = gate();
        g.decide(&frame(1, 0.0), Some(&torque_cmd(1, 30.0)), true, true);
        assert_eq!(
            g.decide(&frame(2, 0.0), None, true, true).source,
            CommandSource::SafeLaw
        );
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
    fn out_of_range_commands_are_refused_and_everything_applied_is_clamped() {
        let mut g = gate();
        let cmd = ActuatorCommand {
            seq: 3,
            knee: JointCommand::impedance(5.0, 5.0, 900.0, 3.0, 50.0),
            ankle: JointCommand::torque(-1000.0),
            ..Default::default()
        };
        let o = g.decide(&frame(3, 0.0), Some(&cmd), true, true);
        assert_eq!(
            (o.verdict, o.source),
            (Verdict::OutOfRange, CommandSource::SafeLaw)
        );
        for bad in [
            JointCommand::impedance(0.0, 0.0, 1001.0, 0.0, 0.0),
            JointCommand::impedance(0.0, 0.0, 0.0, -1.0, 0.0),
            JointCommand::impedance(0.0, 11.0, 0.0, 0.0, 0.0),
        ] {
            let c = ActuatorCommand {
                knee: bad,
                ..torque_cmd(4, 0.0)
            };
            let o = g.decide(&frame(4, 0.0), Some(&c), true, true);
            assert_eq!(o.verdict, Verdict::OutOfRange, "{bad:?}");
        }
        // A position target past the range is only clamped.
        let ok = ActuatorCommand {
            knee: JointCommand::impedance(5.0, 5.0, 900.0, 3.0, 50.0),
            ..torque_cmd(5, 0.0)
        };
        let o = g.decide(&frame(5, 0.0), Some(&ok), true, true);
        assert_eq!(o.verdict, Verdict::Applied);
        assert_eq!(o.knee.pos_rad, 2.0);
        let l = limits();
        let c = l.clamp(&JointCommand::impedance(5.0, 50.0, 9000.0, -3.0, 500.0));
        assert_eq!(
            (c.pos_rad, c.vel_rad_s, c.kp, c.kd, c.tau_ff_nm),
            (2.0, 10.0, 1000.0, 0.0, 100.0)
        );
    }

    #[test]
    fn bad_sensors_run_the_safe_law_on_the_last_good_state() {
        let mut g = gate();
        // Flexing at 1 rad/s with good sensors, then a NaN frame.
        g.decide(&frame(1, 1.0), Some(&torque_cmd(1, 0.0)), true, true);
        let mut bad = frame(2, f32::NAN);
        bad.channels[osl_msgs::ch::KNEE_POS] = f32::NAN;
        let checks = Checks {
            sensors_ok: false,
            joints_ok: false,
            ..Checks::PASSED
        };
        let o = g.decide_checked(&bad, Some(&torque_cmd(2, 0.0)), checks);
        assert_eq!(o.verdict, Verdict::BadSensors);
        assert!(o.knee.is_finite() && o.ankle.is_finite(), "{o:?}");
        // Flexion damping (the supporting one), evaluated by the actuator on its own encoder.
        assert_eq!(o.knee.kd, 20.0);
    }

    /// A frame refused for its load cell alone (a moved zero, the load corrected for the gate)
    /// still describes the leg: the safe law picks the damping from its velocity and the spring
    /// from its load (here off the ground: the swing spring); without it, the supporting choice.
    #[test]
    fn a_frame_refused_for_its_load_alone_runs_the_safe_law_on_its_joints() {
        let safe = SafeLaw {
            knee_stance_stiffness: 50.0,
            knee_swing_stiffness: 10.0,
            ..safe_law()
        };
        for (joints_ok, kd, kp) in [(true, 2.0, 10.0), (false, 20.0, 50.0)] {
            let mut g = Gate::new(limits(), limits(), safe, 4);
            g.decide(&frame(1, 1.0), Some(&torque_cmd(1, 0.0)), true, true);
            // Extending at 1 rad/s, foot off the ground (load 0 < 100 N).
            let checks = Checks {
                sensors_ok: false,
                joints_ok,
                ..Checks::PASSED
            };
            let o = g.decide_checked(&frame(2, -1.0), Some(&torque_cmd(2, 0.0)), checks);
            assert_eq!(o.verdict, Verdict::BadSensors);
            assert_eq!((o.knee.kd, o.knee.kp), (kd, kp), "joints_ok {joints_ok}");
        }
    }

    #[test]
    fn frozen_commands_are_refused() {
        let mut g = gate();
        let checks = Checks {
            frozen: true,
            ..Checks::PASSED
        };
        let o = g.decide_checked(&frame(1, 0.0), Some(&torque_cmd(1, 5.0)), checks);
        assert_eq!(
            (o.verdict, o.source),
            (Verdict::Frozen, CommandSource::SafeLaw)
        );
    }

    #[test]
    fn safe_knee_damping_resists_flexion_more_than_extension() {
        let s = safe_law();
        let (k, a) = s.commands(&frame(0, 1.0));
        assert_eq!(k.torque_at(0.3, 1.0), Some(-20.0));
        let (k2, _) = s.commands(&frame(0, -1.0));
        assert_eq!(k2.torque_at(0.3, -1.0), Some(2.0));
        // Ankle pulled back toward neutral.
        assert_eq!(a.torque_at(0.1, 0.0), Some(-10.0));
    }
}
