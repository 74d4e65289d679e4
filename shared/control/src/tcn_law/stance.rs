//! Stance torque: the stance TCN's torque plus the paper's two supplementary damping terms.
//!
//! # Sign convention
//!
//! The paper writes `τ_damp = max(τ_max, min(0, B_d θ̇))` with knee flexion velocity negative and
//! extension torque negative (`τ_max < 0`). In osl-msgs' convention flexion velocity is
//! **positive** (extension torque is negative in both), so `θ̇_paper = -θ̇` and, with the cap as
//! a positive magnitude `τ_cap = |τ_max|`:
//!
//! ```text
//! τ_damp = max(-τ_cap, min(0, -B_d θ̇)) = -min(τ_cap, B_d max(θ̇, 0))
//! ```
//!
//! an extension (negative) torque proportional to knee **flexion** velocity, zero while the knee
//! extends, at most `τ_cap` in magnitude.
//!
//! # Cap units
//!
//! "Capped at τ_max = 10 % BW": the paper normalises its torques by body weight and states them in
//! Nm/kg, so we read the cap in those units: `τ_cap = 0.1 Nm/kg × body mass` (8.2 Nm at 82 kg).
//! The other reading, 10 % of body weight in newtons on a 1 m lever (80 Nm at 82 kg), would never
//! bind: with `B_d = 5 Nm·s/rad` it needs 16 rad/s of knee flexion, far beyond any gait, and it
//! would let a safety add-on use two thirds of the 120 Nm actuator.
//!
//! # Wall damper
//!
//! The paper gives `τ_wall` only as "a one-sided viscous damper activating during knee extension
//! to prevent terminal impact". We make it act only while the knee extends (`θ̇ < 0`) inside a
//! boundary angle `θ_b` of full extension, and ramp its gain linearly from zero at the boundary to
//! `B_w` at full extension so that the torque is continuous in angle (a knee extending through the
//! boundary at speed gets no torque step):
//!
//! ```text
//! τ_wall = B_w · clamp((θ_b - θ) / θ_b, 0, 1) · max(-θ̇, 0)      (flexion torque, ≥ 0)
//! ```
//!
//! `B_w` is per kg of body mass (the paper adjusts it "to user anthropometry"); so is the cap.
//!
//! # Ankle
//!
//! The paper adds both damping terms for the knee, the joint that buckles and hits the extension
//! stop; the ankle command is the stance TCN's torque alone: `τ_ankle = τ_TCN,ankle × mass`.

use serde::{Deserialize, Serialize};

use crate::impedance::ParamError;

/// Stance parameters (`[tcn_law.stance]` in rt-config).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StanceParams {
    /// Anti-buckling damping gain `B_d`, Nm·s/rad (absolute, as in the paper).
    pub b_d: f32,
    /// Magnitude of the damping cap, Nm per kg of body mass (paper: 10 % BW = 0.1 Nm/kg).
    pub tau_max_nm_per_kg: f32,
    /// Wall damper gain at full extension, Nm·s/rad per kg of body mass.
    pub wall_b_per_kg: f32,
    /// Boundary angle of the wall damper from full extension, degrees.
    pub wall_angle_deg: f32,
}

impl Default for StanceParams {
    /// The paper's `B_d` and cap; the wall gain and angle are ours (the paper gives none):
    /// 0.1 Nm·s/rad/kg (8.2 Nm·s/rad at 82 kg, 16 Nm at 2 rad/s of terminal extension) within
    /// 10° of full extension.
    fn default() -> Self {
        StanceParams {
            b_d: 5.0,
            tau_max_nm_per_kg: 0.1,
            wall_b_per_kg: 0.1,
            wall_angle_deg: 10.0,
        }
    }
}

pub(crate) fn check(key: &str, value: f32, lo: f32, hi: f32) -> Result<(), ParamError> {
    if value.is_finite() && (lo..=hi).contains(&value) {
        Ok(())
    } else {
        Err(ParamError {
            key: key.to_string(),
            value: f64::from(value),
            allowed: format!("{lo}..={hi}"),
        })
    }
}

impl StanceParams {
    /// Range checks; keys are `tcn_law.stance.*`.
    pub fn validate(&self) -> Result<(), ParamError> {
        check("tcn_law.stance.b_d", self.b_d, 0.0, 50.0)?;
        check(
            "tcn_law.stance.tau_max_nm_per_kg",
            self.tau_max_nm_per_kg,
            0.0,
            1.0,
        )?;
        check("tcn_law.stance.wall_b_per_kg", self.wall_b_per_kg, 0.0, 1.0)?;
        // Zero would make the ramp divide by zero; 45° is well into mid-stance flexion.
        check(
            "tcn_law.stance.wall_angle_deg",
            self.wall_angle_deg,
            0.5,
            45.0,
        )
    }
}

/// The stance law in absolute units for one user (scaled by body mass at construction).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StanceLaw {
    mass: f32,
    b_d: f32,
    tau_cap_nm: f32,
    wall_b: f32,
    wall_angle_rad: f32,
}

/// The knee command's parts, Nm, for logging and tests.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KneeTorque {
    /// `τ_TCN × mass`.
    pub tcn: f32,
    /// Anti-buckling damping (≤ 0).
    pub damp: f32,
    /// Wall damper (≥ 0).
    pub wall: f32,
}

impl KneeTorque {
    /// `tcn + damp + wall`.
    pub fn total(&self) -> f32 {
        self.tcn + self.damp + self.wall
    }
}

