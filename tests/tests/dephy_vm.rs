//! `osl-hwio --backend dephy` as a real process: the paper leg's config (`osl-paper-leg.toml`)
//! with the vendor's library replaced by the project's double (`libfx_double.so`) and the two
//! ActPacks and the two MicroStrain IMUs by `osl-actpack-sim` (Unix sockets, pseudo-terminals),
//! the joint encoders and the load cell on the kernel's i2c-stub. Runs inside the VM that `tests/vm/run.sh` boots (`--ignored`): the build
//! machines' kernel has no i2c-stub.
//!
//! This test plays the supervisor and the policy on a private iceoryx2 stack and reads the
//! simulated ActPacks' event log (`--log`, stamped with CLOCK_MONOTONIC). It checks: hwio reports
//! Ready, its frames have consecutive seq and the encoders', the three IMUs' (the ActPack's on the
//! shank, the MIP IMUs on thigh and foot) and the load cell's validity bits; while ACTIVE, the policy's torques reach both ActPacks as
//! current-mode commands giving that torque within 1 %; an I²t bit injected at the knee is
//! `hw_fault::KNEE_ACTUATOR` on the status topic with motor-off commands to the knee only, and
//! clearing it clears the bit and brings the current commands back; hwio SIGKILLed while
//! commanding → both ActPacks' heartbeat watchdogs turn their motors off within five heartbeat
//! periods (plus a margin) of the kill, and no motor command reaches them after that; and a
//! start-up refusal (the ankle ActPack does not answer) exits non-zero naming the device and its
//! port, with no process left behind and the knee's ActPack, already open, given nothing but
//! motor off and let go.
//!
//! A third test runs the whole paper leg under the real supervisor for a minute (logger, hwio,
//! osl-infer): no frame lost, every device valid, an I²t bit latching SAFE and the re-arm.
//!
//! The simulator runs at a lower priority than hwio (real ActPacks compute on their own
//! microcontrollers), and an ActPack sample older than `stale_ms` on the emulated CPUs rightly
//! faults that actuator for a cycle: the checks allow such moments now and then, never a bus,
//! encoder or load-cell fault.

use std::io::{BufRead, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use osl_actpack::ffi::controller;
use osl_ipc::{Bus, topic};
use osl_msgs::{
    ActuatorCommand, JointCommand, RunState, SensorFrame, ServiceKind, ServiceStatus,
    SupervisorState, SystemState, hw_fault, valid,
};
use osl_rt::now_ns;
use osl_system_tests::{
    I2C_STUB, Proc, bin, bin_dir, stack_pids, tempdir, unique_prefix, wait_for,
};
use serde_json::Value;

/// The shipped config of the paper's leg, compiled in: the VM has the binaries, not the
/// repository.
const PAPER_TOML: &str = include_str!("../../rt-config/osl-paper-leg.toml");
/// A load cell's calibration for the run: ±8000 N and ±400 Nm over the amplifier's range at gain
/// 125 (3.9 N and 0.2 Nm a count), more than the simulated walk's loads (up to about 1400 N and
/// 210 Nm), which `osl-actpack-sim --loadcell` writes through it.
const CAL: &str = "model = \"vm\"\nserial = \"vm\"\nexample = true\nmatrix = [[2000,0,0,0,0,0],\
    [0,2000,0,0,0,0],[0,0,-2000,0,0,0],[0,0,0,100,0,0],[0,0,0,0,100,0],[0,0,0,0,0,100]]\n";
/// Missed heartbeats after which an ActPack turns its motor off.
const HEARTBEAT_MISSES: u64 = 5;
/// What the kill check allows on top of five heartbeat periods (scheduling in the TCG VM).
const SHUTDOWN_MARGIN_MS: u64 = 150;

/// The policy's knee torque for frame `seq`: 12.00–12.06 Nm. It changes every cycle, so the
/// gate's frozen-command check never refuses it, and stays within 0.5 % of 12 Nm.
fn knee_tau(seq: u64) -> f32 {
    12.0 + (seq % 4) as f32 * 0.02
}

/// The policy's ankle torque for frame `seq`: -6.00 to -6.03 Nm.
fn ankle_tau(seq: u64) -> f32 {
    -6.0 - (seq % 4) as f32 * 0.01
}

/// The paper leg's config on the i2c-stub adapter, the double as its library and socket ports in
/// `dir`.
fn config(dir: &Path) -> PathBuf {
    let lib = bin_dir().join("libfx_double.so");
    assert!(lib.is_file(), "{} not built", lib.display());
    let lib = std::fs::canonicalize(&lib).expect("library path");
    let mut t = osl_system_tests::paper_leg_in(PAPER_TOML, dir, &lib);
    for bus in ["/dev/i2c-1", "/dev/i2c-2", "/dev/i2c-3"] {
        t = t.replace(&format!("\"{bus}\""), &format!("\"{I2C_STUB}\""));
    }
    assert!(!t.contains("/dev/i2c-"), "every I²C bus on the stub");
    for (from, to) in [
        (
            "calibration_file = \"loadcell/M3564F-EXAMPLE.toml\"".to_string(),
            "calibration_file = \"cal.toml\"\nallow_example_calibration = true".to_string(),
        ),
        (
            "zero_samples = 100".to_string(),
            "zero_samples = 10".to_string(),
        ),
    ] {
        assert!(t.contains(&from), "osl-paper-leg.toml has no {from:?}");
        t = t.replace(&from, &to);
    }
    std::fs::write(dir.join("cal.toml"), CAL).expect("write calibration");
    osl_system_tests::write_extending_config(dir, "leg.toml", &t)
}

/// The socket of `dev`'s simulated ActPack in `dir`.
fn port(dir: &Path, dev: &str) -> String {
    dir.join(format!("{dev}.sock")).display().to_string()
}

/// Lowers every thread of process `pid` to nice 10. Real ActPacks compute on their own
/// microcontrollers; in the VM their simulator, whose 1 ms steps take much of the emulated
/// CPUs' time, would otherwise starve the process under test of it.
fn lower_priority(pid: u32) {
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task")).expect("the process's threads");
    for tid in tasks.filter_map(|t| t.ok()?.file_name().to_str()?.parse::<libc::id_t>().ok()) {
        // SAFETY: setpriority on a thread of our own child; no memory is passed.
        let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS, tid, 10) };
        assert_eq!(rc, 0, "setpriority({tid})");
    }
}

