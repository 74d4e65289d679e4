//! The model card: a TOML file beside the `.onnx` that states everything the runtime must agree
//! on with the graph (docs/architecture.md §5).
//!
//! ```toml
//! role = "stance"
//! onnx_sha256 = "3f5a…"          # lowercase hex of the .onnx file's SHA-256
//! sample_period_s = 0.01
//! receptive_field = 187
//! inputs = ["knee_pos", …]       # channel names in graph channel order
//! norm_mean = [ … ]              # z-score: x_model = (x - norm_mean) / norm_std
//! norm_std = [ … ]
//! lead_ms = 10.0                 # stance: outputs are the values 10 ms ahead
//! # horizon_steps = 30           # swing instead: outputs cover the next 30 samples
//!
//! [[external_data]]              # only for weights in files beside the .onnx (PyTorch's
//! file = "stance.onnx.data"      # dynamo exporter): every file the graph reads, by the
//! sha256 = "9c1e…"               # location the graph names, with its SHA-256
//!
//! [[outputs]]                    # in graph channel order
//! name = "knee_torque"
//! unit = "N*m/kg"
//!
//! [provenance]
//! description = "who trained it on what, code revision"
//! seed = 1                       # optional: training seed, data set, epochs, CV folds
//! data = "demos.parquet, subjects 1-16"
//! epochs = 12
//! folds = 18
//! [[provenance.metrics]]
//! name = "r2_knee_torque"
//! value = 0.8
//! unit = "1"
//! split = "held-out subjects"
//! ```
//!
//! In Rust the statistics are grouped in [`InputSpec`] and the lead or horizon in [`Prediction`];
//! errors name the file's keys.

use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use osl_msgs::{CHANNEL_NAMES, SWING_HORIZON, THIGH_TILT_NAME};

/// Which controller a model serves; fixes its input channels and output count.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Stance: the 28 [`CHANNEL_NAMES`] in, knee and ankle torque (Nm/kg) out.
    Stance,
    /// Swing: the 28 channels plus [`THIGH_TILT_NAME`] in, knee and ankle position for
    /// [`SWING_HORIZON`] future samples out, ordered `[step][joint]` (index `2·step + joint`,
    /// joint 0 = knee), the layout of `Estimate::swing_horizon_rad`.
    Swing,
}

impl Role {
    /// Input channel names the role requires, in order.
    pub fn channels(self) -> Vec<&'static str> {
        let mut names = CHANNEL_NAMES.to_vec();
        if self == Role::Swing {
            names.push(THIGH_TILT_NAME);
        }
        names
    }

    /// Number of model outputs the role requires.
    pub fn output_count(self) -> usize {
        match self {
            Role::Stance => 2,
            Role::Swing => 2 * SWING_HORIZON,
        }
    }

    /// The conventional output names and units for the role, in graph order.
    pub fn standard_outputs(self) -> Vec<OutputSpec> {
        let spec = |name: String, unit: &str| OutputSpec {
            name,
            unit: unit.into(),
        };
        match self {
            Role::Stance => vec![
                spec("knee_torque".into(), "N*m/kg"),
                spec("ankle_torque".into(), "N*m/kg"),
            ],
            Role::Swing => (1..=SWING_HORIZON)
                .flat_map(|step| {
                    ["knee_pos", "ankle_pos"]
                        .map(|joint| spec(format!("{joint}_plus_{step}"), "rad"))
                })
                .collect(),
        }
    }
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Role::Stance => "stance",
            Role::Swing => "swing",
        })
    }
}

/// Input channels and their z-score statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSpec {
    /// Channel names in graph order.
    pub channels: Vec<String>,
    /// Per-channel mean, in the channel's SI unit.
    pub mean: Vec<f32>,
    /// Per-channel standard deviation, in the channel's SI unit; finite and > 0.
    pub std: Vec<f32>,
}

/// One model output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputSpec {
    /// Output name.
    pub name: String,
    /// Unit, e.g. `N*m/kg` or `rad`.
    pub unit: String,
}

/// How far ahead the outputs are.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Prediction {
    /// Stance: every output is the value `lead_s` seconds after the newest input sample.
    Lead {
        /// Lead time, s.
        lead_s: f64,
    },
    /// Swing: outputs cover the next `steps` samples.
    Horizon {
        /// Horizon length in samples.
        steps: usize,
    },
}

/// One offline evaluation number.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Metric {
    /// What was measured, e.g. `rmse_knee_torque`.
    pub name: String,
    /// The value.
    pub value: f64,
    /// Unit of the value.
    pub unit: String,
    /// Data it was measured on, e.g. `held-out subjects`.
    pub split: String,
}

/// Where the model came from.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// Free text: data set, training code and revision, who, when.
    pub description: String,
    /// Seed of the training run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Training data: file and subjects.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data: Option<String>,
    /// Epochs trained (including the ones early stopping discarded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epochs: Option<u32>,
    /// Folds of the cross-validation the metrics come from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub folds: Option<u32>,
    /// Offline metrics table.
    #[serde(default)]
    pub metrics: Vec<Metric>,
}

/// A file of external tensor data the ONNX graph reads (ONNX `data_location = EXTERNAL`), as
/// the card covers it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataFile {
    /// The location the graph's tensors name: a file name relative to the `.onnx`'s directory.
    pub file: String,
    /// SHA-256 of the file, lowercase hex.
    pub sha256: String,
}

