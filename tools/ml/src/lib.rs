//! The learning side of osl-rt: the demonstration dataset recorded from the simulator under the
//! impedance controller, the paper's TCNs trained with burn, their ONNX export with model cards,
//! the offline evaluation (leave-one-subject-out R², no-history ridge baseline), and integrated
//! gradients on the shipped networks ([`ig`]).

pub mod dagger;
pub mod dataset;
pub mod envelope;
pub mod eval;
pub mod export;
pub mod from_mcap;
pub mod ig;
pub mod report;
pub mod tcn;
pub mod train;

use std::path::{Path, PathBuf};

/// Path of the shipped simulator config (`rt-config/sim.toml`) relative to this crate, for
/// tests and defaults.
pub fn shipped_config_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml")
}

/// The shipped simulator config; panics with the config error if it does not load (tests only).
pub fn shipped_config() -> osl_config::RtConfig {
    let p = shipped_config_path();
    osl_config::RtConfig::load(&p).unwrap_or_else(|e| panic!("{e}"))
}
