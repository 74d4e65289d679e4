//! Bosch BNO055 IMU (I²C) in its ACCGYRO operating mode: accelerometer and gyroscope only, no
//! fusion, as the opensourceleg SDK runs it.
//!
//! Datasheet facts used (Bosch BNO055 datasheet, register map section 4):
//!
//! * 7-bit address 0x28 (COM3 low) or 0x29 (COM3 high); CHIP_ID (0x00) reads 0xA0; PAGE_ID 0x07
//!   selects register page 0 or 1 (the same addresses mean different registers on each page).
//! * Page 0: OPR_MODE 0x3D (CONFIG 0x00, ACCGYRO 0x05), PWR_MODE 0x3E (normal 0x00), SYS_TRIGGER
//!   0x3F (bit 7 CLK_SEL: external crystal), UNIT_SEL 0x3B, SYS_STATUS 0x39, SYS_ERR 0x3A,
//!   ST_RESULT 0x36 (power-on self-test: bit 0 accelerometer, 1 magnetometer, 2 gyroscope, 3 MCU;
//!   1 = passed), CALIB_STAT 0x35. Data: ACC_DATA_X_LSB 0x08 … ACC_DATA_Z_MSB 0x0D, then the
//!   magnetometer 0x0E..0x13, GYR_DATA_X_LSB 0x14 … GYR_DATA_Z_MSB 0x19, little-endian `i16`.
//! * UNIT_SEL: bit 0 accelerometer (0 = m/s², 1 = mg), bit 1 gyroscope (0 = °/s, 1 = rad/s),
//!   bit 2 Euler angles (0 = degrees, 1 = radians), bit 4 temperature (0 = °C, 1 = °F), bit 7
//!   orientation convention (0 = Windows, 1 = Android; only the fusion's pitch sign). This driver
//!   writes 0x02: m/s² and rad/s, everything else at 0.
//! * Page 1: ACC_Config 0x08 (bits 1:0 range 00 = ±2 g … 11 = ±16 g; bits 4:2 bandwidth 000 =
//!   7.81 Hz, 001 = 15.63 Hz, … 111 = 1000 Hz; bits 7:5 power mode, 000 = normal), GYR_Config_0
//!   0x0A (bits 2:0 range 000 = ±2000 °/s, 001 = ±1000, 010 = ±500, 011 = ±250, 100 = ±125;
//!   bits 5:3 bandwidth 000 = 523 Hz, 001 = 230, 010 = 116, 011 = 47, 100 = 23, 101 = 12,
//!   110 = 64, 111 = 32 Hz), GYR_Config_1 0x0B (bits 2:0 power mode, 000 = normal). They are
//!   writable in CONFIG mode and honoured in the non-fusion modes only.
//! * Scales: 1 m/s² = 100 LSB; the datasheet's gyroscope table says 1 °/s = 16 LSB and
//!   1 rad/s = 900 LSB (see [`GYR_LSB_PER_RAD_S`] for why this driver does not use it).
//! * Mode switching takes 7 ms from CONFIG to any mode and 19 ms from any mode to CONFIG.
//!
//! Each cycle reads the 18 bytes 0x08..0x19 (accelerometer, magnetometer, gyroscope) in one
//! block, then the 5 bytes 0x39..0x3D (SYS_STATUS, SYS_ERR, UNIT_SEL, reserved, OPR_MODE): the
//! second transfer is what tells a chip that reset itself (back in CONFIG with its default
//! units, °/s instead of rad/s) from one that is measuring.

use core::f32::consts::PI;

use crate::i2c::I2cDevice;
use crate::{FailureRun, SensorDevice, SensorError};

/// Address with COM3 (the ADR pin) low.
pub const ADDR_LOW: u8 = 0x28;
/// Address with COM3 high.
pub const ADDR_HIGH: u8 = 0x29;
/// What CHIP_ID reads.
pub const CHIP_ID_VALUE: u8 = 0xA0;

/// Register addresses.
pub mod reg {
    /// CHIP_ID (page 0).
    pub const CHIP_ID: u8 = 0x00;
    /// PAGE_ID (both pages).
    pub const PAGE_ID: u8 = 0x07;
    /// ACC_DATA_X_LSB (page 0): first byte of the per-cycle block read.
    pub const ACC_DATA_X_LSB: u8 = 0x08;
    /// GYR_DATA_X_LSB (page 0).
    pub const GYR_DATA_X_LSB: u8 = 0x14;
    /// CALIB_STAT (page 0). Not read: it reports the fusion's calibration, which ACCGYRO mode
    /// does not run, so it says nothing about these readings.
    pub const CALIB_STAT: u8 = 0x35;
    /// ST_RESULT (page 0): power-on self-test results.
    pub const ST_RESULT: u8 = 0x36;
    /// SYS_STATUS (page 0).
    pub const SYS_STATUS: u8 = 0x39;
    /// SYS_ERR (page 0): the error code when SYS_STATUS says "system error".
    pub const SYS_ERR: u8 = 0x3A;
    /// UNIT_SEL (page 0).
    pub const UNIT_SEL: u8 = 0x3B;
    /// OPR_MODE (page 0).
    pub const OPR_MODE: u8 = 0x3D;
    /// PWR_MODE (page 0).
    pub const PWR_MODE: u8 = 0x3E;
    /// SYS_TRIGGER (page 0).
    pub const SYS_TRIGGER: u8 = 0x3F;
    /// ACC_Config (page 1; the same address is ACC_DATA_X_LSB on page 0).
    pub const ACC_CONFIG: u8 = 0x08;
    /// GYR_Config_0 (page 1).
    pub const GYR_CONFIG_0: u8 = 0x0A;
    /// GYR_Config_1 (page 1).
    pub const GYR_CONFIG_1: u8 = 0x0B;
}

