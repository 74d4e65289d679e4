//! The fault matrix: every fault in both phases over many runs, aggregated and reported.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

use osl_config::RtConfig;
use serde::Serialize;

use crate::catalogue::{Fault, GaitPhase};
use crate::evaluation::{EvalParams, RunResult};
use crate::harness::Harness;
use crate::observer::Observer;
use crate::stack::{StackRun, SwapFiles, faults_config, infer_names};
use crate::twin::{GaitRow, gait_markdown};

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
    /// Runs in which hwio refused a command, by the first refusal's verdict (the rule).
    pub refused_by: BTreeMap<&'static str, usize>,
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
    /// Attempts that could not inject (the stack did not get ready, the leg never reached the
    /// phase, ...): each restarted the stack and was retried, none counts as a run.
    pub failed_attempts: usize,
    /// Why they failed (distinct messages).
    pub failures: Vec<String>,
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
            refused_by: runs.iter().filter_map(|r| r.refused_by).fold(
                BTreeMap::new(),
                |mut m, n| {
                    *m.entry(n).or_insert(0) += 1;
                    m
                },
            ),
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
            failed_attempts: 0,
            failures: Vec::new(),
        }
    }
}

/// Consecutive failed attempts after which a cell is given up (reported short of its runs).
pub const MAX_FAILED_IN_A_ROW: usize = 3;

/// One cell (a fault in one phase): `attempt(n)` starts a stack and injects up to `n` times,
/// returning the runs it completed and, if it stopped early, why. Runs already in `done` (a
/// resumed results file) count; a failed attempt is recorded and retried on a fresh stack until
/// `runs` are done or [`MAX_FAILED_IN_A_ROW`] attempts in a row made no run.
pub fn run_cell(
    runs: usize,
    mut done: Vec<RunResult>,
    mut attempt: impl FnMut(usize) -> (Vec<RunResult>, Option<String>),
) -> (Vec<RunResult>, Vec<String>) {
    let mut failures = Vec::new();
    let mut in_a_row = 0;
    while done.len() < runs && in_a_row < MAX_FAILED_IN_A_ROW {
        let (got, err) = attempt(runs - done.len());
        in_a_row = if got.is_empty() { in_a_row + 1 } else { 0 };
        done.extend(got);
        if let Some(e) = err {
            failures.push(e);
        }
    }
    (done, failures)
}

/// The matrix's results file: one JSON line per completed run (`{"run": ...}`) or failed
/// attempt (`{"failed": {"fault", "phase", "error"}}`), appended as each ends, so an interrupted
/// matrix resumes where it stopped.
pub struct ResultsFile {
    file: Option<std::fs::File>,
}

