//! The logger in a real stack: every frame, command and hwio cycle trace of a run is in one
//! complete MCAP file with consecutive seq, the summary counts them, files rotate by age, an
//! injected fault request is recorded with the cycles it corrupted, and a logger killed mid-run
//! leaves a file readable up to its last completed chunk (by the reader and the CSV converter).

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Duration;

use osl_record::reader::{Completeness, Log, read_log};
use osl_system_tests::{
    Proc, bin, config_with, mcap_files, stop, stop_and_summary, tempdir, timed_run, unique_prefix,
    wait_for,
};
use parquet::basic::Type as PhysicalType;
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::RowAccessor;

/// One stack of this file at a time: each checks that infer answered every frame, which a
/// machine overloaded by parallel stacks could prevent.
static SERIAL: Mutex<()> = Mutex::new(());

const LOGGER_ARGS: &str =
    r#"args = ["--rotate-mib", "512", "--rotate-after", "1h", "--chunk-interval", "1s"]"#;

/// osl-supervisor recording into `log_dir`.
fn supervisor(cfg: &Path, prefix: &str, log_dir: &Path, extra: &[&str]) -> Proc {
    let mut args = vec!["--log-dir", log_dir.to_str().expect("utf-8")];
    args.extend_from_slice(extra);
    osl_system_tests::supervisor(cfg, prefix, &args)
}

fn assert_consecutive(what: &str, seqs: &[u64]) {
    assert!(!seqs.is_empty(), "no {what}");
    for w in seqs.windows(2) {
        assert_eq!(w[1], w[0] + 1, "{what}: seq {} follows {}", w[1], w[0]);
    }
}

/// Frames from 0 on without a gap; commands in order (infer itself may skip a frame when it is
/// descheduled for a whole period, so the command count is checked against infer's own count).
fn assert_lossless(log: &Log) {
    let f: Vec<u64> = log.frames.iter().map(|m| m.msg.seq).collect();
    assert_eq!(
        f[0], 0,
        "the logger starts before hwio: the first frame is seq 0"
    );
    assert_consecutive("frames", &f);
    let c: Vec<u64> = log.commands.iter().map(|m| m.msg.seq).collect();
    assert!(c.windows(2).all(|w| w[1] > w[0]), "commands in seq order");
    assert!(!c.is_empty(), "no commands");
}

/// One trace per hwio cycle: the traces carry exactly the frames' seqs (hwio publishes one of
/// each per cycle), so none is missing or repeated.
fn assert_one_trace_per_cycle(log: &Log) {
    let f: Vec<u64> = log.frames.iter().map(|m| m.msg.seq).collect();
    let t: Vec<u64> = log.traces.iter().map(|m| m.msg.seq).collect();
    assert_consecutive("traces", &t);
    assert_eq!(t, f, "one cycle trace per sensor frame");
}

/// Every command infer published (its answered ticks, `phases` in the summary) is in the log.
fn assert_every_command_logged(log: &Log, summary: &serde_json::Value) {
    let answered = summary["phases"]["stance"].as_u64().expect("stance")
        + summary["phases"]["swing"].as_u64().expect("swing");
    assert_eq!(log.commands.len() as u64, answered, "{summary}");
}

/// Runs `osl-mcap-csv` with `args` to its end.
fn convert(args: &[&str]) -> std::process::Output {
    Proc::start(&bin("osl-mcap-csv"), args)
        .wait_timeout(Duration::from_secs(30))
        .expect("converter ends")
}