/// OPR_MODE values.
pub mod mode {
    /// Configuration mode: outputs reset to zero, every register writable.
    pub const CONFIG: u8 = 0x00;
    /// Accelerometer and gyroscope, no magnetometer, no fusion.
    pub const ACCGYRO: u8 = 0x05;
}

/// PWR_MODE normal.
pub const PWR_MODE_NORMAL: u8 = 0x00;
/// SYS_TRIGGER bit 7: run from the external 32.768 kHz crystal.
pub const SYS_TRIGGER_CLK_SEL: u8 = 1 << 7;

/// ST_RESULT bits.
pub mod st {
    /// Accelerometer self-test passed.
    pub const ACC: u8 = 1 << 0;
    /// Magnetometer self-test passed (not needed in ACCGYRO mode).
    pub const MAG: u8 = 1 << 1;
    /// Gyroscope self-test passed.
    pub const GYR: u8 = 1 << 2;
    /// Microcontroller self-test passed.
    pub const MCU: u8 = 1 << 3;
    /// What ACCGYRO mode needs.
    pub const REQUIRED: u8 = ACC | GYR | MCU;
}

/// SYS_STATUS value of a system error (SYS_ERR then holds the code).
pub const SYS_STATUS_ERROR: u8 = 1;
/// SYS_STATUS value of a chip measuring in a non-fusion mode.
pub const SYS_STATUS_RUNNING_NO_FUSION: u8 = 6;

/// ACC_Config range field (bits 1:0) for ±2 g.
pub const ACC_RANGE_2G: u8 = 0b00;
/// ACC_Config bandwidth field (bits 4:2) for 15.63 Hz.
pub const ACC_BW_15_63_HZ: u8 = 0b001;
/// ACC_Config power-mode field (bits 7:5) normal.
pub const ACC_PWR_NORMAL: u8 = 0b000;
/// GYR_Config_0 range field (bits 2:0) for ±1000 °/s.
pub const GYR_RANGE_1000_DPS: u8 = 0b001;
/// GYR_Config_0 bandwidth field (bits 5:3) for 23 Hz.
pub const GYR_BW_23_HZ: u8 = 0b100;
/// GYR_Config_1 power-mode field (bits 2:0) normal.
pub const GYR_PWR_NORMAL: u8 = 0b000;

/// ACC_Config from its fields.
pub const fn acc_config(range: u8, bandwidth: u8, power: u8) -> u8 {
    ((power & 0b111) << 5) | ((bandwidth & 0b111) << 2) | (range & 0b11)
}

/// GYR_Config_0 from its fields.
pub const fn gyr_config_0(range: u8, bandwidth: u8) -> u8 {
    ((bandwidth & 0b111) << 3) | (range & 0b111)
}

/// ACC_Config as the SDK sets it: ±2 g, 15.63 Hz, normal power.
pub const ACC_CONFIG_VALUE: u8 = acc_config(ACC_RANGE_2G, ACC_BW_15_63_HZ, ACC_PWR_NORMAL);
/// GYR_Config_0 as the SDK sets it: ±1000 °/s, 23 Hz.
pub const GYR_CONFIG_0_VALUE: u8 = gyr_config_0(GYR_RANGE_1000_DPS, GYR_BW_23_HZ);
/// GYR_Config_1: normal power.
pub const GYR_CONFIG_1_VALUE: u8 = GYR_PWR_NORMAL;
/// UNIT_SEL: m/s² (bit 0 = 0) and rad/s (bit 1 = 1).
pub const UNIT_SEL_VALUE: u8 = 1 << 1;

/// Bytes of the per-cycle data read (0x08..=0x19).
pub const DATA_LEN: usize = 18;
/// Bytes of the per-cycle status read (0x39..=0x3D).
pub const STATUS_LEN: usize = 5;

/// Accelerometer scale: 1 m/s² = 100 LSB.
pub const ACC_LSB_PER_M_S2: f32 = 100.0;
/// The configured accelerometer range, m/s² (2 g).
pub const ACC_RANGE_M_S2: f32 = 2.0 * 9.806_65;
/// The configured gyroscope range, °/s.
pub const GYR_RANGE_DPS: f32 = 1000.0;
/// The datasheet's gyroscope scale in rad/s mode (table "gyroscope unit settings"). Not used:
/// see [`GYR_LSB_PER_RAD_S`].
pub const DATASHEET_GYR_LSB_PER_RAD_S: f32 = 900.0;
/// The datasheet's gyroscope scale in °/s mode. Not used: see [`GYR_LSB_PER_RAD_S`].
pub const DATASHEET_GYR_LSB_PER_DPS: f32 = 16.0;
/// Gyroscope scale used: the full `i16` span is the configured range, 32768 LSB = 1000 °/s, so
/// 1 rad/s = 1877.5 LSB.
///
/// Why not the datasheet's 900 LSB per rad/s: that figure (and 16 LSB per °/s) is what the chip
/// delivers in the fusion modes, where it fixes the range itself. In the non-fusion modes the
/// gyroscope's range setting scales the output, a known datasheet error (Bosch community forum,
/// "BNO055 wrong sensitivity resolution in datasheet"); the mainline Linux IIO driver
/// (`drivers/iio/imu/bno055`) computes rad/s = raw × range / 2¹⁵ in its non-fusion mode for that
/// reason. At ±1000 °/s the datasheet figure would report rates about 2.09× too high. Neither
/// scale has been checked on this project's chips yet: compare against the actuator's joint
/// velocity on the bench before trusting the gyroscope (README, hardware section).
pub const GYR_LSB_PER_RAD_S: f32 = 32768.0 / (GYR_RANGE_DPS * PI / 180.0);

