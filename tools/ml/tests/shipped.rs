//! The shipped models in `models/`: they load under the runtime's contract checks (so their hashes
//! match their cards), streaming equals the full-window reference on a held-out recording, a
//! card that disagrees with its ONNX is refused naming the field, burn rebuilt from the ONNX
//! computes what tract computes, and integrated gradients on the stance model are complete.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Instant;

use burn::tensor::Device;
use osl_ml::dataset::{self, GenConfig, Recording};
use osl_ml::export;
use osl_ml::ig::integrated_gradients;
use osl_ml::tcn::Tcn;
use osl_ml::train::RoleSpec;
use osl_model::{ExecMode, Model, ModelCard, ModelError, Requirements, Role, read_tcn_weights};
use osl_msgs::Phase;

fn models_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models")
}

fn paths(role: Role) -> (PathBuf, PathBuf) {
    let d = models_dir();
    (
        d.join(format!("{role}.onnx")),
        d.join(format!("{role}.card.toml")),
    )
}

fn load(role: Role, mode: ExecMode) -> Model {
    let (onnx, card) = paths(role);
    Model::load(&onnx, &card, &Requirements::paper(role), mode)
        .unwrap_or_else(|e| panic!("shipped {role} model refused: {e}"))
}

/// A subject outside the shipped training set (ids 1..=18), walking every mode; recorded once
/// for all tests of this file.
fn held_out() -> &'static Recording {
    static REC: OnceLock<Recording> = OnceLock::new();
    REC.get_or_init(|| {
        let cfg = osl_ml::shipped_config();
        let gen_cfg = GenConfig {
            seed: 99,
            subjects: 1,
            strides_per_subject: 12,
            rt: cfg.clone(),
            subject_tables: Default::default(),
        };
        dataset::record_subject(&gen_cfg, 40, |_| {}).expect("records")
    })
}

#[test]
fn shipped_models_stream_exactly_like_the_full_window() {
    let rec = held_out();
    for role in [Role::Stance, Role::Swing] {
        let mut s = load(role, ExecMode::Streaming);
        let mut w = load(role, ExecMode::FullWindow);
        let inputs = RoleSpec { role }.inputs();
        let mut sample = vec![0f32; inputs.len()];
        let mut max = 0f32;
        let n = rec.len().min(1500);
        for t in 0..n {
            for (k, &c) in inputs.iter().enumerate() {
                sample[k] = rec.cols[c][t];
            }
            let a = s.step(&sample).expect("stream").to_vec();
            let b = w.step(&sample).expect("window");
            if t >= 186 {
                for (x, y) in a.iter().zip(b) {
                    max = max.max((x - y).abs());
                }
            }
        }
        assert!(max <= 1e-4, "{role}: streaming vs window max |diff| {max}");
    }
}

fn refused_field(role: Role, edit: impl FnOnce(&mut ModelCard)) -> String {
    let (onnx, card_path) = paths(role);
    let bytes = std::fs::read(&onnx).expect("onnx");
    let mut card = ModelCard::read(&card_path).expect("card");
    edit(&mut card);
    match Model::from_bytes(
        &bytes,
        card,
        &Requirements::paper(role),
        ExecMode::Streaming,
    ) {
        Ok(_) => panic!("{role}: a tampered card was accepted"),
        Err(e @ ModelError::Sha256 { .. }) => format!("onnx_sha256 {e}"),
        Err(e) => format!("{} {e}", e.field().unwrap_or("?")),
    }
}

#[test]
fn a_card_that_disagrees_with_its_onnx_is_refused_naming_the_field() {
    for role in [Role::Stance, Role::Swing] {
        let e = refused_field(role, |c| c.onnx_sha256 = "00".repeat(32));
        assert!(e.starts_with("onnx_sha256"), "{e}");
        // One channel fewer: the card no longer matches the role nor the graph's input width.
        let e = refused_field(role, |c| {
            c.input.channels.pop();
            c.input.mean.pop();
            c.input.std.pop();
        });
        assert!(e.starts_with("inputs"), "{e}");
        let e = refused_field(role, |c| c.input.std[3] = 0.0);
        assert!(e.starts_with("norm_std"), "{e}");
        let e = refused_field(role, |c| c.input.mean[0] = f32::NAN);
        assert!(e.starts_with("norm_mean"), "{e}");
    }
}

#[test]
fn shipped_cards_carry_provenance_and_metrics() {
    for role in [Role::Stance, Role::Swing] {
        let (_, card) = paths(role);
        let c = ModelCard::read(&card).expect("card");
        let p = &c.provenance;
        assert!(p.seed.is_some() && p.data.is_some() && p.epochs.is_some() && p.folds.is_some());
        assert!(!p.metrics.is_empty(), "{role}: no metrics");
        assert!(p.metrics.iter().all(|m| m.value.is_finite()));
    }
}

fn shipped_in_burn(role: Role) -> (Tcn, Vec<u8>, ModelCard) {
    let (onnx, card) = paths(role);
    let bytes = std::fs::read(&onnx).expect("onnx");
    let card = ModelCard::read(&card).expect("card");
    let w = read_tcn_weights(&bytes).unwrap_or_else(|e| panic!("{role}: {e}"));
    let net = Tcn::from_weights(&w, &Device::default()).expect("valid weights");
    (net, bytes, card)
}

