//! Dephy's C library (`libfx_plan_stack.so`), loaded at run time with `libloading`.
//!
//! The functions and their C types are those Dephy's MIT-licensed Python package `flexsea` 12.x
//! declares for firmware >= 10 (docs/hardware.md, "The paper's leg"). Every symbol is resolved
//! when the library is loaded, so a library lacking one is refused before any ActPack is opened.
//! The safe wrappers below trust the library to honour those declarations, which is all a caller
//! of a closed library can do; what we can check (return codes, lengths, label sizes) is checked.

use std::ffi::{CString, c_char, c_int, c_uint};
use std::path::{Path, PathBuf};

/// Status codes of firmware >= 10 (legacy firmware numbers them from 0 = success; not supported).
pub mod status {
    /// Not set.
    pub const UNDEFINED: i32 = 0;
    /// Success.
    pub const SUCCESS: i32 = 1;
    /// Failure.
    pub const FAILURE: i32 = 2;
    /// A parameter was refused.
    pub const INVALID_PARAM: i32 = 3;
    /// No such device (id).
    pub const INVALID_DEVICE: i32 = 4;
    /// The device is not streaming.
    pub const NOT_STREAMING: i32 = 5;

    /// The code's name for messages.
    pub fn name(code: i32) -> &'static str {
        match code {
            UNDEFINED => "UNDEFINED",
            SUCCESS => "SUCCESS",
            FAILURE => "FAILURE",
            INVALID_PARAM => "INVALID_PARAM",
            INVALID_DEVICE => "INVALID_DEVICE",
            NOT_STREAMING => "NOT_STREAMING",
            _ => "unknown status",
        }
    }
}

/// Controllers of `fxSendMotorCommand`.
pub mod controller {
    /// Position, value in motor counts.
    pub const POSITION: i32 = 0;
    /// Voltage, mV.
    pub const VOLTAGE: i32 = 1;
    /// Current, mA.
    pub const CURRENT: i32 = 2;
    /// Impedance: value is the equilibrium in motor counts; stiffness and damping from
    /// `fxSetGains`.
    pub const IMPEDANCE: i32 = 3;
    /// Motor off.
    pub const NONE: i32 = 4;
}

/// What `fxGetLastReceivedFirmwareVersion` returns: one encoded version per microcontroller
/// (manage, execute, regulate, and the joint-encoder board).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Firmware {
    /// Manage.
    pub mn: u32,
    /// Execute.
    pub ex: u32,
    /// Regulate.
    pub re: u32,
    /// Joint-encoder board.
    pub habs: u32,
}

/// Decodes a firmware field, `2^major · 3^minor · 5^patch` (how the vendor's package reads it).
/// `None` for 0 (no answer yet) and for a value with any other prime factor, which no version
/// encodes.
pub fn decode_version(mut v: u32) -> Option<[u32; 3]> {
    if v == 0 {
        return None;
    }
    let mut out = [0u32; 3];
    for (slot, p) in out.iter_mut().zip([2u32, 3, 5]) {
        while v.is_multiple_of(p) {
            *slot += 1;
            v /= p;
        }
    }
    (v == 1).then_some(out)
}

/// The inverse of [`decode_version`]; `None` when it does not fit in 32 bits.
pub fn encode_version(v: [u32; 3]) -> Option<u32> {
    let mut out = 1u32;
    for (n, p) in v.into_iter().zip([2u32, 3, 5]) {
        out = out.checked_mul(p.checked_pow(n)?)?;
    }
    Some(out)
}

/// `major.minor.patch`.
pub fn version_string(v: [u32; 3]) -> String {
    format!("{}.{}.{}", v[0], v[1], v[2])
}

/// Why the library could not be used.
#[derive(Debug, thiserror::Error)]
pub enum FxLoadError {
    /// `dlopen` failed (missing file, wrong architecture, unresolved dependency).
    #[error("Dephy library {path}: cannot load: {reason}")]
    Load {
        /// The library file.
        path: PathBuf,
        /// The loader's message.
        reason: String,
    },
    /// A function the driver needs is not in the library.
    #[error(
        "Dephy library {path}: no function {symbol} (a library for firmware < 10, or not Dephy's)"
    )]
    MissingSymbol {
        /// The library file.
        path: PathBuf,
        /// The function.
        symbol: &'static str,
    },
    /// A size the library reports is not usable.
    #[error("Dephy library {path}: {what}")]
    Bad {
        /// The library file.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
}

type FnOpen = unsafe extern "C" fn(*const c_char, c_uint, c_uint) -> c_int;
type FnId = unsafe extern "C" fn(c_uint) -> c_int;
type FnIdBool = unsafe extern "C" fn(c_uint) -> bool;
type FnClose = unsafe extern "C" fn(c_uint) -> c_uint;
type FnStreamSafe = unsafe extern "C" fn(c_uint, c_uint, bool, u16) -> c_int;
type FnGains =
    unsafe extern "C" fn(c_uint, c_uint, c_uint, c_uint, c_uint, c_uint, c_uint) -> c_int;
