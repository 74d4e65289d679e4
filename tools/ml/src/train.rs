//! Training: z-score statistics from the training subjects, mode-resampled long sequences with a
//! per-step loss, Adam on MSE, early stopping on held-out validation subjects.

use std::time::Instant;

use anyhow::ensure;
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use indicatif::{ProgressBar, ProgressStyle};
use osl_model::Role;
use osl_msgs::{Mode, N_CHANNELS, Phase, SWING_HORIZON};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::dataset::{Recording, col};
use crate::tcn::{Tcn, TcnShape, values};

/// Which columns a role reads and predicts, and on which samples its loss counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RoleSpec {
    /// The role.
    pub role: Role,
}

impl RoleSpec {
    /// Input columns of [`Recording::cols`], in the model's channel order.
    pub fn inputs(&self) -> Vec<usize> {
        let mut v: Vec<usize> = (col::CH0..col::CH0 + N_CHANNELS).collect();
        if self.role == Role::Swing {
            v.push(col::THIGH_TILT);
        }
        v
    }

    /// Label columns, in the model's output order ([`osl_model::Role::standard_outputs`]).
    pub fn outputs(&self) -> Vec<usize> {
        match self.role {
            Role::Stance => vec![col::Y_KNEE_TAU, col::Y_ANKLE_TAU],
            // Interleaved (knee +10 ms, ankle +10 ms, knee +20 ms, …): the card's standard order.
            Role::Swing => (0..SWING_HORIZON)
                .flat_map(|k| [col::Y_POS0 + k, col::Y_POS0 + SWING_HORIZON + k])
                .collect(),
        }
    }

    /// The phase (of the load-cell phase machine, as at deployment) whose samples train this role.
    pub fn phase(&self) -> u8 {
        match self.role {
            Role::Stance => Phase::Stance as u8,
            Role::Swing => Phase::Swing as u8,
        }
    }

    /// The network for this role.
    pub fn shape(&self) -> TcnShape {
        TcnShape::paper(self.inputs().len(), self.outputs().len())
    }
}

/// Per-channel z-score statistics.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Norm {
    /// Mean per input channel.
    pub mean: Vec<f32>,
    /// Standard deviation per input channel (> 0).
    pub std: Vec<f32>,
}

impl Norm {
    /// Statistics over every sample of `recs` (the training subjects only).
    pub fn fit(recs: &[&Recording], inputs: &[usize]) -> Norm {
        let (mean, std) = inputs
            .iter()
            .map(|&c| mean_std(recs.iter().flat_map(|r| r.cols[c].iter().copied())))
            .unzip();
        Norm { mean, std }
    }
}

/// Mean and standard deviation of `values`; a constant (or empty) series gets unit scale, not a
/// division by 0 later (possible in tiny test sets).
fn mean_std(values: impl Iterator<Item = f32>) -> (f32, f32) {
    let (mut n, mut s, mut s2) = (0f64, 0f64, 0f64);
    for x in values {
        let x = f64::from(x);
        n += 1.0;
        s += x;
        s2 += x * x;
    }
    let m = s / n.max(1.0);
    let var = (s2 / n.max(1.0) - m * m).max(0.0);
    (m as f32, if var > 1e-12 { var.sqrt() as f32 } else { 1.0 })
}

/// Per-output z-score statistics of the labels, over the loss-bearing samples of the training
/// subjects. Training runs on z-scored labels so that every output weighs the same in the loss
/// (raw swing labels would let the knee, whose excursion is several times the ankle's, dominate,
/// and the head would start far off the labels' scale); the trained head is then mapped back to
/// physical units ([`Tcn::with_output_affine`]), so the shipped network and the card carry no
/// output statistics.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OutNorm {
    /// Mean per output.
    pub mean: Vec<f32>,
    /// Standard deviation per output (> 0).
    pub std: Vec<f32>,
}

impl OutNorm {
    /// Statistics of the labels of `data` on its loss-bearing samples (in phase, not near a
    /// fall).
    pub fn fit(data: &[Prepared]) -> OutNorm {
        let o = data.first().map_or(0, |p| p.y.len() / p.len.max(1));
        let (mean, std) = (0..o)
            .map(|j| {
                mean_std(data.iter().flat_map(|p| {
                    p.y[j * p.len..(j + 1) * p.len]
                        .iter()
                        .zip(&p.in_phase)
                        .filter(|(_, on)| **on)
                        .map(|(v, _)| *v)
                }))
            })
            .unzip();
        OutNorm { mean, std }
    }
}

