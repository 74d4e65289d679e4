//! `libfx_double.so` against `osl-actpack-sim`, through the C ABI only (loaded with libloading,
//! as hwio loads Dephy's library): open, labels, firmware, streaming rate, current and impedance
//! commands, the heartbeat watchdog after a SIGKILLed host (and a living host as the negative
//! control), a silent device, refused arguments, and the control socket's faults.
//!
//! Each test starts its own simulator on its own sockets in a temporary directory. They run one
//! at a time (a lock): the rate and watchdog checks measure time, and eight 1 kHz simulators at
//! once on a small machine would measure the machine.

mod common;

use std::ffi::{CString, c_char, c_int, c_uint};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, MutexGuard, OnceLock, PoisonError};
use std::time::{Duration, Instant};

use osl_rt::clock::now_ns;
use serde_json::Value;

const SUCCESS: c_int = 1;
const INVALID_PARAM: c_int = 3;
const INVALID_DEVICE: c_int = 4;
const NOT_STREAMING: c_int = 5;
const CURRENT: c_int = 2;
const IMPEDANCE: c_int = 3;
const BAUD: c_uint = 230_400;
const HEARTBEAT_MS: u16 = 50;

/// The labels and their order as the double's firmware streams them (the contract the driver
/// is written against; the simulator's list must match it).
const LABELS: [&str; 28] = [
    "state_time",
    "accelx",
    "accely",
    "accelz",
    "gyrox",
    "gyroy",
    "gyroz",
    "mot_ang",
    "mot_vel",
    "mot_acc",
    "mot_cur",
    "mot_volt",
    "batt_volt",
    "batt_curr",
    "temperature",
    "status_mn",
    "status_ex",
    "status_re",
    "genvar_0",
    "genvar_1",
    "genvar_2",
    "genvar_3",
    "genvar_4",
    "genvar_5",
    "genvar_6",
    "genvar_7",
    "genvar_8",
    "genvar_9",
];

#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct FwVersion {
    mn: u32,
    ex: u32,
    re: u32,
    habs: u32,
}

/// The library's functions, with the signatures the vendor's Python package declares.
struct Fx {
    open: unsafe extern "C" fn(*const c_char, c_uint, c_uint) -> c_int,
    is_open: unsafe extern "C" fn(c_uint) -> bool,
    close: unsafe extern "C" fn(c_uint) -> c_uint,
    start: unsafe extern "C" fn(c_uint, c_uint, bool) -> c_int,
    start_safety: unsafe extern "C" fn(c_uint, c_uint, bool, u16) -> c_int,
    is_streaming: unsafe extern "C" fn(c_uint) -> bool,
    stop: unsafe extern "C" fn(c_uint) -> c_int,
    set_gains:
        unsafe extern "C" fn(c_uint, c_uint, c_uint, c_uint, c_uint, c_uint, c_uint) -> c_int,
    send: unsafe extern "C" fn(c_uint, c_int, c_int) -> c_int,
    read: unsafe extern "C" fn(c_uint, *mut i32, *mut c_int) -> c_int,
    labels: unsafe extern "C" fn(c_uint, *mut *mut c_char, *mut c_int) -> c_int,
    max_elements: unsafe extern "C" fn() -> c_int,
    max_label_len: unsafe extern "C" fn() -> c_int,
    request_fw: unsafe extern "C" fn(c_uint) -> c_int,
    last_fw: unsafe extern "C" fn(c_uint) -> FwVersion,
    libs_version: unsafe extern "C" fn(*mut u16, *mut u16, *mut u16) -> c_int,
}

/// `target/<profile>/`: test executables live in its `deps/`.
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(Path::parent)
        .expect("target/<profile>")
        .to_path_buf()
}

/// `libfx_double.so` of this profile: cargo puts it into `target/<profile>/` when it builds
/// the library as a workspace target, and only into `deps/` when it builds it as this test's
/// dependency; the newer of the two is the one matching this build.
fn lib_path() -> PathBuf {
    let dir = profile_dir();
    let found = [
        dir.join("libfx_double.so"),
        dir.join("deps/libfx_double.so"),
    ]
    .into_iter()
    .filter_map(|p| Some((std::fs::metadata(&p).ok()?.modified().ok()?, p)))
    .max();
    match found {
        Some((_, p)) => p,
        None => panic!(
            "libfx_double.so not found in {}: build the workspace first with the same profile \
             (`cargo build --release --workspace --all-targets`)",
            dir.display()
        ),
    }
}

