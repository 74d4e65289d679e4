//! The control socket (`--control PATH`): text lines that inject device faults at run time.
//!
//! | line | effect |
//! |---|---|
//! | `i2t knee 1` / `i2t knee 0` | `status_ex` bit 1 (I²t limit) set / cleared |
//! | `temp ankle 85` | case temperature, °C |
//! | `batt 15000` | battery voltage, mV (both ActPacks) |
//! | `stall knee 1` / `stall knee 0` | stop / resume sending samples |
//! | `mip thigh silent 1` / `… 0` | that MIP IMU ignores commands, sends nothing / answers |
//! | `mip thigh stall 1` / `… 0` | it answers commands but streams nothing / streams again |
//! | `mip thigh orientation_invalid 1` / `… 0` | its filter packets are flagged invalid / valid |
//! | `mip foot corrupt 5` | its next 5 stream packets go out with a bad checksum |
//! | `loadcell live 1` / `… 0` | the load cell (`--loadcell`) reads the simulated wrench / unloaded |
//!
//! Each line is answered with `ok` or `error: …` once the stepping loop has applied it.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::Path;
use std::sync::mpsc;
use std::time::Duration;

use crate::device_index;
use crate::mip::{self, Fault};

/// A parsed control line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Control {
    /// Device index, I²t bit.
    I2t(usize, bool),
    /// Device index, case temperature °C.
    Temp(usize, f64),
    /// Battery voltage, mV.
    Batt(f64),
    /// Device index, stalled.
    Stall(usize, bool),
    /// A MIP IMU's fault: segment index (into [`mip::SEGMENTS`]), fault.
    Mip(usize, Fault),
    /// The load cell reads the simulated wrench (true) or unloaded.
    LoadcellLive(bool),
}

/// Parses one line.
pub fn parse(line: &str) -> Result<Control, String> {
    let w: Vec<&str> = line.split_whitespace().collect();
    let dev =
        |s: &str| device_index(s).ok_or_else(|| format!("unknown device {s:?}: knee | ankle"));
    let flag = |s: &str| match s {
        "1" => Ok(true),
        "0" => Ok(false),
        _ => Err(format!("expected 0 or 1, got {s:?}")),
    };
    let num = |s: &str| {
        s.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("expected a number, got {s:?}"))
    };
    match w.as_slice() {
        ["i2t", d, f] => Ok(Control::I2t(dev(d)?, flag(f)?)),
        ["temp", d, t] => Ok(Control::Temp(dev(d)?, num(t)?)),
        ["batt", mv] => Ok(Control::Batt(num(mv)?)),
        ["stall", d, f] => Ok(Control::Stall(dev(d)?, flag(f)?)),
        ["loadcell", "live", f] => Ok(Control::LoadcellLive(flag(f)?)),
        ["mip", seg, what, v] => {
            let s = mip::segment_index(seg)
                .ok_or_else(|| format!("unknown segment {seg:?}: shank | thigh | foot"))?;
            let fault = match *what {
                "silent" => Fault::Silent(flag(v)?),
                "stall" => Fault::Stall(flag(v)?),
                "orientation_invalid" => Fault::OrientationInvalid(flag(v)?),
                "corrupt" => Fault::Corrupt(
                    v.parse()
                        .map_err(|_| format!("expected a packet count, got {v:?}"))?,
                ),
                _ => {
                    return Err(format!(
                        "unknown MIP fault {what:?}: silent | stall | orientation_invalid 0|1, \
                         corrupt N"
                    ));
                }
            };
            Ok(Control::Mip(s, fault))
        }
        _ => Err(format!(
            "unknown command {line:?}: i2t DEV 0|1, temp DEV C, batt MV, stall DEV 0|1, \
             mip SEG silent|stall|orientation_invalid 0|1, mip SEG corrupt N, loadcell live 0|1"
        )),
    }
}

/// A line waiting for the stepping loop, and where its answer goes.
pub struct Request {
    /// The line as received.
    pub line: String,
    /// Receives `ok` or `error: …`.
    pub reply: mpsc::Sender<String>,
}

/// Listens on `path` (a stale socket file is removed first); every connection gets a thread
/// that forwards its lines to the returned receiver and writes back the answers.
pub fn serve(path: &Path) -> std::io::Result<mpsc::Receiver<Request>> {
    let _ = std::fs::remove_file(path);
    let listener = UnixListener::bind(path)?;
    let (tx, rx) = mpsc::channel();
    std::thread::Builder::new()
        .name("actpack-control".into())
        .spawn(move || {
            for conn in listener.incoming().flatten() {
                let tx = tx.clone();
                let _ = std::thread::Builder::new()
                    .name("actpack-control-conn".into())
                    .spawn(move || connection(conn, tx));
            }
        })?;
    Ok(rx)
}

fn connection(conn: UnixStream, tx: mpsc::Sender<Request>) {
    let Ok(mut out) = conn.try_clone() else {
        return;
    };
    for line in BufReader::new(conn).lines() {
        let Ok(line) = line else { return };
        if line.trim().is_empty() {
            continue;
        }
        let (rtx, rrx) = mpsc::channel();
        if tx.send(Request { line, reply: rtx }).is_err() {
            return;
        }
        let answer = rrx
            .recv_timeout(Duration::from_secs(2))
            .unwrap_or_else(|_| "error: the simulator did not answer".into());
        if writeln!(out, "{answer}").is_err() {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_parse_or_explain() {
        assert_eq!(parse("i2t knee 1"), Ok(Control::I2t(0, true)));
        assert_eq!(parse("temp ankle 85"), Ok(Control::Temp(1, 85.0)));
        assert_eq!(parse(" batt 15000 "), Ok(Control::Batt(15000.0)));
        assert_eq!(parse("stall knee 0"), Ok(Control::Stall(0, false)));
        assert!(parse("i2t hip 1").is_err());
        assert!(parse("i2t knee yes").is_err());
        assert!(parse("temp knee nan").is_err());
        assert!(parse("reboot").is_err());
        assert_eq!(
            parse("mip thigh silent 1"),
            Ok(Control::Mip(1, Fault::Silent(true)))
        );
        assert_eq!(
            parse("mip foot stall 0"),
            Ok(Control::Mip(2, Fault::Stall(false)))
        );
        assert_eq!(
            parse("mip thigh orientation_invalid 1"),
            Ok(Control::Mip(1, Fault::OrientationInvalid(true)))
        );
        assert_eq!(
            parse("mip shank corrupt 5"),
            Ok(Control::Mip(0, Fault::Corrupt(5)))
        );
        assert!(parse("mip hip stall 1").is_err());
        assert!(parse("mip thigh stall 2").is_err());
        assert!(parse("mip thigh corrupt -1").is_err());
        assert!(parse("mip thigh reboot 1").is_err());
        assert!(parse("mip thigh stall").is_err());
        assert_eq!(parse("loadcell live 1"), Ok(Control::LoadcellLive(true)));
        assert!(parse("loadcell live 2").is_err());
        assert!(parse("loadcell dead 1").is_err());
    }
}
