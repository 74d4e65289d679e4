//! The leg's sensors every hardware backend shares: the joint encoders (AS5048B), the SRI load
//! cell behind the Dephy strain amplifier (both on I²C) and the IMUs of `[hw.imu]`: BNO055s on
//! I²C or MicroStrain 3DM-GX5s on serial ports (`kind = "mip"`). The actuators differ per backend
//! (`can_backend`, `dephy_backend`); these do not.
//!
//! The IMUs configured in `[hw.imu]` (shank, thigh, foot) are read every cycle into their channel
//! blocks, rotated into the segment frames: a BNO055 in ACCGYRO mode (no fusion), a MIP IMU's
//! newest streamed sample (a read of what the port has, never a wait). A block's validity bit is
//! set only on a valid fresh read (a failed, saturated, stuck, stale or status-rejected read
//! clears it, leaves the block at 0 and counts in `imu_errors`). An IMU that is not configured
//! keeps its bit clear. IMU faults raise no `hw_fault` bit: the frame's validity bits say it, and
//! the supervisor's hardware-fault reaction stays for the devices the joints depend on.
//!
//! The thigh tilt is `atan2(x, z)` of the thigh's "up" in the thigh frame
//! ([`bno055::sagittal_tilt_rad`]). With `thigh_tilt = "accelerometer"` up is the accelerometer's
//! gravity direction: exact at rest, off by the thigh's own acceleration in swing. With
//! `thigh_tilt = "orientation"` (a MIP AHRS) it is the estimation filter's attitude, and the
//! accelerometer's direction in the cycles the attitude is not valid (counted per IMU as
//! `tilt_from_accelerometer`). 0 when the thigh IMU's reading is invalid.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use osl_config::hw::{EncoderHwCfg, HwCfg, ImuDevice, TiltSource};
use osl_msgs::{SensorFrame, ch, valid};
use osl_rt::now_ns;
use osl_sensors::as5048b::{As5048b, EncoderCfg};
use osl_sensors::bno055::{self, Bno055, ImuCfg};
use osl_sensors::i2c::{I2cDevice, LinuxI2c, resolve_bus};
use osl_sensors::loadcell::{Calibration, Loadcell, LoadcellCfg, OSL_STANDARD_MOUNTING};
use osl_sensors::mip::{MipImu, MipImuCfg, Mounting};
use osl_sensors::strain_amp::Format;
use osl_sensors::{SensorDevice, SensorError};

/// The device behind one `[hw.imu.<segment>]`, as opened at start-up.
pub enum ImuPort<I> {
    /// A BNO055's I²C device.
    I2c(I),
    /// A MIP IMU, set up and streaming (boxed: its parser buffer is large).
    Mip(Box<MipImu>),
}

/// One IMU's driver.
enum ImuDev<I> {
    Bno(Bno055<I>),
    Mip(Box<MipImu>),
}

/// One configured IMU and where its reading goes in the frame.
struct Imu<I> {
    segment: &'static str,
    /// First channel of its block (`ch::IMU_*`).
    base: usize,
    /// Its `valid::IMU_*` bit.
    bit: u32,
    dev: ImuDev<I>,
    /// Take the thigh tilt from the device's attitude when it has a valid one.
    tilt_from_orientation: bool,
    /// Cycles the tilt fell back to the accelerometer (orientation configured, none valid).
    tilt_fallbacks: u64,
    errors: u64,
    last_error: Option<SensorError>,
}

/// What every IMU read gives the frame: specific force, angular rate, and an attitude "up".
struct ImuRead {
    acc: [f32; 3],
    gyro: [f32; 3],
    up: Option<[f32; 3]>,
}

impl<I: I2cDevice> ImuDev<I> {
    fn read(&mut self, now: u64) -> Result<ImuRead, SensorError> {
        match self {
            ImuDev::Bno(d) => d.read(now).map(|r| ImuRead {
                acc: r.acc_m_s2,
                gyro: r.gyro_rad_s,
                up: None,
            }),
            ImuDev::Mip(d) => d.read(now).map(|r| ImuRead {
                acc: r.acc_m_s2,
                gyro: r.gyro_rad_s,
                up: r.up,
            }),
        }
    }
}

