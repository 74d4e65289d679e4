//! Reads a [`TcnWeights`] network back from ONNX bytes written in the structure of
//! [`crate::onnx`], so that an analysis in another framework (integrated gradients in burn) can
//! run on exactly the weights of the deployed file rather than on a training checkpoint that may
//! have drifted from it.
//!
//! The weights are rebuilt from the initializers (`network.{i}.conv1.weight`, …, `head.bias`)
//! and the `dilations` of the `Conv` nodes that consume them. The whole graph is then compared
//! with the one [`crate::onnx::tcn_model_proto`] writes for those weights, node by node and
//! including the chomp `Slice` constants: a file that merely carries initializers of the right
//! names but computes something else (an extra node, another chomp, a missing ReLU) is refused
//! instead of being silently mis-read.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use prost::Message;
use tract_onnx::pb;
use tract_onnx::pb::tensor_proto::DataType;

use crate::onnx::{INPUT_NAME, OUTPUT_NAME, tcn_model_proto};
use crate::weights::{BlockWeights, Conv1dWeights, TcnWeights, WeightsError};

/// Why ONNX bytes do not hold a TCN in the structure [`crate::onnx`] writes.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OnnxReadError {
    /// The bytes are not a protobuf `ModelProto` (truncated, or another kind of file).
    #[error("not an ONNX ModelProto: {0}")]
    Decode(String),
    /// The model has no graph.
    #[error("the ONNX model has no graph")]
    NoGraph,
    /// An initializer the structure needs is absent.
    #[error("missing initializer `{0}`")]
    MissingInitializer(String),
    /// An initializer has the wrong shape.
    #[error("initializer `{name}`: expected shape {expected}, found {found:?}")]
    Shape {
        /// Initializer name.
        name: String,
        /// The shape the structure needs (`k` stands for any kernel size).
        expected: String,
        /// The `dims` in the file.
        found: Vec<i64>,
    },
    /// An initializer has the wrong element type or no usable data.
    #[error("initializer `{name}`: {reason}")]
    Data {
        /// Initializer name.
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// No `Conv` node consumes a weight initializer, or its attributes are unusable.
    #[error("conv of `{weight}`: {reason}")]
    Conv {
        /// The weight initializer the node should consume.
        weight: String,
        /// What is wrong.
        reason: String,
    },
    /// The weights read are not a valid TCN.
    #[error("weights read from the ONNX are invalid: {0}")]
    Weights(#[from] WeightsError),
    /// The graph differs from the one written for the weights it holds.
    #[error("graph differs from the TCN structure at {at}: expected {expected}, found {found}")]
    Structure {
        /// Where (a node index and name, an initializer name, or the graph inputs/outputs).
        at: String,
        /// What the writer emits there.
        expected: String,
        /// What the file has there.
        found: String,
    },
}

/// Decodes ONNX bytes written by [`crate::tcn_onnx_bytes`] (or any file with that exact
/// structure) back into the weights they hold. Round trips exactly: the values are the stored
/// `f32`s, and the graph is checked to be the one the writer emits for them.
pub fn read_tcn_weights(bytes: &[u8]) -> Result<TcnWeights, OnnxReadError> {
    let model = pb::ModelProto::decode(bytes).map_err(|e| OnnxReadError::Decode(e.to_string()))?;
    let graph = model.graph.as_ref().ok_or(OnnxReadError::NoGraph)?;
    let inits: BTreeMap<&str, &pb::TensorProto> = graph
        .initializer
        .iter()
        .map(|t| (t.name.as_str(), t))
        .collect();
    let reader = Reader {
        graph,
        inits: &inits,
    };

    let mut blocks = Vec::new();
    let mut ch: Option<usize> = None;
    while inits.contains_key(format!("network.{}.conv1.weight", blocks.len()).as_str()) {
        let i = blocks.len();
        let p = format!("network.{i}");
        let conv1 = reader.conv(&format!("{p}.conv1"), ch, None, None)?;
        let n_in = conv1.in_ch;
        let filters = conv1.out_ch;
        let conv2 = reader.conv(&format!("{p}.conv2"), Some(filters), Some(filters), None)?;
        let d1 = reader.dilation(&format!("{p}.conv1.weight"))?;
        let d2 = reader.dilation(&format!("{p}.conv2.weight"))?;
        if d1 != d2 {
            return Err(OnnxReadError::Conv {
                weight: format!("{p}.conv2.weight"),
                reason: format!("dilation {d2} differs from conv1's {d1}"),
            });
        }
        let ds_name = format!("{p}.downsample");
        let downsample = if inits.contains_key(format!("{ds_name}.weight").as_str()) {
            Some(reader.conv(&ds_name, Some(n_in), Some(filters), Some(1))?)
        } else {
            None
        };
        blocks.push(BlockWeights {
            dilation: d1,
            conv1,
            conv2,
            downsample,
        });
        ch = Some(filters);
    }
    if blocks.is_empty() {
        return Err(OnnxReadError::MissingInitializer(
            "network.0.conv1.weight".into(),
        ));
    }
    let head = reader.conv("head", ch, None, Some(1))?;
    let weights = TcnWeights { blocks, head };
    weights.validate()?;
    check_structure(&model, &weights)?;
    Ok(weights)
}

struct Reader<'a> {
    graph: &'a pb::GraphProto,
    inits: &'a BTreeMap<&'a str, &'a pb::TensorProto>,
}

