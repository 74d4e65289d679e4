//! Recordings into training: MCAP files the stack wrote (on a leg or in simulation) converted
//! into the osl-demos dataset ([`crate::dataset`]), so `osl-ml train` takes them like the
//! simulator's demonstrations (docs/training.md, "Training on recordings").
//!
//! Each frame is paired with hwio's cycle trace of the same `seq`. A sample is a
//! demonstration when the supervisor had armed the leg and the impedance controller's command
//! was applied unchanged; every other cycle (not armed, the safe law or a held command, the TCN
//! driving, hwio's joint guard, a fault-injection mark, no trace) ends the trial it interrupts
//! and is counted by its reason. A trial is a consecutive stretch of demonstrations and becomes
//! one row group; its last [`SWING_HORIZON`] samples have no swing labels and are cut.
//!
//! Labels are what a recording holds: the torque the applied command produced at the frame's
//! joint state (the trace's `tau_nm`), [`STANCE_LEAD`](crate::dataset::STANCE_LEAD) samples
//! on, and the *measured* joint angles of the next 300 ms (a leg has no others). The
//! `knee_pos_true`/`ankle_pos_true` columns hold the measured angles too.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail, ensure};
use osl_config::RtConfig;
use osl_control::tcn_law::phase::PhaseMachine;
use osl_msgs::{CommandSource, CycleTrace, Mode, Phase, SWING_HORIZON, SensorFrame, valid};
use osl_record::reader::{Completeness, Log, read_log};
use serde::Serialize;

use crate::dataset::{FALL_MARGIN, Recording, RecordingBuilder, SubjectInfo};

/// Where the `mode` column comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum ModeSource {
    /// The operator's choices in the recording if it holds any, else the simulator's truth if
    /// the frames carry it; refused otherwise.
    Auto,
    /// The frames' simulator truth (a simulated recording only).
    Truth,
    /// The experimenter's choices on `osl/operator/mode` (`osl-mode`), recorded beside the frames.
    Operator,
    /// A sidecar file of mode intervals ([`read_mode_file`]).
    File(Vec<(f64, Mode)>),
}

/// How to convert.
#[derive(Debug, Clone)]
pub struct Options {
    /// Subject id for every row.
    pub subject: u8,
    /// The person's body mass, kg (torque labels are per kg; the phase machine's thresholds are
    /// fractions of body weight).
    pub mass_kg: f32,
    /// Where the mode column comes from.
    pub modes: ModeSource,
    /// The deployment the recording was made with (its phase thresholds give the `phase`
    /// column, as the TCN law would have decided it).
    pub rt: RtConfig,
}

/// What the conversion kept and left out, by reason (cycles unless said otherwise).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Counts {
    /// Frames read.
    pub frames: u64,
    /// Rows written.
    pub samples: u64,
    /// Trials (row groups) written.
    pub trials: u32,
    /// The supervisor had not armed the leg (STANDBY before a session, SAFE, FAULT).
    pub not_armed: u64,
    /// Armed, but hwio's safe law or a held command answered (a late or refused command).
    pub safe_law: u64,
    /// Armed and applied, but the TCN drove: not a demonstration.
    pub not_demonstration: u64,
    /// hwio's joint guard replaced a command, or a fault-injection hook marked the cycle.
    pub guarded: u64,
    /// Frames without hwio's trace in the recording.
    pub no_trace: u64,
    /// Demonstrations at the end of a trial, without 300 ms of future angles.
    pub unlabelled: u64,
    /// Falls the simulator counted (0 on a leg: nothing there counts them).
    pub falls: u32,
    /// Rows marked `near_fall` (left out of training).
    pub near_fall: u64,
}