/// Opens and sets up the MIP IMU of `[hw.imu.<seg>]` (blocks for its setup commands); the error
/// names the segment, the port and what failed.
pub fn open_mip(hw: &HwCfg, seg: &str, c: &osl_config::hw::ImuHwCfg) -> anyhow::Result<MipImu> {
    let ImuDevice::Mip {
        port,
        baud,
        rate_hz,
    } = c.device()
    else {
        bail!("{seg} IMU: not a MIP IMU");
    };
    let Some(slot) = hw.imu.all().iter().position(|(s, _)| *s == seg) else {
        bail!("{seg} IMU: no such segment");
    };
    let name = IMU_SLOTS[slot].2;
    let mounting = Mounting::new(c.mounting.map(|r| r.map(|v| v as f32)))
        .map_err(|e| anyhow::anyhow!("{seg} IMU mounting: {e}"))?;
    let cfg = MipImuCfg {
        baud,
        rate_hz,
        mounting,
        fail_limit: hw.i2c_fail_limit,
        orientation: seg == "thigh" && c.tilt_source() == TiltSource::Orientation,
        ..MipImuCfg::new(name)
    };
    MipImu::open(Path::new(port), cfg)
        .map_err(|e| anyhow::anyhow!("{seg} IMU (MIP on {port} at {baud} baud) did not start: {e}"))
}

/// Channel block and validity bit per segment, in `[hw.imu]` order (shank, thigh, foot).
const IMU_SLOTS: [(usize, u32, &str); 3] = [
    (ch::IMU_SHANK, valid::IMU_SHANK, "shank_imu"),
    (ch::IMU_THIGH, valid::IMU_THIGH, "thigh_imu"),
    (ch::IMU_FOOT, valid::IMU_FOOT, "foot_imu"),
];

/// The `/dev/i2c-N` for a `bus` setting (`/dev/...` or `name:<adapter>`).
pub fn resolve_i2c_bus(bus: &str) -> anyhow::Result<PathBuf> {
    let name = bus.strip_prefix("name:").unwrap_or(bus);
    resolve_bus(bus).with_context(|| format!("no I2C adapter named {name:?}"))
}

/// Loads the load-cell calibration named by `[hw.loadcell]`, relative to `config`'s directory.
pub fn load_calibration(hw: &HwCfg, config: &Path) -> anyhow::Result<Calibration> {
    let rel = Path::new(&hw.loadcell.calibration_file);
    let path = if rel.is_absolute() {
        rel.to_path_buf()
    } else {
        config.parent().unwrap_or(Path::new(".")).join(rel)
    };
    let cal = Calibration::load(&path)?;
    if cal.example && !hw.loadcell.allow_example_calibration {
        bail!(
            "{}: marked `example = true`, not a calibration of any unit; install the SRI sheet of \
             the load cell (serial {:?} named in the file is not yours)",
            path.display(),
            cal.serial
        );
    }
    Ok(cal)
}

/// The Linux I²C devices of `[hw]`: the knee and ankle encoders (when configured), the strain
/// amplifier and the IMUs (shank, thigh, foot, when configured).
pub struct LinuxDevices {
    /// Knee and ankle encoders.
    pub encoders: [Option<LinuxI2c>; 2],
    /// The strain amplifier.
    pub amplifier: LinuxI2c,
    /// Shank, thigh, foot IMUs.
    pub imus: [Option<ImuPort<LinuxI2c>>; 3],
}