fn fx() -> &'static Fx {
    static LIB: OnceLock<libloading::Library> = OnceLock::new();
    static FX: OnceLock<Fx> = OnceLock::new();
    FX.get_or_init(|| {
        // SAFETY: the double's initialisers only set up statics; nothing runs at load time.
        let lib =
            LIB.get_or_init(|| unsafe { libloading::Library::new(lib_path()) }.expect("dlopen"));
        macro_rules! sym {
            ($name:literal) => {
                // SAFETY: the symbol has the signature the field declares (lib.rs of fx-double).
                *unsafe { lib.get($name) }.expect($name)
            };
        }
        Fx {
            open: sym!("fxOpen"),
            is_open: sym!("fxIsOpen"),
            close: sym!("fxClose"),
            start: sym!("fxStartStreaming"),
            start_safety: sym!("fxStartStreamingWithSafety"),
            is_streaming: sym!("fxIsStreaming"),
            stop: sym!("fxStopStreaming"),
            set_gains: sym!("fxSetGains"),
            send: sym!("fxSendMotorCommand"),
            read: sym!("fxReadDevice"),
            labels: sym!("fxGetDataLabelsWrapper"),
            max_elements: sym!("fxGetMaxDataElements"),
            max_label_len: sym!("fxGetMaxDataLabelLength"),
            request_fw: sym!("fxRequestFirmwareVersion"),
            last_fw: sym!("fxGetLastReceivedFirmwareVersion"),
            libs_version: sym!("fxGetLibsVersion"),
        }
    })
}

// Thin safe wrappers: every pointer handed over is valid for the sizes the library asks for.

fn open(port: &Path) -> c_int {
    let c = CString::new(port.to_str().expect("utf-8 path")).expect("no NUL");
    // SAFETY: a NUL-terminated string.
    unsafe { (fx().open)(c.as_ptr(), BAUD, 0) }
}

fn open_ok(port: &Path) -> c_uint {
    let id = open(port);
    assert!(id >= 0, "fxOpen({}) = {id}", port.display());
    id as c_uint
}

fn labels(id: c_uint) -> (c_int, Vec<String>) {
    // SAFETY: no arguments.
    let (max, len) = unsafe { ((fx().max_elements)(), (fx().max_label_len)()) };
    let mut bufs = vec![vec![0 as c_char; len as usize]; max as usize];
    let mut ptrs: Vec<*mut c_char> = bufs.iter_mut().map(|b| b.as_mut_ptr()).collect();
    let mut n = -1;
    // SAFETY: `max` buffers of `len` bytes, as the library's contract asks.
    let st = unsafe { (fx().labels)(id, ptrs.as_mut_ptr(), &mut n) };
    let names = (0..n.max(0) as usize)
        .map(|i| {
            let b: Vec<u8> = bufs[i]
                .iter()
                .take_while(|c| **c != 0)
                .map(|c| *c as u8)
                .collect();
            String::from_utf8(b).expect("utf-8 label")
        })
        .collect();
    (st, names)
}

fn read(id: c_uint) -> (c_int, Vec<i32>) {
    // SAFETY: no arguments.
    let max = unsafe { (fx().max_elements)() } as usize;
    let mut buf = vec![0i32; max];
    let mut n: c_int = -1;
    // SAFETY: room for `max` values.
    let st = unsafe { (fx().read)(id, buf.as_mut_ptr(), &mut n) };
    buf.truncate(n.max(0) as usize);
    (st, buf)
}

fn start(id: c_uint, hz: c_uint, heartbeat: Option<u16>) -> c_int {
    // SAFETY: plain values.
    unsafe {
        match heartbeat {
            Some(h) => (fx().start_safety)(id, hz, false, h),
            None => (fx().start)(id, hz, false),
        }
    }
}

fn send(id: c_uint, controller: c_int, value: c_int) -> c_int {
    // SAFETY: plain values.
    unsafe { (fx().send)(id, controller, value) }
}

fn set_gains(id: c_uint, g: [c_uint; 6]) -> c_int {
    // SAFETY: plain values.
    unsafe { (fx().set_gains)(id, g[0], g[1], g[2], g[3], g[4], g[5]) }
}

fn close(id: c_uint) -> c_uint {
    // SAFETY: a plain value.
    unsafe { (fx().close)(id) }
}

