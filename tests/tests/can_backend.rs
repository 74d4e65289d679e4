//! The CAN backend on the in-memory bus and register files, in front of simulated AK drives
//! (`osl-ak-sim`'s `LegNode`): frames and validity bits, commands on the wire byte for byte, bus
//! faults (bus-off, interface down) → commands stop → recovery → re-arm, actuator error codes,
//! load-cell zeroing and broken wire, the three IMUs' blocks, bits and thigh tilt, and the
//! start-up refusal when a device does not answer.
//! The same backend on the kernel's SocketCAN and i2c-stub runs in the VM (`tests/vm/run.sh`).

use std::path::Path;

use osl_ak_sim::LegNode;
use osl_can::ak::servo;
use osl_can::frame::class;
use osl_can::mem::{MemBus, MemHub};
use osl_can::{CanFrame, ErrorFrame};
use osl_config::RtConfig;
use osl_config::hw::{ActuatorMode, HwCfg};
use osl_hwio::Backend;
use osl_hwio::can_backend::CanBackend;
use osl_hwio::i2c_sensors::ImuPort;
use osl_msgs::{JointCommand, SensorFrame, SystemState, ch, hw_fault, valid};
use osl_sensors::as5048b::{self, diag};
use osl_sensors::bno055::{self, reg};
use osl_sensors::i2c::MemI2c;
use osl_sensors::loadcell::Calibration;
use osl_sensors::strain_amp::{self, MID};

fn hw(mode: ActuatorMode) -> HwCfg {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../rt-config/osl-hw.toml");
    let mut h = RtConfig::load(&p).expect("osl-hw.toml").hw.expect("[hw]");
    let can = h.can.as_mut().expect("[hw.can]");
    can.mode = mode;
    can.recover_after_ms = 0.0;
    can.probe_every_ms = 10.0;
    can.startup_timeout_ms = 100.0;
    h.loadcell.zero_samples = 3;
    h
}

fn calibration() -> Calibration {
    let t = "model = \"t\"\nserial = \"t\"\nexample = true\nmatrix = [[10,0,0,0,0,0],\
        [0,10,0,0,0,0],[0,0,-1000,0,0,0],[0,0,0,1,0,0],[0,0,0,0,1,0],[0,0,0,0,0,1]]\n";
    Calibration::parse(t, Path::new("t.toml")).expect("valid")
}

struct Rig {
    hub: MemHub,
    node: LegNode<MemBus>,
    be: CanBackend<MemBus, MemI2c>,
    be_index: usize,
    knee_enc: MemI2c,
    amp: MemI2c,
    /// Shank, thigh, foot.
    imus: [MemI2c; 3],
    cycles: u16,
    frame: SensorFrame,
}

/// Thigh flexed by 20° at rest: (g sin 20°, 0, g cos 20°) = (3.36, 0, 9.22) m/s² in its frame.
const THIGH_ACC: [i16; 3] = [336, 0, 922];
const UPRIGHT_ACC: [i16; 3] = [0, 0, 981];

/// A BNO055 as `init` leaves it, measuring `acc` (chip axes = segment axes in osl-hw.toml).
fn imu_regs(acc: [i16; 3]) -> MemI2c {
    let m = MemI2c::new();
    m.set(reg::CHIP_ID, &[bno055::CHIP_ID_VALUE]);
    m.set(reg::ST_RESULT, &[0x0F]);
    m.set(reg::SYS_STATUS, &bno055::RUNNING_STATUS);
    m.set(reg::ACC_DATA_X_LSB, &bno055::registers(acc, [0, 0, 0]));
    m
}

