//! The paper's TCN (Bai, Kolter and Koltun 2018 residual blocks) in burn, with weight
//! normalisation and a per-time-step 1×1 head so that the exported graph streams.
//!
//! Weight normalisation (`w = g · v / ‖v‖` per output channel, PyTorch's `weight_norm` with
//! dim 0) is computed in `forward` from the parameters `v` and `g`; burn 0.22 has no weight-norm
//! layer. [`Tcn::to_weights`] folds it into plain weights with the same routine the ONNX tests
//! use ([`osl_model::Conv1dWeights::from_weight_norm`]).

use anyhow::Context;
use burn::module::{Module, Param};
use burn::nn::{Dropout, DropoutConfig};
use burn::tensor::activation::relu;
use burn::tensor::module::conv1d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor, TensorData};
use osl_model::{BlockWeights, Conv1dWeights, TcnWeights};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Architecture of one network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TcnShape {
    /// Input channels (28 stance, 29 swing).
    pub in_ch: usize,
    /// Outputs per time step (2 stance, 60 swing).
    pub out_ch: usize,
    /// Filters per convolution (64).
    pub filters: usize,
    /// Kernel size (4).
    pub kernel: usize,
    /// Residual blocks (5), dilations 1, 2, 4, …
    pub levels: usize,
}

impl TcnShape {
    /// The paper's network for `in_ch` inputs and `out_ch` outputs: k = 4, 5 levels, 64 filters.
    pub fn paper(in_ch: usize, out_ch: usize) -> Self {
        TcnShape {
            in_ch,
            out_ch,
            filters: 64,
            kernel: 4,
            levels: 5,
        }
    }

    /// Receptive field in samples: 1 + 2 (k − 1)(2^L − 1) (187 for the paper's network).
    pub fn receptive_field(&self) -> usize {
        1 + 2 * (self.kernel - 1) * ((1 << self.levels) - 1)
    }
}

fn tensor1(v: Vec<f32>, device: &Device) -> Tensor<1> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), device)
}

fn tensor3(v: Vec<f32>, shape: [usize; 3], device: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// Values of a tensor, row-major.
pub fn values<const D: usize>(t: Tensor<D>) -> anyhow::Result<Vec<f32>> {
    let data = t.into_data();
    Ok(data
        .as_slice::<f32>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))
        .context("reading tensor values")?
        .to_vec())
}

/// PyTorch's default `Conv1d` initialisation: weight and bias uniform in ±1/√fan_in.
fn uniform(rng: &mut ChaCha8Rng, n: usize, fan_in: usize) -> Vec<f32> {
    let b = 1.0 / (fan_in as f32).sqrt();
    (0..n).map(|_| rng.random_range(-b..b)).collect()
}

/// A causal dilated convolution with weight normalisation.
#[derive(Module, Debug)]
pub struct WnConv {
    v: Param<Tensor<3>>,
    g: Param<Tensor<1>>,
    b: Param<Tensor<1>>,
    dilation: usize,
}

