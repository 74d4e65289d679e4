//! The motor side of the AK protocols, for tests: [`MotorSim`] decodes what a drive receives and
//! encodes what it answers; [`LegNode`] puts two of them on a bus in front of the simulated leg, so
//! hwio's CAN backend can be exercised against "drives" whose joints move under its torques.
//!
//! Each drive models the firmware's command timeout (the last layer of docs/architecture.md §4.7, independent
//! of Linux): once no command has arrived for the configured `drive_timeout_ms`, the drive stops
//! executing the last one and damps the joint (`-B·θ̇`, capped), like moteus's default
//! "zero velocity" timeout mode; a new command resumes normal operation. So a dead hwio ends in
//! damping, not in the last torque it sent.

use osl_can::ak::{self, AkModel, Transmission, mit, servo};
use osl_can::{CanBus, CanFrame, Event};
use osl_config::hw::{ActuatorCfg, ActuatorMode, HwCfg};
use osl_msgs::{JointCommand, SensorFrame};
use osl_sim::{SimConfig, Simulator};

/// One simulated AK drive.
#[derive(Debug, Clone, Copy)]
pub struct MotorSim {
    /// Controller id.
    pub id: u8,
    /// Model limits.
    pub model: AkModel,
    /// Transmission to the joint.
    pub tx: Transmission,
    /// Output position (deg) at joint zero.
    pub zero_deg: f32,
    /// Protocol mode.
    pub mode: ActuatorMode,
    /// Powered (power-on / enter received, no power-off / exit since).
    pub enabled: bool,
    /// Joint torque the drive produces at the present state.
    pub torque_nm: f32,
    /// Error code to report in feedback (tests set it).
    pub fault_code: u8,
    /// Last MIT command (output shaft), evaluated against the joint state each step.
    mit_cmd: Option<mit::MitCommand>,
    /// Frames this drive accepted.
    pub commands: u64,
    /// Command timeout, s (`drive_timeout_ms` of the config).
    pub timeout_s: f32,
    /// Joint-side damping in the timeout state, Nm·s/rad.
    pub timeout_damping: f32,
    /// Largest joint torque in the timeout state, Nm.
    pub timeout_max_torque_nm: f32,
    /// Time since the last accepted command, s.
    since_command_s: f32,
    /// A command was accepted since power-on (before it, there is nothing to time out).
    commanded: bool,
    /// In the timeout state.
    pub timed_out: bool,
    /// Times the drive entered the timeout state.
    pub timeouts: u64,
    /// Joint torque of the last executed command at the moment the timeout fired, Nm.
    pub torque_at_timeout_nm: f32,
    /// Joint velocity the drive last computed its torque from, rad/s.
    pub velocity_rad_s: f32,
}

/// Joint-side damping of the drives' timeout state unless the caller sets another, Nm·s/rad.
pub const TIMEOUT_DAMPING: f32 = 10.0;
/// Largest joint torque of the timeout state unless the caller sets another, Nm.
pub const TIMEOUT_MAX_TORQUE_NM: f32 = 40.0;

impl MotorSim {
    /// A drive configured like `a`.
    pub fn new(a: &ActuatorCfg, mode: ActuatorMode) -> Self {
        let model = ak::model(&a.model).unwrap_or(ak::AK80_9);
        MotorSim {
            id: a.can_id,
            model,
            tx: Transmission {
                belt_ratio: a.belt_ratio as f32,
                kt_nm_per_a: a.kt_nm_per_a as f32,
                direction: f32::from(a.direction),
                model,
            },
            zero_deg: a.zero_deg as f32,
            mode,
            enabled: false,
            torque_nm: 0.0,
            fault_code: 0,
            mit_cmd: None,
            commands: 0,
            timeout_s: a.drive_timeout_ms as f32 * 1e-3,
            timeout_damping: TIMEOUT_DAMPING,
            timeout_max_torque_nm: TIMEOUT_MAX_TORQUE_NM,
            since_command_s: 0.0,
            commanded: false,
            timed_out: false,
            timeouts: 0,
            torque_at_timeout_nm: 0.0,
            velocity_rad_s: 0.0,
        }
    }

    fn command_arrived(&mut self) {
        self.since_command_s = 0.0;
        self.commanded = true;
        self.timed_out = false;
    }

    /// Advances the drive's clock by `dt_s`: the command timeout fires once no command has been
    /// accepted for longer than [`timeout_s`](Self::timeout_s).
    pub fn advance(&mut self, dt_s: f32) {
        self.since_command_s += dt_s;
        if self.enabled
            && self.commanded
            && !self.timed_out
            && self.since_command_s > self.timeout_s
        {
            self.timed_out = true;
            self.timeouts += 1;
            self.torque_at_timeout_nm = self.torque_nm;
        }
    }