/// `osl-actpack-sim` on the config in a fresh directory, logging and taking control lines there.
struct Rig {
    /// Killed when the rig is dropped (before its directory goes).
    sim: Option<Proc>,
    dir: tempfile::TempDir,
    config: PathBuf,
}

impl Rig {
    fn start(args: &[&str]) -> Rig {
        let dir = tempdir();
        let d = dir.path();
        let config = config(d);
        let sim = osl_system_tests::start_actpack_sim(d, &config, args, Duration::from_secs(20));
        lower_priority(sim.pid());
        Rig {
            sim: Some(sim),
            dir,
            config,
        }
    }

    /// `osl-hwio --backend dephy` on the rig's config, on the iceoryx2 stack `prefix`.
    fn start_hwio(&self, prefix: &str) -> Proc {
        Proc::start(
            &bin("osl-hwio"),
            &[
                "--backend",
                "dephy",
                "--config",
                self.config_str(),
                "--prefix",
                prefix,
            ],
        )
    }

    fn config_str(&self) -> &str {
        self.config.to_str().expect("utf-8")
    }

    fn port(&self, dev: &str) -> String {
        port(self.dir.path(), dev)
    }

    /// `[hw.dephy] heartbeat_ms` of the config.
    fn heartbeat_ms(&self) -> u64 {
        let cfg = osl_config::RtConfig::load(&self.config).expect("config loads");
        let hw = cfg.hw.expect("[hw]");
        u64::from(hw.dephy.expect("[hw.dephy]").heartbeat_ms)
    }

    /// One line on the control socket; the simulator must answer `ok`.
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
    fn log(&self) -> Vec<Value> {
        let t = std::fs::read_to_string(self.dir.path().join("sim.jsonl")).unwrap_or_default();
        t.lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    }

    /// `device`'s events named `event` with `mono_ns` in [t0, t1).
    fn events(&self, event: &str, device: &str, t0: u64, t1: u64) -> Vec<Value> {
        self.log()
            .into_iter()
            .filter(|e| e["event"] == event && e["device"] == device)
            .filter(|e| e["mono_ns"].as_u64().is_some_and(|t| t >= t0 && t < t1))
            .collect()
    }

    /// Stops the simulator (SIGTERM) and returns its stderr.
    fn stop(&mut self) -> String {
        let sim = self.sim.take().expect("running");
        sim.signal(libc::SIGTERM);
        let out = sim
            .wait_timeout(Duration::from_secs(10))
            .expect("osl-actpack-sim exits");
        String::from_utf8_lossy(&out.stderr).to_string()
    }
}

/// Whether `applied` is one of the policy's torques `tau` (over its four values) within 1 %.
fn is_policy_torque(applied: f64, tau: fn(u64) -> f32) -> bool {
    (0..4).any(|k| {
        let want = f64::from(tau(k));
        (applied - want).abs() <= 0.01 * want.abs()
    })
}

/// The commands in `cmds` that are current mode with the policy's torque `tau`.
fn policy_commands(cmds: &[Value], tau: fn(u64) -> f32) -> usize {
    cmds.iter()
        .filter(|c| {
            c["controller"] == controller::CURRENT
                && c["ignored"].is_null()
                && is_policy_torque(c["torque_nm"].as_f64().unwrap_or(f64::NAN), tau)
        })
        .count()
}

/// The test's side of the stack: supervisor state, commands answering frames, observations.
struct Peer {
    sup: osl_ipc::Publisher<SupervisorState>,
    cmd: osl_ipc::Publisher<ActuatorCommand>,
    frames: osl_ipc::Subscriber<SensorFrame>,
    status: osl_ipc::Subscriber<ServiceStatus>,
    sup_seq: u64,
    seqs: Vec<u64>,
    valids: Vec<u32>,
    /// hwio's statuses: when published, run state, hardware-fault bits.
    statuses: Vec<(u64, u8, u8)>,
    _bus: Bus,
}

impl Peer {
    fn new(prefix: &str) -> Peer {
        let bus = Bus::open(prefix, "test-peer").expect("bus");
        Peer {
            sup: bus.publisher(&topic::SUPERVISOR_STATE).expect("sup"),
            cmd: bus.publisher(&topic::COMMAND).expect("cmd"),
            frames: bus.subscriber(&topic::SENSOR_FRAME).expect("frames"),
            status: bus.subscriber(&topic::STATUS).expect("status"),
            sup_seq: 0,
            seqs: vec![],
            valids: vec![],
            statuses: vec![],
            _bus: bus,
        }
    }

