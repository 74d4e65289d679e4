//! Two simulated Dephy ActPacks (knee and ankle) in front of the leg simulator: the device side
//! of the library double `libfx_double.so` (`tools/fx-double`). [`Motor`] is one ActPack's
//! firmware as the host sees it (controllers, heartbeat watchdog, streamed sample); [`Leg`] runs
//! both against `osl_sim::Simulator`; `osl-actpack-sim` (main.rs) serves them on Unix sockets.
//!
//! Units of the sample are the opensourceleg SDK's scale factors: acc 8192 LSB/g, gyro 32.8
//! LSB/(deg/s), motor angle 16384 counts/rev (multi-turn, from a seed-dependent power-on
//! offset), motor velocity deg/s, motor acceleration rad/s² (the step-to-step difference of the
//! velocity), currents mA, voltages mV, case temperature °C. `mot_volt` is R·i plus the back-EMF
//! (an assumed winding resistance), `batt_curr` the motor's electrical power over the battery
//! voltage; `status_mn`, `status_re` and the `genvar_*` read 0.
//!
//! Motor → joint: θ = direction · motor angle / gear_ratio (+ offset), τ = direction ·
//! gear_ratio · kt · i.
//!
//! The leg's MicroStrain IMUs (`[hw.imu.<segment>] kind = "mip"`) are simulated by [`mip`] on
//! pseudo-terminals ([`pty`]), fed from the same frame.

pub mod control;
pub mod loadcell;
pub mod log;
pub mod mip;
pub mod pty;

use fx_double::wire::{Gains, Version};
use osl_config::hw::{ActPackCfg, HwCfg};
use osl_msgs::{JointCommand, SensorFrame, ch};
use osl_sim::{SimConfig, Simulator};

/// The data labels in the order the firmware streams them (not alphabetical: the host must map
/// by name).
pub const LABELS: [&str; 28] = [
    "state_time",
    "accelx",
    "accely",
    "accelz",
    "gyrox",
    "gyroy",
    "gyroz",
    "mot_ang",
    "mot_vel",
    "mot_acc",
    "mot_cur",
    "mot_volt",
    "batt_volt",
    "batt_curr",
    "temperature",
    "status_mn",
    "status_ex",
    "status_re",
    "genvar_0",
    "genvar_1",
    "genvar_2",
    "genvar_3",
    "genvar_4",
    "genvar_5",
    "genvar_6",
    "genvar_7",
    "genvar_8",
    "genvar_9",
];

/// Index of `name` in [`LABELS`].
pub fn label_index(name: &str) -> Option<usize> {
    LABELS.iter().position(|l| *l == name)
}

/// Motor encoder counts per motor revolution.
pub const COUNTS_PER_REV: f64 = 16384.0;
/// Standard gravity, m/s².
pub const G: f64 = 9.80665;
/// Accelerometer LSB per g.
pub const ACC_LSB_PER_G: f64 = 8192.0;
/// Gyroscope LSB per deg/s.
pub const GYRO_LSB_PER_DPS: f64 = 32.8;
/// Position mode's motor-side stiffness, Nm/rad: stiff (41.5² ≈ 1700× at the OSL's joints,
/// about 520 Nm/rad) but stable at the 1 ms step with the simulator's joint inertia.
pub const POSITION_KP_NM_PER_RAD: f64 = 0.3;
/// Position mode's motor-side damping, Nm·s/rad (about 5 Nm·s/rad at the joint).
pub const POSITION_KD_NMS_PER_RAD: f64 = 0.003;
/// Winding resistance used only to report a plausible `mot_volt`, Ω (an assumption, not a
/// datasheet value).
pub const WINDING_OHM: f64 = 0.186;
/// Missed heartbeats after which the device turns its motor off.
pub const HEARTBEAT_MISSES: u64 = 5;
/// `status_ex` bit of the I²t limit.
pub const STATUS_EX_I2T: i32 = 0b10;
/// Battery voltage until a test sets another, mV.
pub const DEFAULT_BATTERY_MV: f64 = 36_000.0;
/// Case temperature until a test sets another, °C.
pub const DEFAULT_CASE_TEMP_C: f64 = 30.0;

