//! `[hw]`: the devices of a real leg: `osl-hwio --backend can` for CubeMars AK actuators on CAN
//! (`rt-config/osl-hw.toml`), `osl-hwio --backend dephy` for Dephy ActPacks through the vendor's
//! library (`rt-config/osl-paper-leg.toml`). Every device address, CAN id, port, transmission ratio
//! and calibration file is named here; nothing defaults silently.

use serde::{Deserialize, Serialize};

use crate::{Checker, ConfigError};

/// How the AK actuators are driven.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActuatorMode {
    /// Servo mode: current commands (joint torque through Kt and the transmission), the gate's
    /// impedance terms evaluated by hwio each cycle.
    Servo,
    /// MIT mode: impedance evaluated by the drive itself at its own rate.
    Mit,
}

/// `[hw.can]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CanBusCfg {
    /// SocketCAN interface (`can0`; `vcan0` in the VM tests).
    pub interface: String,
    /// Bit rate the interface must be configured with (`ip link set can0 type can bitrate …`;
    /// hwio does not configure the interface, that needs root).
    pub bitrate: u32,
    /// Actuator protocol mode.
    pub mode: ActuatorMode,
    /// Actuator feedback older than this is stale: the joint's reading is invalid.
    pub feedback_timeout_ms: f64,
    /// At start every actuator must answer within this, or hwio refuses to start.
    pub startup_timeout_ms: f64,
    /// While the bus is faulted, probe it this often (one power-on frame per actuator).
    pub probe_every_ms: f64,
    /// After the bus is usable again, every actuator must deliver fresh feedback for this long
    /// before commands resume.
    pub recover_after_ms: f64,
}

/// `[hw.<joint>.actuator]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActuatorCfg {
    /// `"AK80-9"` or `"AK10-9"`.
    pub model: String,
    /// Controller id on the bus (CubeMars default 104 = 0x68).
    pub can_id: u8,
    /// Ratio between the actuator's output shaft and the joint (OSL belt 83/18; with the AK's
    /// internal 9:1 the joint sees 41.5:1).
    pub belt_ratio: f64,
    /// Rotor-side q-axis torque constant, Nm/A, in the driver's current convention.
    pub kt_nm_per_a: f64,
    /// +1 or -1: joint direction per positive motor direction.
    pub direction: i8,
    /// Actuator output position (deg, servo feedback) at the joint's zero.
    pub zero_deg: f64,
    /// Command timeout configured on the drive itself (CubeMars tool; not settable over CAN).
    /// Recorded here so the deployment states it; hwio cannot read it back.
    pub drive_timeout_ms: f64,
}

/// An I²C device's place.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderHwCfg {
    /// Adapter: a device file (`/dev/i2c-2`) or `name:<sysfs adapter name>`.
    pub bus: String,
    /// 7-bit address (AS5048B: 0x40–0x43).
    pub address: u8,
    /// Chip angle (rad) at the joint's zero.
    pub zero_rad: f64,
    /// +1 or -1.
    pub direction: i8,
}

/// `[hw.<joint>]`: exactly one of `actuator` (AK on CAN) and `actpack` (Dephy).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointHwCfg {
    /// The CAN actuator.
    pub actuator: Option<ActuatorCfg>,
    /// The Dephy ActPack.
    pub actpack: Option<ActPackCfg>,
    /// The joint encoder; without one the joint angle comes from the actuator's feedback.
    pub encoder: Option<EncoderHwCfg>,
}

impl JointHwCfg {
    /// The AK actuator (`None` on a Dephy leg).
    pub fn ak(&self) -> Option<&ActuatorCfg> {
        self.actuator.as_ref()
    }
}

/// `[hw.<joint>.actpack]`: one Dephy ActPack.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActPackCfg {
    /// Its USB serial port (`/dev/ttyACM0`; a udev rule by serial number keeps it stable).
    pub port: String,
    /// Motor turns per joint turn (the OSL's belt and the ActPack's gearing).
    pub gear_ratio: f64,
    /// Motor-side torque constant, Nm/A (the opensourceleg SDK uses 0.1133).
    pub kt_nm_per_a: f64,
    /// +1 or -1: joint direction per positive motor direction.
    pub direction: i8,
    /// The joint's angle when hwio starts, deg, used only without `[hw.<joint>.encoder]`: the
    /// motor encoder counts from where it powered on, so the leg must be in this pose (e.g. the
    /// knee against its extension stop) whenever hwio starts.
    pub start_angle_deg: f64,
    /// Largest motor current hwio commands, mA (commands beyond it are saturated and counted).
    pub max_current_ma: f64,
}

