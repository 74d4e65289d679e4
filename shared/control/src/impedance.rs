//! The conventional controller the paper replaces: a finite-state impedance controller
//! (Simon et al. 2014; the Open-Source Leg reference walking controller).
//!
//! Four states per stride, each with a spring-damper per joint, `τ = K (θ_eq - θ) - B θ̇`:
//!
//! | index | state | entered when |
//! |---|---|---|
//! | 0 | early stance | axial load rises above `stance_on_bw` (from either swing state) |
//! | 1 | late stance | ankle dorsiflexes beyond the mode's `late_stance_ankle_deg`, or early stance lasted `early_stance_max_s` |
//! | 2 | swing flexion | axial load falls below `swing_on_bw` (from either stance state) |
//! | 3 | swing extension | knee starts extending (velocity below `swing_extension_knee_vel`) or swing flexion lasted `swing_flexion_max_s` |
//!
//! Every transition also needs `min_state_s` in the current state, which stops chatter at the
//! thresholds. Phase detection uses only the load cell and the encoders, never the simulator's
//! truth.
//!
//! **The mode, however, comes from outside**: in simulation from the frame's truth
//! ([`SensorFrame::true_mode`]), on a leg from the experimenter's choice (`osl-mode`,
//! [`ImpedanceController::set_operator_mode`]). This stands in for the intent classifier and
//! per-mode clinician tuning that a conventional powered prosthesis needs, which is exactly what
//! the end-to-end controller removes. Standing has its own parameter set; with neither (a leg
//! nobody has chosen a mode for) the controller uses level walking.
//!
//! Gains are stored per kg of body mass (Nm/rad/kg, Nm·s/rad/kg) and equilibria in degrees so
//! that a tuning file reads like a clinician's table; the controller scales them at construction.
//! The command is `JointCommand::impedance(θ_eq, 0, K·m, B·m, 0)`, executed by the actuator at its
//! own rate.

use osl_msgs::{JointCommand, Mode, NOMINAL_PERIOD_NS, Phase, SensorFrame};
use serde::{Deserialize, Serialize};

/// Spring-damper of one joint in one state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointImpedance {
    /// Stiffness, Nm/rad per kg of body mass.
    pub k: f32,
    /// Damping, Nm·s/rad per kg of body mass.
    pub b: f32,
    /// Equilibrium angle, degrees (knee flexion +, ankle dorsiflexion +).
    pub theta_eq_deg: f32,
}

/// Knee and ankle impedance of one state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateParams {
    /// Knee.
    pub knee: JointImpedance,
    /// Ankle.
    pub ankle: JointImpedance,
}

/// Change of one joint's spring-damper per unit of the mode's condition (see
/// [`ConditionScaling`]); a key left out does not change.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JointSlope {
    /// Stiffness change, Nm/rad per kg per unit.
    pub k: f32,
    /// Damping change, Nm·s/rad per kg per unit.
    pub b: f32,
    /// Equilibrium change, degrees per unit.
    pub theta_eq_deg: f32,
}

/// Change of one state's knee and ankle per unit of the mode's condition.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StateSlope {
    /// Knee.
    pub knee: JointSlope,
    /// Ankle.
    pub ankle: JointSlope,
}

/// How a mode's table changes with the walking condition, the way a clinician tunes a leg at a
/// few conditions and interpolates between them (`[impedance.<mode>.scaling]`).
///
/// The condition is the mode's own variable: walking speed in m/s for level walking, grade in
/// degrees for ramps, step height in m for stairs (what [`osl_msgs::SimTruth`] carries). The
/// mode's table holds at `reference`; at condition `c` every parameter is its table value plus
/// its slope × (`c` − `reference`), with `c` clamped to `range` (the conditions the tuning
/// covered: no extrapolation beyond them). Without a known condition (a leg: the frame has no
/// simulator truth) the table is used as it stands.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConditionScaling {
    /// The condition the mode's table is tuned at.
    pub reference: f32,
    /// The conditions the scaling covers, `[low, high]`; `reference` lies inside.
    pub range: [f32; 2],
    /// State 0.
    #[serde(default)]
    pub early_stance: StateSlope,
    /// State 1.
    #[serde(default)]
    pub late_stance: StateSlope,
    /// State 2.
    #[serde(default)]
    pub swing_flexion: StateSlope,
    /// State 3.
    #[serde(default)]
    pub swing_extension: StateSlope,
    /// Change of the early-to-late stance trigger, degrees per unit.
    #[serde(default)]
    pub late_stance_ankle_deg: f32,
}

/// The four states of one locomotion mode, plus that mode's early-to-late stance trigger.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModeParams {
    /// State 0.
    pub early_stance: StateParams,
    /// State 1.
    pub late_stance: StateParams,
    /// State 2.
    pub swing_flexion: StateParams,
    /// State 3.
    pub swing_extension: StateParams,
    /// Early → late stance when the ankle dorsiflexes beyond this, degrees.
    pub late_stance_ankle_deg: f32,
    /// How the table changes with the condition (speed, grade, step height); none: the same
    /// table at every condition.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scaling: Option<ConditionScaling>,
    /// Share of the torque that balances the ground's moment about the ankle, as the load cell
    /// measures it ([`ImpedanceController::ankle_load_moment`]), that late stance adds to the
    /// ankle's spring-damper (plantarflexion only): push-off that follows the forefoot loading
    /// (0: none, the spring-damper alone).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub late_stance_load_gain: f32,
}

fn is_zero(v: &f32) -> bool {
    *v == 0.0
}

