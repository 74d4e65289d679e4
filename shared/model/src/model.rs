//! Loading a model against its card and the caller's requirements, and running it.

use std::collections::BTreeMap;
use std::ops::RangeInclusive;
use std::path::{Component, Path};
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use tract_onnx::data_resolver::ModelDataResolver;
use tract_onnx::pb;
use tract_onnx::pb::tensor_proto::DataLocation;
use tract_onnx::pb::tensor_shape_proto::dimension;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::dims;
use tract_pulse::internal::{PulsedModel, PulsedModelExt};

use crate::card::{CardError, ModelCard, Prediction, Role, sha256_hex};

/// ONNX operator sets a model may import (the default domain). 17 is what PyTorch's TorchScript
/// exporter and our own writer use, 18 the dynamo exporter's default; each is tested
/// (`shared/model/src/tests.rs`). Others are refused rather than run untested on a leg.
pub const OPSETS: RangeInclusive<i64> = 9..=20;

/// Name given to the time axis when the graph does not declare its input's shape.
const DEFAULT_TIME_AXIS: &str = "time";

/// What the caller (the inference service) requires of a model, checked before the leg is
/// armed.
#[derive(Debug, Clone, PartialEq)]
pub struct Requirements {
    /// Controller the model must serve; fixes channel names and output count.
    pub role: Role,
    /// Receptive field the history buffer and the controller were designed for, samples.
    pub receptive_field: usize,
    /// Control period, s; the model must have been trained at it.
    pub sample_period_s: f64,
}

impl Requirements {
    /// The paper's configuration: 187-sample receptive field at 100 Hz.
    pub fn paper(role: Role) -> Self {
        Self {
            role,
            receptive_field: 187,
            sample_period_s: osl_msgs::NOMINAL_PERIOD_NS as f64 * 1e-9,
        }
    }
}

/// How [`Model::step`] computes each output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExecMode {
    /// Reference: keep the last `receptive_field` z-scored samples, run the network on the
    /// whole `[1, C, receptive_field]` window every tick and take the last time step.
    FullWindow,
    /// tract-pulse at pulse 1: feed only the new `[1, C, 1]` sample; the convolutions' past
    /// inputs live in the state's delay lines. Equal to [`ExecMode::FullWindow`] once
    /// `receptive_field` samples have been seen.
    Streaming,
}