/// Opens every I²C device `[hw]` names.
pub fn open_linux(hw: &HwCfg) -> anyhow::Result<LinuxDevices> {
    let open_enc = |j: &osl_config::hw::JointHwCfg, name: &str| -> anyhow::Result<_> {
        match &j.encoder {
            None => Ok(None),
            Some(e) => {
                let p = resolve_i2c_bus(&e.bus)
                    .with_context(|| format!("{name} encoder bus {:?}", e.bus))?;
                Ok(Some(LinuxI2c::open(&p, e.address)?))
            }
        }
    };
    let encoders = [open_enc(&hw.knee, "knee")?, open_enc(&hw.ankle, "ankle")?];
    let lp = resolve_i2c_bus(&hw.loadcell.bus)
        .with_context(|| format!("load cell bus {:?}", hw.loadcell.bus))?;
    let amplifier = LinuxI2c::open(&lp, hw.loadcell.address)?;
    let mut imus = [None, None, None];
    for (slot, (seg, imu)) in imus.iter_mut().zip(hw.imu.all()) {
        let Some(c) = imu else { continue };
        *slot = Some(match c.device() {
            ImuDevice::Bno055 { bus, address, .. } => {
                let p = resolve_i2c_bus(bus).with_context(|| format!("{seg} IMU bus {bus:?}"))?;
                ImuPort::I2c(LinuxI2c::open(&p, address)?)
            }
            ImuDevice::Mip { .. } => ImuPort::Mip(Box::new(open_mip(hw, seg, c)?)),
        });
    }
    Ok(LinuxDevices {
        encoders,
        amplifier,
        imus,
    })
}

/// The joint encoder of `[hw.<name>.encoder]` on `dev`; `None` when neither is given.
pub fn encoder<I: I2cDevice>(
    name: &'static str,
    cfg: Option<&EncoderHwCfg>,
    dev: Option<I>,
    fail_limit: u32,
) -> anyhow::Result<Option<As5048b<I>>> {
    match (dev, cfg) {
        (Some(dev), Some(e)) => Ok(Some(As5048b::new(
            dev,
            EncoderCfg {
                name,
                zero_rad: e.zero_rad as f32,
                direction: f32::from(e.direction),
                fail_limit,
            },
        ))),
        (None, None) => Ok(None),
        _ => bail!("{name}: encoder device and [hw.{name}.encoder] must come together"),
    }
}

/// Start-up check of one joint encoder: it must deliver a valid reading.
pub fn check_encoder<I: I2cDevice>(
    name: &str,
    enc: &mut As5048b<I>,
    cfg: &EncoderHwCfg,
) -> anyhow::Result<osl_sensors::as5048b::Reading> {
    enc.read(now_ns()).map_err(|err| {
        anyhow::anyhow!(
            "{name} encoder (AS5048B at {} address {:#04x}) did not answer: {err}",
            cfg.bus,
            cfg.address
        )
    })
}

/// The validity bit of joint `i` (0 knee, 1 ankle).
pub const fn joint_bit(i: usize) -> u32 {
    if i == 0 {
        valid::KNEE_ENCODER
    } else {
        valid::ANKLE_ENCODER
    }
}

/// Zeroes `frame`'s channels and writes the joint block: knee and ankle `(angle rad, velocity
/// rad/s)`.
pub fn start_frame(frame: &mut SensorFrame, joints: [(f32, f32); 2]) {
    frame.channels = [0.0; osl_msgs::N_CHANNELS];
    frame.channels[ch::KNEE_POS] = joints[0].0;
    frame.channels[ch::KNEE_VEL] = joints[0].1;
    frame.channels[ch::ANKLE_POS] = joints[1].0;
    frame.channels[ch::ANKLE_VEL] = joints[1].1;
}

/// The load cell and the IMUs.
pub struct I2cSensors<I> {
    loadcell: Loadcell<I>,
    loadcell_ok: bool,
    last_loadcell_error: Option<SensorError>,
    /// Shank, thigh, foot; `None` when not configured.
    imus: [Option<Imu<I>>; 3],
    /// Failed or rejected load-cell reads.
    pub loadcell_errors: u64,
    /// Failed or rejected IMU reads (the IMUs together; per IMU in the report).
    pub imu_errors: u64,
}

