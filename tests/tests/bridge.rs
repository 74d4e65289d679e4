//! The live bridge as a process of the stack (`critical = false`): killed or hung, it is
//! restarted and the leg never leaves ACTIVE; it publishes nothing but its status. What a client
//! sees of it is checked by an independent client in CI (`tools/check_bridge.py`).

use std::path::{Path, PathBuf};
use std::time::Duration;

use osl_msgs::SystemState;
use osl_system_tests::{
    config_with, one_stack_at_a_time, supervisor, tempdir, unique_prefix, wait_for,
};

/// The commented `osl-bridge` entry of `rt-config/sim.toml`.
const ENTRY: &str = "# [[process]]\n# name = \"osl-bridge\"\n# command = \"osl-bridge\"\n\
                     # role = \"other\"\n# start_order = 4\n# ready = \"status\"\n\
                     # restart = \"permanent\"\n# critical = false\n# rt = {}\n";

/// sim.toml with the bridge enabled on a free port.
fn bridge_config(dir: &Path) -> PathBuf {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    config_with(
        dir,
        &[
            (ENTRY, &ENTRY.replace("# ", "")),
            ("port = 8765", &format!("port = {port}")),
        ],
    )
}

fn bridge_pid(prefix: &str) -> Option<i32> {
    osl_ipc::list_alive(prefix)
        .ok()?
        .into_iter()
        .find(|n| n.name == "osl-bridge")
        .map(|n| n.pid)
}

#[test]
fn a_killed_or_hung_bridge_is_restarted_and_the_leg_stays_active() {
    let _g = one_stack_at_a_time();
    let dir = tempdir();
    let cfg = bridge_config(dir.path());
    let prefix = unique_prefix("bridge");
    let summary = dir.path().join("run.json");
    let sup = supervisor(
        &cfg,
        &prefix,
        &["--summary-json", summary.to_str().expect("utf-8")],
    );
    let mut obs = osl_fault::Observer::attach_when_applied(&prefix, Duration::from_secs(50))
        .expect("the stack applies policy commands");
    let first = wait_for(Duration::from_secs(10), || bridge_pid(&prefix)).expect("bridge runs");
    obs.log.states.clear();

    // Killed: restarted.
    // SAFETY: kill(2) on a pid of this test's own stack.
    unsafe { libc::kill(first, libc::SIGKILL) };
    let second = wait_for(Duration::from_secs(10), || {
        obs.poll();
        bridge_pid(&prefix).filter(|p| *p != first)
    })
    .expect("the killed bridge is restarted");
    // Hung: the supervisor sees no progress, kills it and starts another.
    // SAFETY: as above.
    unsafe { libc::kill(second, libc::SIGSTOP) };
    let third = wait_for(Duration::from_secs(15), || {
        obs.poll();
        bridge_pid(&prefix).filter(|p| *p != second)
    })
    .expect("the hung bridge is replaced");
    obs.run_for(Duration::from_secs(1));
    assert_ne!(third, first);
    let states = &obs.log.states;
    assert!(states.len() > 20, "{} supervisor states seen", states.len());
    assert!(
        states.iter().all(|s| s.state == SystemState::Active as u8),
        "the leg left ACTIVE: {:?}",
        states
            .iter()
            .map(|s| s.state)
            .collect::<std::collections::BTreeSet<_>>()
    );
    // The policy kept driving the leg through both failures.
    assert!(
        obs.log.traces.iter().filter(|t| t.armed == 1).count() > 100,
        "armed cycles"
    );

    sup.signal(libc::SIGTERM);
    let out = sup
        .wait_timeout(Duration::from_secs(30))
        .expect("the stack stops");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).expect("summary")).expect("json");
    let bridge = j["processes"]
        .as_array()
        .expect("processes")
        .iter()
        .find(|p| p["name"] == "osl-bridge")
        .expect("the bridge in the summary");
    assert_eq!(bridge["restarts"], 2, "{bridge}");
    assert_eq!(j["ok"], true, "{j}");
}

#[test]
fn the_bridge_publishes_nothing_but_its_status() {
    let _g = one_stack_at_a_time();
    let dir = tempdir();
    let cfg = bridge_config(dir.path());
    let prefix = unique_prefix("bridge-ro");
    let sup = supervisor(&cfg, &prefix, &[]);
    wait_for(Duration::from_secs(30), || bridge_pid(&prefix)).expect("bridge runs");
    let bus = osl_ipc::Bus::open(&prefix, "bridge-test").expect("bus");
    use osl_ipc::topic as t;
    use osl_msgs::*;
    // Every topic's publishers, by node: the bridge is on the status topic only.
    let on = |names: Vec<osl_ipc::NodeInfo>| names.iter().any(|n| n.name == "osl-bridge");
    let b = &bus;
    // Its status publisher is the last port it opens: from then on it is fully up.
    wait_for(Duration::from_secs(20), || {
        on(b.publisher_nodes::<ServiceStatus>(&t::STATUS).ok()?).then_some(())
    })
    .expect("the bridge reports its status");
    let others = [
        (
            "frames",
            on(b.publisher_nodes::<SensorFrame>(&t::SENSOR_FRAME)
                .expect("nodes")),
        ),
        (
            "command",
            on(b.publisher_nodes::<ActuatorCommand>(&t::COMMAND)
                .expect("nodes")),
        ),
        (
            "command b",
            on(b.publisher_nodes::<ActuatorCommand>(&t::COMMAND_B)
                .expect("nodes")),
        ),
        (
            "estimate",
            on(b.publisher_nodes::<Estimate>(&t::ESTIMATE).expect("nodes")),
        ),
        (
            "supervisor",
            on(b.publisher_nodes::<SupervisorState>(&t::SUPERVISOR_STATE)
                .expect("nodes")),
        ),
        (
            "trace",
            on(b.publisher_nodes::<CycleTrace>(&t::CYCLE_TRACE)
                .expect("nodes")),
        ),
        (
            "fault",
            on(b.publisher_nodes::<FaultCommand>(&t::FAULT).expect("nodes")),
        ),
        (
            "judge",
            on(b.publisher_nodes::<JudgeCard>(&t::JUDGE).expect("nodes")),
        ),
        (
            "mode",
            on(b.publisher_nodes::<OperatorMode>(&t::OPERATOR_MODE)
                .expect("nodes")),
        ),
    ];
    for (what, bridge) in others {
        assert!(!bridge, "the bridge publishes {what}");
    }
    // Negative control: the same question finds hwio among the frame publishers.
    let frames = b
        .publisher_nodes::<SensorFrame>(&t::SENSOR_FRAME)
        .expect("nodes");
    assert!(frames.iter().any(|n| n.name == "osl-hwio"), "{frames:?}");
    sup.signal(libc::SIGTERM);
    sup.wait_timeout(Duration::from_secs(30))
        .expect("the stack stops");
}