/// Why a model was refused or could not run. Every contract refusal names the card field.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The ONNX file could not be read.
    #[error("model file {path}: {source}")]
    Io {
        /// Path of the ONNX file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The card could not be read or parsed.
    #[error(transparent)]
    Card(#[from] CardError),
    /// The ONNX file's hash differs from `onnx_sha256`.
    #[error("onnx_sha256: card says {card}, file hashes to {file}")]
    Sha256 {
        /// Hash in the card.
        card: String,
        /// Hash of the bytes given.
        file: String,
    },
    /// An external data file of the card or the graph is missing from the other, has an
    /// unusable name, or was not supplied.
    #[error("external_data {file}: {reason}")]
    ExternalData {
        /// The file's location as the card or the graph names it.
        file: String,
        /// What is wrong.
        reason: String,
    },
    /// An external data file's hash differs from the card's.
    #[error("external_data {file}: card says sha256 {card}, file hashes to {found}")]
    DataSha256 {
        /// The file's location as the card names it.
        file: String,
        /// Hash in the card.
        card: String,
        /// Hash of the bytes given.
        found: String,
    },
    /// A card field disagrees with what the caller requires.
    #[error("{field}: caller requires {expected}, card has {found}")]
    Requirement {
        /// Card field, e.g. `receptive_field`.
        field: &'static str,
        /// What the caller requires.
        expected: String,
        /// What the card states.
        found: String,
    },
    /// An input channel name differs from the role's channel at that position.
    #[error("inputs[{index}]: role requires {expected:?}, card has {found:?}")]
    ChannelName {
        /// Position in the channel list.
        index: usize,
        /// Name the role requires.
        expected: String,
        /// Name in the card.
        found: String,
    },
    /// A z-score statistic is unusable (non-finite, or a standard deviation ≤ 0).
    #[error("{field}[{index}] = {value}: {reason}")]
    Statistic {
        /// `input.mean` or `input.std`.
        field: &'static str,
        /// Channel index.
        index: usize,
        /// The offending value.
        value: f32,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// The graph's inputs or outputs disagree with the card.
    #[error("{field}: graph has {found}, card implies {expected}")]
    Graph {
        /// Which graph property, e.g. `graph.input.shape[1]`.
        field: &'static str,
        /// What the card implies.
        expected: String,
        /// What the graph has.
        found: String,
    },
    /// tract could not parse, type, pulsify or run the graph.
    #[error("{stage}: {message}")]
    Tract {
        /// What was being done.
        stage: &'static str,
        /// tract's error chain.
        message: String,
    },
    /// A sample given to [`Model::step`] has the wrong number of values; the state is left
    /// untouched. (Step errors carry numbers, not text: the 10 ms path must not format.)
    #[error("sample: {got} values, model has {channels} channels")]
    SampleLength {
        /// Values given.
        got: usize,
        /// Channels of the model.
        channels: usize,
    },
    /// A sample given to [`Model::step`] has a NaN or infinite value; the state is left
    /// untouched.
    #[error("sample: channel {channel} is not finite")]
    SampleNotFinite {
        /// Index of the first offending channel, in card order.
        channel: usize,
    },
    /// The model produced a NaN or infinite output for this step. The history has taken the
    /// sample (it was finite), so the caller must not use this step's outputs.
    #[error("output {output} is not finite")]
    OutputNotFinite {
        /// Index of the first offending output, in card order.
        output: usize,
    },
}

impl ModelError {
    /// The card or graph field the error names, if it is a contract refusal.
    pub fn field(&self) -> Option<&'static str> {
        match self {
            ModelError::Sha256 { .. } => Some("onnx_sha256"),
            ModelError::ExternalData { .. } | ModelError::DataSha256 { .. } => {
                Some("external_data")
            }
            ModelError::Requirement { field, .. }
            | ModelError::Statistic { field, .. }
            | ModelError::Graph { field, .. } => Some(field),
            ModelError::ChannelName { .. } => Some("inputs"),
            _ => None,
        }
    }
}

fn tract_err(stage: &'static str) -> impl FnOnce(TractError) -> ModelError {
    move |e| ModelError::Tract {
        stage,
        message: format!("{e:#}"),
    }
}

fn require(
    field: &'static str,
    ok: bool,
    expected: impl ToString,
    found: impl ToString,
) -> Result<(), ModelError> {
    if ok {
        Ok(())
    } else {
        Err(ModelError::Requirement {
            field,
            expected: expected.to_string(),
            found: found.to_string(),
        })
    }
}

/// Checks the card alone against the caller's requirements (no graph involved).
pub fn check_card(card: &ModelCard, req: &Requirements) -> Result<(), ModelError> {
    require("role", card.role == req.role, req.role, card.role)?;
    let channels = req.role.channels();
    let n = channels.len();
    require(
        "inputs",
        card.input.channels.len() == n,
        n,
        card.input.channels.len(),
    )?;
    for (index, (expected, found)) in channels.iter().zip(&card.input.channels).enumerate() {
        if expected != found {
            return Err(ModelError::ChannelName {
                index,
                expected: (*expected).into(),
                found: found.clone(),
            });
        }
    }
    for (field, values) in [
        ("norm_mean", &card.input.mean),
        ("norm_std", &card.input.std),
    ] {
        require(
            field,
            values.len() == n,
            format!("{n} values"),
            format!("{} values", values.len()),
        )?;
        for (index, &value) in values.iter().enumerate() {
            let reason = if !value.is_finite() {
                "not finite"
            } else if field == "norm_std" && value <= 0.0 {
                "a standard deviation must be > 0"
            } else {
                continue;
            };
            return Err(ModelError::Statistic {
                field,
                index,
                value,
                reason,
            });
        }
    }
    require(
        "receptive_field",
        card.receptive_field == req.receptive_field,
        req.receptive_field,
        card.receptive_field,
    )?;
    // Periods are decimal literals like 0.01 in both places; a relative tolerance absorbs
    // their binary representation without accepting a different rate.
    require(
        "sample_period_s",
        card.sample_period_s.is_finite()
            && (card.sample_period_s - req.sample_period_s).abs() <= 1e-9 * req.sample_period_s,
        req.sample_period_s,
        card.sample_period_s,
    )?;
    let outputs = req.role.output_count();
    require(
        "outputs",
        card.outputs.len() == outputs,
        outputs,
        card.outputs.len(),
    )?;
    match (req.role, &card.prediction) {
        (Role::Stance, Prediction::Lead { lead_s }) => require(
            "lead_ms",
            lead_s.is_finite() && *lead_s >= 0.0,
            "a finite lead >= 0 ms",
            lead_s * 1e3,
        ),
        (Role::Swing, Prediction::Horizon { steps }) => require(
            "horizon_steps",
            *steps == osl_msgs::SWING_HORIZON,
            osl_msgs::SWING_HORIZON,
            steps,
        ),
        (role, p) => require(
            "lead_ms/horizon_steps",
            false,
            match role {
                Role::Stance => "lead",
                Role::Swing => "horizon",
            },
            match p {
                Prediction::Lead { .. } => "lead",
                Prediction::Horizon { .. } => "horizon",
            },
        ),
    }
}

fn describe_dims(shape: Option<&pb::TensorShapeProto>) -> Vec<Option<dimension::Value>> {
    shape.map_or_else(Vec::new, |s| {
        s.dim.iter().map(|d| d.value.clone()).collect()
    })
}

fn tensor_shape(v: &pb::ValueInfoProto) -> Option<&pb::TensorShapeProto> {
    match v.r#type.as_ref()?.value.as_ref()? {
        pb::type_proto::Value::TensorType(t) => t.shape.as_ref(),
    }
}

