//! `osl-analyze`: evaluation of the policies on the closed loop (see the crate docs).

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use osl_analyze::{compare, offline, paper};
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
    /// The paper's evaluation on our loop: the deployment protocol with the TCN policy, the
    /// training subjects under the demonstrator, mixed models, integrated gradients, the M_y
    /// ablation; writes REPORT.md, results.json and the figures.
    Paper {
        /// rt-config file (limits, TCN law, models, sim seed).
        #[arg(long, default_value = "rt-config/sim.toml")]
        config: PathBuf,
        /// Output directory.
        #[arg(long, default_value = "reports/paper")]
        out: PathBuf,
        /// Population seed of the training subjects: the dataset seed of the shipped models
        /// (their cards' `data` field).
        #[arg(long, default_value_t = 1)]
        training_seed: u64,
        /// Simulation threads.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Skip the real-time multi-process run of one condition (needs osl-supervisor next to
        /// this executable, and about 70 s).
        #[arg(long)]
        no_realtime_check: bool,
    },
}

/// Progress of a multi-step job on stderr: a bar on a terminal, else a line per 10 %.
fn job_progress() -> impl Fn(&str, usize, usize) + Sync {
    use std::io::IsTerminal;
    let tty = std::io::stderr().is_terminal();
    let last = std::sync::Mutex::new((String::new(), -1i64));
    move |label: &str, done: usize, total: usize| {
        let pct = (done * 100 / total.max(1)) as i64;
        let mut l = last.lock().unwrap_or_else(|e| e.into_inner());
        if tty {
            let bars = (pct * 40 / 100) as usize;
            eprint!("\r{label:>24} [{:<40}] {done}/{total}", "#".repeat(bars));
            if done >= total {
                eprintln!();
            }
            let _ = std::io::stderr().flush();
        } else if l.0 != label || pct / 10 != l.1 / 10 {
            eprintln!("{label}: {done}/{total}");
        }
        *l = (label.to_string(), pct);
    }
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
                 in-process (the leg's control cycle, osl-cycle, on the simulated leg, with the \
                 policies of osl-policy called directly; no transport, every command on time).\n\n{md}\n![mean stride profiles](profiles.png)\n",
                config.display()
            );
            let path = out.join("COMPARE.md");
            std::fs::write(&path, &doc).with_context(|| format!("writing {}", path.display()))?;
            print!("{md}");
        }
        Cmd::Paper {
            config,
            out,
            training_seed,
            threads,
            no_realtime_check,
        } => {
            if !no_realtime_check {
                paper::supervisor_exe()?;
            }
            let command = std::env::args()
                .skip(1)
                .fold("osl-analyze".to_string(), |a, b| a + " " + &b);
            let r = paper::run_paper(
                &paper::PaperOptions {
                    config_file: &config,
                    out: &out,
                    training_seed,
                    threads,
                    realtime_check: !no_realtime_check,
                    command,
                },
                &job_progress(),
            )?;
            println!("{}", serde_json::to_string_pretty(&r)?);
            println!("report: {}", out.join("REPORT.md").display());
        }
    }
    Ok(())
}
