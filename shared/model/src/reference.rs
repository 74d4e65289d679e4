//! A straightforward reference forward pass of the TCN, written from the paper's definition
//! with plain loops in f64 and no framework, to check that the ONNX graph and tract compute the
//! network we think they do.

use crate::weights::{Conv1dWeights, TcnWeights};

/// Channel-major sequence: `x[channel][time]`.
pub type Sequence = Vec<Vec<f64>>;

/// Runs the network causally over a whole sequence, `input[channel][time]` (already
/// z-scored), and returns `output[channel][time]`.
///
/// Every layer sees zeros before `t = 0`, which is what a full-sequence ONNX run and the
/// streaming model do (a 187-sample window fed zero inputs is different before it fills, see
/// the crate docs).
pub fn forward_sequence(weights: &TcnWeights, input: &[Vec<f32>]) -> Sequence {
    let mut x: Sequence = input
        .iter()
        .map(|c| c.iter().map(|&v| f64::from(v)).collect())
        .collect();
    for block in &weights.blocks {
        let h = relu(causal_conv(&block.conv1, &x, block.dilation));
        let h = relu(causal_conv(&block.conv2, &h, block.dilation));
        let res = match &block.downsample {
            Some(ds) => causal_conv(ds, &x, 1),
            None => x,
        };
        x = relu(
            h.into_iter()
                .zip(res)
                .map(|(a, b)| a.into_iter().zip(b).map(|(a, b)| a + b).collect())
                .collect(),
        );
    }
    causal_conv(&weights.head, &x, 1)
}

/// `y[o][t] = b[o] + Σ_i Σ_j w[o][i][j] · x[i][t - (k-1-j)·d]`, with `x` zero before `t = 0`.
fn causal_conv(w: &Conv1dWeights, x: &Sequence, dilation: usize) -> Sequence {
    let len = x.first().map_or(0, Vec::len);
    (0..w.out_ch)
        .map(|o| {
            (0..len)
                .map(|t| {
                    let mut acc = f64::from(w.bias[o]);
                    for (i, xi) in x.iter().enumerate() {
                        for j in 0..w.kernel {
                            let back = (w.kernel - 1 - j) * dilation;
                            if t >= back {
                                let wv = w.weight[(o * w.in_ch + i) * w.kernel + j];
                                acc += f64::from(wv) * xi[t - back];
                            }
                        }
                    }
                    acc
                })
                .collect()
        })
        .collect()
}

fn relu(mut x: Sequence) -> Sequence {
    for v in x.iter_mut().flatten() {
        *v = v.max(0.0);
    }
    x
}
