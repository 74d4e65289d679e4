//! Closed-loop sign test of the stance damping term on the simulator: a wrong sign would push a
//! buckling knee further (sign conventions: docs/architecture.md §3).
//!
//! The impedance controller walks the demo circuit; at each of several prosthetic heel strikes
//! the simulator is cloned into two branches that differ only in the knee command for the next
//! 150 ms: the TCN law with a zero TCN torque (so the knee gets `τ_damp + τ_wall` only), or zero
//! torque. Without extension torque the simulated knee buckles; the damping term must push
//! against it (negative torque while flexing) and leave less flexion at the end.

use osl_control::impedance::{ImpedanceController, ImpedanceParams};
use osl_control::tcn_law::phase::PhaseThresholds;
use osl_control::tcn_law::{TcnLaw, TcnLawParams};
use osl_msgs::{JointCommand, Phase, SWING_HORIZON, SensorFrame};
use osl_sim::{SimConfig, Simulator};

const DT: f32 = 0.01;
const BRANCH_TICKS: usize = 15;

struct Branch {
    /// Knee angle at the end minus at heel strike, rad.
    flexion: f32,
    /// Ticks in which the measured knee flexed faster than 0.05 rad/s.
    flexing_ticks: usize,
    /// Of those, ticks with a negative commanded knee torque.
    resisted_ticks: usize,
    /// Ticks in which the law reported stance.
    stance_ticks: usize,
}

fn branch(
    mut sim: Simulator,
    mut imp: ImpedanceController,
    mut law: Option<TcnLaw>,
    mut seq: u64,
) -> Branch {
    let zero_h = [[0.0f32; 2]; SWING_HORIZON];
    let mut frame = SensorFrame::default();
    let q0 = sim.joint_state()[0];
    let mut b = Branch {
        flexion: 0.0,
        flexing_ticks: 0,
        resisted_ticks: 0,
        stance_ticks: 0,
    };
    for _ in 0..BRANCH_TICKS {
        sim.sense(&mut frame);
        frame.seq = seq;
        frame.t_mono_ns = seq * 10_000_000;
        seq += 1;
        let ankle = imp.step(&frame).ankle;
        let knee = match law.as_mut() {
            Some(l) => {
                let o = l.step(&frame, [0.0, 0.0], &zero_h);
                if o.phase == Phase::Stance {
                    b.stance_ticks += 1;
                }
                o.knee
            }
            None => JointCommand::torque(0.0),
        };
        if frame.knee_vel() > 0.05 {
            b.flexing_ticks += 1;
            if knee.tau_ff_nm < 0.0 {
                b.resisted_ticks += 1;
            }
        }
        sim.step(&knee, &ankle, DT);
    }
    b.flexion = sim.joint_state()[0] - q0;
    b
}

#[test]
fn stance_damping_resists_a_buckling_knee() {
    let seed = 3;
    let cfg = SimConfig::demo(seed);
    let mass = cfg.subject.mass_kg;
    let mut sim = Simulator::new(cfg);
    let mut imp = ImpedanceController::new(ImpedanceParams::default(), mass);
    // The law's phase machine runs on the real load from the start, so at the branch point it
    // is in the phase the loads imply (the first branch ticks may still be swing until 15 % BW).
    let mut law = TcnLaw::new(&TcnLawParams::default(), PhaseThresholds::default(), mass);
    let zero_h = [[0.0f32; 2]; SWING_HORIZON];
    let mut frame = SensorFrame::default();
    let mut seq = 0u64;
    let mut was_stance = sim.in_stance();
    let mut tested = 0;
    while tested < 6 && sim.time_s() < 60.0 {
        sim.sense(&mut frame);
        frame.seq = seq;
        frame.t_mono_ns = seq * 10_000_000;
        seq += 1;
        let o = imp.step(&frame);
        law.step(&frame, [0.0, 0.0], &zero_h);
        sim.step(&o.knee, &o.ankle, DT);
        let stance = sim.in_stance();
        // Heel strikes after the initial standing, while walking.
        if stance && !was_stance && sim.time_s() > 3.0 {
            let damped = branch(sim.clone(), imp.clone(), Some(law.clone()), seq);
            let limp = branch(sim.clone(), imp.clone(), None, seq);
            println!(
                "t {:.2} s: knee flexion after {} ms: damped {:.1} deg, zero torque {:.1} deg; \
                 flexing ticks {} resisted {}, stance ticks {}",
                sim.time_s(),
                BRANCH_TICKS * 10,
                damped.flexion.to_degrees(),
                limp.flexion.to_degrees(),
                damped.flexing_ticks,
                damped.resisted_ticks,
                damped.stance_ticks
            );
            assert!(
                limp.flexion > 5f32.to_radians(),
                "the knee buckles without torque"
            );
            assert!(damped.stance_ticks >= BRANCH_TICKS - 3, "law sees stance");
            assert!(damped.flexing_ticks > 5, "the knee flexes under load");
            // Every flexing tick in the law's stance gets an extension torque (only the few
            // ticks before the load reaches 15 % BW may be swing commands).
            assert!(
                damped.resisted_ticks + (BRANCH_TICKS - damped.stance_ticks)
                    >= damped.flexing_ticks,
                "extension torque while flexing"
            );
            assert!(
                damped.flexion < limp.flexion,
                "damping slows the buckling: {} vs {}",
                damped.flexion,
                limp.flexion
            );
            tested += 1;
        }
        was_stance = stance;
    }
    assert_eq!(tested, 6, "found six heel strikes");
}
