//! `osl-mcap-csv LOG.mcap [--out DIR]`: one CSV per topic of an osl-rt recording, for analysis
//! scripts (pandas, MATLAB, R). Columns: `log_time_ns`, `publish_time_ns`, then every field of the
//! message's JSON flattened with dots (`channels.knee_pos`, `knee.tau_ff_nm`,
//! `swing_horizon_rad.3.0`), in the alphabetical order of the field paths. Topics:
//! `sensor_frame`, `command`, `estimate`, `service_status`, `supervisor_state`, `cycle_trace`
//! (hwio's per-cycle verdict and applied torque) and `fault_command` (injection requests).
//!
//! A file cut short (a killed logger) is converted up to its last complete chunk, with a warning
//! naming the byte offset; `--strict` refuses it instead.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Parser;
use osl_logger::reader::{Completeness, Logged, read_log};
use osl_logger::record::{CommandRec, FaultRec, FrameRec, StatusRec, SupervisorRec, TraceRec};
use osl_msgs::{CycleTrace, FaultCommand};
use serde_json::Value;

/// Command line.
#[derive(Debug, Parser)]
#[command(
    name = "osl-mcap-csv",
    about = "Converts an osl-rt MCAP recording to CSV, one file per topic"
)]
struct Cli {
    /// The recording.
    log: PathBuf,
    /// Output directory (created); default: beside the recording, named after it.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Refuse a file that is cut short or damaged instead of converting its readable part.
    #[arg(long)]
    strict: bool,
}

fn flatten(prefix: &str, v: &Value, out: &mut Vec<(String, String)>) {
    let key = |k: &str| {
        if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        }
    };
    match v {
        Value::Object(m) => m.iter().for_each(|(k, v)| flatten(&key(k), v, out)),
        Value::Array(a) => a
            .iter()
            .enumerate()
            .for_each(|(i, v)| flatten(&key(&i.to_string()), v, out)),
        Value::String(s) => out.push((prefix.to_string(), s.clone())),
        other => out.push((prefix.to_string(), other.to_string())),
    }
}

/// Writes `rows` (already JSON) to `path`; returns the number of rows. When there are none and
/// a `blank` message is given, the header is taken from it, so a topic that is usually empty (fault
/// requests) still gives a file that `pd.read_csv` reads.
fn write_csv<T>(
    path: &Path,
    rows: &[Logged<T>],
    to_json: impl Fn(&T) -> Value,
    blank: Option<T>,
) -> anyhow::Result<usize> {
    let mut w =
        csv::Writer::from_path(path).with_context(|| format!("creating {}", path.display()))?;
    let mut header: Option<Vec<String>> = None;
    if rows.is_empty()
        && let Some(b) = &blank
    {
        let mut cells = Vec::new();
        flatten("", &to_json(b), &mut cells);
        let mut h = vec!["log_time_ns".to_string(), "publish_time_ns".to_string()];
        h.extend(cells.into_iter().map(|(k, _)| k));
        w.write_record(&h)?;
    }
    for r in rows {
        let mut cells = Vec::new();
        flatten("", &to_json(&r.msg), &mut cells);
        if header.is_none() {
            let mut h = vec!["log_time_ns".to_string(), "publish_time_ns".to_string()];
            h.extend(cells.iter().map(|(k, _)| k.clone()));
            w.write_record(&h)?;
            header = Some(h);
        }
        let mut rec = vec![r.log_time.to_string(), r.publish_time.to_string()];
        rec.extend(cells.into_iter().map(|(_, v)| v));
        w.write_record(&rec)?;
    }
    w.flush()?;
    Ok(rows.len())
}

fn main() -> std::process::ExitCode {
    match run(&Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("osl-mcap-csv: error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

fn run(cli: &Cli) -> anyhow::Result<()> {
    let mode = if cli.strict {
        Completeness::Complete
    } else {
        Completeness::UpToDamage
    };
    let log = read_log(&cli.log, mode)?;
    if let Some(d) = &log.damage {
        eprintln!("osl-mcap-csv: warning: converting up to the damage only: {d}");
    }
    let out = cli
        .out
        .clone()
        .unwrap_or_else(|| cli.log.with_extension("csv.d"));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let j = |v: Result<Value, serde_json::Error>| v.expect("plain records serialize");
    let n = [
        (
            "sensor_frame.csv",
            write_csv(
                &out.join("sensor_frame.csv"),
                &log.frames,
                |m| j(serde_json::to_value(FrameRec::from(m))),
                None,
            )?,
        ),
        (
            "command.csv",
            write_csv(
                &out.join("command.csv"),
                &log.commands,
                |m| j(serde_json::to_value(CommandRec::from(m))),
                None,
            )?,
        ),
        (
            "estimate.csv",
            write_csv(
                &out.join("estimate.csv"),
                &log.estimates,
                |m| j(serde_json::to_value(m)),
                None,
            )?,
        ),
        (
            "service_status.csv",
            write_csv(
                &out.join("service_status.csv"),
                &log.statuses,
                |m| j(serde_json::to_value(StatusRec::from(m))),
                None,
            )?,
        ),
        (
            "supervisor_state.csv",
            write_csv(
                &out.join("supervisor_state.csv"),
                &log.supervisor,
                |m| j(serde_json::to_value(SupervisorRec::from(m))),
                None,
            )?,
        ),
        (
            "cycle_trace.csv",
            write_csv(
                &out.join("cycle_trace.csv"),
                &log.traces,
                |m| j(serde_json::to_value(TraceRec::from(m))),
                Some(CycleTrace::default()),
            )?,
        ),
        (
            "fault_command.csv",
            write_csv(
                &out.join("fault_command.csv"),
                &log.faults,
                |m| j(serde_json::to_value(FaultRec::from(m))),
                Some(FaultCommand::default()),
            )?,
        ),
    ];
    for (f, rows) in n {
        println!("{}: {rows} rows", out.join(f).display());
    }
    Ok(())
}
