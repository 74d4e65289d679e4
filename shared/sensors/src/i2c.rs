//! I²C register access as the sensors use it: SMBus "I2C block read" (`read_i2c_block_data`, what
//! the opensourceleg drivers issue through smbus2) and "write byte data".
//!
//! [`LinuxI2c`] issues the `I2C_SMBUS` ioctl on `/dev/i2c-N` directly with a stack buffer: the
//! i2cdev crate's block read returns a `Vec` per call, which the 10 ms cycle must not allocate.
//! The SMBus form (not `I2C_RDWR`) is also what the kernel's `i2c-stub` emulates, so the same code
//! path runs against it in the VM tests. [`MemI2c`] is a register file for unit tests.

use std::ffi::CString;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// Register access to one device (one 7-bit address). Errors are `errno` values.
pub trait I2cDevice {
    /// Reads `buf.len()` (≤ 32) consecutive registers starting at `reg`.
    fn read_block(&mut self, reg: u8, buf: &mut [u8]) -> Result<(), i32>;
    /// Writes one register.
    fn write_byte(&mut self, reg: u8, value: u8) -> Result<(), i32>;
}

// linux/i2c-dev.h and linux/i2c.h.
const I2C_SLAVE: libc::c_ulong = 0x0703;
const I2C_FUNCS: libc::c_ulong = 0x0705;
const I2C_SMBUS: libc::c_ulong = 0x0720;
const I2C_SMBUS_READ: u8 = 1;
const I2C_SMBUS_WRITE: u8 = 0;
const I2C_SMBUS_BYTE_DATA: u32 = 2;
const I2C_SMBUS_I2C_BLOCK_DATA: u32 = 8;
const I2C_SMBUS_BLOCK_MAX: usize = 32;
const I2C_FUNC_SMBUS_READ_I2C_BLOCK: libc::c_ulong = 0x0400_0000;

#[repr(C)]
struct SmbusIoctlData {
    read_write: u8,
    command: u8,
    size: u32,
    data: *mut [u8; I2C_SMBUS_BLOCK_MAX + 2],
}

/// Why a Linux I²C device could not be opened.
#[derive(Debug, thiserror::Error)]
#[error("I2C {path} address {addr:#04x}: {what}: {source}")]
pub struct I2cOpenError {
    /// The adapter's device file.
    pub path: PathBuf,
    /// The 7-bit address.
    pub addr: u8,
    /// The step that failed.
    pub what: &'static str,
    /// The OS error.
    pub source: std::io::Error,
}

/// One device on a Linux I²C adapter (`/dev/i2c-N`), through SMBus transfers.
pub struct LinuxI2c {
    fd: OwnedFd,
    addr: u8,
}

fn last_errno() -> i32 {
    std::io::Error::last_os_error()
        .raw_os_error()
        .unwrap_or(libc::EIO)
}

impl LinuxI2c {
    /// Opens the adapter `path` for the device at `addr`; checks the adapter can do I²C block
    /// reads.
    pub fn open(path: &Path, addr: u8) -> Result<Self, I2cOpenError> {
        let fail = |what: &'static str, source: std::io::Error| I2cOpenError {
            path: path.to_path_buf(),
            addr,
            what,
            source,
        };
        let c = CString::new(path.as_os_str().as_encoded_bytes())
            .map_err(|_| fail("open", std::io::Error::from_raw_os_error(libc::EINVAL)))?;
        // SAFETY: a valid NUL-terminated path; the returned fd is owned below.
        let raw = unsafe { libc::open(c.as_ptr(), libc::O_RDWR | libc::O_CLOEXEC) };
        if raw < 0 {
            return Err(fail("open", std::io::Error::last_os_error()));
        }
        // SAFETY: `raw` is a fresh descriptor nobody else owns.
        let fd = unsafe { OwnedFd::from_raw_fd(raw) };
        let mut funcs: libc::c_ulong = 0;
        // SAFETY: I2C_FUNCS writes one c_ulong into `funcs`.
        if unsafe { libc::ioctl(fd.as_raw_fd(), I2C_FUNCS, &mut funcs) } < 0 {
            return Err(fail(
                "query adapter functions",
                std::io::Error::last_os_error(),
            ));
        }
        if funcs & I2C_FUNC_SMBUS_READ_I2C_BLOCK == 0 {
            return Err(fail(
                "adapter cannot do SMBus I2C block reads",
                std::io::Error::from_raw_os_error(libc::EOPNOTSUPP),
            ));
        }
        // SAFETY: I2C_SLAVE takes the address as an integer argument.
        if unsafe { libc::ioctl(fd.as_raw_fd(), I2C_SLAVE, libc::c_ulong::from(addr)) } < 0 {
            return Err(fail("select address", std::io::Error::last_os_error()));
        }
        Ok(LinuxI2c { fd, addr })
    }

    /// The device's address.
    pub fn addr(&self) -> u8 {
        self.addr
    }

    /// Writes `bytes` (≤ 32) to consecutive registers from `reg` in one SMBus "I2C block write":
    /// one transfer, so a reader of the same registers (which the adapter serialises) sees all of
    /// them old or all new. Simulated devices on the i2c-stub use it; no sensor driver writes
    /// blocks.
    pub fn write_block(&mut self, reg: u8, bytes: &[u8]) -> Result<(), i32> {
        if bytes.is_empty() || bytes.len() > I2C_SMBUS_BLOCK_MAX {
            return Err(libc::EINVAL);
        }
        let mut data = [0u8; 34];
        data[0] = bytes.len() as u8;
        data[1..=bytes.len()].copy_from_slice(bytes);
        self.smbus(I2C_SMBUS_WRITE, reg, I2C_SMBUS_I2C_BLOCK_DATA, &mut data)
    }

    fn smbus(&mut self, rw: u8, reg: u8, size: u32, data: &mut [u8; 34]) -> Result<(), i32> {
        let mut args = SmbusIoctlData {
            read_write: rw,
            command: reg,
            size,
            data,
        };
        // SAFETY: `args` points at a 34-byte union-sized buffer we own for the call's duration.
        let r = unsafe { libc::ioctl(self.fd.as_raw_fd(), I2C_SMBUS, &mut args) };
        if r < 0 { Err(last_errno()) } else { Ok(()) }
    }
}

