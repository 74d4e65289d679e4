//! The live bridge as a process of the stack (`critical = false`): killed or hung, it is
//! restarted, the leg never leaves ACTIVE and a client reconnects; it publishes nothing but its
//! status; a client that stops reading loses messages, counted, and nothing else does; a token
//! keeps out a client without it. Channels and schemas are checked by an independent client in
//! CI (`tools/check_bridge.py`).

use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::time::Duration;

use osl_msgs::{ServiceKind, ServiceStatus, SystemState};
use osl_system_tests::{
    config_with, one_stack_at_a_time, stop, stop_and_summary, supervisor, tempdir, unique_prefix,
    wait_for,
};

/// The commented `osl-bridge` entry of `rt-config/sim.toml`.
const ENTRY: &str = "# [[process]]\n# name = \"osl-bridge\"\n# command = \"osl-bridge\"\n\
                     # role = \"other\"\n# start_order = 4\n# ready = \"status\"\n\
                     # restart = \"permanent\"\n# critical = false\n# rt = {}\n";

/// sim.toml with the bridge enabled on a free port, with `more` replacements; and the port.
fn bridge_config(dir: &Path, more: &[(&str, &str)]) -> (PathBuf, u16) {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let (entry, port_line) = (ENTRY.replace("# ", ""), format!("port = {port}"));
    let mut r: Vec<(&str, &str)> = vec![(ENTRY, &entry), ("port = 8765", &port_line)];
    r.extend_from_slice(more);
    (config_with(dir, &r), port)
}

type Client = tungstenite::WebSocket<TcpStream>;

/// A Foxglove client on `port` (`?token=` when given), its socket's receive buffer small so that
/// not reading shows at the bridge at once. The handshake's error when refused.
fn connect(port: u16, token: Option<&str>) -> Result<Client, tungstenite::Error> {
    use socket2::{Domain, Socket, Type};
    use tungstenite::client::IntoClientRequest;
    let sock = Socket::new(Domain::IPV4, Type::STREAM, None)?;
    sock.set_recv_buffer_size(4096)?;
    sock.connect(&SocketAddr::from(([127, 0, 0, 1], port)).into())?;
    let stream: TcpStream = sock.into();
    stream.set_read_timeout(Some(Duration::from_secs(5)))?;
    let url = match token {
        Some(t) => format!("ws://127.0.0.1:{port}/?token={t}"),
        None => format!("ws://127.0.0.1:{port}/"),
    };
    let mut req = url.into_client_request()?;
    req.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        tungstenite::http::HeaderValue::from_static("foxglove.sdk.v1"),
    );
    match tungstenite::client(req, stream) {
        Ok((ws, _)) => Ok(ws),
        Err(tungstenite::HandshakeError::Failure(e)) => Err(e),
        Err(tungstenite::HandshakeError::Interrupted(_)) => {
            Err(std::io::Error::other("handshake interrupted").into())
        }
    }
}

/// Connects once the bridge listens (it may be starting or restarting).
fn connect_when_up(port: u16, token: Option<&str>) -> Client {
    wait_for(Duration::from_secs(20), || connect(port, token).ok()).expect("the bridge accepts")
}

/// Waits for the advertisement and subscribes to every channel; returns the subscription id of
/// the frame topic.
fn subscribe_all(ws: &mut Client) -> u32 {
    let channels = loop {
        if let tungstenite::Message::Text(t) = ws.read().expect("a message") {
            let j: serde_json::Value = serde_json::from_str(&t).expect("json");
            if j["op"] == "advertise" {
                break j["channels"].as_array().expect("channels").clone();
            }
        }
    };
    let subs: Vec<serde_json::Value> = channels
        .iter()
        .enumerate()
        .map(|(i, c)| serde_json::json!({"id": i, "channelId": c["id"]}))
        .collect();
    let sub = serde_json::json!({"op": "subscribe", "subscriptions": subs});
    ws.send(tungstenite::Message::text(sub.to_string()))
        .expect("subscribe");
    channels
        .iter()
        .position(|c| c["topic"] == "osl/sensor/frame")
        .expect("a frame channel") as u32
}

/// Reads until a message-data frame of subscription `sub` arrives.
fn read_data(ws: &mut Client, sub: u32) {
    loop {
        if let tungstenite::Message::Binary(b) = ws.read().expect("a message")
            && b[0] == 1
            && u32::from_le_bytes(b[1..5].try_into().expect("4 bytes")) == sub
        {
            return;
        }
    }
}