/// Height of the load cell's sensing point above the ankle axis that [`ImpedanceParams`]
/// assumes when none is configured, m: the simulator's cell (70 % of the shank above the ankle,
/// 0.30 m for a 1.75 m user; `osl_sim`).
pub const DEFAULT_LOADCELL_ABOVE_ANKLE_M: f32 = 0.30;

fn default_lever() -> f32 {
    DEFAULT_LOADCELL_ABOVE_ANKLE_M
}

impl ModeParams {
    /// The table at condition `c` ([`ConditionScaling`]); the table itself without a scaling or
    /// without a condition (`None`). Stiffness and damping are kept non-negative.
    pub fn at(&self, c: Option<f32>) -> ModeParams {
        let (Some(sc), Some(c)) = (self.scaling, c) else {
            return *self;
        };
        let d = c.clamp(sc.range[0], sc.range[1]) - sc.reference;
        let joint = |j: JointImpedance, s: JointSlope| JointImpedance {
            k: (j.k + s.k * d).max(0.0),
            b: (j.b + s.b * d).max(0.0),
            theta_eq_deg: j.theta_eq_deg + s.theta_eq_deg * d,
        };
        let state = |p: StateParams, s: StateSlope| StateParams {
            knee: joint(p.knee, s.knee),
            ankle: joint(p.ankle, s.ankle),
        };
        ModeParams {
            early_stance: state(self.early_stance, sc.early_stance),
            late_stance: state(self.late_stance, sc.late_stance),
            swing_flexion: state(self.swing_flexion, sc.swing_flexion),
            swing_extension: state(self.swing_extension, sc.swing_extension),
            late_stance_ankle_deg: self.late_stance_ankle_deg + sc.late_stance_ankle_deg * d,
            scaling: self.scaling,
            late_stance_load_gain: self.late_stance_load_gain,
        }
    }
}

/// Phase thresholds shared by all modes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Thresholds {
    /// Swing → early stance when the axial load rises above this fraction of body weight.
    pub stance_on_bw: f32,
    /// Stance → swing flexion when the axial load falls below this fraction of body weight.
    pub swing_on_bw: f32,
    /// Swing flexion → extension when the knee velocity falls below this, rad/s.
    pub swing_extension_knee_vel: f32,
    /// Minimum time in any state before it may be left, s.
    pub min_state_s: f32,
    /// Early stance → late stance after this long at the latest, s.
    pub early_stance_max_s: f32,
    /// Swing flexion → swing extension after this long at the latest, s.
    pub swing_flexion_max_s: f32,
}

/// Every parameter of the impedance controller (`[impedance]` in rt-config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImpedanceParams {
    /// Phase thresholds.
    pub thresholds: Thresholds,
    /// Quiet standing.
    pub standing: ModeParams,
    /// Level walking (also used for an unknown mode).
    pub level_walk: ModeParams,
    /// Ramp ascent.
    pub ramp_ascent: ModeParams,
    /// Ramp descent.
    pub ramp_descent: ModeParams,
    /// Stair ascent.
    pub stair_ascent: ModeParams,
    /// Stair descent.
    pub stair_descent: ModeParams,
    /// How far the load cell's sensing point sits above the ankle axis along the shank, m: the
    /// lever that carries its moment M_y to the ankle (used by `late_stance_load_gain`).
    #[serde(default = "default_lever")]
    pub loadcell_above_ankle_m: f32,
}

const fn j(k: f32, b: f32, theta_eq_deg: f32) -> JointImpedance {
    JointImpedance { k, b, theta_eq_deg }
}

const fn s(knee: JointImpedance, ankle: JointImpedance) -> StateParams {
    StateParams { knee, ankle }
}

