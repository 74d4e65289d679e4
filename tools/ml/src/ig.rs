//! Integrated gradients (Sundararajan, Taly and Yan 2017) for one output of a TCN at the last
//! step of a window.
//!
//! `IG_i = (x_i − x′_i) · (1/m) Σ_k ∂F(x′ + α_k (x − x′)) / ∂x_i` with the midpoint rule
//! `α_k = (k − ½)/m`. The `m` interpolated windows go through the network as one batch (in
//! chunks, to bound memory), so a window costs a few batched forward/backward passes rather than
//! `m` separate ones. tract has no autodiff, so this runs in burn on the network rebuilt from the
//! shipped ONNX ([`osl_model::read_tcn_weights`], [`Tcn::from_weights`]), which computes the
//! same function as the deployed file.

use anyhow::ensure;
use burn::module::Module;
use burn::tensor::{Tensor, TensorData};

use crate::tcn::{Tcn, values};

/// Interpolated windows per forward/backward pass: bounds the activation memory of a pass
/// (a 25 × 64 × 187 activation is 1.2 MB, and the tape keeps a few dozen of them).
pub const IG_CHUNK: usize = 25;

/// Attributions of one output at the last step of one window.
#[derive(Debug, Clone, PartialEq)]
pub struct IgResult {
    /// `[channel][time]`, same layout as the input window.
    pub attributions: Vec<Vec<f32>>,
    /// `F(x)`: the output at the last step for the input window.
    pub f_x: f32,
    /// `F(x′)`: the output at the last step for the baseline.
    pub f_baseline: f32,
    /// `|Σ IG − (F(x) − F(x′))| / |F(x) − F(x′)|`, the completeness check of the Riemann sum
    /// (infinite if `F(x) = F(x′)` while the attributions do not sum to 0, 0 if both are 0).
    pub completeness_error: f32,
}

impl IgResult {
    /// Signed sum over time per channel: how much each input channel moved the output away
    /// from the baseline's.
    pub fn channel_sums(&self) -> Vec<f32> {
        self.attributions
            .iter()
            .map(|r| r.iter().map(|&v| f64::from(v)).sum::<f64>() as f32)
            .collect()
    }

    /// Sum of all attributions (≈ `F(x) − F(x′)` by completeness).
    pub fn total(&self) -> f32 {
        self.attributions
            .iter()
            .flatten()
            .map(|&v| f64::from(v))
            .sum::<f64>() as f32
    }
}