impl Rig {
    fn new(mode: ActuatorMode) -> Rig {
        let h = hw(mode);
        let hub = MemHub::new();
        let mut node = LegNode::new(&h, hub.endpoint(), 7);
        // As after the start-up check's power-on (`check_devices`, tested on its own below).
        for m in &mut node.motors {
            m.enabled = true;
        }
        let bus = hub.endpoint();
        let be_index = bus.index();
        let (knee_enc, ankle_enc, amp) = (MemI2c::new(), MemI2c::new(), MemI2c::new());
        knee_enc.set(
            as5048b::REG_AGC,
            &as5048b::registers(1000, 100, diag::OCF, 4000),
        );
        ankle_enc.set(
            as5048b::REG_AGC,
            &as5048b::registers(200, 100, diag::OCF, 4000),
        );
        amp.set(strain_amp::REG_CH1_H, &strain_amp::pack(&[MID; 6]));
        let imus = [
            imu_regs(UPRIGHT_ACC),
            imu_regs(THIGH_ACC),
            imu_regs(UPRIGHT_ACC),
        ];
        let be = CanBackend::with_devices(
            &h,
            bus,
            Some(knee_enc.clone()),
            Some(ankle_enc),
            amp.clone(),
            imus.clone().map(|m| Some(ImuPort::I2c(m))),
            calibration(),
        )
        .expect("backend");
        Rig {
            hub,
            node,
            be,
            be_index,
            knee_enc,
            amp,
            imus,
            cycles: 0,
            frame: SensorFrame::default(),
        }
    }

    /// One 10 ms cycle: the drives upload feedback, hwio senses and actuates, the drives take the
    /// commands. Returns the frames hwio put on the wire in this cycle.
    fn cycle(&mut self, knee: JointCommand, ankle: JointCommand) -> Vec<CanFrame> {
        let before = self.hub.wire_log().len();
        // Gyroscope noise of a resting chip: a few LSB on x, so the IMUs are not stuck.
        self.cycles += 1;
        let noise = (self.cycles % 3) as i16;
        for m in &self.imus {
            m.set(reg::GYR_DATA_X_LSB, &noise.to_le_bytes());
        }
        self.node.step(0.01);
        self.be.sense(&mut self.frame);
        self.be.actuate(&knee, &ankle, 0.01);
        self.node.poll();
        self.hub.wire_log()[before..]
            .iter()
            .filter(|(i, _)| *i == self.be_index)
            .map(|(_, f)| *f)
            .collect()
    }
}

/// The servo current frame for a joint torque, computed from the protocol tables by hand:
/// I = τ / (Kt · 9 · 83/18), int32 big-endian mA, id (1 << 8) | can_id.
fn expected_current_frame(can_id: u8, tau: f32) -> CanFrame {
    let amps = tau / (0.115 * 9.0 * 4.611111);
    let ma = (amps * 1000.0).round() as i32;
    CanFrame::new_ext((1 << 8) | u32::from(can_id), &ma.to_be_bytes()).expect("fits")
}

#[test]
fn servo_commands_on_the_wire_and_validity() {
    let mut r = Rig::new(ActuatorMode::Servo);
    let mut sent = vec![];
    for k in 0..5 {
        let tau = 5.0 + k as f32;
        sent = r.cycle(JointCommand::torque(tau), JointCommand::torque(-2.0));
        assert_eq!(
            sent,
            [
                expected_current_frame(0x68, tau),
                expected_current_frame(0x69, -2.0)
            ]
        );
    }
    assert_eq!(sent.len(), 2);
    // Encoders, load cell (zeroed after 3 samples) and the three IMUs valid; no simulator truth.
    let v = r.frame.valid;
    assert_eq!(v, valid::ALL_DEVICES, "{v:#x}");
    assert!((r.frame.knee_pos() - as5048b::counts_to_rad(1000)).abs() < 1e-6);
    assert_eq!(r.be.hw_fault(), 0);
    // The drive applied what hwio sent: -2 Nm at the joint within one mA of quantisation.
    assert!((r.node.motors[1].torque_nm + 2.0).abs() < 0.01);
    // The impedance terms are evaluated on the sensed state in servo mode.
    let theta = r.frame.knee_pos();
    let sent = r.cycle(
        JointCommand::impedance(theta + 0.1, 0.0, 100.0, 0.0, 1.0),
        JointCommand::torque(0.0),
    );
    let (_, cmd) = servo::decode_command(&sent[0]).expect("current");
    let servo::Command::Current(a) = cmd else {
        panic!("{cmd:?}")
    };
    let tau = a * 0.115 * 41.5;
    assert!((tau - 11.0).abs() < 0.3, "1 + 100 * 0.1 = 11 Nm, got {tau}");
}

