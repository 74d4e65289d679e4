//! The simulator: gait generator + leg plant + sensor models, stepped at an internal rate.

use osl_msgs::{JointCommand, Mode, SensorFrame, SimTruth, ch, valid};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::G;
use crate::circuit::Circuit;
use crate::gait::{Profile, Scheduler, Stride};
use crate::judge::{Bands, Scorecard, StrideAcc, StrideScore, SwingPlan};
use crate::sensors::{SensorErrors, Sway};
use crate::subject::{Segments, SubjectParams};

/// Encoder resolution: 14-bit absolute encoder on the joint (AS5048B-like), rad per count.
pub const ENCODER_LSB_RAD: f64 = std::f64::consts::TAU / 16384.0;

/// Everything that defines a simulation run.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Seed of every random stream (gait variability, sensor noise and biases).
    pub seed: u64,
    /// The simulated user.
    pub subject: SubjectParams,
    /// What the user walks.
    pub circuit: Circuit,
    /// Sensor noise and biases on (off: exact, quantised readings only).
    pub noise: bool,
    /// Actuator peak torque, Nm (knee, ankle); commands are clamped to ±this.
    pub torque_limit_nm: [f32; 2],
    /// Internal plant rate, Hz; commands are evaluated (impedance law) at this rate.
    pub substep_hz: f32,
    /// Motor rotor inertia, kg m², reflected to the joint through `gear_ratio²`.
    pub rotor_inertia_kgm2: f32,
    /// Transmission ratio motor:joint.
    pub gear_ratio: f32,
    /// Joint viscous friction, Nm s/rad.
    pub joint_damping: f32,
    /// Joint Coulomb friction, Nm.
    pub joint_coulomb_nm: f32,
    /// Fall criterion: knee flexion beyond the user's reference by more than this, degrees.
    pub fall_excess_flexion_deg: f32,
    /// Fall criterion applies only while the axial load exceeds this fraction of body weight.
    pub fall_min_load_bw: f32,
    /// Stair tread depth (going), m; the rise is the circuit's step height.
    pub stair_going_m: f32,
    /// Accelerometer full-scale range, g; readings clip there (clockless sensors).
    pub accel_range_g: f32,
    /// The clockless sensor model (`sensors` module): out-of-plane axes from a sway process and
    /// every sensor error a real leg has (on by default). Off is the legacy model: the out-of-plane
    /// axes are functions of the gait phase with constant biases, kept to reproduce earlier runs.
    pub clockless_sensors: bool,
    /// Trips and missed steps are falls (counted in `falls`, the leg caught and reset; on by
    /// default). Off, they are only scored ([`SimStats::trips`], the scorecard) and the stride
    /// goes on.
    pub trips_fall: bool,
    /// The gait judge's bands (see the `judge` module docs).
    pub bands: Bands,
}

impl SimConfig {
    /// A configuration with the default plant for `subject` walking `circuit`.
    pub fn new(seed: u64, subject: SubjectParams, circuit: Circuit) -> Self {
        SimConfig {
            seed,
            subject,
            circuit,
            noise: true,
            torque_limit_nm: [120.0, 120.0],
            substep_hz: 1000.0,
            rotor_inertia_kgm2: 1.2e-4,
            gear_ratio: 41.5,
            joint_damping: 0.5,
            joint_coulomb_nm: 1.0,
            fall_excess_flexion_deg: 25.0,
            fall_min_load_bw: 0.3,
            stair_going_m: 0.30,
            accel_range_g: 8.0,
            clockless_sensors: true,
            trips_fall: true,
            bands: Bands::default(),
        }
    }

    /// Subject `seed % 18` of population `seed`, walking [`Circuit::demo`]`(seed)`.
    pub fn demo(seed: u64) -> Self {
        let id = (seed % 18) as u8;
        Self::new(seed, SubjectParams::sample(seed, id), Circuit::demo(seed))
    }
}

/// Run statistics.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SimStats {
    /// Falls since the start: buckles, and trips and missed steps when
    /// [`SimConfig::trips_fall`] is on.
    pub falls: u32,
    /// Falls per [`Mode`] (index `Mode as usize`).
    pub falls_per_mode: [u32; 7],
    /// Knee buckles under load.
    pub buckles: u32,
    /// Trips: the swinging foot touched the surface or a nosing beyond what hip hiking avoids.
    pub trips: u32,
    /// Stair strides whose foot did not land on the next tread but one.
    pub missed_steps: u32,
    /// Completed prosthetic-side strides per [`Mode`] (index `Mode as usize`); a stride with a fall
    /// is not counted, standing is never counted.
    pub strides: [u32; 7],
    /// Simulated time, s.
    pub sim_time_s: f64,
    /// Time with the prosthetic foot loaded, s.
    pub stance_time_s: f64,
    /// Time with the prosthetic foot unloaded, s.
    pub swing_time_s: f64,
}

