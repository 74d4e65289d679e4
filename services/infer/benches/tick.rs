//! Per-tick cost of the TCN policy with the shipped models, in one run:
//!
//! - each model (stance 28→2, swing 29→60) stepped in streaming mode (tract-pulse, one sample
//!   per tick) against rerunning the full 187-sample window, with the ratio;
//! - the whole infer tick (both models and the control law, `osl_policy::tcn`) as the
//!   service runs it, back to back and then paced at one tick per 10 ms period with a sleep in
//!   between, as in the service; then paced as a polling infer runs it (`[[process]].wait =
//!   poll`): awake and spinning from shortly before the tick, and with warm ticks
//!   (`ControlPolicy::warm`, `[[process]].wait` `warm_ticks`) when the window opens: one (the
//!   twin state caught up and swapped in), three (two scratch ticks, then the twin), and three
//!   scratch ticks alone (the twin given up, as after skipped warm ticks); and paced without
//!   ever sleeping (spinning between ticks, a core of its own). Minor page faults per paced tick
//!   tell whether pages were lost while asleep;
//! - the allocations per tick on a thread with the services' real-time pool (counted, not timed).
//!
//! Criterion measures the mean of each (with its confidence interval); a second pass over the
//! same inputs records every tick to report p50/p99/max, which is what a 10 ms deadline cares
//! about. Inputs are frames of the simulated user walking the demo circuit under the impedance
//! baseline (so both networks see realistic, non-degenerate data).
//!
//! `cargo bench -p osl-infer --bench tick` (release profile).

use std::hint::black_box;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use criterion::Criterion;
use osl_config::{ModelsCfg, Policy, RtConfig};
use osl_control::impedance::ImpedanceController;
use osl_model::{ExecMode, Model, Requirements, Role};
use osl_msgs::{ActuatorCommand, Estimate, N_CHANNELS, SensorFrame};
use osl_rt::rt_alloc::{RtAllocator, reserve_pool_for_this_thread, thread_counts};
use osl_sim::{SimConfig, Simulator};

#[global_allocator]
static ALLOC: RtAllocator = RtAllocator;

const TICKS: usize = 3000;
const WARMUP: usize = 200;
/// Blocks of a paced variant, each after a burst of hot ticks.
const BLOCKS: usize = 5;
/// Measured ticks per block (one per 10 ms period), and the ticks left out at its start.
const BLOCK_TICKS: usize = 200;
const BLOCK_SKIP: usize = 5;
/// Hot ticks before each block; the first `WARMUP` are left out.
const HOT_BURST: usize = 1200;
/// Lead of the three warm ticks: about what they take, so the frame's tick follows them.
const WARM3_LEAD_US: u64 = 700;

/// A paced variant's ticks and the hot ticks measured beside it, (p50, p99, max) µs.
struct Paced {
    tick: (f64, f64, f64),
    hot: (f64, f64, f64),
    faults: f64,
    /// Mean time in warm ticks per period, µs.
    warm_us: f64,
}

fn config_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml")
}

/// Frames of the demo circuit under the impedance baseline.
fn frames(cfg: &RtConfig) -> Vec<SensorFrame> {
    let mut sim = Simulator::new(SimConfig::demo(cfg.sim.as_ref().expect("[sim]").seed));
    let mut imp = ImpedanceController::new(cfg.impedance.clone(), cfg.user.body_mass_kg as f32);
    let mut f = SensorFrame::default();
    (0..(WARMUP + TICKS) as u64)
        .map(|seq| {
            sim.sense(&mut f);
            f.seq = seq;
            f.t_mono_ns = seq * 10_000_000;
            let o = imp.step(&f);
            sim.step(&o.knee, &o.ankle, 0.01);
            f
        })
        .collect()
}

/// The model input of `role` for frame `f`.
fn input(role: Role, f: &SensorFrame) -> Vec<f32> {
    let mut x = f.channels.to_vec();
    if role == Role::Swing {
        x.push(f.thigh_tilt_rad);
    }
    debug_assert!(x.len() >= N_CHANNELS);
    x
}

