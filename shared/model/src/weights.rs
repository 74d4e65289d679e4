//! Plain weight containers for a Bai et al. (2018) TCN, independent of any framework, so that
//! the training code can hand trained weights to the same ONNX writer the tests use.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Why a set of weights does not describe a valid TCN.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WeightsError {
    /// A tensor has the wrong number of elements for its declared shape.
    #[error("{name}: {field} has {found} elements, shape needs {expected}")]
    Length {
        /// Which convolution (e.g. `network.0.conv1`).
        name: String,
        /// `weight` or `bias`.
        field: &'static str,
        /// Elements the declared shape needs.
        expected: usize,
        /// Elements present.
        found: usize,
    },
    /// Two layers that must connect do not agree on a channel count or kernel size.
    #[error("{name}: {what}: expected {expected}, found {found}")]
    Shape {
        /// Which layer.
        name: String,
        /// Which dimension disagrees.
        what: &'static str,
        /// What the neighbouring layer implies.
        expected: usize,
        /// What this layer declares.
        found: usize,
    },
    /// The residual 1×1 convolution is present exactly when channel counts differ.
    #[error("network.{block}.downsample: {reason}")]
    Downsample {
        /// Block index.
        block: usize,
        /// What is wrong.
        reason: &'static str,
    },
    /// A weight or bias is NaN or infinite.
    #[error("{name}: non-finite value in {field}")]
    NonFinite {
        /// Which layer.
        name: String,
        /// `weight` or `bias`.
        field: &'static str,
    },
    /// No residual blocks, a zero dimension, or a zero dilation.
    #[error("degenerate network: {0}")]
    Degenerate(&'static str),
}

/// One 1-D convolution, in PyTorch `Conv1d` layout.
///
/// `weight` is `[out_ch, in_ch, kernel]` row-major (index `(o * in_ch + i) * kernel + j`, tap `j`
/// multiplies the sample `(kernel - 1 - j) * dilation` steps in the past after causal padding),
/// exactly the order of `conv.weight.detach().flatten()` in PyTorch and of an ONNX `Conv` `W`.
/// `bias` is `[out_ch]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Conv1dWeights {
    /// Output channels.
    pub out_ch: usize,
    /// Input channels.
    pub in_ch: usize,
    /// Kernel size (1 for the residual and head convolutions).
    pub kernel: usize,
    /// `[out_ch, in_ch, kernel]`, row-major.
    pub weight: Vec<f32>,
    /// `[out_ch]`.
    pub bias: Vec<f32>,
}

impl Conv1dWeights {
    /// Folds PyTorch `weight_norm` (dim 0) into a plain weight: `w[o] = g[o] · v[o] / ‖v[o]‖`,
    /// the norm taken over all input channels and taps of output channel `o`. The exported graph
    /// then holds ordinary `Conv` weights, which is what `torch.onnx.export` also produces
    /// (it evaluates the reparametrisation before tracing).
    ///
    /// `v` is `[out_ch, in_ch, kernel]` like [`Conv1dWeights::weight`], `g` is `[out_ch]`.
    pub fn from_weight_norm(
        in_ch: usize,
        kernel: usize,
        v: &[f32],
        g: &[f32],
        bias: Vec<f32>,
    ) -> Result<Self, WeightsError> {
        let out_ch = g.len();
        let row = in_ch * kernel;
        if v.len() != out_ch * row {
            return Err(WeightsError::Length {
                name: "weight_norm".into(),
                field: "weight_v",
                expected: out_ch * row,
                found: v.len(),
            });
        }
        let mut weight = Vec::with_capacity(v.len());
        for (o, chunk) in v.chunks_exact(row.max(1)).enumerate() {
            // Accumulate the norm in f64: PyTorch computes it in f32, but the extra precision
            // only moves the folded weight by an ulp and avoids overflow for large v.
            let norm = chunk
                .iter()
                .map(|&x| f64::from(x).powi(2))
                .sum::<f64>()
                .sqrt();
            let scale = f64::from(g[o]) / norm;
            weight.extend(chunk.iter().map(|&x| (f64::from(x) * scale) as f32));
        }
        Ok(Self {
            out_ch,
            in_ch,
            kernel,
            weight,
            bias,
        })
    }

    /// Kaiming-normal weights (std `sqrt(gain / fan_in)`) and small biases, so that a deep
    /// random stack keeps activations of order one instead of vanishing or exploding.
    fn random(rng: &mut ChaCha8Rng, out_ch: usize, in_ch: usize, kernel: usize, gain: f64) -> Self {
        let std = (gain / (in_ch * kernel) as f64).sqrt();
        let normal = Normal::new(0.0, std).expect("std is finite and positive");
        let weight = (0..out_ch * in_ch * kernel)
            .map(|_| normal.sample(rng) as f32)
            .collect();
        let bias = (0..out_ch)
            .map(|_| rng.random_range(-0.1f32..0.1))
            .collect();
        Self {
            out_ch,
            in_ch,
            kernel,
            weight,
            bias,
        }
    }

    fn validate(&self, name: &str) -> Result<(), WeightsError> {
        if self.out_ch == 0 || self.in_ch == 0 || self.kernel == 0 {
            return Err(WeightsError::Degenerate(
                "a convolution has a zero dimension",
            ));
        }
        let expected = self.out_ch * self.in_ch * self.kernel;
        if self.weight.len() != expected {
            return Err(WeightsError::Length {
                name: name.into(),
                field: "weight",
                expected,
                found: self.weight.len(),
            });
        }
        if self.bias.len() != self.out_ch {
            return Err(WeightsError::Length {
                name: name.into(),
                field: "bias",
                expected: self.out_ch,
                found: self.bias.len(),
            });
        }
        for (field, values) in [("weight", &self.weight), ("bias", &self.bias)] {
            if values.iter().any(|v| !v.is_finite()) {
                return Err(WeightsError::NonFinite {
                    name: name.into(),
                    field,
                });
            }
        }
        Ok(())
    }
}

