//! A policy of one's own, plugged into the stack: the whole of what it takes.
//!
//! 1. Implement [`ControlPolicy`]: one sensor frame in, one actuator command out, no allocation.
//!    This one is a two-state impedance controller on the load cell: a stiff knee and ankle
//!    while the foot is loaded, a flexing then extending knee in swing.
//! 2. Run it as an inference process with [`osl_infer::run_policy`]: it subscribes to the
//!    frames, answers each with a command on its channel, reports status and a summary.
//! 3. Point a `[[process]]` entry with `role = "infer"` at the binary:
//!
//! ```toml
//! [[process]]
//! name = "osl-infer"
//! command = "/path/to/target/release/examples/custom_policy"
//! role = "infer"
//! start_order = 2
//! depends_on = ["osl-hwio"]
//! ready = "status"
//! restart = "permanent"
//! ```
//!
//! hwio's gate judges its commands like any policy's (docs/architecture.md §4): a command beyond
//! `[limits]`, late, frozen or non-finite is answered by the safe law. `tests/tests/custom_policy.rs`
//! runs this example in the stack.

use clap::Parser;
use osl_msgs::{ActuatorCommand, CommandSource, Estimate, JointCommand, Phase, SensorFrame};
use osl_policy::ControlPolicy;

#[global_allocator]
static ALLOC: osl_rt::rt_alloc::RtAllocator = osl_rt::rt_alloc::RtAllocator;

/// Stance while the axial load is above this fraction of body weight.
const STANCE_FRAC_BW: f32 = 0.2;

/// Two-state impedance on the load cell, gains per kg of body mass.
struct TwoState {
    mass_kg: f32,
    stance_load_n: f32,
}

impl ControlPolicy for TwoState {
    fn step(&mut self, frame: &SensorFrame, cmd: &mut ActuatorCommand, est: &mut Estimate) -> bool {
        let m = self.mass_kg;
        let stance = frame.axial_load_n > self.stance_load_n;
        // (knee target rad, knee k, ankle target rad, ankle k) with k in Nm/rad/kg.
        let (knee_eq, knee_k, ankle_eq, ankle_k) = if stance {
            (0.05, 3.0, 0.0, 4.0)
        } else if frame.knee_vel() > 0.0 && frame.knee_pos() < 0.9 {
            (1.1, 0.6, 0.1, 0.6) // flex to clear the ground
        } else {
            (0.05, 0.4, 0.0, 0.6) // extend for the landing
        };
        cmd.knee = JointCommand::impedance(knee_eq, 0.0, knee_k * m, 0.05 * m, 0.0);
        cmd.ankle = JointCommand::impedance(ankle_eq, 0.0, ankle_k * m, 0.02 * m, 0.0);
        cmd.source = CommandSource::Impedance as u8;
        let phase = if stance { Phase::Stance } else { Phase::Swing };
        cmd.phase = phase as u8;
        est.phase = phase as u8;
        true
    }
}

/// The command line every inference process of the stack gets from the supervisor.
#[derive(Debug, Parser)]
struct Cli {
    #[command(flatten)]
    common: osl_svc::CommonArgs,
    /// Passed by the supervisor to every inference process; this policy has no variants.
    #[arg(long)]
    policy: Option<String>,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    osl_svc::init_logging(cli.common.log_json);
    let run = osl_infer::run_policy(&cli.common, |cfg| {
        let mass_kg = cfg.user.body_mass_kg as f32;
        let policy = TwoState {
            mass_kg,
            stance_load_n: STANCE_FRAC_BW * mass_kg * 9.81,
        };
        Ok((Box::new(policy) as Box<dyn ControlPolicy>, "two-state"))
    });
    match run {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("custom_policy: error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
