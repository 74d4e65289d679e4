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
    /// Joint-side damping of the drives' command-timeout state, Nm·s/rad.
    #[arg(long, default_value_t = osl_ak_sim::TIMEOUT_DAMPING)]
    timeout_damping: f32,
    /// Write a JSON report of both drives here on exit (commands, timeouts, final state).
    #[arg(long)]
    report: Option<PathBuf>,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    osl_svc::init_logging(false);
    osl_rt::signals::install_stop_handlers();
    let cfg = osl_config::RtConfig::load(&cli.config)?;
    let hw = cfg.hw.as_ref().context("the config has no [hw] section")?;
    let can = hw.can.as_ref().with_context(|| {
        format!(
            "{}: no [hw.can]: osl-ak-sim simulates AK actuators on CAN",
            cli.config.display()
        )
    })?;
    if hw.knee.ak().is_none() {
        anyhow::bail!(
            "{}: the joints have no [hw.<joint>.actuator] (AK)",
            cli.config.display()
        );
    }
    let iface = cli.interface.as_deref().unwrap_or(&can.interface);
    let bus = SocketCanBus::open(iface)?;
    let seed = cfg.sim.as_ref().map_or(0, |s| s.seed);
    let mut node = osl_ak_sim::LegNode::new(hw, bus, seed);
    node.motors[0].fault_code = cli.knee_fault;
    for m in &mut node.motors {
        m.timeout_damping = cli.timeout_damping;
    }
    let period = cfg.period_ns();
    let mut clock = PeriodicClock::new(period);
    tracing::info!(iface, "osl-ak-sim running");
    let names = ["knee", "ankle"];
    let mut seen = [0u64; 2];
    while !osl_rt::signals::stop_requested() {
        clock.wait();
        node.step(period as f32 * 1e-9);
        for (i, m) in node.motors.iter().enumerate() {
            if m.timeouts != seen[i] {
                seen[i] = m.timeouts;
                tracing::warn!(
                    drive = names[i],
                    timeout_ms = m.timeout_s * 1e3,
                    last_torque_nm = m.torque_at_timeout_nm,
                    "no command within the drive timeout: damping the joint"
                );
            }
        }
    }
    tracing::info!(
        knee_commands = node.motors[0].commands,
        ankle_commands = node.motors[1].commands,
        send_failures = node.send_failures,
        "osl-ak-sim stopping"
    );
    if let Some(p) = &cli.report {
        let drives: Vec<serde_json::Value> = node
            .motors
            .iter()
            .zip(names)
            .map(|(m, name)| {
                serde_json::json!({
                    "drive": name,
                    "commands": m.commands,
                    "timeouts": m.timeouts,
                    "timed_out": m.timed_out,
                    "torque_at_timeout_nm": m.torque_at_timeout_nm,
                    "torque_nm": m.torque_nm,
                    "velocity_rad_s": m.velocity_rad_s,
                    "timeout_damping": m.timeout_damping,
                    "timeout_max_torque_nm": m.timeout_max_torque_nm,
                })
            })
            .collect();
        let rep = serde_json::json!({"schema": "osl-ak-sim/1", "drives": drives});
        std::fs::write(p, serde_json::to_string_pretty(&rep)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
