//! Real-time building blocks shared by every osl-rt process.
//!
//! * [`clock`]: a periodic clock on absolute `CLOCK_MONOTONIC` deadlines (`TIMER_ABSTIME`), so the
//!   period never drifts; overruns are counted and the missed deadlines skipped, never bunched.
//! * [`sched`]: SCHED_FIFO priority, `mlockall` and CPU pinning with one clear warning and a
//!   fallback when the process is not permitted.
//! * [`hist`]: a fixed-size log-linear latency histogram that records without allocating.
//! * [`alloc_count`]: a counting global allocator for tests that prove a path allocation-free.
//! * [`rt_alloc`]: the services' global allocator: per-thread pools that keep the small blocks
//!   iceoryx2 allocates per published sample off the system allocator.

pub mod alloc_count;
pub mod clock;
pub mod hist;
pub mod rt_alloc;
pub mod sched;
pub mod signals;

pub use clock::{PeriodicClock, Tick, now_ns};
pub use hist::Histogram;
