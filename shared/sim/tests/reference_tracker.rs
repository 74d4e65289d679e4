//! The judge's positive control: a stiff tracker of the user's own reference (what a near-perfect
//! leg does) must pass every walking mode of the demo circuit, for the demo user and for five
//! other simulated users (each sim seed is another person and circuit), or the judge fails legs a
//! person would walk on. `cargo test --release -p osl-sim --test reference_tracker -- --nocapture`
//! prints its scorecard and the clearance the expected trajectory itself has.

mod common;

use common::tracker::Tracker;
use osl_msgs::Mode;
use osl_sim::{SimConfig, Simulator};

/// The users: the demo user of `rt-config/sim.toml` (seed 7) and five others.
const SEEDS: [u64; 6] = [7, 1, 2, 3, 4, 5];

#[test]
fn a_stiff_tracker_of_the_reference_passes_every_mode_for_every_user() {
    for seed in SEEDS {
        track(seed);
    }
}

fn track(seed: u64) {
    let cfg = SimConfig::demo(seed);
    let mass = cfg.subject.mass_kg;
    let mut sim = Simulator::new(cfg);
    let mut tracker = Tracker::default();
    let mut ref_clear = [f32::INFINITY; 7];
    let mut seen = 0u32;
    while sim.time_s() < 240.0 {
        tracker.step(&mut sim, mass);
        let n: u32 = sim.scorecard().per_mode.iter().map(|m| m.strides).sum();
        if n != seen {
            seen = n;
            if let Some(s) = sim.last_stride_score() {
                let m = s.mode as usize;
                ref_clear[m] = ref_clear[m].min(s.ref_min_clearance_m);
            }
        }
    }
    let card = sim.scorecard();
    println!("user of seed {seed}:");
    print!("{card}");
    for m in Mode::WALKING {
        println!(
            "{}: the expected trajectory's own smallest clearance {:.3} m",
            m.abbrev(),
            ref_clear[m as usize]
        );
    }
    for m in Mode::WALKING {
        assert!(
            card.mode(m).strides >= 10,
            "seed {seed}: {} walked: {card}",
            m.abbrev()
        );
        assert!(card.passes(m), "seed {seed}: {} fails: {card}", m.abbrev());
    }
}
