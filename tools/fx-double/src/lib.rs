//! A test double of Dephy's ActPack C library (`libfx_plan_stack.so`), written from the C
//! signatures that the vendor's MIT-licensed Python package `flexsea` 12.x declares with ctypes.
//! Built as `libfx_double.so`, it is loaded in place of the vendor's library (hwio
//! `--backend dephy`, the tests of `osl-actpack-sim`); it contains none of the vendor's code.
//!
//! `fxOpen(port, …)` connects to a Unix stream socket at `port` (a simulated ActPack's "serial
//! port", served by `osl-actpack-sim`), sends [`wire::Msg::Hello`] and waits up to
//! [`OPEN_TIMEOUT`] for the device's labels. From then on every call is forwarded as a
//! [`wire`] message. One library thread per open device reads the socket, keeps the newest
//! streamed sample, the firmware answer and, while streaming with safety, sends a heartbeat
//! every `heartbeat` ms. **Assumption**: the vendor's library heartbeats from its own thread
//! too (the caller only starts streaming with safety); nothing in the package's API asks the
//! caller to send heartbeats.
//!
//! Behaviour the vendor does not document and this double chooses:
//! - device ids are the library's own handles (1, 2, … in the order of `fxOpen`), unique within
//!   the process;
//! - `fxReadDevice` while streaming but before the first sample of that stream: `FAILURE`,
//!   length 0; after the device's socket closed: `FAILURE`;
//! - `fxReadDevice` never blocks on I/O: it copies the newest sample under a mutex that the
//!   library thread holds only to store a sample;
//! - every firmware field (mn, ex, re, habs) carries the version the device reports;
//! - `fxStopStreaming` also ends the heartbeats (the device disarms its watchdog with it).
//!
//! No function panics across the C boundary: each body runs under `catch_unwind` and answers
//! `FAILURE` (or false / -1 / zeros) if anything inside panicked.

pub mod wire;

use std::ffi::{CStr, c_char, c_int, c_uint};
use std::io::Read;
use std::os::fd::AsRawFd;
use std::os::unix::net::UnixStream;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use wire::{Decoder, Gains, MAX_ELEMENTS, MAX_LABEL_LEN, Msg, Version};

/// The firmware this build of the library is for (what `fxGetLibsVersion` reports).
pub const LIBS_VERSION: Version = [10, 5, 0];
/// How long `fxOpen` waits for the device's answer to its hello.
pub const OPEN_TIMEOUT: Duration = Duration::from_millis(1000);
/// Smallest heartbeat period accepted (the vendor's package asserts `50 <= heartbeat`), ms.
pub const MIN_HEARTBEAT_MS: u16 = 50;
/// A write to the device that cannot complete within this fails (a device that stopped
/// reading must not hang the caller's control loop forever).
const WRITE_TIMEOUT: Duration = Duration::from_millis(50);
/// Longest the library thread sleeps in `read` between checks of its stop flag and heartbeat.
const READ_SLICE: Duration = Duration::from_millis(20);

/// Status codes of firmware >= 10.
pub mod status {
    /// Not set.
    pub const UNDEFINED: i32 = 0;
    /// Done.
    pub const SUCCESS: i32 = 1;
    /// Failed (I/O, no sample yet, device gone).
    pub const FAILURE: i32 = 2;
    /// A null pointer or an out-of-range argument.
    pub const INVALID_PARAM: i32 = 3;
    /// No open device has this id.
    pub const INVALID_DEVICE: i32 = 4;
    /// A read while the device is not streaming.
    pub const NOT_STREAMING: i32 = 5;
}

/// Controller codes of `fxSendMotorCommand`.
pub mod controller {
    /// Position, motor encoder counts.
    pub const POSITION: i32 = 0;
    /// Voltage, mV.
    pub const VOLTAGE: i32 = 1;
    /// Current, mA.
    pub const CURRENT: i32 = 2;
    /// Impedance: target in motor counts, stiffness and damping from the last `fxSetGains`.
    pub const IMPEDANCE: i32 = 3;
    /// Motor off.
    pub const NONE: i32 = 4;
}

