//! The Linux I²C path end to end against the kernel's `i2c-stub` (an SMBus adapter emulating
//! register files at the addresses given to `insmod i2c-stub chip_addr=…`). Runs inside the VM that
//! `tests/vm/run.sh` boots (`--ignored`), where the stub holds chips at 0x28, 0x29, 0x40, 0x41,
//! 0x42 and 0x66.
//!
//! What this cannot show: the real chips' timing, clock stretching, the amplifier's own firmware
//! and the AS5048B's magnet behaviour; those are bench tests on the leg. For the BNO055 the stub is
//! one flat register file per address: it has no register pages (the page-1 range writes land on
//! page 0's data registers), no operating modes and no measurements of its own; the test fills in
//! what the chip would report (CHIP_ID, ST_RESULT, SYS_STATUS) and the data.

use std::path::PathBuf;

use osl_sensors::as5048b::{self, As5048b, EncoderCfg, diag};
use osl_sensors::bno055::{self, Bno055, IDENTITY, ImuCfg, InitError, reg};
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
    // Written as one block (what the simulated amplifier of osl-actpack-sim does).
    let loaded = [MID, MID, MID + 193, MID, MID, MID];
    amp.write_block(strain_amp::REG_CH1_H, &strain_amp::pack(&loaded))
        .expect("block write");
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

#[test]
#[ignore = "needs i2c-stub: runs inside the VM (tests/vm/run.sh)"]
fn imu_through_linux_i2c() {
    let path = stub();
    let mut chip = LinuxI2c::open(&path, bno055::ADDR_LOW).expect("open 0x28");
    // What a powered BNO055 shows by itself: its id, a passed self-test, and (once in ACCGYRO
    // mode) "running without fusion". The stub keeps whatever is written; it cannot switch modes.
    write_regs(&mut chip, reg::CHIP_ID, &[bno055::CHIP_ID_VALUE]);
    write_regs(&mut chip, reg::ST_RESULT, &[0x0F]);
    write_regs(
        &mut chip,
        reg::SYS_STATUS,
        &[bno055::SYS_STATUS_RUNNING_NO_FUSION, 0],
    );
    let cfg = ImuCfg {
        name: "shank_imu",
        mounting: IDENTITY,
        external_crystal: true,
        fail_limit: 3,
        stuck_reads: bno055::STUCK_READS,
    };
    let mut imu = Bno055::new(LinuxI2c::open(&path, bno055::ADDR_LOW).expect("open"), cfg);
    imu.init(&mut |ms| std::thread::sleep(std::time::Duration::from_millis(u64::from(ms))))
        .expect("init");
    // The configuration writes went through the kernel, in order: the last writes to each
    // address are what the stub holds (page 0 selected last, ACCGYRO last).
    let mut b = [0u8; 1];
    for (r, want) in [
        (reg::PAGE_ID, 0),
        (reg::UNIT_SEL, bno055::UNIT_SEL_VALUE),
        (reg::OPR_MODE, bno055::mode::ACCGYRO),
        (reg::PWR_MODE, bno055::PWR_MODE_NORMAL),
        (reg::SYS_TRIGGER, bno055::SYS_TRIGGER_CLK_SEL),
        // Flat file: the page-1 range registers share these addresses with the data.
        (reg::ACC_CONFIG, bno055::ACC_CONFIG_VALUE),
        (reg::GYR_CONFIG_0, bno055::GYR_CONFIG_0_VALUE),
    ] {
        chip.read_block(r, &mut b).expect("read back");
        assert_eq!(b[0], want, "register {r:#04x}");
    }
    // Standing still, tilted: 1.00 m/s² on x (0x64,0x00), -0.5 on y, 9.75 on z; gyroscope
    // +0.5 rad/s on x, -1 LSB on y, 0 on z.
    let gx = (0.5 * bno055::GYR_LSB_PER_RAD_S).round() as i16;
    write_regs(
        &mut chip,
        reg::ACC_DATA_X_LSB,
        &bno055::registers([100, -50, 975], [gx, -1, 0]),
    );
    let r = imu.read(0).expect("valid");
    assert_eq!(
        r.raw.acc,
        [100, -50, 975],
        "bytes unchanged through the kernel"
    );
    assert_eq!(r.raw.gyr, [gx, -1, 0]);
    assert!((r.acc_m_s2[0] - 1.0).abs() < 1e-6 && (r.acc_m_s2[2] - 9.75).abs() < 1e-5);
    assert!((r.gyro_rad_s[0] - 0.5).abs() < 1e-3);
    assert!(r.gyro_rad_s[1] < 0.0);
    // The same 18 bytes for STUCK_READS reads in a row: stuck.
    let mut last = Ok(r);
    for _ in 1..bno055::STUCK_READS {
        last = imu.read(0);
    }
    assert_eq!(
        last,
        Err(SensorError::Invalid(
            "BNO055 data stuck (identical register block)"
        ))
    );
    // A rail on gyroscope z.
    write_regs(
        &mut chip,
        reg::ACC_DATA_X_LSB,
        &bno055::registers([100, -50, 975], [gx, -1, i16::MAX]),
    );
    assert_eq!(imu.read(0), Err(SensorError::Saturated(5)));
    // The chip reports a system error.
    write_regs(&mut chip, reg::SYS_STATUS, &[bno055::SYS_STATUS_ERROR, 3]);
    assert_eq!(
        imu.read(0),
        Err(SensorError::Invalid(
            "BNO055 system error: self-test failed"
        ))
    );
    // Something else at the address.
    write_regs(&mut chip, reg::CHIP_ID, &[0x55]);
    let mut other = Bno055::new(LinuxI2c::open(&path, bno055::ADDR_LOW).expect("open"), cfg);
    assert_eq!(other.init(&mut |_| {}), Err(InitError::ChipId(0x55)));
    write_regs(&mut chip, reg::CHIP_ID, &[bno055::CHIP_ID_VALUE]);
    write_regs(
        &mut chip,
        reg::SYS_STATUS,
        &[bno055::SYS_STATUS_RUNNING_NO_FUSION, 0],
    );
}