/// Compares a declared `[1, channels, time]` graph value with the card. Undeclared shapes are
/// left to the typed check after loading; declared ones must agree.
fn check_declared(
    v: &pb::ValueInfoProto,
    channels: usize,
    rank_field: &'static str,
    channel_field: &'static str,
) -> Result<(), ModelError> {
    let Some(shape) = tensor_shape(v) else {
        return Ok(());
    };
    let dims = describe_dims(Some(shape));
    if dims.len() != 3 {
        return Err(ModelError::Graph {
            field: rank_field,
            expected: "rank 3 [1, channels, time]".into(),
            found: format!("rank {}", dims.len()),
        });
    }
    if let Some(dimension::Value::DimValue(c)) = &dims[1]
        && *c != channels as i64
    {
        return Err(ModelError::Graph {
            field: channel_field,
            expected: channels.to_string(),
            found: c.to_string(),
        });
    }
    Ok(())
}

fn check_graph_io(proto: &pb::ModelProto, card: &ModelCard) -> Result<(), ModelError> {
    let graph = proto.graph.as_ref().ok_or_else(|| ModelError::Graph {
        field: "graph",
        expected: "a graph".into(),
        found: "none".into(),
    })?;
    // ONNX < IR 4 lists initializers among the inputs; only the others are fed by us.
    let inputs: Vec<_> = graph
        .input
        .iter()
        .filter(|i| !graph.initializer.iter().any(|t| t.name == i.name))
        .collect();
    if inputs.len() != 1 {
        return Err(ModelError::Graph {
            field: "graph.input",
            expected: "1 input".into(),
            found: format!("{} inputs", inputs.len()),
        });
    }
    if graph.output.len() != 1 {
        return Err(ModelError::Graph {
            field: "graph.output",
            expected: "1 output".into(),
            found: format!("{} outputs", graph.output.len()),
        });
    }
    check_declared(
        inputs[0],
        card.input.channels.len(),
        "graph.input.rank",
        "graph.input.shape[1]",
    )?;
    check_declared(
        &graph.output[0],
        card.outputs.len(),
        "graph.output.rank",
        "graph.output.shape[1]",
    )
}

/// The external data locations the graph's tensors (initializers and tensor attributes such as
/// `Constant` values) read, each once, sorted.
pub fn external_locations(proto: &pb::ModelProto) -> Vec<String> {
    fn location(t: &pb::TensorProto) -> Option<&str> {
        (t.data_location == Some(DataLocation::External as i32)).then(|| {
            t.external_data
                .iter()
                .find(|kv| kv.key == "location")
                .map_or("", |kv| kv.value.as_str())
        })
    }
    fn walk<'a>(g: &'a pb::GraphProto, out: &mut Vec<&'a str>) {
        out.extend(g.initializer.iter().filter_map(location));
        for a in g.node.iter().flat_map(|n| &n.attribute) {
            out.extend(a.t.iter().chain(&a.tensors).filter_map(location));
            for sub in a.g.iter().chain(&a.graphs) {
                walk(sub, out);
            }
        }
    }
    let mut found = Vec::new();
    if let Some(g) = &proto.graph {
        walk(g, &mut found);
    }
    let mut found: Vec<String> = found.into_iter().map(String::from).collect();
    found.sort();
    found.dedup();
    found
}

/// The external data files an ONNX file's graph reads ([`external_locations`]), from its bytes:
/// what a card for it must cover.
pub fn external_files(onnx: &[u8]) -> Result<Vec<String>, ModelError> {
    let proto = tract_onnx::onnx()
        .proto_model_for_read(&mut &onnx[..])
        .map_err(tract_err("parsing ONNX"))?;
    Ok(external_locations(&proto))
}

/// A location must be a plain relative file name below the model's directory, so a card can
/// never make the runtime read elsewhere.
fn check_location(file: &str) -> Result<(), ModelError> {
    let p = Path::new(file);
    if file.is_empty() || !p.components().all(|c| matches!(c, Component::Normal(_))) {
        return Err(ModelError::ExternalData {
            file: file.into(),
            reason: "must be a relative path inside the model's directory (no `..`, no root)"
                .into(),
        });
    }
    Ok(())
}

