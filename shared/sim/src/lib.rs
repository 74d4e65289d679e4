//! osl-sim: a simulated transfemoral user walking on a simulated powered knee-ankle prosthesis.
//!
//! Seeded and deterministic (same [`SimConfig`] and same command sequence give bit-identical
//! frames), allocation-free after [`Simulator::new`], and hundreds of times faster than real time.
//! Units and sign conventions are those of `osl-msgs`.
//!
//! # What is prescribed and what is physics
//!
//! This is a **reduced-order** model. It is meant to close the loop around a controller with the
//! right qualitative mechanics (a knee that buckles without extension torque, an ankle whose
//! required torque grows with speed and load, a swinging shank that obeys gravity and the thigh's
//! motion), not to be a musculoskeletal simulation.
//!
//! **Prescribed by the user model** (`gait` module), per mode and parameter (speed, grade, step
//! height), as periodic splines over a canonical gait phase with the subject's stride time and
//! stance fraction (58-63 %, stride 1.2-1.6 s in level walking):
//! * the residual-limb thigh angle (exactly followed: the thigh IMU and the thigh tilt come from
//!   it), including the thigh lift before stair ascent;
//! * the vertical and anterior ground reaction on the prosthetic foot (double hump, ≈1-1.3 BW in
//!   level walking, up to ≈1.4 BW in stair descent), zero in swing;
//! * the reference knee and ankle angles the user expects and the reference (able-bodied-like,
//!   TF-scaled) joint moments that hold that posture under that load; the targets follow Shim et
//!   al. 2026 and team reference ml.md §5.3: peak ankle plantarflexion ≈(0.25 + 0.95 v) Nm/kg,
//!   ramp-ascent knee pre-flexion 3.3°/° of grade (subject-specific), ramp descent +0.16 Nm/kg knee
//!   resistive moment over level walking, stair descent 1.0-1.2 Nm/kg;
//! * hip progression (forward speed oscillation, vertical bob) for the accelerometers.
//!
//! Transitions: the swing of every stride blends the kinematics toward the next stride's mode (so
//! the swing before the first stair is a stair swing); an intact-limb-leading stair entry adds one
//! stride whose stance mixes both modes; gait initiation and termination ramp the load.
//!
//! **Physics** (1 kHz internal rate by default, semi-implicit Euler): knee and ankle angles are
//! dynamic states driven by the actuator torque, which the simulator computes from the held
//! [`osl_msgs::JointCommand`] at every internal step (`torque_at`, clamped to
//! [`SimConfig::torque_limit_nm`]; an unknown mode gives zero torque), plus joint friction
//! (viscous + Coulomb), rotor inertia reflected through the 41.5:1 transmission and stiff one-sided
//! end stops (knee 0..120°, ankle -30..+25°).
//! * **Stance** (foot loaded): the knee sees the external moment
//!   `-τ_ref m + F (d(θ) - d(θ_ref)) + I θ̈_ref` with `d(θ) = l_t l_s sin θ / L(θ)` the lever of the
//!   axial load `F` about the knee of the hip-knee-ankle chain. The first term is the prescribed
//!   line of the ground reaction (it balances the reference moment on the reference posture), the
//!   second makes the knee unstable: more flexion, longer lever. The user adds a hip-stabilising
//!   torque toward their reference, saturated at ≈0.2 Nm/kg, which is less than body weight needs,
//!   so a knee without extension torque **buckles**. The ankle sees `-τ_ref m + F L (sin θ_a -
//!   sin θ_a,ref) + I θ̈_ref` (inverted pendulum over the foot, `L` a quarter shank): the torque a
//!   controller must produce grows with speed and load. Stance inertia is an effective
//!   0.01 kg m² per kg of body mass.
//! * **Swing** (foot unloaded): shank+foot are a pendulum hanging from the knee, which moves with
//!   the prescribed hip and thigh (gravity + pivot acceleration + thigh angular acceleration
//!   coupling); the foot hangs from the ankle (gravity + shank acceleration coupling).
//! * **Falls**: while the axial load exceeds 30 % BW, knee flexion beyond the reference by more than
//!   25°, or a collapse (flexion velocity 5 rad/s faster than the reference with >10° excess), is a
//!   **buckle**. In swing the foot travels over the walking surface (level, ramp plane, stair treads
//!   and nosings) under a prescribed hip path; a foot that touches it beyond what the user's hip
//!   hiking can avoid is a **trip**, and on stairs a foot that does not land on the next tread but
//!   one is a **missed step** ([`judge`] has the model). A buckle is a fall, and so are trips and
//!   missed steps when [`SimConfig::trips_fall`] is on (the default; off, they are only
//!   scored): the user then unloads the prosthesis (caught
//!   by the intact leg) and the leg is put back on the reference at the next heel strike, so runs
//!   continue and the count is meaningful. Strides with a fall do not count as completed.
//!
//! Every walking stride is scored from truth ([`Scorecard`], [`StrideScore`]): falls, hip hiking,
//! minimum clearance, RMS knee and ankle deviation from the expected trajectory in stance and
//! swing, peak swing and stance knee flexion, push-off torque and work, against bands that the
//! [`judge`] module justifies from the user model.
//!
//! Not modelled: kinematic closure of the stance chain (the foot is not constrained to the floor;
//! knee and ankle angles are whatever the torques make them), foot-ground impacts, the intact leg's
//! own dynamics (it enters as the inverted pendulum under the hip in swing), frontal-plane
//! dynamics (the out-of-plane sensors read a sway process, see below), the surfaces of transition
//! strides.
//!
//! # Sensors
//! * Encoders: joint angle quantised to 2π/16384 (14-bit AS5048B-like) with ½-LSB dither noise;
//!   velocity is the plant velocity plus white noise (σ 0.02 rad/s), like an actuator that
//!   differentiates a high-rate motor encoder and filters it; both one frame late.
//! * IMUs (shank/ankle module 35 % below the knee, thigh socket 60 % below the hip, foot plate):
//!   sagittal specific force in the segment frame from rigid-body kinematics (hip-down chain in
//!   swing, ankle-up chain in stance) including gravity, through a 40 Hz first-order anti-alias
//!   filter; gyro y is exactly the segment pitch rate (`d/dt` of `θ_k - θ_thigh` for the shank, of
//!   `-θ_thigh` for the thigh, of `θ_k - θ_thigh - θ_a` for the foot, see the frame convention in
//!   `osl-msgs`). With [`SimConfig::clockless_sensors`] the out-of-plane axes (acc y, gyro x and
//!   z) read the body's sway and the socket's heel-strike ring, processes of their own with
//!   stride-to-stride variability, plus coloured noise, never the gait phase (the default); without it (the
//!   legacy model) a small stride-locked sway of the phase.
//! * Load cell (shank frame, 70 % of the shank above the ankle): ground reaction minus weight and
//!   inertia of the distal mass, sagittal moment of the ground reaction about the load cell with
//!   the centre of pressure placed where it produces the ankle's load moment (clamped to the foot);
//!   out of plane, the shear, moment and free moment that carry the sway.
//! * Errors (bias random walk, scale, clipping, zero drift, crosstalk, latency, noise): the table in
//!   the `sensors` module, each seeded and on with [`SimConfig::noise`] and the clockless model;
//!   the legacy model has white noise and constant biases.
//! * Thigh tilt: the thigh angle; `axial_load_n` = the load cell `Fz` reading.
//!
//! # Truth
//! `SimTruth::mode` (and [`Simulator::mode`]) is the current stride's mode from heel strike to
//! the prescribed toe-off and, during swing, the mode of the stride the swing leads into: what an
//! ideal intent classifier deciding at toe-off reports (the swing already is a transition swing).
//! Speed and terrain follow the same rule; strides and falls are counted per stance mode.
//! `gait_phase` is the stride phase, 0 at heel strike (standing cycles once per second).
//!
//! Random streams (all ChaCha8 from [`SimConfig::seed`]): gait variability (stride time ±1.5 %,
//! load ±2 %) is independent of sensor noise, so turning noise off does not change the walk.

mod circuit;
mod gait;
pub mod judge;
pub mod protocol;
pub mod sensors;
mod sim;
mod subject;

pub use circuit::{Circuit, CircuitError, Lead, Segment, SegmentLength};
pub use judge::{Bands, Figure, ModeScore, Scorecard, StrideScore, figure_value};
pub use sim::{ENCODER_LSB_RAD, Reference, SimConfig, SimStats, Simulator};
pub use subject::{Segments, SubjectParams};

/// Gravitational acceleration used throughout, m/s².
pub const G: f64 = 9.81;
