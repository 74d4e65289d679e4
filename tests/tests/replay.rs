//! Replay through the real stack: `osl-hwio --backend replay FILE` plays a recording back and
//! osl-infer, with the same config, answers with bit-identical commands; a truncated or damaged
//! recording is refused with the byte offset, without a panic.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

use osl_msgs::{ActuatorCommand, JointCommand};
use osl_record::reader::{Completeness, Log, read_log};
use osl_system_tests::{Proc, bin, config_with, unique_prefix};

/// One stack of this file at a time (bit-identity needs infer to answer every frame).
static SERIAL: Mutex<()> = Mutex::new(());

const HWIO_ARGS: &str = r#"args = ["--backend", "sim"]"#;

/// The one recording in `dir`.
fn mcap_in(dir: &Path) -> PathBuf {
    let files = osl_system_tests::mcap_files(dir);
    assert_eq!(
        files.len(),
        1,
        "one recording in {}: {files:?}",
        dir.display()
    );
    files[0].clone()
}

/// Runs the supervisor to its end with `cfg`, recording into `logs`; returns the summary.
fn run_stack(cfg: &Path, logs: &Path, duration: &str) -> serde_json::Value {
    let dir = logs.with_extension("run");
    std::fs::create_dir_all(&dir).expect("run dir");
    let log_dir = logs.to_str().expect("utf-8");
    let prefix = unique_prefix("rpl");
    osl_system_tests::timed_run(cfg, &prefix, duration, &dir, &["--log-dir", log_dir]).1
}

/// A 2 s recording of the simulated stack, made once for this test binary.
fn recording() -> &'static (PathBuf, Log) {
    static REC: OnceLock<(PathBuf, Log)> = OnceLock::new();
    REC.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tempdir").keep();
        let logs = dir.join("recorded");
        let cfg = osl_system_tests::repo_root().join("rt-config/sim.toml");
        let j = run_stack(&cfg, &logs, "2s");
        assert_eq!(j["frames_lost"], 0);
        let file = mcap_in(&logs);
        let log = read_log(&file, Completeness::Complete).expect("recording");
        (file, log)
    })
}

/// A joint command's mode and the bits of its five floats.
type JointBits = (u8, [u32; 5]);

fn joint_bits(j: &JointCommand) -> JointBits {
    (
        j.mode,
        [j.tau_ff_nm, j.pos_rad, j.vel_rad_s, j.kp, j.kd].map(f32::to_bits),
    )
}

/// What the policy decided, bit for bit (not its time stamp or compute time).
fn decision(c: &ActuatorCommand) -> (u64, JointBits, JointBits, u8, u8) {
    (
        c.seq,
        joint_bits(&c.knee),
        joint_bits(&c.ankle),
        c.source,
        c.phase,
    )
}

fn replay(file: &Path, fast: bool, dir: &Path) -> (serde_json::Value, Log) {
    let mut args = format!(r#"args = ["--backend", "replay", "{}""#, file.display());
    if fast {
        args += r#", "--fast", "--answered-only""#;
    }
    args += "]";
    let cfg = config_with(dir, &[(HWIO_ARGS, &args)]);
    let logs = dir.join("replayed");
    // The replay ends with the recording; the duration only bounds a run that would not.
    let j = run_stack(&cfg, &logs, "10m");
    let log = read_log(&mcap_in(&logs), Completeness::Complete).expect("replay recording");
    (j, log)
}

#[test]
fn fast_replay_gives_bit_identical_commands() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (file, rec) = recording();
    let dir = tempfile::tempdir().expect("tempdir");
    let (j, rep) = replay(file, true, dir.path());
    assert_eq!(j["ok"], true, "{j}");

    let want: Vec<_> = rec.commands.iter().map(|c| decision(&c.msg)).collect();
    let got: Vec<_> = rep.commands.iter().map(|c| decision(&c.msg)).collect();
    assert!(want.len() > 150, "{} recorded commands", want.len());
    assert_eq!(
        got.len(),
        want.len(),
        "one replayed command per recorded one"
    );
    for (g, w) in got.iter().zip(&want) {
        assert_eq!(g, w, "replayed command differs from the recording");
    }
    // The replayed frames are the recorded ones infer answered, bits and stamps.
    let answered: std::collections::BTreeSet<u64> =
        rec.commands.iter().map(|c| c.msg.seq).collect();
    let rec_frames: Vec<_> = rec
        .frames
        .iter()
        .filter(|f| answered.contains(&f.msg.seq))
        .map(|f| f.msg)
        .collect();
    let rep_frames: Vec<_> = rep.frames.iter().map(|f| f.msg).collect();
    assert_eq!(rep_frames, rec_frames);
    assert_eq!(j["cycles"].as_u64(), Some(rec_frames.len() as u64));
}

#[test]
fn paced_replay_plays_every_recorded_frame() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (file, rec) = recording();
    let dir = tempfile::tempdir().expect("tempdir");
    let (j, rep) = replay(file, false, dir.path());
    assert_eq!(j["ok"], true, "{j}");
    let first = rec.commands[0].msg.seq;
    let n = rec.frames.iter().filter(|f| f.msg.seq >= first).count();
    assert_eq!(rep.frames.len(), n);
    assert_eq!(j["frames_logged"].as_u64(), Some(n as u64), "{j}");
    // `cycles` counts ACTIVE cycles: a paced replay on a loaded host can miss deadlines and spend
    // a stretch in SAFE (the recorded run may have, at other moments), still playing every frame.
    let active = j["cycles"].as_u64().expect("cycles");
    if j["supervisor"]["safe_entries"] == 0 {
        assert_eq!(active, n as u64, "{j}");
    } else {
        assert!(active < n as u64, "{j}");
    }
    let answered = j["phases"]["stance"].as_u64().expect("stance")
        + j["phases"]["swing"].as_u64().expect("swing");
    assert_eq!(
        rep.commands.len() as u64,
        answered,
        "every replayed answer is recorded"
    );
}