    /// Runs for `d` as supervisor in `state` and as a policy answering every frame with
    /// `knee_tau(seq)` / `ankle_tau(seq)`.
    fn run(&mut self, d: Duration, state: SystemState) {
        let end = now_ns() + d.as_nanos() as u64;
        while now_ns() < end {
            self.sup_seq += 1;
            let _ = self.sup.send(&SupervisorState {
                seq: self.sup_seq,
                t_mono_ns: now_ns(),
                state: state as u8,
                ..Default::default()
            });
            let _ = self.frames.wait_until(now_ns() + 20_000_000);
            while let Ok(Some(f)) = self.frames.try_recv() {
                self.seqs.push(f.seq);
                self.valids.push(f.valid);
                let _ = self.cmd.send(&ActuatorCommand {
                    seq: f.seq,
                    t_mono_ns: now_ns(),
                    knee: JointCommand::torque(knee_tau(f.seq)),
                    ankle: JointCommand::torque(ankle_tau(f.seq)),
                    ..Default::default()
                });
            }
            while let Ok(Some(s)) = self.status.try_recv() {
                if s.kind == ServiceKind::Hwio as u8 {
                    self.statuses.push((s.t_mono_ns, s.state, s.hw_fault));
                }
            }
        }
    }

    /// Runs in `state` until hwio's status satisfies `f` (published at or after `since`), at most
    /// `limit`; returns when that status was published.
    fn run_until(
        &mut self,
        state: SystemState,
        since: u64,
        limit: Duration,
        f: impl Fn(u8) -> bool,
    ) -> Option<u64> {
        let t0 = Instant::now();
        loop {
            let hit = self
                .statuses
                .iter()
                .find(|(t, _, b)| *t >= since && f(*b))
                .map(|s| s.0);
            if hit.is_some() || t0.elapsed() > limit {
                return hit;
            }
            self.run(Duration::from_millis(20), state);
        }
    }

    /// hwio's statuses published in [t0, t1): how many, and how many had any of `bits`.
    fn with_bits(&self, t0: u64, t1: u64, bits: u8) -> (usize, usize) {
        let w: Vec<u8> = self
            .statuses
            .iter()
            .filter(|s| s.0 >= t0 && s.0 < t1)
            .map(|s| s.2)
            .collect();
        (w.len(), w.iter().filter(|b| *b & bits != 0).count())
    }

    /// Checks hwio's statuses in [t0, t1) (at least 5): none with a bus, encoder or load-cell
    /// fault; `always` in every one; `rarely` in at most one in five. An actuator whose newest
    /// sample is older than `stale_ms` (30 ms) is rightly faulted for that cycle, and the
    /// simulator, hwio and this test share the two emulated CPUs.
    fn check_faults(&self, what: &str, t0: u64, t1: u64, always: u8, rarely: u8) {
        let (n, _) = self.with_bits(t0, t1, 0);
        let bad = hw_fault::FAULTS & !(hw_fault::KNEE_ACTUATOR | hw_fault::ANKLE_ACTUATOR);
        let (_, with_bad) = self.with_bits(t0, t1, bad & !always);
        let (_, with_always) = self.with_bits(t0, t1, always);
        let (_, with_rare) = self.with_bits(t0, t1, rarely);
        let seen: Vec<_> = self
            .statuses
            .iter()
            .filter(|s| s.0 >= t0 && s.0 < t1 && s.2 != 0)
            .map(|s| (format!("{:.0} ms", ms(s.0 - t0)), s.2))
            .collect();
        eprintln!("{what}: {n} statuses, faults in them: {seen:?}");
        assert!(n >= 5, "{what}: hwio reports its status ({n})");
        assert_eq!(
            with_bad, 0,
            "{what}: no bus/encoder/load-cell fault: {seen:?}"
        );
        assert_eq!(
            with_always,
            if always == 0 { 0 } else { n },
            "{what}: {always:#x} in every status: {seen:?}"
        );
        assert!(
            with_rare * 5 <= n,
            "{what}: {rarely:#x} in {with_rare} of {n} statuses: {seen:?}"
        );
    }
}

/// Pids of live processes whose command line has the argument `arg`.
fn processes_with_arg(arg: &str) -> Vec<u32> {
    let Ok(rd) = std::fs::read_dir("/proc") else {
        return vec![];
    };
    rd.filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| {
            std::fs::read(format!("/proc/{pid}/cmdline"))
                .is_ok_and(|c| c.split(|b| *b == 0).any(|a| a == arg.as_bytes()))
                && osl_system_tests::pid_alive(*pid)
        })
        .collect()
}

fn ms(ns: u64) -> f64 {
    ns as f64 * 1e-6
}

