//! Models written by PyTorch's two exporters load under a card and stream equal to PyTorch's
//! own output. The fixtures are small TCNs of the paper's structure (locuslab blocks, kernel 4,
//! three levels: receptive field 43) made by `tools/pytorch/export_tcn.py`:
//!
//! - `*.ts.onnx`: the TorchScript exporter (`dynamo=False`, opset 17, axis `time`, `Constant`
//!   nodes feeding the chomp slices);
//! - `*.dynamo.onnx` + `.onnx.data`: the dynamo exporter with its defaults (opset 20, axis `T`,
//!   sympy expressions in the value_info of every value, weights in an external file).
//!
//! Each `*.reference.json` holds a seeded input and PyTorch's output for the whole sequence.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use osl_model::{ExecMode, Model, ModelCard, Prediction, Provenance, Requirements, Role};

#[derive(serde::Deserialize)]
struct Reference {
    input_shape: [usize; 3],
    input: Vec<f32>,
    output_shape: [usize; 3],
    output: Vec<f32>,
    receptive_field: usize,
}

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pytorch")
}

fn reference(name: &str) -> Reference {
    let text = std::fs::read_to_string(dir().join(format!("{name}.reference.json")))
        .expect("reference fixture");
    serde_json::from_str(&text).expect("reference parses")
}

fn role_of(name: &str) -> Role {
    if name == "stance" {
        Role::Stance
    } else {
        Role::Swing
    }
}

/// The card a user writes for the file: identity statistics, so PyTorch's input is ours.
fn card(name: &str, onnx: &[u8], files: &BTreeMap<String, Vec<u8>>, rf: usize) -> ModelCard {
    let role = role_of(name);
    let c = role.channels().len();
    let prediction = match role {
        Role::Stance => Prediction::Lead { lead_s: 0.0 },
        Role::Swing => Prediction::Horizon {
            steps: osl_msgs::SWING_HORIZON,
        },
    };
    ModelCard::for_role(
        role,
        onnx,
        rf,
        vec![0.0; c],
        vec![1.0; c],
        prediction,
        Provenance {
            description: "PyTorch export fixture".into(),
            ..Default::default()
        },
    )
    .with_external_data(files.iter().map(|(k, v)| (k.as_str(), &v[..])))
}

fn requirements(name: &str, rf: usize) -> Requirements {
    Requirements {
        receptive_field: rf,
        ..Requirements::paper(role_of(name))
    }
}

/// Streams the reference input through `model` and returns the largest difference from
/// PyTorch's output over the steps from `from` on.
fn worst_difference(model: &mut Model, r: &Reference, from: usize) -> f32 {
    let [_, c, t] = r.input_shape;
    let [_, o, t_out] = r.output_shape;
    assert_eq!(t, t_out);
    let mut worst = 0.0f32;
    let mut sample = vec![0.0f32; c];
    for step in 0..t {
        for (ch, v) in sample.iter_mut().enumerate() {
            *v = r.input[ch * t + step];
        }
        let out = model.step(&sample).expect("step runs");
        assert_eq!(out.len(), o);
        if step >= from {
            for (k, v) in out.iter().enumerate() {
                worst = worst.max((v - r.output[k * t + step]).abs());
            }
        }
    }
    worst
}

fn check(name: &str, exporter: &str, data: Option<&str>) {
    let r = reference(name);
    let onnx_path = dir().join(format!("{name}.{exporter}.onnx"));
    let onnx = std::fs::read(&onnx_path).expect("model fixture");
    let files: BTreeMap<String, Vec<u8>> = data
        .iter()
        .map(|f| (f.to_string(), std::fs::read(dir().join(f)).expect("data")))
        .collect();
    let rf = r.receptive_field;
    let card = card(name, &onnx, &files, rf);
    let req = requirements(name, rf);

    // Streaming is PyTorch's zero padding from the first step; the full window only once it
    // holds a whole receptive field (before, it sees the missing past as mean inputs).
    for (mode, from) in [(ExecMode::Streaming, 0), (ExecMode::FullWindow, rf - 1)] {
        let mut m = Model::from_parts(&onnx, files.clone(), card.clone(), &req, mode)
            .unwrap_or_else(|e| panic!("{name}.{exporter} {mode:?}: {e}"));
        let worst = worst_difference(&mut m, &r, from);
        assert!(
            worst <= 1e-5,
            "{name}.{exporter} {mode:?}: differs from PyTorch by {worst}"
        );
    }

    // And from files, as infer loads it: the data file is read beside the .onnx.
    let tmp = tempfile::tempdir().expect("temp dir");
    let card_path = tmp.path().join(format!("{name}.card.toml"));
    card.write(&card_path).expect("card writes");
    let mut m = Model::load(&onnx_path, &card_path, &req, ExecMode::Streaming)
        .unwrap_or_else(|e| panic!("{name}.{exporter} from files: {e}"));
    assert!(worst_difference(&mut m, &r, 0) <= 1e-5);
    // The receptive field `osl-model card` writes is measured, not taken from the exporter.
    assert_eq!(
        m.measured_receptive_field(4 * rf).expect("measures"),
        Some(rf)
    );
}

#[test]
fn torchscript_exports_stream_like_pytorch() {
    check("stance", "ts", None);
    check("swing", "ts", None);
}

#[test]
fn dynamo_exports_with_external_data_stream_like_pytorch() {
    check("stance", "dynamo", Some("stance.dynamo.onnx.data"));
    check("swing", "dynamo", Some("swing.dynamo.onnx.data"));
}

#[test]
fn a_dynamo_export_whose_data_file_changed_is_refused_naming_it() {
    let name = "stance";
    let r = reference(name);
    let onnx = std::fs::read(dir().join("stance.dynamo.onnx")).expect("model fixture");
    let file = "stance.dynamo.onnx.data";
    let data = std::fs::read(dir().join(file)).expect("data");
    let files = BTreeMap::from([(file.to_string(), data.clone())]);
    let card = card(name, &onnx, &files, r.receptive_field);
    let mut altered = data;
    altered[0] ^= 1;
    let err = Model::from_parts(
        &onnx,
        BTreeMap::from([(file.to_string(), altered)]),
        card,
        &requirements(name, r.receptive_field),
        ExecMode::Streaming,
    )
    .expect_err("an altered data file is refused");
    assert_eq!(err.field(), Some("external_data"));
    assert!(err.to_string().contains(file), "names the file: {err}");
}