    /// Takes a frame off the bus; true when it was addressed to this drive and asks for an
    /// immediate answer (power-on, MIT commands).
    pub fn on_frame(&mut self, f: &CanFrame) -> bool {
        match self.mode {
            ActuatorMode::Servo => {
                let Ok((id, cmd)) = servo::decode_command(f) else {
                    return false;
                };
                if id != self.id {
                    return false;
                }
                self.commands += 1;
                match cmd {
                    servo::Command::PowerOn => {
                        self.enabled = true;
                        return true;
                    }
                    servo::Command::PowerOff => {
                        self.enabled = false;
                        self.torque_nm = 0.0;
                        self.commanded = false;
                        self.timed_out = false;
                    }
                    servo::Command::Current(a) if self.enabled => {
                        self.torque_nm = self.tx.torque_for_current(a);
                        self.command_arrived();
                    }
                    _ => {}
                }
                false
            }
            ActuatorMode::Mit => {
                if f.is_extended() || f.id() != u32::from(self.id) {
                    return false;
                }
                let Ok((_, r)) = mit::decode_request(f, &self.model.mit) else {
                    return false;
                };
                self.commands += 1;
                match r {
                    mit::Request::Enter => self.enabled = true,
                    mit::Request::Exit => {
                        self.enabled = false;
                        self.mit_cmd = None;
                        self.commanded = false;
                        self.timed_out = false;
                    }
                    mit::Request::SetZero => {}
                    mit::Request::Command(c) if self.enabled => {
                        self.mit_cmd = Some(c);
                        self.command_arrived();
                    }
                    mit::Request::Command(_) => {}
                }
                true
            }
        }
    }

    /// Joint torque at joint state (`theta`, `theta_dot`).
    pub fn joint_torque(&mut self, theta: f32, theta_dot: f32) -> f32 {
        self.velocity_rad_s = theta_dot;
        if !self.enabled {
            return 0.0;
        }
        if self.timed_out {
            let m = self.timeout_max_torque_nm.abs();
            self.torque_nm = (-self.timeout_damping * theta_dot).clamp(-m, m);
            return self.torque_nm;
        }
        if let (ActuatorMode::Mit, Some(c)) = (self.mode, self.mit_cmd) {
            let (n, d) = (self.tx.belt_ratio, self.tx.direction);
            let (p, v) = (d * theta * n, d * theta_dot * n);
            let tm = (c.t_ff + c.kp * (c.p - p) + c.kd * (c.v - v))
                .clamp(-self.model.mit.t_max, self.model.mit.t_max);
            self.torque_nm = d * tm * n;
        }
        self.torque_nm
    }

    /// The feedback frame for joint state (`theta`, `theta_dot`).
    pub fn feedback(&self, theta: f32, theta_dot: f32) -> CanFrame {
        let (n, d) = (self.tx.belt_ratio, self.tx.direction);
        match self.mode {
            ActuatorMode::Servo => {
                let rotor_rad_s = d * theta_dot * self.tx.total_ratio();
                servo::encode_feedback(&servo::Feedback {
                    id: self.id,
                    pos_deg: self.zero_deg + (d * theta * n).to_degrees(),
                    erpm: rotor_rad_s * 60.0 / core::f32::consts::TAU
                        * f32::from(self.model.pole_pairs),
                    current_a: self.tx.current_for_torque(self.torque_nm),
                    temp_c: 30,
                    fault: servo::Fault::from_code(self.fault_code),
                })
            }
            ActuatorMode::Mit => mit::encode_reply(
                &mit::MitReply {
                    id: self.id,
                    p: d * theta * n,
                    v: d * theta_dot * n,
                    t: d * self.torque_nm / n,
                    temp_c: 30,
                    fault: mit::MitFault::from_code(self.fault_code),
                },
                0,
                &self.model.mit,
            ),
        }
    }
}

/// Two drives on a bus in front of the simulated user and leg.
pub struct LegNode<B> {
    bus: B,
    /// Knee and ankle drives.
    pub motors: [MotorSim; 2],
    sim: Simulator,
    frame: SensorFrame,
    /// Feedback frames the OS refused (bus down).
    pub send_failures: u64,
}

impl<B: CanBus> LegNode<B> {
    /// The drives of `hw` on `bus`, the demo circuit with `seed`.
    ///
    /// # Panics
    ///
    /// When `hw` is not a leg of AK actuators on CAN (`[hw.can]`, `[hw.<joint>.actuator]`;
    /// `osl-ak-sim` checks this before).
    pub fn new(hw: &HwCfg, bus: B, seed: u64) -> Self {
        let (Some(can), Some(knee), Some(ankle)) = (&hw.can, hw.knee.ak(), hw.ankle.ak()) else {
            panic!("LegNode needs an AK leg on CAN ([hw.can], [hw.<joint>.actuator])");
        };
        let mut sim = Simulator::new(SimConfig::demo(seed));
        let mut frame = SensorFrame::default();
        sim.sense(&mut frame);
        LegNode {
            bus,
            motors: [
                MotorSim::new(knee, can.mode),
                MotorSim::new(ankle, can.mode),
            ],
            sim,
            frame,
            send_failures: 0,
        }
    }

