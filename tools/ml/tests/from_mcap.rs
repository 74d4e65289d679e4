//! Recordings into training, as a lab would use it: a session recorded in real time by the
//! stack (impedance controller, the experimenter's mode choices from `osl-mode`), converted with
//! `osl-ml dataset --from-mcap`, gives the samples the simulator gives for the same cycles when
//! the same world is stepped in-process; a short training on it writes models that
//! `osl-model check` accepts.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

use osl_config::{Policy, RtConfig};
use osl_ml::dataset::{self, GenConfig, Recording, col};
use osl_msgs::{CommandSource, Mode, N_CHANNELS, SWING_HORIZON, SensorFrame};
use osl_record::reader::{Completeness, Log, read_log};
use osl_system_tests::{
    Proc, STANDBY_ENTRY, bin, config_with, mcap_files, repo_root, tempdir, unique_prefix, wait_for,
};

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn run(exe: &Path, args: &[&str]) -> Output {
    Command::new(exe).args(args).output().expect("runs")
}

/// `rt-config/sim.toml` driven by the impedance controller, one inference channel.
fn impedance_config(dir: &Path) -> PathBuf {
    let sim = std::fs::read_to_string(repo_root().join("rt-config/sim.toml")).expect("sim.toml");
    let standby = &sim[sim.find(STANDBY_ENTRY).expect("the hot-standby entry")..];
    config_with(
        dir,
        &[
            (standby, "\n"),
            ("policy = \"tcn\"", "policy = \"impedance\""),
        ],
    )
}

/// Records a 20 s session: the experimenter says LW once the stack runs and SA 6 s later.
fn record(cfg: &Path, dir: &Path) -> (PathBuf, Log) {
    let logs = dir.join("logs");
    let prefix = unique_prefix("from-mcap");
    let sup = Proc::start(
        &bin("osl-supervisor"),
        &[
            "--config",
            cfg.to_str().expect("utf-8"),
            "--prefix",
            &prefix,
            "--duration",
            "20s",
            "--log-dir",
            logs.to_str().expect("utf-8"),
        ],
    );
    let say = |word: &str| {
        // Refused until the stack's processes listen.
        wait_for(Duration::from_secs(20), || {
            run(&bin("osl-mode"), &["--prefix", &prefix, word])
                .status
                .success()
                .then_some(())
        })
        .unwrap_or_else(|| panic!("osl-mode {word} reaches the stack"));
    };
    std::thread::sleep(Duration::from_secs(4));
    say("LW");
    std::thread::sleep(Duration::from_secs(6));
    say("SA");
    let out = sup
        .wait_timeout(Duration::from_secs(90))
        .expect("the timed run ends");
    assert!(out.status.success(), "{}", text(&out));
    let files = mcap_files(&logs);
    assert_eq!(files.len(), 1, "{files:?}");
    let log = read_log(&files[0], Completeness::Complete).expect("a complete recording");
    (files[0].clone(), log)
}

/// `osl-ml dataset --from-mcap` with `extra` arguments; the counts it prints.
fn convert(file: &Path, mass: f32, cfg: &Path, out: &Path, extra: &[&str]) -> serde_json::Value {
    let mass = mass.to_string();
    let mut args = vec![
        "dataset",
        "--from-mcap",
        file.to_str().expect("utf-8"),
        "--subject",
        "1",
        "--mass",
        &mass,
        "--config",
        cfg.to_str().expect("utf-8"),
        "--out",
        out.to_str().expect("utf-8"),
    ];
    args.extend_from_slice(extra);
    let o = run(Path::new(env!("CARGO_BIN_EXE_osl-ml")), &args);
    assert!(o.status.success(), "{}", text(&o));
    serde_json::from_slice(&o.stdout).expect("counts as JSON")
}

