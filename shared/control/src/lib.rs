//! Pure control logic of osl-rt: no I/O, no allocation on the per-cycle paths.
//!
//! * [`gate`]: hwio's command gate, joint limits and the local safe law.
//! * [`impedance`]: the finite-state impedance controller (the conventional, mode-classified
//!   baseline the paper replaces, and the demonstrator that generates training data in the
//!   simulator).

pub mod gate;
pub mod impedance;