#[test]
#[ignore = "needs i2c-stub: runs inside the VM (tests/vm/run.sh)"]
fn hwio_dephy_backend_end_to_end() {
    osl_system_tests::set_i2c_stub_joints_and_loadcell();
    let mut rig = Rig::start(&[]);
    let heartbeat_ms = rig.heartbeat_ms();
    let prefix = unique_prefix("dvm");
    let mut peer = Peer::new(&prefix);
    let hwio = rig.start_hwio(&prefix);

    // --- 1. start-up: Ready on the status topic, frames with consecutive seq and every device.
    // Start-up (I²C checks, load-cell zero, the ActPacks' handshakes, iceoryx2 set-up) takes a
    // while under software emulation.
    let t0 = Instant::now();
    while peer.seqs.len() < 20 && t0.elapsed() < Duration::from_secs(30) {
        peer.run(Duration::from_millis(100), SystemState::Standby);
    }
    if peer.seqs.len() < 20 {
        let out = hwio.wait_timeout(Duration::from_secs(1));
        panic!(
            "hwio publishes no frames: {:?}",
            out.map(|o| String::from_utf8_lossy(&o.stderr).to_string())
        );
    }
    eprintln!("hwio up after {:.1} s", t0.elapsed().as_secs_f64());
    assert!(
        peer.statuses.iter().any(|s| s.1 == RunState::Ready as u8),
        "hwio reports Ready: {:?}",
        peer.statuses
    );
    assert!(
        rig.log().iter().all(|e| e["event"] != "heartbeat_shutdown"),
        "no watchdog shutdown while hwio heartbeats"
    );

    // --- 2. ACTIVE: the policy's torques reach both ActPacks as currents giving that torque.
    peer.seqs.clear();
    peer.valids.clear();
    let t_active = now_ns();
    peer.run(Duration::from_secs(3), SystemState::Active);
    let t_end = now_ns();
    let n = peer.seqs.len();
    assert!(n >= 100, "frames while ACTIVE: {n}");
    for w in peer.seqs.windows(2) {
        assert_eq!(w[1], w[0] + 1, "consecutive frame seq");
    }
    let want = valid::KNEE_ENCODER
        | valid::ANKLE_ENCODER
        | valid::IMU_SHANK
        | valid::IMU_THIGH
        | valid::IMU_FOOT
        | valid::LOADCELL;
    let all_valid = peer.valids.iter().filter(|v| *v & want == want).count();
    let missing: Vec<_> = [
        ("knee encoder", valid::KNEE_ENCODER),
        ("ankle encoder", valid::ANKLE_ENCODER),
        ("shank IMU", valid::IMU_SHANK),
        ("thigh IMU", valid::IMU_THIGH),
        ("foot IMU", valid::IMU_FOOT),
        ("load cell", valid::LOADCELL),
    ]
    .into_iter()
    .map(|(d, b)| (d, peer.valids.iter().filter(|v| *v & b == 0).count()))
    .collect();
    eprintln!(
        "frames while ACTIVE: {n}, with every device valid {all_valid}, last valid {:#x}; \
         frames without a device: {missing:?}",
        peer.valids[n - 1]
    );
    assert_eq!(
        peer.valids[n - 1] & want,
        want,
        "encoders, the three IMUs and the zeroed load cell valid: {:#x}",
        peer.valids[n - 1]
    );
    // The I²C devices in every frame; the shank IMU's block is the ankle ActPack's newest
    // sample, left out while that is older than stale_ms (30 ms), and a MIP IMU's after three
    // cycles without a packet: a simulator step late on the emulated CPU.
    for (d, m) in &missing {
        let allowed = if d.ends_with("IMU") { n / 5 } else { 0 };
        assert!(*m <= allowed, "{m} of {n} frames without the {d}");
    }
    let actuators = hw_fault::KNEE_ACTUATOR | hw_fault::ANKLE_ACTUATOR;
    peer.check_faults("healthy and ACTIVE", t_active, t_end, 0, actuators);
    // After the first 300 ms of ACTIVE most commands are exactly the policy's (the rest: the safe
    // law on a command late in the TCG VM).
    for (dev, tau) in [("knee", knee_tau as fn(u64) -> f32), ("ankle", ankle_tau)] {
        let cmds = rig.events("motor_command", dev, t_active + 300_000_000, t_end);
        let matched = policy_commands(&cmds, tau);
        let last = cmds.last().cloned().unwrap_or_default();
        eprintln!(
            "{dev}: {} commands, {matched} current-mode with the policy's torque; last {last}",
            cmds.len()
        );
        assert!(cmds.len() >= 100, "{dev}: hwio commanded ({})", cmds.len());
        assert!(
            matched * 10 >= cmds.len() * 8,
            "{dev}: {matched} of {} commands give the policy's torque ({:.2} Nm); last {last}",
            cmds.len(),
            tau(0)
        );
    }

    // --- 3. I²t at the knee: KNEE_ACTUATOR on the status, motor off to the knee only.
    rig.control("i2t knee 1");
    let t_i2t = now_ns();
    let t_fault = peer
        .run_until(SystemState::Active, t_i2t, Duration::from_secs(3), |b| {
            b & hw_fault::KNEE_ACTUATOR != 0
        })
        .expect("the I²t fault reaches the status topic");
    eprintln!(
        "I²t bit → KNEE_ACTUATOR on the status after {:.0} ms",
        ms(t_fault - t_i2t)
    );
    peer.run(Duration::from_millis(800), SystemState::Active);
    let t_fault_end = now_ns();
    // From the next status on (the first one with the bit may be a stale sample's, a moment
    // before the I²t run of samples completes).
    let t_faulted = t_fault + 50_000_000;
    peer.check_faults(
        "I²t at the knee",
        t_faulted,
        t_fault_end,
        hw_fault::KNEE_ACTUATOR,
        hw_fault::ANKLE_ACTUATOR,
    );
    let knee = rig.events("motor_command", "knee", t_faulted, t_fault_end);
    assert!(
        knee.len() >= 30,
        "the knee still gets commands: {}",
        knee.len()
    );
    let not_off: Vec<_> = knee
        .iter()
        .filter(|c| c["controller"] != controller::NONE)
        .collect();
    assert!(
        not_off.is_empty(),
        "the faulted knee gets motor off only: {not_off:?}"
    );
    let ankle = rig.events("motor_command", "ankle", t_faulted, t_fault_end);
    let matched = policy_commands(&ankle, ankle_tau);
    assert!(
        !ankle.is_empty() && matched * 10 >= ankle.len() * 8,
        "the healthy ankle keeps the policy's current: {matched} of {}",
        ankle.len()
    );

    // Cleared: the bit goes, current commands come back.
    rig.control("i2t knee 0");
    let t_clear = now_ns();
    let t_ok = peer
        .run_until(SystemState::Active, t_clear, Duration::from_secs(3), |b| {
            b == 0
        })
        .expect("the fault clears on the status topic");
    eprintln!(
        "I²t cleared → status healthy after {:.0} ms",
        ms(t_ok - t_clear)
    );
    let t_resumed = now_ns();
    peer.run(Duration::from_millis(1500), SystemState::Active);
    let t_cmd = now_ns();
    peer.check_faults("I²t cleared", t_ok, t_cmd, 0, actuators);
    let knee = rig.events("motor_command", "knee", t_resumed + 200_000_000, t_cmd);
    let matched = policy_commands(&knee, knee_tau);
    eprintln!(
        "knee after the clear: {} commands, {matched} the policy's current",
        knee.len()
    );
    assert!(
        knee.len() >= 40 && matched * 10 >= knee.len() * 8,
        "the knee's current commands resume: {matched} of {}",
        knee.len()
    );

    // --- 4. hwio SIGKILLed while commanding (the peer answering every frame, so the motors
    // run the policy's currents): the ActPacks' watchdogs turn the motors off.
    let t_kill = std::thread::scope(|s| {
        let killer = s.spawn(|| {
            std::thread::sleep(Duration::from_millis(500));
            let t = now_ns();
            hwio.signal(libc::SIGKILL);
            t
        });
        peer.run(Duration::from_secs(1), SystemState::Active);
        killer.join().expect("kill thread")
    });
    let _ = hwio.wait_timeout(Duration::from_secs(5));
    let allowed_ns = (HEARTBEAT_MISSES * heartbeat_ms + SHUTDOWN_MARGIN_MS) * 1_000_000;
    // Give the simulator time to log it, well past the allowance.
    std::thread::sleep(Duration::from_nanos(allowed_ns) + Duration::from_millis(600));
    assert!(
        rig.events("heartbeat_shutdown", "knee", 0, t_kill)
            .is_empty()
            && rig
                .events("heartbeat_shutdown", "ankle", 0, t_kill)
                .is_empty(),
        "no watchdog shutdown before the kill"
    );
    for dev in ["knee", "ankle"] {
        let sd = rig.events("heartbeat_shutdown", dev, t_kill, u64::MAX);
        let Some(first) = sd.first() else {
            panic!(
                "{dev}: no heartbeat_shutdown after the kill: {:?}",
                rig.log()
            );
        };
        let at = first["mono_ns"].as_u64().expect("mono_ns");
        let since_hb = first["ms_since_heartbeat"].as_f64().expect("ms");
        eprintln!(
            "{dev}: heartbeat shutdown {:.1} ms after the kill ({since_hb:.1} ms since the last \
             heartbeat, torque before {:.3} Nm)",
            ms(at - t_kill),
            first["torque_before_nm"].as_f64().unwrap_or(f64::NAN)
        );
        assert!(
            at - t_kill <= allowed_ns,
            "{dev}: shutdown {:.1} ms after the kill, allowed {:.0} ms",
            ms(at - t_kill),
            ms(allowed_ns)
        );
        assert!(
            since_hb > (HEARTBEAT_MISSES * heartbeat_ms) as f64,
            "{dev}: the watchdog fired after five missed heartbeats ({since_hb} ms)"
        );
        // What it stopped was the policy's torque, or the gate's hold of it when the last
        // command came late (faded towards zero, never beyond it).
        let tau = f64::from(if dev == "knee" {
            knee_tau(0)
        } else {
            ankle_tau(0)
        });
        let before = first["torque_before_nm"].as_f64().unwrap_or(f64::NAN);
        assert!(
            before * tau > 0.0 && before.abs() <= 1.02 * tau.abs(),
            "{dev}: the motor ran {before} Nm until the shutdown, not the policy's {tau} Nm"
        );
        let late = rig.events("motor_command", dev, at, u64::MAX);
        assert!(
            late.is_empty(),
            "{dev}: commands after the shutdown: {late:?}"
        );
        let last = rig
            .events("motor_command", dev, 0, t_kill + allowed_ns)
            .last()
            .and_then(|c| c["mono_ns"].as_u64())
            .expect("commands before the kill");
        eprintln!(
            "{dev}: last motor command {:.1} ms before the kill",
            -(last as f64 - t_kill as f64) * 1e-6
        );
    }
    let err = rig.stop();
    assert!(
        err.contains("five heartbeats missed"),
        "the simulator logs the watchdog: {err}"
    );
}

