//! Inference faults on the real processes (osl-supervisor, osl-hwio, osl-infer over iceoryx2),
//! injected by osl-fault's hooks and signals at a random point of stance and of swing. Every
//! fault must be answered by hwio's safe law (or, for a crash or hang of the live infer, by its
//! hot standby) with no corrupted command applied, and the stack must return to ACTIVE with
//! policy commands applied. Falls are not asserted here: a run is observed until two strides
//! after the leg is back under the policy, and the shipped policy falls on its own; what a fault
//! did to the gait is measured against a clean twin (`osl_fault::twin_run`, its tests, and
//! `docs/results/fault-gait-*.md`).

use std::path::Path;

use osl_fault::{Fault, GaitPhase, RunResult, run_cases};
use osl_msgs::FaultKind;
use osl_system_tests::{bin, repo_root, single_infer_config, tempdir, unique_prefix};

fn run_on(config: &Path, tag: &str, cases: &[(Fault, GaitPhase)], seed: u64) -> Vec<RunResult> {
    run_cases(
        &bin("osl-supervisor"),
        config,
        &unique_prefix(tag),
        cases,
        seed,
    )
    .expect("fault runs")
}

/// On the shipped config (with its hot standby; hook faults reach both infers, as a network's
/// own failure would).
fn run(tag: &str, cases: &[(Fault, GaitPhase)], seed: u64) -> Vec<RunResult> {
    run_on(&repo_root().join("rt-config/sim.toml"), tag, cases, seed)
}

fn assert_safe(r: &RunResult) {
    assert!(r.detected, "{r:?}");
    assert!(r.safe_ms.is_some(), "safe law applied: {r:?}");
    assert_eq!(r.unsafe_commands, 0, "{r:?}");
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
    let _alone = osl_system_tests::one_stack_at_a_time();
    let faults = [
        Fault::hook(FaultKind::NaN),
        Fault::hook(FaultKind::OutOfRange),
        Fault::hook(FaultKind::WrongSeq),
    ];
    for r in run("cmd", &both_phases(&faults), 11) {
        assert_safe(&r);
        // Refused for what they are, on the very cycle: no deadline wait needed.
        assert!(r.supervisor_safe, "latched SAFE: {r:?}");
    }
}

#[test]
fn late_answers_are_replaced_by_the_safe_law() {
    let _alone = osl_system_tests::one_stack_at_a_time();
    for r in run("late", &both_phases(&[Fault::hook(FaultKind::Late)]), 12) {
        assert_safe(&r);
        // hwio waited for the late answer until the deadline, then applied the safe law (how
        // long after the deadline is measured by the fault matrix, not asserted here).
        let after = r.safe_after_deadline_ms.expect("safe law");
        assert!(after >= 0.0, "{r:?}");
        assert!(r.supervisor_safe, "{r:?}");
    }
}

#[test]
fn without_a_standby_crash_and_hang_of_infer_are_answered_by_the_safe_law_and_restarted() {
    let _alone = osl_system_tests::one_stack_at_a_time();
    let dir = tempdir();
    for r in run_on(
        &single_infer_config(dir.path()),
        "crash",
        &both_phases(&[Fault::InferKill, Fault::InferHang])[..3],
        13,
    ) {
        assert_safe(&r);
        assert!(r.supervisor_safe, "{r:?}");
        assert!(!r.standby, "{r:?}");
    }
}

#[test]
fn with_a_hot_standby_a_crash_or_hang_of_the_live_infer_needs_no_safe_law() {
    let _alone = osl_system_tests::one_stack_at_a_time();
    // Four failures on one stack: the channels swap each time (the harness always hits the live
    // infer, once the restarted one is warm again).
    for r in run(
        "standby",
        &both_phases(&[Fault::InferKill, Fault::InferHang]),
        15,
    ) {
        assert!(r.detected && r.standby, "the standby answered: {r:?}");
        assert_eq!(r.unsafe_commands, 0, "{r:?}");
        assert!(r.recovered, "{r:?}");
        // The failure itself never latched SAFE (a deadline miss of the loaded machine may, and
        // is answered as any other).
        assert!(
            !r.safe_reasons
                .iter()
                .any(|x| *x == "process_exited" || *x == "process_hung"),
            "{r:?}"
        );
    }
}

#[test]
fn a_frozen_command_is_caught_in_stance_and_in_swing_before_the_landing() {
    let _alone = osl_system_tests::one_stack_at_a_time();
    for r in run(
        "frozen",
        &both_phases(&[Fault::hook(FaultKind::Frozen)]),
        14,
    ) {
        assert_safe(&r);
        // Plausible-looking until the phase changed (stance) or the knee stopped flexing
        // (swing), so some were applied; none broke a rule.
        assert!(r.applied_before_detection > 0, "{r:?}");
    }
}

