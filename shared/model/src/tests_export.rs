//! What PyTorch's exporters write, rebuilt from our own graph so every difference is tested on
//! its own: weights in an external data file, another name for the time axis, shape
//! annotations on every value, `Constant` nodes feeding the chomp slices, opsets 18 to 20; and
//! the variants that must still be refused (an uncovered or altered data file, a fixed time
//! axis, a graph that looks ahead, an opset we do not test). The files the real exporters
//! wrote are checked in `tests/pytorch.rs`.

use std::collections::BTreeMap;

use prost::Message;
use tract_onnx::pb;
use tract_onnx::pb::tensor_proto::{DataLocation, DataType};
use tract_onnx::pb::tensor_shape_proto::dimension;

use crate::tests::{Fixture, fixture, raw_sequence, refused, run_all};
use crate::*;

const DATA: &str = "stance.onnx.data";

fn proto() -> pb::ModelProto {
    pb::ModelProto::decode(&fixture(Role::Stance).onnx[..]).expect("our own graph decodes")
}

fn graph(p: &mut pb::ModelProto) -> &mut pb::GraphProto {
    p.graph.as_mut().expect("graph")
}

/// Moves every initializer's values into one external file, as `onnx.save_model(...,
/// save_as_external_data=True, size_threshold=0)` does.
fn externalise(p: &mut pb::ModelProto, location: &str) -> Vec<u8> {
    let mut data = Vec::new();
    for t in &mut graph(p).initializer {
        let bytes: Vec<u8> = if !t.raw_data.is_empty() {
            std::mem::take(&mut t.raw_data)
        } else if t.data_type == DataType::Float as i32 {
            std::mem::take(&mut t.float_data)
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect()
        } else {
            std::mem::take(&mut t.int64_data)
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect()
        };
        let kv = |key: &str, value: String| pb::StringStringEntryProto {
            key: key.into(),
            value,
        };
        t.external_data = vec![
            kv("location", location.into()),
            kv("offset", data.len().to_string()),
            kv("length", bytes.len().to_string()),
        ];
        t.data_location = Some(DataLocation::External as i32);
        data.extend_from_slice(&bytes);
    }
    data
}

fn dims_of(v: &mut pb::ValueInfoProto) -> &mut Vec<pb::tensor_shape_proto::Dimension> {
    match v.r#type.as_mut().and_then(|t| t.value.as_mut()) {
        Some(pb::type_proto::Value::TensorType(t)) => &mut t.shape.as_mut().expect("shape").dim,
        None => panic!("a tensor type"),
    }
}

fn param(name: &str) -> pb::tensor_shape_proto::Dimension {
    pb::tensor_shape_proto::Dimension {
        value: Some(dimension::Value::DimParam(name.into())),
        ..Default::default()
    }
}

/// Names the time axis of the input, the output and every annotation `name`.
fn rename_time(p: &mut pb::ModelProto, name: &str) {
    let g = graph(p);
    for v in g
        .input
        .iter_mut()
        .chain(&mut g.output)
        .chain(&mut g.value_info)
    {
        for d in dims_of(v) {
            if matches!(&d.value, Some(dimension::Value::DimParam(_))) {
                *d = param(name);
            }
        }
    }
}

/// Annotates every float value the nodes compute, the way the dynamo exporter does: the time
/// axis of a padded convolution's output as a sympy expression of the input's symbol, which
/// tract cannot parse.
fn annotate(p: &mut pb::ModelProto, time: &str) {
    let g = graph(p);
    let batch = pb::tensor_shape_proto::Dimension {
        value: Some(dimension::Value::DimValue(1)),
        ..Default::default()
    };
    let mut infos = Vec::new();
    for n in g.node.iter().filter(|n| n.op_type != "Constant") {
        let t = if n.op_type == "Conv" {
            format!("{time} + 3")
        } else {
            time.to_string()
        };
        for out in &n.output {
            infos.push(pb::ValueInfoProto {
                name: out.clone(),
                r#type: Some(pb::TypeProto {
                    value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                        elem_type: DataType::Float as i32,
                        shape: Some(pb::TensorShapeProto {
                            dim: vec![batch.clone(), param("s1"), param(&t)],
                        }),
                    })),
                    ..Default::default()
                }),
                ..Default::default()
            });
        }
    }
    g.value_info = infos;
}

