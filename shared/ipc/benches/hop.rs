//! Benchmark: one `SensorFrame` hop between two processes over iceoryx2 (publish + event wake-up,
//! exactly as the stack uses it) versus the same 168-byte frame over a Unix domain socket, measured
//! in the same run, reported as a ratio.
//!
//! Method: ping-pong between this process and a child (this binary re-executed), 3000 round trips
//! after 300 warm-up, both sides blocking (no busy polling); one hop = round trip / 2.
//! A third line shows iceoryx2 with busy-polling receivers: the cost of the shared-memory
//! transport itself, without the sleeping process's wake-up (which the blocking lines include and
//! which dominates on this kind of VM).
//!
//! The paced part runs the stack's pattern instead: the main side (hwio) sends on an absolute
//! 10 ms grid and sleeps between sends, so both sides pay a wake-up from idle each hop. Three
//! ways, same run: iceoryx2 with event waits, the Unix socket, and iceoryx2 with the
//! schedule-aware wait (`Subscriber::wait_scheduled`: the echo expects the ping where the
//! latest pings' times put it, the main side the pong as soon after the ping as the recent ones
//! came; both poll from 150 µs before to 500 µs after, as `[[process]].wait` would configure
//! them), the last also with a 400 µs lead. The schedule-aware hops are split by how the echo
//! came to each ping (polled, woken by the event while it still slept toward the window, by the
//! event after the window) with when it did against the due time, and both sides' spinning is
//! reported as a share of a core. Both processes set the services' timer slack (1 ns,
//! `osl_rt::sched::apply`) in every part.
//! Both sides run under SCHED_FIFO at sim.toml's priorities of hwio and infer (80 and 70) where
//! the privilege allows, so that the spinning side never holds off the other on a shared CPU.
//! `OSL_HOP_PERIOD_MS` (1 to 10) sets the paced grid; `OSL_HOP_FIFO=main,echo` sets the two
//! priorities, `OSL_HOP_FIFO=none` runs both at normal priority.
//! Run: `cargo bench -p osl-ipc --bench hop`.

use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::process::{Command, Stdio};

use osl_ipc::{ArrivalSchedule, Bus, PollWindow, Topic, WaitStats};
use osl_msgs::SensorFrame;
use osl_rt::{Histogram, PeriodicClock, now_ns};

const WARMUP: usize = 300;
const ROUNDS: usize = 3000;
/// The paced part's grid unless `OSL_HOP_PERIOD_MS` says otherwise: the stack's (20 s per way).
const DEFAULT_PERIOD_MS: u64 = 10;
/// The SCHED_FIFO priorities of the main side and the echo unless `OSL_HOP_FIFO` says otherwise:
/// sim.toml's hwio and infer.
const DEFAULT_FIFO: (u8, u8) = (80, 70);
const PACED_ROUNDS: usize = 2000;
const LEAD_NS: u64 = 150_000;
/// The second schedule-aware way: a lead past most of this VM's late timer wake-ups (with the
/// 150 µs lead the echo's wake-up comes after the ping in 2 to 13 % of the rounds here). A wider
/// window does not help: tried at 1500 µs, the spinning echo made the sender later.
const LONG_LEAD_NS: u64 = 400_000;
const WINDOW_NS: u64 = 500_000;

/// The paced part's grid, ns: `OSL_HOP_PERIOD_MS` (1 to 10), else [`DEFAULT_PERIOD_MS`].
fn period_ns() -> u64 {
    let ms = match std::env::var("OSL_HOP_PERIOD_MS") {
        Ok(v) => match v.parse::<u64>() {
            Ok(ms @ 1..=10) => ms,
            _ => panic!("OSL_HOP_PERIOD_MS={v}: want a whole number of ms from 1 to 10"),
        },
        Err(_) => DEFAULT_PERIOD_MS,
    };
    ms * 1_000_000
}