/// The user's reference (able-bodied-like, TF-scaled) state at the current instant.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Reference {
    /// Thigh angle from vertical, rad (flexion +); the thigh follows it exactly.
    pub thigh_rad: f32,
    /// Knee angle the user expects, rad.
    pub knee_rad: f32,
    /// Ankle angle the user expects, rad.
    pub ankle_rad: f32,
    /// Knee moment that holds the reference under the prescribed load, Nm/kg.
    pub knee_tau_nm_per_kg: f32,
    /// Ankle moment that holds the reference under the prescribed load, Nm/kg.
    pub ankle_tau_nm_per_kg: f32,
    /// Vertical ground reaction the user puts on the prosthesis, body weights.
    pub grf_bw: f32,
}

#[derive(Debug, Clone, Copy, Default)]
struct Joint {
    q: f64,
    qd: f64,
    qdd: f64,
}

/// Planar vector (x anterior, z up).
type V2 = [f64; 2];

/// Acceleration of a point at `r` on a segment rotating with pitch rate `w` and pitch
/// acceleration `a` (positive pitch turns z toward x): `a (r_z, -r_x) - w² r`.
fn rot_acc(a: f64, w: f64, r: V2) -> V2 {
    [a * r[1] - w * w * r[0], -a * r[0] - w * w * r[1]]
}

fn add(a: V2, b: V2) -> V2 {
    [a[0] + b[0], a[1] + b[1]]
}

fn scale(a: V2, k: f64) -> V2 {
    [a[0] * k, a[1] * k]
}

/// World vector expressed in a segment frame of the given pitch.
fn to_segment(v: V2, pitch: f64) -> V2 {
    let (s, c) = pitch.sin_cos();
    [v[0] * c - v[1] * s, v[0] * s + v[1] * c]
}

/// Hard stop torque: stiff spring-damper that only pushes.
fn stop(q: f64, qd: f64, lo: f64, hi: f64) -> f64 {
    const K: f64 = 3000.0;
    const B: f64 = 25.0;
    if q < lo {
        (K * (lo - q) - B * qd).max(0.0)
    } else if q > hi {
        (K * (hi - q) - B * qd).min(0.0)
    } else {
        0.0
    }
}

const KNEE_RANGE: (f64, f64) = (0.0, 2.1);
const ANKLE_RANGE: (f64, f64) = (
    -30.0 * std::f64::consts::PI / 180.0,
    25.0 * std::f64::consts::PI / 180.0,
);
/// Effective inertia of the loaded chain about a stance joint, per kg of body mass, kg m²/kg.
const STANCE_INERTIA_PER_KG: f64 = 0.01;
/// Inverted-pendulum lever of the ankle in stance, as a fraction of the shank length: the part of
/// the body's progression over the foot that a change of ankle angle carries with it.
const ANKLE_PENDULUM_FRACTION: f64 = 0.25;
/// User's hip stabilisation: stiffness Nm/rad/kg and damping Nm s/rad/kg toward the reference knee.
const HIP_COMP_K: f64 = 1.5;
const HIP_COMP_B: f64 = 0.08;
/// IMU anti-alias (DLPF) corner, Hz.
const IMU_LPF_HZ: f64 = 40.0;
/// IMU mounting: thigh IMU below the hip, shank IMU below the knee (fractions of segment length);
/// foot IMU in the foot frame (anterior, normal) from the ankle, m.
const THIGH_IMU_FRAC: f64 = 0.6;
const SHANK_IMU_FRAC: f64 = 0.35;
const FOOT_IMU: V2 = [0.05, -0.03];
/// Load cell: distance above the ankle as a fraction of the shank; mass below it as a fraction of
/// shank+foot mass.
const LOADCELL_FRAC: f64 = 0.7;
const DISTAL_MASS_FRAC: f64 = 0.6;

/// Zero-mean Gaussian noise of a given standard deviation from `rng` (zero when `on` is false,
/// without drawing), for both sensor models.
fn gaussian(rng: &mut ChaCha8Rng, on: bool) -> impl FnMut(f64) -> f64 + '_ {
    move |sd| {
        if on {
            let z: f64 = rng.sample(StandardNormal);
            sd * z
        } else {
            0.0
        }
    }
}

/// An encoder's reading of `q`: `dither` added, then quantised to its least significant bit.
fn encoder(q: f64, dither: f64) -> f64 {
    ((q + dither) / ENCODER_LSB_RAD).round() * ENCODER_LSB_RAD
}

/// Constant per-run biases of the legacy sensor model, drawn as it always drew them.
fn legacy_biases(rng: &mut ChaCha8Rng, noise: bool) -> ([[f32; 6]; 3], [f32; 6]) {
    let mut bias = |amp: f32| -> f32 {
        if noise {
            rng.random_range(-amp..=amp)
        } else {
            0.0
        }
    };
    let mut imu = [[0.0f32; 6]; 3];
    for b in &mut imu {
        for (i, v) in b.iter_mut().enumerate() {
            *v = bias(if i < 3 { 0.08 } else { 0.005 });
        }
    }
    let mut lc = [0.0f32; 6];
    for (i, v) in lc.iter_mut().enumerate() {
        *v = bias(if i < 3 { 3.0 } else { 0.3 });
    }
    (imu, lc)
}