impl Default for ImpedanceParams {
    /// The walking modes' tables are tuned with `osl-analyze calibrate` against the gait judge
    /// for the simulated user of `rt-config/sim.toml` (docs/judge.md): the one person a clinician
    /// tuned this leg for. Other simulated people walk worse on them.
    fn default() -> Self {
        let level_walk = ModeParams {
            early_stance: s(j(2.61, 0.0389, -3.0), j(6.4, 0.000483, 0.0)),
            late_stance: s(j(0.52, 0.000369, 7.0), j(6.13, 0.0228, 2.0)),
            swing_flexion: s(j(0.941, 0.0197, 46.7), j(2.47, 0.00966, 3.01)),
            swing_extension: s(j(0.812, 0.123, 5.05), j(0.612, 0.0176, 0.75)),
            late_stance_ankle_deg: 9.31,
            scaling: None,
            late_stance_load_gain: 0.0,
        };
        ImpedanceParams {
            thresholds: Thresholds {
                stance_on_bw: 0.15,
                swing_on_bw: 0.25,
                swing_extension_knee_vel: 0.0,
                min_state_s: 0.06,
                early_stance_max_s: 0.4,
                swing_flexion_max_s: 0.35,
            },
            standing: ModeParams {
                early_stance: s(j(3.0, 0.1, 3.0), j(4.0, 0.05, 1.0)),
                late_stance: s(j(3.0, 0.1, 3.0), j(4.0, 0.05, 1.0)),
                ..level_walk
            },
            level_walk,
            ramp_ascent: ModeParams {
                early_stance: s(j(5.06, 0.719, 25.4), j(3.7, 0.134, 6.44)),
                late_stance: s(j(3.89, 0.225, 7.33), j(4.45, 0.011, 3.69)),
                swing_flexion: s(j(2.66, 0.106, 56.6), j(0.855, 0.0162, 0.74)),
                swing_extension: s(j(0.585, 0.0736, 50.0), j(0.656, 0.00499, 7.6)),
                late_stance_ankle_deg: 9.08,
                // The knee lands flexed by the nominal user's pre-flexion need, 3.3° per degree
                // of grade, over the dataset's grades (docs/training.md).
                scaling: Some(ConditionScaling {
                    reference: 10.1,
                    range: [7.8, 12.4],
                    early_stance: StateSlope::default(),
                    late_stance: StateSlope::default(),
                    swing_flexion: StateSlope::default(),
                    swing_extension: StateSlope {
                        knee: JointSlope {
                            k: 0.0,
                            b: 0.0,
                            theta_eq_deg: 3.3,
                        },
                        ankle: JointSlope::default(),
                    },
                    late_stance_ankle_deg: 0.0,
                }),
                late_stance_load_gain: 0.0,
            },
            ramp_descent: ModeParams {
                early_stance: s(j(2.97, 0.122, 19.0), j(2.46, 0.107, -3.0)),
                late_stance: s(j(8.74, 0.335, 39.0), j(3.15, 0.0546, -0.75)),
                swing_flexion: s(j(2.11, 0.109, 61.6), j(1.03, 0.0224, 3.0)),
                swing_extension: s(j(0.35, 0.07, 16.8), j(0.274, 0.00578, -1.0)),
                late_stance_ankle_deg: 2.0,
                scaling: None,
                late_stance_load_gain: 0.0,
            },
            stair_ascent: ModeParams {
                early_stance: s(j(3.53, 0.675, 28.0), j(7.42, 0.0588, 8.0)),
                late_stance: s(j(2.4, 0.0977, 3.7), j(4.82, 0.395, -4.44)),
                swing_flexion: s(j(2.35, 0.312, 109.0), j(0.868, 0.0484, 2.75)),
                swing_extension: s(j(1.68, 0.195, 59.8), j(0.225, 0.0357, 8.0)),
                late_stance_ankle_deg: 12.0,
                // The knee lands flexed by the simulated user's 120° per m of step height, over
                // the dataset's step heights (docs/training.md).
                scaling: Some(ConditionScaling {
                    reference: 0.14,
                    range: [0.102, 0.178],
                    early_stance: StateSlope::default(),
                    late_stance: StateSlope::default(),
                    swing_flexion: StateSlope::default(),
                    swing_extension: StateSlope {
                        knee: JointSlope {
                            k: 0.0,
                            b: 0.0,
                            theta_eq_deg: 120.0,
                        },
                        ankle: JointSlope::default(),
                    },
                    late_stance_ankle_deg: 0.0,
                }),
                late_stance_load_gain: 0.0,
            },
            loadcell_above_ankle_m: DEFAULT_LOADCELL_ABOVE_ANKLE_M,
            stair_descent: ModeParams {
                early_stance: s(j(2.44, 0.238, 12.0), j(2.74, 0.196, -10.0)),
                late_stance: s(j(0.502, 0.533, 54.5), j(6.98, 0.325, 5.95)),
                swing_flexion: s(j(0.0366, 0.0224, 109.0), j(0.373, 0.0498, -3.5)),
                swing_extension: s(j(0.281, 0.0621, 25.0), j(0.214, 0.0444, -13.0)),
                late_stance_ankle_deg: 5.02,
                scaling: None,
                late_stance_load_gain: 0.0,
            },
        }
    }
}

/// A parameter outside its allowed range.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamError {
    /// Full key path, e.g. `impedance.level_walk.early_stance.knee.k`.
    pub key: String,
    /// The offending value.
    pub value: f64,
    /// The allowed range, human readable.
    pub allowed: String,
}

impl std::fmt::Display for ParamError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} = {} is outside the allowed range {}",
            self.key, self.value, self.allowed
        )
    }
}

impl std::error::Error for ParamError {}

fn check(key: &dyn Fn() -> String, value: f32, lo: f32, hi: f32) -> Result<(), ParamError> {
    if value.is_finite() && (lo..=hi).contains(&value) {
        Ok(())
    } else {
        Err(ParamError {
            key: key(),
            value: f64::from(value),
            allowed: format!("{lo}..={hi}"),
        })
    }
}

/// The conditions a mode's scaling may cover: m/s (level walking), degrees (ramps), m (stairs).
fn condition_range(mode: &str) -> (f32, f32) {
    match mode {
        "level_walk" | "standing" => (0.0, 2.0),
        "ramp_ascent" | "ramp_descent" => (0.0, 25.0),
        _ => (0.0, 0.3),
    }
}

/// Checks one mode's table; `at` is appended to the key (which scaled table failed).
fn check_table(mode: &str, mp: &ModeParams, at: &str) -> Result<(), ParamError> {
    check(
        &|| format!("impedance.{mode}.late_stance_ankle_deg{at}"),
        mp.late_stance_ankle_deg,
        -30.0,
        25.0,
    )?;
    check(
        &|| format!("impedance.{mode}.late_stance_load_gain{at}"),
        mp.late_stance_load_gain,
        0.0,
        1.0,
    )?;
    let states = [
        ("early_stance", &mp.early_stance),
        ("late_stance", &mp.late_stance),
        ("swing_flexion", &mp.swing_flexion),
        ("swing_extension", &mp.swing_extension),
    ];
    for (state, sp) in states {
        for (joint, ji, lo, hi) in [
            ("knee", &sp.knee, -5.0, 110.0),
            ("ankle", &sp.ankle, -30.0, 25.0),
        ] {
            let key = |f: &'static str| move || format!("impedance.{mode}.{state}.{joint}.{f}{at}");
            check(&key("k"), ji.k, 0.0, 15.0)?;
            check(&key("b"), ji.b, 0.0, 1.5)?;
            check(&key("theta_eq_deg"), ji.theta_eq_deg, lo, hi)?;
        }
    }
    Ok(())
}

