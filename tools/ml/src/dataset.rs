//! The demonstration dataset: simulated subjects walking every mode under the impedance
//! controller, recorded at 100 Hz with the labels both networks learn.
//!
//! # Layout (`demos.parquet`)
//!
//! One Parquet file, one row group per subject (per trial for a converted recording,
//! [`crate::from_mcap`]), rows in time order (one row = one 10 ms sample), every column
//! `REQUIRED`; the last [`SWING_HORIZON`] samples of each recording are dropped so every row
//! carries all of its labels. The columns, their units and the metadata are documented for users
//! in `docs/dataset.md`; their order here is [`INT_COLUMNS`] then [`float_columns`] ([`col`]).

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, bail, ensure};
use osl_backends::SimBackend;
use osl_config::RtConfig;
use osl_control::impedance::{ImpedanceController, ImpedanceParams};
use osl_control::tcn_law::phase::PhaseMachine;
use osl_loop::{ClosedLoop, config_for};
use osl_msgs::{CHANNEL_NAMES, Mode, N_CHANNELS, SWING_HORIZON, SensorFrame, THIGH_TILT_NAME};
use osl_policy::ImpedancePolicy;
use osl_sim::{Circuit, Lead, Segment, SegmentLength, SubjectParams};
use parquet::basic::Compression;
use parquet::column::reader::{ColumnReader, ColumnReaderImpl};
use parquet::column::writer::ColumnWriter;
use parquet::data_type::DataType;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::parser::parse_message_type;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Schema name and version written into the file's metadata and checked on reading.
pub const SCHEMA: &str = "osl-demos/4";

/// The previous schema, still read: the same without the `trial` column (its trials are 0).
pub const SCHEMA_V3: &str = "osl-demos/3";

/// Stance label lead in samples (10 ms): none. The demonstrator's command for a frame is
/// applied in that frame's cycle, and so is the network's; a label taken later makes the network
/// push off early (docs/judge.md). The paper's 40 ms compensates its hardware's sensor and
/// control latency, which the simulated leg's demonstrations already contain.
pub const STANCE_LEAD: usize = 0;

/// Names of the integer columns, in file order.
pub const INT_COLUMNS: [&str; 7] = [
    "subject",
    "trial",
    "t",
    "mode",
    "stance",
    "phase",
    "near_fall",
];

/// Samples on each side of a fall that `near_fall` marks (1 s).
pub const FALL_MARGIN: usize = 100;

/// Index of each float column in [`Recording::cols`].
pub mod col {
    use super::N_CHANNELS;
    /// Gait phase of the stride, [0, 1).
    pub const GAIT_PHASE: usize = 0;
    /// Walking speed, m/s.
    pub const SPEED: usize = 1;
    /// Ramp grade (deg) or stair height (m).
    pub const TERRAIN: usize = 2;
    /// First of the 28 model channels.
    pub const CH0: usize = 3;
    /// Thigh tilt (swing model's 29th input).
    pub const THIGH_TILT: usize = CH0 + N_CHANNELS;
    /// Raw axial load.
    pub const AXIAL_LOAD: usize = THIGH_TILT + 1;
    /// True knee angle.
    pub const KNEE_TRUE: usize = AXIAL_LOAD + 1;
    /// True ankle angle.
    pub const ANKLE_TRUE: usize = KNEE_TRUE + 1;
    /// Delivered knee torque, Nm/kg.
    pub const TAU_KNEE: usize = ANKLE_TRUE + 1;
    /// Delivered ankle torque, Nm/kg.
    pub const TAU_ANKLE: usize = TAU_KNEE + 1;
    /// Stance label, knee.
    pub const Y_KNEE_TAU: usize = TAU_ANKLE + 1;
    /// Stance label, ankle.
    pub const Y_ANKLE_TAU: usize = Y_KNEE_TAU + 1;
    /// First swing label (knee +10 ms); knee 1..30 then ankle 1..30.
    pub const Y_POS0: usize = Y_ANKLE_TAU + 1;
    /// Number of float columns.
    pub const COUNT: usize = Y_POS0 + 2 * osl_msgs::SWING_HORIZON;
}

