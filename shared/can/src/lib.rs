//! CAN for osl-rt: a bus trait ([`CanBus`]) with a SocketCAN implementation ([`SocketCanBus`]) and an
//! in-memory one ([`mem::MemHub`]) for unit tests, bus-fault tracking from Linux error frames
//! ([`health`]), and the wire codecs of the CubeMars/T-Motor AK-series actuators ([`ak`]).
//!
//! Everything on the 10 ms path is allocation-free: frames are fixed 8-byte arrays, error frames
//! are classified from their raw bits, and reads wait on an absolute `CLOCK_MONOTONIC` deadline.

pub mod ak;
pub mod bus;
pub mod frame;
pub mod health;
pub mod mem;
pub mod socket;

pub use bus::{BusError, CanBus, Event};
pub use frame::{CanFrame, ErrorFrame, FrameError};
pub use health::{BusHealth, BusState};
pub use socket::SocketCanBus;
