//! The user's prescribed motion is continuous: every channel of the reference moves by a
//! physically possible amount per internal step, through every kind of transition, including the
//! mixed stance of an intact-led stair entry (whose toe-off once made the thigh jump 0.3 rad).

use osl_msgs::JointCommand;
use osl_sim::{Circuit, Lead, Segment, SegmentLength, SimConfig, Simulator, SubjectParams};

/// Largest change of a reference angle in one 1 ms step, rad: 20 rad/s, several times the
/// fastest prescribed joint or thigh motion, far below the 290 rad/s of the toe-off jump.
const MAX_STEP_RAD: f32 = 0.02;

fn circuit(up: Lead, down: Lead, from_standing: bool) -> Circuit {
    let s = SegmentLength::Strides;
    let mut segs = vec![
        Segment::standing(2.0),
        Segment::level(0.6, s(3)),
        Segment::stair_ascent(0.15, s(3), up),
    ];
    if from_standing {
        segs.push(Segment::standing(2.0));
    } else {
        segs.push(Segment::level(0.5, s(2)));
    }
    segs.extend([
        Segment::stair_descent(0.15, s(3), down),
        Segment::level(0.6, s(3)),
        Segment::standing(2.0),
    ]);
    Circuit::new(segs, false).expect("segments within the generator's ranges")
}

/// The largest one-step change of thigh, knee and ankle reference over `seconds`.
fn largest_steps(cfg: SimConfig, seconds: f64) -> [f32; 3] {
    let mut sim = Simulator::new(cfg);
    let hold = JointCommand::impedance(0.1, 0.0, 300.0, 6.0, 0.0);
    let mut prev = sim.reference();
    let mut worst = [0.0f32; 3];
    while sim.time_s() < seconds {
        sim.step(&hold, &hold, 0.001);
        let r = sim.reference();
        let d = [
            (r.thigh_rad - prev.thigh_rad).abs(),
            (r.knee_rad - prev.knee_rad).abs(),
            (r.ankle_rad - prev.ankle_rad).abs(),
        ];
        for (w, d) in worst.iter_mut().zip(d) {
            *w = w.max(d);
        }
        prev = r;
    }
    worst
}

#[test]
fn stair_entries_with_either_lead_keep_the_reference_continuous() {
    let subject = SubjectParams::nominal(3, 75.0, 1.75);
    for up in [Lead::Intact, Lead::Prosthetic] {
        for down in [Lead::Intact, Lead::Prosthetic] {
            for from_standing in [false, true] {
                let cfg = SimConfig::new(5, subject, circuit(up, down, from_standing));
                let worst = largest_steps(cfg, 40.0);
                assert!(
                    worst.iter().all(|&w| w < MAX_STEP_RAD),
                    "ascent {up:?}, descent {down:?}, from standing {from_standing}: \
                     largest 1 ms steps thigh/knee/ankle {worst:?} rad"
                );
            }
        }
    }
}

#[test]
fn demo_circuits_keep_the_reference_continuous() {
    for seed in 0..6 {
        let worst = largest_steps(SimConfig::demo(seed), 60.0);
        assert!(
            worst.iter().all(|&w| w < MAX_STEP_RAD),
            "demo seed {seed}: largest 1 ms steps thigh/knee/ankle {worst:?} rad"
        );
    }
}
