//! osl-top drawn from a known state on ratatui's TestBackend, compared with a checked-in snapshot
//! (`UPDATE_SNAPSHOTS=1 cargo test -p osl-top` rewrites it after an intended change).

use osl_msgs::{
    ActuatorCommand, CommandSource, Estimate, JointCommand, Mode, Phase, RunState, SensorFrame,
    ServiceKind, ServiceStatus, SupervisorState, SystemState, valid,
};
use osl_top::app::App;
use ratatui::Terminal;
use ratatui::backend::TestBackend;

const MS: u64 = 1_000_000;

fn status(kind: ServiceKind, pid: u32, t_ms: u64, cycles: u64, misses: u64) -> ServiceStatus {
    ServiceStatus {
        t_mono_ns: t_ms * MS,
        heartbeat: cycles,
        cycles,
        deadline_misses: misses,
        last_seq: cycles,
        pid,
        cycle_p50_us: 42.5,
        cycle_p99_us: 97.25,
        cycle_max_us: 120.0,
        kind: kind as u8,
        state: RunState::Ready as u8,
        hw_fault: 0,
        warm: 0,
        _reserved: [0; 4],
    }
}

/// hwio (pid 102, with its one deadline miss) and infer (pid 103) report their status at `t_ms`
/// after `cycles` = (hwio's, infer's) cycles, as they do at 2.0 s and again at 2.5 s.
fn control_services_report(app: &mut App, t_ms: u64, cycles: (u64, u64), clock: &str) {
    app.on_status(
        &status(ServiceKind::Hwio, 102, t_ms, cycles.0, 1),
        t_ms * MS,
        clock,
    );
    app.on_status(
        &status(ServiceKind::Infer, 103, t_ms, cycles.1, 0),
        t_ms * MS,
        clock,
    );
}

/// Two seconds of a stack: hwio and infer at 100 Hz, a logger that dies, one deadline miss
/// answered by a safe entry, and a sinusoidal knee.
fn known_state() -> App {
    let mut app = App::new("demo");
    let sup = |seq, state: SystemState, safe| SupervisorState {
        seq,
        t_mono_ns: seq * 100 * MS,
        restarts: 0,
        safe_entries: safe,
        state: state as u8,
        policy: CommandSource::Impedance as u8,
        reason: 0,
        ..Default::default()
    };
    app.on_supervisor(&sup(1, SystemState::Standby, 0), "10:00:00.000");
    app.on_node("osl-supervisor", 100, 0, "10:00:00.000");
    app.on_status(
        &status(ServiceKind::Logger, 101, 0, 0, 0),
        0,
        "10:00:00.010",
    );
    app.on_status(&status(ServiceKind::Hwio, 102, 0, 0, 0), 0, "10:00:00.020");
    app.on_status(&status(ServiceKind::Infer, 103, 0, 0, 0), 0, "10:00:00.030");
    app.on_supervisor(&sup(2, SystemState::Active, 0), "10:00:00.100");
    for i in 0..200u64 {
        let t = i as f32 * 0.01;
        let knee = 0.5 + 0.5 * (t * std::f32::consts::TAU).sin();
        let mut f = SensorFrame {
            seq: i,
            t_mono_ns: 1_000 * MS + i * 10 * MS,
            axial_load_n: 400.0,
            valid: valid::ALL_DEVICES | valid::SIM_TRUTH,
            ..Default::default()
        };
        f.channels[osl_msgs::ch::KNEE_POS] = knee;
        f.channels[osl_msgs::ch::ANKLE_POS] = -0.1 * knee;
        f.truth.mode = Mode::LevelWalk as u8;
        let c = ActuatorCommand {
            seq: i,
            knee: JointCommand::impedance(0.4, 0.0, 100.0, 2.0, 0.0),
            ankle: JointCommand::torque(-5.0),
            source: CommandSource::Impedance as u8,
            phase: Phase::Stance as u8,
            ..Default::default()
        };
        let e = Estimate {
            seq: i,
            mode: Mode::LevelWalk as u8,
            tau_cmd_nm: [100.0 * (0.4 - knee), -5.0],
            ..Default::default()
        };
        app.on_command(&c);
        app.on_estimate(&e);
        app.on_frame(&f);
    }
    control_services_report(&mut app, 2_000, (200, 199), "10:00:02.000");
    app.on_supervisor(&sup(3, SystemState::Active, 1), "10:00:02.010");
    app.on_node("osl-supervisor", 100, 2_500 * MS, "10:00:02.500");
    control_services_report(&mut app, 2_500, (250, 249), "10:00:02.500");
    app.on_usage(102, 1.5, 10_240);
    app.on_usage(103, 0.5, 8_192);
    // The logger has not been seen since t = 0.
    app.tick(2_600 * MS, "10:00:02.600");
    app
}

