//! Simulated subjects: anthropometrics and between-subject gait variation.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// One simulated person with a transfemoral amputation.
///
/// Only `mass_kg` and `height_m` are anthropometric inputs; segment lengths and masses are derived
/// from them when the simulator starts ([`SubjectParams::segments`]), so a caller may overwrite
/// mass and height of a sampled subject (hwio does, from the deployment config) and stay
/// consistent. The remaining fields are dimensionless scales of the user's gait around the
/// population template (1.0 = template).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SubjectParams {
    /// Subject index, reported in `SimTruth::subject`.
    pub id: u8,
    /// Body mass including the prosthesis, kg.
    pub mass_kg: f32,
    /// Standing height, m.
    pub height_m: f32,
    /// Cadence scale: stride time is divided by it.
    pub cadence_scale: f32,
    /// Scale of the prosthetic-side ground reaction (and with it of the stance joint moments).
    pub loading_scale: f32,
    /// Scale of the thigh excursion (step length).
    pub step_length_scale: f32,
    /// Scale of swing-phase knee flexion the user expects.
    pub swing_flexion_scale: f32,
    /// Scale of the ankle push-off moment.
    pub push_off_scale: f32,
    /// Scale of the stance knee moments.
    pub knee_moment_scale: f32,
    /// Ramp-ascent knee pre-flexion gain, degrees of knee flexion per degree of grade.
    pub preflexion_deg_per_deg: f32,
    /// Offset of the prosthetic-side stance fraction (added to the mode's template).
    pub stance_fraction_offset: f32,
    /// Share of body weight on the prosthetic side during quiet standing.
    pub standing_share: f32,
    /// Largest knee-stabilising torque the user can produce through hip extension, Nm/kg.
    /// Deliberately below what body weight needs, so an unpowered knee still buckles.
    pub hip_compensation_nm_per_kg: f32,
    /// Change of the prosthetic-side loading per m/s of walking speed away from 0.6 m/s, as a
    /// fraction of `loading_scale` (level walking and ramps). 0 for every sampled subject: the
    /// training population loads the prosthesis the same way at every speed. Negative values
    /// model a user who offloads the prosthesis as they walk faster, like the paper's AB02,
    /// whose atypical loading inverted the controller's speed scaling.
    pub loading_speed_slope_per_mps: f32,
}

/// Segment geometry and inertia derived from height and mass (Winter 2009, table 4.1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segments {
    /// Hip to knee, m (0.245 H).
    pub thigh_len_m: f64,
    /// Knee to ankle, m (0.246 H).
    pub shank_len_m: f64,
    /// Ankle joint height above the sole, m (0.039 H).
    pub ankle_height_m: f64,
    /// Foot length, m (0.152 H).
    pub foot_len_m: f64,
    /// Shank mass, kg (0.0465 M).
    pub shank_mass_kg: f64,
    /// Foot mass, kg (0.0145 M).
    pub foot_mass_kg: f64,
    /// Shank+foot centre of mass distance from the knee, m.
    pub shank_foot_com_m: f64,
    /// Shank+foot moment of inertia about the knee, kg m².
    pub shank_foot_inertia: f64,
    /// Foot centre of mass ahead of the ankle, m.
    pub foot_com_m: f64,
    /// Foot moment of inertia about the ankle, kg m².
    pub foot_inertia: f64,
}

impl SubjectParams {
    /// A template subject of the given size with every gait scale at its population mean.
    pub fn nominal(id: u8, mass_kg: f32, height_m: f32) -> Self {
        SubjectParams {
            id,
            mass_kg,
            height_m,
            cadence_scale: 1.0,
            loading_scale: 1.0,
            step_length_scale: 1.0,
            swing_flexion_scale: 1.0,
            push_off_scale: 1.0,
            knee_moment_scale: 1.0,
            preflexion_deg_per_deg: 3.3,
            stance_fraction_offset: 0.0,
            standing_share: 0.45,
            hip_compensation_nm_per_kg: 0.2,
            loading_speed_slope_per_mps: 0.0,
        }
    }