/// Identical data blocks in a row that make the chip "stuck". A resting chip still changes:
/// the gyroscope's noise at 23 Hz bandwidth is about one LSB rms on each axis, and even if the
/// output registers refreshed only at the accelerometer's 31.25 Hz data rate, 20 reads (200 ms at
/// 100 Hz) span at least six refreshes. A frozen chip or bus is flagged within 0.2 s, before a
/// stance or swing phase is over.
pub const STUCK_READS: u32 = 20;

/// A 3×3 mounting matrix: `segment = M · chip` (rows are segment axes x, y, z in chip axes).
pub type Mounting = [[f32; 3]; 3];

/// The chip's axes already are the segment's.
pub const IDENTITY: Mounting = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// `m · v`.
pub fn rotate(m: &Mounting, v: [f32; 3]) -> [f32; 3] {
    [
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    ]
}

/// The two vectors of the data block, in chip axes, as the chip's `i16` counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Raw {
    /// Accelerometer x, y, z.
    pub acc: [i16; 3],
    /// Gyroscope x, y, z.
    pub gyr: [i16; 3],
}

/// Decodes the 18 bytes read at 0x08; a value at an `i16` rail (32767 or −32768) is
/// [`SensorError::Saturated`] with the channel index (0..3 accelerometer x, y, z, 3..6 gyroscope
/// x, y, z, chip axes): an accelerometer never gets there in range (±2 g is ±1961 LSB), so a rail
/// there is a corrupted transfer; a gyroscope there is at the end of its range.
pub fn decode(b: &[u8; DATA_LEN]) -> Result<Raw, SensorError> {
    let word = |i: usize| i16::from_le_bytes([b[i], b[i + 1]]);
    let raw = Raw {
        acc: [word(0), word(2), word(4)],
        // 0x14 - 0x08 = 12: the magnetometer's six bytes sit in between (off in ACCGYRO mode).
        gyr: [word(12), word(14), word(16)],
    };
    for (i, v) in raw.acc.iter().chain(raw.gyr.iter()).enumerate() {
        if *v == i16::MAX || *v == i16::MIN {
            return Err(SensorError::Saturated(i as u8));
        }
    }
    Ok(raw)
}

/// Accelerometer counts to m/s².
pub fn acc_m_s2(raw: i16) -> f32 {
    f32::from(raw) / ACC_LSB_PER_M_S2
}

/// Gyroscope counts to rad/s (at the configured range).
pub fn gyr_rad_s(raw: i16) -> f32 {
    f32::from(raw) / GYR_LSB_PER_RAD_S
}

/// The data block a chip with these counts shows (for simulated chips and tests); the
/// magnetometer bytes are zero.
pub fn registers(acc: [i16; 3], gyr: [i16; 3]) -> [u8; DATA_LEN] {
    let mut b = [0u8; DATA_LEN];
    for i in 0..3 {
        b[2 * i..2 * i + 2].copy_from_slice(&acc[i].to_le_bytes());
        b[12 + 2 * i..12 + 2 * i + 2].copy_from_slice(&gyr[i].to_le_bytes());
    }
    b
}

/// The status block (0x39..=0x3D) of a chip this driver has configured and that is measuring.
pub const RUNNING_STATUS: [u8; STATUS_LEN] = [
    SYS_STATUS_RUNNING_NO_FUSION,
    0,
    UNIT_SEL_VALUE,
    0,
    mode::ACCGYRO,
];

/// What a SYS_ERR code means (datasheet SYS_ERR table).
pub fn sys_err_text(code: u8) -> &'static str {
    match code {
        0 => "BNO055 system error (SYS_ERR 0: no code)",
        1 => "BNO055 system error: peripheral initialization",
        2 => "BNO055 system error: system initialization",
        3 => "BNO055 system error: self-test failed",
        4 => "BNO055 system error: register map value out of range",
        5 => "BNO055 system error: register map address out of range",
        6 => "BNO055 system error: register map write error",
        7 => "BNO055 system error: low power mode not available for this mode",
        8 => "BNO055 system error: accelerometer power mode not available",
        9 => "BNO055 system error: fusion configuration error",
        10 => "BNO055 system error: sensor configuration error",
        _ => "BNO055 system error (unknown SYS_ERR code)",
    }
}