impl ResultsFile {
    /// Opens (creating) `path`, and returns the runs and failed attempts it already holds per
    /// (fault, phase). A line that does not parse is an error naming the file and line.
    #[allow(clippy::type_complexity)]
    pub fn open(
        path: Option<&std::path::Path>,
    ) -> anyhow::Result<(
        ResultsFile,
        BTreeMap<(&'static str, &'static str), (Vec<RunResult>, Vec<String>)>,
    )> {
        use anyhow::Context;
        let mut prior: BTreeMap<_, (Vec<RunResult>, Vec<String>)> = BTreeMap::new();
        let Some(path) = path else {
            return Ok((ResultsFile { file: None }, prior));
        };
        if path.exists() {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            for (i, line) in text
                .lines()
                .enumerate()
                .filter(|(_, l)| !l.trim().is_empty())
            {
                let at = || format!("{} line {}", path.display(), i + 1);
                let v: serde_json::Value = serde_json::from_str(line).with_context(at)?;
                if let Some(r) = v.get("run") {
                    let r = RunResult::from_json(r).with_context(at)?;
                    prior
                        .entry((r.fault, r.phase.name()))
                        .or_default()
                        .0
                        .push(r);
                } else if let Some(f) = v.get("failed") {
                    let fault = f["fault"]
                        .as_str()
                        .and_then(Fault::parse)
                        .with_context(|| format!("{}: unknown fault", at()))?;
                    let phase = f["phase"]
                        .as_str()
                        .and_then(GaitPhase::parse)
                        .with_context(|| format!("{}: unknown phase", at()))?;
                    prior
                        .entry((fault.name(), phase.name()))
                        .or_default()
                        .1
                        .push(f["error"].as_str().unwrap_or_default().to_string());
                } else {
                    anyhow::bail!("{}: neither a run nor a failed attempt", at());
                }
            }
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        Ok((ResultsFile { file: Some(file) }, prior))
    }

    fn write(&mut self, v: serde_json::Value) -> anyhow::Result<()> {
        use std::io::Write;
        if let Some(f) = &mut self.file {
            writeln!(f, "{v}")?;
            f.flush()?;
        }
        Ok(())
    }

    /// Appends a completed run.
    pub fn run(&mut self, r: &RunResult) -> anyhow::Result<()> {
        self.write(serde_json::json!({ "run": r }))
    }

    /// Appends a failed attempt.
    pub fn failed(&mut self, fault: Fault, phase: GaitPhase, error: &str) -> anyhow::Result<()> {
        self.write(serde_json::json!({
            "failed": { "fault": fault.name(), "phase": phase.name(), "error": error }
        }))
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
    /// Phases (both when empty).
    pub phases: Vec<GaitPhase>,
    /// Results file to append each run to and resume from ([`ResultsFile`]).
    pub results: Option<PathBuf>,
}

/// Where the matrix is: runs done (those resumed from the results file included) of all it has
/// to do, and how many of them were resumed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    /// Runs done so far.
    pub done: usize,
    /// Runs the matrix does in all.
    pub total: usize,
    /// Runs taken from the results file rather than run now.
    pub resumed: usize,
}

/// Runs the matrix; `progress` gets each run with where the matrix is, `failed` each failed
/// attempt. With a results file, runs already in it are kept and only the missing ones are run.
pub fn matrix(
    o: &MatrixOptions,
    mut progress: impl FnMut(&RunResult, Progress),
    mut failed: impl FnMut(Fault, GaitPhase, &str),
) -> anyhow::Result<Vec<MatrixRow>> {
    use rand::SeedableRng;
    let dir = tempfile::tempdir()?;
    let cfg_path = faults_config(&o.config, dir.path())?;
    let cfg = RtConfig::load(&cfg_path)?;
    let params = EvalParams::of(&cfg);
    let (mut out, mut prior) = ResultsFile::open(o.results.as_deref())?;
    let faults = if o.faults.is_empty() {
        Fault::all()
    } else {
        o.faults.clone()
    };
    let phases = if o.phases.is_empty() {
        vec![GaitPhase::Stance, GaitPhase::Swing]
    } else {
        o.phases.clone()
    };
    let resumed = faults
        .iter()
        .flat_map(|f| phases.iter().map(move |p| (f.name(), p.name())))
        .map(|key| {
            prior
                .get(&key)
                .map_or(0, |(done, _)| done.len().min(o.runs))
        })
        .sum();
    let mut at = Progress {
        done: resumed,
        total: faults.len() * phases.len() * o.runs,
        resumed,
    };
    let mut rows = Vec::new();
    for (fi, fault) in faults.iter().enumerate() {
        for (pi, &phase) in phases.iter().enumerate() {
            // A seed per cell (by the fault's place in the catalogue, not in this selection), so
            // a single-cell rerun injects where the full matrix did (a resumed cell's remaining
            // runs draw from the start of its sequence again).
            let cell = Fault::all().iter().position(|f| f == fault).unwrap_or(fi) as u64;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
                o.seed ^ (cell << 8) ^ (phase == GaitPhase::Swing) as u64,
            );
            let (done, mut failures) = prior
                .remove(&(fault.name(), phase.name()))
                .unwrap_or_default();
            let mut k = 0;
            let mut io_error = None;
            let (results, new_failures) = run_cell(o.runs, done, |n| {
                let prefix = format!("{}{}x{}x{}", o.prefix, fi, pi, k);
                k += 1;
                let mut got = Vec::new();
                let err = (|| -> anyhow::Result<()> {
                    let mut stack = StackRun::start(&o.supervisor, &cfg_path, &prefix)?;
                    let mut obs = Observer::open(&prefix)?;
                    let mut h = Harness {
                        stack: &mut stack,
                        obs: &mut obs,
                        params,
                        observe: Duration::from_secs(10),
                        infer_names: infer_names(&cfg),
                        window_strikes: crate::evaluation::WINDOW_STRIKES,
                        swap: SwapFiles::of(&o.config, &cfg),
                    };
                    let r = (0..fault.runs_per_stack().min(n)).try_for_each(|_| {
                        let r = h.inject(*fault, phase, &mut rng)?;
                        at.done += 1;
                        progress(&r, at);
                        if let Err(e) = out.run(&r) {
                            io_error.get_or_insert(e);
                        }
                        got.push(r);
                        anyhow::Ok(())
                    });
                    drop(obs);
                    stack.stop();
                    r
                })()
                .err()
                .map(|e| format!("{e:#}"));
                if let Some(e) = &err {
                    failed(*fault, phase, e);
                    if let Err(e) = out.failed(*fault, phase, e) {
                        io_error.get_or_insert(e);
                    }
                }
                (got, err)
            });
            if let Some(e) = io_error {
                return Err(e.context("writing the results file"));
            }
            failures.extend(new_failures);
            let mut row = MatrixRow::of(*fault, phase, &results);
            row.failed_attempts = failures.len();
            failures.sort();
            failures.dedup();
            row.failures = failures;
            rows.push(row);
        }
    }
    Ok(rows)
}

