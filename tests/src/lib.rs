//! Helpers for the system tests: locating the built binaries, private stack prefixes, configs
//! derived from `rt-config/sim.toml`, and child processes that never outlive a test.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The directory holding the workspace's binaries of the profile the tests were built with.
pub fn bin_dir() -> PathBuf {
    // Test executables live in target/<profile>/deps/; the binaries one level up.
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(Path::parent)
        .expect("target/<profile> directory")
        .to_path_buf()
}

/// Path of the workspace binary `name`; panics with instructions when it was not built.
pub fn bin(name: &str) -> PathBuf {
    let p = bin_dir().join(name);
    assert!(
        p.is_file(),
        "{} not found: the system tests run the real binaries; build them first with the same profile \
         (e.g. `cargo build --release --workspace --bins`)",
        p.display()
    );
    p
}

/// The repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A stack prefix no other test (or test run) uses.
pub fn unique_prefix(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    let n = N.fetch_add(1, Ordering::Relaxed);
    let mut p = format!("t{}{}{}", tag, std::process::id(), n);
    p.truncate(osl_ipc::MAX_PREFIX_LEN);
    p
}

/// Holds the caller to one real-time stack at a time within a test binary. The fault tests judge
/// timing-dependent reactions (a re-arm must meet a landing within
/// `supervisor.rearm_landing_window_ms`); five stacks at once on a 2-core machine starve the
/// supervisor past every landing, which is the test's load, not the leg's (a leg runs one stack).
pub fn one_stack_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    // A failed test poisons the lock; the next one still runs alone.
    LOCK.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Where sim.toml's hot-standby `[[process]]` entry begins (it is the file's last entry).
pub const STANDBY_ENTRY: &str = "\n# Hot standby:";

/// `rt-config/sim.toml` without its hot standby (one infer, as a smaller deployment runs it),
/// written into `dir`.
pub fn single_infer_config(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(repo_root().join("rt-config/sim.toml"))
        .expect("rt-config/sim.toml");
    let at = text
        .find(STANDBY_ENTRY)
        .expect("sim.toml ends with the hot-standby entry");
    let standby = &text[at..];
    config_with(dir, &[(standby, "\n")])
}

/// `rt-config/sim.toml` with textual replacements applied, written into `dir`.
pub fn config_with(dir: &Path, replacements: &[(&str, &str)]) -> PathBuf {
    let mut text = std::fs::read_to_string(repo_root().join("rt-config/sim.toml"))
        .expect("rt-config/sim.toml");
    for (from, to) in replacements {
        assert!(text.contains(from), "sim.toml has no {from:?} to replace");
        text = text.replace(from, to);
    }
    // The model paths are relative to the config file, which no longer sits in rt-config/.
    let models = repo_root().join("models");
    text = text.replace("\"../models/", &format!("\"{}/", models.display()));
    let p = dir.join("test.toml");
    std::fs::write(&p, text).expect("write config");
    p
}

/// osl-supervisor on `config` and stack `prefix`, with `extra` arguments.
pub fn supervisor(config: &Path, prefix: &str, extra: &[&str]) -> Proc {
    let mut args = vec![
        "--config",
        config.to_str().expect("utf-8"),
        "--prefix",
        prefix,
    ];
    args.extend_from_slice(extra);
    Proc::start(&bin("osl-supervisor"), &args)
}

/// Runs a timed stack (`--duration`, plus `extra` arguments) to its end and requires success;
/// returns the supervisor's stdout and the run summary, written to `dir/run.json`.
pub fn timed_run(
    cfg: &Path,
    prefix: &str,
    duration: &str,
    dir: &Path,
    extra: &[&str],
) -> (String, serde_json::Value) {
    let summary = dir.join("run.json");
    let mut args = vec![
        "--duration",
        duration,
        "--summary-json",
        summary.to_str().expect("utf-8"),
    ];
    args.extend_from_slice(extra);
    let out = supervisor(cfg, prefix, &args)
        .wait_timeout(Duration::from_secs(90))
        .expect("timed run ends by itself");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j = serde_json::from_str(&std::fs::read_to_string(&summary).expect("summary written"))
        .expect("json");
    (stdout, j)
}

