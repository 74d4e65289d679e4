//! The simulated user's reference gait: per-mode keyframe templates and the stride scheduler.
//!
//! Every channel is a periodic cubic Hermite spline through ten knots on a canonical gait phase
//! `x` in which stance always spans `[0, 0.6)` and swing `[0.6, 1)`; a stride with stance fraction
//! `s` maps its real phase onto `x` piecewise linearly. Values are degrees and Nm/kg in the
//! templates (converted to rad on output) and body weights for the ground reaction.

use osl_msgs::Mode;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::circuit::{Circuit, Lead, Segment, SegmentLength};
use crate::subject::SubjectParams;

/// Canonical phase of the knots: heel strike, loading, loading peak, mid stance, terminal stance,
/// pre-swing, toe-off, peak swing flexion, mid swing, terminal swing.
const X: [f64; 10] = [0.0, 0.06, 0.15, 0.30, 0.45, 0.54, 0.60, 0.70, 0.83, 0.93];
/// Canonical phase of toe-off.
pub(crate) const X_TOE_OFF: f64 = 0.6;

/// Value of the periodic spline through `(X[i], y[i])` at canonical phase `x`.
fn spline(y: &[f64; 10], x: f64) -> f64 {
    let x = x.rem_euclid(1.0);
    let i = X.iter().rposition(|&k| k <= x).unwrap_or(0);
    let knot = |j: isize| -> (f64, f64) {
        // Knot j with periodic wrap: shifts x by whole periods.
        let n = 10isize;
        let w = j.rem_euclid(n) as usize;
        let period = j.div_euclid(n) as f64;
        (X[w] + period, y[w])
    };
    let i = i as isize;
    let (x0, y0) = knot(i);
    let (x1, y1) = knot(i + 1);
    let tangent = |j: isize| {
        let (xa, ya) = knot(j - 1);
        let (xb, yb) = knot(j + 1);
        (yb - ya) / (xb - xa)
    };
    let (m0, m1) = (tangent(i), tangent(i + 1));
    let h = x1 - x0;
    let t = (x - x0) / h;
    let (t2, t3) = (t * t, t * t * t);
    (2.0 * t3 - 3.0 * t2 + 1.0) * y0
        + (t3 - 2.0 * t2 + t) * h * m0
        + (-2.0 * t3 + 3.0 * t2) * y1
        + (t3 - t2) * h * m1
}

/// `3t² - 2t³` on `[0, 1]`, clamped outside.
pub(crate) fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Mode and terrain/speed parameters of one stride.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Gait {
    pub mode: Mode,
    pub speed: f64,
    pub grade_deg: f64,
    pub step_m: f64,
}

impl Gait {
    pub(crate) const STANDING: Gait = Gait {
        mode: Mode::Standing,
        speed: 0.0,
        grade_deg: 0.0,
        step_m: 0.0,
    };

    fn of(seg: &Segment) -> Gait {
        Gait {
            mode: seg.mode,
            speed: f64::from(seg.speed_mps),
            grade_deg: f64::from(seg.grade_deg),
            step_m: f64::from(seg.step_height_m),
        }
    }

    /// `SimTruth::terrain`: grade in degrees on ramps, step height in m on stairs.
    pub(crate) fn terrain(&self) -> f64 {
        match self.mode {
            Mode::RampAscent | Mode::RampDescent => self.grade_deg,
            Mode::StairAscent | Mode::StairDescent => self.step_m,
            _ => 0.0,
        }
    }

    /// Template stride time, s, before the subject's cadence and stride-to-stride variability.
    fn template_period(&self) -> f64 {
        let lw = |v: f64| 1.92 - 0.8 * v.clamp(0.2, 1.6);
        match self.mode {
            Mode::Unknown | Mode::Standing => 1.0,
            Mode::LevelWalk => lw(self.speed),
            Mode::RampAscent | Mode::RampDescent => 1.05 * lw(self.speed),
            Mode::StairAscent => 1.55 + 1.5 * (self.step_m - 0.1),
            Mode::StairDescent => 1.45 + 1.0 * (self.step_m - 0.1),
        }
    }

    /// Stride time of this subject, s.
    pub(crate) fn period(&self, subj: &SubjectParams) -> f64 {
        match self.mode {
            Mode::Unknown | Mode::Standing => 1.0,
            _ => self.template_period() / f64::from(subj.cadence_scale),
        }
    }

