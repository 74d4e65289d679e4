//! The supervisor: process table → running, watched stack → run summary.
//!
//! It starts the `[[process]]` table in order (each must report ready before the next starts),
//! then watches every process and decides the system state it publishes on
//! `osl/supervisor/state` (obeyed by hwio; states and transitions in [`monitor`]):
//! * **deadline monitoring**: hwio's per-cycle trace tells every refused or missing command; the
//!   miss latch turns repeated misses into SAFE;
//! * **progress monitoring**: a process whose heartbeat (hwio: its cycle trace) stops advancing
//!   is hung even though it is alive (a SIGSTOPped process keeps its iceoryx2 node alive); it is
//!   killed and handled like a crash;
//! * **one-for-one restarts** of a process that exited or hung (policy `permanent`), within the
//!   restart intensity; beyond it the system goes to FAULT and stays in the safe law;
//! * **re-arm** from SAFE only when everything is healthy and the leg is in a safe posture.
//!
//! hwio does not need the supervisor to keep the leg safe: its gate falls back to the safe law
//! when the state is not a fresh ACTIVE. So hwio is the one child that does **not** get
//! PR_SET_PDEATHSIG: it outlives a crashed supervisor (in the safe law after
//! `system.supervisor_state_timeout_ms`), and a restarted supervisor replaces it (SIGTERM, its
//! exit leaves the actuators to their own command timeout for the moment of the swap). Every
//! other child gets SIGTERM when the supervisor dies.

use std::collections::BTreeMap;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use osl_config::{ProcessCfg, ProcessRole, RestartPolicy, RtConfig};
use osl_ipc::{Bus, Publisher, Subscriber, topic};
use osl_msgs::{
    CommandSource, CycleTrace, RunState, ServiceStatus, StateReason, SupervisorState, SystemState,
};

pub mod monitor;
mod summary;
use monitor::{Event, Fsm, InferFailure, MissLatch, Rearm, RestartBudget, latch_counts};
pub use summary::{ProcessSummary, RunSummary, SupervisorSummary};

/// What `run` needs (the command line).
#[derive(Debug, Clone)]
pub struct Options {
    /// rt-config file.
    pub config: PathBuf,
    /// Timed run length, or until SIGINT/SIGTERM.
    pub duration: Option<Duration>,
    /// Where to write the JSON summary.
    pub summary_json: Option<PathBuf>,
    /// Policy override.
    pub policy: Option<String>,
    /// Prefix override.
    pub prefix: Option<String>,
    /// Where the logger writes its MCAP files (`OSL_LOG_DIR` of every child).
    pub log_dir: PathBuf,
}

/// Parses a run length such as `60s`, `2m`, `1m 30s` or `500ms` (humantime syntax); it must be
/// positive.
pub fn parse_duration(s: &str) -> Result<Duration, String> {
    match humantime::parse_duration(s.trim()) {
        Ok(d) if !d.is_zero() => Ok(d),
        Ok(_) => Err(format!("{s:?}: the duration must be positive")),
        Err(e) => Err(format!(
            "{s:?} is not a duration like 60s, 2m or 500ms ({e})"
        )),
    }
}

/// Where a supervised process is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Spawned, not yet ready.
    Starting,
    /// Reported ready.
    Ready,
    /// Exited (or killed); waiting for a restart decision.
    Exited,
}

struct Running {
    cfg: ProcessCfg,
    exe: PathBuf,
    child: Child,
    pid: u32,
    report: PathBuf,
    exit: Option<std::process::ExitStatus>,
    phase: Phase,
    started: Instant,
    restarts: u32,
    heartbeat: u64,
    progress_at: Instant,
    /// Killed by the supervisor because it stopped making progress.
    hung: bool,
    /// Command channel of an inference process.
    channel: Option<u8>,
    /// An inference process reports its models' history full.
    warm: bool,
}

