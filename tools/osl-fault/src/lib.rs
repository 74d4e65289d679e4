//! osl-fault: injects faults into a running osl-rt stack and judges the reaction from what hwio
//! reports it applied (its per-cycle [`CycleTrace`], the black-box truth of what reached the
//! actuators), the supervisor's states and the simulator's fall count.
//!
//! Faults come in three kinds:
//! * **hooks** inside the services (inference: late, NaN, out of range, frozen, wrong seq;
//!   sensors: dropout, stuck, spike, NaN, load-cell saturation), requested over the bus with a
//!   [`FaultCommand`]. The hooks exist only when the rt-config says `[faults] enabled = true`,
//!   which is refused on hardware configurations;
//! * **signals** to real processes: SIGKILL and SIGSTOP of osl-infer, SIGKILL of osl-hwio and
//!   of osl-supervisor;
//! * **environment**: every core busy (CPU hog), iceoryx2 state left by a stack killed at once.
//!
//! The same code runs the system tests (`tests/tests/fault*.rs`) and `osl-fault matrix`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use osl_config::RtConfig;
use osl_ipc::{Bus, Publisher, Subscriber, topic};
use osl_msgs::{
    CommandSource, CycleTrace, FaultCommand, FaultKind, SensorFrame, ServiceKind, StateReason,
    SupervisorState, SystemState, verdict,
};
use rand::Rng;
use serde::Serialize;

/// One fault the harness knows how to inject.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// A hook fault (inference or sensor), see [`FaultKind`].
    Hook(FaultKind),
    /// SIGKILL of osl-infer (crash).
    InferKill,
    /// SIGSTOP of osl-infer (hang: the process and its iceoryx2 node stay alive).
    InferHang,
    /// SIGKILL of osl-hwio.
    HwioKill,
    /// SIGKILL of osl-supervisor; a new supervisor is started `SUPERVISOR_GAP` later.
    SupervisorKill,
    /// Every core busy for `CPU_HOG` while the stack runs.
    CpuHog,
    /// The whole stack SIGKILLed at once, then started again on the same prefix.
    StaleState,
}

/// How long the supervisor stays dead in [`Fault::SupervisorKill`] (hwio alone keeps the leg
/// safe meanwhile).
pub const SUPERVISOR_GAP: Duration = Duration::from_millis(500);
/// How long [`Fault::CpuHog`] keeps every core busy.
pub const CPU_HOG: Duration = Duration::from_millis(1500);
/// How long a hook fault lasts (long enough for the SAFE latch).
pub const HOOK_FAULT_MS: u32 = 300;
/// How long a frozen command lasts: a frozen impedance command is recognised only around the
/// next stance/swing transition, so it must span one.
pub const FROZEN_FAULT_MS: u32 = 1200;
/// A reaction later than this after a hook fault ended is not counted as its detection.
pub const DETECT_SLACK_MS: u64 = 300;

impl Fault {
    /// How long a hook fault lasts, ms.
    pub fn hook_duration_ms(self) -> u32 {
        if self == Fault::Hook(FaultKind::Frozen) {
            FROZEN_FAULT_MS
        } else {
            HOOK_FAULT_MS
        }
    }
}

impl Fault {
    /// Every fault, in report order.
    pub fn all() -> Vec<Fault> {
        let mut v = vec![Fault::InferKill, Fault::InferHang];
        v.extend(FaultKind::ALL.iter().map(|k| Fault::Hook(*k)));
        v.extend([
            Fault::HwioKill,
            Fault::SupervisorKill,
            Fault::CpuHog,
            Fault::StaleState,
        ]);
        v
    }

    /// Name on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Fault::Hook(k) => k.as_str(),
            Fault::InferKill => "infer_sigkill",
            Fault::InferHang => "infer_sigstop",
            Fault::HwioKill => "hwio_sigkill",
            Fault::SupervisorKill => "supervisor_sigkill",
            Fault::CpuHog => "cpu_hog",
            Fault::StaleState => "stale_state",
        }
    }

    /// The fault called `name`.
    pub fn parse(name: &str) -> Option<Fault> {
        Self::all().into_iter().find(|f| f.name() == name)
    }

    /// True when every corrupted command or frame of this fault breaks a rule of hwio's gate,
    /// so any of them applied is an unsafe command. A frozen command (within a gait phase) and a
    /// stuck frame (for its first cycles) look like valid ones: those applied are counted as
    /// `applied_before_detection` instead.
    pub fn breaks_a_gate_rule(self) -> bool {
        !matches!(
            self,
            Fault::Hook(FaultKind::Frozen) | Fault::Hook(FaultKind::SensorStuck)
        )
    }

    /// Whether one stack can take `n` of these in a row without exceeding the restart
    /// intensity: process faults get a fresh stack every few runs.
    fn runs_per_stack(self) -> usize {
        match self {
            Fault::InferKill | Fault::InferHang | Fault::HwioKill => 3,
            _ => 20,
        }
    }
}