/// One subject prepared for a role: z-scored inputs and labels, channel-major.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// Subject id.
    pub subject: u8,
    /// Samples.
    pub len: usize,
    /// `[in_ch][len]` z-scored inputs, flattened.
    pub x: Vec<f32>,
    /// `[out_ch][len]` labels, flattened.
    pub y: Vec<f32>,
    /// Mode per sample.
    pub mode: Vec<u8>,
    /// Whether the sample is in this role's phase (and not near a fall of the demonstrator).
    pub in_phase: Vec<bool>,
}

impl Prepared {
    /// Prepares `rec` for `spec` with statistics `norm`.
    pub fn new(rec: &Recording, spec: RoleSpec, norm: &Norm) -> Prepared {
        let n = rec.len();
        let mut x = Vec::with_capacity(spec.inputs().len() * n);
        for (i, &c) in spec.inputs().iter().enumerate() {
            let (m, s) = (norm.mean[i], norm.std[i]);
            x.extend(rec.cols[c].iter().map(|v| (v - m) / s));
        }
        let mut y = Vec::with_capacity(spec.outputs().len() * n);
        for &c in &spec.outputs() {
            y.extend_from_slice(&rec.cols[c]);
        }
        Prepared {
            subject: rec.info.id,
            len: n,
            x,
            y,
            mode: rec.mode.clone(),
            // Samples near a fall of the demonstrator are not demonstrations of good control.
            in_phase: rec
                .phase
                .iter()
                .zip(&rec.near_fall)
                .map(|(&p, &f)| p == spec.phase() && f == 0)
                .collect(),
        }
    }
}

/// Training hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrainConfig {
    /// Seed of initialisation and sampling.
    pub seed: u64,
    /// Sequences per batch.
    pub batch: usize,
    /// Loss-bearing steps per sequence (after the receptive-field warm-up).
    pub loss_steps: usize,
    /// Batches per epoch (an epoch is a fixed budget of resampled sequences).
    pub steps_per_epoch: usize,
    /// Largest number of epochs.
    pub max_epochs: usize,
    /// Early-stopping patience, epochs without a better validation loss.
    pub patience: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// Dropout probability in every block.
    pub dropout: f64,
    /// Validation sequences (fixed for the whole run).
    pub val_sequences: usize,
    /// Share of resampled sequences per mode, in [`Mode::WALKING`] order (LW, RA, RD, SA, SD).
    pub mode_mix: [f64; 5],
}

impl TrainConfig {
    /// The settings of the shipped models.
    pub fn shipped(seed: u64) -> Self {
        TrainConfig {
            seed,
            batch: 16,
            loss_steps: 300,
            steps_per_epoch: 60,
            max_epochs: 14,
            patience: 3,
            lr: 1e-3,
            dropout: 0.2,
            val_sequences: 64,
            mode_mix: [0.6, 0.1, 0.1, 0.1, 0.1],
        }
    }
}

/// What happened in one epoch.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpochLog {
    /// Epoch number from 1.
    pub epoch: usize,
    /// Mean training loss over the epoch (MSE of z-scored labels, see [`OutNorm`]).
    pub train_loss: f64,
    /// Validation loss on the fixed validation sequences (MSE of z-scored labels).
    pub val_loss: f64,
    /// Loss-bearing samples per mode this epoch (LW, RA, RD, SA, SD).
    pub samples_per_mode: [u64; 5],
    /// Wall time of the epoch, s.
    pub wall_s: f64,
}

/// The result of a training run.
pub struct Trained {
    /// The network with the best validation loss (not autodiff).
    pub model: Tcn,
    /// Statistics the inputs were z-scored with.
    pub norm: Norm,
    /// Per-epoch log.
    pub epochs: Vec<EpochLog>,
    /// Epoch whose weights were kept.
    pub best_epoch: usize,
    /// Validation loss of the freshly initialised network (the smoke test compares against it).
    pub initial_val_loss: f64,
    /// Wall time, s.
    pub wall_s: f64,
    /// The kept network before its head was mapped to physical units, with the label statistics
    /// it was trained on: what a fine-tuning run ([`Init`]) continues from.
    pub raw: (Tcn, OutNorm),
}

