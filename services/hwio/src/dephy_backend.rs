//! `--backend dephy`: the paper's leg. Two Dephy ActPacks (knee and ankle: actuators, motor
//! encoders, the ankle module's IMU) through the vendor's C library (`osl-actpack`), the joint
//! encoders, the load cell and any `[hw.imu]` IMUs on Linux I²C ([`crate::i2c_sensors`]),
//! configured by `[hw]` with `[hw.dephy]` (`rt-config/osl-paper-leg.toml`).
//!
//! Start-up, before anything is armed: the I²C devices are opened and checked, then the library
//! is loaded (refused when it lacks a function or is the build of another firmware), each ActPack
//! is opened by port, must report the configured firmware and every data label the driver reads,
//! and streams with safety (the ActPack turns its motor off after five missed heartbeats). Each
//! refusal names the device and its port, and shuts what was opened.
//!
//! While the leg runs the cycle never calls the library: the I/O thread of `osl_actpack::link`
//! does. Per cycle `sense` takes the newest sample of each ActPack; `actuate` turns the gated
//! joint commands into motor commands:
//!
//! * torque → current mode, `I = τ / (direction · gear · kt)`, clamped at `max_current_ma`;
//! * impedance with stiffness → the ActPack's impedance mode: its stiffness and damping through
//!   the square of the gear ratio, the feed-forward torque and the damping of the target
//!   velocity folded into the equilibrium (`θ₀ + (τ_ff + k_d·v)/k_p`, exact for this command);
//! * impedance without stiffness (damping only) → current mode on this cycle's sensed state.
//!
//! The joint angle is the joint encoder's when `[hw.<joint>.encoder]` is configured, otherwise
//! the motor's counts from the zero set at start-up (the joint at `start_angle_deg`); the
//! velocity is the motor's (finer) while its sample is fresh. The configured ActPack's IMU fills
//! the shank block. A stale sample (older than `stale_ms`), the I²t bit (`status_ex` bit 1) in
//! the newest sample of `i2t_samples` cycles in a row, a case temperature at or above `max_case_temp_c` or a battery
//! below `min_battery_mv` mark that actuator faulted (`hw_fault::KNEE_ACTUATOR` /
//! `ANKLE_ACTUATOR`, which the supervisor latches SAFE on): it gets motor-off commands until the
//! fault clears. A dead I/O thread is `hw_fault::BUS`.

use std::path::{Path, PathBuf};

use anyhow::Context;
use osl_actpack::labels::{STATUS_EX_I2T, Sample};
use osl_actpack::link::{self, DeviceSpec, Link, LinkCfg, MotorCmd, Opened};
use osl_actpack::units::{self, Motor};
use osl_config::RtConfig;
use osl_config::hw::{DephyCfg, HwCfg, parse_version};
use osl_msgs::{JointCommand, JointMode, SensorFrame, ch, hw_fault, valid};
use osl_rt::now_ns;
use osl_sensors::as5048b::As5048b;
use osl_sensors::i2c::{I2cDevice, LinuxI2c};
use osl_sensors::loadcell::Calibration;
use osl_sensors::{SensorDevice, SensorError};
use serde::Serialize;

use crate::Backend;
use crate::i2c_sensors::{
    I2cSensors, ImuPort, check_encoder, encoder, joint_bit, load_calibration, open_linux,
    start_frame,
};

/// Counters of the Dephy backend (exit report).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct DephyCounters {
    /// Joint-cycles whose ActPack sample was stale.
    pub stale_joint_cycles: u64,
    /// Current commands clamped at `max_current_ma`.
    pub saturated_commands: u64,
    /// Motor-off commands sent instead of the gated one (actuator fault, stale sample, no joint
    /// angle, a command the ActPack cannot express).
    pub motor_off_commands: u64,
    /// I²t fault entries.
    pub i2t_faults: u64,
    /// Temperature fault entries.
    pub temperature_faults: u64,
    /// Battery fault entries.
    pub battery_faults: u64,
    /// Failed encoder reads.
    pub encoder_errors: u64,
    /// Failed or rejected load-cell reads.
    pub loadcell_errors: u64,
    /// Failed or rejected IMU reads (`[hw.imu]`).
    pub imu_errors: u64,
}

/// Why an actuator is faulted (bits).
mod fault {
    pub const STALE: u8 = 1 << 0;
    pub const I2T: u8 = 1 << 1;
    pub const TEMPERATURE: u8 = 1 << 2;
    pub const BATTERY: u8 = 1 << 3;
}