/// The premise of the hot standby: stepping the same models on the same frames, it computes
/// what the live infer computes once both have seen a receptive field of frames (when it reports
/// warm), so a promotion changes nothing on the leg. Measured on a 10 s run: the largest
/// difference of any set-point falls from 13 (the first 50 frames) to 3e-6 at 200 frames and is
/// exactly 0 from 250 frames on (the law's state fades rather than ends with the window).
/// "The same frames" is checked: a frame one of them skipped restarts the comparison.
#[test]
fn the_hot_standby_computes_the_live_commands_once_warm() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempdir();
    let logs = dir.path().join("logs");
    let cfg = osl_system_tests::repo_root().join("rt-config/sim.toml");
    let out = supervisor(&cfg, &unique_prefix("twin"), &logs, &["--duration", "10s"])
        .wait_timeout(Duration::from_secs(60))
        .expect("the timed run ends");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    let log = read_log(&mcap_files(&logs)[0], Completeness::Complete).expect("complete");
    let first_b = log.commands_b.first().expect("standby commands").msg.seq;
    let last_b = log.commands_b.last().expect("standby commands").msg.seq;
    let by_seq = |v: &[osl_record::reader::Logged<osl_msgs::ActuatorCommand>]| {
        v.iter()
            .map(|c| (c.msg.seq, c.msg))
            .collect::<std::collections::BTreeMap<u64, osl_msgs::ActuatorCommand>>()
    };
    let (live, standby) = (by_seq(&log.commands), by_seq(&log.commands_b));
    let set_points = |c: &osl_msgs::ActuatorCommand| {
        [c.knee, c.ankle].map(|j| [j.tau_ff_nm, j.pos_rad, j.vel_rad_s, j.kp, j.kd])
    };
    let (mut warm, mut identical, mut gaps) = (0, 0, 0);
    // An infer woken late answers only the newest frame, so a frame either one skipped gives
    // the two models different histories: the warm-up restarts there. 187: the shipped models'
    // receptive field, the standby's warm-up.
    let mut since = first_b;
    for seq in first_b..=last_b {
        let (Some(a), Some(b)) = (live.get(&seq), standby.get(&seq)) else {
            since = seq + 1;
            gaps += 1;
            continue;
        };
        if seq < since + 187 {
            continue;
        }
        assert_eq!(
            (a.knee.mode, a.ankle.mode, a.source, a.phase),
            (b.knee.mode, b.ankle.mode, b.source, b.phase),
            "seq {seq}"
        );
        let d = set_points(a)
            .iter()
            .flatten()
            .zip(set_points(b).iter().flatten())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(d < 1e-2, "seq {seq}: set-points differ by {d}");
        warm += 1;
        if seq >= since + 300 {
            assert_eq!((a.knee, a.ankle), (b.knee, b.ankle), "seq {seq}");
            identical += 1;
        }
    }
    eprintln!(
        "{warm} warm and {identical} identical commands compared; {gaps} frames one infer skipped"
    );
    assert!(
        warm > 300 && identical > 200,
        "{warm} / {identical} compared"
    );
}

