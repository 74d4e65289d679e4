//! Contract refusals, ONNX structure, and numerical parity between the execution modes and the
//! plain reference. Shared helpers build a good model + card; each refusal test breaks one thing.

use std::path::PathBuf;

use prost::Message;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Uniform};
use tract_onnx::pb;
use tract_onnx::prelude::{
    Framework, InferenceModelExt, IntoRunnable, IntoTensor, tract_ndarray, tvec,
};

use crate::*;

/// Random weights of the paper's architecture for `role`; the ONNX reader's tests build their
/// models from the same ones.
pub(crate) fn weights(role: Role, seed: u64) -> TcnWeights {
    TcnWeights::random(
        seed,
        role.channels().len(),
        role.output_count(),
        PAPER_FILTERS,
        PAPER_KERNEL,
        PAPER_LEVELS,
    )
}

fn prediction(role: Role) -> Prediction {
    match role {
        Role::Stance => Prediction::Lead { lead_s: 0.04 },
        Role::Swing => Prediction::Horizon {
            steps: osl_msgs::SWING_HORIZON,
        },
    }
}

/// Channel statistics far from (0, 1), so a missing or wrong z-score shows in the outputs.
fn stats(c: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mean = Uniform::new(-5.0f32, 5.0).expect("valid range");
    let std = Uniform::new(0.1f32, 20.0).expect("valid range");
    (
        (0..c).map(|_| mean.sample(&mut rng)).collect(),
        (0..c).map(|_| std.sample(&mut rng)).collect(),
    )
}

pub(crate) fn card(role: Role, onnx: &[u8], rf: usize) -> ModelCard {
    let (mean, std) = stats(role.channels().len(), 7);
    ModelCard::for_role(
        role,
        onnx,
        rf,
        mean,
        std,
        prediction(role),
        Provenance {
            description: "random weights, seeded, unit test".into(),
            metrics: vec![Metric {
                name: "rmse_knee_torque".into(),
                value: 0.0,
                unit: "N*m/kg".into(),
                split: "none".into(),
            }],
            ..Default::default()
        },
    )
}

pub(crate) struct Fixture {
    pub(crate) onnx: Vec<u8>,
    pub(crate) card: ModelCard,
    pub(crate) req: Requirements,
}

pub(crate) fn fixture(role: Role) -> Fixture {
    let w = weights(role, 1);
    let onnx = tcn_onnx_bytes(&w).expect("valid weights");
    Fixture {
        card: card(role, &onnx, w.receptive_field()),
        onnx,
        req: Requirements::paper(role),
    }
}

impl Fixture {
    pub(crate) fn load(&self, mode: ExecMode) -> Result<Model, ModelError> {
        Model::from_bytes(&self.onnx, self.card.clone(), &self.req, mode)
    }

    /// Re-hashes after replacing the graph, so the refusal under test is not the hash one.
    pub(crate) fn with_proto(mut self, proto: &pb::ModelProto) -> Self {
        self.onnx = proto.encode_to_vec();
        self.card.onnx_sha256 = sha256_hex(&self.onnx);
        self
    }
}

#[track_caller]
pub(crate) fn refused(result: Result<Model, ModelError>, field: &str) -> ModelError {
    let err = result.expect_err("the model must be refused");
    assert_eq!(err.field(), Some(field), "wrong refusal: {err}");
    assert!(
        err.to_string().contains(field),
        "message must name {field}: {err}"
    );
    err
}

/// Raw (un-normalised) random samples around the card's statistics, `[t][channel]`.
pub(crate) fn raw_sequence(card: &ModelCard, len: usize, seed: u64) -> Vec<Vec<f32>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = Normal::new(0.0f32, 1.0).expect("valid normal");
    (0..len)
        .map(|_| {
            card.input
                .mean
                .iter()
                .zip(&card.input.std)
                .map(|(m, s)| m + s * n.sample(&mut rng))
                .collect()
        })
        .collect()
}

/// `[channel][t]` z-scored, in f32 exactly as the model computes it.
fn zscored(card: &ModelCard, raw: &[Vec<f32>]) -> Vec<Vec<f32>> {
    (0..card.input.channels.len())
        .map(|c| {
            let inv = 1.0 / card.input.std[c];
            raw.iter()
                .map(|x| (x[c] - card.input.mean[c]) * inv)
                .collect()
        })
        .collect()
}