/// Integrated gradients of output channel `output` at the last time step of the window `x`
/// relative to `baseline`, both z-scored and `[channel][time]` (time = the receptive field for
/// the deployed meaning of "one prediction"), with `steps` midpoint-rule steps.
///
/// The model may live on a plain or an autodiff device; its parameters are treated as
/// constants (only the input gradient is taken) and dropout is off.
pub fn integrated_gradients(
    model: &Tcn,
    x: &[Vec<f32>],
    baseline: &[Vec<f32>],
    output: usize,
    steps: usize,
) -> anyhow::Result<IgResult> {
    let c = model.in_ch();
    ensure!(
        x.len() == c,
        "input has {} channels, the network {c}",
        x.len()
    );
    ensure!(
        baseline.len() == c,
        "baseline has {} channels, the network {c}",
        baseline.len()
    );
    let t = x[0].len();
    ensure!(t > 0, "empty window");
    for (name, w) in [("input", x), ("baseline", baseline)] {
        for (i, r) in w.iter().enumerate() {
            ensure!(
                r.len() == t,
                "{name} channel {i} has {} samples, channel 0 of the input {t}",
                r.len()
            );
            ensure!(
                r.iter().all(|v| v.is_finite()),
                "{name} channel {i} has a non-finite value"
            );
        }
    }
    ensure!(
        output < model.out_ch(),
        "output {output} of a network with {} outputs",
        model.out_ch()
    );
    ensure!(steps > 0, "integrated gradients need at least one step");

    // Plain parameters: the backward pass then computes no parameter gradients, and `valid`
    // switches dropout off whatever state the model was handed in.
    let net = model.valid();
    let plain = net.device().without_autodiff();
    let ad = plain.clone().autodiff();
    let n = c * t;
    let xf: Vec<f32> = x.iter().flatten().copied().collect();
    let bf: Vec<f32> = baseline.iter().flatten().copied().collect();
    let diff: Vec<f32> = xf.iter().zip(&bf).map(|(a, b)| a - b).collect();

    let last = |y: Tensor<3>, b: usize| y.slice([0..b, output..output + 1, t - 1..t]);
    let ends = {
        let mut v = xf.clone();
        v.extend_from_slice(&bf);
        let y = net.forward(Tensor::from_data(TensorData::new(v, [2, c, t]), &plain));
        values(last(y, 2))?
    };
    let (f_x, f_baseline) = (ends[0], ends[1]);

    let mut grad_sum = vec![0f64; n];
    let mut k0 = 0;
    while k0 < steps {
        let k1 = (k0 + IG_CHUNK).min(steps);
        let b = k1 - k0;
        let mut v = Vec::with_capacity(b * n);
        for k in k0..k1 {
            let alpha = ((k as f64 + 0.5) / steps as f64) as f32;
            v.extend(bf.iter().zip(&diff).map(|(b, d)| b + alpha * d));
        }
        let input = Tensor::<3>::from_data(TensorData::new(v, [b, c, t]), &ad).require_grad();
        let target = last(net.forward(input.clone()), b).sum();
        let grads = target.backward();
        let g = input
            .grad(&grads)
            .ok_or_else(|| anyhow::anyhow!("no gradient for the input window"))?;
        let g = values(g.sum_dim(0))?;
        for (acc, v) in grad_sum.iter_mut().zip(g) {
            *acc += f64::from(v);
        }
        k0 = k1;
    }

    let attributions: Vec<Vec<f32>> = grad_sum
        .chunks_exact(t)
        .zip(diff.chunks_exact(t))
        .map(|(g, d)| {
            g.iter()
                .zip(d)
                .map(|(g, d)| (g / steps as f64 * f64::from(*d)) as f32)
                .collect()
        })
        .collect();
    let total: f64 = attributions.iter().flatten().map(|&v| f64::from(v)).sum();
    let delta = f64::from(f_x) - f64::from(f_baseline);
    let err = (total - delta).abs();
    let completeness_error = if delta != 0.0 {
        (err / delta.abs()) as f32
    } else if err == 0.0 {
        0.0
    } else {
        f32::INFINITY
    };
    Ok(IgResult {
        attributions,
        f_x,
        f_baseline,
        completeness_error,
    })
}

#[cfg(test)]
mod tests {
    use burn::tensor::Device;
    use osl_model::TcnWeights;
    use osl_model::reference::forward_sequence;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn window(rng: &mut ChaCha8Rng, c: usize, t: usize, lo: f32, hi: f32) -> Vec<Vec<f32>> {
        (0..c)
            .map(|_| (0..t).map(|_| rng.random_range(lo..hi)).collect())
            .collect()
    }

    /// `F` from the plain f64 reference: output `o` at the last step.
    fn f_ref(w: &TcnWeights, x: &[Vec<f32>], o: usize) -> f64 {
        let y = forward_sequence(w, x);
        y[o][y[o].len() - 1]
    }

    #[test]
    fn equals_the_gradient_times_the_difference_where_the_network_is_affine() {
        // Positive weights, biases, inputs and baseline keep every ReLU active on the whole
        // path, so F is affine there: IG_i = (x_i − x′_i) ∂F/∂x_i exactly, for any step count,
        // and ∂F/∂x_i is a difference quotient of the independent reference (exact for an
        // affine F up to f64 rounding).
        let mut w = TcnWeights::random(11, 2, 2, 3, 2, 1);
        let conv = |c: &mut osl_model::Conv1dWeights| {
            c.weight.iter_mut().for_each(|v| *v = v.abs() + 0.05);
            c.bias.iter_mut().for_each(|v| *v = v.abs() + 0.05);
        };
        for b in &mut w.blocks {
            conv(&mut b.conv1);
            conv(&mut b.conv2);
            b.downsample.as_mut().map(conv);
        }
        conv(&mut w.head);
        let t = w.receptive_field();
        assert_eq!(t, 3);
        let net = Tcn::from_weights(&w, &Device::default()).expect("valid");
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let x = window(&mut rng, 2, t, 0.5, 2.0);
        let base = window(&mut rng, 2, t, 0.0, 0.5);
        for o in 0..2 {
            let f0 = f_ref(&w, &base, o);
            let one = integrated_gradients(&net, &x, &base, o, 1).expect("ig");
            let many = integrated_gradients(&net, &x, &base, o, 37).expect("ig");
            for c in 0..2 {
                for s in 0..t {
                    let mut e = base.clone();
                    e[c][s] += 1.0;
                    let grad = f_ref(&w, &e, o) - f0;
                    let expect = (f64::from(x[c][s]) - f64::from(base[c][s])) * grad;
                    for r in [&one, &many] {
                        let got = f64::from(r.attributions[c][s]);
                        assert!(
                            (got - expect).abs() <= 1e-5 * (1.0 + expect.abs()),
                            "output {o} [{c}][{s}]: IG {got}, (x − x′)·∂F {expect}"
                        );
                    }
                }
            }
            assert!((f64::from(many.f_x) - f_ref(&w, &x, o)).abs() < 1e-5);
            assert!((f64::from(many.f_baseline) - f0).abs() < 1e-5);
            assert!(
                many.completeness_error < 1e-5,
                "{}",
                many.completeness_error
            );
        }
    }

