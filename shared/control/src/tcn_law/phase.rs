//! The TCN controller's stance/swing state machine on the axial load.
//!
//! # Interpretation of the paper's thresholds
//!
//! The paper sets "25 % body weight (BW) for swing initiation and 15 % BW for stance entry". We
//! keep that wording literally, because both choices switch *early*: swing begins while the foot is
//! still unloading through 25 % BW (push-off, so the swing model's trajectory takes over before
//! toe-off), and stance begins as soon as heel strike loads the foot past 15 % BW (so the
//! anti-buckling damping is on before the load builds up). Read as two plain comparisons, however,
//! the thresholds overlap: a load between 15 % and 25 % BW satisfies "below 25 %" *and*
//! "above 15 %", and the phase would toggle every dwell time.
//!
//! We therefore make each transition **armed** by the other threshold, which turns the pair into a
//! hysteresis loop without moving either trigger point. With `s` the stance-entry fraction, `w`
//! the swing-entry fraction, `x` the load in body weights and `h = max(w - s, 0)` the band:
//!
//! | from | armed once during this phase | fires (after `min_dwell`) |
//! |---|---|---|
//! | stance | `x > w` (the foot was really loaded) | armed and `x < w`: swing initiation, the paper's rule |
//! | stance | not armed | `x < s - h`: the loading was aborted (a toe tap), back to swing |
//! | swing | `x < s` (the foot was really unloaded) | armed and `x > s`: stance entry, the paper's rule |
//! | swing | not armed | `x > w + h`: the unloading was aborted (weight shifted back), back to stance |
//!
//! In a normal stride the load sweeps from above `w` to below `s` and back, so every transition
//! happens exactly where the paper puts it. Two consecutive transitions always need the load to
//! travel at least `h` (10 % BW with the paper's values) in the opposite direction, so noise
//! smaller than the band cannot make the phase chatter, and the minimum dwell time covers spikes
//! beyond it. When `w <= s` (a conventionally ordered hysteresis) the arming conditions hold on
//! entry and the machine reduces to a plain Schmitt trigger.
//!
//! The first frame decides the initial phase from the load alone: stance (armed) above `w`,
//! swing (armed) below `s`, and stance (not armed) in between, because resisting knee flexion is
//! the safe choice for a partly loaded leg.

use osl_msgs::{NOMINAL_PERIOD_NS, Phase};

use crate::impedance::ParamError;

/// Gravitational acceleration used to convert body mass into body weight, m/s².
pub const G: f32 = 9.81;

/// Thresholds of the phase machine, plain numbers (from rt-config's `[phase]` section).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhaseThresholds {
    /// Stance entry: the axial load rises above this fraction of body weight (paper: 0.15).
    pub stance_entry_frac_bw: f32,
    /// Swing initiation: the axial load falls below this fraction of body weight (paper: 0.25).
    pub swing_entry_frac_bw: f32,
    /// Minimum time in a phase before the next transition, s.
    pub min_dwell_s: f32,
}

impl Default for PhaseThresholds {
    /// The paper's thresholds and the dwell time of `rt-config/sim.toml`.
    fn default() -> Self {
        PhaseThresholds {
            stance_entry_frac_bw: 0.15,
            swing_entry_frac_bw: 0.25,
            min_dwell_s: 0.06,
        }
    }
}

impl PhaseThresholds {
    /// Width of the hysteresis band `max(w - s, 0)`, in body weights.
    pub fn band(&self) -> f32 {
        (self.swing_entry_frac_bw - self.stance_entry_frac_bw).max(0.0)
    }