/// `[hw.dephy]`: what all ActPacks of the leg share.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DephyCfg {
    /// The vendor's C library (`libfx_plan_stack.so` of the firmware below), relative to this
    /// config file's directory or absolute. hwio only loads it; the vendor's package downloads it.
    pub library: String,
    /// Firmware version (`major.minor.patch`) the library is built for. The library must report
    /// it, and so must every ActPack.
    pub firmware: String,
    /// Serial baud rate (the vendor's package uses 230400).
    pub baud: u32,
    /// Streaming rate the ActPacks are asked for, Hz.
    pub stream_hz: u32,
    /// Streaming with safety: the ActPack turns its motor off after five missed heartbeats of
    /// this period, ms. Required: an ActPack never streams without it.
    pub heartbeat_ms: u32,
    /// Each ActPack must open, report its firmware and stream within this at start-up, ms.
    pub startup_timeout_ms: f64,
    /// A newest sample older than this is stale: the joint's reading is invalid, ms.
    pub stale_ms: f64,
    /// Case temperature at or above which the actuator counts as faulted, °C (SDK limit 80).
    pub max_case_temp_c: f64,
    /// Battery voltage below which the actuators count as faulted, mV.
    pub min_battery_mv: f64,
    /// Consecutive cycles whose newest sample has the I²t bit (`status_ex` bit 1) set that make
    /// an I²t fault (the SDK filters one-off bit flips the same way, per reading).
    pub i2t_samples: u32,
    /// Which ActPack's IMU fills the frame's shank block: `"knee"`, `"ankle"` or `"none"`.
    pub shank_imu: String,
    /// ActPack IMU axes → shank axes (as for `[hw.imu.*] mounting`).
    pub shank_imu_mounting: [[f64; 3]; 3],
    /// Current-loop gains of current mode (firmware units: kp, ki, ff).
    pub current_gains: CurrentGains,
    /// Current-loop gains under impedance mode (firmware units: kp, ki, ff).
    pub impedance_current_gains: CurrentGains,
}

/// A current controller's gains in the firmware's integer units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CurrentGains {
    /// Proportional.
    pub kp: u32,
    /// Integral.
    pub ki: u32,
    /// Feed-forward.
    pub ff: u32,
}

/// `[hw.loadcell]`: SRI cell through the Dephy strain amplifier.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoadcellHwCfg {
    /// Adapter (as for encoders).
    pub bus: String,
    /// Amplifier address (0x66).
    pub address: u8,
    /// The unit's calibration sheet (TOML), relative to this config file's directory.
    pub calibration_file: String,
    /// Amplifier gain.
    pub gain: f64,
    /// `"packed12"` (current firmware) or `"legacy16"`.
    pub format: String,
    /// Samples averaged for the zero at start-up (leg unloaded).
    pub zero_samples: u32,
    /// Consecutive samples at a rail that make a broken wire.
    pub broken_wire_samples: u32,
    /// Accept a calibration file marked `example = true` (only for the VM tests).
    #[serde(default)]
    pub allow_example_calibration: bool,
}

/// Which chip an `[hw.imu.<segment>]` is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImuKind {
    /// Bosch BNO055 on I²C, read in ACCGYRO mode (no fusion).
    Bno055,
    /// MicroStrain 3DM-GX5 family on a serial port, speaking MIP.
    Mip,
}

/// Where the thigh tilt comes from (`[hw.imu.thigh] thigh_tilt`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TiltSource {
    /// The accelerometer's gravity direction: exact at rest, off by the thigh's own acceleration
    /// in swing.
    Accelerometer,
    /// The IMU's own attitude estimate (MIP estimation filter), the accelerometer's direction
    /// while the filter's attitude is not valid.
    Orientation,
}

