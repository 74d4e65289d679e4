//! The Linux I²C path end to end against the kernel's `i2c-stub` (an SMBus adapter emulating
//! register files at the addresses given to `insmod i2c-stub chip_addr=…`). Runs inside the VM that
//! `tests/vm/run.sh` boots (`--ignored`), where the stub holds chips at 0x40, 0x41, 0x42 and 0x66.
//!
//! What this cannot show: the real chips' timing, clock stretching, the amplifier's own firmware
//! and the AS5048B's magnet behaviour; those are bench tests on the leg.

use std::path::PathBuf;

use osl_sensors::as5048b::{self, As5048b, EncoderCfg, diag};
use osl_sensors::i2c::{I2cDevice, LinuxI2c, adapter_by_name};
use osl_sensors::loadcell::{Calibration, Loadcell, LoadcellCfg, OSL_STANDARD_MOUNTING};
use osl_sensors::strain_amp::{self, Format, MID};
use osl_sensors::{SensorDevice, SensorError};

fn stub() -> PathBuf {
    adapter_by_name("SMBus stub driver").expect("i2c-stub loaded (insmod i2c-stub chip_addr=...)")
}

fn write_regs(dev: &mut LinuxI2c, reg: u8, bytes: &[u8]) {
    for (i, b) in bytes.iter().enumerate() {
        dev.write_byte(reg + i as u8, *b).expect("write register");
    }
}

#[test]
#[ignore = "needs i2c-stub: runs inside the VM (tests/vm/run.sh)"]
fn encoder_through_linux_i2c() {
    let path = stub();
    let mut chip = LinuxI2c::open(&path, 0x41).expect("open 0x41");
    let cfg = EncoderCfg {
        name: "knee_encoder",
        zero_rad: 0.0,
        direction: 1.0,
        fail_limit: 3,
    };
    let mut enc = As5048b::new(LinuxI2c::open(&path, 0x41).expect("open"), cfg);
    // A quarter turn: 4096 counts.
    write_regs(
        &mut chip,
        as5048b::REG_AGC,
        &as5048b::registers(4096, 120, diag::OCF, 4000),
    );
    let r = enc.read(1_000_000_000).expect("valid");
    assert!((r.angle_rad - core::f32::consts::FRAC_PI_2).abs() < 1e-5);
    assert_eq!((r.raw.agc, r.raw.magnitude), (120, 4000));
    // 41 counts later, 10 ms later.
    write_regs(
        &mut chip,
        as5048b::REG_AGC,
        &as5048b::registers(4137, 120, diag::OCF, 4000),
    );
    let r = enc.read(1_010_000_000).expect("valid");
    let want = 41.0 * core::f32::consts::TAU / 16384.0 / 0.01;
    assert!(
        (r.velocity_rad_s - want).abs() < 0.01,
        "{}",
        r.velocity_rad_s
    );
    // The chip clears OCF: the angle is refused.
    write_regs(&mut chip, as5048b::REG_AGC + 1, &[0]);
    assert!(matches!(
        enc.read(1_020_000_000),
        Err(SensorError::Invalid(_))
    ));
}

#[test]
#[ignore = "needs i2c-stub: runs inside the VM (tests/vm/run.sh)"]
fn absent_encoder_is_not_responding() {
    // Nothing at 0x43 on the stub: every transfer fails, the third makes it "not responding".
    let cfg = EncoderCfg {
        name: "ankle_encoder",
        zero_rad: 0.0,
        direction: 1.0,
        fail_limit: 3,
    };
    let mut enc = As5048b::new(LinuxI2c::open(&stub(), 0x43).expect("open"), cfg);
    assert!(matches!(enc.read(0), Err(SensorError::Io(_))));
    assert!(matches!(enc.read(0), Err(SensorError::Io(_))));
    assert_eq!(enc.read(0), Err(SensorError::NotResponding(3)));
}

#[test]
#[ignore = "needs i2c-stub: runs inside the VM (tests/vm/run.sh)"]
fn loadcell_through_linux_i2c() {
    let path = stub();
    let mut amp = LinuxI2c::open(&path, strain_amp::ADDR).expect("open 0x66");
    let text = "model = \"test\"\nserial = \"vm\"\nexample = true\nmatrix = [\n\
        [10,0,0,0,0,0],[0,20,0,0,0,0],[0,0,-1000,0,0,0],[0,0,0,1,0,0],[0,0,0,0,2,0],[0,0,0,0,0,3]]\n";
    let cal = Calibration::parse(text, std::path::Path::new("vm.toml")).expect("valid");
    let cfg = LoadcellCfg {
        calibration: cal,
        gain: 125.0,
        format: Format::Packed12,
        axes: OSL_STANDARD_MOUNTING,
        fail_limit: 5,
        broken_wire_samples: 5,
    };
    let mut lc = Loadcell::new(LinuxI2c::open(&path, strain_amp::ADDR).expect("open"), cfg);
    // Unloaded: mid-scale plus a small offset on Fz, zeroed over 10 samples.
    let unloaded = [MID, MID, MID - 7, MID, MID, MID];
    write_regs(
        &mut amp,
        strain_amp::REG_CH1_H,
        &strain_amp::pack(&unloaded),
    );
    lc.start_zeroing(10);
    for _ in 0..10 {
        lc.read(0).expect("valid");
    }
    assert!(!lc.is_zeroing());
    // Standing on it: the Fz bridge 200 counts above its unloaded value. With this sheet's
    // -1000 N per mV/V the cell reads negative Fz, which is compression in the SRI convention.
    let loaded = [MID, MID, MID + 193, MID, MID, MID];
    write_regs(&mut amp, strain_amp::REG_CH1_H, &strain_amp::pack(&loaded));
    let r = lc.read(0).expect("valid");
    assert_eq!(
        r.counts, loaded,
        "the counts went through the kernel unchanged"
    );
    let fz = 1000.0 * 200.0 / 4095.0 * 1000.0 / 125.0;
    assert!(
        (r.wrench[2] - fz).abs() < 0.05,
        "Fz {} vs {fz}",
        r.wrench[2]
    );
    assert!(
        r.wrench[2] > 0.0,
        "standing load reads as compression (osl-msgs convention)"
    );
    // A wire breaks: channel 4 drops to 0 and stays there.
    let broken = [MID, MID, MID, MID, 0, MID];
    write_regs(&mut amp, strain_amp::REG_CH1_H, &strain_amp::pack(&broken));
    for _ in 0..4 {
        assert_eq!(lc.read(0), Err(SensorError::Saturated(4)));
    }
    assert_eq!(lc.read(0), Err(SensorError::BrokenWire(4)));
}
