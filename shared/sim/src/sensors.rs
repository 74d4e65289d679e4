//! What the sensors see beyond the sagittal plant: the body's frontal- and transverse-plane
//! motion, and the errors real sensors have. All seeded, all allocation-free.
//!
//! # Out-of-plane motion (always on: it is the user's body, not sensor noise)
//!
//! The sagittal plant does not move out of its plane, yet a real leg's IMUs and load cell see
//! the frontal-plane sway of walking (the centre of mass moves side to side once per stride, 2-5
//! cm in prosthetic gait) and the socket's wobble after each heel strike. Both are modelled as
//! processes of their own, not as functions of the simulator's gait phase:
//! * **Sway**: an oscillator with its own phase that advances at the stride frequency with a phase
//!   diffusion of 0.6 rad/√s; each heel strike pulls it half-way toward a timing drawn for that
//!   stride (SD 0.06 cycles), and its amplitude relaxes (τ 0.3 s) toward a per-stride amplitude
//!   (lognormal, 30 % CV). Stride-to-stride variability of mediolateral motion in transfemoral
//!   gait is of that order (step width CV 20-40 %).
//! * **Heel-strike transient**: a damped 5 Hz oscillation (damping ratio 0.25) of random size per
//!   stride (SD 50 %), the socket and soft tissue ringing after impact.
//! * The load cell's mediolateral shear is the ground reaction's share of that sway (the foot
//!   pushes the body back toward the midline), its frontal moment that shear times the lever plus
//!   a mediolateral centre of pressure that wanders (8 mm, τ 40 ms) about a per-stride mean (SD 8 mm), its torsion a per-stride free moment.
//!
//! # Sensor errors (on with `SimConfig::noise`)
//!
//! | error | magnitude | source of the magnitude |
//! |---|---|---|
//! | IMU white noise | acc 0.04 m/s², gyro 0.004 rad/s per sample | MEMS IMU noise density at 100 Hz |
//! | IMU constant bias | uniform ±0.08 m/s², ±0.005 rad/s per run | turn-on bias of industrial MEMS IMUs |
//! | IMU bias random walk | acc 0.002 m/s²/√s, gyro 2e-4 rad/s/√s | in-run bias instability, a few minutes' drift |
//! | IMU scale error | uniform ±1 % per axis | MEMS scale-factor error left after factory calibration |
//! | accelerometer clipping | at `SimConfig::accel_range_g` (8 g) | the configured full-scale range |
//! | coloured noise, out-of-plane IMU axes | OU, τ 40 ms: acc 0.25 m/s², gyro 0.04 rad/s | socket and soft-tissue motion of a residual limb |
//! | load-cell white noise | 3 N, 0.3 Nm | six-axis strain-gauge cells at 100 Hz |
//! | load-cell zero offset | uniform ±3 N, ±0.3 Nm per run | zeroed unloaded, off after donning |
//! | load-cell zero drift | random walk 0.05 N/√s, 0.005 Nm/√s | thermal drift of a cell worn on the body |
//! | load-cell crosstalk | uniform ±1.5 % of full scale (1000/1000/2000 N, 100 Nm) off-diagonal | six-axis cells specify < 2 % |
//! | coloured noise, out-of-plane load axes | OU, τ 40 ms: Fy 2 N + 3 % of the axial load, Mz 0.2 Nm + 0.3 %; Mx through the centre of pressure | shear and torsion of a foot on real ground |
//! | encoder latency | one sample (the previous frame's angle and velocity) | an actuator reporting over its bus one cycle late |
//! | encoder quantisation | 14 bit, ½-LSB dither | AS5048B-class joint encoder |

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Full scale of the load cell's channels (Fx, Fy, Fz in N, Mx, My, Mz in Nm), for crosstalk.
const LC_FULL_SCALE: [f64; 6] = [1000.0, 1000.0, 2000.0, 100.0, 100.0, 100.0];
/// Correlation time of the coloured noise, s.
const OU_TAU_S: f64 = 0.04;
/// Out-of-plane axes with coloured noise: acc y, gyro x, gyro z of each IMU, then Fy, Mx, Mz.
pub(crate) const N_OU: usize = 12;