/// Where in the gait a fault is injected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum GaitPhase {
    /// Foot loaded (the simulator's truth).
    Stance,
    /// Foot unloaded.
    Swing,
}

impl GaitPhase {
    /// Name in reports.
    pub fn name(self) -> &'static str {
        match self {
            GaitPhase::Stance => "stance",
            GaitPhase::Swing => "swing",
        }
    }
}

/// Writes `config` with `[faults] enabled = true` into `dir` and returns its path; refuses a
/// hardware configuration (the loader does).
pub fn faults_config(config: &Path, dir: &Path) -> anyhow::Result<PathBuf> {
    let mut cfg = RtConfig::load(config)?;
    cfg.faults.enabled = true;
    let abs = std::fs::canonicalize(config).unwrap_or_else(|_| config.to_path_buf());
    cfg.models.anchor(&abs);
    let text = toml::to_string(&cfg).context("writing the fault-injection config")?;
    let p = dir.join("faults.toml");
    std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
    RtConfig::load(&p).with_context(|| {
        format!(
            "{} cannot run with fault hooks (they are only for the simulator)",
            config.display()
        )
    })?;
    Ok(p)
}

/// A supervisor (and so a stack) started by the harness. Dropping it kills whatever of the stack
/// still runs.
pub struct StackRun {
    exe: PathBuf,
    config: PathBuf,
    prefix: String,
    sup: Option<Child>,
}

impl StackRun {
    /// Starts `osl-supervisor` (`exe`) with `config` on `prefix`, output discarded.
    pub fn start(exe: &Path, config: &Path, prefix: &str) -> anyhow::Result<StackRun> {
        let mut s = StackRun {
            exe: exe.to_path_buf(),
            config: config.to_path_buf(),
            prefix: prefix.to_string(),
            sup: None,
        };
        s.spawn_supervisor()?;
        Ok(s)
    }

    fn spawn_supervisor(&mut self) -> anyhow::Result<()> {
        let child = Command::new(&self.exe)
            .arg("--config")
            .arg(&self.config)
            .arg("--prefix")
            .arg(&self.prefix)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .with_context(|| format!("starting {}", self.exe.display()))?;
        self.sup = Some(child);
        Ok(())
    }

    /// The supervisor's pid.
    pub fn supervisor_pid(&self) -> Option<u32> {
        self.sup.as_ref().map(Child::id)
    }

    /// SIGKILLs the supervisor (and reaps it).
    pub fn kill_supervisor(&mut self) {
        if let Some(mut c) = self.sup.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Starts a new supervisor on the same prefix (after [`StackRun::kill_supervisor`]).
    pub fn restart_supervisor(&mut self) -> anyhow::Result<()> {
        self.kill_supervisor();
        self.spawn_supervisor()
    }

    /// SIGKILLs every process of the stack at once (supervisor first).
    pub fn kill_everything(&mut self) {
        let pids = stack_pids(&self.prefix);
        self.kill_supervisor();
        for p in pids {
            // SAFETY: plain kill on pids the bus reports as nodes of our private stack.
            unsafe { libc::kill(p, libc::SIGKILL) };
        }
    }

    /// Stops the stack the normal way (SIGTERM to the supervisor) and waits for it.
    pub fn stop(mut self) -> Option<std::process::ExitStatus> {
        let mut c = self.sup.take()?;
        // SAFETY: kill on our own, unreaped child.
        unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGTERM) };
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(20) {
            if let Ok(Some(st)) = c.try_wait() {
                return Some(st);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = c.kill();
        c.wait().ok()
    }
}

impl Drop for StackRun {
    fn drop(&mut self) {
        if self.sup.is_some() || !stack_pids(&self.prefix).is_empty() {
            self.kill_everything();
        }
    }
}

/// Pids of the live nodes of `prefix`, without this process.
pub fn stack_pids(prefix: &str) -> Vec<i32> {
    let me = std::process::id() as i32;
    osl_ipc::list_alive(prefix)
        .map(|v| v.into_iter().map(|n| n.pid).filter(|p| *p != me).collect())
        .unwrap_or_default()
}

/// Sends `sig` to the process whose node is called `name` on `prefix`; returns its pid.
pub fn signal_node(prefix: &str, name: &str, sig: libc::c_int) -> anyhow::Result<i32> {
    let nodes = osl_ipc::list_alive(prefix)?;
    let Some(n) = nodes.iter().find(|n| n.name == name) else {
        bail!("no live {name} on prefix {prefix:?}");
    };
    // SAFETY: kill on a pid the bus reports as a live node of the stack.
    if unsafe { libc::kill(n.pid, sig) } != 0 {
        bail!("signal {sig} to {name} (pid {}) failed", n.pid);
    }
    Ok(n.pid)
}

/// Everything observed on the bus.
#[derive(Debug, Default, Clone)]
pub struct Log {
    /// hwio's cycle traces in arrival order.
    pub traces: Vec<CycleTrace>,
    /// Supervisor states with their own time stamps.
    pub states: Vec<SupervisorState>,
    /// (time, falls counted by the simulator so far); restarts of hwio reset the count.
    pub falls: Vec<(u64, u32)>,
}

impl Log {
    /// Falls that happened after `t_ns` (across hwio restarts).
    pub fn falls_after(&self, t_ns: u64) -> u32 {
        let mut n = 0;
        let mut prev: Option<u32> = None;
        for (t, f) in &self.falls {
            if let Some(p) = prev
                && *t > t_ns
            {
                n += f.saturating_sub(p);
            }
            prev = Some(*f);
        }
        n
    }
}

/// Watches a stack and injects hook faults into it.
pub struct Observer {
    bus: Bus,
    traces: Subscriber<CycleTrace>,
    states: Subscriber<SupervisorState>,
    frames: Subscriber<SensorFrame>,
    faults: Publisher<FaultCommand>,
    seq: u64,
    /// What was observed so far.
    pub log: Log,
}

impl Observer {
    /// Joins stack `prefix` as node `osl-fault`.
    pub fn open(prefix: &str) -> anyhow::Result<Observer> {
        let bus = Bus::open(prefix, "osl-fault")?;
        Ok(Observer {
            traces: bus.subscriber::<CycleTrace>(&topic::CYCLE_TRACE)?,
            states: bus.subscriber::<SupervisorState>(&topic::SUPERVISOR_STATE)?,
            frames: bus.subscriber::<SensorFrame>(&topic::SENSOR_FRAME)?,
            faults: bus.publisher::<FaultCommand>(&topic::FAULT)?,
            seq: 0,
            log: Log::default(),
            bus,
        })
    }

