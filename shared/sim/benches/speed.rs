//! How much faster than real time the simulator runs in-process, judge included: the demo
//! circuit under a stiff tracker of the user's reference (the positive control's leg, so the
//! number is the simulator's own cost, not a policy's), 600 simulated seconds, five runs.
//! Deterministic for the seed: every run must end on the same scorecard, which the bench checks.
//!
//! `cargo bench -p osl-sim --bench speed > docs/results/bench-sim.txt` (release profile).

use std::time::Instant;

use osl_sim::{SimConfig, Simulator};

#[path = "../tests/common/tracker.rs"]
mod tracker;
use tracker::Tracker;

const SIM_S: f64 = 600.0;
const RUNS: usize = 5;

/// Walks `SIM_S` of the demo circuit; returns the wall time and the scorecard's text.
fn walk() -> (f64, String) {
    let cfg = SimConfig::demo(7);
    let mass = cfg.subject.mass_kg;
    let mut sim = Simulator::new(cfg);
    let mut tracker = Tracker::default();
    let t0 = Instant::now();
    while sim.time_s() < SIM_S {
        tracker.step(&mut sim, mass);
    }
    (t0.elapsed().as_secs_f64(), sim.scorecard().to_string())
}

fn main() {
    // `cargo bench` passes `--bench`; there is nothing to filter.
    println!("osl-sim speed: {SIM_S} s of the demo circuit (seed 7) per run, judge included");
    let mut factors = Vec::with_capacity(RUNS);
    let mut first: Option<String> = None;
    for i in 0..RUNS {
        let (wall, card) = walk();
        let factor = SIM_S / wall;
        println!("run {}: {wall:.3} s wall, {factor:.0}x real time", i + 1);
        factors.push(factor);
        match &first {
            None => first = Some(card),
            Some(c) => assert_eq!(c, &card, "run {} walked differently", i + 1),
        }
    }
    factors.sort_by(f64::total_cmp);
    println!(
        "median {:.0}x real time (min {:.0}x, max {:.0}x); every run ended on the same scorecard:",
        factors[RUNS / 2],
        factors[0],
        factors[RUNS - 1]
    );
    print!("{}", first.unwrap_or_default());
}
