//! What the osl-ml integration tests share.

/// `osl-ml train` options for a training that only has to run and export: one epoch of two
/// batches of two short sequences.
pub const SHORT_TRAINING: [&str; 10] = [
    "--max-epochs",
    "1",
    "--steps-per-epoch",
    "2",
    "--batch",
    "2",
    "--val-sequences",
    "2",
    "--loss-steps",
    "40",
];