/// `fxGetLastReceivedFirmwareVersion`'s result: each field 2^major · 3^minor · 5^patch.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FirmwareVersion {
    /// Manage MCU.
    pub mn: u32,
    /// Execute MCU.
    pub ex: u32,
    /// Regulate MCU.
    pub re: u32,
    /// Habsolute MCU.
    pub habs: u32,
}

/// What the caller's thread and the library thread share for one device.
struct Shared {
    /// The device's labels, fixed at open.
    labels: Vec<String>,
    state: Mutex<State>,
    /// The socket, for writes from either thread; the mutex keeps frames whole.
    tx: Mutex<TxSide>,
    stop: AtomicBool,
    connected: AtomicBool,
}

struct TxSide {
    stream: UnixStream,
    buf: Vec<u8>,
}

struct State {
    sample: [i32; MAX_ELEMENTS],
    sample_len: usize,
    have_sample: bool,
    firmware: Option<[Version; 4]>,
    streaming: bool,
    /// Heartbeat period while streaming with safety, and when that stream started (the
    /// device counts the start as the first heartbeat).
    heartbeat: Option<(Duration, Instant)>,
    /// Bumped whenever `heartbeat` changes, so the library thread restarts its schedule.
    heartbeat_gen: u64,
}

struct Device {
    id: u32,
    shared: Arc<Shared>,
    reader: Mutex<Option<JoinHandle<()>>>,
}

struct Registry {
    next_id: u32,
    devices: Vec<Arc<Device>>,
}

static REGISTRY: Mutex<Registry> = Mutex::new(Registry {
    next_id: 1,
    devices: Vec::new(),
});

/// Locks, ignoring poisoning: every critical section leaves the data consistent.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

fn find(id: c_uint) -> Option<Arc<Device>> {
    lock(&REGISTRY).devices.iter().find(|d| d.id == id).cloned()
}

/// Runs `f`, answering `fallback` if it panicked.
fn guard<T>(fallback: T, f: impl FnOnce() -> T) -> T {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or(fallback)
}

/// Writes all of `bytes` without raising SIGPIPE in a host that did not ignore it.
fn send_all(stream: &UnixStream, mut bytes: &[u8]) -> std::io::Result<()> {
    let deadline = Instant::now() + WRITE_TIMEOUT;
    while !bytes.is_empty() {
        // SAFETY: the fd is open for the stream's lifetime and `bytes` is a valid buffer.
        let n = unsafe {
            libc::send(
                stream.as_raw_fd(),
                bytes.as_ptr().cast(),
                bytes.len(),
                libc::MSG_NOSIGNAL,
            )
        };
        if n < 0 {
            let e = std::io::Error::last_os_error();
            match e.kind() {
                std::io::ErrorKind::Interrupted => continue,
                std::io::ErrorKind::WouldBlock if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_micros(200));
                    continue;
                }
                _ => return Err(e),
            }
        }
        bytes = &bytes[n as usize..];
    }
    Ok(())
}

impl Shared {
    fn send(&self, m: &Msg<'_>) -> bool {
        if !self.connected.load(Ordering::Acquire) {
            return false;
        }
        let mut tx = lock(&self.tx);
        let TxSide { stream, buf } = &mut *tx;
        buf.clear();
        m.encode(buf);
        let ok = send_all(stream, buf).is_ok();
        if !ok {
            self.connected.store(false, Ordering::Release);
        }
        ok
    }

    fn status_of_send(&self, m: &Msg<'_>) -> c_int {
        if self.send(m) {
            status::SUCCESS
        } else {
            status::FAILURE
        }
    }
}