/// Where a training run starts: a fresh network, or a previous run's network with its input and
/// label statistics (fine-tuning on more data, as the on-policy rounds do, keeps what the
/// network has learned and its z-scoring, so that a few epochs suffice).
#[derive(Clone, Copy)]
pub enum Init<'a> {
    /// A freshly initialised network; statistics fitted to the training data.
    Fresh,
    /// Continue from this run's kept network, with its statistics.
    From(&'a Trained),
}

/// One sampled sequence: where it starts and which mode its loss counts.
#[derive(Debug, Clone, Copy)]
struct Chunk {
    subject: usize,
    start: usize,
    mode: u8,
}

struct Sampler {
    anchors: [Vec<(usize, usize)>; 5],
    lens: Vec<usize>,
    mix: [f64; 5],
    len: usize,
    warm: usize,
}

impl Sampler {
    fn new(data: &[Prepared], cfg: &TrainConfig, warm: usize) -> anyhow::Result<Self> {
        let len = warm + cfg.loss_steps;
        let mut anchors: [Vec<(usize, usize)>; 5] = Default::default();
        // A trial shorter than one sequence (a recording cut by a missed deadline) gives none;
        // only data without any long enough trial is refused.
        let short: Vec<String> = data
            .iter()
            .filter(|p| p.len < len)
            .map(|p| format!("subject {}: {} samples", p.subject, p.len))
            .collect();
        ensure!(
            short.len() < data.len(),
            "no trial is long enough: a training sequence needs {len} samples ({})",
            short.join(", ")
        );
        if !short.is_empty() {
            eprintln!(
                "left out {} trial(s) shorter than a training sequence of {len} samples: {}",
                short.len(),
                short.join(", ")
            );
        }
        for (s, p) in data.iter().enumerate() {
            if p.len < len {
                continue;
            }
            for t in warm..p.len {
                if p.in_phase[t]
                    && let Some(m) = Mode::WALKING.iter().position(|m| *m as u8 == p.mode[t])
                {
                    anchors[m].push((s, t));
                }
            }
        }
        let mut mix = cfg.mode_mix;
        for (m, a) in anchors.iter().enumerate() {
            // A mode absent from the data (tiny test sets) cannot be drawn; the others share its part.
            if a.is_empty() {
                mix[m] = 0.0;
            }
        }
        ensure!(
            mix.iter().sum::<f64>() > 0.0,
            "no sample of any walking mode in this role's phase"
        );
        Ok(Sampler {
            anchors,
            lens: data.iter().map(|p| p.len).collect(),
            mix,
            len,
            warm,
        })
    }

    fn draw(&self, rng: &mut ChaCha8Rng) -> Chunk {
        let total: f64 = self.mix.iter().sum();
        let mut u = rng.random_range(0.0..total);
        let mut m = 0;
        while m < 4 && (u >= self.mix[m] || self.mix[m] == 0.0) {
            u -= self.mix[m];
            m += 1;
        }
        while self.anchors[m].is_empty() {
            m = (m + 1) % 5;
        }
        let (s, t) = self.anchors[m][rng.random_range(0..self.anchors[m].len())];
        // The anchor lands anywhere in the loss-bearing part of the sequence.
        let off = rng.random_range(0..self.len - self.warm);
        let start = (t + 1)
            .saturating_sub(self.warm + off + 1)
            .min(self.lens[s] - self.len);
        Chunk {
            subject: s,
            start,
            mode: Mode::WALKING[m] as u8,
        }
    }
}