/// The float column names, in file order (index = [`col`] constant).
pub fn float_columns() -> Vec<String> {
    let mut v: Vec<String> = ["gait_phase", "speed_mps", "terrain"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    v.extend(CHANNEL_NAMES.iter().map(|s| s.to_string()));
    v.push(THIGH_TILT_NAME.to_string());
    for s in [
        "axial_load_n",
        "knee_pos_true",
        "ankle_pos_true",
        "tau_knee",
        "tau_ankle",
        "y_knee_tau_lead",
        "y_ankle_tau_lead",
    ] {
        v.push(s.to_string());
    }
    for joint in ["knee", "ankle"] {
        for k in 1..=SWING_HORIZON {
            v.push(format!("y_{joint}_pos_{:03}ms", k * 10));
        }
    }
    debug_assert_eq!(v.len(), col::COUNT);
    v
}

/// What is known about one recorded subject besides the samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SubjectInfo {
    /// Subject id.
    pub id: u8,
    /// Body mass, kg.
    pub mass_kg: f32,
    /// Height, m.
    pub height_m: f32,
    /// Cadence, loading and step-length scales of the simulated person.
    pub cadence_scale: f32,
    /// See [`SubjectParams::loading_scale`].
    pub loading_scale: f32,
    /// See [`SubjectParams::step_length_scale`].
    pub step_length_scale: f32,
    /// Completed prosthetic strides per mode, in `osl_msgs::Mode` order (index = wire value).
    pub strides: [u32; 7],
    /// Falls the simulator counted (must be 0 for a usable demonstration).
    pub falls: u32,
    /// Falls per mode (index = `osl_msgs::Mode` wire value).
    #[serde(default)]
    pub falls_per_mode: [u32; 7],
    /// Steady strides the gait judge scored per mode (index = `osl_msgs::Mode` wire value; see
    /// `osl_sim::StrideScore::steady`).
    #[serde(default)]
    pub steady: [u32; 7],
    /// Of those, the strides that walk well (inside every band of the judge).
    #[serde(default)]
    pub steady_walks_well: [u32; 7],
    /// 0 for a demonstration (the impedance controller drove the leg); `k` ≥ 1 for the `k`-th
    /// round of on-policy data (the TCN policy drove, the labels are the demonstrator's torque at
    /// the visited states, see [`crate::dagger`]); only stance trains on those.
    #[serde(default)]
    pub on_policy_round: u8,
    /// Trial of a converted recording (1, 2, … per subject: one consecutive stretch of
    /// demonstrations each, [`crate::from_mcap`]); 0 for the simulator's demonstrations.
    #[serde(default)]
    pub trial: u32,
    /// `seq` of a converted trial's first row in its recording (rows follow one per cycle); 0
    /// for the simulator's demonstrations.
    #[serde(default)]
    pub first_seq: u64,
}

/// One subject's recording, column-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    /// The subject.
    pub info: SubjectInfo,
    /// `mode` column.
    pub mode: Vec<u8>,
    /// `stance` column (truth).
    pub stance: Vec<u8>,
    /// `phase` column (load phase machine; 0 stance, 1 swing).
    pub phase: Vec<u8>,
    /// `near_fall` column.
    pub near_fall: Vec<u8>,
    /// Float columns, indexed by [`col`].
    pub cols: Vec<Vec<f32>>,
}

impl Recording {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.mode.len()
    }

    /// Whether the recording has no samples.
    pub fn is_empty(&self) -> bool {
        self.mode.is_empty()
    }
}

/// How to generate the dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct GenConfig {
    /// Seed of subjects, circuits and sensor noise.
    pub seed: u64,
    /// Number of subjects (ids 1..=n).
    pub subjects: u8,
    /// Walking strides to record per subject (all modes together).
    pub strides_per_subject: u32,
    /// The deployment the subjects walk with: its control cycle (sensor checks, frozen-command
    /// detector, gate), its impedance tables (the demonstrator), the TCN law's phase thresholds
    /// (for the `phase` column) and `[sim]`'s noise, sensor model and trip rule (`[sim] seed` is
    /// not used: `seed` above is).
    pub rt: RtConfig,
    /// Each subject's own demonstrator tables, by id (a clinician's tuning for that person,
    /// [`load_subject_tables`]); a subject without an entry walks with `rt`'s tables.
    pub subject_tables: BTreeMap<u8, ImpedanceParams>,
}

impl GenConfig {
    /// The demonstrator's tables for subject `id`: its own, else the deployment's.
    pub fn demonstrator(&self, id: u8) -> &ImpedanceParams {
        self.subject_tables.get(&id).unwrap_or(&self.rt.impedance)
    }
}

/// File of subject `id`'s demonstrator tables in a directory of them.
pub fn subject_tables_file(dir: &Path, id: u8) -> std::path::PathBuf {
    dir.join(format!("subject-{id:02}.toml"))
}

/// A `--subject-tables` argument: clap's own path parser refuses the empty value that
/// [`load_subject_tables`] takes as "none".
pub fn path_or_empty(s: &str) -> Result<std::path::PathBuf, std::convert::Infallible> {
    Ok(std::path::PathBuf::from(s))
}

/// Reads subject `ids`' demonstrator tables from `dir` (`subject-NN.toml`, as
/// `osl-analyze calibrate --per-subject` writes them): each is an rt-config that `extends` the
/// deployment's and overrides its `[impedance.<mode>]` tables, loaded and range-checked like any
/// rt-config; only its `[impedance]` is used. A missing or invalid file is an error naming it.
/// An empty `dir` names none: every subject walks with the deployment's tables.
pub fn load_subject_tables(
    dir: &Path,
    ids: &[u8],
) -> anyhow::Result<BTreeMap<u8, ImpedanceParams>> {
    if dir.as_os_str().is_empty() {
        return Ok(BTreeMap::new());
    }
    ensure!(
        dir.is_dir(),
        "{}: no directory of per-subject demonstrator tables (write them with `osl-analyze \
         calibrate --per-subject {}`)",
        dir.display(),
        dir.display()
    );
    ids.iter()
        .map(|&id| {
            let f = subject_tables_file(dir, id);
            let c = RtConfig::load(&f)
                .with_context(|| format!("subject {id}'s demonstrator tables ({})", f.display()))?;
            Ok((id, c.impedance))
        })
        .collect()
}