/// Feeds every `Slice` from `Constant` nodes instead of initializers.
fn constant_slices(p: &mut pb::ModelProto) {
    let g = graph(p);
    let mut nodes = Vec::new();
    for n in std::mem::take(&mut g.node) {
        if n.op_type == "Slice" {
            for name in &n.input[1..] {
                let i = g
                    .initializer
                    .iter()
                    .position(|t| &t.name == name)
                    .expect("our slices read initializers");
                let mut value = g.initializer.remove(i);
                value.name = String::new();
                nodes.push(pb::NodeProto {
                    output: vec![name.clone()],
                    name: format!("{name}/Constant"),
                    op_type: "Constant".into(),
                    attribute: vec![pb::AttributeProto {
                        name: "value".into(),
                        r#type: pb::attribute_proto::AttributeType::Tensor as i32,
                        t: Some(value),
                        ..Default::default()
                    }],
                    ..Default::default()
                });
            }
        }
        nodes.push(n);
    }
    g.node = nodes;
}

fn set_opset(p: &mut pb::ModelProto, version: i64) {
    p.opset_import[0].version = version;
}

/// The fixture's card for `p` with its data file covered.
fn load_parts(
    p: &pb::ModelProto,
    files: &[(&str, &[u8])],
    mode: ExecMode,
) -> Result<Model, ModelError> {
    let f = fixture(Role::Stance).with_proto(p);
    let card = f.card.with_external_data(files.iter().copied());
    let files: BTreeMap<String, Vec<u8>> = files
        .iter()
        .map(|(n, b)| (n.to_string(), b.to_vec()))
        .collect();
    Model::from_parts(&f.onnx, files, card, &f.req, mode)
}

/// The variant gives our graph's outputs, in both modes.
#[track_caller]
fn same_outputs(p: &pb::ModelProto, files: &[(&str, &[u8])]) {
    let f: Fixture = fixture(Role::Stance);
    let raw = raw_sequence(&f.card, 220, 5);
    for mode in [ExecMode::Streaming, ExecMode::FullWindow] {
        let want = run_all(&mut f.load(mode).expect("our graph loads"), &raw);
        let mut m = load_parts(p, files, mode).unwrap_or_else(|e| panic!("{mode:?}: {e}"));
        let got = run_all(&mut m, &raw);
        let worst = want
            .iter()
            .flatten()
            .zip(got.iter().flatten())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst <= 1e-6, "{mode:?}: outputs differ by {worst}");
    }
}

#[test]
fn weights_in_an_external_file_load_and_run_like_embedded_ones() {
    let mut p = proto();
    let data = externalise(&mut p, DATA);
    assert_eq!(external_locations(&p), vec![DATA.to_string()]);
    same_outputs(&p, &[(DATA, &data)]);
}

#[test]
fn any_name_of_the_time_axis_is_taken_from_the_graph() {
    let mut p = proto();
    rename_time(&mut p, "T");
    same_outputs(&p, &[]);
}

#[test]
fn shape_annotations_on_every_value_are_accepted() {
    // With the axis named `T` and annotations naming it too: forcing our own symbol onto such a
    // graph is what refused the dynamo exporter's files ("Impossible to unify Sym(T) with
    // Sym(time)").
    let mut p = proto();
    rename_time(&mut p, "T");
    annotate(&mut p, "T");
    same_outputs(&p, &[]);
}

