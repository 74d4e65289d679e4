//! The CAN backend's cycle (`sense` + `actuate` on SocketCAN and Linux I²C) makes no allocation,
//! in normal operation and through a bus-off, recovery and an actuator error. Runs inside the VM
//! (`tests/vm/run.sh`, `--ignored`): vcan and i2c-stub are needed. The simulated drives run on
//! their own thread; the allocator counts per thread, so the count covers hwio's calls only.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use osl_can::frame::class;
use osl_can::{ErrorFrame, SocketCanBus};
use osl_config::RtConfig;
use osl_hwio::Backend;
use osl_hwio::can_backend::CanBackend;
use osl_msgs::{JointCommand, SensorFrame, SystemState};
use osl_rt::rt_alloc::{RtAllocator, thread_counts};
use osl_sensors::as5048b::{self, diag};
use osl_sensors::bno055::{self, reg};
use osl_sensors::i2c::{I2cDevice, LinuxI2c, adapter_by_name};
use osl_sensors::strain_amp::{self, MID};
use osl_system_tests::on_vm_i2c;

#[global_allocator]
static A: RtAllocator = RtAllocator;

const IFACE: &str = "vcana";
const HW_TOML: &str = include_str!("../../rt-config/osl-hw.toml");

#[test]
#[ignore = "needs vcan and i2c-stub: runs inside the VM (tests/vm/run.sh)"]
fn can_backend_cycle_does_not_allocate() {
    let ip = |a: &[&str]| {
        assert!(
            std::process::Command::new("ip")
                .args(a)
                .status()
                .expect("ip")
                .success()
        )
    };
    ip(&["link", "add", "dev", IFACE, "type", "vcan"]);
    ip(&["link", "set", IFACE, "up"]);
    let stub = adapter_by_name("SMBus stub driver").expect("i2c-stub");
    for (addr, reg, bytes) in [
        (
            0x41u8,
            as5048b::REG_AGC,
            as5048b::registers(500, 90, diag::OCF, 3000).to_vec(),
        ),
        (
            0x42,
            as5048b::REG_AGC,
            as5048b::registers(700, 90, diag::OCF, 3000).to_vec(),
        ),
        (
            strain_amp::ADDR,
            strain_amp::REG_CH1_H,
            strain_amp::pack(&[MID; 6]).to_vec(),
        ),
        // The IMUs: shank 0x28, thigh 0x29 (`on_vm_i2c`). Their stub registers never change, so
        // after bno055::STUCK_READS cycles the cycle also runs the stuck-IMU error path.
        (bno055::ADDR_LOW, reg::CHIP_ID, vec![bno055::CHIP_ID_VALUE]),
        (bno055::ADDR_HIGH, reg::CHIP_ID, vec![bno055::CHIP_ID_VALUE]),
        (bno055::ADDR_LOW, reg::ST_RESULT, vec![0x0F]),
        (bno055::ADDR_HIGH, reg::ST_RESULT, vec![0x0F]),
        (
            bno055::ADDR_LOW,
            reg::SYS_STATUS,
            vec![bno055::SYS_STATUS_RUNNING_NO_FUSION, 0],
        ),
        (
            bno055::ADDR_HIGH,
            reg::SYS_STATUS,
            vec![bno055::SYS_STATUS_RUNNING_NO_FUSION, 0],
        ),
    ] {
        let mut d = LinuxI2c::open(&stub, addr).expect("stub chip");
        for (i, b) in bytes.iter().enumerate() {
            d.write_byte(reg + i as u8, *b).expect("write");
        }
    }
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(
        dir.path().join("cal.toml"),
        "model = \"vm\"\nserial = \"vm\"\nexample = true\nmatrix = [[1,0,0,0,0,0],[0,1,0,0,0,0],\
         [0,0,1,0,0,0],[0,0,0,1,0,0],[0,0,0,0,1,0],[0,0,0,0,0,1]]\n",
    )
    .expect("calibration");
    let text = on_vm_i2c(HW_TOML)
        .replace("interface = \"can0\"", &format!("interface = \"{IFACE}\""))
        .replace(
            "\"loadcell/M3564F-EXAMPLE.toml\"",
            "\"cal.toml\"\nallow_example_calibration = true",
        )
        .replace("zero_samples = 100", "zero_samples = 5")
        .replace("recover_after_ms = 200.0", "recover_after_ms = 30.0")
        .replace("probe_every_ms = 100.0", "probe_every_ms = 20.0");
    let path = osl_system_tests::write_extending_config(dir.path(), "hw.toml", &text);
    let cfg = RtConfig::load(&path).expect("valid");
    let hw = cfg.hw.clone().expect("[hw]");

    let stop = Arc::new(AtomicBool::new(false));
    let s2 = stop.clone();
    let hw2 = hw.clone();
    let node = std::thread::spawn(move || {
        let mut n = osl_ak_sim::LegNode::new(&hw2, SocketCanBus::open(IFACE).expect("node bus"), 3);
        let mut k = 0u32;
        while !s2.load(Ordering::Relaxed) {
            n.step(0.005);
            k += 1;
            // An over-temperature report for a while in the middle of the run.
            n.motors[0].fault_code = if (300..340).contains(&k) { 6 } else { 0 };
            std::thread::sleep(Duration::from_millis(5));
        }
    });
    let mut be = CanBackend::open(&cfg, &path).expect("backend starts");
    let inj = SocketCanBus::open(IFACE).expect("injector");
    let mut frame = SensorFrame::default();
    let cmd = JointCommand::impedance(0.2, 0.0, 50.0, 1.0, 0.5);
    let cycle = |be: &mut CanBackend<_, _>, frame: &mut SensorFrame| {
        be.sense(frame);
        be.actuate(&cmd, &JointCommand::torque(-1.0), 0.01);
        let _ = be.hw_fault();
        let _ = be.policy_blocked(SystemState::Active);
    };
    for _ in 0..50 {
        cycle(&mut be, &mut frame);
        std::thread::sleep(Duration::from_millis(10));
    }
    let (mut sys, mut pool) = (0, 0);
    for i in 0..400 {
        if i == 100 {
            inj.inject_error(&ErrorFrame::from_raw(class::BUSOFF, &[]))
                .expect("bus-off");
        }
        if i == 150 {
            inj.inject_error(&ErrorFrame::from_raw(class::RESTARTED, &[]))
                .expect("restart");
        }
        let (s0, p0) = thread_counts();
        cycle(&mut be, &mut frame);
        let (s1, p1) = thread_counts();
        sys += s1 - s0;
        pool += p1 - p0;
        std::thread::sleep(Duration::from_millis(10));
    }
    stop.store(true, Ordering::Relaxed);
    node.join().expect("node");
    let c = be.counters;
    eprintln!("CAN backend over 400 counted cycles: {c:?}");
    assert!(
        c.bus_faults >= 1 && c.recoveries >= 1,
        "the fault path was exercised: {c:?}"
    );
    assert!(
        c.actuator_fault_reports >= 1,
        "an actuator error was seen: {c:?}"
    );
    assert_eq!(
        (sys, pool),
        (0, 0),
        "allocations in sense/actuate (system, pool)"
    );
    let _ = std::process::Command::new("ip")
        .args(["link", "del", IFACE])
        .status();
}
