//! `osl-actpack-sim`: two simulated Dephy ActPacks (knee and ankle) on Unix sockets at the
//! `[hw.<joint>.actpack] port` paths of an rt-config, their joints driven by the leg simulator.
//! A process that loads `libfx_double.so` in place of Dephy's library talks to them with
//! `fxOpen(port, …)`.
//!
//! The loop runs on the absolute clock at [`STEP_NS`] (1 ms, a tenth of the control period):
//! each step it accepts connections, takes the hosts' messages, runs the heartbeat watchdogs,
//! steps the simulator under the motors' torques and sends each streaming device's sample when
//! due (at most one per step, so streams up to 1000 Hz keep their rate).
//!
//! Each `[hw.imu.<segment>] kind = "mip"` of the config is a simulated 3DM-GX5-25
//! (`osl_actpack_sim::mip`) on a pseudo-terminal whose slave the config's `port` links to; the
//! same loop reads its commands and queues its stream packets from the new frame, never waiting
//! on the pty.
//!
//! With `--loadcell` it also plays the leg's load cell on the i2c-stub
//! (`osl_actpack_sim::loadcell`): the strain amplifier's registers follow the simulated wrench
//! every [`LOADCELL_EVERY`] steps once made live.

use std::io::{ErrorKind, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Parser;
use fx_double::wire::{self, Decoder, Msg, Version};
use osl_actpack_sim::control::{self, Control};
use osl_actpack_sim::loadcell::StubAmplifier;
use osl_actpack_sim::log::{Event, Log, Stamped};
use osl_actpack_sim::mip::{self, Fault};
use osl_actpack_sim::pty::{self, Pty, PtyRead};
use osl_actpack_sim::{DEVICES, LABELS, Leg, device_index, label_index};
use osl_config::hw::{ImuDevice, ImuKind};
use osl_rt::PeriodicClock;
use osl_rt::clock::now_ns;

/// The simulator's step, ns.
const STEP_NS: u64 = 1_000_000;
/// Steps between two writes of the simulated load cell: 5 ms, two per hwio cycle, so hwio's read
/// is at most that old; each write is a system call, which under the VM's emulation costs the
/// simulated ActPacks time of their own.
const LOADCELL_EVERY: u64 = 5;
/// A host that stops reading gets no more samples once this much is queued for it, bytes.
const MAX_BACKLOG: usize = 64 * 1024;

/// Command line of osl-actpack-sim.
#[derive(Debug, Parser)]
#[command(
    name = "osl-actpack-sim",
    about = "Simulated Dephy ActPacks on Unix sockets, for the fx library double"
)]
struct Cli {
    /// rt-config file with a Dephy [hw] ([hw.dephy], [hw.<joint>.actpack]).
    #[arg(long)]
    config: PathBuf,
    /// Write every device event here as JSON lines.
    #[arg(long)]
    log: Option<PathBuf>,
    /// `DEV=X.Y.Z`: that ActPack reports another firmware (default `hw.dephy.firmware`).
    #[arg(long, value_name = "DEV=X.Y.Z")]
    firmware: Vec<String>,
    /// Leave this label out of both devices' labels and samples.
    #[arg(long, value_name = "NAME")]
    omit_label: Vec<String>,
    /// That ActPack never answers the handshake (`fxOpen` times out).
    #[arg(long, value_name = "DEV")]
    silent: Vec<String>,
    /// That MIP IMU (thigh, foot, shank) never answers anything, from the start.
    #[arg(long, value_name = "SEG")]
    silent_imu: Vec<String>,
    /// A Unix socket taking fault-injection lines (`i2t knee 1`, `temp ankle 85`, `batt MV`,
    /// `stall knee 1`, `mip thigh stall 1`, …: see the control module).
    #[arg(long)]
    control: Option<PathBuf>,
    /// On SIGTERM/SIGINT write a JSON summary per device here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Also play the load cell: the strain amplifier at `[hw.loadcell]`'s bus and address (the
    /// kernel's i2c-stub) reads the simulated wrench once the control line `loadcell live 1`
    /// comes, unloaded before (hwio takes its zero there).
    #[arg(long)]
    loadcell: bool,
}