type FnCommand = unsafe extern "C" fn(c_uint, c_int, c_int) -> c_int;
type FnRead = unsafe extern "C" fn(c_uint, *mut i32, *mut c_int) -> c_int;
type FnLabels = unsafe extern "C" fn(c_uint, *mut *mut c_char, *mut c_int) -> c_int;
type FnMax = unsafe extern "C" fn() -> c_int;
type FnFirmware = unsafe extern "C" fn(c_uint) -> Firmware;
type FnLibsVersion = unsafe extern "C" fn(*mut u16, *mut u16, *mut u16) -> c_int;

/// The loaded library with every function the driver calls.
pub struct FxLib {
    path: PathBuf,
    open: FnOpen,
    is_open: FnIdBool,
    close: FnClose,
    start_streaming_with_safety: FnStreamSafe,
    stop_streaming: FnId,
    set_gains: FnGains,
    send_motor_command: FnCommand,
    read_device: FnRead,
    get_data_labels: FnLabels,
    request_firmware: FnId,
    last_firmware: FnFirmware,
    libs_version: FnLibsVersion,
    max_elements: usize,
    max_label_len: usize,
    // Last: the function pointers above point into it.
    _lib: libloading::Library,
}

/// Largest label count and label length accepted from the library (sanity bounds: the vendor's
/// devices have well under a hundred fields of a few dozen characters).
const MAX_ELEMENTS: usize = 1024;
const MAX_LABEL_LEN: usize = 256;

