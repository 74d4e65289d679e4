//! The shipped `rt-config/sim.toml`, run in-process faster than real time with everything hwio
//! and infer do on the leg except the transport: simulator backend → impedance policy → command
//! gate (limits, frozen-command and sensor plausibility checks) → simulator. The circuit must be
//! walked in every mode without a fall, and no check may fire on the clean walk.

use std::path::Path;

use osl_config::RtConfig;
use osl_control::gate::{Checks, Verdict};
use osl_control::impedance::ImpedanceController;
use osl_hwio::Backend;
use osl_hwio::sim_backend::SimBackend;
use osl_msgs::{ActuatorCommand, CommandSource, SensorFrame};

#[test]
fn shipped_config_walks_the_circuit_without_falls() {
    let cfg =
        RtConfig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml"))
            .expect("config");
    let mut backend = SimBackend::from_config(&cfg);
    let mut gate = osl_hwio::gate_from_config(&cfg);
    let mut frozen = osl_hwio::frozen_detector_from_config(&cfg);
    let mut sensors = osl_hwio::sensor_check_from_config(&cfg);
    let mut refused = Vec::new();
    let mut ctrl = ImpedanceController::new(cfg.impedance.clone(), cfg.user.body_mass_kg as f32);
    let mut frame = SensorFrame::default();
    let dt = cfg.period_ns() as f32 * 1e-9;
    for seq in 0..12_000u64 {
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
        let checks = Checks {
            on_time: true,
            armed: true,
            frozen: frozen.update(&frame, Some(&cmd)),
            sensors_ok: sensors.judge(&frame).is_ok(),
        };
        let g = gate.decide_checked(&frame, Some(&cmd), checks);
        if g.verdict != Verdict::Applied {
            refused.push((seq, g.verdict));
        }
        backend.actuate(&g.knee, &g.ankle, dt);
    }
    assert!(refused.is_empty(), "clean walk refused: {refused:?}");
    let r = backend.report();
    println!("{r}");
    assert_eq!(r["falls"], 0, "{r}");
    for m in ["LW", "RA", "RD", "SA", "SD"] {
        assert!(
            r["strides"][m].as_u64().is_some_and(|n| n > 0),
            "no {m} strides: {r}"
        );
    }
}