    /// Prosthetic-side stance fraction (TF users: 58-63 % at 0.4-0.9 m/s).
    fn stance_fraction(&self, subj: &SubjectParams) -> f64 {
        let base = match self.mode {
            Mode::Unknown | Mode::Standing => return 1.0,
            Mode::LevelWalk => 0.62 - 0.04 * vn(self.speed).clamp(0.0, 1.5),
            Mode::RampAscent => 0.63,
            Mode::RampDescent | Mode::StairAscent => 0.62,
            Mode::StairDescent => 0.60,
        };
        base + f64::from(subj.stance_fraction_offset)
    }

    /// Forward speed reported as truth, m/s (stairs: horizontal progression of ~0.28 m treads).
    pub(crate) fn truth_speed(&self, period: f64) -> f64 {
        match self.mode {
            Mode::Unknown | Mode::Standing => 0.0,
            Mode::StairAscent | Mode::StairDescent => 2.0 * 0.28 / period,
            _ => self.speed,
        }
    }
}

/// Normalised speed: 0 at 0.4 m/s, 1 at 0.9 m/s.
fn vn(v: f64) -> f64 {
    (v - 0.4) / 0.5
}

/// One instant of the reference gait.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct Profile {
    /// Thigh angle from vertical, rad, flexion +.
    pub thigh: f64,
    /// Knee angle, rad.
    pub knee: f64,
    /// Ankle angle, rad.
    pub ankle: f64,
    /// Knee moment of the reference leg, Nm/kg (flexion +).
    pub tau_knee: f64,
    /// Ankle moment of the reference leg, Nm/kg (dorsiflexion +).
    pub tau_ankle: f64,
    /// Vertical ground reaction, body weights.
    pub fz: f64,
    /// Anterior ground reaction, body weights.
    pub fx: f64,
}

impl Profile {
    fn lerp(a: &Profile, b: &Profile, w: f64) -> Profile {
        let l = |p: f64, q: f64| p + (q - p) * w;
        Profile {
            thigh: l(a.thigh, b.thigh),
            knee: l(a.knee, b.knee),
            ankle: l(a.ankle, b.ankle),
            tau_knee: l(a.tau_knee, b.tau_knee),
            tau_ankle: l(a.tau_ankle, b.tau_ankle),
            fz: l(a.fz, b.fz),
            fx: l(a.fx, b.fx),
        }
    }
}

/// Knot values of every channel for one gait (degrees, Nm/kg, body weights).
struct Keys {
    thigh: [f64; 10],
    knee: [f64; 10],
    ankle: [f64; 10],
    tau_k: [f64; 10],
    tau_a: [f64; 10],
    fz: [f64; 10],
    fx: [f64; 10],
}

/// Stance-only channel: seven stance knots, zero through swing.
fn st(v: [f64; 6]) -> [f64; 10] {
    [0.0, v[0], v[1], v[2], v[3], v[4], v[5], 0.0, 0.0, 0.0]
}

