//! The TCN model contract of osl-rt (docs/architecture.md §5): an ONNX file plus a TOML card.
//!
//! - [`weights`]: framework-free weights of a Bai et al. (2018) TCN ([`TcnWeights`]).
//! - [`onnx`]: writes those weights as ONNX in the structure `torch.onnx.export` gives the
//!   locuslab `TemporalConvNet` (symmetric-pad `Conv` + chomp `Slice`), with a dynamic time axis.
//! - [`onnx_read`]: reads such a file back into [`TcnWeights`] ([`read_tcn_weights`]), refusing
//!   any graph that is not exactly the written structure.
//! - [`card`]: the model card ([`ModelCard`]) and its TOML form.
//! - [`model`]: [`Model::load`] refuses any card/graph/caller disagreement with an error naming
//!   the field, then runs the model per tick either on the full receptive-field window or
//!   streaming with tract-pulse at pulse 1.
//! - [`reference`]: a plain-loop forward pass used to check the graph.
//!
//! Warm-up: before `receptive_field` samples have been seen the two execution modes differ (the
//! window sees the missing past as mean-valued inputs, the stream as zero activations in every
//! layer); from then on they agree to float rounding. [`Model::is_warm`] tells which regime a
//! tick is in.

pub mod card;
pub mod model;
pub mod onnx;
pub mod onnx_read;
pub mod reference;
pub mod weights;

pub use card::{
    CardError, DataFile, InputSpec, Metric, ModelCard, OutputSpec, Prediction, Provenance, Role,
    sha256_hex,
};
pub use model::{
    ExecMode, Model, ModelError, OPSETS, Requirements, check_card, external_files,
    external_locations,
};
pub use onnx::{tcn_model_proto, tcn_onnx_bytes};
pub use onnx_read::{OnnxReadError, read_tcn_weights};
pub use weights::{BlockWeights, Conv1dWeights, TcnWeights, WeightsError};

/// The paper's network: 64 filters, kernel 4, 5 levels (dilations 1..16), receptive field 187.
pub const PAPER_FILTERS: usize = 64;
/// Kernel size of the paper's network.
pub const PAPER_KERNEL: usize = 4;
/// Number of residual blocks of the paper's network.
pub const PAPER_LEVELS: usize = 5;

#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_export;
