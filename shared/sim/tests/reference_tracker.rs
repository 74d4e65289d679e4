//! The judge's positive control: a stiff tracker of the user's own reference (what a near-perfect
//! leg does) must pass every walking mode of the demo circuit, for the demo user and for five
//! other simulated users (each sim seed is another person and circuit), or the judge fails legs a
//! person would walk on. `cargo test --release -p osl-sim --test reference_tracker -- --nocapture`
//! prints its scorecard and the clearance the expected trajectory itself has.

use osl_msgs::{JointCommand, Mode, SensorFrame};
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
    let mut f = SensorFrame::default();
    let mut ref_clear = [f32::INFINITY; 7];
    let mut seen = 0u32;
    let dt = 0.01;
    let mut prev: Option<(f32, f32)> = None;
    while sim.time_s() < 240.0 {
        sim.sense(&mut f);
        let r = sim.reference();
        let ff = |t: f32| if f.truth.stance == 1 { t * mass } else { 0.0 };
        // The reference's velocity (backward difference): damping toward zero velocity would drag
        // a fast swing behind the reference.
        let (kv, av) = prev.map_or((0.0, 0.0), |(k, a)| {
            ((r.knee_rad - k) / dt, (r.ankle_rad - a) / dt)
        });
        prev = Some((r.knee_rad, r.ankle_rad));
        let knee = JointCommand::impedance(r.knee_rad, kv, 600.0, 10.0, ff(r.knee_tau_nm_per_kg));
        let ankle = JointCommand::impedance(r.ankle_rad, av, 600.0, 6.0, ff(r.ankle_tau_nm_per_kg));
        sim.step(&knee, &ankle, dt);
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