fn keys(g: &Gait, s: &SubjectParams) -> Keys {
    let sl = f64::from(s.step_length_scale);
    let ks = f64::from(s.swing_flexion_scale);
    let kt = f64::from(s.knee_moment_scale);
    let ps = f64::from(s.push_off_scale);
    let v = g.speed;
    let vn = vn(v);
    let fz = |pk1: f64, valley: f64, pk2: f64| st([0.75 * pk1, pk1, valley, pk2, 0.55 * pk2, 0.0]);
    // Template peak ankle plantarflexion moment of TF prosthesis data: ~0.95 Nm/kg per m/s.
    let push = |v: f64| (0.25 + 0.95 * v) * ps;
    match g.mode {
        Mode::Unknown | Mode::Standing => Keys {
            thigh: [0.0; 10],
            knee: [3.0; 10],
            ankle: [1.0; 10],
            tau_k: [
                -0.02, -0.02, -0.02, -0.02, -0.02, -0.02, -0.02, 0.0, 0.0, 0.0,
            ],
            tau_a: [
                -0.06, -0.06, -0.06, -0.06, -0.06, -0.06, -0.06, 0.0, 0.0, 0.0,
            ],
            fz: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
            fx: [0.0; 10],
        },
        Mode::LevelWalk => {
            let th0 = (22.0 + 6.0 * vn) * sl;
            let kf = 0.8 + 0.4 * vn;
            let pk = (0.35 + 0.25 * vn) * kt;
            let p = push(v);
            let a = 0.06 + 0.08 * vn;
            Keys {
                thigh: [
                    th0,
                    th0 - 1.0,
                    th0 - 7.0,
                    0.0,
                    -(8.0 + 2.0 * vn) * sl,
                    -(10.0 + 2.0 * vn) * sl,
                    -(6.0 + 2.0 * vn) * sl,
                    8.0,
                    th0 + 3.0,
                    th0 + 2.0,
                ],
                knee: [
                    4.0,
                    4.0 + 6.0 * kf,
                    4.0 + 10.0 * kf,
                    5.0,
                    4.0,
                    14.0,
                    32.0 + 6.0 * vn,
                    (55.0 + 8.0 * vn) * ks,
                    35.0,
                    8.0,
                ],
                ankle: [0.0, -4.0, -1.0, 5.0, 9.0, 3.0, -10.0 * ps, -6.0, 0.0, 1.0],
                tau_k: st([-0.6 * pk, -pk, -0.08, 0.12, 0.03, 0.0]),
                tau_a: st([0.06, -0.12, -0.5 * p, -p, -0.45 * p, 0.0]),
                fz: fz(1.02 + 0.16 * vn, 0.85 - 0.12 * vn, 1.0 + 0.12 * vn),
                fx: st([-0.6 * a, -a, 0.0, a, 0.5 * a, 0.0]),
            }
        }
        Mode::RampAscent => {
            let gr = g.grade_deg;
            let th0 = (25.0 + 1.6 * gr) * sl;
            let pf = 5.0 + f64::from(s.preflexion_deg_per_deg) * gr;
            let pk = (0.5 + 0.03 * gr) * kt;
            let p = push(v) * (1.0 + 0.02 * gr);
            let a = 0.08;
            Keys {
                thigh: [
                    th0,
                    th0 - 2.0,
                    th0 - 9.0,
                    0.35 * th0,
                    -4.0,
                    -6.0,
                    -2.0,
                    15.0,
                    th0 + 4.0,
                    th0 + 2.0,
                ],
                knee: [
                    pf,
                    pf + 2.0,
                    pf - 5.0,
                    0.4 * pf,
                    6.0,
                    15.0,
                    35.0,
                    62.0 * ks,
                    50.0,
                    pf + 3.0,
                ],
                ankle: [
                    3.0 + 0.6 * gr,
                    1.0 + 0.6 * gr,
                    4.0 + 0.5 * gr,
                    8.0 + 0.5 * gr,
                    11.0 + 0.3 * gr,
                    3.0,
                    -8.0 * ps,
                    -3.0,
                    3.0,
                    3.0 + 0.6 * gr,
                ],
                tau_k: st([-0.6 * pk, -pk, -0.6 * pk, -0.15, 0.0, 0.0]),
                tau_a: st([0.03, -0.2, -0.55 * p, -p, -0.5 * p, 0.0]),
                fz: fz(1.05, 0.85, 1.1),
                fx: st([-0.3 * a, -0.5 * a, 0.3 * a, 1.2 * a, 0.6 * a, 0.0]),
            }
        }
        Mode::RampDescent => {
            let gr = g.grade_deg;
            let th0 = 18.0 * sl;
            // Resistive knee moment: level-walking peak at this speed + 0.16 Nm/kg (Shim 2026).
            let pk = (0.35 + 0.25 * vn) * kt + 0.16 + 0.01 * (gr - 10.0);
            let p = 0.8 * push(v);
            let a = 0.08;
            Keys {
                thigh: [
                    th0,
                    th0,
                    th0 - 4.0,
                    0.4 * th0,
                    -3.0 - 0.3 * gr,
                    -6.0,
                    -3.0,
                    10.0,
                    th0 + 2.0,
                    th0 + 1.0,
                ],
                knee: [
                    4.0,
                    10.0 + 0.8 * gr,
                    16.0 + 1.2 * gr,
                    26.0 + 1.5 * gr,
                    34.0 + 1.5 * gr,
                    40.0 + gr,
                    45.0 + 0.8 * gr,
                    68.0 * ks,
                    40.0,
                    8.0,
                ],
                ankle: [-2.0, -7.0, -2.0, 3.0, 6.0, 2.0, -8.0 * ps, -5.0, 0.0, -1.0],
                tau_k: st([-0.4 * pk, -0.8 * pk, -pk, -0.6 * pk, -0.25 * pk, 0.0]),
                tau_a: st([0.1, -0.15, -0.6 * p, -p, -0.4 * p, 0.0]),
                fz: fz(1.15, 0.85, 0.98),
                fx: st([-0.8 * a, -1.2 * a, -0.4 * a, 0.5 * a, 0.3 * a, 0.0]),
            }
        }
        Mode::StairAscent => {
            let h = g.step_m;
            let th0 = (45.0 + 80.0 * h) * sl;
            let kc = 45.0 + 120.0 * h;
            let pk = (0.8 + 2.5 * (h - 0.1)) * kt;
            let p = (0.7 + 1.5 * (h - 0.1)) * ps;
            let a = 0.05;
            Keys {
                thigh: [
                    th0,
                    th0 - 3.0,
                    th0 - 14.0,
                    0.4 * th0,
                    10.0,
                    6.0,
                    8.0,
                    35.0,
                    th0 + 10.0,
                    th0 + 4.0,
                ],
                knee: [
                    kc,
                    kc - 1.0,
                    kc - 15.0,
                    28.0,
                    12.0,
                    14.0,
                    28.0,
                    80.0 * ks,
                    95.0 * ks,
                    kc + 6.0,
                ],
                ankle: [8.0, 10.0, 10.0, 9.0, 5.0, -3.0, -8.0, 0.0, 8.0, 9.0],
                tau_k: st([-0.6 * pk, -pk, -0.7 * pk, -0.25 * pk, -0.05, 0.0]),
                tau_a: st([-0.1, -0.35 * p, -0.7 * p, -p, -0.45 * p, 0.0]),
                fz: fz(1.1, 0.85, 1.12 + (h - 0.15)),
                fx: st([-0.3 * a, -0.5 * a, 0.2 * a, a, 0.5 * a, 0.0]),
            }
        }
        Mode::StairDescent => {
            let h = g.step_m;
            let hs = h / 0.15;
            let pk = (1.0 + 2.5 * (h - 0.1)) * kt;
            let p = 0.8 * ps;
            let a = 0.05;
            let pk1 = 1.35 + 1.5 * (h - 0.15);
            Keys {
                thigh: [12.0, 14.0, 18.0, 22.0, 25.0, 24.0, 22.0, 32.0, 32.0, 20.0].map(|t| t * sl),
                knee: [
                    8.0,
                    14.0,
                    22.0,
                    8.0 + 35.0 * hs,
                    8.0 + 52.0 * hs,
                    8.0 + 62.0 * hs,
                    8.0 + 70.0 * hs,
                    92.0 * ks,
                    60.0,
                    18.0,
                ],
                ankle: [-15.0, -6.0, 3.0, 8.0, 12.0, 15.0, 10.0, -5.0, -15.0, -18.0],
                tau_k: st([-0.3 * pk, -0.6 * pk, -0.85 * pk, -pk, -0.55 * pk, 0.0]),
                tau_a: st([-0.6 * p, -p, -0.65 * p, -0.5 * p, -0.25 * p, 0.0]),
                fz: st([0.8 * pk1, pk1, 0.95, 1.0, 0.6, 0.0]),
                fx: st([-a, -a, 0.0, 0.5 * a, 0.3 * a, 0.0]),
            }
        }
    }
}

