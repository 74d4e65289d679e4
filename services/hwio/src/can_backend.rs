//! `--backend can`: the real leg. CubeMars AK actuators on SocketCAN (servo or MIT mode), AS5048B
//! joint encoders, the SRI load cell (Dephy strain amplifier) and up to three BNO055 IMUs on Linux
//! I²C, configured by `[hw]` (`rt-config/osl-hw.toml`).
//!
//! Each cycle `sense` drains the CAN receive queue (feedback, error frames), reads the I²C devices
//! and fills the frame with per-device validity bits; `actuate` turns the gated joint commands into
//! actuator frames. Bus faults:
//!
//! * bus-off (error frame) or interface down/gone (send errors) → **commands stop** at once
//!   (nothing but a power-on probe every `probe_every_ms`), `hw_fault::BUS` is reported on the
//!   status topic;
//! * when the bus is usable again (controller restart reported, or the link carries frames again)
//!   hwio sends zero-torque commands until every actuator has delivered fresh feedback for
//!   `recover_after_ms`; then `hw_fault::AWAITING_REARM` holds policy commands off (the gate's
//!   safe law is applied) until the supervisor has left ACTIVE and entered it again. There is no
//!   silent return to policy control.
//!
//! An actuator reporting an error code, or whose feedback is stale, gets zero-torque commands.
//!
//! The load cell and the IMUs are read as [`crate::i2c_sensors`] says.

use std::path::Path;

use anyhow::{Context, bail};
use osl_can::ak::{self, AkModel, Transmission, mit, servo};
use osl_can::{BusHealth, CanBus, CanFrame, Event, SocketCanBus};
use osl_config::RtConfig;
use osl_config::hw::{ActuatorMode, HwCfg};
use osl_msgs::{JointCommand, SensorFrame, SystemState, hw_fault};
use osl_rt::now_ns;
use osl_sensors::as5048b::As5048b;
use osl_sensors::i2c::{I2cDevice, LinuxI2c};
use osl_sensors::loadcell::Calibration;
use osl_sensors::{SensorDevice, SensorError};
use serde::Serialize;

use crate::Backend;
use crate::i2c_sensors::{
    I2cSensors, ImuPort, check_encoder, encoder, joint_bit, open_linux, start_frame,
};
pub use crate::i2c_sensors::{load_calibration, resolve_i2c_bus};

/// Events drained from the CAN queue per cycle at most (two actuators answer a few frames each;
/// the bound keeps a babbling node from stalling the cycle).
const MAX_EVENTS_PER_CYCLE: usize = 64;

/// One actuator's latest feedback at the joint.
#[derive(Debug, Clone, Copy, Default)]
struct ActState {
    angle_rad: f32,
    vel_rad_s: f32,
    torque_nm: f32,
    temp_c: i16,
    fault_code: u8,
    t_ns: u64,
}

/// Counters of the CAN backend (exit report).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct CanCounters {
    /// Feedback frames accepted.
    pub feedback_frames: u64,
    /// Frames from the actuators' ids that did not decode (wrong length, format).
    pub corrupt_frames: u64,
    /// Frames from other nodes.
    pub foreign_frames: u64,
    /// Error frames received.
    pub error_frames: u64,
    /// Command frames sent.
    pub commands_sent: u64,
    /// Command frames the OS refused.
    pub send_failures: u64,
    /// Commands saturated at the actuator model's protocol limits.
    pub saturated_commands: u64,
    /// Cycles in which no command was sent because the bus was faulted.
    pub suppressed_cycles: u64,
    /// Zero-torque commands sent instead of the gated one (actuator fault, stale feedback,
    /// recovery).
    pub zero_torque_commands: u64,
    /// Bus fault entries (bus-off, down).
    pub bus_faults: u64,
    /// Returns to commanding after a bus fault.
    pub recoveries: u64,
    /// Actuator feedback with a non-zero error code.
    pub actuator_fault_reports: u64,
    /// Failed encoder reads.
    pub encoder_errors: u64,
    /// Failed or rejected load-cell reads.
    pub loadcell_errors: u64,
    /// Failed or rejected IMU reads (the three IMUs together; per IMU in the report).
    pub imu_errors: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Link {
    Up,
    Faulted { since_ns: u64 },
    Recovering { since_ns: u64 },
}

struct Joint<I> {
    name: &'static str,
    id: u8,
    model: AkModel,
    tx: Transmission,
    zero_deg: f32,
    encoder: Option<As5048b<I>>,
    fb: ActState,
    /// Joint state sensed this cycle (the impedance terms of servo mode are evaluated on it).
    angle_rad: f32,
    vel_rad_s: f32,
    ok: bool,
    last_encoder_error: Option<SensorError>,
}