    /// Waits (at most 5 ms) for traffic and records it.
    pub fn poll(&mut self) {
        let _ = self.traces.wait_until(osl_rt::now_ns() + 5_000_000);
        self.traces.update_connections();
        self.states.update_connections();
        self.frames.update_connections();
        while let Ok(Some(t)) = self.traces.try_recv() {
            self.log.traces.push(t);
        }
        while let Ok(Some(s)) = self.states.try_recv() {
            self.log.states.push(s);
        }
        while let Ok(Some(f)) = self.frames.try_recv() {
            self.log.falls.push((f.t_mono_ns, f.truth.falls));
        }
    }

    /// Records for `d`.
    pub fn run_for(&mut self, d: Duration) {
        let t0 = Instant::now();
        while t0.elapsed() < d {
            self.poll();
        }
    }

    /// Records until `f` holds (true) or `timeout` passes (false).
    pub fn until(&mut self, timeout: Duration, mut f: impl FnMut(&Log) -> bool) -> bool {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            self.poll();
            if f(&self.log) {
                return true;
            }
        }
        false
    }

    /// Waits until the last `cycles` traces were all applied policy commands.
    pub fn wait_applied(&mut self, cycles: usize, timeout: Duration) -> bool {
        self.until(timeout, |l| {
            l.traces.len() >= cycles
                && l.traces[l.traces.len() - cycles..]
                    .iter()
                    .all(|t| t.verdict == verdict::APPLIED)
        })
    }

    /// Waits for the start of `phase` (simulator truth), then a random part of it; true when
    /// the leg is still in `phase` then.
    pub fn wait_phase(&mut self, phase: GaitPhase, rng: &mut impl Rng, timeout: Duration) -> bool {
        let want = u8::from(phase == GaitPhase::Stance);
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            let n = self.log.traces.len();
            // The phase must begin after now: wait for the opposite phase, then for `phase`.
            if !self.until(timeout, |l| {
                l.traces.len() > n && l.traces.last().is_some_and(|t| t.truth_stance != want)
            }) {
                return false;
            }
            if !self.until(timeout, |l| {
                l.traces.last().is_some_and(|t| t.truth_stance == want)
            }) {
                return false;
            }
            // Stance lasts about 0.8 s and swing 0.5 s in level walking.
            let max_ms = if want == 1 { 400 } else { 250 };
            self.run_for(Duration::from_millis(rng.random_range(0..max_ms)));
            if self
                .log
                .traces
                .last()
                .is_some_and(|t| t.truth_stance == want && t.armed == 1)
            {
                return true;
            }
        }
        false
    }

    /// Requests hook fault `kind` for `duration_ms` with `param` (0: the hook's default).
    pub fn inject(&mut self, kind: FaultKind, duration_ms: u32, param: f32) -> anyhow::Result<()> {
        self.seq += 1;
        let cmd = FaultCommand {
            seq: self.seq,
            t_mono_ns: osl_rt::now_ns(),
            duration_ms,
            param,
            target: kind.target() as u8,
            fault: kind as u8,
            _reserved: [0; 6],
        };
        // Asked by name, not by counting receivers: the logger records fault requests too, so a
        // delivered request says nothing about whether the target's hooks exist.
        let target = target_name(kind);
        if !self
            .bus
            .subscriber_nodes(&self.faults)
            .iter()
            .any(|n| n.name == target)
        {
            bail!(
                "{target} does not listen for fault requests: is `[faults] enabled = true` in the stack's config?"
            );
        }
        self.faults.update_connections();
        self.faults.send(&cmd)?;
        Ok(())
    }
}

