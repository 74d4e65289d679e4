//! Opening the ActPacks (start-up, may block) and the I/O thread that talks to the library while
//! the leg runs (docs/hardware.md, "The paper's leg").
//!
//! The control cycle never calls the vendor's library: a call into a closed library may block on
//! its serial port or its own locks. A thread of its own (`osl-actpack-io`) makes every call, and
//! exchanges with the cycle through two wait-free single-producer rings (`rtrb`): the cycle's
//! newest motor commands one way, each new sample (with the time the thread saw it) the other.
//! The cycle wakes the thread after posting commands (`Thread::unpark`, a futex wake); otherwise
//! the thread polls the library once per streaming period. Neither side allocates after start.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::ffi::{self, FxLib, controller, status};
use crate::labels::{Fields, Sample};

/// Which ActPack (index into the leg's pair).
pub const KNEE: usize = 0;
/// Which ActPack (index into the leg's pair).
pub const ANKLE: usize = 1;

/// One ActPack to open.
#[derive(Debug, Clone)]
pub struct DeviceSpec {
    /// `knee` or `ankle` (for messages).
    pub name: &'static str,
    /// Its port.
    pub port: String,
}

/// What all ActPacks share at start-up.
#[derive(Debug, Clone)]
pub struct LinkCfg {
    /// Serial baud rate.
    pub baud: u32,
    /// Streaming rate, Hz.
    pub stream_hz: u32,
    /// Heartbeat period of streaming with safety, ms.
    pub heartbeat_ms: u16,
    /// Per ActPack: open, firmware reply and first sample within this.
    pub startup_timeout: Duration,
    /// The firmware version the library and every ActPack must report.
    pub firmware: [u32; 3],
    /// Current-loop gains of current mode `[kp, ki, ff]`.
    pub current_gains: [u32; 3],
    /// Current-loop gains under impedance mode `[kp, ki, ff]`.
    pub impedance_current_gains: [u32; 3],
    /// Real-time settings the I/O thread applies to itself when it starts (priority, pinning):
    /// the cycle hands it every command, so on a real-time deployment it must not wait behind
    /// ordinary threads. Default: normal scheduling.
    pub io_rt: osl_rt::sched::RtRequest,
}

/// Why start-up refused (each message names the device and its port, or the library).
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// The library could not be loaded.
    #[error(transparent)]
    Library(#[from] ffi::FxLoadError),
    /// The library is a build for another firmware.
    #[error(
        "Dephy library {path} is the build for firmware {found}; hw.dephy.firmware is {want} \
         (install the library of the ActPacks' firmware)"
    )]
    LibraryVersion {
        /// The library file.
        path: String,
        /// Its version.
        found: String,
        /// The configured one.
        want: String,
    },
    /// A device-level refusal.
    #[error("{name} ActPack on {port}: {what}")]
    Device {
        /// `knee` or `ankle`.
        name: &'static str,
        /// Its port.
        port: String,
        /// What went wrong.
        what: String,
    },
}

/// The opened, streaming ActPacks, motors off: what start-up hands to [`Link::start`].
pub struct Opened {
    lib: FxLib,
    ids: [u32; 2],
    fields: [Fields; 2],
    first: [Sample; 2],
    names: [&'static str; 2],
}

impl Opened {
    /// The first sample of each ActPack (the motor-zero reference is taken from it).
    pub fn first_samples(&self) -> [Sample; 2] {
        self.first
    }

