//! The bus trait every CAN user (drivers, hwio's backend, test nodes) goes through.

use crate::frame::{CanFrame, ErrorFrame};

/// What a read returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// A data frame from another node.
    Frame(CanFrame),
    /// An error frame from the controller driver (or injected on vcan).
    Error(ErrorFrame),
}

/// Why a bus operation failed. Every variant is a plain value: the 10 ms cycle maps it to a
/// reaction without formatting or allocating.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum BusError {
    /// The transmit queue is full (`EAGAIN`/`ENOBUFS`): the frame was not sent.
    #[error("transmit queue full")]
    QueueFull,
    /// The interface is administratively down (`ENETDOWN`).
    #[error("interface is down")]
    Down,
    /// The interface no longer exists (`ENODEV`/`ENXIO`); the socket must be reopened.
    #[error("interface does not exist")]
    NoDevice,
    /// Any other OS error.
    #[error("{op}: OS error {errno}")]
    Io {
        /// The failing operation.
        op: &'static str,
        /// `errno`.
        errno: i32,
    },
}

impl BusError {
    /// Maps an `errno` of a socket operation.
    pub fn from_errno(op: &'static str, errno: i32) -> BusError {
        match errno {
            libc::EAGAIN | libc::ENOBUFS => BusError::QueueFull,
            libc::ENETDOWN => BusError::Down,
            libc::ENODEV | libc::ENXIO => BusError::NoDevice,
            _ => BusError::Io { op, errno },
        }
    }
}

/// A CAN bus endpoint. Implementations never block past the deadline they are given and do not
/// allocate in `send`/`recv_until`.
pub trait CanBus {
    /// Queues one frame for transmission; never blocks.
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError>;

    /// The next frame or error frame, waiting at most until `deadline_ns` (`CLOCK_MONOTONIC`);
    /// `Ok(None)` when nothing arrived by then. A deadline in the past polls once.
    fn recv_until(&mut self, deadline_ns: u64) -> Result<Option<Event>, BusError>;

    /// The next event if one is already queued.
    fn try_recv(&mut self) -> Result<Option<Event>, BusError> {
        self.recv_until(0)
    }
}
