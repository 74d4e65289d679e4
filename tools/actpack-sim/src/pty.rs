//! A pseudo-terminal standing in for a serial device: the simulator keeps the master side, the
//! host opens the slave by the path of a symlink placed at the config's `port`.
//!
//! Host presence: with no slave descriptor open, a read of the master fails with `EIO`; the
//! simulator takes that as "no host has the port open" and sends nothing then (a real device's
//! bytes would be lost on a closed port; queued in the pty they would reach the next host as
//! stale data). To make that hold from the start, [`Pty::open`] opens and closes the slave once,
//! which also leaves it in raw mode: a slave in the default cooked mode echoes what the master
//! writes back to it, and the device would read its own packets as commands.

use std::ffi::CStr;
use std::io::ErrorKind;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::path::{Path, PathBuf};

use anyhow::Context;

/// What a read of the master found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PtyRead {
    /// This many bytes from the host.
    Data(usize),
    /// The host has the port open and sent nothing.
    Empty,
    /// No host has the port open.
    HungUp,
}

/// The master side of a pseudo-terminal, non-blocking.
#[derive(Debug)]
pub struct Pty {
    master: OwnedFd,
    slave: PathBuf,
}

fn os_err(what: &str) -> anyhow::Error {
    anyhow::Error::new(std::io::Error::last_os_error()).context(what.to_string())
}

impl Pty {
    /// A new pty (posix_openpt, grantpt, unlockpt, ptsname_r), the master non-blocking and the
    /// slave in raw mode with nobody holding it.
    pub fn open() -> anyhow::Result<Pty> {
        // SAFETY: plain libc calls; the descriptor is owned at once, ptsname_r writes a
        // NUL-terminated name into our buffer (or fails).
        let (master, slave) = unsafe {
            let fd = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY | libc::O_CLOEXEC);
            if fd < 0 {
                return Err(os_err("posix_openpt"));
            }
            let master = OwnedFd::from_raw_fd(fd);
            if libc::grantpt(fd) != 0 {
                return Err(os_err("grantpt"));
            }
            if libc::unlockpt(fd) != 0 {
                return Err(os_err("unlockpt"));
            }
            let mut name = [0 as libc::c_char; 128];
            if libc::ptsname_r(fd, name.as_mut_ptr(), name.len()) != 0 {
                return Err(os_err("ptsname_r"));
            }
            let slave = PathBuf::from(
                CStr::from_ptr(name.as_ptr())
                    .to_str()
                    .context("the pty's name is not UTF-8")?,
            );
            // The 1 ms loop must never wait on the host.
            let fl = libc::fcntl(fd, libc::F_GETFL);
            if fl < 0 || libc::fcntl(fd, libc::F_SETFL, fl | libc::O_NONBLOCK) != 0 {
                return Err(os_err("setting the pty master non-blocking"));
            }
            (master, slave)
        };
        set_slave_raw(&slave)?;
        Ok(Pty { master, slave })
    }

    /// The slave's path (`/dev/pts/N`).
    pub fn slave(&self) -> &Path {
        &self.slave
    }

    /// Reads what the host sent, without waiting.
    pub fn read(&self, buf: &mut [u8]) -> std::io::Result<PtyRead> {
        loop {
            // SAFETY: `buf` is valid for its length.
            let n =
                unsafe { libc::read(self.master.as_raw_fd(), buf.as_mut_ptr().cast(), buf.len()) };
            if n > 0 {
                return Ok(PtyRead::Data(n as usize));
            }
            if n == 0 {
                return Ok(PtyRead::HungUp);
            }
            let e = std::io::Error::last_os_error();
            match e.kind() {
                ErrorKind::WouldBlock => return Ok(PtyRead::Empty),
                ErrorKind::Interrupted => {}
                _ if e.raw_os_error() == Some(libc::EIO) => return Ok(PtyRead::HungUp),
                _ => return Err(e),
            }
        }
    }

    /// Writes what the pty takes now: the bytes written, 0 when its buffer is full.
    pub fn write(&self, data: &[u8]) -> std::io::Result<usize> {
        loop {
            // SAFETY: `data` is valid for its length.
            let n =
                unsafe { libc::write(self.master.as_raw_fd(), data.as_ptr().cast(), data.len()) };
            if n >= 0 {
                return Ok(n as usize);
            }
            let e = std::io::Error::last_os_error();
            match e.kind() {
                ErrorKind::WouldBlock => return Ok(0),
                ErrorKind::Interrupted => {}
                _ => return Err(e),
            }
        }
    }
}

/// Opens the slave once to put it in raw mode, and closes it again (see the module docs).
fn set_slave_raw(slave: &Path) -> anyhow::Result<()> {
    let c = std::ffi::CString::new(slave.as_os_str().as_encoded_bytes())
        .context("pty name with a NUL")?;
    // SAFETY: a NUL-terminated path; the descriptor is owned at once. O_NOCTTY: the pty must
    // not become this process's controlling terminal.
    let fd = unsafe {
        let fd = libc::open(
            c.as_ptr(),
            libc::O_RDWR | libc::O_NOCTTY | libc::O_NONBLOCK | libc::O_CLOEXEC,
        );
        if fd < 0 {
            return Err(os_err("opening the pty's slave"));
        }
        OwnedFd::from_raw_fd(fd)
    };
    // SAFETY: termios is plain data, filled by tcgetattr, changed by cfmakeraw.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        if libc::tcgetattr(fd.as_raw_fd(), &mut t) != 0 {
            return Err(os_err("tcgetattr on the pty's slave"));
        }
        libc::cfmakeraw(&mut t);
        if libc::tcsetattr(fd.as_raw_fd(), libc::TCSANOW, &t) != 0 {
            return Err(os_err("setting the pty's slave raw"));
        }
    }
    Ok(())
}