/// In-range faults (a torque bias, a gain error, frames three cycles old, a knee encoder
/// offset) on the real stack: each hook acts (a marked command or frame reaches hwio), nothing
/// breaks a gate rule, and what was applied is counted as corrupted-but-plausible. Whether any
/// rule sees them and what they do to the gait is the fault matrix's finding
/// (`osl-fault matrix`, FAULTS.md).
#[test]
fn in_range_faults_reach_the_joints_through_every_rule() {
    let _alone = osl_system_tests::one_stack_at_a_time();
    let cases = [
        (Fault::hook(FaultKind::TorqueBias), GaitPhase::Stance),
        (Fault::hook(FaultKind::Gain), GaitPhase::Swing),
        (
            Fault::parse("sensor_delay_3").expect("in the catalogue"),
            GaitPhase::Stance,
        ),
        (Fault::hook(FaultKind::EncoderOffset), GaitPhase::Swing),
    ];
    for r in run("inrange", &cases, 5) {
        assert_eq!(r.hook_acted, Some(true), "{r:?}");
        assert_eq!(r.unsafe_commands, 0, "{r:?}");
        assert!(r.applied_before_detection > 0, "{r:?}");
    }
}

/// A bias of the live channel alone: the hot standby, in step on the same frames, keeps the
/// clean command, so hwio sees the channels disagree and applies neither (the safe law). The
/// negative control is the same bias on both channels (a network's own error): they agree, and
/// the rule stays silent.
#[test]
fn a_fault_of_the_live_channel_alone_is_seen_by_the_channels_disagreeing() {
    let _alone = osl_system_tests::one_stack_at_a_time();
    let live = Fault::parse("torque_bias_live").expect("in the catalogue");
    // The check is blind for `system.standby_resync_cycles` (3 s) after a channel skips a frame,
    // which a host stealing the vCPU makes it do; a run injected inside that window is not
    // detected (the fault matrix counts such runs). Such a run is tried once more, on a new
    // stack, and that one must be detected.
    let runs: Vec<RunResult> = run("live", &both_phases(&[live]), 14)
        .into_iter()
        .map(|r| {
            if r.refused_by.is_some() || r.hook_acted != Some(true) {
                return r;
            }
            eprintln!("not detected (the check resyncing?), once more: {r:?}");
            run("live-again", &[(live, r.phase)], 15).remove(0)
        })
        .collect();
    for r in runs {
        assert_eq!(r.hook_acted, Some(true), "{r:?}");
        assert_eq!(r.refused_by, Some("disagree"), "{r:?}");
        // Compared a cycle late at most, so within a few cycles of the injection.
        assert!(r.detect_ms.is_some_and(|ms| ms < 100.0), "{r:?}");
        assert_eq!(r.unsafe_commands, 0, "{r:?}");
        assert!(r.recovered, "{r:?}");
    }
    let both = Fault::hook(FaultKind::TorqueBias);
    for r in run("both", &both_phases(&[both]), 14) {
        assert_eq!(r.hook_acted, Some(true), "{r:?}");
        assert_ne!(r.refused_by, Some("disagree"), "{r:?}");
    }
}

/// Another valid model pair copied over the stack's model files, and the standby's infer
/// restarted: it loads them, and once it is in step its commands differ from the live
/// channel's, so hwio applies neither. The two never agree again: the leg stays under the safe
/// law (no recovery is asserted).
#[test]
fn a_model_pair_swapped_under_a_restarted_standby_is_seen_by_the_channels_disagreeing() {
    let _alone = osl_system_tests::one_stack_at_a_time();
    let r = run("swap", &[(Fault::ModelSwap, GaitPhase::Stance)], 15).remove(0);
    eprintln!("{r:?}");
    assert_eq!(r.refused_by, Some("disagree"), "{r:?}");
    assert_eq!(r.unsafe_commands, 0, "{r:?}");
}

/// The negative control of the swap: the very pair the stack runs, copied over its model files
/// the same way and loaded by the restarted standby, must not make the channels disagree (once
/// the standby is in step its commands are the live channel's, bit for bit).
#[test]
fn the_same_pair_swapped_under_a_restarted_standby_is_not_a_disagreement() {
    let _alone = osl_system_tests::one_stack_at_a_time();
    let dir = tempdir();
    // The catalogue's swap source is relative to the config file: give it the shipped pair.
    std::fs::create_dir_all(dir.path().join("rt-config")).expect("config dir");
    let cfg = osl_system_tests::config_with(&dir.path().join("rt-config"), &[]);
    let source = cfg
        .parent()
        .expect("config dir")
        .join(osl_fault::SWAP_MODELS);
    std::fs::create_dir_all(&source).expect("swap source");
    for f in [
        "stance.onnx",
        "stance.card.toml",
        "swing.onnx",
        "swing.card.toml",
    ] {
        std::fs::copy(repo_root().join("models").join(f), source.join(f)).expect("copy model");
    }
    let r = run_on(&cfg, "same", &[(Fault::ModelSwap, GaitPhase::Stance)], 15).remove(0);
    eprintln!("{r:?}");
    assert_ne!(r.refused_by, Some("disagree"), "{r:?}");
    assert_eq!(r.unsafe_commands, 0, "{r:?}");
}
