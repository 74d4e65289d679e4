//! ONNX export with the model card, and the parity check against tract.

use std::path::{Path, PathBuf};

use anyhow::{Context, ensure};
use burn::tensor::Device;
use osl_model::{
    ExecMode, Model, ModelCard, Prediction, Provenance, Requirements, Role, tcn_onnx_bytes,
};
use osl_msgs::SWING_HORIZON;

use crate::dataset::{Recording, STANCE_LEAD};
use crate::tcn::Tcn;
use crate::train::{Norm, Prepared, RoleSpec, predict};

/// The card's prediction for a role: the stance lead or the 30-step horizon.
pub fn prediction(role: Role) -> Prediction {
    match role {
        Role::Stance => Prediction::Lead {
            lead_s: STANCE_LEAD as f64 * 0.01,
        },
        Role::Swing => Prediction::Horizon {
            steps: SWING_HORIZON,
        },
    }
}

/// The ONNX bytes and card of a trained network.
pub fn onnx_and_card(
    model: &Tcn,
    norm: &Norm,
    role: Role,
    provenance: Provenance,
) -> anyhow::Result<(Vec<u8>, ModelCard)> {
    let weights = model.to_weights()?;
    let bytes = tcn_onnx_bytes(&weights)?;
    let card = ModelCard::for_role(
        role,
        &bytes,
        weights.receptive_field(),
        norm.mean.clone(),
        norm.std.clone(),
        prediction(role),
        provenance,
    );
    // Refuse to write a pair the runtime would refuse.
    Model::from_bytes(
        &bytes,
        card.clone(),
        &Requirements::paper(role),
        ExecMode::Streaming,
    )
    .context("the exported model does not load")?;
    Ok((bytes, card))
}

/// Writes `<dir>/<name>.onnx` and `<dir>/<name>.card.toml`.
pub fn write(
    dir: &Path,
    name: &str,
    bytes: &[u8],
    card: &ModelCard,
) -> anyhow::Result<(PathBuf, PathBuf)> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let onnx = dir.join(format!("{name}.onnx"));
    let card_path = dir.join(format!("{name}.card.toml"));
    std::fs::write(&onnx, bytes).with_context(|| format!("writing {}", onnx.display()))?;
    card.write(&card_path)?;
    Ok((onnx, card_path))
}

/// Result of comparing tract's streaming execution with burn's forward pass.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Parity {
    /// Largest absolute difference over every output and every compared step.
    pub max_abs_diff: f32,
    /// Steps compared (t ≥ receptive field − 1).
    pub steps: usize,
}

/// Streams `rec`'s first `len` samples through tract (the exported ONNX + card, one sample per
/// tick) and compares every output with burn's full-sequence forward pass of the same network,
/// for t ≥ 186.
pub fn parity(
    model: &Tcn,
    bytes: &[u8],
    card: &ModelCard,
    spec: RoleSpec,
    rec: &Recording,
    len: usize,
) -> anyhow::Result<Parity> {
    let len = len.min(rec.len());
    let norm = Norm {
        mean: card.input.mean.clone(),
        std: card.input.std.clone(),
    };
    let mut p = Prepared::new(rec, spec, &norm);
    // Keep only the first `len` samples of every channel.
    let c = p.x.len() / p.len;
    let o = p.y.len() / p.len;
    p.x = (0..c)
        .flat_map(|i| p.x[i * p.len..i * p.len + len].to_vec())
        .collect();
    p.y = vec![0.0; o * len];
    p.len = len;
    let reference = predict(model, &p, &Device::default())?;
    let mut m = Model::from_bytes(
        bytes,
        card.clone(),
        &Requirements::paper(spec.role),
        ExecMode::Streaming,
    )?;
    let inputs = spec.inputs();
    let warm = card.receptive_field - 1;
    let mut max = 0f32;
    let mut steps = 0;
    let mut sample = vec![0f32; inputs.len()];
    for t in 0..len {
        for (k, &ci) in inputs.iter().enumerate() {
            sample[k] = rec.cols[ci][t];
        }
        let out = m.step(&sample)?;
        ensure!(
            out.len() == o,
            "tract gives {} outputs, burn {o}",
            out.len()
        );
        if t >= warm {
            steps += 1;
            for (j, v) in out.iter().enumerate() {
                max = max.max((v - reference[j * len + t]).abs());
            }
        }
    }
    Ok(Parity {
        max_abs_diff: max,
        steps,
    })
}