/// Checks the status block: `Err` unless the chip is measuring in ACCGYRO mode with this
/// driver's units. A chip that reset itself (brown-out, watchdog) comes back in CONFIG mode with
/// its default units (°/s): its numbers must not be taken as rad/s.
pub fn check_status(s: &[u8; STATUS_LEN]) -> Result<(), SensorError> {
    let (status, err, units, opr) = (s[0], s[1], s[2], s[4]);
    if status == SYS_STATUS_ERROR {
        return Err(SensorError::Invalid(sys_err_text(err)));
    }
    if opr & 0x0F != mode::ACCGYRO {
        return Err(SensorError::Invalid(
            "BNO055 not in ACCGYRO mode (chip reset?)",
        ));
    }
    if units & 0b11 != UNIT_SEL_VALUE {
        return Err(SensorError::Invalid(
            "BNO055 unit selection lost (chip reset?)",
        ));
    }
    if status != SYS_STATUS_RUNNING_NO_FUSION {
        return Err(SensorError::Invalid(
            "BNO055 not measuring (SYS_STATUS is not 'running without fusion')",
        ));
    }
    Ok(())
}

/// Sagittal tilt of a segment from vertical, from its accelerometer (segment frame, osl-msgs):
/// `atan2(acc_x, acc_z)`. At rest the accelerometer reads the reaction to gravity, `+g` up; a
/// thigh flexed by φ (knee anterior to the hip) has its `x` axis tipped up by φ, so it reads
/// `(g sin φ, ·, g cos φ)` and this returns φ.
///
/// Only right while the segment's own acceleration is small against g: in swing the thigh's
/// acceleration tips the measured vector by several degrees (more at fast walking), and there is
/// no filtering here. ACCGYRO mode gives no orientation; a fused estimate (gyroscope integration
/// corrected by this angle) would be the next step.
pub fn sagittal_tilt_rad(acc: [f32; 3]) -> f32 {
    acc[0].atan2(acc[2])
}

/// Settings of one IMU.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuCfg {
    /// Report name (`"thigh_imu"`).
    pub name: &'static str,
    /// Chip axes → segment axes; must be a rotation (orthonormal, determinant +1), which the
    /// config checks: under a reflection the gyroscope (a pseudo-vector) would need the opposite
    /// sign from the accelerometer.
    pub mounting: Mounting,
    /// The board has the 32.768 kHz crystal (the SDK uses it).
    pub external_crystal: bool,
    /// Consecutive failed transfers before the IMU counts as not responding.
    pub fail_limit: u32,
    /// Identical data blocks in a row that make it stuck ([`STUCK_READS`]).
    pub stuck_reads: u32,
}

/// One IMU sample in the segment frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// Specific force, m/s².
    pub acc_m_s2: [f32; 3],
    /// Angular velocity, rad/s.
    pub gyro_rad_s: [f32; 3],
    /// An accelerometer axis is at its ±2 g range: the value is valid but clipped (heel strike
    /// does this); counted for maintenance.
    pub clipped: bool,
    /// The raw counts, chip axes.
    pub raw: Raw,
}

/// Why [`Bno055::init`] failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum InitError {
    /// A register transfer failed.
    #[error("{step} (register {reg:#04x}) failed: OS error {errno}")]
    Io {
        /// What the transfer was for.
        step: &'static str,
        /// The register.
        reg: u8,
        /// `errno`.
        errno: i32,
    },
    /// Something else answers at this address.
    #[error("CHIP_ID reads {0:#04x}, a BNO055 reads 0xa0")]
    ChipId(u8),
    /// The power-on self-test failed for a sensor ACCGYRO mode needs.
    #[error(
        "power-on self-test failed: ST_RESULT = {0:#04x} (needs accelerometer, gyroscope and MCU bits 0x0d)"
    )]
    SelfTest(u8),
    /// After configuration the chip is not measuring as configured.
    #[error("not measuring after configuration: {0}")]
    NotRunning(SensorError),
}

/// A BNO055 on an [`I2cDevice`].
pub struct Bno055<D> {
    dev: D,
    cfg: ImuCfg,
    fails: FailureRun,
    last_block: Option<[u8; DATA_LEN]>,
    same_reads: u32,
    /// Valid reads with an accelerometer axis at its range.
    pub clipped_samples: u64,
}

impl<D: I2cDevice> Bno055<D> {
    /// A driver for `dev` (call [`Bno055::init`] before reading).
    pub fn new(dev: D, cfg: ImuCfg) -> Self {
        Bno055 {
            dev,
            cfg,
            fails: FailureRun::default(),
            last_block: None,
            same_reads: 0,
            clipped_samples: 0,
        }
    }

    /// Failed transfers so far.
    pub fn failed_transfers(&self) -> u64 {
        self.fails.total
    }

    fn write(&mut self, step: &'static str, reg: u8, value: u8) -> Result<(), InitError> {
        self.dev
            .write_byte(reg, value)
            .map_err(|errno| InitError::Io { step, reg, errno })
    }

    fn read_reg(&mut self, step: &'static str, reg: u8) -> Result<u8, InitError> {
        let mut b = [0u8; 1];
        self.dev
            .read_block(reg, &mut b)
            .map_err(|errno| InitError::Io { step, reg, errno })?;
        Ok(b[0])
    }