/// Reads the hello's answer from a blocking socket with a deadline.
fn handshake(stream: &mut UnixStream, baud: u32, log_level: u32) -> Option<Vec<String>> {
    let mut out = Vec::new();
    Msg::Hello { baud, log_level }.encode(&mut out);
    send_all(stream, &out).ok()?;
    let deadline = Instant::now() + OPEN_TIMEOUT;
    let mut dec = Decoder::new();
    let mut buf = [0u8; 4096];
    loop {
        // Anything before the welcome (samples of a stream an earlier host started) is skipped.
        loop {
            match dec.next_msg() {
                Ok(Some(Msg::Welcome(l))) => return Some(l.iter().map(str::to_owned).collect()),
                Ok(Some(_)) => continue,
                Ok(None) => break,
                Err(_) => return None,
            }
        }
        let left = deadline.checked_duration_since(Instant::now())?;
        if left.is_zero() {
            return None;
        }
        stream.set_read_timeout(Some(left)).ok()?;
        match stream.read(&mut buf) {
            Ok(0) => return None,
            Ok(n) => dec.feed(&buf[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(_) => return None,
        }
    }
}

/// The library thread of one device: receive, keep the newest sample, heartbeat.
fn reader_loop(shared: Arc<Shared>, mut stream: UnixStream) {
    let mut dec = Decoder::new();
    let mut buf = [0u8; 4096];
    let mut hb_gen = u64::MAX;
    let mut hb: Option<(Duration, Instant)> = None;
    while !shared.stop.load(Ordering::Acquire) {
        {
            let st = lock(&shared.state);
            if st.heartbeat_gen != hb_gen {
                hb_gen = st.heartbeat_gen;
                hb = st.heartbeat.map(|(p, since)| (p, since + p));
            }
        }
        if let Some((period, due)) = &mut hb {
            let now = Instant::now();
            if now >= *due {
                shared.send(&Msg::Heartbeat);
                *due += *period;
                if *due <= now {
                    // Late by a whole period (the host was descheduled): resume from now
                    // instead of sending a burst.
                    *due = now + *period;
                }
            }
        }
        let wait = match &hb {
            Some((_, due)) => due
                .saturating_duration_since(Instant::now())
                .clamp(Duration::from_millis(1), READ_SLICE),
            None => READ_SLICE,
        };
        if stream.set_read_timeout(Some(wait)).is_err() {
            break;
        }
        match stream.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => dec.feed(&buf[..n]),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                ) => {}
            Err(_) => break,
        }
        loop {
            match dec.next_msg() {
                Ok(Some(Msg::Sample(v))) => {
                    let mut st = lock(&shared.state);
                    if st.streaming {
                        let n = v.len().min(MAX_ELEMENTS);
                        for (dst, src) in st.sample.iter_mut().zip(v.iter()) {
                            *dst = src;
                        }
                        st.sample_len = n;
                        st.have_sample = true;
                    }
                }
                Ok(Some(Msg::Firmware(f))) => lock(&shared.state).firmware = Some(f),
                Ok(Some(_)) => {}
                Ok(None) => break,
                Err(_) => {
                    shared.connected.store(false, Ordering::Release);
                    return;
                }
            }
        }
    }
    shared.connected.store(false, Ordering::Release);
}

fn open(port: &str, baud: u32, log_level: u32) -> Option<u32> {
    let mut stream = UnixStream::connect(port).ok()?;
    let labels = handshake(&mut stream, baud, log_level)?;
    stream.set_write_timeout(Some(WRITE_TIMEOUT)).ok()?;
    let rx = stream.try_clone().ok()?;
    let shared = Arc::new(Shared {
        labels,
        state: Mutex::new(State {
            sample: [0; MAX_ELEMENTS],
            sample_len: 0,
            have_sample: false,
            firmware: None,
            streaming: false,
            heartbeat: None,
            heartbeat_gen: 0,
        }),
        tx: Mutex::new(TxSide {
            stream,
            buf: Vec::with_capacity(256),
        }),
        stop: AtomicBool::new(false),
        connected: AtomicBool::new(true),
    });
    let s2 = Arc::clone(&shared);
    let reader = std::thread::Builder::new()
        .name("fx-double-rx".into())
        .spawn(move || reader_loop(s2, rx))
        .ok()?;
    let mut reg = lock(&REGISTRY);
    let id = reg.next_id;
    reg.next_id = reg.next_id.wrapping_add(1).max(1);
    reg.devices.push(Arc::new(Device {
        id,
        shared,
        reader: Mutex::new(Some(reader)),
    }));
    Some(id)
}