fn z(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample(StandardNormal)
}

/// Per-run and drifting sensor errors.
#[derive(Debug, Clone)]
pub(crate) struct SensorErrors {
    pub on: bool,
    /// IMU biases (acc x, y, z, gyro x, y, z per IMU), drifting.
    pub imu_bias: [[f64; 6]; 3],
    /// IMU scale factors, 1 ± 1 %.
    pub imu_scale: [[f64; 6]; 3],
    /// Load-cell zero offsets, drifting.
    pub lc_bias: [f64; 6],
    /// Load-cell sensitivity matrix: identity plus crosstalk.
    pub lc_matrix: [[f64; 6]; 6],
    /// Coloured-noise states, unit variance.
    pub ou: [f64; N_OU],
    /// Encoder readings of the previous frame.
    pub enc_prev: Option<[f64; 4]>,
    /// Time of the previous frame, s.
    pub last_t: Option<f64>,
}

impl SensorErrors {
    /// Draws the per-run errors (all zero / identity when `on` is false).
    pub(crate) fn draw(rng: &mut ChaCha8Rng, on: bool) -> Self {
        let mut u = |amp: f64| -> f64 {
            if on {
                rng.random_range(-amp..=amp)
            } else {
                0.0
            }
        };
        let mut imu_bias = [[0.0; 6]; 3];
        let mut imu_scale = [[1.0; 6]; 3];
        for (b, s) in imu_bias.iter_mut().zip(imu_scale.iter_mut()) {
            for (i, v) in b.iter_mut().enumerate() {
                *v = u(if i < 3 { 0.08 } else { 0.005 });
            }
            for v in s.iter_mut() {
                *v += u(0.01);
            }
        }
        let mut lc_bias = [0.0; 6];
        for (i, v) in lc_bias.iter_mut().enumerate() {
            *v = u(if i < 3 { 3.0 } else { 0.3 });
        }
        // Crosstalk is specified as a share of each channel's full scale: output i reads
        // ε_ij FS_i per FS_j of input j.
        let mut lc_matrix = [[0.0; 6]; 6];
        for (i, row) in lc_matrix.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = if i == j {
                    1.0
                } else {
                    u(0.015) * LC_FULL_SCALE[i] / LC_FULL_SCALE[j]
                };
            }
        }
        SensorErrors {
            on,
            imu_bias,
            imu_scale,
            lc_bias,
            lc_matrix,
            ou: [0.0; N_OU],
            enc_prev: None,
            last_t: None,
        }
    }

    /// Advances the drifting errors and the coloured noise to time `t`.
    pub(crate) fn advance(&mut self, rng: &mut ChaCha8Rng, t: f64) {
        let dt = self.last_t.map_or(0.0, |t0| (t - t0).max(0.0));
        self.last_t = Some(t);
        if !self.on || dt == 0.0 {
            return;
        }
        let sq = dt.sqrt();
        for b in &mut self.imu_bias {
            for (i, v) in b.iter_mut().enumerate() {
                *v += if i < 3 { 0.002 } else { 2e-4 } * sq * z(rng);
            }
        }
        for (i, v) in self.lc_bias.iter_mut().enumerate() {
            *v += if i < 3 { 0.05 } else { 0.005 } * sq * z(rng);
        }
        let a = (-dt / OU_TAU_S).exp();
        let k = (1.0 - a * a).sqrt();
        for v in &mut self.ou {
            *v = a * *v + k * z(rng);
        }
    }

    /// The encoder reading this frame reports (the previous frame's), given the current one.
    pub(crate) fn latched_encoders(&mut self, now: [f64; 4]) -> [f64; 4] {
        if !self.on {
            return now;
        }
        let out = self.enc_prev.unwrap_or(now);
        self.enc_prev = Some(now);
        out
    }

    /// Coloured noise of out-of-plane axis `i`, unit variance (0 when errors are off).
    pub(crate) fn coloured(&self, i: usize) -> f64 {
        if self.on { self.ou[i] } else { 0.0 }
    }
}