/// A sidecar file of mode intervals: one `t_s,mode` line per change, `t_s` in seconds from the
/// first frame of the first recording, `mode` a word of `osl-mode` (LW, RA, RD, SA, SD, stand,
/// none); each mode holds until the next line. `#` starts a comment.
pub fn read_mode_file(path: &Path) -> anyhow::Result<Vec<(f64, Mode)>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("mode file {}: cannot read it", path.display()))?;
    let mut out: Vec<(f64, Mode)> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let at = || format!("mode file {}, line {}", path.display(), i + 1);
        let Some((t, m)) = line.split_once(',') else {
            bail!("{}: expected `t_s,mode`, found {line:?}", at());
        };
        let t: f64 = t
            .trim()
            .parse()
            .ok()
            .filter(|t: &f64| t.is_finite() && *t >= 0.0)
            .with_context(|| format!("{}: time {:?} is not seconds ≥ 0", at(), t.trim()))?;
        let m = Mode::from_word(m).with_context(|| {
            format!(
                "{}: unknown mode {:?} (LW, RA, RD, SA, SD, stand or none)",
                at(),
                m.trim()
            )
        })?;
        if let Some((prev, _)) = out.last() {
            ensure!(
                t > *prev,
                "{}: times must increase ({t} after {prev})",
                at()
            );
        }
        out.push((t, m));
    }
    ensure!(
        !out.is_empty(),
        "mode file {}: no intervals",
        path.display()
    );
    Ok(out)
}

/// Why a cycle is not a demonstration.
#[derive(Debug, Clone, Copy)]
enum LeftOut {
    NotArmed,
    SafeLaw,
    NotDemonstration,
    Guarded,
    NoTrace,
}

impl Counts {
    fn add(&mut self, r: LeftOut) {
        *match r {
            LeftOut::NotArmed => &mut self.not_armed,
            LeftOut::SafeLaw => &mut self.safe_law,
            LeftOut::NotDemonstration => &mut self.not_demonstration,
            LeftOut::Guarded => &mut self.guarded,
            LeftOut::NoTrace => &mut self.no_trace,
        } += 1;
    }
}

/// Why the cycle of `t` is not a demonstration, `None` when it is one.
fn left_out(t: Option<&CycleTrace>) -> Option<LeftOut> {
    let Some(t) = t else {
        return Some(LeftOut::NoTrace);
    };
    if t.armed == 0 {
        Some(LeftOut::NotArmed)
    } else if t.source == CommandSource::Tcn as u8 {
        Some(LeftOut::NotDemonstration)
    } else if t.source != CommandSource::Impedance as u8 {
        Some(LeftOut::SafeLaw)
    } else if t.joint_limited != 0 || t.cmd_fault_mark != 0 || t.frame_fault_mark != 0 {
        Some(LeftOut::Guarded)
    } else {
        None
    }
}

/// The trial being built.
#[derive(Default)]
struct Trial {
    rec: RecordingBuilder,
    first_seq: u64,
    last_phase: Option<u8>,
    strides: [u32; 7],
}

/// Converts the recordings `files` (in the order given: a session's rotated files, or several
/// sessions of one person) into trials of subject `opts.subject`.
pub fn convert(files: &[PathBuf], opts: &Options) -> anyhow::Result<(Vec<Recording>, Counts)> {
    ensure!(!files.is_empty(), "no recordings given");
    let logs: Vec<Log> = files
        .iter()
        .map(|f| read_log(f, Completeness::Complete).map_err(anyhow::Error::from))
        .collect::<anyhow::Result<_>>()?;
    convert_logs(&logs, opts)
}