/// Opens the ActPack at `port`: connects to the Unix socket of that path and handshakes.
/// Returns the device id, or -1 when nothing answers within [`OPEN_TIMEOUT`] (no socket, a
/// refused connection, no answer to the hello).
///
/// # Safety
///
/// `port` must be null or a NUL-terminated string.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn fxOpen(port: *const c_char, baud: c_uint, log_level: c_uint) -> c_int {
    if port.is_null() {
        return -1;
    }
    // SAFETY: non-null and NUL-terminated by the caller's contract.
    let port = unsafe { CStr::from_ptr(port) };
    guard(-1, || {
        let Ok(port) = port.to_str() else { return -1 };
        open(port, baud, log_level)
            .and_then(|id| c_int::try_from(id).ok())
            .unwrap_or(-1)
    })
}

/// True while `id` is open and its device's socket has not closed.
#[unsafe(no_mangle)]
pub extern "C" fn fxIsOpen(id: c_uint) -> bool {
    guard(false, || {
        find(id).is_some_and(|d| d.shared.connected.load(Ordering::Acquire))
    })
}

/// Closes `id`: tells the device, stops the library thread, forgets the id.
#[unsafe(no_mangle)]
pub extern "C" fn fxClose(id: c_uint) -> c_uint {
    guard(status::FAILURE as c_uint, || {
        let dev = {
            let mut reg = lock(&REGISTRY);
            let Some(i) = reg.devices.iter().position(|d| d.id == id) else {
                return status::INVALID_DEVICE as c_uint;
            };
            reg.devices.swap_remove(i)
        };
        dev.shared.send(&Msg::Close);
        dev.shared.stop.store(true, Ordering::Release);
        let _ = lock(&dev.shared.tx)
            .stream
            .shutdown(std::net::Shutdown::Both);
        if let Some(h) = lock(&dev.reader).take() {
            let _ = h.join();
        }
        status::SUCCESS as c_uint
    })
}

fn start_streaming(id: c_uint, hz: c_uint, log: bool, heartbeat_ms: Option<u16>) -> c_int {
    let Some(dev) = find(id) else {
        return status::INVALID_DEVICE;
    };
    if hz == 0 || heartbeat_ms.is_some_and(|h| h < MIN_HEARTBEAT_MS) {
        return status::INVALID_PARAM;
    }
    let sh = &dev.shared;
    let started = Instant::now();
    {
        let mut st = lock(&sh.state);
        // A new stream: nothing of an earlier one may be read as fresh.
        st.have_sample = false;
        st.sample_len = 0;
        st.streaming = true;
    }
    let r = sh.status_of_send(&Msg::StartStreaming {
        hz,
        log,
        safety: heartbeat_ms.is_some(),
        heartbeat_ms: heartbeat_ms.unwrap_or(0),
    });
    let mut st = lock(&sh.state);
    if r == status::SUCCESS {
        st.heartbeat = heartbeat_ms.map(|h| (Duration::from_millis(u64::from(h)), started));
    } else {
        st.streaming = false;
        st.heartbeat = None;
    }
    st.heartbeat_gen += 1;
    r
}

/// Starts streaming at `frequency` Hz without safety (the device records `safety: false` and
/// keeps executing its last command whatever happens to the host).
#[unsafe(no_mangle)]
pub extern "C" fn fxStartStreaming(id: c_uint, frequency: c_uint, log_to_file: bool) -> c_int {
    guard(status::FAILURE, || {
        start_streaming(id, frequency, log_to_file, None)
    })
}