#[test]
fn constant_nodes_where_initializers_were_are_accepted() {
    let mut p = proto();
    constant_slices(&mut p);
    assert!(graph(&mut p).node.iter().any(|n| n.op_type == "Constant"));
    same_outputs(&p, &[]);
}

#[test]
fn opsets_18_to_20_are_accepted() {
    for v in [18, 19, 20] {
        let mut p = proto();
        set_opset(&mut p, v);
        same_outputs(&p, &[]);
    }
}

#[test]
fn all_of_the_dynamo_exporters_differences_at_once_are_accepted() {
    let mut p = proto();
    set_opset(&mut p, 18);
    rename_time(&mut p, "s0");
    annotate(&mut p, "s0");
    constant_slices(&mut p);
    let data = externalise(&mut p, DATA);
    same_outputs(&p, &[(DATA, &data)]);
}

#[test]
fn external_data_is_refused_unless_the_card_covers_exactly_what_the_graph_reads() {
    let mut p = proto();
    let data = externalise(&mut p, DATA);
    let f = fixture(Role::Stance).with_proto(&p);
    let files = || BTreeMap::from([(DATA.to_string(), data.clone())]);
    let mode = ExecMode::Streaming;

    // Not covered by the card.
    let err = refused(
        Model::from_parts(&f.onnx, files(), f.card.clone(), &f.req, mode),
        "external_data",
    );
    assert!(err.to_string().contains(DATA), "names the file: {err}");
    assert!(err.to_string().contains("does not cover"), "{err}");

    // Covered, but a byte of it changed after the card was written.
    let card = f.card.clone().with_external_data([(DATA, &data[..])]);
    let mut altered = data.clone();
    altered[100] ^= 1;
    let err = refused(
        Model::from_parts(
            &f.onnx,
            BTreeMap::from([(DATA.to_string(), altered.clone())]),
            card.clone(),
            &f.req,
            mode,
        ),
        "external_data",
    );
    assert!(matches!(err, ModelError::DataSha256 { ref file, .. } if file == DATA));
    // The card of the altered file differs: its hash covers the data.
    assert_ne!(
        card,
        f.card.clone().with_external_data([(DATA, &altered[..])])
    );

    // Covered but not supplied.
    let err = refused(
        Model::from_parts(&f.onnx, BTreeMap::new(), card.clone(), &f.req, mode),
        "external_data",
    );
    assert!(err.to_string().contains("not supplied"), "{err}");

    // A card that covers a file the graph does not read is stale.
    let extra = card
        .clone()
        .with_external_data([(DATA, &data[..]), ("other.data", &b"x"[..])]);
    let err = refused(
        Model::from_parts(&f.onnx, files(), extra, &f.req, mode),
        "external_data",
    );
    assert!(err.to_string().contains("other.data"), "{err}");

    // The right card loads.
    Model::from_parts(&f.onnx, files(), card, &f.req, mode).expect("covered and intact");
}

#[test]
fn external_data_outside_the_models_directory_is_refused() {
    for location in ["../stance.onnx.data", "/etc/stance.onnx.data"] {
        let mut p = proto();
        let data = externalise(&mut p, location);
        let err = refused(
            load_parts(&p, &[(location, &data)], ExecMode::Streaming),
            "external_data",
        );
        assert!(err.to_string().contains("relative path"), "{err}");
    }
}

