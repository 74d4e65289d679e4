//! What every osl-rt service process shares: the common command line, logging, real-time setup
//! from its `[[process]]` entry, status publishing, and the JSON report it writes on exit (the
//! supervisor merges those reports into the run summary).

use std::path::{Path, PathBuf};

use anyhow::Context;
use osl_config::RtConfig;
use osl_ipc::{Bus, Publisher, topic};
use osl_msgs::{RunState, ServiceKind, ServiceStatus};
use osl_rt::Histogram;
use serde::Serialize;

/// Arguments every service takes (the supervisor passes them).
#[derive(Debug, Clone, clap::Args)]
pub struct CommonArgs {
    /// rt-config file.
    #[arg(long, default_value = "rt-config/sim.toml")]
    pub config: PathBuf,
    /// iceoryx2 stack prefix; overrides `system.prefix`.
    #[arg(long)]
    pub prefix: Option<String>,
    /// Write a JSON report of this run here on exit.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Name of this process's `[[process]]` entry (real-time settings).
    #[arg(long)]
    pub name: Option<String>,
    /// Log as JSON lines instead of human text.
    #[arg(long)]
    pub log_json: bool,
}

/// Sets up tracing on stderr (human text, or JSON lines).
pub fn init_logging(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    use std::io::IsTerminal;
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal());
    if json {
        b.json().init();
    } else {
        b.with_target(false).init();
    }
}

/// Loads the config and resolves the stack prefix.
pub fn load(args: &CommonArgs) -> anyhow::Result<(RtConfig, String)> {
    let cfg = RtConfig::load(&args.config)?;
    let prefix = args
        .prefix
        .clone()
        .unwrap_or_else(|| cfg.system.prefix.clone());
    Ok((cfg, prefix))
}

/// Blocks per size class of the 10 ms thread's pool, as `system.rt_pool_blocks` sets them
/// (touched at reservation and kept resident by `mlockall`). Exhaustion falls back to the system
/// allocator, which `tests/tests/no_alloc.rs` catches and attributes to the class that ran dry.
pub fn rt_pool_blocks(cfg: &RtConfig) -> [usize; osl_rt::rt_alloc::CLASSES] {
    cfg.system.rt_pool_blocks.map(|n| n as usize)
}

/// What a `[[process]]` entry's `rt` table asks the kernel for.
pub fn rt_request(rt: &osl_config::ProcessRtCfg) -> osl_rt::sched::RtRequest {
    osl_rt::sched::RtRequest {
        fifo_priority: rt.fifo_priority,
        lock_memory: rt.lock_memory,
        cpus: rt.cpus.clone(),
        cpu_latency_us: rt.cpu_latency_us,
    }
}

/// Prepares the calling thread to run the 10 ms loop: reserves its small-block pool (see
/// `osl_rt::rt_alloc`) and applies the real-time settings of the `[[process]]` entry `name`,
/// logging one warning if something was refused.
pub fn apply_rt(cfg: &RtConfig, name: &str) {
    if let Err(e) = osl_rt::rt_alloc::reserve_pool_for_this_thread(rt_pool_blocks(cfg)) {
        tracing::warn!("no real-time allocation pool for the control thread: {e}");
    }
    let Some(p) = cfg.process(name) else {
        tracing::info!(process = name, "no [[process]] entry: normal scheduling");
        return;
    };
    let out = osl_rt::sched::apply(&rt_request(&p.rt));
    if let Some(w) = out.warning() {
        tracing::warn!("{w}");
    } else {
        tracing::info!(
            fifo = ?out.fifo_priority,
            mlock = out.memory_locked,
            pinned = out.pinned,
            cpu_latency_us = ?out.cpu_latency_us,
            "real-time settings applied"
        );
    }
}

/// How a 10 ms process waited for its input (`[[process]].wait`) and what it cost.
#[derive(Debug, Default, Clone, Copy, Serialize)]
pub struct WaitReport {
    /// `event` or `poll`.
    pub mode: &'static str,
    /// Outcomes of the scheduled waits (all zero in event mode).
    #[serde(flatten)]
    pub stats: osl_ipc::WaitStats,
    /// Time spent spinning as a share of the process's run time.
    pub spin_share: f64,
}

impl WaitReport {
    /// The report of `stats` under `wait` over `run_ns` of running.
    pub fn new(wait: osl_config::WaitCfg, stats: osl_ipc::WaitStats, run_ns: u64) -> WaitReport {
        WaitReport {
            mode: match wait {
                osl_config::WaitCfg::Event => "event",
                osl_config::WaitCfg::Poll { .. } => "poll",
            },
            stats,
            spin_share: stats.spin_ns as f64 / run_ns.max(1) as f64,
        }
    }
}

/// This process's CPU time (all threads) against wall time since [`CpuClock::start`]: what a
/// process costs the machine, for the run summary (on a shared machine a spinning poll shows
/// here).
#[derive(Debug, Clone, Copy)]
pub struct CpuClock {
    cpu_ns: u64,
    wall_ns: u64,
}

/// A [`CpuClock`] reading.
#[derive(Debug, Clone, Copy, Default, Serialize, serde::Deserialize, PartialEq)]
pub struct CpuUse {
    /// CPU time used, s.
    pub cpu_s: f64,
    /// Wall time, s.
    pub wall_s: f64,
    /// `cpu_s / wall_s` (1.0 = one core busy all the time).
    pub share: f64,
}