pub(crate) fn run_all(model: &mut Model, raw: &[Vec<f32>]) -> Vec<Vec<f32>> {
    raw.iter()
        .map(|x| model.step(x).expect("step runs").to_vec())
        .collect()
}

// ---------------------------------------------------------------- acceptance and parity

#[test]
fn load_from_files_accepts_a_matching_model_and_card() {
    let f = fixture(Role::Stance);
    let dir = tempfile::tempdir().expect("temp dir");
    let onnx: PathBuf = dir.path().join("stance.onnx");
    let card_path = dir.path().join("stance.toml");
    std::fs::write(&onnx, &f.onnx).expect("write onnx");
    f.card.write(&card_path).expect("write card");
    let model =
        Model::load(&onnx, &card_path, &f.req, ExecMode::Streaming).expect("good model loads");
    assert_eq!(model.card(), &f.card);
    assert_eq!(model.card().receptive_field, 187);
}

fn stream_equals_window(role: Role) {
    let f = fixture(role);
    let mut stream = f.load(ExecMode::Streaming).expect("streaming loads");
    let mut window = f.load(ExecMode::FullWindow).expect("window loads");
    let raw = raw_sequence(&f.card, 640, 3);
    let ys = run_all(&mut stream, &raw);
    let yw = run_all(&mut window, &raw);
    let rf = f.card.receptive_field;
    let mut worst = 0.0f32;
    let mut scale = 0.0f32;
    for t in rf - 1..raw.len() {
        for (a, b) in ys[t].iter().zip(&yw[t]) {
            worst = worst.max((a - b).abs());
            scale = scale.max(b.abs());
        }
    }
    assert!(
        worst < 1e-4,
        "{role}: max |stream - window| = {worst} for t >= {}",
        rf - 1
    );
    // Guards against a vacuous pass on a dead (all-zero) network.
    assert!(
        scale > 0.1,
        "{role}: outputs are suspiciously small ({scale})"
    );
    // Before the window fills the modes must differ (§1.3 of the notes): otherwise the
    // window would not really be rerun from its own inputs.
    let early = ys[0]
        .iter()
        .zip(&yw[0])
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(
        early > 1e-4,
        "{role}: modes agree at t = 0 ({early}), warm-up not exercised"
    );
    assert!(stream.is_warm() && window.is_warm());
}

/// Warm ticks before each step (what infer does when its poll window opens) change no bit of
/// any output: the scratch ticks run a state of their own, and the twin the last one swaps in
/// has run the very samples the live state ran. The patterns (warm ticks before step `t`) keep
/// the twin one sample behind (the usual), let it fall several behind and catch up (skipped
/// warm ticks), and lose it (too many skipped in a row), after which only scratch ticks run.
#[test]
fn warming_before_each_step_changes_no_output() {
    type Pattern = fn(usize) -> usize;
    let patterns: [(&str, Pattern); 4] = [
        ("one", |_| 1),
        ("three", |_| 3),
        ("skipped now and then", |t| if t % 7 < 3 { 0 } else { 2 }),
        ("skipped too long", |t| {
            if (20..60).contains(&t) { 0 } else { 3 }
        }),
    ];
    for role in [Role::Stance, Role::Swing] {
        let f = fixture(role);
        let raw = raw_sequence(&f.card, 400, 9);
        let mut plain = f.load(ExecMode::Streaming).expect("streaming loads");
        let a: Vec<Vec<f32>> = raw
            .iter()
            .map(|x| plain.step(x).expect("step").to_vec())
            .collect();
        assert!(
            a.iter().skip(1).any(|o| o.iter().any(|y| *y != 0.0)),
            "{role}: all zero"
        );
        for (name, warm_ticks) in patterns {
            let mut warmed = f.load(ExecMode::Streaming).expect("streaming loads");
            for (t, x) in raw.iter().enumerate() {
                let n = warm_ticks(t);
                for k in 0..n {
                    warmed.warm(k + 1 == n).expect("warm");
                }
                let b = warmed.step(x).expect("step");
                assert_eq!(bits(&a[t]), bits(b), "{role}, {name}: t = {t}");
            }
            let lost = name == "skipped too long";
            assert_eq!(warmed.twin_follows(), !lost, "{role}, {name}");
            // The twin was swapped in (from the first cycles on, even in the lost pattern).
            assert!(
                warmed.twin_swaps() > 10,
                "{role}, {name}: {}",
                warmed.twin_swaps()
            );
        }
    }
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|y| y.to_bits()).collect()
}