/// Firmware stiffness units per Nm/rad (the opensourceleg SDK's `NM_PER_RAD_TO_K`).
pub fn nm_per_rad_to_k(kt_nm_per_a: f64) -> f64 {
    (std::f64::consts::TAU / COUNTS_PER_REV) / 0.0007812 * 1e3 / kt_nm_per_a
}

/// Firmware damping units per Nm·s/rad (the opensourceleg SDK's `NM_S_PER_RAD_TO_B`).
pub fn nm_s_per_rad_to_b(kt_nm_per_a: f64) -> f64 {
    (std::f64::consts::PI / 180.0) / 0.00028444 * 1e3 / kt_nm_per_a
}

/// Controller codes (as `fxSendMotorCommand` takes them).
pub use fx_double::controller;

/// The device names, in index order.
pub const DEVICES: [&str; 2] = ["knee", "ankle"];

/// Index of a device name.
pub fn device_index(name: &str) -> Option<usize> {
    DEVICES.iter().position(|d| *d == name)
}

/// An active stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stream {
    /// Samples per second asked for.
    pub hz: u32,
    /// Streaming with safety (heartbeat watchdog armed).
    pub safety: bool,
    /// Heartbeat period, ms.
    pub heartbeat_ms: u16,
    /// The next sample is due at this CLOCK_MONOTONIC time, ns.
    pub next_due_ns: u64,
}

impl Stream {
    /// Sample period, ns.
    pub fn period_ns(&self) -> u64 {
        1_000_000_000 / u64::from(self.hz.max(1))
    }
}

/// What a motor command did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Applied {
    /// Joint torque, Nm.
    pub torque_nm: f64,
    /// Motor current, mA.
    pub current_ma: f64,
    /// Why it was not executed.
    pub ignored: Option<&'static str>,
}

/// One simulated ActPack.
#[derive(Debug, Clone)]
pub struct Motor {
    /// `knee` or `ankle`.
    pub name: &'static str,
    /// Motor turns per joint turn.
    pub gear_ratio: f64,
    /// Motor torque constant, Nm/A.
    pub kt_nm_per_a: f64,
    /// Joint direction per positive motor direction, ±1.
    pub direction: f64,
    /// Current limit, mA.
    pub max_current_ma: f64,
    /// Motor counts at the joint's zero (power-on offset).
    pub offset_counts: f64,
    /// Firmware it reports (mn, ex, re, habs alike).
    pub firmware: Version,
    /// Gains of the last `fxSetGains`.
    pub gains: Gains,
    /// Last executed (controller, value); `None`: motor off.
    pub command: Option<(i32, i32)>,
    /// Last received (controller, value), executed or not.
    pub last_received: Option<(i32, i32)>,
    /// The watchdog turned the motor off; it stays off until streaming starts again.
    pub shut_down: bool,
    /// Current the motor carries, mA.
    pub current_ma: f64,
    /// Joint torque it produces, Nm.
    pub torque_nm: f64,
    /// Motor voltage, mV.
    pub volt_mv: f64,
    /// Motor velocity, rad/s.
    pub vel_rad_s: f64,
    /// Motor acceleration, rad/s².
    pub acc_rad_s2: f64,
    /// The active stream.
    pub stream: Option<Stream>,
    /// When the last heartbeat (or stream start) arrived, ns.
    pub last_heartbeat_ns: u64,
    /// `status_ex` bit 1 set.
    pub i2t: bool,
    /// Case temperature, °C.
    pub temp_c: f64,
    /// No samples leave the device (tests: a stale sample on the host).
    pub stalled: bool,
    /// Motor commands received.
    pub commands: u64,
    /// Heartbeats received.
    pub heartbeats: u64,
    /// Watchdog shutdowns.
    pub heartbeat_shutdowns: u64,
    /// Samples sent.
    pub samples_sent: u64,
}