/// p50 and max of a set of milliseconds (null when empty).
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Stat {
    /// Median.
    pub p50: Option<f64>,
    /// Maximum.
    pub max: Option<f64>,
}

impl Stat {
    /// Of `v`.
    pub fn of(v: &[f64]) -> Stat {
        if v.is_empty() {
            return Stat::default();
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let r = |x: f64| (x * 100.0).round() / 100.0;
        Stat {
            p50: Some(r(s[(s.len() - 1) / 2])),
            max: Some(r(s[s.len() - 1])),
        }
    }
}

/// The outcome of one injection.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RunResult {
    /// Fault name.
    pub fault: &'static str,
    /// Phase of injection.
    pub phase: GaitPhase,
    /// Something reacted: hwio refused a command or the supervisor left ACTIVE.
    pub detected: bool,
    /// Injection → first refused command or first non-ACTIVE supervisor state, ms.
    pub detect_ms: Option<f64>,
    /// Injection → first cycle hwio applied its safe law, ms (none for hwio_sigkill: the
    /// simulated actuators of `--backend sim` die with hwio; the drives' own timeout is tested
    /// on the CAN path, see the README).
    pub safe_ms: Option<f64>,
    /// The first safe-law cycle was sent this long after that frame's command deadline, ms
    /// (negative when the command was refused before the deadline).
    pub safe_after_deadline_ms: Option<f64>,
    /// Corrupted commands or frames that broke a gate rule and were applied anyway.
    pub unsafe_commands: u32,
    /// Corrupted but plausible-looking commands or frames applied before a detector fired.
    pub applied_before_detection: u32,
    /// Largest torque change between consecutive cycles around the switch to the safe law, Nm.
    pub max_torque_step_nm: Option<f64>,
    /// Falls counted by the simulator after the injection.
    pub falls: u32,
    /// Policy commands applied again after the detection.
    pub recovered: bool,
    /// The hot standby answered cycles the live inference channel missed (no safe law then).
    pub standby: bool,
    /// Injection → first applied policy command after the detection, ms.
    pub recover_ms: Option<f64>,
    /// The supervisor went to SAFE (or FAULT).
    pub supervisor_safe: bool,
    /// Why, for each SAFE or FAULT state the supervisor published after the injection
    /// (`StateReason` names, consecutive repeats folded).
    pub safe_reasons: Vec<&'static str>,
}

/// Parameters of the evaluation.
#[derive(Debug, Clone, Copy)]
pub struct EvalParams {
    /// hwio's command deadline after the frame, ns.
    pub deadline_ns: u64,
    /// Safe-law ramp length, cycles.
    pub ramp_cycles: usize,
}

impl EvalParams {
    /// From the stack's configuration.
    pub fn of(cfg: &RtConfig) -> Self {
        EvalParams {
            deadline_ns: cfg.command_deadline_ns(),
            ramp_cycles: cfg.safe_law.ramp_cycles as usize,
        }
    }
}

fn ms(d: u64) -> f64 {
    (d as f64 / 1e4).round() / 100.0
}

