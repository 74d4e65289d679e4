//! The backends a leg can be replaced by: the simulated user and leg ([`sim`], feature `sim`)
//! and the sensor frames of a recording ([`replay`], feature `replay`). The real leg's backend
//! is osl-hwio's own; a hardware build of hwio links neither of these.

#[cfg(feature = "replay")]
pub mod replay;
#[cfg(feature = "sim")]
pub mod sim;

#[cfg(feature = "replay")]
pub use replay::ReplayBackend;
#[cfg(feature = "sim")]
pub use sim::SimBackend;
