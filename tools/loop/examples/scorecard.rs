//! Prints the gait scorecard of a config's policy on the demo circuit, run through the leg's own
//! control cycle: the tool for calibrating a policy against the judge (docs/judge.md).
//! `cargo run --release -p osl-loop --example scorecard -- [config] [impedance|tcn|safe|tcn-stance|tcn-swing] [seconds]`
//!
//! `tcn-stance` and `tcn-swing` split the TCN pair to tell which half fails: the TCN's command
//! in the phase named and the demonstrator's in the other (both step on every frame, so each
//! keeps its history; the phase is the TCN's own phase machine's).
//!
//! After the scorecard it prints what the gate did (applied, refused by which rule) and each
//! mode's mean push-off per stride, got against expected: the
//! figures behind the `push_work` and `push_torque` bands.

use std::collections::BTreeMap;
use std::path::PathBuf;

use osl_backends::SimBackend;
use osl_config::{Policy, RtConfig};
use osl_loop::ClosedLoop;
use osl_msgs::{ActuatorCommand, Estimate, Phase, SensorFrame};
use osl_policy::ControlPolicy;

/// The TCN pair in one phase, the demonstrator in the other.
struct Split {
    tcn: Box<dyn ControlPolicy>,
    demo: Box<dyn ControlPolicy>,
    tcn_in: Phase,
    demo_cmd: ActuatorCommand,
    demo_est: Estimate,
}

impl ControlPolicy for Split {
    fn step(&mut self, frame: &SensorFrame, cmd: &mut ActuatorCommand, est: &mut Estimate) -> bool {
        let ok = self.tcn.step(frame, cmd, est);
        let demo_ok = self
            .demo
            .step(frame, &mut self.demo_cmd, &mut self.demo_est);
        if cmd.phase != self.tcn_in as u8 {
            *cmd = self.demo_cmd;
            return demo_ok;
        }
        ok
    }
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let path = PathBuf::from(args.next().unwrap_or_else(|| "rt-config/sim.toml".into()));
    let which = args.next().unwrap_or_else(|| "impedance".into());
    let seconds: f64 = match args.next() {
        Some(s) => s
            .parse()
            .map_err(|_| anyhow::anyhow!("seconds: not a number: {s:?}"))?,
        None => 240.0,
    };
    let cfg = RtConfig::load(&path)?;
    let make = |p| osl_policy::make_policy(&cfg, &path, p);
    let split = |tcn_in| -> anyhow::Result<Box<dyn ControlPolicy>> {
        Ok(Box::new(Split {
            tcn: make(Policy::Tcn)?,
            demo: make(Policy::Impedance)?,
            tcn_in,
            demo_cmd: ActuatorCommand::default(),
            demo_est: Estimate::default(),
        }))
    };
    let (policy, armed) = match which.as_str() {
        "impedance" => (make(Policy::Impedance)?, true),
        "tcn" => (make(Policy::Tcn)?, true),
        "safe" => (make(Policy::Impedance)?, false),
        "tcn-stance" => (split(Phase::Stance)?, true),
        "tcn-swing" => (split(Phase::Swing)?, true),
        other => anyhow::bail!(
            "policy: {other:?} is none of impedance, tcn, safe, tcn-stance, tcn-swing"
        ),
    };
    let mut lp = ClosedLoop::new(&cfg, SimBackend::from_config(&cfg)?, policy, None);
    lp.set_armed(armed);
    let n = (seconds / (cfg.period_ns() as f64 * 1e-9)) as u64;
    // Push-off per mode, summed over the strides as they complete: strides, positive ankle work
    // got and expected (J/kg), peak plantarflexion torque got and expected (Nm/kg).
    let mut push: BTreeMap<String, [f64; 5]> = BTreeMap::new();
    let mut seen = 0u32;
    for i in 0..n {
        lp.decide();
        let sim = lp.backend().simulator();
        let done: u32 = sim.scorecard().per_mode.iter().map(|m| m.strides).sum();
        if done != seen {
            seen = done;
            if let Some(s) = sim.last_stride_score() {
                let e = push.entry(format!("{:?}", s.mode)).or_default();
                let v = [
                    1.0,
                    s.push_work_j_per_kg[0],
                    s.push_work_j_per_kg[1],
                    s.push_torque_nm_per_kg[0],
                    s.push_torque_nm_per_kg[1],
                ];
                for (a, b) in e.iter_mut().zip(v) {
                    *a += f64::from(b);
                }
            }
        }
        if i % 6000 == 5999 {
            eprintln!(
                "{:.0} of {seconds:.0} s",
                (i + 1) as f64 * cfg.period_ns() as f64 * 1e-9
            );
        }
    }
    print!("{}", lp.backend().simulator().scorecard());
    // What the leg's cycle did: a check that fires on a clean walk shows here.
    let c = lp.counts();
    println!(
        "gate: {} cycles, {} applied, {} safe entries, refused: {} bad sensors, {} frozen, {} out of range, {} not finite",
        c.cycles, c.applied, c.safe_entries, c.bad_sensors, c.frozen, c.out_of_range, c.not_finite
    );
    println!("push-off, mean per stride (got / expected):");
    for (mode, e) in push {
        let k = e[0];
        println!(
            "  {mode}: {k} strides, positive ankle work {:.3} / {:.3} J/kg, peak plantarflexion torque {:.3} / {:.3} Nm/kg",
            e[1] / k,
            e[2] / k,
            e[3] / k,
            e[4] / k
        );
    }
    Ok(())
}