#[test]
#[ignore = "needs i2c-stub: runs inside the VM (tests/vm/run.sh)"]
fn hwio_dephy_refuses_an_actpack_that_does_not_answer() {
    osl_system_tests::set_i2c_stub_joints_and_loadcell();
    let rig = Rig::start(&["--silent", "ankle"]);
    let err = hwio_refuses(&rig, "dvr");
    let named = format!("ankle ActPack on {}", rig.port("ankle"));
    assert!(
        err.contains(&named) && err.contains("did not answer"),
        "the message names the device and its port ({named}): {err}"
    );
    // The knee's ActPack, opened and streaming before the ankle's handshake timed out, never got
    // more than motor off and was let go.
    let gone = wait_for(Duration::from_secs(3), || {
        let knee = |ev: &str| !rig.events(ev, "knee", 0, u64::MAX).is_empty();
        (knee("stream_start") && knee("disconnect")).then_some(())
    });
    assert!(
        gone.is_some(),
        "the knee was opened and let go: {:?}",
        rig.log()
    );
    let knee_cmds = rig.events("motor_command", "knee", 0, u64::MAX);
    assert!(
        knee_cmds
            .iter()
            .all(|c| c["controller"] == controller::NONE),
        "the knee got motor off only: {knee_cmds:?}"
    );
    // The shut itself: hwio's close reaches the device before the socket closes.
    assert!(
        !rig.events("close", "knee", 0, u64::MAX).is_empty(),
        "the knee's close logged: {:?}",
        rig.log()
    );
    let ankle_open = rig.events("open", "ankle", 0, u64::MAX);
    assert!(
        ankle_open
            .iter()
            .all(|e| e["answered"].as_bool() == Some(false))
            && !ankle_open.is_empty(),
        "the ankle was asked and stayed silent: {ankle_open:?}"
    );
}
/// Starts `osl-hwio --backend dephy` on `rig`'s config, which must refuse to start within 15 s;
/// checks it left nothing behind (not hwio, no process or live node on its stack) and returns
/// its stderr.
fn hwio_refuses(rig: &Rig, tag: &str) -> String {
    let prefix = unique_prefix(tag);
    let t0 = Instant::now();
    let hwio = rig.start_hwio(&prefix);
    let pid = hwio.pid();
    let out = hwio
        .wait_timeout(Duration::from_secs(15))
        .expect("hwio exits by itself");
    let secs = t0.elapsed().as_secs_f64();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    eprintln!("hwio refused after {secs:.1} s: {}", err.trim_end());
    assert!(!out.status.success(), "hwio must refuse to start: {err}");
    assert!(!osl_system_tests::pid_alive(pid), "hwio still running");
    assert!(
        processes_with_arg(&prefix).is_empty(),
        "processes on the refused stack: {:?}",
        processes_with_arg(&prefix)
    );
    assert!(
        stack_pids(&prefix).is_empty(),
        "live nodes on the refused stack"
    );
    err
}

