//! Helpers shared by the integration tests (and the speed bench).

pub mod tracker;
