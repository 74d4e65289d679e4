//! The SRI 6-axis load cell through the Dephy strain amplifier: per-unit 6×6 calibration,
//! true-mean zeroing, saturation and broken-wire detection, and the mapping from the cell's axes to
//! the leg's (osl-msgs conventions).
//!
//! * Calibration: `[Fx Fy Fz Mx My Mz]ᵀ = C · mV/V` with `C` from the unit's SRI calibration
//!   sheet (N and Nm per mV/V), loaded from a TOML file named in rt-config.
//! * Zeroing: the mean of `n` valid samples taken while the leg is unloaded (the SDK's zeroing is
//!   effectively a 2-sample average).
//! * A channel at a converter rail (0 or 4095) makes that sample invalid (saturated); the same
//!   channel at a rail for `broken_wire_samples` consecutive samples is a broken wire, latched
//!   until the driver is rebuilt (the SDK raises after 5).

use std::path::{Path, PathBuf};

use crate::i2c::I2cDevice;
use crate::strain_amp::{self, FULL_SCALE, Format, MID};
use crate::{FailureRun, SensorDevice, SensorError};

/// A calibration file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// Unreadable file.
    #[error("{file}: cannot read: {source}")]
    Read {
        /// The file.
        file: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// Syntax, missing key, or a value that cannot be a calibration.
    #[error("{file}: {msg}")]
    Invalid {
        /// The file.
        file: PathBuf,
        /// What is wrong.
        msg: String,
    },
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CalFile {
    model: String,
    serial: String,
    /// Set in files that only illustrate the format; hardware refuses them.
    #[serde(default)]
    example: bool,
    matrix: [[f64; 6]; 6],
}

/// A unit's calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Cell model (e.g. `M3564F`).
    pub model: String,
    /// Serial number of the unit the sheet belongs to.
    pub serial: String,
    /// The file only illustrates the format (not a real unit's sheet).
    pub example: bool,
    /// Rows Fx, Fy, Fz (N per mV/V), Mx, My, Mz (Nm per mV/V), in the cell's own axes.
    pub matrix: [[f32; 6]; 6],
}

impl Calibration {
    /// Loads and checks a calibration file.
    pub fn load(path: &Path) -> Result<Self, CalibrationError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationError::Read {
            file: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses `text` (`file` names it in errors).
    pub fn parse(text: &str, file: &Path) -> Result<Self, CalibrationError> {
        let invalid = |msg: String| CalibrationError::Invalid {
            file: file.to_path_buf(),
            msg,
        };
        let c: CalFile = toml::from_str(text).map_err(|e| invalid(e.message().to_string()))?;
        let mut m = [[0f32; 6]; 6];
        for (i, row) in c.matrix.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                if !v.is_finite() || v.abs() > 1e6 {
                    return Err(invalid(format!(
                        "key `matrix[{i}][{j}]` = {v} is not a calibration coefficient \
                         (finite, |x| <= 1e6)"
                    )));
                }
                m[i][j] = *v as f32;
            }
            if row.iter().all(|v| *v == 0.0) {
                return Err(invalid(format!("key `matrix[{i}]`: row is all zero")));
            }
        }
        Ok(Calibration {
            model: c.model,
            serial: c.serial,
            example: c.example,
            matrix: m,
        })
    }
}

/// One of the leg's six axes as a signed axis of the cell: `leg[i] = sign · cell[index]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisMap {
    /// Cell axis index (0..6: Fx Fy Fz Mx My Mz).
    pub index: u8,
    /// +1 or -1.
    pub sign: f32,
}

/// From the SRI cell's axes in the standard OSL mounting (+Fx to the user's right, +Fy posterior,
/// +Fz downward, quiet standing reads negative Fz) to osl-msgs' shank frame (x anterior, y left,
/// z up, Fz > 0 compression): x = −Fy, y = −Fx, z = −Fz, and the same for the moments (a proper
/// rotation, so moments map like forces).
pub const OSL_STANDARD_MOUNTING: [AxisMap; 6] = [
    AxisMap {
        index: 1,
        sign: -1.0,
    },
    AxisMap {
        index: 0,
        sign: -1.0,
    },
    AxisMap {
        index: 2,
        sign: -1.0,
    },
    AxisMap {
        index: 4,
        sign: -1.0,
    },
    AxisMap {
        index: 3,
        sign: -1.0,
    },
    AxisMap {
        index: 5,
        sign: -1.0,
    },
];

/// Settings of one load cell.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadcellCfg {
    /// The unit's calibration.
    pub calibration: Calibration,
    /// Amplifier gain (SDK default 125).
    pub gain: f32,
    /// Amplifier firmware layout.
    pub format: Format,
    /// Cell axes → leg axes.
    pub axes: [AxisMap; 6],
    /// Consecutive failed transfers before the amplifier counts as not responding.
    pub fail_limit: u32,
    /// Consecutive samples at a rail that make a broken wire.
    pub broken_wire_samples: u32,
}

