//! Process and environment faults on the real stack: hwio killed, the supervisor killed, the
//! whole stack killed at once (stale iceoryx2 state), every core busy, and a crash loop beyond
//! the restart intensity; and the loss of the hot standby, which must not touch the leg.

use std::time::Duration;

use osl_fault::{Fault, GaitPhase, Observer, StackRun, run_cases, signal_node, stack_pids};
use osl_msgs::{CommandSource, StateReason, SystemState, verdict};
use osl_system_tests::{bin, pid_alive, repo_root, single_infer_config, tempdir, unique_prefix};

fn sim_config() -> std::path::PathBuf {
    repo_root().join("rt-config/sim.toml")
}

fn node_pid(prefix: &str, name: &str) -> Option<i32> {
    osl_ipc::list_alive(prefix)
        .ok()?
        .into_iter()
        .find(|n| n.name == name)
        .map(|n| n.pid)
}

#[test]
fn hwio_crash_cpu_hog_and_stale_state() {
    let _alone = osl_system_tests::one_stack_at_a_time();
    let cases = [
        (Fault::HwioKill, GaitPhase::Stance),
        (Fault::CpuHog, GaitPhase::Swing),
        (Fault::StaleState, GaitPhase::Stance),
    ];
    let r = run_cases(
        &bin("osl-supervisor"),
        &sim_config(),
        &unique_prefix("proc"),
        &cases,
        31,
    )
    .expect("fault runs");
    // hwio restarted by the supervisor (one-for-one), the system SAFE until re-armed.
    assert!(
        r[0].detected && r[0].supervisor_safe && r[0].recovered,
        "{:?}",
        r[0]
    );
    // Whatever the load did to the deadlines, nothing unsafe and no fall.
    for x in &r {
        assert_eq!(x.unsafe_commands, 0, "{x:?}");
        assert!(!x.detected || x.recovered, "{x:?}");
    }
    // A stack killed at once starts again on the same prefix, through its leftovers.
    assert!(r[2].detected, "{:?}", r[2]);
}

#[test]
fn without_a_supervisor_hwio_keeps_the_leg_in_its_safe_law_and_is_replaced_later() {
    let _alone = osl_system_tests::one_stack_at_a_time();
    let prefix = unique_prefix("supk");
    let mut stack = StackRun::start(&bin("osl-supervisor"), &sim_config(), &prefix).expect("start");
    let mut obs = Observer::open(&prefix).expect("observer");
    assert!(
        obs.wait_applied(50, Duration::from_secs(20)),
        "stack applies commands"
    );
    let hwio = node_pid(&prefix, "osl-hwio").expect("hwio");
    let t_kill = osl_rt::now_ns();
    stack.kill_supervisor();
    obs.run_for(Duration::from_millis(1000));
    assert!(pid_alive(hwio as u32), "hwio outlives the supervisor");
    // The infers die with the supervisor (PDEATHSIG) within a few cycles; their last commands
    // are then held for `hold_on_miss_cycles` before the safe law.
    let cfg = osl_config::RtConfig::load(&sim_config()).expect("sim.toml");
    let hold_ns = u64::from(cfg.safe_law.hold_on_miss_cycles) * cfg.period_ns();
    let after: Vec<_> = obs
        .log
        .traces
        .iter()
        .filter(|t| t.t_mono_ns > t_kill + 50_000_000 + hold_ns)
        .collect();
    assert!(
        after.len() >= 80,
        "hwio keeps cycling: {} cycles",
        after.len()
    );
    assert!(
        after
            .iter()
            .all(|t| t.verdict != verdict::APPLIED && t.source == CommandSource::SafeLaw as u8),
        "only the safe law without a supervisor: {:?}",
        after
            .iter()
            .find(|t| t.verdict == verdict::APPLIED || t.source != CommandSource::SafeLaw as u8)
            .map(|t| (
                t.t_mono_ns.saturating_sub(t_kill) / 1_000_000,
                t.verdict,
                t.source
            ))
    );
    assert_eq!(obs.log.falls_after(t_kill), 0);
    // A new supervisor replaces the orphaned hwio and arms a fresh stack.
    stack.restart_supervisor().expect("restart");
    assert!(obs.wait_applied(50, Duration::from_secs(20)), "re-armed");
    assert!(!pid_alive(hwio as u32), "the orphan was replaced");
    assert_ne!(node_pid(&prefix, "osl-hwio"), Some(hwio));
    stack.stop();
    assert!(stack_pids(&prefix).is_empty() || wait_gone(&prefix));
}

