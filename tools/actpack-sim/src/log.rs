//! The event log (`--log FILE.jsonl`): one JSON object per line for every event a device
//! receives or does, flushed line by line so a test can read it while the simulator runs. The
//! stepping loop only sends a small value down a channel; a writer thread formats and writes.
//! The MIP IMUs log each command they receive, their host opening and closing the port and
//! their faults; never their stream packets (the report counts those).

use std::io::Write;
use std::path::Path;
use std::sync::mpsc;

use fx_double::wire::Gains;
use serde_json::{Value, json};

/// One event.
#[derive(Debug, Clone)]
pub enum Event {
    /// Both ports listen.
    Ready {
        /// Knee and ankle socket paths.
        ports: [String; 2],
        /// Each simulated MIP IMU: segment, the config's port (a symlink), the pty behind it.
        imus: Vec<(&'static str, String, String)>,
    },
    /// A host connected to a device's socket.
    Connect,
    /// The host's hello (`fxOpen`).
    Open {
        /// Baud rate asked for.
        baud: u32,
        /// The library's log level.
        log_level: u32,
        /// False for a `--silent` device.
        answered: bool,
    },
    /// `fxRequestFirmwareVersion`.
    FirmwareRequest {
        /// The version answered (`None`: silent).
        answered: Option<[u32; 3]>,
    },
    /// A stream starts.
    StreamStart {
        /// Rate asked for.
        hz: u32,
        /// With safety.
        safety: bool,
        /// Heartbeat period (0 without safety).
        heartbeat_ms: u16,
        /// The host asked its library to log to a file.
        log: bool,
    },
    /// `fxSetGains`.
    Gains(Gains),
    /// `fxSendMotorCommand`.
    MotorCommand {
        /// Controller code.
        controller: i32,
        /// Setpoint.
        value: i32,
        /// Joint torque the device applied at once, Nm.
        torque_nm: f64,
        /// Motor current, mA.
        current_ma: f64,
        /// Why the command was not executed.
        ignored: Option<&'static str>,
    },
    /// The watchdog turned the motor off.
    HeartbeatShutdown {
        /// Time since the last heartbeat, ms.
        ms_since_heartbeat: f64,
        /// Joint torque until then, Nm.
        torque_before_nm: f64,
    },
    /// `fxStopStreaming`.
    StreamStop,
    /// `fxClose`.
    Close,
    /// The host's socket closed (or was replaced by a new connection, or sent garbage).
    Disconnect {
        /// `closed`, `replaced`, `error: …`.
        reason: String,
    },
    /// A MIP IMU received a command.
    MipCommand {
        /// Descriptor set.
        set: u8,
        /// Command descriptor.
        descriptor: u8,
        /// ACK/NACK code answered; `None`: not answered (silent).
        code: Option<u8>,
    },
    /// A host opened (true) or closed (false) a MIP IMU's port.
    MipHost {
        /// Open.
        open: bool,
    },
    /// A MIP IMU's fault changed (control line or `--silent-imu`).
    MipFault {
        /// `silent`, `stall`, `orientation_invalid`, `corrupt`.
        fault: &'static str,
        /// 0/1, or the packet count for `corrupt`.
        value: u32,
    },
    /// A line on the control socket.
    Control {
        /// The line.
        line: String,
        /// The answer.
        reply: String,
    },
}

/// An event with its time and device.
#[derive(Debug, Clone)]
pub struct Stamped {
    /// ms since the simulator started.
    pub t_ms: f64,
    /// CLOCK_MONOTONIC, ns (to correlate with a test's own clock).
    pub mono_ns: u64,
    /// `knee`, `ankle`, a MIP IMU (`thigh_imu`), or `None` for the whole simulator.
    pub device: Option<&'static str>,
    /// What happened.
    pub event: Event,
}

impl Stamped {
    /// The JSON line.
    pub fn to_json(&self) -> Value {
        let (name, mut v) = match &self.event {
            Event::Ready { ports, imus } => {
                let imus: Vec<Value> = imus
                    .iter()
                    .map(|(s, p, t)| json!({"segment": s, "port": p, "pty": t}))
                    .collect();
                ("ready", json!({"ports": ports, "imus": imus}))
            }
            Event::Connect => ("connect", json!({})),
            Event::Open {
                baud,
                log_level,
                answered,
            } => (
                "open",
                json!({"baud": baud, "log_level": log_level, "answered": answered}),
            ),
            Event::FirmwareRequest { answered } => (
                "firmware_request",
                json!({"answered": answered.map(|v| format!("{}.{}.{}", v[0], v[1], v[2]))}),
            ),
            Event::StreamStart {
                hz,
                safety,
                heartbeat_ms,
                log,
            } => (
                "stream_start",
                json!({"hz": hz, "safety": safety, "heartbeat_ms": heartbeat_ms, "log": log}),
            ),
            Event::Gains(g) => (
                "gains",
                json!({"kp": g.kp, "ki": g.ki, "kd": g.kd, "k": g.k, "b": g.b, "ff": g.ff}),
            ),
            Event::MotorCommand {
                controller,
                value,
                torque_nm,
                current_ma,
                ignored,
            } => (
                "motor_command",
                json!({"controller": controller, "value": value, "torque_nm": torque_nm,
                       "current_ma": current_ma, "ignored": ignored}),
            ),
            Event::HeartbeatShutdown {
                ms_since_heartbeat,
                torque_before_nm,
            } => (
                "heartbeat_shutdown",
                json!({"ms_since_heartbeat": ms_since_heartbeat,
                       "torque_before_nm": torque_before_nm}),
            ),
            Event::StreamStop => ("stream_stop", json!({})),
            Event::Close => ("close", json!({})),
            Event::Disconnect { reason } => ("disconnect", json!({"reason": reason})),
            Event::MipCommand {
                set,
                descriptor,
                code,
            } => (
                "mip_command",
                json!({"set": set, "descriptor": descriptor, "code": code,
                       "answered": code.is_some()}),
            ),
            Event::MipHost { open } => ("mip_host", json!({"open": open})),
            Event::MipFault { fault, value } => {
                ("mip_fault", json!({"fault": fault, "value": value}))
            }
            Event::Control { line, reply } => ("control", json!({"line": line, "reply": reply})),
        };
        if let Value::Object(m) = &mut v {
            m.insert("event".into(), name.into());
            m.insert("t_ms".into(), self.t_ms.into());
            m.insert("mono_ns".into(), self.mono_ns.into());
            if let Some(d) = self.device {
                m.insert("device".into(), d.into());
            }
        }
        v
    }
}

/// The sending end; without `--log` events are dropped at once.
#[derive(Debug, Clone)]
pub struct Log {
    tx: Option<mpsc::Sender<Stamped>>,
}

impl Log {
    /// No log.
    pub fn none() -> Self {
        Log { tx: None }
    }

    /// A log written to `path` (truncated) by a writer thread, which ends when every [`Log`]
    /// is dropped.
    pub fn to_file(path: &Path) -> std::io::Result<(Self, std::thread::JoinHandle<()>)> {
        let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
        let (tx, rx) = mpsc::channel::<Stamped>();
        let h = std::thread::Builder::new()
            .name("actpack-log".into())
            .spawn(move || {
                for e in rx {
                    // A full disk must not stop the simulated devices; the events are lost.
                    let _ = writeln!(f, "{}", e.to_json());
                    let _ = f.flush();
                }
            })?;
        Ok((Log { tx: Some(tx) }, h))
    }

    /// A log whose events arrive on the returned receiver (tests of the stepping loop).
    pub fn channel() -> (Self, mpsc::Receiver<Stamped>) {
        let (tx, rx) = mpsc::channel();
        (Log { tx: Some(tx) }, rx)
    }

    /// Records `e`.
    pub fn send(&self, e: Stamped) {
        if let Some(tx) = &self.tx {
            let _ = tx.send(e);
        }
    }
}
