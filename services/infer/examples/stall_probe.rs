//! Is a deadline miss the stack's or the machine's?
//!
//! Runs osl-infer's TCN tick (both models and the law) in one process, with no IPC, paced by the
//! absolute-deadline clock hwio uses, under the real-time settings of the config's `osl-infer`
//! entry (or `--fifo PRIO`, which also locks memory), and counts the ticks whose wake-up
//! lateness plus compute exceed the config's command deadline: the misses that would remain with
//! a perfect transport. After each tick it also spins for 0.5 ms reading `CLOCK_MONOTONIC`; a
//! gap between two consecutive reads is time in which this thread did not run although it never
//! asked to sleep (under SCHED_FIFO with nothing above it: the kernel or the hypervisor had the
//! vCPU).
//!
//! `cargo run --release --example stall_probe -- [--config rt-config/sim.toml] [--seconds 120]
//! [--fifo 79]`
use std::path::PathBuf;

use osl_config::{Policy, RtConfig};
use osl_control::impedance::ImpedanceController;
use osl_msgs::{ActuatorCommand, Estimate, SensorFrame};
use osl_rt::clock::{PeriodicClock, now_ns};
use osl_sim::{SimConfig, Simulator};

/// The thresholds the counts are reported at, µs.
const THRESHOLDS_US: [u64; 4] = [1_000, 2_000, 5_000, 10_000];
/// Spin after each tick, ns.
const SPIN_NS: u64 = 500_000;

fn arg(name: &str) -> Option<String> {
    let a: Vec<String> = std::env::args().collect();
    a.iter()
        .position(|x| x == name)
        .and_then(|i| a.get(i + 1).cloned())
}

fn counts(v: &[u64]) -> String {
    THRESHOLDS_US
        .iter()
        .map(|&t| {
            let n = v.iter().filter(|&&x| x > t * 1000).count();
            format!(">{} ms: {n}", t / 1000)
        })
        .collect::<Vec<_>>()
        .join(", ")
}

fn max_ms(v: &[u64]) -> f64 {
    v.iter().copied().max().unwrap_or(0) as f64 / 1e6
}

fn main() -> anyhow::Result<()> {
    let path = PathBuf::from(arg("--config").unwrap_or_else(|| "rt-config/sim.toml".into()));
    let seconds: f64 = arg("--seconds").map_or(Ok(120.0), |s| s.parse())?;
    let cfg = RtConfig::load(&path)?;
    let mut policy = osl_policy::make_policy(&cfg, &path, Policy::Tcn)?;
    let mut req = cfg
        .process("osl-infer")
        .map(|p| osl_svc::rt_request(&p.rt))
        .unwrap_or_default();
    if let Some(p) = arg("--fifo") {
        req.fifo_priority = Some(p.parse()?);
        req.lock_memory = true;
    }
    let granted = osl_rt::sched::apply(&req);
    println!("real-time settings: {req:?} -> {granted:?}");

    // Frames of the demo circuit under the impedance baseline, recorded before the timed part.
    let mut sim = Simulator::new(SimConfig::demo(cfg.sim.as_ref().expect("[sim]").seed));
    let mut imp = ImpedanceController::new(cfg.impedance.clone(), cfg.user.body_mass_kg as f32);
    let dt = cfg.period_ns() as f32 * 1e-9;
    let frames: Vec<SensorFrame> = (0..6000u64)
        .map(|seq| {
            let mut f = SensorFrame::default();
            sim.sense(&mut f);
            f.seq = seq;
            f.t_mono_ns = seq * cfg.period_ns();
            let o = imp.step(&f);
            sim.step(&o.knee, &o.ankle, dt);
            f
        })
        .collect();
    let (mut cmd, mut est) = (ActuatorCommand::default(), Estimate::default());

    let n = (seconds * 1e9 / cfg.period_ns() as f64) as usize;
    let deadline = cfg.command_deadline_ns();
    let mut budget = Vec::with_capacity(n);
    let mut lateness = Vec::with_capacity(n);
    let mut compute = Vec::with_capacity(n);
    let mut gaps = Vec::with_capacity(n);
    let mut clock = PeriodicClock::new(cfg.period_ns());
    for i in 0..n {
        let tick = clock.wait();
        let t0 = now_ns();
        policy.step(&frames[i % frames.len()], &mut cmd, &mut est);
        let t1 = now_ns();
        lateness.push(tick.lateness_ns());
        compute.push(t1 - t0);
        budget.push(t1 - tick.scheduled_ns);
        let (mut prev, mut gap) = (t1, 0);
        while prev - t1 < SPIN_NS {
            let t = now_ns();
            gap = gap.max(t - prev);
            prev = t;
        }
        gaps.push(gap);
        if i % 1000 == 999 {
            eprint!("\r{:.0} / {seconds:.0} s", (i + 1) as f64 * dt as f64);
        }
    }
    eprintln!();
    let misses = budget.iter().filter(|&&b| b > deadline).count();
    println!(
        "{n} ticks; wake-up + compute over the {:.1} ms command deadline: {misses}",
        deadline as f64 / 1e6
    );
    for (name, v) in [
        ("wake-up lateness", &lateness),
        ("compute", &compute),
        ("wake-up + compute", &budget),
        ("largest gap in the 0.5 ms spin", &gaps),
    ] {
        println!("  {name:<31} max {:6.2} ms  ({})", max_ms(v), counts(v));
    }
    Ok(())
}
