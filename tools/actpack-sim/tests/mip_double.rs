//! `osl-actpack-sim`'s simulated 3DM-GX5-25s through the real MIP driver
//! (`osl_sensors::mip::MipImu`, the one hwio uses) on the ptys the simulator links from the
//! config's ports: set-up, the streams' values through non-identity mountings, the thigh's
//! attitude, the fault controls (stall, silence, invalid orientation, corruption), the commands
//! in the event log and the report, a silent IMU refused at open, and a port the simulator must
//! not replace.
//!
//! Each test starts its own simulator in a temporary directory; they run one at a time (a lock)
//! because they read at the 10 ms cycle and the machine may be small and loaded. Timing checks
//! count cycles, not milliseconds, with room for a descheduled simulator.

mod common;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use osl_rt::clock::now_ns;
use osl_sensors::mip::{MipError, MipImu, MipImuCfg, Mounting, Reading};
use osl_sensors::{SensorDevice, SensorError};
use serde_json::Value;

const G: f32 = 9.806_65;
/// Chip axes → thigh: a rotation with no axis left in place (segment x = chip z, y = chip x,
/// z = chip y), so that a wrong conversion in the simulator puts gravity on the wrong axis.
const THIGH_MOUNTING: &str = "[[0, 0, 1], [1, 0, 0], [0, 1, 0]]";
/// Chip axes → foot: 90° about z.
const FOOT_MOUNTING: &str = "[[0, -1, 0], [1, 0, 0], [0, 0, 1]]";

fn serial() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(PoisonError::into_inner)
}

/// The paper leg's config with every port in `dir`.
fn write_config(dir: &Path) -> PathBuf {
    let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/osl-paper-leg.toml");
    let base = base.canonicalize().expect("rt-config/osl-paper-leg.toml");
    let p = |n: &str| dir.join(n).display().to_string();
    let cfg = dir.join("leg.toml");
    std::fs::write(
        &cfg,
        format!(
            "extends = {:?}\n\n[hw.knee.actpack]\nport = {:?}\n\n\
             [hw.ankle.actpack]\nport = {:?}\n\n\
             [hw.imu.thigh]\nport = {:?}\nmounting = {THIGH_MOUNTING}\n\n\
             [hw.imu.foot]\nport = {:?}\nmounting = {FOOT_MOUNTING}\n",
            base.display().to_string(),
            p("knee.sock"),
            p("ankle.sock"),
            p("thigh-imu"),
            p("foot-imu"),
        ),
    )
    .expect("write config");
    cfg
}

/// A running `osl-actpack-sim`; killed on drop.
struct Sim {
    child: Option<Child>,
    dir: tempfile::TempDir,
    cfg: PathBuf,
    log: PathBuf,
    control: PathBuf,
    report: PathBuf,
    /// CLOCK_MONOTONIC of the simulator's start (its `ready` event), ns.
    t0_ns: u64,
}

/// The demo circuit's user stands this long from the start (then walks), s.
const STANDING_S: f64 = 2.0;