/// The CAN + I²C backend, generic over the bus and the I²C devices so that unit tests run it on
/// the in-memory implementations.
pub struct CanBackend<B, I> {
    bus: B,
    health: BusHealth,
    mode: ActuatorMode,
    joints: [Joint<I>; 2],
    /// The load cell and the IMUs.
    sensors: I2cSensors<I>,
    link: Link,
    awaiting_rearm: bool,
    rearm_seen_inactive: bool,
    feedback_timeout_ns: u64,
    probe_every_ns: u64,
    recover_after_ns: u64,
    last_probe_ns: u64,
    /// Counters so far.
    pub counters: CanCounters,
}

/// `[hw.can]`, refused with the file named on a leg without AK actuators.
fn can_cfg<'a>(hw: &'a HwCfg, config: &Path) -> anyhow::Result<&'a osl_config::hw::CanBusCfg> {
    hw.can.as_ref().with_context(|| {
        format!(
            "{}: `--backend can` drives AK actuators on CAN; this leg's [hw] has ActPacks \
             (run `--backend dephy`)",
            config.display()
        )
    })
}

fn transmission(a: &osl_config::hw::ActuatorCfg) -> anyhow::Result<Transmission> {
    let model = ak::model(&a.model).with_context(|| format!("unknown AK model {:?}", a.model))?;
    Ok(Transmission {
        belt_ratio: a.belt_ratio as f32,
        kt_nm_per_a: a.kt_nm_per_a as f32,
        direction: f32::from(a.direction),
        model,
    })
}

impl CanBackend<SocketCanBus, LinuxI2c> {
    /// Opens every device of `[hw]` and checks each one answers; refuses to start otherwise, with
    /// a message naming the device.
    pub fn open(cfg: &RtConfig, config_path: &Path) -> anyhow::Result<Self> {
        let hw = cfg.hw.as_ref().with_context(|| {
            format!(
                "{}: `--backend can` needs a [hw] section (see rt-config/osl-hw.toml)",
                config_path.display()
            )
        })?;
        let can = can_cfg(hw, config_path)?;
        let bus = SocketCanBus::open(&can.interface)?;
        let d = open_linux(hw)?;
        let [knee_enc, ankle_enc] = d.encoders;
        let (amp, imus) = (d.amplifier, d.imus);
        let cal = load_calibration(hw, config_path)?;
        let mut b = CanBackend::with_devices(hw, bus, knee_enc, ankle_enc, amp, imus, cal)?;
        b.check_devices(hw)?;
        Ok(b)
    }
}

impl<B: CanBus, I: I2cDevice> CanBackend<B, I> {
    /// The backend on given devices (`open` for the real ones). `imus` are the shank, thigh and
    /// foot IMUs' devices, each present exactly when `[hw.imu.<segment>]` is.
    pub fn with_devices(
        hw: &HwCfg,
        bus: B,
        knee_encoder: Option<I>,
        ankle_encoder: Option<I>,
        amplifier: I,
        imus: [Option<ImuPort<I>>; 3],
        calibration: Calibration,
    ) -> anyhow::Result<Self> {
        let fail_limit = hw.i2c_fail_limit;
        let joint = |name: &'static str,
                     j: &osl_config::hw::JointHwCfg,
                     enc: Option<I>|
         -> anyhow::Result<Joint<I>> {
            let a = j
                .ak()
                .with_context(|| format!("{name}: no [hw.{name}.actuator] (an AK actuator)"))?;
            let tx = transmission(a)?;
            let encoder = encoder(name, j.encoder.as_ref(), enc, fail_limit)?;
            Ok(Joint {
                name,
                id: a.can_id,
                model: tx.model,
                tx,
                zero_deg: a.zero_deg as f32,
                encoder,
                fb: ActState::default(),
                angle_rad: 0.0,
                vel_rad_s: 0.0,
                ok: false,
                last_encoder_error: None,
            })
        };
        let sensors = I2cSensors::new(hw, amplifier, imus, calibration)?;
        let ms = |v: f64| (v * 1e6) as u64;
        let can = hw
            .can
            .as_ref()
            .context("[hw.can] missing: the CAN backend drives AK actuators")?;
        Ok(CanBackend {
            bus,
            health: BusHealth::default(),
            mode: can.mode,
            joints: [
                joint("knee", &hw.knee, knee_encoder)?,
                joint("ankle", &hw.ankle, ankle_encoder)?,
            ],
            sensors,
            link: Link::Up,
            awaiting_rearm: false,
            rearm_seen_inactive: false,
            feedback_timeout_ns: ms(can.feedback_timeout_ms),
            probe_every_ns: ms(can.probe_every_ms),
            recover_after_ns: ms(can.recover_after_ms),
            last_probe_ns: 0,
            counters: CanCounters::default(),
        })
    }