/// Stops a supervisor (SIGTERM) and requires a clean exit; returns its output.
pub fn stop(sup: Proc) -> Output {
    sup.signal(libc::SIGTERM);
    let out = sup
        .wait_timeout(Duration::from_secs(30))
        .expect("the stack stops");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Stops a supervisor started with `--summary-json summary` (SIGTERM), requires a clean exit and
/// returns the summary it wrote.
pub fn stop_and_summary(sup: Proc, summary: &Path) -> serde_json::Value {
    stop(sup);
    serde_json::from_str(&std::fs::read_to_string(summary).expect("summary written")).expect("json")
}

/// The MCAP files in `dir`, sorted (none when it does not exist).
pub fn mcap_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// A child process killed (SIGKILL) and reaped when dropped, so a failing test leaves nothing behind.
pub struct Proc {
    child: Option<Child>,
    pid: u32,
}

impl Proc {
    /// Starts `bin` with `args`, output captured.
    pub fn start(bin: &Path, args: &[&str]) -> Proc {
        Self::spawn(Command::new(bin).args(args))
    }

    /// Starts `bin` as the leader of a new process group, as a shell starts a foreground job, so
    /// [`Proc::ctrl_c`] can deliver what a terminal's Ctrl-C delivers.
    pub fn start_as_job(bin: &Path, args: &[&str]) -> Proc {
        use std::os::unix::process::CommandExt;
        Self::spawn(Command::new(bin).args(args).process_group(0))
    }

    /// SIGINT to the whole process group led by this child (what Ctrl-C in a terminal does).
    pub fn ctrl_c(&self) {
        // SAFETY: kill on the process group our own child leads.
        unsafe { libc::kill(-(self.pid as libc::pid_t), libc::SIGINT) };
    }

    fn spawn(cmd: &mut Command) -> Proc {
        // Recordings of test stacks go under target/, not into the source tree (the supervisor's
        // default is logs/ in the working directory); a test that checks them sets its own.
        if !cmd.get_envs().any(|(k, _)| k == "OSL_LOG_DIR") {
            cmd.env("OSL_LOG_DIR", bin_dir().join("test-logs"));
        }
        let child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn");
        let pid = child.id();
        Proc {
            child: Some(child),
            pid,
        }
    }

    /// Process id.
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// Sends `sig`.
    pub fn signal(&self, sig: libc::c_int) {
        // SAFETY: kill on our own child; it is not reaped before `self` is consumed or dropped.
        unsafe { libc::kill(self.pid as libc::pid_t, sig) };
    }

    /// True while the child has not exited.
    pub fn running(&mut self) -> bool {
        self.child
            .as_mut()
            .is_some_and(|c| c.try_wait().ok().flatten().is_none())
    }

    /// Waits up to `timeout` for the exit and returns status and output; None on timeout.
    pub fn wait_timeout(mut self, timeout: Duration) -> Option<Output> {
        let t0 = Instant::now();
        let child = self.child.as_mut()?;
        loop {
            match child.try_wait().expect("try_wait") {
                Some(_) => break,
                None if t0.elapsed() > timeout => return None,
                None => std::thread::sleep(Duration::from_millis(10)),
            }
        }
        self.child
            .take()
            .map(|c| c.wait_with_output().expect("output"))
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(c) = self.child.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// True while a process with `pid` exists (and is not a zombie we could still reap).
pub fn pid_alive(pid: u32) -> bool {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"));
    match stat {
        Ok(s) => s.split_whitespace().nth(2).is_none_or(|st| st != "Z"),
        Err(_) => false,
    }
}

/// Polls `f` every 10 ms until it returns Some or `timeout` passes.
pub fn wait_for<T>(timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let t0 = Instant::now();
    while t0.elapsed() < timeout {
        if let Some(v) = f() {
            return Some(v);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    None
}

/// Every pid of a live node on stack `prefix`.
pub fn stack_pids(prefix: &str) -> Vec<i32> {
    osl_ipc::list_alive(prefix)
        .expect("list nodes")
        .into_iter()
        .map(|n| n.pid)
        .collect()
}

/// A fresh temporary directory.
pub fn tempdir() -> tempfile::TempDir {
    tempfile::tempdir().expect("tempdir")
}

/// `rt-config/sim.toml`, the base `osl-hw.toml` extends.
pub const SIM_TOML: &str = include_str!("../../rt-config/sim.toml");

/// Writes `text` (a config that extends `sim.toml`, e.g. a modified `osl-hw.toml`) to
/// `dir/name` with the base beside it, so the copy loads as the shipped file does.
pub fn write_extending_config(dir: &Path, name: &str, text: &str) -> PathBuf {
    std::fs::write(dir.join("sim.toml"), SIM_TOML).expect("write sim.toml");
    let p = dir.join(name);
    std::fs::write(&p, text).expect("write config");
    p
}

/// The devices of `rt-config/osl-paper-leg.toml` that the simulated ActPacks and IMUs of
/// `osl-actpack-sim` serve: (the shipped port, the file name in the test's directory).
pub const PAPER_LEG_PORTS: [(&str, &str); 4] = [
    ("/dev/ttyACM0", "knee.sock"),
    ("/dev/ttyACM1", "ankle.sock"),
    ("/dev/ttyACM2", "thigh.pty"),
    ("/dev/ttyACM3", "foot.pty"),
];

/// `text` (the paper leg's config) with every ActPack and MIP IMU port moved into `dir` (the
/// names of [`PAPER_LEG_PORTS`]) and the vendor's library replaced by `library`.
pub fn paper_leg_in(text: &str, dir: &Path, library: &Path) -> String {
    let mut t = text.to_string();
    let lib = "library = \"/opt/dephy/libfx_plan_stack.so\"";
    assert!(
        t.contains(lib),
        "the paper leg's config names the vendor's library"
    );
    t = t.replace(
        lib,
        &format!("library = {:?}", library.display().to_string()),
    );
    for (port, name) in PAPER_LEG_PORTS {
        let from = format!("port = \"{port}\"");
        assert!(t.contains(&from), "the paper leg's config has {from}");
        t = t.replace(
            &from,
            &format!("port = {:?}", dir.join(name).display().to_string()),
        );
    }
    t
}

/// Starts `osl-actpack-sim` on `config` with its device log (`sim.jsonl`) and control socket
/// (`control.sock`) in `dir`, plus `args`, and waits up to `timeout` until every device of
/// [`PAPER_LEG_PORTS`] and the control socket exist in `dir`.
pub fn start_actpack_sim(dir: &Path, config: &Path, args: &[&str], timeout: Duration) -> Proc {
    let (log, control) = (dir.join("sim.jsonl"), dir.join("control.sock"));
    let mut all = vec![
        "--config",
        config.to_str().expect("utf-8"),
        "--log",
        log.to_str().expect("utf-8"),
        "--control",
        control.to_str().expect("utf-8"),
    ];
    all.extend_from_slice(args);
    let sim = Proc::start(&bin("osl-actpack-sim"), &all);
    let ready = wait_for(timeout, || {
        let ports = PAPER_LEG_PORTS.iter().all(|(_, f)| dir.join(f).exists());
        (ports && control.exists()).then_some(())
    });
    assert!(ready.is_some(), "osl-actpack-sim did not listen");
    sim
}

/// Writes the i2c-stub registers of the joint encoders (knee at 0x41, ankle at 0x42: valid
/// readings of different angles) and the strain amplifier (every channel at mid-scale: an
/// unloaded load cell), what both backends' VM tests start from.
pub fn set_i2c_stub_joints_and_loadcell() {
    use osl_sensors::as5048b::{self, diag};
    use osl_sensors::i2c::{LinuxI2c, adapter_by_name};
    use osl_sensors::strain_amp::{self, MID};
    let path = adapter_by_name("SMBus stub driver").expect("i2c-stub loaded");
    let d = |addr: u8| LinuxI2c::open(&path, addr).expect("open stub chip");
    for (addr, reg, bytes) in [
        (
            0x41,
            as5048b::REG_AGC,
            as5048b::registers(1200, 100, diag::OCF, 4000).to_vec(),
        ),
        (
            0x42,
            as5048b::REG_AGC,
            as5048b::registers(300, 100, diag::OCF, 4000).to_vec(),
        ),
        (
            strain_amp::ADDR,
            strain_amp::REG_CH1_H,
            strain_amp::pack(&[MID; 6]).to_vec(),
        ),
    ] {
        i2c_stub_write(&mut d(addr), reg, &bytes);
    }
}

/// Writes `bytes` into an i2c-stub chip's registers from `reg` on, one byte at a time (the stub
/// takes byte writes).
pub fn i2c_stub_write(d: &mut osl_sensors::i2c::LinuxI2c, reg: u8, bytes: &[u8]) {
    use osl_sensors::i2c::I2cDevice;
    for (i, b) in bytes.iter().enumerate() {
        d.write_byte(reg + i as u8, *b).expect("write");
    }
}

/// The name of the kernel's i2c-stub adapter the VM tests run on.
pub const I2C_STUB: &str = "name:SMBus stub driver";

/// `rt-config/osl-hw.toml`'s I²C buses moved onto the VM's one i2c-stub adapter. A BNO055
/// answers at two addresses only (0x28, 0x29), and on the real leg two of the three IMUs share
/// 0x28 on different buses, so on the single stub the thigh IMU moves to 0x29 and the foot IMU
/// (0x29 on the real leg) is left out.
pub fn on_vm_i2c(hw_toml: &str) -> String {
    let mut t = hw_toml.to_string();
    for bus in ["/dev/i2c-1", "/dev/i2c-2", "/dev/i2c-3"] {
        t = t.replace(&format!("\"{bus}\""), &format!("\"{I2C_STUB}\""));
    }
    let foot = t.find("[hw.imu.foot]").expect("osl-hw.toml has a foot IMU");
    let end = t[foot + 1..]
        .find("\n[")
        .map_or(t.len(), |e| foot + 1 + e + 1);
    t.replace_range(foot..end, "");
    let thigh = t
        .find("[hw.imu.thigh]")
        .expect("osl-hw.toml has a thigh IMU");
    let at = thigh
        + t[thigh..]
            .find("address = 0x28")
            .expect("thigh IMU at 0x28");
    t.replace_range(at..at + "address = 0x28".len(), "address = 0x29");
    t
}
