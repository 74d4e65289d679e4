//! The fault matrix: every fault in both phases over many runs, aggregated and reported.

use std::path::PathBuf;
use std::time::Duration;

use osl_config::RtConfig;
use serde::Serialize;

use crate::catalogue::{Fault, GaitPhase};
use crate::evaluation::{EvalParams, RunResult};
use crate::harness::Harness;
use crate::observer::Observer;
use crate::stack::{StackRun, faults_config, infer_names};

/// p50 and max of a set of milliseconds (null when empty).
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Stat {
    /// Median.
    pub p50: Option<f64>,
    /// Maximum.
    pub max: Option<f64>,
}

impl Stat {
    /// Of `v`.
    pub fn of(v: &[f64]) -> Stat {
        if v.is_empty() {
            return Stat::default();
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let r = |x: f64| (x * 100.0).round() / 100.0;
        Stat {
            p50: Some(r(s[(s.len() - 1) / 2])),
            max: Some(r(s[s.len() - 1])),
        }
    }
}

/// One row of the matrix: a fault in one phase over all its runs.
#[derive(Debug, Clone, Serialize)]
pub struct MatrixRow {
    /// Fault name.
    pub fault: &'static str,
    /// Phase.
    pub phase: GaitPhase,
    /// Runs.
    pub runs: usize,
    /// Runs in which the fault was detected.
    pub detected: usize,
    /// Detection latency.
    pub detect_ms: Stat,
    /// Time to the safe law.
    pub safe_ms: Stat,
    /// Safe law after the missed deadline.
    pub safe_after_deadline_ms: Stat,
    /// Unsafe commands applied, all runs.
    pub unsafe_commands: u32,
    /// Plausible-looking corrupted commands or frames applied before detection, all runs.
    pub applied_before_detection: u32,
    /// Largest torque step at the switch, Nm.
    pub max_torque_step_nm: Option<f64>,
    /// Falls, all runs.
    pub falls: u32,
    /// Runs that returned to ACTIVE with policy commands applied.
    pub recovered: usize,
    /// Time until then.
    pub recover_ms: Stat,
    /// Runs in which the supervisor went SAFE or FAULT.
    pub supervisor_safe: usize,
    /// Runs in which the hot standby answered the live channel's missed cycles.
    pub standby: usize,
}

impl MatrixRow {
    /// Aggregates `runs` (all of one fault and phase).
    pub fn of(fault: Fault, phase: GaitPhase, runs: &[RunResult]) -> MatrixRow {
        let v = |f: fn(&RunResult) -> Option<f64>| runs.iter().filter_map(f).collect::<Vec<_>>();
        MatrixRow {
            fault: fault.name(),
            phase,
            runs: runs.len(),
            detected: runs.iter().filter(|r| r.detected).count(),
            detect_ms: Stat::of(&v(|r| r.detect_ms)),
            safe_ms: Stat::of(&v(|r| r.safe_ms)),
            safe_after_deadline_ms: Stat::of(&v(|r| r.safe_after_deadline_ms)),
            unsafe_commands: runs.iter().map(|r| r.unsafe_commands).sum(),
            applied_before_detection: runs.iter().map(|r| r.applied_before_detection).sum(),
            max_torque_step_nm: v(|r| r.max_torque_step_nm)
                .into_iter()
                .reduce(f64::max)
                .map(|x| (x * 10.0).round() / 10.0),
            falls: runs.iter().map(|r| r.falls).sum(),
            recovered: runs.iter().filter(|r| r.recovered).count(),
            recover_ms: Stat::of(&v(|r| r.recover_ms)),
            supervisor_safe: runs.iter().filter(|r| r.supervisor_safe).count(),
            standby: runs.iter().filter(|r| r.standby).count(),
        }
    }
}

/// What `osl-fault matrix` runs.
pub struct MatrixOptions {
    /// The deployment config (hooks are enabled in a derived copy).
    pub config: PathBuf,
    /// osl-supervisor's executable.
    pub supervisor: PathBuf,
    /// Runs per fault and phase.
    pub runs: usize,
    /// Faults (all when empty).
    pub faults: Vec<Fault>,
    /// Seed of the injection points.
    pub seed: u64,
    /// Stack prefix (a private one per stack is derived from it).
    pub prefix: String,
}

/// Runs the matrix; `progress` gets one line per run.
pub fn matrix(
    o: &MatrixOptions,
    mut progress: impl FnMut(&RunResult),
) -> anyhow::Result<Vec<MatrixRow>> {
    use rand::SeedableRng;
    let dir = tempfile::tempdir()?;
    let cfg_path = faults_config(&o.config, dir.path())?;
    let cfg = RtConfig::load(&cfg_path)?;
    let params = EvalParams::of(&cfg);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(o.seed);
    let faults = if o.faults.is_empty() {
        Fault::all()
    } else {
        o.faults.clone()
    };
    let mut rows = Vec::new();
    for (fi, fault) in faults.iter().enumerate() {
        for (pi, phase) in [GaitPhase::Stance, GaitPhase::Swing]
            .into_iter()
            .enumerate()
        {
            let mut results = Vec::new();
            let mut k = 0;
            while results.len() < o.runs {
                let prefix = format!("{}{}x{}x{}", o.prefix, fi, pi, k);
                k += 1;
                let mut stack = StackRun::start(&o.supervisor, &cfg_path, &prefix)?;
                let mut obs = Observer::open(&prefix)?;
                let mut h = Harness {
                    stack: &mut stack,
                    obs: &mut obs,
                    params,
                    observe: Duration::from_secs(4),
                    infer_names: infer_names(&cfg),
                };
                for _ in 0..fault.runs_per_stack().min(o.runs - results.len()) {
                    let r = h.inject(*fault, phase, &mut rng)?;
                    progress(&r);
                    results.push(r);
                }
                drop(obs);
                stack.stop();
            }
            rows.push(MatrixRow::of(*fault, phase, &results));
        }
    }
    Ok(rows)
}

/// The matrix as `osl-fault-matrix/1` JSON.
pub fn matrix_json(rows: &[MatrixRow], command: &str) -> serde_json::Value {
    serde_json::json!({
        "schema": "osl-fault-matrix/1",
        "command": command,
        "results": rows,
    })
}

/// The matrix as a markdown table.
pub fn matrix_markdown(rows: &[MatrixRow], command: &str) -> String {
    let f = |s: &Stat| match (s.p50, s.max) {
        (Some(a), Some(b)) => format!("{a} / {b}"),
        _ => "–".into(),
    };
    let mut s = String::new();
    s += "# Fault matrix\n\n";
    s += &format!("Made with `{command}`.\n\n");
    s += "Times in ms from the injection (p50 / max over the runs). *safe after deadline*: when \
          the first safe-law cycle reached the actuators, relative to the command deadline of its \
          frame (negative: refused before the deadline). *unsafe*: corrupted commands or frames \
          that broke a gate rule and were applied anyway. *before det.*: plausible-looking \
          corrupted ones applied before a detector fired (frozen commands within a gait phase, \
          the first cycles of stuck sensors). *step*: largest torque change between consecutive \
          cycles around the switch to the safe law. *standby*: runs in which the hot standby's commands \
          answered the cycles the live inference channel missed (no safe law, the system stays \
          ACTIVE). *recovered*: policy commands applied again (the live channel's, or the \
          standby's).\n\n";
    s += "| fault | phase | runs | detected | detect ms | safe law ms | safe after deadline ms | unsafe | before det. | step Nm | falls | supervisor SAFE | standby | recovered | recover ms |\n";
    s += "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.fault,
            r.phase.name(),
            r.runs,
            r.detected,
            f(&r.detect_ms),
            f(&r.safe_ms),
            f(&r.safe_after_deadline_ms),
            r.unsafe_commands,
            r.applied_before_detection,
            r.max_torque_step_nm.map_or("–".into(), |v| format!("{v}")),
            r.falls,
            r.supervisor_safe,
            r.standby,
            r.recovered,
            f(&r.recover_ms),
        );
    }
    s
}
