//! The motor side of the AK protocols, for tests: [`MotorSim`] decodes what a drive receives and
//! encodes what it answers; [`LegNode`] puts two of them on a bus in front of the simulated leg, so
//! hwio's CAN backend can be exercised against "drives" whose joints move under its torques.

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
}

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
                    }
                    servo::Command::Current(a) if self.enabled => {
                        self.torque_nm = self.tx.torque_for_current(a);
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
                    }
                    mit::Request::SetZero => {}
                    mit::Request::Command(c) if self.enabled => self.mit_cmd = Some(c),
                    mit::Request::Command(_) => {}
                }
                true
            }
        }
    }

    /// Joint torque at joint state (`theta`, `theta_dot`).
    pub fn joint_torque(&mut self, theta: f32, theta_dot: f32) -> f32 {
        if !self.enabled {
            return 0.0;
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
    pub fn new(hw: &HwCfg, bus: B, seed: u64) -> Self {
        let mut sim = Simulator::new(SimConfig::demo(seed));
        let mut frame = SensorFrame::default();
        sim.sense(&mut frame);
        LegNode {
            bus,
            motors: [
                MotorSim::new(&hw.knee.actuator, hw.can.mode),
                MotorSim::new(&hw.ankle.actuator, hw.can.mode),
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