/// The body's out-of-plane motion, as its own process.
#[derive(Debug, Clone)]
pub(crate) struct Sway {
    rng: ChaCha8Rng,
    /// Sway oscillator phase, rad.
    psi: f64,
    /// Current amplitude factor and this stride's target.
    amp: f64,
    amp_target: f64,
    /// Heel-strike transient: time of the last heel strike, s, and its size.
    hs_t: f64,
    kick: f64,
    /// This stride's mediolateral centre of pressure, m, and free-moment factor.
    cop_ml: f64,
    free: f64,
    /// A heel strike not yet taken in by the sway: its time and the stride's timing target.
    pending: Option<f64>,
    last_t: Option<f64>,
}

/// What the out-of-plane sensors see at one instant.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct SwayReading {
    /// Mediolateral acceleration of the body, m/s².
    pub acc_ml: f64,
    /// Frontal-plane roll rate, rad/s.
    pub roll_rate: f64,
    /// Transverse-plane yaw rate, rad/s.
    pub yaw_rate: f64,
    /// Heel-strike transient, unit size.
    pub transient: f64,
    /// Mediolateral centre of pressure, m, and free-moment factor of the stride.
    pub cop_ml: f64,
    pub free: f64,
}

impl Sway {
    pub(crate) fn new(seed: u64) -> Self {
        Sway {
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5A7A_0000_0000_0005),
            psi: 0.0,
            amp: 1.0,
            amp_target: 1.0,
            hs_t: f64::NEG_INFINITY,
            kick: 0.0,
            cop_ml: 0.0,
            free: 0.0,
            pending: None,
            last_t: None,
        }
    }

    /// A heel strike at `t`.
    pub(crate) fn heel_strike(&mut self, t: f64) {
        self.pending = Some(t);
    }

    /// Advances to `t` with the current stride's frequency `hz` (0 while standing) and reads it.
    pub(crate) fn read(&mut self, t: f64, hz: f64, walking: bool) -> SwayReading {
        if let Some(t_hs) = self.pending.take() {
            let r = &mut self.rng;
            let timing = std::f64::consts::TAU * 0.06 * z(r);
            let err = (timing - self.psi + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            self.psi += 0.5 * err;
            self.amp_target = (0.3 * z(r)).exp();
            self.kick = (1.0 + 0.5 * z(r)).max(0.0);
            self.cop_ml = 0.008 * z(r);
            self.free = z(r);
            self.hs_t = t_hs;
        }
        let dt = self.last_t.map_or(0.0, |t0| (t - t0).max(0.0));
        self.last_t = Some(t);
        let w = std::f64::consts::TAU * if walking { hz } else { 0.3 };
        self.psi += w * dt + 0.6 * dt.sqrt() * z(&mut self.rng);
        self.amp += (self.amp_target - self.amp) * (dt / 0.3).min(1.0);
        let level = if walking { self.amp } else { 0.1 * self.amp };
        let since = t - self.hs_t;
        let transient = if walking && since >= 0.0 {
            let wn = std::f64::consts::TAU * 5.0;
            let zeta = 0.25;
            self.kick * (-zeta * wn * since).exp() * (wn * (1.0 - zeta * zeta).sqrt() * since).sin()
        } else {
            0.0
        };
        SwayReading {
            acc_ml: level * 0.3 * self.psi.sin(),
            roll_rate: level * 0.08 * self.psi.cos(),
            yaw_rate: level * 0.05 * (2.0 * self.psi + 1.0).sin(),
            transient,
            cop_ml: self.cop_ml,
            free: self.free,
        }
    }
}