/// A cheap, good-enough mix of the seed (splitmix64's finaliser).
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Motor {
    /// An ActPack configured like `a`, with a power-on offset drawn from `seed`.
    pub fn new(name: &'static str, a: &ActPackCfg, firmware: Version, seed: u64) -> Self {
        let dev = device_index(name).unwrap_or(0) as u64;
        // Anywhere within ±30 motor turns, never a whole number of them (not the joint zero).
        let r = mix(seed ^ (dev + 1).wrapping_mul(0xA5A5_5A5A_0F0F_F0F0));
        let offset_counts = (r % 983_040) as f64 - 491_520.0 + 1234.0;
        Motor {
            name,
            gear_ratio: a.gear_ratio,
            kt_nm_per_a: a.kt_nm_per_a,
            direction: f64::from(a.direction),
            max_current_ma: a.max_current_ma,
            offset_counts,
            firmware,
            gains: Gains::default(),
            command: None,
            last_received: None,
            shut_down: false,
            current_ma: 0.0,
            torque_nm: 0.0,
            volt_mv: 0.0,
            vel_rad_s: 0.0,
            acc_rad_s2: 0.0,
            stream: None,
            last_heartbeat_ns: 0,
            i2t: false,
            temp_c: DEFAULT_CASE_TEMP_C,
            stalled: false,
            commands: 0,
            heartbeats: 0,
            heartbeat_shutdowns: 0,
            samples_sent: 0,
        }
    }

    /// Motor angle, counts (absolute, with the power-on offset), at joint angle `theta` rad.
    pub fn motor_counts(&self, theta: f64) -> f64 {
        self.offset_counts
            + self.direction * self.gear_ratio * theta * COUNTS_PER_REV / std::f64::consts::TAU
    }

    /// Motor velocity, rad/s, at joint velocity `theta_dot`.
    pub fn motor_vel(&self, theta_dot: f64) -> f64 {
        self.direction * self.gear_ratio * theta_dot
    }

    /// The current the executed command asks for at joint state (`theta`, `theta_dot`), mA, and
    /// the voltage command (voltage mode), mV.
    fn current_for(&self, theta: f64, theta_dot: f64) -> (f64, f64) {
        let Some((c, v)) = self.command else {
            return (0.0, 0.0);
        };
        let v = f64::from(v);
        let err_rad = |target: f64| {
            (target - self.motor_counts(theta)) * std::f64::consts::TAU / COUNTS_PER_REV
        };
        let vel = self.motor_vel(theta_dot);
        let from_torque = |tm: f64| tm / self.kt_nm_per_a * 1e3;
        let i = match c {
            controller::CURRENT => v,
            controller::IMPEDANCE => {
                let k = f64::from(self.gains.k) / nm_per_rad_to_k(self.kt_nm_per_a);
                let b = f64::from(self.gains.b) / nm_s_per_rad_to_b(self.kt_nm_per_a);
                from_torque(k * err_rad(v) - b * vel)
            }
            controller::POSITION => {
                from_torque(POSITION_KP_NM_PER_RAD * err_rad(v) - POSITION_KD_NMS_PER_RAD * vel)
            }
            // Voltage mode produces no torque in this double (recorded, not modelled).
            controller::VOLTAGE => return (0.0, v),
            _ => 0.0,
        };
        let m = self.max_current_ma.abs();
        (i.clamp(-m, m), 0.0)
    }

    /// Re-evaluates current, torque and voltage at joint state (`theta`, `theta_dot`).
    pub fn evaluate(&mut self, theta: f64, theta_dot: f64) -> Applied {
        let (i, v_cmd) = self.current_for(theta, theta_dot);
        self.current_ma = i;
        self.torque_nm = self.direction * self.gear_ratio * self.kt_nm_per_a * i * 1e-3;
        let w = self.motor_vel(theta_dot);
        self.volt_mv = if matches!(self.command, Some((controller::VOLTAGE, _))) {
            v_cmd
        } else {
            // R·i plus the back-EMF (ke = kt in SI units).
            (i * 1e-3 * WINDING_OHM + self.kt_nm_per_a * w) * 1e3
        };
        Applied {
            torque_nm: self.torque_nm,
            current_ma: self.current_ma,
            ignored: None,
        }
    }

    /// Takes a motor command at joint state (`theta`, `theta_dot`).
    pub fn command(&mut self, controller: i32, value: i32, theta: f64, theta_dot: f64) -> Applied {
        self.commands += 1;
        self.last_received = Some((controller, value));
        if self.shut_down {
            return Applied {
                torque_nm: 0.0,
                current_ma: 0.0,
                ignored: Some("heartbeat shutdown: streaming must start again"),
            };
        }
        self.command = (controller != controller::NONE).then_some((controller, value));
        self.evaluate(theta, theta_dot)
    }

    /// Starts a stream at `now_ns` (clears a watchdog shutdown).
    pub fn start_stream(&mut self, hz: u32, safety: bool, heartbeat_ms: u16, now_ns: u64) {
        self.stream = Some(Stream {
            hz: hz.max(1),
            safety,
            heartbeat_ms,
            next_due_ns: now_ns,
        });
        self.last_heartbeat_ns = now_ns;
        self.shut_down = false;
    }

    /// A heartbeat arrived.
    pub fn heartbeat(&mut self, now_ns: u64) {
        self.heartbeats += 1;
        self.last_heartbeat_ns = now_ns;
    }

    /// The watchdog: with safety, turns the motor off once more than [`HEARTBEAT_MISSES`]
    /// periods passed without a heartbeat. Returns (ms since the last heartbeat, torque the motor
    /// produced until now) when it fires.
    pub fn watchdog(&mut self, now_ns: u64) -> Option<(f64, f64)> {
        let s = self.stream?;
        if !s.safety || self.shut_down {
            return None;
        }
        let since = now_ns.saturating_sub(self.last_heartbeat_ns);
        if since <= HEARTBEAT_MISSES * u64::from(s.heartbeat_ms) * 1_000_000 {
            return None;
        }
        let before = self.torque_nm;
        self.shut_down = true;
        self.heartbeat_shutdowns += 1;
        self.command = None;
        self.current_ma = 0.0;
        self.torque_nm = 0.0;
        self.volt_mv = 0.0;
        Some((since as f64 * 1e-6, before))
    }

    /// True when a sample is due at `now_ns`; advances the schedule. A device behind by more
    /// than a few periods (the simulator was descheduled) drops the lost samples rather than
    /// sending a burst of them.
    pub fn sample_due(&mut self, now_ns: u64) -> bool {
        let stalled = self.stalled;
        let Some(s) = &mut self.stream else {
            return false;
        };
        if stalled || now_ns < s.next_due_ns {
            return false;
        }
        let p = s.period_ns();
        s.next_due_ns += p;
        if s.next_due_ns + 4 * p < now_ns {
            s.next_due_ns = now_ns + p;
        }
        true
    }
}

