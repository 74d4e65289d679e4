//! `osl-mode`: the experimenter tells a running stack which locomotion mode the person is in.
//!
//! ```text
//! osl-mode --prefix osl SA          # send one choice and exit
//! osl-mode --prefix osl --hold LW   # send LW, then one mode per line from stdin, until EOF or ^C
//! ```
//!
//! The choice goes on `osl/operator/mode` ([`osl_msgs::OperatorMode`]). infer hands the latest
//! one to its policy before every frame: the impedance controller uses it where a frame has no
//! simulator truth (a leg), the TCN ignores it. The logger records it. The topic keeps the
//! latest choice of a live `osl-mode` for processes that join later, so with `--hold` an infer
//! restarted by the supervisor gets the current mode at once; after a one-shot `osl-mode` has
//! exited, a restarted infer starts in level walking until the next choice.

use std::io::BufRead;
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Parser;
use osl_ipc::{Bus, Publisher, topic};
use osl_msgs::{Mode, OperatorMode};

#[derive(Parser)]
#[command(
    name = "osl-mode",
    about = "Tell a running stack the person's locomotion mode"
)]
struct Cli {
    /// Stack prefix
    #[arg(long, default_value = "osl")]
    prefix: String,
    /// Stay, reading further modes from stdin (one per line), until EOF, SIGINT or SIGTERM
    #[arg(long)]
    hold: bool,
    /// LW, RA, RD, SA, SD (the paper's modes), stand, or none (withdraw the choice)
    mode: String,
}

/// The mode a word names ([`Mode::from_word`]).
fn parse(word: &str) -> anyhow::Result<Mode> {
    match Mode::from_word(word) {
        Some(m) => Ok(m),
        None => bail!(
            "unknown mode {:?}: LW, RA, RD, SA, SD, stand or none",
            word.trim().to_ascii_lowercase()
        ),
    }
}

struct Sender {
    bus: Bus,
    publisher: Publisher<OperatorMode>,
    seq: u64,
}

impl Sender {
    fn open(prefix: &str) -> anyhow::Result<Sender> {
        let bus = Bus::open(prefix, &format!("osl-mode-{}", std::process::id()))
            .with_context(|| format!("opening stack {prefix:?}"))?;
        let publisher = bus.publisher::<OperatorMode>(&topic::OPERATOR_MODE)?;
        // The stack's subscribers must see the new publisher before the first choice is sent.
        std::thread::sleep(Duration::from_millis(50));
        Ok(Sender {
            bus,
            publisher,
            seq: 0,
        })
    }

    /// Sends `mode` and says who listens; refuses when nobody does.
    fn send(&mut self, mode: Mode) -> anyhow::Result<()> {
        self.publisher.update_connections();
        let mut listeners: Vec<String> = self
            .bus
            .subscriber_nodes(&self.publisher)
            .into_iter()
            .map(|n| n.name)
            .collect();
        listeners.sort();
        listeners.dedup();
        if listeners.is_empty() {
            bail!(
                "no process of stack {:?} listens for mode choices: is the stack running?",
                self.bus.prefix()
            );
        }
        self.seq += 1;
        self.publisher.send(&OperatorMode {
            seq: self.seq,
            t_mono_ns: osl_rt::now_ns(),
            mode: mode as u8,
            _reserved: [0; 7],
        })?;
        println!(
            "mode {} sent to {}",
            match mode {
                Mode::Unknown => "none (level walking)",
                m => m.abbrev(),
            },
            listeners.join(", ")
        );
        Ok(())
    }
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let first = parse(&cli.mode)?;
    let mut s = Sender::open(&cli.prefix)?;
    s.send(first)?;
    if cli.hold {
        osl_rt::signals::install_stop_handlers();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::stdin().lock().lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        while !osl_rt::signals::stop_requested() {
            match rx.recv_timeout(Duration::from_millis(50)) {
                Ok(line) if line.trim().is_empty() => {}
                Ok(line) => match parse(&line) {
                    Ok(m) => s.send(m)?,
                    Err(e) => eprintln!("osl-mode: {e}"),
                },
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
            }
        }
    } else {
        // Stay on the bus until the choice has been taken (infer reads it on its next frame).
        std::thread::sleep(Duration::from_millis(200));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_mode_word_parses_and_others_are_refused() {
        for (w, m) in [
            ("LW", Mode::LevelWalk),
            ("ra", Mode::RampAscent),
            ("RD", Mode::RampDescent),
            ("sa", Mode::StairAscent),
            ("SD", Mode::StairDescent),
            ("stand", Mode::Standing),
            ("none", Mode::Unknown),
        ] {
            assert_eq!(parse(w).expect("parses"), m, "{w}");
        }
        let e = parse("stairs").expect_err("refused").to_string();
        assert!(e.contains("LW, RA, RD, SA, SD, stand or none"), "{e}");
    }
}