fn bridge_pid(prefix: &str) -> Option<i32> {
    osl_ipc::list_alive(prefix)
        .ok()?
        .into_iter()
        .find(|n| n.name == "osl-bridge")
        .map(|n| n.pid)
}

/// A stack of [`bridge_config`] on its own prefix, writing its summary, once it applies policy
/// commands.
struct Stack {
    dir: tempfile::TempDir,
    port: u16,
    prefix: String,
    summary: PathBuf,
    sup: osl_system_tests::Proc,
    obs: osl_fault::Observer,
}

/// [`Stack`] `tag`, with `more` replacements in its config and `before` run on its directory
/// first.
fn start(tag: &str, more: &[(&str, &str)], before: impl FnOnce(&Path)) -> Stack {
    let dir = tempdir();
    before(dir.path());
    let (cfg, port) = bridge_config(dir.path(), more);
    let prefix = unique_prefix(tag);
    let summary = dir.path().join("run.json");
    let sup = supervisor(
        &cfg,
        &prefix,
        &["--summary-json", summary.to_str().expect("utf-8")],
    );
    let obs = osl_fault::Observer::attach_when_applied(&prefix, Duration::from_secs(50))
        .expect("the stack applies policy commands");
    Stack {
        dir,
        port,
        prefix,
        summary,
        sup,
        obs,
    }
}

#[test]
fn a_killed_or_hung_bridge_is_restarted_and_the_leg_stays_active() {
    let _g = one_stack_at_a_time();
    let Stack {
        dir: _dir,
        port,
        prefix,
        summary,
        sup,
        mut obs,
    } = start("bridge", &[], |_| {});
    let first = wait_for(Duration::from_secs(10), || bridge_pid(&prefix)).expect("bridge runs");
    obs.log.states.clear();
    let mut ws = connect_when_up(port, None);
    let frames = subscribe_all(&mut ws);
    read_data(&mut ws, frames);

    // Killed: restarted.
    // SAFETY: kill(2) on a pid of this test's own stack.
    unsafe { libc::kill(first, libc::SIGKILL) };
    let second = wait_for(Duration::from_secs(10), || {
        obs.poll();
        bridge_pid(&prefix).filter(|p| *p != first)
    })
    .expect("the killed bridge is restarted");
    // The client loses its connection and reconnects to the new bridge.
    let lost = (0..10_000).find_map(|_| ws.read().err());
    assert!(lost.is_some(), "the old connection ends");
    let mut ws = connect_when_up(port, None);
    let frames = subscribe_all(&mut ws);
    read_data(&mut ws, frames);
    drop(ws);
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

    let j = stop_and_summary(sup, &summary);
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
    let (cfg, _) = bridge_config(dir.path(), &[]);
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
    stop(sup);
}

/// Bridge statuses on the bus since the last call (the latest last).
fn bridge_statuses(sub: &osl_ipc::Subscriber<osl_msgs::ServiceStatus>) -> Vec<ServiceStatus> {
    let mut v = Vec::new();
    while let Ok(Some(s)) = sub.try_recv() {
        if s.kind == ServiceKind::Bridge as u8 {
            v.push(s);
        }
    }
    v
}