    /// Start-up check: every actuator answers a power-on within `startup_timeout_ms`, every
    /// encoder and the load cell deliver a valid reading, every configured IMU is identified,
    /// configured (ACCGYRO mode) and delivers a valid reading.
    pub fn check_devices(&mut self, hw: &HwCfg) -> anyhow::Result<()> {
        let can = hw
            .can
            .as_ref()
            .context("[hw.can] missing: the CAN backend drives AK actuators")?;
        self.probe();
        let deadline = now_ns() + (can.startup_timeout_ms * 1e6) as u64;
        while !self.joints.iter().all(|j| j.fb.t_ns > 0) {
            match self.bus.recv_until(deadline) {
                Ok(Some(ev)) => self.handle(ev, now_ns()),
                Ok(None) => break,
                Err(e) => bail!("CAN interface {}: {e}", can.interface),
            }
        }
        for j in &self.joints {
            if j.fb.t_ns == 0 {
                bail!(
                    "{} actuator ({}, CAN id {} = {:#04x}, {:?} mode) did not answer on {} within {} ms",
                    j.name,
                    j.model.name,
                    j.id,
                    j.id,
                    self.mode,
                    can.interface,
                    can.startup_timeout_ms
                );
            }
        }
        for (j, cfg) in self.joints.iter_mut().zip([&hw.knee, &hw.ankle]) {
            if let (Some(enc), Some(e)) = (&mut j.encoder, &cfg.encoder) {
                check_encoder(j.name, enc, e)?;
            }
        }
        self.sensors.check(hw)
    }

    fn send(&mut self, f: &CanFrame) {
        let r = self.bus.send(f);
        self.health.on_send(&r);
        match r {
            Ok(()) => self.counters.commands_sent += 1,
            Err(_) => self.counters.send_failures += 1,
        }
    }

    /// One power-on (servo) / enter-motor-mode (MIT) frame per actuator: both make the drive
    /// answer with its state.
    fn probe(&mut self) {
        for i in 0..2 {
            let (id, model) = (self.joints[i].id, self.joints[i].model);
            let f = match self.mode {
                ActuatorMode::Servo => servo::encode(id, &servo::Command::PowerOn, &model).frame,
                ActuatorMode::Mit => mit::special_frame(id, &mit::special::ENTER),
            };
            self.send(&f);
        }
    }

    fn handle(&mut self, ev: Event, now: u64) {
        match ev {
            Event::Error(e) => {
                self.counters.error_frames += 1;
                self.health.on_error_frame(&e);
            }
            Event::Frame(f) => {
                let mode = self.mode;
                for j in &mut self.joints {
                    let st = match mode {
                        ActuatorMode::Servo => {
                            if !f.is_extended() || (f.id() & 0xFF) as u8 != j.id {
                                continue;
                            }
                            // Our own command ids (packets 0..6) are not feedback.
                            if f.id() >> 8 != servo::FEEDBACK_PACKET {
                                continue;
                            }
                            match servo::decode_feedback(&f, j.id) {
                                Ok(fb) => ActState {
                                    angle_rad: j
                                        .tx
                                        .joint_angle_from_output_deg(fb.pos_deg - j.zero_deg),
                                    vel_rad_s: j.tx.joint_velocity_from_erpm(fb.erpm),
                                    torque_nm: j.tx.torque_for_current(fb.current_a),
                                    temp_c: i16::from(fb.temp_c),
                                    fault_code: fb.fault.code(),
                                    t_ns: now,
                                },
                                Err(_) => {
                                    self.counters.corrupt_frames += 1;
                                    return;
                                }
                            }
                        }
                        ActuatorMode::Mit => {
                            if f.is_extended() || f.data().first() != Some(&j.id) {
                                continue;
                            }
                            match mit::decode_reply(&f, j.id, &j.model.mit) {
                                Ok(r) => ActState {
                                    angle_rad: j.tx.direction * r.p / j.tx.belt_ratio,
                                    vel_rad_s: j.tx.direction * r.v / j.tx.belt_ratio,
                                    torque_nm: j.tx.direction * r.t * j.tx.belt_ratio,
                                    temp_c: r.temp_c,
                                    fault_code: r.fault.code(),
                                    t_ns: now,
                                },
                                Err(_) => {
                                    self.counters.corrupt_frames += 1;
                                    return;
                                }
                            }
                        }
                    };
                    if st.fault_code != 0 {
                        self.counters.actuator_fault_reports += 1;
                    }
                    j.fb = st;
                    self.counters.feedback_frames += 1;
                    return;
                }
                self.counters.foreign_frames += 1;
            }
        }
    }

