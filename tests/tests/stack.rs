//! The real processes on a private stack: frames and commands flow with consecutive seq numbers,
//! a timed run produces the summary, and a stack killed in any process restarts cleanly.

use std::time::Duration;

use osl_ipc::{Bus, topic};
use osl_msgs::{ActuatorCommand, SensorFrame, SupervisorState, SystemState};
use osl_system_tests::{
    Proc, bin, pid_alive, stack_pids, supervisor, tempdir, timed_run, unique_prefix, wait_for,
};

/// The shipped simulation config.
fn sim_config() -> std::path::PathBuf {
    osl_system_tests::repo_root().join("rt-config/sim.toml")
}

/// Waits until the supervisor of `prefix` publishes ACTIVE.
fn wait_active(states: &osl_ipc::Subscriber<SupervisorState>) -> bool {
    wait_for(Duration::from_secs(20), || {
        states.update_connections();
        match states.latest() {
            Ok((Some(s), _)) if s.state == SystemState::Active as u8 => Some(()),
            _ => None,
        }
    })
    .is_some()
}

#[test]
fn frames_and_commands_flow_with_consecutive_seq() {
    let cfg = sim_config();
    let prefix = unique_prefix("flow");
    let sup = supervisor(&cfg, &prefix, &[]);

    // Observe the bus from the test process like a monitor would.
    let bus = Bus::open(&prefix, "test-observer").expect("bus");
    let frames = bus
        .subscriber::<SensorFrame>(&topic::SENSOR_FRAME)
        .expect("frames");
    let commands = bus
        .subscriber::<ActuatorCommand>(&topic::COMMAND)
        .expect("commands");
    let states = bus
        .subscriber::<SupervisorState>(&topic::SUPERVISOR_STATE)
        .expect("states");
    assert!(wait_active(&states), "stack never became ACTIVE");
    frames.update_connections();
    commands.update_connections();
    let _ = frames.latest();
    let _ = commands.latest();

    let mut fseq = Vec::new();
    let mut cseq = Vec::new();
    let deadline = osl_rt::now_ns() + 10_000_000_000;
    while fseq.len() < 200 && osl_rt::now_ns() < deadline {
        let _ = frames.wait_until(osl_rt::now_ns() + 50_000_000);
        while let Ok(Some(f)) = frames.try_recv() {
            fseq.push(f.seq);
        }
        while let Ok(Some(c)) = commands.try_recv() {
            cseq.push(c.seq);
        }
    }
    std::thread::sleep(Duration::from_millis(30));
    while let Ok(Some(c)) = commands.try_recv() {
        cseq.push(c.seq);
    }
    sup.signal(libc::SIGTERM);
    let out = sup
        .wait_timeout(Duration::from_secs(20))
        .expect("supervisor exits after SIGTERM");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "supervisor failed: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );

    assert!(fseq.len() >= 200, "got only {} frames", fseq.len());
    for w in fseq.windows(2) {
        assert_eq!(
            w[1],
            w[0] + 1,
            "frame seq gap in {:?}",
            &fseq[..20.min(fseq.len())]
        );
    }
    // Every frame we saw was answered by a command with the same seq, in order.
    let first = fseq[0];
    let answered: Vec<u64> = cseq
        .iter()
        .copied()
        .filter(|s| *s >= first && *s <= fseq[fseq.len() - 1])
        .collect();
    // In order, one command per frame, and only for frames that were published.
    assert!(
        answered.windows(2).all(|w| w[0] < w[1]) && answered.iter().all(|s| fseq.contains(s)),
        "commands answer published frames, once each, in order: {answered:?}"
    );
    // A frame infer did not answer is a deadline miss: timing, which this VM's host steals now
    // and then (4-8 ms); hwio answers it with the safe law. Up to 1 % is tolerated here, as in
    // the bridge test; the rate itself is measured in the benchmarks.
    let missed = fseq.len() - answered.len();
    assert!(
        missed * 100 <= fseq.len(),
        "{missed} of {} frames unanswered: {answered:?}",
        fseq.len()
    );
    let me = std::process::id() as i32;
    let left: Vec<i32> = stack_pids(&prefix)
        .into_iter()
        .filter(|p| *p != me)
        .collect();
    assert!(
        left.is_empty(),
        "no process of the stack left alive: {left:?}"
    );
}