impl WnConv {
    fn new(rng: &mut ChaCha8Rng, out: usize, inp: usize, k: usize, d: usize, dev: &Device) -> Self {
        let v = uniform(rng, out * inp * k, inp * k);
        // g starts at ‖v‖ so that the initial weight equals v, as torch's weight_norm does.
        let g: Vec<f32> = v
            .chunks_exact(inp * k)
            .map(|r| r.iter().map(|x| x * x).sum::<f32>().sqrt())
            .collect();
        let b = uniform(rng, out, inp * k);
        WnConv {
            v: Param::from_tensor(tensor3(v, [out, inp, k], dev)),
            g: Param::from_tensor(tensor1(g, dev)),
            b: Param::from_tensor(tensor1(b, dev)),
            dilation: d,
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let v = self.v.val();
        let [o, _, k] = v.dims();
        let norm = v.clone().powi_scalar(2).sum_dim(2).sum_dim(1).sqrt();
        let w = v * (self.g.val().reshape([o, 1, 1]) / norm);
        let pad = (k - 1) * self.dilation;
        conv1d(
            x,
            w,
            Some(self.b.val()),
            ConvOptions::new_with_padding([1], [(pad, 0)], [self.dilation], 1),
        )
    }

    /// A convolution whose effective weight is `w`: `v = w` and `g = ‖w‖` per output channel,
    /// so `g · v / ‖v‖` gives back `w` up to float rounding.
    fn from_weights(w: &Conv1dWeights, dilation: usize, dev: &Device) -> Self {
        let row = w.in_ch * w.kernel;
        let mut v = w.weight.clone();
        let mut g = Vec::with_capacity(w.out_ch);
        for r in v.chunks_exact_mut(row) {
            let norm = r.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
            if norm > 0.0 {
                g.push(norm as f32);
            } else {
                // An all-zero filter has no direction; any v with g = 0 gives the zero weight
                // without the 0/0 of ‖v‖ = 0.
                r.fill(1.0);
                g.push(0.0);
            }
        }
        WnConv {
            v: Param::from_tensor(tensor3(v, [w.out_ch, w.in_ch, w.kernel], dev)),
            g: Param::from_tensor(tensor1(g, dev)),
            b: Param::from_tensor(tensor1(w.bias.clone(), dev)),
            dilation,
        }
    }

    fn to_weights(&self) -> anyhow::Result<Conv1dWeights> {
        let [_, inp, k] = self.v.val().dims();
        Ok(Conv1dWeights::from_weight_norm(
            inp,
            k,
            &values(self.v.val())?,
            &values(self.g.val())?,
            values(self.b.val())?,
        )?)
    }
}

/// A plain 1×1 convolution (residual downsample and head; no weight norm, as in the reference).
#[derive(Module, Debug)]
pub struct Conv1x1 {
    w: Param<Tensor<3>>,
    b: Param<Tensor<1>>,
}

impl Conv1x1 {
    fn new(rng: &mut ChaCha8Rng, out: usize, inp: usize, dev: &Device) -> Self {
        Conv1x1 {
            w: Param::from_tensor(tensor3(uniform(rng, out * inp, inp), [out, inp, 1], dev)),
            b: Param::from_tensor(tensor1(uniform(rng, out, inp), dev)),
        }
    }

    fn from_weights(w: &Conv1dWeights, dev: &Device) -> Self {
        Conv1x1 {
            w: Param::from_tensor(tensor3(w.weight.clone(), [w.out_ch, w.in_ch, 1], dev)),
            b: Param::from_tensor(tensor1(w.bias.clone(), dev)),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        conv1d(
            x,
            self.w.val(),
            Some(self.b.val()),
            ConvOptions::new([1], [0], [1], 1),
        )
    }

    fn to_weights(&self) -> anyhow::Result<Conv1dWeights> {
        let [out, inp, _] = self.w.val().dims();
        Ok(Conv1dWeights {
            out_ch: out,
            in_ch: inp,
            kernel: 1,
            weight: values(self.w.val())?,
            bias: values(self.b.val())?,
        })
    }
}

/// One residual block.
#[derive(Module, Debug)]
pub struct Block {
    conv1: WnConv,
    conv2: WnConv,
    downsample: Option<Conv1x1>,
    dropout: Dropout,
}

impl Block {
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let y = self.dropout.forward(relu(self.conv1.forward(x.clone())));
        let y = self.dropout.forward(relu(self.conv2.forward(y)));
        let res = match &self.downsample {
            Some(d) => d.forward(x),
            None => x,
        };
        relu(y + res)
    }
}

/// The whole network: `[batch, in_ch, time]` → `[batch, out_ch, time]`, causal at every step.
#[derive(Module, Debug)]
pub struct Tcn {
    blocks: Vec<Block>,
    head: Conv1x1,
}

impl Tcn {
    /// A freshly initialised network (deterministic for `seed`). `dropout` is the probability
    /// used by every block while training (0.2 in the reference TCN).
    pub fn new(shape: TcnShape, dropout: f64, seed: u64, device: &Device) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let f = shape.filters;
        let blocks = (0..shape.levels)
            .map(|level| {
                let n_in = if level == 0 { shape.in_ch } else { f };
                let d = 1 << level;
                Block {
                    conv1: WnConv::new(&mut rng, f, n_in, shape.kernel, d, device),
                    conv2: WnConv::new(&mut rng, f, f, shape.kernel, d, device),
                    downsample: (n_in != f).then(|| Conv1x1::new(&mut rng, f, n_in, device)),
                    dropout: DropoutConfig::new(dropout).init(),
                }
            })
            .collect();
        let head = Conv1x1::new(&mut rng, shape.out_ch, f, device);
        Tcn { blocks, head }
    }