/// The whole card. See the module docs for the TOML layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "CardFile", into = "CardFile")]
pub struct ModelCard {
    /// Controller the model serves.
    pub role: Role,
    /// SHA-256 of the ONNX file, lowercase hex.
    pub onnx_sha256: String,
    /// The external data files the graph reads, each with its hash; empty when the weights are
    /// inside the `.onnx`.
    pub external_data: Vec<DataFile>,
    /// Sample period the model was trained at, s.
    pub sample_period_s: f64,
    /// Receptive field of the network, samples (also the full-window length).
    pub receptive_field: usize,
    /// Input channels and z-score statistics.
    pub input: InputSpec,
    /// Outputs, in graph channel order.
    pub outputs: Vec<OutputSpec>,
    /// Lead (stance) or horizon (swing).
    pub prediction: Prediction,
    /// Training provenance and offline metrics.
    pub provenance: Provenance,
}

/// Why a card could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum CardError {
    /// The file could not be read or written.
    #[error("model card {path}: {source}")]
    Io {
        /// The card's path.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The TOML does not parse into a card (syntax, missing or unknown field).
    #[error("model card: {0}")]
    Parse(#[from] toml::de::Error),
    /// The card could not be serialised.
    #[error("model card: {0}")]
    Serialize(#[from] toml::ser::Error),
}

impl ModelCard {
    /// A card for `onnx` serving `role` at the paper's 100 Hz, with the role's channel names
    /// and [`Role::standard_outputs`], and the file's hash filled in. This is what an exporter
    /// writes beside the `.onnx` after training.
    pub fn for_role(
        role: Role,
        onnx: &[u8],
        receptive_field: usize,
        mean: Vec<f32>,
        std: Vec<f32>,
        prediction: Prediction,
        provenance: Provenance,
    ) -> Self {
        Self {
            role,
            onnx_sha256: sha256_hex(onnx),
            external_data: Vec::new(),
            sample_period_s: osl_msgs::NOMINAL_PERIOD_NS as f64 * 1e-9,
            receptive_field,
            input: InputSpec {
                channels: role.channels().into_iter().map(String::from).collect(),
                mean,
                std,
            },
            outputs: role.standard_outputs(),
            prediction,
            provenance,
        }
    }

    /// Covers external data files as well: `files` are `(location, bytes)` pairs, the location
    /// as the graph names it. Replaces any files the card covered before.
    pub fn with_external_data<'a>(
        mut self,
        files: impl IntoIterator<Item = (&'a str, &'a [u8])>,
    ) -> Self {
        self.external_data = files
            .into_iter()
            .map(|(file, bytes)| DataFile {
                file: file.into(),
                sha256: sha256_hex(bytes),
            })
            .collect();
        self
    }

    /// Parses a card from TOML text; unknown fields are refused.
    pub fn from_toml_str(text: &str) -> Result<Self, CardError> {
        Ok(toml::from_str(text)?)
    }

    /// Reads and parses a card file.
    pub fn read(path: &Path) -> Result<Self, CardError> {
        let text = std::fs::read_to_string(path).map_err(|source| CardError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml_str(&text)
    }

    /// Serialises the card as TOML.
    pub fn to_toml_string(&self) -> Result<String, CardError> {
        Ok(toml::to_string(self)?)
    }

    /// Writes the card as TOML.
    pub fn write(&self, path: &Path) -> Result<(), CardError> {
        std::fs::write(path, self.to_toml_string()?).map_err(|source| CardError::Io {
            path: path.display().to_string(),
            source,
        })
    }
}

/// The card as its TOML file spells it (flat keys, lead in ms).
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CardFile {
    role: Role,
    onnx_sha256: String,
    sample_period_s: f64,
    receptive_field: usize,
    inputs: Vec<String>,
    norm_mean: Vec<f32>,
    norm_std: Vec<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    lead_ms: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    horizon_steps: Option<usize>,
    outputs: Vec<OutputSpec>,
    provenance: Provenance,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    external_data: Vec<DataFile>,
}

impl TryFrom<CardFile> for ModelCard {
    type Error = String;

    fn try_from(f: CardFile) -> Result<Self, String> {
        let prediction = match (f.lead_ms, f.horizon_steps) {
            (Some(ms), None) => Prediction::Lead { lead_s: ms * 1e-3 },
            (None, Some(steps)) => Prediction::Horizon { steps },
            _ => {
                return Err(
                    "exactly one of `lead_ms` (stance) and `horizon_steps` (swing) must be given"
                        .into(),
                );
            }
        };
        Ok(ModelCard {
            role: f.role,
            onnx_sha256: f.onnx_sha256,
            external_data: f.external_data,
            sample_period_s: f.sample_period_s,
            receptive_field: f.receptive_field,
            input: InputSpec {
                channels: f.inputs,
                mean: f.norm_mean,
                std: f.norm_std,
            },
            outputs: f.outputs,
            prediction,
            provenance: f.provenance,
        })
    }
}

impl From<ModelCard> for CardFile {
    fn from(c: ModelCard) -> Self {
        let (lead_ms, horizon_steps) = match c.prediction {
            Prediction::Lead { lead_s } => (Some(lead_s * 1e3), None),
            Prediction::Horizon { steps } => (None, Some(steps)),
        };
        CardFile {
            role: c.role,
            onnx_sha256: c.onnx_sha256,
            sample_period_s: c.sample_period_s,
            receptive_field: c.receptive_field,
            inputs: c.input.channels,
            norm_mean: c.input.mean,
            norm_std: c.input.std,
            lead_ms,
            horizon_steps,
            outputs: c.outputs,
            provenance: c.provenance,
            external_data: c.external_data,
        }
    }
}

/// Lowercase hex SHA-256 of `bytes`, the form [`ModelCard::onnx_sha256`] holds.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}
