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
//! 2 ms grid and sleeps between sends, so both sides pay a wake-up from idle each hop. Three
//! ways, same run: iceoryx2 with event waits, the Unix socket, and iceoryx2 with the
//! schedule-aware wait (`Subscriber::wait_scheduled`: the echo expects the ping where the
//! latest pings' times put it, the main side the pong as soon after the ping as the recent ones came; both
//! poll from 150 µs before to 500 µs after, as `[[process]].wait` would configure them).
//! Run: `cargo bench -p osl-ipc --bench hop`.

use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::process::{Command, Stdio};

use osl_ipc::{ArrivalSchedule, Bus, PollWindow, Topic, WaitStats};
use osl_msgs::SensorFrame;
use osl_rt::{Histogram, PeriodicClock, now_ns};

const WARMUP: usize = 300;
const ROUNDS: usize = 3000;
/// The paced part's grid and length (4 s per way).
const PERIOD_NS: u64 = 2_000_000;
const PACED_ROUNDS: usize = 2000;
const LEAD_NS: u64 = 150_000;
const WINDOW_NS: u64 = 500_000;

/// How a side of the paced exchange waits.
#[derive(Clone, Copy, PartialEq)]
enum Pacing {
    Event,
    Scheduled,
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

/// The echo of the paced exchange: answers each ping; with `Scheduled` it expects the next one
/// where the latest pings' send stamps put it (`ArrivalSchedule`, as osl-infer does).
fn paced_echo(prefix: &str, pacing: Pacing) {
    let bus = Bus::open(prefix, "bench-echo").expect("bus");
    let sub = bus.subscriber::<SensorFrame>(&PING).expect("ping sub");
    let publ = bus.publisher::<SensorFrame>(&PONG).expect("pong pub");
    let mut stats = WaitStats::default();
    let mut schedule = ArrivalSchedule::default();
    for _ in 0..WARMUP + PACED_ROUNDS {
        loop {
            if let Some(f) = sub.try_recv().expect("recv") {
                publ.send(&f).expect("send");
                schedule.record(f.seq, f.t_mono_ns);
                break;
            }
            let deadline = now_ns() + 1_000_000_000;
            match (pacing, schedule.next_due(PERIOD_NS)) {
                (Pacing::Scheduled, Some(d)) => {
                    let w = PollWindow::around(d, LEAD_NS, WINDOW_NS);
                    let ready = || sub.has_samples().expect("peek");
                    sub.wait_scheduled(w, deadline, ready, &mut stats)
                        .expect("wait");
                }
                _ => {
                    sub.wait_until(deadline).expect("wait");
                }
            }
        }
    }
}

/// The main side of the paced exchange; returns the hops and its own wait statistics.
fn paced_measure(prefix: &str, exe: &str, pacing: Pacing) -> (Histogram, WaitStats) {
    let bus = Bus::open(prefix, "bench-main").expect("bus");
    let publ = bus.publisher::<SensorFrame>(&PING).expect("ping pub");
    let sub = bus.subscriber::<SensorFrame>(&PONG).expect("pong sub");
    let role = match pacing {
        Pacing::Event => "iox-paced",
        Pacing::Scheduled => "iox-sched",
    };
    let mut child = spawn_echo(exe, role, prefix, &publ, &sub);
    let mut h = Histogram::new();
    let mut stats = WaitStats::default();
    let mut delays = [u64::MAX; 16];
    let mut clock = PeriodicClock::new(PERIOD_NS);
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
        loop {
            if let Some(r) = sub.try_recv().expect("recv") {
                assert_eq!(r.seq, f.seq);
                break;
            }
            let deadline = now_ns() + 1_000_000_000;
            match pacing {
                Pacing::Scheduled => {
                    let w = PollWindow::around(expected, LEAD_NS, WINDOW_NS);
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
        }
    }
    child.wait().expect("child exit");
    (h, stats)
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

/// The Unix socket: back to back, or `paced` on the 2 ms grid (the echo blocks in `read`).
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
    let mut clock = PeriodicClock::new(PERIOD_NS);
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
    match std::env::var("OSL_BENCH_ROLE").as_deref() {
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
        Ok("iox-sched") => {
            let prefix = std::env::var("OSL_BENCH_PREFIX").expect("prefix");
            return paced_echo(&prefix, Pacing::Scheduled);
        }
        _ => {}
    }
    let exe = std::env::current_exe().expect("exe");
    let exe = exe.to_str().expect("utf-8 path");
    let prefix = format!("bench{}", std::process::id());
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
        PERIOD_NS / 1_000_000
    );
    let (p_iox, _) = paced_measure(&format!("{prefix}p"), exe, Pacing::Event);
    let p_uds = uds_measure(exe, true);
    let (p_sched, st) = paced_measure(&format!("{prefix}s"), exe, Pacing::Scheduled);
    line("iceoryx2 (publish + event)", &p_iox);
    line("unix domain socket", &p_uds);
    line("iceoryx2 schedule-aware", &p_sched);
    let rounds = (WARMUP + PACED_ROUNDS) as f64;
    println!(
        "  main side's waits: {} by poll, {} by event; spinning {:.0} µs per round trip ({:.1} % of a core at this period)",
        st.by_poll,
        st.by_event,
        st.spin_ns as f64 / rounds / 1e3,
        st.spin_ns as f64 / (rounds * PERIOD_NS as f64) * 100.0
    );
    println!(
        "ratio uds / schedule-aware: p50 {:.2}, p99 {:.2} (back-to-back uds / schedule-aware: p50 {:.2}, p99 {:.2})",
        p_uds.quantile(0.5) as f64 / p_sched.quantile(0.5).max(1) as f64,
        p_uds.quantile(0.99) as f64 / p_sched.quantile(0.99).max(1) as f64,
        uds.quantile(0.5) as f64 / p_sched.quantile(0.5).max(1) as f64,
        uds.quantile(0.99) as f64 / p_sched.quantile(0.99).max(1) as f64
    );
}