/// A subject's walking circuit: level walking at varied speeds between ramps and stairs, so
/// that every mode is entered from and left to level walking many times.
///
/// Stairs are always ascended with the intact side leading and descended with the prosthetic
/// side leading, as in the paper's training data; the other leading limbs are left for the
/// evaluation.
pub fn subject_circuit(seed: u64, id: u8, strides: u32) -> Circuit {
    Circuit::new(subject_segments(seed, id, strides), false)
        .expect("generated segments are within the simulator's ranges")
}

/// The segments of [`subject_circuit`].
fn subject_segments(seed: u64, id: u8, strides: u32) -> Vec<Segment> {
    let mut r = ChaCha8Rng::seed_from_u64(seed ^ (u64::from(id) << 32) ^ 0xD5E3_0C1F);
    let mut segs = vec![Segment::standing(2.0)];
    let mut total = 0u32;
    // Strides are counted on the prosthetic side; segments overshoot the target a little so the
    // recording is cut by the stride count, not by the end of the circuit.
    while total < strides + 40 {
        if r.random_bool(0.15) {
            segs.push(Segment::standing(r.random_range(1.0..=3.0)));
        }
        let n = r.random_range(3..=9);
        segs.push(Segment::level(
            r.random_range(0.4..=0.9),
            SegmentLength::Strides(n),
        ));
        total += n;
        let n = r.random_range(3..=8);
        let seg = match r.random_range(0..4) {
            0 => Segment::ramp_ascent(
                r.random_range(7.8..=12.4),
                r.random_range(0.4..=0.6),
                SegmentLength::Strides(n),
            ),
            1 => Segment::ramp_descent(
                r.random_range(7.8..=12.4),
                r.random_range(0.4..=0.6),
                SegmentLength::Strides(n),
            ),
            2 => Segment::stair_ascent(
                r.random_range(0.102..=0.178),
                SegmentLength::Strides(n),
                Lead::Intact,
            ),
            _ => Segment::stair_descent(
                r.random_range(0.102..=0.178),
                SegmentLength::Strides(n),
                Lead::Prosthetic,
            ),
        };
        segs.push(seg);
        total += n;
    }
    segs.push(Segment::level(0.6, SegmentLength::Strides(3)));
    segs.push(Segment::standing(2.0));
    segs
}

/// Level strides kept before each segment of [`subject_circuit_of`]: the approach the full
/// circuit enters it from.
pub const APPROACH_STRIDES: u32 = 3;

/// The part of subject `id`'s circuit that walks `modes` (see [`subject_circuit`]): every segment
/// of those modes among the circuit's first `strides` walking strides, in order and unchanged
/// (heights, grades, speeds, lead), each entered from the last [`APPROACH_STRIDES`] strides of the
/// level walk before it, as in the full circuit. Without level walking in `modes` this is a
/// fraction of the walk with all of those modes' conditions, which is what tuning a stair or ramp
/// table needs (`osl-analyze calibrate`); with it, the full circuit. Also returns the walking
/// strides the circuit plans.
pub fn subject_circuit_of(seed: u64, id: u8, strides: u32, modes: &[Mode]) -> (Circuit, u32) {
    let all = subject_segments(seed, id, strides);
    let planned = |s: &Segment| match (s.mode, s.length) {
        (Mode::Standing, _) => 0,
        (_, SegmentLength::Strides(n)) => n,
        (_, SegmentLength::Seconds(_)) => unreachable!("the subject circuit counts strides"),
    };
    let segs = if modes.contains(&Mode::LevelWalk) {
        all
    } else {
        let mut segs = vec![all[0]];
        let mut walked = 0u32;
        let mut approach = None;
        for s in &all {
            if walked >= strides {
                break;
            }
            if s.mode == Mode::LevelWalk {
                approach = Some(Segment::level(
                    s.speed_mps,
                    SegmentLength::Strides(planned(s).min(APPROACH_STRIDES)),
                ));
            } else if modes.contains(&s.mode) {
                segs.extend(approach.take());
                segs.push(*s);
            }
            walked += planned(s);
        }
        segs.extend_from_slice(&all[all.len() - 2..]);
        segs
    };
    let n = segs.iter().map(planned).sum();
    (
        Circuit::new(segs, false).expect("generated segments are within the simulator's ranges"),
        n,
    )
}

/// Simulates and records one subject walking with the impedance demonstrator through the
/// deployment's control cycle ([`ClosedLoop`]: the leg's own checks and gate, as on a leg).
/// `progress` is called with the stride count as it grows.
pub fn record_subject(
    cfg: &GenConfig,
    id: u8,
    mut progress: impl FnMut(u32),
) -> anyhow::Result<Recording> {
    let subject = SubjectParams::sample(cfg.seed, id);
    let circuit = subject_circuit(cfg.seed, id, cfg.strides_per_subject);
    let mut rt = config_for(&cfg.rt, &subject);
    if let Some(sim) = rt.sim.as_mut() {
        sim.seed = cfg.seed ^ u64::from(id).wrapping_mul(0x9E37_79B9);
    }
    let mass = subject.mass_kg;
    let demonstrator =
        ImpedancePolicy(ImpedanceController::new(cfg.demonstrator(id).clone(), mass));
    let mut lp = ClosedLoop::new(
        &rt,
        SimBackend::for_subject(&rt, subject, circuit)?,
        Box::new(demonstrator),
        None,
    );
    let mut pm = PhaseMachine::new(rt.phase.thresholds(), mass);
    let mut rec = RecordingBuilder::default();
    // The true angles at the frame's instant are those the previous cycle ended in.
    let js = lp.simulator().joint_state();
    let mut angles = [js[0], js[2]];
    let (mut falls, mut t, mut last_reported) = (0u32, 0u64, 0u32);
    let max_samples = max_samples(cfg.strides_per_subject);
    while walking(&lp.simulator().stats()) < cfg.strides_per_subject && t < max_samples {
        let tick = lp.step();
        if tick.falls > falls {
            falls = tick.falls;
            rec.fall();
        }
        let frame = lp.frame();
        let ph = pm.step(frame.axial_load_n, frame.t_mono_ns);
        rec.push(frame, ph as u8, angles, tick.tau_nm.map(|x| x / mass));
        angles = tick.angles_rad;
        t += 1;
        let w = walking(&lp.simulator().stats());
        if w != last_reported {
            last_reported = w;
            progress(w);
        }
    }
    let sim = lp.simulator();
    let info = SubjectInfo::of(id, &subject, &sim.stats(), sim.scorecard(), 0);
    // Labels are later samples of the same recording: the delivered torque STANCE_LEAD on.
    Ok(rec.finish(info, None, FALL_MARGIN))
}