    #[test]
    fn matches_a_finite_difference_riemann_sum_through_relu_kinks() {
        // Mixed-sign weights: ReLUs switch along the path, so the gradient varies and the
        // attribution is a real integral. The same midpoint sum with central differences of the
        // f64 reference must agree; 60 steps also spans several chunks.
        let w = TcnWeights::random(21, 2, 1, 4, 2, 2);
        let t = w.receptive_field();
        let net = Tcn::from_weights(&w, &Device::default()).expect("valid");
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        let x = window(&mut rng, 2, t, -2.0, 2.0);
        let base = vec![vec![0.0f32; t]; 2];
        let steps = 60;
        assert!(steps > IG_CHUNK);
        let r = integrated_gradients(&net, &x, &base, 0, steps).expect("ig");
        let h = 1e-4f32;
        for c in 0..2 {
            for s in 0..t {
                let mut sum = 0.0;
                for k in 0..steps {
                    let a = (k as f32 + 0.5) / steps as f32;
                    let p: Vec<Vec<f32>> = x
                        .iter()
                        .map(|r| r.iter().map(|v| a * v).collect())
                        .collect();
                    let (mut up, mut dn) = (p.clone(), p);
                    up[c][s] += h;
                    dn[c][s] -= h;
                    // The f32 perturbation is not exactly ±h: divide by what was applied.
                    let dx = f64::from(up[c][s]) - f64::from(dn[c][s]);
                    sum += (f_ref(&w, &up, 0) - f_ref(&w, &dn, 0)) / dx;
                }
                let expect = f64::from(x[c][s]) * sum / steps as f64;
                let got = f64::from(r.attributions[c][s]);
                assert!(
                    (got - expect).abs() <= 1e-3 * (1.0 + expect.abs()),
                    "[{c}][{s}]: IG {got}, finite differences {expect}"
                );
            }
        }
        let sums = r.channel_sums();
        assert_eq!(sums.len(), 2);
        assert!((sums.iter().sum::<f32>() - r.total()).abs() < 1e-5);
    }

    #[test]
    fn refuses_mismatched_inputs() {
        let w = TcnWeights::random(1, 3, 2, 4, 2, 1);
        let net = Tcn::from_weights(&w, &Device::default()).expect("valid");
        let ok = vec![vec![0.5f32; 3]; 3];
        assert!(integrated_gradients(&net, &ok, &ok, 0, 4).is_ok());
        assert!(integrated_gradients(&net, &ok[..2], &ok, 0, 4).is_err());
        assert!(integrated_gradients(&net, &ok, &vec![vec![0.0; 2]; 3], 0, 4).is_err());
        assert!(integrated_gradients(&net, &ok, &ok, 2, 4).is_err());
        assert!(integrated_gradients(&net, &ok, &ok, 0, 0).is_err());
        let mut nan = ok.clone();
        nan[1][1] = f32::NAN;
        assert!(integrated_gradients(&net, &nan, &ok, 0, 4).is_err());
        // x = x′: nothing to attribute, and completeness holds trivially.
        let r = integrated_gradients(&net, &ok, &ok, 1, 4).expect("ig");
        assert_eq!(r.completeness_error, 0.0);
        assert!(r.attributions.iter().flatten().all(|&v| v == 0.0));
    }
}