fn process_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid timespec; CLOCK_PROCESS_CPUTIME_ID exists on every Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

impl CpuClock {
    /// Starts counting now (after set-up, so loading models is not counted).
    pub fn start() -> CpuClock {
        CpuClock {
            cpu_ns: process_cpu_ns(),
            wall_ns: osl_rt::now_ns(),
        }
    }

    /// Wall time since the start, ns.
    pub fn wall_ns(&self) -> u64 {
        osl_rt::now_ns().saturating_sub(self.wall_ns)
    }

    /// CPU and wall time since the start.
    pub fn read(&self) -> CpuUse {
        let cpu = process_cpu_ns().saturating_sub(self.cpu_ns) as f64 * 1e-9;
        let wall = osl_rt::now_ns().saturating_sub(self.wall_ns) as f64 * 1e-9;
        let r = |v: f64| (v * 1e4).round() / 1e4;
        CpuUse {
            cpu_s: r(cpu),
            wall_s: r(wall),
            share: if wall > 0.0 { r(cpu / wall) } else { 0.0 },
        }
    }
}

/// p50/p99/max of a histogram of nanoseconds, in µs.
#[derive(Debug, Clone, Copy, Default, Serialize, serde::Deserialize, PartialEq)]
pub struct Percentiles {
    /// Median, µs.
    pub p50: f64,
    /// 99th percentile, µs.
    pub p99: f64,
    /// Maximum, µs.
    pub max: f64,
}

impl Percentiles {
    /// From a histogram of ns samples.
    pub fn of_ns(h: &Histogram) -> Self {
        let us = |v: u64| (v as f64 / 100.0).round() / 10.0;
        Percentiles {
            p50: us(h.quantile(0.5)),
            p99: us(h.quantile(0.99)),
            max: us(h.max()),
        }
    }
}

/// Writes `report` as pretty JSON to `path` atomically (temp file + rename), so a reader never
/// sees half a report.
pub fn write_report<T: Serialize>(path: &Path, report: &T) -> anyhow::Result<()> {
    let tmp = path.with_extension("json.tmp");
    let text = serde_json::to_string_pretty(report)?;
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

/// Publishes a service's heartbeat and cycle statistics; keeps a windowed compute-time histogram.
pub struct StatusReporter {
    publisher: Publisher<ServiceStatus>,
    status: ServiceStatus,
    window: Histogram,
}

impl StatusReporter {
    /// A reporter for `kind` publishing on the status topic of `bus`.
    pub fn open(bus: &Bus, kind: ServiceKind) -> Result<Self, osl_ipc::IpcError> {
        Ok(Self::new(
            bus.publisher::<ServiceStatus>(&topic::STATUS)?,
            kind,
        ))
    }

    /// A reporter for `kind` publishing on `publisher`.
    pub fn new(publisher: Publisher<ServiceStatus>, kind: ServiceKind) -> Self {
        StatusReporter {
            publisher,
            status: ServiceStatus {
                pid: std::process::id(),
                kind: kind as u8,
                state: RunState::Starting as u8,
                ..Default::default()
            },
            window: Histogram::new(),
        }
    }

    /// Records one cycle's compute time.
    pub fn record_cycle_ns(&mut self, ns: u64) {
        self.window.record(ns);
    }

    /// Updates the counters that go out with the next status.
    pub fn set_counters(
        &mut self,
        heartbeat: u64,
        cycles: u64,
        deadline_misses: u64,
        last_seq: u64,
    ) {
        self.status.heartbeat = heartbeat;
        self.status.cycles = cycles;
        self.status.deadline_misses = deadline_misses;
        self.status.last_seq = last_seq;
    }

    /// Sets the hardware fault bits (`osl_msgs::hw_fault`) that go out with the next status.
    pub fn set_hw_fault(&mut self, bits: u8) {
        self.status.hw_fault = bits;
    }

    /// Sets the warm flag of the next status (infer: its models' history is full).
    pub fn set_warm(&mut self, warm: bool) {
        self.status.warm = u8::from(warm);
    }

    /// Publishes the status in `state` and starts a new statistics window. Errors are counted by
    /// the caller's absence on the bus, not propagated: status is telemetry, never a reason to stop
    /// the control loop.
    pub fn publish(&mut self, state: RunState) {
        let us = |v: u64| v as f32 / 1000.0;
        self.status.state = state as u8;
        self.status.t_mono_ns = osl_rt::now_ns();
        self.status.cycle_p50_us = us(self.window.quantile(0.5));
        self.status.cycle_p99_us = us(self.window.quantile(0.99));
        self.status.cycle_max_us = us(self.window.max());
        self.window.reset();
        self.publisher.update_connections();
        let _ = self.publisher.send(&self.status);
    }
}

#[cfg(test)]
mod tests {
    /// rt-config's range for `[ipc]` buffers is the one the topics allow.
    #[test]
    fn config_buffer_range_matches_the_topics() {
        assert_eq!(
            osl_config::MAX_SUBSCRIBER_BUFFER as usize,
            osl_ipc::topic::LOGGER_BUFFER
        );
        for t in [
            osl_ipc::topic::SENSOR_FRAME,
            osl_ipc::topic::COMMAND,
            osl_ipc::topic::STATUS,
            osl_ipc::topic::SUPERVISOR_STATE,
            osl_ipc::topic::CYCLE_TRACE,
        ] {
            assert_eq!(t.max_buffer, osl_ipc::topic::LOGGER_BUFFER, "{}", t.name);
        }
    }
}