fn wait_gone(prefix: &str) -> bool {
    osl_system_tests::wait_for(Duration::from_secs(10), || {
        stack_pids(prefix).is_empty().then_some(())
    })
    .is_some()
}

#[test]
fn a_crash_loop_beyond_the_restart_intensity_ends_in_fault() {
    let _alone = osl_system_tests::one_stack_at_a_time();
    // One infer, so that every crash meets the safe law (with a standby the first ones would not).
    let dir = tempdir();
    let prefix = unique_prefix("loop");
    let stack = StackRun::start(
        &bin("osl-supervisor"),
        &single_infer_config(dir.path()),
        &prefix,
    )
    .expect("start");
    let mut obs = Observer::open(&prefix).expect("observer");
    assert!(
        obs.wait_applied(20, Duration::from_secs(20)),
        "stack applies commands"
    );
    // Default intensity: 3 restarts in 30 s. Each kill waits for the restarted infer.
    for _ in 0..3 {
        signal_node(&prefix, "osl-infer", libc::SIGKILL).expect("kill infer");
        let refused = obs.until(Duration::from_secs(5), |l| {
            l.traces
                .last()
                .is_some_and(|t| t.verdict != verdict::APPLIED)
        });
        assert!(refused, "the crash is answered by the safe law");
        assert!(
            obs.wait_applied(20, Duration::from_secs(10)),
            "restarted and re-armed"
        );
    }
    signal_node(&prefix, "osl-infer", libc::SIGKILL).expect("kill infer");
    let fault = obs.until(Duration::from_secs(5), |l| {
        l.states.last().is_some_and(|s| {
            s.state == SystemState::Fault as u8 && s.reason == StateReason::RestartIntensity as u8
        })
    });
    assert!(
        fault,
        "FAULT after the fourth crash: {:?}",
        obs.log.states.last()
    );
    let t = osl_rt::now_ns();
    obs.run_for(Duration::from_millis(600));
    let after: Vec<_> = obs.log.traces.iter().filter(|x| x.t_mono_ns > t).collect();
    assert!(after.len() > 40, "hwio still runs");
    assert!(
        after
            .iter()
            .all(|x| x.source == CommandSource::SafeLaw as u8),
        "FAULT keeps the safe law"
    );
    assert!(node_pid(&prefix, "osl-infer").is_none(), "no fifth start");
    let st = stack.stop().expect("supervisor exits");
    assert!(!st.success(), "a run that ended in FAULT fails");
}

#[test]
fn losing_the_hot_standby_changes_nothing_on_the_leg_and_it_comes_back() {
    let _alone = osl_system_tests::one_stack_at_a_time();
    let prefix = unique_prefix("sbloss");
    let stack = StackRun::start(&bin("osl-supervisor"), &sim_config(), &prefix).expect("start");
    let mut obs = Observer::open(&prefix).expect("observer");
    let warm = |o: &mut Observer| {
        o.until(Duration::from_secs(20), |l| {
            l.states.last().is_some_and(|s| s.standby_ok == 1)
        })
    };
    assert!(warm(&mut obs), "the standby becomes warm");
    let old = node_pid(&prefix, "osl-infer-b").expect("standby runs");
    let t = osl_rt::now_ns();
    signal_node(&prefix, "osl-infer-b", libc::SIGKILL).expect("kill the standby");
    // Observed while waiting, so no state or trace of the gap is missed.
    let t0 = std::time::Instant::now();
    while node_pid(&prefix, "osl-infer-b").is_none_or(|p| p == old) {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the standby is restarted"
        );
        obs.run_for(Duration::from_millis(20));
    }
    assert!(warm(&mut obs), "and becomes warm again");
    let after: Vec<_> = obs.log.states.iter().filter(|s| s.t_mono_ns > t).collect();
    assert!(
        after.iter().all(|s| s.live_channel == 0
            && !(s.state == SystemState::Safe as u8
                && s.reason == StateReason::ProcessExited as u8)),
        "channel 0 stays live and the loss is no reason for SAFE: {after:?}"
    );
    assert!(
        after.iter().any(|s| s.standby_ok == 0),
        "the standby was withdrawn while it restarted"
    );
    let applied = obs
        .log
        .traces
        .iter()
        .filter(|x| x.t_mono_ns > t && x.armed == 1)
        .count();
    assert!(
        applied > 100,
        "the live channel kept the leg: {applied} cycles"
    );
    assert!(
        obs.log
            .traces
            .iter()
            .filter(|x| x.t_mono_ns > t)
            .all(|x| x.standby_used == 0),
        "the standby never stood in while it was gone"
    );
    drop(stack);
}