impl Reader<'_> {
    fn init(&self, name: &str) -> Result<&pb::TensorProto, OnnxReadError> {
        self.inits
            .get(name)
            .copied()
            .ok_or_else(|| OnnxReadError::MissingInitializer(name.into()))
    }

    /// `{params}.weight` `[out, in, k]` and `{params}.bias` `[out]`; `None` leaves a dimension
    /// free, a `Some` must match.
    fn conv(
        &self,
        params: &str,
        in_ch: Option<usize>,
        out_ch: Option<usize>,
        kernel: Option<usize>,
    ) -> Result<Conv1dWeights, OnnxReadError> {
        let wname = format!("{params}.weight");
        let w = self.init(&wname)?;
        let dim = |d: Option<usize>, free: &str| d.map_or(free.to_string(), |v| v.to_string());
        let expected = format!(
            "[{}, {}, {}]",
            dim(out_ch, "out"),
            dim(in_ch, "in"),
            dim(kernel, "k")
        );
        let shape_err = || OnnxReadError::Shape {
            name: wname.clone(),
            expected: expected.clone(),
            found: w.dims.clone(),
        };
        let dims: Vec<usize> = w
            .dims
            .iter()
            .map(|&d| usize::try_from(d).ok().filter(|&d| d > 0))
            .collect::<Option<_>>()
            .ok_or_else(shape_err)?;
        let [o, i, k] = dims[..] else {
            return Err(shape_err());
        };
        let matches = |want: Option<usize>, got: usize| want.is_none_or(|v| v == got);
        if !(matches(out_ch, o) && matches(in_ch, i) && matches(kernel, k)) {
            return Err(shape_err());
        }
        let weight = f32_data(w, &wname)?;
        let bname = format!("{params}.bias");
        let b = self.init(&bname)?;
        if b.dims != [o as i64] {
            return Err(OnnxReadError::Shape {
                name: bname,
                expected: format!("[{o}]"),
                found: b.dims.clone(),
            });
        }
        let bias = f32_data(b, &bname)?;
        Ok(Conv1dWeights {
            out_ch: o,
            in_ch: i,
            kernel: k,
            weight,
            bias,
        })
    }

    /// The `dilations` of the `Conv` node whose weight input is `weight` (1 when absent, the
    /// ONNX default).
    fn dilation(&self, weight: &str) -> Result<usize, OnnxReadError> {
        let err = |reason: String| OnnxReadError::Conv {
            weight: weight.into(),
            reason,
        };
        let node = self
            .graph
            .node
            .iter()
            .find(|n| n.op_type == "Conv" && n.input.get(1).is_some_and(|i| i == weight))
            .ok_or_else(|| err("no Conv node takes it as its weight".into()))?;
        match node.attribute.iter().find(|a| a.name == "dilations") {
            None => Ok(1),
            Some(a) => match a.ints[..] {
                [d] if d > 0 => usize::try_from(d).map_err(|_| err(format!("dilation {d}"))),
                _ => Err(err(format!(
                    "node `{}`: dilations {:?}, expected one positive value",
                    node.name, a.ints
                ))),
            },
        }
    }
}