    /// The network with the given (folded) weights, for evaluation: dropout probability 0, and
    /// every weight-normalised convolution set to `v = w`, `g = ‖w‖` per output channel, so the
    /// forward pass computes `w` again (up to float rounding). Gives the same function as the
    /// ONNX written from `weights`, e.g. to run gradient-based analyses on a shipped file
    /// ([`osl_model::read_tcn_weights`]).
    pub fn from_weights(weights: &TcnWeights, device: &Device) -> anyhow::Result<Tcn> {
        weights.validate()?;
        let blocks = weights
            .blocks
            .iter()
            .map(|b| Block {
                conv1: WnConv::from_weights(&b.conv1, b.dilation, device),
                conv2: WnConv::from_weights(&b.conv2, b.dilation, device),
                downsample: b
                    .downsample
                    .as_ref()
                    .map(|d| Conv1x1::from_weights(d, device)),
                dropout: DropoutConfig::new(0.0).init(),
            })
            .collect();
        Ok(Tcn {
            blocks,
            head: Conv1x1::from_weights(&weights.head, device),
        })
    }

    /// Input channels.
    pub fn in_ch(&self) -> usize {
        self.blocks
            .first()
            .map_or(self.head.w.val().dims()[1], |b| b.conv1.v.val().dims()[1])
    }

    /// Outputs per time step.
    pub fn out_ch(&self) -> usize {
        self.head.w.val().dims()[0]
    }

    /// The device the parameters live on.
    pub fn device(&self) -> Device {
        self.head.w.val().device()
    }

