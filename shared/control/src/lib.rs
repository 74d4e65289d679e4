//! Pure control logic of osl-rt: no I/O, no allocation on the per-cycle paths.
//!
//! * [`gate`]: hwio's command gate, joint limits and the local safe law.
//! * [`plausibility`]: hwio's checks of what it cannot trust: frozen policy output, implausible
//!   or stuck sensor frames.
//! * [`envelope`]: the output envelope, what the policy may ask in a sensed state, learned from
//!   the demonstrations (a runtime-assurance check of plausible but wrong commands).
//! * [`impedance`]: the finite-state impedance controller (the conventional, mode-classified
//!   baseline the paper replaces, and the demonstrator that generates training data in the
//!   simulator).
//! * [`tcn_law`]: the paper's control law around the TCNs: load-cell phase machine, stance torque
//!   with the anti-buckling and wall damping terms, and the C1-anchored swing cubic.

pub mod envelope;
pub mod gate;
pub mod impedance;
pub mod plausibility;
pub mod tcn_law;
