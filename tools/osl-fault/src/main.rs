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
    /// Compares, in-process, the safe law at once with bounded holds of the last command over
    /// missed deadlines: injected stalls of 1-5 cycles and a recorded run's own misses.
    Misses {
        /// Deployment config (must use the simulator).
        #[arg(long, default_value = "rt-config/sim.toml")]
        config: PathBuf,
        /// Policy of the twins (impedance or tcn; default: the config's).
        #[arg(long, value_parser = parse_policy)]
        policy: Option<osl_config::Policy>,
        /// Holds to compare, cycles (comma-separated).
        #[arg(long, value_delimiter = ',', default_values_t = [0u32, 1, 2, 3, 4, 5])]
        holds: Vec<u32>,
        /// Stall lengths to inject, cycles (comma-separated; 50 is an outage of half a second, as
        /// a restart of osl-infer without a standby).
        #[arg(long, value_delimiter = ',', default_values_t = [1u32, 2, 3, 4, 5, 50])]
        stalls: Vec<u32>,
        /// Runs per hold and pattern.
        #[arg(long, default_value_t = 4)]
        runs: usize,
        /// Seconds walked per run.
        #[arg(long, default_value_t = 120.0)]
        seconds: f64,
        /// Seed of the patterns.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Fault-handling budget, ms: no hold is chosen that starts the safe law for a dead
        /// inference later than this after its last answer.
        #[arg(long, default_value_t = 50.0)]
        budget_ms: f64,
        /// A recorded run's MCAP log: its armed cycles' misses are one more pattern.
        #[arg(long)]
        measured: Option<PathBuf>,
        /// Write the rows (and the measured pattern's stall lengths) as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write the Markdown page here.
        #[arg(long)]
        markdown: Option<PathBuf>,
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
        Cmd::Misses {
            config,
            policy,
            holds,
            stalls,
            runs,
            seconds,
            seed,
            budget_ms,
            measured,
            json,
            markdown,
        } => misses(
            config, policy, holds, stalls, runs, seconds, seed, budget_ms, measured, json, markdown,
        )?,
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
            let command = committed_command();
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
                let started = std::time::Instant::now();
                osl_fault::matrix(
                    &opts,
                    |r, at| {
                        n.set(n.get() + 1);
                        // The estimate from this session's pace (resumed runs took no time).
                        let ran = (at.done - at.resumed).max(1) as f64;
                        let left = started.elapsed().as_secs_f64() / ran
                            * at.total.saturating_sub(at.done) as f64;
                        eprintln!(
                            "[{}] {}/{} stack runs, about {}h{:02}m left: {} {}: detected {} in {:?} ms, safe law {:?} ms, unsafe {}, falls {}, recovered {} in {:?} ms",
                            n.get(),
                            at.done,
                            at.total,
                            (left / 3600.0) as u64,
                            (left / 60.0) as u64 % 60,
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
/// `osl-fault misses`.
#[allow(clippy::too_many_arguments)]
fn misses(
    config: PathBuf,
    policy: Option<osl_config::Policy>,
    holds: Vec<u32>,
    stalls: Vec<u32>,
    runs: usize,
    seconds: f64,
    seed: u64,
    budget_ms: f64,
    measured: Option<PathBuf>,
    json: Option<PathBuf>,
    markdown: Option<PathBuf>,
) -> anyhow::Result<()> {
    use osl_fault::misses::{self as m, Pattern};
    let cfg = osl_config::RtConfig::load(&config)?;
    let p = m::MissParams {
        policy: policy.unwrap_or(cfg.system.policy),
        holds,
        runs,
        seconds,
        warmup_s: 5.0,
        seed,
        budget_ms,
        period_ms: cfg.system.period_ms,
    };
    anyhow::ensure!(
        stalls.iter().all(|&k| k > 0),
        "--stalls: a stall lasts at least one cycle"
    );
    let mut patterns: Vec<Pattern> = stalls.into_iter().map(Pattern::Stalls).collect();
    let mut notes = Vec::new();
    let mut measured_json = serde_json::Value::Null;
    if let Some(log) = &measured {
        let mask = m::measured_pattern(log)?;
        let lengths = m::stall_lengths(&mask);
        let n: u32 = lengths.iter().map(|(l, c)| l * c).sum();
        let name = log.file_name().map_or_else(
            || log.display().to_string(),
            |f| f.to_string_lossy().into_owned(),
        );
        notes.push(format!(
            "*measured*: the live channel's misses in a recorded run of the stack on this machine \
             (`{name}`, recorded with `osl-supervisor --config rt-config/sim.toml --duration 120s \
             --log-dir logs`; its hot standby may have answered them there): {n} missed of {} \
             armed cycles; consecutive misses (length × count): {}. Another recording gives \
             other rows: the stalls are the machine's.",
            mask.len(),
            lengths
                .iter()
                .map(|(l, c)| format!("{l} × {c}"))
                .collect::<Vec<_>>()
                .join(", ")
        ));
        measured_json = serde_json::json!({
            "log": name, "cycles": mask.len(), "misses": n, "stall_lengths": lengths,
        });
        patterns.push(Pattern::Measured(mask));
    }
    let total = patterns.len() * p.holds.len() * p.runs;
    let mut k = 0;
    let rows = m::compare(&cfg, &config, &p, &patterns, |r| {
        k += 1;
        eprintln!(
            "[{k}/{total}] {}, hold {}: misses {}, held {}, latches {}, falls {} ({}), failing {} ({}) of {}",
            r.pattern,
            r.hold,
            r.n.misses,
            r.n.held,
            r.n.latches,
            r.n.falls,
            r.n.twin_falls,
            r.n.strides_failing,
            r.n.twin_strides_failing,
            r.n.strides
        );
    })?;
    let command = committed_command();
    let md = m::markdown(&rows, &p, &command, &notes);
    print!("{md}");
    if let Some(path) = markdown {
        std::fs::write(&path, &md).with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = json {
        let v = serde_json::json!({
            "schema": "osl-fault-misses/1",
            "command": command,
            "policy": p.policy.as_str(),
            "runs": p.runs,
            "seconds": p.seconds,
            "warmup_s": p.warmup_s,
            "measured": measured_json,
            "budget_ms": p.budget_ms,
            "supported_hold": m::choose(&rows, p.max_hold()),
            "rows": rows,
        });
        std::fs::write(&path, serde_json::to_string_pretty(&v)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn parse_policy(s: &str) -> Result<osl_config::Policy, String> {
    [osl_config::Policy::Impedance, osl_config::Policy::Tcn]
        .into_iter()
        .find(|p| p.as_str() == s)
        .ok_or_else(|| format!("{s:?} is not impedance or tcn"))
}

fn parse_phase(s: &str) -> Result<osl_fault::GaitPhase, String> {
    osl_fault::GaitPhase::parse(s).ok_or_else(|| format!("{s:?} is not stance or swing"))
}

/// The command line as the committed report names it: the program by name, not by where it was
/// run from, and an absolute path (a results cache, a config elsewhere) by its file name, since
/// no path of the machine that ran it belongs in the repository.
fn committed_command() -> String {
    std::iter::once("osl-fault".to_string())
        .chain(std::env::args().skip(1).map(|a| {
            let p = std::path::Path::new(&a);
            match p.file_name() {
                Some(f) if p.is_absolute() => f.to_string_lossy().into_owned(),
                _ => a,
            }
        }))
        .collect::<Vec<_>>()
        .join(" ")
}
