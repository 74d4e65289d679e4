//! Evaluation on the closed loop: the services' own crates stepped in-process, faster than real
//! time ([`offline`]), stride segmentation ([`strides`]), the comparison of the TCN policy with
//! the impedance demonstrator ([`compare`]) and the paper's deployment protocol ([`protocol`]).

pub mod compare;
pub mod offline;
pub mod protocol;
pub mod strides;