/// Checks that the card covers exactly the files the graph reads and that every file given
/// hashes to the card's value.
fn check_external(
    card: &ModelCard,
    proto: &pb::ModelProto,
    files: &BTreeMap<String, Vec<u8>>,
) -> Result<(), ModelError> {
    let read = external_locations(proto);
    for file in &read {
        check_location(file)?;
        if !card.external_data.iter().any(|d| &d.file == file) {
            return Err(ModelError::ExternalData {
                file: file.clone(),
                reason: "the graph reads it but the card's external_data does not cover it".into(),
            });
        }
    }
    for d in &card.external_data {
        check_location(&d.file)?;
        if !read.contains(&d.file) {
            return Err(ModelError::ExternalData {
                file: d.file.clone(),
                reason: "the card covers it but the graph reads no tensor from it".into(),
            });
        }
        let bytes = files.get(&d.file).ok_or_else(|| ModelError::ExternalData {
            file: d.file.clone(),
            reason: "not supplied with the model".into(),
        })?;
        let found = sha256_hex(bytes);
        if !found.eq_ignore_ascii_case(d.sha256.trim()) {
            return Err(ModelError::DataSha256 {
                file: d.file.clone(),
                card: d.sha256.clone(),
                found,
            });
        }
    }
    Ok(())
}

/// Serves external tensor data from the files whose hashes were checked, so what runs is what
/// was hashed (no second read from disk).
struct VerifiedData(BTreeMap<String, Vec<u8>>);

impl ModelDataResolver for VerifiedData {
    fn read_bytes_from_path(
        &self,
        _buf: &mut Vec<u8>,
        p: &Path,
        _offset: usize,
        _length: Option<usize>,
    ) -> TractResult<()> {
        Err(TractError::msg(format!(
            "external data is read from the card's verified files only, not {p:?}"
        )))
    }

    fn read_external(
        &self,
        buf: &mut Vec<u8>,
        _model_dir: &str,
        location: &str,
        offset: usize,
        length: Option<usize>,
    ) -> TractResult<()> {
        let data = self.0.get(location).ok_or_else(|| {
            TractError::msg(format!("external data {location:?} is not a verified file"))
        })?;
        let end = match length {
            Some(n) => offset.checked_add(n),
            None => Some(data.len()),
        };
        let bytes = end.and_then(|end| data.get(offset..end)).ok_or_else(|| {
            TractError::msg(format!(
                "external data {location:?}: offset {offset} length {length:?} is past its {} bytes",
                data.len()
            ))
        })?;
        buf.extend_from_slice(bytes);
        Ok(())
    }
}

/// The opset of the default domain, refused outside [`OPSETS`].
fn check_opset(proto: &pb::ModelProto) -> Result<(), ModelError> {
    let opset = proto
        .opset_import
        .iter()
        .find(|o| o.domain.is_empty() || o.domain == "ai.onnx")
        .map(|o| o.version);
    match opset {
        Some(v) if OPSETS.contains(&v) => Ok(()),
        found => Err(ModelError::Graph {
            field: "opset_import",
            expected: format!("an ONNX opset in {}..={}", OPSETS.start(), OPSETS.end()),
            found: found.map_or("none".into(), |v| v.to_string()),
        }),
    }
}

/// The name of the graph's time axis: the input's third dimension as the graph declares it
/// (PyTorch's exporters each name it their own way). A fixed length cannot stream and is
/// refused; an undeclared one gets [`DEFAULT_TIME_AXIS`].
fn time_axis(proto: &pb::ModelProto) -> Result<String, ModelError> {
    let graph = proto.graph.as_ref();
    let input = graph.and_then(|g| {
        g.input
            .iter()
            .find(|i| !g.initializer.iter().any(|t| t.name == i.name))
    });
    let dims = describe_dims(input.and_then(tensor_shape));
    match dims.get(2).cloned().flatten() {
        Some(dimension::Value::DimParam(name)) if !name.is_empty() => Ok(name),
        Some(dimension::Value::DimValue(n)) => Err(ModelError::Graph {
            field: "graph.input.shape[2]",
            expected: "a symbolic time axis (export with dynamic_axes or dynamic_shapes on it)"
                .into(),
            found: format!("a fixed length {n}"),
        }),
        _ => Ok(DEFAULT_TIME_AXIS.into()),
    }
}

enum Exec {
    Window {
        /// Spawned once so a tick does not build a new state (value table) per run.
        state: Box<TypedSimpleState>,
        /// `[1, C, receptive_field]` z-scored history, oldest first; the newest sample is
        /// the last column.
        window: Arc<Tensor>,
    },
    Streaming {
        state: Box<TypedSimpleState>,
        /// `[1, C, 1]`, rewritten in place every tick.
        input: Arc<Tensor>,
        /// A second state of the same plan (same weights, same code): [`Model::warm`] runs it
        /// so that the next real tick finds them in cache; its own history is never read.
        scratch: Box<TypedSimpleState>,
        /// A third state that follows the live one a few samples behind; see [`Twin`].
        twin: Twin,
    },
}

