//! `osl-ak-sim`: two simulated AK drives on a SocketCAN interface, answering like the real ones,
//! their joints driven by the leg simulator at 100 Hz. Used by the VM tests in front of
//! `osl-hwio --backend can`.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use osl_can::SocketCanBus;
use osl_rt::PeriodicClock;

/// Command line of osl-ak-sim.
#[derive(Debug, Parser)]
#[command(name = "osl-ak-sim", about = "Simulated AK-series drives on a CAN bus")]
struct Cli {
    /// rt-config file with a [hw] section (ids, models, transmission, mode).
    #[arg(long)]
    config: PathBuf,
    /// Interface; overrides `hw.can.interface`.
    #[arg(long)]
    interface: Option<String>,
    /// Error code the knee drive reports in its feedback (0 = none).
    #[arg(long, default_value_t = 0)]
    knee_fault: u8,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    osl_svc::init_logging(false);
    osl_rt::signals::install_stop_handlers();
    let cfg = osl_config::RtConfig::load(&cli.config)?;
    let hw = cfg.hw.as_ref().context("the config has no [hw] section")?;
    let iface = cli.interface.as_deref().unwrap_or(&hw.can.interface);
    let bus = SocketCanBus::open(iface)?;
    let mut node = osl_ak_sim::LegNode::new(hw, bus, cfg.sim.seed);
    node.motors[0].fault_code = cli.knee_fault;
    let period = cfg.period_ns();
    let mut clock = PeriodicClock::new(period);
    tracing::info!(iface, "osl-ak-sim running");
    while !osl_rt::signals::stop_requested() {
        clock.wait();
        node.step(period as f32 * 1e-9);
    }
    tracing::info!(
        knee_commands = node.motors[0].commands,
        ankle_commands = node.motors[1].commands,
        send_failures = node.send_failures,
        "osl-ak-sim stopping"
    );
    Ok(())
}
