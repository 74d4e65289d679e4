//! Writes a [`TcnWeights`] network as ONNX bytes with the node structure `torch.onnx.export`
//! produces for locuslab's `TemporalConvNet` followed by a 1×1 `Conv1d` head.
//!
//! Per residual block: `Conv(pads=[p, p], dilations=[d])` → `Slice(starts=[0], ends=[-p],
//! axes=[2])` (PyTorch's `Chomp1d`, `x[:, :, :-p]`) → `Relu` → the same again → `Add` with the
//! residual (a 1×1 `Conv` when channel counts differ) → `Relu`. Dropout is an identity at
//! inference and export drops it. Weight normalisation is folded into plain `Conv` weights
//! ([`crate::Conv1dWeights::from_weight_norm`]), as export does after evaluating the
//! reparametrisation. The chomp uses a *negative* end so the graph stays valid for a symbolic
//! time length (tract rejects `ends = i64::MAX`-style slices at run time with a symbolic length).
//!
//! Input `input: f32[1, C, time]`, output `output: f32[1, O, time]` with `time` a symbolic
//! (`dim_param`) axis, so one file serves both the 187-sample window and pulse-1 streaming.

use prost::Message;
use tract_onnx::pb;
use tract_onnx::pb::attribute_proto::AttributeType;
use tract_onnx::pb::tensor_proto::DataType;
use tract_onnx::pb::tensor_shape_proto::{Dimension, dimension};

use crate::weights::{Conv1dWeights, TcnWeights, WeightsError};

/// Name of the graph input.
pub const INPUT_NAME: &str = "input";
/// Name of the graph output.
pub const OUTPUT_NAME: &str = "output";
/// Name of the symbolic time axis (`dim_param`) of input and output.
pub const TIME_AXIS: &str = "time";
/// Opset of the written model (the `torch.onnx.export` default since PyTorch 2.0).
pub const OPSET: i64 = 17;

/// Serialises the network as ONNX bytes (see the module docs for the structure).
pub fn tcn_onnx_bytes(weights: &TcnWeights) -> Result<Vec<u8>, WeightsError> {
    Ok(tcn_model_proto(weights)?.encode_to_vec())
}

/// Builds the ONNX `ModelProto` for the network without serialising it.
pub fn tcn_model_proto(weights: &TcnWeights) -> Result<pb::ModelProto, WeightsError> {
    weights.validate()?;
    let mut g = GraphBuilder::default();
    let mut x = INPUT_NAME.to_string();
    for (i, block) in weights.blocks.iter().enumerate() {
        let scope = format!("/network/network.{i}");
        let params = format!("network.{i}");
        let d = block.dilation;
        let h = g.causal_conv(
            &format!("{scope}/conv1"),
            &format!("{params}.conv1"),
            &x,
            &block.conv1,
            d,
        );
        let h = g.relu(&format!("{scope}/relu1/Relu"), &h);
        let h = g.causal_conv(
            &format!("{scope}/conv2"),
            &format!("{params}.conv2"),
            &h,
            &block.conv2,
            d,
        );
        let h = g.relu(&format!("{scope}/relu2/Relu"), &h);
        let res = match &block.downsample {
            Some(ds) => g.conv(
                &format!("{scope}/downsample/Conv"),
                &format!("{params}.downsample"),
                &x,
                ds,
                1,
                0,
            ),
            None => x.clone(),
        };
        let sum = g.node("Add", &format!("{scope}/Add"), vec![h, res], vec![]);
        x = g.relu(&format!("{scope}/relu/Relu"), &sum);
    }
    g.conv("/head/Conv", "head", &x, &weights.head, 1, 0);
    // Rename the head's output to the graph output name instead of adding an Identity node,
    // which is what exporters do for the last node too.
    if let Some(last) = g.nodes.last_mut() {
        last.output = vec![OUTPUT_NAME.to_string()];
    }

    let graph = pb::GraphProto {
        name: "main_graph".into(),
        node: g.nodes,
        initializer: g.initializers,
        input: vec![value_info(INPUT_NAME, weights.in_ch())],
        output: vec![value_info(OUTPUT_NAME, weights.out_ch())],
        ..Default::default()
    };
    Ok(pb::ModelProto {
        ir_version: 8,
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        producer_name: "osl-model".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        graph: Some(graph),
        ..Default::default()
    })
}