/// [`convert`] on recordings already read.
pub fn convert_logs(logs: &[Log], opts: &Options) -> anyhow::Result<(Vec<Recording>, Counts)> {
    ensure!(
        opts.mass_kg.is_finite() && (20.0..=250.0).contains(&opts.mass_kg),
        "--mass {} kg is outside 20..=250",
        opts.mass_kg
    );
    let t0 = logs
        .iter()
        .flat_map(|l| l.frames.first())
        .map(|f| f.msg.t_mono_ns)
        .next()
        .context("the recordings hold no sensor frames")?;
    let simulated = logs
        .iter()
        .flat_map(|l| &l.frames)
        .all(|f| f.msg.valid & valid::SIM_TRUTH != 0);
    let any_operator = logs.iter().any(|l| !l.operator_modes.is_empty());
    let modes = match &opts.modes {
        ModeSource::Auto if any_operator => ModeSource::Operator,
        ModeSource::Auto if simulated => ModeSource::Truth,
        ModeSource::Auto => bail!(
            "the recordings hold no operator mode choices (osl-mode) and no simulator truth: \
             give the modes with --modes FILE"
        ),
        ModeSource::Truth if !simulated => {
            bail!("--modes truth: the recordings are not simulated (frames without truth)")
        }
        ModeSource::Operator if !any_operator => {
            bail!("--modes operator: the recordings hold no operator mode choices (osl-mode)")
        }
        m => m.clone(),
    };

    let mut counts = Counts::default();
    let mut out: Vec<Recording> = Vec::new();
    let mut operator = Mode::Unknown;
    for log in logs {
        let traces: HashMap<u64, &CycleTrace> =
            log.traces.iter().map(|t| (t.msg.seq, &t.msg)).collect();
        // The cycle a fall happened in: the frame after it shows the simulator's count grown.
        let falls: Vec<u64> = log
            .frames
            .windows(2)
            .filter(|w| w[1].msg.truth.falls > w[0].msg.truth.falls)
            .map(|w| w[0].msg.seq)
            .collect();
        counts.falls += falls.len() as u32;
        let mut op = log.operator_modes.iter().peekable();
        let mut pm = PhaseMachine::new(opts.rt.phase.thresholds(), opts.mass_kg);
        let mut trial = Trial::default();
        let mut prev: Option<&SensorFrame> = None;
        for f in &log.frames {
            let f = &f.msg;
            counts.frames += 1;
            // A gap in seq is another hwio run (or frames the log lost): the phase machine and
            // the trial start over.
            if prev.is_some_and(|p| f.seq != p.seq + 1 || f.t_mono_ns <= p.t_mono_ns) {
                finish(&mut trial, &falls, opts, &mut out, &mut counts);
                pm = PhaseMachine::new(opts.rt.phase.thresholds(), opts.mass_kg);
            }
            prev = Some(f);
            while let Some(m) = op.next_if(|m| m.msg.t_mono_ns <= f.t_mono_ns) {
                operator = Mode::from_u8(m.msg.mode);
            }
            // The phase machine sees every frame, as the TCN law on the leg would have.
            let phase = pm.step(f.axial_load_n, f.t_mono_ns) as u8;
            let trace = traces.get(&f.seq).copied();
            if let Some(r) = left_out(trace) {
                counts.add(r);
                finish(&mut trial, &falls, opts, &mut out, &mut counts);
                continue;
            }
            let Some(t) = trace else { continue };
            let mode = match &modes {
                ModeSource::Truth => Mode::from_u8(f.truth.mode),
                ModeSource::Operator => operator,
                ModeSource::File(iv) => {
                    let at = f.t_mono_ns.saturating_sub(t0) as f64 / 1e9;
                    iv.iter()
                        .take_while(|(s, _)| *s <= at)
                        .last()
                        .map_or(Mode::Unknown, |(_, m)| *m)
                }
                ModeSource::Auto => unreachable!("resolved above"),
            };
            let mut row = *f;
            row.truth.mode = mode as u8;
            if !simulated {
                // No truth on a leg: the phase machine's stance (the other truth columns are 0).
                row.truth.stance = u8::from(phase == Phase::Stance as u8);
            }
            if trial.rec.is_empty() {
                trial.first_seq = f.seq;
            } else if trial.last_phase != Some(phase) && phase == Phase::Stance as u8 {
                trial.strides[usize::from(mode as u8)] += 1;
            }
            trial.last_phase = Some(phase);
            let angles = [f.knee_pos(), f.ankle_pos()];
            trial
                .rec
                .push(&row, phase, angles, t.tau_nm.map(|x| x / opts.mass_kg));
        }
        finish(&mut trial, &falls, opts, &mut out, &mut counts);
    }
    counts.trials = out.len() as u32;
    counts.samples = out.iter().map(|r| r.len() as u64).sum();
    counts.near_fall = out
        .iter()
        .map(|r| r.near_fall.iter().map(|&v| u64::from(v)).sum::<u64>())
        .sum();
    Ok((out, counts))
}