/// The SCHED_FIFO priorities of the main side and the echo: `OSL_HOP_FIFO="main,echo"`, unset
/// [`DEFAULT_FIFO`]; `none` runs both at normal priority.
fn fifo_priorities() -> Option<(u8, u8)> {
    let Ok(v) = std::env::var("OSL_HOP_FIFO") else {
        return Some(DEFAULT_FIFO);
    };
    if v == "none" {
        return None;
    }
    let parse = |p: &str| p.trim().parse::<u8>().ok().filter(|p| (1..=98).contains(p));
    match v.split_once(',') {
        Some((m, e)) => match (parse(m), parse(e)) {
            (Some(m), Some(e)) => Some((m, e)),
            _ => panic!("OSL_HOP_FIFO={v}: want two priorities from 1 to 98, main,echo"),
        },
        None => panic!("OSL_HOP_FIFO={v}: want two priorities from 1 to 98, main,echo"),
    }
}

/// How a side of the paced exchange waits.
#[derive(Clone, Copy, PartialEq)]
enum Pacing {
    Event,
    /// Polling from this long before the due time until this long after, ns.
    Scheduled(u64, u64),
}

const PING: Topic = Topic {
    name: "bench/ping",
    event: "bench/ping",
    max_publishers: 1,
    max_subscribers: 2,
    buffer: 4,
    max_buffer: 4,
    history: 0,
};
const PONG: Topic = Topic {
    name: "bench/pong",
    event: "bench/pong",
    ..PING
};

fn frame_bytes(f: &SensorFrame) -> &[u8] {
    // SAFETY: SensorFrame is repr(C), Copy, without padding holes (size asserts in osl-msgs).
    unsafe {
        std::slice::from_raw_parts(
            (f as *const SensorFrame).cast::<u8>(),
            size_of::<SensorFrame>(),
        )
    }
}

fn frame_from(buf: &[u8]) -> SensorFrame {
    let mut f = SensorFrame::default();
    // SAFETY: buf holds exactly size_of::<SensorFrame>() bytes written from a SensorFrame.
    unsafe {
        std::ptr::copy_nonoverlapping(
            buf.as_ptr(),
            (&mut f as *mut SensorFrame).cast::<u8>(),
            size_of::<SensorFrame>(),
        )
    };
    f
}

fn iox_echo(prefix: &str, busy: bool) {
    let bus = Bus::open(prefix, "bench-echo").expect("bus");
    let sub = bus.subscriber::<SensorFrame>(&PING).expect("ping sub");
    let publ = bus.publisher::<SensorFrame>(&PONG).expect("pong pub");
    for _ in 0..WARMUP + ROUNDS {
        loop {
            if let Some(f) = sub.try_recv().expect("recv") {
                publ.send(&f).expect("send");
                break;
            }
            if !busy {
                sub.wait_until(now_ns() + 1_000_000_000).expect("wait");
            }
        }
    }
}