/// The same world stepped in-process (`osl_loop::ClosedLoop`, the leg's control cycle, the
/// impedance policy called directly), armed on the cycles the recording was armed on, on its
/// clock, and with its answers seen as hwio saw them (a deadline missed there is missed here):
/// each cycle's frame, the torque its applied command produced at that frame, and its source.
fn in_process(rt: &RtConfig, cfg: &Path, log: &Log) -> Vec<(SensorFrame, [f32; 2], CommandSource)> {
    let armed: HashMap<u64, bool> = log
        .traces
        .iter()
        .map(|t| (t.msg.seq, t.msg.armed == 1))
        .collect();
    let seen: HashMap<u64, osl_loop::Seen> = log
        .traces
        .iter()
        .map(|t| {
            let m = &t.msg;
            (
                m.seq,
                osl_loop::Seen::from_trace(m.seq, m.verdict, m.cmd_seq),
            )
        })
        .collect();
    let stamps: HashMap<u64, u64> = log
        .frames
        .iter()
        .map(|f| (f.msg.seq, f.msg.t_mono_ns))
        .collect();
    let policy = osl_policy::make_policy(rt, cfg, Policy::Impedance).expect("policy");
    let sim = osl_backends::SimBackend::from_config(rt).expect("simulator");
    let mut lp = osl_loop::ClosedLoop::new(rt, sim, policy, None);
    let last = log.frames.last().expect("frames").msg.seq;
    (0..=last)
        .map(|seq| {
            lp.set_armed(armed.get(&seq).copied().unwrap_or(false));
            if let Some(&t) = stamps.get(&seq) {
                lp.stamp_next(t);
            }
            if let Some(&a) = seen.get(&seq) {
                lp.replay_next(a);
            }
            let d = lp.decide();
            let t = d.trace(lp.frame(), 0, 0, false);
            (*lp.frame(), t.tau_nm, d.out.source)
        })
        .collect()
}

