//! The shipped `rt-config/sim.toml`, run in-process faster than real time through the leg's own
//! control cycle ([`ControlCycle::step`]: sensor check, frozen-command detector, gate with its
//! limits) with the impedance policy answering every frame at once. The circuit must be walked
//! in every mode without a fall, and no check may fire on the clean walk.

use std::path::Path;

use osl_backends::SimBackend;
use osl_config::RtConfig;
use osl_control::gate::Verdict;
use osl_control::impedance::ImpedanceController;
use osl_cycle::{Answer, Backend, ControlCycle, CycleIo};
use osl_msgs::{ActuatorCommand, CommandSource, SensorFrame, SystemState};

/// The impedance controller as the cycle's exchange, answering on time and armed.
struct Impedance {
    ctrl: ImpedanceController,
    period_ns: u64,
}

impl CycleIo for Impedance {
    fn stamp_ns(&mut self, seq: u64) -> u64 {
        seq * self.period_ns
    }

    fn exchange(&mut self, frame: &SensorFrame) -> Answer {
        let out = self.ctrl.step(frame);
        Answer {
            cmd: Some(ActuatorCommand {
                seq: frame.seq,
                knee: out.knee,
                ankle: out.ankle,
                source: CommandSource::Impedance as u8,
                ..Default::default()
            }),
            on_time: true,
            armed: true,
            supervisor: SystemState::Active,
            disagree: false,
        }
    }
}

#[test]
fn shipped_config_walks_the_circuit_without_falls() {
    let cfg =
        RtConfig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml"))
            .expect("config");
    let mut backend = SimBackend::from_config(&cfg).expect("[sim]");
    let mut cycle = ControlCycle::from_config(&cfg);
    let mut io = Impedance {
        ctrl: ImpedanceController::new(cfg.impedance.clone(), cfg.user.body_mass_kg as f32),
        period_ns: cfg.period_ns(),
    };
    let mut frame = SensorFrame::default();
    let mut refused = Vec::new();
    for _ in 0..12_000u64 {
        let d = cycle.step(&mut backend, &mut frame, &mut io);
        if d.out.verdict != Verdict::Applied {
            refused.push((d.seq, d.out.verdict));
        }
    }
    assert!(refused.is_empty(), "clean walk refused: {refused:?}");
    let c = cycle.counts();
    assert_eq!((c.cycles, c.active, c.applied), (12_000, 12_000, 12_000));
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