struct Joint<I> {
    name: &'static str,
    motor: Motor,
    /// Motor counts at the joint's zero (set at start-up).
    zero_counts: i64,
    encoder: Option<As5048b<I>>,
    last_encoder_error: Option<SensorError>,
    /// Newest sample and when the I/O thread saw it.
    sample: Option<(Sample, u64)>,
    /// `state_time` of the last sample judged (a cycle without a new sample does not count).
    judged_time: Option<i32>,
    i2t_run: u32,
    faults: u8,
    angle_rad: f32,
    vel_rad_s: f32,
    /// The joint angle is known this cycle.
    ok: bool,
}

/// The Dephy ActPack backend, generic over the I²C devices so tests run it on in-memory ones.
pub struct DephyBackend<I> {
    link: Link,
    library: PathBuf,
    firmware: String,
    joints: [Joint<I>; 2],
    sensors: I2cSensors<I>,
    /// The ActPack whose IMU fills the shank block, and its mounting (shank = m · chip).
    shank_imu: Option<(usize, [[f32; 3]; 3])>,
    stale_ns: u64,
    max_case_temp_c: f64,
    min_battery_mv: f64,
    i2t_samples: u32,
    /// Counters so far.
    pub counters: DephyCounters,
}

/// `[hw]` and `[hw.dephy]`, refused with the file named on a leg without ActPacks.
fn dephy_cfg<'a>(cfg: &'a RtConfig, config: &Path) -> anyhow::Result<(&'a HwCfg, &'a DephyCfg)> {
    let hw = cfg.hw.as_ref().with_context(|| {
        format!(
            "{}: `--backend dephy` needs a [hw] section (see rt-config/osl-paper-leg.toml)",
            config.display()
        )
    })?;
    let d = hw.dephy.as_ref().with_context(|| {
        format!(
            "{}: `--backend dephy` drives Dephy ActPacks; this leg's [hw] has no [hw.dephy] \
             (AK actuators run `--backend can`)",
            config.display()
        )
    })?;
    Ok((hw, d))
}

/// The library path of `[hw.dephy] library`, relative to the config file's directory.
pub fn library_path(d: &DephyCfg, config: &Path) -> PathBuf {
    let p = Path::new(&d.library);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        config.parent().unwrap_or(Path::new(".")).join(p)
    }
}

/// The link settings of `[hw.dephy]`.
pub fn link_cfg(d: &DephyCfg) -> anyhow::Result<LinkCfg> {
    let firmware = parse_version(&d.firmware)
        .with_context(|| format!("hw.dephy.firmware {:?}: not major.minor.patch", d.firmware))?;
    let g = |c: osl_config::hw::CurrentGains| [c.kp, c.ki, c.ff];
    Ok(LinkCfg {
        baud: d.baud,
        stream_hz: d.stream_hz,
        heartbeat_ms: u16::try_from(d.heartbeat_ms).context("hw.dephy.heartbeat_ms")?,
        startup_timeout: std::time::Duration::from_secs_f64(d.startup_timeout_ms * 1e-3),
        firmware,
        current_gains: g(d.current_gains),
        impedance_current_gains: g(d.impedance_current_gains),
        io_rt: Default::default(),
    })
}

/// The I/O thread's real-time settings from hwio's own (`[[process]].rt` of `process`): one
/// FIFO priority below the cycle (it must never preempt it, and must not wait behind ordinary
/// threads either), on the cycle's CPUs. Memory locking is process-wide and the cycle's.
pub fn io_rt(cfg: &RtConfig, process: &str) -> osl_rt::sched::RtRequest {
    let Some(p) = cfg.process(process) else {
        return Default::default();
    };
    osl_rt::sched::RtRequest {
        fifo_priority: p.rt.fifo_priority.map(|f| f.saturating_sub(1).max(1)),
        lock_memory: false,
        cpus: p.rt.cpus.clone(),
        cpu_latency_us: None,
    }
}

/// The two ActPacks to open (knee, ankle).
pub fn device_specs(hw: &HwCfg) -> anyhow::Result<[DeviceSpec; 2]> {
    let spec = |name: &'static str, j: &osl_config::hw::JointHwCfg| -> anyhow::Result<DeviceSpec> {
        let a = j
            .actpack
            .as_ref()
            .with_context(|| format!("no [hw.{name}.actpack]"))?;
        Ok(DeviceSpec {
            name,
            port: a.port.clone(),
        })
    };
    Ok([spec("knee", &hw.knee)?, spec("ankle", &hw.ankle)?])
}