impl I2cDevice for LinuxI2c {
    fn read_block(&mut self, reg: u8, buf: &mut [u8]) -> Result<(), i32> {
        if buf.is_empty() || buf.len() > I2C_SMBUS_BLOCK_MAX {
            return Err(libc::EINVAL);
        }
        let mut data = [0u8; 34];
        data[0] = buf.len() as u8;
        self.smbus(I2C_SMBUS_READ, reg, I2C_SMBUS_I2C_BLOCK_DATA, &mut data)?;
        // The kernel reports the count it read in data[0].
        if usize::from(data[0]) < buf.len() {
            return Err(libc::EIO);
        }
        buf.copy_from_slice(&data[1..=buf.len()]);
        Ok(())
    }

    fn write_byte(&mut self, reg: u8, value: u8) -> Result<(), i32> {
        let mut data = [0u8; 34];
        data[0] = value;
        self.smbus(I2C_SMBUS_WRITE, reg, I2C_SMBUS_BYTE_DATA, &mut data)
    }
}

/// The `/dev/i2c-N` of a `bus` setting: a path (`/dev/...`) as it is, or `name:<adapter>` looked
/// up by the adapter's sysfs name (`None` when no adapter has it).
pub fn resolve_bus(bus: &str) -> Option<PathBuf> {
    match bus.strip_prefix("name:") {
        Some(n) => adapter_by_name(n),
        None => Some(PathBuf::from(bus)),
    }
}

/// The `/dev/i2c-N` of the adapter whose sysfs name is `name` (e.g. `"SMBus stub driver"`).
pub fn adapter_by_name(name: &str) -> Option<PathBuf> {
    let dir = std::fs::read_dir("/sys/class/i2c-adapter").ok()?;
    for e in dir.flatten() {
        let n = std::fs::read_to_string(e.path().join("name")).unwrap_or_default();
        if n.trim() == name {
            return Some(Path::new("/dev").join(e.file_name()));
        }
    }
    None
}

/// A device as a 256-byte register file with auto-increment, shared with the test that drives it;
/// can be told to fail transfers.
#[derive(Clone)]
pub struct MemI2c {
    inner: Arc<Mutex<MemRegs>>,
}

struct MemRegs {
    regs: [u8; 256],
    fail_next: u32,
}

impl Default for MemI2c {
    fn default() -> Self {
        MemI2c {
            inner: Arc::new(Mutex::new(MemRegs {
                regs: [0; 256],
                fail_next: 0,
            })),
        }
    }
}

impl MemI2c {
    /// An all-zero register file.
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, MemRegs> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Sets registers starting at `reg`.
    pub fn set(&self, reg: u8, bytes: &[u8]) {
        let mut g = self.lock();
        for (i, b) in bytes.iter().enumerate() {
            g.regs[(usize::from(reg) + i) & 0xFF] = *b;
        }
    }

    /// One register.
    pub fn get(&self, reg: u8) -> u8 {
        self.lock().regs[usize::from(reg)]
    }

    /// The next `n` transfers fail with `EIO` (a device that stopped answering: `EREMOTEIO`/`EIO`).
    pub fn fail_next(&self, n: u32) {
        self.lock().fail_next = n;
    }
}

impl I2cDevice for MemI2c {
    fn read_block(&mut self, reg: u8, buf: &mut [u8]) -> Result<(), i32> {
        let mut g = self.lock();
        if g.fail_next > 0 {
            g.fail_next -= 1;
            return Err(libc::EIO);
        }
        for (i, b) in buf.iter_mut().enumerate() {
            *b = g.regs[(usize::from(reg) + i) & 0xFF];
        }
        Ok(())
    }

    fn write_byte(&mut self, reg: u8, value: u8) -> Result<(), i32> {
        let mut g = self.lock();
        if g.fail_next > 0 {
            g.fail_next -= 1;
            return Err(libc::EIO);
        }
        g.regs[usize::from(reg)] = value;
        Ok(())
    }
}