    fn fresh(&self, j: &Joint<I>, now: u64) -> bool {
        j.fb.t_ns > 0 && now.saturating_sub(j.fb.t_ns) <= self.feedback_timeout_ns
    }

    fn update_link(&mut self, now: u64) {
        let usable = self.health.state().is_usable();
        self.link = match self.link {
            Link::Up | Link::Recovering { .. } if !usable => {
                // No logging here (the cycle never formats): the fault goes out on the status topic
                // (`hw_fault::BUS`) and into the counters.
                if self.link == Link::Up {
                    self.counters.bus_faults += 1;
                }
                self.awaiting_rearm = true;
                self.rearm_seen_inactive = false;
                Link::Faulted { since_ns: now }
            }
            Link::Faulted { .. } if usable => Link::Recovering { since_ns: now },
            Link::Recovering { since_ns }
                if now.saturating_sub(since_ns) >= self.recover_after_ns
                    && self
                        .joints
                        .iter()
                        .all(|j| j.fb.t_ns > since_ns && self.fresh(j, now)) =>
            {
                self.counters.recoveries += 1;
                Link::Up
            }
            l => l,
        };
    }

    /// The current bus state (for tests and reports).
    pub fn bus_state(&self) -> osl_can::BusState {
        self.health.state()
    }

    fn zero_frame(&self, i: usize) -> CanFrame {
        let j = &self.joints[i];
        match self.mode {
            ActuatorMode::Servo => {
                servo::encode(j.id, &servo::Command::Current(0.0), &j.model).frame
            }
            ActuatorMode::Mit => mit::encode(j.id, &mit::MitCommand::default(), &j.model.mit).frame,
        }
    }

    fn command_frame(&mut self, i: usize, c: &JointCommand) -> Option<CanFrame> {
        let j = &self.joints[i];
        match self.mode {
            ActuatorMode::Servo => {
                // Servo mode has only a current loop: the impedance terms are evaluated here on
                // this cycle's sensed state.
                let tau = c.torque_at(j.angle_rad, j.vel_rad_s)?;
                let e = servo::encode(
                    j.id,
                    &servo::Command::Current(j.tx.current_for_torque(tau)),
                    &j.model,
                );
                if e.saturated {
                    self.counters.saturated_commands += 1;
                }
                Some(e.frame)
            }
            ActuatorMode::Mit => {
                let (n, d) = (j.tx.belt_ratio, j.tx.direction);
                let (pos, vel, kp, kd, tff) = match c.joint_mode()? {
                    osl_msgs::JointMode::Torque => (0.0, 0.0, 0.0, 0.0, c.tau_ff_nm),
                    osl_msgs::JointMode::Impedance => {
                        (c.pos_rad, c.vel_rad_s, c.kp, c.kd, c.tau_ff_nm)
                    }
                };
                // Joint → actuator output across the belt: θ_m = nθ, τ_m = τ/n, k_m = k/n².
                let m = mit::MitCommand {
                    p: d * pos * n,
                    v: d * vel * n,
                    kp: kp / (n * n),
                    kd: kd / (n * n),
                    t_ff: d * tff / n,
                };
                let e = mit::encode(j.id, &m, &j.model.mit);
                if e.saturated {
                    self.counters.saturated_commands += 1;
                }
                Some(e.frame)
            }
        }
    }
}

