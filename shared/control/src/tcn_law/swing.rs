//! Swing: a C1-anchored cubic through the swing model's predicted horizon.
//!
//! The swing TCN predicts each joint's position at `τ_i = i·Δ`, `i = 1..=30`, `Δ = 10 ms`. Per
//! joint we fit `p(τ) = a0 + a1 τ + a2 τ² + a3 τ³` by least squares subject to `p(0) = p0` and
//! `p'(0) = v0` (the previous command's position and velocity: C1 continuity). The constraints fix
//! `a0 = p0`, `a1 = v0`, which leaves an unconstrained 2-parameter problem on the residual
//! `r_i = ŷ_i - p0 - v0 τ_i`:
//!
//! ```text
//! [a2 a3]ᵀ = (ΦᵀΦ)⁻¹ Φᵀ r,     Φ_i = [τ_i², τ_i³]
//! ```
//!
//! `G = (ΦᵀΦ)⁻¹ Φᵀ` (2×30) depends only on the time grid and is computed once (Cholesky of the
//! 2×2 Gram matrix); a tick is one fixed-size 2×30 product, allocation-free. The command is the
//! cubic's position and velocity at `τ = Δ`, which is also where the next tick's anchor is taken.

use nalgebra::{SMatrix, SVector};
use osl_msgs::{JointCommand, NOMINAL_PERIOD_NS, SWING_HORIZON};
use serde::{Deserialize, Serialize};

use super::stance::check;
use crate::impedance::ParamError;

/// Spacing of the swing model's horizon samples and of the control ticks, s.
pub const HORIZON_DT_S: f64 = NOMINAL_PERIOD_NS as f64 * 1e-9;

/// Length of the horizon, s (300 ms).
pub const HORIZON_S: f64 = SWING_HORIZON as f64 * HORIZON_DT_S;

/// A cubic in the time from now, `τ` in s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cubic {
    /// Coefficients `a0..a3` of `a0 + a1 τ + a2 τ² + a3 τ³`.
    pub a: [f64; 4],
}

impl Cubic {
    /// Position and velocity at `tau_s`.
    pub fn eval(&self, tau_s: f64) -> (f64, f64) {
        let [a0, a1, a2, a3] = self.a;
        let t = tau_s;
        (
            a0 + t * (a1 + t * (a2 + t * a3)),
            a1 + t * (2.0 * a2 + t * 3.0 * a3),
        )
    }

    /// True when every coefficient is finite.
    pub fn is_finite(&self) -> bool {
        self.a.iter().all(|v| v.is_finite())
    }
}

/// The constrained least-squares fit on the fixed horizon grid.
#[derive(Debug, Clone)]
pub struct SwingFit {
    tau: SVector<f64, SWING_HORIZON>,
    g: SMatrix<f64, 2, SWING_HORIZON>,
}

impl Default for SwingFit {
    fn default() -> Self {
        Self::new()
    }
}

impl SwingFit {
    /// Precomputes the solution operator for the grid `τ_i = i·10 ms`, `i = 1..=30`.
    pub fn new() -> Self {
        let tau = SVector::<f64, SWING_HORIZON>::from_fn(|i, _| (i + 1) as f64 * HORIZON_DT_S);
        let phi = SMatrix::<f64, SWING_HORIZON, 2>::from_fn(|i, j| tau[i].powi(j as i32 + 2));
        let gram = phi.transpose() * phi;
        let chol = gram
            .cholesky()
            // τ² and τ³ on 30 distinct positive times are linearly independent, so the Gram
            // matrix is positive definite for this fixed grid; this cannot fail at run time.
            .expect("Gram matrix of the fixed horizon grid is positive definite");
        SwingFit {
            tau,
            g: chol.solve(&phi.transpose()),
        }
    }