/// Samples the twin may fall behind the live state before it is given up until the next
/// [`Model::reset`] (it is only ever behind when warm ticks were skipped).
const TWIN_LAG_MAX: usize = 16;

/// A state with the live one's history, caught up on the samples it missed by the last warm
/// tick before a frame and then swapped in as the live state. Scratch ticks warm the weights
/// and tract's code, but not what belongs to the live state itself (its delay lines, value
/// table, tract's per-session packing buffers); a real tick of the state that then runs the
/// frame does (`cargo bench -p osl-infer --bench tick`, docs/results/bench-tick.txt). The swap
/// changes no output: both states ran the same plan on the same samples from the same start.
struct Twin {
    state: Box<TypedSimpleState>,
    /// `[1, C, 1]`: the sample the twin runs next.
    input: Arc<Tensor>,
    /// z-scored samples the twin has not run yet, a ring of `TWIN_LAG_MAX` rows of C.
    pending: Vec<f32>,
    /// Ring row of the oldest pending sample.
    first: usize,
    /// Pending samples (how far the twin is behind the live state).
    lag: usize,
    /// Fell more than `TWIN_LAG_MAX` behind, or a run of it failed: never swapped in.
    lost: bool,
    /// Times it was swapped in.
    swaps: u64,
}

impl Twin {
    fn new(plan: &Arc<TypedSimplePlan>, c: usize) -> Result<Self, ModelError> {
        Ok(Twin {
            state: Box::new(plan.spawn().map_err(tract_err("spawning the state"))?),
            input: Arc::new(
                Tensor::zero::<f32>(&[1, c, 1]).map_err(tract_err("allocating the input"))?,
            ),
            pending: vec![0.0; TWIN_LAG_MAX * c],
            first: 0,
            lag: 0,
            lost: false,
            swaps: 0,
        })
    }

    /// Records the sample the live state has just been given.
    fn follow(&mut self, z: impl Fn(usize) -> f32) {
        if self.lost {
            return;
        }
        if self.lag == TWIN_LAG_MAX {
            self.lost = true;
            return;
        }
        let c = self.pending.len() / TWIN_LAG_MAX;
        let row = (self.first + self.lag) % TWIN_LAG_MAX;
        for (i, v) in self.pending[row * c..(row + 1) * c].iter_mut().enumerate() {
            *v = z(i);
        }
        self.lag += 1;
    }

    /// Runs the oldest pending sample.
    fn catch_up_one(&mut self) -> Result<(), ModelError> {
        let c = self.pending.len() / TWIN_LAG_MAX;
        {
            let mut view = Arc::make_mut(&mut self.input)
                .to_plain_array_view_mut::<f32>()
                .map_err(tract_err("twin input"))?;
            let row = &self.pending[self.first * c..(self.first + 1) * c];
            for (v, p) in view.iter_mut().zip(row) {
                *v = *p;
            }
        }
        self.first = (self.first + 1) % TWIN_LAG_MAX;
        self.lag -= 1;
        let r = self
            .state
            .run(tvec!(TValue::from_const(self.input.clone())));
        if r.is_err() {
            self.lost = true;
        }
        r.map(drop).map_err(tract_err("running the twin's pulse"))
    }
}

/// A loaded, contract-checked model with its execution state.
pub struct Model {
    card: ModelCard,
    mode: ExecMode,
    exec: Exec,
    /// `1 / std` per channel, precomputed so a tick multiplies instead of divides.
    inv_std: Vec<f32>,
    output: Vec<f32>,
    seen: u64,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("role", &self.card.role)
            .field("mode", &self.mode)
            .field("samples_seen", &self.seen)
            .finish_non_exhaustive()
    }
}

impl Model {
    /// Reads the ONNX file, its card and the external data files the card names (beside the
    /// `.onnx`), and loads them with [`Model::from_parts`].
    pub fn load(
        onnx_path: &Path,
        card_path: &Path,
        req: &Requirements,
        mode: ExecMode,
    ) -> Result<Self, ModelError> {
        let read = |path: &Path| {
            std::fs::read(path).map_err(|source| ModelError::Io {
                path: path.display().to_string(),
                source,
            })
        };
        let bytes = read(onnx_path)?;
        let card = ModelCard::read(card_path)?;
        let dir = onnx_path.parent().unwrap_or(Path::new(""));
        let mut files = BTreeMap::new();
        for d in &card.external_data {
            check_location(&d.file)?;
            files.insert(d.file.clone(), read(&dir.join(&d.file))?);
        }
        Self::from_parts(&bytes, files, card, req, mode)
    }