impl DephyBackend<LinuxI2c> {
    /// Opens and checks every device of `[hw]`; refuses to start otherwise, with a message
    /// naming the device. Nothing is armed before this returns. `process` is hwio's
    /// `[[process]]` entry, whose real-time settings the I/O thread follows ([`io_rt`]).
    pub fn open(cfg: &RtConfig, config_path: &Path, process: &str) -> anyhow::Result<Self> {
        let (hw, d) = dephy_cfg(cfg, config_path)?;
        let dev = open_linux(hw)?;
        let cal = load_calibration(hw, config_path)?;
        let mut lcfg = link_cfg(d)?;
        lcfg.io_rt = io_rt(cfg, process);
        let specs = device_specs(hw)?;
        // The I²C devices first: the motor zero needs the joint encoders' angles.
        let [knee_enc, ankle_enc] = dev.encoders;
        let mut pre = Prepared::new(hw, knee_enc, ankle_enc, dev.amplifier, dev.imus, cal)?;
        let angles = pre.check(hw)?;
        let opened = link::open(&library_path(d, config_path), &lcfg, specs)?;
        pre.finish(hw, d, opened, &lcfg, angles)
    }
}

/// The I²C side, built and checked before the ActPacks are opened.
pub struct Prepared<I> {
    encoders: [Option<As5048b<I>>; 2],
    sensors: I2cSensors<I>,
}

impl<I: I2cDevice> Prepared<I> {
    /// The encoders (each present exactly when `[hw.<joint>.encoder]` is), the load cell and the
    /// IMUs on the given devices.
    pub fn new(
        hw: &HwCfg,
        knee_encoder: Option<I>,
        ankle_encoder: Option<I>,
        amplifier: I,
        imus: [Option<ImuPort<I>>; 3],
        calibration: Calibration,
    ) -> anyhow::Result<Self> {
        let fl = hw.i2c_fail_limit;
        Ok(Prepared {
            encoders: [
                encoder("knee", hw.knee.encoder.as_ref(), knee_encoder, fl)?,
                encoder("ankle", hw.ankle.encoder.as_ref(), ankle_encoder, fl)?,
            ],
            sensors: I2cSensors::new(hw, amplifier, imus, calibration)?,
        })
    }

    /// Start-up check of the I²C devices; returns each encoder's angle (`None` without one).
    pub fn check(&mut self, hw: &HwCfg) -> anyhow::Result<[Option<f32>; 2]> {
        let mut angles = [None; 2];
        for (i, (name, cfg)) in [("knee", &hw.knee), ("ankle", &hw.ankle)]
            .into_iter()
            .enumerate()
        {
            if let (Some(enc), Some(e)) = (&mut self.encoders[i], &cfg.encoder) {
                angles[i] = Some(check_encoder(name, enc, e)?.angle_rad);
            }
        }
        self.sensors.check(hw)?;
        Ok(angles)
    }