/// A MIP IMU that never answers: hwio refuses before it opens an ActPack, naming the IMU's
/// segment and port, and leaves no process behind.
#[test]
#[ignore = "needs i2c-stub: run in the VM (tests/vm/run.sh)"]
fn hwio_dephy_refuses_an_imu_that_does_not_answer() {
    osl_system_tests::set_i2c_stub_joints_and_loadcell();
    let rig = Rig::start(&["--silent-imu", "thigh"]);
    let err = hwio_refuses(&rig, "dvi");
    let port = rig.dir.path().join("thigh.pty").display().to_string();
    assert!(
        err.contains("thigh IMU") && err.contains(&port) && err.contains("no answer"),
        "the message names the IMU and its port ({port}): {err}"
    );
    let opened = rig.events("open", "knee", 0, u64::MAX).len()
        + rig.events("open", "ankle", 0, u64::MAX).len();
    assert_eq!(opened, 0, "no ActPack opened before the IMUs answered");
}

/// The rig's config with `from` replaced by `to` (it must be there).
fn edit_config(rig: &Rig, from: &str, to: &str) {
    let text = std::fs::read_to_string(&rig.config).expect("the rig's config");
    assert!(text.contains(from), "the rig's config has no {from:?}");
    std::fs::write(&rig.config, text.replace(from, to)).expect("write the rig's config");
}

/// A library that is missing or built for another firmware than the config's refuses before
/// any ActPack is opened; an ActPack on another firmware, or one whose stream lacks a data label
/// hwio maps, refuses naming the ActPack and its port. Each is one clear error from the real
/// hwio process, which leaves no process behind.
#[test]
#[ignore = "needs i2c-stub: run in the VM (tests/vm/run.sh)"]
fn hwio_dephy_refuses_a_bad_library_firmware_or_label() {
    osl_system_tests::set_i2c_stub_joints_and_loadcell();
    let lib = std::fs::canonicalize(bin_dir().join("libfx_double.so")).expect("library path");
    let lib = format!("library = {:?}", lib.display().to_string());
    let library_cases = [
        (
            lib.as_str(),
            "library = \"no-such-dir/libfx_plan_stack.so\"",
            ["no-such-dir/libfx_plan_stack.so", "cannot load"],
            "dvl",
        ),
        (
            "firmware = \"10.5.0\"",
            "firmware = \"10.6.0\"",
            ["build for firmware 10.5.0", "10.6.0"],
            "dvf",
        ),
    ];
    for (from, to, what, tag) in library_cases {
        let rig = Rig::start(&[]);
        edit_config(&rig, from, to);
        let err = hwio_refuses(&rig, tag);
        assert!(what.iter().all(|w| err.contains(w)), "{what:?}: {err}");
        let opened = rig.events("open", "knee", 0, u64::MAX).len()
            + rig.events("open", "ankle", 0, u64::MAX).len();
        assert_eq!(
            opened, 0,
            "an ActPack opened before the library was accepted"
        );
    }
    let device_cases: [(&[&str], &str, &str); 2] = [
        (&["--firmware", "knee=9.1.0"], "runs firmware 9.1.0", "dvw"),
        (
            &["--omit-label", "mot_cur"],
            "no data label \"mot_cur\"",
            "dvo",
        ),
    ];
    for (args, what, tag) in device_cases {
        let rig = Rig::start(args);
        let err = hwio_refuses(&rig, tag);
        let named = format!("knee ActPack on {}", rig.port("knee"));
        assert!(
            err.contains(&named) && err.contains(what),
            "{args:?}: {err}"
        );
    }
}