#[test]
fn burn_rebuilt_from_the_shipped_onnx_computes_what_tract_computes() {
    let rec = held_out();
    for role in [Role::Stance, Role::Swing] {
        let (net, bytes, card) = shipped_in_burn(role);
        let p = export::parity(&net, &bytes, &card, RoleSpec { role }, rec, 1500)
            .unwrap_or_else(|e| panic!("{role}: {e}"));
        eprintln!(
            "{role}: burn (from ONNX) vs tract streaming: max |diff| {:.3e} over {} steps",
            p.max_abs_diff, p.steps
        );
        assert!(p.steps > 1000);
        assert!(
            p.max_abs_diff < 1e-4,
            "{role}: max |diff| {}",
            p.max_abs_diff
        );
    }
}

#[test]
fn integrated_gradients_on_the_shipped_stance_model_are_complete() {
    let role = Role::Stance;
    let rec = held_out();
    let (net, bytes, card) = shipped_in_burn(role);
    let rf = card.receptive_field;
    let inputs = RoleSpec { role }.inputs();
    // Window ends in stance (the phase the stance model serves), spread over the recording.
    let stance: Vec<usize> = (rf - 1..rec.len())
        .filter(|&t| rec.phase[t] == Phase::Stance as u8)
        .collect();
    assert!(stance.len() > 300, "{} stance samples", stance.len());
    let ends: Vec<usize> = [0.2, 0.5, 0.8]
        .iter()
        .map(|q| stance[(q * stance.len() as f64) as usize])
        .collect();
    // What the deployed runtime predicts at those ends (tract, full window, raw samples in).
    let mut tract = Model::from_bytes(
        &bytes,
        card.clone(),
        &Requirements::paper(role),
        ExecMode::FullWindow,
    )
    .expect("loads");
    let mut deployed = Vec::new();
    let mut sample = vec![0f32; inputs.len()];
    for t in 0..=*ends.iter().max().expect("ends") {
        for (k, &c) in inputs.iter().enumerate() {
            sample[k] = rec.cols[c][t];
        }
        let out = tract.step(&sample).expect("step");
        if ends.contains(&t) {
            deployed.push(out.to_vec());
        }
    }
    let baseline = vec![vec![0f32; rf]; inputs.len()];
    for (w, &end) in ends.iter().enumerate() {
        let x: Vec<Vec<f32>> = inputs
            .iter()
            .enumerate()
            .map(|(k, &c)| {
                let (m, s) = (card.input.mean[k], card.input.std[k]);
                rec.cols[c][end + 1 - rf..=end]
                    .iter()
                    .map(|v| (v - m) / s)
                    .collect()
            })
            .collect();
        for (o, name) in ["knee", "ankle"].iter().enumerate() {
            let t0 = Instant::now();
            let r = integrated_gradients(&net, &x, &baseline, o, 100).expect("ig");
            let secs = t0.elapsed().as_secs_f64();
            let sums = r.channel_sums();
            let mut top: Vec<usize> = (0..sums.len()).collect();
            top.sort_by(|&a, &b| sums[b].abs().total_cmp(&sums[a].abs()));
            let top: Vec<String> = top[..3]
                .iter()
                .map(|&c| format!("{} {:+.4}", card.input.channels[c], sums[c]))
                .collect();
            eprintln!(
                "window {w} (t = {end}) {name}: F(x) {:.5} F(x') {:.5} sum IG {:.5} \
                 completeness error {:.3e}, {secs:.2} s; top channels {}",
                r.f_x,
                r.f_baseline,
                r.total(),
                r.completeness_error,
                top.join(", ")
            );
            assert!(
                (r.f_x - deployed[w][o]).abs() < 1e-4,
                "window {w} {name}: burn F(x) {} vs tract {}",
                r.f_x,
                deployed[w][o]
            );
            // Completeness up to the Riemann sum's discretisation: under 1 % at 100 steps, or,
            // where F(x) - F(x') is small enough for the ReLU kinks along the path to weigh
            // more, shrinking with 4x the steps to under 1 % or to under 1e-3 Nm/kg absolute
            // (0.1 % of stance torque's range; a window whose output is within 0.004 Nm/kg of
            // the baseline's cannot be held to 1 % of that in f32 sums over 5236 inputs).
            if r.completeness_error >= 0.01 {
                let fine = integrated_gradients(&net, &x, &baseline, o, 400).expect("ig");
                let abs_err = (fine.total() - (fine.f_x - fine.f_baseline)).abs();
                eprintln!(
                    "window {w} {name}: 400 steps: completeness error {:.3e} ({abs_err:.2e} \
                     Nm/kg)",
                    fine.completeness_error
                );
                assert!(
                    (fine.completeness_error < 0.01 || abs_err < 1e-3)
                        && fine.completeness_error < r.completeness_error,
                    "window {w} {name}: completeness error {} at 100 steps, {} ({abs_err} Nm/kg) \
                     at 400",
                    r.completeness_error,
                    fine.completeness_error
                );
            }
        }
    }
}