/// The matrix as `osl-fault-matrix/2` JSON: the stack runs (`results`) and the twin runs
/// (`gait`).
pub fn matrix_json(rows: &[MatrixRow], gait: &[GaitRow], command: &str) -> serde_json::Value {
    serde_json::json!({
        "schema": "osl-fault-matrix/2",
        "command": command,
        "results": rows,
        "gait": gait,
    })
}

/// Runs by rule, as a table cell: `rule n, rule n` (`–` for none).
pub(crate) fn by_rule(m: &BTreeMap<&'static str, usize>) -> String {
    if m.is_empty() {
        return "–".into();
    }
    m.iter()
        .map(|(k, n)| format!("{k} {n}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The matrix as markdown: the stack runs' table, then the twin runs' ([`gait_markdown`]).
pub fn matrix_markdown(rows: &[MatrixRow], gait: &[GaitRow], command: &str) -> String {
    let f = |s: &Stat| match (s.p50, s.max) {
        (Some(a), Some(b)) => format!("{a} / {b}"),
        _ => "–".into(),
    };
    let mut s = String::new();
    s += "# Fault matrix\n\n";
    s += &format!("Made with `{command}`.\n\n");
    if rows.is_empty() {
        s += "No stack runs in this report (`--twin-only`).\n";
    } else {
        s += "Times in ms from the injection (p50 / max over the runs). *safe after deadline*: when \
          the first safe-law cycle reached the actuators, relative to the command deadline of its \
          frame (negative: refused before the deadline). *unsafe*: corrupted commands or frames \
          that broke a gate rule and were applied anyway. *before det.*: plausible-looking \
          corrupted ones applied before a detector fired (frozen commands within a gait phase, \
          the first cycles of stuck sensors, the in-range faults). *refused by*: the rule of hwio that refused the most cycles \
          after the injection (`not_armed` aside), by runs. *step*: largest torque change between consecutive \
          cycles around the switch to the safe law. *falls*: the simulator's falls from the \
          injection to the end of the run's observation, the policy's own included (the gait \
          table below compares each content fault with a clean twin). *standby*: runs in which the hot standby's commands \
          answered the cycles the live inference channel missed (no safe law, the system stays \
          ACTIVE). *recovered*: runs that reacted and then applied policy commands again \
          (the live channel's, or the standby's); a run without a reaction is not counted. *failed attempts*: attempts that could not inject (listed below the table); \
          each was retried on a fresh stack and none counts as a run.\n\n";
        s += "| fault | phase | runs | detected | refused by | detect ms | safe law ms | safe after deadline ms | unsafe | before det. | step Nm | falls | supervisor SAFE | standby | recovered | recover ms | failed attempts |\n";
        s += "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
        for r in rows {
            s += &format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                r.fault,
                r.phase.name(),
                r.runs,
                r.detected,
                by_rule(&r.refused_by),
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
                r.failed_attempts,
            );
        }
    }
    let failed: Vec<&MatrixRow> = rows.iter().filter(|r| !r.failures.is_empty()).collect();
    if !failed.is_empty() {
        s += "\nFailed attempts:\n\n";
        for r in failed {
            for e in &r.failures {
                s += &format!("- {} {}: {e}\n", r.fault, r.phase.name());
            }
        }
    }
    if !gait.is_empty() {
        s += "\n";
        s += &gait_markdown(gait);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(fault: Fault, phase: GaitPhase, detect_ms: f64) -> RunResult {
        RunResult {
            fault: fault.name(),
            phase,
            detected: true,
            detect_ms: Some(detect_ms),
            refused_by: Some("frozen"),
            safe_ms: None,
            safe_after_deadline_ms: Some(-1.5),
            unsafe_commands: 0,
            applied_before_detection: 2,
            max_torque_step_nm: Some(3.25),
            falls: 1,
            recovered: true,
            standby: false,
            recover_ms: Some(410.0),
            supervisor_safe: true,
            safe_reasons: vec!["misses", "process_exited"],
            hook_acted: Some(true),
        }
    }

    #[test]
    fn a_failed_attempt_is_retried_and_a_cell_that_keeps_failing_is_given_up() {
        let f = Fault::InferKill;
        // Two failures, then the runs: all runs done, both failures recorded, none a run.
        let mut calls = 0;
        let (runs, failures) = run_cell(4, Vec::new(), |n| {
            calls += 1;
            if calls <= 2 {
                (
                    Vec::new(),
                    Some(format!("the leg never reached swing ({calls})")),
                )
            } else {
                (
                    (0..n.min(3))
                        .map(|_| result(f, GaitPhase::Swing, 5.0))
                        .collect(),
                    None,
                )
            }
        });
        assert_eq!((runs.len(), failures.len(), calls), (4, 2, 4));
        // A stack that dies after one run: the run counts, the error is recorded, it goes on.
        let (runs, failures) = run_cell(3, Vec::new(), |_| {
            (
                vec![result(f, GaitPhase::Stance, 5.0)],
                Some("stack died".into()),
            )
        });
        assert_eq!((runs.len(), failures.len()), (3, 3));
        // Never injecting: given up after MAX_FAILED_IN_A_ROW attempts, short of its runs.
        let mut calls = 0;
        let (runs, failures) = run_cell(5, Vec::new(), |_| {
            calls += 1;
            (Vec::new(), Some("no stack".into()))
        });
        assert_eq!(
            (runs.len(), failures.len(), calls),
            (0, MAX_FAILED_IN_A_ROW, 3)
        );
        // Resumed with all runs done: nothing is started.
        let done = vec![result(f, GaitPhase::Stance, 1.0); 2];
        let (runs, _) = run_cell(2, done, |_| panic!("started a stack"));
        assert_eq!(runs.len(), 2);
    }

    #[test]
    fn the_results_file_resumes_runs_and_failures_and_names_a_bad_line() {
        let dir = tempfile::tempdir().expect("dir");
        let path = dir.path().join("runs.jsonl");
        let a = result(Fault::InferHang, GaitPhase::Stance, 7.11);
        let b = result(Fault::InferHang, GaitPhase::Swing, 9.0);
        {
            let (mut f, prior) = ResultsFile::open(Some(&path)).expect("opens");
            assert!(prior.is_empty());
            f.run(&a).expect("writes");
            f.failed(
                Fault::InferHang,
                GaitPhase::Swing,
                "the leg never reached swing",
            )
            .expect("writes");
            f.run(&b).expect("writes");
        }
        let (_, prior) = ResultsFile::open(Some(&path)).expect("reopens");
        assert_eq!(prior[&("infer_sigstop", "stance")], (vec![a], vec![]));
        assert_eq!(
            prior[&("infer_sigstop", "swing")],
            (vec![b], vec!["the leg never reached swing".to_string()])
        );
        std::fs::write(&path, "{\"run\": {\"fault\": \"no_such_fault\"}}\n").expect("writes");
        let e = format!(
            "{:#}",
            ResultsFile::open(Some(&path)).err().expect("refused")
        );
        assert!(
            e.contains("runs.jsonl line 1") && e.contains("unknown fault"),
            "{e}"
        );
    }
}
