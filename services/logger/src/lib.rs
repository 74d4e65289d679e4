//! `osl-logger`: records every topic of a stack to MCAP, losslessly at 100 Hz.
//!
//! Two threads joined by a wait-free single-producer single-consumer ring (rtrb):
//! * the **receiving** thread waits on the frame event (bounded), drains every subscriber, checks
//!   seq continuity and pushes plain copies into the ring. It never touches the disk, so a slow
//!   write cannot make its iceoryx2 buffers (of [`osl_ipc::topic::LOGGER_BUFFER`] samples)
//!   overflow; and since iceoryx2 publishers never wait for subscribers, nothing the logger does
//!   can delay the 10 ms path of hwio and infer.
//! * the **writing** thread pops, encodes JSON and writes zstd-compressed MCAP chunks
//!   ([`writer::RotatingWriter`]), closing a chunk at least every `--chunk-interval`.
//!
//! A message is *lost* when its seq never reached the ring (a gap, or frames published before the
//! logger connected), when the ring was full, or when writing it failed; each is counted per topic
//! and reported, and `frames_lost` in the run summary is the sum for sensor frames.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use osl_ipc::{Bus, topic};
use osl_msgs::{RunState, ServiceKind};
use osl_svc::{CommonArgs, StatusReporter};
use serde::Serialize;

/// The record types and the reader live in `osl-record`, shared with the replay and the tools.
pub use osl_record::{reader, record};
pub mod writer;

use record::{BusMsg, Channel};
use writer::{RotatingWriter, Rotation, wall_ns};

/// Logger-specific command line.
#[derive(Debug, Clone, clap::Args)]
pub struct LoggerArgs {
    /// Directory for the MCAP files (the supervisor passes its `--log-dir` in `OSL_LOG_DIR`).
    #[arg(long, env = "OSL_LOG_DIR", default_value = "logs")]
    pub log_dir: PathBuf,
    /// Start a new file when the current one reaches this many MiB.
    #[arg(long, default_value_t = 512)]
    pub rotate_mib: u64,
    /// Start a new file when the current one is this old (e.g. `30m`).
    #[arg(long, default_value = "1h", value_parser = humantime::parse_duration)]
    pub rotate_after: Duration,
    /// Close and flush the current chunk at least this often: what a killed logger can lose.
    #[arg(long, default_value = "1s", value_parser = humantime::parse_duration)]
    pub chunk_interval: Duration,
    /// Capacity of the queue between the receiving and the writing thread, in messages.
    #[arg(long, default_value_t = 16384)]
    pub queue: usize,
}

/// Seq continuity of one topic.
#[derive(Debug, Default, Clone, Copy, Serialize)]
pub struct SeqTrack {
    /// First seq seen.
    pub first: Option<u64>,
    /// Last seq seen.
    pub last: Option<u64>,
    /// Seqs skipped between consecutive messages (never received).
    pub gaps: u64,
    /// Times the seq went backwards (the publisher restarted).
    pub resets: u64,
}

impl SeqTrack {
    fn see(&mut self, seq: u64) {
        match self.last {
            None => self.first = Some(seq),
            Some(l) if seq == l + 1 => {}
            Some(l) if seq > l => self.gaps += seq - l - 1,
            Some(_) => self.resets += 1,
        }
        self.last = Some(seq);
    }
}

/// Per-topic counters of one logger run.
#[derive(Debug, Default, Clone, Copy, Serialize)]
pub struct TopicStats {
    /// Messages taken off the bus.
    pub received: u64,
    /// Messages written to MCAP.
    pub written: u64,
    /// Messages dropped because the queue to the writer was full.
    pub queue_dropped: u64,
    /// Messages whose write failed.
    pub write_failed: u64,
    /// Seq continuity (topics without a seq: none).
    pub seq: SeqTrack,
}

impl TopicStats {
    /// Messages published but not in the log, for a topic whose publisher counts its seq from 0:
    /// those before the first one seen, seq gaps, queue drops and failed writes.
    pub fn lost_from_zero(&self) -> u64 {
        self.seq.first.unwrap_or(0) + self.seq.gaps + self.queue_dropped + self.write_failed
    }
}