#[test]
fn bus_off_stops_commands_until_restart_and_rearm() {
    let mut r = Rig::new(ActuatorMode::Servo);
    let c = JointCommand::torque(3.0);
    for _ in 0..3 {
        r.cycle(c, c);
    }
    assert!(!r.be.policy_blocked(SystemState::Active));
    r.hub.inject_error(ErrorFrame::from_raw(class::BUSOFF, &[]));
    // The cycle that sees bus-off sends nothing but (rate-limited) power-on probes.
    for _ in 0..5 {
        let sent = r.cycle(c, c);
        for f in &sent {
            let (_, cmd) = servo::decode_command(f).expect("decodes");
            assert_eq!(cmd, servo::Command::PowerOn, "only probes while bus-off");
        }
        assert_ne!(r.be.hw_fault() & hw_fault::BUS, 0);
        assert!(r.be.policy_blocked(SystemState::Active));
        std::thread::sleep(std::time::Duration::from_millis(3));
    }
    assert_eq!(r.be.counters.bus_faults, 1);
    assert!(r.be.counters.suppressed_cycles >= 5);
    // The controller restarts: zero torque while recovering, then the gated commands again, but
    // policy stays blocked until the supervisor leaves ACTIVE and re-enters it.
    r.hub
        .inject_error(ErrorFrame::from_raw(class::RESTARTED, &[]));
    let mut saw_zero = false;
    for _ in 0..5 {
        let sent = r.cycle(c, c);
        if sent.first() == Some(&expected_current_frame(0x68, 0.0)) {
            saw_zero = true;
        }
    }
    assert!(saw_zero, "zero-torque commands during recovery");
    assert_eq!(r.be.counters.recoveries, 1);
    assert_eq!(r.cycle(c, c)[0], expected_current_frame(0x68, 3.0));
    assert_eq!(r.be.hw_fault() & hw_fault::BUS, 0);
    assert_ne!(r.be.hw_fault() & hw_fault::AWAITING_REARM, 0);
    assert!(
        r.be.policy_blocked(SystemState::Active),
        "no silent return to policy control"
    );
    assert!(r.be.policy_blocked(SystemState::Standby));
    assert!(
        !r.be.policy_blocked(SystemState::Active),
        "re-armed by the supervisor"
    );
    assert_eq!(r.be.hw_fault(), 0);
}

#[test]
fn interface_down_is_a_bus_fault_with_probing_recovery() {
    let mut r = Rig::new(ActuatorMode::Servo);
    let c = JointCommand::torque(1.0);
    r.cycle(c, c);
    r.hub.set_down(true);
    r.cycle(c, c); // the failing sends put the link down
    assert_ne!(r.be.hw_fault() & hw_fault::BUS, 0);
    for _ in 0..3 {
        assert!(
            r.cycle(c, c).is_empty(),
            "a downed interface carries nothing"
        );
        std::thread::sleep(std::time::Duration::from_millis(11));
    }
    r.hub.set_down(false);
    let mut back = false;
    for _ in 0..20 {
        std::thread::sleep(std::time::Duration::from_millis(11));
        if r.cycle(c, c).first() == Some(&expected_current_frame(0x68, 1.0)) {
            back = true;
            break;
        }
    }
    assert!(back, "commands resume after the link returns");
    assert_eq!(r.be.counters.recoveries, 1);
}

#[test]
fn actuator_error_code_gets_zero_torque() {
    let mut r = Rig::new(ActuatorMode::Servo);
    let c = JointCommand::torque(4.0);
    r.cycle(c, c);
    r.node.motors[0].fault_code = 6; // motor over-temperature
    r.cycle(c, c);
    let sent = r.cycle(c, c);
    assert_eq!(
        sent,
        [
            expected_current_frame(0x68, 0.0),
            expected_current_frame(0x69, 4.0)
        ]
    );
    assert_ne!(r.be.hw_fault() & hw_fault::KNEE_ACTUATOR, 0);
    assert_eq!(r.be.hw_fault() & hw_fault::ANKLE_ACTUATOR, 0);
    assert!(r.be.counters.actuator_fault_reports >= 1);
}