impl ImpedanceParams {
    /// Mode names as they appear in key paths, with their parameters.
    fn modes(&self) -> [(&'static str, &ModeParams); 6] {
        [
            Mode::Standing,
            Mode::LevelWalk,
            Mode::RampAscent,
            Mode::RampDescent,
            Mode::StairAscent,
            Mode::StairDescent,
        ]
        .map(|m| (Self::key(m), self.for_mode(m)))
    }

    /// The table name of `mode` in rt-config (`[impedance.<key>]`; unknown → level walking).
    pub fn key(mode: Mode) -> &'static str {
        match mode {
            Mode::Standing => "standing",
            Mode::Unknown | Mode::LevelWalk => "level_walk",
            Mode::RampAscent => "ramp_ascent",
            Mode::RampDescent => "ramp_descent",
            Mode::StairAscent => "stair_ascent",
            Mode::StairDescent => "stair_descent",
        }
    }

    /// Checks every value against its physically sensible range; the error names the full key path.
    pub fn validate(&self) -> Result<(), ParamError> {
        let t = &self.thresholds;
        let tk = |f: &'static str| move || format!("impedance.thresholds.{f}");
        check(&tk("stance_on_bw"), t.stance_on_bw, 0.02, 0.8)?;
        check(&tk("swing_on_bw"), t.swing_on_bw, 0.02, 0.8)?;
        check(
            &tk("swing_extension_knee_vel"),
            t.swing_extension_knee_vel,
            -5.0,
            5.0,
        )?;
        check(&tk("min_state_s"), t.min_state_s, 0.0, 0.5)?;
        check(&tk("early_stance_max_s"), t.early_stance_max_s, 0.05, 3.0)?;
        check(&tk("swing_flexion_max_s"), t.swing_flexion_max_s, 0.05, 3.0)?;
        check(
            &|| "impedance.loadcell_above_ankle_m".to_string(),
            self.loadcell_above_ankle_m,
            0.0,
            0.6,
        )?;
        for (mode, mp) in self.modes() {
            check_table(mode, mp, "")?;
            if let Some(sc) = &mp.scaling {
                let (lo, hi) = condition_range(mode);
                let key = |f: &'static str| move || format!("impedance.{mode}.scaling.{f}");
                check(&key("range[0]"), sc.range[0], lo, hi)?;
                check(&key("range[1]"), sc.range[1], sc.range[0], hi)?;
                check(&key("reference"), sc.reference, sc.range[0], sc.range[1])?;
                // Every slope must keep the table inside its ranges over the whole range.
                for c in sc.range {
                    let at = format!(" (with impedance.{mode}.scaling at {c})");
                    check_table(mode, &mp.at(Some(c)), &at)?;
                }
            }
        }
        Ok(())
    }

    /// The condition of `mode` in `frame`: speed (level walking), grade (ramps) or step height
    /// (stairs) from the simulator's truth; `None` without truth or for standing.
    pub fn condition(mode: Mode, frame: &SensorFrame) -> Option<f32> {
        if frame.valid & osl_msgs::valid::SIM_TRUTH == 0 {
            return None;
        }
        match mode {
            Mode::LevelWalk => Some(frame.truth.speed_mps),
            Mode::RampAscent | Mode::RampDescent | Mode::StairAscent | Mode::StairDescent => {
                Some(frame.truth.terrain)
            }
            Mode::Standing | Mode::Unknown => None,
        }
    }

    /// Parameters of `mode` (unknown → level walking).
    pub fn for_mode(&self, mode: Mode) -> &ModeParams {
        match mode {
            Mode::Standing => &self.standing,
            Mode::Unknown | Mode::LevelWalk => &self.level_walk,
            Mode::RampAscent => &self.ramp_ascent,
            Mode::RampDescent => &self.ramp_descent,
            Mode::StairAscent => &self.stair_ascent,
            Mode::StairDescent => &self.stair_descent,
        }
    }

    /// Parameters of `mode`, to edit (unknown → level walking).
    pub fn for_mode_mut(&mut self, mode: Mode) -> &mut ModeParams {
        match mode {
            Mode::Standing => &mut self.standing,
            Mode::Unknown | Mode::LevelWalk => &mut self.level_walk,
            Mode::RampAscent => &mut self.ramp_ascent,
            Mode::RampDescent => &mut self.ramp_descent,
            Mode::StairAscent => &mut self.stair_ascent,
            Mode::StairDescent => &mut self.stair_descent,
        }
    }
}

/// FSM state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum State {
    /// Loading response to mid stance.
    EarlyStance = 0,
    /// Terminal stance and push-off.
    LateStance = 1,
    /// Early swing, knee flexing.
    SwingFlexion = 2,
    /// Late swing, knee extending toward heel strike.
    SwingExtension = 3,
}

impl State {
    /// Stance or swing.
    pub fn phase(self) -> Phase {
        match self {
            State::EarlyStance | State::LateStance => Phase::Stance,
            State::SwingFlexion | State::SwingExtension => Phase::Swing,
        }
    }
}

/// What the controller decided for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImpedanceOutput {
    /// Knee command.
    pub knee: JointCommand,
    /// Ankle command.
    pub ankle: JointCommand,
    /// Phase of the FSM state.
    pub phase: Phase,
    /// FSM state index (see [`State`]).
    pub state: u8,
    /// Mode whose parameters were used (unknown is reported as level walking).
    pub mode: Mode,
}