/// The paper's networks, compiled in like the config (the VM has no repository).
const MODELS: [(&str, &[u8]); 4] = [
    ("stance.onnx", include_bytes!("../../models/stance.onnx")),
    (
        "stance.card.toml",
        include_bytes!("../../models/stance.card.toml"),
    ),
    ("swing.onnx", include_bytes!("../../models/swing.onnx")),
    (
        "swing.card.toml",
        include_bytes!("../../models/swing.card.toml"),
    ),
];

/// The supervised run's policy (`OSL_PAPER_LEG_POLICY`, default `impedance`; `tcn` where the
/// VM computes a TCN tick within the period, see the test's doc comment).
fn paper_leg_policy() -> String {
    std::env::var("OSL_PAPER_LEG_POLICY").unwrap_or_else(|_| "impedance".into())
}

/// How long the supervised run lasts, s (`OSL_PAPER_LEG_S`, default 60: the run).
fn paper_leg_run_s() -> u64 {
    std::env::var("OSL_PAPER_LEG_S")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60)
}

/// The whole paper leg under the real supervisor: `osl-supervisor --config` on the paper leg's
/// config (the double as its library, every device simulated) runs the logger, hwio and
/// osl-infer for the run's length. Checks: the run ends by itself and ok, every cycle armed but
/// the fault's; no frame lost (the logger's count and consecutive seq on the frame topic); every
/// device's validity bit in nearly every frame; an I²t bit injected at the knee latches SAFE
/// with reason hardware_fault, and the supervisor re-arms (ACTIVE again) once it clears.
///
/// The load cell follows the simulated user (`osl-actpack-sim --loadcell`), made live once hwio
/// has taken its zero: the supervisor re-arms at a landing (docs/supervision.md), which a walking
/// user gives every stride, so a fault latched while walking (the injected one, or an ActPack
/// sample late on the emulated CPU) ends at the next step, and the policy sees stance as well as
/// swing.
///
/// The policy is the impedance baseline, not the TCN: under the VM's software emulation one TCN
/// tick takes 12.5 ms at the median (8.8 ms with `OSL_VM_CPU=max`, whose AVX2 tract uses; about
/// 0.1 ms natively), more than the command deadline, so the TCN would miss every deadline here.
/// hwio, the ActPacks and the supervisor's reactions are the same for either policy. Where a VM
/// runs the TCN in time (KVM), `OSL_VM_ENV="OSL_PAPER_LEG_POLICY=tcn" tests/vm/run.sh` runs it.
#[test]
#[ignore = "needs i2c-stub and the whole stack: run in the VM (tests/vm/run.sh)"]
fn the_paper_leg_runs_under_the_supervisor() {
    osl_system_tests::set_i2c_stub_joints_and_loadcell();
    let run_s = paper_leg_run_s();
    let policy = paper_leg_policy();
    let mut rig = Rig::start(&["--loadcell"]);
    let d = rig.dir.path().to_path_buf();
    for (name, bytes) in MODELS {
        std::fs::write(d.join(name), bytes).expect("write model");
    }
    // The models beside the config, absolute (sim.toml's are relative to the repository).
    let mut text = std::fs::read_to_string(&rig.config).expect("config");
    // Loading and optimising the networks takes tract far longer under software emulation than
    // the shipped 10 s.
    assert!(text.contains("[system]\n"), "the paper leg sets [system]");
    text = text.replacen("[system]\n", "[system]\nready_timeout_ms = 120000\n", 1);
    text.push_str("\n[supervisor]\nprogress_timeout_ms = 2000\n");
    eprintln!("paper leg run: {run_s} s");
    text.push_str("\n[models]\n");
    for (key, name) in [
        ("stance_onnx", "stance.onnx"),
        ("stance_card", "stance.card.toml"),
        ("swing_onnx", "swing.onnx"),
        ("swing_card", "swing.card.toml"),
    ] {
        text.push_str(&format!(
            "{key} = {:?}\n",
            d.join(name).display().to_string()
        ));
    }
    let cfg = d.join("paper-leg.toml");
    std::fs::write(&cfg, text).expect("write config");
    let prefix = unique_prefix("paperleg");
    let bus = Bus::open(&prefix, "test-observer").expect("bus");
    let frames = bus
        .subscriber::<SensorFrame>(&topic::SENSOR_FRAME)
        .expect("frames");
    let traces = bus
        .subscriber::<osl_msgs::CycleTrace>(&topic::CYCLE_TRACE)
        .expect("traces");
    let summary = d.join("run.json");
    let logs = d.join("logs");
    let duration = format!("{run_s}s");
    // Output to files: a minute of the stack's log lines would fill a pipe nobody reads.
    let (out_path, err_path) = (d.join("supervisor.out"), d.join("supervisor.err"));
    let mut sup = std::process::Command::new(bin("osl-supervisor"))
        .args([
            "--config",
            cfg.to_str().expect("utf-8"),
            "--prefix",
            &prefix,
        ])
        .args(["--duration", &duration, "--policy", &policy])
        .args(["--summary-json", summary.to_str().expect("utf-8")])
        .args(["--log-dir", logs.to_str().expect("utf-8")])
        .stdin(std::process::Stdio::null())
        .stdout(std::fs::File::create(&out_path).expect("stdout file"))
        .stderr(std::fs::File::create(&err_path).expect("stderr file"))
        .spawn()
        .expect("start osl-supervisor");
    // Observe until the supervisor exits; inject the I²t fault half-way through the armed run.
    let (mut seqs, mut valids) = (Vec::new(), Vec::new());
    let mut traces_seen = 0usize;
    let t0 = Instant::now();
    let mut first_active = None;
    let (mut injected, mut cleared) = (None, None);
    let mut loaded = false;
    let limit = Duration::from_secs(run_s + 60);
    while sup.try_wait().expect("try_wait").is_none() && t0.elapsed() < limit {
        let _ = frames.wait_until(now_ns() + 20_000_000);
        while let Ok(Some(f)) = frames.try_recv() {
            seqs.push(f.seq);
            valids.push(f.valid);
            // hwio sets the load cell's bit once its zero is taken: the foot goes down.
            if !loaded && f.valid & valid::LOADCELL != 0 {
                rig.control("loadcell live 1");
                loaded = true;
            }
        }
        while let Ok(Some(t)) = traces.try_recv() {
            if t.armed == 1 && first_active.is_none() {
                first_active = Some(Instant::now());
            }
            traces_seen += 1;
        }
        if let Some(a) = first_active {
            let half = Duration::from_secs(run_s / 2);
            if injected.is_none() && a.elapsed() >= half {
                rig.control("i2t knee 1");
                injected = Some(now_ns());
            }
            if injected.is_some()
                && cleared.is_none()
                && a.elapsed() >= half + Duration::from_secs(2)
            {
                rig.control("i2t knee 0");
                cleared = Some(now_ns());
            }
        }
    }
    let ended = sup.try_wait().expect("try_wait");
    let stdout = std::fs::read_to_string(&out_path).unwrap_or_default();
    let stderr = std::fs::read_to_string(&err_path).unwrap_or_default();
    let tail: String = stderr
        .lines()
        .rev()
        .take(40)
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect::<Vec<_>>()
        .join("\n");
    let Some(status) = ended else {
        // SIGTERM: the supervisor stops the stack and prints the summary of what ran.
        // SAFETY: a signal to our own child.
        unsafe { libc::kill(sup.id() as libc::pid_t, libc::SIGTERM) };
        std::thread::sleep(Duration::from_secs(20));
        let _ = sup.kill();
        let stdout = std::fs::read_to_string(&out_path).unwrap_or_default();
        panic!("the supervisor did not end the {run_s} s run in {limit:?}:\n{stdout}\n{tail}");
    };
    eprintln!("{stdout}");
    assert!(status.success(), "{stdout}\n{tail}");
    let j: Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).expect("summary")).expect("json");
    assert!(
        injected.is_some() && cleared.is_some(),
        "the run never armed: {j}"
    );
    assert_eq!(j["policy"], policy.as_str());
    // The policy saw the user's stance through the load cell (with the unloaded stub of before,
    // every phase was swing).
    let (stance, swing) = (
        j["phases"]["stance"].as_u64().unwrap_or(0),
        j["phases"]["swing"].as_u64().unwrap_or(0),
    );
    eprintln!("phases: stance {stance}, swing {swing}");
    assert!(
        stance * 5 >= swing && swing * 5 >= stance,
        "stance and swing both a real share of the walk: {}",
        j["phases"]
    );
    assert!(
        j["cycles"].as_u64() >= Some(run_s * 100 - 50),
        "armed cycles: {}",
        j["cycles"]
    );
    // No frame lost: the logger recorded every frame, and the frame topic's seq is consecutive.
    assert_eq!(j["frames_lost"], 0, "{j}");
    assert!(
        j["frames_logged"].as_u64() >= Some(run_s * 90),
        "frames logged: {}",
        j["frames_logged"]
    );
    let gaps = seqs.windows(2).filter(|w| w[1] != w[0] + 1).count();
    assert_eq!(gaps, 0, "frame seq gaps on the frame topic");
    // Every device of the paper's leg in nearly every frame (an ActPack or IMU sample late on
    // the emulated CPUs is rightly left out for that cycle).
    let all = valid::KNEE_ENCODER
        | valid::ANKLE_ENCODER
        | valid::IMU_SHANK
        | valid::IMU_THIGH
        | valid::IMU_FOOT
        | valid::LOADCELL;
    let with_all = valids.iter().filter(|v| *v & all == all).count();
    eprintln!(
        "frames seen {}, with every validity bit {with_all}, traces {}",
        valids.len(),
        traces_seen
    );
    assert!(
        with_all * 100 >= valids.len() * 95,
        "every device valid in {with_all} of {} frames",
        valids.len()
    );
    // The I²t bit latched SAFE with reason hardware_fault, and the supervisor re-armed.
    let tr = j["supervisor"]["transitions"]
        .as_array()
        .expect("transitions");
    let safe_hw = tr
        .iter()
        .position(|t| t["to"] == "SAFE" && t["reason"] == "hardware_fault");
    let Some(i) = safe_hw else {
        panic!("no SAFE with reason hardware_fault: {tr:?}")
    };
    assert!(
        tr[i..].iter().any(|t| t["to"] == "ACTIVE"),
        "re-armed after the fault cleared: {tr:?}"
    );
    let safe = j["supervisor"]["safe_entries"]
        .as_u64()
        .expect("safe entries");
    assert!(
        (1..=3).contains(&safe),
        "SAFE entries: {safe} (the injected fault's, and at most two short ones): {tr:?}"
    );
    rig.stop();
}