impl Sim {
    fn command(dir: &Path, cfg: &Path, args: &[&str]) -> Command {
        let mut c = Command::new(env!("CARGO_BIN_EXE_osl-actpack-sim"));
        c.arg("--config")
            .arg(cfg)
            .arg("--log")
            .arg(dir.join("events.jsonl"))
            .arg("--control")
            .arg(dir.join("control.sock"))
            .arg("--report")
            .arg(dir.join("report.json"))
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null());
        c
    }

    fn start(args: &[&str]) -> Sim {
        let dir = tempfile::Builder::new()
            .prefix("mip")
            .tempdir()
            .expect("tempdir");
        let cfg = write_config(dir.path());
        let child = Sim::command(dir.path(), &cfg, args)
            .stderr(Stdio::null())
            .spawn()
            .expect("start osl-actpack-sim");
        let d = dir.path().to_path_buf();
        let mut sim = Sim {
            child: Some(child),
            dir,
            cfg,
            log: d.join("events.jsonl"),
            control: d.join("control.sock"),
            report: d.join("report.json"),
            t0_ns: 0,
        };
        match sim.wait_event(Duration::from_secs(20), |e| e["event"] == "ready") {
            Some(e) => sim.t0_ns = e["mono_ns"].as_u64().expect("ready has mono_ns"),
            None => {
                let status = sim.child.as_mut().and_then(|c| c.try_wait().ok().flatten());
                panic!("osl-actpack-sim did not get ready in 20 s (exit: {status:?})");
            }
        }
        sim
    }

    fn port(&self, seg: &str) -> PathBuf {
        self.dir.path().join(format!("{seg}-imu"))
    }

    /// The driver's configuration for `seg`, with the config's mounting.
    fn imu_cfg(&self, seg: &str, orientation: bool) -> MipImuCfg {
        let cfg = osl_config::RtConfig::load(&self.cfg).expect("the test config loads");
        let hw = cfg.hw.expect("[hw]");
        let c = if seg == "thigh" {
            hw.imu.thigh
        } else {
            hw.imu.foot
        }
        .expect("a MIP IMU");
        MipImuCfg {
            baud: 921_600,
            rate_hz: 250,
            mounting: Mounting::new(c.mounting.map(|r| r.map(|x| x as f32))).expect("rotation"),
            // Set-up is fast; a loaded machine may still deschedule the simulator a while.
            command_timeout_ms: 1000,
            orientation,
            ..MipImuCfg::new(if seg == "thigh" {
                "thigh_imu"
            } else {
                "foot_imu"
            })
        }
    }

    fn open(&self, seg: &str, orientation: bool) -> MipImu {
        MipImu::open(&self.port(seg), self.imu_cfg(seg, orientation))
            .unwrap_or_else(|e| panic!("opening the {seg} IMU: {e}"))
    }

    fn events(&self) -> Vec<Value> {
        common::events(&self.log)
    }

    fn wait_event(&self, timeout: Duration, pred: impl Fn(&Value) -> bool) -> Option<Value> {
        common::wait_event(&self.log, timeout, pred)
    }

    fn control(&self, line: &str) -> String {
        common::control(&self.control, line)
    }

    /// SIGTERM, wait, and the report.
    fn stop(&mut self) -> Value {
        let mut c = self.child.take().expect("running");
        // SAFETY: a signal to our own child.
        unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        let st = c.wait().expect("wait osl-actpack-sim");
        assert!(st.success(), "osl-actpack-sim exited with {st}");
        let text = std::fs::read_to_string(&self.report).expect("report written on SIGTERM");
        serde_json::from_str(&text).expect("report is JSON")
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

type Cycle = Result<Reading, SensorError>;

/// `n` cycles of 10 ms.
fn cycles(imu: &mut MipImu, n: usize) -> Vec<Cycle> {
    (0..n)
        .map(|_| {
            std::thread::sleep(Duration::from_millis(10));
            imu.read(0)
        })
        .collect()
}

/// Cycles of 10 ms until `done` accepts one: that cycle and the number of cycles it took;
/// panics after `max`.
fn first(
    imu: &mut MipImu,
    max: usize,
    what: &str,
    done: impl Fn(&Cycle) -> bool,
) -> (Cycle, usize) {
    let mut last = None;
    for i in 1..=max {
        std::thread::sleep(Duration::from_millis(10));
        let r = imu.read(0);
        if done(&r) {
            return (r, i);
        }
        last = Some(r);
    }
    panic!("{what}: not within {max} cycles; last {last:?}");
}

/// As [`first`], the number of cycles only.
fn until(imu: &mut MipImu, max: usize, what: &str, done: impl Fn(&Cycle) -> bool) -> usize {
    first(imu, max, what, done).1
}

fn fresh(r: &Cycle) -> bool {
    matches!(r, Ok(x) if x.age_cycles == 0)
}

fn norm(v: [f32; 3]) -> f32 {
    v.iter().map(|x| x * x).sum::<f32>().sqrt()
}

fn imu_entry<'a>(report: &'a Value, seg: &str) -> &'a Value {
    report["imus"]
        .as_array()
        .expect("imus in the report")
        .iter()
        .find(|m| m["segment"] == seg)
        .unwrap_or_else(|| panic!("no {seg} IMU in the report: {report}"))
}