    /// Identifies and configures the chip: page 0, CHIP_ID, self-test result, CONFIG mode, normal
    /// power, clock source, page 1 ranges and bandwidths, page 0, units, ACCGYRO; then checks it
    /// is measuring. `delay_ms` waits the datasheet's mode-switching times (start-up only, never
    /// in the cycle).
    pub fn init(&mut self, delay_ms: &mut dyn FnMut(u32)) -> Result<(), InitError> {
        // A previous process may have left page 1 selected, where 0x00 is not CHIP_ID.
        self.write("select page 0", reg::PAGE_ID, 0)?;
        let id = self.read_reg("read CHIP_ID", reg::CHIP_ID)?;
        if id != CHIP_ID_VALUE {
            return Err(InitError::ChipId(id));
        }
        let st_result = self.read_reg("read ST_RESULT", reg::ST_RESULT)?;
        if st_result & st::REQUIRED != st::REQUIRED {
            return Err(InitError::SelfTest(st_result));
        }
        self.write("enter CONFIG mode", reg::OPR_MODE, mode::CONFIG)?;
        // Any mode → CONFIG takes 19 ms; writes before that may be ignored.
        delay_ms(20);
        self.write("set normal power", reg::PWR_MODE, PWR_MODE_NORMAL)?;
        let clk = if self.cfg.external_crystal {
            SYS_TRIGGER_CLK_SEL
        } else {
            0
        };
        self.write("select clock source", reg::SYS_TRIGGER, clk)?;
        // The clock switch has no documented settling time; give it one cycle's worth.
        delay_ms(10);
        self.write("select page 1", reg::PAGE_ID, 1)?;
        self.write("set accelerometer range", reg::ACC_CONFIG, ACC_CONFIG_VALUE)?;
        self.write("set gyroscope range", reg::GYR_CONFIG_0, GYR_CONFIG_0_VALUE)?;
        self.write("set gyroscope power", reg::GYR_CONFIG_1, GYR_CONFIG_1_VALUE)?;
        self.write("select page 0", reg::PAGE_ID, 0)?;
        self.write("set units", reg::UNIT_SEL, UNIT_SEL_VALUE)?;
        self.write("enter ACCGYRO mode", reg::OPR_MODE, mode::ACCGYRO)?;
        // CONFIG → any mode takes 7 ms.
        delay_ms(8);
        let mut s = [0u8; STATUS_LEN];
        self.dev
            .read_block(reg::SYS_STATUS, &mut s)
            .map_err(|errno| InitError::Io {
                step: "read SYS_STATUS",
                reg: reg::SYS_STATUS,
                errno,
            })?;
        check_status(&s).map_err(InitError::NotRunning)
    }
}

impl<D: I2cDevice> SensorDevice for Bno055<D> {
    type Reading = Reading;