/// Negative control of the test above: a twin that misses one sample is swapped in with a
/// history one sample short, and its outputs differ from the plain model's.
#[test]
fn a_twin_that_missed_a_sample_changes_the_outputs() {
    for role in [Role::Stance, Role::Swing] {
        let f = fixture(role);
        let raw = raw_sequence(&f.card, 60, 9);
        let mut plain = f.load(ExecMode::Streaming).expect("streaming loads");
        let mut warmed = f.load(ExecMode::Streaming).expect("streaming loads");
        let mut differs = false;
        for (t, x) in raw.iter().enumerate() {
            let a = plain.step(x).expect("step").to_vec();
            if t == 30 {
                warmed.drop_twin_sample_for_test();
            }
            warmed.warm(true).expect("warm");
            differs |= bits(&a) != bits(warmed.step(x).expect("step"));
        }
        assert!(differs, "{role}: the comparison cannot fail");
    }
}

/// A twin given up (warm ticks skipped too long) follows again after a reset.
#[test]
fn reset_brings_a_lost_twin_back() {
    let f = fixture(Role::Stance);
    let raw = raw_sequence(&f.card, 40, 3);
    let mut m = f.load(ExecMode::Streaming).expect("streaming loads");
    for x in &raw {
        m.step(x).expect("step");
    }
    assert!(!m.twin_follows());
    m.reset().expect("reset");
    assert!(m.twin_follows());
    let mut plain = f.load(ExecMode::Streaming).expect("streaming loads");
    for x in &raw {
        m.warm(true).expect("warm");
        assert_eq!(
            bits(plain.step(x).expect("step")),
            bits(m.step(x).expect("step"))
        );
    }
    assert!(m.twin_swaps() > 30);
}

#[test]
fn streaming_equals_full_window_stance() {
    stream_equals_window(Role::Stance);
}

#[test]
fn streaming_equals_full_window_swing() {
    stream_equals_window(Role::Swing);
}

/// The written graph, run by tract over a whole sequence (symbolic length), and the streaming
/// model both match the plain-loop reference at every step, which proves the Conv + chomp Slice
/// structure really is the causal TCN.
fn graph_matches_reference(role: Role) {
    let w = weights(role, 11);
    let onnx = tcn_onnx_bytes(&w).expect("valid weights");
    let c = w.in_ch();
    let len = 260;
    let card = card(role, &onnx, w.receptive_field());
    let raw = raw_sequence(&card, len, 5);
    let z = zscored(&card, &raw);
    let reference = reference::forward_sequence(&w, &z);

    let plan = tract_onnx::onnx()
        .model_for_read(&mut &onnx[..])
        .and_then(|m| m.into_optimized())
        .and_then(|m| m.into_runnable())
        .expect("graph with symbolic time optimises");
    let input = tract_ndarray::Array3::from_shape_fn((1, c, len), |(_, i, t)| z[i][t]);
    let out = plan
        .run(tvec!(input.into_tensor().into()))
        .expect("sequence runs");
    let out = out[0].to_plain_array_view::<f32>().expect("f32 output");
    assert_eq!(out.shape(), &[1, w.out_ch(), len]);

    let mut stream =
        Model::from_bytes(&onnx, card, &Requirements::paper(role), ExecMode::Streaming)
            .expect("streaming loads");
    let ys = run_all(&mut stream, &raw);
    let mut worst = (0.0f64, 0.0f64);
    for t in 0..len {
        for o in 0..w.out_ch() {
            let r = reference[o][t];
            worst.0 = worst.0.max((f64::from(out[[0, o, t]]) - r).abs());
            worst.1 = worst.1.max((f64::from(ys[t][o]) - r).abs());
        }
    }
    assert!(
        worst.0 < 1e-4,
        "{role}: sequence graph vs reference {}",
        worst.0
    );
    assert!(worst.1 < 1e-4, "{role}: stream vs reference {}", worst.1);
}

#[test]
fn written_graph_matches_plain_reference_stance() {
    graph_matches_reference(Role::Stance);
}

