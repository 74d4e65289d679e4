//! The Dephy ActPack through Dephy's own C library, for `osl-hwio --backend dephy` (the paper's
//! leg; docs/hardware.md, "The paper's leg").
//!
//! - [`ffi`]: the library's C functions, resolved at load with `libloading`; status codes,
//!   controllers, the firmware-version encoding.
//! - [`labels`]: the data fields found by name once per device.
//! - [`units`]: counts, mA, LSB and firmware gains ↔ joint units.
//! - [`link`]: start-up (open, firmware, labels, streaming with safety) and the I/O thread that
//!   makes every library call while the leg runs, so the control cycle never does.
//!
//! The vendor's protocol stays inside the vendor's library; nothing of it is in this crate.

pub mod ffi;
pub mod labels;
pub mod link;
pub mod units;