impl<B: CanBus, I: I2cDevice> Backend for CanBackend<B, I> {
    fn sense(&mut self, frame: &mut SensorFrame) {
        let now = now_ns();
        for _ in 0..MAX_EVENTS_PER_CYCLE {
            match self.bus.try_recv() {
                Ok(Some(ev)) => self.handle(ev, now),
                Ok(None) => break,
                Err(e) => {
                    self.health.on_recv_error(&e);
                    break;
                }
            }
        }
        self.update_link(now);
        let mut bits = 0u32;
        for i in 0..2 {
            let fresh = self.fresh(&self.joints[i], now);
            let j = &mut self.joints[i];
            let enc = j.encoder.as_mut().map(|e| e.read(now));
            let (pos, vel) = match enc {
                Some(Ok(r)) => {
                    j.last_encoder_error = None;
                    // The actuator's speed (from the rotor, 41.5× finer) beats differentiating
                    // the joint encoder when it is fresh.
                    (
                        Some(r.angle_rad),
                        Some(if fresh {
                            j.fb.vel_rad_s
                        } else {
                            r.velocity_rad_s
                        }),
                    )
                }
                Some(Err(e)) => {
                    self.counters.encoder_errors += 1;
                    j.last_encoder_error = Some(e);
                    (None, None)
                }
                None if fresh => (Some(j.fb.angle_rad), Some(j.fb.vel_rad_s)),
                None => (None, None),
            };
            j.ok = pos.is_some();
            if let (Some(p), Some(v)) = (pos, vel) {
                j.angle_rad = p;
                j.vel_rad_s = v;
                bits |= joint_bit(i);
            }
        }
        let js = &self.joints;
        start_frame(
            frame,
            [
                (js[0].angle_rad, js[0].vel_rad_s),
                (js[1].angle_rad, js[1].vel_rad_s),
            ],
        );
        self.sensors.read(now, frame, &mut bits);
        self.counters.loadcell_errors = self.sensors.loadcell_errors;
        self.counters.imu_errors = self.sensors.imu_errors;
        frame.truth = Default::default();
        frame.valid = bits;
    }

    fn actuate(&mut self, knee: &JointCommand, ankle: &JointCommand, _dt_s: f32) {
        let now = now_ns();
        match self.link {
            Link::Faulted { .. } => {
                self.counters.suppressed_cycles += 1;
                if now.saturating_sub(self.last_probe_ns) >= self.probe_every_ns {
                    self.last_probe_ns = now;
                    self.probe();
                }
            }
            Link::Recovering { .. } => {
                for i in 0..2 {
                    let f = self.zero_frame(i);
                    self.counters.zero_torque_commands += 1;
                    self.send(&f);
                }
            }
            Link::Up => {
                for (i, c) in [knee, ankle].into_iter().enumerate() {
                    let j = &self.joints[i];
                    let healthy = self.fresh(j, now) && j.fb.fault_code == 0 && j.ok;
                    let f = if healthy {
                        self.command_frame(i, c)
                    } else {
                        None
                    };
                    let f = match f {
                        Some(f) => f,
                        None => {
                            self.counters.zero_torque_commands += 1;
                            self.zero_frame(i)
                        }
                    };
                    self.send(&f);
                }
            }
        }
        // A send failure seen now stops the next cycle's commands, not only the next sense.
        self.update_link(now);
    }

    fn report(&self) -> serde_json::Value {
        serde_json::json!({
            "kind": "can",
            "mode": format!("{:?}", self.mode).to_lowercase(),
            "bus_state": self.health.state().as_str(),
            "bus": {
                "error_frames": self.health.error_frames,
                "bus_off_events": self.health.bus_off_events,
                "restarts": self.health.restarts,
                "tx_failures": self.health.tx_failures,
            },
            "counters": self.counters,
            "actuators": self.joints.iter().map(|j| serde_json::json!({
                "joint": j.name,
                "can_id": j.id,
                "model": j.model.name,
                "last_fault_code": j.fb.fault_code,
                "last_temp_c": j.fb.temp_c,
                "last_torque_nm": j.fb.torque_nm,
            })).collect::<Vec<_>>(),
            "loadcell_zero": self.sensors.loadcell_zero(),
            "imus": self.sensors.imus_report(),
        })
    }

    fn hw_fault(&self) -> u8 {
        let now = now_ns();
        let mut f = 0;
        if self.link != Link::Up {
            f |= hw_fault::BUS;
        }
        for (i, j) in self.joints.iter().enumerate() {
            if !self.fresh(j, now) || j.fb.fault_code != 0 {
                f |= if i == 0 {
                    hw_fault::KNEE_ACTUATOR
                } else {
                    hw_fault::ANKLE_ACTUATOR
                };
            }
            if j.last_encoder_error.is_some() {
                f |= hw_fault::ENCODER;
            }
        }
        if self.sensors.loadcell_faulted() {
            f |= hw_fault::LOADCELL;
        }
        if self.awaiting_rearm {
            f |= hw_fault::AWAITING_REARM;
        }
        f
    }

    fn policy_blocked(&mut self, supervisor: SystemState) -> bool {
        if !self.awaiting_rearm {
            return false;
        }
        if self.link == Link::Up {
            if supervisor != SystemState::Active {
                self.rearm_seen_inactive = true;
            } else if self.rearm_seen_inactive {
                self.awaiting_rearm = false;
                return false;
            }
        }
        true
    }
}