    fn joint(&self, i: usize) -> (f32, f32) {
        if i == 0 {
            (self.frame.knee_pos(), self.frame.knee_vel())
        } else {
            (self.frame.ankle_pos(), self.frame.ankle_vel())
        }
    }

    fn answer(&mut self, i: usize) {
        let (t, v) = self.joint(i);
        let f = self.motors[i].feedback(t, v);
        if self.bus.send(&f).is_err() {
            self.send_failures += 1;
        }
    }

    /// Handles every queued frame (answering those that ask for it).
    pub fn poll(&mut self) {
        while let Ok(Some(ev)) = self.bus.try_recv() {
            if let Event::Frame(f) = ev {
                for i in 0..2 {
                    if self.motors[i].on_frame(&f) {
                        self.answer(i);
                    }
                }
            }
        }
    }

    /// Advances the leg by `dt_s` under the drives' torques and sends both drives' feedback
    /// (the periodic upload of the servo firmware).
    pub fn step(&mut self, dt_s: f32) {
        self.poll();
        for m in &mut self.motors {
            m.advance(dt_s);
        }
        let (kt, kv) = self.joint(0);
        let (at, av) = self.joint(1);
        let tk = self.motors[0].joint_torque(kt, kv);
        let ta = self.motors[1].joint_torque(at, av);
        self.sim
            .step(&JointCommand::torque(tk), &JointCommand::torque(ta), dt_s);
        self.sim.sense(&mut self.frame);
        for i in 0..2 {
            self.answer(i);
        }
    }

    /// The simulator's latest frame (its true joint state).
    pub fn frame(&self) -> &SensorFrame {
        &self.frame
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drive(mode: ActuatorMode) -> MotorSim {
        let p = concat!(env!("CARGO_MANIFEST_DIR"), "/../../rt-config/osl-hw.toml");
        let cfg = osl_config::RtConfig::load(std::path::Path::new(p)).expect("shipped hw config");
        let hw = cfg.hw.expect("[hw]");
        let knee = hw.knee.ak().expect("AK knee");
        let mut m = MotorSim::new(knee, mode);
        assert!((m.timeout_s - knee.drive_timeout_ms as f32 * 1e-3).abs() < 1e-6);
        m.enabled = true;
        m
    }

    /// A servo-mode drive keeps executing its last current command until the timeout, then
    /// damps the joint; the next command resumes it.
    #[test]
    fn servo_drive_damps_after_the_command_timeout_and_resumes_on_a_command() {
        let mut m = drive(ActuatorMode::Servo);
        let cmd =
            |m: &MotorSim, a: f32| servo::encode(m.id, &servo::Command::Current(a), &m.model).frame;
        let f = cmd(&m, 5.0);
        m.on_frame(&f);
        let held = m.joint_torque(0.3, 2.0);
        assert!(held.abs() > 1.0, "the command produces torque: {held}");
        // Just inside the timeout the last command still acts, whatever the joint does.
        let steps = (m.timeout_s / 0.01).floor() as u32;
        for _ in 0..steps {
            m.advance(0.01);
        }
        assert!(!m.timed_out);
        assert_eq!(m.joint_torque(0.3, 2.0), held);
        m.advance(0.011);
        assert!(m.timed_out);
        assert_eq!(m.timeouts, 1);
        assert_eq!(m.torque_at_timeout_nm, held);
        // Damping: opposes the joint's velocity, proportional to it, capped, zero at rest.
        assert_eq!(m.joint_torque(0.3, 2.0), -2.0 * TIMEOUT_DAMPING);
        assert_eq!(m.joint_torque(0.3, -1.0), TIMEOUT_DAMPING);
        assert_eq!(m.joint_torque(0.3, 0.0), 0.0);
        assert_eq!(m.joint_torque(0.3, 100.0), -TIMEOUT_MAX_TORQUE_NM);
        m.advance(1.0);
        assert_eq!(m.timeouts, 1, "one timeout per silence");
        let f = cmd(&m, 5.0);
        m.on_frame(&f);
        assert!(!m.timed_out);
        assert_eq!(m.joint_torque(0.3, 2.0), held);
    }

    /// The same in MIT mode; a drive that never got a command (or was powered off) has nothing
    /// to time out.
    #[test]
    fn mit_drive_times_out_too_and_an_idle_drive_does_not() {
        let mut idle = drive(ActuatorMode::Mit);
        idle.advance(10.0);
        assert!(!idle.timed_out);
        let mut m = drive(ActuatorMode::Mit);
        let c = mit::MitCommand {
            p: 0.0,
            v: 0.0,
            kp: 0.0,
            kd: 0.0,
            t_ff: 3.0,
        };
        let f = mit::encode(m.id, &c, &m.model.mit).frame;
        assert!(m.on_frame(&f));
        let held = m.joint_torque(0.1, 1.0);
        assert!(held.abs() > 1.0, "{held}");
        m.advance(m.timeout_s + 0.01);
        assert!(m.timed_out);
        assert_eq!(m.joint_torque(0.1, 1.0), -TIMEOUT_DAMPING);
    }
}
