//! The safe law must hold the user up on its own: the shipped `rt-config/sim.toml` is run
//! in-process (simulator → impedance policy → gate → simulator) with the policy's commands
//! withheld in patterns the supervisor produces (a fault of 300 ms or 1 s, then the safe law until
//! the next landing, where re-arming is allowed), and with the safe law alone for the whole circuit
//! (FAULT). None may let the knee buckle under load. The same patterns with damping only (no
//! stance and swing springs) do buckle it in the simulator, which is why the springs are there.
//!
//! The safe law is not a gait: its swing spring does not flex the knee enough to clear a stair
//! tread, so a swing under it on the stairs can trip (a fall with `[sim] trips_fall`). Those
//! are printed here and judged where the gait is (the safe law alone is a negative control of
//! the gait judge, `osl-loop`'s `judge` test).

use std::path::Path;

use osl_backends::SimBackend;
use osl_config::RtConfig;
use osl_control::impedance::ImpedanceController;
use osl_cycle::Backend;
use osl_msgs::{ActuatorCommand, CommandSource, SensorFrame};

/// Buckles over 60 s with a fallback of `len` cycles every `every` cycles (after 3 s of walking);
/// the run's other falls are printed.
fn buckles(cfg: &RtConfig, every: u64, len: u64) -> u64 {
    let mut backend = SimBackend::from_config(cfg).expect("[sim]");
    let mut gate = osl_cycle::gate_from_config(cfg);
    let mut ctrl = ImpedanceController::new(cfg.impedance.clone(), cfg.user.body_mass_kg as f32);
    let mut frame = SensorFrame::default();
    let dt = cfg.period_ns() as f32 * 1e-9;
    let bw = cfg.user.body_mass_kg * 9.81;
    let unloaded_n = (cfg.supervisor.rearm_max_load_frac_bw * bw) as f32;
    let landing_n = (cfg.phase.stance_entry_frac_bw * bw) as f32;
    let (mut fault_end, mut until_landing, mut swung) = (0, false, false);
    for seq in 0..6000u64 {
        backend.sense(&mut frame);
        frame.seq = seq;
        let out = ctrl.step(&frame);
        let cmd = ActuatorCommand {
            seq,
            knee: out.knee,
            ankle: out.ankle,
            source: CommandSource::Impedance as u8,
            ..Default::default()
        };
        if seq >= 300 && (seq - 300).is_multiple_of(every) {
            fault_end = seq + len;
            until_landing = true;
            swung = false;
        }
        if seq >= fault_end && until_landing {
            if frame.axial_load_n < unloaded_n {
                swung = true;
            } else if swung && frame.axial_load_n >= landing_n {
                until_landing = false;
            }
        }
        let withheld = seq < fault_end || until_landing;
        let g = gate.decide(&frame, (!withheld).then_some(&cmd), true, true);
        backend.actuate(&g.knee, &g.ankle, dt);
    }
    let r = backend.report();
    println!(
        "fallback of {len} cycles every {every}: falls {} (buckles {}, trips {}, missed steps {})",
        r["falls"], r["buckles"], r["trips"], r["missed_steps"]
    );
    r["buckles"].as_u64().expect("buckles")
}

fn shipped() -> RtConfig {
    RtConfig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml"))
        .expect("config")
}

#[test]
fn the_safe_law_keeps_the_user_up_through_repeated_fallbacks_and_alone() {
    let cfg = shipped();
    for (every, len) in [(97, 30), (61, 30), (173, 100), (6000, 6000)] {
        assert_eq!(
            buckles(&cfg, every, len),
            0,
            "fallback of {len} cycles every {every}"
        );
    }
}

#[test]
fn damping_alone_would_let_the_knee_buckle() {
    let mut cfg = shipped();
    cfg.safe_law.knee_stance_stiffness_per_kg = 0.0;
    cfg.safe_law.knee_swing_stiffness_per_kg = 0.0;
    let n: u64 = [(97, 30), (61, 30)]
        .iter()
        .map(|(e, l)| buckles(&cfg, *e, *l))
        .sum();
    assert!(n > 0, "damping only: {n} buckles");
}