    /// [`Model::from_parts`] for a model whose weights are all inside the `.onnx`.
    pub fn from_bytes(
        onnx: &[u8],
        card: ModelCard,
        req: &Requirements,
        mode: ExecMode,
    ) -> Result<Self, ModelError> {
        Self::from_parts(onnx, BTreeMap::new(), card, req, mode)
    }

    /// Checks the ONNX bytes, its external data `files` (location → bytes) and the card
    /// against each other and against `req`, then prepares the plan for `mode`. Refuses, before
    /// anything runs, any disagreement: hashes (of the `.onnx` and of every data file), the
    /// files the card covers against those the graph reads, opset, role, channel names and
    /// count, statistics, receptive field, sample period, output count, prediction kind,
    /// declared or inferred graph input/output shapes, a fixed time axis, and a graph that does
    /// not stream causally.
    pub fn from_parts(
        onnx: &[u8],
        files: BTreeMap<String, Vec<u8>>,
        card: ModelCard,
        req: &Requirements,
        mode: ExecMode,
    ) -> Result<Self, ModelError> {
        let file = sha256_hex(onnx);
        if !file.eq_ignore_ascii_case(card.onnx_sha256.trim()) {
            return Err(ModelError::Sha256 {
                card: card.onnx_sha256.clone(),
                file,
            });
        }
        check_card(&card, req)?;
        let mut framework = tract_onnx::onnx();
        let proto = framework
            .proto_model_for_read(&mut &onnx[..])
            .map_err(tract_err("parsing ONNX"))?;
        check_external(&card, &proto, &files)?;
        check_opset(&proto)?;
        check_graph_io(&proto, &card)?;
        let time_name = time_axis(&proto)?;
        // Shape annotations on intermediate values (the dynamo exporter puts one on every
        // value, some as sympy expressions) are hints; what counts is what tract infers from
        // the operators, checked below.
        framework.ignore_value_info = true;
        framework.provider = Arc::new(VerifiedData(files));
        // The directory is never read (the resolver serves the verified bytes), but tract
        // only resolves external data when one is given.
        let parsed = framework
            .parse(&proto, Some(""))
            .map_err(tract_err("loading ONNX"))?;
        if !parsed.unresolved_inputs.is_empty() {
            return Err(ModelError::Graph {
                field: "graph.node.input",
                expected: "every node input produced by a node, an initializer or the input".into(),
                found: format!("unresolved {:?}", parsed.unresolved_inputs),
            });
        }
        let model = parsed.model;

        let c = card.input.channels.len();
        let o = card.outputs.len();
        let sym_model = model.clone();
        let time = sym_model.symbols.sym(&time_name);
        let typed = sym_model
            .with_input_fact(0, f32::fact(dims!(1, c, time)).into())
            .and_then(|m| m.into_typed())
            .and_then(|m| m.into_decluttered())
            .map_err(tract_err("typing the graph with input [1, C, time]"))?;
        // The declared output shape may be absent or lie; what counts is what the graph
        // computes. Requiring the time axis through also refuses "last step only" graphs,
        // which cannot stream.
        let out_fact = typed
            .output_fact(0)
            .map_err(tract_err("reading output fact"))?;
        let expected: TVec<TDim> = tvec![1.to_dim(), o.to_dim(), time.to_dim()];
        if out_fact.shape.to_tvec() != expected {
            return Err(ModelError::Graph {
                field: "graph.output.shape (inferred)",
                expected: format!("{expected:?}"),
                found: format!("{:?}", out_fact.shape),
            });
        }

        let rf = card.receptive_field;
        let exec = match mode {
            ExecMode::FullWindow => {
                let plan = model
                    .with_input_fact(0, f32::fact([1, c, rf]).into())
                    .and_then(|m| m.into_optimized())
                    .and_then(|m| m.into_runnable())
                    .map_err(tract_err("optimising the full-window model"))?;
                let state = Box::new(plan.spawn().map_err(tract_err("spawning the state"))?);
                let window = Arc::new(
                    Tensor::zero::<f32>(&[1, c, rf]).map_err(tract_err("allocating the window"))?,
                );
                Exec::Window { state, window }
            }
            ExecMode::Streaming => {
                let pulsed = PulsedModel::new(&typed, time, &1.to_dim())
                    .map_err(tract_err("pulsifying at pulse 1"))?;
                let delay = pulsed
                    .output_fact(0)
                    .map_err(tract_err("reading pulsed output fact"))?
                    .stream
                    .as_ref()
                    .map(|s| s.delay);
                // A causal TCN pulsifies with no latency; any delay means the graph is not
                // the causal network the card describes, and outputs would lag by that much.
                if delay != Some(0) {
                    return Err(ModelError::Graph {
                        field: "graph (streaming delay)",
                        expected: "a causal graph with stream delay 0".into(),
                        found: format!("delay {delay:?}"),
                    });
                }
                let plan = pulsed
                    .into_typed()
                    .and_then(|m| m.into_optimized())
                    .and_then(|m| m.into_runnable())
                    .map_err(tract_err("optimising the pulsed model"))?;
                let state = Box::new(plan.spawn().map_err(tract_err("spawning the state"))?);
                let scratch = Box::new(plan.spawn().map_err(tract_err("spawning the state"))?);
                let input = Arc::new(
                    Tensor::zero::<f32>(&[1, c, 1]).map_err(tract_err("allocating the input"))?,
                );
                let twin = Twin::new(&plan, c)?;
                Exec::Streaming {
                    state,
                    input,
                    scratch,
                    twin,
                }
            }
        };
        let inv_std = card.input.std.iter().map(|s| 1.0 / s).collect();
        Ok(Self {
            output: vec![0.0; o],
            card,
            mode,
            exec,
            inv_std,
            seen: 0,
        })
    }

