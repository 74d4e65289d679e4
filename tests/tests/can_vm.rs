//! `osl-hwio --backend can` on the kernel's SocketCAN (vcan) and I²C (i2c-stub) stacks, against
//! `osl-ak-sim` (two simulated AK drives driven by the leg simulator) on the same bus. Runs inside
//! the VM that `tests/vm/run.sh` boots (`--ignored`): the build machines' kernel has no CAN.
//!
//! This test plays the supervisor and the policy on a private iceoryx2 stack, and an independent
//! raw CAN socket captures the wire. It checks: frames with consecutive seq and the devices'
//! validity bits; every command frame exactly as the servo protocol encodes the commanded torque;
//! bus-off injected by an error frame → the fault on the status topic and no more commands;
//! interface down and up again → recovery, zero torque, commands only after the supervisor
//! re-arms; the start-up refusal when a configured device does not answer; and hwio SIGKILLed
//! while ACTIVE → no more frames on the wire, and the drives' own command timeout replaces the
//! last torque with damping.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use osl_can::ak::servo;
use osl_can::frame::class;
use osl_can::{CanBus, CanFrame, ErrorFrame, Event, SocketCanBus};
use osl_ipc::{Bus, topic};
use osl_msgs::{
    ActuatorCommand, JointCommand, SensorFrame, ServiceKind, ServiceStatus, SupervisorState,
    SystemState, hw_fault, valid,
};
use osl_rt::now_ns;
use osl_sensors::bno055::{self, reg};
use osl_sensors::i2c::{LinuxI2c, adapter_by_name};
use osl_system_tests::{Proc, bin, on_vm_i2c, tempdir, unique_prefix};

const IFACE: &str = "vcan0";
/// The shipped hardware config, compiled in: the VM has the binaries, not the repository.
const HW_TOML: &str = include_str!("../../rt-config/osl-hw.toml");
const CAL: &str = "model = \"vm\"\nserial = \"vm\"\nexample = true\nmatrix = [[10,0,0,0,0,0],\
    [0,10,0,0,0,0],[0,0,-1000,0,0,0],[0,0,0,1,0,0],[0,0,0,0,1,0],[0,0,0,0,0,1]]\n";

fn ip(args: &[&str]) {
    let st = Command::new("ip").args(args).status().expect("run ip");
    assert!(st.success(), "ip {args:?}");
}

/// The shipped config on vcan0 and the i2c-stub adapter, with `extra` replacements.
fn config(dir: &Path, name: &str, extra: &[(&str, &str)]) -> PathBuf {
    let mut t = on_vm_i2c(HW_TOML)
        .replace("interface = \"can0\"", &format!("interface = \"{IFACE}\""))
        .replace(
            "calibration_file = \"loadcell/M3564F-EXAMPLE.toml\"",
            "calibration_file = \"cal.toml\"\nallow_example_calibration = true",
        )
        .replace("zero_samples = 100", "zero_samples = 10");
    for (a, b) in extra {
        assert!(t.contains(a), "{a}");
        t = t.replacen(a, b, 1);
    }
    std::fs::write(dir.join("cal.toml"), CAL).expect("write calibration");
    osl_system_tests::write_extending_config(dir, name, &t)
}

/// Register files of the encoders (knee 0x41, ankle 0x42), the amplifier (0x66), unloaded, and
/// the IMUs (0x28, 0x29).
fn set_i2c_stub() {
    osl_system_tests::set_i2c_stub_joints_and_loadcell();
    let path = adapter_by_name("SMBus stub driver").expect("i2c-stub loaded");
    let write = |addr: u8, reg: u8, bytes: &[u8]| {
        let mut d = LinuxI2c::open(&path, addr).expect("open stub chip");
        osl_system_tests::i2c_stub_write(&mut d, reg, bytes);
    };
    // Shank IMU at 0x28, thigh at 0x29 (no foot IMU on the one stub, see `on_vm_i2c`):
    // what a powered BNO055 reports by itself, and a resting reading. The stub's registers never
    // change, so after bno055::STUCK_READS cycles hwio rightly reports both stuck.
    for addr in [bno055::ADDR_LOW, bno055::ADDR_HIGH] {
        write(addr, reg::CHIP_ID, &[bno055::CHIP_ID_VALUE]);
        write(addr, reg::ST_RESULT, &[0x0F]);
        write(
            addr,
            reg::SYS_STATUS,
            &[bno055::SYS_STATUS_RUNNING_NO_FUSION, 0],
        );
        write(
            addr,
            reg::ACC_DATA_X_LSB,
            &bno055::registers([0, 0, 981], [2, -1, 1]),
        );
    }
}