/// Makes `port` a symlink to `target`: a symlink already there (left by an earlier run) is
/// replaced; anything else (a file, a device node, a directory) is refused, never removed.
pub fn link_port(port: &Path, target: &Path) -> anyhow::Result<()> {
    match std::fs::symlink_metadata(port) {
        Ok(m) if m.file_type().is_symlink() => std::fs::remove_file(port)
            .with_context(|| format!("removing the stale symlink {}", port.display()))?,
        Ok(m) => anyhow::bail!(
            "{} exists and is not a symlink ({}): refusing to replace it with the simulated \
             device's pty (point the config's port elsewhere)",
            port.display(),
            if m.is_file() {
                "a regular file"
            } else if m.is_dir() {
                "a directory"
            } else {
                "a device node, socket or fifo"
            }
        ),
        Err(e) if e.kind() == ErrorKind::NotFound => {}
        Err(e) => return Err(e).with_context(|| format!("checking {}", port.display())),
    }
    std::os::unix::fs::symlink(target, port).with_context(|| {
        format!(
            "making {} a symlink to {}",
            port.display(),
            target.display()
        )
    })
}

/// Removes `port` if it is still our symlink to `target` (another run may have replaced it).
pub fn unlink_port(port: &Path, target: &Path) {
    if std::fs::read_link(port).is_ok_and(|t| t == target) {
        let _ = std::fs::remove_file(port);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn open_slave(p: &Path) -> OwnedFd {
        let c = std::ffi::CString::new(p.as_os_str().as_encoded_bytes()).expect("no NUL");
        // SAFETY: a NUL-terminated path; the descriptor is owned at once.
        unsafe {
            let fd = libc::open(c.as_ptr(), libc::O_RDWR | libc::O_NOCTTY | libc::O_NONBLOCK);
            assert!(fd >= 0, "{}", std::io::Error::last_os_error());
            OwnedFd::from_raw_fd(fd)
        }
    }

    /// Hung up until a host opens the slave; raw from the start (no echo); bytes both ways;
    /// hung up again once the host closes.
    #[test]
    fn presence_raw_mode_and_bytes_both_ways() {
        let pty = Pty::open().expect("a pty");
        let mut buf = [0u8; 64];
        assert_eq!(pty.read(&mut buf).expect("read"), PtyRead::HungUp);
        let s = open_slave(pty.slave());
        // SAFETY: termios is plain data that tcgetattr fills.
        let t = unsafe {
            let mut t: libc::termios = std::mem::zeroed();
            assert_eq!(libc::tcgetattr(s.as_raw_fd(), &mut t), 0);
            t
        };
        assert_eq!(t.c_lflag & (libc::ECHO | libc::ICANON), 0, "raw");
        assert_eq!(pty.read(&mut buf).expect("read"), PtyRead::Empty);
        assert_eq!(pty.write(b"\x75\x65").expect("write"), 2);
        // SAFETY: plain read/write on our descriptor with valid buffers.
        unsafe {
            assert_eq!(libc::read(s.as_raw_fd(), buf.as_mut_ptr().cast(), 64), 2);
            assert_eq!(
                libc::write(s.as_raw_fd(), b"\x01\x02\x03".as_ptr().cast(), 3),
                3
            );
        }
        assert_eq!(buf[..2], [0x75, 0x65]);
        assert_eq!(pty.read(&mut buf).expect("read"), PtyRead::Data(3));
        assert_eq!(
            pty.read(&mut buf).expect("read"),
            PtyRead::Empty,
            "no echo of ours"
        );
        drop(s);
        assert_eq!(pty.read(&mut buf).expect("read"), PtyRead::HungUp);
    }

    #[test]
    fn a_stale_symlink_is_replaced_and_anything_else_refused() {
        let d = tempfile::tempdir().expect("tempdir");
        let port = d.path().join("ttyIMU");
        std::os::unix::fs::symlink("/dev/pts/nonexistent", &port).expect("stale link");
        link_port(&port, Path::new("/dev/null")).expect("stale link replaced");
        assert_eq!(
            std::fs::read_link(&port).expect("link"),
            Path::new("/dev/null")
        );
        unlink_port(&port, Path::new("/dev/zero"));
        assert!(port.exists(), "not ours: kept");
        unlink_port(&port, Path::new("/dev/null"));
        assert!(std::fs::symlink_metadata(&port).is_err(), "removed");
        std::fs::write(&port, "data").expect("a regular file");
        let e = link_port(&port, Path::new("/dev/null")).expect_err("refused");
        assert!(format!("{e:#}").contains("regular file"), "{e:#}");
        assert_eq!(std::fs::read_to_string(&port).expect("kept"), "data");
    }
}