    /// The card the model was loaded with.
    pub fn card(&self) -> &ModelCard {
        &self.card
    }

    /// The execution mode.
    pub fn mode(&self) -> ExecMode {
        self.mode
    }

    /// Samples fed since loading or the last [`Model::reset`].
    pub fn samples_seen(&self) -> u64 {
        self.seen
    }

    /// Whether a full receptive field of real samples has been seen. Before that the two
    /// modes differ: the window treats the missing past as zero-valued (mean) *inputs*, the
    /// stream as zero *activations* in every layer; from then on they agree.
    pub fn is_warm(&self) -> bool {
        self.seen >= self.card.receptive_field as u64
    }

    /// How many of the latest samples the outputs depend on, measured on the streaming plan:
    /// a run from rest (every channel at its mean) against runs whose first sample alone is
    /// pushed three standard deviations away, with random signs per channel; the last step at
    /// which any output differs, plus one. `None` when outputs still differ after `max` steps
    /// (the graph does not forget, e.g. a recurrence). Leaves the model reset; allocates.
    ///
    /// Only the streaming plan can show a dependence longer than the card says (the window
    /// is the card's length by construction), so the full-window plan is refused.
    pub fn measured_receptive_field(&mut self, max: usize) -> Result<Option<usize>, ModelError> {
        if self.mode != ExecMode::Streaming {
            return Err(ModelError::Graph {
                field: "receptive_field",
                expected: "a streaming plan to measure it on".into(),
                found: format!("{:?}", self.mode),
            });
        }
        let mean = self.card.input.mean.clone();
        let std = self.card.input.std.clone();
        let mut run = |first: &[f32]| -> Result<Vec<Vec<f32>>, ModelError> {
            self.reset()?;
            let mut out = Vec::with_capacity(max);
            out.push(self.step(first)?.to_vec());
            for _ in 1..max {
                out.push(self.step(&mean)?.to_vec());
            }
            Ok(out)
        };
        let rest = run(&mean)?;
        let mut last = None;
        // Several sign patterns, so that a path a ReLU closes for one is open for another.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x9e37_79b9_7f4a_7c15);
        for _ in 0..8 {
            let kick: Vec<f32> = mean
                .iter()
                .zip(&std)
                .map(|(m, s)| {
                    if rng.random::<bool>() {
                        m + 3.0 * s
                    } else {
                        m - 3.0 * s
                    }
                })
                .collect();
            let kicked = run(&kick)?;
            if let Some(t) = (0..max).rev().find(|&t| kicked[t] != rest[t]) {
                last = last.max(Some(t));
            }
        }
        self.reset()?;
        Ok(match last {
            Some(t) if t + 1 >= max => None,
            Some(t) => Some(t + 1),
            None => Some(0),
        })
    }

    /// Forgets all history (e.g. on re-arming). Streaming mode spawns a new state, which
    /// allocates; do it outside the control loop's hot path.
    pub fn reset(&mut self) -> Result<(), ModelError> {
        match &mut self.exec {
            Exec::Window { window, .. } => {
                Arc::make_mut(window)
                    .to_plain_array_view_mut::<f32>()
                    .map_err(tract_err("window"))?
                    .fill(0.0);
            }
            Exec::Streaming { state, twin, .. } => {
                let plan = state.plan().clone();
                **state = plan.spawn().map_err(tract_err("spawning the state"))?;
                *twin = Twin::new(&plan, self.inv_std.len())?;
            }
        }
        self.seen = 0;
        Ok(())
    }