/// The template of `g` at canonical phase `x`, in SI (rad) and body-weight units.
fn template(g: &Gait, s: &SubjectParams, x: f64) -> Profile {
    let k = keys(g, s);
    let x = x.rem_euclid(1.0);
    let standing = matches!(g.mode, Mode::Standing | Mode::Unknown);
    let in_stance = x < X_TOE_OFF;
    // Stance-only channels are forced to zero in swing: the spline would ring past toe-off.
    let stance_only = |y: &[f64; 10]| if in_stance { spline(y, x) } else { 0.0 };
    let load = f64::from(s.loading_scale)
        * match g.mode {
            Mode::LevelWalk | Mode::RampAscent | Mode::RampDescent => {
                (1.0 + f64::from(s.loading_speed_slope_per_mps) * (g.speed - 0.6)).max(0.2)
            }
            _ => 1.0,
        };
    let fz = if standing {
        if in_stance {
            f64::from(s.standing_share)
        } else {
            0.0
        }
    } else {
        stance_only(&k.fz).max(0.0) * load
    };
    Profile {
        thigh: spline(&k.thigh, x).to_radians(),
        knee: spline(&k.knee, x).to_radians(),
        ankle: spline(&k.ankle, x).to_radians(),
        tau_knee: stance_only(&k.tau_k) * if standing { 1.0 } else { load },
        tau_ankle: stance_only(&k.tau_a) * if standing { 1.0 } else { load },
        fz,
        fx: stance_only(&k.fx) * load,
    }
}

