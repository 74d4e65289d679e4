//! Evaluation on the closed loop: the services' own crates stepped in-process, faster than real
//! time ([`offline`]), stride segmentation ([`strides`]) and the comparison of the TCN policy with
//! the impedance demonstrator ([`compare`]).

pub mod compare;
pub mod offline;
pub mod strides;
