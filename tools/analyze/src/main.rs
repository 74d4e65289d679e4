//! `osl-analyze`: evaluation of the policies on the closed loop (see the crate docs).

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use osl_analyze::{compare, offline};
use osl_config::{Policy, RtConfig};

#[derive(Parser)]
#[command(
    about = "Evaluation of the policies on the closed loop, in-process and faster than real time"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// The TCN policy against the impedance demonstrator on the configured user and circuit:
    /// writes compare.json, COMPARE.md and profiles.png.
    Compare {
        /// rt-config file (user, circuit seed, limits, models).
        #[arg(long, default_value = "rt-config/sim.toml")]
        config: PathBuf,
        /// Simulated seconds per policy.
        #[arg(long, default_value_t = 300.0)]
        seconds: f64,
        /// Output directory.
        #[arg(long, default_value = "reports/compare")]
        out: PathBuf,
    },
}

/// A one-line progress indicator on stderr (a bar when stderr is a terminal, else a line per
/// 10 %).
fn progress(label: &'static str) -> impl FnMut(f64) {
    use std::io::IsTerminal;
    let tty = std::io::stderr().is_terminal();
    let mut last = -1i64;
    move |f: f64| {
        let pct = (f * 100.0).round() as i64;
        if tty {
            let bars = (f * 40.0).round() as usize;
            eprint!("\r{label:>10} [{:<40}] {pct:3}%", "#".repeat(bars));
            if pct >= 100 {
                eprintln!();
            }
            let _ = std::io::stderr().flush();
        } else if pct / 10 != last / 10 {
            eprintln!("{label}: {pct}%");
        }
        last = pct;
    }
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().cmd {
        Cmd::Compare {
            config,
            seconds,
            out,
        } => {
            let cfg = RtConfig::load(&config)?;
            let demo = offline::run(
                &cfg,
                &config,
                Policy::Impedance,
                Some(Policy::Tcn),
                seconds,
                progress("impedance"),
            )?;
            let tcn = offline::run(&cfg, &config, Policy::Tcn, None, seconds, progress("tcn"))?;
            let (c, means) = compare::compare(&demo, &tcn);
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let json = out.join("compare.json");
            std::fs::write(&json, serde_json::to_string_pretty(&c)?)
                .with_context(|| format!("writing {}", json.display()))?;
            compare::profiles_png(&means, &out.join("profiles.png"))?;
            let md = compare::markdown(&c);
            let doc = format!(
                "# TCN policy vs impedance demonstrator\n\n`osl-analyze compare --config {} \
                 --seconds {seconds}`: both policies on the same simulated user and circuit, \
                 in-process (hwio's gate, sensor checks and simulator, osl-infer's policies; no \
                 transport, every command on time).\n\n{md}\n![mean stride profiles](profiles.png)\n",
                config.display()
            );
            let path = out.join("COMPARE.md");
            std::fs::write(&path, &doc).with_context(|| format!("writing {}", path.display()))?;
            print!("{md}");
        }
    }
    Ok(())
}