    /// One warm tick, run shortly before the next sample is due so that its tick finds what it
    /// needs in cache (docs/architecture.md §2: infer runs `[[process]].wait.warm_ticks` of them
    /// when its poll window opens). The model's history and outputs are untouched, bit for bit.
    ///
    /// A tick that is not the `last` one runs the plan on a scratch state with the last input
    /// (weights and tract's code), unless the twin is more than one sample behind, in which
    /// case it catches the twin up by one. The `last` one catches the twin up on the sample it
    /// missed and swaps it in as the live state, so the state that runs the next sample has
    /// just run. A no-op in full-window mode (one tick there is the whole cost, and it has no
    /// state to spare).
    pub fn warm(&mut self, last: bool) -> Result<(), ModelError> {
        let Exec::Streaming {
            state,
            input,
            scratch,
            twin,
        } = &mut self.exec
        else {
            return Ok(());
        };
        if !twin.lost && (twin.lag > 1 || (last && twin.lag == 1)) {
            twin.catch_up_one()?;
            if twin.lag == 0 {
                std::mem::swap(state, &mut twin.state);
                twin.swaps += 1;
            }
            return Ok(());
        }
        scratch
            .run(tvec!(TValue::from_const(input.clone())))
            .map_err(tract_err("running the scratch pulse"))?;
        Ok(())
    }

    /// Whether the twin still follows the live state ([`Model::warm`]); false once warm ticks
    /// were skipped for more than a few samples in a row, until [`Model::reset`].
    pub fn twin_follows(&self) -> bool {
        matches!(&self.exec, Exec::Streaming { twin, .. } if !twin.lost)
    }

    /// Times [`Model::warm`] swapped the twin in as the live state since loading (0 in
    /// full-window mode); a reset starts a new twin at 0.
    pub fn twin_swaps(&self) -> u64 {
        match &self.exec {
            Exec::Streaming { twin, .. } => twin.swaps,
            Exec::Window { .. } => 0,
        }
    }

    /// Test only: the twin forgets its oldest pending sample, as a bug would.
    #[cfg(test)]
    pub(crate) fn drop_twin_sample_for_test(&mut self) {
        if let Exec::Streaming { twin, .. } = &mut self.exec
            && twin.lag > 0
        {
            twin.first = (twin.first + 1) % TWIN_LAG_MAX;
            twin.lag -= 1;
        }
    }

    /// Feeds one raw sample (SI units, card channel order), z-scores it and returns the
    /// model's outputs for that time step, in card output order.
    ///
    /// A sample of the wrong length or with a non-finite value is refused before it touches
    /// the history, because one NaN in the delay lines would poison the next
    /// `receptive_field` outputs.
    ///
    /// Allocation: the input tensor is reused (written in place once tract has dropped its
    /// reference to it). tract itself still allocates inside `run`: every op's output tensor,
    /// the per-turn value table, and the returned output tensor.
    pub fn step(&mut self, sample: &[f32]) -> Result<&[f32], ModelError> {
        let c = self.inv_std.len();
        if sample.len() != c {
            return Err(ModelError::SampleLength {
                got: sample.len(),
                channels: c,
            });
        }
        if let Some(channel) = sample.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::SampleNotFinite { channel });
        }
        let mean = &self.card.input.mean;
        let inv_std = &self.inv_std;
        let z = |i: usize| (sample[i] - mean[i]) * inv_std[i];
        let outputs = match &mut self.exec {
            Exec::Window { state, window } => {
                {
                    // make_mut only copies if tract still holds the previous turn's Arc,
                    // which it does not after `run` returns.
                    let mut view = Arc::make_mut(window)
                        .to_plain_array_view_mut::<f32>()
                        .map_err(tract_err("window"))?;
                    // Tensors tract allocates are always contiguous, row-major.
                    let data = view
                        .as_slice_mut()
                        .expect("a freshly allocated tensor is contiguous");
                    let rf = data.len() / c;
                    for (i, row) in data.chunks_exact_mut(rf).enumerate() {
                        row.copy_within(1.., 0);
                        row[rf - 1] = z(i);
                    }
                }
                state
                    .run(tvec!(TValue::from_const(window.clone())))
                    .map_err(tract_err("running the window"))?
            }
            Exec::Streaming {
                state, input, twin, ..
            } => {
                {
                    let mut view = Arc::make_mut(input)
                        .to_plain_array_view_mut::<f32>()
                        .map_err(tract_err("input"))?;
                    for (i, v) in view.iter_mut().enumerate() {
                        *v = z(i);
                    }
                }
                twin.follow(z);
                state
                    .run(tvec!(TValue::from_const(input.clone())))
                    .map_err(tract_err("running one pulse"))?
            }
        };
        let out = outputs[0]
            .to_plain_array_view::<f32>()
            .map_err(tract_err("reading the output"))?;
        let shape = out.shape();
        let last = shape[2] - 1;
        for (o, dst) in self.output.iter_mut().enumerate() {
            *dst = out[[0, o, last]];
        }
        self.seen += 1;
        if let Some(output) = self.output.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::OutputNotFinite { output });
        }
        Ok(&self.output)
    }
}