    /// Draws subject `id` of population `seed`: mass 82 ± 16 kg (clamped to 55..120), height
    /// 1.75 ± 0.11 m (1.55..1.98) as in the paper's participants, and independent gait scales.
    /// Deterministic in (`seed`, `id`); different ids give different people.
    pub fn sample(seed: u64, id: u8) -> Self {
        // Mix the id into the seed so that subject k does not depend on how many were drawn before.
        let mut rng = ChaCha8Rng::seed_from_u64(
            seed ^ (u64::from(id) + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15),
        );
        let mut n = |mean: f32, sd: f32, lo: f32, hi: f32| {
            let z: f32 = rng.sample(StandardNormal);
            (mean + sd * z).clamp(lo, hi)
        };
        let mass_kg = n(82.0, 16.0, 55.0, 120.0);
        let height_m = n(1.75, 0.11, 1.55, 1.98);
        let cadence_scale = n(1.0, 0.06, 0.88, 1.12);
        let loading_scale = n(1.0, 0.05, 0.88, 1.1);
        let step_length_scale = n(1.0, 0.08, 0.82, 1.18);
        let swing_flexion_scale = n(1.0, 0.06, 0.88, 1.1);
        let push_off_scale = n(1.0, 0.08, 0.82, 1.18);
        let knee_moment_scale = n(1.0, 0.1, 0.78, 1.22);
        let preflexion_deg_per_deg = n(3.3, 0.5, 2.3, 4.3);
        let stance_fraction_offset = n(0.0, 0.01, -0.02, 0.02);
        let standing_share = n(0.45, 0.03, 0.38, 0.5);
        let hip_compensation_nm_per_kg = n(0.2, 0.03, 0.14, 0.26);
        // One extra draw keeps the stream position independent of future additions above.
        let _: u32 = rng.random();
        SubjectParams {
            id,
            mass_kg,
            height_m,
            cadence_scale,
            loading_scale,
            step_length_scale,
            swing_flexion_scale,
            push_off_scale,
            knee_moment_scale,
            preflexion_deg_per_deg,
            stance_fraction_offset,
            standing_share,
            hip_compensation_nm_per_kg,
            loading_speed_slope_per_mps: 0.0,
        }
    }

    /// Body weight, N.
    pub fn weight_n(&self) -> f64 {
        f64::from(self.mass_kg) * crate::G
    }

    /// Segment lengths, masses and inertias from Winter's anthropometric tables.
    pub fn segments(&self) -> Segments {
        let h = f64::from(self.height_m);
        let m = f64::from(self.mass_kg);
        let shank_len_m = 0.246 * h;
        let foot_len_m = 0.152 * h;
        let shank_mass_kg = 0.0465 * m;
        let foot_mass_kg = 0.0145 * m;
        // Foot centre of mass: mid-foot, about a quarter foot length ahead of the ankle.
        let foot_com_m = 0.25 * foot_len_m;
        let foot_inertia = foot_mass_kg * ((0.475 * foot_len_m).powi(2) + foot_com_m.powi(2));
        let shank_com = 0.433 * shank_len_m;
        let shank_foot_mass = shank_mass_kg + foot_mass_kg;
        let shank_foot_com_m =
            (shank_mass_kg * shank_com + foot_mass_kg * shank_len_m) / shank_foot_mass;
        let shank_foot_inertia = shank_mass_kg
            * ((0.302 * shank_len_m).powi(2) + shank_com.powi(2))
            + foot_mass_kg * shank_len_m.powi(2)
            + foot_inertia;
        Segments {
            thigh_len_m: 0.245 * h,
            shank_len_m,
            ankle_height_m: 0.039 * h,
            foot_len_m,
            shank_mass_kg,
            foot_mass_kg,
            shank_foot_com_m,
            shank_foot_inertia,
            foot_com_m,
            foot_inertia,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_is_deterministic_and_varied() {
        let a = SubjectParams::sample(7, 3);
        assert_eq!(a, SubjectParams::sample(7, 3));
        let people: Vec<_> = (0..18).map(|i| SubjectParams::sample(7, i)).collect();
        for (i, p) in people.iter().enumerate() {
            assert!((55.0..=120.0).contains(&p.mass_kg) && (1.55..=1.98).contains(&p.height_m));
            for q in &people[i + 1..] {
                assert!((p.mass_kg - q.mass_kg).abs() > 1e-3, "distinct masses");
            }
        }
        let mean: f32 = people.iter().map(|p| p.mass_kg).sum::<f32>() / 18.0;
        assert!((65.0..100.0).contains(&mean), "mean mass {mean}");
    }

    #[test]
    fn winter_segments() {
        let s = SubjectParams::nominal(0, 80.0, 1.8).segments();
        assert!((s.thigh_len_m - 0.441).abs() < 1e-6);
        assert!((s.shank_mass_kg - 3.72).abs() < 1e-6);
        assert!(s.shank_foot_com_m > 0.18 && s.shank_foot_com_m < 0.3);
    }
}