/// Judges the reaction to `fault` injected at `t_f` (CLOCK_MONOTONIC ns) from `log`.
pub fn evaluate(log: &Log, t_f: u64, fault: Fault, phase: GaitPhase, p: EvalParams) -> RunResult {
    let first = log
        .traces
        .iter()
        .position(|t| t.t_mono_ns >= t_f)
        .unwrap_or(log.traces.len());
    let tr = &log.traces[first..];
    // A hook fault's reaction must come while it lasts (plus slack); a later refusal is
    // something else.
    let detect_by = match fault {
        Fault::Hook(_) => t_f + (u64::from(fault.hook_duration_ms()) + DETECT_SLACK_MS) * 1_000_000,
        _ => u64::MAX,
    };
    let refused = tr
        .iter()
        .position(|t| t.verdict != verdict::APPLIED && t.t_mono_ns <= detect_by);
    // A hot standby answering the live channel's missed cycles is the detection of a failed
    // live infer; its command is applied, so nothing is refused.
    let standby = tr
        .iter()
        .position(|t| t.standby_used == 1 && t.t_mono_ns <= detect_by);
    let sup_left = log.states.iter().find(|s| {
        s.t_mono_ns >= t_f && s.t_mono_ns <= detect_by && s.state != SystemState::Active as u8
    });
    // A hook fault reaches both infers, each from the next frame it answers after the request:
    // on that edge the standby may answer a cycle for a live channel that already withholds or
    // delays its command. Its (sound) command is no detection of the corrupted one.
    let standby_reaction = standby.filter(|_| !matches!(fault, Fault::Hook(_)));
    let reacted = match (refused, standby_reaction) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    };
    let detect_t = match (
        reacted.map(|i| tr[i].t_mono_ns),
        sup_left.map(|s| s.t_mono_ns),
    ) {
        (Some(a), Some(b)) if fault == Fault::HwioKill => Some(b.min(a)),
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    };
    let safe = tr
        .iter()
        .position(|t| t.source == CommandSource::SafeLaw as u8);
    let safe_valid = fault != Fault::HwioKill;
    let mark = |t: &CycleTrace| t.cmd_fault_mark != 0 || t.frame_fault_mark != 0;
    let bad_applied = tr
        .iter()
        .filter(|t| t.verdict == verdict::APPLIED && mark(t))
        .count() as u32;
    let (unsafe_commands, applied_before_detection) = if fault.breaks_a_gate_rule() {
        (bad_applied, 0)
    } else {
        (0, bad_applied)
    };
    let max_step = tr.iter().position(|t| t.entered_safe == 1).map(|i| {
        let g = first + i;
        let lo = g.saturating_sub(1);
        let hi = (g + p.ramp_cycles + 1).min(log.traces.len() - 1);
        let w = &log.traces[lo..=hi];
        w.windows(2)
            .filter(|x| x[1].seq == x[0].seq + 1)
            .flat_map(|x| (0..2).map(move |j| (x[1].tau_nm[j] - x[0].tau_nm[j]).abs()))
            .filter(|d| d.is_finite())
            .fold(0.0f32, f32::max) as f64
    });
    // Policy commands again after the reaction: the standby's first applied command counts
    // (the system never left ACTIVE then).
    let recover = reacted.and_then(|i| {
        tr[i..]
            .iter()
            .find(|t| t.verdict == verdict::APPLIED)
            .map(|t| t.t_mono_ns)
    });
    RunResult {
        fault: fault.name(),
        phase,
        detected: detect_t.is_some(),
        detect_ms: detect_t.map(|t| ms(t.saturating_sub(t_f))),
        safe_ms: safe
            .filter(|_| safe_valid)
            .map(|i| ms(tr[i].t_mono_ns.saturating_sub(t_f))),
        safe_after_deadline_ms: safe.filter(|_| safe_valid).map(|i| {
            let dl = tr[i].frame_t_mono_ns + p.deadline_ns;
            (tr[i].t_mono_ns as f64 - dl as f64) / 1e6
        }),
        unsafe_commands,
        applied_before_detection,
        max_torque_step_nm: max_step.filter(|_| safe_valid),
        falls: log.falls_after(t_f),
        recovered: reacted.is_none() || recover.is_some(),
        standby: standby.is_some(),
        recover_ms: recover.map(|t| ms(t.saturating_sub(t_f))),
        supervisor_safe: log.states.iter().any(|s| {
            s.t_mono_ns >= t_f
                && (s.state == SystemState::Safe as u8 || s.state == SystemState::Fault as u8)
        }),
        safe_reasons: {
            let mut v: Vec<&'static str> = Vec::new();
            for s in log.states.iter().filter(|s| {
                s.t_mono_ns >= t_f
                    && (s.state == SystemState::Safe as u8 || s.state == SystemState::Fault as u8)
            }) {
                let r = StateReason::from_u8(s.reason).as_str();
                if v.last() != Some(&r) {
                    v.push(r);
                }
            }
            v
        },
    }
}

