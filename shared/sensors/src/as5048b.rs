//! AS5048B 14-bit magnetic angle sensor (I²C), the OSL's joint encoders.
//!
//! Datasheet facts used: 7-bit address `0x40 | A2<<1 | A1` (0x40–0x43); registers 0xFA AGC
//! (0 = strong field … 255 = weak), 0xFB diagnostics (bit 0 OCF: offset compensation finished, must
//! be 1 for a valid angle; bit 1 COF: CORDIC overflow, angle invalid; bit 2 COMP low: AGC at its
//! minimum, field too strong; bit 3 COMP high: AGC at its maximum, field too weak), 0xFC/0xFD
//! magnitude and 0xFE/0xFF angle as 8 high bits + 6 low bits. The driver reads the six registers
//! 0xFA..0xFF in one block, as the opensourceleg driver does.

use crate::i2c::I2cDevice;
use crate::{FailureRun, SensorDevice, SensorError};

/// First register of the block read (AGC).
pub const REG_AGC: u8 = 0xFA;
/// Counts per revolution.
pub const COUNTS: u16 = 16384;

/// Diagnostics bits (register 0xFB).
pub mod diag {
    /// Offset compensation finished (must be set).
    pub const OCF: u8 = 1 << 0;
    /// CORDIC overflow (angle invalid).
    pub const COF: u8 = 1 << 1;
    /// AGC at its low limit: magnetic field too strong.
    pub const COMP_LOW: u8 = 1 << 2;
    /// AGC at its high limit: magnetic field too weak.
    pub const COMP_HIGH: u8 = 1 << 3;
}

/// The six registers 0xFA..0xFF decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Raw {
    /// Automatic gain control value.
    pub agc: u8,
    /// Diagnostics bits.
    pub diag: u8,
    /// CORDIC magnitude, 14 bits.
    pub magnitude: u16,
    /// Angle, 14 bits (0 … 16383 over one turn).
    pub angle: u16,
}

/// Decodes the register block; `Err` when the chip flags its angle as invalid.
pub fn decode(b: &[u8; 6]) -> Result<Raw, SensorError> {
    let raw = Raw {
        agc: b[0],
        diag: b[1],
        magnitude: (u16::from(b[2]) << 6) | u16::from(b[3] & 0x3F),
        angle: (u16::from(b[4]) << 6) | u16::from(b[5] & 0x3F),
    };
    if raw.diag & diag::OCF == 0 {
        return Err(SensorError::Invalid(
            "AS5048B offset compensation not finished",
        ));
    }
    if raw.diag & diag::COF != 0 {
        return Err(SensorError::Invalid("AS5048B CORDIC overflow"));
    }
    Ok(raw)
}

/// Counts as a signed angle in [-π, π) (14-bit two's complement, as the SDK reports it).
pub fn counts_to_rad(counts: u16) -> f32 {
    let c = i32::from(counts & 0x3FFF);
    let signed = if c >= 8192 { c - 16384 } else { c };
    signed as f32 * core::f32::consts::TAU / f32::from(COUNTS)
}

/// Wraps an angle into [-π, π).
pub fn wrap(a: f32) -> f32 {
    use core::f32::consts::{PI, TAU};
    let w = (a + PI).rem_euclid(TAU) - PI;
    if w >= PI { w - TAU } else { w }
}

/// Mounting of one encoder.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EncoderCfg {
    /// Report name.
    pub name: &'static str,
    /// Chip reading (rad, [-π, π)) at the joint's zero.
    pub zero_rad: f32,
    /// +1 or -1: joint angle sign per chip angle.
    pub direction: f32,
    /// Consecutive failed transfers before the encoder counts as not responding.
    pub fail_limit: u32,
}

/// One joint angle sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// Joint angle, rad, in [-π, π) around the configured zero.
    pub angle_rad: f32,
    /// Joint velocity from the last two valid reads, rad/s (0 on the first).
    pub velocity_rad_s: f32,
    /// The chip's field flags (COMP low/high): the angle is valid but the magnet is off its
    /// range; counted for maintenance.
    pub field_warning: bool,
    /// The raw registers.
    pub raw: Raw,
}

/// An AS5048B on an [`I2cDevice`].
pub struct As5048b<D> {
    dev: D,
    cfg: EncoderCfg,
    fails: FailureRun,
    last: Option<(f32, u64)>,
    /// Valid reads with a COMP flag set.
    pub field_warnings: u64,
}

impl<D: I2cDevice> As5048b<D> {
    /// A driver for `dev`.
    pub fn new(dev: D, cfg: EncoderCfg) -> Self {
        As5048b {
            dev,
            cfg,
            fails: FailureRun::default(),
            last: None,
            field_warnings: 0,
        }
    }

    /// Failed transfers so far.
    pub fn failed_transfers(&self) -> u64 {
        self.fails.total
    }
}

impl<D: I2cDevice> SensorDevice for As5048b<D> {
    type Reading = Reading;