/// A simulated user on a simulated leg. See the crate docs for the model.
#[derive(Debug, Clone)]
pub struct Simulator {
    cfg: SimConfig,
    seg: Segments,
    mass: f64,
    weight: f64,
    i_rotor: f64,
    h: f64,
    t: f64,
    sched: Scheduler,
    stride: Stride,
    stride_t0: f64,
    phase: f64,
    reference: Profile,
    ref_prev: [f64; 3],
    ref_vel: [f64; 3],
    ref_acc: [f64; 3],
    knee: Joint,
    ankle: Joint,
    contact: bool,
    caught: bool,
    fell_this_stride: bool,
    grf: V2,
    ankle_load_moment: f64,
    tau: [f64; 2],
    /// Filtered specific force (segment frame x, z): shank, thigh, foot.
    imu_acc: [V2; 3],
    /// Pitch rates: shank, thigh, foot.
    imu_gyro: [f64; 3],
    sensors: SensorErrors,
    sway: Sway,
    /// Constant IMU and load-cell biases of the legacy sensor model.
    legacy_bias: ([[f32; 6]; 3], [f32; 6]),
    noise_rng: ChaCha8Rng,
    stats: SimStats,
    /// The current swing's surface and hip path, for steady strides.
    plan: Option<SwingPlan>,
    acc: StrideAcc,
    score: Scorecard,
    last_score: Option<StrideScore>,
    /// Heel x of the last judged swing sample, stride frame, m.
    last_heel_x: f64,
}