/// Everything on the wire, time-stamped, from an independent socket.
struct Capture {
    stop: Arc<AtomicBool>,
    log: Arc<Mutex<Vec<(u64, Event)>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Capture {
    fn start() -> Capture {
        let mut s = SocketCanBus::open(IFACE).expect("capture socket");
        let stop = Arc::new(AtomicBool::new(false));
        let log = Arc::new(Mutex::new(Vec::new()));
        let (st, lg) = (stop.clone(), log.clone());
        let thread = std::thread::spawn(move || {
            while !st.load(Ordering::Relaxed) {
                if let Ok(Some(ev)) = s.recv_until(now_ns() + 20_000_000) {
                    lg.lock().expect("log").push((now_ns(), ev));
                }
            }
        });
        Capture {
            stop,
            log,
            thread: Some(thread),
        }
    }

    /// hwio's servo command frames (packets 0..6 to the two drives) in [t0, t1).
    fn commands(&self, t0: u64, t1: u64) -> Vec<(u64, CanFrame)> {
        self.log
            .lock()
            .expect("log")
            .iter()
            .filter_map(|(t, e)| match e {
                Event::Frame(f) if *t >= t0 && *t < t1 && f.is_extended() && f.id() >> 8 <= 6 => {
                    Some((*t, *f))
                }
                _ => None,
            })
            .collect()
    }
}

impl Drop for Capture {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The servo current frame for joint torque `tau`, from the protocol tables:
/// I = τ / (Kt · 9 · 83/18) with Kt 0.115 Nm/A, int32 big-endian mA, id (1 << 8) | can_id.
fn current_frame(can_id: u8, tau: f32) -> CanFrame {
    let ma = (tau / (0.115 * 9.0 * 4.611111) * 1000.0).round() as i32;
    CanFrame::new_ext((1 << 8) | u32::from(can_id), &ma.to_be_bytes()).expect("fits")
}

/// The policy's knee torque for frame `seq`: 10.0–12.45 Nm, so that a command the gate holds
/// after a miss (its torque faded to at most 4/5 with the hold of 4 that `osl-hw.toml` inherits)
/// can never read as a policy frame.
fn knee_tau(seq: u64) -> f32 {
    10.0 + (seq % 50) as f32 * 0.05
}

/// The test's side of the stack: supervisor state, commands answering frames, observations.
struct Peer {
    sup: osl_ipc::Publisher<SupervisorState>,
    cmd: osl_ipc::Publisher<ActuatorCommand>,
    frames: osl_ipc::Subscriber<SensorFrame>,
    status: osl_ipc::Subscriber<ServiceStatus>,
    sup_seq: u64,
    seqs: Vec<u64>,
    stamps: Vec<u64>,
    last_valid: u32,
    hw_fault: u8,
    fault_seen: u8,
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
            stamps: vec![],
            last_valid: 0,
            hw_fault: 0,
            fault_seen: 0,
            _bus: bus,
        }
    }

    /// Runs for `d` as supervisor in `state` and as a policy commanding `knee_tau(seq)` / -1 Nm.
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
                self.stamps.push(f.t_mono_ns);
                self.last_valid = f.valid;
                let _ = self.cmd.send(&ActuatorCommand {
                    seq: f.seq,
                    t_mono_ns: now_ns(),
                    knee: JointCommand::torque(knee_tau(f.seq)),
                    ankle: JointCommand::torque(-1.0),
                    ..Default::default()
                });
            }
            while let Ok(Some(s)) = self.status.try_recv() {
                if s.kind == ServiceKind::Hwio as u8 {
                    self.hw_fault = s.hw_fault;
                    self.fault_seen |= s.hw_fault;
                }
            }
        }
    }
}