/// Completed walking strides (every mode but standing) in `s`.
pub fn walking(s: &osl_sim::SimStats) -> u32 {
    Mode::WALKING.iter().map(|m| s.strides[*m as usize]).sum()
}

/// Hard stop of a recording of `strides` strides, in samples, in case a circuit ends early:
/// twice the time the strides would take at 1 Hz.
pub fn max_samples(strides: u32) -> u64 {
    u64::from(strides) * 200 + 10_000
}

/// A recording as it is simulated, one sample at a time; [`finish`](Self::finish) attaches the
/// labels. Shared by the demonstrations and the on-policy rounds ([`crate::dagger`]) so both
/// have exactly the same columns and label alignment.
#[derive(Debug, Default)]
pub struct RecordingBuilder {
    mode: Vec<u8>,
    stance: Vec<u8>,
    phase: Vec<u8>,
    cols: Vec<Vec<f32>>,
    fall_at: Vec<usize>,
    swing_labels: Vec<(usize, SwingLabels)>,
}

/// One sample's swing labels: knee then ankle angle 1..[`SWING_HORIZON`] samples later, rad.
pub type SwingLabels = [[f32; SWING_HORIZON]; 2];

impl RecordingBuilder {
    /// Appends the sample of `frame`: `phase` from the load-cell phase machine, the true knee
    /// and ankle angles at the frame's instant, and the delivered torque answering it (Nm/kg).
    pub fn push(&mut self, frame: &SensorFrame, phase: u8, true_angles: [f32; 2], tau: [f32; 2]) {
        if self.cols.is_empty() {
            self.cols = vec![Vec::new(); col::COUNT];
        }
        let cols = &mut self.cols;
        self.mode.push(frame.truth.mode);
        self.stance.push(frame.truth.stance);
        self.phase.push(phase);
        cols[col::GAIT_PHASE].push(frame.truth.gait_phase);
        cols[col::SPEED].push(frame.truth.speed_mps);
        cols[col::TERRAIN].push(frame.truth.terrain);
        for c in 0..N_CHANNELS {
            cols[col::CH0 + c].push(frame.channels[c]);
        }
        cols[col::THIGH_TILT].push(frame.thigh_tilt_rad);
        cols[col::AXIAL_LOAD].push(frame.axial_load_n);
        cols[col::KNEE_TRUE].push(true_angles[0]);
        cols[col::ANKLE_TRUE].push(true_angles[1]);
        cols[col::TAU_KNEE].push(tau[0]);
        cols[col::TAU_ANKLE].push(tau[1]);
    }

    /// Replaces the swing labels of the sample just pushed (instead of the true angles that
    /// followed it: the on-policy rounds label with the demonstrator's counterfactual
    /// trajectory, [`crate::dagger`]).
    pub fn set_swing_labels(&mut self, labels: SwingLabels) {
        if let Some(i) = self.mode.len().checked_sub(1) {
            self.swing_labels.push((i, labels));
        }
    }

    /// A fall happened at the next sample to be pushed.
    pub fn fall(&mut self) {
        self.fall_at.push(self.mode.len());
    }

    /// Samples pushed so far.
    pub fn len(&self) -> usize {
        self.mode.len()
    }

    /// Whether nothing was pushed.
    pub fn is_empty(&self) -> bool {
        self.mode.is_empty()
    }