#[test]
fn sensor_faults_clear_their_bits() {
    let mut r = Rig::new(ActuatorMode::Servo);
    let c = JointCommand::torque(0.0);
    for _ in 0..4 {
        r.cycle(c, c);
    }
    assert_ne!(r.frame.valid & valid::LOADCELL, 0);
    // Encoder loses offset compensation: knee bit clears, the knee gets zero torque.
    r.knee_enc.set(as5048b::REG_AGC + 1, &[0]);
    let sent = r.cycle(JointCommand::torque(2.0), c);
    assert_eq!(r.frame.valid & valid::KNEE_ENCODER, 0);
    assert_ne!(r.be.hw_fault() & hw_fault::ENCODER, 0);
    assert_eq!(sent[0], expected_current_frame(0x68, 0.0));
    // A load-cell wire breaks: 5 samples at a rail.
    r.amp.set(
        strain_amp::REG_CH1_H,
        &strain_amp::pack(&[MID, MID, MID, 0, MID, MID]),
    );
    for _ in 0..5 {
        r.cycle(c, c);
        assert_eq!(r.frame.valid & valid::LOADCELL, 0);
    }
    assert_ne!(r.be.hw_fault() & hw_fault::LOADCELL, 0);
    r.amp
        .set(strain_amp::REG_CH1_H, &strain_amp::pack(&[MID; 6]));
    r.cycle(c, c);
    assert_eq!(
        r.frame.valid & valid::LOADCELL,
        0,
        "a broken wire stays latched"
    );
}

#[test]
fn mit_mode_maps_joint_impedance_across_the_belt() {
    use osl_can::ak::mit;
    let mut r = Rig::new(ActuatorMode::Mit);
    let cmd = JointCommand::impedance(0.3, 0.5, 461.1111, 9.22222, 4.611111);
    let mut sent = vec![];
    for _ in 0..3 {
        sent = r.cycle(cmd, JointCommand::torque(0.0));
    }
    let l = osl_can::ak::AK80_9.mit;
    let (id, req) = mit::decode_request(&sent[0], &l).expect("decodes");
    assert_eq!(id, 0x68);
    let mit::Request::Command(m) = req else {
        panic!("{req:?}")
    };
    let n = 4.611111f32;
    // θ_m = nθ, ω_m = nω, k_m = k/n², b_m = b/n², τ_m = τ/n (one LSB of each field).
    assert!((m.p - 0.3 * n).abs() < 1e-3, "{m:?}");
    assert!((m.v - 0.5 * n).abs() < 0.03, "{m:?}");
    assert!((m.kp - 461.1111 / (n * n)).abs() < 0.13, "{m:?}");
    assert!((m.kd - 9.22222 / (n * n)).abs() < 0.002, "{m:?}");
    assert!((m.t_ff - 1.0).abs() < 0.01, "{m:?}");
    assert_ne!(r.frame.valid & valid::KNEE_ENCODER, 0);
    assert_eq!(r.be.hw_fault(), 0);
}

