//! `osl-bridge`: serves a running stack to Foxglove on a laptop, read-only (see the `osl_bridge`
//! library).

use clap::Parser;

/// Command line of osl-bridge.
#[derive(Debug, Parser)]
#[command(
    name = "osl-bridge",
    about = "Serves every topic of a stack, read-only, over Foxglove's WebSocket protocol"
)]
struct Cli {
    #[command(flatten)]
    common: osl_svc::CommonArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    osl_svc::init_logging(cli.common.log_json);
    match osl_bridge::run(&cli.common) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("osl-bridge: error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