/// Both IMUs open through the driver and stream about 1 g in their segment frames; the thigh's
/// attitude gives the tilt its accelerometer gives (the user stands: no acceleration of its own).
/// The log has each set-up command once, and the report counts the packets.
#[test]
fn both_imus_stream_gravity_and_the_thigh_its_tilt() {
    let _g = serial();
    let mut sim = Sim::start(&[]);
    for seg in ["thigh", "foot"] {
        let link = std::fs::read_link(sim.port(seg)).expect("the port is a symlink");
        assert!(link.starts_with("/dev/pts"), "{seg}: {}", link.display());
    }
    let mut thigh = sim.open("thigh", true);
    let mut foot = sim.open("foot", false);
    assert_eq!((thigh.base_rate_hz(), foot.base_rate_hz()), (500, 500));
    // Interleaved, as hwio reads them: one cycle reads both.
    let mut seen: [Vec<Cycle>; 2] = [Vec::new(), Vec::new()];
    // Seconds since the simulator started, per cycle: the user stands for the first 2 s.
    let mut sim_s = Vec::new();
    for _ in 0..100 {
        std::thread::sleep(Duration::from_millis(10));
        seen[0].push(thigh.read(0));
        seen[1].push(foot.read(0));
        sim_s.push(now_ns().saturating_sub(sim.t0_ns) as f64 * 1e-9);
    }
    // The values are checked on the cycles before the simulated user starts walking (all of
    // them unless the machine was slow to start the simulator or open the ports).
    let standing: Vec<bool> = sim_s.iter().map(|t| *t < STANDING_S - 0.1).collect();
    let n_standing = standing.iter().filter(|s| **s).count();
    assert!(
        n_standing >= 20,
        "only {n_standing} cycles before the user walks ({:.2} s after the start at the first)",
        sim_s[0]
    );
    for (seg, rs) in ["thigh", "foot"].iter().zip(&seen) {
        let n_ok = rs.iter().filter(|r| r.is_ok()).count();
        let n_fresh = rs.iter().filter(|r| fresh(r)).count();
        // At 250 Hz each 10 ms cycle brings 2-3 packets; a held sample (age 1-2) is still a
        // reading. Allow a few stale cycles for a descheduled simulator.
        assert!(n_ok >= 85, "{seg}: {n_ok} of 100 cycles valid: {rs:?}");
        assert!(n_fresh >= 50, "{seg}: {n_fresh} of 100 cycles fresh");
        let ok: Vec<&Reading> = rs
            .iter()
            .zip(&standing)
            .filter_map(|(r, s)| r.as_ref().ok().filter(|_| *s))
            .collect();
        let g = ok.iter().map(|r| norm(r.acc_m_s2)).sum::<f32>() / ok.len() as f32;
        // Upright: gravity on the segment's +z after the mounting (thigh and foot near their
        // zero while standing), so both chip-axis conversions are the right way round.
        let z = ok.iter().map(|r| r.acc_m_s2[2]).sum::<f32>() / ok.len() as f32;
        eprintln!(
            "{seg}: {n_ok} valid, {n_fresh} fresh of 100 cycles; standing: {} readings, mean \
             |acc| {g:.3}, acc z {z:.3}",
            ok.len()
        );
        assert!((g - G).abs() < 0.15 * G, "{seg}: mean |acc| {g}");
        assert!(z > 0.7 * G, "{seg}: mean acc z {z}");
    }
    let ok: Vec<&Reading> = seen[0].iter().filter_map(|r| r.as_ref().ok()).collect();
    assert!(
        ok.iter().filter(|r| r.up.is_some()).count() >= ok.len() * 9 / 10,
        "the thigh's up in most readings: {ok:?}"
    );
    let with_up: Vec<(f32, f32)> = seen[0]
        .iter()
        .zip(&standing)
        .filter_map(|(r, s)| {
            let u = r.as_ref().ok().filter(|_| *s)?.up?;
            assert!((norm(u) - 1.0).abs() < 1e-3, "{u:?}");
            let a = r.as_ref().ok()?.acc_m_s2;
            Some((u[0].atan2(u[2]), a[0].atan2(a[2])))
        })
        .collect();
    assert!(!with_up.is_empty(), "no standing reading with up");
    let n = with_up.len() as f32;
    let tilt_up = with_up.iter().map(|t| t.0).sum::<f32>() / n;
    let tilt_acc = with_up.iter().map(|t| t.1).sum::<f32>() / n;
    // The attitude comes from the simulator's thigh tilt, the accelerometer from its thigh
    // kinematics: independent paths that agree on a still thigh (sensor noise and bias aside).
    assert!(
        (tilt_up - tilt_acc).abs() < 0.1 && tilt_up.abs() < 0.6,
        "tilt from up {tilt_up}, from acc {tilt_acc}"
    );
    eprintln!(
        "thigh: tilt from up {tilt_up:.4} rad, from acc {tilt_acc:.4} rad over {} readings",
        with_up.len()
    );
    assert!(
        seen[1]
            .iter()
            .filter_map(|r| r.as_ref().ok())
            .all(|r| r.up.is_none()),
        "no orientation asked of the foot"
    );
    drop((thigh, foot));

    let report = sim.stop();
    for seg in ["thigh", "foot"] {
        assert!(
            std::fs::symlink_metadata(sim.port(seg)).is_err(),
            "{seg}: the symlink is removed on exit"
        );
    }
    let (t, f) = (imu_entry(&report, "thigh"), imu_entry(&report, "foot"));
    assert_eq!(t["port"], sim.port("thigh").display().to_string());
    assert_eq!(
        (t["commands"].as_u64(), f["commands"].as_u64()),
        (Some(9), Some(6))
    );
    assert_eq!(
        (
            t["imu_decimation"].as_u64(),
            t["filter_decimation"].as_u64()
        ),
        (Some(2), Some(2))
    );
    assert_eq!(
        (
            f["imu_decimation"].as_u64(),
            f["filter_decimation"].as_u64()
        ),
        (Some(2), None)
    );
    // About 1 s at 250 Hz, and more while the simulator runs on to the stop.
    for m in [t, f] {
        assert!(m["sensor_packets_sent"].as_u64() > Some(200), "{m}");
        assert_eq!(m["corrupted_sent"], 0);
        assert!(m["dropped"].is_u64());
    }
    assert!(t["filter_packets_sent"].as_u64() > Some(200), "{t}");
    assert_eq!(f["filter_packets_sent"], 0);
    let cmds = |dev: &str| -> Vec<(u64, u64, u64)> {
        sim.events()
            .iter()
            .filter(|e| e["device"] == dev && e["event"] == "mip_command")
            .map(|e| {
                let n = |k: &str| e[k].as_u64().unwrap_or(999);
                (n("set"), n("descriptor"), n("code"))
            })
            .collect()
    };
    assert_eq!(
        cmds("thigh_imu"),
        [
            (0x01, 0x01, 0),
            (0x01, 0x02, 0),
            (0x0C, 0x06, 0),
            (0x0C, 0x08, 0),
            (0x0C, 0x11, 0),
            (0x0C, 0x0B, 0),
            (0x0C, 0x0A, 0),
            (0x0C, 0x11, 0),
            (0x01, 0x06, 0),
        ]
    );
    assert_eq!(cmds("foot_imu").len(), 6);
    let per_device = sim
        .events()
        .iter()
        .filter(|e| e["device"] == "thigh_imu")
        .count();
    assert!(
        per_device < 20,
        "no event per packet: {per_device} thigh events"
    );
}