impl StanceLaw {
    /// The law for a user of `body_mass_kg`; `p` should have passed [`StanceParams::validate`].
    pub fn new(p: &StanceParams, body_mass_kg: f32) -> Self {
        StanceLaw {
            mass: body_mass_kg,
            b_d: p.b_d,
            tau_cap_nm: p.tau_max_nm_per_kg * body_mass_kg,
            wall_b: p.wall_b_per_kg * body_mass_kg,
            wall_angle_rad: p.wall_angle_deg.to_radians(),
        }
    }

    /// Magnitude of the damping cap, Nm.
    pub fn tau_cap_nm(&self) -> f32 {
        self.tau_cap_nm
    }

    /// `τ_damp = -min(τ_cap, B_d max(θ̇, 0))`, Nm, for knee velocity `knee_vel` (rad/s, flexion +).
    pub fn damp(&self, knee_vel: f32) -> f32 {
        -(self.b_d * knee_vel.max(0.0)).min(self.tau_cap_nm)
    }

    /// `τ_wall = B_w clamp((θ_b - θ)/θ_b, 0, 1) max(-θ̇, 0)`, Nm, at knee angle `knee_pos` (rad,
    /// flexion +) and velocity `knee_vel`.
    pub fn wall(&self, knee_pos: f32, knee_vel: f32) -> f32 {
        let depth = ((self.wall_angle_rad - knee_pos) / self.wall_angle_rad).clamp(0.0, 1.0);
        self.wall_b * depth * (-knee_vel).max(0.0)
    }

    /// The knee torque's parts for the stance TCN's knee output `tau_tcn_nm_per_kg`.
    pub fn knee(&self, tau_tcn_nm_per_kg: f32, knee_pos: f32, knee_vel: f32) -> KneeTorque {
        KneeTorque {
            tcn: tau_tcn_nm_per_kg * self.mass,
            damp: self.damp(knee_vel),
            wall: self.wall(knee_pos, knee_vel),
        }
    }

    /// Ankle torque, Nm: the stance TCN's ankle output times body mass, nothing added.
    pub fn ankle(&self, tau_tcn_nm_per_kg: f32) -> f32 {
        tau_tcn_nm_per_kg * self.mass
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn law() -> StanceLaw {
        StanceLaw::new(&StanceParams::default(), 82.0)
    }

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-4
    }

    #[test]
    fn damping_resists_flexion_only_and_is_capped() {
        let l = law();
        assert!(close(l.tau_cap_nm(), 8.2));
        // 5 Nm·s/rad × 1 rad/s flexion = 5 Nm of extension torque.
        assert!(close(l.damp(1.0), -5.0));
        assert!(close(l.damp(0.2), -1.0));
        // 5 × 3 = 15 Nm would exceed the 8.2 Nm cap.
        assert!(close(l.damp(3.0), -8.2));
        assert!(close(l.damp(1.64), -8.2));
        // Extending or still: no damping (the paper's min(0, ·)).
        assert_eq!(l.damp(-2.0), 0.0);
        assert_eq!(l.damp(0.0), 0.0);
        // Matches the paper's formula with the paper's signs (θ̇_paper = -θ̇, τ_max = -cap).
        for v in [-3.0f32, -0.5, 0.0, 0.3, 1.0, 1.7, 4.0] {
            let paper = (-8.2f32).max((5.0 * -v).min(0.0));
            assert!(close(l.damp(v), paper), "v {v}");
        }
    }

    #[test]
    fn wall_brakes_terminal_extension_only() {
        let l = law();
        // B_w = 0.1 × 82 = 8.2 Nm·s/rad at full extension.
        assert!(close(l.wall(0.0, -2.0), 16.4));
        // Half-way into the 10° boundary: half the gain.
        assert!(close(l.wall(5f32.to_radians(), -2.0), 8.2));
        // Hyperextension past 0 keeps the full gain.
        assert!(close(l.wall(-0.02, -1.0), 8.2));
        // Outside the boundary, or flexing, or still: nothing.
        assert_eq!(l.wall(12f32.to_radians(), -2.0), 0.0);
        assert_eq!(l.wall(10f32.to_radians(), -2.0), 0.0);
        assert_eq!(l.wall(0.0, 1.0), 0.0);
        assert_eq!(l.wall(0.0, 0.0), 0.0);
        // Continuous through the boundary.
        let b = 10f32.to_radians();
        assert!(l.wall(b - 1e-5, -3.0) < 0.01);
    }

    #[test]
    fn knee_sum_and_ankle() {
        let l = law();
        // TCN -0.5 Nm/kg × 82 = -41 Nm; flexing at 1 rad/s at 20°: damp -5, wall 0.
        let k = l.knee(-0.5, 20f32.to_radians(), 1.0);
        assert!(close(k.tcn, -41.0) && close(k.damp, -5.0) && k.wall == 0.0);
        assert!(close(k.total(), -46.0));
        // Extending at 1 rad/s at 2.5° (75 % into the boundary): damp 0, wall 8.2 × 0.75 = 6.15.
        let k = l.knee(0.1, 2.5f32.to_radians(), -1.0);
        assert!(close(k.tcn, 8.2) && k.damp == 0.0 && close(k.wall, 6.15));
        assert!(close(k.total(), 14.35));
        // Ankle: TCN only, whatever the knee does.
        assert!(close(l.ankle(-1.2), -98.4));
    }

    #[test]
    fn validate_names_the_key() {
        assert_eq!(StanceParams::default().validate(), Ok(()));
        let p = StanceParams {
            b_d: -1.0,
            ..Default::default()
        };
        assert_eq!(
            p.validate().map_err(|e| e.key),
            Err("tcn_law.stance.b_d".to_string())
        );
        let p = StanceParams {
            wall_angle_deg: 0.0,
            ..Default::default()
        };
        assert_eq!(
            p.validate().map_err(|e| e.key),
            Err("tcn_law.stance.wall_angle_deg".to_string())
        );
    }
}