/// Where an ActPack's IMU points: the shank's IMU in chip axes, or a still chip.
#[derive(Debug, Clone, Copy)]
enum ImuSource {
    Shank([[f64; 3]; 3]),
    Still,
}

/// Both ActPacks on the simulated leg.
pub struct Leg {
    sim: Simulator,
    frame: SensorFrame,
    /// Knee and ankle.
    pub motors: [Motor; 2],
    imu: [ImuSource; 2],
    /// Battery voltage, mV (both ActPacks share the battery).
    pub batt_mv: f64,
}

impl Leg {
    /// The ActPacks of `hw` on the demo circuit with `seed`; `firmware[i]` is what device `i`
    /// reports.
    pub fn new(hw: &HwCfg, seed: u64, firmware: [Version; 2]) -> anyhow::Result<Self> {
        let (Some(d), Some(k), Some(a)) = (&hw.dephy, &hw.knee.actpack, &hw.ankle.actpack) else {
            anyhow::bail!("not a Dephy leg: needs [hw.dephy] and [hw.<joint>.actpack]");
        };
        let mut sim = Simulator::new(SimConfig::demo(seed));
        let mut frame = SensorFrame::default();
        sim.sense(&mut frame);
        let mount = ImuSource::Shank(d.shank_imu_mounting);
        let imu = match d.shank_imu.as_str() {
            "knee" => [mount, ImuSource::Still],
            "ankle" => [ImuSource::Still, mount],
            _ => [ImuSource::Still, ImuSource::Still],
        };
        let mut leg = Leg {
            sim,
            frame,
            motors: [
                Motor::new("knee", k, firmware[0], seed),
                Motor::new("ankle", a, firmware[1], seed),
            ],
            imu,
            batt_mv: DEFAULT_BATTERY_MV,
        };
        for i in 0..2 {
            let (t, v) = leg.joint(i);
            leg.motors[i].vel_rad_s = leg.motors[i].motor_vel(v);
            leg.motors[i].evaluate(t, v);
        }
        Ok(leg)
    }