#[test]
fn a_client_that_stops_reading_loses_messages_and_nothing_else_does() {
    let _g = one_stack_at_a_time();
    let Stack {
        dir: _dir,
        port,
        prefix,
        summary,
        sup,
        mut obs,
    } = start("bridge-slow", &[], |_| {});
    let bus = osl_ipc::Bus::open(&prefix, "bridge-slow-test").expect("bus");
    let status = bus
        .subscriber::<ServiceStatus>(&osl_ipc::topic::STATUS)
        .expect("status subscriber");
    let mut ws = connect_when_up(port, None);
    let frames = subscribe_all(&mut ws);
    read_data(&mut ws, frames);
    obs.log.states.clear();
    let before = bridge_statuses(&status)
        .last()
        .map_or(0, |s| s.deadline_misses);

    // 10 s without reading a byte.
    obs.run_for(Duration::from_secs(10));
    let during = bridge_statuses(&status);
    let last = during.last().expect("the bridge kept reporting");
    assert!(
        last.deadline_misses > before,
        "no drops counted: {before} -> {}",
        last.deadline_misses
    );
    // The bridge kept up with the bus while its client did not: its last frame is recent.
    let newest = obs.log.traces.last().expect("traces").seq;
    assert!(
        newest.saturating_sub(last.last_seq) < 50,
        "bridge at seq {}, hwio at {newest}",
        last.last_seq
    );
    assert!(
        obs.log
            .states
            .iter()
            .all(|s| s.state == SystemState::Active as u8),
        "the leg left ACTIVE"
    );

    // Reading again, the client is told what it lost.
    let told = (0..20_000).find_map(|_| match ws.read().expect("a message") {
        tungstenite::Message::Text(t) if t.contains("osl-bridge/dropped") => Some(t.to_string()),
        _ => None,
    });
    let told = told.expect("a status naming the drops");
    assert!(told.contains("messages dropped"), "{told}");
    drop(ws);
    drop(status);
    drop(bus);
    drop(obs);

    let j = stop_and_summary(sup, &summary);
    // The recording lost nothing and the leg was answered as without a bridge.
    assert_eq!(j["frames_lost"], 0, "{j}");
    assert_eq!(j["traces_lost"], 0, "{j}");
    assert_eq!(j["ok"], true, "{j}");
    let cycles = j["cycles"].as_u64().expect("cycles");
    // A stalled transport would stall every cycle; the host stealing the vCPU costs a few.
    let misses = j["deadline_misses"].as_u64().expect("misses");
    assert!(
        misses * 100 <= cycles.max(300),
        "{misses} misses in {cycles} cycles"
    );
    // The bridge's own account: the client's drops, and a queue that never grew past its bound.
    eprintln!(
        "bridge: {}; {misses} misses in {cycles} cycles",
        j["bridge"]
    );
    let clients = j["bridge"]["clients"].as_array().expect("bridge clients");
    let c = &clients[0];
    assert!(c["dropped"].as_u64().expect("dropped") > 0, "{c}");
    assert!(c["peak_queued"].as_u64().expect("peak") <= 1024, "{c}");
    assert!(
        c["peak_queued_bytes"].as_u64().expect("peak bytes") <= 16 << 20,
        "{c}"
    );
}

#[test]
fn a_token_keeps_out_a_client_without_it() {
    let _g = one_stack_at_a_time();
    let token = "0f3a9c1d7e5b2a4f6c8d";
    let st = start(
        "bridge-token",
        &[(
            "backlog = 1024",
            "backlog = 1024\ntoken_file = \"bridge.token\"",
        )],
        |dir| std::fs::write(dir.join("bridge.token"), format!("{token}\n")).expect("token file"),
    );
    let port = st.port;
    // The right token: served.
    let mut ws = connect_when_up(port, Some(token));
    let frames = subscribe_all(&mut ws);
    read_data(&mut ws, frames);
    // None, or a wrong one: HTTP 401.
    for t in [None, Some("0f3a9c1d7e5b2a4f6c8e")] {
        match connect(port, t) {
            Err(tungstenite::Error::Http(r)) => assert_eq!(r.status(), 401, "{t:?}"),
            Err(e) => panic!("{t:?}: {e}"),
            Ok(_) => panic!("{t:?}: admitted"),
        }
    }
    drop(ws);
    let j = stop_and_summary(st.sup, &st.summary);
    assert_eq!(j["bridge"]["refused"], 2, "{j}");
    assert_eq!(j["ok"], true, "{j}");
}

/// Negative control of the kill test: the same entry without `critical = false` is a process
/// the leg depends on, and its death sends the leg to the safe law.
#[test]
fn the_same_kill_of_a_critical_process_latches_safe() {
    let _g = one_stack_at_a_time();
    let Stack {
        dir,
        prefix,
        sup,
        mut obs,
        ..
    } = start("bridge-crit", &[("critical = false\n", "")], |_| {});
    let text = std::fs::read_to_string(dir.path().join("test.toml")).expect("config");
    assert!(!text.contains("critical = false"), "the entry is critical");
    let pid = wait_for(Duration::from_secs(10), || bridge_pid(&prefix)).expect("bridge runs");
    obs.log.states.clear();
    // SAFETY: kill(2) on a pid of this test's own stack.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let safe = wait_for(Duration::from_secs(10), || {
        obs.poll();
        obs.log
            .states
            .iter()
            .any(|s| s.state == SystemState::Safe as u8)
            .then_some(())
    });
    assert!(
        safe.is_some(),
        "killing a critical process left the leg ACTIVE"
    );
    drop(obs);
    stop(sup);
}
