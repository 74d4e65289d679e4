//! `osl-hwio`: the process that owns the clock and the actuators.
//!
//! Every period: wake on the absolute schedule → read the sensors → publish the frame → wait (at
//! most until the command deadline) for the command answering it → gate it (or apply the safe law)
//! → actuate. See the `osl_hwio` library for the cycle itself.

use clap::Parser;

// Small blocks allocated on the 10 ms path (iceoryx2 allocates one per published sample) come from
// a per-thread pool reserved at start-up instead of the system allocator.
#[global_allocator]
static ALLOC: osl_rt::rt_alloc::RtAllocator = osl_rt::rt_alloc::RtAllocator;

/// Command line of osl-hwio.
#[derive(Debug, Parser)]
#[command(
    name = "osl-hwio",
    about = "Sensor/actuator I/O with the command gate and safe law"
)]
struct Cli {
    #[command(flatten)]
    common: osl_svc::CommonArgs,
    /// Sensor/actuator backend.
    #[arg(long, value_enum, default_value = "sim")]
    backend: osl_hwio::BackendKind,
    /// MCAP recording to play back (`--backend replay FILE`).
    #[arg(required_if_eq("backend", "replay"))]
    replay_file: Option<std::path::PathBuf>,
    /// Replay as fast as the stack answers instead of at the configured period.
    #[arg(long)]
    fast: bool,
    /// Replay only the frames the recorded policy answered (reproduces its input sequence).
    #[arg(long)]
    answered_only: bool,
    /// Stop after this many cycles of the ACTIVE state (a timed run); runs until SIGTERM without.
    #[arg(long)]
    cycles: Option<u64>,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    osl_svc::init_logging(cli.common.log_json);
    let backend = osl_hwio::BackendArgs {
        kind: cli.backend,
        replay_file: cli.replay_file,
        fast: cli.fast,
        answered_only: cli.answered_only,
    };
    match osl_hwio::run(&cli.common, &backend, cli.cycles) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("osl-hwio: error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