    /// Joint `i`'s angle, rad, and velocity, rad/s, as the simulator's frame has them.
    pub fn joint(&self, i: usize) -> (f64, f64) {
        let (p, v) = if i == 0 {
            (ch::KNEE_POS, ch::KNEE_VEL)
        } else {
            (ch::ANKLE_POS, ch::ANKLE_VEL)
        };
        (
            f64::from(self.frame.channels[p]),
            f64::from(self.frame.channels[v]),
        )
    }

    /// The simulator's latest frame.
    pub fn frame(&self) -> &SensorFrame {
        &self.frame
    }

    /// Device `i` takes a motor command.
    pub fn command(&mut self, i: usize, controller: i32, value: i32) -> Applied {
        let (t, v) = self.joint(i);
        self.motors[i].command(controller, value, t, v)
    }

    /// Runs both watchdogs at `now_ns`; then advances the leg by `dt_s` under the motors'
    /// torques. Returns each watchdog's firing (see [`Motor::watchdog`]).
    pub fn step(&mut self, dt_s: f64, now_ns: u64) -> [Option<(f64, f64)>; 2] {
        let fired = [
            self.motors[0].watchdog(now_ns),
            self.motors[1].watchdog(now_ns),
        ];
        let mut tau = [0.0f32; 2];
        for (i, t) in tau.iter_mut().enumerate() {
            let (q, qd) = self.joint(i);
            *t = self.motors[i].evaluate(q, qd).torque_nm as f32;
        }
        self.sim.step(
            &JointCommand::torque(tau[0]),
            &JointCommand::torque(tau[1]),
            dt_s as f32,
        );
        self.sim.sense(&mut self.frame);
        for i in 0..2 {
            let (_, qd) = self.joint(i);
            let m = &mut self.motors[i];
            let w = m.motor_vel(qd);
            if dt_s > 0.0 {
                m.acc_rad_s2 = (w - m.vel_rad_s) / dt_s;
            }
            m.vel_rad_s = w;
        }
        fired
    }