/// Ends the trial being built: a row group when it has labelled rows, `near_fall` marking the
/// rows within [`FALL_MARGIN`] samples of a fall (`falls`: the seqs of their cycles), before
/// or after, as in the simulator's demonstrations.
fn finish(
    trial: &mut Trial,
    falls: &[u64],
    opts: &Options,
    out: &mut Vec<Recording>,
    counts: &mut Counts,
) {
    let t = std::mem::take(trial);
    let n = t.rec.len();
    counts.unlabelled += n.min(SWING_HORIZON) as u64;
    if n <= SWING_HORIZON {
        return;
    }
    let rows = t.first_seq..t.first_seq + n as u64;
    let info = SubjectInfo {
        id: opts.subject,
        mass_kg: opts.mass_kg,
        height_m: 0.0,
        cadence_scale: 0.0,
        loading_scale: 0.0,
        step_length_scale: 0.0,
        strides: t.strides,
        falls: falls.iter().filter(|s| rows.contains(s)).count() as u32,
        falls_per_mode: [0; 7],
        steady: [0; 7],
        steady_walks_well: [0; 7],
        on_policy_round: 0,
        trial: out.len() as u32 + 1,
        first_seq: t.first_seq,
    };
    let mut rec = t.rec.finish(info, None, 0);
    let margin = FALL_MARGIN as u64;
    for (i, v) in rec.near_fall.iter_mut().enumerate() {
        let seq = t.first_seq + i as u64;
        if falls
            .iter()
            .any(|&f| seq + margin >= f && seq <= f + margin)
        {
            *v = 1;
        }
    }
    out.push(rec);
}

#[cfg(test)]
mod tests {
    use super::*;
    use osl_msgs::{SensorFrame, ch};
    use osl_record::reader::Logged;

    fn logged<T>(t: u64, msg: T) -> Logged<T> {
        Logged {
            log_time: t,
            publish_time: t,
            msg,
        }
    }

    /// A simulated session of `n` cycles: the load alternates 0.6 s on, 0.4 s off; armed from
    /// cycle 10; the impedance controller applied with torque `seq` Nm on the knee.
    fn session(n: u64) -> Log {
        let mut log = Log::default();
        for seq in 0..n {
            let t = 1_000_000_000 + seq * 10_000_000;
            let mut f = SensorFrame {
                seq,
                t_mono_ns: t,
                valid: valid::SIM_TRUTH,
                ..SensorFrame::default()
            };
            let loaded = seq % 100 < 60;
            f.axial_load_n = if loaded { 700.0 } else { 0.0 };
            f.channels[ch::KNEE_POS] = seq as f32 * 1e-3;
            f.truth.mode = Mode::LevelWalk as u8;
            f.truth.stance = u8::from(loaded);
            log.frames.push(logged(t, f));
            log.traces.push(logged(
                t,
                CycleTrace {
                    seq,
                    armed: u8::from(seq >= 10),
                    source: CommandSource::Impedance as u8,
                    tau_nm: [seq as f32, 0.0],
                    ..CycleTrace::default()
                },
            ));
        }
        log
    }

    fn opts() -> Options {
        Options {
            subject: 4,
            mass_kg: 80.0,
            modes: ModeSource::Auto,
            rt: crate::shipped_config(),
        }
    }