/// Counts the knee frames in `cmds` that are exactly a policy torque's encoding (and which), and
/// the ankle frames that are exactly -1 Nm's; other frames are the safe law's.
fn policy_frames(cmds: &[(u64, CanFrame)]) -> (usize, usize, Vec<u64>) {
    let (mut knee, mut matched, mut ks) = (0, 0, vec![]);
    let (mut ankle, mut ankle_matched) = (0usize, 0usize);
    for (_, f) in cmds {
        match f.id() {
            0x168 => {
                knee += 1;
                let (_, c) = servo::decode_command(f).expect("decodes");
                let servo::Command::Current(a) = c else {
                    continue;
                };
                let k = ((a * 0.115 * 41.5 - 10.0) / 0.05).round();
                if (0.0..50.0).contains(&k) && *f == current_frame(0x68, knee_tau(k as u64)) {
                    matched += 1;
                    ks.push(k as u64);
                }
            }
            0x169 => {
                ankle += 1;
                if *f == current_frame(0x69, -1.0) {
                    ankle_matched += 1;
                }
            }
            id => panic!("unexpected command frame {id:#x}"),
        }
    }
    // Both joints get the policy's command in the same cycles (a window edge may split a cycle).
    assert!(
        ankle.abs_diff(knee) <= 1,
        "one ankle frame per knee frame: {ankle} vs {knee}"
    );
    assert!(
        ankle_matched.abs_diff(matched) <= 1,
        "ankle frames match the policy when the knee's do: {ankle_matched} vs {matched}"
    );
    (knee, matched, ks)
}