    /// Checks the ranges and that the aborted-loading threshold `s - band` stays above zero (else
    /// a toe tap that never reaches `w` would hold the machine in stance for the whole swing).
    /// Key paths are those of rt-config's `[phase]` section.
    pub fn validate(&self) -> Result<(), ParamError> {
        let err = |key: &str, value: f32, allowed: String| ParamError {
            key: key.to_string(),
            value: f64::from(value),
            allowed,
        };
        let s = self.stance_entry_frac_bw;
        let w = self.swing_entry_frac_bw;
        if !(s.is_finite() && (0.02..=1.0).contains(&s)) {
            return Err(err("phase.stance_entry_frac_bw", s, "0.02..=1".into()));
        }
        if !(w.is_finite() && (0.02..=1.0).contains(&w)) {
            return Err(err("phase.swing_entry_frac_bw", w, "0.02..=1".into()));
        }
        if s - self.band() <= 0.0 {
            return Err(err(
                "phase.swing_entry_frac_bw",
                w,
                format!("below {} (2 x phase.stance_entry_frac_bw)", 2.0 * s),
            ));
        }
        let d = self.min_dwell_s;
        if !(d.is_finite() && (0.0..=0.5).contains(&d)) {
            // Named as the rt-config key (milliseconds there).
            return Err(err("phase.min_dwell_ms", d * 1000.0, "0..=500".into()));
        }
        Ok(())
    }
}

/// The load-cell phase machine. Allocation-free; see the module docs for the rules.
#[derive(Debug, Clone)]
pub struct PhaseMachine {
    th: PhaseThresholds,
    weight_n: f32,
    phase: Option<Phase>,
    armed: bool,
    in_phase_ns: u64,
    min_dwell_ns: u64,
    last_t_ns: Option<u64>,
    transitions: u64,
}

impl PhaseMachine {
    /// A machine for a user of `body_mass_kg`; `th` should have passed
    /// [`PhaseThresholds::validate`].
    pub fn new(th: PhaseThresholds, body_mass_kg: f32) -> Self {
        PhaseMachine {
            th,
            weight_n: body_mass_kg * G,
            phase: None,
            armed: false,
            in_phase_ns: 0,
            // Integer nanoseconds: a dwell of 6 periods must elapse after exactly 6 frames, which
            // a sum of f32 periods does not guarantee.
            min_dwell_ns: (f64::from(th.min_dwell_s.max(0.0)) * 1e9).round() as u64,
            last_t_ns: None,
            transitions: 0,
        }
    }

    /// Current phase (`None` before the first frame).
    pub fn phase(&self) -> Option<Phase> {
        self.phase
    }

    /// Whether the current phase's regular exit is armed (see the module docs).
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// Phase changes since construction (the initial decision is not counted).
    pub fn transitions(&self) -> u64 {
        self.transitions
    }