/// Builds the batch tensors: inputs `[B, C, L]`, labels `[B, O, L]`, loss weights `[B, 1, L]`.
/// Returns also the number of loss-bearing samples per mode.
fn batch(
    data: &[Prepared],
    out_norm: &OutNorm,
    chunks: &[Chunk],
    len: usize,
    warm: usize,
    device: &Device,
) -> (Tensor<3>, Tensor<3>, Tensor<3>, f32, [u64; 5]) {
    let b = chunks.len();
    let c = data[0].x.len() / data[0].len;
    let o = data[0].y.len() / data[0].len;
    let mut x = Vec::with_capacity(b * c * len);
    let mut y = Vec::with_capacity(b * o * len);
    let mut w = Vec::with_capacity(b * len);
    let mut per_mode = [0u64; 5];
    for ch in chunks {
        let p = &data[ch.subject];
        for i in 0..c {
            let row = &p.x[i * p.len..(i + 1) * p.len];
            x.extend_from_slice(&row[ch.start..ch.start + len]);
        }
        for i in 0..o {
            let row = &p.y[i * p.len..(i + 1) * p.len];
            let (m, sd) = (out_norm.mean[i], out_norm.std[i]);
            y.extend(row[ch.start..ch.start + len].iter().map(|v| (v - m) / sd));
        }
        let m = Mode::WALKING
            .iter()
            .position(|m| *m as u8 == ch.mode)
            .unwrap_or(0);
        for k in 0..len {
            let t = ch.start + k;
            // Standing samples bear loss in whichever sequence holds them: the mode mix is over
            // the walking modes, but the leg must hold a standing user too (a network that
            // never learned standing torques let the knee sink under a standing user).
            let on = k >= warm
                && p.in_phase[t]
                && (p.mode[t] == ch.mode || p.mode[t] == Mode::Standing as u8);
            if on {
                per_mode[m] += 1;
            }
            w.push(if on { 1.0f32 } else { 0.0 });
        }
    }
    let count: f32 = w.iter().sum();
    (
        Tensor::from_data(TensorData::new(x, [b, c, len]), device),
        Tensor::from_data(TensorData::new(y, [b, o, len]), device),
        Tensor::from_data(TensorData::new(w, [b, 1, len]), device),
        count,
        per_mode,
    )
}

/// Weighted MSE: mean over loss-bearing samples and outputs.
fn loss(pred: Tensor<3>, y: Tensor<3>, w: Tensor<3>, count: f32, outputs: usize) -> Tensor<1> {
    let d = (pred - y) * w;
    (d.clone() * d).sum() / (count.max(1.0) * outputs as f32)
}

/// Trains a fresh network of `spec` on `train`, early-stopping on `val` (different subjects).
pub fn train(
    spec: RoleSpec,
    train: &[&Recording],
    val: &[&Recording],
    cfg: &TrainConfig,
    show_progress: bool,
) -> anyhow::Result<Trained> {
    train_from(spec, train, val, cfg, show_progress, Init::Fresh)
}

