//! Prints the gait scorecard of a config's policy on the demo circuit, run through the leg's own
//! control cycle: the tool for calibrating a policy against the judge (docs/judge.md).
//! `cargo run --release -p osl-loop --example scorecard -- [config] [impedance|tcn|safe] [seconds]`

use std::path::PathBuf;

use osl_backends::SimBackend;
use osl_config::{Policy, RtConfig};
use osl_loop::ClosedLoop;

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
    let (policy, armed) = match which.as_str() {
        "impedance" => (Policy::Impedance, true),
        "tcn" => (Policy::Tcn, true),
        "safe" => (Policy::Impedance, false),
        other => anyhow::bail!("policy: {other:?} is none of impedance, tcn, safe"),
    };
    let mut lp = ClosedLoop::new(
        &cfg,
        SimBackend::from_config(&cfg)?,
        osl_policy::make_policy(&cfg, &path, policy)?,
        None,
    );
    lp.set_armed(armed);
    let n = (seconds / (cfg.period_ns() as f64 * 1e-9)) as u64;
    for i in 0..n {
        lp.decide();
        if i % 6000 == 5999 {
            eprintln!(
                "{:.0} of {seconds:.0} s",
                (i + 1) as f64 * cfg.period_ns() as f64 * 1e-9
            );
        }
    }
    print!("{}", lp.backend().simulator().scorecard());
    Ok(())
}
