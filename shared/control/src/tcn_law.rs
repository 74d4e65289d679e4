//! The paper's control law around the two TCNs (Shim et al., "Torque and Kinematic Control"),
//! as pure code: what turns the models' outputs into actuator commands. The models themselves
//! run elsewhere; this module never sees them.
//!
//! * [`phase`]: the stance/swing machine on the axial load (15 % / 25 % BW, with the
//!   interpretation that makes the overlapping thresholds chatter-free).
//! * [`stance`]: `τ_cmd = τ_TCN · mass + τ_damp + τ_wall` (knee), `τ_TCN · mass` (ankle), with the
//!   damping formula converted to osl-msgs' sign convention.
//! * [`swing`]: the C1-anchored least-squares cubic through the 300 ms position horizon, evaluated
//!   10 ms ahead as a position command with velocity feed-forward.
//!
//! [`TcnLaw::step`] combines them once per tick, allocation-free.
//!
//! # C1 anchor
//!
//! In swing each joint's cubic is anchored on the previous tick's cubic evaluated at the time that
//! actually elapsed since that tick (10 ms nominally, which is exactly the previous command's
//! position and velocity). On the first swing tick after stance there is no previous cubic, so
//! the anchor is the **measured** joint position and velocity: the position loop then starts
//! where the joint is, without a set-point step. The anchor is also re-taken from the measurement
//! after a gap longer than the horizon (300 ms) and after a non-finite fit.

pub mod phase;
pub mod stance;
pub mod swing;

use nalgebra::SVector;
use osl_msgs::{JointCommand, Phase, SWING_HORIZON, SensorFrame};
use serde::{Deserialize, Serialize};

use crate::impedance::ParamError;
use phase::{PhaseMachine, PhaseThresholds};
use stance::{KneeTorque, StanceLaw, StanceParams};
use swing::{Cubic, HORIZON_S, SwingFit, SwingParams};

/// Every parameter of the TCN control law (`[tcn_law]` in rt-config). The phase thresholds are
/// not here: they live in rt-config's `[phase]` section and reach [`TcnLaw::new`] as
/// [`PhaseThresholds`].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TcnLawParams {
    /// Stance damping terms.
    pub stance: StanceParams,
    /// Swing position gains.
    pub swing: SwingParams,
}

impl TcnLawParams {
    /// Checks every value; the error names the key path (`tcn_law.stance.b_d`, …).
    pub fn validate(&self) -> Result<(), ParamError> {
        self.stance.validate()?;
        self.swing.validate()
    }
}

/// What the law decided for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TcnLawOutput {
    /// Knee command (torque in stance, impedance in swing).
    pub knee: JointCommand,
    /// Ankle command.
    pub ankle: JointCommand,
    /// Phase of this frame.
    pub phase: Phase,
    /// The knee torque's parts in stance, `None` in swing.
    pub knee_torque: Option<KneeTorque>,
}

/// The combined law: phase machine, stance torque and swing fit, with the swing anchor state.
#[derive(Debug, Clone)]
pub struct TcnLaw {
    phase: PhaseMachine,
    stance: StanceLaw,
    swing: SwingParams,
    fit: SwingFit,
    /// Previous swing tick's cubics (knee, ankle) and that tick's time stamp.
    prev: Option<([Cubic; 2], u64)>,
}

impl TcnLaw {
    /// The law for a user of `body_mass_kg`. `params` and `thresholds` should have passed their
    /// `validate`.
    pub fn new(params: &TcnLawParams, thresholds: PhaseThresholds, body_mass_kg: f32) -> Self {
        TcnLaw {
            phase: PhaseMachine::new(thresholds, body_mass_kg),
            stance: StanceLaw::new(&params.stance, body_mass_kg),
            swing: params.swing,
            fit: SwingFit::new(),
            prev: None,
        }
    }

    /// The phase machine (for monitoring).
    pub fn phase_machine(&self) -> &PhaseMachine {
        &self.phase
    }

    /// One tick. `stance_tau_nm_per_kg` is the stance model's (knee, ankle) torque, Nm/kg;
    /// `swing_horizon[i]` the swing model's (knee, ankle) position at `(i+1)·10 ms`, rad. Only the
    /// output of the phase this frame is in is used, so the caller may pass zeros for the other.
    ///
    /// Non-finite model outputs give a non-finite command, which hwio's gate refuses (safe law);
    /// the swing anchor is then re-taken from the measurement.
    pub fn step(
        &mut self,
        frame: &SensorFrame,
        stance_tau_nm_per_kg: [f32; 2],
        swing_horizon: &[[f32; 2]; SWING_HORIZON],
    ) -> TcnLawOutput {
        let phase = self.next_phase(frame);
        self.command(phase, frame, stance_tau_nm_per_kg, swing_horizon)
    }

