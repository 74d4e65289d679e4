//! The paper's deployment protocol in the simulator: four participants who were not in the
//! training population and the conditions they walk (Shim et al., "Experimental Protocol").
//!
//! Both the in-process evaluation (`osl-analyze paper`) and hwio's sim backend
//! (`[sim] participant`/`condition` in rt-config) build their simulator from here, so a
//! real-time multi-process run of one condition walks exactly the strides of the in-process run.

use osl_msgs::Mode;

use crate::{Circuit, Lead, Segment, SegmentLength, SubjectParams};

/// Population seed of the deployment cohort; different from every training seed, so their gait
/// scales are fresh draws.
pub const COHORT_SEED: u64 = 0x0DE9_1077;

/// Speeds of the level-walking trials, m/s.
pub const LW_SPEEDS_MPS: [f32; 5] = [0.4, 0.5, 0.6, 0.7, 0.8];
/// Ramp grades, degrees (ascent and descent), walked at [`RAMP_SPEED_MPS`].
pub const RAMP_GRADES_DEG: [f32; 4] = [7.8, 9.2, 10.8, 12.4];
/// Treadmill speed of the ramp trials, m/s.
pub const RAMP_SPEED_MPS: f32 = 0.4;
/// Rise of the terrain park's five-step staircase, m.
pub const STAIR_RISE_M: f32 = 0.127;
/// Length of a level-walking trial, s ("one minute per condition").
pub const LW_TRIAL_S: f32 = 60.0;
/// Length of a ramp trial, s (the paper gives none; half a minute yields 15–20 strides).
pub const RAMP_TRIAL_S: f32 = 30.0;
/// Repetitions of each stair circuit.
pub const STAIR_CIRCUITS: u32 = 3;

/// How a participant wears the prosthesis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fitting {
    /// Able-bodied on a bypass adapter: a loading pattern absent from the training population.
    Bypass,
    /// A person with a transfemoral amputation, like the training population.
    Transfemoral,
}

/// One deployment participant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Participant {
    /// Label as in the paper (AB01, AB02, AB03, TF01).
    pub name: &'static str,
    /// How the prosthesis is worn.
    pub fitting: Fitting,
    /// Loads the prosthesis atypically (the paper's AB02): excluded in the sensitivity analysis.
    pub atypical: bool,
    /// The simulated person.
    pub subject: SubjectParams,
}

/// The four participants: three able-bodied on a bypass adapter (paper: 81.5 ± 7.5 kg,
/// 1.75 ± 0.01 m), the second of them with atypical loading, and one transfemoral participant
/// (65.7 kg, 1.65 m).
///
/// The bypass fitting is modelled by moving the loading parameters past the ends of the training
/// population's ranges (see [`SubjectParams::sample`]): 12 % more prosthetic-side load than the
/// heaviest-loading training subject, a stance phase 3 % longer, a stronger hip (an intact
/// residual limb: 0.32 Nm/kg against at most 0.26) and more weight on the prosthesis when
/// standing. AB02 additionally offloads the prosthesis by 150 % per m/s of speed, enough that the
/// load moment, and with it the demonstrated ankle torque, no longer rises with speed.
pub fn cohort() -> [Participant; 4] {
    let bypass = |id: u8, mass_kg: f32, height_m: f32| {
        let mut s = SubjectParams::sample(COHORT_SEED, id);
        s.mass_kg = mass_kg;
        s.height_m = height_m;
        s.loading_scale = 1.1 * 1.12;
        s.stance_fraction_offset = 0.03;
        s.hip_compensation_nm_per_kg = 0.32;
        s.standing_share = 0.5;
        s
    };
    let mut ab02 = bypass(102, 90.0, 1.76);
    ab02.loading_speed_slope_per_mps = -1.5;
    let mut tf01 = SubjectParams::sample(COHORT_SEED, 104);
    tf01.mass_kg = 65.7;
    tf01.height_m = 1.65;
    [
        Participant {
            name: "AB01",
            fitting: Fitting::Bypass,
            atypical: false,
            subject: bypass(101, 74.0, 1.74),
        },
        Participant {
            name: "AB02",
            fitting: Fitting::Bypass,
            atypical: true,
            subject: ab02,
        },
        Participant {
            name: "AB03",
            fitting: Fitting::Bypass,
            atypical: false,
            subject: bypass(103, 80.5, 1.75),
        },
        Participant {
            name: "TF01",
            fitting: Fitting::Transfemoral,
            atypical: false,
            subject: tf01,
        },
    ]
}

