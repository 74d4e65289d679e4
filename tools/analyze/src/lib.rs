//! Evaluation on the closed loop: the services' own crates stepped in-process, faster than real
//! time ([`offline`]), stride segmentation ([`strides`]), the comparison of the TCN policy with
//! the impedance demonstrator ([`compare`]), the demonstrator's tables tuned against the gait
//! judge ([`calibrate`]), and the paper's evaluation: the deployment protocol
//! ([`protocol`]), its statistics, attribution and report ([`paper`], [`figures`]).

pub mod calibrate;
pub mod compare;
pub mod figures;
pub use osl_loop as offline;
pub mod paper;
pub mod protocol;
pub mod strides;