impl LoadcellCfg {
    /// Calibrated wrench in the leg's frame for the amplifier's `counts`, before zero subtraction.
    pub fn wrench_of(&self, counts: &[u16; 6]) -> [f32; 6] {
        let mut mvv = [0f32; 6];
        for (m, c) in mvv.iter_mut().zip(counts) {
            *m = strain_amp::counts_to_mv_per_v(*c, self.gain);
        }
        let mut cell = [0f32; 6];
        for (i, row) in self.calibration.matrix.iter().enumerate() {
            cell[i] = row.iter().zip(&mvv).map(|(a, b)| a * b).sum();
        }
        let mut leg = [0f32; 6];
        for (l, a) in leg.iter_mut().zip(&self.axes) {
            *l = a.sign * cell[usize::from(a.index)];
        }
        leg
    }

    /// The amplifier counts that read as the leg-frame `wrench` (the inverse of
    /// [`LoadcellCfg::wrench_of`], for a simulated amplifier): rounded to the nearest count and,
    /// past the amplifier's range, at its rails (0, [`FULL_SCALE`]) as a real one saturates.
    /// `None` when the calibration matrix or the axis map cannot be inverted.
    pub fn counts_for(&self, wrench: &[f32; 6]) -> Option<[u16; 6]> {
        let mut cell = nalgebra::Vector6::<f64>::zeros();
        let mut mapped = [false; 6];
        for (w, a) in wrench.iter().zip(&self.axes) {
            let i = usize::from(a.index);
            if i >= 6 || mapped[i] || a.sign == 0.0 {
                return None;
            }
            mapped[i] = true;
            cell[i] = f64::from(*w) / f64::from(a.sign);
        }
        let c = nalgebra::Matrix6::<f64>::from_fn(|i, j| f64::from(self.calibration.matrix[i][j]));
        let mvv = c.try_inverse()? * cell;
        let per_count = 1000.0 / f64::from(FULL_SCALE) / f64::from(self.gain);
        let mut counts = [0u16; 6];
        for (n, m) in counts.iter_mut().zip(mvv.iter()) {
            let raw = (f64::from(MID) + m / per_count).round();
            *n = raw.clamp(0.0, f64::from(FULL_SCALE)) as u16;
        }
        Some(counts)
    }
}

/// One load-cell sample in the leg's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// Fx, Fy, Fz (N), Mx, My, Mz (Nm), zero subtracted.
    pub wrench: [f32; 6],
    /// The zero has been taken (before that `wrench` is relative to no zero at all).
    pub zeroed: bool,
    /// The raw counts.
    pub counts: [u16; 6],
}

struct Zeroing {
    sum: [f64; 6],
    n: u32,
    target: u32,
}

/// The load cell on an [`I2cDevice`] (the amplifier).
pub struct Loadcell<D> {
    dev: D,
    cfg: LoadcellCfg,
    fails: FailureRun,
    rail_run: [u32; 6],
    broken: Option<u8>,
    zero: [f32; 6],
    zeroed: bool,
    zeroing: Option<Zeroing>,
    /// Samples rejected because a channel was at a rail.
    pub saturated_samples: u64,
}

impl<D: I2cDevice> Loadcell<D> {
    /// A driver for the amplifier `dev`.
    pub fn new(dev: D, cfg: LoadcellCfg) -> Self {
        Loadcell {
            dev,
            cfg,
            fails: FailureRun::default(),
            rail_run: [0; 6],
            broken: None,
            zero: [0.0; 6],
            zeroed: false,
            zeroing: None,
            saturated_samples: 0,
        }
    }

    /// Starts taking the zero from the next `n` valid samples (the leg must be unloaded).
    pub fn start_zeroing(&mut self, n: u32) {
        self.zeroing = Some(Zeroing {
            sum: [0.0; 6],
            n: 0,
            target: n.max(1),
        });
    }

    /// True while a zeroing is in progress.
    pub fn is_zeroing(&self) -> bool {
        self.zeroing.is_some()
    }

    /// The zero offsets (leg frame).
    pub fn zero(&self) -> [f32; 6] {
        self.zero
    }

    /// Failed transfers so far.
    pub fn failed_transfers(&self) -> u64 {
        self.fails.total
    }