/// One residual block (`TemporalBlock` in locuslab/TCN): two dilated causal convolutions with
/// ReLU, plus the residual path.
#[derive(Debug, Clone, PartialEq)]
pub struct BlockWeights {
    /// Dilation of both convolutions (2^level in the reference TCN).
    pub dilation: usize,
    /// First dilated convolution, `[filters, in_ch, kernel]` (weight norm already folded).
    pub conv1: Conv1dWeights,
    /// Second dilated convolution, `[filters, filters, kernel]` (weight norm already folded).
    pub conv2: Conv1dWeights,
    /// 1×1 convolution `[filters, in_ch, 1]` on the residual; present exactly when
    /// `in_ch != filters` (PyTorch's `downsample`, no weight norm).
    pub downsample: Option<Conv1dWeights>,
}

/// A whole TCN: residual blocks, then a 1×1 convolution head applied at every time step
/// (equivalent to the reference `Linear` on the last step, but streamable).
#[derive(Debug, Clone, PartialEq)]
pub struct TcnWeights {
    /// Residual blocks in order; block `i`'s input is block `i-1`'s output.
    pub blocks: Vec<BlockWeights>,
    /// Output head, `[out_ch, filters, 1]`.
    pub head: Conv1dWeights,
}

impl TcnWeights {
    /// Seeded random weights for the reference architecture: `levels` blocks of `filters`
    /// channels, kernel `kernel`, dilations 1, 2, 4, … Deterministic for a given seed.
    pub fn random(
        seed: u64,
        in_ch: usize,
        out_ch: usize,
        filters: usize,
        kernel: usize,
        levels: usize,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let blocks = (0..levels)
            .map(|level| {
                let n_in = if level == 0 { in_ch } else { filters };
                BlockWeights {
                    dilation: 1 << level,
                    conv1: Conv1dWeights::random(&mut rng, filters, n_in, kernel, 2.0),
                    // Gain 1 on the second conv: its ReLU output is added to the residual, and
                    // He gain on both would double the variance at every level.
                    conv2: Conv1dWeights::random(&mut rng, filters, filters, kernel, 1.0),
                    downsample: (n_in != filters)
                        .then(|| Conv1dWeights::random(&mut rng, filters, n_in, 1, 1.0)),
                }
            })
            .collect();
        let head = Conv1dWeights::random(&mut rng, out_ch, filters, 1, 1.0);
        Self { blocks, head }
    }

    /// Input channels of the network.
    pub fn in_ch(&self) -> usize {
        self.blocks
            .first()
            .map_or(self.head.in_ch, |b| b.conv1.in_ch)
    }

    /// Output channels of the network.
    pub fn out_ch(&self) -> usize {
        self.head.out_ch
    }

    /// Receptive field in samples: `1 + Σ_blocks 2 (k-1) d` (187 for k = 4, 5 levels).
    pub fn receptive_field(&self) -> usize {
        1 + self
            .blocks
            .iter()
            .map(|b| (b.conv1.kernel - 1) * b.dilation + (b.conv2.kernel - 1) * b.dilation)
            .sum::<usize>()
    }

    /// Checks that every tensor has the size its shape needs, layers connect, the residual
    /// 1×1 is present exactly when needed, and everything is finite.
    pub fn validate(&self) -> Result<(), WeightsError> {
        if self.blocks.is_empty() {
            return Err(WeightsError::Degenerate("no residual blocks"));
        }
        let mut ch = self.in_ch();
        for (i, b) in self.blocks.iter().enumerate() {
            if b.dilation == 0 {
                return Err(WeightsError::Degenerate("zero dilation"));
            }
            let n = |s: &str| format!("network.{i}.{s}");
            b.conv1.validate(&n("conv1"))?;
            b.conv2.validate(&n("conv2"))?;
            let expect = |what, expected, found, name: &str| {
                if expected == found {
                    Ok(())
                } else {
                    Err(WeightsError::Shape {
                        name: name.into(),
                        what,
                        expected,
                        found,
                    })
                }
            };
            expect("in_ch", ch, b.conv1.in_ch, &n("conv1"))?;
            expect("in_ch", b.conv1.out_ch, b.conv2.in_ch, &n("conv2"))?;
            let filters = b.conv2.out_ch;
            match (&b.downsample, ch != filters) {
                (Some(ds), true) => {
                    ds.validate(&n("downsample"))?;
                    expect("kernel", 1, ds.kernel, &n("downsample"))?;
                    expect("in_ch", ch, ds.in_ch, &n("downsample"))?;
                    expect("out_ch", filters, ds.out_ch, &n("downsample"))?;
                }
                (None, false) => {}
                (Some(_), false) => {
                    return Err(WeightsError::Downsample {
                        block: i,
                        reason: "present although channel counts match (PyTorch has none)",
                    });
                }
                (None, true) => {
                    return Err(WeightsError::Downsample {
                        block: i,
                        reason: "missing although channel counts differ",
                    });
                }
            }
            ch = filters;
        }
        self.head.validate("head")?;
        if self.head.kernel != 1 || self.head.in_ch != ch {
            return Err(WeightsError::Shape {
                name: "head".into(),
                what: if self.head.kernel != 1 {
                    "kernel"
                } else {
                    "in_ch"
                },
                expected: if self.head.kernel != 1 { 1 } else { ch },
                found: if self.head.kernel != 1 {
                    self.head.kernel
                } else {
                    self.head.in_ch
                },
            });
        }
        Ok(())
    }
}