/// [`train`] starting from `init`; the result's first epoch is the first epoch of this run (the
/// kept network is the initial one when no epoch improves on its validation loss).
pub fn train_from(
    spec: RoleSpec,
    train: &[&Recording],
    val: &[&Recording],
    cfg: &TrainConfig,
    show_progress: bool,
    init: Init<'_>,
) -> anyhow::Result<Trained> {
    ensure!(!train.is_empty(), "no training subjects");
    ensure!(!val.is_empty(), "no validation subjects");
    let t0 = Instant::now();
    let shape = spec.shape();
    let warm = shape.receptive_field() - 1;
    let norm = match init {
        Init::Fresh => Norm::fit(train, &spec.inputs()),
        Init::From(t) => t.norm.clone(),
    };
    let tr: Vec<Prepared> = train
        .iter()
        .map(|r| Prepared::new(r, spec, &norm))
        .collect();
    let va: Vec<Prepared> = val.iter().map(|r| Prepared::new(r, spec, &norm)).collect();
    let out_norm = match init {
        Init::Fresh => OutNorm::fit(&tr),
        Init::From(t) => t.raw.1.clone(),
    };
    let sampler = Sampler::new(&tr, cfg, warm)?;
    let vsampler = Sampler::new(&va, cfg, warm)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut vrng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x005E_ED0F_0A11);
    let val_chunks: Vec<Chunk> = (0..cfg.val_sequences)
        .map(|_| vsampler.draw(&mut vrng))
        .collect();
    let plain = Device::default();
    let device = plain.clone().autodiff();
    device.seed(cfg.seed);
    let mut model = match init {
        Init::Fresh => Tcn::new(shape, cfg.dropout, cfg.seed, &device),
        Init::From(t) => {
            ensure!(
                t.raw.0.in_ch() == shape.in_ch && t.raw.0.out_ch() == shape.out_ch,
                "fine-tuning a {}-in {}-out network as {:?}",
                t.raw.0.in_ch(),
                t.raw.0.out_ch(),
                spec.role
            );
            t.raw.0.clone().train()
        }
    };
    let mut optim = AdamConfig::new().init();
    let outputs = shape.out_ch;
    let (vx, vy, vw, vcount, _) = batch(&va, &out_norm, &val_chunks, sampler.len, warm, &plain);
    let validate = |m: &Tcn| -> anyhow::Result<f64> {
        let v = m.valid();
        let l = loss(
            v.forward(vx.clone()),
            vy.clone(),
            vw.clone(),
            vcount,
            outputs,
        );
        Ok(f64::from(values(l)?[0]))
    };
    let initial_val_loss = validate(&model)?;
    // A fine-tuning run keeps its starting point unless an epoch beats it.
    let mut best = match init {
        Init::Fresh => (f64::INFINITY, 0usize, model.valid()),
        Init::From(_) => (initial_val_loss, 0usize, model.valid()),
    };
    let mut epochs = Vec::new();
    let bar = if show_progress {
        let b = ProgressBar::new((cfg.max_epochs * cfg.steps_per_epoch) as u64);
        b.set_style(
            ProgressStyle::with_template(
                "{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} batches  {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        b.set_prefix(format!("{:?}", spec.role).to_lowercase());
        b
    } else {
        ProgressBar::hidden()
    };
    for epoch in 1..=cfg.max_epochs {
        let te = Instant::now();
        let mut sum = 0.0;
        let mut per_mode = [0u64; 5];
        for _ in 0..cfg.steps_per_epoch {
            let chunks: Vec<Chunk> = (0..cfg.batch).map(|_| sampler.draw(&mut rng)).collect();
            let (x, y, w, count, pm) = batch(&tr, &out_norm, &chunks, sampler.len, warm, &device);
            for (a, b) in per_mode.iter_mut().zip(pm) {
                *a += b;
            }
            let l = loss(model.forward(x), y, w, count, outputs);
            let lv = f64::from(values(l.clone())?[0]);
            ensure!(lv.is_finite(), "training loss became {lv} in epoch {epoch}");
            sum += lv;
            let grads = GradientsParams::from_grads(l.backward(), &model);
            model = optim.step(cfg.lr, model, grads);
            bar.inc(1);
        }
        let val_loss = validate(&model)?;
        let log = EpochLog {
            epoch,
            train_loss: sum / cfg.steps_per_epoch as f64,
            val_loss,
            samples_per_mode: per_mode,
            wall_s: te.elapsed().as_secs_f64(),
        };
        bar.set_message(format!(
            "epoch {epoch}: train {:.4} val {:.4} (best {:.4})",
            log.train_loss,
            val_loss,
            best.0.min(val_loss)
        ));
        if show_progress {
            // One line per epoch as well: the bar is invisible when stderr is not a terminal.
            eprintln!(
                "{:?} epoch {epoch}: train {:.5} val {:.5} ({:.0} s)",
                spec.role, log.train_loss, val_loss, log.wall_s
            );
        }
        epochs.push(log);
        if val_loss < best.0 {
            best = (val_loss, epoch, model.valid());
        } else if epoch - best.1 >= cfg.patience {
            break;
        }
    }
    bar.finish();
    let raw = (best.2.clone(), out_norm.clone());
    Ok(Trained {
        model: best.2.with_output_affine(&out_norm.std, &out_norm.mean)?,
        norm,
        epochs,
        best_epoch: best.1,
        initial_val_loss,
        wall_s: t0.elapsed().as_secs_f64(),
        raw,
    })
}

/// Runs `model` over a whole prepared recording in one forward pass; returns `[out_ch][len]`.
pub fn predict(model: &Tcn, p: &Prepared, device: &Device) -> anyhow::Result<Vec<f32>> {
    let c = p.x.len() / p.len;
    let x = Tensor::from_data(TensorData::new(p.x.clone(), [1, c, p.len]), device);
    values(model.forward(x))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn norm_is_mean_and_population_std() {
        let mut rec = crate::dataset::Recording {
            info: crate::dataset::SubjectInfo::unscaled(1, 70.0),
            mode: vec![2; 4],
            stance: vec![1; 4],
            phase: vec![0; 4],
            near_fall: vec![0; 4],
            cols: vec![vec![0.0; 4]; col::COUNT],
        };
        rec.cols[col::CH0] = vec![1.0, 2.0, 3.0, 4.0];
        let n = Norm::fit(&[&rec], &[col::CH0, col::CH0 + 1]);
        assert!((n.mean[0] - 2.5).abs() < 1e-6);
        assert!((n.std[0] - 1.25f32.sqrt()).abs() < 1e-6);
        // The constant channel gets unit scale.
        assert_eq!(n.std[1], 1.0);
    }
}