    /// The cubic with `p(0) = p0`, `p'(0) = v0` closest in least squares to `horizon[i]` at
    /// `τ = (i+1)·10 ms`.
    pub fn fit(&self, p0: f64, v0: f64, horizon: &SVector<f64, SWING_HORIZON>) -> Cubic {
        let r = horizon - self.tau * v0 - SVector::<f64, SWING_HORIZON>::repeat(p0);
        let c = self.g * r;
        Cubic {
            a: [p0, v0, c[0], c[1]],
        }
    }
}

/// Position gains of one joint in swing, absolute: the swinging mass is the prosthesis (and its
/// reflected rotor inertia), not the user, so they do not scale with body mass.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SwingGains {
    /// Stiffness, Nm/rad.
    pub kp: f32,
    /// Damping, Nm·s/rad.
    pub kd: f32,
}

/// Swing parameters (`[tcn_law.swing]` in rt-config).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SwingParams {
    /// Knee gains.
    pub knee: SwingGains,
    /// Ankle gains.
    pub ankle: SwingGains,
}

impl Default for SwingParams {
    /// Ours (the paper gives none): with the simulator's ≈0.2 kg m² reflected rotor inertia plus
    /// the shank and foot, about 14 rad/s and damping ratio ≈0.5 at the knee, 19 rad/s and ≈0.4 at
    /// the ankle.
    fn default() -> Self {
        SwingParams {
            knee: SwingGains { kp: 100.0, kd: 6.0 },
            ankle: SwingGains { kp: 80.0, kd: 3.0 },
        }
    }
}

impl SwingParams {
    /// Range checks (the gate's default gain limits); keys are `tcn_law.swing.<joint>.kp|kd`.
    pub fn validate(&self) -> Result<(), ParamError> {
        for (joint, g) in [("knee", &self.knee), ("ankle", &self.ankle)] {
            check(&format!("tcn_law.swing.{joint}.kp"), g.kp, 0.0, 1500.0)?;
            check(&format!("tcn_law.swing.{joint}.kd"), g.kd, 0.0, 60.0)?;
        }
        Ok(())
    }
}