/// Finds the executable of `command`: a bare name is looked up beside our own executable.
fn resolve(command: &str) -> anyhow::Result<PathBuf> {
    let p = Path::new(command);
    let path = if p.components().count() > 1 {
        p.to_path_buf()
    } else {
        let me = std::env::current_exe().context("locating osl-supervisor's own executable")?;
        me.parent()
            .map(|d| d.join(command))
            .unwrap_or_else(|| p.to_path_buf())
    };
    if !path.is_file() {
        bail!(
            "executable {} for process {command:?} does not exist (build it with `cargo build --release`)",
            path.display()
        );
    }
    Ok(path)
}

struct Stack {
    bus: Bus,
    state_pub: Publisher<SupervisorState>,
    status_sub: Subscriber<ServiceStatus>,
    trace_sub: Subscriber<CycleTrace>,
    state: SupervisorState,
    last_state_pub: Option<Instant>,
    state_period: Duration,
    fsm: Fsm,
    latest_status: BTreeMap<u32, ServiceStatus>,
}

impl Stack {
    fn publish_state(&mut self) {
        self.state.state = self.fsm.state() as u8;
        self.state.reason = self.fsm.reason() as u8;
        self.state.safe_entries = self.fsm.safe_entries;
        self.state.seq += 1;
        self.state.t_mono_ns = osl_rt::now_ns();
        self.state_pub.update_connections();
        let _ = self.state_pub.send(&self.state);
        self.last_state_pub = Some(Instant::now());
    }

    /// Makes the hot standby's channel the live one and tells hwio at once.
    fn promote(&mut self) {
        let to = 1 - self.state.live_channel;
        tracing::warn!(
            channel = to,
            "hot standby promoted: its commands are the live ones"
        );
        self.state.live_channel = to;
        self.state.standby_ok = 0;
        self.publish_state();
    }

    /// Applies `e`; a changed state is published at once (hwio acts on it in its next cycle).
    fn event(&mut self, e: Event) {
        let from = self.fsm.state();
        if self.fsm.apply(e, osl_rt::now_ns()) {
            let (to, reason) = (self.fsm.state(), self.fsm.reason());
            if to == SystemState::Active || to == SystemState::Standby {
                tracing::info!(from = from.as_str(), to = to.as_str(), "system state");
            } else {
                tracing::warn!(
                    from = from.as_str(),
                    to = to.as_str(),
                    reason = reason.as_str(),
                    "system state"
                );
            }
            self.publish_state();
        }
    }

    fn tick(&mut self) {
        if self
            .last_state_pub
            .is_none_or(|t| t.elapsed() >= self.state_period)
        {
            self.publish_state();
        }
        self.status_sub.update_connections();
        while let Ok(Some(s)) = self.status_sub.try_recv() {
            self.latest_status.insert(s.pid, s);
        }
    }
}

fn spawn(
    p: &ProcessCfg,
    exe: &Path,
    opts: &Options,
    prefix: &str,
    run_dir: &Path,
    cycles: Option<u64>,
    channel: Option<u8>,
) -> anyhow::Result<Running> {
    let report = run_dir.join(format!("{}.json", p.name));
    let mut cmd = Command::new(exe);
    cmd.arg("--config")
        .arg(&opts.config)
        .arg("--prefix")
        .arg(prefix)
        .arg("--report")
        .arg(&report)
        .arg("--name")
        .arg(&p.name)
        .args(&p.args)
        .env("OSL_LOG_DIR", &opts.log_dir);
    match p.role {
        ProcessRole::Hwio => {
            if let Some(n) = cycles {
                cmd.arg("--cycles").arg(n.to_string());
            }
        }
        ProcessRole::Infer => {
            if let Some(pol) = &opts.policy {
                cmd.arg("--policy").arg(pol);
            }
        }
        ProcessRole::Other => {}
    }
    let deathsig = p.role != ProcessRole::Hwio;
    // SAFETY: setpgid and prctl are async-signal-safe. Own process group: a Ctrl-C in the
    // terminal reaches only the supervisor, which then stops the stack in order (hwio last, so the
    // final cycles run the safe law). PDEATHSIG for everything but hwio: those stop when the
    // supervisor dies, while hwio keeps the leg in its safe law (see the crate docs).
    unsafe {
        cmd.pre_exec(move || {
            libc::setpgid(0, 0);
            if deathsig {
                libc::prctl(
                    libc::PR_SET_PDEATHSIG,
                    libc::SIGTERM as libc::c_ulong,
                    0,
                    0,
                    0,
                );
            }
            Ok(())
        });
    }
    let child = cmd
        .spawn()
        .with_context(|| format!("starting {} ({})", p.name, exe.display()))?;
    let pid = child.id();
    tracing::info!(process = p.name, pid, "started");
    Ok(Running {
        cfg: p.clone(),
        exe: exe.to_path_buf(),
        child,
        pid,
        report,
        exit: None,
        phase: Phase::Starting,
        started: Instant::now(),
        restarts: 0,
        heartbeat: 0,
        progress_at: Instant::now(),
        hung: false,
        channel,
        warm: false,
    })
}