/// `[hw.imu.<segment>]`: one IMU, a BNO055 on I²C (`kind = "bno055"`: `bus`, `address`,
/// `external_crystal`) or a MicroStrain on a serial port (`kind = "mip"`: `port`, `baud`,
/// `rate_hz`). Keys of the other kind are refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImuHwCfg {
    /// `"bno055"` or `"mip"`.
    pub kind: ImuKind,
    /// BNO055: adapter (as for encoders).
    pub bus: Option<String>,
    /// BNO055: 7-bit address, 0x28 (COM3 low) or 0x29 (COM3 high), the only two it has.
    pub address: Option<u8>,
    /// BNO055: the board has the 32.768 kHz crystal (SYS_TRIGGER CLK_SEL; the SDK uses it).
    pub external_crystal: Option<bool>,
    /// MIP: serial port (`/dev/ttyACM0`, or a udev link by serial number).
    pub port: Option<String>,
    /// MIP: serial speed the device is set to (the OSL's unit: 921600).
    pub baud: Option<u32>,
    /// MIP: output rate, Hz; must divide the device's base rate (checked against the device).
    pub rate_hz: Option<u16>,
    /// Thigh only: the tilt's source. Required for a MIP thigh; a BNO055 has only
    /// `"accelerometer"` (the default there).
    pub thigh_tilt: Option<TiltSource>,
    /// Chip axes → segment axes (osl-msgs segment frame): `segment = mounting · chip`, rows are
    /// the segment's x, y, z in chip axes. Must be a rotation, e.g. a signed permutation.
    pub mounting: [[f64; 3]; 3],
}

/// One IMU's device, as a validated `[hw.imu.<segment>]` names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImuDevice<'a> {
    /// A BNO055 on I²C.
    Bno055 {
        /// Adapter.
        bus: &'a str,
        /// Address.
        address: u8,
        /// External crystal.
        external_crystal: bool,
    },
    /// A MIP IMU on a serial port.
    Mip {
        /// Port path.
        port: &'a str,
        /// Baud rate.
        baud: u32,
        /// Output rate, Hz.
        rate_hz: u16,
    },
}

impl ImuHwCfg {
    /// The device; on a config that passed validation every key of its kind is set (a missing
    /// one reads as empty or 0 here, which validation refuses).
    pub fn device(&self) -> ImuDevice<'_> {
        match self.kind {
            ImuKind::Bno055 => ImuDevice::Bno055 {
                bus: self.bus.as_deref().unwrap_or(""),
                address: self.address.unwrap_or(0),
                external_crystal: self.external_crystal.unwrap_or(false),
            },
            ImuKind::Mip => ImuDevice::Mip {
                port: self.port.as_deref().unwrap_or(""),
                baud: self.baud.unwrap_or(0),
                rate_hz: self.rate_hz.unwrap_or(0),
            },
        }
    }

    /// The thigh tilt's source for this IMU (the accelerometer unless `thigh_tilt` says
    /// otherwise).
    pub fn tilt_source(&self) -> TiltSource {
        self.thigh_tilt.unwrap_or(TiltSource::Accelerometer)
    }
}

/// Baud rates a 3DM-GX5 takes.
pub const MIP_BAUDS: [u32; 4] = [115_200, 230_400, 460_800, 921_600];

/// `[hw.imu]`: the three IMUs, each optional (a missing one keeps its validity bit clear).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImusHwCfg {
    /// Ankle-module (shank) IMU.
    pub shank: Option<ImuHwCfg>,
    /// Thigh-socket IMU (also the thigh tilt).
    pub thigh: Option<ImuHwCfg>,
    /// Foot-plate IMU.
    pub foot: Option<ImuHwCfg>,
}

impl ImusHwCfg {
    /// `(segment name, config)` in channel order: shank, thigh, foot.
    pub fn all(&self) -> [(&'static str, Option<&ImuHwCfg>); 3] {
        [
            ("shank", self.shank.as_ref()),
            ("thigh", self.thigh.as_ref()),
            ("foot", self.foot.as_ref()),
        ]
    }
}

/// BNO055 addresses.
pub const IMU_ADDRESSES: [u8; 2] = [0x28, 0x29];

/// `[hw]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HwCfg {
    /// The CAN bus (AK actuators).
    pub can: Option<CanBusCfg>,
    /// The ActPacks' library and streaming (Dephy actuators).
    pub dephy: Option<DephyCfg>,
    /// Knee devices.
    pub knee: JointHwCfg,
    /// Ankle devices.
    pub ankle: JointHwCfg,
    /// The load cell.
    pub loadcell: LoadcellHwCfg,
    /// The IMUs (`[hw.imu.shank]`, `[hw.imu.thigh]`, `[hw.imu.foot]`), all optional.
    #[serde(default)]
    pub imu: ImusHwCfg,
    /// Consecutive failed I²C transfers before a device counts as not responding.
    pub i2c_fail_limit: u32,
}