    fn name(&self) -> &'static str {
        self.cfg.name
    }

    fn read(&mut self, _now_ns: u64) -> Result<Reading, SensorError> {
        let mut d = [0u8; DATA_LEN];
        let mut s = [0u8; STATUS_LEN];
        let r = self
            .dev
            .read_block(reg::ACC_DATA_X_LSB, &mut d)
            .and_then(|()| self.dev.read_block(reg::SYS_STATUS, &mut s));
        self.fails.record(r, self.cfg.fail_limit)?;
        // Tracked on every block that arrived, whatever else is wrong with it: a chip frozen in
        // an error state must still count as stuck once the error clears.
        if self.last_block == Some(d) {
            self.same_reads = self.same_reads.saturating_add(1);
        } else {
            self.last_block = Some(d);
            self.same_reads = 0;
        }
        check_status(&s)?;
        let raw = decode(&d)?;
        if self.same_reads + 1 >= self.cfg.stuck_reads {
            return Err(SensorError::Invalid(
                "BNO055 data stuck (identical register block)",
            ));
        }
        let m = &self.cfg.mounting;
        let acc = rotate(m, raw.acc.map(acc_m_s2));
        let gyro = rotate(m, raw.gyr.map(gyr_rad_s));
        // 1961 LSB is 2 g; the chip's last count lands just below it.
        let clip = (0.99 * ACC_RANGE_M_S2 * ACC_LSB_PER_M_S2) as i32;
        let clipped = raw.acc.iter().any(|v| i32::from(*v).abs() >= clip);
        if clipped {
            self.clipped_samples += 1;
        }
        Ok(Reading {
            acc_m_s2: acc,
            gyro_rad_s: gyro,
            clipped,
            raw,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::i2c::MemI2c;

    /// A BNO055 register map with its two pages (selected by PAGE_ID, as the chip does; the
    /// crate's `MemI2c` is one flat file) and a log of every transfer.
    struct PagedChip {
        pages: [[u8; 256]; 2],
        log: Vec<(char, u8, u8)>,
        fail_reg: Option<u8>,
    }

    impl PagedChip {
        fn new() -> Self {
            let mut c = PagedChip {
                pages: [[0; 256]; 2],
                log: vec![],
                fail_reg: None,
            };
            c.pages[0][usize::from(reg::CHIP_ID)] = CHIP_ID_VALUE;
            c.pages[0][usize::from(reg::ST_RESULT)] = 0x0F;
            // What the chip itself reports once in ACCGYRO mode.
            c.pages[0][usize::from(reg::SYS_STATUS)] = SYS_STATUS_RUNNING_NO_FUSION;
            c
        }
        fn page(&self) -> usize {
            usize::from(self.pages[0][usize::from(reg::PAGE_ID)] & 1)
        }
    }

    impl I2cDevice for &mut PagedChip {
        fn read_block(&mut self, r: u8, buf: &mut [u8]) -> Result<(), i32> {
            self.log.push(('r', r, buf.len() as u8));
            let p = self.page();
            for (i, b) in buf.iter_mut().enumerate() {
                *b = self.pages[p][(usize::from(r) + i) & 0xFF];
            }
            Ok(())
        }
        fn write_byte(&mut self, r: u8, v: u8) -> Result<(), i32> {
            self.log.push(('w', r, v));
            if self.fail_reg == Some(r) {
                return Err(libc::EREMOTEIO);
            }
            if r == reg::PAGE_ID {
                // PAGE_ID exists on both pages.
                self.pages[0][usize::from(r)] = v;
                self.pages[1][usize::from(r)] = v;
            } else {
                let p = self.page();
                self.pages[p][usize::from(r)] = v;
            }
            Ok(())
        }
    }

    fn cfg(mounting: Mounting) -> ImuCfg {
        ImuCfg {
            name: "thigh_imu",
            mounting,
            external_crystal: true,
            fail_limit: 3,
            stuck_reads: STUCK_READS,
        }
    }

    #[test]
    fn register_values_from_the_datasheet_fields() {
        // ACC_Config: power 000 (bits 7:5), bandwidth 001 = 15.63 Hz (bits 4:2), range 00 = 2 g.
        assert_eq!(ACC_CONFIG_VALUE, 0b0000_0100);
        assert_eq!(ACC_CONFIG_VALUE, 0x04);
        // Reset value 0x0D decodes as the datasheet's default: 4 g, 62.5 Hz, normal.
        assert_eq!(acc_config(0b01, 0b011, 0b000), 0x0D);
        // GYR_Config_0: bandwidth 100 = 23 Hz (bits 5:3), range 001 = 1000 °/s (bits 2:0).
        assert_eq!(GYR_CONFIG_0_VALUE, 0b0010_0001);
        assert_eq!(GYR_CONFIG_0_VALUE, 0x21);
        // Reset value 0x38: 2000 °/s, 32 Hz.
        assert_eq!(gyr_config_0(0b000, 0b111), 0x38);
        assert_eq!(GYR_CONFIG_1_VALUE, 0x00);
        // UNIT_SEL: bit 0 = 0 (m/s²), bit 1 = 1 (rad/s), Euler/temperature/orientation 0.
        assert_eq!(UNIT_SEL_VALUE, 0x02);
        assert_eq!((mode::CONFIG, mode::ACCGYRO), (0x00, 0x05));
        assert_eq!(st::REQUIRED, 0x0D);
    }

    #[test]
    fn decode_known_bytes_and_signs() {
        // 0x64,0x00 = 100 LSB = 1.00 m/s²; 0x9C,0xFF = -100 = -1.00 m/s²; 0xD5,0x03 = 981.
        let mut b = [0u8; DATA_LEN];
        b[0..6].copy_from_slice(&[0x64, 0x00, 0x9C, 0xFF, 0xD5, 0x03]);
        // Gyroscope x: 0x00,0x40 = 16384 = half the range, 500 °/s; y = -1 LSB.
        b[12..18].copy_from_slice(&[0x00, 0x40, 0xFF, 0xFF, 0x10, 0x00]);
        // The magnetometer bytes in between are ignored.
        b[6..12].copy_from_slice(&[0x7F; 6]);
        let r = decode(&b).expect("valid");
        assert_eq!(r.acc, [100, -100, 981]);
        assert_eq!(r.gyr, [16384, -1, 16]);
        assert!((acc_m_s2(r.acc[0]) - 1.0).abs() < 1e-6);
        assert!((acc_m_s2(r.acc[1]) + 1.0).abs() < 1e-6);
        assert!((acc_m_s2(r.acc[2]) - 9.81).abs() < 1e-5);
        let half_range = 500.0f32.to_radians();
        assert!((gyr_rad_s(r.gyr[0]) - half_range).abs() < 1e-5);
        assert!((gyr_rad_s(r.gyr[1]) + 1000.0f32.to_radians() / 32768.0).abs() < 1e-9);
        assert_eq!(registers([100, -100, 981], [16384, -1, 16])[..6], b[..6]);
        assert_eq!(registers([100, -100, 981], [16384, -1, 16])[12..], b[12..]);
    }

    #[test]
    fn gyroscope_scale_versus_the_datasheet_table() {
        // 1 rad/s = 32768 / (1000 °/s in rad/s) = 1877.5 LSB at the configured range.
        assert!((GYR_LSB_PER_RAD_S - 1877.47).abs() < 0.01);
        // The datasheet's two figures are the fusion modes' fixed ±2000 °/s range: 16 LSB per °/s
        // and 900 per rad/s both sit within 5 % of 32768 / 2000 °/s, and within 2 % of each other
        // (16 · 180/π = 916.7). At ±1000 °/s the chip's counts are twice as fine.
        let per_dps_2000 = 32768.0 / 2000.0;
        assert!((DATASHEET_GYR_LSB_PER_DPS / per_dps_2000 - 1.0).abs() < 0.05);
        let per_rps_2000: f32 = per_dps_2000 * 180.0 / PI;
        assert!((DATASHEET_GYR_LSB_PER_RAD_S / per_rps_2000 - 1.0).abs() < 0.05);
        assert!((GYR_LSB_PER_RAD_S / per_rps_2000 - 2.0).abs() < 1e-4);
        // 0x10,0x00 (16 LSB): 1 °/s by the datasheet table, 0.49 °/s at this range.
        assert!((gyr_rad_s(16) - 16.0 / GYR_LSB_PER_RAD_S).abs() < 1e-9);
        assert!((gyr_rad_s(16).to_degrees() - 0.488).abs() < 1e-3);
    }

    #[test]
    fn rails_are_saturation_on_the_right_channel() {
        for (ch, bytes) in [(0u8, [0xFF, 0x7F]), (2, [0x00, 0x80]), (4, [0x00, 0x80])] {
            let mut b = [0u8; DATA_LEN];
            let off = if ch < 3 {
                2 * usize::from(ch)
            } else {
                12 + 2 * usize::from(ch - 3)
            };
            b[off..off + 2].copy_from_slice(&bytes);
            assert_eq!(decode(&b), Err(SensorError::Saturated(ch)), "channel {ch}");
        }
        // One below the rail is a value.
        let b = registers([0; 3], [32766, -32767, 0]);
        assert!(decode(&b).is_ok());
    }

    #[test]
    fn status_block() {
        assert_eq!(check_status(&RUNNING_STATUS), Ok(()));
        let mut s = RUNNING_STATUS;
        s[0] = SYS_STATUS_ERROR;
        s[1] = 3;
        assert_eq!(
            check_status(&s),
            Err(SensorError::Invalid(
                "BNO055 system error: self-test failed"
            ))
        );
        // After a reset: CONFIG mode, default UNIT_SEL 0x80 (°/s), idle.
        let reset = [0, 0, 0x80, 0, mode::CONFIG];
        assert_eq!(
            check_status(&reset),
            Err(SensorError::Invalid(
                "BNO055 not in ACCGYRO mode (chip reset?)"
            ))
        );
        let mut units = RUNNING_STATUS;
        units[2] = 0x80;
        assert!(matches!(check_status(&units), Err(SensorError::Invalid(m)) if m.contains("unit")));
        let mut idle = RUNNING_STATUS;
        idle[0] = 0;
        assert!(matches!(check_status(&idle), Err(SensorError::Invalid(_))));
    }

    #[test]
    fn init_sequence_lands_on_the_right_pages_in_order() {
        let mut chip = PagedChip::new();
        let mut delays = vec![];
        Bno055::new(&mut chip, cfg(IDENTITY))
            .init(&mut |ms| delays.push(ms))
            .expect("init");
        let w = |r: u8, v: u8| ('w', r, v);
        assert_eq!(
            chip.log,
            [
                w(reg::PAGE_ID, 0),
                ('r', reg::CHIP_ID, 1),
                ('r', reg::ST_RESULT, 1),
                w(reg::OPR_MODE, mode::CONFIG),
                w(reg::PWR_MODE, PWR_MODE_NORMAL),
                w(reg::SYS_TRIGGER, 0x80),
                w(reg::PAGE_ID, 1),
                w(reg::ACC_CONFIG, 0x04),
                w(reg::GYR_CONFIG_0, 0x21),
                w(reg::GYR_CONFIG_1, 0x00),
                w(reg::PAGE_ID, 0),
                w(reg::UNIT_SEL, 0x02),
                w(reg::OPR_MODE, mode::ACCGYRO),
                ('r', reg::SYS_STATUS, STATUS_LEN as u8),
            ]
        );
        // The ranges went to page 1; page 0's data registers were not written.
        assert_eq!(chip.pages[1][0x08], 0x04);
        assert_eq!(chip.pages[1][0x0A], 0x21);
        assert_eq!(chip.pages[0][0x08], 0);
        assert_eq!(chip.pages[0][usize::from(reg::UNIT_SEL)], 0x02);
        assert_eq!(chip.page(), 0, "left on page 0 for the data reads");
        // The 19 ms (→ CONFIG) and 7 ms (→ ACCGYRO) switching times are waited, each after its
        // mode write.
        assert_eq!(delays, [20, 10, 8]);
    }

    #[test]
    fn init_errors_name_what_failed() {
        let mut chip = PagedChip::new();
        chip.pages[0][0] = 0x55;
        let e = Bno055::new(&mut chip, cfg(IDENTITY))
            .init(&mut |_| {})
            .expect_err("wrong chip");
        assert_eq!(e, InitError::ChipId(0x55));
        assert!(e.to_string().contains("0x55"), "{e}");
        assert_eq!(
            chip.log.len(),
            2,
            "nothing written to a chip that is not a BNO055"
        );

        let mut chip = PagedChip::new();
        chip.fail_reg = Some(reg::UNIT_SEL);
        let e = Bno055::new(&mut chip, cfg(IDENTITY))
            .init(&mut |_| {})
            .expect_err("write fails");
        assert_eq!(
            e,
            InitError::Io {
                step: "set units",
                reg: reg::UNIT_SEL,
                errno: libc::EREMOTEIO
            }
        );
        assert!(e.to_string().contains("set units (register 0x3b)"), "{e}");

        let mut chip = PagedChip::new();
        chip.pages[0][usize::from(reg::ST_RESULT)] = 0x0B; // gyroscope failed
        let e = Bno055::new(&mut chip, cfg(IDENTITY))
            .init(&mut |_| {})
            .expect_err("self-test");
        assert_eq!(e, InitError::SelfTest(0x0B));

        let mut chip = PagedChip::new();
        chip.pages[0][usize::from(reg::SYS_STATUS)] = SYS_STATUS_ERROR;
        chip.pages[0][usize::from(reg::SYS_ERR)] = 10;
        let e = Bno055::new(&mut chip, cfg(IDENTITY))
            .init(&mut |_| {})
            .expect_err("system error");
        assert!(e.to_string().contains("sensor configuration error"), "{e}");

        let mut chip = PagedChip::new();
        chip.pages[0][usize::from(reg::SYS_TRIGGER)] = 0xFF;
        let mut c = cfg(IDENTITY);
        c.external_crystal = false;
        Bno055::new(&mut chip, c).init(&mut |_| {}).expect("init");
        assert_eq!(chip.pages[0][usize::from(reg::SYS_TRIGGER)], 0);
    }

    /// A chip after `init` with data `acc`, `gyr` (chip axes).
    fn running(acc: [i16; 3], gyr: [i16; 3]) -> MemI2c {
        let m = MemI2c::new();
        m.set(reg::SYS_STATUS, &RUNNING_STATUS);
        m.set(reg::ACC_DATA_X_LSB, &registers(acc, gyr));
        m
    }

    #[test]
    fn mounting_rotates_both_vectors() {
        // Chip mounted with its x along the segment's z (up), its z pointing posterior (-x) and
        // y unchanged: a rotation by +90° about y. segment = M · chip.
        let m: Mounting = [[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]];
        let chip = running([981, 50, -20], [0, -900, 1877]);
        let mut imu = Bno055::new(chip, cfg(m));
        let r = imu.read(0).expect("valid");
        // Gravity on the chip's x is the segment's +z; the chip's z (-0.2) is the segment's -x.
        let want_acc = [0.2, 0.5, 9.81];
        for (a, w) in r.acc_m_s2.iter().zip(want_acc) {
            assert!((a - w).abs() < 1e-5, "{:?}", r.acc_m_s2);
        }
        let g = [-1877.0 / GYR_LSB_PER_RAD_S, -900.0 / GYR_LSB_PER_RAD_S, 0.0];
        for (a, w) in r.gyro_rad_s.iter().zip(g) {
            assert!((a - w).abs() < 1e-6, "{:?}", r.gyro_rad_s);
        }
        assert_eq!(r.raw.acc, [981, 50, -20], "raw stays in chip axes");
        assert!(!r.clipped);
        // Rotation keeps the norm.
        let n = |v: [f32; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let v = [0.3, -4.0, 7.0];
        assert!((n(rotate(&m, v)) - n(v)).abs() < 1e-5);
        assert_eq!(rotate(&IDENTITY, v), v);
    }

    #[test]
    fn stuck_block_is_invalid_until_it_changes() {
        let chip = running([0, 0, 981], [3, -2, 1]);
        let mut imu = Bno055::new(chip.clone(), cfg(IDENTITY));
        for i in 0..STUCK_READS - 1 {
            assert!(imu.read(0).is_ok(), "read {i}");
        }
        assert_eq!(
            imu.read(0),
            Err(SensorError::Invalid(
                "BNO055 data stuck (identical register block)"
            ))
        );
        assert!(imu.read(0).is_err(), "stays stuck");
        // One LSB of noise on one axis: measuring again.
        chip.set(reg::ACC_DATA_X_LSB, &registers([0, 0, 981], [3, -2, 2]));
        assert!(imu.read(0).is_ok());
        // Alternating blocks are not stuck.
        for i in 0..3 * STUCK_READS {
            let g = if i % 2 == 0 { 1 } else { 2 };
            chip.set(reg::ACC_DATA_X_LSB, &registers([0, 0, 981], [3, -2, g]));
            assert!(imu.read(0).is_ok(), "read {i}");
        }
    }

    #[test]
    fn read_failures_rails_status_and_clipping() {
        let chip = running([0, 1961, 981], [0, 0, 0]);
        let mut imu = Bno055::new(chip.clone(), cfg(IDENTITY));
        let r = imu.read(0).expect("valid");
        assert!(r.clipped, "1961 LSB is the 2 g range");
        assert_eq!(imu.clipped_samples, 1);
        chip.set(
            reg::ACC_DATA_X_LSB,
            &registers([0, 0, 981], [0, i16::MIN, 0]),
        );
        assert_eq!(imu.read(0), Err(SensorError::Saturated(4)));
        chip.set(reg::ACC_DATA_X_LSB, &registers([0, 0, 981], [0, 5, 0]));
        chip.set(reg::OPR_MODE, &[mode::CONFIG]);
        assert!(matches!(imu.read(0), Err(SensorError::Invalid(m)) if m.contains("ACCGYRO")));
        chip.set(reg::OPR_MODE, &[mode::ACCGYRO]);
        assert!(imu.read(0).is_ok());
        chip.fail_next(3);
        assert_eq!(imu.read(0), Err(SensorError::Io(libc::EIO)));
        assert_eq!(imu.read(0), Err(SensorError::Io(libc::EIO)));
        assert_eq!(imu.read(0), Err(SensorError::NotResponding(3)));
        assert!(imu.read(0).is_ok(), "recovers when the chip answers again");
        assert_eq!(imu.failed_transfers(), 3);
    }

    #[test]
    fn thigh_tilt_from_gravity() {
        // Thigh flexed by 30° at rest: (g sin 30°, 0, g cos 30°) in its frame.
        let phi = 30f32.to_radians();
        let g = 9.81;
        assert!((sagittal_tilt_rad([g * phi.sin(), 0.0, g * phi.cos()]) - phi).abs() < 1e-6);
        assert!((sagittal_tilt_rad([-g * phi.sin(), 0.3, g * phi.cos()]) + phi).abs() < 1e-6);
        assert_eq!(sagittal_tilt_rad([0.0, 0.0, g]), 0.0);
    }
}