    /// Advances the machine with the axial load `axial_load_n` (N, compression +) measured at
    /// `t_mono_ns`, and returns the phase for this frame.
    pub fn step(&mut self, axial_load_n: f32, t_mono_ns: u64) -> Phase {
        // A repeated or backwards timestamp counts as one nominal period, and a long gap as at
        // most 100 ms, so a clock glitch can neither freeze nor skip the dwell timer.
        let dt_ns = match self.last_t_ns {
            Some(t0) if t_mono_ns > t0 => (t_mono_ns - t0).min(100_000_000),
            _ => NOMINAL_PERIOD_NS,
        };
        self.last_t_ns = Some(t_mono_ns);
        let x = axial_load_n / self.weight_n;
        let s = self.th.stance_entry_frac_bw;
        let w = self.th.swing_entry_frac_bw;
        let h = self.th.band();
        let Some(cur) = self.phase else {
            let (p, armed) = if x > w {
                (Phase::Stance, true)
            } else if x < s {
                (Phase::Swing, true)
            } else {
                (Phase::Stance, false)
            };
            self.phase = Some(p);
            self.armed = armed;
            self.in_phase_ns = 0;
            return p;
        };
        self.in_phase_ns = self.in_phase_ns.saturating_add(dt_ns);
        // A NaN load compares false everywhere: it neither arms nor fires, the phase holds.
        let next = match cur {
            Phase::Stance => {
                self.armed |= x > w;
                let fire = if self.armed { x < w } else { x < s - h };
                fire.then_some((Phase::Swing, x < s))
            }
            Phase::Swing => {
                self.armed |= x < s;
                let fire = if self.armed { x > s } else { x > w + h };
                fire.then_some((Phase::Stance, x > w))
            }
        };
        match next {
            Some((p, armed)) if self.in_phase_ns >= self.min_dwell_ns => {
                self.phase = Some(p);
                self.armed = armed;
                self.in_phase_ns = 0;
                self.transitions += 1;
                p
            }
            _ => cur,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MASS: f32 = 82.0;
    const BW: f32 = MASS * G;

    /// Steps `m` with the loads (in body weights) at 10 ms intervals from `t_ms`; returns the
    /// phases.
    fn run(m: &mut PhaseMachine, t_ms: &mut u64, loads_bw: &[f32]) -> Vec<Phase> {
        loads_bw
            .iter()
            .map(|&x| {
                *t_ms += 10;
                m.step(x * BW, *t_ms * 1_000_000)
            })
            .collect()
    }

    /// Uniform noise in [-amp, amp] from a seeded xorshift (no dev-dependency needed).
    struct Noise(u64);
    impl Noise {
        fn next(&mut self, amp: f32) -> f32 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            let u = (self.0 >> 40) as f32 / (1u64 << 24) as f32;
            (2.0 * u - 1.0) * amp
        }
    }

    #[test]
    fn defaults_validate_and_bad_values_name_the_key() {
        assert_eq!(PhaseThresholds::default().validate(), Ok(()));
        let bad = PhaseThresholds {
            swing_entry_frac_bw: 0.35,
            ..Default::default()
        };
        let e = bad.validate().expect_err("s - band = -0.05 is refused");
        assert_eq!(e.key, "phase.swing_entry_frac_bw");
        let bad = PhaseThresholds {
            stance_entry_frac_bw: f32::NAN,
            ..Default::default()
        };
        assert_eq!(
            bad.validate().map_err(|e| e.key),
            Err("phase.stance_entry_frac_bw".to_string())
        );
        let bad = PhaseThresholds {
            min_dwell_s: -0.01,
            ..Default::default()
        };
        assert_eq!(
            bad.validate().map_err(|e| e.key),
            Err("phase.min_dwell_ms".to_string())
        );
    }

    #[test]
    fn initial_phase_from_the_load() {
        let th = PhaseThresholds::default();
        for (x, want, armed) in [
            (0.9, Phase::Stance, true),
            (0.2, Phase::Stance, false),
            (0.05, Phase::Swing, true),
        ] {
            let mut m = PhaseMachine::new(th, MASS);
            assert_eq!(m.step(x * BW, 0), want, "load {x} BW");
            assert_eq!(m.armed(), armed, "load {x} BW");
            assert_eq!(m.transitions(), 0);
        }
    }

    #[test]
    fn hand_computed_stride() {
        // Dwell 60 ms = 6 frames at 10 ms.
        let mut m = PhaseMachine::new(PhaseThresholds::default(), MASS);
        let mut t = 0;
        use Phase::{Stance as St, Swing as Sw};
        // Unloaded swing, then heel strike: 0.14 is not above 0.15, 0.16 is -> stance.
        let p = run(
            &mut m,
            &mut t,
            &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.14, 0.16],
        );
        assert_eq!(p, [Sw, Sw, Sw, Sw, Sw, Sw, Sw, Sw, St]);
        assert!(!m.armed(), "0.16 BW does not arm swing initiation yet");
        // Load rises through the band: 0.24 (< 0.25) does NOT start swing, because stance is not
        // armed yet; 1.0 arms it; the dwell has long passed when the load falls.
        let p = run(&mut m, &mut t, &[0.2, 0.24, 0.5, 1.0, 1.1, 0.9, 0.5, 0.26]);
        assert!(p.iter().all(|&q| q == St), "{p:?}");
        assert!(m.armed());
        // Unloading: 0.25 is not below 0.25; 0.24 is -> swing, not yet armed for stance entry.
        let p = run(&mut m, &mut t, &[0.25, 0.24]);
        assert_eq!(p, [St, Sw]);
        assert!(!m.armed());
        // Still in the band: 0.2 > 0.15 does not re-enter stance (not armed).
        let p = run(&mut m, &mut t, &[0.2, 0.18, 0.1, 0.0]);
        assert!(p.iter().all(|&q| q == Sw), "{p:?}");
        assert!(m.armed(), "0.1 BW arms stance entry");
        assert_eq!(m.transitions(), 2);
    }