#[test]
fn a_recorded_session_converts_to_the_simulators_samples_and_trains_a_checked_pair() {
    let dir = tempdir();
    let cfg = impedance_config(dir.path());
    let rt = RtConfig::load(&cfg).expect("config");
    let mass = rt.user.body_mass_kg as f32;
    let (file, log) = record(&cfg, dir.path());
    let data = dir.path().join("rec.parquet");
    let counts = convert(&file, mass, &cfg, &data, &["--modes", "truth"]);
    eprintln!("converted: {counts}");
    let n = |k: &str| {
        counts[k]
            .as_u64()
            .unwrap_or_else(|| panic!("{k}: {counts}"))
    };
    // Every frame is a row or left out by its reason.
    assert_eq!(n("frames"), log.frames.len() as u64, "{counts}");
    let accounted: u64 = [
        "samples",
        "not_armed",
        "safe_law",
        "not_demonstration",
        "guarded",
        "no_trace",
        "unlabelled",
    ]
    .iter()
    .map(|k| n(k))
    .sum();
    assert_eq!(accounted, n("frames"), "{counts}");
    assert!(n("not_armed") > 0, "STANDBY before the session: {counts}");
    assert_eq!(n("not_demonstration"), 0, "{counts}");
    let recs = dataset::read_parquet(&data).expect("the dataset reads back");
    assert_eq!(recs.len() as u64, n("trials"));

    // The in-process world follows the whole recording, missed deadlines (this VM's host
    // steals the vCPU for milliseconds now and then) included: every cycle applied what the
    // recording applied.
    let world = in_process(&rt, &cfg, &log);
    let sources = log
        .traces
        .iter()
        .filter(|t| world[t.msg.seq as usize].2 as u8 != t.msg.source)
        .count();
    assert_eq!(sources, 0, "cycles applying another source than recorded");
    assert!(
        recs.iter().map(|r| r.len()).sum::<usize>() >= 1500,
        "{counts}"
    );
    for trial in &recs {
        let first = trial.info.first_seq as usize;
        for i in 0..trial.len() {
            let (f, _, source) = &world[first + i];
            assert_eq!(*source, CommandSource::Impedance, "seq {}", first + i);
            let bits = |c: usize| trial.cols[c][i].to_bits();
            for c in 0..N_CHANNELS {
                assert_eq!(
                    bits(col::CH0 + c),
                    f.channels[c].to_bits(),
                    "trial {}, row {i}, ch {c}",
                    trial.info.trial
                );
            }
            assert_eq!(bits(col::THIGH_TILT), f.thigh_tilt_rad.to_bits(), "row {i}");
            assert_eq!(bits(col::AXIAL_LOAD), f.axial_load_n.to_bits(), "row {i}");
            assert_eq!(trial.mode[i], f.truth.mode, "row {i}");
            assert_eq!(trial.stance[i], f.truth.stance, "row {i}");
        }
    }
    // Labels: the torque at this cycle, the measured angles of the next 300 ms.
    let close = |a: f32, b: f32| (a - b).abs() <= 1e-6 * (1.0 + b.abs());
    // (rows compared, rows whose labels differ from the world's `lead` cycles later)
    let label_errors = |lead: usize| {
        let mut n = (0, 0);
        for trial in &recs {
            let first = trial.info.first_seq as usize;
            for i in 0..trial.len() {
                let s = first + i;
                if s + SWING_HORIZON + lead >= world.len() {
                    continue;
                }
                let tau = world[s + lead].1.map(|x| x / mass);
                let wrong = !close(trial.cols[col::Y_KNEE_TAU][i], tau[0])
                    || !close(trial.cols[col::Y_ANKLE_TAU][i], tau[1])
                    || (1..=SWING_HORIZON).any(|k| {
                        let g = &world[s + k + lead].0;
                        !close(trial.cols[col::Y_POS0 + k - 1][i], g.knee_pos())
                            || !close(
                                trial.cols[col::Y_POS0 + SWING_HORIZON + k - 1][i],
                                g.ankle_pos(),
                            )
                    });
                n = (n.0 + 1, n.1 + usize::from(wrong));
            }
        }
        n
    };
    let (rows, wrong) = label_errors(0);
    assert_eq!(wrong, 0, "labels against the in-process world, of {rows}");
    // Negative control: labels one cycle late are told apart on most rows.
    let (rows, wrong) = label_errors(1);
    assert!(
        wrong > rows / 2,
        "a one-cycle shift must show: {wrong} of {rows}"
    );
    let walking: u32 = recs
        .iter()
        .flat_map(|r| Mode::WALKING.iter().map(|m| r.info.strides[*m as usize]))
        .sum();
    assert!(walking >= 5, "strides {walking}");

    // The experimenter's choices as the mode column: each row has the latest one made before
    // its frame.
    let op = dir.path().join("operator.parquet");
    convert(&file, mass, &cfg, &op, &["--modes", "operator"]);
    let op_recs = dataset::read_parquet(&op).expect("reads back");
    let t_of: HashMap<u64, u64> = log
        .frames
        .iter()
        .map(|f| (f.msg.seq, f.msg.t_mono_ns))
        .collect();
    let choices: Vec<(u64, u8)> = log
        .operator_modes
        .iter()
        .map(|m| (m.msg.t_mono_ns, m.msg.mode))
        .collect();
    assert_eq!(choices.len(), 2, "{choices:?}");
    let mut seen = std::collections::BTreeSet::new();
    for r in &op_recs {
        for (i, &m) in r.mode.iter().enumerate() {
            let t = t_of[&(r.info.first_seq + i as u64)];
            let want = choices
                .iter()
                .take_while(|c| c.0 <= t)
                .last()
                .map_or(Mode::Unknown as u8, |c| c.1);
            assert_eq!(m, want, "trial {}, row {i}", r.info.trial);
            seen.insert(m);
        }
    }
    assert!(
        seen.contains(&(Mode::LevelWalk as u8)) && seen.contains(&(Mode::StairAscent as u8)),
        "{seen:?}"
    );

    // A short training on the recording, with a simulated subject for early stopping.
    let gen_cfg = GenConfig {
        seed: 9,
        subjects: 2,
        strides_per_subject: 5,
        rt: rt.clone(),
        subject_tables: Default::default(),
    };
    let sim: Recording = dataset::record_subject(&gen_cfg, 2, |_| {}).expect("records");
    let sim_file = dir.path().join("sim.parquet");
    dataset::write_parquet(&sim_file, &[sim]).expect("write");
    let out = dir.path().join("trained");
    let mut args = vec![
        "train",
        "--data",
        data.to_str().expect("utf-8"),
        sim_file.to_str().expect("utf-8"),
        "--val-subjects",
        "2",
    ];
    args.extend_from_slice(&common::SHORT_TRAINING);
    args.extend(["--out", out.to_str().expect("utf-8")]);
    let o = run(Path::new(env!("CARGO_BIN_EXE_osl-ml")), &args);
    assert!(o.status.success(), "{}", text(&o));
    for role in ["stance", "swing"] {
        let o = run(
            Path::new(env!("CARGO_BIN_EXE_osl-model")),
            &[
                "check",
                out.join(format!("{role}.onnx")).to_str().expect("utf-8"),
                out.join(format!("{role}.card.toml"))
                    .to_str()
                    .expect("utf-8"),
                "--ticks",
                "300",
                "--config",
                cfg.to_str().expect("utf-8"),
            ],
        );
        assert!(
            o.status.success() && text(&o).contains("ACCEPTED"),
            "{role}: {}",
            text(&o)
        );
    }
}