/// A host connected to one device.
struct Client {
    stream: UnixStream,
    dec: Decoder,
    out: Vec<u8>,
}

/// One device's socket.
struct Port {
    path: PathBuf,
    listener: UnixListener,
    client: Option<Client>,
    silent: bool,
    /// Indices into [`LABELS`] this device streams.
    present: Vec<usize>,
    welcome: Vec<u8>,
    connections: u64,
    dropped_samples: u64,
}

/// One simulated MIP IMU and its pty.
struct Imu {
    dev: mip::Device,
    pty: Pty,
    /// The config's port: a symlink to the pty's slave.
    port: PathBuf,
    /// Times a host opened the port.
    host_opens: u64,
    /// Reads or writes of the pty that failed (other than "nothing"/"full"/"no host").
    io_errors: u64,
}

impl Imu {
    /// Counts a failed read or write of the pty (`doing`: "reading" or "writing") and warns on
    /// the first only: a broken pty would otherwise log every millisecond.
    fn io_error(&mut self, doing: &str, e: &std::io::Error) {
        self.io_errors += 1;
        if self.io_errors == 1 {
            tracing::warn!(
                imu = self.dev.device_name(),
                port = %self.port.display(),
                "{doing} the pty: {e}"
            );
        }
    }
}

struct Node {
    leg: Leg,
    ports: [Port; 2],
    imus: Vec<Imu>,
    log: Log,
    t0_ns: u64,
    sample: Vec<i32>,
    amplifier: Option<StubAmplifier>,
}

impl Node {
    fn stamp(&self, now: u64, device: Option<&'static str>, event: Event) -> Stamped {
        Stamped {
            t_ms: now.saturating_sub(self.t0_ns) as f64 * 1e-6,
            mono_ns: now,
            device,
            event,
        }
    }

    fn event(&self, now: u64, dev: usize, event: Event) {
        self.log.send(self.stamp(now, Some(DEVICES[dev]), event));
    }

    fn disconnect(&mut self, now: u64, dev: usize, reason: String) {
        if self.ports[dev].client.take().is_some() {
            self.event(now, dev, Event::Disconnect { reason });
        }
    }