impl<I: I2cDevice> I2cSensors<I> {
    /// The load cell on `amplifier` and the IMUs on `imus` (each present exactly when
    /// `[hw.imu.<segment>]` is). Starts the load-cell zeroing: the leg must be unloaded now.
    pub fn new(
        hw: &HwCfg,
        amplifier: I,
        imus: [Option<ImuPort<I>>; 3],
        calibration: Calibration,
    ) -> anyhow::Result<Self> {
        let fail_limit = hw.i2c_fail_limit;
        let format = match hw.loadcell.format.as_str() {
            "legacy16" => Format::Legacy16,
            _ => Format::Packed12,
        };
        let mut loadcell = Loadcell::new(
            amplifier,
            LoadcellCfg {
                calibration,
                gain: hw.loadcell.gain as f32,
                format,
                axes: OSL_STANDARD_MOUNTING,
                fail_limit,
                broken_wire_samples: hw.loadcell.broken_wire_samples,
            },
        );
        // The leg must be unloaded while hwio starts: the zero is the mean of the first samples.
        loadcell.start_zeroing(hw.loadcell.zero_samples);
        let mut imu_slots = [None, None, None];
        for (i, (dev, (seg, c))) in imus.into_iter().zip(hw.imu.all()).enumerate() {
            let (base, bit, name) = IMU_SLOTS[i];
            imu_slots[i] = match (dev, c) {
                (Some(dev), Some(c)) => {
                    let dev = match (dev, c.device()) {
                        (
                            ImuPort::I2c(dev),
                            ImuDevice::Bno055 {
                                external_crystal, ..
                            },
                        ) => ImuDev::Bno(Bno055::new(
                            dev,
                            ImuCfg {
                                name,
                                mounting: c.mounting.map(|r| r.map(|v| v as f32)),
                                external_crystal,
                                fail_limit,
                                stuck_reads: bno055::STUCK_READS,
                            },
                        )),
                        (ImuPort::Mip(dev), ImuDevice::Mip { .. }) => ImuDev::Mip(dev),
                        _ => bail!("{seg} IMU: the device is not the kind [hw.imu.{seg}] names"),
                    };
                    Some(Imu {
                        segment: seg,
                        base,
                        bit,
                        dev,
                        tilt_from_orientation: c.tilt_source() == TiltSource::Orientation,
                        tilt_fallbacks: 0,
                        errors: 0,
                        last_error: None,
                    })
                }
                (None, None) => None,
                _ => bail!("{seg} IMU: device and [hw.imu.{seg}] must come together"),
            };
        }
        Ok(I2cSensors {
            loadcell,
            loadcell_ok: false,
            last_loadcell_error: None,
            imus: imu_slots,
            loadcell_errors: 0,
            imu_errors: 0,
        })
    }

    /// Start-up check: the load cell answers, every configured BNO055 is identified, configured
    /// (ACCGYRO mode) and delivers a valid reading, every MIP IMU (set up when it was opened)
    /// streams a valid sample within 100 ms. Blocks (mode switches take up to 19 ms each).
    pub fn check(&mut self, hw: &HwCfg) -> anyhow::Result<()> {
        // One read, outside the zeroing: a probe must not become part of the zero.
        let l = &hw.loadcell;
        self.loadcell.probe().map_err(|err| {
            anyhow::anyhow!(
                "load cell amplifier at {} address {:#04x} did not answer: {err}",
                l.bus,
                l.address
            )
        })?;
        for (imu, (_, c)) in self.imus.iter_mut().zip(hw.imu.all()) {
            let (Some(imu), Some(c)) = (imu, c) else {
                continue;
            };
            let what = || match c.device() {
                ImuDevice::Bno055 { bus, address, .. } => {
                    format!(
                        "{} IMU (BNO055 at {bus} address {address:#04x})",
                        imu.segment
                    )
                }
                ImuDevice::Mip { port, .. } => format!("{} IMU (MIP on {port})", imu.segment),
            };
            match &mut imu.dev {
                ImuDev::Bno(d) => {
                    let mut sleep =
                        |ms: u32| std::thread::sleep(std::time::Duration::from_millis(ms.into()));
                    d.init(&mut sleep)
                        .map_err(|err| anyhow::anyhow!("{} did not start: {err}", what()))?;
                    d.read(now_ns())
                        .map_err(|err| anyhow::anyhow!("{} did not answer: {err}", what()))?;
                }
                ImuDev::Mip(d) => {
                    // Streaming starts with Resume; the first samples follow within a few
                    // sample periods.
                    let deadline =
                        std::time::Instant::now() + std::time::Duration::from_millis(100);
                    loop {
                        match d.read(now_ns()) {
                            Ok(_) => break,
                            Err(err) if std::time::Instant::now() >= deadline => {
                                bail!("{} streams no valid sample: {err}", what())
                            }
                            Err(_) => std::thread::sleep(std::time::Duration::from_millis(5)),
                        }
                    }
                }
            }
        }
        Ok(())
    }