/// The swing command of one joint from its fitted cubic: position and velocity at the next tick
/// (`τ = 10 ms`) as set-point and velocity feed-forward.
pub fn command(cubic: &Cubic, gains: &SwingGains) -> JointCommand {
    let (p, v) = cubic.eval(HORIZON_DT_S);
    JointCommand::impedance(p as f32, v as f32, gains.kp, gains.kd, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    type H = SVector<f64, SWING_HORIZON>;
    /// Commanded (position, velocity) per tick.
    type Track = Vec<(f64, f64)>;

    fn grid(f: impl Fn(f64) -> f64) -> H {
        H::from_fn(|i, _| f((i + 1) as f64 * HORIZON_DT_S))
    }

    /// The unconstrained 4-parameter least-squares cubic, for comparison (test only).
    fn unconstrained(h: &H) -> Cubic {
        let phi = SMatrix::<f64, SWING_HORIZON, 4>::from_fn(|i, j| {
            ((i + 1) as f64 * HORIZON_DT_S).powi(j as i32)
        });
        let a = (phi.transpose() * phi)
            .cholesky()
            .expect("full rank")
            .solve(&(phi.transpose() * h));
        Cubic {
            a: [a[0], a[1], a[2], a[3]],
        }
    }

    #[test]
    fn a_consistent_cubic_is_reproduced() {
        let f = SwingFit::new();
        let (a0, a1, a2, a3) = (0.3, -1.2, 4.0, -9.0);
        let h = grid(|t| a0 + a1 * t + a2 * t * t + a3 * t * t * t);
        let c = f.fit(a0, a1, &h);
        for (got, want) in c.a.iter().zip([a0, a1, a2, a3]) {
            assert!((got - want).abs() < 1e-5, "{:?}", c.a);
        }
        let cmd = command(&c, &SwingGains { kp: 1.0, kd: 1.0 });
        let t = 0.01;
        assert!(
            (f64::from(cmd.pos_rad) - (a0 + a1 * t + a2 * t * t + a3 * t * t * t)).abs() < 1e-5
        );
        assert!((f64::from(cmd.vel_rad_s) - (a1 + 2.0 * a2 * t + 3.0 * a3 * t * t)).abs() < 1e-5);
    }

    #[test]
    fn hand_checked_constant_horizon() {
        // Constant horizon 1 with p0 = v0 = 0: minimise Σ (a2 τ² + a3 τ³ - 1)². Normal equations
        // [Στ⁴ Στ⁵; Στ⁵ Στ⁶] a = [Στ²; Στ³] with τ = i/100, i = 1..30, computed here with
        // integer power sums (Σi² = 9455, Σi³ = 216225, Σi⁴ = 5273999, Σi⁵ = 133987425,
        // Σi⁶ = 3500931215) and Cramer's rule.
        let (s2, s3, s4, s5, s6) = (
            9455.0f64,
            216_225.0,
            5_273_999.0,
            133_987_425.0,
            3_500_931_215.0,
        );
        // In units of i (τ = i/100): a2' = a2/1e4, a3' = a3/1e6.
        let det = s4 * s6 - s5 * s5;
        let a2 = (s2 * s6 - s5 * s3) / det * 1e4;
        let a3 = (s4 * s3 - s5 * s2) / det * 1e6;
        let c = SwingFit::new().fit(0.0, 0.0, &H::repeat(1.0));
        assert!((c.a[2] - a2).abs() < 1e-6 * a2.abs(), "{} vs {a2}", c.a[2]);
        assert!((c.a[3] - a3).abs() < 1e-6 * a3.abs(), "{} vs {a3}", c.a[3]);
        // Anchored at 0 with zero slope, the curve bends up toward the horizon (a2 > 0) and has
        // to level off (a3 < 0).
        assert_eq!(c.a[..2], [0.0, 0.0]);
        assert!(a2 > 0.0 && a3 < 0.0);
    }

    #[test]
    fn the_fit_is_linear_and_constraints_hold() {
        let f = SwingFit::new();
        let h1 = grid(|t| (7.0 * t).sin());
        let h2 = grid(|t| 0.2 + t * t);
        let c1 = f.fit(0.1, 0.5, &h1);
        let c2 = f.fit(-0.2, 1.0, &h2);
        let c = f.fit(0.1 - 0.2, 1.5, &(h1 + h2));
        for k in 0..4 {
            assert!((c.a[k] - c1.a[k] - c2.a[k]).abs() < 1e-9);
        }
        let (p, v) = c1.eval(0.0);
        assert_eq!((p, v), (0.1, 0.5));
    }

    /// Runs ticks on horizons `h(k)`, anchored on the previous command from `start`; returns the
    /// commands (position, velocity) and, for comparison, the unconstrained fit's.
    fn chain_from(
        start: (f64, f64),
        ticks: usize,
        mut h: impl FnMut(usize) -> H,
    ) -> (Track, Track) {
        let f = SwingFit::new();
        let (mut p0, mut v0) = start;
        let mut cons = Vec::new();
        let mut unc = Vec::new();
        for k in 0..ticks {
            let hk = h(k);
            let (p, v) = f.fit(p0, v0, &hk).eval(HORIZON_DT_S);
            cons.push((p, v));
            unc.push(unconstrained(&hk).eval(HORIZON_DT_S));
            (p0, v0) = (p, v);
        }
        (cons, unc)
    }

    fn chain(ticks: usize, h: impl FnMut(usize) -> H) -> (Track, Track) {
        chain_from((0.0, 0.0), ticks, h)
    }

    #[test]
    fn jumping_horizons_do_not_make_the_command_jump() {
        // Horizons: a swing-like trajectory with ±0.05 rad sample noise and a ±0.2 rad offset
        // that jumps every tick (a badly behaved model).
        let mut s: u64 = 0x2545_F491_4F6C_DD1D;
        let mut rnd = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        let mut offsets = Vec::new();
        let mut noise = Vec::new();
        for _ in 0..60 {
            offsets.push(0.2 * rnd());
            noise.push(H::from_fn(|_, _| 0.05 * rnd()));
        }
        let traj = |t: f64| 0.6 * (1.0 - (6.0 * t).cos());
        let (cons, unc) = chain(60, |k| {
            let t0 = k as f64 * HORIZON_DT_S;
            grid(|t| traj(t0 + t) + offsets[k]) + noise[k]
        });
        let jumps = |v: &[(f64, f64)]| {
            v.windows(2)
                .map(|w| ((w[1].0 - w[0].0).abs(), (w[1].1 - w[0].1).abs()))
                .fold((0.0f64, 0.0f64), |m, j| (m.0.max(j.0), m.1.max(j.1)))
        };
        let (jp, jv) = jumps(&cons);
        let (up, uv) = jumps(&unc);
        println!("max jump constrained {jp:.4} rad {jv:.3} rad/s, unconstrained {up:.4} {uv:.3}");
        // Concrete bound: between ticks the command moves by the previous velocity × 10 ms plus
        // the curvature terms a2 Δ² + a3 Δ³, which for any horizon within R of the anchor line are
        // at most c·R with c = ‖[Δ² Δ³] G‖₁ (≈1.2 % here). Check it per tick.
        let f = SwingFit::new();
        let row = SMatrix::<f64, 1, 2>::new(HORIZON_DT_S.powi(2), HORIZON_DT_S.powi(3)) * f.g;
        let c = row.abs().sum();
        assert!(c < 0.02, "c = {c}");
        let (mut p0, mut v0) = (0.0, 0.0);
        for (k, &(p, v)) in cons.iter().enumerate() {
            let t0 = k as f64 * HORIZON_DT_S;
            let hk = grid(|t| traj(t0 + t) + offsets[k]) + noise[k];
            let r = (hk - f.tau * v0 - H::repeat(p0)).abs().max();
            assert!(
                (p - p0 - v0 * HORIZON_DT_S).abs() <= c * r + 1e-12,
                "tick {k}"
            );
            (p0, v0) = (p, v);
        }
        // And against the unconstrained fit, which follows every jump of the offset.
        assert!(up > 0.2, "the unconstrained fit jumps: {up}");
        assert!(jp < 0.1 * up, "constrained {jp} vs unconstrained {up}");
        assert!(jv < 0.5 * uv, "constrained {jv} vs unconstrained {uv}");
    }

    #[test]
    fn the_anchored_chain_forgets_a_wrong_start_and_tracks() {
        // A perfect model's horizon moves with time. Chain B starts on the trajectory, chain A
        // 0.3 rad off. The recursion is linear, so A - B evolves as if the horizon were zero:
        // the anchor's error must decay (no drift, no growing oscillation), and B must stay
        // close to the trajectory (its only error is the cubic's approximation over 300 ms).
        let traj = |t: f64| 0.3 + 0.6 * (1.0 - (6.0 * t).cos());
        let h = |k: usize| {
            let t0 = k as f64 * HORIZON_DT_S;
            grid(|t| traj(t0 + t))
        };
        let (a, _) = chain_from((0.0, 0.0), 80, h);
        let (b, _) = chain_from((0.3, 0.0), 80, h);
        let d: Vec<f64> = a.iter().zip(&b).map(|(x, y)| (x.0 - y.0).abs()).collect();
        let track = b
            .iter()
            .enumerate()
            .map(|(k, &(p, _))| (p - traj((k + 1) as f64 * HORIZON_DT_S)).abs())
            .fold(0.0f64, f64::max);
        println!(
            "start error {:.3}, after 20 ticks {:.4}, after 80 {:.2e}; tracking error {track:.4} rad",
            d[0], d[20], d[79]
        );
        assert!(d[0] > 0.25, "starts 0.3 rad off");
        assert!(d[20] < 0.2 * d[0], "{}", d[20]);
        assert!(d[79] < 1e-3, "{}", d[79]);
        assert!(track < 0.03, "tracking error {track}");
    }
}