    /// The recording: stance labels are `stance_torque` (knee, ankle, Nm/kg, one per sample;
    /// the delivered torque when `None`) [`STANCE_LEAD`] samples later, swing labels the true
    /// angles 1..[`SWING_HORIZON`] samples later unless [`set_swing_labels`](Self::set_swing_labels)
    /// replaced them; `near_fall` marks `before` samples before each
    /// fall and [`FALL_MARGIN`] after it; the last [`SWING_HORIZON`] samples, which lack labels,
    /// are cut.
    pub fn finish(
        mut self,
        info: SubjectInfo,
        stance_torque: Option<[Vec<f32>; 2]>,
        before: usize,
    ) -> Recording {
        if self.cols.is_empty() {
            self.cols = vec![Vec::new(); col::COUNT];
        }
        let cols = &mut self.cols;
        let n = self.mode.len().saturating_sub(SWING_HORIZON);
        let mut near_fall = vec![0u8; n];
        for &t in &self.fall_at {
            for v in near_fall
                .iter_mut()
                .take((t + FALL_MARGIN + 1).min(n))
                .skip(t.saturating_sub(before))
            {
                *v = 1;
            }
        }
        let [tk, ta] = stance_torque
            .unwrap_or_else(|| [cols[col::TAU_KNEE].clone(), cols[col::TAU_ANKLE].clone()]);
        for i in 0..n {
            cols[col::Y_KNEE_TAU].push(tk[i + STANCE_LEAD]);
            cols[col::Y_ANKLE_TAU].push(ta[i + STANCE_LEAD]);
            for k in 1..=SWING_HORIZON {
                let v = cols[col::KNEE_TRUE][i + k];
                cols[col::Y_POS0 + k - 1].push(v);
                let v = cols[col::ANKLE_TRUE][i + k];
                cols[col::Y_POS0 + SWING_HORIZON + k - 1].push(v);
            }
        }
        for c in cols.iter_mut() {
            c.truncate(n);
        }
        for (i, l) in self.swing_labels.iter().filter(|(i, _)| *i < n) {
            for (j, joint) in l.iter().enumerate() {
                for (k, v) in joint.iter().enumerate() {
                    cols[col::Y_POS0 + j * SWING_HORIZON + k][*i] = *v;
                }
            }
        }
        self.mode.truncate(n);
        self.stance.truncate(n);
        self.phase.truncate(n);
        Recording {
            info,
            mode: self.mode,
            stance: self.stance,
            phase: self.phase,
            near_fall,
            cols: self.cols,
        }
    }
}

impl SubjectInfo {
    /// A demonstration subject of `mass_kg`, 1.7 m tall, with every scale 1 and nothing
    /// counted yet (tests).
    #[cfg(test)]
    pub(crate) fn unscaled(id: u8, mass_kg: f32) -> Self {
        SubjectInfo {
            id,
            mass_kg,
            height_m: 1.7,
            cadence_scale: 1.0,
            loading_scale: 1.0,
            step_length_scale: 1.0,
            strides: [0; 7],
            falls: 0,
            falls_per_mode: [0; 7],
            steady: [0; 7],
            steady_walks_well: [0; 7],
            on_policy_round: 0,
            trial: 0,
            first_seq: 0,
        }
    }

    /// The record of `subject` (id `id`) after a simulation that ended with `stats` and the
    /// judge's `card`; `round` 0 for a demonstration.
    pub fn of(
        id: u8,
        subject: &SubjectParams,
        stats: &osl_sim::SimStats,
        card: &osl_sim::Scorecard,
        round: u8,
    ) -> Self {
        SubjectInfo {
            steady: card.per_mode.map(|m| m.steady),
            steady_walks_well: card.per_mode.map(|m| m.steady_walks_well),
            id,
            mass_kg: subject.mass_kg,
            height_m: subject.height_m,
            cadence_scale: subject.cadence_scale,
            loading_scale: subject.loading_scale,
            step_length_scale: subject.step_length_scale,
            strides: stats.strides,
            falls: stats.falls,
            falls_per_mode: stats.falls_per_mode,
            on_policy_round: round,
            trial: 0,
            first_seq: 0,
        }
    }
}

/// The Parquet schema; `v3` without the `trial` column.
fn message_type(v3: bool) -> String {
    let mut s = String::from("message osl_demos {\n");
    for c in INT_COLUMNS.iter().filter(|c| !(v3 && **c == "trial")) {
        s.push_str(&format!("  REQUIRED INT32 {c};\n"));
    }
    for c in float_columns() {
        s.push_str(&format!("  REQUIRED FLOAT {c};\n"));
    }
    s.push('}');
    s
}

/// Writes the recordings as one Parquet file (one row group per recording: a subject, or a
/// trial of a converted recording).
pub fn write_parquet(path: &Path, recs: &[Recording]) -> anyhow::Result<()> {
    write_schema(path, recs, false)
}