#[test]
fn start_refused_when_an_actuator_does_not_answer() {
    let h = hw(ActuatorMode::Servo);
    let hub = MemHub::new();
    // Only a knee drive on the bus: the ankle id has nobody behind it.
    let mut only_knee = h.clone();
    only_knee.ankle.actuator.as_mut().expect("AK ankle").can_id = 0x70;
    let node_bus = hub.endpoint();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s2 = stop.clone();
    let t = std::thread::spawn(move || {
        let mut node = LegNode::new(&only_knee, node_bus, 1);
        while !s2.load(std::sync::atomic::Ordering::Relaxed) {
            node.poll();
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    });
    let regs = || {
        let m = MemI2c::new();
        m.set(as5048b::REG_AGC, &as5048b::registers(0, 0, diag::OCF, 0));
        m
    };
    let mut be = CanBackend::with_devices(
        &h,
        hub.endpoint(),
        Some(regs()),
        Some(regs()),
        regs(),
        [UPRIGHT_ACC, THIGH_ACC, UPRIGHT_ACC].map(|a| Some(ImuPort::I2c(imu_regs(a)))),
        calibration(),
    )
    .expect("backend");
    let e = be.check_devices(&h).expect_err("ankle missing");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    t.join().expect("node thread");
    let msg = e.to_string();
    assert!(
        msg.contains("ankle actuator") && msg.contains("0x69") && msg.contains("did not answer"),
        "{msg}"
    );
}

#[test]
fn imus_fill_their_blocks_bits_and_the_thigh_tilt() {
    let mut r = Rig::new(ActuatorMode::Servo);
    let c = JointCommand::torque(0.0);
    for _ in 0..4 {
        r.cycle(c, c);
    }
    let f = r.frame;
    for base in [ch::IMU_SHANK, ch::IMU_FOOT] {
        assert!((f.channels[base + ch::ACC_Z] - 9.81).abs() < 1e-5);
        assert_eq!(f.channels[base + ch::ACC_X], 0.0);
    }
    let t = ch::IMU_THIGH;
    assert!((f.channels[t + ch::ACC_X] - 3.36).abs() < 1e-5);
    assert!((f.channels[t + ch::ACC_Z] - 9.22).abs() < 1e-5);
    // This cycle's gyroscope x noise (4 % 3 = 1 LSB), in rad/s.
    assert!((f.channels[t + ch::GYRO_X] - 1.0 / bno055::GYR_LSB_PER_RAD_S).abs() < 1e-9);
    // Thigh tilt: atan2(3.36, 9.22) = 20.0°, positive = hip flexion.
    assert!(
        (f.thigh_tilt_rad.to_degrees() - 20.0).abs() < 0.05,
        "{}",
        f.thigh_tilt_rad.to_degrees()
    );
    assert_eq!(r.be.counters.imu_errors, 0);

    // The thigh chip resets (back in CONFIG mode): its bit clears, its block and the tilt are 0,
    // the error is counted, and no hardware-fault bit is raised.
    r.imus[1].set(reg::OPR_MODE, &[bno055::mode::CONFIG]);
    r.cycle(c, c);
    let f = r.frame;
    assert_eq!(f.valid & valid::IMU_THIGH, 0);
    assert_eq!(
        f.valid & (valid::IMU_SHANK | valid::IMU_FOOT),
        valid::IMU_SHANK | valid::IMU_FOOT
    );
    assert!(f.channels[t..t + 6].iter().all(|v| *v == 0.0));
    assert_eq!(f.thigh_tilt_rad, 0.0);
    assert_eq!(r.be.counters.imu_errors, 1);
    assert_eq!(r.be.hw_fault(), 0);

    // The foot IMU's bus fails: its bit clears, it counts; the thigh is still rejected.
    r.imus[2].fail_next(1);
    r.cycle(c, c);
    assert_eq!(r.frame.valid & (valid::IMU_THIGH | valid::IMU_FOOT), 0);
    assert_ne!(r.frame.valid & valid::IMU_SHANK, 0);
    assert_eq!(r.be.counters.imu_errors, 3);

    // Both recover.
    r.imus[1].set(reg::OPR_MODE, &[bno055::mode::ACCGYRO]);
    r.cycle(c, c);
    assert_eq!(r.frame.valid, valid::ALL_DEVICES);
    assert!((r.frame.thigh_tilt_rad.to_degrees() - 20.0).abs() < 0.05);

    // The shank chip freezes (no noise any more): stuck after bno055::STUCK_READS identical reads.
    let frozen = MemI2c::new();
    frozen.set(reg::SYS_STATUS, &bno055::RUNNING_STATUS);
    frozen.set(
        reg::ACC_DATA_X_LSB,
        &bno055::registers(UPRIGHT_ACC, [7, 7, 7]),
    );
    let mut be = rebuilt_with_shank(&r, frozen);
    let mut frame = SensorFrame::default();
    let mut bits = vec![];
    for _ in 0..bno055::STUCK_READS + 2 {
        be.sense(&mut frame);
        bits.push(frame.valid & valid::IMU_SHANK != 0);
    }
    let n = bno055::STUCK_READS as usize;
    assert!(bits[..n - 1].iter().all(|b| *b), "{bits:?}");
    assert!(bits[n - 1..].iter().all(|b| !*b), "{bits:?}");
    // The thigh and foot copies in this backend get no noise either: all three are stuck for
    // the last 3 reads.
    assert_eq!(be.counters.imu_errors, 9);
    let rep = be.report();
    assert_eq!(rep["imus"][0]["errors"], 3);
    assert_eq!(rep["imus"][0]["segment"], "shank");
    assert_eq!(
        rep["imus"][0]["last_error"],
        "reading invalid: BNO055 data stuck (identical register block)"
    );
}

/// A second backend on `r`'s bus whose shank IMU is `shank` (the other devices fresh copies).
fn rebuilt_with_shank(r: &Rig, shank: MemI2c) -> CanBackend<MemBus, MemI2c> {
    let h = hw(ActuatorMode::Servo);
    let enc = |c: u16| {
        let m = MemI2c::new();
        m.set(
            as5048b::REG_AGC,
            &as5048b::registers(c, 100, diag::OCF, 4000),
        );
        m
    };
    let amp = MemI2c::new();
    amp.set(strain_amp::REG_CH1_H, &strain_amp::pack(&[MID; 6]));
    CanBackend::with_devices(
        &h,
        r.hub.endpoint(),
        Some(enc(1000)),
        Some(enc(200)),
        amp,
        [
            Some(ImuPort::I2c(shank)),
            Some(ImuPort::I2c(imu_regs(THIGH_ACC))),
            Some(ImuPort::I2c(imu_regs(UPRIGHT_ACC))),
        ],
        calibration(),
    )
    .expect("backend")
}

#[test]
fn imu_config_and_devices_must_match() {
    let h = hw(ActuatorMode::Servo);
    let hub = MemHub::new();
    let e = CanBackend::with_devices(
        &h,
        hub.endpoint(),
        Some(MemI2c::new()),
        Some(MemI2c::new()),
        MemI2c::new(),
        [
            Some(ImuPort::I2c(MemI2c::new())),
            None,
            Some(ImuPort::I2c(MemI2c::new())),
        ],
        calibration(),
    )
    .err()
    .expect("thigh configured, no device");
    assert!(e.to_string().contains("thigh IMU"), "{e}");
    let mut no_imus = h.clone();
    no_imus.imu = Default::default();
    CanBackend::with_devices(
        &no_imus,
        hub.endpoint(),
        Some(MemI2c::new()),
        Some(MemI2c::new()),
        MemI2c::new(),
        [None, None, None],
        calibration(),
    )
    .expect("IMUs are optional");
}

#[test]
fn start_refused_when_an_imu_does_not_answer() {
    let h = hw(ActuatorMode::Servo);
    let hub = MemHub::new();
    let node_bus = hub.endpoint();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s2 = stop.clone();
    let h2 = h.clone();
    let t = std::thread::spawn(move || {
        let mut node = LegNode::new(&h2, node_bus, 1);
        while !s2.load(std::sync::atomic::Ordering::Relaxed) {
            node.poll();
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    });
    let enc = || {
        let m = MemI2c::new();
        m.set(as5048b::REG_AGC, &as5048b::registers(0, 0, diag::OCF, 0));
        m
    };
    let amp = MemI2c::new();
    amp.set(strain_amp::REG_CH1_H, &strain_amp::pack(&[MID; 6]));
    let mk = |thigh: MemI2c| {
        CanBackend::with_devices(
            &h,
            hub.endpoint(),
            Some(enc()),
            Some(enc()),
            amp.clone(),
            [
                Some(ImuPort::I2c(imu_regs(UPRIGHT_ACC))),
                Some(ImuPort::I2c(thigh)),
                Some(ImuPort::I2c(imu_regs(UPRIGHT_ACC))),
            ],
            calibration(),
        )
        .expect("backend")
    };
    // Something else answers at the thigh IMU's address.
    let other = imu_regs(THIGH_ACC);
    other.set(reg::CHIP_ID, &[0x55]);
    let e = mk(other).check_devices(&h).expect_err("wrong chip");
    let msg = e.to_string();
    assert!(
        msg.contains("thigh IMU (BNO055 at /dev/i2c-2 address 0x28) did not start")
            && msg.contains("CHIP_ID reads 0x55"),
        "{msg}"
    );
    // Nothing answers at all.
    let gone = imu_regs(THIGH_ACC);
    gone.fail_next(100);
    let msg = mk(gone).check_devices(&h).expect_err("absent").to_string();
    assert!(
        msg.contains("thigh IMU") && msg.contains("select page 0 (register 0x07) failed"),
        "{msg}"
    );
    // A chip that answers is configured by the check and then reads valid.
    let ok = imu_regs(THIGH_ACC);
    let mut be = mk(ok.clone());
    be.check_devices(&h).expect("all devices answer");
    assert_eq!(ok.get(reg::OPR_MODE), bno055::mode::ACCGYRO);
    assert_eq!(ok.get(reg::UNIT_SEL), bno055::UNIT_SEL_VALUE);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    t.join().expect("node thread");
}