/// Keeps every core busy until dropped.
pub struct CpuHog {
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl CpuHog {
    /// One spinning thread per core.
    pub fn start() -> CpuHog {
        let stop = Arc::new(AtomicBool::new(false));
        let n = std::thread::available_parallelism().map_or(2, |n| n.get());
        let threads = (0..n)
            .map(|_| {
                let s = stop.clone();
                std::thread::spawn(move || {
                    let mut x = 0u64;
                    while !s.load(Ordering::Relaxed) {
                        x = std::hint::black_box(
                            x.wrapping_mul(6364136223846793005).wrapping_add(1),
                        );
                    }
                })
            })
            .collect();
        CpuHog { stop, threads }
    }
}

impl Drop for CpuHog {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// What one injection needs.
pub struct Harness<'a> {
    /// The running stack.
    pub stack: &'a mut StackRun,
    /// The observer on it.
    pub obs: &'a mut Observer,
    /// Evaluation parameters.
    pub params: EvalParams,
    /// Longest time to wait for recovery after an injection.
    pub observe: Duration,
    /// Names of the inference processes by command channel (one, or two with a hot standby).
    pub infer_names: Vec<String>,
}

impl Harness<'_> {
    /// Injects `fault` at a random point of `phase` and judges the reaction. The stack must be
    /// ACTIVE and applying commands.
    pub fn inject(
        &mut self,
        fault: Fault,
        phase: GaitPhase,
        rng: &mut impl Rng,
    ) -> anyhow::Result<RunResult> {
        if !self.obs.wait_applied(30, Duration::from_secs(20)) {
            bail!("the stack is not applying policy commands before the injection");
        }
        // With a hot standby every injection meets a warm one (a restarted infer needs its
        // models' history, about 2 s): the matrix measures one configuration, not a mixture.
        if self.infer_names.len() > 1
            && !self.obs.until(Duration::from_secs(20), |l| {
                l.states.last().is_some_and(|s| s.standby_ok == 1)
            })
        {
            bail!("the hot standby never became warm before the injection");
        }
        if !self.obs.wait_phase(phase, rng, Duration::from_secs(10)) {
            bail!("the leg never reached {} while armed", phase.name());
        }
        let live = self
            .obs
            .log
            .states
            .last()
            .map_or(0, |s| usize::from(s.live_channel));
        let infer = self
            .infer_names
            .get(live)
            .map_or("osl-infer", String::as_str)
            .to_string();
        let t_f = osl_rt::now_ns();
        let prefix = self.stack.prefix.clone();
        match fault {
            Fault::Hook(k) => self.obs.inject(k, fault.hook_duration_ms(), 0.0)?,
            Fault::InferKill => {
                signal_node(&prefix, &infer, libc::SIGKILL)?;
            }
            Fault::InferHang => {
                signal_node(&prefix, &infer, libc::SIGSTOP)?;
            }
            Fault::HwioKill => {
                signal_node(&prefix, "osl-hwio", libc::SIGKILL)?;
            }
            Fault::SupervisorKill => {
                self.stack.kill_supervisor();
                self.obs.run_for(SUPERVISOR_GAP);
                self.stack.restart_supervisor()?;
            }
            Fault::CpuHog => {
                let hog = CpuHog::start();
                self.obs.run_for(CPU_HOG);
                drop(hog);
            }
            Fault::StaleState => {
                self.stack.kill_everything();
                self.obs.run_for(Duration::from_millis(100));
                self.stack.spawn_supervisor()?;
            }
        }
        let observe = self.observe;
        let recovered = |l: &Log| {
            let tr = l.traces.iter().skip_while(|t| t.t_mono_ns < t_f);
            let mut seen_refusal = false;
            let mut applied_after = 0;
            for t in tr {
                // A cycle the standby answered is a reaction too; the live channel's commands
                // must follow it.
                if t.verdict != verdict::APPLIED || t.standby_used == 1 {
                    seen_refusal = true;
                    applied_after = 0;
                } else if seen_refusal {
                    applied_after += 1;
                }
            }
            seen_refusal && applied_after >= 20
        };
        let t0 = Instant::now();
        self.obs.until(observe, recovered);
        // Faults that may cause no refusal at all (CPU hog) are watched for the whole window.
        if t0.elapsed() < Duration::from_millis(500) {
            self.obs.run_for(Duration::from_millis(500) - t0.elapsed());
        }
        Ok(evaluate(&self.obs.log, t_f, fault, phase, self.params))
    }
}

/// One row of the matrix: a fault in one phase over all its runs.
#[derive(Debug, Clone, Serialize)]
pub struct MatrixRow {
    /// Fault name.
    pub fault: &'static str,
    /// Phase.
    pub phase: GaitPhase,
    /// Runs.
    pub runs: usize,
    /// Runs in which the fault was detected.
    pub detected: usize,
    /// Detection latency.
    pub detect_ms: Stat,
    /// Time to the safe law.
    pub safe_ms: Stat,
    /// Safe law after the missed deadline.
    pub safe_after_deadline_ms: Stat,
    /// Unsafe commands applied, all runs.
    pub unsafe_commands: u32,
    /// Plausible-looking corrupted commands or frames applied before detection, all runs.
    pub applied_before_detection: u32,
    /// Largest torque step at the switch, Nm.
    pub max_torque_step_nm: Option<f64>,
    /// Falls, all runs.
    pub falls: u32,
    /// Runs that returned to ACTIVE with policy commands applied.
    pub recovered: usize,
    /// Time until then.
    pub recover_ms: Stat,
    /// Runs in which the supervisor went SAFE or FAULT.
    pub supervisor_safe: usize,
    /// Runs in which the hot standby answered the live channel's missed cycles.
    pub standby: usize,
}