/// Starts streaming at `frequency` Hz with safety: the library thread sends a heartbeat every
/// `heartbeat` ms; the device turns its motor off after five missed ones. `heartbeat` < 50:
/// `INVALID_PARAM`.
#[unsafe(no_mangle)]
pub extern "C" fn fxStartStreamingWithSafety(
    id: c_uint,
    frequency: c_uint,
    log_to_file: bool,
    heartbeat: u16,
) -> c_int {
    guard(status::FAILURE, || {
        start_streaming(id, frequency, log_to_file, Some(heartbeat))
    })
}

/// True between a successful start of streaming and its stop.
#[unsafe(no_mangle)]
pub extern "C" fn fxIsStreaming(id: c_uint) -> bool {
    guard(false, || {
        find(id).is_some_and(|d| lock(&d.shared.state).streaming)
    })
}

/// Stops streaming (and the heartbeats).
#[unsafe(no_mangle)]
pub extern "C" fn fxStopStreaming(id: c_uint) -> c_int {
    guard(status::FAILURE, || {
        let Some(dev) = find(id) else {
            return status::INVALID_DEVICE;
        };
        {
            let mut st = lock(&dev.shared.state);
            st.streaming = false;
            st.have_sample = false;
            st.heartbeat = None;
            st.heartbeat_gen += 1;
        }
        dev.shared.status_of_send(&Msg::StopStreaming)
    })
}

/// Sets the controller gains (firmware units); impedance mode takes `k` and `b` from the last
/// call.
#[unsafe(no_mangle)]
pub extern "C" fn fxSetGains(
    id: c_uint,
    kp: c_uint,
    ki: c_uint,
    kd: c_uint,
    k: c_uint,
    b: c_uint,
    ff: c_uint,
) -> c_int {
    guard(status::FAILURE, || {
        let Some(dev) = find(id) else {
            return status::INVALID_DEVICE;
        };
        dev.shared.status_of_send(&Msg::SetGains(Gains {
            kp,
            ki,
            kd,
            k,
            b,
            ff,
        }))
    })
}

/// Sends a setpoint for `controller` (0 position, 1 voltage, 2 current, 3 impedance, 4 none);
/// another controller code: `INVALID_PARAM`.
#[unsafe(no_mangle)]
pub extern "C" fn fxSendMotorCommand(id: c_uint, controller: c_int, value: c_int) -> c_int {
    guard(status::FAILURE, || {
        let Some(dev) = find(id) else {
            return status::INVALID_DEVICE;
        };
        if !(controller::POSITION..=controller::NONE).contains(&controller) {
            return status::INVALID_PARAM;
        }
        dev.shared
            .status_of_send(&Msg::MotorCommand { controller, value })
    })
}

/// Copies the newest streamed sample into `data` (one i32 per label, in label order; room for
/// [`fxGetMaxDataElements`] values) and sets `*length`. Never waits for the device.
///
/// # Safety
///
/// `data` must be null or valid for `fxGetMaxDataElements()` i32 writes, `length` null or
/// valid for one write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn fxReadDevice(id: c_uint, data: *mut i32, length: *mut c_int) -> c_int {
    guard(status::FAILURE, || {
        let Some(dev) = find(id) else {
            return status::INVALID_DEVICE;
        };
        if data.is_null() || length.is_null() {
            return status::INVALID_PARAM;
        }
        let st = lock(&dev.shared.state);
        if !st.streaming {
            return status::NOT_STREAMING;
        }
        if !dev.shared.connected.load(Ordering::Acquire) || !st.have_sample {
            // SAFETY: `length` is non-null and valid by the caller's contract.
            unsafe { *length = 0 };
            return status::FAILURE;
        }
        let n = st.sample_len;
        // SAFETY: `data` has room for MAX_ELEMENTS values and n <= MAX_ELEMENTS; `length` is
        // valid for one write.
        unsafe {
            std::ptr::copy_nonoverlapping(st.sample.as_ptr(), data, n);
            *length = n as c_int;
        }
        status::SUCCESS
    })
}

