//! A Linux serial port (tty) in raw mode, set up by hand through termios with `libc`.
//!
//! Why by hand and not a crate: the port needs exactly four things (raw 8N1 at a fixed baud,
//! non-blocking reads into a caller's buffer, bounded-time writes and a bounded wait for input),
//! all of which are a few `libc` calls; the I²C driver next door already works this way, and a
//! stack buffer in [`SerialPort::read_available`] keeps the 10 ms path free of allocation.
//!
//! The descriptor is opened `O_NONBLOCK` and stays so: reads return what the kernel has buffered
//! and never wait. `VMIN = VTIME = 0` makes the same true if someone clears `O_NONBLOCK`.
//! `TIOCEXCL` keeps a second (non-root) process from opening the port and stealing bytes.

use std::ffi::CString;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Why a serial port could not be opened or configured.
#[derive(Debug, thiserror::Error)]
#[error("serial port {path}: {what}: {source}")]
pub struct SerialOpenError {
    /// The tty's device file.
    pub path: PathBuf,
    /// The step that failed.
    pub what: &'static str,
    /// The OS error.
    pub source: std::io::Error,
}

/// The termios speed constant for `baud`, for the rates MIP devices support (9600 … 921600).
pub fn baud_constant(baud: u32) -> Option<libc::speed_t> {
    Some(match baud {
        9600 => libc::B9600,
        19200 => libc::B19200,
        38400 => libc::B38400,
        57600 => libc::B57600,
        115_200 => libc::B115200,
        230_400 => libc::B230400,
        460_800 => libc::B460800,
        921_600 => libc::B921600,
        _ => return None,
    })
}

fn last_errno() -> i32 {
    std::io::Error::last_os_error()
        .raw_os_error()
        .unwrap_or(libc::EIO)
}

/// An open tty in raw 8N1 mode, no flow control, non-blocking.
pub struct SerialPort {
    fd: OwnedFd,
}

