//! Per-tick cost of the TCN policy with the shipped models, in one run:
//!
//! - each model (stance 28→2, swing 29→60) stepped in streaming mode (tract-pulse, one sample
//!   per tick) against rerunning the full 187-sample window, with the ratio;
//! - the whole infer tick (both models and the control law, `osl_policy::tcn`) as the
//!   service runs it, back to back and then paced at one tick per 10 ms period with a sleep in
//!   between, as in the service; then paced as a polling infer runs it (`[[process]].wait =
//!   poll`): awake and spinning from shortly before the tick, and with a warm tick
//!   (`ControlPolicy::warm`, `[[process]].wait` `warm = true`) when the window opens, and (a
//!   measurement only) with a real tick on the previous frame there, which warms the policy's
//!   own state as well as the weights and code; and paced without ever sleeping (spinning
//!   between ticks, a core of its own). Minor page faults per paced tick tell whether pages were
//!   lost while asleep;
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
/// Ticks of the paced pass (one per 10 ms period, so 10 s).
const PACED_TICKS: usize = 1000;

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
    /// The policy's warm tick (`ControlPolicy::warm`, a scratch state).
    Scratch,
    /// A real tick (the policy's own state).
    Real,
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
    // The same tick as the service runs it, once per 10 ms period: sleep until `lead` before the
    // tick (0: the event-waiting infer), optionally warm, spin. What the hot loop above hides
    // (caches and branch predictors cooled by the sleep, an idle vCPU's wake through the
    // hypervisor) shows up here; the ratio to the hot loop is the measure.
    let period = Duration::from_millis(10);
    let mut paced_polled = |lead: Duration, warm: Warm| {
        let mut policy =
            osl_policy::make_policy(&cfg, &config_path(), Policy::Tcn).expect("TCN policy loads");
        let t_start = Instant::now() + period;
        let mut ns = Vec::with_capacity(PACED_TICKS);
        let faults0 = minor_faults();
        for i in 0..WARMUP + PACED_TICKS {
            let next = t_start + period * i as u32;
            if let Some(d) = (next - lead).checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
            match warm {
                Warm::No => {}
                Warm::Scratch => policy.warm(),
                // A real tick on the previous frame: the policy's own state is warm too (its
                // history changes, so this is a measurement only, not a way to run).
                Warm::Real => {
                    black_box(policy.step(&frames[(i + n - 1) % n], &mut cmd, &mut est));
                }
            }
            while Instant::now() < next {
                std::hint::spin_loop();
            }
            let t = Instant::now();
            black_box(policy.step(&frames[i % n], &mut cmd, &mut est));
            if i >= WARMUP {
                ns.push(t.elapsed().as_nanos() as f64);
            }
        }
        let faults = (minor_faults() - faults0) as f64 / (WARMUP + PACED_TICKS) as f64;
        (percentiles(ns), faults)
    };
    let (paced, paced_faults) = paced_polled(Duration::ZERO, Warm::No);
    // Paced at 10 ms without ever sleeping: a lead of a whole period spins between ticks, so the
    // vCPU never goes idle (a core of its own that busy-polls).
    let (busy, _) = paced_polled(period, Warm::No);
    let (spun, spun_faults) = paced_polled(Duration::from_micros(150), Warm::No);
    let (warmed, warmed_faults) = paced_polled(Duration::from_micros(600), Warm::Scratch);
    let (real, _) = paced_polled(Duration::from_micros(600), Warm::Real);
    // The outputs with a warm tick before every step are those without, bit for bit.
    let mut plain =
        osl_policy::make_policy(&cfg, &config_path(), Policy::Tcn).expect("TCN policy loads");
    let mut warm =
        osl_policy::make_policy(&cfg, &config_path(), Policy::Tcn).expect("TCN policy loads");
    let (mut c2, mut e2) = (ActuatorCommand::default(), Estimate::default());
    let same = frames.iter().all(|f| {
        plain.step(f, &mut cmd, &mut est);
        warm.warm();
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
        "infer tick paced at 10 ms (sleep between) p50 {:.1} µs  p99 {:.1} µs  max {:.1} µs   paced/hot p50 {:.1}x, p99 {:.1}x; minor faults per tick {paced_faults:.2}",
        paced.0,
        paced.1,
        paced.2,
        paced.0 / tick.0,
        paced.1 / tick.1
    );
    println!(
        "infer tick paced, spinning from 150 µs before p50 {:.1} µs  p99 {:.1} µs  max {:.1} µs   /hot p50 {:.1}x, p99 {:.1}x; minor faults per tick {spun_faults:.2}",
        spun.0,
        spun.1,
        spun.2,
        spun.0 / tick.0,
        spun.1 / tick.1
    );
    println!(
        "infer tick paced, warm tick at 600 µs before, then spinning p50 {:.1} µs  p99 {:.1} µs  max {:.1} µs   /hot p50 {:.1}x, p99 {:.1}x; minor faults per tick {warmed_faults:.2}",
        warmed.0,
        warmed.1,
        warmed.2,
        warmed.0 / tick.0,
        warmed.1 / tick.1
    );
    println!(
        "infer tick paced, a real tick at 600 µs before (state warm too; measurement only) p50 {:.1} µs  p99 {:.1} µs  max {:.1} µs   /hot p50 {:.1}x, p99 {:.1}x",
        real.0,
        real.1,
        real.2,
        real.0 / tick.0,
        real.1 / tick.1
    );
    println!(
        "infer tick paced at 10 ms, never sleeping (spinning between ticks) p50 {:.1} µs  p99 {:.1} µs  max {:.1} µs   /hot p50 {:.1}x, p99 {:.1}x",
        busy.0,
        busy.1,
        busy.2,
        busy.0 / tick.0,
        busy.1 / tick.1
    );
    println!(
        "commands and estimates with a warm tick before every step: {}",
        if same {
            "identical to those without"
        } else {
            "DIFFERENT"
        }
    );
    println!("allocations per tick with the services' pool: system {sys:.2}, pool {pooled:.1}");
}