impl Simulator {
    /// Builds the simulator and places the user at the start of the circuit. Allocates nothing
    /// after this returns.
    pub fn new(cfg: SimConfig) -> Self {
        let subj = cfg.subject;
        let seg = subj.segments();
        let mass = f64::from(subj.mass_kg);
        let mut sched = Scheduler::new(cfg.seed);
        sched.start(&cfg.circuit, &subj);
        let stride = sched.next_stride(&cfg.circuit, &subj, Mode::Standing);
        let reference = stride.eval(&subj, 0.0);
        let mut noise_rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5E50_4A5E_0000_0004);
        let (sensors, legacy_bias) = if cfg.clockless_sensors {
            (
                SensorErrors::draw(&mut noise_rng, cfg.noise),
                ([[0.0; 6]; 3], [0.0; 6]),
            )
        } else {
            (
                SensorErrors::draw(&mut noise_rng, false),
                legacy_biases(&mut noise_rng, cfg.noise),
            )
        };
        let sway = Sway::new(cfg.seed);
        let substep_hz = f64::from(cfg.substep_hz).clamp(100.0, 20_000.0);
        let mut s = Simulator {
            seg,
            mass,
            weight: mass * G,
            i_rotor: f64::from(cfg.rotor_inertia_kgm2) * f64::from(cfg.gear_ratio).powi(2),
            h: 1.0 / substep_hz,
            t: 0.0,
            sched,
            stride,
            stride_t0: 0.0,
            phase: 0.0,
            reference,
            ref_prev: [reference.thigh, reference.knee, reference.ankle],
            ref_vel: [0.0; 3],
            ref_acc: [0.0; 3],
            knee: Joint {
                q: reference.knee,
                ..Default::default()
            },
            ankle: Joint {
                q: reference.ankle,
                ..Default::default()
            },
            contact: false,
            caught: false,
            fell_this_stride: false,
            grf: [0.0; 2],
            ankle_load_moment: 0.0,
            tau: [0.0; 2],
            imu_acc: [[0.0, G]; 3],
            imu_gyro: [0.0; 3],
            sensors,
            sway,
            legacy_bias,
            noise_rng,
            stats: SimStats::default(),
            plan: None,
            acc: StrideAcc::default(),
            score: Scorecard::new(cfg.bands),
            last_score: None,
            last_heel_x: 0.0,
            cfg,
        };
        s.update_loads();
        s.begin_stride();
        s
    }

    /// Simulated time, s.
    pub fn time_s(&self) -> f64 {
        self.t
    }

    /// The simulated user.
    pub fn subject(&self) -> &SubjectParams {
        &self.cfg.subject
    }

    /// The configuration the simulator was built with.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// Run statistics.
    pub fn stats(&self) -> SimStats {
        self.stats
    }

    /// The gait scorecard of every walking stride so far.
    pub fn scorecard(&self) -> &Scorecard {
        &self.score
    }

    /// The score of the last finished walking stride; [`Scorecard`] counts them
    /// (`ModeScore::strides`), so a caller polling after every step sees each one once.
    pub fn last_stride_score(&self) -> Option<&StrideScore> {
        self.last_score.as_ref()
    }

    /// Mode reported as truth: the current stride's mode from heel strike to toe-off, and during
    /// swing the mode of the stride the swing leads into (what an ideal intent classifier that
    /// decides at toe-off would report; the swing already is a transition swing).
    pub fn mode(&self) -> Mode {
        self.truth_gait().mode
    }

    fn in_prescribed_swing(&self) -> bool {
        self.phase >= self.stride.stance
    }

    fn truth_gait(&self) -> &crate::gait::Gait {
        if self.in_prescribed_swing() {
            &self.stride.next
        } else {
            &self.stride.gait
        }
    }

    /// Whether the prosthetic foot is loaded.
    pub fn in_stance(&self) -> bool {
        self.contact
    }

    /// The user's reference for this instant (for training labels and evaluation).
    pub fn reference(&self) -> Reference {
        let r = &self.reference;
        Reference {
            thigh_rad: r.thigh as f32,
            knee_rad: r.knee as f32,
            ankle_rad: r.ankle as f32,
            knee_tau_nm_per_kg: r.tau_knee as f32,
            ankle_tau_nm_per_kg: r.tau_ankle as f32,
            grf_bw: r.fz as f32,
        }
    }

    /// True joint state: knee angle, knee velocity, ankle angle, ankle velocity (rad, rad/s).
    pub fn joint_state(&self) -> [f32; 4] {
        [
            self.knee.q as f32,
            self.knee.qd as f32,
            self.ankle.q as f32,
            self.ankle.qd as f32,
        ]
    }

    /// Torques the actuators applied in the last internal step, Nm (knee, ankle), after clamping.
    pub fn applied_torque_nm(&self) -> [f32; 2] {
        [self.tau[0] as f32, self.tau[1] as f32]
    }

    /// Advances the plant by `dt_s`, executing the commands at the internal rate like the
    /// actuator's own impedance loop would. Unknown command modes or non-finite torques act as
    /// zero torque.
    pub fn step(&mut self, knee: &JointCommand, ankle: &JointCommand, dt_s: f32) {
        let dt = f64::from(dt_s);
        if !(dt.is_finite() && dt > 0.0) {
            return;
        }
        let n = (dt / self.h).round().max(1.0);
        let h = dt / n;
        for _ in 0..n as u32 {
            self.substep(knee, ankle, h);
        }
    }

    fn motor(&self, cmd: &JointCommand, j: &Joint, limit: f32) -> f64 {
        let t = cmd.torque_at(j.q as f32, j.qd as f32).unwrap_or(0.0);
        let limit = limit.abs();
        if t.is_finite() {
            f64::from(t.clamp(-limit, limit))
        } else {
            0.0
        }
    }

    /// Lever of the axial load about the knee of a two-link chain: `l_t l_s sin θ / L(θ)`.
    fn knee_lever(&self, q: f64) -> f64 {
        let (lt, ls) = (self.seg.thigh_len_m, self.seg.shank_len_m);
        let l = (lt * lt + ls * ls + 2.0 * lt * ls * q.cos()).sqrt();
        lt * ls * q.sin() / l
    }

    fn substep(&mut self, kc: &JointCommand, ac: &JointCommand, h: f64) {
        self.t += h;
        let mut p = (self.t - self.stride_t0) / self.stride.period;
        if p >= 1.0 {
            self.finish_stride();
            p = ((self.t - self.stride_t0) / self.stride.period).clamp(0.0, 0.999_999);
        }
        self.phase = p;
        let subj = self.cfg.subject;
        let r = self.stride.eval(&subj, p);
        self.reference = r;
        let now = [r.thigh, r.knee, r.ankle];
        // The time warp of the canonical phase leaves small velocity steps at heel strike and
        // toe-off; a 30 Hz low-pass keeps them from becoming one-sample acceleration spikes.
        let lp = 1.0 - (-std::f64::consts::TAU * 30.0 * h).exp();
        for (i, &x) in now.iter().enumerate() {
            let v = (x - self.ref_prev[i]) / h;
            let acc = (v - self.ref_vel[i]) / h;
            self.ref_acc[i] += lp * (acc - self.ref_acc[i]);
            self.ref_vel[i] = v;
        }
        self.ref_prev = now;
        if self.caught {
            self.grf = [0.0; 2];
        } else {
            self.grf = [r.fx * self.weight, r.fz * self.weight];
        }
        let fz = self.grf[1];
        self.contact = fz > 1.0;

        let lim = self.cfg.torque_limit_nm;
        let tk = self.motor(kc, &self.knee, lim[0]);
        let ta = self.motor(ac, &self.ankle, lim[1]);
        self.tau = [tk, ta];
        let (b, c) = (
            f64::from(self.cfg.joint_damping),
            f64::from(self.cfg.joint_coulomb_nm),
        );
        let fric = |qd: f64| -b * qd - c * (qd / 0.05).tanh();
        let (phi, phid, phidd) = (r.thigh, self.ref_vel[0], self.ref_acc[0]);
        let k = self.knee;
        let a = self.ankle;
        let stop_k = stop(k.q, k.qd, KNEE_RANGE.0, KNEE_RANGE.1);
        let stop_a = stop(a.q, a.qd, ANKLE_RANGE.0, ANKLE_RANGE.1);
        let hip_acc = self.hip_acc(p);
        let sg = self.seg;
        let (kdd, add_) = if self.contact {
            let i_st = STANCE_INERTIA_PER_KG * self.mass;
            // The prescribed line of the ground reaction balances the reference moment on the
            // reference posture; away from it the lever arms change with the chain geometry.
            let m_k = -r.tau_knee * self.mass
                + fz * (self.knee_lever(k.q) - self.knee_lever(r.knee))
                + i_st * self.ref_acc[1];
            let tmax = f64::from(subj.hip_compensation_nm_per_kg) * self.mass;
            let user = (-HIP_COMP_K * self.mass * (k.q - r.knee)
                - HIP_COMP_B * self.mass * (k.qd - self.ref_vel[1]))
                .clamp(-tmax, tmax);
            let lever = ANKLE_PENDULUM_FRACTION * sg.shank_len_m;
            let m_a = -r.tau_ankle * self.mass
                + fz * lever * (a.q.sin() - r.ankle.sin())
                + i_st * self.ref_acc[2];
            self.ankle_load_moment = m_a;
            let kdd = (tk + m_k + user + stop_k + fric(k.qd)) / (i_st + self.i_rotor);
            let add_ = (ta + m_a + stop_a + fric(a.qd)) / (i_st + self.i_rotor);
            (kdd, add_)
        } else {
            self.ankle_load_moment = 0.0;
            // Shank+foot pendulum hanging from the moving knee.
            let knee_acc = add(
                hip_acc,
                rot_acc(
                    -phidd,
                    -phid,
                    [sg.thigh_len_m * phi.sin(), -sg.thigh_len_m * phi.cos()],
                ),
            );
            let psi = k.q - phi;
            let m_sf = sg.shank_mass_kg + sg.foot_mass_kg;
            let grav = -m_sf
                * sg.shank_foot_com_m
                * (psi.sin() * (G + knee_acc[1]) - psi.cos() * knee_acc[0]);
            let i_sf = sg.shank_foot_inertia;
            let kdd = (tk + grav + i_sf * phidd + stop_k + fric(k.qd)) / (i_sf + self.i_rotor);
            let psidd = kdd - phidd;
            let psi_f = psi - a.q;
            let g_f = sg.foot_mass_kg * G * sg.foot_com_m * psi_f.cos();
            let i_f = sg.foot_inertia;
            let add_ = (ta - g_f + i_f * psidd + stop_a + fric(a.qd)) / (i_f + self.i_rotor);
            (kdd, add_)
        };
        // Semi-implicit Euler: stable for the stiff end stops at the internal rate.
        self.knee.qdd = kdd;
        self.knee.qd += kdd * h;
        self.knee.q += self.knee.qd * h;
        self.ankle.qdd = add_;
        self.ankle.qd += add_ * h;
        self.ankle.q += self.ankle.qd * h;

        if self.contact {
            self.stats.stance_time_s += h;
            self.check_fall(&r, fz);
        } else {
            self.stats.swing_time_s += h;
            self.judge_swing(&r, p);
        }
        if !self.caught {
            let m = self.mass;
            self.acc.sample(
                self.contact,
                h,
                [self.knee.q, r.knee],
                [self.ankle.q, r.ankle],
                [-ta / m, -r.tau_ankle],
                [ta * self.ankle.qd / m, r.tau_ankle * self.ref_vel[2]],
            );
        }
        self.stats.sim_time_s = self.t;
        self.update_imus(hip_acc, h);
    }

    /// Plans the judge's view of the stride that just began.
    fn begin_stride(&mut self) {
        let st = self.stride;
        let walking = st.is_walking();
        let steady =
            walking && st.gait == st.next && st.mix_from.is_none() && st.next_mix_from.is_none();
        let subj = self.cfg.subject;
        self.plan = if steady {
            let posture = |p: f64| {
                let r = st.eval(&subj, p);
                [r.thigh, r.knee, r.ankle]
            };
            let g = st.gait;
            let stride_m = g.truth_speed(st.period) * st.period * g.grade_deg.to_radians().cos();
            SwingPlan::new(
                &self.seg,
                g.mode,
                posture(st.stance),
                posture(1.0 - 1e-9),
                stride_m,
                g.grade_deg,
                g.step_m,
                f64::from(self.cfg.stair_going_m),
            )
            .map(|mut plan| {
                plan.expect(&self.seg, |w| {
                    posture((st.stance + w * (1.0 - st.stance)).min(1.0 - 1e-9))
                });
                plan
            })
        } else {
            None
        };
        self.sway.heel_strike(self.t);
        self.acc = StrideAcc::start(
            self.t,
            walking.then_some(st.gait.mode),
            steady,
            self.plan.is_some(),
        );
    }

    /// The foot over the surface in swing: clearance, the user's hip hiking, trips.
    fn judge_swing(&mut self, r: &Profile, p: f64) {
        let Some(plan) = self.plan else { return };
        if self.caught || self.fell_this_stride || self.acc.tripped {
            return;
        }
        let w = (p - self.stride.stance) / (1.0 - self.stride.stance);
        if w < 0.1 {
            return;
        }
        let hip = plan.hip(w.min(1.0));
        let b = self.cfg.bands;
        let sole = crate::judge::sole(&self.seg, hip, r.thigh, self.knee.q, self.ankle.q);
        let expected = crate::judge::sole(&self.seg, hip, r.thigh, r.knee, r.ankle);
        let (c_ref, _) = plan.clearance(&expected);
        let (c_raw, _) = plan.clearance(&sole);
        // The user's normal pelvis motion keeps the expected swing clear of the surface,
        // anticipating its lowest passages.
        let lift = if w < 0.85 {
            plan.expected_lift(w, f64::from(b.expected_clearance_m))
        } else {
            0.0
        };
        let c = c_raw + lift;
        self.last_heel_x = sole.heel[0];
        if w < 0.85 {
            self.acc.ref_min_clear = self.acc.ref_min_clear.min(c_ref);
        }
        if w >= 0.85 {
            // Terminal swing onto the landing surface: an early foot-flat, not a trip (level
            // ground and ramps are one plane, so up a ramp too). On stairs the foot is being
            // placed (down across the landing nosing, up against the riser beyond the landing
            // tread); where it lands is the missed-step check's.
            return;
        }
        let max_hike = f64::from(b.max_hike_m);
        if w < 0.85 {
            self.acc.min_clear = self.acc.min_clear.min(c);
        }
        let need = (f64::from(b.wanted_clearance_m) - c).clamp(0.0, max_hike);
        self.acc.hike = self.acc.hike.max(need);
        if c + max_hike < 0.0 {
            self.acc.tripped = true;
            self.stats.trips += 1;
            if self.cfg.trips_fall {
                self.fall();
            }
        }
    }

    /// Counts a fall of the current stride; the user catches themselves on the intact leg (or a
    /// rail) and unloads the prosthesis until the next heel strike.
    fn fall(&mut self) {
        self.stats.falls += 1;
        self.stats.falls_per_mode[self.stride.gait.mode as usize] += 1;
        self.fell_this_stride = true;
        self.caught = true;
    }

    fn check_fall(&mut self, r: &Profile, fz: f64) {
        if self.fell_this_stride || fz < f64::from(self.cfg.fall_min_load_bw) * self.weight {
            return;
        }
        let excess = self.knee.q - r.knee;
        let limit = f64::from(self.cfg.fall_excess_flexion_deg).to_radians();
        let collapsing = self.knee.qd - self.ref_vel[1] > 5.0 && excess > 0.4 * limit;
        if excess > limit || collapsing {
            self.acc.buckled = true;
            self.stats.buckles += 1;
            self.fall();
        }
    }

    fn finish_stride(&mut self) {
        if let Some((lo, hi)) = self.plan.and_then(|p| p.landing_x)
            && !self.fell_this_stride
            && !self.acc.tripped
            && !(lo..=hi).contains(&self.last_heel_x)
        {
            self.acc.missed_step = true;
            self.stats.missed_steps += 1;
            if self.cfg.trips_fall {
                self.fall();
            }
        }
        if let Some(score) = self.acc.finish() {
            self.score.add(&score);
            self.last_score = Some(score);
        }
        if self.stride.is_walking() && !self.fell_this_stride {
            self.stats.strides[self.stride.gait.mode as usize] += 1;
        }
        let prev = self.stride.gait.mode;
        self.stride_t0 += self.stride.period;
        let subj = self.cfg.subject;
        self.stride = self.sched.next_stride(&self.cfg.circuit, &subj, prev);
        if self.caught {
            // Next safe point: heel strike of the next stride, leg placed on the reference.
            let r = self.stride.eval(&subj, 0.0);
            self.knee = Joint {
                q: r.knee,
                qd: self.ref_vel[1],
                qdd: 0.0,
            };
            self.ankle = Joint {
                q: r.ankle,
                qd: self.ref_vel[2],
                qdd: 0.0,
            };
            self.caught = false;
        }
        self.fell_this_stride = false;
        self.begin_stride();
    }

    /// Hip acceleration: forward speed oscillation and vertical bob at twice the stride frequency.
    fn hip_acc(&self, p: f64) -> V2 {
        let g = &self.stride.gait;
        if !self.stride.is_walking() {
            return [0.0, 0.0];
        }
        let w = 4.0 * std::f64::consts::PI / self.stride.period;
        let v = g.truth_speed(self.stride.period);
        let bob = 0.02;
        let ph = 4.0 * std::f64::consts::PI * p;
        [-0.05 * v * w * ph.sin(), bob * w * w * ph.cos()]
    }

    fn update_imus(&mut self, hip_acc: V2, h: f64) {
        let sg = self.seg;
        let (phi, phid, phidd) = (self.reference.thigh, self.ref_vel[0], self.ref_acc[0]);
        let k = self.knee;
        let a = self.ankle;
        let (psi, psid, psidd) = (k.q - phi, k.qd - phid, k.qdd - phidd);
        let (pf, pfd, pfdd) = (psi - a.q, psid - a.qd, psidd - a.qdd);
        let up_shank = [psi.sin(), psi.cos()];
        let up_thigh = [-phi.sin(), phi.cos()];
        let foot_r = add(
            scale([pf.cos(), -pf.sin()], FOOT_IMU[0]),
            scale([pf.sin(), pf.cos()], FOOT_IMU[1]),
        );
        let (shank, thigh, foot) = if self.contact {
            // Foot planted: kinematics from the ankle up.
            let shank = rot_acc(
                psidd,
                psid,
                scale(up_shank, (1.0 - SHANK_IMU_FRAC) * sg.shank_len_m),
            );
            let knee = rot_acc(psidd, psid, scale(up_shank, sg.shank_len_m));
            let thigh = add(
                knee,
                rot_acc(
                    -phidd,
                    -phid,
                    scale(up_thigh, (1.0 - THIGH_IMU_FRAC) * sg.thigh_len_m),
                ),
            );
            (shank, thigh, rot_acc(pfdd, pfd, foot_r))
        } else {
            // Foot in the air: kinematics from the hip down.
            let knee = add(
                hip_acc,
                rot_acc(-phidd, -phid, scale(up_thigh, -sg.thigh_len_m)),
            );
            let thigh = add(
                hip_acc,
                rot_acc(
                    -phidd,
                    -phid,
                    scale(up_thigh, -THIGH_IMU_FRAC * sg.thigh_len_m),
                ),
            );
            let shank = add(
                knee,
                rot_acc(
                    psidd,
                    psid,
                    scale(up_shank, -SHANK_IMU_FRAC * sg.shank_len_m),
                ),
            );
            let ankle = add(knee, rot_acc(psidd, psid, scale(up_shank, -sg.shank_len_m)));
            (shank, thigh, add(ankle, rot_acc(pfdd, pfd, foot_r)))
        };
        let alpha = 1.0 - (-std::f64::consts::TAU * IMU_LPF_HZ * h).exp();
        for (i, (acc, pitch)) in [(shank, psi), (thigh, -phi), (foot, pf)]
            .into_iter()
            .enumerate()
        {
            let f = to_segment([acc[0], acc[1] + G], pitch);
            let y = &mut self.imu_acc[i];
            y[0] += alpha * (f[0] - y[0]);
            y[1] += alpha * (f[1] - y[1]);
        }
        self.imu_gyro = [psid, -phid, pfd];
    }

    /// Ground reaction and its moment arm at the current state (also used at construction).
    fn update_loads(&mut self) {
        let r = self.reference;
        self.grf = [r.fx * self.weight, r.fz * self.weight];
        self.contact = self.grf[1] > 1.0;
        self.ankle_load_moment = -r.tau_ankle * self.mass;
    }

    /// Fills every field of `frame` except `seq` and `t_mono_ns`.
    pub fn sense(&mut self, frame: &mut SensorFrame) {
        if !self.cfg.clockless_sensors {
            self.sense_legacy(frame);
            self.finish_frame(frame);
            return;
        }
        let noise = self.cfg.noise;
        let [fx, fz, my] = self.sagittal_load();
        self.sensors.advance(&mut self.noise_rng, self.t);
        let rng = &mut self.noise_rng;
        let mut n = gaussian(rng, noise);
        let c = &mut frame.channels;
        let enc = encoder;
        let now = [
            enc(self.knee.q, n(0.5 * ENCODER_LSB_RAD)),
            self.knee.qd + n(0.02),
            enc(self.ankle.q, n(0.5 * ENCODER_LSB_RAD)),
            self.ankle.qd + n(0.02),
        ];
        let js = self.sensors.latched_encoders(now);
        c[ch::KNEE_POS] = js[0] as f32;
        c[ch::KNEE_VEL] = js[1] as f32;
        c[ch::ANKLE_POS] = js[2] as f32;
        c[ch::ANKLE_VEL] = js[3] as f32;

        let walking = self.stride.is_walking();
        let sw = self.sway.read(self.t, 1.0 / self.stride.period, walking);
        let clip = f64::from(self.cfg.accel_range_g.abs()) * G;
        let se = &self.sensors;
        // Shank, thigh, foot: how much of the body's sway and the socket's ring each one sees.
        let reach = [1.0, 0.6, 1.2];
        for (i, base) in [ch::IMU_SHANK, ch::IMU_THIGH, ch::IMU_FOOT]
            .into_iter()
            .enumerate()
        {
            let k = reach[i];
            let ring = sw.transient * k;
            let vals = [
                self.imu_acc[i][0] + n(0.04),
                k * sw.acc_ml + 1.5 * ring + 0.25 * se.coloured(3 * i) + n(0.04),
                self.imu_acc[i][1] + n(0.04),
                k * sw.roll_rate + 0.3 * ring + 0.04 * se.coloured(3 * i + 1) + n(0.004),
                self.imu_gyro[i] + n(0.004),
                k * sw.yaw_rate + 0.2 * ring + 0.04 * se.coloured(3 * i + 2) + n(0.004),
            ];
            for (j, v) in vals.into_iter().enumerate() {
                let mut r = v * se.imu_scale[i][j] + se.imu_bias[i][j];
                if j < 3 && noise {
                    r = r.clamp(-clip, clip);
                }
                c[base + j] = r as f32;
            }
        }

        // Out of plane: the shear that carries the body's sway, its moment about the cell (lever
        // from the sole to the cell plus the stride's mediolateral centre of pressure), and the
        // foot's free moment.
        let load = self.grf[1].max(0.0);
        let fy = -load * sw.acc_ml / G;
        let lever = LOADCELL_FRAC * self.seg.shank_len_m + self.seg.ankle_height_m;
        // The mediolateral centre of pressure wanders about the stride's mean (8 mm, τ 40 ms).
        let mx = fy * lever + load * (sw.cop_ml + 0.008 * se.coloured(10));
        let mz = 0.002 * load * sw.free;
        let lc_true = [
            fx,
            fy + (2.0 + 0.03 * load) * se.coloured(9),
            fz,
            mx,
            my,
            mz + (0.2 + 0.003 * load) * se.coloured(11),
        ];
        for (j, row) in se.lc_matrix.iter().enumerate() {
            let v: f64 = row.iter().zip(lc_true).map(|(a, b)| a * b).sum();
            let white = if j < 3 { n(3.0) } else { n(0.3) };
            c[ch::LOADCELL + j] = (v + white + se.lc_bias[j]) as f32;
        }
        let tilt_noise = n(0.003);
        // The noise source borrows the generator; finishing the frame needs the simulator back.
        drop(n);
        frame.thigh_tilt_rad = (self.reference.thigh + tilt_noise) as f32;
        self.finish_frame(frame);
    }

    /// The sensor model before the clockless one: out-of-plane axes as functions of the gait
    /// phase, constant biases, no latency (kept for models trained on it).
    fn sense_legacy(&mut self, frame: &mut SensorFrame) {
        let [fx, fz, my] = self.sagittal_load();
        let noise = self.cfg.noise;
        let rng = &mut self.noise_rng;
        let mut n = gaussian(rng, noise);
        let c = &mut frame.channels;
        let enc = encoder;
        c[ch::KNEE_POS] = enc(self.knee.q, n(0.5 * ENCODER_LSB_RAD)) as f32;
        c[ch::KNEE_VEL] = (self.knee.qd + n(0.02)) as f32;
        c[ch::ANKLE_POS] = enc(self.ankle.q, n(0.5 * ENCODER_LSB_RAD)) as f32;
        c[ch::ANKLE_VEL] = (self.ankle.qd + n(0.02)) as f32;

        // Out-of-plane motion is not modelled by the sagittal plant: a small stride-locked sway.
        let sway = if self.stride.is_walking() { 1.0 } else { 0.1 };
        let ph = std::f64::consts::TAU * self.phase;
        for (i, base) in [ch::IMU_SHANK, ch::IMU_THIGH, ch::IMU_FOOT]
            .into_iter()
            .enumerate()
        {
            let bias = self.legacy_bias.0[i];
            let off = i as f64;
            let vals = [
                self.imu_acc[i][0] + n(0.04),
                sway * 0.3 * (ph + off).sin() + n(0.04),
                self.imu_acc[i][1] + n(0.04),
                sway * 0.08 * (ph + 0.5 * off).sin() + n(0.004),
                self.imu_gyro[i] + n(0.004),
                sway * 0.05 * (ph + 1.0 + off).cos() + n(0.004),
            ];
            for (j, v) in vals.into_iter().enumerate() {
                c[base + j] = v as f32 + bias[j];
            }
        }

        let load_sway = 0.02 * self.grf[1] * (ph + 0.3).sin();
        let lc = [
            fx + n(3.0),
            load_sway + n(3.0),
            fz + n(3.0),
            0.05 * load_sway + n(0.3),
            my + n(0.3),
            0.02 * load_sway + n(0.3),
        ];
        for (j, v) in lc.into_iter().enumerate() {
            c[ch::LOADCELL + j] = v as f32 + self.legacy_bias.1[j];
        }
        frame.thigh_tilt_rad = (self.reference.thigh + n(0.003)) as f32;
    }

    /// Load cell, sagittal plane: ground reaction minus the weight and inertia of what hangs below
    /// it, in the shank frame (Fx, Fz), and the moment of the ground reaction about the cell (My).
    fn sagittal_load(&self) -> [f64; 3] {
        let psi = self.knee.q - self.reference.thigh;
        let sg = self.seg;
        let m_dist = DISTAL_MASS_FRAC * (sg.shank_mass_kg + sg.foot_mass_kg);
        let f_grf = to_segment(self.grf, psi);
        let f_dist = self.imu_acc[0];
        let my = if self.contact {
            let h_a = sg.ankle_height_m;
            let x_cop = ((self.ankle_load_moment - h_a * self.grf[0]) / self.grf[1])
                .clamp(-0.3 * sg.foot_len_m, 0.8 * sg.foot_len_m);
            let lc = scale([psi.sin(), psi.cos()], LOADCELL_FRAC * sg.shank_len_m);
            let r = [x_cop - lc[0], -h_a - lc[1]];
            r[1] * self.grf[0] - r[0] * self.grf[1]
        } else {
            0.0
        };
        [
            f_grf[0] - m_dist * f_dist[0],
            f_grf[1] - m_dist * f_dist[1],
            my,
        ]
    }

    /// The fields every sensor model fills alike: load, validity, truth.
    fn finish_frame(&mut self, frame: &mut SensorFrame) {
        let c = &frame.channels;
        frame.axial_load_n = c[ch::LC_FZ];
        frame.valid = valid::ALL_DEVICES | valid::SIM_TRUTH;
        frame._reserved = 0;
        let g = *self.truth_gait();
        let period = if self.in_prescribed_swing() {
            g.period(&self.cfg.subject)
        } else {
            self.stride.period
        };
        frame.truth = SimTruth {
            mode: g.mode as u8,
            stance: u8::from(self.contact),
            subject: self.cfg.subject.id,
            _reserved: 0,
            gait_phase: self.phase as f32,
            speed_mps: g.truth_speed(period) as f32,
            terrain: g.terrain() as f32,
            falls: self.stats.falls,
            strides: self.stats.strides.iter().sum(),
        };
    }
}