impl FxLib {
    /// Loads the library at `path` and resolves every function; refuses a library missing one.
    pub fn load(path: &Path) -> Result<Self, FxLoadError> {
        // SAFETY: loading runs the library's initialisers; the path is the one the deployment
        // configured for the vendor's library (docs/hardware.md).
        let lib = unsafe { libloading::Library::new(path) }.map_err(|e| FxLoadError::Load {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        macro_rules! sym {
            ($name:literal, $t:ty) => {{
                // SAFETY: the type is the function's C signature as the vendor declares it.
                let s: Result<libloading::Symbol<'_, $t>, _> =
                    unsafe { lib.get(concat!($name, "\0").as_bytes()) };
                *s.map_err(|_| FxLoadError::MissingSymbol {
                    path: path.to_path_buf(),
                    symbol: $name,
                })?
            }};
        }
        let get_max_elements = sym!("fxGetMaxDataElements", FnMax);
        let get_max_label_len = sym!("fxGetMaxDataLabelLength", FnMax);
        // SAFETY: both take no arguments and return an int.
        let (n, l) = unsafe { (get_max_elements(), get_max_label_len()) };
        let bad = |what: String| FxLoadError::Bad {
            path: path.to_path_buf(),
            what,
        };
        let max_elements = usize::try_from(n)
            .ok()
            .filter(|v| (1..=MAX_ELEMENTS).contains(v))
            .ok_or_else(|| bad(format!("fxGetMaxDataElements() = {n}")))?;
        let max_label_len = usize::try_from(l)
            .ok()
            .filter(|v| (2..=MAX_LABEL_LEN).contains(v))
            .ok_or_else(|| bad(format!("fxGetMaxDataLabelLength() = {l}")))?;
        Ok(FxLib {
            path: path.to_path_buf(),
            open: sym!("fxOpen", FnOpen),
            is_open: sym!("fxIsOpen", FnIdBool),
            close: sym!("fxClose", FnClose),
            start_streaming_with_safety: sym!("fxStartStreamingWithSafety", FnStreamSafe),
            stop_streaming: sym!("fxStopStreaming", FnId),
            set_gains: sym!("fxSetGains", FnGains),
            send_motor_command: sym!("fxSendMotorCommand", FnCommand),
            read_device: sym!("fxReadDevice", FnRead),
            get_data_labels: sym!("fxGetDataLabelsWrapper", FnLabels),
            request_firmware: sym!("fxRequestFirmwareVersion", FnId),
            last_firmware: sym!("fxGetLastReceivedFirmwareVersion", FnFirmware),
            libs_version: sym!("fxGetLibsVersion", FnLibsVersion),
            max_elements,
            max_label_len,
            _lib: lib,
        })
    }

    /// The library file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Most data fields a read returns (the size of a read buffer).
    pub fn max_elements(&self) -> usize {
        self.max_elements
    }

    /// The library's own version (`fxGetLibsVersion`).
    pub fn libs_version(&self) -> Result<[u32; 3], i32> {
        let (mut a, mut b, mut c) = (0u16, 0u16, 0u16);
        // SAFETY: three valid out-pointers.
        let st = unsafe { (self.libs_version)(&mut a, &mut b, &mut c) };
        if st == status::SUCCESS {
            Ok([a.into(), b.into(), c.into()])
        } else {
            Err(st)
        }
    }

    /// Opens the device on `port`; `None` when the library reports no device.
    pub fn open(&self, port: &str, baud: u32, log_level: u32) -> Option<u32> {
        let port = CString::new(port).ok()?;
        // SAFETY: a NUL-terminated string that outlives the call.
        let id = unsafe { (self.open)(port.as_ptr(), baud, log_level) };
        u32::try_from(id).ok()
    }

    /// Whether `id` is open.
    pub fn is_open(&self, id: u32) -> bool {
        // SAFETY: plain value arguments.
        unsafe { (self.is_open)(id) }
    }

    /// Closes `id`.
    pub fn close(&self, id: u32) -> u32 {
        // SAFETY: plain value arguments.
        unsafe { (self.close)(id) }
    }

    /// Starts streaming at `hz` with the device's heartbeat safety (`heartbeat_ms`).
    pub fn start_streaming_with_safety(&self, id: u32, hz: u32, heartbeat_ms: u16) -> i32 {
        // SAFETY: plain value arguments.
        unsafe { (self.start_streaming_with_safety)(id, hz, false, heartbeat_ms) }
    }

    /// Stops streaming.
    pub fn stop_streaming(&self, id: u32) -> i32 {
        // SAFETY: plain value arguments.
        unsafe { (self.stop_streaming)(id) }
    }

    /// Sets the controller gains `[kp, ki, kd, k, b, ff]` (firmware units).
    pub fn set_gains(&self, id: u32, g: [u32; 6]) -> i32 {
        // SAFETY: plain value arguments.
        unsafe { (self.set_gains)(id, g[0], g[1], g[2], g[3], g[4], g[5]) }
    }

    /// Sends one motor command (`controller::*`).
    pub fn send_motor_command(&self, id: u32, controller: i32, value: i32) -> i32 {
        // SAFETY: plain value arguments.
        unsafe { (self.send_motor_command)(id, controller, value) }
    }

    /// Reads the newest sample into `buf`: the number of fields, or the status. `buf` must hold
    /// [`FxLib::max_elements`] values (the library may write that many).
    pub fn read_device(&self, id: u32, buf: &mut [i32]) -> Result<usize, i32> {
        if buf.len() < self.max_elements {
            return Err(status::INVALID_PARAM);
        }
        let mut n: c_int = 0;
        // SAFETY: `buf` holds max_elements values, the most the library writes.
        let st = unsafe { (self.read_device)(id, buf.as_mut_ptr(), &mut n) };
        if st != status::SUCCESS {
            return Err(st);
        }
        usize::try_from(n)
            .ok()
            .filter(|&n| n <= self.max_elements)
            .ok_or(status::FAILURE)
    }

    /// The device's data labels, in the order of a read (start-up only: allocates).
    pub fn data_labels(&self, id: u32) -> Result<Vec<String>, i32> {
        let mut bufs: Vec<Vec<u8>> = (0..self.max_elements)
            .map(|_| vec![0u8; self.max_label_len])
            .collect();
        let mut ptrs: Vec<*mut c_char> = bufs.iter_mut().map(|b| b.as_mut_ptr().cast()).collect();
        let mut n: c_int = 0;
        // SAFETY: max_elements buffers of max_label_len bytes each, as the vendor's package
        // allocates them.
        let st = unsafe { (self.get_data_labels)(id, ptrs.as_mut_ptr(), &mut n) };
        if st != status::SUCCESS {
            return Err(st);
        }
        let n = usize::try_from(n)
            .ok()
            .filter(|&n| n <= self.max_elements)
            .ok_or(status::FAILURE)?;
        Ok(bufs[..n]
            .iter()
            .map(|b| {
                let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
                String::from_utf8_lossy(&b[..end]).trim().to_string()
            })
            .collect())
    }

    /// Asks the device for its firmware version (answered asynchronously).
    pub fn request_firmware(&self, id: u32) -> i32 {
        // SAFETY: plain value arguments.
        unsafe { (self.request_firmware)(id) }
    }

    /// The last firmware version the device reported (all zero before it answered).
    pub fn last_firmware(&self, id: u32) -> Firmware {
        // SAFETY: plain value arguments; the struct is returned by value as declared.
        unsafe { (self.last_firmware)(id) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_round_trip_and_foreign_factors_are_refused() {
        for v in [[10, 5, 0], [9, 1, 2], [12, 0, 0], [0, 0, 1], [7, 2, 0]] {
            let e = encode_version(v).expect("fits");
            assert_eq!(decode_version(e), Some(v), "{v:?} as {e}");
        }
        assert_eq!(decode_version(0), None, "no answer yet");
        assert_eq!(decode_version(7), None, "7 is no version");
        assert_eq!(decode_version(2 * 7), None);
        assert_eq!(decode_version(1), Some([0, 0, 0]));
        assert_eq!(encode_version([40, 0, 0]), None, "2^40 does not fit");
        // 2^10 · 3^5 = 248832: 10.5.0.
        assert_eq!(encode_version([10, 5, 0]), Some(248_832));
    }
}