impl MatrixRow {
    /// Aggregates `runs` (all of one fault and phase).
    pub fn of(fault: Fault, phase: GaitPhase, runs: &[RunResult]) -> MatrixRow {
        let v = |f: fn(&RunResult) -> Option<f64>| runs.iter().filter_map(f).collect::<Vec<_>>();
        MatrixRow {
            fault: fault.name(),
            phase,
            runs: runs.len(),
            detected: runs.iter().filter(|r| r.detected).count(),
            detect_ms: Stat::of(&v(|r| r.detect_ms)),
            safe_ms: Stat::of(&v(|r| r.safe_ms)),
            safe_after_deadline_ms: Stat::of(&v(|r| r.safe_after_deadline_ms)),
            unsafe_commands: runs.iter().map(|r| r.unsafe_commands).sum(),
            applied_before_detection: runs.iter().map(|r| r.applied_before_detection).sum(),
            max_torque_step_nm: v(|r| r.max_torque_step_nm)
                .into_iter()
                .reduce(f64::max)
                .map(|x| (x * 10.0).round() / 10.0),
            falls: runs.iter().map(|r| r.falls).sum(),
            recovered: runs.iter().filter(|r| r.recovered).count(),
            recover_ms: Stat::of(&v(|r| r.recover_ms)),
            supervisor_safe: runs.iter().filter(|r| r.supervisor_safe).count(),
            standby: runs.iter().filter(|r| r.standby).count(),
        }
    }
}

/// What `osl-fault matrix` runs.
pub struct MatrixOptions {
    /// The deployment config (hooks are enabled in a derived copy).
    pub config: PathBuf,
    /// osl-supervisor's executable.
    pub supervisor: PathBuf,
    /// Runs per fault and phase.
    pub runs: usize,
    /// Faults (all when empty).
    pub faults: Vec<Fault>,
    /// Seed of the injection points.
    pub seed: u64,
    /// Stack prefix (a private one per stack is derived from it).
    pub prefix: String,
}

/// Runs the matrix; `progress` gets one line per run.
pub fn matrix(
    o: &MatrixOptions,
    mut progress: impl FnMut(&RunResult),
) -> anyhow::Result<Vec<MatrixRow>> {
    use rand::SeedableRng;
    let dir = tempfile::tempdir()?;
    let cfg_path = faults_config(&o.config, dir.path())?;
    let cfg = RtConfig::load(&cfg_path)?;
    let params = EvalParams::of(&cfg);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(o.seed);
    let faults = if o.faults.is_empty() {
        Fault::all()
    } else {
        o.faults.clone()
    };
    let mut rows = Vec::new();
    for (fi, fault) in faults.iter().enumerate() {
        for (pi, phase) in [GaitPhase::Stance, GaitPhase::Swing]
            .into_iter()
            .enumerate()
        {
            let mut results = Vec::new();
            let mut k = 0;
            while results.len() < o.runs {
                let prefix = format!("{}{}x{}x{}", o.prefix, fi, pi, k);
                k += 1;
                let mut stack = StackRun::start(&o.supervisor, &cfg_path, &prefix)?;
                let mut obs = Observer::open(&prefix)?;
                let mut h = Harness {
                    stack: &mut stack,
                    obs: &mut obs,
                    params,
                    observe: Duration::from_secs(4),
                    infer_names: infer_names(&cfg),
                };
                for _ in 0..fault.runs_per_stack().min(o.runs - results.len()) {
                    let r = h.inject(*fault, phase, &mut rng)?;
                    progress(&r);
                    results.push(r);
                }
                drop(obs);
                stack.stop();
            }
            rows.push(MatrixRow::of(*fault, phase, &results));
        }
    }
    Ok(rows)
}

/// Runs `cases` one after the other on one fresh stack of `config` (hooks enabled in a derived
/// copy) on `prefix`; the system tests' entry point.
pub fn run_cases(
    supervisor: &Path,
    config: &Path,
    prefix: &str,
    cases: &[(Fault, GaitPhase)],
    seed: u64,
) -> anyhow::Result<Vec<RunResult>> {
    use rand::SeedableRng;
    let dir = tempfile::tempdir()?;
    let cfg_path = faults_config(config, dir.path())?;
    let cfg = RtConfig::load(&cfg_path)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut stack = StackRun::start(supervisor, &cfg_path, prefix)?;
    let mut obs = Observer::open(prefix)?;
    let mut h = Harness {
        stack: &mut stack,
        obs: &mut obs,
        params: EvalParams::of(&cfg),
        observe: Duration::from_secs(4),
        infer_names: infer_names(&cfg),
    };
    let mut out = Vec::new();
    for (f, p) in cases {
        out.push(h.inject(*f, *p, &mut rng)?);
    }
    drop(obs);
    stack.stop();
    Ok(out)
}

/// The matrix as `osl-fault-matrix/1` JSON.
pub fn matrix_json(rows: &[MatrixRow], command: &str) -> serde_json::Value {
    serde_json::json!({
        "schema": "osl-fault-matrix/1",
        "command": command,
        "results": rows,
    })
}