    /// The backend on the opened ActPacks: motor zeros from the first samples and the joint
    /// angles at start-up (the encoder's, else `start_angle_deg`), then the I/O thread.
    pub fn finish(
        self,
        hw: &HwCfg,
        d: &DephyCfg,
        opened: Opened,
        lcfg: &LinkCfg,
        angles: [Option<f32>; 2],
    ) -> anyhow::Result<DephyBackend<I>> {
        let first = opened.first_samples();
        let library = opened.library().to_path_buf();
        let [knee_enc, ankle_enc] = self.encoders;
        let joint = |i: usize,
                     name: &'static str,
                     j: &osl_config::hw::JointHwCfg,
                     enc: Option<As5048b<I>>|
         -> anyhow::Result<Joint<I>> {
            let a = j
                .actpack
                .as_ref()
                .with_context(|| format!("no [hw.{name}.actpack]"))?;
            let motor = Motor {
                gear_ratio: a.gear_ratio,
                kt_nm_per_a: a.kt_nm_per_a,
                direction: f64::from(a.direction),
                max_current_ma: a.max_current_ma,
            };
            let start = angles[i].map_or(a.start_angle_deg.to_radians(), f64::from);
            Ok(Joint {
                name,
                motor,
                zero_counts: motor.zero_counts(first[i].mot_ang, start),
                encoder: enc,
                last_encoder_error: None,
                sample: None,
                judged_time: None,
                i2t_run: 0,
                faults: fault::STALE,
                angle_rad: 0.0,
                vel_rad_s: 0.0,
                ok: false,
            })
        };
        let joints = [
            joint(0, "knee", &hw.knee, knee_enc)?,
            joint(1, "ankle", &hw.ankle, ankle_enc)?,
        ];
        let shank_imu = match d.shank_imu.as_str() {
            "knee" => Some(link::KNEE),
            "ankle" => Some(link::ANKLE),
            _ => None,
        }
        .map(|i| (i, d.shank_imu_mounting.map(|r| r.map(|v| v as f32))));
        let link = Link::start(opened, lcfg).context("starting the ActPack I/O thread")?;
        match link.io_rt().warning() {
            Some(w) => tracing::warn!("ActPack I/O thread: {w}"),
            None => {
                tracing::info!(fifo = ?link.io_rt().fifo_priority, pinned = link.io_rt().pinned, "ActPack I/O thread started")
            }
        }
        Ok(DephyBackend {
            link,
            library,
            firmware: d.firmware.clone(),
            joints,
            sensors: self.sensors,
            shank_imu,
            stale_ns: (d.stale_ms * 1e6) as u64,
            max_case_temp_c: d.max_case_temp_c,
            min_battery_mv: d.min_battery_mv,
            i2t_samples: d.i2t_samples,
            counters: DephyCounters::default(),
        })
    }
}

fn rotate(m: &[[f32; 3]; 3], v: [f32; 3]) -> [f32; 3] {
    [0, 1, 2].map(|r| m[r][0] * v[0] + m[r][1] * v[1] + m[r][2] * v[2])
}

impl<I: I2cDevice> DephyBackend<I> {
    /// Judges joint `i`'s newest sample at `now`: freshness, I²t, temperature, battery.
    fn judge(&mut self, i: usize, now: u64) {
        let j = &mut self.joints[i];
        let was = j.faults;
        let mut f = 0u8;
        match j.sample {
            Some((s, seen)) if now.saturating_sub(seen) <= self.stale_ns => {
                if j.judged_time != Some(s.state_time_ms) {
                    j.judged_time = Some(s.state_time_ms);
                    j.i2t_run = if s.status_ex & STATUS_EX_I2T != 0 {
                        j.i2t_run.saturating_add(1)
                    } else {
                        0
                    };
                }
                if j.i2t_run >= self.i2t_samples {
                    f |= fault::I2T;
                }
                if f64::from(s.temperature) >= self.max_case_temp_c {
                    f |= fault::TEMPERATURE;
                }
                if f64::from(s.batt_volt) < self.min_battery_mv {
                    f |= fault::BATTERY;
                }
            }
            _ => {
                f |= fault::STALE;
                self.counters.stale_joint_cycles += 1;
            }
        }
        let new = f & !was;
        self.counters.i2t_faults += u64::from(new & fault::I2T != 0);
        self.counters.temperature_faults += u64::from(new & fault::TEMPERATURE != 0);
        self.counters.battery_faults += u64::from(new & fault::BATTERY != 0);
        j.faults = f;
    }

    /// The motor command for joint `i`'s gated command (`Off` when it cannot be expressed).
    fn motor_command(&mut self, i: usize, c: &JointCommand) -> MotorCmd {
        let j = &self.joints[i];
        let current = |tau: f32, counters: &mut DephyCounters| {
            let c = j.motor.current_for_torque(f64::from(tau));
            counters.saturated_commands += u64::from(c.saturated);
            MotorCmd::Current(c.ma)
        };
        match c.joint_mode() {
            Some(JointMode::Torque) => current(c.tau_ff_nm, &mut self.counters),
            Some(JointMode::Impedance) if c.kp > 0.0 => {
                let eq = f64::from(c.pos_rad)
                    + (f64::from(c.tau_ff_nm) + f64::from(c.kd) * f64::from(c.vel_rad_s))
                        / f64::from(c.kp);
                match j.motor.counts_for_angle(eq, j.zero_counts) {
                    Some(counts) => {
                        let (k, b) = j.motor.impedance_gains(f64::from(c.kp), f64::from(c.kd));
                        MotorCmd::Impedance { counts, k, b }
                    }
                    None => MotorCmd::Off,
                }
            }
            Some(JointMode::Impedance) => match c.torque_at(j.angle_rad, j.vel_rad_s) {
                Some(tau) => current(tau, &mut self.counters),
                None => MotorCmd::Off,
            },
            None => MotorCmd::Off,
        }
    }