#[test]
fn written_graph_matches_plain_reference_swing() {
    graph_matches_reference(Role::Swing);
}

#[test]
fn receptive_field_formula_matches_reference_dependence() {
    let w = weights(Role::Stance, 2);
    assert_eq!(w.receptive_field(), 1 + 2 * 3 * 31);
    let len = 200;
    let t = len - 1;
    let base: Vec<Vec<f32>> = vec![vec![0.5; len]; w.in_ch()];
    let y0 = reference::forward_sequence(&w, &base);
    let moved = |at: usize| {
        let mut x = base.clone();
        x[0][at] += 3.0;
        let y = reference::forward_sequence(&w, &x);
        (y[0][t] - y0[0][t]).abs() + (y[1][t] - y0[1][t]).abs()
    };
    let rf = w.receptive_field();
    assert!(
        moved(t + 1 - rf) > 1e-9,
        "oldest sample of the field must matter"
    );
    assert_eq!(
        moved(t - rf),
        0.0,
        "a sample outside the field must not matter"
    );
}

#[test]
fn writer_uses_pytorch_export_structure() {
    let w = weights(Role::Stance, 1);
    let proto = tcn_model_proto(&w).expect("valid weights");
    let graph = proto.graph.as_ref().expect("graph");
    let count = |op: &str| graph.node.iter().filter(|n| n.op_type == op).count();
    // 2 dilated convs per block, one downsample (28 -> 64 at level 0), one head.
    assert_eq!(count("Conv"), 2 * PAPER_LEVELS + 1 + 1);
    assert_eq!(count("Slice"), 2 * PAPER_LEVELS);
    assert_eq!(count("Relu"), 3 * PAPER_LEVELS);
    assert_eq!(count("Add"), PAPER_LEVELS);
    let int64 = |name: &str| {
        graph
            .initializer
            .iter()
            .find(|t| t.name == name)
            .map(|t| t.int64_data.clone())
            .expect("slice parameter initializer")
    };
    for (i, slice) in graph
        .node
        .iter()
        .filter(|n| n.op_type == "Slice")
        .enumerate()
    {
        let d = 1i64 << (i / 2);
        assert_eq!(
            int64(&slice.input[2]),
            vec![-3 * d],
            "chomp ends of {}",
            slice.name
        );
        assert_eq!(
            int64(&slice.input[3]),
            vec![2],
            "chomp axis of {}",
            slice.name
        );
        // The Slice consumes a Conv padded by the same amount on both sides.
        let conv = graph
            .node
            .iter()
            .find(|n| n.output[0] == slice.input[0])
            .expect("slice input is a node output");
        let pads = conv
            .attribute
            .iter()
            .find(|a| a.name == "pads")
            .expect("pads");
        assert_eq!(pads.ints, vec![3 * d, 3 * d]);
    }
    assert_eq!(graph.input[0].name, onnx::INPUT_NAME);
    assert_eq!(graph.output[0].name, onnx::OUTPUT_NAME);
    assert!(
        graph
            .node
            .iter()
            .all(|n| n.op_type != "Identity" && n.op_type != "Dropout"),
        "no dropout or identity at inference"
    );
}

#[test]
fn random_weights_keep_activations_order_one() {
    for role in [Role::Stance, Role::Swing] {
        let w = weights(role, 4);
        let z: Vec<Vec<f32>> = {
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            let n = Normal::new(0.0f32, 1.0).expect("valid normal");
            (0..w.in_ch())
                .map(|_| (0..300).map(|_| n.sample(&mut rng)).collect())
                .collect()
        };
        let y = reference::forward_sequence(&w, &z);
        let all: Vec<f64> = y.iter().flat_map(|c| c[186..].iter().copied()).collect();
        let rms = (all.iter().map(|v| v * v).sum::<f64>() / all.len() as f64).sqrt();
        assert!((0.05..20.0).contains(&rms), "{role}: output rms {rms}");
    }
    assert_eq!(weights(Role::Stance, 4), weights(Role::Stance, 4), "seeded");
    assert_ne!(weights(Role::Stance, 4), weights(Role::Stance, 5));
}