fn load(cfg: &RtConfig, role: Role, exec: ExecMode) -> Model {
    let path = config_path();
    let m = &cfg.models;
    let (onnx, card) = match role {
        Role::Stance => (&m.stance_onnx, &m.stance_card),
        Role::Swing => (&m.swing_onnx, &m.swing_card),
    };
    Model::load(
        &ModelsCfg::resolve(&path, onnx),
        &ModelsCfg::resolve(&path, card),
        &Requirements::paper(role),
        exec,
    )
    .expect("shipped model loads")
}

fn percentiles(mut ns: Vec<f64>) -> (f64, f64, f64) {
    ns.sort_by(f64::total_cmp);
    let at = |p: f64| ns[((ns.len() - 1) as f64 * p).round() as usize] / 1e3;
    (at(0.5), at(0.99), at(1.0))
}

/// What a paced tick gets before it, while the process is awake ahead of the frame.
#[derive(Clone, Copy)]
enum Warm {
    /// Nothing: it spins.
    No,
    /// This many of the policy's warm ticks (`ControlPolicy::warm`), as infer runs them.
    Ticks(u8),
    /// This many warm ticks after the first ticks ran without any, so that each model's twin
    /// was given up and every warm tick is a scratch tick.
    ScratchOnly(u8),
}

/// Every tick of `step` over the inputs, ns, after the warm-up ones.
fn timed(mut step: impl FnMut(usize), n: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let t = Instant::now();
        step(i);
        if i >= WARMUP {
            out.push(t.elapsed().as_nanos() as f64);
        }
    }
    out
}

/// Minor page faults of this process so far.
fn minor_faults() -> i64 {
    // SAFETY: getrusage fills the struct it is given.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) };
    ru.ru_minflt
}