/// `stall` stops the stream while commands are still answered: the driver's staleness rule
/// (3 empty cycles) fires, and the stream comes back. `silent` also ignores commands.
#[test]
fn stall_and_silence_go_stale_and_recover() {
    let _g = serial();
    let sim = Sim::start(&[]);
    let mut foot = sim.open("foot", false);
    until(&mut foot, 100, "first sample", fresh);
    assert_eq!(sim.control("mip foot stall 1"), "ok");
    // Packets already on their way may make one more cycle fresh; then 3 empty ones.
    let (r, n) = first(&mut foot, 8, "stale after a stall", |r| r.is_err());
    assert_eq!(
        r.err(),
        Some(SensorError::NotResponding(3)),
        "after {n} cycles"
    );
    assert!(n <= 5, "stale after {n} cycles");
    assert!(
        cycles(&mut foot, 5).iter().all(|r| r.is_err()),
        "nothing while stalled"
    );
    assert_eq!(sim.control("mip foot stall 0"), "ok");
    until(&mut foot, 100, "streaming again", fresh);

    assert_eq!(sim.control("mip foot silent 1"), "ok");
    until(&mut foot, 10, "stale while silent", |r| {
        matches!(r, Err(SensorError::NotResponding(_)))
    });
    // Set to Idle goes unanswered (and ignored: the stream resumes with the silence).
    let t = Instant::now();
    assert!(matches!(foot.stop(), Err(MipError::Timeout { .. })));
    assert!(
        t.elapsed() >= Duration::from_millis(900),
        "waited for the answer"
    );
    assert_eq!(sim.control("mip foot silent 0"), "ok");
    until(&mut foot, 100, "streaming after the silence", fresh);
    let e = sim.wait_event(Duration::from_secs(1), |e| {
        e["device"] == "foot_imu" && e["event"] == "mip_command" && e["answered"] == false
    });
    assert_eq!(
        e.expect("the ignored Set to Idle is logged")["descriptor"],
        0x02
    );
    assert!(
        sim.control("mip shank stall 1").starts_with("error"),
        "no shank MIP IMU"
    );
    assert!(
        sim.events().iter().any(|e| e["event"] == "mip_fault"
            && e["device"] == "foot_imu"
            && e["fault"] == "stall"
            && e["value"] == 1),
        "fault changes are logged"
    );
}