#[test]
fn weight_norm_folds_to_g_times_unit_direction() {
    let v = [3.0f32, 4.0, 0.0, 1.0, 0.0, 0.0];
    let conv = Conv1dWeights::from_weight_norm(1, 3, &v, &[10.0, -2.0], vec![0.5, 0.25])
        .expect("shapes agree");
    let expected = [6.0f32, 8.0, 0.0, -2.0, 0.0, 0.0];
    for (a, b) in conv.weight.iter().zip(expected) {
        assert!((a - b).abs() < 1e-6, "{:?}", conv.weight);
    }
    assert_eq!((conv.out_ch, conv.in_ch, conv.kernel), (2, 1, 3));
    assert!(Conv1dWeights::from_weight_norm(1, 3, &v[..5], &[1.0, 1.0], vec![0.0; 2]).is_err());
}

#[test]
fn writer_refuses_inconsistent_weights() {
    let good = weights(Role::Stance, 1);
    let mut w = good.clone();
    w.blocks[0].downsample = None;
    assert!(matches!(
        tcn_onnx_bytes(&w),
        Err(WeightsError::Downsample { block: 0, .. })
    ));
    let mut w = good.clone();
    w.blocks[2].conv1.weight.pop();
    assert!(matches!(
        tcn_onnx_bytes(&w),
        Err(WeightsError::Length {
            field: "weight",
            ..
        })
    ));
    let mut w = good.clone();
    w.head.bias[0] = f32::NAN;
    assert!(matches!(
        tcn_onnx_bytes(&w),
        Err(WeightsError::NonFinite { .. })
    ));
    let mut w = good;
    w.blocks[1].conv1.in_ch = 63;
    w.blocks[1].conv1.weight.truncate(64 * 63 * 4);
    assert!(matches!(
        tcn_onnx_bytes(&w),
        Err(WeightsError::Shape { what: "in_ch", .. })
    ));
}

#[test]
fn card_round_trips_through_toml_and_refuses_unknown_fields() {
    let f = fixture(Role::Swing);
    let text = f.card.to_toml_string().expect("serialises");
    assert_eq!(ModelCard::from_toml_str(&text).expect("parses"), f.card);
    let extra = text.replacen(
        "receptive_field =",
        "receptive_feild = 1\nreceptive_field =",
        1,
    );
    assert!(matches!(
        ModelCard::from_toml_str(&extra),
        Err(CardError::Parse(_))
    ));
    let extra = text.replacen(
        "horizon_steps = 30",
        "horizon_steps = 30\nlead_ms = 40.0",
        1,
    );
    assert!(matches!(
        ModelCard::from_toml_str(&extra),
        Err(CardError::Parse(_))
    ));
}

#[test]
fn step_refuses_bad_samples_without_touching_history() {
    let f = fixture(Role::Stance);
    let raw = raw_sequence(&f.card, 200, 8);
    let mut a = f.load(ExecMode::Streaming).expect("loads");
    let mut b = f.load(ExecMode::Streaming).expect("loads");
    let mut bad = raw[0].clone();
    bad[5] = f32::NAN;
    for (t, x) in raw.iter().enumerate() {
        if t == 100 {
            assert!(matches!(
                a.step(&bad),
                Err(ModelError::SampleNotFinite { channel: 5 })
            ));
            assert!(matches!(
                a.step(&x[..27]),
                Err(ModelError::SampleLength { got: 27, .. })
            ));
        }
        let ya = a.step(x).expect("steps").to_vec();
        assert_eq!(ya, b.step(x).expect("steps"));
    }
    assert_eq!(a.samples_seen(), 200);
    a.reset().expect("resets");
    assert!(!a.is_warm());
    let mut fresh = f.load(ExecMode::Streaming).expect("loads");
    assert_eq!(
        a.step(&raw[0]).expect("steps"),
        fresh.step(&raw[0]).expect("steps")
    );
}

// ---------------------------------------------------------------- refusals

#[test]
fn refuses_hash_mismatch() {
    let mut f = fixture(Role::Stance);
    f.card.onnx_sha256 = sha256_hex(b"another file");
    refused(f.load(ExecMode::Streaming), "onnx_sha256");
    // A file changed after the card was written.
    let mut f = fixture(Role::Stance);
    f.onnx.push(0);
    refused(f.load(ExecMode::FullWindow), "onnx_sha256");
}