fn main() {
    let cfg = RtConfig::load(&config_path()).expect("config");
    let frames = frames(&cfg);
    let n = frames.len();
    let mut c = Criterion::default()
        .sample_size(30)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3))
        .configure_from_args();
    let mut rows = Vec::new();
    for role in [Role::Stance, Role::Swing] {
        let name = format!("{role}").to_lowercase();
        let xs: Vec<Vec<f32>> = frames.iter().map(|f| input(role, f)).collect();
        let mut per_mode = Vec::new();
        for (label, exec) in [
            ("streaming", ExecMode::Streaming),
            ("full_window", ExecMode::FullWindow),
        ] {
            let mut m = load(&cfg, role, exec);
            let mut i = 0usize;
            c.bench_function(&format!("{name}/{label}"), |b| {
                b.iter(|| {
                    i = (i + 1) % n;
                    black_box(m.step(&xs[i]).expect("step").len())
                })
            });
            let mut m = load(&cfg, role, exec);
            let t = timed(
                |i| {
                    black_box(m.step(&xs[i]).expect("step").len());
                },
                n,
            );
            per_mode.push(percentiles(t));
        }
        rows.push((name, per_mode));
    }

    let mut policy =
        osl_policy::make_policy(&cfg, &config_path(), Policy::Tcn).expect("TCN policy loads");
    let (mut cmd, mut est) = (ActuatorCommand::default(), Estimate::default());
    let mut i = 0usize;
    c.bench_function("tick/tcn_policy", |b| {
        b.iter(|| {
            i = (i + 1) % n;
            black_box(policy.step(&frames[i], &mut cmd, &mut est))
        })
    });
    let mut policy =
        osl_policy::make_policy(&cfg, &config_path(), Policy::Tcn).expect("TCN policy loads");
    let tick = percentiles(timed(
        |i| {
            black_box(policy.step(&frames[i], &mut cmd, &mut est));
        },
        n,
    ));
    // The same tick split as infer runs it: up to the command (the model the phase needs and
    // the law), then the other model after the command is out.
    let mut policy =
        osl_policy::make_policy(&cfg, &config_path(), Policy::Tcn).expect("TCN policy loads");
    let (mut first, mut after) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for (i, f) in frames.iter().enumerate() {
        let t0 = Instant::now();
        black_box(policy.step_command(f, &mut cmd, &mut est));
        let t1 = Instant::now();
        policy.finish(f, &mut est);
        if i >= WARMUP {
            first.push((t1 - t0).as_nanos() as f64);
            after.push(t1.elapsed().as_nanos() as f64);
        }
    }
    let (to_command, after) = (percentiles(first), percentiles(after));
    // The same tick as the service runs it, once per 10 ms period: sleep until `lead` before the
    // tick (0: the event-waiting infer), optionally warm, spin. What the hot loop above hides
    // (caches and branch predictors cooled by the sleep, an idle vCPU's wake through the
    // hypervisor) shows up here; the ratio to the hot loop is the measure. This VM's hot tick
    // itself drifts by tens of percent over seconds (its neighbours' load), so each variant runs
    // in blocks, each after a burst of hot ticks of a second policy that is its baseline.
    let period = Duration::from_millis(10);
    let mut hot_policy =
        osl_policy::make_policy(&cfg, &config_path(), Policy::Tcn).expect("TCN policy loads");
    let mut hot_i = 0usize;
    let mut paced_polled = |lead: Duration, warm: Warm| {
        let mut policy =
            osl_policy::make_policy(&cfg, &config_path(), Policy::Tcn).expect("TCN policy loads");
        let mut ns = Vec::with_capacity(BLOCKS * BLOCK_TICKS);
        let mut hot = Vec::with_capacity(BLOCKS * HOT_BURST);
        let faults0 = minor_faults();
        let mut seq = 0usize;
        let mut warm_ns = 0u128;
        for _ in 0..BLOCKS {
            for k in 0..HOT_BURST {
                let t = Instant::now();
                black_box(hot_policy.step(&frames[hot_i % n], &mut cmd, &mut est));
                if k >= WARMUP {
                    hot.push(t.elapsed().as_nanos() as f64);
                }
                hot_i += 1;
            }
            // The burst ran on other memory; the block's first ticks are left out all the same.
            let t_start = Instant::now() + period * 2;
            for i in 0..BLOCK_SKIP + BLOCK_TICKS {
                let next = t_start + period * i as u32;
                if let Some(d) = (next - lead).checked_duration_since(Instant::now()) {
                    std::thread::sleep(d);
                }
                let ticks = match warm {
                    Warm::No => 0,
                    Warm::Ticks(k) => k,
                    // More than 16 frames without a warm tick lose the twins.
                    Warm::ScratchOnly(k) if seq >= 20 => k,
                    Warm::ScratchOnly(_) => 0,
                };
                let t = Instant::now();
                for k in 1..=ticks {
                    policy.warm(k == ticks);
                }
                warm_ns += t.elapsed().as_nanos();
                while Instant::now() < next {
                    std::hint::spin_loop();
                }
                let t = Instant::now();
                black_box(policy.step(&frames[seq % n], &mut cmd, &mut est));
                if i >= BLOCK_SKIP {
                    ns.push(t.elapsed().as_nanos() as f64);
                }
                seq += 1;
            }
        }
        let faults = (minor_faults() - faults0) as f64 / seq as f64;
        Paced {
            tick: percentiles(ns),
            hot: percentiles(hot),
            faults,
            warm_us: warm_ns as f64 / seq as f64 / 1e3,
        }
    };
    let paced = paced_polled(Duration::ZERO, Warm::No);
    // Paced at 10 ms without ever sleeping: a lead of a whole period spins between ticks, so the
    // vCPU never goes idle (a core of its own that busy-polls).
    let busy = paced_polled(period, Warm::No);
    let spun = paced_polled(Duration::from_micros(150), Warm::No);
    let warmed = paced_polled(Duration::from_micros(600), Warm::Ticks(1));
    let warmed3 = paced_polled(Duration::from_micros(WARM3_LEAD_US), Warm::Ticks(3));
    let scratch3 = paced_polled(Duration::from_micros(WARM3_LEAD_US), Warm::ScratchOnly(3));
    // The outputs with warm ticks before every step (two scratch ticks, then the twins swapped
    // in) are those without, bit for bit.
    let mut plain =
        osl_policy::make_policy(&cfg, &config_path(), Policy::Tcn).expect("TCN policy loads");
    let mut warm =
        osl_policy::make_policy(&cfg, &config_path(), Policy::Tcn).expect("TCN policy loads");
    let (mut c2, mut e2) = (ActuatorCommand::default(), Estimate::default());
    let same = frames.iter().all(|f| {
        plain.step(f, &mut cmd, &mut est);
        warm.warm(false);
        warm.warm(false);
        warm.warm(true);
        warm.step(f, &mut c2, &mut e2);
        format!("{cmd:?}{est:?}") == format!("{c2:?}{e2:?}")
    });
    // Allocations per tick on a thread with the services' pool, as osl-infer's control thread.
    let (sys, pooled) = std::thread::scope(|s| {
        s.spawn(|| {
            let mut policy = osl_policy::make_policy(&cfg, &config_path(), Policy::Tcn)
                .expect("TCN policy loads");
            let (mut cmd, mut est) = (ActuatorCommand::default(), Estimate::default());
            reserve_pool_for_this_thread(osl_svc::rt_pool_blocks(&cfg)).expect("pool");
            for f in &frames[..WARMUP] {
                policy.step(f, &mut cmd, &mut est);
            }
            let (s0, p0) = thread_counts();
            for f in &frames[WARMUP..] {
                policy.step(f, &mut cmd, &mut est);
            }
            let (s1, p1) = thread_counts();
            let k = (n - WARMUP) as f64;
            ((s1 - s0) as f64 / k, (p1 - p0) as f64 / k)
        })
        .join()
        .expect("pooled thread")
    });

    println!("\nper tick over {TICKS} ticks after {WARMUP} warm-up (shipped models, one thread):");
    for (name, m) in &rows {
        let (s, f) = (m[0], m[1]);
        println!(
            "{name:>7} streaming   p50 {:7.1} µs  p99 {:7.1} µs  max {:7.1} µs",
            s.0, s.1, s.2
        );
        println!(
            "{name:>7} full window p50 {:7.1} µs  p99 {:7.1} µs  max {:7.1} µs   full/streaming p50 {:.1}x",
            f.0,
            f.1,
            f.2,
            f.0 / s.0
        );
    }
    println!(
        "infer tick (both models + law) p50 {:.1} µs  p99 {:.1} µs  max {:.1} µs",
        tick.0, tick.1, tick.2
    );
    println!(
        "  split as infer runs it: to the command (the phase's model + law) p50 {:.1} µs  p99 {:.1} µs; after it (the other model) p50 {:.1} µs  p99 {:.1} µs",
        to_command.0, to_command.1, after.0, after.1
    );
    println!(
        "paced at 10 ms, {BLOCKS} blocks of {BLOCK_TICKS} ticks, each after {HOT_BURST} hot ticks (its baseline):"
    );
    let row = |what: &str, r: &Paced| {
        println!(
            "  {what}: p50 {:.1} µs  p99 {:.1} µs  max {:.1} µs; hot beside it p50 {:.1} µs  p99 {:.1} µs; paced/hot p50 {:.2}x, p99 {:.2}x; minor faults per tick {:.2}; warm ticks {:.0} µs per period",
            r.tick.0,
            r.tick.1,
            r.tick.2,
            r.hot.0,
            r.hot.1,
            r.tick.0 / r.hot.0,
            r.tick.1 / r.hot.1,
            r.faults,
            r.warm_us
        )
    };
    row("sleeping between ticks", &paced);
    row("never sleeping (spinning between ticks)", &busy);
    row("spinning from 150 µs before", &spun);
    row("1 warm tick (the twin) from 600 µs before", &warmed);
    row(
        &format!("3 warm ticks (2 scratch, then the twin) from {WARM3_LEAD_US} µs before"),
        &warmed3,
    );
    row(
        &format!("3 scratch warm ticks (twin given up) from {WARM3_LEAD_US} µs before"),
        &scratch3,
    );
    println!(
        "commands and estimates with 3 warm ticks before every step: {}",
        if same {
            "identical to those without"
        } else {
            "DIFFERENT"
        }
    );
    println!("allocations per tick with the services' pool: system {sys:.2}, pool {pooled:.1}");
}