/// Actuator models the CAN backend knows.
pub const AK_MODELS: [&str; 2] = ["AK80-9", "AK10-9"];

impl HwCfg {
    /// Which actuators the leg has: `"ak"` (both joints `actuator`) or `"dephy"` (both `actpack`).
    pub fn actuator_kind(&self) -> &'static str {
        if self.knee.actpack.is_some() {
            "dephy"
        } else {
            "ak"
        }
    }

    pub(crate) fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        for (j, cfg) in [("knee", &self.knee), ("ankle", &self.ankle)] {
            match (&cfg.actuator, &cfg.actpack) {
                (Some(_), Some(_)) | (None, None) => {
                    return Err(c.fail(
                        &format!("hw.{j}"),
                        if cfg.actuator.is_some() {
                            "both actuator and actpack"
                        } else {
                            "neither actuator nor actpack"
                        },
                        "exactly one of [hw.<joint>.actuator] (AK on CAN) and \
                         [hw.<joint>.actpack] (Dephy)",
                    ));
                }
                _ => {}
            }
        }
        if self.knee.actpack.is_some() != self.ankle.actpack.is_some() {
            return Err(c.fail(
                "hw.ankle",
                if self.ankle.actpack.is_some() {
                    "an actpack with an AK knee"
                } else {
                    "an AK actuator with an actpack knee"
                },
                "the same kind of actuator as hw.knee (one backend drives both joints)",
            ));
        }
        match self.actuator_kind() {
            "dephy" => self.validate_dephy(c)?,
            _ => self.validate_can(c)?,
        }
        for (j, cfg) in [("knee", &self.knee), ("ankle", &self.ankle)] {
            if let Some(e) = &cfg.encoder {
                let k = |f: &str| format!("hw.{j}.encoder.{f}");
                check_bus(c, &k("bus"), &e.bus)?;
                if !(0x40..=0x43).contains(&e.address) {
                    return Err(c.fail(&k("address"), e.address, "0x40 ..= 0x43 (AS5048B)"));
                }
                c.range(&k("zero_rad"), e.zero_rad, -3.15, 3.15)?;
                if e.direction != 1 && e.direction != -1 {
                    return Err(c.fail(&k("direction"), e.direction, "1 or -1"));
                }
            }
        }
        let l = &self.loadcell;
        check_bus(c, "hw.loadcell.bus", &l.bus)?;
        if l.address > 0x77 || l.address < 0x08 {
            return Err(c.fail("hw.loadcell.address", l.address, "0x08 ..= 0x77"));
        }
        if l.calibration_file.is_empty() {
            return Err(c.fail("hw.loadcell.calibration_file", "\"\"", "a file name"));
        }
        c.range("hw.loadcell.gain", l.gain, 1.0, 10_000.0)?;
        if l.format != "packed12" && l.format != "legacy16" {
            return Err(c.fail(
                "hw.loadcell.format",
                format!("{:?}", l.format),
                "packed12 | legacy16",
            ));
        }
        c.range(
            "hw.loadcell.zero_samples",
            f64::from(l.zero_samples),
            1.0,
            10_000.0,
        )?;
        c.range(
            "hw.loadcell.broken_wire_samples",
            f64::from(l.broken_wire_samples),
            1.0,
            1000.0,
        )?;
        self.validate_imus(c)?;
        c.range(
            "hw.i2c_fail_limit",
            f64::from(self.i2c_fail_limit),
            1.0,
            100.0,
        )
    }

    fn validate_imus(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        let imus = self.imu.all();
        for (i, (seg, imu)) in imus.iter().enumerate() {
            let Some(m) = imu else { continue };
            let k = |f: &str| format!("hw.imu.{seg}.{f}");
            // (key, is set) of each kind's own keys.
            let bno_keys = [
                ("bus", m.bus.is_some()),
                ("address", m.address.is_some()),
                ("external_crystal", m.external_crystal.is_some()),
            ];
            let mip_keys = [
                ("port", m.port.is_some()),
                ("baud", m.baud.is_some()),
                ("rate_hz", m.rate_hz.is_some()),
            ];
            let (needs, refuses) = (&bno_keys, &mip_keys);
            let (needs, refuses, kind) = match m.kind {
                ImuKind::Bno055 => (needs, refuses, "bno055"),
                ImuKind::Mip => (refuses, needs, "mip"),
            };
            for (f, set) in needs {
                if !set {
                    return Err(c.fail(
                        &k(f),
                        "(missing)",
                        format!("a value: kind = \"{kind}\" needs it"),
                    ));
                }
            }
            for (f, set) in refuses {
                if *set {
                    return Err(c.fail(
                        &k(f),
                        "set",
                        format!("no {f} with kind = \"{kind}\" (a key of the other kind)"),
                    ));
                }
            }
            match (*seg, m.kind, m.thigh_tilt) {
                ("thigh", ImuKind::Mip, None) => {
                    return Err(c.fail(
                        &k("thigh_tilt"),
                        "(missing)",
                        "\"orientation\" (the IMU's attitude) | \"accelerometer\"",
                    ));
                }
                ("thigh", ImuKind::Bno055, Some(TiltSource::Orientation)) => {
                    return Err(c.fail(
                        &k("thigh_tilt"),
                        "\"orientation\"",
                        "\"accelerometer\" (the BNO055 is read without fusion)",
                    ));
                }
                (s, _, Some(_)) if s != "thigh" => {
                    return Err(c.fail(
                        &k("thigh_tilt"),
                        "set",
                        "no thigh_tilt outside [hw.imu.thigh]",
                    ));
                }
                _ => {}
            }
            check_rotation(c, &k("mounting"), &m.mounting)?;
            match m.device() {
                ImuDevice::Bno055 { bus, address, .. } => {
                    check_bus(c, &k("bus"), bus)?;
                    if !IMU_ADDRESSES.contains(&address) {
                        return Err(c.fail(
                            &k("address"),
                            format!("{address:#04x}"),
                            "0x28 (COM3 low) or 0x29 (COM3 high) (BNO055)",
                        ));
                    }
                }
                ImuDevice::Mip {
                    port,
                    baud,
                    rate_hz,
                } => {
                    if port.is_empty() {
                        return Err(c.fail(&k("port"), "\"\"", "a serial port, e.g. /dev/ttyACM2"));
                    }
                    if !MIP_BAUDS.contains(&baud) {
                        return Err(c.fail(
                            &k("baud"),
                            baud,
                            "115200, 230400, 460800 or 921600 (what the device is set to)",
                        ));
                    }
                    // Below the 100 Hz cycle, cycles without a sample would be normal and the
                    // staleness rule (3 empty cycles) would trip on a healthy device.
                    c.range(&k("rate_hz"), f64::from(rate_hz), 100.0, 1000.0)?;
                }
            }
            for (other, o) in &imus[..i] {
                let Some(o) = o else { continue };
                let clash = match (o.device(), m.device()) {
                    (
                        ImuDevice::Bno055 {
                            bus: b1,
                            address: a1,
                            ..
                        },
                        ImuDevice::Bno055 {
                            bus: b2,
                            address: a2,
                            ..
                        },
                    ) => (b1 == b2 && a1 == a2).then(|| {
                        (
                            "address",
                            format!("{a2:#04x} on {b2}"),
                            "an address or bus different from hw.imu.{other} (two chips cannot \
                             share one address on one bus)",
                        )
                    }),
                    (ImuDevice::Mip { port: p1, .. }, ImuDevice::Mip { port: p2, .. }) => {
                        (p1 == p2).then(|| {
                            (
                                "port",
                                format!("{p2:?}"),
                                "a port different from hw.imu.{other} (one device per port)",
                            )
                        })
                    }
                    _ => None,
                };
                if let Some((f, v, allowed)) = clash {
                    return Err(c.fail(&k(f), v, allowed.replace("{other}", other)));
                }
            }
            if let ImuDevice::Mip { port, .. } = m.device() {
                for (j, cfg) in [("knee", &self.knee), ("ankle", &self.ankle)] {
                    if cfg.actpack.as_ref().is_some_and(|a| a.port == port) {
                        return Err(c.fail(
                            &k("port"),
                            format!("{port:?}"),
                            format!("a port different from hw.{j}.actpack.port"),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    fn validate_can(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        if self.dephy.is_some() {
            return Err(c.fail(
                "hw.dephy",
                "a table on a leg of AK actuators",
                "no [hw.dephy] unless the joints have [hw.<joint>.actpack]",
            ));
        }
        let Some(b) = &self.can else {
            return Err(c.fail(
                "hw.can",
                "(missing)",
                "a [hw.can] table: the joints have AK actuators ([hw.<joint>.actuator])",
            ));
        };
        if b.interface.is_empty() || b.interface.len() > 15 {
            return Err(c.fail(
                "hw.can.interface",
                format!("{:?}", b.interface),
                "1 to 15 characters (a Linux interface name)",
            ));
        }
        if ![125_000, 250_000, 500_000, 1_000_000].contains(&b.bitrate) {
            return Err(c.fail(
                "hw.can.bitrate",
                b.bitrate,
                "125000, 250000, 500000 or 1000000",
            ));
        }
        c.range(
            "hw.can.feedback_timeout_ms",
            b.feedback_timeout_ms,
            5.0,
            500.0,
        )?;
        c.range(
            "hw.can.startup_timeout_ms",
            b.startup_timeout_ms,
            10.0,
            10_000.0,
        )?;
        c.range("hw.can.probe_every_ms", b.probe_every_ms, 10.0, 5_000.0)?;
        c.range("hw.can.recover_after_ms", b.recover_after_ms, 0.0, 10_000.0)?;
        let mut ids = [0u8; 2];
        for (i, (j, cfg)) in [("knee", &self.knee), ("ankle", &self.ankle)]
            .into_iter()
            .enumerate()
        {
            let Some(a) = &cfg.actuator else {
                unreachable!("checked: both joints have an AK actuator")
            };
            let k = |f: &str| format!("hw.{j}.actuator.{f}");
            if !AK_MODELS.contains(&a.model.as_str()) {
                return Err(c.fail(&k("model"), format!("{:?}", a.model), AK_MODELS.join(" | ")));
            }
            c.range(&k("belt_ratio"), a.belt_ratio, 0.1, 50.0)?;
            c.range(&k("kt_nm_per_a"), a.kt_nm_per_a, 0.01, 2.0)?;
            if a.direction != 1 && a.direction != -1 {
                return Err(c.fail(&k("direction"), a.direction, "1 or -1"));
            }
            c.range(&k("zero_deg"), a.zero_deg, -3200.0, 3200.0)?;
            c.range(&k("drive_timeout_ms"), a.drive_timeout_ms, 1.0, 1000.0)?;
            ids[i] = a.can_id;
        }
        if ids[0] == ids[1] {
            return Err(c.fail(
                "hw.ankle.actuator.can_id",
                ids[1],
                "different from hw.knee.actuator.can_id",
            ));
        }
        Ok(())
    }

    fn validate_dephy(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        if self.can.is_some() {
            return Err(c.fail(
                "hw.can",
                "a table on a leg of ActPacks",
                "no [hw.can] unless the joints have AK actuators ([hw.<joint>.actuator])",
            ));
        }
        let Some(d) = &self.dephy else {
            return Err(c.fail(
                "hw.dephy",
                "(missing)",
                "a [hw.dephy] table: the joints have ActPacks ([hw.<joint>.actpack])",
            ));
        };
        if d.library.is_empty() {
            return Err(c.fail(
                "hw.dephy.library",
                "\"\"",
                "the path of the vendor's libfx_plan_stack.so",
            ));
        }
        if parse_version(&d.firmware).is_none() {
            return Err(c.fail(
                "hw.dephy.firmware",
                format!("{:?}", d.firmware),
                "a version major.minor.patch, e.g. \"10.5.0\"",
            ));
        }
        if ![9600, 115_200, 230_400, 460_800, 921_600].contains(&d.baud) {
            return Err(c.fail(
                "hw.dephy.baud",
                d.baud,
                "9600, 115200, 230400, 460800 or 921600",
            ));
        }
        c.range("hw.dephy.stream_hz", f64::from(d.stream_hz), 100.0, 1000.0)?;
        // The vendor's package asserts 50 <= heartbeat < streaming frequency; this window also
        // keeps five missed heartbeats (the device's cut-off) under half a second.
        c.range(
            "hw.dephy.heartbeat_ms",
            f64::from(d.heartbeat_ms),
            50.0,
            100.0,
        )?;
        c.range(
            "hw.dephy.startup_timeout_ms",
            d.startup_timeout_ms,
            100.0,
            10_000.0,
        )?;
        c.range("hw.dephy.stale_ms", d.stale_ms, 5.0, 100.0)?;
        c.range("hw.dephy.max_case_temp_c", d.max_case_temp_c, 20.0, 80.0)?;
        c.range("hw.dephy.min_battery_mv", d.min_battery_mv, 0.0, 60_000.0)?;
        c.range("hw.dephy.i2t_samples", f64::from(d.i2t_samples), 1.0, 100.0)?;
        if !["knee", "ankle", "none"].contains(&d.shank_imu.as_str()) {
            return Err(c.fail(
                "hw.dephy.shank_imu",
                format!("{:?}", d.shank_imu),
                "knee | ankle | none",
            ));
        }
        if d.shank_imu != "none" && self.imu.shank.is_some() {
            return Err(c.fail(
                "hw.imu.shank",
                "a table while hw.dephy.shank_imu names an ActPack",
                "one source for the shank block: hw.dephy.shank_imu = \"none\" or no [hw.imu.shank]",
            ));
        }
        check_rotation(c, "hw.dephy.shank_imu_mounting", &d.shank_imu_mounting)?;
        for (name, g) in [
            ("current_gains", d.current_gains),
            ("impedance_current_gains", d.impedance_current_gains),
        ] {
            for (f, v) in [("kp", g.kp), ("ki", g.ki), ("ff", g.ff)] {
                c.range(&format!("hw.dephy.{name}.{f}"), f64::from(v), 0.0, 1000.0)?;
            }
        }
        let mut ports = ["", ""];
        for (i, (j, cfg)) in [("knee", &self.knee), ("ankle", &self.ankle)]
            .into_iter()
            .enumerate()
        {
            let Some(a) = &cfg.actpack else {
                unreachable!("checked: both joints have an ActPack")
            };
            let k = |f: &str| format!("hw.{j}.actpack.{f}");
            if a.port.is_empty() {
                return Err(c.fail(&k("port"), "\"\"", "a serial port, e.g. /dev/ttyACM0"));
            }
            c.range(&k("gear_ratio"), a.gear_ratio, 1.0, 200.0)?;
            c.range(&k("kt_nm_per_a"), a.kt_nm_per_a, 0.01, 2.0)?;
            if a.direction != 1 && a.direction != -1 {
                return Err(c.fail(&k("direction"), a.direction, "1 or -1"));
            }
            c.range(&k("start_angle_deg"), a.start_angle_deg, -180.0, 180.0)?;
            c.range(&k("max_current_ma"), a.max_current_ma, 100.0, 40_000.0)?;
            ports[i] = a.port.as_str();
        }
        if ports[0] == ports[1] {
            return Err(c.fail(
                "hw.ankle.actpack.port",
                format!("{:?}", ports[1]),
                "different from hw.knee.actpack.port",
            ));
        }
        Ok(())
    }
}

/// `major.minor.patch` as numbers (`None` unless exactly three unsigned integers).
pub fn parse_version(v: &str) -> Option<[u32; 3]> {
    let mut it = v.split('.').map(|p| p.parse::<u32>().ok());
    let out = [it.next()??, it.next()??, it.next()??];
    it.next().is_none().then_some(out)
}

/// How far from orthonormal a mounting matrix may be (entries are typed by hand: 0, ±1, or
/// cosines given to 4 digits).
const ROTATION_TOL: f64 = 1e-3;

fn check_rotation(c: &Checker<'_>, key: &str, m: &[[f64; 3]; 3]) -> Result<(), ConfigError> {
    let allowed = "a rotation matrix (rows orthonormal within 1e-3, determinant +1), e.g. a signed \
                   permutation such as [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]; a determinant of -1 is \
                   a mirror image: one axis sign is wrong";
    let fail = || c.fail(key, format!("{m:?}"), allowed);
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return Err(fail());
    }
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| m[i][k] * m[j][k]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            if (dot - want).abs() > ROTATION_TOL {
                return Err(fail());
            }
        }
    }
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    if (det - 1.0).abs() > ROTATION_TOL {
        return Err(fail());
    }
    Ok(())
}

fn check_bus(c: &Checker<'_>, key: &str, bus: &str) -> Result<(), ConfigError> {
    if bus.starts_with("/dev/") || bus.strip_prefix("name:").is_some_and(|n| !n.is_empty()) {
        Ok(())
    } else {
        Err(c.fail(
            key,
            format!("{bus:?}"),
            "\"/dev/i2c-N\" or \"name:<adapter name>\"",
        ))
    }
}