#[test]
fn refuses_role_mismatch() {
    let mut f = fixture(Role::Stance);
    f.card.role = Role::Swing;
    refused(f.load(ExecMode::Streaming), "role");
}

#[test]
fn refuses_channel_count() {
    let mut f = fixture(Role::Stance);
    f.card.input.channels.pop();
    f.card.input.mean.pop();
    f.card.input.std.pop();
    refused(f.load(ExecMode::Streaming), "inputs");
    // A stance model (28 channels, no thigh tilt) offered as the swing model.
    let mut f = fixture(Role::Stance);
    f.req = Requirements::paper(Role::Swing);
    f.card.role = Role::Swing;
    refused(f.load(ExecMode::Streaming), "inputs");
}

#[test]
fn refuses_channel_name_or_order() {
    let mut f = fixture(Role::Swing);
    f.card.input.channels.swap(0, 1);
    let err = refused(f.load(ExecMode::Streaming), "inputs");
    assert!(
        matches!(err, ModelError::ChannelName { index: 0, .. }),
        "{err}"
    );
    let mut f = fixture(Role::Swing);
    f.card.input.channels[28] = "thigh_angle".into();
    let err = refused(f.load(ExecMode::Streaming), "inputs");
    assert!(
        matches!(err, ModelError::ChannelName { index: 28, .. }),
        "{err}"
    );
}

#[test]
fn refuses_statistics_of_wrong_length() {
    let mut f = fixture(Role::Stance);
    f.card.input.mean.push(0.0);
    refused(f.load(ExecMode::Streaming), "norm_mean");
    let mut f = fixture(Role::Stance);
    f.card.input.std.pop();
    refused(f.load(ExecMode::Streaming), "norm_std");
}

#[test]
fn refuses_non_finite_or_non_positive_statistics() {
    for (field, value) in [
        ("norm_mean", f32::NAN),
        ("norm_mean", f32::INFINITY),
        ("norm_std", f32::NAN),
        ("norm_std", f32::INFINITY),
        ("norm_std", 0.0),
        ("norm_std", -1.0),
    ] {
        let mut f = fixture(Role::Stance);
        let v = if field == "norm_mean" {
            &mut f.card.input.mean
        } else {
            &mut f.card.input.std
        };
        v[13] = value;
        let err = refused(f.load(ExecMode::Streaming), field);
        assert!(
            matches!(err, ModelError::Statistic { index: 13, .. }),
            "{err}"
        );
    }
}

#[test]
fn refuses_receptive_field_mismatch() {
    let mut f = fixture(Role::Stance);
    f.card.receptive_field = 186;
    refused(f.load(ExecMode::FullWindow), "receptive_field");
    // The card is right about the graph but the caller was built for another history length.
    let mut f = fixture(Role::Stance);
    f.req.receptive_field = 200;
    refused(f.load(ExecMode::FullWindow), "receptive_field");
}

#[test]
fn refuses_sample_period_mismatch() {
    let mut f = fixture(Role::Stance);
    f.card.sample_period_s = 0.005;
    refused(f.load(ExecMode::Streaming), "sample_period_s");
}

#[test]
fn refuses_card_output_count() {
    let mut f = fixture(Role::Stance);
    f.card.outputs.pop();
    refused(f.load(ExecMode::Streaming), "outputs");
    let mut f = fixture(Role::Swing);
    f.card.outputs.truncate(30);
    refused(f.load(ExecMode::Streaming), "outputs");
}

#[test]
fn refuses_prediction_of_the_wrong_kind() {
    let mut f = fixture(Role::Stance);
    f.card.prediction = Prediction::Horizon { steps: 30 };
    refused(f.load(ExecMode::Streaming), "lead_ms/horizon_steps");
    let mut f = fixture(Role::Swing);
    f.card.prediction = Prediction::Horizon { steps: 29 };
    refused(f.load(ExecMode::Streaming), "horizon_steps");
    let mut f = fixture(Role::Stance);
    f.card.prediction = Prediction::Lead { lead_s: f64::NAN };
    refused(f.load(ExecMode::Streaming), "lead_ms");
}

