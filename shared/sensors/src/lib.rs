//! Sensors of the leg that Linux reaches directly: the AS5048B joint encoders ([`as5048b`]), the
//! SRI 6-axis load cell behind the Dephy strain amplifier ([`strain_amp`], [`loadcell`]) and the
//! BNO055 IMUs ([`bno055`]), on Linux I²C through SMBus transfers ([`i2c`]); and the LORD
//! MicroStrain IMU ([`mip`]) on a raw Linux serial port ([`serial`]).
//!
//! Each driver splits into a pure codec (bytes → physical values, unit-tested from datasheet
//! facts) and a device that owns its bus handle and tracks its own health: consecutive I/O
//! failures, implausible readings, latched faults. Nothing allocates after construction.

pub mod as5048b;
pub mod bno055;
pub mod i2c;
pub mod loadcell;
pub mod mip;
pub mod serial;
pub mod strain_amp;

/// Why a sensor produced no valid reading this time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SensorError {
    /// The bus transfer failed (`errno`).
    #[error("bus transfer failed (OS error {0})")]
    Io(i32),
    /// Too many consecutive transfer failures: the device is considered gone.
    #[error("not responding ({0} consecutive failed reads)")]
    NotResponding(u32),
    /// The device answered but says its reading is not trustworthy.
    #[error("reading invalid: {0}")]
    Invalid(&'static str),
    /// A channel is at the converter's rail this sample (overload or a developing fault).
    #[error("channel {0} saturated")]
    Saturated(u8),
    /// A channel stayed at a rail long enough to be a broken wire (latched).
    #[error("channel {0}: broken wire (stuck at a rail)")]
    BrokenWire(u8),
}

/// A sensor that is read once per control cycle.
pub trait SensorDevice {
    /// What one read yields, in SI units.
    type Reading: Copy;

    /// Short name for reports (`"knee_encoder"`).
    fn name(&self) -> &'static str;

    /// Reads the device now. Must not block beyond one bus transfer and must not allocate.
    fn read(&mut self, now_ns: u64) -> Result<Self::Reading, SensorError>;
}

/// Counts consecutive transfer failures and turns a run of them into [`SensorError::NotResponding`].
#[derive(Debug, Clone, Copy, Default)]
pub struct FailureRun {
    consecutive: u32,
    /// Failed transfers in total.
    pub total: u64,
}

impl FailureRun {
    /// Records one transfer result; `limit` consecutive failures make the device "not responding".
    pub fn record<T>(&mut self, r: Result<T, i32>, limit: u32) -> Result<T, SensorError> {
        match r {
            Ok(v) => {
                self.consecutive = 0;
                Ok(v)
            }
            Err(errno) => {
                self.consecutive += 1;
                self.total += 1;
                if self.consecutive >= limit {
                    Err(SensorError::NotResponding(self.consecutive))
                } else {
                    Err(SensorError::Io(errno))
                }
            }
        }
    }
}