/// `orientation_invalid` empties the thigh's `up` while its acc stays valid; `corrupt 5` costs
/// exactly 5 bad checksums and no reading.
#[test]
fn invalid_orientation_and_corrupted_packets() {
    let _g = serial();
    let mut sim = Sim::start(&[]);
    let mut thigh = sim.open("thigh", true);
    until(
        &mut thigh,
        100,
        "an attitude",
        |r| matches!(r, Ok(x) if x.up.is_some()),
    );
    let bad0 = thigh.stats().orientation_invalid;
    assert_eq!(sim.control("mip thigh orientation_invalid 1"), "ok");
    until(
        &mut thigh,
        10,
        "up gone",
        |r| matches!(r, Ok(x) if x.up.is_none()),
    );
    let rs = cycles(&mut thigh, 10);
    assert!(
        rs.iter().filter(|r| r.is_ok()).count() >= 8,
        "acc stays valid: {rs:?}"
    );
    assert!(
        rs.iter()
            .filter_map(|r| r.as_ref().ok())
            .all(|r| r.up.is_none()),
        "no up while invalid"
    );
    assert!(
        thigh.stats().orientation_invalid > bad0 + 10,
        "{:?}",
        thigh.stats()
    );
    assert_eq!(sim.control("mip thigh orientation_invalid 0"), "ok");
    until(
        &mut thigh,
        10,
        "up back",
        |r| matches!(r, Ok(x) if x.up.is_some()),
    );

    let before = thigh.stats().parser;
    assert_eq!(before.bad_checksums, 0, "a clean stream so far");
    assert_eq!(sim.control("mip thigh corrupt 5"), "ok");
    let rs = cycles(&mut thigh, 30);
    let after = thigh.stats();
    assert_eq!(after.parser.bad_checksums, 5, "{after:?}");
    assert_eq!(after.invalid, 0, "no corrupted packet decoded");
    assert!(rs.iter().filter(|r| r.is_ok()).count() >= 20, "{rs:?}");
    drop(thigh);
    let report = sim.stop();
    assert_eq!(imu_entry(&report, "thigh")["corrupted_sent"], 5);
}