#[test]
fn refuses_graph_input_channels_differing_from_card() {
    // A 29-channel graph under a correct 28-channel stance card.
    let w = TcnWeights::random(1, 29, 2, PAPER_FILTERS, PAPER_KERNEL, PAPER_LEVELS);
    let proto = tcn_model_proto(&w).expect("valid weights");
    let f = fixture(Role::Stance).with_proto(&proto);
    refused(f.load(ExecMode::Streaming), "graph.input.shape[1]");
}

#[test]
fn refuses_graph_output_channels_differing_from_card() {
    let w = TcnWeights::random(1, 28, 3, PAPER_FILTERS, PAPER_KERNEL, PAPER_LEVELS);
    let proto = tcn_model_proto(&w).expect("valid weights");
    let f = fixture(Role::Stance).with_proto(&proto);
    refused(f.load(ExecMode::Streaming), "graph.output.shape[1]");
}

fn strip_declared_shape(v: &mut pb::ValueInfoProto) {
    if let Some(pb::type_proto::Value::TensorType(t)) =
        v.r#type.as_mut().and_then(|t| t.value.as_mut())
    {
        t.shape = None;
    }
}

#[test]
fn refuses_inferred_output_channels_when_undeclared() {
    // Without a declared output shape only the typed analysis can see the 3-wide head.
    let w = TcnWeights::random(1, 28, 3, PAPER_FILTERS, PAPER_KERNEL, PAPER_LEVELS);
    let mut proto = tcn_model_proto(&w).expect("valid weights");
    let graph = proto.graph.as_mut().expect("graph");
    strip_declared_shape(&mut graph.output[0]);
    let f = fixture(Role::Stance).with_proto(&proto);
    refused(f.load(ExecMode::Streaming), "graph.output.shape (inferred)");
}

#[test]
fn refuses_graph_of_wrong_rank() {
    let mut proto = tcn_model_proto(&weights(Role::Stance, 1)).expect("valid weights");
    let graph = proto.graph.as_mut().expect("graph");
    if let Some(pb::type_proto::Value::TensorType(t)) = graph.input[0]
        .r#type
        .as_mut()
        .and_then(|t| t.value.as_mut())
    {
        t.shape.as_mut().expect("declared").dim.remove(0);
    }
    let f = fixture(Role::Stance).with_proto(&proto);
    refused(f.load(ExecMode::Streaming), "graph.input.rank");

    let mut proto = tcn_model_proto(&weights(Role::Stance, 1)).expect("valid weights");
    let graph = proto.graph.as_mut().expect("graph");
    if let Some(pb::type_proto::Value::TensorType(t)) = graph.output[0]
        .r#type
        .as_mut()
        .and_then(|t| t.value.as_mut())
    {
        t.shape.as_mut().expect("declared").dim.pop();
    }
    let f = fixture(Role::Stance).with_proto(&proto);
    refused(f.load(ExecMode::Streaming), "graph.output.rank");
}

#[test]
fn refuses_last_step_only_graph() {
    // What a naive export of `Linear(y[:, :, -1])` gives: the time axis is sliced away, so the
    // graph cannot stream. Appending Slice(starts=-1) to the head shows up in the inferred shape.
    let mut proto = tcn_model_proto(&weights(Role::Stance, 1)).expect("valid weights");
    let graph = proto.graph.as_mut().expect("graph");
    let head = graph.node.last_mut().expect("head node");
    head.output = vec!["head_seq".into()];
    for (name, v) in [
        ("last.starts", -1i64),
        ("last.ends", i64::MAX),
        ("last.axes", 2),
    ] {
        graph.initializer.push(pb::TensorProto {
            name: name.into(),
            dims: vec![1],
            data_type: pb::tensor_proto::DataType::Int64 as i32,
            int64_data: vec![v],
            ..Default::default()
        });
    }
    graph.node.push(pb::NodeProto {
        input: ["head_seq", "last.starts", "last.ends", "last.axes"]
            .map(String::from)
            .to_vec(),
        output: vec![onnx::OUTPUT_NAME.into()],
        name: "/last/Slice".into(),
        op_type: "Slice".into(),
        ..Default::default()
    });
    strip_declared_shape(&mut graph.output[0]);
    let f = fixture(Role::Stance).with_proto(&proto);
    refused(f.load(ExecMode::Streaming), "graph.output.shape (inferred)");
}

#[test]
fn model_can_move_to_the_control_thread() {
    fn assert_send<T: Send>() {}
    assert_send::<Model>();
}