/// The values of a float initializer, from `float_data` (our writer) or little-endian
/// `raw_data` (what PyTorch writes), with the element count its `dims` need.
fn f32_data(t: &pb::TensorProto, name: &str) -> Result<Vec<f32>, OnnxReadError> {
    let err = |reason: String| OnnxReadError::Data {
        name: name.into(),
        reason,
    };
    if t.data_type != DataType::Float as i32 {
        return Err(err(format!(
            "element type {} ({:?}), expected FLOAT",
            t.data_type,
            DataType::try_from(t.data_type).ok()
        )));
    }
    if !t.external_data.is_empty() {
        return Err(err("external data is not supported".into()));
    }
    let values: Vec<f32> = if !t.float_data.is_empty() {
        t.float_data.clone()
    } else {
        if !t.raw_data.len().is_multiple_of(4) {
            return Err(err(format!(
                "raw_data of {} bytes is not a whole number of f32",
                t.raw_data.len()
            )));
        }
        t.raw_data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    let expected = t
        .dims
        .iter()
        .try_fold(1usize, |acc, &d| {
            usize::try_from(d).ok().and_then(|d| acc.checked_mul(d))
        })
        .ok_or_else(|| err(format!("dims {:?} do not give an element count", t.dims)))?;
    if values.len() != expected {
        return Err(err(format!(
            "{} elements, dims {:?} need {expected}",
            values.len(),
            t.dims
        )));
    }
    Ok(values)
}

/// Compares the file with the one the writer emits for `weights`: the same operator set (an op's
/// semantics depend on it), the same nodes in the same order (ops, wiring, attributes), the same
/// initializer names, the same integer constants (the chomp `Slice` parameters), and the same
/// graph input and output names.
fn check_structure(model: &pb::ModelProto, weights: &TcnWeights) -> Result<(), OnnxReadError> {
    let graph = model.graph.as_ref().ok_or(OnnxReadError::NoGraph)?;
    let written = tcn_model_proto(weights)?;
    let opsets = |m: &pb::ModelProto| {
        m.opset_import
            .iter()
            .map(|o| format!("{:?}:{}", o.domain, o.version))
            .collect::<Vec<_>>()
    };
    if opsets(model) != opsets(&written) {
        return Err(OnnxReadError::Structure {
            at: "opset_import".into(),
            expected: format!("{:?}", opsets(&written)),
            found: format!("{:?}", opsets(model)),
        });
    }
    let want = written
        .graph
        .as_ref()
        .ok_or(OnnxReadError::NoGraph)?
        .clone();
    let n = want.node.len().max(graph.node.len());
    for i in 0..n {
        let (a, b) = (want.node.get(i), graph.node.get(i));
        if a != b {
            let name = a.or(b).map_or("", |n| n.name.as_str());
            return Err(OnnxReadError::Structure {
                at: format!("node {i} `{name}`"),
                expected: a.map_or("no node".into(), describe),
                found: b.map_or("no node".into(), describe),
            });
        }
    }
    let names = |g: &pb::GraphProto| -> Vec<String> {
        let mut v: Vec<String> = g.initializer.iter().map(|t| t.name.clone()).collect();
        v.sort();
        v
    };
    let (wn, fnames) = (names(&want), names(graph));
    if wn != fnames {
        let extra: Vec<&String> = fnames.iter().filter(|x| !wn.contains(x)).collect();
        let missing: Vec<&String> = wn.iter().filter(|x| !fnames.contains(x)).collect();
        return Err(OnnxReadError::Structure {
            at: "initializers".into(),
            expected: format!("{} initializers (missing here: {missing:?})", wn.len()),
            found: format!("{} (not in the structure: {extra:?})", fnames.len()),
        });
    }
    for t in want
        .initializer
        .iter()
        .filter(|t| t.data_type == DataType::Int64 as i32)
    {
        let found = graph
            .initializer
            .iter()
            .find(|f| f.name == t.name)
            .ok_or_else(|| OnnxReadError::MissingInitializer(t.name.clone()))?;
        let values = i64_data(found);
        if found.data_type != t.data_type || found.dims != t.dims || values != t.int64_data {
            return Err(OnnxReadError::Structure {
                at: format!("initializer `{}`", t.name),
                expected: format!("int64 {:?} = {:?}", t.dims, t.int64_data),
                found: format!("type {} {:?} = {:?}", found.data_type, found.dims, values),
            });
        }
    }
    let io = |v: &[pb::ValueInfoProto]| v.iter().map(|x| x.name.clone()).collect::<Vec<_>>();
    for (what, expected, found) in [
        (
            "graph inputs",
            vec![INPUT_NAME.to_string()],
            io(&graph.input),
        ),
        (
            "graph outputs",
            vec![OUTPUT_NAME.to_string()],
            io(&graph.output),
        ),
    ] {
        if expected != found {
            return Err(OnnxReadError::Structure {
                at: what.into(),
                expected: format!("{expected:?}"),
                found: format!("{found:?}"),
            });
        }
    }
    Ok(())
}

fn i64_data(t: &pb::TensorProto) -> Vec<i64> {
    if !t.int64_data.is_empty() {
        return t.int64_data.clone();
    }
    t.raw_data
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
        .collect()
}

/// `Op name(inputs) -> outputs {attr=value, …}`, for a structure error a person can read.
fn describe(n: &pb::NodeProto) -> String {
    let mut s = format!(
        "{} `{}`({}) -> {}",
        n.op_type,
        n.name,
        n.input.join(", "),
        n.output.join(", ")
    );
    if !n.attribute.is_empty() {
        s.push_str(" {");
        for (k, a) in n.attribute.iter().enumerate() {
            let sep = if k == 0 { "" } else { ", " };
            if a.ints.is_empty() {
                let _ = write!(s, "{sep}{}={}", a.name, a.i);
            } else {
                let _ = write!(s, "{sep}{}={:?}", a.name, a.ints);
            }
        }
        s.push('}');
    }
    s
}

#[cfg(test)]
mod tests {
    use std::path::{Path, PathBuf};

    use super::*;
    use crate::tests::weights;
    use crate::{Role, tcn_onnx_bytes};

    fn shipped(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../../models/{name}"))
    }

    fn proto_bytes(edit: impl FnOnce(&mut pb::GraphProto)) -> Vec<u8> {
        let mut p = tcn_model_proto(&weights(Role::Stance, 3)).expect("valid");
        edit(p.graph.as_mut().expect("graph"));
        p.encode_to_vec()
    }

    fn init_mut<'a>(g: &'a mut pb::GraphProto, name: &str) -> &'a mut pb::TensorProto {
        g.initializer
            .iter_mut()
            .find(|t| t.name == name)
            .expect("initializer exists")
    }

    #[test]
    fn round_trips_random_weights_exactly() {
        let cases = [
            weights(Role::Stance, 1),
            weights(Role::Swing, 2),
            // Odd kernel, in_ch == filters (no downsample anywhere), a 1×1 chomp-free conv.
            TcnWeights::random(3, 8, 3, 8, 3, 2),
            TcnWeights::random(4, 5, 1, 6, 1, 3),
        ];
        for w in cases {
            let bytes = tcn_onnx_bytes(&w).expect("valid");
            let back = read_tcn_weights(&bytes).expect("reads back");
            assert_eq!(back, w);
        }
    }

    #[test]
    fn reads_raw_data_initializers_as_pytorch_writes_them() {
        let w = weights(Role::Stance, 5);
        let mut p = tcn_model_proto(&w).expect("valid");
        for t in &mut p.graph.as_mut().expect("graph").initializer {
            if t.data_type == DataType::Float as i32 {
                t.raw_data = t.float_data.iter().flat_map(|v| v.to_le_bytes()).collect();
                t.float_data.clear();
            }
        }
        assert_eq!(read_tcn_weights(&p.encode_to_vec()).expect("reads"), w);
    }

    #[test]
    fn shipped_models_read_back_and_reserialise_to_the_same_weights() {
        for (role, in_ch, out_ch) in [(Role::Stance, 28, 2), (Role::Swing, 29, 60)] {
            let bytes = std::fs::read(shipped(&format!("{role}.onnx"))).expect("shipped onnx");
            let w = read_tcn_weights(&bytes).unwrap_or_else(|e| panic!("{role}: {e}"));
            assert_eq!(
                (w.in_ch(), w.out_ch(), w.receptive_field()),
                (in_ch, out_ch, 187)
            );
            let again = tcn_onnx_bytes(&w).expect("valid");
            assert_eq!(read_tcn_weights(&again).expect("re-read"), w, "{role}");
            // The re-serialised graph is the shipped one, node for node and value for value.
            let a = pb::ModelProto::decode(&bytes[..]).expect("decodes");
            let b = pb::ModelProto::decode(&again[..]).expect("decodes");
            assert_eq!(a.graph, b.graph, "{role}");
        }
    }

    #[test]
    fn truncated_or_foreign_bytes_are_errors_not_panics() {
        let bytes = tcn_onnx_bytes(&weights(Role::Stance, 1)).expect("valid");
        let step = (bytes.len() / 200).max(1);
        // Every cut near both ends (the opset follows the graph, so a cut just after the graph
        // still decodes), and a spread of cuts in between.
        let cuts = (0..64)
            .chain((64..bytes.len() - 64).step_by(step))
            .chain(bytes.len() - 64..bytes.len());
        for cut in cuts {
            assert!(read_tcn_weights(&bytes[..cut]).is_err(), "cut at {cut}");
        }
        assert_eq!(read_tcn_weights(&[]), Err(OnnxReadError::NoGraph));
        let card = std::fs::read(shipped("stance.card.toml")).expect("card");
        assert!(read_tcn_weights(&card).is_err());
        let noise: Vec<u8> = (0..4096u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
            .collect();
        assert!(read_tcn_weights(&noise).is_err());
    }

    #[test]
    fn errors_name_the_missing_or_misshaped_initializer() {
        let e = read_tcn_weights(&proto_bytes(|g| {
            g.initializer.retain(|t| t.name != "network.2.conv2.bias");
        }))
        .expect_err("missing bias");
        assert_eq!(
            e,
            OnnxReadError::MissingInitializer("network.2.conv2.bias".into())
        );

        let e = read_tcn_weights(&proto_bytes(|g| {
            init_mut(g, "network.1.conv1.weight").dims = vec![64, 32, 8];
        }))
        .expect_err("mis-shaped");
        assert_eq!(
            e,
            OnnxReadError::Shape {
                name: "network.1.conv1.weight".into(),
                expected: "[out, 64, k]".into(),
                found: vec![64, 32, 8],
            }
        );
        assert!(e.to_string().contains("network.1.conv1.weight"), "{e}");

        let e = read_tcn_weights(&proto_bytes(|g| {
            init_mut(g, "head.bias").dims = vec![3];
        }))
        .expect_err("head bias");
        assert!(
            matches!(&e, OnnxReadError::Shape { name, expected, .. } if name == "head.bias" && expected == "[2]"),
            "{e}"
        );

        let e = read_tcn_weights(&proto_bytes(|g| {
            init_mut(g, "network.0.conv1.weight").float_data.pop();
        }))
        .expect_err("short data");
        assert!(
            matches!(&e, OnnxReadError::Data { name, .. } if name == "network.0.conv1.weight"),
            "{e}"
        );

        let e = read_tcn_weights(&proto_bytes(|g| {
            init_mut(g, "network.4.conv2.weight").float_data[7] = f32::NAN;
        }))
        .expect_err("nan");
        assert!(
            matches!(e, OnnxReadError::Weights(WeightsError::NonFinite { .. })),
            "{e}"
        );
    }

    #[test]
    fn a_graph_that_computes_something_else_is_refused() {
        // Without the block's last ReLU the initializers are all there, but the function differs.
        let e = read_tcn_weights(&proto_bytes(|g| {
            let i = g
                .node
                .iter()
                .position(|n| n.name == "/network/network.1/relu/Relu")
                .expect("relu");
            let out = g.node[i].output[0].clone();
            let inp = g.node[i].input[0].clone();
            g.node.remove(i);
            for n in &mut g.node {
                for x in &mut n.input {
                    if *x == out {
                        *x = inp.clone();
                    }
                }
            }
        }))
        .expect_err("missing relu");
        assert!(matches!(e, OnnxReadError::Structure { .. }), "{e}");

        // A chomp of the wrong length.
        let e = read_tcn_weights(&proto_bytes(|g| {
            init_mut(g, "/network/network.2/conv1/chomp/Slice.ends").int64_data = vec![-6];
        }))
        .expect_err("chomp");
        assert!(
            matches!(&e, OnnxReadError::Structure { at, .. } if at.contains("chomp/Slice.ends")),
            "{e}"
        );

        // Different dilations on the two convolutions of a block.
        let e = read_tcn_weights(&proto_bytes(|g| {
            let n = g
                .node
                .iter_mut()
                .find(|n| n.name == "/network/network.3/conv1/Conv")
                .expect("conv");
            for a in &mut n.attribute {
                if a.name == "dilations" {
                    a.ints = vec![4];
                }
            }
        }))
        .expect_err("dilation");
        assert!(
            matches!(&e, OnnxReadError::Conv { weight, .. } if weight == "network.3.conv2.weight"),
            "{e}"
        );

        // An initializer the structure does not use.
        let e = read_tcn_weights(&proto_bytes(|g| {
            let mut t = init_mut(g, "head.bias").clone();
            t.name = "extra".into();
            g.initializer.push(t);
        }))
        .expect_err("extra initializer");
        assert!(
            matches!(&e, OnnxReadError::Structure { at, .. } if at == "initializers"),
            "{e}"
        );
    }
}