#[test]
fn timed_run_writes_the_summary() {
    let dir = tempdir();
    let cfg = sim_config();
    let prefix = unique_prefix("timed");
    let (human, j) = timed_run(&cfg, &prefix, "3s", dir.path(), &[]);
    assert_eq!(j["schema"], "osl-run-summary/2");
    assert_eq!(j["policy"], "tcn", "the shipped default policy");
    assert_eq!(j["cycles"], 300);
    assert_eq!(j["duration_s"], 3.0);
    assert_eq!(j["falls"], 0);
    // The simulated user's scorecard of the walked strides, per walking mode.
    for m in ["LW", "RA", "RD", "SA", "SD"] {
        assert!(
            j["scorecard"][m]["strides"].is_u64(),
            "scorecard.{m}: {}",
            j["scorecard"]
        );
    }
    assert!(j["trips"].is_u64() && j["missed_steps"].is_u64(), "{j}");
    assert!(human.contains("gait scorecard"), "{human}");
    for k in ["latency_us", "tick_lateness_us", "infer_tick_us"] {
        for q in ["p50", "p99", "max"] {
            assert!(
                j[k][q].as_f64().is_some_and(|v| v > 0.0),
                "{k}.{q} = {}",
                j[k][q]
            );
        }
    }
    let stance = j["phases"]["stance"].as_u64().expect("stance ticks");
    let swing = j["phases"]["swing"].as_u64().expect("swing ticks");
    assert!(
        stance + swing >= 300,
        "every active tick has a phase: {stance} + {swing}"
    );
    let pids: std::collections::BTreeSet<u64> = j["processes"]
        .as_array()
        .expect("processes")
        .iter()
        .map(|p| p["pid"].as_u64().expect("pid"))
        .collect();
    assert_eq!(
        pids.len(),
        5,
        "supervisor, logger, hwio and the two infers are separate processes"
    );
    assert!(!pids.contains(&u64::from(std::process::id())));
    let names: Vec<&str> = j["processes"]
        .as_array()
        .expect("processes")
        .iter()
        .map(|p| p["name"].as_str().expect("name"))
        .collect();
    assert_eq!(
        names,
        [
            "osl-supervisor",
            "osl-logger",
            "osl-hwio",
            "osl-infer",
            "osl-infer-b"
        ]
    );
    assert!(human.contains("result: OK"), "{human}");
    // Every process's CPU share is in the summary. The shipped config has hwio and both infers
    // poll for their input in a bounded window (docs/architecture.md §2), and they find it there.
    for p in j["processes"].as_array().expect("processes") {
        let share = p["cpu_share"].as_f64();
        assert!(share.is_some_and(|v| v > 0.0 && v < 2.0), "{p}");
        if p["name"] != "osl-supervisor" && p["name"] != "osl-logger" {
            let w = &p["wait"];
            assert_eq!(w["mode"], "poll", "{p}");
            assert!(w["waits"].as_u64().is_some_and(|n| n >= 250), "{p}");
            assert!(w["by_poll"].as_u64().is_some_and(|n| n > 0), "{p}");
            // Bounded: the window is at most 650 µs of a 10 ms period, plus what preempted it.
            assert!(
                w["spin_share"].as_f64().is_some_and(|v| v > 0.0 && v < 0.2),
                "{p}"
            );
        }
    }
    assert!(human.contains("waits by poll"), "{human}");
    assert!(
        human.contains("cpu ") && !human.contains("cpu -"),
        "{human}"
    );

    // After a normal stop, the next run on the same prefix starts cleanly.
    let (_, again) = timed_run(&cfg, &prefix, "1s", dir.path(), &[]);
    assert_eq!(again["cycles"], 100);
}

/// Event waits (`wait = { mode = "event" }`, the default of `[[process]].wait`) on the real
/// processes at normal priority: hwio and both infers sleep on their input's event, never poll,
/// and the run is as the shipped polling one.
#[test]
fn an_event_waiting_stack_runs_as_the_polling_one() {
    let dir = tempdir();
    let root = osl_system_tests::repo_root();
    let text = osl_system_tests::SIM_TOML
        .replace("\"../models/", &format!("\"{}/models/", root.display()));
    // Each control process's `rt` and `wait` lines, which follow its role.
    let mut out = String::new();
    let mut in_control = false;
    for line in text.lines() {
        if line.starts_with("role = ") {
            in_control = line != "role = \"other\"";
        }
        if in_control && line.starts_with("rt = ") {
            out += "rt = {}";
        } else if in_control && line.starts_with("wait = ") {
            out += "wait = { mode = \"event\" }";
        } else {
            out += line;
        }
        out.push('\n');
    }
    assert_eq!(
        out.matches("wait = { mode = \"event\" }").count(),
        3,
        "hwio and two infers"
    );
    let cfg = dir.path().join("event.toml");
    std::fs::write(&cfg, out).expect("write config");
    let (human, j) = timed_run(&cfg, &unique_prefix("event"), "3s", dir.path(), &[]);
    assert_eq!(j["cycles"], 300);
    assert_eq!(j["falls"], 0);
    assert_eq!(j["ok"], true, "{j}");
    for p in j["processes"].as_array().expect("processes") {
        let name = p["name"].as_str().expect("name");
        if !name.starts_with("osl-hwio") && !name.starts_with("osl-infer") {
            continue;
        }
        assert_eq!(p["wait"]["mode"], "event", "{p}");
        assert_eq!(p["wait"]["waits"], 0, "{p}");
    }
    assert!(!human.contains("waits by poll"), "{human}");
}