    /// Device `i`'s sample at `t_ms` since power-on, all [`LABELS`] in order.
    pub fn sample(&self, i: usize, t_ms: u64) -> [i32; LABELS.len()] {
        let m = &self.motors[i];
        let (q, _) = self.joint(i);
        let (acc, gyro) = match self.imu[i] {
            ImuSource::Shank(r) => {
                let c = &self.frame.channels;
                let s = ch::IMU_SHANK;
                let a = [c[s + ch::ACC_X], c[s + ch::ACC_Y], c[s + ch::ACC_Z]].map(f64::from);
                let g = [c[s + ch::GYRO_X], c[s + ch::GYRO_Y], c[s + ch::GYRO_Z]].map(f64::from);
                // shank = R · chip, so chip = Rᵀ · shank.
                let chip =
                    |v: [f64; 3]| [0, 1, 2].map(|k| (0..3).map(|j| r[j][k] * v[j]).sum::<f64>());
                (chip(a), chip(g))
            }
            ImuSource::Still => ([0.0, 0.0, G], [0.0; 3]),
        };
        let acc = acc.map(|a| a / G * ACC_LSB_PER_G);
        let gyro = gyro.map(|w| w.to_degrees() * GYRO_LSB_PER_DPS);
        let batt_ma = if self.batt_mv > 0.0 {
            m.volt_mv * m.current_ma / self.batt_mv
        } else {
            0.0
        };
        let r = |x: f64| x.round().clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32;
        let mut out = [0i32; LABELS.len()];
        let vals = [
            t_ms as f64,
            acc[0],
            acc[1],
            acc[2],
            gyro[0],
            gyro[1],
            gyro[2],
            m.motor_counts(q),
            m.vel_rad_s.to_degrees(),
            m.acc_rad_s2,
            m.current_ma,
            m.volt_mv,
            self.batt_mv,
            batt_ma,
            m.temp_c,
            0.0,
            if m.i2t { f64::from(STATUS_EX_I2T) } else { 0.0 },
            0.0,
        ];
        for (o, v) in out.iter_mut().zip(vals) {
            *o = r(v);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn leg() -> Leg {
        let p = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../rt-config/osl-paper-leg.toml"
        );
        let cfg = osl_config::RtConfig::load(std::path::Path::new(p)).expect("paper-leg config");
        let hw = cfg.hw.expect("[hw]");
        Leg::new(&hw, 7, [[10, 5, 0]; 2]).expect("a Dephy leg")
    }

    #[test]
    fn labels_are_unique_and_not_alphabetical() {
        let mut s = LABELS.to_vec();
        s.sort_unstable();
        s.dedup();
        assert_eq!(s.len(), LABELS.len());
        assert_ne!(s, LABELS.to_vec());
    }

    /// Current mode: τ = dir · gear · kt · i, clamped at the current limit.
    #[test]
    fn current_mode_torque_follows_the_transmission_and_saturates() {
        let mut l = leg();
        let m = &l.motors[0];
        let want = m.direction * m.gear_ratio * m.kt_nm_per_a * 2.0;
        let a = l.command(0, controller::CURRENT, 2000);
        assert!((a.torque_nm - want).abs() < 1e-9, "{a:?} vs {want}");
        let a = l.command(0, controller::CURRENT, -1_000_000);
        assert_eq!(a.current_ma, -l.motors[0].max_current_ma);
        let a = l.command(0, controller::NONE, 0);
        assert_eq!((a.torque_nm, a.current_ma), (0.0, 0.0));
    }

    /// Impedance: the firmware units invert the SDK's conversions; a target ahead of the motor
    /// pulls it forward.
    #[test]
    fn impedance_inverts_the_sdk_conversions() {
        let mut l = leg();
        let (q, _) = l.joint(1);
        let m = &mut l.motors[1];
        m.gains.k = (0.5 * nm_per_rad_to_k(m.kt_nm_per_a)).round() as u32;
        m.gains.b = 0;
        let here = m.motor_counts(q);
        let target = here + COUNTS_PER_REV / std::f64::consts::TAU * 0.2; // 0.2 rad ahead
        let a = l.command(1, controller::IMPEDANCE, target.round() as i32);
        let m = &l.motors[1];
        let want_ma = 0.5 * 0.2 / m.kt_nm_per_a * 1e3;
        assert!((a.current_ma - want_ma).abs() < 0.01 * want_ma, "{a:?}");
        assert!(a.torque_nm * m.direction > 0.0);
    }

    /// Five missed heartbeats turn the motor off until streaming starts again.
    #[test]
    fn the_watchdog_fires_after_five_periods_and_a_new_stream_clears_it() {
        let mut l = leg();
        let ms = 1_000_000u64;
        l.motors[0].start_stream(500, true, 50, 1000 * ms);
        l.command(0, controller::CURRENT, 3000);
        assert!(l.motors[0].watchdog(1250 * ms).is_none());
        let (since, before) = l.motors[0].watchdog(1251 * ms).expect("fires");
        assert!((since - 251.0).abs() < 1e-9);
        assert!(before.abs() > 1.0);
        assert_eq!(l.motors[0].torque_nm, 0.0);
        assert!(l.command(0, controller::CURRENT, 3000).ignored.is_some());
        assert!(l.motors[0].watchdog(5000 * ms).is_none(), "fires once");
        l.motors[0].start_stream(500, false, 0, 6000 * ms);
        assert!(l.command(0, controller::CURRENT, 3000).ignored.is_none());
        assert!(l.motors[0].watchdog(99_000 * ms).is_none(), "no safety");
    }

    /// The shank IMU reads about +1 g on its z axis with the identity mounting while the
    /// simulated user stands; the other chip reads still.
    #[test]
    fn samples_carry_the_shank_imu_on_the_configured_actpack() {
        let l = leg();
        let a = l.sample(1, 0);
        let k = l.sample(0, 0);
        let z = label_index("accelz").expect("accelz");
        assert!(
            (f64::from(a[z]) - ACC_LSB_PER_G).abs() < 0.2 * ACC_LSB_PER_G,
            "{}",
            a[z]
        );
        assert_eq!(k[z], ACC_LSB_PER_G as i32);
        let ang = label_index("mot_ang").expect("mot_ang");
        assert_ne!(k[ang] % COUNTS_PER_REV as i32, 0, "offset not aligned");
    }
}