#[test]
#[ignore = "needs vcan and i2c-stub: runs inside the VM (tests/vm/run.sh)"]
fn hwio_can_backend_end_to_end() {
    ip(&["link", "add", "dev", IFACE, "type", "vcan"]);
    ip(&["link", "set", IFACE, "up"]);
    set_i2c_stub();
    let dir = tempdir();
    let cfg = config(dir.path(), "hw.toml", &[]);
    let cfg_s = cfg.to_str().expect("utf-8 path");
    let sim_report = dir.path().join("ak-sim.json");
    let sim = Proc::start(
        &bin("osl-ak-sim"),
        &[
            "--config",
            cfg_s,
            "--report",
            sim_report.to_str().expect("utf-8"),
        ],
    );
    std::thread::sleep(Duration::from_millis(300));

    // --- refusals: a drive that does not answer, an encoder that is not there.
    for (from, to, want) in [
        (
            "can_id = 105",
            "can_id = 112",
            "ankle actuator (AK80-9, CAN id 112 = 0x70",
        ),
        (
            "address = 0x41",
            "address = 0x43",
            "knee encoder (AS5048B at name:SMBus stub driver address 0x43) did not answer",
        ),
    ] {
        let bad = config(dir.path(), "refused.toml", &[(from, to)]);
        let p = unique_prefix("cvr");
        let out = Proc::start(
            &bin("osl-hwio"),
            &[
                "--backend",
                "can",
                "--config",
                bad.to_str().expect("utf-8"),
                "--prefix",
                &p,
            ],
        )
        .wait_timeout(Duration::from_secs(30))
        .expect("hwio exits");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "hwio must refuse to start: {err}");
        assert!(err.contains(want), "message names the device: {err}");
    }

    // --- normal operation.
    let cap = Capture::start();
    let prefix = unique_prefix("cvm");
    let report = dir.path().join("hwio.json");
    let mut peer = Peer::new(&prefix);
    let hwio = Proc::start(
        &bin("osl-hwio"),
        &[
            "--backend",
            "can",
            "--config",
            cfg_s,
            "--prefix",
            &prefix,
            "--report",
            report.to_str().expect("utf-8"),
        ],
    );
    // Start-up (device checks, iceoryx2 set-up) takes a while under software emulation.
    let t0 = now_ns();
    while peer.seqs.len() < 20 && now_ns() - t0 < 20_000_000_000 {
        peer.run(Duration::from_millis(100), SystemState::Standby);
    }
    if peer.seqs.len() < 20 {
        let out = hwio.wait_timeout(Duration::from_secs(1));
        panic!(
            "hwio publishes no frames: {:?}",
            out.map(|o| String::from_utf8_lossy(&o.stderr).to_string())
        );
    }
    peer.seqs.clear();
    peer.stamps.clear();
    let t_active = now_ns();
    peer.run(Duration::from_secs(3), SystemState::Active);
    let t_fault = now_ns();
    let n_a = peer.seqs.len();
    for w in peer.seqs.windows(2) {
        assert_eq!(w[1], w[0] + 1, "consecutive frame seq");
    }
    let span_s = (peer.stamps[n_a - 1] - peer.stamps[0]) as f64 * 1e-9;
    eprintln!(
        "frames: {} in {:.2} s = {:.1} Hz (TCG VM)",
        n_a,
        span_s,
        (n_a - 1) as f64 / span_s
    );
    let want = valid::KNEE_ENCODER | valid::ANKLE_ENCODER | valid::LOADCELL;
    assert_eq!(
        peer.last_valid, want,
        "encoders and zeroed load cell valid; the IMUs' frozen stub registers are stuck"
    );
    assert_eq!(peer.hw_fault, 0, "no hardware fault while healthy");
    // Commands on the wire: after the first 300 ms of ACTIVE, most knee frames are exactly a
    // policy torque's encoding, in order (the rest: safe law on a late command in the TCG VM).
    let cmds = cap.commands(t_active + 300_000_000, t_fault);
    let (knee, matched, ks) = policy_frames(&cmds);
    eprintln!("knee command frames {knee}, exactly the policy's {matched}");
    assert!(knee >= 100, "hwio commanded ({knee} knee frames)");
    assert!(
        matched * 10 >= knee * 8,
        "{matched} of {knee} knee frames are the policy's torque"
    );
    let in_order = ks.windows(2).filter(|w| w[1] == (w[0] + 1) % 50).count();
    assert!(
        in_order * 10 >= (ks.len() - 1) * 8,
        "policy frames in seq order: {in_order} of {}",
        ks.len()
    );

    // --- bus-off: the fault is reported and commands stop.
    let inj = SocketCanBus::open(IFACE).expect("injector");
    inj.inject_error(&ErrorFrame::from_raw(class::BUSOFF, &[]))
        .expect("inject bus-off");
    let t_off = now_ns();
    peer.run(Duration::from_millis(600), SystemState::Active);
    assert_ne!(
        peer.fault_seen & hw_fault::BUS,
        0,
        "bus-off reported on the status topic"
    );
    let after: Vec<_> = cap
        .commands(t_off + 30_000_000, now_ns())
        .into_iter()
        .filter(|(_, f)| servo::decode_command(f).map(|(_, c)| c) != Ok(servo::Command::PowerOn))
        .collect();
    assert!(
        after.is_empty(),
        "no commands but power-on probes after bus-off: {after:?}"
    );

    // --- interface down, then up: recovery, zero torque, then the policy only after re-arm.
    ip(&["link", "set", IFACE, "down"]);
    peer.run(Duration::from_millis(500), SystemState::Active);
    assert_ne!(peer.hw_fault & hw_fault::BUS, 0, "still faulted while down");
    ip(&["link", "set", IFACE, "up"]);
    let t_up = now_ns();
    peer.run(Duration::from_millis(1500), SystemState::Active);
    assert_eq!(peer.hw_fault & hw_fault::BUS, 0, "the bus is back");
    assert_ne!(
        peer.hw_fault & hw_fault::AWAITING_REARM,
        0,
        "waiting for the supervisor"
    );
    // The capture socket was on the downed interface; a fresh one sees the rest.
    drop(cap);
    let cap = Capture::start();
    let t_held = now_ns();
    peer.run(Duration::from_millis(500), SystemState::Active);
    let (_, held_policy, _) = policy_frames(&cap.commands(t_held, now_ns()));
    assert!(
        held_policy <= 2,
        "no policy torque before re-arm ({held_policy} frames matched)"
    );
    peer.run(Duration::from_millis(300), SystemState::Standby);
    let t_rearm = now_ns();
    peer.run(Duration::from_secs(2), SystemState::Active);
    assert_eq!(peer.hw_fault, 0, "re-armed, healthy");
    let (knee, matched, _) = policy_frames(&cap.commands(t_rearm + 300_000_000, now_ns()));
    assert!(
        knee >= 50 && matched * 10 >= knee * 8,
        "policy commands resume: {matched} of {knee}"
    );
    let _ = t_up;

    hwio.signal(libc::SIGTERM);
    let out = hwio
        .wait_timeout(Duration::from_secs(20))
        .expect("hwio exits");
    assert!(
        out.status.success(),
        "hwio: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).expect("report")).expect("json");
    let c = &rep["backend"]["counters"];
    eprintln!("hwio CAN counters: {c}");
    assert_eq!(rep["backend"]["kind"], "can");
    assert!(c["bus_faults"].as_u64() >= Some(1));
    assert!(c["recoveries"].as_u64() >= Some(1));
    assert_eq!(c["corrupt_frames"], 0);

    // --- a dead hwio: SIGKILL while ACTIVE. Nothing on Linux sends another frame; the drives'
    // own command timeout must stop the last torque and damp the joints.
    let prefix = unique_prefix("cvk");
    let mut peer = Peer::new(&prefix);
    let hwio = Proc::start(
        &bin("osl-hwio"),
        &["--backend", "can", "--config", cfg_s, "--prefix", &prefix],
    );
    let t0 = now_ns();
    while peer.seqs.len() < 20 && now_ns() - t0 < 20_000_000_000 {
        peer.run(Duration::from_millis(100), SystemState::Standby);
    }
    assert!(peer.seqs.len() >= 20, "the second hwio publishes frames");
    let cap = Capture::start();
    let t_armed = now_ns();
    peer.run(Duration::from_secs(1), SystemState::Active);
    let (knee, _, _) = policy_frames(&cap.commands(t_armed, now_ns()));
    assert!(
        knee >= 20,
        "the second hwio commands the drives ({knee} frames)"
    );
    hwio.signal(libc::SIGKILL);
    let _ = hwio.wait_timeout(Duration::from_secs(5));
    let t_dead = now_ns();
    std::thread::sleep(Duration::from_millis(600));
    let late = cap.commands(t_dead + 20_000_000, now_ns());
    assert!(late.is_empty(), "no command after hwio died: {late:?}");
    sim.signal(libc::SIGTERM);
    let out = sim
        .wait_timeout(Duration::from_secs(10))
        .expect("ak-sim exits");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no command within the drive timeout"),
        "the drives log their timeout: {err}"
    );
    let rep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&sim_report).expect("ak-sim report"))
            .expect("json");
    eprintln!("ak-sim after the hwio kill: {rep}");
    for d in rep["drives"].as_array().expect("drives") {
        // A command clears the timeout state: still in it at exit means the silence after the
        // kill put it there.
        assert_eq!(d["timed_out"], true, "{d}");
        let f = |k: &str| d[k].as_f64().unwrap_or(f64::NAN);
        let want = (-f("timeout_damping") * f("velocity_rad_s"))
            .clamp(-f("timeout_max_torque_nm"), f("timeout_max_torque_nm"));
        assert!(
            (f("torque_nm") - want).abs() < 1e-3,
            "damping torque, not the last command: {d}"
        );
    }
    let _ = Command::new("ip").args(["link", "del", IFACE]).status();
}
