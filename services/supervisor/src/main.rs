//! `osl-supervisor`: starts the stack described by an rt-config, watches it, stops it cleanly on
//! Ctrl-C/SIGTERM or at the end of a timed run, and writes the run summary.

use std::path::PathBuf;

use clap::Parser;

/// Command line of osl-supervisor.
#[derive(Debug, Parser)]
#[command(
    name = "osl-supervisor",
    about = "Launch, watch and stop the osl-rt processes"
)]
struct Cli {
    /// rt-config file.
    #[arg(long, default_value = "rt-config/sim.toml")]
    config: PathBuf,
    /// Run for this long after the stack is armed (e.g. `60s`, `2m`, `500ms`); until Ctrl-C without.
    #[arg(long, value_parser = osl_supervisor::parse_duration)]
    duration: Option<std::time::Duration>,
    /// Write the run summary as JSON here.
    #[arg(long)]
    summary_json: Option<PathBuf>,
    /// Policy for osl-infer; overrides `system.policy`.
    #[arg(long, value_parser = ["impedance", "tcn"])]
    policy: Option<String>,
    /// iceoryx2 stack prefix; overrides `system.prefix`.
    #[arg(long)]
    prefix: Option<String>,
    /// Log as JSON lines.
    #[arg(long)]
    log_json: bool,
    /// Directory for the MCAP recordings (passed to the logger in `OSL_LOG_DIR`).
    #[arg(long, env = "OSL_LOG_DIR", default_value = "logs")]
    log_dir: PathBuf,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    osl_svc::init_logging(cli.log_json);
    let opts = osl_supervisor::Options {
        config: cli.config,
        duration: cli.duration,
        summary_json: cli.summary_json,
        policy: cli.policy,
        prefix: cli.prefix,
        log_dir: cli.log_dir,
    };
    match osl_supervisor::run(&opts) {
        Ok(summary) => {
            println!("{}", summary.human());
            if summary.failure.is_some() {
                std::process::ExitCode::from(1)
            } else {
                std::process::ExitCode::SUCCESS
            }
        }
        Err(e) => {
            eprintln!("osl-supervisor: error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