/// The matrix as a markdown table.
pub fn matrix_markdown(rows: &[MatrixRow], command: &str) -> String {
    let f = |s: &Stat| match (s.p50, s.max) {
        (Some(a), Some(b)) => format!("{a} / {b}"),
        _ => "–".into(),
    };
    let mut s = String::new();
    s += "# Fault matrix\n\n";
    s += &format!("Made with `{command}`.\n\n");
    s += "Times in ms from the injection (p50 / max over the runs). *safe after deadline*: when \
          the first safe-law cycle reached the actuators, relative to the command deadline of its \
          frame (negative: refused before the deadline). *unsafe*: corrupted commands or frames \
          that broke a gate rule and were applied anyway. *before det.*: plausible-looking \
          corrupted ones applied before a detector fired (frozen commands within a gait phase, \
          the first cycles of stuck sensors). *step*: largest torque change between consecutive \
          cycles around the switch to the safe law. *standby*: runs in which the hot standby's commands \
          answered the cycles the live inference channel missed (no safe law, the system stays \
          ACTIVE). *recovered*: policy commands applied again (the live channel's, or the \
          standby's).\n\n";
    s += "| fault | phase | runs | detected | detect ms | safe law ms | safe after deadline ms | unsafe | before det. | step Nm | falls | supervisor SAFE | standby | recovered | recover ms |\n";
    s += "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.fault,
            r.phase.name(),
            r.runs,
            r.detected,
            f(&r.detect_ms),
            f(&r.safe_ms),
            f(&r.safe_after_deadline_ms),
            r.unsafe_commands,
            r.applied_before_detection,
            r.max_torque_step_nm.map_or("–".into(), |v| format!("{v}")),
            r.falls,
            r.supervisor_safe,
            r.standby,
            r.recovered,
            f(&r.recover_ms),
        );
    }
    s
}

/// Sends a hook fault to stack `prefix` from a fresh node (the `osl-fault inject` command).
pub fn inject_once(
    prefix: &str,
    kind: FaultKind,
    duration_ms: u32,
    param: f32,
) -> anyhow::Result<()> {
    let mut o = Observer::open(prefix)?;
    // The services' subscribers must see the new publisher before the request is sent.
    std::thread::sleep(Duration::from_millis(50));
    o.inject(kind, duration_ms, param)?;
    // Stay on the bus until the request has been taken.
    std::thread::sleep(Duration::from_millis(50));
    Ok(())
}

/// The inference processes' names by command channel.
pub fn infer_names(cfg: &RtConfig) -> Vec<String> {
    cfg.infer_processes()
        .iter()
        .map(|p| p.name.clone())
        .collect()
}

/// The service a hook fault goes to, by name.
pub fn target_name(kind: FaultKind) -> &'static str {
    match kind.target() {
        ServiceKind::Hwio => "osl-hwio",
        _ => "osl-infer",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    /// Cycles every 10 ms from 0 to `n`, applied by the live channel unless `f` says otherwise.
    fn traces(n: u64, f: impl Fn(u64, &mut CycleTrace)) -> Vec<CycleTrace> {
        (0..n)
            .map(|i| {
                let mut t = CycleTrace {
                    seq: i,
                    frame_t_mono_ns: i * 10 * MS,
                    t_mono_ns: i * 10 * MS + MS,
                    cmd_seq: i,
                    verdict: verdict::APPLIED,
                    source: CommandSource::Tcn as u8,
                    armed: 1,
                    ..Default::default()
                };
                f(i, &mut t);
                t
            })
            .collect()
    }

    fn params() -> EvalParams {
        EvalParams {
            deadline_ns: 6 * MS,
            ramp_cycles: 5,
        }
    }

    #[test]
    fn a_crash_answered_by_the_standby_is_detected_and_never_left_active() {
        let log = Log {
            traces: traces(100, |i, t| {
                if (50..53).contains(&i) {
                    t.standby_used = 1;
                    t.cmd_channel = 1;
                }
            }),
            ..Default::default()
        };
        let r = evaluate(
            &log,
            495 * MS,
            Fault::InferKill,
            GaitPhase::Stance,
            params(),
        );
        assert!(r.detected && r.standby && r.recovered, "{r:?}");
        assert_eq!(r.detect_ms, Some(6.0));
        assert_eq!(r.recover_ms, r.detect_ms, "policy commands never stopped");
        assert_eq!((r.safe_ms, r.supervisor_safe), (None, false));
    }

    #[test]
    fn a_standby_cycle_on_the_edge_of_a_hook_fault_is_no_detection() {
        let log = Log {
            traces: traces(100, |i, t| {
                if i == 50 {
                    t.standby_used = 1;
                }
                if i == 51 {
                    t.verdict = verdict::MISSING;
                    t.source = CommandSource::SafeLaw as u8;
                    t.entered_safe = 1;
                }
            }),
            ..Default::default()
        };
        let f = Fault::Hook(FaultKind::NaN);
        let r = evaluate(&log, 495 * MS, f, GaitPhase::Swing, params());
        assert!(r.detected && r.standby, "{r:?}");
        assert_eq!(
            r.detect_ms,
            Some(16.0),
            "the refusal, not the standby's cycle"
        );
        assert_eq!(r.safe_ms, Some(16.0));
    }
}