/// The finite-state impedance controller.
#[derive(Debug, Clone)]
pub struct ImpedanceController {
    params: ImpedanceParams,
    mass: f32,
    weight_n: f32,
    state: Option<State>,
    in_state_s: f32,
    last_t_ns: Option<u64>,
    operator_mode: Mode,
}

impl ImpedanceController {
    /// A controller for a user of `body_mass_kg`. `params` should have passed
    /// [`ImpedanceParams::validate`].
    pub fn new(params: ImpedanceParams, body_mass_kg: f32) -> Self {
        ImpedanceController {
            params,
            mass: body_mass_kg,
            weight_n: body_mass_kg * 9.81,
            state: None,
            in_state_s: 0.0,
            last_t_ns: None,
            operator_mode: Mode::Unknown,
        }
    }

    /// The experimenter's mode choice, used for frames without the simulator's truth
    /// ([`Mode::Unknown`]: none, level walking).
    pub fn set_operator_mode(&mut self, mode: Mode) {
        self.operator_mode = mode;
    }

    /// The ankle torque that balances the ground's moment about the ankle axis, as the load
    /// cell measures it, Nm (dorsiflexion +): the cell's sagittal moment carried down to the
    /// ankle by its shear force, `M_y + loadcell_above_ankle_m × F_x`, both in the cell's
    /// shank-fixed frame. When the forefoot carries the load in late stance it is negative: the
    /// plantarflexion torque that holds the foot against the ground.
    pub fn ankle_load_moment(&self, frame: &SensorFrame) -> f32 {
        frame.channels[osl_msgs::ch::LC_MY]
            + self.params.loadcell_above_ankle_m * frame.channels[osl_msgs::ch::LOADCELL]
    }

    /// Current FSM state (`None` before the first frame).
    pub fn state(&self) -> Option<State> {
        self.state
    }

