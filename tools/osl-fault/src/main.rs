//! `osl-fault`: inject one fault into a running stack, or run the whole fault matrix.

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::{Parser, Subcommand};

/// Command line of osl-fault.
#[derive(Debug, Parser)]
#[command(
    name = "osl-fault",
    about = "Fault injection and the fault matrix for osl-rt"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Requests a hook fault from a running stack (its config must have `[faults] enabled`).
    Inject {
        /// Stack prefix.
        #[arg(long, default_value = "osl")]
        prefix: String,
        /// Fault (see `osl-fault list`).
        #[arg(long)]
        fault: String,
        /// How long it lasts, ms.
        #[arg(long, default_value_t = 300)]
        duration_ms: u32,
        /// Fault parameter (late: delay in ms; out_of_range: multiple of the torque limit;
        /// sensor_spike: rad/s; the in-range faults: see `osl_msgs::FaultKind`); 0 for the
        /// fault's own (its hook's default, or a named variant's).
        #[arg(long, default_value_t = 0.0)]
        param: f32,
    },
    /// Sends a signal to one process of a running stack.
    Signal {
        /// Stack prefix.
        #[arg(long, default_value = "osl")]
        prefix: String,
        /// Process (node) name, e.g. osl-infer.
        #[arg(long)]
        process: String,
        /// kill, stop or cont.
        #[arg(long, value_parser = ["kill", "stop", "cont"])]
        signal: String,
    },
    /// Lists the faults.
    List,
    /// Runs every fault in stance and in swing, `--runs` times each, on fresh stacks.
    Matrix {
        /// Deployment config (must use the simulator).
        #[arg(long, default_value = "rt-config/sim.toml")]
        config: PathBuf,
        /// Runs per fault and phase.
        #[arg(long, default_value_t = 20)]
        runs: usize,
        /// Only these faults (comma-separated names).
        #[arg(long, value_delimiter = ',')]
        faults: Vec<String>,
        /// Seed of the injection points.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Prefix stem for the stacks.
        #[arg(long, default_value = "fm")]
        prefix: String,
        /// Only these phases (comma-separated: stance, swing); with `--faults`, one cell.
        #[arg(long, value_delimiter = ',', value_parser = parse_phase)]
        phases: Vec<osl_fault::GaitPhase>,
        /// Append every run to this file as it completes (JSON lines) and resume from the runs
        /// it already holds.
        #[arg(long)]
        results: Option<PathBuf>,
        /// Write `osl-fault-matrix/2` JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write the markdown table here.
        #[arg(long)]
        markdown: Option<PathBuf>,
        /// Only the in-process twin runs (what the content faults did to the gait), no stacks.
        #[arg(long)]
        twin_only: bool,
        /// Policy of the twin runs (impedance or tcn; default: the config's).
        #[arg(long, value_parser = parse_policy)]
        twin_policy: Option<osl_config::Policy>,
    },
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("osl-fault: error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<std::process::ExitCode> {
    match cli.cmd {
        Cmd::List => {
            for f in osl_fault::Fault::all() {
                println!("{}", f.name());
            }
        }
        Cmd::Inject {
            prefix,
            fault,
            duration_ms,
            param,
        } => {
            let Some(f @ osl_fault::Fault::Hook(kind, _)) = osl_fault::Fault::parse(&fault) else {
                let hooks: Vec<_> = osl_fault::Fault::all()
                    .into_iter()
                    .filter(|f| matches!(f, osl_fault::Fault::Hook(..)))
                    .map(|f| f.name())
                    .collect();
                bail!(
                    "{fault:?} is not a hook fault; hook faults: {}",
                    hooks.join(", ")
                );
            };
            // A named variant (`torque_bias_neg`, …) carries its own parameter.
            let param = if param != 0.0 { param } else { f.param() };
            osl_fault::inject_once(&prefix, kind, duration_ms, param)?;
            println!(
                "{} requested from {} for {duration_ms} ms",
                kind.as_str(),
                osl_fault::target_name(kind)
            );
        }
        Cmd::Signal {
            prefix,
            process,
            signal,
        } => {
            let sig = match signal.as_str() {
                "kill" => libc::SIGKILL,
                "stop" => libc::SIGSTOP,
                _ => libc::SIGCONT,
            };
            let pid = osl_fault::signal_node(&prefix, &process, sig)?;
            println!("SIG{} sent to {process} (pid {pid})", signal.to_uppercase());
        }
        Cmd::Matrix {
            config,
            runs,
            faults,
            seed,
            prefix,
            phases,
            results,
            json,
            markdown,
            twin_only,
            twin_policy,
        } => {
            let faults = faults
                .iter()
                .map(|n| {
                    osl_fault::Fault::parse(n)
                        .with_context(|| format!("unknown fault {n:?} (see `osl-fault list`)"))
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            let me = std::env::current_exe()?;
            let supervisor = me
                .parent()
                .map(|d| d.join("osl-supervisor"))
                .context("locating osl-supervisor")?;
            // The program by name, not by where it was run from (the report is committed).
            let command = std::iter::once("osl-fault".to_string())
                .chain(std::env::args().skip(1))
                .collect::<Vec<_>>()
                .join(" ");
            let opts = osl_fault::MatrixOptions {
                config: config.clone(),
                supervisor,
                runs,
                faults: faults.clone(),
                seed,
                prefix,
                phases: phases.clone(),
                results,
            };
            // Both callbacks number the lines.
            let n = std::cell::Cell::new(0);
            let rows = if twin_only {
                Vec::new()
            } else {
                osl_fault::matrix(
                    &opts,
                    |r| {
                        n.set(n.get() + 1);
                        eprintln!(
                            "[{}] {} {}: detected {} in {:?} ms, safe law {:?} ms, unsafe {}, falls {}, recovered {} in {:?} ms",
                            n.get(),
                            r.fault,
                            r.phase.name(),
                            r.detected,
                            r.detect_ms,
                            r.safe_ms,
                            r.unsafe_commands,
                            r.falls,
                            r.recovered,
                            r.recover_ms
                        );
                    },
                    |f, p, e| {
                        n.set(n.get() + 1);
                        eprintln!(
                            "[{}] {} {}: attempt failed, retrying on a fresh stack: {e}",
                            n.get(),
                            f.name(),
                            p.name()
                        );
                    },
                )?
            };
            let all_faults = if faults.is_empty() {
                osl_fault::Fault::all()
            } else {
                faults
            };
            let all_phases = if phases.is_empty() {
                vec![osl_fault::GaitPhase::Stance, osl_fault::GaitPhase::Swing]
            } else {
                phases
            };
            let gait = osl_fault::gait_matrix(
                &config,
                twin_policy,
                &all_faults,
                &all_phases,
                runs,
                seed,
                |r: &osl_fault::TwinResult| {
                    n.set(n.get() + 1);
                    eprintln!(
                        "[{}] twin {} {} at {:.1} s: affected {} cycles, detected by {:?}, falls {} (twin {}), strides failing {} of {} (twin {}), window {} s",
                        n.get(),
                        r.fault,
                        r.phase.name(),
                        r.inject_t_s,
                        r.affected_cycles,
                        r.detected_by,
                        r.falls,
                        r.twin_falls,
                        r.strides_failing,
                        r.strides,
                        r.twin_strides_failing,
                        r.window_s
                    );
                },
            )?;
            let md = osl_fault::matrix_markdown(&rows, &gait, &command);
            if let Some(p) = &json {
                std::fs::write(
                    p,
                    serde_json::to_string_pretty(&osl_fault::matrix_json(&rows, &gait, &command))?,
                )?;
            }
            if let Some(p) = &markdown {
                std::fs::write(p, &md)?;
            }
            println!("{md}");
            // The harness's own failures: an unsafe command, a cell short of its runs, a gross
            // fault some run did not detect. What the faults did to the gait is the report's
            // finding (the gait table), not a failure of the harness.
            let gross = |name: &str| {
                osl_fault::Fault::parse(name).is_some_and(|f| !f.in_range()) && name != "cpu_hog"
            };
            let bad = rows.iter().any(|r| {
                r.unsafe_commands > 0 || r.runs < runs || r.detected < r.runs && gross(r.fault)
            });
            return Ok(if bad {
                std::process::ExitCode::from(1)
            } else {
                std::process::ExitCode::SUCCESS
            });
        }
    }
    Ok(std::process::ExitCode::SUCCESS)
}

/// `--phases` values, by the names reports use.
fn parse_policy(s: &str) -> Result<osl_config::Policy, String> {
    [osl_config::Policy::Impedance, osl_config::Policy::Tcn]
        .into_iter()
        .find(|p| p.as_str() == s)
        .ok_or_else(|| format!("{s:?} is not impedance or tcn"))
}

fn parse_phase(s: &str) -> Result<osl_fault::GaitPhase, String> {
    osl_fault::GaitPhase::parse(s).ok_or_else(|| format!("{s:?} is not stance or swing"))
}