fn signal(pid: u32, sig: libc::c_int) {
    // SAFETY: kill on a pid we spawned and have not reaped yet.
    unsafe { libc::kill(pid as libc::pid_t, sig) };
}

/// True while `pid` exists and is not a zombie.
fn pid_alive(pid: i32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        // The state follows the parenthesised command name, which may itself contain spaces.
        Ok(s) => s
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().next())
            .is_some_and(|st| st != "Z" && st != "X"),
        Err(_) => false,
    }
}

/// Stops processes of our table left running on `prefix` by a supervisor that died (hwio
/// outlives it by design): SIGTERM, then SIGKILL after `grace`.
fn replace_orphans(orphans: &[osl_ipc::NodeInfo], grace: Duration) {
    for n in orphans {
        tracing::warn!(
            process = n.name,
            pid = n.pid,
            "replacing a process left running by a supervisor that died"
        );
        // SAFETY: plain kill on a pid the bus reports as a live node of this stack.
        unsafe { libc::kill(n.pid, libc::SIGTERM) };
    }
    let t0 = Instant::now();
    while orphans.iter().any(|n| pid_alive(n.pid)) {
        if t0.elapsed() > grace {
            for n in orphans.iter().filter(|n| pid_alive(n.pid)) {
                tracing::warn!(process = n.name, pid = n.pid, "did not stop, killing");
                // SAFETY: as above.
                unsafe { libc::kill(n.pid, libc::SIGKILL) };
            }
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let t1 = Instant::now();
    while orphans.iter().any(|n| pid_alive(n.pid)) && t1.elapsed() < Duration::from_secs(2) {
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Stops every process that still runs, in reverse start order: SIGTERM, then SIGKILL after
/// `grace`.
fn stop_all(procs: &mut [Running], grace: Duration) {
    for r in procs.iter_mut().rev() {
        if r.exit.is_some() {
            continue;
        }
        if let Ok(Some(st)) = r.child.try_wait() {
            r.exit = Some(st);
            continue;
        }
        signal(r.pid, libc::SIGTERM);
        let t0 = Instant::now();
        loop {
            match r.child.try_wait() {
                Ok(Some(st)) => {
                    r.exit = Some(st);
                    break;
                }
                Ok(None) if t0.elapsed() < grace => std::thread::sleep(Duration::from_millis(5)),
                _ => {
                    tracing::warn!(
                        process = r.cfg.name,
                        "did not stop on SIGTERM in time, killing"
                    );
                    let _ = r.child.kill();
                    r.exit = r.child.wait().ok();
                    break;
                }
            }
        }
    }
}

fn exit_text(st: &std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (st.code(), st.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(s)) => format!("signal {s}"),
        _ => "unknown status".into(),
    }
}

/// The process table in start order: by `start_order`, dependencies first (the config loader
/// guarantees they have a smaller `start_order` and no cycles).
fn start_order(cfg: &RtConfig) -> Vec<ProcessCfg> {
    let mut table = cfg.processes.clone();
    table.sort_by_key(|p| p.start_order);
    table
}

/// systemd's watchdog, fed only while hwio's 100 Hz loop makes progress.
struct SdWatchdog {
    every: Option<Duration>,
    last: Instant,
}

impl SdWatchdog {
    fn new() -> Self {
        SdWatchdog {
            every: sd_notify::watchdog_enabled().map(|d| d / 2),
            last: Instant::now(),
        }
    }

    fn feed(&mut self, hwio_progressing: bool) {
        if let Some(every) = self.every
            && hwio_progressing
            && self.last.elapsed() >= every
        {
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
            self.last = Instant::now();
        }
    }
}

/// Runs the stack. Errors before anything started (bad config, missing executables, a stack
/// already running on the prefix) are `Err`; failures of a running stack are reported in the
/// summary's `failure`.
pub fn run(opts: &Options) -> anyhow::Result<RunSummary> {
    let cpu = osl_svc::CpuClock::start();
    osl_rt::signals::install_stop_handlers();
    let cfg = RtConfig::load(&opts.config)?;
    let sup = cfg.supervisor.clone();
    let prefix = opts
        .prefix
        .clone()
        .unwrap_or_else(|| cfg.system.prefix.clone());
    let policy = opts
        .policy
        .clone()
        .unwrap_or_else(|| cfg.system.policy.as_str().to_string());
    let table = start_order(&cfg);
    let exes = table
        .iter()
        .map(|p| resolve(&p.command))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let grace = Duration::from_secs_f64(sup.stop_grace_ms / 1000.0);
    if cfg.faults.enabled {
        tracing::warn!("[faults] enabled: the services accept fault-injection requests");
    }

    // Monitors and loggers may attach to a stack at any time; only a supervisor means another
    // stack owns the prefix. Our own processes without a supervisor were left by one that died.
    let others = osl_ipc::list_alive(&prefix)?;
    if let Some(n) = others.iter().find(|n| n.name == "osl-supervisor") {
        bail!(
            "another osl-rt stack is running on prefix {prefix:?} ({} pid {}); stop it or use --prefix",
            n.name,
            n.pid
        );
    }
    let orphans: Vec<_> = others
        .into_iter()
        .filter(|n| table.iter().any(|p| p.name == n.name))
        .collect();
    replace_orphans(&orphans, grace);
    let removed = osl_ipc::cleanup_stack(&prefix)?;
    if removed > 0 {
        tracing::warn!(
            prefix,
            removed,
            "removed iceoryx2 state left by crashed processes"
        );
    }
    let bus = Bus::open(&prefix, "osl-supervisor")?;
    let state_pub = bus.publisher::<SupervisorState>(&topic::SUPERVISOR_STATE)?;
    let status_sub = bus
        .subscriber_with_buffer::<ServiceStatus>(&topic::STATUS, cfg.ipc.status_buffer as usize)?;
    let trace_sub = bus
        .subscriber_with_buffer::<CycleTrace>(&topic::CYCLE_TRACE, cfg.ipc.trace_buffer as usize)?;
    let mut stack = Stack {
        bus,
        state_pub,
        status_sub,
        trace_sub,
        state: SupervisorState {
            policy: if policy == "tcn" {
                CommandSource::Tcn
            } else {
                CommandSource::Impedance
            } as u8,
            ..Default::default()
        },
        last_state_pub: None,
        state_period: Duration::from_secs_f64(sup.state_period_ms / 1000.0),
        fsm: Fsm::default(),
        latest_status: BTreeMap::new(),
    };
    stack.publish_state();

    let run_dir = std::env::temp_dir().join(format!("osl-run-{}-{}", prefix, std::process::id()));
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let cycles = opts
        .duration
        .map(|d| (d.as_nanos() as f64 / cfg.period_ns() as f64).round() as u64);
    let ready_timeout = Duration::from_secs_f64(cfg.system.ready_timeout_ms / 1000.0);

    let mut procs: Vec<Running> = Vec::new();
    let mut failure: Option<String> = None;
    // Start in order, each must report ready before the next starts.
    'start: for (p, exe) in table.iter().zip(&exes) {
        let r = match spawn(
            p,
            exe,
            opts,
            &prefix,
            &run_dir,
            cycles,
            cfg.infer_channel(&p.name),
        ) {
            Ok(r) => r,
            Err(e) => {
                failure = Some(format!("{e:#}"));
                break;
            }
        };
        let pid = r.pid;
        procs.push(r);
        let t0 = Instant::now();
        loop {
            stack.tick();
            let _ = stack.trace_sub.latest();
            if stack
                .latest_status
                .get(&pid)
                .is_some_and(|s| s.state == RunState::Ready as u8)
            {
                tracing::info!(process = p.name, pid, "ready");
                if let Some(r) = procs.last_mut() {
                    r.phase = Phase::Ready;
                    r.progress_at = Instant::now();
                }
                break;
            }
            if let Some(r) = procs.last_mut()
                && let Ok(Some(st)) = r.child.try_wait()
            {
                r.exit = Some(st);
                r.phase = Phase::Exited;
                if !p.critical {
                    tracing::warn!(
                        process = p.name,
                        "exited during start-up ({}); the stack goes on without it",
                        exit_text(&st)
                    );
                    break;
                }
                failure = Some(format!(
                    "{} exited during start-up ({})",
                    p.name,
                    exit_text(&st)
                ));
                break 'start;
            }
            if t0.elapsed() > ready_timeout {
                if !p.critical {
                    // The watch kills and restarts it if it never gets ready.
                    tracing::warn!(
                        process = p.name,
                        "not ready within {} ms; starting the rest without waiting",
                        cfg.system.ready_timeout_ms
                    );
                    break;
                }
                failure = Some(format!(
                    "{} did not report ready within {} ms",
                    p.name, cfg.system.ready_timeout_ms
                ));
                break 'start;
            }
            if osl_rt::signals::stop_requested() {
                break 'start;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    let mut armed_at = None;
    let mut armed_cycles = 0u64;
    if failure.is_none() && !osl_rt::signals::stop_requested() {
        stack.event(Event::AllReady);
        armed_at = Some(Instant::now());
        tracing::info!(prefix, policy, "all processes ready: ACTIVE");
        let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
        let mut w = Watch {
            latch: MissLatch::new(&sup),
            budget: RestartBudget::new(&sup),
            other_budget: RestartBudget::new(&sup),
            rearm: Rearm::from_config(&cfg),
            progress_timeout: Duration::from_secs_f64(sup.progress_timeout_ms / 1000.0),
            ready_timeout,
            cycles,
            armed_cycles: 0,
            period_s: cfg.period_ns() as f64 * 1e-9,
            fault: None,
        };
        let mut sd = SdWatchdog::new();
        let ctx = SpawnCtx {
            opts,
            prefix: &prefix,
            run_dir: &run_dir,
        };
        failure = w.watch(&mut stack, &mut procs, &ctx, &mut sd, armed_at);
        armed_cycles = w.armed_cycles;
        if failure.is_none() {
            failure = w.fault;
        }
    }
    let active_s = armed_at.map(|t| t.elapsed().as_secs_f64()).unwrap_or(0.0);
    stack.event(Event::Stop);
    stack.publish_state();
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
    stop_all(&mut procs, grace);
    if let Some(f) = &failure {
        tracing::error!("{f}");
    }
    let t0 = stack.fsm.transitions.first().map_or(0, |t| t.t_ns);
    let sup_summary = SupervisorSummary {
        transitions: stack
            .fsm
            .transitions
            .iter()
            .map(|t| {
                (
                    (t.t_ns.saturating_sub(t0)) as f64 * 1e-9,
                    t.from.as_str(),
                    t.to.as_str(),
                    t.reason.as_str(),
                )
            })
            .collect(),
        safe_entries: stack.fsm.safe_entries,
        restarts: procs.iter().map(|r| r.restarts).sum(),
        armed_cycles,
        cpu: Some(cpu.read()),
    };
    drop(stack.bus);

    let summary = RunSummary::collect(&cfg, &policy, &procs_summaries(&procs), failure, active_s)
        .with_supervisor(sup_summary);
    let _ = std::fs::remove_dir_all(&run_dir);
    if let Some(path) = &opts.summary_json {
        osl_svc::write_report(path, &summary.json())?;
    }
    Ok(summary)
}

struct SpawnCtx<'a> {
    opts: &'a Options,
    prefix: &'a str,
    run_dir: &'a Path,
}

/// The watching half of the supervisor (after the first ACTIVE).
struct Watch {
    latch: MissLatch,
    budget: RestartBudget,
    /// The restarts of the processes the leg does not depend on (`critical = false`): their
    /// own, so a crash-looping one can never use up the stack's.
    other_budget: RestartBudget,
    rearm: Rearm,
    progress_timeout: Duration,
    ready_timeout: Duration,
    cycles: Option<u64>,
    armed_cycles: u64,
    period_s: f64,
    /// Set when the system went to FAULT.
    fault: Option<String>,
}

impl Watch {
    /// Watches until a stop request, the end of a timed run, or a failure of a process whose
    /// policy is `never` (returned).
    fn watch(
        &mut self,
        stack: &mut Stack,
        procs: &mut [Running],
        ctx: &SpawnCtx<'_>,
        sd: &mut SdWatchdog,
        armed_at: Option<Instant>,
    ) -> Option<String> {
        let hwio_i = procs.iter().position(|r| r.cfg.role == ProcessRole::Hwio);
        loop {
            let _ = stack.trace_sub.wait_until(osl_rt::now_ns() + 5_000_000);
            stack.tick();
            if osl_rt::signals::stop_requested() {
                tracing::info!("stop requested");
                return None;
            }
            let now = Instant::now();
            let mut hw_fault = 0u8;
            for r in procs.iter_mut() {
                let Some(st) = stack.latest_status.get(&r.pid) else {
                    continue;
                };
                if r.cfg.role == ProcessRole::Hwio && r.phase != Phase::Exited {
                    hw_fault |= st.hw_fault & osl_msgs::hw_fault::FAULTS;
                }
                if st.heartbeat != r.heartbeat {
                    r.heartbeat = st.heartbeat;
                    r.progress_at = now;
                }
                r.warm = st.warm == 1;
                if r.phase == Phase::Starting && st.state == RunState::Ready as u8 {
                    tracing::info!(process = r.cfg.name, pid = r.pid, "ready again");
                    r.phase = Phase::Ready;
                    r.progress_at = now;
                }
            }
            while let Ok(Some(t)) = stack.trace_sub.try_recv() {
                if let Some(i) = hwio_i {
                    procs[i].progress_at = now;
                }
                if t.armed == 1 {
                    self.armed_cycles += 1;
                    if self.latch.feed(t.t_mono_ns, latch_counts(&t)) {
                        stack.event(Event::Latch(StateReason::Misses));
                        self.latch.reset();
                        self.rearm.reset();
                    }
                }
                self.rearm.feed(&t);
            }
            for i in 0..procs.len() {
                if procs[i].phase == Phase::Exited {
                    continue;
                }
                let Ok(Some(st)) = procs[i].child.try_wait() else {
                    continue;
                };
                procs[i].exit = Some(st);
                procs[i].phase = Phase::Exited;
                let r = &procs[i];
                // hwio ends a timed run itself, with success, after its active cycles.
                if r.cfg.role == ProcessRole::Hwio && st.success() && self.cycles.is_some() {
                    tracing::info!("timed run complete");
                    return None;
                }
                let reason = if r.hung {
                    StateReason::ProcessHung
                } else {
                    StateReason::ProcessExited
                };
                let what = format!(
                    "{} (pid {}) {} ({})",
                    r.cfg.name,
                    r.pid,
                    if r.hung {
                        "stopped making progress and was killed"
                    } else {
                        "exited unexpectedly"
                    },
                    exit_text(&st)
                );
                let latch = procs[i].cfg.critical
                    && Self::infer_failure(stack, &procs[i]) == InferFailure::Latch;
                if let Some(f) = self.failed(stack, procs, i, reason, latch, &what, ctx) {
                    return Some(f);
                }
            }
            let hwio_progressing = hwio_i.is_some_and(|i| {
                procs[i].phase == Phase::Ready
                    && procs[i].progress_at.elapsed() < self.progress_timeout
            });
            for r in procs.iter_mut() {
                let stalled = match r.phase {
                    Phase::Ready => {
                        // Without frames nothing downstream of hwio can make progress.
                        (r.cfg.role == ProcessRole::Hwio || hwio_progressing)
                            && r.progress_at.elapsed() > self.progress_timeout
                    }
                    Phase::Starting => r.started.elapsed() > self.ready_timeout,
                    Phase::Exited => false,
                };
                if stalled && !r.hung {
                    tracing::warn!(
                        process = r.cfg.name,
                        pid = r.pid,
                        "no progress for {} ms: killing it",
                        r.progress_at.elapsed().as_millis()
                    );
                    r.hung = true;
                    signal(r.pid, libc::SIGKILL);
                    if r.cfg.critical && Self::infer_failure(stack, r) == InferFailure::Latch {
                        stack.event(Event::Latch(StateReason::ProcessHung));
                        self.rearm.reset();
                    }
                }
            }
            // hwio's own reaction to a hardware fault (zero torque, safe law, re-arm required)
            // does not need the supervisor; SAFE says so to everyone else and holds until hwio
            // reports the bits clear, after which the usual re-arm rule applies.
            if hw_fault != 0 {
                if stack.fsm.state() == SystemState::Active {
                    tracing::warn!(hw_fault, "hwio reports a hardware fault");
                }
                stack.event(Event::Latch(StateReason::HardwareFault));
                self.rearm.reset();
            }
            self.update_standby(stack, procs);
            // A standby still starting does not hold the re-arm back: the leg never has its
            // commands until it is warm and promoted.
            let live = stack.state.live_channel;
            let healthy = hw_fault == 0
                && hwio_progressing
                && procs.iter().all(|r| {
                    (r.phase == Phase::Ready && !r.hung)
                        || r.channel.is_some_and(|c| c != live)
                        || !r.cfg.critical
                });
            if stack.fsm.state() == SystemState::Safe && self.rearm.ready(healthy) {
                stack.event(Event::Rearm);
                self.latch.reset();
            }
            if stack.fsm.state() == SystemState::Fault
                && let (Some(n), Some(t)) = (self.cycles, armed_at)
                && t.elapsed().as_secs_f64() >= n as f64 * self.period_s
            {
                tracing::error!("timed run ends in FAULT");
                return None;
            }
            sd.feed(hwio_progressing);
        }
    }

    /// The hot standby's channel state: `standby_ok` is published while the non-live inference
    /// process is ready, warm and progressing; a live channel that is gone (exited, hung,
    /// restarting) is replaced by such a standby at once, also from SAFE.
    fn update_standby(&mut self, stack: &mut Stack, procs: &[Running]) {
        let usable = |r: &Running| {
            r.phase == Phase::Ready
                && !r.hung
                && r.warm
                && r.progress_at.elapsed() < self.progress_timeout
        };
        let live = stack.state.live_channel;
        let of = |ch: u8| procs.iter().find(|r| r.channel == Some(ch));
        let ok = of(1 - live).is_some_and(usable);
        let live_gone = of(live).is_some_and(|r| r.phase != Phase::Ready || r.hung);
        if ok && live_gone {
            stack.promote();
        } else if u8::from(ok) != stack.state.standby_ok {
            stack.state.standby_ok = u8::from(ok);
            stack.publish_state();
        }
    }

    /// What the failure of `r` means: for an inference process with a hot standby in the table,
    /// a promotion (done here) or nothing; otherwise a latch into SAFE.
    fn infer_failure(stack: &mut Stack, r: &Running) -> InferFailure {
        let Some(ch) = r.channel else {
            return InferFailure::Latch;
        };
        let d = InferFailure::of(ch, stack.state.live_channel, stack.state.standby_ok == 1);
        match d {
            InferFailure::Promote => stack.promote(),
            // A hung process was judged when it was killed; its exit is the same failure.
            InferFailure::StandbyLost if !r.hung => {
                tracing::warn!(process = r.cfg.name, "the hot standby failed");
            }
            InferFailure::StandbyLost => {}
            InferFailure::Latch => {}
        }
        d
    }

    /// A process exited or was killed: restart it alone if its policy and the intensity allow;
    /// `latch`: the failure also puts the system in SAFE. Returns the run's failure for policy
    /// `never`.
    #[allow(clippy::too_many_arguments)]
    fn failed(
        &mut self,
        stack: &mut Stack,
        procs: &mut [Running],
        i: usize,
        reason: StateReason,
        latch: bool,
        what: &str,
        ctx: &SpawnCtx<'_>,
    ) -> Option<String> {
        tracing::error!("{what}");
        let critical = procs[i].cfg.critical;
        if procs[i].cfg.restart == RestartPolicy::Never {
            // A process the leg does not depend on ends nothing by ending.
            return critical.then(|| what.to_string());
        }
        if latch {
            stack.event(Event::Latch(reason));
            self.rearm.reset();
            self.latch.reset();
        }
        if !critical && !self.other_budget.allow(osl_rt::now_ns()) {
            tracing::error!(
                "{what}: restarted {} times in {} s; the stack goes on without it",
                self.other_budget.intensity(),
                self.other_budget.period_s()
            );
            return None;
        }
        if critical && stack.fsm.state() == SystemState::Fault {
            return None;
        }
        if critical && !self.budget.allow(osl_rt::now_ns()) {
            let msg = format!(
                "restart intensity exceeded ({} restarts in {} s): {what}; staying in the safe law (FAULT)",
                self.budget.intensity(),
                self.budget.period_s()
            );
            tracing::error!("{msg}");
            stack.event(Event::GiveUp(StateReason::RestartIntensity));
            self.fault = Some(msg);
            return None;
        }
        let r = &procs[i];
        let remaining = self
            .cycles
            .map(|n| n.saturating_sub(self.armed_cycles).max(1));
        match spawn(
            &r.cfg,
            &r.exe,
            ctx.opts,
            ctx.prefix,
            ctx.run_dir,
            remaining,
            r.channel,
        ) {
            Ok(mut new) => {
                new.restarts = r.restarts + 1;
                tracing::warn!(
                    process = new.cfg.name,
                    pid = new.pid,
                    restarts = new.restarts,
                    "restarted (one-for-one)"
                );
                stack.state.restarts += 1;
                procs[i] = new;
                None
            }
            Err(e) if !critical => {
                tracing::error!(
                    "restarting {}: {e:#}; the stack goes on without it",
                    r.cfg.name
                );
                None
            }
            Err(e) => {
                let msg = format!("restarting {}: {e:#}", r.cfg.name);
                stack.event(Event::GiveUp(StateReason::StartFailed));
                self.fault = Some(msg);
                None
            }
        }
    }
}

fn procs_summaries(procs: &[Running]) -> Vec<ProcessSummary> {
    procs
        .iter()
        .map(|r| ProcessSummary {
            name: r.cfg.name.clone(),
            role: r.cfg.role,
            pid: r.pid,
            restarts: r.restarts,
            exit: r.exit.as_ref().map(exit_text),
            report: std::fs::read_to_string(&r.report)
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok()),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations() {
        assert_eq!(parse_duration("60s"), Ok(Duration::from_secs(60)));
        assert_eq!(parse_duration("2m"), Ok(Duration::from_secs(120)));
        assert_eq!(parse_duration("500ms"), Ok(Duration::from_millis(500)));
        assert!(parse_duration("0s").is_err());
        assert!(
            parse_duration("sixty")
                .expect_err("refused")
                .contains("sixty")
        );
    }
}