/// With restart policy `never`: SIGKILL one process of a running stack, then check that the stack
/// went down completely and that a fresh start on the same prefix runs normally. (The shipped
/// policy `permanent` restarts it instead, and a killed supervisor leaves hwio running: both in
/// `fault_process.rs`.)
fn kill_then_restart(victim: &str) {
    let dir = tempdir();
    let cfg = osl_system_tests::config_with(
        dir.path(),
        &[("restart = \"permanent\"", "restart = \"never\"")],
    );
    let prefix = unique_prefix(&victim[4..8]);
    let sup = supervisor(&cfg, &prefix, &[]);
    let bus = Bus::open(&prefix, "test-observer").expect("bus");
    let states = bus
        .subscriber::<SupervisorState>(&topic::SUPERVISOR_STATE)
        .expect("states");
    assert!(wait_active(&states), "stack never became ACTIVE");
    let nodes = osl_ipc::list_alive(&prefix).expect("nodes");
    let pid = nodes
        .iter()
        .find(|n| n.name == victim)
        .expect("victim node")
        .pid;
    let all: Vec<i32> = nodes
        .iter()
        .map(|n| n.pid)
        .filter(|p| *p != std::process::id() as i32)
        .collect();
    drop(states);
    drop(bus);
    // SAFETY: a pid of our stack, alive a moment ago.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let out = sup
        .wait_timeout(Duration::from_secs(20))
        .expect("supervisor ends");
    assert!(!out.status.success(), "a crashed process fails the run");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains(victim) && text.contains("signal 9"), "{text}");
    let gone = wait_for(Duration::from_secs(10), || {
        all.iter().all(|p| !pid_alive(*p as u32)).then_some(())
    });
    assert!(
        gone.is_some(),
        "every process of the stack has exited after {victim} was killed"
    );

    // A fresh start on the same prefix must run normally.
    let (_, j) = timed_run(&cfg, &prefix, "1s", dir.path(), &[]);
    assert_eq!(j["cycles"], 100);
}

#[test]
fn restart_after_sigkill_of_hwio() {
    kill_then_restart("osl-hwio");
}

#[test]
fn restart_after_sigkill_of_infer() {
    kill_then_restart("osl-infer");
}

#[test]
fn ctrl_c_stops_the_stack_cleanly() {
    let prefix = unique_prefix("ctrlc");
    let cfg = sim_config();
    let sup = Proc::start_as_job(
        &bin("osl-supervisor"),
        &[
            "--config",
            cfg.to_str().expect("utf-8"),
            "--prefix",
            &prefix,
        ],
    );
    let bus = Bus::open(&prefix, "test-observer").expect("bus");
    let states = bus
        .subscriber::<SupervisorState>(&topic::SUPERVISOR_STATE)
        .expect("states");
    assert!(wait_active(&states), "stack never became ACTIVE");
    let me = std::process::id() as i32;
    let pids: Vec<i32> = stack_pids(&prefix)
        .into_iter()
        .filter(|p| *p != me)
        .collect();
    assert_eq!(
        pids.len(),
        5,
        "supervisor, logger, hwio and both infers are up: {pids:?}"
    );
    std::thread::sleep(Duration::from_millis(300));
    sup.ctrl_c();
    let out = sup
        .wait_timeout(Duration::from_secs(20))
        .expect("stops on Ctrl-C");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("result: OK"), "{text}");
    assert!(
        text.contains("osl-hwio") && text.contains("exit code 0"),
        "{text}"
    );
    let gone = wait_for(Duration::from_secs(10), || {
        pids.iter().all(|p| !pid_alive(*p as u32)).then_some(())
    });
    assert!(gone.is_some(), "every process exited");
}