    /// The first half of [`TcnLaw::step`]: the phase machine's step on `frame`, which says whose
    /// output the command needs (the stance model's or the swing model's), so that a caller can
    /// run that model first and the other after the command is out.
    pub fn next_phase(&mut self, frame: &SensorFrame) -> Phase {
        self.phase.step(frame.axial_load_n, frame.t_mono_ns)
    }

    /// The second half of [`TcnLaw::step`]: the command for `frame` in `phase`, the phase
    /// [`TcnLaw::next_phase`] gave for it. Only the output of `phase` is read.
    pub fn command(
        &mut self,
        phase: Phase,
        frame: &SensorFrame,
        stance_tau_nm_per_kg: [f32; 2],
        swing_horizon: &[[f32; 2]; SWING_HORIZON],
    ) -> TcnLawOutput {
        match phase {
            Phase::Stance => {
                self.prev = None;
                let k =
                    self.stance
                        .knee(stance_tau_nm_per_kg[0], frame.knee_pos(), frame.knee_vel());
                TcnLawOutput {
                    knee: JointCommand::torque(k.total()),
                    ankle: JointCommand::torque(self.stance.ankle(stance_tau_nm_per_kg[1])),
                    phase,
                    knee_torque: Some(k),
                }
            }
            Phase::Swing => {
                let t = frame.t_mono_ns;
                let anchor = match self.prev {
                    Some((c, t0)) if t >= t0 && ((t - t0) as f64 * 1e-9) <= HORIZON_S => {
                        let dt = (t - t0) as f64 * 1e-9;
                        [c[0].eval(dt), c[1].eval(dt)]
                    }
                    _ => [
                        (f64::from(frame.knee_pos()), f64::from(frame.knee_vel())),
                        (f64::from(frame.ankle_pos()), f64::from(frame.ankle_vel())),
                    ],
                };
                let cubics: [Cubic; 2] = core::array::from_fn(|j| {
                    let h = SVector::<f64, SWING_HORIZON>::from_fn(|i, _| {
                        f64::from(swing_horizon[i][j])
                    });
                    self.fit.fit(anchor[j].0, anchor[j].1, &h)
                });
                self.prev = cubics.iter().all(Cubic::is_finite).then_some((cubics, t));
                TcnLawOutput {
                    knee: swing::command(&cubics[0], &self.swing.knee),
                    ankle: swing::command(&cubics[1], &self.swing.ankle),
                    phase,
                    knee_torque: None,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use osl_msgs::{JointMode, ch};

    const MASS: f32 = 82.0;

    fn frame(t_ms: u64, load_bw: f32, knee: (f32, f32), ankle: (f32, f32)) -> SensorFrame {
        let mut f = SensorFrame {
            t_mono_ns: t_ms * 1_000_000,
            axial_load_n: load_bw * MASS * phase::G,
            ..Default::default()
        };
        f.channels[ch::KNEE_POS] = knee.0;
        f.channels[ch::KNEE_VEL] = knee.1;
        f.channels[ch::ANKLE_POS] = ankle.0;
        f.channels[ch::ANKLE_VEL] = ankle.1;
        f
    }

    fn law() -> TcnLaw {
        TcnLaw::new(&TcnLawParams::default(), PhaseThresholds::default(), MASS)
    }

    #[test]
    fn defaults_validate_and_serde_refuses_unknown_keys() {
        let p = TcnLawParams::default();
        assert_eq!(p.validate(), Ok(()));
        let text = serde_json::to_string(&p).expect("serialises");
        let back: TcnLawParams = serde_json::from_str(&text).expect("parses");
        assert_eq!(back, p);
        let bad = text.replacen("\"b_d\":", "\"bd\":", 1);
        assert!(serde_json::from_str::<TcnLawParams>(&bad).is_err());
        let mut p = TcnLawParams::default();
        p.swing.ankle.kd = 100.0;
        let e = p.validate().expect_err("kd 100 is out of range");
        assert_eq!(e.key, "tcn_law.swing.ankle.kd");
        assert!(e.to_string().contains("tcn_law.swing.ankle.kd"), "{e}");
    }

    #[test]
    fn stance_tick_is_torque_with_damping() {
        let mut l = law();
        let h = [[0.0; 2]; SWING_HORIZON];
        // Loaded, knee flexing at 1 rad/s at 15°: -0.4 × 82 - 5 = -37.8 Nm; ankle -1 × 82.
        let o = l.step(&frame(10, 1.0, (0.26, 1.0), (0.0, 0.0)), [-0.4, -1.0], &h);
        assert_eq!(o.phase, Phase::Stance);
        assert_eq!(o.knee.joint_mode(), Some(JointMode::Torque));
        assert!(
            (o.knee.tau_ff_nm - -37.8).abs() < 1e-3,
            "{}",
            o.knee.tau_ff_nm
        );
        assert!((o.ankle.tau_ff_nm - -82.0).abs() < 1e-3);
        let k = o.knee_torque.expect("stance reports the parts");
        assert!((k.damp - -5.0).abs() < 1e-4 && k.wall == 0.0);
    }

    #[test]
    fn first_swing_tick_anchors_on_the_measurement_then_on_the_command() {
        let mut l = law();
        let zero = [[0.0; 2]; SWING_HORIZON];
        for t in 1..=10 {
            l.step(&frame(t * 10, 1.0, (0.1, 0.0), (0.0, 0.0)), [0.0; 2], &zero);
        }
        // Unloaded: swing. The horizon is the straight line the joints are already on, so the
        // fit through the measured anchor reproduces it: knee 0.3 rad at 2 rad/s, ankle -0.1 rad
        // at -0.5 rad/s.
        let line = |p: f32, v: f32| move |i: usize| p + v * (i + 1) as f32 * 0.01;
        let (kl, al) = (line(0.3, 2.0), line(-0.1, -0.5));
        let h: [[f32; 2]; SWING_HORIZON] = core::array::from_fn(|i| [kl(i), al(i)]);
        let o = l.step(&frame(110, 0.0, (0.3, 2.0), (-0.1, -0.5)), [0.0; 2], &h);
        assert_eq!(o.phase, Phase::Swing);
        assert_eq!(o.knee.joint_mode(), Some(JointMode::Impedance));
        assert!((o.knee.pos_rad - 0.32).abs() < 1e-5 && (o.knee.vel_rad_s - 2.0).abs() < 1e-4);
        assert!((o.ankle.pos_rad - -0.105).abs() < 1e-5);
        assert!((o.ankle.vel_rad_s - -0.5).abs() < 1e-4);
        assert_eq!((o.knee.kp, o.knee.kd), (100.0, 6.0));
        assert_eq!((o.ankle.kp, o.ankle.kd), (80.0, 3.0));
        // Next tick: the measurement says something else entirely, but the anchor is the previous
        // command (0.32 rad, 2 rad/s), so with the shifted line the command moves on by 20 mrad.
        let h2: [[f32; 2]; SWING_HORIZON] = core::array::from_fn(|i| [kl(i + 1), al(i + 1)]);
        let o2 = l.step(&frame(120, 0.0, (0.9, -3.0), (0.2, 1.0)), [0.0; 2], &h2);
        assert!((o2.knee.pos_rad - 0.34).abs() < 1e-5, "{}", o2.knee.pos_rad);
        assert!((o2.knee.vel_rad_s - 2.0).abs() < 1e-4);
        // After a 400 ms gap (longer than the horizon) the measurement is the anchor again: a
        // flat horizon at 0.9 with the knee measured at 0.9 and still gives 0.9.
        let flat = [[0.9, 0.2]; SWING_HORIZON];
        let o3 = l.step(&frame(520, 0.0, (0.9, 0.0), (0.2, 0.0)), [0.0; 2], &flat);
        assert!((o3.knee.pos_rad - 0.9).abs() < 1e-5 && o3.knee.vel_rad_s.abs() < 1e-4);
    }

    #[test]
    fn stance_resets_the_anchor() {
        let mut l = law();
        let flat = |x: f32| [[x, 0.0]; SWING_HORIZON];
        let mut t = 0;
        let mut tick = |l: &mut TcnLaw, load: f32, knee: f32, h: &[[f32; 2]; SWING_HORIZON]| {
            t += 10;
            l.step(&frame(t, load, (knee, 0.0), (0.0, 0.0)), [0.0; 2], h)
        };
        for _ in 0..10 {
            tick(&mut l, 0.0, 0.5, &flat(0.5));
        }
        for _ in 0..10 {
            tick(&mut l, 1.0, 0.1, &flat(0.5));
        }
        // Back in swing 110 ms after the last swing tick (inside the 300 ms horizon) with the
        // knee measured at 0.1 and a horizon at 0.1: had the old swing anchor (0.5) survived the
        // stance, the command would start near 0.5.
        let o = tick(&mut l, 0.2, 0.1, &flat(0.1));
        assert_eq!(o.phase, Phase::Swing);
        assert!((o.knee.pos_rad - 0.1).abs() < 1e-5, "{}", o.knee.pos_rad);
    }

    #[test]
    fn non_finite_horizon_is_refused_and_recovered_from() {
        let mut l = law();
        let mut h = [[0.4, 0.0]; SWING_HORIZON];
        l.step(&frame(10, 0.0, (0.4, 0.0), (0.0, 0.0)), [0.0; 2], &h);
        h[5][0] = f32::NAN;
        let o = l.step(&frame(20, 0.0, (0.4, 0.0), (0.0, 0.0)), [0.0; 2], &h);
        assert!(!o.knee.is_finite(), "the gate must see the bad output");
        h[5][0] = 0.4;
        let o = l.step(&frame(30, 0.0, (0.4, 0.0), (0.0, 0.0)), [0.0; 2], &h);
        assert!(o.knee.is_finite() && (o.knee.pos_rad - 0.4).abs() < 1e-5);
    }
}
