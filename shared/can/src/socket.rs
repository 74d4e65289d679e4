//! [`CanBus`] over a Linux SocketCAN raw socket (the `socketcan` crate): non-blocking, error frames
//! enabled, reads bounded by an absolute deadline (`ppoll`).

use std::os::fd::AsRawFd;

use osl_rt::now_ns;
use socketcan::{
    CanDataFrame, CanErrorFrame, CanSocket, EmbeddedFrame, ExtendedId, Id, Socket, SocketOptions,
    StandardId,
};

use crate::bus::{BusError, CanBus, Event};
use crate::frame::{CanFrame, ErrorFrame};

/// Why a SocketCAN interface could not be opened.
#[derive(Debug, thiserror::Error)]
#[error("CAN interface `{iface}`: {what}: {source}")]
pub struct OpenError {
    /// The interface name.
    pub iface: String,
    /// The step that failed.
    pub what: &'static str,
    /// The OS error.
    pub source: std::io::Error,
}

/// A raw CAN socket bound to one interface.
pub struct SocketCanBus {
    sock: CanSocket,
}

fn errno(e: &std::io::Error) -> i32 {
    e.raw_os_error().unwrap_or(libc::EIO)
}

impl SocketCanBus {
    /// Opens `iface` (e.g. `can0`, `vcan0`), non-blocking, with every error class delivered.
    pub fn open(iface: &str) -> Result<Self, OpenError> {
        let fail = |what: &'static str| {
            move |source| OpenError {
                iface: iface.to_string(),
                what,
                source,
            }
        };
        let sock = CanSocket::open(iface).map_err(fail("open"))?;
        sock.set_nonblocking(true)
            .map_err(fail("set non-blocking"))?;
        // Error frames are not delivered unless asked for; bus-off detection depends on them.
        sock.set_error_filter_accept_all()
            .map_err(fail("enable error frames"))?;
        Ok(SocketCanBus { sock })
    }

    /// Sends an error frame. Only virtual interfaces accept it (a test's stand-in for a failing
    /// controller); real controllers' drivers generate error frames themselves.
    pub fn inject_error(&self, e: &ErrorFrame) -> Result<(), BusError> {
        let f = CanErrorFrame::new_error(e.class, &e.data).map_err(|_| BusError::Io {
            op: "build error frame",
            errno: libc::EINVAL,
        })?;
        self.sock
            .write_frame(&f)
            .map_err(|e| BusError::from_errno("write", errno(&e)))
    }

    fn decode(raw: &libc::can_frame) -> Option<Event> {
        let n = usize::from(raw.can_dlc).min(8);
        let data = &raw.data[..n];
        let id = raw.can_id;
        if id & libc::CAN_ERR_FLAG != 0 {
            return Some(Event::Error(ErrorFrame::from_raw(id, data)));
        }
        if id & libc::CAN_RTR_FLAG != 0 {
            // Nothing on this bus uses remote frames.
            return None;
        }
        let f = if id & libc::CAN_EFF_FLAG != 0 {
            CanFrame::new_ext(id & libc::CAN_EFF_MASK, data)
        } else {
            CanFrame::new_std(id & libc::CAN_SFF_MASK, data)
        };
        f.ok().map(Event::Frame)
    }

    /// Waits until the socket is readable or `deadline_ns` passes; false at the deadline.
    fn wait_readable(&self, deadline_ns: u64) -> Result<bool, BusError> {
        loop {
            let now = now_ns();
            if now >= deadline_ns {
                return Ok(false);
            }
            let rem = deadline_ns - now;
            let ts = libc::timespec {
                tv_sec: (rem / 1_000_000_000) as libc::time_t,
                tv_nsec: (rem % 1_000_000_000) as libc::c_long,
            };
            let mut pfd = libc::pollfd {
                fd: self.sock.as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            };
            // SAFETY: one valid pollfd we own, a valid timespec, no signal mask change.
            let r = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
            if r > 0 {
                return Ok(true);
            }
            if r < 0 {
                let e = std::io::Error::last_os_error();
                if e.raw_os_error() == Some(libc::EINTR) {
                    continue;
                }
                return Err(BusError::from_errno("poll", errno(&e)));
            }
        }
    }
}

impl CanBus for SocketCanBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        let id: Id = if frame.is_extended() {
            ExtendedId::new(frame.id()).map(Id::Extended)
        } else {
            u16::try_from(frame.id())
                .ok()
                .and_then(StandardId::new)
                .map(Id::Standard)
        }
        .ok_or(BusError::Io {
            op: "build frame",
            errno: libc::EINVAL,
        })?;
        let f = CanDataFrame::new(id, frame.data()).ok_or(BusError::Io {
            op: "build frame",
            errno: libc::EINVAL,
        })?;
        self.sock
            .write_frame(&f)
            .map_err(|e| BusError::from_errno("write", errno(&e)))
    }

    fn recv_until(&mut self, deadline_ns: u64) -> Result<Option<Event>, BusError> {
        loop {
            match self.sock.read_raw_frame() {
                Ok(raw) => {
                    if let Some(ev) = Self::decode(&raw) {
                        return Ok(Some(ev));
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    if !self.wait_readable(deadline_ns)? {
                        return Ok(None);
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(BusError::from_errno("read", errno(&e))),
            }
        }
    }
}
