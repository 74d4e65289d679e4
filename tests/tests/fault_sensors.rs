//! Sensor faults of the simulated backend (dropout, stuck, spikes, NaN, load-cell saturation),
//! injected in hwio by osl-fault over the bus on the real stack: hwio's plausibility checks must
//! refuse the cycles they corrupt and run the safe law on the last good joint state, and return
//! to ACTIVE afterwards (falls: see `fault_infer.rs`; the gait's side is the twin runs'). A reported hardware fault (hwio's `hw_fault` bits, as the
//! CAN backend sets them) must latch the supervisor SAFE for that reason until it clears.

use osl_fault::{Fault, GaitPhase, run_cases};
use osl_msgs::FaultKind;
use osl_system_tests::{bin, repo_root, unique_prefix};

fn check(tag: &str, kinds: &[FaultKind], seed: u64) {
    let cases: Vec<_> = kinds
        .iter()
        .flat_map(|k| {
            [
                (Fault::hook(*k), GaitPhase::Stance),
                (Fault::hook(*k), GaitPhase::Swing),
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
        assert!(r.recovered && r.supervisor_safe, "{r:?}");
        if r.fault == "sensor_stuck" {
            // A stuck frame looks real until it has repeated `stuck_cycles` times.
            assert!(r.applied_before_detection <= 5, "{r:?}");
        }
    }
}

#[test]
fn dropout_nan_and_saturation_are_refused() {
    let _alone = osl_system_tests::one_stack_at_a_time();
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
    let _alone = osl_system_tests::one_stack_at_a_time();
    check(
        "sens2",
        &[FaultKind::SensorStuck, FaultKind::SensorSpike],
        22,
    );
}

#[test]
fn a_reported_hardware_fault_latches_safe_until_it_clears() {
    let _alone = osl_system_tests::one_stack_at_a_time();
    let cases = [
        (Fault::hook(FaultKind::HwFault), GaitPhase::Stance),
        (Fault::hook(FaultKind::HwFault), GaitPhase::Swing),
    ];
    let results = run_cases(
        &bin("osl-supervisor"),
        &repo_root().join("rt-config/sim.toml"),
        &unique_prefix("hwf"),
        &cases,
        23,
    )
    .expect("fault runs");
    for r in results {
        // Nothing in the frames or commands is wrong: only the supervisor can have reacted.
        assert!(r.detected && r.supervisor_safe, "{r:?}");
        assert_eq!(r.safe_reasons.first(), Some(&"hardware_fault"), "{r:?}");
        assert!(r.safe_ms.is_some(), "the safe law ran while SAFE: {r:?}");
        assert_eq!(r.unsafe_commands, 0, "{r:?}");
        assert!(r.recovered, "re-armed after the bits cleared: {r:?}");
    }
}
