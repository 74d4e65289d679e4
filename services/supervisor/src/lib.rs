//! The supervisor: process table → running stack → run summary.
//!
//! System states (published on `osl/supervisor/state`, obeyed by hwio):
//! * `STANDBY` while processes start and connect; hwio applies the safe law.
//! * `ACTIVE` once every process reported ready; hwio applies gated policy commands.
//! * On shutdown the supervisor publishes `STANDBY` again before stopping the processes, so hwio's
//!   last cycles run the safe law.
//!
//! A process that exits unexpectedly (restart policy `never`) stops the whole stack and the run is
//! reported as failed. Children get SIGTERM if the supervisor itself dies (PR_SET_PDEATHSIG), so no
//! process outlives it.

use std::collections::BTreeMap;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use osl_config::{ProcessCfg, ProcessRole, RtConfig};
use osl_ipc::{Bus, Publisher, Subscriber, topic};
use osl_msgs::{CommandSource, RunState, ServiceStatus, SupervisorState, SystemState};

mod summary;
pub use summary::{ProcessSummary, RunSummary};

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

struct Running {
    cfg: ProcessCfg,
    child: Child,
    pid: u32,
    report: PathBuf,
    exit: Option<std::process::ExitStatus>,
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
    state: SupervisorState,
    last_state_pub: Option<Instant>,
    latest_status: BTreeMap<u32, ServiceStatus>,
}

impl Stack {
    fn publish_state(&mut self, s: SystemState) {
        self.state.state = s as u8;
        self.state.seq += 1;
        self.state.t_mono_ns = osl_rt::now_ns();
        self.state_pub.update_connections();
        let _ = self.state_pub.send(&self.state);
        self.last_state_pub = Some(Instant::now());
    }

    fn tick(&mut self) {
        if self
            .last_state_pub
            .is_none_or(|t| t.elapsed() >= Duration::from_millis(100))
        {
            self.publish_state(SystemState::from_u8(self.state.state));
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
    // SAFETY: setpgid and prctl are async-signal-safe. Own process group: a Ctrl-C in the
    // terminal reaches only the supervisor, which then stops the stack in order (hwio last, so the
    // final cycles run the safe law). PDEATHSIG: the kernel sends SIGTERM to the child when the
    // supervisor dies, so nothing of the stack outlives a crashed supervisor.
    unsafe {
        cmd.pre_exec(|| {
            libc::setpgid(0, 0);
            libc::prctl(
                libc::PR_SET_PDEATHSIG,
                libc::SIGTERM as libc::c_ulong,
                0,
                0,
                0,
            );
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
        child,
        pid,
        report,
        exit: None,
    })
}

fn signal(pid: u32, sig: libc::c_int) {
    // SAFETY: kill on a pid we spawned and have not reaped yet.
    unsafe { libc::kill(pid as libc::pid_t, sig) };
}

/// Stops every process that still runs, in reverse start order: SIGTERM, then SIGKILL after 3 s.
fn stop_all(procs: &mut [Running]) {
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
                Ok(None) if t0.elapsed() < Duration::from_secs(3) => {
                    std::thread::sleep(Duration::from_millis(5))
                }
                _ => {
                    tracing::warn!(
                        process = r.cfg.name,
                        "did not stop on SIGTERM within 3 s, killing"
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

/// Runs the stack. Errors before anything started (bad config, missing executables, a stack
/// already running on the prefix) are `Err`; failures of a running stack are reported in the
/// summary's `failure`.
pub fn run(opts: &Options) -> anyhow::Result<RunSummary> {
    osl_rt::signals::install_stop_handlers();
    let cfg = RtConfig::load(&opts.config)?;
    let prefix = opts
        .prefix
        .clone()
        .unwrap_or_else(|| cfg.system.prefix.clone());
    let policy = opts
        .policy
        .clone()
        .unwrap_or_else(|| cfg.system.policy.as_str().to_string());
    let mut table = cfg.processes.clone();
    table.sort_by_key(|p| p.start_order);
    let exes = table
        .iter()
        .map(|p| resolve(&p.command))
        .collect::<anyhow::Result<Vec<_>>>()?;

    // Monitors and loggers may attach to a stack at any time; only a supervisor or one of our own
    // processes means another stack owns the prefix.
    let others = osl_ipc::list_alive(&prefix)?;
    let conflict = others
        .iter()
        .find(|n| n.name == "osl-supervisor" || table.iter().any(|p| p.name == n.name));
    if let Some(n) = conflict {
        bail!(
            "another osl-rt stack is running on prefix {prefix:?} ({} pid {}); stop it or use --prefix",
            n.name,
            n.pid
        );
    }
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
    let status_sub = bus.subscriber::<ServiceStatus>(&topic::STATUS)?;
    let mut stack = Stack {
        bus,
        state_pub,
        status_sub,
        state: SupervisorState {
            policy: if policy == "tcn" {
                CommandSource::Tcn
            } else {
                CommandSource::Impedance
            } as u8,
            ..Default::default()
        },
        last_state_pub: None,
        latest_status: BTreeMap::new(),
    };
    stack.publish_state(SystemState::Standby);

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
        let r = match spawn(p, exe, opts, &prefix, &run_dir, cycles) {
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
            if stack
                .latest_status
                .get(&pid)
                .is_some_and(|s| s.state == RunState::Ready as u8)
            {
                tracing::info!(process = p.name, pid, "ready");
                break;
            }
            if let Some(r) = procs.last_mut()
                && let Ok(Some(st)) = r.child.try_wait()
            {
                r.exit = Some(st);
                failure = Some(format!(
                    "{} exited during start-up ({})",
                    p.name,
                    exit_text(&st)
                ));
                break 'start;
            }
            if t0.elapsed() > ready_timeout {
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
    if failure.is_none() && !osl_rt::signals::stop_requested() {
        stack.publish_state(SystemState::Active);
        armed_at = Some(Instant::now());
        tracing::info!(prefix, policy, "all processes ready: ACTIVE");
        'run: loop {
            stack.tick();
            if osl_rt::signals::stop_requested() {
                tracing::info!("stop requested");
                break;
            }
            for r in procs.iter_mut() {
                if let Ok(Some(st)) = r.child.try_wait() {
                    r.exit = Some(st);
                    if r.cfg.role == ProcessRole::Hwio && st.success() && cycles.is_some() {
                        tracing::info!("timed run complete");
                    } else {
                        failure = Some(format!(
                            "{} (pid {}) exited unexpectedly ({})",
                            r.cfg.name,
                            r.pid,
                            exit_text(&st)
                        ));
                    }
                    break 'run;
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    let active_s = armed_at.map(|t| t.elapsed().as_secs_f64()).unwrap_or(0.0);
    stack.publish_state(SystemState::Standby);
    stop_all(&mut procs);
    if let Some(f) = &failure {
        tracing::error!("{f}");
    }
    drop(stack.bus);

    let summary = RunSummary::collect(&cfg, &policy, &procs_summaries(&procs), failure, active_s);
    let _ = std::fs::remove_dir_all(&run_dir);
    if let Some(path) = &opts.summary_json {
        osl_svc::write_report(path, &summary.json())?;
    }
    Ok(summary)
}

fn procs_summaries(procs: &[Running]) -> Vec<ProcessSummary> {
    procs
        .iter()
        .map(|r| ProcessSummary {
            name: r.cfg.name.clone(),
            role: r.cfg.role,
            pid: r.pid,
            restarts: 0,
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