/// `--silent-imu thigh`: the thigh takes the driver's ping and never answers, so `open` times
/// out; the foot still opens.
#[test]
fn a_silent_imu_fails_to_open_with_a_timeout() {
    let _g = serial();
    let sim = Sim::start(&["--silent-imu", "thigh"]);
    let cfg = MipImuCfg {
        command_timeout_ms: 300,
        ..sim.imu_cfg("thigh", true)
    };
    let t = Instant::now();
    let e = MipImu::open(&sim.port("thigh"), cfg)
        .err()
        .expect("no answer");
    assert!(
        matches!(
            e,
            MipError::Timeout {
                command: "ping",
                ms: 300
            }
        ),
        "{e}"
    );
    assert!(t.elapsed() < Duration::from_secs(3));
    let ping = sim.wait_event(Duration::from_secs(1), |e| {
        e["device"] == "thigh_imu" && e["event"] == "mip_command"
    });
    let ping = ping.expect("the ping reached the thigh's double");
    assert_eq!(
        (ping["set"].as_u64(), ping["descriptor"].as_u64()),
        (Some(1), Some(1))
    );
    assert_eq!(ping["answered"], false);
    let mut foot = sim.open("foot", false);
    until(&mut foot, 100, "the foot streams", fresh);
}

/// A regular file at an IMU's port is not replaced: the simulator refuses to start, naming the
/// IMU and the port, and leaves nothing behind.
#[test]
fn a_regular_file_at_an_imu_port_is_refused() {
    let _g = serial();
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = write_config(dir.path());
    let port = dir.path().join("foot-imu");
    std::fs::write(&port, "not a device").expect("a regular file");
    let mut child = Sim::command(dir.path(), &cfg, &[])
        .stderr(Stdio::piped())
        .spawn()
        .expect("start osl-actpack-sim");
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("osl-actpack-sim kept running with a file at the foot IMU's port");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let mut err = String::new();
    child
        .stderr
        .take()
        .expect("stderr")
        .read_to_string(&mut err)
        .expect("stderr");
    assert!(!status.success());
    assert!(
        err.contains("foot IMU")
            && err.contains(&port.display().to_string())
            && err.contains("regular file"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(&port).expect("kept"),
        "not a device"
    );
    for left in ["knee.sock", "ankle.sock", "thigh-imu"] {
        assert!(
            std::fs::symlink_metadata(dir.path().join(left)).is_err(),
            "{left} left behind"
        );
    }
}

/// The foot's attitude (asked for here) is its acc's direction: the packets of one base-rate
/// tick carry one frame, so the driver's `up` (through the 90° mounting) points where its
/// acceleration does, off the segment's z axis.
#[test]
fn the_foot_attitude_points_along_its_acc() {
    let _g = serial();
    let sim = Sim::start(&[]);
    let mut foot = sim.open("foot", true);
    until(
        &mut foot,
        100,
        "an attitude",
        |r| matches!(r, Ok(x) if x.up.is_some()),
    );
    let rs = cycles(&mut foot, 50);
    let angles: Vec<f32> = rs
        .iter()
        .filter_map(|r| {
            let r = r.as_ref().ok()?;
            let (u, a) = (r.up?, r.acc_m_s2);
            let c = (u[0] * a[0] + u[1] * a[1] + u[2] * a[2]) / (norm(u) * norm(a));
            Some(c.clamp(-1.0, 1.0).acos())
        })
        .collect();
    let close = angles.iter().filter(|x| **x < 0.05).count();
    assert!(
        angles.len() >= 35 && close >= angles.len() * 9 / 10,
        "angle between up and acc: {angles:?}"
    );
    // Not trivially the z axis: the simulated foot's acc leans (so a wrong mounting shows).
    let a = rs
        .iter()
        .filter_map(|r| r.as_ref().ok())
        .map(|r| r.acc_m_s2);
    let lean = a.map(|a| a[0].hypot(a[1]) / norm(a)).fold(0.0f32, f32::max);
    eprintln!(
        "foot: {close} of {} readings within 0.05 rad, acc lean up to {lean:.3}",
        angles.len()
    );
    assert!(lean > 0.05, "the foot's acc is off z by {lean}");
}
