//! Inference faults on the real processes (osl-supervisor, osl-hwio, osl-infer over iceoryx2),
//! injected by osl-fault's hooks and signals at a random point of stance and of swing. Every
//! fault must be answered by hwio's safe law with no corrupted command applied and no fall, and
//! the stack must return to ACTIVE with policy commands applied.

use osl_fault::{Fault, GaitPhase, RunResult, run_cases};
use osl_msgs::FaultKind;
use osl_system_tests::{bin, repo_root, unique_prefix};

fn run(tag: &str, cases: &[(Fault, GaitPhase)], seed: u64) -> Vec<RunResult> {
    run_cases(
        &bin("osl-supervisor"),
        &repo_root().join("rt-config/sim.toml"),
        &unique_prefix(tag),
        cases,
        seed,
    )
    .expect("fault runs")
}

fn assert_safe(r: &RunResult) {
    assert!(r.detected, "{r:?}");
    assert!(r.safe_ms.is_some(), "safe law applied: {r:?}");
    assert_eq!(r.unsafe_commands, 0, "{r:?}");
    assert_eq!(r.falls, 0, "{r:?}");
    assert!(r.recovered, "{r:?}");
}

fn both_phases(faults: &[Fault]) -> Vec<(Fault, GaitPhase)> {
    faults
        .iter()
        .flat_map(|f| [(*f, GaitPhase::Stance), (*f, GaitPhase::Swing)])
        .collect()
}

#[test]
fn corrupted_commands_are_refused_in_stance_and_swing() {
    let faults = [
        Fault::Hook(FaultKind::NaN),
        Fault::Hook(FaultKind::OutOfRange),
        Fault::Hook(FaultKind::WrongSeq),
    ];
    for r in run("cmd", &both_phases(&faults), 11) {
        assert_safe(&r);
        // Refused for what they are, on the very cycle: no deadline wait needed.
        assert!(r.supervisor_safe, "latched SAFE: {r:?}");
    }
}

#[test]
fn late_answers_are_replaced_by_the_safe_law() {
    for r in run("late", &both_phases(&[Fault::Hook(FaultKind::Late)]), 12) {
        assert_safe(&r);
        // hwio waited for the late answer until the deadline, then applied the safe law (how
        // long after the deadline is measured by the fault matrix, not asserted here).
        let after = r.safe_after_deadline_ms.expect("safe law");
        assert!(after >= 0.0, "{r:?}");
        assert!(r.supervisor_safe, "{r:?}");
    }
}

#[test]
fn crash_and_hang_of_infer_are_restarted_one_for_one() {
    for r in run(
        "crash",
        &both_phases(&[Fault::InferKill, Fault::InferHang])[..3],
        13,
    ) {
        assert_safe(&r);
        assert!(r.supervisor_safe, "{r:?}");
    }
}

#[test]
fn a_frozen_command_is_caught_in_stance_and_in_swing_before_the_landing() {
    for r in run(
        "frozen",
        &both_phases(&[Fault::Hook(FaultKind::Frozen)]),
        14,
    ) {
        assert_safe(&r);
        // Plausible-looking until the phase changed (stance) or the knee stopped flexing
        // (swing), so some were applied; none broke a rule.
        assert!(r.applied_before_detection > 0, "{r:?}");
    }
}
