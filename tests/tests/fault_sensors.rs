//! Sensor faults of the simulated backend (dropout, stuck, spikes, NaN, load-cell saturation),
//! injected in hwio by osl-fault over the bus on the real stack: hwio's plausibility checks must
//! refuse the cycles they corrupt and run the safe law on the last good joint state, with no fall
//! and a return to ACTIVE afterwards.

use osl_fault::{Fault, GaitPhase, run_cases};
use osl_msgs::FaultKind;
use osl_system_tests::{bin, repo_root, unique_prefix};

fn check(tag: &str, kinds: &[FaultKind], seed: u64) {
    let cases: Vec<_> = kinds
        .iter()
        .flat_map(|k| {
            [
                (Fault::Hook(*k), GaitPhase::Stance),
                (Fault::Hook(*k), GaitPhase::Swing),
            ]
        })
        .collect();
    let results = run_cases(
        &bin("osl-supervisor"),
        &repo_root().join("rt-config/sim.toml"),
        &unique_prefix(tag),
        &cases,
        seed,
    )
    .expect("fault runs");
    for r in results {
        assert!(r.detected && r.safe_ms.is_some(), "{r:?}");
        assert_eq!(r.unsafe_commands, 0, "{r:?}");
        assert_eq!(r.falls, 0, "{r:?}");
        assert!(r.recovered && r.supervisor_safe, "{r:?}");
        if r.fault == "sensor_stuck" {
            // A stuck frame looks real until it has repeated `stuck_cycles` times.
            assert!(r.applied_before_detection <= 5, "{r:?}");
        }
    }
}

#[test]
fn dropout_nan_and_saturation_are_refused() {
    check(
        "sens",
        &[
            FaultKind::SensorDropout,
            FaultKind::SensorNaN,
            FaultKind::LoadSaturation,
        ],
        21,
    );
}

#[test]
fn stuck_and_spiking_sensors_are_refused() {
    check(
        "sens2",
        &[FaultKind::SensorStuck, FaultKind::SensorSpike],
        22,
    );
}