    fn name(&self) -> &'static str {
        self.cfg.name
    }

    fn read(&mut self, now_ns: u64) -> Result<Reading, SensorError> {
        let mut b = [0u8; 6];
        let r = self.dev.read_block(REG_AGC, &mut b);
        self.fails.record(r, self.cfg.fail_limit)?;
        let raw = decode(&b)?;
        let angle = self.cfg.direction * wrap(counts_to_rad(raw.angle) - self.cfg.zero_rad);
        let velocity = match self.last {
            Some((a0, t0)) if now_ns > t0 => {
                // At 100 Hz a joint moves far less than half a turn per sample, so the wrapped
                // difference is the true one even across ±π.
                wrap(angle - a0) / ((now_ns - t0) as f32 * 1e-9)
            }
            _ => 0.0,
        };
        self.last = Some((angle, now_ns));
        let field_warning = raw.diag & (diag::COMP_LOW | diag::COMP_HIGH) != 0;
        if field_warning {
            self.field_warnings += 1;
        }
        Ok(Reading {
            angle_rad: angle,
            velocity_rad_s: velocity,
            field_warning,
            raw,
        })
    }
}

/// The register block a chip at `counts` shows (for simulated encoders and tests).
pub fn registers(counts: u16, agc: u8, diag_bits: u8, magnitude: u16) -> [u8; 6] {
    [
        agc,
        diag_bits,
        (magnitude >> 6) as u8,
        (magnitude & 0x3F) as u8,
        ((counts & 0x3FFF) >> 6) as u8,
        (counts & 0x3F) as u8,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::i2c::MemI2c;
    use core::f32::consts::{FRAC_PI_2, PI};

    #[test]
    fn decode_datasheet_layout() {
        // Angle 0x3FFF = 16383 counts: 8 high bits 0xFF in 0xFE, 6 low bits 0x3F in 0xFF.
        let r = decode(&[0x80, diag::OCF, 0x0F, 0x3F, 0xFF, 0x3F]).expect("valid");
        assert_eq!(r.angle, 16383);
        assert_eq!(r.magnitude, (0x0F << 6) | 0x3F);
        assert_eq!(r.agc, 0x80);
        // The two top bits of the low registers are not part of the value.
        let r2 = decode(&[0, diag::OCF, 0, 0xC0, 0x00, 0xC1]).expect("valid");
        assert_eq!((r2.magnitude, r2.angle), (0, 1));
        assert_eq!(
            decode(&[0; 6]),
            Err(SensorError::Invalid(
                "AS5048B offset compensation not finished"
            ))
        );
        assert_eq!(
            decode(&[0, diag::OCF | diag::COF, 0, 0, 0, 0]),
            Err(SensorError::Invalid("AS5048B CORDIC overflow"))
        );
        assert_eq!(
            registers(16383, 0x80, 1, 0x3FF),
            [0x80, 1, 0x0F, 0x3F, 0xFF, 0x3F]
        );
    }

    #[test]
    fn counts_to_signed_angle() {
        assert_eq!(counts_to_rad(0), 0.0);
        assert!((counts_to_rad(4096) - FRAC_PI_2).abs() < 1e-6);
        assert!((counts_to_rad(8192) + PI).abs() < 1e-6, "half a turn is -π");
        assert!((counts_to_rad(16383) + core::f32::consts::TAU / 16384.0).abs() < 1e-6);
        assert!((wrap(3.0 * PI) + PI).abs() < 1e-5);
        assert!((wrap(-0.5) + 0.5).abs() < 1e-6);
    }

    #[test]
    fn device_angle_velocity_and_failures() {
        let regs = MemI2c::new();
        let cfg = EncoderCfg {
            name: "knee_encoder",
            zero_rad: counts_to_rad(16000),
            direction: -1.0,
            fail_limit: 3,
        };
        let mut enc = As5048b::new(regs.clone(), cfg);
        // 16000 counts is the zero; 16384 + 100 wraps around through 0.
        regs.set(REG_AGC, &registers(16000, 90, diag::OCF, 3000));
        let a = enc.read(1_000_000_000).expect("valid");
        assert!(a.angle_rad.abs() < 1e-6 && a.velocity_rad_s == 0.0);
        regs.set(
            REG_AGC,
            &registers(100, 90, diag::OCF | diag::COMP_HIGH, 3000),
        );
        let b = enc.read(1_010_000_000).expect("valid");
        let step = 484.0 * core::f32::consts::TAU / 16384.0;
        assert!((b.angle_rad + step).abs() < 1e-4, "{}", b.angle_rad);
        assert!(
            (b.velocity_rad_s + step / 0.01).abs() < 0.05,
            "{}",
            b.velocity_rad_s
        );
        assert!(b.field_warning);
        assert_eq!(enc.field_warnings, 1);
        regs.fail_next(3);
        assert_eq!(enc.read(0), Err(SensorError::Io(libc::EIO)));
        assert_eq!(enc.read(0), Err(SensorError::Io(libc::EIO)));
        assert_eq!(enc.read(0), Err(SensorError::NotResponding(3)));
        assert!(
            enc.read(1_020_000_000).is_ok(),
            "recovers when the chip answers again"
        );
        assert_eq!(enc.failed_transfers(), 3);
    }
}