    #[test]
    fn interruptions_end_trials_and_every_frame_is_counted_by_its_reason() {
        let mut log = session(1000);
        log.traces[300].msg.source = CommandSource::SafeLaw as u8;
        log.traces[301].msg.source = CommandSource::Hold as u8;
        log.traces[500].msg.source = CommandSource::Tcn as u8;
        log.traces[600].msg.joint_limited = 1;
        log.traces.retain(|t| t.msg.seq != 700);
        // The simulator counted a fall in cycle 850.
        for f in &mut log.frames[851..] {
            f.msg.truth.falls = 1;
        }
        let (recs, c) = convert_logs(&[log], &opts()).expect("converts");
        assert_eq!(
            (
                c.not_armed,
                c.safe_law,
                c.not_demonstration,
                c.guarded,
                c.no_trace
            ),
            (10, 2, 1, 1, 1)
        );
        // Trials: 10..300, 302..500, 501..600, 601..700, 701..1000; 30 unlabelled rows each.
        let firsts: Vec<u64> = recs.iter().map(|r| r.info.first_seq).collect();
        assert_eq!(firsts, [10, 302, 501, 601, 701]);
        let lens: Vec<usize> = recs.iter().map(|r| r.len()).collect();
        assert_eq!(lens, [260, 168, 69, 69, 269]);
        assert_eq!(c.unlabelled, 5 * 30);
        assert_eq!(c.samples, lens.iter().sum::<usize>() as u64);
        assert_eq!(c.frames, 1000);
        assert_eq!(
            c.samples
                + c.unlabelled
                + c.not_armed
                + c.safe_law
                + c.not_demonstration
                + c.guarded
                + c.no_trace,
            c.frames
        );
        let trials: Vec<u32> = recs.iter().map(|r| r.info.trial).collect();
        assert_eq!(trials, [1, 2, 3, 4, 5]);
        assert!(
            recs.iter()
                .all(|r| r.info.id == 4 && r.info.mass_kg == 80.0)
        );
        // Labels: torque per kg of this cycle, measured knee angles of the next ones.
        let r = &recs[0];
        assert_eq!(r.cols[crate::dataset::col::Y_KNEE_TAU][5], 15.0 / 80.0);
        assert_eq!(r.cols[crate::dataset::col::Y_POS0][5], 16.0 * 1e-3);
        assert_eq!(r.cols[crate::dataset::col::Y_POS0 + 29][5], 45.0 * 1e-3);
        // The fall in cycle 850 marks 750..=950 of the last trial, and only those.
        assert_eq!(c.falls, 1);
        let last = &recs[4];
        let marked: Vec<u64> = (0..last.len())
            .filter(|&i| last.near_fall[i] == 1)
            .map(|i| 701 + i as u64)
            .collect();
        assert_eq!(marked.first(), Some(&750));
        assert_eq!(marked.last(), Some(&950));
        assert_eq!(marked.len(), 201);
        assert_eq!(last.info.falls, 1);
        assert_eq!(recs[0].info.falls, 0);
        // Strides: stance onsets within a trial, in its mode.
        assert_eq!(recs[0].info.strides[Mode::LevelWalk as usize], 2);
    }

    #[test]
    fn modes_come_from_the_operator_a_file_or_the_truth_and_a_leg_needs_one() {
        let mut log = session(400);
        log.operator_modes.push(logged(
            0,
            osl_msgs::OperatorMode {
                seq: 1,
                t_mono_ns: 1_000_000_000 + 205 * 10_000_000,
                mode: Mode::RampAscent as u8,
                ..Default::default()
            },
        ));
        let (recs, _) = convert_logs(std::slice::from_ref(&log), &opts()).expect("converts");
        let r = &recs[0];
        // Auto takes the operator's choice: none before cycle 205, RA from it on.
        assert_eq!(r.mode[204 - 10], Mode::Unknown as u8);
        assert_eq!(r.mode[205 - 10], Mode::RampAscent as u8);
        let mut o = opts();
        o.modes = ModeSource::Truth;
        let (recs, _) = convert_logs(std::slice::from_ref(&log), &o).expect("converts");
        assert!(recs[0].mode.iter().all(|&m| m == Mode::LevelWalk as u8));
        o.modes = ModeSource::File(vec![(0.0, Mode::StairAscent), (1.0, Mode::Standing)]);
        let (recs, _) = convert_logs(std::slice::from_ref(&log), &o).expect("converts");
        assert_eq!(recs[0].mode[99 - 10], Mode::StairAscent as u8);
        assert_eq!(recs[0].mode[100 - 10], Mode::Standing as u8);

        // A leg: no truth. Without choices the modes must be given; truth is refused; the
        // stance column is the phase machine's.
        let mut leg = session(400);
        for f in &mut leg.frames {
            f.msg.valid = 0;
            f.msg.truth = Default::default();
        }
        let e = convert_logs(std::slice::from_ref(&leg), &opts()).expect_err("no modes");
        assert!(format!("{e}").contains("--modes FILE"), "{e}");
        o.modes = ModeSource::Truth;
        let e = convert_logs(std::slice::from_ref(&leg), &o).expect_err("no truth");
        assert!(format!("{e}").contains("not simulated"), "{e}");
        o.modes = ModeSource::File(vec![(0.0, Mode::LevelWalk)]);
        let (recs, _) = convert_logs(std::slice::from_ref(&leg), &o).expect("converts");
        let r = &recs[0];
        assert!((0..r.len()).all(|i| r.stance[i] == u8::from(r.phase[i] == Phase::Stance as u8)));
        assert!(r.stance.contains(&0) && r.stance.contains(&1));
        let mut bad = opts();
        bad.mass_kg = 0.0;
        assert!(convert_logs(&[leg], &bad).is_err());
    }
}