    #[test]
    fn dwell_holds_the_phase() {
        let mut m = PhaseMachine::new(PhaseThresholds::default(), MASS);
        let mut t = 0;
        run(&mut m, &mut t, &[0.0; 10]);
        // Heel strike, then an immediate full unload 10 ms later: the dwell holds stance for
        // 60 ms (the exit is armed by 1.0 BW); the 6th frame after entry may leave.
        let p = run(&mut m, &mut t, &[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(p[..6], [Phase::Stance; 6]);
        assert_eq!(p[6], Phase::Swing);
    }

    #[test]
    fn aborted_loading_and_unloading_use_the_band() {
        // Band 0.10: aborted loading leaves stance below 0.05, aborted unloading re-enters above
        // 0.35.
        let mut m = PhaseMachine::new(PhaseThresholds::default(), MASS);
        let mut t = 0;
        run(&mut m, &mut t, &[0.0; 8]);
        let p = run(&mut m, &mut t, &[0.2; 8]);
        assert_eq!(p.last(), Some(&Phase::Stance), "toe tap enters stance");
        let p = run(&mut m, &mut t, &[0.06, 0.06, 0.04]);
        assert_eq!(p, [Phase::Stance, Phase::Stance, Phase::Swing]);
        // Full stance, swing initiation, then the user loads the leg again without unloading.
        run(&mut m, &mut t, &[0.0; 8]);
        run(&mut m, &mut t, &[1.0; 8]);
        let p = run(&mut m, &mut t, &[0.2; 8]);
        assert_eq!(p[0], Phase::Swing);
        let p = run(&mut m, &mut t, &[0.34, 0.36]);
        assert_eq!(p, [Phase::Swing, Phase::Stance]);
        assert!(m.armed(), "0.36 BW > 0.25 arms the next swing initiation");
    }

    #[test]
    fn noise_near_either_threshold_does_not_chatter() {
        let th = PhaseThresholds::default();
        for seed in 1..=20u64 {
            let mut noise = Noise(0x9E37_79B9_7F4A_7C15 ^ seed);
            let mut m = PhaseMachine::new(th, MASS);
            let mut t = 0;
            // Swing, then the load creeps up to hover at the stance-entry threshold for 2 s with
            // +-5 % BW noise: exactly one transition (into stance).
            run(&mut m, &mut t, &[0.0; 10]);
            let hover: Vec<f32> = (0..200).map(|_| 0.15 + noise.next(0.05)).collect();
            run(&mut m, &mut t, &hover);
            assert_eq!(m.transitions(), 1, "seed {seed}: near 15 % BW");
            assert_eq!(m.phase(), Some(Phase::Stance));
            // Full load, then hover at the swing-initiation threshold: exactly one more.
            run(&mut m, &mut t, &[1.0; 20]);
            let hover: Vec<f32> = (0..200).map(|_| 0.25 + noise.next(0.05)).collect();
            run(&mut m, &mut t, &hover);
            assert_eq!(m.transitions(), 2, "seed {seed}: near 25 % BW");
            assert_eq!(m.phase(), Some(Phase::Swing));
        }
    }

    #[test]
    fn naive_thresholds_would_chatter_on_the_same_noise() {
        // The reference for the test above: the literal two-comparison reading (stance -> swing
        // when x < 0.25, swing -> stance when x > 0.15, same dwell) toggles on that input, so the
        // no-chatter test is not passing for want of noise.
        let th = PhaseThresholds::default();
        let mut noise = Noise(0x9E37_79B9_7F4A_7C15 ^ 1);
        let (mut stance, mut in_s, mut n) = (true, 0.0f32, 0);
        for _ in 0..200 {
            let x = 0.2 + noise.next(0.05);
            in_s += 0.01;
            let fire = if stance {
                x < th.swing_entry_frac_bw
            } else {
                x > th.stance_entry_frac_bw
            };
            if fire && in_s >= th.min_dwell_s {
                stance = !stance;
                in_s = 0.0;
                n += 1;
            }
        }
        assert!(n > 10, "naive machine toggled only {n} times");
    }

    #[test]
    fn nan_load_holds_the_phase() {
        let mut m = PhaseMachine::new(PhaseThresholds::default(), MASS);
        let mut t = 0;
        run(&mut m, &mut t, &[1.0; 10]);
        let p = run(&mut m, &mut t, &[f32::NAN; 10]);
        assert!(p.iter().all(|&q| q == Phase::Stance));
    }
}
