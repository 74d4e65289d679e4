//! The leg's load cell on the kernel's i2c-stub (`--loadcell`): the strain amplifier's registers
//! at `[hw.loadcell]`'s bus and address hold the counts that read as the simulator's wrench,
//! through the inverse of the unit's calibration (`LoadcellCfg::counts_for`), so hwio's own
//! load-cell path (block read, calibration, zero) turns them back into the simulated load.
//!
//! The amplifier reads unloaded until it is made live (control line `loadcell live 1`): hwio
//! takes its zero from its first samples, which on a real leg the operator gives with the foot
//! off the ground, while the simulated user is already standing on it.
//!
//! Each update is one SMBus block write of the whole channel block, so hwio's block read of the
//! same registers sees one sample, never half of two (the adapter serialises the transfers).

use std::path::Path;

use anyhow::{Context, bail};
use osl_config::hw::HwCfg;
use osl_msgs::{SensorFrame, ch};
use osl_sensors::i2c::{LinuxI2c, resolve_bus};
use osl_sensors::loadcell::{Calibration, LoadcellCfg, OSL_STANDARD_MOUNTING};
use osl_sensors::strain_amp::{self, Format};

/// The simulated strain amplifier.
pub struct StubAmplifier {
    dev: LinuxI2c,
    cfg: LoadcellCfg,
    live: bool,
    /// The registers last written.
    last: [u8; strain_amp::READ_LEN],
    /// Block writes that reached the stub.
    pub writes: u64,
    /// Block writes the stub refused (errno of the last in `last_errno`).
    pub write_errors: u64,
    /// The errno of the last refused write.
    pub last_errno: i32,
}

impl StubAmplifier {
    /// Opens the amplifier `hw.loadcell` names (bus `/dev/i2c-N` or `name:<adapter>`), with the
    /// calibration file relative to `config`'s directory, and writes the unloaded counts.
    pub fn open(hw: &HwCfg, config: &Path) -> anyhow::Result<Self> {
        let l = &hw.loadcell;
        if l.format != "packed12" {
            bail!(
                "hw.loadcell.format = {:?}: the simulated amplifier speaks \"packed12\" only",
                l.format
            );
        }
        let bus = resolve_bus(&l.bus).with_context(|| format!("no I2C adapter for {:?}", l.bus))?;
        let rel = Path::new(&l.calibration_file);
        let cal_path = if rel.is_absolute() {
            rel.to_path_buf()
        } else {
            config.parent().unwrap_or(Path::new(".")).join(rel)
        };
        let calibration = Calibration::load(&cal_path)?;
        let cfg = LoadcellCfg {
            calibration,
            gain: l.gain as f32,
            format: Format::Packed12,
            // hwio's mounting (services/hwio/src/i2c_sensors.rs).
            axes: OSL_STANDARD_MOUNTING,
            fail_limit: hw.i2c_fail_limit,
            broken_wire_samples: l.broken_wire_samples,
        };
        if cfg.counts_for(&[0.0; 6]).is_none() {
            bail!(
                "{}: the calibration matrix has no inverse, so no counts read as a given load",
                cal_path.display()
            );
        }
        let dev = LinuxI2c::open(&bus, l.address).with_context(|| {
            format!(
                "the load cell's amplifier at {:#04x} on {}",
                l.address,
                bus.display()
            )
        })?;
        let mut amp = StubAmplifier {
            dev,
            cfg,
            live: false,
            last: [0; strain_amp::READ_LEN],
            writes: 0,
            write_errors: 0,
            last_errno: 0,
        };
        amp.write(&[0.0; 6]);
        if amp.writes == 0 {
            bail!(
                "writing the amplifier's registers at {:#04x} on {}: errno {}",
                l.address,
                bus.display(),
                amp.last_errno
            );
        }
        Ok(amp)
    }

    /// Live: the registers follow the frame's wrench; not live: they read unloaded.
    pub fn set_live(&mut self, live: bool) {
        self.live = live;
    }

    /// Whether the registers follow the simulator.
    pub fn is_live(&self) -> bool {
        self.live
    }

    /// Writes the counts for `frame`'s load-cell wrench (zero while not live), when they changed.
    pub fn update(&mut self, frame: &SensorFrame) {
        let mut w = [0f32; 6];
        if self.live {
            w.copy_from_slice(&frame.channels[ch::LOADCELL..ch::LOADCELL + 6]);
        }
        self.write(&w);
    }

    fn write(&mut self, wrench: &[f32; 6]) {
        // Checked invertible at open; the same matrix every call.
        let Some(counts) = self.cfg.counts_for(wrench) else {
            return;
        };
        let bytes = strain_amp::pack(&counts);
        if self.writes > 0 && bytes == self.last {
            return;
        }
        match self.dev.write_block(strain_amp::REG_CH1_H, &bytes) {
            Ok(()) => {
                self.last = bytes;
                self.writes += 1;
            }
            Err(e) => {
                self.write_errors += 1;
                self.last_errno = e;
            }
        }
    }
}
