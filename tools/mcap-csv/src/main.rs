//! `osl-mcap-csv LOG.mcap [--out DIR] [--format csv|parquet]`: one CSV or Parquet file per topic
//! of an osl-rt recording, for analysis scripts (pandas, polars, MATLAB, R). Columns:
//! `log_time_ns`, `publish_time_ns`, then every field of the message's JSON flattened with dots
//! (`channels.knee_pos`, `knee.tau_ff_nm`, `swing_horizon_rad.3.0`), in the alphabetical order of
//! the field paths. Topics: `sensor_frame`, `command`, `estimate`, `service_status`,
//! `supervisor_state`, `cycle_trace` (hwio's per-cycle verdict and applied torque),
//! `fault_command` (injection requests), `judge_card` (the simulator's gait scorecard so far)
//! and `operator_mode` (the experimenter's mode choices, `osl-mode`).
//!
//! Parquet columns are typed from the values of the whole topic: INT64 where every value is an
//! integer, DOUBLE where every value is a number or one of the recorder's non-finite markers
//! ("NaN", "Infinity", "-Infinity", read back as the IEEE values), BOOLEAN, else UTF-8 strings;
//! every column is REQUIRED, one row group per file, Snappy pages.
//!
//! A file cut short (a killed logger) is converted up to its last complete chunk, with a warning
//! naming the byte offset; `--strict` refuses it instead.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Parser;
use osl_msgs::{CycleTrace, FaultCommand, JudgeCard, OperatorMode};
use osl_record::reader::{Completeness, Logged, read_log};
use osl_record::record::{
    CommandRec, FaultRec, FrameRec, JudgeRec, OperatorModeRec, StatusRec, SupervisorRec, TraceRec,
};
use serde_json::Value;

mod parquet_out;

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
    /// Output format.
    #[arg(long, value_enum, default_value_t = Format::Csv)]
    format: Format,
}

/// Output file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Format {
    /// One CSV file per topic.
    Csv,
    /// One Parquet file per topic.
    Parquet,
}

impl Format {
    fn ext(self) -> &'static str {
        match self {
            Format::Csv => "csv",
            Format::Parquet => "parquet",
        }
    }
}

fn flatten(prefix: &str, v: &Value, out: &mut Vec<(String, Value)>) {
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
        leaf => out.push((prefix.to_string(), leaf.clone())),
    }
}

/// A leaf as a CSV cell: strings without their quotes.
fn cell(v: Value) -> String {
    match v {
        Value::String(s) => s,
        other => other.to_string(),
    }
}

/// A topic flattened: the header (`log_time_ns`, `publish_time_ns`, then the message's fields),
/// the rows, and for an empty topic with a blank message, that message as the row that types
/// the columns.
struct Table {
    header: Vec<String>,
    rows: Vec<Vec<Value>>,
    template: Option<Vec<Value>>,
}

/// Flattens a topic. An empty topic takes its header (and column types) from `blank` when given.
fn table<T>(
    rows: &[Logged<T>],
    to_json: impl Fn(&T) -> Value,
    blank: Option<T>,
) -> anyhow::Result<Table> {
    let times = |a: u64, b: u64| vec![Value::from(a), Value::from(b)];
    let mut header: Option<Vec<String>> = None;
    let mut template = None;
    if rows.is_empty()
        && let Some(b) = &blank
    {
        let mut cells = Vec::new();
        flatten("", &to_json(b), &mut cells);
        let mut h = vec!["log_time_ns".to_string(), "publish_time_ns".to_string()];
        let mut t = times(0, 0);
        for (k, v) in cells {
            h.push(k);
            t.push(v);
        }
        header = Some(h);
        template = Some(t);
    }
    let mut out = Vec::with_capacity(rows.len());
    for (i, r) in rows.iter().enumerate() {
        let mut cells = Vec::new();
        flatten("", &to_json(&r.msg), &mut cells);
        let h = header.get_or_insert_with(|| {
            let mut h = vec!["log_time_ns".to_string(), "publish_time_ns".to_string()];
            h.extend(cells.iter().map(|(k, _)| k.clone()));
            h
        });
        // Every message of a topic has the same fixed-size fields; anything else would shift
        // columns silently.
        anyhow::ensure!(
            cells.len() + 2 == h.len() && cells.iter().zip(&h[2..]).all(|((k, _), n)| k == n),
            "message {i} has other fields than the first"
        );
        let mut row = times(r.log_time, r.publish_time);
        row.extend(cells.into_iter().map(|(_, v)| v));
        out.push(row);
    }
    Ok(Table {
        header: header.unwrap_or_default(),
        rows: out,
        template,
    })
}

/// Writes a topic to `path` as CSV; returns the number of rows. A topic without rows and
/// without a `blank` message gives an empty file.
fn write_csv(path: &Path, header: &[String], rows: Vec<Vec<Value>>) -> anyhow::Result<usize> {
    let mut w =
        csv::Writer::from_path(path).with_context(|| format!("creating {}", path.display()))?;
    if !header.is_empty() {
        w.write_record(header)?;
    }
    let n = rows.len();
    for r in rows {
        w.write_record(r.into_iter().map(cell))?;
    }
    w.flush()?;
    Ok(n)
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
        .unwrap_or_else(|| cli.log.with_extension(format!("{}.d", cli.format.ext())));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let j = |v: Result<Value, serde_json::Error>| v.expect("plain records serialize");
    let tables = [
        (
            "sensor_frame",
            table(
                &log.frames,
                |m| j(serde_json::to_value(FrameRec::from(m))),
                None,
            )?,
        ),
        (
            "command",
            table(
                &log.commands,
                |m| j(serde_json::to_value(CommandRec::from(m))),
                None,
            )?,
        ),
        (
            "command_b",
            table(
                &log.commands_b,
                |m| j(serde_json::to_value(CommandRec::from(m))),
                None,
            )?,
        ),
        (
            "estimate",
            table(&log.estimates, |m| j(serde_json::to_value(m)), None)?,
        ),
        (
            "service_status",
            table(
                &log.statuses,
                |m| j(serde_json::to_value(StatusRec::from(m))),
                None,
            )?,
        ),
        (
            "supervisor_state",
            table(
                &log.supervisor,
                |m| j(serde_json::to_value(SupervisorRec::from(m))),
                None,
            )?,
        ),
        (
            "cycle_trace",
            table(
                &log.traces,
                |m| j(serde_json::to_value(TraceRec::from(m))),
                Some(CycleTrace::default()),
            )?,
        ),
        (
            "fault_command",
            table(
                &log.faults,
                |m| j(serde_json::to_value(FaultRec::from(m))),
                Some(FaultCommand::default()),
            )?,
        ),
        (
            "judge_card",
            table(
                &log.judge,
                |m| j(serde_json::to_value(JudgeRec::from(m))),
                Some(JudgeCard::default()),
            )?,
        ),
        (
            "operator_mode",
            table(
                &log.operator_modes,
                |m| j(serde_json::to_value(OperatorModeRec::from(m))),
                Some(OperatorMode::default()),
            )?,
        ),
    ];
    for (topic, t) in tables {
        let path = out.join(format!("{topic}.{}", cli.format.ext()));
        let n = match cli.format {
            Format::Csv => write_csv(&path, &t.header, t.rows),
            Format::Parquet => parquet_out::write(&path, &t.header, t.rows, t.template),
        }
        .with_context(|| format!("topic {topic}"))?;
        println!("{}: {n} rows", path.display());
    }
    Ok(())
}