#[test]
fn a_timed_run_is_recorded_completely_in_one_file() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempdir();
    let logs = dir.path().join("logs");
    let cfg = osl_system_tests::repo_root().join("rt-config/sim.toml");
    let prefix = unique_prefix("log");
    let log_dir = logs.to_str().expect("utf-8");
    let (stdout, j) = timed_run(&cfg, &prefix, "2s", dir.path(), &["--log-dir", log_dir]);

    let files = mcap_files(&logs);
    assert_eq!(files.len(), 1, "one file: {files:?}");
    assert_eq!(
        j["log_files"][0].as_str().map(PathBuf::from),
        Some(files[0].clone())
    );
    let log = read_log(&files[0], Completeness::Complete).expect("a complete MCAP file");
    assert_lossless(&log);
    assert_one_trace_per_cycle(&log);
    assert_every_command_logged(&log, &j);
    assert_eq!(j["frames_lost"], 0, "{j}");
    assert_eq!(j["traces_lost"], 0, "{j}");
    assert_eq!(j["frames_logged"].as_u64(), Some(log.frames.len() as u64));
    // hwio also runs while STANDBY, so there are a few more frames than active cycles.
    assert!(log.frames.len() as u64 >= j["cycles"].as_u64().expect("cycles"));
    assert!(stdout.contains("frames lost 0"), "{stdout}");
    // Every topic has its schema and was recorded.
    for t in [
        "osl/sensor/frame",
        "osl/ctrl/command",
        "osl/ctrl/command/b",
        "osl/ctrl/estimate",
        "osl/service/status",
        "osl/supervisor/state",
        "osl/hwio/trace",
        "osl/fault/inject",
        "osl/sim/judge",
        "osl/operator/mode",
    ] {
        let (name, enc, text) = log
            .schemas
            .get(t)
            .unwrap_or_else(|| panic!("no schema for {t}"));
        assert_eq!(enc, "jsonschema", "{t}");
        assert!(name.starts_with("osl."), "{t}: {name}");
        assert!(text.contains("\"properties\""), "{t}: {text}");
        // Nobody injects faults or chooses a mode in this run: those channels are declared but
        // empty.
        let want_messages = t != "osl/fault/inject" && t != "osl/operator/mode";
        assert_eq!(
            log.counts.get(t).copied().unwrap_or(0) > 0,
            want_messages,
            "messages on {t}: {:?}",
            log.counts
        );
    }
    assert!(log.faults.is_empty());
    assert!(log.operator_modes.is_empty());
    // Every message counted is also decoded (the judge's cards once were counted, not kept).
    assert_eq!(
        log.judge.len() as u64,
        log.counts["osl/sim/judge"],
        "judge cards"
    );
    // The traces are hwio's account of the run: it applied the policy's commands while ACTIVE.
    assert!(
        log.traces
            .iter()
            .any(|t| t.msg.verdict == osl_msgs::verdict::APPLIED && t.msg.armed == 1)
    );
    assert_eq!(
        log.estimates.len(),
        log.commands.len(),
        "one estimate per command"
    );
    assert!(
        log.supervisor
            .iter()
            .any(|s| s.msg.state == osl_msgs::SystemState::Active as u8),
        "the ACTIVE state is in the log"
    );
    // A recorded frame is what hwio published: the simulator's truth bit is there and the load
    // channel carries body weight at some point.
    assert!(
        log.frames
            .iter()
            .all(|f| f.msg.valid & osl_msgs::valid::SIM_TRUTH != 0)
    );
    assert!(log.frames.iter().any(|f| f.msg.axial_load_n > 300.0));
}

#[test]
fn files_rotate_by_age_without_losing_a_frame() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempdir();
    let logs = dir.path().join("logs");
    let cfg = config_with(
        dir.path(),
        &[(
            LOGGER_ARGS,
            r#"args = ["--rotate-after", "700ms", "--chunk-interval", "200ms"]"#,
        )],
    );
    let prefix = unique_prefix("rot");
    let log_dir = logs.to_str().expect("utf-8");
    let (_, j) = timed_run(&cfg, &prefix, "2s", dir.path(), &["--log-dir", log_dir]);
    let files = mcap_files(&logs);
    assert!(files.len() >= 3, "2 s at 700 ms per file: {files:?}");
    let mut all = Log::default();
    for (i, f) in files.iter().enumerate() {
        let l = read_log(f, Completeness::Complete).expect("every rotated file is complete");
        // The last file may hold only the stop's tail (the services' Stopping status, the
        // supervisor's last states) when the age ran out after hwio's last frame; a loaded host
        // makes that likely. Every earlier file spans frames.
        if i + 1 < files.len() {
            assert!(!l.frames.is_empty(), "{} has frames", f.display());
        }
        assert_eq!(
            l.schemas.len(),
            osl_record::record::Channel::ALL.len(),
            "each file carries its own schemas"
        );
        all.frames.extend(l.frames);
        all.commands.extend(l.commands);
        all.traces.extend(l.traces);
    }
    assert_lossless(&all);
    assert_one_trace_per_cycle(&all);
    assert_every_command_logged(&all, &j);
    assert_eq!(j["frames_lost"], 0, "{j}");
    assert_eq!(j["traces_lost"], 0, "{j}");
    assert_eq!(j["frames_logged"].as_u64(), Some(all.frames.len() as u64));
}