/// Starts this binary as the echo `role` on `prefix` and waits until both topics connect.
fn spawn_echo(
    exe: &str,
    role: &str,
    prefix: &str,
    publ: &osl_ipc::Publisher<SensorFrame>,
    sub: &osl_ipc::Subscriber<SensorFrame>,
) -> std::process::Child {
    let child = Command::new(exe)
        .env("OSL_BENCH_ROLE", role)
        .env("OSL_BENCH_PREFIX", prefix)
        .stdout(Stdio::null())
        .spawn()
        .expect("child");
    while publ.subscribers() == 0 || sub.publishers() == 0 {
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    publ.update_connections();
    sub.update_connections();
    child
}

fn iox_measure(prefix: &str, exe: &str, busy: bool) -> Histogram {
    let bus = Bus::open(prefix, "bench-main").expect("bus");
    let publ = bus.publisher::<SensorFrame>(&PING).expect("ping pub");
    let sub = bus.subscriber::<SensorFrame>(&PONG).expect("pong sub");
    let mut child = spawn_echo(
        exe,
        if busy { "iox-busy" } else { "iox" },
        prefix,
        &publ,
        &sub,
    );
    let mut h = Histogram::new();
    let mut f = SensorFrame::default();
    for i in 0..WARMUP + ROUNDS {
        f.seq = i as u64;
        let t0 = now_ns();
        publ.send(&f).expect("send");
        loop {
            if let Some(r) = sub.try_recv().expect("recv") {
                assert_eq!(r.seq, f.seq);
                break;
            }
            if !busy {
                sub.wait_until(now_ns() + 1_000_000_000).expect("wait");
            }
        }
        if i >= WARMUP {
            h.record((now_ns() - t0) / 2);
        }
    }
    child.wait().expect("child exit");
    h
}

/// How the echo came to its ping in one round of the paced exchange, sent back in the pong
/// (channel 0) so the main side can split the hops by it.
#[derive(Clone, Copy, PartialEq, Debug)]
enum Came {
    /// Already there when the echo looked (it had not gone back to waiting yet).
    Ready,
    /// Found by polling in the window.
    Polled,
    /// Its event woke the echo while it slept toward the window: the ping came before the
    /// window opened, or the echo's timed wake-up at the window's start came that late.
    EventAsleep,
    /// Its event woke the echo after the window closed (the ping was late).
    EventAfter,
    /// By the event, with the event wait (the event-paced echo).
    Event,
}

const CAME: [Came; 5] = [
    Came::Ready,
    Came::Polled,
    Came::EventAsleep,
    Came::EventAfter,
    Came::Event,
];

/// The echo of the paced exchange: answers each ping; with `Scheduled` it expects the next one
/// where the latest pings' send stamps put it (`ArrivalSchedule`, as osl-infer does). Each pong
/// carries how the ping was found ([`Came`], channel 0) and when against the due time (µs,
/// channel 1).
fn paced_echo(prefix: &str, pacing: Pacing) {
    let bus = Bus::open(prefix, "bench-echo").expect("bus");
    let sub = bus.subscriber::<SensorFrame>(&PING).expect("ping sub");
    let publ = bus.publisher::<SensorFrame>(&PONG).expect("pong pub");
    let mut stats = WaitStats::default();
    let mut schedule = ArrivalSchedule::default();
    // Read once: `env::var` allocates and takes the environment's lock.
    let period = period_ns();
    for _ in 0..WARMUP + PACED_ROUNDS {
        let due = schedule.next_due(period);
        let mut came = Came::Ready;
        loop {
            if let Some(mut f) = sub.try_recv().expect("recv") {
                let now = now_ns();
                f.channels[0] = CAME.iter().position(|c| *c == came).unwrap_or(0) as f32;
                f.channels[1] = due.map_or(0.0, |d| (now as f64 - d as f64) as f32 / 1e3);
                f.channels[2] = stats.spin_ns as f32 / 1e3;
                publ.send(&f).expect("send");
                schedule.record(f.seq, f.t_mono_ns);
                break;
            }
            let deadline = now_ns() + 1_000_000_000;
            match (pacing, due) {
                (Pacing::Scheduled(lead, after), Some(d)) => {
                    let w = PollWindow::around(d, lead, after);
                    let ready = || sub.has_samples().expect("peek");
                    let polled = stats.by_poll;
                    sub.wait_scheduled(w, deadline, ready, &mut stats)
                        .expect("wait");
                    let now = now_ns();
                    came = if stats.by_poll > polled {
                        Came::Polled
                    } else if now < w.until_ns {
                        Came::EventAsleep
                    } else {
                        Came::EventAfter
                    };
                }
                _ => {
                    sub.wait_until(deadline).expect("wait");
                    came = Came::Event;
                }
            }
        }
    }
}

/// The main side of the paced exchange; returns the hops and its own wait statistics.
fn paced_measure(prefix: &str, exe: &str, pacing: Pacing) -> (Histogram, WaitStats, Split) {
    let bus = Bus::open(prefix, "bench-main").expect("bus");
    let publ = bus.publisher::<SensorFrame>(&PING).expect("ping pub");
    let sub = bus.subscriber::<SensorFrame>(&PONG).expect("pong sub");
    let role = match pacing {
        Pacing::Event => "iox-paced".to_string(),
        Pacing::Scheduled(lead, after) => format!("iox-sched-{lead}-{after}"),
    };
    let mut child = spawn_echo(exe, &role, prefix, &publ, &sub);
    let mut h = Histogram::new();
    let mut split = Split::default();
    let mut stats = WaitStats::default();
    let mut delays = [u64::MAX; 16];
    let mut clock = PeriodicClock::new(period_ns());
    let mut f = SensorFrame::default();
    for i in 0..WARMUP + PACED_ROUNDS {
        clock.wait();
        f.seq = i as u64;
        let t0 = now_ns();
        f.t_mono_ns = t0;
        publ.send(&f).expect("send");
        let expected = t0
            + delays
                .iter()
                .copied()
                .min()
                .filter(|&d| d != u64::MAX)
                .unwrap_or(0);
        let mut pong = None;
        while pong.is_none() {
            if let Some(r) = sub.try_recv().expect("recv") {
                assert_eq!(r.seq, f.seq);
                pong = Some(r);
                break;
            }
            let deadline = now_ns() + 1_000_000_000;
            match pacing {
                Pacing::Scheduled(lead, after) => {
                    let w = PollWindow::around(expected, lead, after);
                    let ready = || sub.has_samples().expect("peek");
                    sub.wait_scheduled(w, deadline, ready, &mut stats)
                        .expect("wait");
                }
                Pacing::Event => {
                    sub.wait_until(deadline).expect("wait");
                }
            }
        }
        let rtt = now_ns() - t0;
        delays[i % delays.len()] = rtt;
        if i >= WARMUP {
            h.record(rtt / 2);
            let r = pong.expect("the loop ends with the pong");
            let k = (r.channels[0] as usize).min(CAME.len() - 1);
            split.hops[k].record(rtt / 2);
            split.echo_vs_due_us[k].push(r.channels[1]);
            split.echo_spin_us = r.channels[2];
        }
    }
    child.wait().expect("child exit");
    (h, stats, split)
}

/// The paced hops split by how the echo came to its ping ([`Came`]), with when it did against
/// the due time it had computed.
#[derive(Default)]
struct Split {
    hops: [Histogram; 5],
    echo_vs_due_us: [Vec<f32>; 5],
    /// The echo's spinning so far, µs (from the last pong).
    echo_spin_us: f32,
}

impl Split {
    fn print(&self) {
        for (k, c) in CAME.iter().enumerate() {
            let h = &self.hops[k];
            if h.count() == 0 {
                continue;
            }
            let mut at = self.echo_vs_due_us[k].clone();
            at.sort_by(f32::total_cmp);
            let q = |p: f64| at[((at.len() - 1) as f64 * p).round() as usize];
            println!(
                "    echo {:<12} n={:<5} hop p50 {:>7.1} µs  p99 {:>7.1} µs; found at due {:+7.1} µs (p50), {:+7.1} (p1), {:+7.1} (p99)",
                format!("{c:?}"),
                h.count(),
                h.quantile(0.5) as f64 / 1e3,
                h.quantile(0.99) as f64 / 1e3,
                q(0.5),
                q(0.01),
                q(0.99),
            );
        }
    }
}

fn uds_echo_n(path: &str, n: usize) {
    let mut s = UnixStream::connect(path).expect("connect");
    let mut buf = [0u8; size_of::<SensorFrame>()];
    for _ in 0..n {
        s.read_exact(&mut buf).expect("read");
        s.write_all(&buf).expect("write");
    }
}

fn uds_echo(path: &str) {
    uds_echo_n(path, WARMUP + ROUNDS);
}

/// The Unix socket: back to back, or `paced` on the grid (the echo blocks in `read`).
fn uds_measure(exe: &str, paced: bool) -> Histogram {
    let (role, rounds) = if paced {
        ("uds-paced", PACED_ROUNDS)
    } else {
        ("uds", ROUNDS)
    };
    let dir = std::env::temp_dir().join(format!("osl-bench-{role}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("hop.sock");
    let listener = std::os::unix::net::UnixListener::bind(&path).expect("bind");
    let mut child = Command::new(exe)
        .env("OSL_BENCH_ROLE", role)
        .env("OSL_BENCH_SOCK", &path)
        .stdout(Stdio::null())
        .spawn()
        .expect("child");
    let (mut s, _) = listener.accept().expect("accept");
    let mut h = Histogram::new();
    let mut clock = PeriodicClock::new(period_ns());
    let mut f = SensorFrame::default();
    let mut buf = [0u8; size_of::<SensorFrame>()];
    for i in 0..WARMUP + rounds {
        if paced {
            clock.wait();
        }
        f.seq = i as u64;
        let t0 = now_ns();
        s.write_all(frame_bytes(&f)).expect("write");
        s.read_exact(&mut buf).expect("read");
        assert_eq!(frame_from(&buf).seq, f.seq);
        if i >= WARMUP {
            h.record((now_ns() - t0) / 2);
        }
    }
    child.wait().expect("child exit");
    let _ = std::fs::remove_dir_all(&dir);
    h
}

/// CPU time the host took from this VM so far, all vCPUs, ms (`/proc/stat`'s steal; 0 where
/// there is none).
fn steal_ms() -> u64 {
    let stat = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let ticks: u64 = stat
        .lines()
        .find(|l| l.starts_with("cpu "))
        .and_then(|l| l.split_whitespace().nth(8))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    // SAFETY: sysconf only reads a system constant.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as u64;
    ticks * 1000 / hz
}

fn line(name: &str, h: &Histogram) {
    println!(
        "{name:<28} p50 {:>7.1} µs  p99 {:>7.1} µs  max {:>8.1} µs  (n={})",
        h.quantile(0.5) as f64 / 1e3,
        h.quantile(0.99) as f64 / 1e3,
        h.max() as f64 / 1e3,
        h.count()
    );
}

fn main() {
    // As every service does (osl_svc::apply_rt): without it each timed wake-up, the schedule-
    // aware echo's in particular, comes up to 50 µs late (the default timer slack).
    let role = std::env::var("OSL_BENCH_ROLE");
    let priorities = fifo_priorities();
    let fifo = priorities.map(|(main, echo)| if role.is_ok() { echo } else { main });
    let rt = osl_rt::sched::apply(&osl_rt::sched::RtRequest {
        fifo_priority: fifo,
        ..Default::default()
    });
    if let Some(w) = rt.warning() {
        eprintln!("{w}");
    }
    match role.as_deref() {
        Ok("iox") => return iox_echo(&std::env::var("OSL_BENCH_PREFIX").expect("prefix"), false),
        Ok("iox-busy") => {
            return iox_echo(&std::env::var("OSL_BENCH_PREFIX").expect("prefix"), true);
        }
        Ok("uds") => return uds_echo(&std::env::var("OSL_BENCH_SOCK").expect("sock")),
        Ok("uds-paced") => {
            let sock = std::env::var("OSL_BENCH_SOCK").expect("sock");
            return uds_echo_n(&sock, WARMUP + PACED_ROUNDS);
        }
        Ok("iox-paced") => {
            return paced_echo(
                &std::env::var("OSL_BENCH_PREFIX").expect("prefix"),
                Pacing::Event,
            );
        }
        Ok(r) if r.starts_with("iox-sched-") => {
            let mut ns = r["iox-sched-".len()..]
                .split('-')
                .map(|n| n.parse().expect("ns"));
            let (lead, after) = (ns.next().expect("lead"), ns.next().expect("window"));
            let prefix = std::env::var("OSL_BENCH_PREFIX").expect("prefix");
            return paced_echo(&prefix, Pacing::Scheduled(lead, after));
        }
        _ => {}
    }
    let exe = std::env::current_exe().expect("exe");
    let exe = exe.to_str().expect("utf-8 path");
    let prefix = format!("bench{}", std::process::id());
    match (priorities, rt.fifo_priority) {
        (Some((m, e)), Some(_)) => println!("both sides under SCHED_FIFO: main {m}, echo {e}"),
        (Some(_), None) => println!("SCHED_FIFO refused: both sides at normal priority"),
        _ => println!("both sides at normal priority"),
    }
    println!(
        "one SensorFrame hop ({} bytes) between two processes, blocking wake-ups, {ROUNDS} round trips:",
        size_of::<SensorFrame>()
    );
    let iox = iox_measure(&prefix, exe, false);
    let uds = uds_measure(exe, false);
    let busy = iox_measure(&format!("{prefix}b"), exe, true);
    line("iceoryx2 (publish + event)", &iox);
    line("unix domain socket", &uds);
    line("iceoryx2 busy-poll (no wake)", &busy);
    println!(
        "ratio iceoryx2 / uds: p50 {:.2}, p99 {:.2}",
        iox.quantile(0.5) as f64 / uds.quantile(0.5).max(1) as f64,
        iox.quantile(0.99) as f64 / uds.quantile(0.99).max(1) as f64
    );
    println!(
        "\npaced: one hop per {} ms, the main side sleeping between sends, {PACED_ROUNDS} round trips:",
        period_ns() / 1_000_000
    );
    let s0 = steal_ms();
    let (p_iox, _, _) = paced_measure(&format!("{prefix}p"), exe, Pacing::Event);
    let s1 = steal_ms();
    let p_uds = uds_measure(exe, true);
    let s2 = steal_ms();
    let mut sched = Vec::new();
    let ways = [(LEAD_NS, WINDOW_NS), (LONG_LEAD_NS, WINDOW_NS)];
    for (i, (lead, after)) in ways.into_iter().enumerate() {
        let pacing = Pacing::Scheduled(lead, after);
        let t0 = steal_ms();
        let (h, st, split) = paced_measure(&format!("{prefix}s{i}"), exe, pacing);
        sched.push((lead, after, h, st, split, steal_ms() - t0));
    }
    line("iceoryx2 (publish + event)", &p_iox);
    println!("  host steal meanwhile: {} ms", s1 - s0);
    line("unix domain socket", &p_uds);
    println!("  host steal meanwhile: {} ms", s2 - s1);
    let rounds = (WARMUP + PACED_ROUNDS) as f64;
    let share = |ns: f64| ns / (rounds * period_ns() as f64) * 100.0;
    for (lead, after, h, st, split, steal) in &sched {
        println!(
            "iceoryx2 schedule-aware, polling from {} µs before to {} µs after the due time:",
            lead / 1000,
            after / 1000
        );
        line("  schedule-aware", h);
        println!(
            "  split by how the echo came to the ping (time against the due time it computed):"
        );
        split.print();
        println!(
            "  waits of the main side: {} by poll, {} by event; spinning: main {:.1} %, echo {:.1} % of a core at this period",
            st.by_poll,
            st.by_event,
            share(st.spin_ns as f64),
            share(f64::from(split.echo_spin_us) * 1e3)
        );
        println!("  host steal meanwhile: {steal} ms");
        println!(
            "  ratio uds / schedule-aware: p50 {:.2}, p99 {:.2} (back-to-back uds / schedule-aware: p50 {:.2}, p99 {:.2})",
            p_uds.quantile(0.5) as f64 / h.quantile(0.5).max(1) as f64,
            p_uds.quantile(0.99) as f64 / h.quantile(0.99).max(1) as f64,
            uds.quantile(0.5) as f64 / h.quantile(0.5).max(1) as f64,
            uds.quantile(0.99) as f64 / h.quantile(0.99).max(1) as f64
        );
    }
}