    /// Accepts, reads and handles everything pending on `dev`'s socket.
    fn poll(&mut self, now: u64, dev: usize) {
        loop {
            match self.ports[dev].listener.accept() {
                Ok((s, _)) => {
                    if s.set_nonblocking(true).is_err() {
                        continue;
                    }
                    // One host per port, as with a serial device: a new one replaces the old.
                    self.disconnect(now, dev, "replaced".into());
                    self.ports[dev].connections += 1;
                    self.ports[dev].client = Some(Client {
                        stream: s,
                        dec: Decoder::new(),
                        out: Vec::with_capacity(8192),
                    });
                    self.event(now, dev, Event::Connect);
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(_) => break,
            }
        }
        self.read_client(now, dev);
    }

    /// Reads and handles everything `dev`'s client has sent; drops it at the end of its stream
    /// or on a read error.
    fn read_client(&mut self, now: u64, dev: usize) {
        let mut buf = [0u8; 4096];
        loop {
            let Some(c) = &mut self.ports[dev].client else {
                return;
            };
            match c.stream.read(&mut buf) {
                Ok(0) => {
                    self.handle_pending(now, dev);
                    self.disconnect(now, dev, "closed".into());
                    return;
                }
                Ok(n) => {
                    c.dec.feed(&buf[..n]);
                    if !self.handle_pending(now, dev) {
                        return;
                    }
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => return,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => {
                    self.disconnect(now, dev, format!("error: {e}"));
                    return;
                }
            }
        }
    }

    /// Handles every complete message of `dev`'s client; false when the client was dropped.
    fn handle_pending(&mut self, now: u64, dev: usize) -> bool {
        loop {
            let Some(c) = &mut self.ports[dev].client else {
                return false;
            };
            // Messages are copied out of the decoder (they are small and fixed) so that the
            // handler may borrow the node.
            let msg = match c.dec.next_msg() {
                Ok(Some(m)) => Owned::from(m),
                Ok(None) => return true,
                Err(e) => {
                    self.disconnect(now, dev, format!("error: {e}"));
                    return false;
                }
            };
            self.handle(now, dev, msg);
        }
    }

    fn reply(&mut self, dev: usize, m: &Msg<'_>) {
        if let Some(c) = &mut self.ports[dev].client {
            m.encode(&mut c.out);
        }
    }

    fn handle(&mut self, now: u64, dev: usize, msg: Owned) {
        let silent = self.ports[dev].silent;
        match msg {
            Owned::Hello { baud, log_level } => {
                self.event(
                    now,
                    dev,
                    Event::Open {
                        baud,
                        log_level,
                        answered: !silent,
                    },
                );
                if !silent && let Some(c) = &mut self.ports[dev].client {
                    c.out.extend_from_slice(&self.ports[dev].welcome);
                }
            }
            // A device that does not answer the handshake takes nothing else either.
            _ if silent => {}
            Owned::RequestFirmware => {
                let v = self.leg.motors[dev].firmware;
                self.event(now, dev, Event::FirmwareRequest { answered: Some(v) });
                self.reply(dev, &Msg::Firmware([v; 4]));
            }
            Owned::Start {
                hz,
                log,
                safety,
                heartbeat_ms,
            } => {
                self.leg.motors[dev].start_stream(hz, safety, heartbeat_ms, now);
                self.event(
                    now,
                    dev,
                    Event::StreamStart {
                        hz,
                        safety,
                        heartbeat_ms,
                        log,
                    },
                );
            }
            Owned::Stop => {
                self.leg.motors[dev].stream = None;
                self.event(now, dev, Event::StreamStop);
            }
            Owned::Gains(g) => {
                self.leg.motors[dev].gains = g;
                self.event(now, dev, Event::Gains(g));
            }
            Owned::Motor { controller, value } => {
                let a = self.leg.command(dev, controller, value);
                self.event(
                    now,
                    dev,
                    Event::MotorCommand {
                        controller,
                        value,
                        torque_nm: a.torque_nm,
                        current_ma: a.current_ma,
                        ignored: a.ignored,
                    },
                );
            }
            Owned::Heartbeat => self.leg.motors[dev].heartbeat(now),
            Owned::Close => {
                self.leg.motors[dev].stream = None;
                self.event(now, dev, Event::Close);
            }
            Owned::Unexpected => self.disconnect(
                now,
                dev,
                "error: a device-to-host message from the host".into(),
            ),
        }
    }

    /// Reads what the host sent to MIP IMU `i` (answering its commands) and notes whether a
    /// host has the port open.
    fn poll_imu(&mut self, now: u64, i: usize) {
        let mut buf = [0u8; 1024];
        // Bounded: a host flooding the port cannot hold the step.
        for _ in 0..16 {
            let imu = &mut self.imus[i];
            let present = match imu.pty.read(&mut buf) {
                Ok(PtyRead::Data(n)) => {
                    self.set_imu_host(now, i, true);
                    self.imus[i].dev.receive(&buf[..n]);
                    continue;
                }
                Ok(PtyRead::Empty) => true,
                Ok(PtyRead::HungUp) => false,
                Err(e) => {
                    imu.io_error("reading", &e);
                    false
                }
            };
            self.set_imu_host(now, i, present);
            break;
        }
        let imu = &mut self.imus[i];
        let name = imu.dev.device_name();
        for c in imu.dev.take_commands() {
            self.log.send(Stamped {
                t_ms: now.saturating_sub(self.t0_ns) as f64 * 1e-6,
                mono_ns: now,
                device: Some(name),
                event: Event::MipCommand {
                    set: c.set,
                    descriptor: c.descriptor,
                    code: c.code,
                },
            });
        }
    }

    fn set_imu_host(&mut self, now: u64, i: usize, open: bool) {
        let imu = &mut self.imus[i];
        if imu.dev.host() == open {
            return;
        }
        imu.dev.set_host(open);
        if open {
            imu.host_opens += 1;
        }
        let name = imu.dev.device_name();
        self.log
            .send(self.stamp(now, Some(name), Event::MipHost { open }));
    }

    /// Queues the MIP IMUs' due stream packets from the new frame and writes what each pty
    /// takes (the device drops stream packets the pty is too full for).
    fn stream_imus(&mut self, now: u64) {
        let frame = self.leg.frame();
        for imu in &mut self.imus {
            imu.dev.stream(now, frame);
            while !imu.dev.pending().is_empty() {
                match imu.pty.write(imu.dev.pending()) {
                    Ok(0) => break,
                    Ok(n) => imu.dev.consume(n),
                    Err(e) => {
                        imu.io_error("writing", &e);
                        break;
                    }
                }
            }
        }
    }

    /// Applies a MIP fault to segment `seg`'s IMU; false when there is none.
    fn mip_fault(&mut self, now: u64, seg: usize, f: Fault) -> bool {
        let Some(imu) = self
            .imus
            .iter_mut()
            .find(|m| m.dev.segment() == mip::SEGMENTS[seg])
        else {
            return false;
        };
        imu.dev.apply(f);
        let name = imu.dev.device_name();
        let (fault, value) = f.describe();
        self.log
            .send(self.stamp(now, Some(name), Event::MipFault { fault, value }));
        true
    }

    fn control(&mut self, now: u64, req: control::Request) {
        let reply = match control::parse(&req.line) {
            Ok(Control::LoadcellLive(on)) => match &mut self.amplifier {
                Some(a) => {
                    a.set_live(on);
                    "ok".to_string()
                }
                None => "error: started without --loadcell".to_string(),
            },
            Ok(Control::Mip(seg, f)) => {
                if self.mip_fault(now, seg, f) {
                    "ok".to_string()
                } else {
                    format!(
                        "error: no MIP IMU on the {} in the config",
                        mip::SEGMENTS[seg]
                    )
                }
            }
            Ok(c) => {
                match c {
                    Control::I2t(d, on) => self.leg.motors[d].i2t = on,
                    Control::Temp(d, t) => self.leg.motors[d].temp_c = t,
                    Control::Batt(mv) => self.leg.batt_mv = mv,
                    Control::Stall(d, on) => self.leg.motors[d].stalled = on,
                    Control::Mip(..) | Control::LoadcellLive(_) => {}
                }
                "ok".to_string()
            }
            Err(e) => format!("error: {e}"),
        };
        self.log.send(self.stamp(
            now,
            None,
            Event::Control {
                line: req.line,
                reply: reply.clone(),
            },
        ));
        let _ = req.reply.send(reply);
    }

    /// Queues due samples and writes what each client can take.
    fn stream(&mut self, now: u64) {
        let t_ms = now.saturating_sub(self.t0_ns) / 1_000_000;
        for dev in 0..2 {
            if !self.leg.motors[dev].sample_due(now) {
                continue;
            }
            let Some(c) = &mut self.ports[dev].client else {
                continue;
            };
            if c.out.len() > MAX_BACKLOG {
                self.ports[dev].dropped_samples += 1;
                continue;
            }
            let all = self.leg.sample(dev, t_ms);
            self.sample.clear();
            self.sample
                .extend(self.ports[dev].present.iter().map(|&i| all[i]));
            wire::encode_sample(&self.sample, &mut c.out);
            self.leg.motors[dev].samples_sent += 1;
        }
        for dev in 0..2 {
            let Some(c) = &mut self.ports[dev].client else {
                continue;
            };
            let mut failed = None;
            while !c.out.is_empty() {
                match c.stream.write(&c.out) {
                    Ok(n) => {
                        c.out.drain(..n);
                    }
                    Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                    Err(e) if e.kind() == ErrorKind::Interrupted => {}
                    Err(e) => {
                        failed = Some(e);
                        break;
                    }
                }
            }
            if let Some(e) = failed {
                // A host that sent its last messages (motor off, close) and shut its socket
                // makes this write fail (EPIPE, ECONNRESET) before the next poll would read
                // them: read them first, or they are lost. At the end of what it sent the
                // client is dropped as "closed"; one still there is dropped for the error.
                self.read_client(now, dev);
                self.disconnect(now, dev, format!("error: {e}"));
            }
        }
    }

    fn report(&self, overruns: u64) -> serde_json::Value {
        let devices: Vec<_> = (0..2)
            .map(|i| {
                let m = &self.leg.motors[i];
                let p = &self.ports[i];
                serde_json::json!({
                    "device": DEVICES[i],
                    "port": p.path.display().to_string(),
                    "connections": p.connections,
                    "connected": p.client.is_some(),
                    "commands": m.commands,
                    "heartbeats": m.heartbeats,
                    "heartbeat_shutdowns": m.heartbeat_shutdowns,
                    "shut_down": m.shut_down,
                    "streaming": m.stream.is_some(),
                    "stream_hz": m.stream.map(|s| s.hz),
                    "safety": m.stream.map(|s| s.safety),
                    "samples_sent": m.samples_sent,
                    "dropped_samples": p.dropped_samples,
                    "last_controller": m.last_received.map(|c| c.0),
                    "last_value": m.last_received.map(|c| c.1),
                    "motor_on": m.command.is_some(),
                    "torque_nm": m.torque_nm,
                    "current_ma": m.current_ma,
                    "firmware": format!("{}.{}.{}", m.firmware[0], m.firmware[1], m.firmware[2]),
                })
            })
            .collect();
        let imus: Vec<_> = self
            .imus
            .iter()
            .map(|m| {
                let mut v = m.dev.summary();
                if let serde_json::Value::Object(o) = &mut v {
                    o.insert("device".into(), m.dev.device_name().into());
                    o.insert("port".into(), m.port.display().to_string().into());
                    o.insert("pty".into(), m.pty.slave().display().to_string().into());
                    o.insert("host_opens".into(), m.host_opens.into());
                    o.insert("io_errors".into(), m.io_errors.into());
                }
                v
            })
            .collect();
        let loadcell = self.amplifier.as_ref().map(|a| {
            serde_json::json!({
                "live": a.is_live(),
                "writes": a.writes,
                "write_errors": a.write_errors,
            })
        });
        serde_json::json!({
            "schema": "osl-actpack-sim/1",
            "step_ms": STEP_NS as f64 * 1e-6,
            "step_overruns": overruns,
            "devices": devices,
            "imus": imus,
            "loadcell": loadcell,
        })
    }
}

/// A message copied out of the decoder's buffer.
enum Owned {
    Hello {
        baud: u32,
        log_level: u32,
    },
    RequestFirmware,
    Start {
        hz: u32,
        log: bool,
        safety: bool,
        heartbeat_ms: u16,
    },
    Stop,
    Gains(wire::Gains),
    Motor {
        controller: i32,
        value: i32,
    },
    Heartbeat,
    Close,
    Unexpected,
}

impl From<Msg<'_>> for Owned {
    fn from(m: Msg<'_>) -> Self {
        match m {
            Msg::Hello { baud, log_level } => Owned::Hello { baud, log_level },
            Msg::RequestFirmware => Owned::RequestFirmware,
            Msg::StartStreaming {
                hz,
                log,
                safety,
                heartbeat_ms,
            } => Owned::Start {
                hz,
                log,
                safety,
                heartbeat_ms,
            },
            Msg::StopStreaming => Owned::Stop,
            Msg::SetGains(g) => Owned::Gains(g),
            Msg::MotorCommand { controller, value } => Owned::Motor { controller, value },
            Msg::Heartbeat => Owned::Heartbeat,
            Msg::Close => Owned::Close,
            Msg::Welcome(_) | Msg::Firmware(_) | Msg::Sample(_) => Owned::Unexpected,
        }
    }
}

fn parse_firmware(args: &[String], default: Version) -> anyhow::Result<[Version; 2]> {
    let mut out = [default; 2];
    for a in args {
        let (dev, v) = a
            .split_once('=')
            .with_context(|| format!("--firmware {a:?}: expected DEV=X.Y.Z"))?;
        let i = device_index(dev)
            .with_context(|| format!("--firmware {a:?}: device is knee or ankle"))?;
        out[i] = osl_config::hw::parse_version(v)
            .with_context(|| format!("--firmware {a:?}: version is major.minor.patch"))?;
    }
    Ok(out)
}

fn bind(path: &Path) -> anyhow::Result<UnixListener> {
    // A socket file left by an earlier run would make bind fail with "address in use".
    match std::fs::remove_file(path) {
        Ok(()) => {}
        Err(e) if e.kind() == ErrorKind::NotFound => {}
        Err(e) => return Err(e).with_context(|| format!("removing stale {}", path.display())),
    }
    let l = UnixListener::bind(path).with_context(|| format!("listening on {}", path.display()))?;
    l.set_nonblocking(true)?;
    Ok(l)
}

/// The simulated MIP IMUs of `hw` (every `[hw.imu.<segment>] kind = "mip"`), each on a new pty
/// linked from its port; `silent` names the segments that never answer.
fn make_imus(hw: &osl_config::hw::HwCfg, silent: &[String], now: u64) -> anyhow::Result<Vec<Imu>> {
    let mut imus: Vec<Imu> = Vec::new();
    let r = add_imus(hw, silent, now, &mut imus);
    if r.is_err() {
        // Those made before the failure are not left behind.
        for m in &imus {
            pty::unlink_port(&m.port, m.pty.slave());
        }
    }
    r.map(|()| imus)
}

fn add_imus(
    hw: &osl_config::hw::HwCfg,
    silent: &[String],
    now: u64,
    imus: &mut Vec<Imu>,
) -> anyhow::Result<()> {
    for (seg, c) in hw.imu.all() {
        let Some(c) = c.filter(|c| c.kind == ImuKind::Mip) else {
            continue;
        };
        let ImuDevice::Mip { port, .. } = c.device() else {
            continue;
        };
        let i = mip::segment_index(seg).context("a segment of [hw.imu]")?;
        let mut dev = mip::Device::new(i, c.mounting, now).context("a segment of [hw.imu]")?;
        if silent.iter().any(|s| s == seg) {
            dev.apply(Fault::Silent(true));
        }
        let pty = Pty::open().with_context(|| format!("{seg} IMU: opening a pty for {port}"))?;
        let port = PathBuf::from(port);
        pty::link_port(&port, pty.slave())
            .with_context(|| format!("{seg} IMU on {}", port.display()))?;
        imus.push(Imu {
            dev,
            pty,
            port,
            host_opens: 0,
            io_errors: 0,
        });
    }
    for s in silent {
        if !imus.iter().any(|m| m.dev.segment() == s) {
            anyhow::bail!("--silent-imu {s:?}: the config has no MIP IMU on that segment");
        }
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    osl_svc::init_logging(false);
    osl_rt::signals::install_stop_handlers();
    let cfg = osl_config::RtConfig::load(&cli.config)?;
    let hw = cfg.hw.as_ref().context("the config has no [hw] section")?;
    let (Some(d), Some(k), Some(a)) = (&hw.dephy, &hw.knee.actpack, &hw.ankle.actpack) else {
        anyhow::bail!(
            "{}: not a Dephy leg ([hw.dephy], [hw.<joint>.actpack]): osl-actpack-sim simulates \
             ActPacks",
            cli.config.display()
        );
    };
    let default_fw = osl_config::hw::parse_version(&d.firmware)
        .context("hw.dephy.firmware is not major.minor.patch")?;
    let firmware = parse_firmware(&cli.firmware, default_fw)?;
    for l in &cli.omit_label {
        if label_index(l).is_none() {
            anyhow::bail!("--omit-label {l:?}: not a label ({})", LABELS.join(", "));
        }
    }
    let mut silent = [false; 2];
    for s in &cli.silent {
        let i = device_index(s).with_context(|| format!("--silent {s:?}: knee or ankle"))?;
        silent[i] = true;
    }
    let present: Vec<usize> = (0..LABELS.len())
        .filter(|&i| !cli.omit_label.iter().any(|o| o == LABELS[i]))
        .collect();
    let mut welcome = Vec::new();
    wire::encode_welcome(present.iter().map(|&i| LABELS[i]), &mut welcome);
    let (log, log_thread) = match &cli.log {
        Some(p) => {
            let (l, h) = Log::to_file(p).with_context(|| format!("opening {}", p.display()))?;
            (l, Some(h))
        }
        None => (Log::none(), None),
    };
    let controls = match &cli.control {
        Some(p) => {
            Some(control::serve(p).with_context(|| format!("listening on {}", p.display()))?)
        }
        None => None,
    };
    let seed = cfg.sim.as_ref().map_or(0, |s| s.seed);
    let leg = Leg::new(hw, seed, firmware)?;
    let paths = [PathBuf::from(&k.port), PathBuf::from(&a.port)];
    let mk = |i: usize| -> anyhow::Result<Port> {
        Ok(Port {
            path: paths[i].clone(),
            listener: bind(&paths[i])?,
            client: None,
            silent: silent[i],
            present: present.clone(),
            welcome: welcome.clone(),
            connections: 0,
            dropped_samples: 0,
        })
    };
    let ports = [mk(0)?, mk(1)?];
    let t0 = now_ns();
    let imus = match make_imus(hw, &cli.silent_imu, t0) {
        Ok(m) => m,
        Err(e) => {
            // Refused at start-up (e.g. a file at an IMU's port): leave nothing behind.
            for p in &ports {
                let _ = std::fs::remove_file(&p.path);
            }
            if let Some(p) = &cli.control {
                let _ = std::fs::remove_file(p);
            }
            return Err(e);
        }
    };
    let amplifier = if cli.loadcell {
        match StubAmplifier::open(hw, &cli.config) {
            Ok(a) => Some(a),
            Err(e) => {
                for p in &ports {
                    let _ = std::fs::remove_file(&p.path);
                }
                for m in &imus {
                    pty::unlink_port(&m.port, m.pty.slave());
                }
                if let Some(p) = &cli.control {
                    let _ = std::fs::remove_file(p);
                }
                return Err(e.context("--loadcell"));
            }
        }
    } else {
        None
    };
    let mut node = Node {
        leg,
        ports,
        imus,
        log,
        t0_ns: t0,
        sample: Vec::with_capacity(LABELS.len()),
        amplifier,
    };
    let silent_from_start = node
        .imus
        .iter()
        .filter(|m| cli.silent_imu.iter().any(|s| s == m.dev.segment()));
    for m in silent_from_start {
        let fault = Event::MipFault {
            fault: "silent",
            value: 1,
        };
        node.log
            .send(node.stamp(t0, Some(m.dev.device_name()), fault));
    }
    let imu_ports: Vec<_> = node
        .imus
        .iter()
        .map(|m| {
            (
                m.dev.segment(),
                m.port.display().to_string(),
                m.pty.slave().display().to_string(),
            )
        })
        .collect();
    for (seg, port, pty) in &imu_ports {
        tracing::info!(segment = seg, port = %port, pty = %pty, "simulated 3DM-GX5-25");
    }
    node.log.send(node.stamp(
        t0,
        None,
        Event::Ready {
            ports: [k.port.clone(), a.port.clone()],
            imus: imu_ports,
        },
    ));
    tracing::info!(knee = %k.port, ankle = %a.port, "osl-actpack-sim running");
    let mut clock = PeriodicClock::starting_at(t0 + STEP_NS, STEP_NS);
    while !osl_rt::signals::stop_requested() {
        let tick = clock.wait();
        let now = now_ns();
        for dev in 0..2 {
            node.poll(now, dev);
        }
        for i in 0..node.imus.len() {
            node.poll_imu(now, i);
        }
        if let Some(rx) = &controls {
            while let Ok(req) = rx.try_recv() {
                node.control(now, req);
            }
        }
        // Skipped steps (the process was descheduled) are caught up in one longer step, so
        // the simulated leg keeps real time.
        let dt = (tick.skipped + 1) as f64 * STEP_NS as f64 * 1e-9;
        let fired = node.leg.step(dt, now);
        for (dev, f) in fired.into_iter().enumerate() {
            if let Some((since, before)) = f {
                tracing::warn!(
                    device = DEVICES[dev],
                    ms_since_heartbeat = since,
                    "five heartbeats missed: motor off"
                );
                node.event(
                    now,
                    dev,
                    Event::HeartbeatShutdown {
                        ms_since_heartbeat: since,
                        torque_before_nm: before,
                    },
                );
            }
        }
        node.stream(now);
        node.stream_imus(now);
        if (tick.slot.is_multiple_of(LOADCELL_EVERY) || tick.skipped > 0)
            && let Some(a) = &mut node.amplifier
        {
            a.update(node.leg.frame());
        }
    }
    tracing::info!(
        knee_commands = node.leg.motors[0].commands,
        ankle_commands = node.leg.motors[1].commands,
        overruns = clock.overruns(),
        "osl-actpack-sim stopping"
    );
    // The ports go even when the report cannot be written.
    let written = match &cli.report {
        Some(p) => serde_json::to_string_pretty(&node.report(clock.overruns()))
            .context("encoding the report")
            .and_then(|t| std::fs::write(p, t).with_context(|| format!("writing {}", p.display()))),
        None => Ok(()),
    };
    for p in &node.ports {
        let _ = std::fs::remove_file(&p.path);
    }
    for m in &node.imus {
        pty::unlink_port(&m.port, m.pty.slave());
    }
    if let Some(p) = &cli.control {
        let _ = std::fs::remove_file(p);
    }
    // Dropping the node closes the log channel; the writer drains it and ends.
    drop(node);
    if let Some(h) = log_thread {
        let _ = h.join();
    }
    written
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn firmware_overrides_name_a_device_and_a_version() {
        let d = [10, 5, 0];
        let args = vec!["knee=9.1.0".to_string()];
        assert_eq!(parse_firmware(&args, d).ok(), Some([[9, 1, 0], d]));
        assert!(parse_firmware(&["hip=9.1.0".into()], d).is_err());
        assert!(parse_firmware(&["knee=9.1".into()], d).is_err());
    }

    /// A host sends motor off and close and shuts its socket before the simulator's next
    /// sample: that write fails (EPIPE), and the two messages are still read and handled before
    /// the disconnect (they were lost to this race before).
    #[test]
    fn messages_sent_just_before_a_failed_write_are_still_handled() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../rt-config/osl-paper-leg.toml"
        );
        let cfg = osl_config::RtConfig::load(Path::new(p)).expect("paper-leg config");
        let hw = cfg.hw.expect("[hw]");
        let leg = Leg::new(&hw, 7, [[10, 5, 0]; 2]).expect("a Dephy leg");
        let mk = |name: &str| {
            let path = dir.path().join(name);
            Port {
                listener: bind(&path).expect("listening"),
                path,
                client: None,
                silent: false,
                present: (0..LABELS.len()).collect(),
                welcome: Vec::new(),
                connections: 0,
                dropped_samples: 0,
            }
        };
        let (log, events) = Log::channel();
        let mut node = Node {
            leg,
            ports: [mk("knee.sock"), mk("ankle.sock")],
            imus: Vec::new(),
            log,
            t0_ns: 0,
            sample: Vec::new(),
            amplifier: None,
        };
        let ms = 1_000_000;
        let mut host = UnixStream::connect(dir.path().join("knee.sock")).expect("connect");
        let mut out = Vec::new();
        Msg::StartStreaming {
            hz: 1000,
            log: false,
            safety: false,
            heartbeat_ms: 0,
        }
        .encode(&mut out);
        host.write_all(&out).expect("start");
        node.poll(ms, 0);
        assert!(node.leg.motors[0].stream.is_some(), "streaming");
        out.clear();
        Msg::MotorCommand {
            controller: fx_double::controller::NONE,
            value: 0,
        }
        .encode(&mut out);
        Msg::Close.encode(&mut out);
        host.write_all(&out).expect("motor off and close");
        drop(host);
        // No poll in between: the sample due now is written to the shut socket.
        node.stream(3 * ms);
        assert!(node.ports[0].client.is_none(), "dropped");
        let got: Vec<serde_json::Value> = events.try_iter().map(|e| e.to_json()).collect();
        let names: Vec<&str> = got.iter().filter_map(|e| e["event"].as_str()).collect();
        assert_eq!(
            names,
            [
                "connect",
                "stream_start",
                "motor_command",
                "close",
                "disconnect"
            ],
            "{got:?}"
        );
        assert_eq!(got[2]["controller"], fx_double::controller::NONE);
    }
}
