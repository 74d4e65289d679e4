//! `osl-infer`: wakes on every sensor frame, runs the policy, publishes the command that answers
//! the frame and the policy's estimates. Untrusted by design: hwio gates whatever it sends.

use clap::Parser;

// Small blocks allocated on the 10 ms path (iceoryx2 allocates one per published sample) come from
// a per-thread pool reserved at start-up instead of the system allocator.
#[global_allocator]
static ALLOC: osl_rt::rt_alloc::RtAllocator = osl_rt::rt_alloc::RtAllocator;

/// Command line of osl-infer.
#[derive(Debug, Parser)]
#[command(
    name = "osl-infer",
    about = "Runs the control policy at the frame rate"
)]
struct Cli {
    #[command(flatten)]
    common: osl_svc::CommonArgs,
    /// Policy; overrides `system.policy`.
    #[arg(long, value_enum)]
    policy: Option<osl_infer::PolicyArg>,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    osl_svc::init_logging(cli.common.log_json);
    match osl_infer::run(&cli.common, cli.policy) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("osl-infer: error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