#[test]
fn an_injected_fault_is_recorded_with_the_cycles_it_corrupted() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempdir();
    let logs = dir.path().join("logs");
    let cfg = config_with(
        dir.path(),
        &[("[faults]\nenabled = false", "[faults]\nenabled = true")],
    );
    let prefix = unique_prefix("logf");
    let summary = dir.path().join("run.json");
    let sup = supervisor(
        &cfg,
        &prefix,
        &logs,
        &["--summary-json", summary.to_str().expect("utf-8")],
    );
    let mut obs = osl_fault::Observer::attach_when_applied(&prefix, Duration::from_secs(50))
        .expect("the stack applies policy commands");
    // The command-line injector, as a person would use it: its own process and request seq.
    // Twice, from two processes that both number their request 1: hwio must act on both.
    let marked = |l: &osl_fault::Log| l.traces.iter().filter(|t| t.frame_fault_mark == 1).count();
    let mut seen_marked = 0;
    for round in 1..=2 {
        let out = Proc::start(
            &bin("osl-fault"),
            &[
                "inject",
                "--prefix",
                &prefix,
                "--fault",
                "sensor_nan",
                "--duration-ms",
                "200",
            ],
        )
        .wait_timeout(Duration::from_secs(20))
        .expect("osl-fault ends");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            obs.until(Duration::from_secs(10), |l| marked(l) > seen_marked),
            "hwio acted on request {round}"
        );
        assert!(
            obs.wait_applied(50, Duration::from_secs(30)),
            "the stack re-arms after fault {round}"
        );
        obs.until(Duration::from_secs(1), |l| {
            seen_marked = marked(l);
            true
        });
    }
    drop(obs);
    let j = stop_and_summary(sup, &summary);
    assert_eq!(j["frames_lost"], 0, "{j}");
    assert_eq!(j["traces_lost"], 0, "{j}");

    let files = mcap_files(&logs);
    assert_eq!(files.len(), 1, "one file: {files:?}");
    let log = read_log(&files[0], Completeness::Complete).expect("a complete MCAP file");
    assert_lossless(&log);
    assert_one_trace_per_cycle(&log);
    // The requests exactly as osl-fault sent them.
    assert_eq!(log.faults.len(), 2, "{:?}", log.faults);
    for req in &log.faults {
        assert_eq!(req.msg.fault, osl_msgs::FaultKind::SensorNaN as u8);
        assert_eq!(req.msg.target, osl_msgs::ServiceKind::Hwio as u8);
        assert_eq!(req.msg.duration_ms, 200);
        assert_eq!(req.msg.seq, 1, "the first request of its injector");
        assert_eq!(req.publish_time, req.msg.t_mono_ns);
    }
    // The cycles it corrupted are in the recording: marked, refused as bad sensors, and all
    // within the requested window (hwio judges the window on the same CLOCK_MONOTONIC when a
    // cycle starts, so the frame's stamp, taken just after, may pass its end by one period).
    let windows: Vec<(u64, u64)> = log
        .faults
        .iter()
        .map(|r| {
            let end = r.msg.t_mono_ns + (u64::from(r.msg.duration_ms) + 10) * 1_000_000;
            (r.msg.t_mono_ns, end)
        })
        .collect();
    let hit: Vec<_> = log
        .traces
        .iter()
        .filter(|t| t.msg.frame_fault_mark == 1)
        .collect();
    assert!(!hit.is_empty(), "no corrupted cycle in the recording");
    for t in &hit {
        assert_eq!(t.msg.verdict, osl_msgs::verdict::BAD_SENSORS, "{t:?}");
        assert!(
            windows
                .iter()
                .any(|(a, b)| t.msg.frame_t_mono_ns >= *a && t.msg.frame_t_mono_ns < *b),
            "{t:?} outside the fault windows"
        );
    }
    for (a, b) in &windows {
        assert!(
            hit.iter()
                .any(|t| t.msg.frame_t_mono_ns >= *a && t.msg.frame_t_mono_ns < *b),
            "hwio did not act on the request at {a}"
        );
    }
    // The NaN frames themselves are in the recording as NaN (JSON has no NaN: they are written
    // as "NaN" strings; a `null` would have made the whole file unreadable above).
    let nan_frames = log
        .frames
        .iter()
        .filter(|f| f.msg.channels.iter().any(|c| c.is_nan()))
        .count();
    assert!(nan_frames > 0, "no NaN frame recorded");

    // The CSV converter exports both topics, one row per message.
    let csv = dir.path().join("csv");
    let out = convert(&[
        files[0].to_str().expect("utf-8"),
        "--out",
        csv.to_str().expect("utf-8"),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let faults = std::fs::read_to_string(csv.join("fault_command.csv")).expect("faults csv");
    let mut lines = faults.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let row: Vec<&str> = lines.next().expect("a row").split(',').collect();
    assert_eq!(lines.count(), 1, "two requests: {faults}");
    let cell = |name: &str| row[header.iter().position(|c| *c == name).expect(name)];
    assert_eq!(
        cell("fault"),
        (osl_msgs::FaultKind::SensorNaN as u8).to_string()
    );
    assert_eq!(cell("duration_ms"), "200");
    let traces = std::fs::read_to_string(csv.join("cycle_trace.csv")).expect("traces csv");
    let mut lines = traces.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    for col in ["seq", "verdict", "tau_nm.0", "tau_nm.1", "frame_fault_mark"] {
        assert!(header.contains(&col), "no column {col}: {header:?}");
    }
    assert_eq!(lines.count(), log.traces.len(), "one row per trace");
    let frames = std::fs::read_to_string(csv.join("sensor_frame.csv")).expect("frames csv");
    assert!(
        frames.contains(",NaN"),
        "the NaN frames reach the CSV as NaN"
    );

    // The Parquet export of the same file: typed columns, one row per frame, the seqs of the
    // recording, and the NaN frames as IEEE NaN in DOUBLE columns.
    let pq = dir.path().join("parquet");
    let out = convert(&[
        files[0].to_str().expect("utf-8"),
        "--format",
        "parquet",
        "--out",
        pq.to_str().expect("utf-8"),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let file = std::fs::File::open(pq.join("sensor_frame.parquet")).expect("frames parquet");
    let reader = SerializedFileReader::new(file).expect("a readable Parquet file");
    let schema = reader.metadata().file_metadata().schema_descr_ptr();
    let col = |name: &str| {
        (0..schema.num_columns())
            .find(|&i| schema.column(i).name() == name)
            .unwrap_or_else(|| panic!("no column {name}"))
    };
    assert_eq!(
        schema.column(col("seq")).physical_type(),
        PhysicalType::INT64
    );
    assert_eq!(
        schema.column(col("channels.knee_pos")).physical_type(),
        PhysicalType::DOUBLE
    );
    let (seq_i, knee_i) = (col("seq"), col("channels.knee_pos"));
    let (mut seqs, mut nan_rows) = (Vec::new(), 0usize);
    for row in reader.get_row_iter(None).expect("rows") {
        let row = row.expect("row");
        seqs.push(row.get_long(seq_i).expect("seq") as u64);
        if row.get_double(knee_i).expect("knee_pos").is_nan() {
            nan_rows += 1;
        }
    }
    let want: Vec<u64> = log.frames.iter().map(|f| f.msg.seq).collect();
    assert_eq!(seqs, want, "one Parquet row per recorded frame, in order");
    let want_nan = log
        .frames
        .iter()
        .filter(|f| f.msg.channels[osl_msgs::ch::KNEE_POS].is_nan())
        .count();
    assert!(want_nan > 0, "no NaN knee angle recorded");
    assert_eq!(nan_rows, want_nan, "NaN knee angles survive as NaN");
}

#[test]
fn with_the_logger_listening_osl_fault_still_refuses_a_stack_without_hooks() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempdir();
    let cfg = osl_system_tests::repo_root().join("rt-config/sim.toml");
    let prefix = unique_prefix("lognf");
    let sup = supervisor(&cfg, &prefix, &dir.path().join("logs"), &[]);
    // The logger starts first and subscribes to fault requests before it reports ready; hwio
    // alive means it is listening.
    wait_for(Duration::from_secs(30), || {
        osl_ipc::list_alive(&prefix)
            .ok()
            .filter(|n| n.iter().any(|n| n.name == "osl-hwio"))
    })
    .expect("hwio runs");
    let out = Proc::start(
        &bin("osl-fault"),
        &["inject", "--prefix", &prefix, "--fault", "sensor_nan"],
    )
    .wait_timeout(Duration::from_secs(20))
    .expect("osl-fault ends");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("osl-hwio") && err.contains("[faults] enabled = true"),
        "{err}"
    );
    sup.signal(libc::SIGTERM);
    sup.wait_timeout(Duration::from_secs(30))
        .expect("the stack stops");
}

#[test]
fn a_killed_logger_leaves_a_file_readable_up_to_its_last_chunk() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempdir();
    let logs = dir.path().join("logs");
    let cfg = config_with(
        dir.path(),
        &[(LOGGER_ARGS, r#"args = ["--chunk-interval", "200ms"]"#)],
    );
    let prefix = unique_prefix("kill");
    let sup = supervisor(&cfg, &prefix, &logs, &[]);
    // Wait until more than a second of frames is on disk (the file grows chunk by chunk), counted
    // in the file itself: its size per frame depends on how many topics are recorded.
    let file = wait_for(Duration::from_secs(30), || {
        mcap_files(&logs)
            .into_iter()
            .next()
            .filter(|f| read_log(f, Completeness::UpToDamage).is_ok_and(|l| l.frames.len() > 120))
    })
    .expect("the logger writes chunks while running");
    let logger = osl_ipc::list_alive(&prefix)
        .expect("nodes")
        .into_iter()
        .find(|n| n.name == "osl-logger")
        .expect("logger node");
    // SAFETY: the pid of our stack's logger, alive a moment ago.
    unsafe { libc::kill(logger.pid, libc::SIGKILL) };
    let out = sup
        .wait_timeout(Duration::from_secs(20))
        .expect("the stack stops");
    assert!(!out.status.success(), "a killed logger fails the run");

    // Strict reading names the offset where the file stops being valid, and does not panic.
    let err = read_log(&file, Completeness::Complete).expect_err("the file was never finished");
    let len = std::fs::metadata(&file).expect("file").len();
    assert!(err.offset > 8 && err.offset <= len, "{err}");
    assert!(err.to_string().contains("byte offset"), "{err}");
    // Everything up to the last completed chunk is there, from seq 0 without gaps.
    let log = read_log(&file, Completeness::UpToDamage).expect("readable up to the damage");
    assert!(log.damage.is_some());
    assert!(
        log.frames.len() >= 100,
        "{} frames recovered",
        log.frames.len()
    );
    assert_lossless(&log);

    // The CSV converter takes the readable part, warns with the offset, and keeps every frame.
    let csv = dir.path().join("csv");
    let out = convert(&[
        file.to_str().expect("utf-8"),
        "--out",
        csv.to_str().expect("utf-8"),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("warning") && err.contains("byte offset"),
        "{err}"
    );
    let text = std::fs::read_to_string(csv.join("sensor_frame.csv")).expect("frames csv");
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    for col in [
        "log_time_ns",
        "seq",
        "channels.knee_pos",
        "truth.mode",
        "axial_load_n",
    ] {
        assert!(header.contains(&col), "no column {col}: {header:?}");
    }
    let seq_col = header.iter().position(|c| *c == "seq").expect("seq");
    let seqs: Vec<u64> = lines
        .map(|l| {
            l.split(',')
                .nth(seq_col)
                .expect("cell")
                .parse()
                .expect("seq")
        })
        .collect();
    let want: Vec<u64> = log.frames.iter().map(|f| f.msg.seq).collect();
    assert_eq!(seqs, want, "one CSV row per recovered frame, in order");
    // --strict refuses the same file.
    let out = convert(&[
        "--strict",
        file.to_str().expect("utf-8"),
        "--out",
        csv.to_str().expect("utf-8"),
    ]);
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn the_experimenters_mode_choices_reach_infer_and_the_recording() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempdir();
    let logs = dir.path().join("logs");
    let cfg = config_with(dir.path(), &[]);
    let prefix = unique_prefix("mode");
    let sup = supervisor(&cfg, &prefix, &logs, &[]);
    let obs = osl_fault::Observer::attach_when_applied(&prefix, Duration::from_secs(50))
        .expect("the stack applies policy commands");
    drop(obs);
    // As an experimenter would: one process per choice, each numbering its choice 1.
    for word in ["SA", "none"] {
        let out = Proc::start(&bin("osl-mode"), &["--prefix", &prefix, word])
            .wait_timeout(Duration::from_secs(20))
            .expect("osl-mode ends");
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{stdout}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        // Both inference channels and the logger listen.
        for node in ["osl-infer", "osl-infer-b", "osl-logger"] {
            assert!(stdout.contains(node), "{node} does not listen: {stdout}");
        }
    }
    // A word that is no mode is refused before anything is sent.
    let out = Proc::start(&bin("osl-mode"), &["--prefix", &prefix, "stairs"])
        .wait_timeout(Duration::from_secs(20))
        .expect("osl-mode ends");
    assert!(!out.status.success());
    stop(sup);

    let files = mcap_files(&logs);
    let log = read_log(&files[0], Completeness::Complete).expect("a complete MCAP file");
    let modes: Vec<(u64, u8)> = log
        .operator_modes
        .iter()
        .map(|m| (m.msg.seq, m.msg.mode))
        .collect();
    assert_eq!(
        modes,
        vec![
            (1, osl_msgs::Mode::StairAscent as u8),
            (1, osl_msgs::Mode::Unknown as u8)
        ],
        "{files:?}: {:?}",
        log.counts
    );
    for m in &log.operator_modes {
        assert_eq!(m.publish_time, m.msg.t_mono_ns);
    }
    // The converter gives them to analysis scripts, and the judge's cards beside them.
    let csv = dir.path().join("csv");
    let out = convert(&[
        files[0].to_str().expect("utf-8"),
        "--out",
        csv.to_str().expect("utf-8"),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(csv.join("operator_mode.csv")).expect("modes csv");
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let at = header
        .iter()
        .position(|c| *c == "mode")
        .expect("a mode column");
    let modes: Vec<String> = lines
        .map(|l| l.split(',').nth(at).expect("cell").to_string())
        .collect();
    assert_eq!(modes, ["5", "0"], "{text}");
    let cards = std::fs::read_to_string(csv.join("judge_card.csv")).expect("judge csv");
    assert_eq!(
        cards.lines().count(),
        log.judge.len() + 1,
        "one row per card"
    );
    assert!(!log.judge.is_empty());

    // Nobody listens on a stack that is not running.
    let out = Proc::start(
        &bin("osl-mode"),
        &["--prefix", &unique_prefix("none"), "LW"],
    )
    .wait_timeout(Duration::from_secs(20))
    .expect("osl-mode ends");
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("is the stack running?"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