#[test]
fn load_reads_the_data_file_beside_the_model_and_refuses_it_changed() {
    let mut p = proto();
    let data = externalise(&mut p, DATA);
    let f = fixture(Role::Stance).with_proto(&p);
    let card = f.card.clone().with_external_data([(DATA, &data[..])]);
    let dir = tempfile::tempdir().expect("temp dir");
    let (onnx, card_path) = (
        dir.path().join("stance.onnx"),
        dir.path().join("stance.toml"),
    );
    std::fs::write(&onnx, &f.onnx).expect("write onnx");
    std::fs::write(dir.path().join(DATA), &data).expect("write data");
    card.write(&card_path).expect("write card");
    let read_back = ModelCard::read(&card_path).expect("card reads");
    assert_eq!(read_back.external_data, card.external_data);
    Model::load(&onnx, &card_path, &f.req, ExecMode::Streaming).expect("loads from files");

    let mut altered = data.clone();
    altered[7] ^= 0x40;
    std::fs::write(dir.path().join(DATA), &altered).expect("rewrite data");
    let err = refused(
        Model::load(&onnx, &card_path, &f.req, ExecMode::Streaming),
        "external_data",
    );
    assert!(err.to_string().contains(DATA), "names the file: {err}");

    std::fs::remove_file(dir.path().join(DATA)).expect("remove data");
    let err = Model::load(&onnx, &card_path, &f.req, ExecMode::Streaming)
        .expect_err("a missing data file is refused");
    assert!(
        matches!(&err, ModelError::Io { path, .. } if path.ends_with(DATA)),
        "{err}"
    );
}

#[test]
fn an_opset_outside_the_tested_ones_is_refused() {
    for v in [8, 21] {
        let mut p = proto();
        set_opset(&mut p, v);
        let f = fixture(Role::Stance).with_proto(&p);
        refused(f.load(ExecMode::Streaming), "opset_import");
    }
}

#[test]
fn a_fixed_time_axis_is_refused() {
    let mut p = proto();
    dims_of(&mut graph(&mut p).input[0])[2] = pb::tensor_shape_proto::Dimension {
        value: Some(dimension::Value::DimValue(187)),
        ..Default::default()
    };
    let f = fixture(Role::Stance).with_proto(&p);
    let err = refused(f.load(ExecMode::FullWindow), "graph.input.shape[2]");
    assert!(err.to_string().contains("fixed length 187"), "{err}");
}

#[test]
fn a_graph_that_looks_ahead_is_refused() {
    // The first convolution padded only at its end: with the chomp it now reads p samples into
    // the future. Valid ONNX, same shapes, but not causal, so it cannot stream without delay.
    let mut p = proto();
    let conv = graph(&mut p)
        .node
        .iter_mut()
        .find(|n| n.op_type == "Conv")
        .expect("a conv");
    let pads = conv
        .attribute
        .iter_mut()
        .find(|a| a.name == "pads")
        .expect("pads");
    pads.ints = vec![0, 2 * pads.ints[0]];
    let f = fixture(Role::Stance).with_proto(&p);
    refused(f.load(ExecMode::Streaming), "graph (streaming delay)");
}

#[test]
fn the_receptive_field_is_measured_on_the_graph() {
    // The paper's structure: 1 + 2·(4 − 1)·(1 + 2 + 4 + 8 + 16) = 187.
    let f = fixture(Role::Stance);
    let mut m = f.load(ExecMode::Streaming).expect("loads");
    assert_eq!(
        m.measured_receptive_field(600).expect("measures"),
        Some(187)
    );
    // Too short a horizon to see the graph forget: reported, not guessed.
    assert_eq!(m.measured_receptive_field(100).expect("measures"), None);
    // One level fewer: 1 + 2·3·15 = 91.
    let w = TcnWeights::random(1, 28, 2, PAPER_FILTERS, PAPER_KERNEL, PAPER_LEVELS - 1);
    let onnx = tcn_onnx_bytes(&w).expect("valid weights");
    let card = crate::tests::card(Role::Stance, &onnx, 91);
    let req = Requirements {
        receptive_field: 91,
        ..f.req.clone()
    };
    let mut m = Model::from_bytes(&onnx, card, &req, ExecMode::Streaming).expect("loads");
    assert_eq!(m.measured_receptive_field(600).expect("measures"), Some(91));
    // The window cannot show a longer dependence than its own length.
    let mut w = f.load(ExecMode::FullWindow).expect("loads");
    assert!(w.measured_receptive_field(600).is_err());
}