fn render(app: &App, w: u16, h: u16) -> String {
    let mut t = Terminal::new(TestBackend::new(w, h)).expect("terminal");
    t.draw(|f| osl_top::ui::draw(f, app)).expect("draw");
    let buf = t.backend().buffer();
    let mut out = String::new();
    for y in 0..h {
        let mut line = String::new();
        for x in 0..w {
            line.push_str(buf[(x, y)].symbol());
        }
        out.push_str(line.trim_end());
        out.push('\n');
    }
    out
}

#[test]
fn known_state_matches_the_snapshot() {
    let app = known_state();
    let screen = render(&app, 120, 42);
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/snapshots/known_state.txt");
    if std::env::var_os("UPDATE_SNAPSHOTS").is_some() {
        std::fs::write(&path, &screen).expect("write snapshot");
    }
    let want =
        std::fs::read_to_string(&path).expect("snapshot file (UPDATE_SNAPSHOTS=1 creates it)");
    if screen != want {
        let new = path.with_extension("txt.new");
        std::fs::write(&new, &screen).expect("write new screen");
        panic!(
            "screen differs from {} (new screen in {}):\n{screen}",
            path.display(),
            new.display()
        );
    }
    // The claims the snapshot is there for, spelled out.
    for s in [
        "[ACTIVE]",
        "frames 200",
        "seq 199",
        "safe entries 1",
        "osl-hwio",
        "100.0",
        "GONE",
        "safe entry #1",
        "hwio: 1 deadline miss(es)",
        "osl-logger (pid 101) is gone",
        "mode   LW",
        "knee",
        "commanded",
    ] {
        assert!(screen.contains(s), "{s:?} not on screen:\n{screen}");
    }
}

#[test]
fn help_and_pause_are_shown() {
    let mut app = known_state();
    app.help = true;
    app.paused = true;
    let screen = render(&app, 120, 42);
    assert!(screen.contains("only subscribes"), "{screen}");
    assert!(screen.contains("PAUSED"), "{screen}");
}

#[test]
fn a_process_that_comes_back_is_shown_again() {
    let mut app = known_state();
    app.on_status(
        &status(ServiceKind::Logger, 111, 3_000, 10, 0),
        3_000 * MS,
        "10:00:03.000",
    );
    let r = &app.procs["osl-logger"];
    assert!(!r.gone);
    assert_eq!((r.pid, r.restarts), (111, 1));
    let screen = render(&app, 120, 42);
    assert!(
        screen.contains("osl-logger restarted: pid 101 -> 111"),
        "{screen}"
    );
    assert!(!screen.contains("GONE"), "{screen}");
}

#[test]
fn a_hot_standby_gets_its_own_row_and_does_not_take_the_live_ones() {
    let mut app = known_state();
    // Its status may come before the node list names it: it must not replace pid 103's row.
    app.on_status(
        &status(ServiceKind::Infer, 120, 2_600, 30, 0),
        2_600 * MS,
        "10:00:02.600",
    );
    assert_eq!(app.procs["osl-infer"].pid, 103);
    assert_eq!(app.procs["osl-infer"].restarts, 0);
    app.on_node("osl-infer-b", 120, 2_700 * MS, "10:00:02.700");
    app.on_status(
        &status(ServiceKind::Infer, 120, 2_700, 40, 0),
        2_700 * MS,
        "10:00:02.700",
    );
    assert_eq!(app.procs["osl-infer-b"].pid, 120);
    assert!(app.procs["osl-infer-b"].status.is_some());
    assert_eq!(
        (app.procs["osl-infer"].pid, app.procs["osl-infer"].restarts),
        (103, 0)
    );
}

#[test]
fn the_simulators_gait_judge_is_shown_in_the_leg_panel() {
    let mut app = known_state();
    let screen = render(&app, 120, 42);
    assert!(
        !screen.contains("judge"),
        "no card yet, no judge lines:\n{screen}"
    );
    let mut card = osl_msgs::JudgeCard {
        sim_time_s: 123.4,
        ..Default::default()
    };
    card.modes[0] = osl_msgs::ModeJudge {
        strides: 60,
        steady: 48,
        steady_walks_well: 46,
        passes: 1,
        ..Default::default()
    };
    // Stair ascent (index 3): two trips and a buckle fail it.
    card.modes[3] = osl_msgs::ModeJudge {
        strides: 20,
        steady: 10,
        steady_walks_well: 3,
        buckles: 1,
        trips: 2,
        top_failure: 4,
        ..Default::default()
    };
    app.on_judge(&card);
    let screen = render(&app, 120, 42);
    for s in [
        "judge   123s well/steady falls",
        "LW     46/48        0 pass",
        "SA      3/10        3 FAIL",
    ] {
        assert!(screen.contains(s), "{s:?} not on screen:\n{screen}");
    }
    // Modes without a scored stride are left out.
    assert!(!screen.contains(" RA "), "{screen}");
}