impl SerialPort {
    /// Opens `path` and puts it in raw mode at `baud`; discards whatever was buffered before.
    pub fn open(path: &Path, baud: u32) -> Result<Self, SerialOpenError> {
        let fail = |what: &'static str, source: std::io::Error| SerialOpenError {
            path: path.to_path_buf(),
            what,
            source,
        };
        let speed = baud_constant(baud).ok_or_else(|| {
            fail(
                "unsupported baud rate",
                std::io::Error::from_raw_os_error(libc::EINVAL),
            )
        })?;
        let c = CString::new(path.as_os_str().as_encoded_bytes())
            .map_err(|_| fail("open", std::io::Error::from_raw_os_error(libc::EINVAL)))?;
        // O_NOCTTY: the IMU's port must never become this process's controlling terminal (a
        // hangup would then SIGHUP the service).
        // SAFETY: a valid NUL-terminated path; the returned fd is owned below.
        let raw = unsafe {
            libc::open(
                c.as_ptr(),
                libc::O_RDWR | libc::O_NOCTTY | libc::O_NONBLOCK | libc::O_CLOEXEC,
            )
        };
        if raw < 0 {
            return Err(fail("open", std::io::Error::last_os_error()));
        }
        // SAFETY: `raw` is a fresh descriptor nobody else owns.
        let fd = unsafe { OwnedFd::from_raw_fd(raw) };
        // SAFETY: termios is plain data; tcgetattr fills it.
        let mut t: libc::termios = unsafe { std::mem::zeroed() };
        // SAFETY: `t` is a valid termios to fill.
        if unsafe { libc::tcgetattr(fd.as_raw_fd(), &mut t) } < 0 {
            return Err(fail("not a tty", std::io::Error::last_os_error()));
        }
        // SAFETY: TIOCEXCL takes no argument.
        if unsafe { libc::ioctl(fd.as_raw_fd(), libc::TIOCEXCL) } < 0 {
            return Err(fail("claim exclusive use", std::io::Error::last_os_error()));
        }
        // SAFETY: cfmakeraw/cfset*speed only modify the struct.
        unsafe {
            libc::cfmakeraw(&mut t);
            libc::cfsetispeed(&mut t, speed);
            libc::cfsetospeed(&mut t, speed);
        }
        // CLOCAL: the IMU's cable has no modem lines; without it open/read would wait for DCD.
        t.c_cflag |= libc::CLOCAL | libc::CREAD;
        t.c_cflag &= !(libc::CRTSCTS | libc::CSTOPB | libc::PARENB);
        t.c_cc[libc::VMIN] = 0;
        t.c_cc[libc::VTIME] = 0;
        // SAFETY: `t` is a valid termios.
        if unsafe { libc::tcsetattr(fd.as_raw_fd(), libc::TCSANOW, &t) } < 0 {
            return Err(fail("set raw mode", std::io::Error::last_os_error()));
        }
        // tcsetattr succeeds if *any* of the changes took; read back to catch a driver that
        // silently kept its old speed.
        // SAFETY: as above.
        let mut back: libc::termios = unsafe { std::mem::zeroed() };
        // SAFETY: `back` is a valid termios to fill.
        if unsafe { libc::tcgetattr(fd.as_raw_fd(), &mut back) } < 0 {
            return Err(fail("read back settings", std::io::Error::last_os_error()));
        }
        // SAFETY: reads the struct only.
        let (ispeed, ospeed) = unsafe { (libc::cfgetispeed(&back), libc::cfgetospeed(&back)) };
        if ispeed != speed || ospeed != speed || back.c_lflag & libc::ICANON != 0 {
            return Err(fail(
                "driver did not accept raw mode at this baud rate",
                std::io::Error::from_raw_os_error(libc::EINVAL),
            ));
        }
        let port = SerialPort { fd };
        port.discard_input();
        Ok(port)
    }

    /// Drops bytes received but not yet read (left from before this process opened the port).
    pub fn discard_input(&self) {
        // SAFETY: tcflush on our own descriptor. A failure leaves old bytes, which the MIP
        // parser skips anyway.
        unsafe { libc::tcflush(self.fd.as_raw_fd(), libc::TCIFLUSH) };
    }

    /// Reads what the kernel has buffered, up to `buf.len()` bytes, without waiting. `Ok(0)`
    /// when nothing is there (and on end-of-file after a hangup: the caller's staleness check
    /// turns a silent port into an error). Errors are `errno` values.
    pub fn read_available(&mut self, buf: &mut [u8]) -> Result<usize, i32> {
        // SAFETY: `buf` is valid for `buf.len()` bytes.
        let n = unsafe { libc::read(self.fd.as_raw_fd(), buf.as_mut_ptr().cast(), buf.len()) };
        if n >= 0 {
            return Ok(n as usize);
        }
        match last_errno() {
            libc::EAGAIN | libc::EINTR => Ok(0),
            e => Err(e),
        }
    }

    /// Waits until input is readable or `timeout` passes; `Ok(false)` on timeout.
    pub fn wait_readable(&mut self, timeout: Duration) -> Result<bool, i32> {
        self.wait(libc::POLLIN, timeout)
    }

    fn wait(&mut self, events: libc::c_short, timeout: Duration) -> Result<bool, i32> {
        let mut p = libc::pollfd {
            fd: self.fd.as_raw_fd(),
            events,
            revents: 0,
        };
        let ms = timeout.as_millis().min(i32::MAX as u128) as libc::c_int;
        // SAFETY: one valid pollfd.
        let r = unsafe { libc::poll(&mut p, 1, ms) };
        if r < 0 {
            let e = last_errno();
            return if e == libc::EINTR { Ok(false) } else { Err(e) };
        }
        // POLLHUP/POLLERR count as "readable": the read then reports what happened.
        Ok(r > 0)
    }

    /// Writes all of `data`, waiting at most `timeout` for the kernel to take it (`ETIMEDOUT`).
    pub fn write_all(&mut self, data: &[u8], timeout: Duration) -> Result<(), i32> {
        let deadline = Instant::now() + timeout;
        let mut rest = data;
        while !rest.is_empty() {
            // SAFETY: `rest` is valid for `rest.len()` bytes.
            let n = unsafe { libc::write(self.fd.as_raw_fd(), rest.as_ptr().cast(), rest.len()) };
            if n > 0 {
                rest = &rest[n as usize..];
                continue;
            }
            let e = if n < 0 { last_errno() } else { libc::EAGAIN };
            if e != libc::EAGAIN && e != libc::EINTR {
                return Err(e);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(libc::ETIMEDOUT);
            }
            self.wait(libc::POLLOUT, left)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn baud_table() {
        assert_eq!(baud_constant(921_600), Some(libc::B921600));
        assert_eq!(baud_constant(115_200), Some(libc::B115200));
        // Not a termios rate: refused rather than rounded.
        assert_eq!(baud_constant(1_000_000 - 1), None);
        assert_eq!(baud_constant(0), None);
    }

    #[test]
    fn open_refuses_non_tty_and_bad_baud() {
        let e = SerialPort::open(Path::new("/dev/null"), 921_600)
            .err()
            .expect("/dev/null is not a tty");
        assert_eq!(e.what, "not a tty");
        let e = SerialPort::open(Path::new("/dev/null"), 12345)
            .err()
            .expect("bad baud");
        assert_eq!(e.what, "unsupported baud rate");
    }
}