/// One trial of the protocol.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Condition {
    /// Level treadmill walking at this speed, m/s, for [`LW_TRIAL_S`].
    Level(f32),
    /// Ramp ascent at this grade, degrees, at [`RAMP_SPEED_MPS`] for [`RAMP_TRIAL_S`].
    RampAscent(f32),
    /// Ramp descent at this grade, degrees.
    RampDescent(f32),
    /// [`STAIR_CIRCUITS`] stair circuits: level → ascent → turn in place → descent → level, with
    /// the given leading limbs.
    Stairs {
        /// The limb that steps onto the first ascending stair.
        ascent: Lead,
        /// The limb that steps onto the first descending stair.
        descent: Lead,
    },
}

/// Every condition in protocol order: level walking 0.4–0.8 m/s, ramps up and down at four
/// grades, the paper's stair circuit (intact side leads the ascent, prosthetic side the descent)
/// and its reverse.
pub fn conditions() -> Vec<Condition> {
    let mut v: Vec<Condition> = LW_SPEEDS_MPS.iter().map(|&s| Condition::Level(s)).collect();
    v.extend(RAMP_GRADES_DEG.iter().map(|&g| Condition::RampAscent(g)));
    v.extend(RAMP_GRADES_DEG.iter().map(|&g| Condition::RampDescent(g)));
    v.push(Condition::Stairs {
        ascent: Lead::Intact,
        descent: Lead::Prosthetic,
    });
    v.push(Condition::Stairs {
        ascent: Lead::Prosthetic,
        descent: Lead::Intact,
    });
    v
}

fn lead_name(l: Lead) -> &'static str {
    match l {
        Lead::Intact => "intact",
        Lead::Prosthetic => "prosthetic",
    }
}

impl Condition {
    /// A stable name: `lw-0.6`, `ra-9.2`, `rd-12.4`, `stairs-intact-prosthetic` (ascent lead,
    /// descent lead). [`Condition::parse`] reads it back.
    pub fn name(&self) -> String {
        match self {
            Condition::Level(v) => format!("lw-{v:.1}"),
            Condition::RampAscent(g) => format!("ra-{g:.1}"),
            Condition::RampDescent(g) => format!("rd-{g:.1}"),
            Condition::Stairs { ascent, descent } => {
                format!("stairs-{}-{}", lead_name(*ascent), lead_name(*descent))
            }
        }
    }

    /// The condition called `name` among [`conditions`], or None.
    pub fn parse(name: &str) -> Option<Condition> {
        conditions().into_iter().find(|c| c.name() == name)
    }

    /// The stance mode whose strides the trial measures (stairs: both stair modes occur).
    pub fn mode(&self) -> Mode {
        match self {
            Condition::Level(_) => Mode::LevelWalk,
            Condition::RampAscent(_) => Mode::RampAscent,
            Condition::RampDescent(_) => Mode::RampDescent,
            Condition::Stairs { .. } => Mode::StairAscent,
        }
    }