/// Runs `osl-hwio --backend replay FILE` alone and returns its exit code and stderr.
fn hwio_replay(file: &Path) -> (Option<i32>, String) {
    let out = Proc::start(
        &bin("osl-hwio"),
        &[
            "--config",
            osl_system_tests::repo_root()
                .join("rt-config/sim.toml")
                .to_str()
                .expect("utf-8"),
            "--prefix",
            &unique_prefix("bad"),
            "--backend",
            "replay",
            file.to_str().expect("utf-8"),
        ],
    )
    .wait_timeout(Duration::from_secs(20))
    .expect("hwio exits");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

fn assert_refused(file: &Path, expect: &[&str]) {
    let (code, err) = hwio_replay(file);
    assert_eq!(code, Some(2), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        err.contains(&file.display().to_string()),
        "names the file: {err}"
    );
    for e in expect {
        assert!(err.contains(e), "{e:?} not in: {err}");
    }
}

#[test]
fn truncated_or_damaged_recordings_are_refused_with_the_offset() {
    let (file, _) = recording();
    let bytes = std::fs::read(file).expect("recording");
    let dir = tempfile::tempdir().expect("tempdir");

    let cut = dir.path().join("truncated.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).expect("write");
    assert_refused(&cut, &["at byte offset", "truncated"]);

    // Flip bytes in the middle of the data (inside a compressed chunk).
    let mut bad = bytes.clone();
    let mid = bad.len() / 3;
    for b in &mut bad[mid..mid + 64] {
        *b ^= 0x5a;
    }
    let damaged = dir.path().join("damaged.mcap");
    std::fs::write(&damaged, &bad).expect("write");
    assert_refused(&damaged, &["at byte offset"]);

    let text = dir.path().join("notes.mcap");
    std::fs::write(&text, "not a recording").expect("write");
    assert_refused(&text, &["at byte offset 0", "not an MCAP file"]);

    let missing = dir.path().join("missing.mcap");
    assert_refused(&missing, &["cannot read the file"]);
}

/// The leg's control cycle exists once (`osl_cycle::ControlCycle::step`): the same recorded
/// frames through the process (`osl-hwio --backend replay`, osl-infer over iceoryx2) and
/// through the in-process loop (`osl_loop::ClosedLoop` on the same replay backend, the policy
/// called directly) give bit-identical applied torques and the same verdicts, cycle by cycle.
#[test]
fn the_process_and_the_in_process_loop_decide_alike_on_the_same_frames() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (file, _) = recording();
    let dir = tempfile::tempdir().expect("tempdir");
    let (j, rep) = replay(file, true, dir.path());
    assert_eq!(j["ok"], true, "{j}");
    let process: Vec<(u64, u8, [u32; 2])> = rep
        .traces
        .iter()
        .map(|t| (t.msg.seq, t.msg.verdict, t.msg.tau_nm.map(f32::to_bits)))
        .collect();

    let cfg_path = osl_system_tests::repo_root().join("rt-config/sim.toml");
    let cfg = osl_config::RtConfig::load(&cfg_path).expect("config");
    let in_process = in_process_decisions(file, &cfg, &cfg_path);

    assert!(process.len() > 150, "{} cycles replayed", process.len());
    assert_eq!(in_process.len(), process.len(), "one decision per frame");
    let distinct: std::collections::BTreeSet<_> = process.iter().map(|p| p.2).collect();
    assert!(
        distinct.len() > 100,
        "the torques change: {} distinct",
        distinct.len()
    );
    for (p, l) in process.iter().zip(&in_process) {
        assert_eq!(
            p, l,
            "(seq, verdict, torque bits): process vs in-process loop"
        );
    }
    // Negative control: the same comparison tells a cycle that decides differently apart (a
    // knee stiffness limit below the swing law's gain: the gate refuses the swing commands).
    let mut strict = cfg.clone();
    strict.limits.knee.kp_max = 10.0;
    let other = in_process_decisions(file, &strict, &cfg_path);
    assert_eq!(other.len(), process.len());
    assert!(
        process.iter().zip(&other).any(|(p, l)| p != l),
        "a different gate must give different decisions"
    );
}

/// The in-process loop's (seq, verdict, torque bits) on the recording's frames, with `cfg`.
fn in_process_decisions(
    file: &Path,
    cfg: &osl_config::RtConfig,
    cfg_path: &Path,
) -> Vec<(u64, u8, [u32; 2])> {
    let backend = osl_backends::ReplayBackend::load(file, true, true).expect("recording");
    let policy = osl_policy::make_policy(cfg, cfg_path, cfg.system.policy).expect("policy");
    let mut lp = osl_loop::ClosedLoop::new(cfg, backend, policy, None);
    let mut out = Vec::new();
    while !osl_cycle::Backend::finished(lp.backend()) {
        let d = lp.decide();
        let t = d.trace(lp.frame(), 0, 0, false);
        out.push((t.seq, t.verdict, t.tau_nm.map(f32::to_bits)));
    }
    out
}
