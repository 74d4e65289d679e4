//! `osl-logger`: records every topic of an osl-rt stack to MCAP (see the `osl_logger` library).

use clap::Parser;

/// Command line of osl-logger.
#[derive(Debug, Parser)]
#[command(
    name = "osl-logger",
    about = "Records every topic of a stack to MCAP files"
)]
struct Cli {
    #[command(flatten)]
    common: osl_svc::CommonArgs,
    #[command(flatten)]
    logger: osl_logger::LoggerArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    osl_svc::init_logging(cli.common.log_json);
    match osl_logger::run(&cli.common, &cli.logger) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("osl-logger: error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