#[test]
fn recordings_without_modes_or_with_a_bad_mode_file_are_refused_by_name() {
    let dir = tempdir();
    let bad = dir.path().join("modes.csv");
    std::fs::write(&bad, "0,LW\n2.5,stairs\n").expect("write");
    let e = osl_ml::from_mcap::read_mode_file(&bad).expect_err("refused");
    let msg = format!("{e:#}");
    assert!(msg.contains("line 2") && msg.contains("stairs"), "{msg}");
    std::fs::write(&bad, "0,LW\n2.5,SA\n1.0,LW\n").expect("write");
    let msg = format!(
        "{:#}",
        osl_ml::from_mcap::read_mode_file(&bad).expect_err("refused")
    );
    assert!(msg.contains("line 3") && msg.contains("increase"), "{msg}");
    std::fs::write(&bad, "# t_s,mode\n0,LW\n2.5,SA  # the stairs\n").expect("write");
    assert_eq!(
        osl_ml::from_mcap::read_mode_file(&bad).expect("reads"),
        vec![(0.0, Mode::LevelWalk), (2.5, Mode::StairAscent)]
    );
    // A file that is no recording is refused naming it.
    let not = dir.path().join("notes.mcap");
    std::fs::write(&not, "not a recording").expect("write");
    let o = run(
        Path::new(env!("CARGO_BIN_EXE_osl-ml")),
        &[
            "dataset",
            "--from-mcap",
            not.to_str().expect("utf-8"),
            "--subject",
            "1",
            "--mass",
            "75",
            "--config",
            repo_root()
                .join("rt-config/sim.toml")
                .to_str()
                .expect("utf-8"),
            "--out",
            dir.path().join("x.parquet").to_str().expect("utf-8"),
        ],
    );
    assert!(!o.status.success());
    assert!(text(&o).contains("notes.mcap"), "{}", text(&o));
    assert!(!dir.path().join("x.parquet").exists());
    // --from-mcap without the person is refused before anything is read.
    let o = run(
        Path::new(env!("CARGO_BIN_EXE_osl-ml")),
        &["dataset", "--from-mcap", not.to_str().expect("utf-8")],
    );
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
}