/// Exit report of osl-logger (`osl-logger-report/1`).
#[derive(Debug, Serialize)]
pub struct LoggerReport {
    /// Report schema.
    pub schema: &'static str,
    /// Process id.
    pub pid: u32,
    /// MCAP files written, in order.
    pub files: Vec<PathBuf>,
    /// Sensor frames written.
    pub frames_logged: u64,
    /// Sensor frames published but not in the log: seq gaps, frames before the first one seen
    /// (hwio counts from 0), queue drops and failed writes.
    pub frames_lost: u64,
    /// hwio cycle traces published but not in the log, counted like `frames_lost` (a trace
    /// carries its cycle's frame seq, so hwio's traces also count from 0).
    pub traces_lost: u64,
    /// Most messages waiting in the queue at once.
    pub queue_high_water: usize,
    /// Queue capacity.
    pub queue_capacity: usize,
    /// First write error, if any.
    pub write_error: Option<String>,
    /// Counters per topic.
    pub topics: std::collections::BTreeMap<&'static str, TopicStats>,
    /// CPU used while running (both threads).
    pub cpu: osl_svc::CpuUse,
}

struct Receiving {
    tx: rtrb::Producer<Item>,
    stats: [TopicStats; Channel::ALL.len()],
    high_water: usize,
    received_total: u64,
}

impl Receiving {
    /// Counts and queues one message; never blocks (a full queue drops and counts).
    fn take(&mut self, m: BusMsg) {
        let s = &mut self.stats[m.channel() as usize];
        s.received += 1;
        self.received_total += 1;
        if let Some(seq) = seq_of(&m) {
            s.seq.see(seq);
        }
        let item = Item {
            msg: m,
            wall_ns: wall_ns(),
        };
        if self.tx.push(item).is_err() {
            s.queue_dropped += 1;
        }
        self.high_water = self
            .high_water
            .max(self.tx.buffer().capacity() - self.tx.slots());
    }
}

struct Item {
    msg: BusMsg,
    wall_ns: u64,
}

fn seq_of(m: &BusMsg) -> Option<u64> {
    match m {
        BusMsg::Frame(f) => Some(f.seq),
        BusMsg::Command(c) | BusMsg::CommandB(c) => Some(c.seq),
        BusMsg::Estimate(e) => Some(e.seq),
        BusMsg::Supervisor(s) => Some(s.seq),
        // hwio numbers its traces by the cycle's frame seq, so gaps are lost cycles.
        BusMsg::Trace(t) => Some(t.seq),
        // A fault request's seq counts per injector (every `osl-fault inject` process starts at
        // 1, and two injectors may interleave), so it has no topic-wide continuity to check; a
        // lost request still shows as a queue drop or a failed write.
        // The judge's card has no seq: it is a snapshot, the next one supersedes it. A mode
        // choice counts per `osl-mode` process, as a fault request per injector.
        BusMsg::Status(_) | BusMsg::Fault(_) | BusMsg::Judge(_) | BusMsg::Operator(_) => None,
    }
}

#[derive(Default)]
struct WriterOutcome {
    written: [u64; Channel::ALL.len()],
    failed: [u64; Channel::ALL.len()],
    error: Option<String>,
    files: Vec<PathBuf>,
}

