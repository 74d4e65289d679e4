//! The walking circuit: an ordered list of segments of one locomotion mode each.

use osl_msgs::Mode;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Which limb steps onto the stairs first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lead {
    /// The prosthetic foot lands on the first step: the prosthetic swing before it already is a
    /// stair swing and its first stair stance is a full stair stance.
    Prosthetic,
    /// The intact foot lands first: the prosthetic side gets one extra transition stride whose
    /// stance mixes the previous mode and the stair mode (pushing off from the landing while the
    /// intact foot is on the first step).
    Intact,
}

/// How long a segment lasts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SegmentLength {
    /// A number of prosthetic-side strides.
    Strides(u32),
    /// Approximately this many seconds (rounded up to whole strides of the subject).
    Seconds(f32),
}

/// One stretch of the circuit in a single mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    /// Locomotion mode (not [`Mode::Unknown`]).
    pub mode: Mode,
    /// Walking speed, m/s (level walking and ramps; ignored on stairs and standing).
    pub speed_mps: f32,
    /// Ramp grade, degrees, positive number for both ascent and descent.
    pub grade_deg: f32,
    /// Stair step height, m.
    pub step_height_m: f32,
    /// Duration.
    pub length: SegmentLength,
    /// Leading limb when this segment is a stair segment entered from another mode.
    pub lead: Lead,
}

impl Segment {
    fn base(mode: Mode, length: SegmentLength) -> Self {
        Segment {
            mode,
            speed_mps: 0.0,
            grade_deg: 0.0,
            step_height_m: 0.0,
            length,
            lead: Lead::Prosthetic,
        }
    }

    /// Quiet standing for `seconds`.
    pub fn standing(seconds: f32) -> Self {
        Self::base(Mode::Standing, SegmentLength::Seconds(seconds))
    }

    /// Level walking at `speed_mps`.
    pub fn level(speed_mps: f32, length: SegmentLength) -> Self {
        Segment {
            speed_mps,
            ..Self::base(Mode::LevelWalk, length)
        }
    }

    /// Ramp ascent at `grade_deg` and `speed_mps`.
    pub fn ramp_ascent(grade_deg: f32, speed_mps: f32, length: SegmentLength) -> Self {
        Segment {
            speed_mps,
            grade_deg,
            ..Self::base(Mode::RampAscent, length)
        }
    }

    /// Ramp descent at `grade_deg` and `speed_mps`.
    pub fn ramp_descent(grade_deg: f32, speed_mps: f32, length: SegmentLength) -> Self {
        Segment {
            speed_mps,
            grade_deg,
            ..Self::base(Mode::RampDescent, length)
        }
    }

    /// Stair ascent, step over step.
    pub fn stair_ascent(step_height_m: f32, length: SegmentLength, lead: Lead) -> Self {
        Segment {
            step_height_m,
            lead,
            ..Self::base(Mode::StairAscent, length)
        }
    }

    /// Stair descent, step over step.
    pub fn stair_descent(step_height_m: f32, length: SegmentLength, lead: Lead) -> Self {
        Segment {
            step_height_m,
            lead,
            ..Self::base(Mode::StairDescent, length)
        }
    }

    fn check(&self, i: usize) -> Result<(), CircuitError> {
        let bad = |what: &'static str, value: f32, allowed: &'static str| {
            Err(CircuitError::Segment {
                index: i,
                what,
                value,
                allowed,
            })
        };
        match self.length {
            SegmentLength::Strides(0) => return bad("strides", 0.0, "at least 1"),
            SegmentLength::Seconds(s) if !(s.is_finite() && s > 0.0 && s < 1.0e6) => {
                return bad("seconds", s, "0 < s < 1e6");
            }
            _ => {}
        }
        match self.mode {
            Mode::Unknown => bad("mode", 0.0, "a known mode"),
            Mode::Standing => Ok(()),
            Mode::LevelWalk | Mode::RampAscent | Mode::RampDescent => {
                if !(0.2..=1.6).contains(&self.speed_mps) {
                    return bad("speed_mps", self.speed_mps, "0.2..=1.6");
                }
                if self.mode != Mode::LevelWalk && !(2.0..=20.0).contains(&self.grade_deg) {
                    return bad("grade_deg", self.grade_deg, "2..=20");
                }
                Ok(())
            }
            Mode::StairAscent | Mode::StairDescent => {
                if !(0.05..=0.25).contains(&self.step_height_m) {
                    return bad("step_height_m", self.step_height_m, "0.05..=0.25");
                }
                Ok(())
            }
        }
    }
}