    /// Runs the network over whole sequences.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let mut h = x;
        for b in &self.blocks {
            h = b.forward(h);
        }
        self.head.forward(h)
    }

    /// The same network with its outputs mapped `y -> y * scale[o] + bias[o]`, folded into the
    /// head (training runs on z-scored labels; the shipped network predicts physical units).
    pub fn with_output_affine(self, scale: &[f32], bias: &[f32]) -> anyhow::Result<Tcn> {
        let w = self.head.w.val();
        let [out, inp, _] = w.dims();
        anyhow::ensure!(
            scale.len() == out && bias.len() == out,
            "output affine for {} outputs, head has {out}",
            scale.len()
        );
        let dev = w.device();
        let wv = values(w)?;
        let bv = values(self.head.b.val())?;
        let w2: Vec<f32> = wv
            .iter()
            .enumerate()
            .map(|(i, v)| v * scale[i / inp])
            .collect();
        let b2: Vec<f32> = bv
            .iter()
            .enumerate()
            .map(|(o, v)| v * scale[o] + bias[o])
            .collect();
        Ok(Tcn {
            blocks: self.blocks,
            head: Conv1x1 {
                w: Param::from_tensor(tensor3(w2, [out, inp, 1], &dev)),
                b: Param::from_tensor(tensor1(b2, &dev)),
            },
        })
    }

    /// The trained weights with weight norm folded, in the layout the ONNX writer takes.
    pub fn to_weights(&self) -> anyhow::Result<TcnWeights> {
        let blocks = self
            .blocks
            .iter()
            .map(|b| {
                Ok(BlockWeights {
                    dilation: b.conv1.dilation,
                    conv1: b.conv1.to_weights()?,
                    conv2: b.conv2.to_weights()?,
                    downsample: b.downsample.as_ref().map(|d| d.to_weights()).transpose()?,
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let w = TcnWeights {
            blocks,
            head: self.head.to_weights()?,
        };
        w.validate()?;
        Ok(w)
    }
}

/// A `[1, C, T]` tensor from channel-major rows (`rows[c][t]`).
pub fn sequence_tensor(rows: &[&[f32]], device: &Device) -> Tensor<3> {
    let t = rows.first().map_or(0, |r| r.len());
    let mut v = Vec::with_capacity(rows.len() * t);
    for r in rows {
        v.extend_from_slice(r);
    }
    tensor3(v, [1, rows.len(), t], device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn receptive_field_is_the_papers() {
        assert_eq!(TcnShape::paper(28, 2).receptive_field(), 187);
    }

    #[test]
    fn output_is_causal() {
        // Changing the input at time 200 must not change any output before 200, and must change
        // the output at 200.
        let dev = Device::default();
        let net = Tcn::new(TcnShape::paper(3, 2), 0.0, 1, &dev);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let n = 3 * 300;
        let a: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut b = a.clone();
        for c in 0..3 {
            b[c * 300 + 200] += 1.0;
        }
        let ya = values(net.forward(tensor3(a, [1, 3, 300], &dev))).expect("a");
        let yb = values(net.forward(tensor3(b, [1, 3, 300], &dev))).expect("b");
        for o in 0..2 {
            for t in 0..200 {
                assert_eq!(ya[o * 300 + t], yb[o * 300 + t], "output {o} t {t}");
            }
        }
        assert!((0..2).any(|o| ya[o * 300 + 200] != yb[o * 300 + 200]));
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn from_weights_reproduces_the_trained_network() {
        let dev = Device::default();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let x: Vec<f32> = (0..28 * 300).map(|_| rng.random_range(-2.0..2.0)).collect();
        for seed in [1, 2] {
            let net = Tcn::new(TcnShape::paper(28, 2), 0.0, seed, &dev);
            let w = net.to_weights().expect("weights");
            let back = Tcn::from_weights(&w, &dev).expect("valid weights");
            assert_eq!((back.in_ch(), back.out_ch()), (28, 2));
            let ya = values(net.forward(tensor3(x.clone(), [1, 28, 300], &dev))).expect("a");
            let yb = values(back.forward(tensor3(x.clone(), [1, 28, 300], &dev))).expect("b");
            let d = max_diff(&ya, &yb);
            assert!(d < 1e-5, "seed {seed}: max |diff| {d}");
            // Folding the rebuilt network gives the same weights again, to rounding.
            let w2 = back.to_weights().expect("weights");
            for (b1, b2) in w.blocks.iter().zip(&w2.blocks) {
                assert_eq!(b1.dilation, b2.dilation);
                assert!(max_diff(&b1.conv1.weight, &b2.conv1.weight) < 1e-6);
                assert!(max_diff(&b1.conv2.weight, &b2.conv2.weight) < 1e-6);
            }
        }
    }

    #[test]
    fn from_weights_matches_the_plain_reference() {
        // An independent forward pass (plain loops in osl-model), on weights burn never saw,
        // with an all-zero filter (g = 0 path) and a non-paper shape.
        let mut w = TcnWeights::random(6, 5, 3, 8, 3, 3);
        w.blocks[1].conv2.weight[..8 * 3].fill(0.0);
        let dev = Device::default();
        let net = Tcn::from_weights(&w, &dev).expect("valid weights");
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let x: Vec<Vec<f32>> = (0..5)
            .map(|_| (0..80).map(|_| rng.random_range(-2.0..2.0)).collect())
            .collect();
        let rows: Vec<&[f32]> = x.iter().map(|r| r.as_slice()).collect();
        let y = values(net.forward(sequence_tensor(&rows, &dev))).expect("y");
        let r = osl_model::reference::forward_sequence(&w, &x);
        let flat: Vec<f32> = r.iter().flatten().map(|v| *v as f32).collect();
        let d = max_diff(&y, &flat);
        assert!(d < 1e-4, "burn vs reference max |diff| {d}");
        assert!(
            Tcn::from_weights(
                &TcnWeights {
                    blocks: vec![],
                    ..w
                },
                &dev
            )
            .is_err()
        );
    }

    #[test]
    fn output_affine_maps_each_output() {
        let dev = Device::default();
        let net = Tcn::new(TcnShape::paper(3, 2), 0.0, 1, &dev);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let x: Vec<f32> = (0..3 * 50).map(|_| rng.random_range(-1.0..1.0)).collect();
        let y = values(net.forward(tensor3(x.clone(), [1, 3, 50], &dev))).expect("y");
        let mapped = net
            .with_output_affine(&[2.0, 0.5], &[1.0, -3.0])
            .expect("two outputs");
        let z = values(mapped.forward(tensor3(x, [1, 3, 50], &dev))).expect("z");
        for t in 0..50 {
            assert!((z[t] - (2.0 * y[t] + 1.0)).abs() < 1e-5);
            assert!((z[50 + t] - (0.5 * y[50 + t] - 3.0)).abs() < 1e-5);
        }
    }
}