fn writer_loop(mut rx: rtrb::Consumer<Item>, mut w: RotatingWriter) -> WriterOutcome {
    let mut out = WriterOutcome::default();
    let fail = |out: &mut WriterOutcome, e: anyhow::Error| {
        if out.error.is_none() {
            tracing::error!("logging failed: {e:#}");
            out.error = Some(format!("{e:#}"));
        }
    };
    loop {
        match rx.pop() {
            Ok(item) => {
                let c = item.msg.channel() as usize;
                match w.write(&item.msg, item.wall_ns) {
                    Ok(()) => out.written[c] += 1,
                    Err(e) => {
                        out.failed[c] += 1;
                        fail(&mut out, e);
                    }
                }
                if out.written[c].is_multiple_of(64)
                    && let Err(e) = w.tick()
                {
                    fail(&mut out, e);
                }
            }
            Err(_) if rx.is_abandoned() && rx.is_empty() => break,
            Err(_) => {
                if let Err(e) = w.tick() {
                    fail(&mut out, e);
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        }
    }
    if let Err(e) = w.close() {
        fail(&mut out, e);
    }
    out.files = w.files().to_vec();
    out
}

/// The whole process: subscribe, record until SIGTERM, finish the file, write the report.
pub fn run(common: &CommonArgs, args: &LoggerArgs) -> anyhow::Result<()> {
    osl_rt::signals::install_stop_handlers();
    let (_cfg, prefix) = osl_svc::load(common)?;
    if args.queue < 16 {
        anyhow::bail!("--queue {}: the allowed range is 16 or more", args.queue);
    }
    let rotation = Rotation {
        max_bytes: args.rotate_mib.max(1) << 20,
        max_age: args.rotate_after,
        chunk_interval: args.chunk_interval,
    };
    let writer = RotatingWriter::new(&args.log_dir, &prefix, rotation)?;
    let bus = Bus::open(&prefix, common.name.as_deref().unwrap_or("osl-logger"))
        .context("setting up the bus")?;
    let subs = osl_record::bus::Topics::open(&bus, topic::LOGGER_BUFFER).context("subscribing")?;
    let mut status = StatusReporter::open(&bus, ServiceKind::Logger)?;
    let (tx, rx) = rtrb::RingBuffer::<Item>::new(args.queue);
    let writer_thread = std::thread::Builder::new()
        .name("mcap-writer".into())
        .spawn(move || writer_loop(rx, writer))
        .context("starting the writer thread")?;

    let mut rx_side = Receiving {
        tx,
        stats: [TopicStats::default(); Channel::ALL.len()],
        high_water: 0,
        received_total: 0,
    };
    status.publish(RunState::Ready);
    let cpu = osl_svc::CpuClock::start();
    tracing::info!(prefix, dir = %args.log_dir.display(), "osl-logger running");
    let mut last_status = osl_rt::now_ns();
    while !osl_rt::signals::stop_requested() {
        subs.wait_frame_until(osl_rt::now_ns() + 10_000_000);
        let t0 = osl_rt::now_ns();
        subs.drain(|m| rx_side.take(m));
        let now = osl_rt::now_ns();
        // The receiving side's own work per wake-up (what osl-top shows as its cycle time).
        status.record_cycle_ns(now - t0);
        if now - last_status >= 100_000_000 {
            let f = &rx_side.stats[Channel::Frame as usize];
            status.set_counters(
                rx_side.received_total,
                f.received,
                f.seq.gaps + f.queue_dropped,
                f.seq.last.unwrap_or(0),
            );
            status.publish(RunState::Ready);
            last_status = now;
        }
    }
    // What arrived before the stop request is still owed to the log.
    subs.drain(|m| rx_side.take(m));
    status.publish(RunState::Stopping);
    let Receiving {
        tx,
        mut stats,
        high_water,
        ..
    } = rx_side;
    drop(tx);
    let out = writer_thread
        .join()
        .map_err(|_| anyhow::anyhow!("the writer thread panicked"))?;
    let mut topics = std::collections::BTreeMap::new();
    for c in Channel::ALL {
        let s = &mut stats[c as usize];
        s.written = out.written[c as usize];
        s.write_failed = out.failed[c as usize];
        topics.insert(c.topic(), *s);
    }
    let f = stats[Channel::Frame as usize];
    let t = stats[Channel::Trace as usize];
    let report = LoggerReport {
        schema: "osl-logger-report/1",
        pid: std::process::id(),
        files: out.files,
        frames_logged: f.written,
        frames_lost: f.lost_from_zero(),
        traces_lost: t.lost_from_zero(),
        queue_high_water: high_water,
        queue_capacity: args.queue,
        write_error: out.error.clone(),
        topics,
        cpu: cpu.read(),
    };
    tracing::info!(
        frames_logged = report.frames_logged,
        frames_lost = report.frames_lost,
        traces_lost = report.traces_lost,
        "osl-logger stopping"
    );
    if let Some(p) = &common.report {
        osl_svc::write_report(p, &report)?;
    }
    if let Some(e) = out.error {
        anyhow::bail!("the log is incomplete: {e}");
    }
    Ok(())
}
