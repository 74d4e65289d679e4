//! hwio's Dephy backend (`osl_hwio::dephy_backend`) against the project's test double of the
//! vendor's library (`libfx_double.so`, the same C functions) and the simulated ActPacks behind it
//! (`osl-actpack-sim`, two ActPacks driven by the leg simulator, a process of their own). The I²C
//! side (load cell, encoders) runs on in-memory devices; the process-level run is the VM test.
//!
//! Checks: every validity bit, joint angles from the motor counts around the start-up zero, a
//! torque command reaching the ActPack as the current that gives that torque (sign and scale,
//! within 1 %), an impedance command as the ActPack's impedance mode with the right pull, the I²t
//! bit and a stalled stream faulting only that actuator (motor off) until they clear, and each
//! start-up refusal naming the device, with the devices already opened shut again; and no
//! allocation in the cycle's `sense` + `actuate` (the library's calls are on the backend's I/O
//! thread, not counted: the vendor's code is not ours to prove).

use std::io::{BufRead, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::time::Duration;

use osl_actpack::link;
use osl_config::RtConfig;
use osl_config::hw::HwCfg;
use osl_hwio::Backend;
use osl_hwio::dephy_backend::{self, DephyBackend, Prepared};
use osl_hwio::i2c_sensors::{self, ImuPort};
use osl_msgs::{JointCommand, SensorFrame, hw_fault, valid};
use osl_sensors::i2c::MemI2c;
use osl_sensors::loadcell::Calibration;
use osl_sensors::strain_amp::{self, MID};
use osl_system_tests::{Proc, bin_dir, tempdir, wait_for};

#[global_allocator]
static A: osl_rt::rt_alloc::RtAllocator = osl_rt::rt_alloc::RtAllocator;

const PAPER_TOML: &str = include_str!("../../rt-config/osl-paper-leg.toml");

fn calibration() -> Calibration {
    let t = "model = \"t\"\nserial = \"t\"\nexample = true\nmatrix = [[10,0,0,0,0,0],\
        [0,10,0,0,0,0],[0,0,-1000,0,0,0],[0,0,0,1,0,0],[0,0,0,0,1,0],[0,0,0,0,0,1]]\n";
    Calibration::parse(t, Path::new("t.toml")).expect("valid")
}

/// The simulated ActPacks and the config both sides read.
struct Rig {
    dir: tempfile::TempDir,
    config: PathBuf,
    cfg: RtConfig,
    /// Killed when the rig is dropped.
    _sim: Proc,
}

impl Rig {
    /// `osl-actpack-sim` on the paper leg's config with the ports in a temporary directory, the
    /// double as the library, and `args` for the simulated devices.
    fn start(args: &[&str]) -> Rig {
        let dir = tempdir();
        let d = dir.path();
        let lib = bin_dir().join("libfx_double.so");
        assert!(lib.is_file(), "{} not built", lib.display());
        let text = osl_system_tests::paper_leg_in(PAPER_TOML, d, &lib);
        let config = osl_system_tests::write_extending_config(d, "leg.toml", &text);
        let cfg = RtConfig::load(&config).expect("test config");
        let sim = osl_system_tests::start_actpack_sim(d, &config, args, Duration::from_secs(10));
        Rig {
            dir,
            config,
            cfg,
            _sim: sim,
        }
    }

    /// `[hw]` for the in-process backend: no joint encoders (angles from the motors), a short
    /// load-cell zero.
    fn hw(&self) -> HwCfg {
        let mut hw = self.cfg.hw.clone().expect("[hw]");
        hw.knee.encoder = None;
        hw.ankle.encoder = None;
        hw.loadcell.zero_samples = 3;
        hw
    }

    /// Start-up as `DephyBackend::open` does it, on in-memory I²C devices and the MIP IMUs
    /// the simulator serves on pseudo-terminals.
    fn open(&self, hw: &HwCfg) -> anyhow::Result<DephyBackend<MemI2c>> {
        self.open_with(hw, Default::default())
    }

    /// As [`Rig::open`], with the I/O thread's real-time settings `io_rt`.
    fn open_with(
        &self,
        hw: &HwCfg,
        io_rt: osl_rt::sched::RtRequest,
    ) -> anyhow::Result<DephyBackend<MemI2c>> {
        let d = hw.dephy.as_ref().expect("[hw.dephy]");
        let amp = MemI2c::new();
        amp.set(strain_amp::REG_CH1_H, &strain_amp::pack(&[MID; 6]));
        let mut imus = [None, None, None];
        for (slot, (seg, c)) in imus.iter_mut().zip(hw.imu.all()) {
            if let Some(c) = c {
                *slot = Some(ImuPort::Mip(Box::new(i2c_sensors::open_mip(hw, seg, c)?)));
            }
        }
        let mut pre = Prepared::new(hw, None, None, amp, imus, calibration())?;
        let angles = pre.check(hw)?;
        let mut lcfg = dephy_backend::link_cfg(d)?;
        lcfg.io_rt = io_rt;
        let opened = link::open(
            &dephy_backend::library_path(d, &self.config),
            &lcfg,
            dephy_backend::device_specs(hw)?,
        )?;
        pre.finish(hw, d, opened, &lcfg, angles)
    }

    fn control(&self, line: &str) {
        let mut s = UnixStream::connect(self.dir.path().join("control.sock")).expect("control");
        writeln!(s, "{line}").expect("send");
        let mut reply = String::new();
        std::io::BufReader::new(s)
            .read_line(&mut reply)
            .expect("reply");
        assert_eq!(reply.trim(), "ok", "{line}");
    }

    /// The device log so far.
    fn log(&self) -> Vec<serde_json::Value> {
        let t = std::fs::read_to_string(self.dir.path().join("sim.jsonl")).unwrap_or_default();
        t.lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    }

    /// The motor commands `device` received so far.
    fn commands(&self, device: &str) -> Vec<serde_json::Value> {
        self.log()
            .into_iter()
            .filter(|e| e["event"] == "motor_command" && e["device"] == device)
            .collect()
    }
}

/// Runs `n` 10 ms cycles with `cmd`, returning the last frame and the hardware-fault bits seen.
fn run(
    be: &mut DephyBackend<MemI2c>,
    n: usize,
    cmd: (JointCommand, JointCommand),
) -> (SensorFrame, Vec<u8>) {
    let mut frame = SensorFrame::default();
    let mut faults = Vec::with_capacity(n);
    for _ in 0..n {
        std::thread::sleep(Duration::from_millis(10));
        be.sense(&mut frame);
        be.actuate(&cmd.0, &cmd.1, 0.01);
        faults.push(be.hw_fault());
    }
    (frame, faults)
}

#[test]
fn torque_and_impedance_commands_reach_the_actpacks_with_sign_and_scale() {
    let rig = Rig::start(&[]);
    let hw = rig.hw();
    let mut be = rig.open(&hw).expect("start-up");
    // Standing still at first: the angles start at the configured start angles (0).
    let (frame, faults) = run(
        &mut be,
        30,
        (JointCommand::torque(0.0), JointCommand::torque(0.0)),
    );
    let want = valid::KNEE_ENCODER
        | valid::ANKLE_ENCODER
        | valid::IMU_SHANK
        | valid::IMU_THIGH
        | valid::IMU_FOOT
        | valid::LOADCELL;
    assert_eq!(frame.valid & want, want, "valid {:#x}", frame.valid);
    assert_eq!(faults.last(), Some(&0), "no fault: {faults:?}");
    // The ankle ActPack's IMU on the shank, upright: gravity on the shank's z.
    let acc_z = frame.channels[osl_msgs::ch::IMU_SHANK + osl_msgs::ch::ACC_Z];
    assert!(acc_z > 5.0, "shank acc z {acc_z}");
    // 12 Nm at the knee, -6 Nm at the ankle, as currents: I = τ / (41.5 · 0.1133 Nm/A).
    run(
        &mut be,
        20,
        (JointCommand::torque(12.0), JointCommand::torque(-6.0)),
    );
    for (dev, tau) in [("knee", 12.0), ("ankle", -6.0)] {
        let last = rig.commands(dev).last().cloned().expect("commands");
        assert_eq!(last["controller"], 2, "{dev}: current mode: {last}");
        let ma = last["value"].as_f64().expect("value");
        let want_ma = tau / (41.5 * 0.1133) * 1e3;
        assert!(
            (ma - want_ma).abs() <= 1.0,
            "{dev}: {ma} mA, want {want_ma}"
        );
        let applied = last["torque_nm"].as_f64().expect("torque");
        assert!(
            (applied - tau).abs() <= 0.01 * tau.abs(),
            "{dev}: the double applied {applied} Nm for {tau} Nm"
        );
    }
    // An impedance pull towards 0.4 rad: the ActPack's impedance mode, torque towards it.
    let pull = JointCommand::impedance(0.4, 0.0, 60.0, 2.0, 0.0);
    let (frame, _) = run(&mut be, 5, (pull, JointCommand::torque(0.0)));
    let knee = rig.commands("knee");
    let last = knee.last().expect("commands");
    assert_eq!(last["controller"], 3, "impedance mode: {last}");
    let gains = rig
        .log()
        .into_iter()
        .rfind(|e| e["event"] == "gains" && e["device"] == "knee")
        .expect("gains sent");
    assert!(
        gains["k"].as_u64() > Some(0) && gains["b"].as_u64() > Some(0),
        "{gains}"
    );
    let theta = f64::from(frame.knee_pos());
    let applied = last["torque_nm"].as_f64().expect("torque");
    let expect = 60.0 * (0.4 - theta) - 2.0 * f64::from(frame.knee_vel());
    assert!(
        applied * expect > 0.0 && (applied - expect).abs() < 0.25 * expect.abs() + 1.0,
        "impedance torque {applied} Nm at θ = {theta:.3}, expected about {expect:.2}"
    );
    // The negative control of the sign: the same pull from the other side pushes the other way.
    let push = JointCommand::impedance(-0.4, 0.0, 60.0, 2.0, 0.0);
    run(&mut be, 5, (push, JointCommand::torque(0.0)));
    let applied = rig.commands("knee").last().expect("commands")["torque_nm"]
        .as_f64()
        .expect("torque");
    assert!(applied < 0.0, "a pull to -0.4 rad gave {applied} Nm");
    drop(be);
    // Shut on drop: motor off, streaming stopped, closed.
    let ok = wait_for(Duration::from_secs(2), || {
        let log = rig.log();
        let has = |ev: &str, dev: &str| log.iter().any(|e| e["event"] == ev && e["device"] == dev);
        (has("close", "knee") && has("close", "ankle") && has("stream_stop", "knee")).then_some(())
    });
    assert!(ok.is_some(), "devices not shut on drop");
    let off = rig.commands("knee").last().cloned().expect("commands");
    assert_eq!(off["controller"], 4, "motor off last: {off}");
}

#[test]
fn an_i2t_bit_or_a_stalled_stream_faults_that_actuator_until_it_clears() {
    let rig = Rig::start(&[]);
    let hw = rig.hw();
    let mut be = rig.open(&hw).expect("start-up");
    let hold = (JointCommand::torque(5.0), JointCommand::torque(5.0));
    let (_, f) = run(&mut be, 20, hold);
    assert_eq!(f.last(), Some(&0));
    rig.control("i2t knee 1");
    let (_, f) = run(&mut be, 20, hold);
    assert!(
        f.iter().any(|b| b & hw_fault::KNEE_ACTUATOR != 0),
        "I²t on the knee not reported: {f:?}"
    );
    assert!(
        f.iter().all(|b| b & hw_fault::ANKLE_ACTUATOR == 0),
        "the ankle is healthy: {f:?}"
    );
    let last = rig.commands("knee").last().cloned().expect("commands");
    assert_eq!(last["controller"], 4, "faulted knee gets motor off: {last}");
    let ankle = rig.commands("ankle").last().cloned().expect("commands");
    assert_eq!(
        ankle["controller"], 2,
        "the ankle still gets current: {ankle}"
    );
    rig.control("i2t knee 0");
    let (_, f) = run(&mut be, 20, hold);
    assert_eq!(f.last(), Some(&0), "cleared: {f:?}");
    assert_eq!(
        rig.commands("knee").last().expect("commands")["controller"],
        2
    );
    // A stream that stops: stale after stale_ms, the same reaction.
    rig.control("stall ankle 1");
    let (_, f) = run(&mut be, 20, hold);
    assert_eq!(
        f.last().map(|b| b & hw_fault::ANKLE_ACTUATOR),
        Some(hw_fault::ANKLE_ACTUATOR),
        "stale ankle: {f:?}"
    );
    assert!(be.counters.stale_joint_cycles > 0);
    rig.control("stall ankle 0");
    let (_, f) = run(&mut be, 20, hold);
    assert_eq!(f.last(), Some(&0), "fresh again: {f:?}");
    // Too hot and a flat battery are faults of their own.
    rig.control("temp knee 85");
    let (_, f) = run(&mut be, 5, hold);
    assert_ne!(f.last().copied().unwrap_or(0) & hw_fault::KNEE_ACTUATOR, 0);
    assert_eq!(be.counters.temperature_faults, 1);
    rig.control("temp knee 30");
    rig.control("batt 15000");
    let (_, f) = run(&mut be, 5, hold);
    let both = hw_fault::KNEE_ACTUATOR | hw_fault::ANKLE_ACTUATOR;
    assert_eq!(f.last().copied().unwrap_or(0) & both, both, "{f:?}");
    assert_eq!(be.counters.i2t_faults, 1);
}

#[test]
fn start_up_refusals_name_the_device_and_shut_what_was_opened() {
    // The library missing.
    let rig = Rig::start(&[]);
    let mut hw = rig.hw();
    hw.dephy.as_mut().expect("dephy").library = "no-such-dir/libfx_plan_stack.so".into();
    let e = rig.open(&hw).err().expect("refused").to_string();
    assert!(
        e.contains("no-such-dir/libfx_plan_stack.so") && e.contains("cannot load"),
        "{e}"
    );
    // A library of another firmware than the config's.
    let mut hw = rig.hw();
    hw.dephy.as_mut().expect("dephy").firmware = "10.6.0".into();
    let e = rig.open(&hw).err().expect("refused").to_string();
    assert!(
        e.contains("build for firmware 10.5.0") && e.contains("10.6.0"),
        "{e}"
    );
    // Nothing was opened by either.
    assert!(
        !rig.log().iter().any(|e| e["event"] == "open"),
        "opened before the library was accepted"
    );
    drop(rig);

    let port = |rig: &Rig, dev: &str| {
        rig.dir
            .path()
            .join(format!("{dev}.sock"))
            .display()
            .to_string()
    };
    let cases: [(&[&str], &str, &str); 3] = [
        (&["--firmware", "knee=9.1.0"], "knee", "runs firmware 9.1.0"),
        (
            &["--omit-label", "mot_cur"],
            "knee",
            "no data label \"mot_cur\"",
        ),
        (&["--silent", "ankle"], "ankle", "did not answer"),
    ];
    for (args, dev, what) in cases {
        let rig = Rig::start(args);
        let e = rig.open(&rig.hw()).err().expect("refused").to_string();
        let named = format!("{dev} ActPack on {}", port(&rig, dev));
        assert!(e.contains(&named) && e.contains(what), "{args:?}: {e}");
        if dev == "ankle" {
            // The knee was open and streaming: shut again (the device logs it a moment later).
            let shut = wait_for(Duration::from_secs(2), || {
                let log = rig.log();
                let knee = |ev: &str| {
                    log.iter()
                        .any(|e| e["event"] == ev && e["device"] == "knee")
                };
                (knee("stream_start") && knee("close")).then_some(())
            });
            assert!(shut.is_some(), "knee not shut: {:?}", rig.log());
        }
    }
}

#[test]
fn the_dephy_cycle_does_not_allocate() {
    use osl_rt::rt_alloc::thread_counts;
    let rig = Rig::start(&[]);
    let hw = rig.hw();
    let mut be = rig.open(&hw).expect("start-up");
    let swing = JointCommand::impedance(0.3, 0.5, 80.0, 3.0, 1.0);
    let damp = JointCommand::impedance(0.0, 0.0, 0.0, 2.0, 0.0);
    let mut frame = SensorFrame::default();
    let mut cycle = |be: &mut DephyBackend<MemI2c>, i: usize| {
        let (k, a) = if i % 40 < 20 {
            (JointCommand::torque(8.0), JointCommand::torque(-4.0))
        } else {
            (swing, damp)
        };
        be.sense(&mut frame);
        be.actuate(&k, &a, 0.01);
        let _ = be.hw_fault();
    };
    for i in 0..30 {
        cycle(&mut be, i);
        std::thread::sleep(Duration::from_millis(10));
    }
    let (mut sys, mut pool) = (0, 0);
    for i in 0..300 {
        // The fault paths too: an I²t fault and a stalled stream for a while.
        match i {
            100 => rig.control("i2t knee 1"),
            140 => rig.control("i2t knee 0"),
            200 => rig.control("stall ankle 1"),
            240 => rig.control("stall ankle 0"),
            // And the MIP IMUs' paths: attitude not valid, corrupted and stalled streams.
            50 => rig.control("mip thigh orientation_invalid 1"),
            80 => rig.control("mip thigh orientation_invalid 0"),
            150 => rig.control("mip thigh corrupt 3"),
            260 => rig.control("mip foot stall 1"),
            285 => rig.control("mip foot stall 0"),
            _ => {}
        }
        let (s0, p0) = thread_counts();
        cycle(&mut be, i);
        let (s1, p1) = thread_counts();
        sys += s1 - s0;
        pool += p1 - p0;
        std::thread::sleep(Duration::from_millis(10));
    }
    let c = be.counters;
    assert!(
        c.i2t_faults >= 1 && c.stale_joint_cycles > 0,
        "fault paths exercised: {c:?}"
    );
    let imus = be.report()["imus"].clone();
    assert!(
        imus[0]["tilt_from_accelerometer"].as_u64() > Some(0)
            && imus[0]["bad_checksums"].as_u64() >= Some(3)
            && imus[1]["stale_cycles"].as_u64() > Some(0),
        "MIP fault paths exercised: {imus}"
    );
    assert_eq!(
        (sys, pool),
        (0, 0),
        "allocations in sense/actuate (system, pool)"
    );
}

/// The MIP IMUs (thigh, foot) of the paper leg through hwio's sensors: both blocks valid with
/// gravity on z, the thigh tilt from the attitude (the accelerometer only while the attitude is
/// not valid, counted), a stalled IMU clearing only its own bit (no hardware fault), and a silent
/// one refused at start-up naming the segment and the port.
#[test]
fn mip_imus_fill_thigh_and_foot_and_the_tilt_follows_the_attitude() {
    use osl_msgs::ch;
    let rig = Rig::start(&[]);
    let hw = rig.hw();
    let mut be = rig.open(&hw).expect("start-up");
    let still = (JointCommand::torque(0.0), JointCommand::torque(0.0));
    let (frame, faults) = run(&mut be, 30, still);
    let both = valid::IMU_THIGH | valid::IMU_FOOT;
    assert_eq!(frame.valid & both, both, "valid {:#x}", frame.valid);
    for base in [ch::IMU_THIGH, ch::IMU_FOOT] {
        let acc = &frame.channels[base + ch::ACC_X..=base + ch::ACC_Z];
        let g = acc.iter().map(|a| a * a).sum::<f32>().sqrt();
        assert!(
            (g - 9.81).abs() < 2.0 && acc[2] > 5.0,
            "block {base}: acc {acc:?}"
        );
    }
    assert!(frame.thigh_tilt_rad.is_finite() && frame.thigh_tilt_rad.abs() < 1.0);
    assert_eq!(faults.last(), Some(&0));
    // The report lists the configured IMUs in order: thigh, then foot (no [hw.imu.shank]).
    let imu = |be: &DephyBackend<MemI2c>, i: usize, k: &str| be.report()["imus"][i][k].clone();
    assert_eq!(
        (imu(&be, 0, "segment"), imu(&be, 1, "segment")),
        ("thigh".into(), "foot".into())
    );
    assert_eq!(imu(&be, 0, "kind"), "mip");
    assert!(imu(&be, 0, "orientations").as_u64() > Some(10));
    assert_eq!(
        imu(&be, 0, "tilt_from_accelerometer"),
        0,
        "the attitude was valid"
    );
    // The filter's attitude not valid: the tilt falls back to the accelerometer, the block stays.
    rig.control("mip thigh orientation_invalid 1");
    let (frame, _) = run(&mut be, 20, still);
    assert_ne!(frame.valid & valid::IMU_THIGH, 0);
    let fell_back = imu(&be, 0, "tilt_from_accelerometer")
        .as_u64()
        .expect("count");
    assert!(fell_back >= 10, "{fell_back} cycles from the accelerometer");
    rig.control("mip thigh orientation_invalid 0");
    run(&mut be, 10, still);
    let after = imu(&be, 0, "tilt_from_accelerometer")
        .as_u64()
        .expect("count");
    let (_, _) = run(&mut be, 10, still);
    assert_eq!(
        imu(&be, 0, "tilt_from_accelerometer").as_u64(),
        Some(after),
        "back on the attitude"
    );
    // A stalled foot IMU: its bit clears within a few cycles, the thigh's stays, no hw fault.
    rig.control("mip foot stall 1");
    let mut cleared = None;
    let mut frame = SensorFrame::default();
    for i in 0..20 {
        std::thread::sleep(Duration::from_millis(10));
        be.sense(&mut frame);
        be.actuate(&still.0, &still.1, 0.01);
        assert_eq!(be.hw_fault(), 0, "an IMU raises no hardware fault");
        if frame.valid & valid::IMU_FOOT == 0 {
            cleared = Some(i);
            break;
        }
    }
    assert!(
        cleared.is_some_and(|i| i <= 6),
        "foot bit cleared at cycle {cleared:?}"
    );
    assert_ne!(
        frame.valid & valid::IMU_THIGH,
        0,
        "the thigh IMU is healthy"
    );
    rig.control("mip foot stall 0");
    let (frame, _) = run(&mut be, 10, still);
    assert_ne!(
        frame.valid & valid::IMU_FOOT,
        0,
        "the foot IMU streams again"
    );
    drop(be);
    drop(rig);

    // A silent IMU is refused at start-up, naming the segment and its port.
    let rig = Rig::start(&["--silent-imu", "thigh"]);
    let e = rig.open(&rig.hw()).err().expect("refused").to_string();
    let port = rig.dir.path().join("thigh.pty").display().to_string();
    assert!(
        e.contains("thigh IMU") && e.contains(&port) && e.contains("no answer"),
        "{e}"
    );
}

/// The threads of this process named `name`: (tid, scheduling policy, priority).
fn threads_named(name: &str) -> Vec<(i32, i32, i32)> {
    let tasks = std::fs::read_dir("/proc/self/task").expect("own threads");
    tasks
        .filter_map(|t| t.ok()?.file_name().to_str()?.parse::<i32>().ok())
        .filter(|tid| {
            std::fs::read_to_string(format!("/proc/self/task/{tid}/comm"))
                .is_ok_and(|c| c.trim() == name)
        })
        .map(|tid| {
            let mut p = libc::sched_param { sched_priority: 0 };
            // SAFETY: queries of a thread of this process into a valid sched_param.
            let (pol, _) = unsafe {
                (
                    libc::sched_getscheduler(tid),
                    libc::sched_getparam(tid, &mut p),
                )
            };
            (tid, pol, p.sched_priority)
        })
        .collect()
}

/// The ActPack I/O thread runs one FIFO priority below hwio's cycle when hwio has one (else it
/// would wait behind every ordinary thread with the cycle's commands), and normally otherwise.
#[test]
fn the_io_thread_follows_hwios_real_time_settings() {
    // The mapping from hwio's [[process]] entry.
    let rig = Rig::start(&[]);
    let text = std::fs::read_to_string(&rig.config).expect("config");
    let at = text.find("name = \"osl-hwio\"").expect("hwio entry");
    let rt = at + text[at..].find("rt = {}").expect("hwio's rt table");
    let mut with_rt = text.clone();
    with_rt.replace_range(
        rt..rt + "rt = {}".len(),
        "rt = { fifo_priority = 80, cpus = [1] }",
    );
    let cfg = RtConfig::parse(&with_rt, &rig.config).expect("config with rt");
    let r = dephy_backend::io_rt(&cfg, "osl-hwio");
    assert_eq!(
        (r.fifo_priority, r.cpus.as_slice(), r.lock_memory),
        (Some(79), &[1][..], false)
    );
    let plain = dephy_backend::io_rt(&rig.cfg, "osl-hwio");
    assert_eq!(
        plain,
        osl_rt::sched::RtRequest::default(),
        "the shipped rt = {{}}"
    );
    // The thread itself, at FIFO 10.
    let hw = rig.hw();
    let rt = osl_rt::sched::RtRequest {
        fifo_priority: Some(10),
        ..Default::default()
    };
    let be = rig.open_with(&hw, rt).expect("start-up");
    let fifo: Vec<_> = threads_named("osl-actpack-io")
        .into_iter()
        .filter(|t| t.1 == libc::SCHED_FIFO)
        .collect();
    assert_eq!(fifo.len(), 1, "one FIFO I/O thread: {fifo:?}");
    assert_eq!(fifo[0].2, 10, "at the priority asked");
    drop(be);
    let left = threads_named("osl-actpack-io")
        .into_iter()
        .filter(|t| t.1 == libc::SCHED_FIFO)
        .count();
    assert_eq!(left, 0, "the I/O thread ends with the backend");
}