/// `f32[1, channels, time]`: the checker needs declared output shapes, and the loader compares
/// the channel dimension against the card.
fn value_info(name: &str, channels: usize) -> pb::ValueInfoProto {
    let dims = [
        dimension::Value::DimValue(1),
        dimension::Value::DimValue(channels as i64),
        dimension::Value::DimParam(TIME_AXIS.into()),
    ];
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: DataType::Float as i32,
                shape: Some(pb::TensorShapeProto {
                    dim: dims
                        .into_iter()
                        .map(|v| Dimension {
                            value: Some(v),
                            ..Default::default()
                        })
                        .collect(),
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn ints(name: &str, values: Vec<i64>) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints: values,
        ..Default::default()
    }
}

fn int(name: &str, value: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: AttributeType::Int as i32,
        i: value,
        ..Default::default()
    }
}

#[derive(Default)]
struct GraphBuilder {
    nodes: Vec<pb::NodeProto>,
    initializers: Vec<pb::TensorProto>,
}

impl GraphBuilder {
    /// Adds a node whose single output is named after the node, as the PyTorch exporter does.
    fn node(
        &mut self,
        op: &str,
        name: &str,
        inputs: Vec<String>,
        attribute: Vec<pb::AttributeProto>,
    ) -> String {
        let out = format!("{name}_output_0");
        self.nodes.push(pb::NodeProto {
            input: inputs,
            output: vec![out.clone()],
            name: name.into(),
            op_type: op.into(),
            attribute,
            ..Default::default()
        });
        out
    }

    fn relu(&mut self, name: &str, x: &str) -> String {
        self.node("Relu", name, vec![x.into()], vec![])
    }

    fn f32_init(&mut self, name: &str, dims: Vec<i64>, data: &[f32]) -> String {
        self.initializers.push(pb::TensorProto {
            name: name.into(),
            dims,
            data_type: DataType::Float as i32,
            float_data: data.to_vec(),
            ..Default::default()
        });
        name.into()
    }

    fn i64_init(&mut self, name: &str, data: Vec<i64>) -> String {
        self.initializers.push(pb::TensorProto {
            name: name.into(),
            dims: vec![data.len() as i64],
            data_type: DataType::Int64 as i32,
            int64_data: data,
            ..Default::default()
        });
        name.into()
    }

    /// `Conv` with symmetric padding `pad` on the time axis (PyTorch `Conv1d(padding=pad)`).
    fn conv(
        &mut self,
        name: &str,
        params: &str,
        x: &str,
        w: &Conv1dWeights,
        dilation: usize,
        pad: usize,
    ) -> String {
        let weight = self.f32_init(
            &format!("{params}.weight"),
            vec![w.out_ch as i64, w.in_ch as i64, w.kernel as i64],
            &w.weight,
        );
        let bias = self.f32_init(&format!("{params}.bias"), vec![w.out_ch as i64], &w.bias);
        self.node(
            "Conv",
            name,
            vec![x.into(), weight, bias],
            vec![
                ints("dilations", vec![dilation as i64]),
                int("group", 1),
                ints("kernel_shape", vec![w.kernel as i64]),
                ints("pads", vec![pad as i64, pad as i64]),
                ints("strides", vec![1]),
            ],
        )
    }

    /// PyTorch's `Conv1d(padding=(k-1)d)` + `Chomp1d((k-1)d)`: pads both ends, then drops the
    /// last `(k-1)d` steps, leaving a causal convolution of the same length as its input.
    fn causal_conv(
        &mut self,
        scope: &str,
        params: &str,
        x: &str,
        w: &Conv1dWeights,
        dilation: usize,
    ) -> String {
        let pad = (w.kernel - 1) * dilation;
        let y = self.conv(&format!("{scope}/Conv"), params, x, w, dilation, pad);
        if pad == 0 {
            return y;
        }
        let chomp = format!("{scope}/chomp/Slice");
        let starts = self.i64_init(&format!("{chomp}.starts"), vec![0]);
        let ends = self.i64_init(&format!("{chomp}.ends"), vec![-(pad as i64)]);
        let axes = self.i64_init(&format!("{chomp}.axes"), vec![2]);
        let steps = self.i64_init(&format!("{chomp}.steps"), vec![1]);
        self.node("Slice", &chomp, vec![y, starts, ends, axes, steps], vec![])
    }
}