    /// The library file.
    pub fn library(&self) -> &std::path::Path {
        self.lib.path()
    }
}

/// Motors off, streaming stopped, closed: every opened device, also on a refused start.
fn shut(lib: &FxLib, id: u32) {
    lib.send_motor_command(id, controller::NONE, 0);
    lib.stop_streaming(id);
    lib.close(id);
}

/// Loads the library, checks its version, opens both ActPacks, checks their firmware and labels,
/// starts streaming with safety and waits for a first sample of each. Motors are left off. On any
/// refusal every device opened so far is shut again.
pub fn open(
    library: &std::path::Path,
    cfg: &LinkCfg,
    devs: [DeviceSpec; 2],
) -> Result<Opened, OpenError> {
    let lib = FxLib::load(library)?;
    let want = ffi::version_string(cfg.firmware);
    match lib.libs_version() {
        Ok(v) if v == cfg.firmware => {}
        Ok(v) => {
            return Err(OpenError::LibraryVersion {
                path: library.display().to_string(),
                found: ffi::version_string(v),
                want,
            });
        }
        Err(st) => {
            return Err(OpenError::LibraryVersion {
                path: library.display().to_string(),
                found: format!("unknown (fxGetLibsVersion: {})", status::name(st)),
                want,
            });
        }
    }
    let mut ids = Vec::with_capacity(2);
    let mut fields = Vec::with_capacity(2);
    let mut first = Vec::with_capacity(2);
    for d in &devs {
        match open_one(&lib, cfg, d, &mut ids) {
            Ok((f, s)) => {
                fields.push(f);
                first.push(s);
            }
            Err(e) => {
                for &id in &ids {
                    shut(&lib, id);
                }
                return Err(e);
            }
        }
    }
    Ok(Opened {
        ids: [ids[0], ids[1]],
        fields: [fields[0], fields[1]],
        first: [first[0], first[1]],
        names: [devs[0].name, devs[1].name],
        lib,
    })
}

/// Opens one device; pushes its id to `ids` as soon as it is open (so a later refusal shuts it).
fn open_one(
    lib: &FxLib,
    cfg: &LinkCfg,
    d: &DeviceSpec,
    ids: &mut Vec<u32>,
) -> Result<(Fields, Sample), OpenError> {
    let fail = |what: String| OpenError::Device {
        name: d.name,
        port: d.port.clone(),
        what,
    };
    let deadline = Instant::now() + cfg.startup_timeout;
    let id = lib
        .open(&d.port, cfg.baud, 0)
        .ok_or_else(|| fail(format!("did not answer (fxOpen at {} baud)", cfg.baud)))?;
    ids.push(id);
    if !lib.is_open(id) {
        return Err(fail("fxOpen returned an id that is not open".into()));
    }
    let st = lib.request_firmware(id);
    if st != status::SUCCESS {
        return Err(fail(format!(
            "firmware request refused: {}",
            status::name(st)
        )));
    }
    let fw = loop {
        let f = lib.last_firmware(id);
        if f.mn != 0 {
            break f;
        }
        if Instant::now() >= deadline {
            return Err(fail(format!(
                "did not report its firmware within {} ms",
                cfg.startup_timeout.as_millis()
            )));
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    match ffi::decode_version(fw.mn) {
        Some(v) if v == cfg.firmware => {}
        v => {
            return Err(fail(format!(
                "runs firmware {}; the library and hw.dephy.firmware are {} (one library build \
                 per firmware version)",
                v.map_or_else(|| format!("(undecodable {})", fw.mn), ffi::version_string),
                ffi::version_string(cfg.firmware)
            )));
        }
    }
    let labels = lib
        .data_labels(id)
        .map_err(|st| fail(format!("no data labels: {}", status::name(st))))?;
    let fields = Fields::map(&labels).map_err(|missing| {
        fail(format!(
            "no data label {missing:?} (the device lists {})",
            labels.join(", ")
        ))
    })?;
    let st = lib.start_streaming_with_safety(id, cfg.stream_hz, cfg.heartbeat_ms);
    if st != status::SUCCESS {
        return Err(fail(format!(
            "streaming with safety ({} Hz, heartbeat {} ms) refused: {}",
            cfg.stream_hz,
            cfg.heartbeat_ms,
            status::name(st)
        )));
    }
    lib.send_motor_command(id, controller::NONE, 0);
    let mut buf = vec![0i32; lib.max_elements()];
    loop {
        if let Ok(n) = lib.read_device(id, &mut buf)
            && let Some(s) = fields.decode(&buf[..n])
        {
            return Ok((fields, s));
        }
        if Instant::now() >= deadline {
            return Err(fail(format!(
                "streamed no sample within {} ms",
                cfg.startup_timeout.as_millis()
            )));
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// A motor command as the I/O thread sends it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MotorCmd {
    /// Controller none: no torque.
    #[default]
    Off,
    /// Current mode, mA.
    Current(i32),
    /// Impedance mode: equilibrium in motor counts, firmware stiffness and damping.
    Impedance {
        /// Equilibrium, motor counts.
        counts: i32,
        /// Stiffness, firmware units.
        k: u32,
        /// Damping, firmware units.
        b: u32,
    },
}

/// Counts the I/O thread keeps (read by the backend's report and status).
#[derive(Debug, Default)]
pub struct LinkStats {
    /// Command sets taken from the cycle.
    pub command_sets: AtomicU64,
    /// Library calls (commands, gains) that did not return SUCCESS.
    pub call_failures: AtomicU64,
    /// Reads that did not return SUCCESS or a whole sample.
    pub read_failures: AtomicU64,
    /// New samples passed to the cycle.
    pub samples: AtomicU64,
    /// Samples dropped because the cycle's ring was full.
    pub samples_dropped: AtomicU64,
    /// Gains updates sent.
    pub gains_sent: AtomicU64,
}

/// A snapshot of [`LinkStats`] for reports.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct LinkCounts {
    /// Command sets taken from the cycle.
    pub command_sets: u64,
    /// Library calls (commands, gains) that did not return SUCCESS.
    pub call_failures: u64,
    /// Reads that did not return SUCCESS or a whole sample.
    pub read_failures: u64,
    /// New samples passed to the cycle.
    pub samples: u64,
    /// Samples dropped because the cycle's ring was full.
    pub samples_dropped: u64,
    /// Gains updates sent.
    pub gains_sent: u64,
}

/// A new sample of one ActPack and when the I/O thread saw it.
#[derive(Debug, Clone, Copy)]
struct Seen {
    dev: u8,
    sample: Sample,
    t_ns: u64,
}

/// The running link: the cycle's side.
pub struct Link {
    cmds: rtrb::Producer<[MotorCmd; 2]>,
    samples: rtrb::Consumer<Seen>,
    newest: [Option<(Sample, u64)>; 2],
    stop: Arc<AtomicBool>,
    stats: Arc<LinkStats>,
    thread: Option<JoinHandle<()>>,
    /// Command sets the ring had no room for (the thread is behind).
    pub commands_dropped: u64,
    io_rt: osl_rt::sched::RtOutcome,
}

/// Samples buffered between two cycles at most (500 Hz · 10 ms = 5 per device, with room).
const SAMPLE_RING: usize = 64;

impl Link {
    /// Starts the I/O thread on the opened devices.
    pub fn start(opened: Opened, cfg: &LinkCfg) -> std::io::Result<Link> {
        let (cmds, cmd_rx) = rtrb::RingBuffer::new(4);
        let (sample_tx, samples) = rtrb::RingBuffer::new(SAMPLE_RING);
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(LinkStats::default());
        let io = Io {
            buf: vec![0i32; opened.lib.max_elements()],
            opened,
            cmd_rx,
            sample_tx,
            stop: stop.clone(),
            stats: stats.clone(),
            period: Duration::from_micros(1_000_000 / u64::from(cfg.stream_hz.max(1))),
            gains: [None; 2],
            last_time: [None; 2],
            current_gains: cfg.current_gains,
            impedance_current_gains: cfg.impedance_current_gains,
        };
        let rt = cfg.io_rt.clone();
        let (rt_tx, rt_rx) = std::sync::mpsc::sync_channel(1);
        let thread = std::thread::Builder::new()
            .name("osl-actpack-io".into())
            .spawn(move || {
                let _ = rt_tx.send(osl_rt::sched::apply(&rt));
                io.run()
            })?;
        // The thread's first act; a thread that cannot even report it is refused below.
        let io_rt = rt_rx
            .recv_timeout(Duration::from_secs(2))
            .map_err(|_| std::io::Error::other("the ActPack I/O thread did not start"))?;
        Ok(Link {
            cmds,
            samples,
            newest: [None; 2],
            stop,
            stats,
            thread: Some(thread),
            commands_dropped: 0,
            io_rt,
        })
    }

    /// What the kernel granted the I/O thread of [`LinkCfg::io_rt`].
    pub fn io_rt(&self) -> &osl_rt::sched::RtOutcome {
        &self.io_rt
    }

    /// Posts this cycle's commands and wakes the I/O thread. Never blocks or allocates.
    pub fn command(&mut self, c: [MotorCmd; 2]) {
        if self.cmds.push(c).is_err() {
            self.commands_dropped += 1;
        }
        if let Some(t) = &self.thread {
            t.thread().unpark();
        }
    }

    /// Takes every new sample; returns each device's newest with the time it was seen.
    pub fn poll(&mut self) -> [Option<(Sample, u64)>; 2] {
        while let Ok(s) = self.samples.pop() {
            self.newest[usize::from(s.dev)] = Some((s.sample, s.t_ns));
        }
        self.newest
    }

    /// Whether the I/O thread is still running.
    pub fn alive(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// The I/O thread's counts so far.
    pub fn counts(&self) -> LinkCounts {
        let s = &self.stats;
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
        LinkCounts {
            command_sets: l(&s.command_sets),
            call_failures: l(&s.call_failures),
            read_failures: l(&s.read_failures),
            samples: l(&s.samples),
            samples_dropped: l(&s.samples_dropped),
            gains_sent: l(&s.gains_sent),
        }
    }
}

impl Drop for Link {
    /// Stops the thread, which turns the motors off, stops streaming and closes the devices.
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            t.thread().unpark();
            let _ = t.join();
        }
    }
}

/// The I/O thread's state.
struct Io {
    opened: Opened,
    buf: Vec<i32>,
    cmd_rx: rtrb::Consumer<[MotorCmd; 2]>,
    sample_tx: rtrb::Producer<Seen>,
    stop: Arc<AtomicBool>,
    stats: Arc<LinkStats>,
    period: Duration,
    /// Gains last sent per device.
    gains: [Option<[u32; 6]>; 2],
    /// `state_time` of the last sample passed on, per device.
    last_time: [Option<i32>; 2],
    current_gains: [u32; 3],
    impedance_current_gains: [u32; 3],
}

impl Io {
    fn run(mut self) {
        while !self.stop.load(Ordering::Acquire) {
            std::thread::park_timeout(self.period);
            let mut newest = None;
            while let Ok(c) = self.cmd_rx.pop() {
                newest = Some(c);
            }
            if let Some(c) = newest {
                self.stats.command_sets.fetch_add(1, Ordering::Relaxed);
                for (i, cmd) in c.into_iter().enumerate() {
                    self.send(i, cmd);
                }
            }
            for i in 0..2 {
                self.read(i);
            }
        }
        for &id in &self.opened.ids {
            shut(&self.opened.lib, id);
        }
    }

    fn send(&mut self, i: usize, cmd: MotorCmd) {
        let (lib, id) = (&self.opened.lib, self.opened.ids[i]);
        let gains = match cmd {
            MotorCmd::Off => None,
            MotorCmd::Current(_) => {
                let g = self.current_gains;
                Some([g[0], g[1], 0, 0, 0, g[2]])
            }
            MotorCmd::Impedance { k, b, .. } => {
                let g = self.impedance_current_gains;
                Some([g[0], g[1], 0, k, b, g[2]])
            }
        };
        if let Some(g) = gains
            && self.gains[i] != Some(g)
        {
            self.stats.gains_sent.fetch_add(1, Ordering::Relaxed);
            if lib.set_gains(id, g) == status::SUCCESS {
                self.gains[i] = Some(g);
            } else {
                self.stats.call_failures.fetch_add(1, Ordering::Relaxed);
            }
        }
        let (ctrl, value) = match cmd {
            MotorCmd::Off => (controller::NONE, 0),
            MotorCmd::Current(ma) => (controller::CURRENT, ma),
            MotorCmd::Impedance { counts, .. } => (controller::IMPEDANCE, counts),
        };
        if lib.send_motor_command(id, ctrl, value) != status::SUCCESS {
            self.stats.call_failures.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn read(&mut self, i: usize) {
        let (lib, id) = (&self.opened.lib, self.opened.ids[i]);
        let sample = match lib.read_device(id, &mut self.buf) {
            Ok(n) => self.opened.fields[i].decode(&self.buf[..n]),
            Err(_) => None,
        };
        let Some(s) = sample else {
            self.stats.read_failures.fetch_add(1, Ordering::Relaxed);
            return;
        };
        // The library hands out its newest sample again until a new one arrives: only a new
        // device time is a new sample (staleness is judged on these).
        if self.last_time[i] == Some(s.state_time_ms) {
            return;
        }
        self.last_time[i] = Some(s.state_time_ms);
        let seen = Seen {
            dev: i as u8,
            sample: s,
            t_ns: osl_rt::now_ns(),
        };
        if self.sample_tx.push(seen).is_err() {
            self.stats.samples_dropped.fetch_add(1, Ordering::Relaxed);
        } else {
            self.stats.samples.fetch_add(1, Ordering::Relaxed);
        }
    }
}

impl std::fmt::Debug for Opened {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Opened")
            .field("library", &self.lib.path())
            .field("ids", &self.ids)
            .field("devices", &self.names)
            .finish()
    }
}