    /// One raw read for a start-up check: neither part of the zero nor of the rail tracking.
    pub fn probe(&mut self) -> Result<[u16; 6], SensorError> {
        let mut b = [0u8; 12];
        let len = self.cfg.format.read_len();
        self.dev
            .read_block(strain_amp::REG_CH1_H, &mut b[..len])
            .map_err(SensorError::Io)?;
        strain_amp::unpack(self.cfg.format, &b[..len])
            .ok_or(SensorError::Invalid("short amplifier read"))
    }

    /// Calibrated wrench in the leg's frame, before zero subtraction.
    pub fn wrench_of(&self, counts: &[u16; 6]) -> [f32; 6] {
        self.cfg.wrench_of(counts)
    }
}

impl<D: I2cDevice> SensorDevice for Loadcell<D> {
    type Reading = Reading;

    fn name(&self) -> &'static str {
        "loadcell"
    }

    fn read(&mut self, _now_ns: u64) -> Result<Reading, SensorError> {
        if let Some(ch) = self.broken {
            return Err(SensorError::BrokenWire(ch));
        }
        let mut b = [0u8; 12];
        let len = self.cfg.format.read_len();
        let r = self.dev.read_block(strain_amp::REG_CH1_H, &mut b[..len]);
        self.fails.record(r, self.cfg.fail_limit)?;
        let counts = strain_amp::unpack(self.cfg.format, &b[..len])
            .ok_or(SensorError::Invalid("short amplifier read"))?;
        let mut railed = None;
        for (i, c) in counts.iter().enumerate() {
            if *c == 0 || *c >= FULL_SCALE {
                self.rail_run[i] += 1;
                if self.rail_run[i] >= self.cfg.broken_wire_samples {
                    self.broken = Some(i as u8);
                    return Err(SensorError::BrokenWire(i as u8));
                }
                railed.get_or_insert(i as u8);
            } else {
                self.rail_run[i] = 0;
            }
        }
        if let Some(ch) = railed {
            self.saturated_samples += 1;
            return Err(SensorError::Saturated(ch));
        }
        let w = self.wrench_of(&counts);
        if let Some(z) = &mut self.zeroing {
            for (s, v) in z.sum.iter_mut().zip(&w) {
                *s += f64::from(*v);
            }
            z.n += 1;
            if z.n >= z.target {
                for (o, s) in self.zero.iter_mut().zip(&z.sum) {
                    *o = (*s / f64::from(z.n)) as f32;
                }
                self.zeroed = true;
                self.zeroing = None;
            }
        }
        let mut wrench = w;
        for (x, z) in wrench.iter_mut().zip(&self.zero) {
            *x -= z;
        }
        Ok(Reading {
            wrench,
            zeroed: self.zeroed,
            counts,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::i2c::MemI2c;
    use crate::strain_amp::pack;

    /// The M3564F rows the SDK tutorial prints (Fx, Fz), the rest a diagonal for the test.
    fn cal() -> Calibration {
        let text = "model = \"M3564F\"\nserial = \"test\"\nexample = true\nmatrix = [\n\
            [-38.726, -1817.747, 9.849, 43.374, -44.540, 1824.670],\n\
            [0, 1000, 0, 0, 0, 0],\n\
            [-1047.168, 8.639, -1047.282, -20.700, -1073.088, -8.923],\n\
            [0, 0, 0, 10, 0, 0],\n[0, 0, 0, 0, 10, 0],\n[0, 0, 0, 0, 0, 10]]\n";
        Calibration::parse(text, Path::new("cal.toml")).expect("valid")
    }

    fn cfg() -> LoadcellCfg {
        LoadcellCfg {
            calibration: cal(),
            gain: 125.0,
            format: Format::Packed12,
            axes: OSL_STANDARD_MOUNTING,
            fail_limit: 5,
            broken_wire_samples: 5,
        }
    }

    #[test]
    fn calibration_matrix_and_axes() {
        let regs = MemI2c::new();
        let lc = Loadcell::new(regs, cfg());
        // Only channel 1 off mid-scale by +100 counts: mV/V = 100/4095*1000/125.
        let mvv = 100.0 / 4095.0 * 1000.0 / 125.0;
        let w = lc.wrench_of(&[MID + 100, MID, MID, MID, MID, MID]);
        // Cell Fx = -38.726 mvv, Fz = -1047.168 mvv; leg y = -cell Fx, leg z = -cell Fz.
        assert!((w[1] - 38.726 * mvv).abs() < 1e-3, "{w:?}");
        assert!((w[2] - 1047.168 * mvv).abs() < 1e-2, "{w:?}");
        assert!(w[0].abs() < 1e-6, "cell Fy row has no ch1 term");
    }

    #[test]
    fn counts_for_inverts_wrench_of_and_rails_past_the_range() {
        let c = cfg();
        let counts = [MID + 100, MID - 37, MID + 410, MID - 5, MID + 2, MID];
        let w = c.wrench_of(&counts);
        assert_eq!(c.counts_for(&w), Some(counts));
        // Body weight at the paper's mean subject: inside the range, and read back within a count.
        let stand = [0.0, 0.0, 82.0 * 9.81, 0.0, 0.0, 0.0];
        let back = c.wrench_of(&c.counts_for(&stand).expect("invertible"));
        assert!((back[2] - stand[2]).abs() < 2.0, "{back:?}");
        // Far past the cell's range the channels sit at a rail.
        let huge = c
            .counts_for(&[0.0, 0.0, 1e6, 0.0, 0.0, 0.0])
            .expect("invertible");
        assert!(huge.iter().any(|&n| n == 0 || n == FULL_SCALE), "{huge:?}");
        // A singular calibration or an axis mapped twice has no inverse.
        let mut bad = c.clone();
        bad.calibration.matrix[5] = bad.calibration.matrix[4];
        assert_eq!(bad.counts_for(&stand), None);
        let mut twice = c.clone();
        twice.axes[1] = twice.axes[0];
        assert_eq!(twice.counts_for(&stand), None);
    }

    #[test]
    fn true_mean_zeroing() {
        let regs = MemI2c::new();
        let mut lc = Loadcell::new(regs.clone(), cfg());
        lc.start_zeroing(4);
        let seq = [MID + 10, MID + 20, MID + 30, MID + 40];
        let mut last = None;
        for c in seq {
            regs.set(8, &pack(&[c, MID, MID, MID, MID, MID]));
            let r = lc.read(0).expect("valid");
            last = Some(r);
        }
        let r = last.expect("read");
        assert!(r.zeroed && !lc.is_zeroing());
        // The zero is the mean (ch1 at +25 counts), not the last two samples' average (+35).
        let mean = lc.wrench_of(&[MID + 25, MID, MID, MID, MID, MID]);
        for (z, m) in lc.zero().iter().zip(&mean) {
            assert!((z - m).abs() < 1e-4, "{:?} vs {mean:?}", lc.zero());
        }
        regs.set(8, &pack(&[MID + 25, MID, MID, MID, MID, MID]));
        let r = lc.read(0).expect("valid");
        assert!(r.wrench.iter().all(|x| x.abs() < 1e-4), "{:?}", r.wrench);
    }

    #[test]
    fn saturation_then_broken_wire_latches() {
        let regs = MemI2c::new();
        let mut lc = Loadcell::new(regs.clone(), cfg());
        regs.set(8, &pack(&[MID, MID, 4095, MID, MID, MID]));
        for _ in 0..4 {
            assert_eq!(lc.read(0), Err(SensorError::Saturated(2)));
        }
        assert_eq!(lc.read(0), Err(SensorError::BrokenWire(2)));
        regs.set(8, &pack(&[MID; 6]));
        assert_eq!(lc.read(0), Err(SensorError::BrokenWire(2)), "latched");
        assert_eq!(lc.saturated_samples, 4);
        // A transient overload (fewer than 5 samples at the rail) recovers.
        let mut lc = Loadcell::new(regs.clone(), cfg());
        regs.set(8, &pack(&[0, MID, MID, MID, MID, MID]));
        assert_eq!(lc.read(0), Err(SensorError::Saturated(0)));
        regs.set(8, &pack(&[MID; 6]));
        assert!(lc.read(0).is_ok());
    }

    #[test]
    fn not_responding_after_consecutive_failures() {
        let regs = MemI2c::new();
        regs.set(8, &pack(&[MID; 6]));
        let mut lc = Loadcell::new(regs.clone(), cfg());
        regs.fail_next(5);
        for _ in 0..4 {
            assert_eq!(lc.read(0), Err(SensorError::Io(libc::EIO)));
        }
        assert_eq!(lc.read(0), Err(SensorError::NotResponding(5)));
        assert!(lc.read(0).is_ok());
    }

    #[test]
    fn calibration_file_errors_name_the_key() {
        let bad = "model = \"x\"\nserial = \"1\"\nmatrix = [[0,0,0,0,0,0],[1,0,0,0,0,0],\
            [1,0,0,0,0,0],[1,0,0,0,0,0],[1,0,0,0,0,0],[1,0,0,0,0,0]]\n";
        let e = Calibration::parse(bad, Path::new("c.toml")).expect_err("zero row");
        assert!(e.to_string().contains("matrix[0]"), "{e}");
        let e = Calibration::parse("model = 1", Path::new("c.toml")).expect_err("type");
        assert!(e.to_string().contains("c.toml"), "{e}");
        let short = "model = \"x\"\nserial = \"1\"\nmatrix = [[1,0,0,0,0,0]]\n";
        assert!(Calibration::parse(short, Path::new("c.toml")).is_err());
    }
}