    /// The walked circuit: 2 s standing, the trial, 2 s standing (not repeated).
    pub fn circuit(&self) -> Circuit {
        let secs = SegmentLength::Seconds;
        let strides = SegmentLength::Strides;
        let mut segs = vec![Segment::standing(2.0)];
        match *self {
            Condition::Level(v) => segs.push(Segment::level(v, secs(LW_TRIAL_S))),
            Condition::RampAscent(g) => {
                segs.push(Segment::ramp_ascent(g, RAMP_SPEED_MPS, secs(RAMP_TRIAL_S)));
            }
            Condition::RampDescent(g) => {
                segs.push(Segment::ramp_descent(g, RAMP_SPEED_MPS, secs(RAMP_TRIAL_S)));
            }
            Condition::Stairs { ascent, descent } => {
                for _ in 0..STAIR_CIRCUITS {
                    // Five steps taken step over step: the prosthetic side lands on three of
                    // them when it leads, on two (plus the transition stride) when it does not.
                    let up = if ascent == Lead::Prosthetic { 3 } else { 2 };
                    let down = if descent == Lead::Prosthetic { 3 } else { 2 };
                    segs.push(Segment::level(0.6, strides(3)));
                    segs.push(Segment::stair_ascent(STAIR_RISE_M, strides(up), ascent));
                    segs.push(Segment::standing(2.0));
                    segs.push(Segment::stair_descent(STAIR_RISE_M, strides(down), descent));
                    segs.push(Segment::level(0.6, strides(3)));
                }
            }
        }
        segs.push(Segment::standing(2.0));
        Circuit::new(segs, false).expect("protocol segments are within the generator's ranges")
    }

    /// Simulated seconds that cover the whole circuit for any participant (with margin).
    pub fn duration_s(&self) -> f64 {
        match self {
            Condition::Level(_) => f64::from(LW_TRIAL_S) + 8.0,
            Condition::RampAscent(_) | Condition::RampDescent(_) => f64::from(RAMP_TRIAL_S) + 8.0,
            Condition::Stairs { .. } => 4.0 + f64::from(STAIR_CIRCUITS) * 26.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_condition_has_a_unique_name_that_parses_back() {
        let all = conditions();
        assert_eq!(all.len(), 5 + 4 + 4 + 2);
        for c in &all {
            assert_eq!(Condition::parse(&c.name()), Some(*c), "{}", c.name());
            assert_eq!(all.iter().filter(|d| d.name() == c.name()).count(), 1);
        }
        assert_eq!(Condition::parse("lw-0.6"), Some(Condition::Level(0.6)));
        assert_eq!(Condition::parse("lw-0.9"), None);
    }

    #[test]
    fn cohort_is_outside_the_training_population() {
        let c = cohort();
        let names: Vec<_> = c.iter().map(|p| p.name).collect();
        assert_eq!(names, ["AB01", "AB02", "AB03", "TF01"]);
        assert_eq!(c.iter().filter(|p| p.atypical).count(), 1);
        for p in &c[..3] {
            // The training draw clamps loading to 0.88..=1.1 and hip compensation to 0.14..=0.26.
            assert!(p.subject.loading_scale > 1.1 && p.subject.hip_compensation_nm_per_kg > 0.26);
        }
        assert_eq!(c[3].fitting, Fitting::Transfemoral);
        assert!((c[3].subject.mass_kg - 65.7).abs() < 1e-4);
        assert!(c[1].subject.loading_speed_slope_per_mps < 0.0);
        assert!(
            c.iter()
                .all(|p| p.atypical == (p.subject.loading_speed_slope_per_mps != 0.0))
        );
    }

    #[test]
    fn stair_circuits_have_the_leading_limbs_of_their_name() {
        let c = Condition::Stairs {
            ascent: Lead::Intact,
            descent: Lead::Prosthetic,
        }
        .circuit();
        let up: Vec<_> = c
            .segments()
            .iter()
            .filter(|s| s.mode == Mode::StairAscent)
            .collect();
        let down: Vec<_> = c
            .segments()
            .iter()
            .filter(|s| s.mode == Mode::StairDescent)
            .collect();
        assert_eq!(up.len(), STAIR_CIRCUITS as usize);
        assert!(up.iter().all(|s| s.lead == Lead::Intact));
        assert!(down.iter().all(|s| s.lead == Lead::Prosthetic));
        assert!(!c.repeats());
    }
}