/// Why a circuit was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum CircuitError {
    /// No segments.
    Empty,
    /// A segment parameter outside what the gait generator models.
    Segment {
        /// Index of the segment.
        index: usize,
        /// Name of the parameter.
        what: &'static str,
        /// Its value.
        value: f32,
        /// What is allowed.
        allowed: &'static str,
    },
}

impl std::fmt::Display for CircuitError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CircuitError::Empty => write!(f, "circuit has no segments"),
            CircuitError::Segment {
                index,
                what,
                value,
                allowed,
            } => write!(f, "segment {index}: {what} = {value} outside {allowed}"),
        }
    }
}

impl std::error::Error for CircuitError {}

/// An ordered list of segments, optionally repeated forever. After a non-repeating circuit ends
/// the user stands still.
#[derive(Debug, Clone, PartialEq)]
pub struct Circuit {
    segments: Vec<Segment>,
    repeat: bool,
}

impl Circuit {
    /// A circuit from explicit segments (e.g. an evaluation protocol).
    pub fn new(segments: Vec<Segment>, repeat: bool) -> Result<Self, CircuitError> {
        if segments.is_empty() {
            return Err(CircuitError::Empty);
        }
        for (i, s) in segments.iter().enumerate() {
            s.check(i)?;
        }
        Ok(Circuit { segments, repeat })
    }

    /// The demonstration loop (about 45 s for a typical subject, then it repeats): 2 s standing,
    /// level walking at a slow and a fast speed, ramp ascent, ramp descent, stair ascent and stair
    /// descent with level walking in between, 2 s standing. Speeds, grades, step heights and
    /// leading limbs are drawn from the paper's ranges with `seed`.
    pub fn demo(seed: u64) -> Self {
        let mut r = ChaCha8Rng::seed_from_u64(seed ^ 0xC1C0_17D3_11F0_0001);
        let s = SegmentLength::Strides;
        let grade_up = r.random_range(7.8..=12.4);
        let grade_down = r.random_range(7.8..=12.4);
        let step_up = r.random_range(0.102..=0.178);
        let step_down = r.random_range(0.102..=0.178);
        let mut lead = || {
            if r.random_bool(0.5) {
                Lead::Prosthetic
            } else {
                Lead::Intact
            }
        };
        let (lead_up, lead_down) = (lead(), lead());
        let mut r = ChaCha8Rng::seed_from_u64(seed ^ 0xC1C0_17D3_11F0_0002);
        let segments = vec![
            Segment::standing(2.0),
            Segment::level(r.random_range(0.4..=0.6), s(2)),
            Segment::level(r.random_range(0.7..=0.9), s(3)),
            Segment::ramp_ascent(grade_up, r.random_range(0.4..=0.5), s(3)),
            Segment::level(0.6, s(2)),
            Segment::ramp_descent(grade_down, r.random_range(0.4..=0.5), s(3)),
            Segment::level(0.6, s(2)),
            Segment::stair_ascent(step_up, s(4), lead_up),
            Segment::level(0.5, s(2)),
            Segment::stair_descent(step_down, s(4), lead_down),
            Segment::level(r.random_range(0.6..=0.8), s(2)),
            Segment::standing(2.0),
        ];
        Circuit {
            segments,
            repeat: true,
        }
    }

    /// The segments in order.
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// Whether the circuit starts over after its last segment.
    pub fn repeats(&self) -> bool {
        self.repeat
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demo_has_every_mode_and_is_valid() {
        let c = Circuit::demo(3);
        for m in Mode::WALKING {
            assert!(c.segments().iter().any(|s| s.mode == m), "{m:?}");
        }
        assert!(Circuit::new(c.segments().to_vec(), true).is_ok());
        assert_ne!(Circuit::demo(3), Circuit::demo(4));
    }

    #[test]
    fn rejects_bad_segments() {
        assert_eq!(Circuit::new(vec![], false), Err(CircuitError::Empty));
        let e = Circuit::new(vec![Segment::level(3.0, SegmentLength::Strides(2))], false);
        assert!(matches!(
            e,
            Err(CircuitError::Segment {
                what: "speed_mps",
                ..
            })
        ));
    }
}