/// One planned prosthetic-side stride, heel strike to heel strike.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Stride {
    /// The stride's own mode and parameters (its label).
    pub gait: Gait,
    /// The following stride's gait: the swing blends toward it.
    pub next: Gait,
    /// Intact-limb-leading stair entry: stance is a 50 % mix of this gait and the stride's own.
    pub mix_from: Option<Gait>,
    /// The following stride's `mix_from`: the swing must end where that stride starts.
    pub next_mix_from: Option<Gait>,
    /// Stride time, s.
    pub period: f64,
    /// Stance fraction of the stride.
    pub stance: f64,
    /// Stride-to-stride loading variability factor.
    pub load: f64,
    /// Standing stride after walking: the foot is loaded gradually.
    pub ramp_in: bool,
    /// Standing stride before walking: the foot is unloaded and swung (gait initiation).
    pub initiation: bool,
}

impl Stride {
    /// Reference at stride phase `p` in `[0, 1)`.
    pub(crate) fn eval(&self, s: &SubjectParams, p: f64) -> Profile {
        let mut out = if p < self.stance {
            let x = X_TOE_OFF * p / self.stance;
            let own = template(&self.gait, s, x);
            let mut pr = match &self.mix_from {
                Some(prev) => Profile::lerp(&template(prev, s, x), &own, 0.5),
                None => own,
            };
            if self.ramp_in {
                pr.fz *= smoothstep(x / 0.06);
            }
            if self.initiation {
                pr.fz *= 1.0 - smoothstep((x - 0.42) / 0.18);
            }
            pr
        } else {
            let w = (p - self.stance) / (1.0 - self.stance);
            let x = X_TOE_OFF + (1.0 - X_TOE_OFF) * w;
            let target = template(&self.next, s, x);
            let target = match &self.next_mix_from {
                Some(m) => Profile::lerp(&template(m, s, x), &target, 0.5),
                None => target,
            };
            // A mixed stance must hand over to a swing that starts from the same mix: starting
            // from the own gait alone made the thigh reference jump by up to 0.3 rad at toe-off
            // of an intact-led stair entry (and the IMUs and load cell read the 1 kHz spike).
            let own = template(&self.gait, s, x);
            let from = match &self.mix_from {
                Some(prev) => Profile::lerp(&template(prev, s, x), &own, 0.5),
                None => own,
            };
            Profile::lerp(&from, &target, smoothstep(w))
        };
        out.fz *= self.load;
        out.fx *= self.load;
        out
    }

    /// True for strides that count as walking strides of their mode.
    pub(crate) fn is_walking(&self) -> bool {
        !matches!(self.gait.mode, Mode::Standing | Mode::Unknown)
    }
}

/// A stride as planned by the scheduler, before timing is attached.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Planned {
    gait: Gait,
    mix_from: Option<Gait>,
}

/// Walks the circuit and hands out strides, looking one stride ahead.
#[derive(Debug, Clone)]
pub(crate) struct Scheduler {
    seg: usize,
    k: u32,
    n: u32,
    finished: bool,
    entering: bool,
    last: Gait,
    upcoming: Planned,
    rng: ChaCha8Rng,
}