    /// The motor-side zero of each joint (counts) and the newest samples (tests, reports).
    pub fn zero_counts(&self) -> [i64; 2] {
        [self.joints[0].zero_counts, self.joints[1].zero_counts]
    }
}

impl<I: I2cDevice> Backend for DephyBackend<I> {
    fn sense(&mut self, frame: &mut SensorFrame) {
        let now = now_ns();
        let newest = self.link.poll();
        let mut bits = 0u32;
        for (i, n) in newest.into_iter().enumerate() {
            self.joints[i].sample = n;
            self.judge(i, now);
            let j = &mut self.joints[i];
            let fresh = j.faults & fault::STALE == 0;
            let s = j.sample.map(|(s, _)| s);
            let from_motor = s.filter(|_| fresh).map(|s| {
                (
                    j.motor.joint_angle_rad(s.mot_ang, j.zero_counts),
                    j.motor.joint_velocity_rad_s(s.mot_vel),
                )
            });
            let (pos, vel) = match j.encoder.as_mut().map(|e| e.read(now)) {
                Some(Ok(r)) => {
                    j.last_encoder_error = None;
                    (
                        Some(r.angle_rad),
                        Some(from_motor.map_or(r.velocity_rad_s, |m| m.1)),
                    )
                }
                Some(Err(e)) => {
                    self.counters.encoder_errors += 1;
                    j.last_encoder_error = Some(e);
                    (None, None)
                }
                None => (from_motor.map(|m| m.0), from_motor.map(|m| m.1)),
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
        if let Some((i, m)) = self.shank_imu {
            let j = &self.joints[i];
            if j.faults & fault::STALE == 0
                && let Some((s, _)) = j.sample
            {
                let acc = rotate(&m, s.accel.map(units::acc_m_s2));
                let gyro = rotate(&m, s.gyro.map(units::gyro_rad_s));
                let b = ch::IMU_SHANK;
                frame.channels[b + ch::ACC_X..=b + ch::ACC_Z].copy_from_slice(&acc);
                frame.channels[b + ch::GYRO_X..=b + ch::GYRO_Z].copy_from_slice(&gyro);
                bits |= valid::IMU_SHANK;
            }
        }
        frame.truth = Default::default();
        frame.valid = bits;
    }

    fn actuate(&mut self, knee: &JointCommand, ankle: &JointCommand, _dt_s: f32) {
        let mut out = [MotorCmd::Off; 2];
        for (i, c) in [knee, ankle].into_iter().enumerate() {
            let j = &self.joints[i];
            out[i] = if j.faults == 0 && j.ok {
                self.motor_command(i, c)
            } else {
                MotorCmd::Off
            };
            self.counters.motor_off_commands += u64::from(out[i] == MotorCmd::Off);
        }
        self.link.command(out);
    }

    fn report(&self) -> serde_json::Value {
        serde_json::json!({
            "kind": "dephy",
            "library": self.library.display().to_string(),
            "firmware": self.firmware,
            "link": self.link.counts(),
            "commands_dropped": self.link.commands_dropped,
            "counters": self.counters,
            "actpacks": self.joints.iter().map(|j| {
                let s = j.sample.map(|(s, _)| s);
                serde_json::json!({
                    "joint": j.name,
                    "zero_counts": j.zero_counts,
                    "faults": j.faults,
                    "last_status_ex": s.map(|s| s.status_ex),
                    "last_temperature_c": s.map(|s| s.temperature),
                    "last_battery_mv": s.map(|s| s.batt_volt),
                    "last_current_ma": s.map(|s| s.mot_cur),
                    "last_torque_nm": s.map(|s| j.motor.torque_for_current(f64::from(s.mot_cur))),
                    "last_encoder_error": j.last_encoder_error.map(|e| e.to_string()),
                })
            }).collect::<Vec<_>>(),
            "loadcell_zero": self.sensors.loadcell_zero(),
            "imus": self.sensors.imus_report(),
        })
    }

    fn hw_fault(&self) -> u8 {
        let mut f = 0;
        if !self.link.alive() {
            f |= hw_fault::BUS;
        }
        for (i, j) in self.joints.iter().enumerate() {
            if j.faults != 0 {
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
        f
    }
}