    /// Reads the load cell and the IMUs into `frame` (its channels must be zeroed by the caller),
    /// setting their validity bits in `bits` and the thigh tilt.
    pub fn read(&mut self, now: u64, frame: &mut SensorFrame, bits: &mut u32) {
        match self.loadcell.read(now) {
            Ok(r) => {
                self.last_loadcell_error = None;
                self.loadcell_ok = r.zeroed;
                frame.channels[ch::LOADCELL..ch::LOADCELL + 6].copy_from_slice(&r.wrench);
                frame.axial_load_n = r.wrench[2];
                if r.zeroed {
                    *bits |= valid::LOADCELL;
                }
            }
            Err(e) => {
                self.loadcell_errors += 1;
                self.last_loadcell_error = Some(e);
                self.loadcell_ok = false;
                frame.axial_load_n = 0.0;
            }
        }
        frame.thigh_tilt_rad = 0.0;
        for imu in self.imus.iter_mut().flatten() {
            match imu.dev.read(now) {
                Ok(r) => {
                    imu.last_error = None;
                    let b = imu.base;
                    frame.channels[b + ch::ACC_X..=b + ch::ACC_Z].copy_from_slice(&r.acc);
                    frame.channels[b + ch::GYRO_X..=b + ch::GYRO_Z].copy_from_slice(&r.gyro);
                    if imu.bit == valid::IMU_THIGH {
                        let up = match (imu.tilt_from_orientation, r.up) {
                            (true, Some(up)) => up,
                            (true, None) => {
                                imu.tilt_fallbacks += 1;
                                r.acc
                            }
                            (false, _) => r.acc,
                        };
                        frame.thigh_tilt_rad = bno055::sagittal_tilt_rad(up);
                    }
                    *bits |= imu.bit;
                }
                Err(e) => {
                    self.imu_errors += 1;
                    imu.errors += 1;
                    imu.last_error = Some(e);
                }
            }
        }
    }

    /// The load cell's last read failed (`hw_fault::LOADCELL`).
    pub fn loadcell_faulted(&self) -> bool {
        self.last_loadcell_error.is_some()
    }

    /// The load-cell zero (the report).
    pub fn loadcell_zero(&self) -> [f32; 6] {
        self.loadcell.zero()
    }

    /// Per-IMU counts (the report).
    pub fn imus_report(&self) -> Vec<serde_json::Value> {
        self.imus
            .iter()
            .flatten()
            .map(|m| {
                let mut v = serde_json::json!({
                    "segment": m.segment,
                    "errors": m.errors,
                    "last_error": m.last_error.map(|e| e.to_string()),
                });
                match &m.dev {
                    ImuDev::Bno(d) => {
                        v["kind"] = "bno055".into();
                        v["failed_transfers"] = d.failed_transfers().into();
                        v["clipped_samples"] = d.clipped_samples.into();
                    }
                    ImuDev::Mip(d) => {
                        let s = d.stats();
                        v["kind"] = "mip".into();
                        v["failed_reads"] = d.failed_reads().into();
                        v["samples"] = s.samples.into();
                        v["invalid_samples"] = s.invalid.into();
                        v["bad_checksums"] = s.parser.bad_checksums.into();
                        v["stale_cycles"] = s.stale_cycles.into();
                        v["orientations"] = s.orientations.into();
                        v["orientation_invalid"] = s.orientation_invalid.into();
                        v["tilt_from_accelerometer"] = m.tilt_fallbacks.into();
                    }
                }
                v
            })
            .collect()
    }
}