/// The newest sample by label, waiting up to 1 s for the first one of a stream.
fn sample(id: c_uint, names: &[String]) -> Vec<(String, i32)> {
    let deadline = Instant::now() + Duration::from_secs(1);
    loop {
        let (st, v) = read(id);
        if st == SUCCESS {
            assert_eq!(v.len(), names.len(), "one value per label");
            return names.iter().cloned().zip(v).collect();
        }
        assert!(
            Instant::now() < deadline,
            "no sample within 1 s (status {st})"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn value(s: &[(String, i32)], name: &str) -> i32 {
    s.iter()
        .find(|(n, _)| n == name)
        .unwrap_or_else(|| panic!("no {name} in the sample"))
        .1
}

/// Waits until `pred` holds for device `id`'s newest sample (checked every 2 ms).
fn sample_until(id: c_uint, names: &[String], what: &str, pred: impl Fn(&[(String, i32)]) -> bool) {
    let deadline = Instant::now() + Duration::from_millis(500);
    loop {
        let s = sample(id, names);
        if pred(&s) {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "{what}: never in 500 ms, last sample {s:?}"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// 2^major · 3^minor · 5^patch back to a version; `None` for 0 or other factors.
fn decode_version(mut v: u32) -> Option<[u32; 3]> {
    if v == 0 {
        return None;
    }
    let mut out = [0; 3];
    for (i, p) in [2, 3, 5].into_iter().enumerate() {
        while v.is_multiple_of(p) {
            v /= p;
            out[i] += 1;
        }
    }
    (v == 1).then_some(out)
}

fn firmware(id: c_uint) -> [u32; 4] {
    // SAFETY: a plain value.
    let f = unsafe { (fx().last_fw)(id) };
    [f.mn, f.ex, f.re, f.habs]
}

fn request_firmware(id: c_uint) -> [[u32; 3]; 4] {
    // SAFETY: a plain value.
    assert_eq!(unsafe { (fx().request_fw)(id) }, SUCCESS);
    let deadline = Instant::now() + Duration::from_secs(1);
    loop {
        let f = firmware(id);
        if f.iter().all(|v| *v != 0) {
            return f.map(|v| decode_version(v).unwrap_or_else(|| panic!("{v} is no version")));
        }
        assert!(Instant::now() < deadline, "no firmware answer within 1 s");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn serial() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(PoisonError::into_inner)
}

/// A running `osl-actpack-sim` on sockets in its own temporary directory; killed on drop.
struct Sim {
    child: Option<Child>,
    _dir: tempfile::TempDir,
    cfg: PathBuf,
    knee: PathBuf,
    ankle: PathBuf,
    log: PathBuf,
    control: PathBuf,
    report: PathBuf,
}

impl Sim {
    /// The paper leg with the ankle's direction reversed (so both signs are exercised) and the
    /// ports (the MIP IMUs' too) in a fresh directory; `args` are added to the command line.
    fn start(args: &[&str]) -> Sim {
        let dir = tempfile::Builder::new()
            .prefix("fx")
            .tempdir()
            .expect("tempdir");
        let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/osl-paper-leg.toml");
        let base = base.canonicalize().expect("rt-config/osl-paper-leg.toml");
        let knee = dir.path().join("knee.sock");
        let ankle = dir.path().join("ankle.sock");
        let cfg = dir.path().join("leg.toml");
        std::fs::write(
            &cfg,
            format!(
                "extends = {:?}\n\n[hw.knee.actpack]\nport = {:?}\n\n[hw.ankle.actpack]\n\
                 port = {:?}\ndirection = -1\n\n[hw.imu.thigh]\nport = {:?}\n\n\
                 [hw.imu.foot]\nport = {:?}\n",
                base.display().to_string(),
                knee.display().to_string(),
                ankle.display().to_string(),
                dir.path().join("thigh-imu").display().to_string(),
                dir.path().join("foot-imu").display().to_string()
            ),
        )
        .expect("write config");
        let log = dir.path().join("events.jsonl");
        let control = dir.path().join("control.sock");
        let report = dir.path().join("report.json");
        let child = Command::new(env!("CARGO_BIN_EXE_osl-actpack-sim"))
            .arg("--config")
            .arg(&cfg)
            .arg("--log")
            .arg(&log)
            .arg("--control")
            .arg(&control)
            .arg("--report")
            .arg(&report)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
            .expect("start osl-actpack-sim");
        let mut sim = Sim {
            child: Some(child),
            _dir: dir,
            cfg,
            knee,
            ankle,
            log,
            control,
            report,
        };
        let ready = sim.wait_event(Duration::from_secs(20), |e| e["event"] == "ready");
        if ready.is_none() {
            let status = sim.child.as_mut().and_then(|c| c.try_wait().ok().flatten());
            panic!("osl-actpack-sim did not get ready in 20 s (exit: {status:?})");
        }
        sim
    }

    /// `(gear_ratio, kt, direction, max_current_ma)` of device `i` from the config it runs.
    fn actpack(&self, i: usize) -> (f64, f64, f64, f64) {
        let cfg = osl_config::RtConfig::load(&self.cfg).expect("the test config loads");
        let hw = cfg.hw.expect("[hw]");
        let a = if i == 0 {
            hw.knee.actpack
        } else {
            hw.ankle.actpack
        }
        .expect("actpack");
        (
            a.gear_ratio,
            a.kt_nm_per_a,
            f64::from(a.direction),
            a.max_current_ma,
        )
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
    fn stop(mut self) -> Value {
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

fn device_events<'a>(ev: &'a [Value], device: &str, name: &str) -> Vec<&'a Value> {
    ev.iter()
        .filter(|e| e["device"] == device && e["event"] == name)
        .collect()
}

#[test]
fn opens_both_lists_labels_and_reports_firmware_and_library_versions() {
    let _g = serial();
    let sim = Sim::start(&[]);
    let k = open_ok(&sim.knee);
    let a = open_ok(&sim.ankle);
    assert_ne!(k, a);
    // SAFETY: plain values.
    assert!(unsafe { (fx().is_open)(k) && (fx().is_open)(a) });
    for id in [k, a] {
        let (st, names) = labels(id);
        assert_eq!(st, SUCCESS);
        assert_eq!(names, LABELS, "labels in firmware order");
        let mut sorted = names.clone();
        sorted.sort();
        assert_ne!(sorted, names, "the order is not alphabetical: map by name");
        assert_eq!(firmware(id), [0; 4], "zero until the device answered");
        assert_eq!(request_firmware(id), [[10, 5, 0]; 4]);
    }
    let (mut ma, mut mi, mut pa) = (0u16, 0u16, 0u16);
    // SAFETY: three valid u16s; then null pointers, which must be refused.
    unsafe {
        assert_eq!((fx().libs_version)(&mut ma, &mut mi, &mut pa), SUCCESS);
        assert_eq!(
            (fx().libs_version)(std::ptr::null_mut(), &mut mi, &mut pa),
            INVALID_PARAM
        );
    }
    assert_eq!((ma, mi, pa), (10, 5, 0));
    assert_eq!(close(k), SUCCESS as c_uint);
    assert_eq!(close(k), INVALID_DEVICE as c_uint);
    // SAFETY: a plain value.
    assert!(!unsafe { (fx().is_open)(k) });
    assert_eq!(close(a), SUCCESS as c_uint);
    sim.wait_event(Duration::from_secs(1), |e| {
        e["event"] == "close" && e["device"] == "ankle"
    })
    .expect("close recorded");
    let ev = sim.events();
    for d in ["knee", "ankle"] {
        let o = device_events(&ev, d, "open");
        assert_eq!(o.len(), 1, "{d}: {o:?}");
        assert_eq!(o[0]["baud"], BAUD);
        assert_eq!(device_events(&ev, d, "firmware_request").len(), 1);
    }

    // Another firmware on the knee and a label left out.
    let sim = Sim::start(&["--firmware", "knee=9.1.0", "--omit-label", "mot_volt"]);
    let k = open_ok(&sim.knee);
    let a = open_ok(&sim.ankle);
    let want: Vec<&str> = LABELS
        .iter()
        .copied()
        .filter(|l| *l != "mot_volt")
        .collect();
    for id in [k, a] {
        let (st, names) = labels(id);
        assert_eq!(st, SUCCESS);
        assert_eq!(names, want);
    }
    assert_eq!(request_firmware(k), [[9, 1, 0]; 4]);
    assert_eq!(request_firmware(a), [[10, 5, 0]; 4]);
    assert_eq!(start(k, 500, Some(HEARTBEAT_MS)), SUCCESS);
    let (_, names) = labels(k);
    assert_eq!(sample(k, &names).len(), 27, "samples lack the label too");
    close(k);
    close(a);
}

#[test]
fn streams_at_the_requested_rate() {
    let _g = serial();
    let sim = Sim::start(&[]);
    let k = open_ok(&sim.knee);
    let a = open_ok(&sim.ankle);
    assert_eq!(start(k, 500, Some(HEARTBEAT_MS)), SUCCESS);
    assert_eq!(start(a, 200, None), SUCCESS);
    let (_, names) = labels(k);
    let t = names
        .iter()
        .position(|n| n == "state_time")
        .expect("state_time");
    sample(k, &names);
    sample(a, &names);
    std::thread::sleep(Duration::from_millis(200));
    // Count the distinct samples the host sees over one second, polling far faster than 500 Hz.
    let mut last = [i32::MIN; 2];
    let mut first_t = [None; 2];
    let mut count = [0u32; 2];
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(1) {
        for (i, id) in [k, a].into_iter().enumerate() {
            let (st, v) = read(id);
            if st == SUCCESS && v[t] != last[i] {
                if last[i] != i32::MIN {
                    count[i] += 1;
                }
                last[i] = v[t];
                first_t[i].get_or_insert(v[t]);
            }
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    let secs = t0.elapsed().as_secs_f64();
    let rate = count.map(|c| f64::from(c) / secs);
    let ev = sim.events();
    close(k);
    close(a);
    let rep = sim.stop();
    // What the devices sent and how often the simulator missed its 1 ms step: a starved
    // simulator (a saturated machine) explains a low rate that is not the double's fault.
    let why = format!(
        "host saw knee {:.1} Hz, ankle {:.1} Hz; the devices sent {} and {} samples in all; \
         {} simulator steps overran",
        rate[0],
        rate[1],
        rep["devices"][0]["samples_sent"],
        rep["devices"][1]["samples_sent"],
        rep["step_overruns"]
    );
    eprintln!("streaming (asked 500 and 200 Hz): {why}");
    // Never faster than asked; the lower bound is loose because a test machine's load (not the
    // double) decides how many 1 ms steps the simulator makes. The rate itself is printed above.
    assert!((250.0..=600.0).contains(&rate[0]), "knee: {why}");
    assert!((100.0..=240.0).contains(&rate[1]), "ankle: {why}");
    // state_time is the device's clock in ms: it advanced about as much as ours.
    let span = f64::from(last[0] - first_t[0].unwrap_or(0));
    assert!(
        (span - secs * 1e3).abs() < 100.0,
        "state_time advanced {span} ms in {secs} s"
    );
    let s = device_events(&ev, "knee", "stream_start");
    assert_eq!(
        (&s[0]["hz"], &s[0]["safety"], &s[0]["heartbeat_ms"]),
        (
            &Value::from(500),
            &Value::from(true),
            &Value::from(HEARTBEAT_MS)
        )
    );
    let s = device_events(&ev, "ankle", "stream_start");
    assert_eq!(
        (&s[0]["hz"], &s[0]["safety"]),
        (&Value::from(200), &Value::from(false))
    );
}

/// Current mode: the log shows τ = dir · gear · kt · I for each joint (the ankle's direction is
/// reversed in the test config) and `mot_cur` the current, saturated at `max_current_ma`.
#[test]
fn a_current_command_gives_the_transmission_torque_in_the_log_and_mot_cur() {
    let _g = serial();
    let sim = Sim::start(&[]);
    let ids = [open_ok(&sim.knee), open_ok(&sim.ankle)];
    let (_, names) = labels(ids[0]);
    for (i, &id) in ids.iter().enumerate() {
        assert_eq!(set_gains(id, [40, 400, 0, 0, 0, 128]), SUCCESS);
        assert_eq!(start(id, 500, Some(HEARTBEAT_MS)), SUCCESS);
        assert_eq!(send(id, CURRENT, 3000), SUCCESS);
        sample_until(id, &names, "mot_cur 3000", |s| value(s, "mot_cur") == 3000);
        let (gear, kt, dir, max_ma) = sim.actpack(i);
        let dev = ["knee", "ankle"][i];
        let want = dir * gear * kt * 3.0;
        let e = sim
            .wait_event(Duration::from_secs(1), |e| {
                e["device"] == dev && e["event"] == "motor_command"
            })
            .expect("motor command logged");
        assert_eq!(
            (&e["controller"], &e["value"]),
            (&Value::from(2), &Value::from(3000))
        );
        let tau = e["torque_nm"].as_f64().expect("torque_nm");
        assert!((tau - want).abs() < 1e-6, "{dev}: τ {tau} Nm, want {want}");
        assert_eq!(e["current_ma"].as_f64(), Some(3000.0));
        // Beyond the limit: saturated.
        assert_eq!(send(id, CURRENT, 40_000), SUCCESS);
        sample_until(id, &names, "mot_cur saturated", |s| {
            f64::from(value(s, "mot_cur")) == max_ma
        });
        let g = device_events(&sim.events(), dev, "gains")[0].clone();
        assert_eq!(
            (&g["kp"], &g["ki"], &g["ff"]),
            (&Value::from(40), &Value::from(400), &Value::from(128))
        );
    }
    for id in ids {
        close(id);
    }
}

/// Impedance: a target ahead of the motor pulls it forward (positive motor current), which is
/// a positive joint torque on the knee and a negative one on the reversed ankle; the current
/// matches k · Δθ / kt with k converted back from the SDK's firmware units.
#[test]
fn an_impedance_command_pulls_toward_its_target_with_the_right_sign() {
    let _g = serial();
    let sim = Sim::start(&[]);
    let ids = [open_ok(&sim.knee), open_ok(&sim.ankle)];
    let (_, names) = labels(ids[0]);
    for (i, &id) in ids.iter().enumerate() {
        let (_, kt, dir, _) = sim.actpack(i);
        let dev = ["knee", "ankle"][i];
        // The SDK's NM_PER_RAD_TO_K: 0.05 Nm/rad at the motor.
        let to_k = (std::f64::consts::TAU / 16384.0) / 0.0007812 * 1e3 / kt;
        let k = (0.05 * to_k).round();
        assert_eq!(set_gains(id, [40, 400, 0, k as c_uint, 0, 128]), SUCCESS);
        assert_eq!(start(id, 500, Some(HEARTBEAT_MS)), SUCCESS);
        for (n, offset) in [16_000, -16_000].into_iter().enumerate() {
            let here = value(&sample(id, &names), "mot_ang");
            assert_eq!(send(id, IMPEDANCE, here + offset), SUCCESS);
            let want_ma =
                k / to_k * (f64::from(offset) * std::f64::consts::TAU / 16384.0) / kt * 1e3;
            let e = sim
                .wait_event(Duration::from_secs(1), |e| {
                    e["device"] == dev
                        && e["event"] == "motor_command"
                        && e["value"] == here + offset
                })
                .expect("impedance command logged");
            assert_eq!(e["controller"], 3);
            let tau = e["torque_nm"].as_f64().expect("torque_nm");
            let cur = e["current_ma"].as_f64().expect("current_ma");
            assert_eq!(
                tau.signum(),
                dir * offset.signum() as f64,
                "{dev} #{n}: τ {tau}"
            );
            assert!(
                (cur - want_ma).abs() < 0.3 * want_ma.abs(),
                "{dev} #{n}: {cur} mA, want about {want_ma}"
            );
            sample_until(id, &names, "mot_cur follows", |s| {
                let c = f64::from(value(s, "mot_cur"));
                c.signum() == want_ma.signum() && (c - want_ma).abs() < 0.5 * want_ma.abs()
            });
        }
    }
    for id in ids {
        close(id);
    }
}

/// Environment variables of the host child process.
const CHILD_PORT: &str = "OSL_FX_TEST_CHILD_PORT";
const CHILD_READY: &str = "OSL-FX-CHILD-READY";
/// The child's current command, mA.
const CHILD_MA: c_int = 3000;

/// Not a test of its own: the body of the host process that the watchdog tests start (this test
/// executable again, filtered to this function, with the port in the environment). Without the
/// variable it returns at once.
#[test]
fn host_child_process() {
    let Ok(port) = std::env::var(CHILD_PORT) else {
        return;
    };
    let id = open_ok(Path::new(&port));
    assert_eq!(set_gains(id, [40, 400, 0, 0, 0, 128]), SUCCESS);
    assert_eq!(start(id, 500, Some(HEARTBEAT_MS)), SUCCESS);
    assert_eq!(send(id, CURRENT, CHILD_MA), SUCCESS);
    println!("{CHILD_READY}");
    std::io::stdout().flush().expect("stdout");
    // A control loop at 100 Hz, as hwio's; bounded so that an orphan cannot run for long.
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(10));
        send(id, CURRENT, CHILD_MA);
    }
}

struct HostChild(Child);

impl HostChild {
    fn start(port: &Path) -> HostChild {
        let mut c = Command::new(std::env::current_exe().expect("test executable"))
            .args([
                "host_child_process",
                "--exact",
                "--nocapture",
                "--test-threads",
                "1",
            ])
            .env(CHILD_PORT, port)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .spawn()
            .expect("start the host child");
        let out = c.stdout.take().expect("piped stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if line.contains(CHILD_READY) {
                    let _ = tx.send(());
                }
            }
        });
        let mut child = HostChild(c);
        if rx.recv_timeout(Duration::from_secs(10)).is_err() {
            let st = child.0.try_wait();
            panic!("the host child did not get ready in 10 s ({st:?})");
        }
        child
    }
}

impl Drop for HostChild {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// How long the host runs before the kill, and how long the test watches after it.
const RUN: Duration = Duration::from_millis(300);
const WATCH: Duration = Duration::from_millis(700);

/// A SIGKILLed host stops heartbeating: the device turns its motor off after five periods (not
/// at the disconnect, which a serial device would not see), records it, and applies no torque
/// afterwards.
#[test]
fn a_killed_host_gets_its_motor_turned_off_after_five_missed_heartbeats() {
    let _g = serial();
    let sim = Sim::start(&[]);
    let mut host = HostChild::start(&sim.knee);
    std::thread::sleep(RUN);
    let killed_ns = now_ns();
    host.0.kill().expect("SIGKILL the host");
    let _ = host.0.wait();
    std::thread::sleep(WATCH);
    let ev = sim.events();
    let cmds = device_events(&ev, "knee", "motor_command");
    assert!(
        cmds.len() >= 10,
        "the host commanded at 100 Hz: {}",
        cmds.len()
    );
    let (gear, kt, dir, _) = sim.actpack(0);
    let want = dir * gear * kt * f64::from(CHILD_MA) * 1e-3;
    assert!((cmds[0]["torque_nm"].as_f64().unwrap_or(0.0) - want).abs() < 1e-6);
    let sd = device_events(&ev, "knee", "heartbeat_shutdown");
    assert_eq!(sd.len(), 1, "one shutdown: {sd:?}");
    let at = sd[0]["mono_ns"].as_u64().expect("mono_ns");
    let after_ms = (at as f64 - killed_ns as f64) * 1e-6;
    let period = f64::from(HEARTBEAT_MS);
    // The last heartbeat left at most one period before the kill; the device waits five.
    assert!(
        (4.0 * period - 20.0..=5.0 * period + 100.0).contains(&after_ms),
        "shutdown {after_ms:.1} ms after the kill"
    );
    let since = sd[0]["ms_since_heartbeat"]
        .as_f64()
        .expect("ms_since_heartbeat");
    assert!(
        (5.0 * period..=5.0 * period + 50.0).contains(&since),
        "{since} ms"
    );
    assert!((sd[0]["torque_before_nm"].as_f64().unwrap_or(0.0) - want).abs() < 1e-6);
    let disc = device_events(&ev, "knee", "disconnect");
    let disc_ns = disc
        .first()
        .and_then(|e| e["mono_ns"].as_u64())
        .expect("disconnect logged");
    assert!(
        disc_ns < at,
        "the disconnect alone did not turn the motor off"
    );
    assert!(
        cmds.iter()
            .filter(|e| e["mono_ns"].as_u64().unwrap_or(0) > at)
            .all(|e| e["torque_nm"].as_f64() == Some(0.0)),
        "no torque after the shutdown"
    );
    // A new host sees a motor that carries no current, even after streaming again.
    let id = open_ok(&sim.knee);
    assert_eq!(start(id, 500, None), SUCCESS);
    let (_, names) = labels(id);
    for _ in 0..20 {
        assert_eq!(value(&sample(id, &names), "mot_cur"), 0);
        std::thread::sleep(Duration::from_millis(5));
    }
    close(id);
    let rep = sim.stop();
    let knee = &rep["devices"][0];
    assert_eq!(knee["heartbeat_shutdowns"], 1);
    assert_eq!(knee["motor_on"], false);
    assert_eq!(knee["torque_nm"], 0.0);
    assert_eq!(knee["last_controller"], CURRENT);
    assert!(knee["heartbeats"].as_u64().unwrap_or(0) >= 4, "{knee}");
    assert!(knee["commands"].as_u64().unwrap_or(0) >= 10, "{knee}");
}

/// The negative control: the same host, alive and heartbeating for the same time, keeps its
/// motor on.
#[test]
fn a_living_host_keeps_its_motor_on() {
    let _g = serial();
    let sim = Sim::start(&[]);
    let host = HostChild::start(&sim.knee);
    std::thread::sleep(RUN + WATCH);
    let ev = sim.events();
    assert!(device_events(&ev, "knee", "heartbeat_shutdown").is_empty());
    let cmds = device_events(&ev, "knee", "motor_command");
    let (gear, kt, dir, _) = sim.actpack(0);
    let want = dir * gear * kt * f64::from(CHILD_MA) * 1e-3;
    let last = cmds.last().expect("commands");
    assert!(cmds.len() >= 30, "{}", cmds.len());
    assert!(
        (last["torque_nm"].as_f64().unwrap_or(0.0) - want).abs() < 1e-6,
        "{last}"
    );
    assert!(last["ignored"].is_null());
    drop(host);
    let rep = sim.stop();
    assert!(
        rep["devices"][0]["heartbeats"].as_u64().unwrap_or(0) >= 15,
        "{rep}"
    );
}

#[test]
fn a_silent_device_and_a_missing_socket_fail_to_open() {
    let _g = serial();
    let sim = Sim::start(&["--silent", "ankle"]);
    let k = open_ok(&sim.knee);
    let t = Instant::now();
    assert_eq!(open(&sim.ankle), -1);
    let waited = t.elapsed();
    assert!(
        (Duration::from_millis(900)..Duration::from_secs(3)).contains(&waited),
        "fxOpen gave up after {waited:?}"
    );
    let e = sim
        .wait_event(Duration::from_secs(1), |e| {
            e["device"] == "ankle" && e["event"] == "open"
        })
        .expect("the hello reached the ankle");
    assert_eq!(e["answered"], false);
    let t = Instant::now();
    assert_eq!(open(&sim.knee.with_file_name("nobody.sock")), -1);
    assert!(t.elapsed() < Duration::from_millis(500));
    close(k);
}

#[test]
fn bad_ids_arguments_and_reads_before_streaming_are_refused() {
    let _g = serial();
    let sim = Sim::start(&[]);
    let id = open_ok(&sim.knee);
    let bogus: c_uint = 999_999;
    assert_eq!(read(id).0, NOT_STREAMING);
    assert_eq!(read(bogus).0, INVALID_DEVICE);
    assert_eq!(start(bogus, 500, None), INVALID_DEVICE);
    assert_eq!(send(bogus, CURRENT, 0), INVALID_DEVICE);
    assert_eq!(set_gains(bogus, [0; 6]), INVALID_DEVICE);
    assert_eq!(labels(bogus).0, INVALID_DEVICE);
    // SAFETY: plain values, then null pointers, which must be refused.
    unsafe {
        assert!(!(fx().is_open)(bogus));
        assert!(!(fx().is_streaming)(id));
        assert_eq!((fx().request_fw)(bogus), INVALID_DEVICE);
        assert_eq!((fx().stop)(bogus), INVALID_DEVICE);
        assert_eq!(
            (fx().read)(id, std::ptr::null_mut(), std::ptr::null_mut()),
            INVALID_PARAM
        );
        let mut n = 0;
        assert_eq!(
            (fx().labels)(id, std::ptr::null_mut(), &mut n),
            INVALID_PARAM
        );
        assert_eq!((fx().open)(std::ptr::null(), BAUD, 0), -1);
    }
    assert_eq!(firmware(bogus), [0; 4]);
    assert_eq!(close(bogus), INVALID_DEVICE as c_uint);
    assert_eq!(
        start(id, 500, Some(49)),
        INVALID_PARAM,
        "heartbeat below 50 ms"
    );
    assert_eq!(start(id, 0, None), INVALID_PARAM);
    assert_eq!(send(id, 7, 0), INVALID_PARAM, "no controller 7");
    // SAFETY: plain values.
    assert!(!unsafe { (fx().is_streaming)(id) });
    assert_eq!(start(id, 500, Some(50)), SUCCESS);
    // SAFETY: plain values.
    assert!(unsafe { (fx().is_streaming)(id) });
    let (_, names) = labels(id);
    sample(id, &names);
    // SAFETY: a plain value.
    assert_eq!(unsafe { (fx().stop)(id) }, SUCCESS);
    // SAFETY: a plain value.
    assert!(!unsafe { (fx().is_streaming)(id) });
    assert_eq!(read(id).0, NOT_STREAMING);
    sim.wait_event(Duration::from_secs(1), |e| e["event"] == "stream_stop")
        .expect("stream stop logged");
    close(id);
}

/// The control socket's faults reach the samples; the shank IMU is on the configured ActPack.
#[test]
fn control_lines_inject_device_faults() {
    let _g = serial();
    let sim = Sim::start(&[]);
    let k = open_ok(&sim.knee);
    let a = open_ok(&sim.ankle);
    let (_, names) = labels(k);
    for id in [k, a] {
        assert_eq!(start(id, 500, Some(HEARTBEAT_MS)), SUCCESS);
    }
    let s = sample(k, &names);
    assert_eq!(value(&s, "batt_volt"), 36_000);
    assert_eq!(value(&s, "temperature"), 30);
    assert_eq!(value(&s, "status_ex") & 0b10, 0);
    // The knee's chip is still (not the shank's); the ankle's reads the moving shank.
    assert_eq!(
        ["accelx", "accely", "accelz", "gyrox", "gyroy", "gyroz"].map(|l| value(&s, l)),
        [0, 0, 8192, 0, 0, 0]
    );
    let mut shank = std::collections::BTreeSet::new();
    for _ in 0..50 {
        let s = sample(a, &names);
        shank.insert((value(&s, "accelx"), value(&s, "accelz"), value(&s, "gyroy")));
        std::thread::sleep(Duration::from_millis(4));
    }
    assert!(shank.len() > 10, "the shank IMU moves: {shank:?}");

    assert_eq!(sim.control("i2t knee 1"), "ok");
    sample_until(k, &names, "I2t bit", |s| value(s, "status_ex") & 0b10 != 0);
    assert_eq!(
        value(&sample(a, &names), "status_ex") & 0b10,
        0,
        "only the knee"
    );
    assert_eq!(sim.control("i2t knee 0"), "ok");
    sample_until(k, &names, "I2t bit cleared", |s| {
        value(s, "status_ex") & 0b10 == 0
    });
    assert_eq!(sim.control("temp ankle 85"), "ok");
    sample_until(a, &names, "case temperature", |s| {
        value(s, "temperature") == 85
    });
    assert_eq!(sim.control("batt 15000"), "ok");
    for id in [k, a] {
        sample_until(id, &names, "battery", |s| value(s, "batt_volt") == 15_000);
    }
    assert_eq!(sim.control("stall knee 1"), "ok");
    std::thread::sleep(Duration::from_millis(20));
    let frozen = value(&sample(k, &names), "state_time");
    let ankle_t = value(&sample(a, &names), "state_time");
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(
        value(&sample(k, &names), "state_time"),
        frozen,
        "a stalled knee sends nothing"
    );
    assert!(value(&sample(a, &names), "state_time") > ankle_t + 50);
    assert_eq!(sim.control("stall knee 0"), "ok");
    sample_until(k, &names, "samples again", |s| {
        value(s, "state_time") > frozen
    });
    assert!(sim.control("reboot knee").starts_with("error"));
    assert!(
        sim.events()
            .iter()
            .any(|e| e["event"] == "control" && e["line"] == "temp ankle 85")
    );
    close(k);
    close(a);
}