/// Writes the device's labels, NUL-terminated, into `labels[0..count]` (the caller allocates
/// [`fxGetMaxDataElements`] buffers of [`fxGetMaxDataLabelLength`] bytes) and sets `*count`.
///
/// # Safety
///
/// `labels` must be null or point to `fxGetMaxDataElements()` pointers, each null or valid for
/// `fxGetMaxDataLabelLength()` bytes; `count` null or valid for one write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn fxGetDataLabelsWrapper(
    id: c_uint,
    labels: *mut *mut c_char,
    count: *mut c_int,
) -> c_int {
    guard(status::FAILURE, || {
        let Some(dev) = find(id) else {
            return status::INVALID_DEVICE;
        };
        if labels.is_null() || count.is_null() {
            return status::INVALID_PARAM;
        }
        let names = &dev.shared.labels;
        // SAFETY: `labels` holds MAX_ELEMENTS pointers by the caller's contract, and the
        // device never has more labels (the wire protocol refuses them).
        let slots = unsafe { std::slice::from_raw_parts(labels, names.len()) };
        if slots.iter().any(|p| p.is_null()) {
            return status::INVALID_PARAM;
        }
        for (name, &dst) in names.iter().zip(slots) {
            let n = name.len().min(MAX_LABEL_LEN - 1);
            // SAFETY: each buffer has MAX_LABEL_LEN bytes; n + 1 <= MAX_LABEL_LEN.
            unsafe {
                std::ptr::copy_nonoverlapping(name.as_ptr().cast::<c_char>(), dst, n);
                *dst.add(n) = 0;
            }
        }
        // SAFETY: `count` is non-null and valid by the caller's contract.
        unsafe { *count = names.len() as c_int };
        status::SUCCESS
    })
}

/// The most labels (values per sample) a device can have.
#[unsafe(no_mangle)]
pub extern "C" fn fxGetMaxDataElements() -> c_int {
    MAX_ELEMENTS as c_int
}

/// The size of each label buffer the caller allocates, NUL included.
#[unsafe(no_mangle)]
pub extern "C" fn fxGetMaxDataLabelLength() -> c_int {
    MAX_LABEL_LEN as c_int
}

/// Asks the device for its firmware versions; the answer arrives on the library thread and is
/// read with [`fxGetLastReceivedFirmwareVersion`].
#[unsafe(no_mangle)]
pub extern "C" fn fxRequestFirmwareVersion(id: c_uint) -> c_int {
    guard(status::FAILURE, || {
        let Some(dev) = find(id) else {
            return status::INVALID_DEVICE;
        };
        dev.shared.status_of_send(&Msg::RequestFirmware)
    })
}

/// The device's last firmware answer, each field encoded as 2^major · 3^minor · 5^patch; all
/// zero until the device has answered (or for an unknown id).
#[unsafe(no_mangle)]
pub extern "C" fn fxGetLastReceivedFirmwareVersion(id: c_uint) -> FirmwareVersion {
    guard(FirmwareVersion::default(), || {
        let Some(fw) = find(id).and_then(|d| lock(&d.shared.state).firmware) else {
            return FirmwareVersion::default();
        };
        let e = |i: usize| wire::encode_version(fw[i]);
        FirmwareVersion {
            mn: e(0),
            ex: e(1),
            re: e(2),
            habs: e(3),
        }
    })
}

/// The library's own version: the firmware it is built for, [`LIBS_VERSION`].
///
/// # Safety
///
/// Each pointer must be null or valid for one write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn fxGetLibsVersion(
    major: *mut u16,
    minor: *mut u16,
    patch: *mut u16,
) -> c_int {
    if major.is_null() || minor.is_null() || patch.is_null() {
        return status::INVALID_PARAM;
    }
    // SAFETY: non-null and valid by the caller's contract.
    unsafe {
        *major = LIBS_VERSION[0] as u16;
        *minor = LIBS_VERSION[1] as u16;
        *patch = LIBS_VERSION[2] as u16;
    }
    status::SUCCESS
}