impl Scheduler {
    pub(crate) fn new(seed: u64) -> Self {
        Scheduler {
            seg: 0,
            k: 0,
            n: 0,
            finished: false,
            entering: true,
            last: Gait::STANDING,
            upcoming: Planned {
                gait: Gait::STANDING,
                mix_from: None,
            },
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x57A1_D35C_4ED0_0003),
        }
    }

    /// Advances the plan by one stride.
    fn plan(&mut self, c: &Circuit, s: &SubjectParams) -> Planned {
        let segs = c.segments();
        loop {
            if self.finished {
                return Planned {
                    gait: Gait::STANDING,
                    mix_from: None,
                };
            }
            let seg = &segs[self.seg];
            let g = Gait::of(seg);
            if self.entering {
                self.entering = false;
                self.k = 0;
                self.n = match seg.length {
                    SegmentLength::Strides(n) => n,
                    SegmentLength::Seconds(t) => {
                        (f64::from(t) / g.period(s)).ceil().max(1.0) as u32
                    }
                };
                let stairs = matches!(g.mode, Mode::StairAscent | Mode::StairDescent);
                if stairs && seg.lead == Lead::Intact && self.last.mode != g.mode {
                    let mix = Planned {
                        gait: g,
                        mix_from: Some(self.last),
                    };
                    self.last = g;
                    return mix;
                }
            }
            if self.k < self.n {
                self.k += 1;
                self.last = g;
                return Planned {
                    gait: g,
                    mix_from: None,
                };
            }
            self.seg += 1;
            self.entering = true;
            if self.seg >= segs.len() {
                if c.repeats() {
                    self.seg = 0;
                } else {
                    self.finished = true;
                }
            }
        }
    }

    /// Plans the first stride; call once before [`Scheduler::next_stride`].
    pub(crate) fn start(&mut self, c: &Circuit, s: &SubjectParams) {
        self.upcoming = self.plan(c, s);
    }

    /// The next stride to execute, `prev` being the gait of the stride that just ended.
    pub(crate) fn next_stride(&mut self, c: &Circuit, s: &SubjectParams, prev: Mode) -> Stride {
        let cur = self.upcoming;
        self.upcoming = self.plan(c, s);
        let z: f64 = StandardNormal.sample(&mut self.rng);
        let zl: f64 = StandardNormal.sample(&mut self.rng);
        let walking = !matches!(cur.gait.mode, Mode::Standing | Mode::Unknown);
        let standing = !walking;
        let next_walking = !matches!(self.upcoming.gait.mode, Mode::Standing | Mode::Unknown);
        let initiation = standing && next_walking;
        let period = if walking {
            cur.gait.period(s) * (1.0 + 0.015 * z.clamp(-2.5, 2.5))
        } else if initiation {
            // 0.6 s of unloading, then a swing as long as the first walking stride's.
            let g = &self.upcoming.gait;
            0.6 + g.period(s) * (1.0 - g.stance_fraction(s))
        } else {
            1.0
        };
        let stance = if initiation {
            0.6 / period
        } else {
            cur.gait.stance_fraction(s)
        };
        Stride {
            gait: cur.gait,
            next: self.upcoming.gait,
            mix_from: cur.mix_from,
            next_mix_from: self.upcoming.mix_from,
            period,
            stance,
            load: if walking {
                1.0 + 0.02 * zl.clamp(-2.5, 2.5)
            } else {
                1.0
            },
            ramp_in: standing && !matches!(prev, Mode::Standing | Mode::Unknown),
            initiation,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spline_interpolates_knots_and_is_periodic() {
        let y = [1.0, 2.0, 3.0, 5.0, 4.0, 2.0, 0.0, -1.0, 0.0, 0.5];
        for (i, &x) in X.iter().enumerate() {
            assert!((spline(&y, x) - y[i]).abs() < 1e-12);
        }
        assert!((spline(&y, 0.999_999) - spline(&y, 1e-6)).abs() < 1e-4);
    }

    #[test]
    fn level_walking_template_is_plausible() {
        let s = SubjectParams::nominal(0, 80.0, 1.75);
        let peak = |v: f64| {
            let g = Gait {
                mode: Mode::LevelWalk,
                speed: v,
                grade_deg: 0.0,
                step_m: 0.0,
            };
            (0..600)
                .map(|i| -template(&g, &s, i as f64 / 1000.0).tau_ankle)
                .fold(0.0, f64::max)
        };
        let slope = (peak(0.9) - peak(0.4)) / 0.5;
        assert!((0.85..=1.05).contains(&slope), "slope {slope}");
        let g = Gait {
            mode: Mode::LevelWalk,
            speed: 0.8,
            grade_deg: 0.0,
            step_m: 0.0,
        };
        let fz_max = (0..600)
            .map(|i| template(&g, &s, i as f64 / 1000.0).fz)
            .fold(0.0, f64::max);
        assert!((1.0..1.3).contains(&fz_max), "{fz_max}");
    }
}
