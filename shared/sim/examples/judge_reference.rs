//! Prints the gait scorecard of a stiff tracker of the user's own reference on the demo circuit:
//! the clearance the expected trajectory has and what a near-perfect leg scores.
//! `cargo run --release -p osl-sim --example judge_reference [seconds]`

use osl_msgs::{JointCommand, Mode, SensorFrame};
use osl_sim::{Figure, SimConfig, Simulator};

fn main() {
    let seconds: f64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(240.0);
    let cfg = SimConfig::demo(7);
    let mass = cfg.subject.mass_kg;
    let mut sim = Simulator::new(cfg);
    let mut f = SensorFrame::default();
    let mut ref_clear = [f32::INFINITY; 7];
    let mut seen = 0u32;
    while sim.time_s() < seconds {
        sim.sense(&mut f);
        let r = sim.reference();
        let ff = |t: f32| if f.truth.stance == 1 { t * mass } else { 0.0 };
        let knee = JointCommand::impedance(r.knee_rad, 0.0, 600.0, 10.0, ff(r.knee_tau_nm_per_kg));
        let ankle =
            JointCommand::impedance(r.ankle_rad, 0.0, 600.0, 6.0, ff(r.ankle_tau_nm_per_kg));
        sim.step(&knee, &ankle, 0.01);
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
    for m in Mode::WALKING {
        let ms = card.mode(m);
        print!(
            "{}: strides {} well {} passes {} trips {} buckles {} missed {} min_clear {:.3} expected {:.3} hike {:.3}",
            m.abbrev(),
            ms.strides,
            ms.walks_well,
            card.passes(m),
            ms.trips,
            ms.buckles,
            ms.missed_steps,
            ms.min_clearance_m,
            ref_clear[m as usize],
            ms.max_hike_m
        );
        for (i, fig) in Figure::ALL.iter().enumerate() {
            if ms.failures[i] > 0 {
                print!(" {}={}", fig.name(), ms.failures[i]);
            }
        }
        println!();
    }
}