    /// Advances the FSM with `frame` and returns the commands. Allocation-free.
    pub fn step(&mut self, frame: &SensorFrame) -> ImpedanceOutput {
        let dt = match self.last_t_ns {
            Some(t0) if frame.t_mono_ns > t0 => ((frame.t_mono_ns - t0) as f32 * 1e-9).min(0.1),
            _ => NOMINAL_PERIOD_NS as f32 * 1e-9,
        };
        self.last_t_ns = Some(frame.t_mono_ns);
        // The simulator's truth where the frame has it, else the experimenter's choice.
        let mode = match (frame.true_mode(), self.operator_mode) {
            (Mode::Unknown, Mode::Unknown) => Mode::LevelWalk,
            (Mode::Unknown, m) | (m, _) => m,
        };
        let th = self.params.thresholds;
        let mp = self
            .params
            .for_mode(mode)
            .at(ImpedanceParams::condition(mode, frame));
        let load = frame.axial_load_n / self.weight_n;
        let state = match self.state {
            None => {
                if load > th.stance_on_bw {
                    State::EarlyStance
                } else {
                    State::SwingExtension
                }
            }
            Some(cur) => {
                self.in_state_s += dt;
                let dwell = self.in_state_s >= th.min_state_s;
                let next = match cur {
                    _ if !dwell => cur,
                    State::EarlyStance | State::LateStance if load < th.swing_on_bw => {
                        State::SwingFlexion
                    }
                    State::EarlyStance
                        if frame.ankle_pos() > mp.late_stance_ankle_deg.to_radians()
                            || self.in_state_s >= th.early_stance_max_s =>
                    {
                        State::LateStance
                    }
                    State::SwingFlexion | State::SwingExtension if load > th.stance_on_bw => {
                        State::EarlyStance
                    }
                    State::SwingFlexion
                        if frame.knee_vel() < th.swing_extension_knee_vel
                            || self.in_state_s >= th.swing_flexion_max_s =>
                    {
                        State::SwingExtension
                    }
                    other => other,
                };
                if next != cur {
                    self.in_state_s = 0.0;
                }
                next
            }
        };
        self.state = Some(state);
        let sp = match state {
            State::EarlyStance => mp.early_stance,
            State::LateStance => mp.late_stance,
            State::SwingFlexion => mp.swing_flexion,
            State::SwingExtension => mp.swing_extension,
        };
        let cmd = |ji: &JointImpedance, tau_ff: f32| {
            JointCommand::impedance(
                ji.theta_eq_deg.to_radians(),
                0.0,
                ji.k * self.mass,
                ji.b * self.mass,
                tau_ff,
            )
        };
        // Push-off only: plantarflexion (negative), never a dorsiflexing push.
        let push = if state == State::LateStance && mp.late_stance_load_gain > 0.0 {
            let m = self.ankle_load_moment(frame);
            if frame.valid & osl_msgs::valid::LOADCELL != 0 && m.is_finite() {
                (mp.late_stance_load_gain * m).min(0.0)
            } else {
                0.0
            }
        } else {
            0.0
        };
        ImpedanceOutput {
            knee: cmd(&sp.knee, 0.0),
            ankle: cmd(&sp.ankle, push),
            phase: state.phase(),
            state: state as u8,
            mode,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use osl_msgs::{ch, valid};

    const MASS: f32 = 80.0;

    fn frame(
        t_ms: u64,
        load_bw: f32,
        knee_deg: f32,
        knee_vel: f32,
        ankle_deg: f32,
        mode: Mode,
    ) -> SensorFrame {
        let mut f = SensorFrame {
            t_mono_ns: t_ms * 1_000_000,
            axial_load_n: load_bw * MASS * 9.81,
            valid: valid::ALL_DEVICES | valid::SIM_TRUTH,
            ..Default::default()
        };
        f.channels[ch::KNEE_POS] = knee_deg.to_radians();
        f.channels[ch::KNEE_VEL] = knee_vel;
        f.channels[ch::ANKLE_POS] = ankle_deg.to_radians();
        f.truth.mode = mode as u8;
        f
    }

    #[test]
    fn defaults_validate() {
        assert_eq!(ImpedanceParams::default().validate(), Ok(()));
    }

    #[test]
    fn validate_names_the_key_path() {
        let mut p = ImpedanceParams::default();
        p.level_walk.early_stance.knee.k = 40.0;
        let e = p.validate().expect_err("k = 40 Nm/rad/kg is out of range");
        assert_eq!(e.key, "impedance.level_walk.early_stance.knee.k");
        assert_eq!(e.value, 40.0);
        let msg = e.to_string();
        assert!(
            msg.contains("impedance.level_walk.early_stance.knee.k") && msg.contains("40"),
            "{msg}"
        );
        let mut p = ImpedanceParams::default();
        p.stair_descent.swing_extension.ankle.theta_eq_deg = f32::NAN;
        let e = p.validate().expect_err("NaN is refused");
        assert_eq!(
            e.key,
            "impedance.stair_descent.swing_extension.ankle.theta_eq_deg"
        );
        let mut p = ImpedanceParams::default();
        p.thresholds.swing_on_bw = 0.0;
        assert_eq!(
            p.validate().map_err(|e| e.key),
            Err("impedance.thresholds.swing_on_bw".to_string())
        );
    }

    #[test]
    fn serde_rejects_unknown_keys_and_roundtrips() {
        let p = ImpedanceParams::default();
        let text = serde_json::to_string(&p).expect("serialises");
        let back: ImpedanceParams = serde_json::from_str(&text).expect("parses");
        assert_eq!(back, p);
        let bad = text.replacen("\"k\":", "\"kk\":", 1);
        assert!(serde_json::from_str::<ImpedanceParams>(&bad).is_err());
    }

    #[test]
    fn walks_through_the_four_states() {
        let p = ImpedanceParams::default();
        let trigger = p.level_walk.late_stance_ankle_deg;
        let mut c = ImpedanceController::new(p, MASS);
        let lw = Mode::LevelWalk;
        let mut t = 0;
        let mut step = |c: &mut ImpedanceController, load, knee, vel, ankle| {
            t += 10;
            c.step(&frame(t, load, knee, vel, ankle, lw))
        };
        // Loaded at start: early stance, stance phase.
        let o = step(&mut c, 0.8, 5.0, 0.0, 0.0);
        assert_eq!(
            (o.state, o.phase),
            (State::EarlyStance as u8, Phase::Stance)
        );
        // Dorsiflexion beyond the level-walking trigger after the dwell: late stance.
        for _ in 0..10 {
            step(&mut c, 1.0, 5.0, 0.0, trigger - 2.0);
        }
        assert_eq!(
            c.state(),
            Some(State::EarlyStance),
            "ankle below trigger stays early"
        );
        let o = step(&mut c, 1.0, 5.0, 0.0, trigger + 2.0);
        assert_eq!(o.state, State::LateStance as u8);
        // Unloading below 25 % BW: swing flexion (after dwell).
        for _ in 0..6 {
            step(&mut c, 0.9, 8.0, 0.0, 8.0);
        }
        let o = step(&mut c, 0.2, 20.0, 3.0, -5.0);
        assert_eq!(
            (o.state, o.phase),
            (State::SwingFlexion as u8, Phase::Swing)
        );
        // A load blip right after toe-off does not bounce back (dwell).
        let o = step(&mut c, 0.3, 30.0, 3.0, -5.0);
        assert_eq!(o.state, State::SwingFlexion as u8);
        // Knee still flexing: stays; knee starts extending: swing extension.
        for _ in 0..6 {
            step(&mut c, 0.0, 50.0, 2.0, -5.0);
        }
        assert_eq!(c.state(), Some(State::SwingFlexion));
        let o = step(&mut c, 0.0, 60.0, -0.5, -5.0);
        assert_eq!(o.state, State::SwingExtension as u8);
        // Heel strike: early stance again.
        for _ in 0..6 {
            step(&mut c, 0.0, 10.0, -2.0, 0.0);
        }
        let o = step(&mut c, 0.2, 5.0, 0.0, 0.0);
        assert_eq!(o.state, State::EarlyStance as u8);
    }

    #[test]
    fn commands_follow_state_and_mode() {
        let p = ImpedanceParams::default();
        let mut c = ImpedanceController::new(p.clone(), MASS);
        let o = c.step(&frame(10, 0.9, 5.0, 0.0, 0.0, Mode::StairDescent));
        assert_eq!(o.mode, Mode::StairDescent);
        let want = &p.stair_descent.early_stance.knee;
        assert!((o.knee.kp - want.k * MASS).abs() < 1e-3);
        assert!((o.knee.kd - want.b * MASS).abs() < 1e-3);
        assert!((o.knee.pos_rad - want.theta_eq_deg.to_radians()).abs() < 1e-6);
        // Without truth (hardware) the level-walking set is used.
        let mut f = frame(20, 0.9, 5.0, 0.0, 0.0, Mode::StairDescent);
        f.valid = osl_msgs::valid::ALL_DEVICES;
        let o = c.step(&f);
        assert_eq!(o.mode, Mode::LevelWalk);
        assert!((o.knee.kp - p.level_walk.early_stance.knee.k * MASS).abs() < 1e-3);
        // Standing uses its own set.
        let o = c.step(&frame(30, 0.5, 3.0, 0.0, 0.0, Mode::Standing));
        assert!((o.ankle.kp - p.standing.early_stance.ankle.k * MASS).abs() < 1e-3);
    }

    #[test]
    fn on_a_leg_the_experimenters_mode_is_used_and_the_truth_wins_in_simulation() {
        let p = ImpedanceParams::default();
        let mut c = ImpedanceController::new(p.clone(), MASS);
        c.set_operator_mode(Mode::StairAscent);
        // A frame without truth (hardware): the operator's choice.
        let mut f = frame(10, 0.9, 5.0, 0.0, 0.0, Mode::LevelWalk);
        f.valid = osl_msgs::valid::ALL_DEVICES;
        let o = c.step(&f);
        assert_eq!(o.mode, Mode::StairAscent);
        assert!((o.knee.kp - p.stair_ascent.early_stance.knee.k * MASS).abs() < 1e-3);
        // A simulated frame: its truth, whatever the operator chose.
        let o = c.step(&frame(20, 0.9, 5.0, 0.0, 0.0, Mode::RampDescent));
        assert_eq!(o.mode, Mode::RampDescent);
        // The choice withdrawn: level walking again.
        c.set_operator_mode(Mode::Unknown);
        let mut f = frame(30, 0.9, 5.0, 0.0, 0.0, Mode::LevelWalk);
        f.valid = osl_msgs::valid::ALL_DEVICES;
        assert_eq!(c.step(&f).mode, Mode::LevelWalk);
    }

    /// A ramp-ascent table whose knee equilibria rise 3 °/° of grade between 8° and 12°.
    fn ramp_scaled() -> ImpedanceParams {
        let mut p = ImpedanceParams::default();
        p.ramp_ascent.scaling = Some(ConditionScaling {
            reference: 10.0,
            range: [8.0, 12.0],
            early_stance: StateSlope {
                knee: JointSlope {
                    theta_eq_deg: 3.0,
                    k: -0.5,
                    b: 0.0,
                },
                ankle: JointSlope::default(),
            },
            late_stance: StateSlope::default(),
            swing_flexion: StateSlope::default(),
            swing_extension: StateSlope::default(),
            late_stance_ankle_deg: 0.5,
        });
        p
    }

    #[test]
    fn a_scaled_table_follows_the_condition_within_its_range() {
        let p = ramp_scaled();
        assert_eq!(p.validate(), Ok(()));
        let m = p.ramp_ascent;
        let base = m.early_stance.knee;
        let at = |c| m.at(Some(c)).early_stance.knee;
        assert_eq!(at(10.0), base);
        assert!((at(11.0).theta_eq_deg - (base.theta_eq_deg + 3.0)).abs() < 1e-5);
        assert!((at(9.0).theta_eq_deg - (base.theta_eq_deg - 3.0)).abs() < 1e-5);
        assert!((at(11.0).k - (base.k - 0.5)).abs() < 1e-5);
        // Clamped to the tuned range: no extrapolation.
        assert_eq!(at(20.0), at(12.0));
        assert_eq!(at(2.0), at(8.0));
        assert!(
            (m.at(Some(12.0)).late_stance_ankle_deg - (m.late_stance_ankle_deg + 1.0)).abs() < 1e-5
        );
        // Unscaled states and joints and an unknown condition are the table itself.
        assert_eq!(m.at(Some(12.0)).late_stance, m.late_stance);
        assert_eq!(m.at(None), m);
        // A stiffness slope never makes a negative stiffness.
        let mut steep = m;
        if let Some(sc) = steep.scaling.as_mut() {
            sc.early_stance.knee.k = -100.0;
        }
        assert_eq!(steep.at(Some(12.0)).early_stance.knee.k, 0.0);
    }

    #[test]
    fn the_controller_scales_with_the_simulators_terrain_and_not_on_a_leg() {
        let p = ramp_scaled();
        let base = p.ramp_ascent.early_stance.knee.theta_eq_deg;
        let mut c = ImpedanceController::new(p.clone(), MASS);
        let mut f = frame(10, 0.9, 5.0, 0.0, 0.0, Mode::RampAscent);
        f.truth.terrain = 11.0;
        let o = c.step(&f);
        assert_eq!(o.state, State::EarlyStance as u8);
        assert!((o.knee.pos_rad.to_degrees() - (base + 3.0)).abs() < 1e-3);
        // The same frame from a leg (no truth, the operator's mode): the table as it stands.
        let mut c = ImpedanceController::new(p, MASS);
        c.set_operator_mode(Mode::RampAscent);
        f.valid = osl_msgs::valid::ALL_DEVICES;
        let o = c.step(&f);
        assert_eq!(o.mode, Mode::RampAscent);
        assert!((o.knee.pos_rad.to_degrees() - base).abs() < 1e-3);
    }

    #[test]
    fn a_scaling_that_leaves_the_ranges_is_refused_by_key_and_condition() {
        let mut p = ramp_scaled();
        if let Some(sc) = p.ramp_ascent.scaling.as_mut() {
            // 25.4° − 2 × 50 °/° at 8° is below the knee's −5°, the first end checked.
            sc.early_stance.knee.theta_eq_deg = 50.0;
        }
        let e = p.validate().expect_err("the knee leaves its range");
        assert_eq!(
            e.key,
            "impedance.ramp_ascent.early_stance.knee.theta_eq_deg (with impedance.ramp_ascent.scaling at 8)"
        );
        // A table near the top of the knee's range: only the high end leaves it.
        p.ramp_ascent.early_stance.knee.theta_eq_deg = 100.0;
        if let Some(sc) = p.ramp_ascent.scaling.as_mut() {
            sc.early_stance.knee.theta_eq_deg = 12.0;
        }
        let e = p.validate().expect_err("past 110 at the high grade");
        assert_eq!(
            e.key,
            "impedance.ramp_ascent.early_stance.knee.theta_eq_deg (with impedance.ramp_ascent.scaling at 12)"
        );
        let mut p = ramp_scaled();
        if let Some(sc) = p.ramp_ascent.scaling.as_mut() {
            sc.reference = 14.0;
        }
        assert_eq!(
            p.validate().map_err(|e| e.key),
            Err("impedance.ramp_ascent.scaling.reference".to_string())
        );
        let mut p = ramp_scaled();
        if let Some(sc) = p.ramp_ascent.scaling.as_mut() {
            sc.range = [12.0, 8.0];
        }
        assert_eq!(
            p.validate().map_err(|e| e.key),
            Err("impedance.ramp_ascent.scaling.range[1]".to_string())
        );
        let mut p = ImpedanceParams::default();
        p.level_walk.scaling = ramp_scaled().ramp_ascent.scaling;
        assert_eq!(
            p.validate().map_err(|e| e.key),
            Err("impedance.level_walk.scaling.range[0]".to_string()),
            "level walking's condition is a speed, 0..=2 m/s"
        );
    }

    #[test]
    fn late_stance_adds_a_share_of_the_load_cells_ankle_moment_as_push_off() {
        let mut p = ImpedanceParams::default();
        p.level_walk.late_stance_load_gain = 0.5;
        assert_eq!(p.validate(), Ok(()));
        assert_eq!(
            ImpedanceParams::default().standing.late_stance_load_gain,
            0.0,
            "quiet standing pushes nothing"
        );
        let trigger = p.level_walk.late_stance_ankle_deg;
        let lever = p.loadcell_above_ankle_m;
        let mut c = ImpedanceController::new(p, MASS);
        let lw = Mode::LevelWalk;
        let loaded = |t: u64, ankle: f32, my: f32, fx: f32| {
            let mut f = frame(t, 1.0, 5.0, 0.0, ankle, lw);
            f.channels[ch::LC_MY] = my;
            f.channels[ch::LOADCELL] = fx;
            f
        };
        // Early stance: the spring-damper alone, whatever the load.
        let o = c.step(&loaded(10, 0.0, -10.0, -100.0));
        assert_eq!(o.state, State::EarlyStance as u8);
        assert_eq!(o.ankle.tau_ff_nm, 0.0);
        for t in 2..10 {
            c.step(&loaded(t * 10, 0.0, -10.0, -100.0));
        }
        let o = c.step(&loaded(100, trigger + 2.0, -10.0, -100.0));
        assert_eq!(o.state, State::LateStance as u8);
        let want = 0.5 * (-10.0 + lever * -100.0);
        assert!(
            (o.ankle.tau_ff_nm - want).abs() < 1e-4,
            "{}",
            o.ankle.tau_ff_nm
        );
        assert_eq!(o.knee.tau_ff_nm, 0.0);
        // A moment the other way (heel loading) pushes nothing.
        let o = c.step(&loaded(110, trigger + 2.0, 10.0, 100.0));
        assert_eq!(o.ankle.tau_ff_nm, 0.0);
        // A load cell flagged invalid pushes nothing.
        let mut f = loaded(120, trigger + 2.0, -10.0, -100.0);
        f.valid &= !osl_msgs::valid::LOADCELL;
        assert_eq!(c.step(&f).ankle.tau_ff_nm, 0.0);
        // Gain 0: no feed-forward at all.
        let mut p = ImpedanceParams::default();
        p.level_walk.late_stance_load_gain = 0.0;
        let mut c = ImpedanceController::new(p, MASS);
        for t in 1..10 {
            c.step(&loaded(t * 10, 0.0, -10.0, -100.0));
        }
        let o = c.step(&loaded(100, trigger + 2.0, -10.0, -100.0));
        assert_eq!((o.state, o.ankle.tau_ff_nm), (State::LateStance as u8, 0.0));
    }

    #[test]
    fn a_load_gain_or_lever_out_of_range_is_refused_by_key() {
        let mut p = ImpedanceParams::default();
        p.ramp_descent.late_stance_load_gain = 1.5;
        assert_eq!(
            p.validate().map_err(|e| e.key),
            Err("impedance.ramp_descent.late_stance_load_gain".to_string())
        );
        let p = ImpedanceParams {
            loadcell_above_ankle_m: 0.9,
            ..Default::default()
        };
        assert_eq!(
            p.validate().map_err(|e| e.key),
            Err("impedance.loadcell_above_ankle_m".to_string())
        );
    }

    #[test]
    fn early_stance_times_out_into_late_stance() {
        let p = ImpedanceParams::default();
        let max = p.thresholds.early_stance_max_s;
        let mut c = ImpedanceController::new(p, MASS);
        let mut t = 0;
        while (t as f32) * 1e-3 < max + 0.05 {
            t += 10;
            c.step(&frame(t, 1.0, 5.0, 0.0, -5.0, Mode::RampAscent));
        }
        assert_eq!(c.state(), Some(State::LateStance));
    }
}