/// [`write_parquet`] in the current schema, or in [`SCHEMA_V3`] (the reader's tests).
fn write_schema(path: &Path, recs: &[Recording], v3: bool) -> anyhow::Result<()> {
    let schema = Arc::new(parse_message_type(&message_type(v3))?);
    let infos: Vec<&SubjectInfo> = recs.iter().map(|r| &r.info).collect();
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_key_value_metadata(Some(vec![
            KeyValue::new(
                "osl.dataset".to_string(),
                if v3 { SCHEMA_V3 } else { SCHEMA }.to_string(),
            ),
            KeyValue::new("osl.subjects".to_string(), serde_json::to_string(&infos)?),
        ]))
        .build();
    // Written to a temporary name first so a crash never leaves a truncated file under the real one.
    let tmp = path.with_extension("parquet.tmp");
    let file = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let mut w = SerializedFileWriter::new(file, schema, Arc::new(props))?;
    for rec in recs {
        let mut rg = w.next_row_group()?;
        let n = rec.len();
        let trial = i32::try_from(rec.info.trial).context("trial number past i32")?;
        let mut ints: Vec<Vec<i32>> = vec![
            vec![i32::from(rec.info.id); n],
            vec![trial; n],
            (0..n as i32).collect(),
            rec.mode.iter().map(|&v| i32::from(v)).collect(),
            rec.stance.iter().map(|&v| i32::from(v)).collect(),
            rec.phase.iter().map(|&v| i32::from(v)).collect(),
            rec.near_fall.iter().map(|&v| i32::from(v)).collect(),
        ];
        if v3 {
            ints.remove(1);
        }
        let n_ints = ints.len();
        let mut idx = 0usize;
        while let Some(mut cw) = rg.next_column()? {
            match cw.untyped() {
                ColumnWriter::Int32ColumnWriter(c) => {
                    c.write_batch(&ints[idx], None, None)?;
                }
                ColumnWriter::FloatColumnWriter(c) => {
                    c.write_batch(&rec.cols[idx - n_ints], None, None)?;
                }
                _ => bail!("unexpected column type in schema"),
            }
            cw.close()?;
            idx += 1;
        }
        rg.close()?;
    }
    w.close()?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

/// Reads up to `n` values of one `REQUIRED` column chunk, stopping early when the chunk runs
/// out; the caller checks the count. One loop for the INT32 and FLOAT columns alike, so both
/// read the row group the same way.
fn read_required_column<T: DataType>(
    r: &mut ColumnReaderImpl<T>,
    n: usize,
) -> parquet::errors::Result<Vec<T::T>> {
    let mut v = Vec::with_capacity(n);
    while v.len() < n {
        let (recs, _, _) = r.read_records(n - v.len(), None, None, &mut v)?;
        if recs == 0 {
            break;
        }
    }
    Ok(v)
}

/// Reads a dataset written by [`write_parquet`], checking schema name, column names and types,
/// row counts and that every float is finite. Errors name the file and what is wrong.
pub fn read_parquet(path: &Path) -> anyhow::Result<Vec<Recording>> {
    let ctx = || format!("dataset {}", path.display());
    let file = File::open(path).with_context(ctx)?;
    let reader = SerializedFileReader::new(file)
        .with_context(|| format!("{}: not a readable Parquet file", ctx()))?;
    let meta = reader.metadata();
    let kv = meta.file_metadata().key_value_metadata();
    let get = |k: &str| {
        kv.and_then(|v| v.iter().find(|e| e.key == k))
            .and_then(|e| e.value.clone())
    };
    let schema = get("osl.dataset").unwrap_or_default();
    ensure!(
        schema == SCHEMA || schema == SCHEMA_V3,
        "{}: metadata `osl.dataset` is {schema:?}, expected {SCHEMA:?} (or {SCHEMA_V3:?})",
        ctx()
    );
    let v3 = schema == SCHEMA_V3;
    let infos: Vec<SubjectInfo> = serde_json::from_str(&get("osl.subjects").unwrap_or_default())
        .with_context(|| format!("{}: metadata `osl.subjects` is not valid", ctx()))?;
    let int_columns: Vec<&str> = INT_COLUMNS
        .iter()
        .copied()
        .filter(|c| !(v3 && *c == "trial"))
        .collect();
    let names: Vec<String> = int_columns
        .iter()
        .map(|s| s.to_string())
        .chain(float_columns())
        .collect();
    let descr = meta.file_metadata().schema_descr();
    ensure!(
        descr.num_columns() == names.len(),
        "{}: {} columns, expected {}",
        ctx(),
        descr.num_columns(),
        names.len()
    );
    for (i, n) in names.iter().enumerate() {
        ensure!(
            descr.column(i).name() == n,
            "{}: column {i} is `{}`, expected `{n}`",
            ctx(),
            descr.column(i).name()
        );
    }
    ensure!(
        meta.num_row_groups() == infos.len(),
        "{}: {} row groups but {} subjects in metadata",
        ctx(),
        meta.num_row_groups(),
        infos.len()
    );
    let mut recs = Vec::with_capacity(infos.len());
    for (g, info) in infos.into_iter().enumerate() {
        let rg = reader
            .get_row_group(g)
            .with_context(|| format!("{}: row group {g}", ctx()))?;
        let n = rg.metadata().num_rows() as usize;
        let mut ints: Vec<Vec<i32>> = Vec::new();
        let mut cols: Vec<Vec<f32>> = Vec::new();
        for (i, name) in names.iter().enumerate() {
            let cr = rg
                .get_column_reader(i)
                .with_context(|| format!("{}: row group {g}, column `{name}`", ctx()))?;
            let got = match cr {
                ColumnReader::Int32ColumnReader(mut r) if i < int_columns.len() => {
                    let v = read_required_column(&mut r, n).with_context(|| {
                        format!("{}: subject {}, column `{name}`", ctx(), info.id)
                    })?;
                    let len = v.len();
                    ints.push(v);
                    len
                }
                ColumnReader::FloatColumnReader(mut r) if i >= int_columns.len() => {
                    let v = read_required_column(&mut r, n).with_context(|| {
                        format!("{}: subject {}, column `{name}`", ctx(), info.id)
                    })?;
                    if let Some(k) = v.iter().position(|x| !x.is_finite()) {
                        bail!(
                            "{}: subject {}, column `{name}`, row {k}: non-finite value {}",
                            ctx(),
                            info.id,
                            v[k]
                        );
                    }
                    let len = v.len();
                    cols.push(v);
                    len
                }
                _ => bail!("{}: column `{name}` has the wrong type", ctx()),
            };
            ensure!(
                got == n,
                "{}: subject {}, column `{name}`: {got} values, row group has {n} rows",
                ctx(),
                info.id
            );
        }
        if v3 {
            // The trials of an old file are 0, as its metadata says.
            ints.insert(1, vec![0; n]);
        }
        let [subject, trial, t, mode, stance, phase, near_fall] = &ints[..] else {
            bail!("{}: row group {g}: integer columns missing", ctx());
        };
        ensure!(
            subject.iter().all(|&s| s == i32::from(info.id)),
            "{}: row group {g}: `subject` column does not match metadata id {}",
            ctx(),
            info.id
        );
        ensure!(
            trial.iter().all(|&s| i64::from(s) == i64::from(info.trial)),
            "{}: row group {g}: `trial` column does not match metadata trial {}",
            ctx(),
            info.trial
        );
        ensure!(
            t.iter().enumerate().all(|(k, &t)| t == k as i32),
            "{}: subject {}: `t` is not consecutive from 0",
            ctx(),
            info.id
        );
        let to_u8 = |v: &[i32], what: &str| -> anyhow::Result<Vec<u8>> {
            v.iter()
                .map(|&x| {
                    u8::try_from(x).map_err(|_| {
                        anyhow::anyhow!("{}: subject {}: `{what}` value {x}", ctx(), info.id)
                    })
                })
                .collect()
        };
        recs.push(Recording {
            mode: to_u8(mode, "mode")?,
            stance: to_u8(stance, "stance")?,
            phase: to_u8(phase, "phase")?,
            near_fall: to_u8(near_fall, "near_fall")?,
            info,
            cols,
        });
    }
    Ok(recs)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(strides: u32) -> GenConfig {
        GenConfig {
            seed: 7,
            subjects: 2,
            strides_per_subject: strides,
            rt: crate::shipped_config(),
            subject_tables: BTreeMap::new(),
        }
    }

    #[test]
    fn the_stair_part_of_a_circuit_has_every_stair_segment_of_the_full_one() {
        let (full, strides) = (subject_circuit(1, 4, 1650), 1650);
        let stairs = [Mode::StairAscent, Mode::StairDescent];
        let (part, planned) = subject_circuit_of(1, 4, strides, &stairs);
        // The full circuit's stair segments that start within its first 1650 strides.
        let mut walked = 0;
        let mut want = Vec::new();
        for s in full.segments() {
            if walked >= strides {
                break;
            }
            if stairs.contains(&s.mode) {
                want.push(*s);
            }
            if let SegmentLength::Strides(n) = s.length
                && s.mode != Mode::Standing
            {
                walked += n;
            }
        }
        let got: Vec<_> = part
            .segments()
            .iter()
            .copied()
            .filter(|s| stairs.contains(&s.mode))
            .collect();
        assert!(want.len() > 20, "a long circuit has many stair segments");
        assert_eq!(got, want, "same stair segments, same heights, same order");
        for (i, s) in part.segments().iter().enumerate() {
            assert!(
                !matches!(s.mode, Mode::RampAscent | Mode::RampDescent),
                "no ramps"
            );
            if stairs.contains(&s.mode) {
                let a = part.segments()[i - 1];
                assert_eq!(a.mode, Mode::LevelWalk, "entered from level walking");
                assert!(matches!(a.length, SegmentLength::Strides(n) if n <= APPROACH_STRIDES));
            }
        }
        // Much shorter than the full walk, and with level walking asked for it is the full walk.
        assert!(planned < strides / 2, "{planned} strides");
        let (same, _) = subject_circuit_of(1, 4, strides, &[Mode::LevelWalk, Mode::StairAscent]);
        assert_eq!(same.segments(), full.segments());
    }

    #[test]
    fn labels_are_shifted_samples_of_the_same_recording() {
        // The dataset's subject 3 with its own demonstrator tables: a walk without falls.
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/subjects");
        let cfg = GenConfig {
            seed: 1,
            subject_tables: load_subject_tables(&dir, &[3]).expect("subject tables"),
            ..cfg(12)
        };
        let rec = record_subject(&cfg, 3, |_| {}).expect("records");
        assert!(rec.len() > 500, "{} samples", rec.len());
        assert_eq!(rec.info.falls, 0);
        for i in [0, 100, rec.len() - 1] {
            // The last label row still has its future samples: the recording was cut before them.
            if i + STANCE_LEAD < rec.len() {
                assert_eq!(
                    rec.cols[col::Y_KNEE_TAU][i],
                    rec.cols[col::TAU_KNEE][i + STANCE_LEAD]
                );
            }
            if i + 30 < rec.len() {
                assert_eq!(
                    rec.cols[col::Y_POS0 + 29][i],
                    rec.cols[col::KNEE_TRUE][i + 30]
                );
                assert_eq!(
                    rec.cols[col::Y_POS0 + SWING_HORIZON][i],
                    rec.cols[col::ANKLE_TRUE][i + 1]
                );
            }
        }
        // The true angles are what the encoders measure, up to sensor noise: the swing labels are
        // joint angles (a velocity here once made the ankle labels knee velocities).
        for (truth, channel) in [
            (col::KNEE_TRUE, col::CH0 + osl_msgs::ch::KNEE_POS),
            (col::ANKLE_TRUE, col::CH0 + osl_msgs::ch::ANKLE_POS),
        ] {
            let worst = rec.cols[truth]
                .iter()
                .zip(&rec.cols[channel])
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(worst < 0.05, "column {truth}: {worst} rad from its encoder");
        }
        // Every mode of the paper appears (12 strides are enough for one pass of the blocks).
        let modes: std::collections::BTreeSet<u8> = rec.mode.iter().copied().collect();
        assert!(modes.contains(&(Mode::LevelWalk as u8)));
        assert!(modes.len() >= 3, "{modes:?}");
    }

    #[test]
    fn subject_tables_extend_the_deployment_and_bad_ones_are_refused_by_name() {
        let dir = tempfile::tempdir().expect("tempdir");
        let base = crate::shipped_config_path();
        let base = base.canonicalize().expect("shipped config");
        let write = |id: u8, body: &str| {
            let text = format!("extends = {:?}\n\n{body}", base.display().to_string());
            std::fs::write(subject_tables_file(dir.path(), id), text).expect("write");
        };
        let missing = load_subject_tables(&dir.path().join("nope"), &[1]).expect_err("no dir");
        assert!(
            format!("{missing:#}").contains("calibrate --per-subject"),
            "{missing:#}"
        );
        write(
            1,
            "[impedance.stair_ascent.early_stance]\nknee = { k = 3.5, b = 0.1, theta_eq_deg = 30.0 }\n",
        );
        let t = load_subject_tables(dir.path(), &[1]).expect("loads");
        let shipped = crate::shipped_config().impedance;
        assert_eq!(t[&1].stair_ascent.early_stance.knee.k, 3.5);
        // Only what the file names changes; the rest is the deployment's.
        assert_eq!(
            t[&1].stair_ascent.early_stance.ankle,
            shipped.stair_ascent.early_stance.ankle
        );
        assert_eq!(t[&1].level_walk, shipped.level_walk);
        let cfg = GenConfig {
            seed: 1,
            subjects: 2,
            strides_per_subject: 10,
            rt: crate::shipped_config(),
            subject_tables: t,
        };
        assert_eq!(cfg.demonstrator(1).stair_ascent.early_stance.knee.k, 3.5);
        assert_eq!(
            cfg.demonstrator(2),
            &shipped,
            "a subject without a file walks the shipped tables"
        );
        // A subject whose file is missing, and one out of range: each error names the file.
        let e = format!(
            "{:#}",
            load_subject_tables(dir.path(), &[1, 2]).expect_err("missing")
        );
        assert!(e.contains("subject-02.toml"), "{e}");
        write(
            3,
            "[impedance.level_walk.swing_flexion]\nknee = { k = -1.0, b = 0.1, theta_eq_deg = 60.0 }\n",
        );
        let e = format!(
            "{:#}",
            load_subject_tables(dir.path(), &[3]).expect_err("range")
        );
        assert!(
            e.contains("subject-03.toml") && e.contains("level_walk"),
            "{e}"
        );
    }

    #[test]
    fn parquet_round_trip_and_corruption_is_refused() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("d.parquet");
        let c = cfg(4);
        let recs: Vec<Recording> = (1..=2)
            .map(|id| record_subject(&c, id, |_| {}).expect("records"))
            .collect();
        write_parquet(&path, &recs).expect("write");
        let back = read_parquet(&path).expect("read");
        assert_eq!(back, recs);

        // A file of the previous schema (no `trial` column) still reads, its trials 0; a
        // `trial` column that contradicts the metadata is refused.
        let old = dir.path().join("v3.parquet");
        write_schema(&old, &recs, true).expect("write v3");
        assert_eq!(read_parquet(&old).expect("read v3"), recs);
        let mut trials = recs.clone();
        trials[1].info.trial = 3;
        write_parquet(&path, &trials).expect("write");
        assert_eq!(read_parquet(&path).expect("read")[1].info.trial, 3);
        let text = std::fs::read(&path).expect("bytes");
        let meta = br#""trial":3"#;
        let at = text
            .windows(meta.len())
            .position(|w| w == meta)
            .expect("the trial in the metadata");
        let mut lie = text.clone();
        lie[at + meta.len() - 1] = b'4';
        std::fs::write(&path, &lie).expect("write");
        let err = format!("{:#}", read_parquet(&path).expect_err("contradiction"));
        assert!(err.contains("`trial` column does not match"), "{err}");

        // Truncate the footer away: the reader must say which file is bad.
        let bytes = std::fs::read(&path).expect("read bytes");
        let bad = dir.path().join("bad.parquet");
        std::fs::write(&bad, &bytes[..bytes.len() / 2]).expect("write bad");
        let err = format!(
            "{:#}",
            read_parquet(&bad).expect_err("truncated file accepted")
        );
        assert!(err.contains("bad.parquet"), "{err}");
        assert!(err.contains("not a readable Parquet file"), "{err}");

        // Flip bytes inside the data pages: either Parquet's decoder or our checks refuse it.
        let mut flipped = bytes.clone();
        for b in flipped[200..4000].iter_mut() {
            *b ^= 0x5A;
        }
        let bad2 = dir.path().join("flipped.parquet");
        std::fs::write(&bad2, &flipped).expect("write flipped");
        let err = format!(
            "{:#}",
            read_parquet(&bad2).expect_err("corrupted data accepted")
        );
        assert!(err.contains("flipped.parquet"), "{err}");
    }
}
