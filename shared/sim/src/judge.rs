//! The gait judge: the foot's path over the walking surface in swing, the user's compensation, and
//! a scorecard per stride and per mode computed from truth.
//!
//! # Surface and foot
//!
//! Each stride has its own sagittal frame: x forward from the prosthetic heel's contact point at
//! the stride's heel strike, z up from the surface under it. The surface is level, the ramp plane
//! (`z = ±x tan grade`), or stair treads of the configured rise and going with the foot placed
//! alike on every tread: the slack the going leaves beyond the foot is shared between the toe and
//! the riser ahead and the heel and the riser behind (a foot longer than the tread overhangs it). The foot is its sole, a segment of the foot length whose centre lies the
//! ankle height below the ankle; the heel is a quarter foot length behind the ankle.
//!
//! The hip path in swing is prescribed, from the user's reference: at toe-off the hip stands
//! where the reference stance posture puts it over the toe (or the heel, whichever is lower),
//! at the planned heel strike where the reference landing posture puts it over the landing spot
//! (one stride length ahead; two treads on stairs). Between, it moves at constant horizontal speed;
//! on level ground and ramps it rides over the intact leg as an inverted pendulum (the intact leg
//! the hip-to-ankle length with 10° of knee flexion, its foot under the middle of the swing's
//! hip travel), corrected linearly to meet both end points; on stairs it rises or falls
//! linearly. The thigh follows its reference exactly; the knee and ankle are the simulated ones.
//! So a knee that does not flex in swing makes the leg too long for the gap under the hip.
//!
//! # Compensation and trips
//!
//! The user's normal pelvis motion keeps the *expected* foot path (the reference knee and ankle
//! under the same hip path) [`Bands::expected_clearance_m`] clear, and anticipates its lowest
//! passages: the pelvis is up by the most the expected path falls short within 5 % of swing
//! (`ANTICIPATION_W`). Where the foot would still come closer to the surface than
//! [`Bands::wanted_clearance_m`], the user raises the pelvis further (hip hiking, vaulting on the
//! intact foot) just enough, up to [`Bands::max_hike_m`]: an anticipating, generous user. Beyond
//! that the foot touches the surface or a nosing: a **trip**. Contacts are looked for from 10 %
//! of swing (the toe has left the ground) to 85 %; the rest of the swing is foot placement: a
//! contact is an early foot-flat on level ground and ramps, and on stairs only the missed-step
//! check below judges it.
//! On stairs, a heel that is not over the landing tread at the planned heel strike is a **missed
//! step**. With `SimConfig::trips_fall` both count as falls like a buckle: the user catches
//! themselves, the leg is put back on the reference at the next heel strike, and the stride is not
//! completed. Without it they are scored and the stride goes on.
//!
//! Transition strides (the stride's mode differs from the next one, or an intact-led stair entry)
//! and the standing strides around gait initiation are not judged for clearance: the landings
//! between surfaces are not modelled. They are judged for everything else.
//!
//! # The bands
//!
//! A stride **walks well** when it has no fall and every figure is inside its band
//! ([`Bands::default`] documents each one and where it comes from). The bands describe the
//! simulated user, not any controller: they follow from the reference gait the user expects, the
//! fall criterion of the stance model and the compensation the user model allows.

use osl_msgs::Mode;

use crate::subject::Segments;

/// Where a stride's gait-quality figures must lie for the stride to walk well.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bands {
    /// Clearance the user wants over the surface in swing, m; below it they hike the pelvis.
    /// 1 cm: the lower end of the minimum toe clearance of unimpaired and prosthetic gait
    /// (1-2 cm), the margin people keep over a surface they cannot see under the foot.
    pub wanted_clearance_m: f32,
    /// Clearance the user's normal pelvis motion keeps for their expected swing, m: where the
    /// expected foot path would pass closer than this, the pelvis is raised to it (pelvic obliquity
    /// and the intact leg's heel rise do this in every gait). 1.5 cm: the middle of the 1-2 cm
    /// minimum toe clearance of unimpaired and prosthetic gait.
    pub expected_clearance_m: f32,
    /// Largest pelvis rise the user can add, m; a foot that needs more trips. 5 cm: pelvic
    /// obliquity (about ±5° over half the pelvis width, 1.5 cm) plus vaulting on the intact
    /// forefoot (a heel rise of about 3.5 cm).
    pub max_hike_m: f32,
    /// Hip hiking a stride may use and still walk well, m. 1.5 cm: the pelvic obliquity of normal
    /// gait; anything beyond is a compensation people develop only when the leg makes them.
    pub ok_hike_m: f32,
    /// RMS knee deviation from the user's expected trajectory over stance, degrees. 7.5°: 30 % of
    /// the stance model's buckle criterion (25° excess flexion), so a stride that walks well keeps
    /// well clear of buckling on average.
    pub knee_rms_stance_deg: f32,
    /// RMS knee deviation over swing, degrees. 12°: the swing knee moves through 50-95°, and this is
    /// the deviation at which the toe path of the level-walking reference loses about its 1-2 cm of
    /// clearance (a 12° stiffer knee shortens the leg's clearance by about 2 cm at mid swing).
    pub knee_rms_swing_deg: f32,
    /// RMS ankle deviation over stance, degrees. 6°: about half the ankle's stance excursion in
    /// level walking (10-15°); more means the foot does not roll over as the user expects.
    pub ankle_rms_stance_deg: f32,
    /// RMS ankle deviation over swing, degrees. 8°: the foot's pitch at mid swing moves the toe by
    /// about 2 cm per 8° (foot length 0.25-0.3 m), the clearance margin.
    pub ankle_rms_swing_deg: f32,
    /// Peak swing knee flexion may fall short of the expected peak by at most this, degrees.
    /// 15°: the swing-knee band above, at the peak.
    pub peak_swing_short_deg: f32,
    /// Peak swing knee flexion may exceed the expected peak by at most this, degrees. 20°: more
    /// lifts the heel high and delays knee extension past the planned heel strike.
    pub peak_swing_over_deg: f32,
    /// Peak stance knee flexion may exceed the expected peak by at most this, degrees. 10°: 40 % of
    /// the buckle criterion.
    pub peak_stance_over_deg: f32,
    /// Push-off: the peak plantarflexion torque must reach this fraction of the expected peak.
    /// 0.6: the low end of the powered ankles that restore push-off in transfemoral users (passive
    /// feet deliver 30-50 % of the able-bodied peak); judged where the expected peak exceeds
    /// 0.3 Nm/kg.
    pub push_torque_frac: f32,
    /// Push-off: positive ankle work over stance must reach this fraction of the expected work.
    /// 0.5: a passive foot returns about a third; judged where the expected work exceeds
    /// 0.02 J/kg.
    pub push_work_frac: f32,
    /// A mode passes when it has no fall and at least this share of its steady strides walks well.
    /// 0.9: one steady stride in ten may leave a band by the user's own stride-to-stride
    /// variability (sway, speed changes within a segment). Transition strides (into and out of a
    /// mode) blend two gaits the user's expectation does not describe exactly: they are scored and
    /// reported, and a fall in them fails the mode, but their bands do not decide it.
    pub pass_share: f32,
}

impl Default for Bands {
    fn default() -> Self {
        Bands {
            wanted_clearance_m: 0.01,
            expected_clearance_m: 0.015,
            max_hike_m: 0.05,
            ok_hike_m: 0.015,
            knee_rms_stance_deg: 7.5,
            knee_rms_swing_deg: 12.0,
            ankle_rms_stance_deg: 6.0,
            ankle_rms_swing_deg: 8.0,
            peak_swing_short_deg: 15.0,
            peak_swing_over_deg: 20.0,
            peak_stance_over_deg: 10.0,
            push_torque_frac: 0.6,
            push_work_frac: 0.5,
            pass_share: 0.9,
        }
    }
}

/// The expected push-off below which the push-off figures are not judged.
const PUSH_TORQUE_MIN_NM_PER_KG: f32 = 0.3;
const PUSH_WORK_MIN_J_PER_KG: f32 = 0.02;

/// One figure of the scorecard; a stride fails the scorecard if any figure is out of its band.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Figure {
    /// A buckle, a trip or a missed step.
    Fall,
    /// Hip hiking beyond [`Bands::ok_hike_m`].
    Hike,
    /// RMS knee deviation over stance.
    KneeStance,
    /// RMS knee deviation over swing.
    KneeSwing,
    /// RMS ankle deviation over stance.
    AnkleStance,
    /// RMS ankle deviation over swing.
    AnkleSwing,
    /// Peak swing knee flexion against the expected one.
    PeakSwingKnee,
    /// Peak stance knee flexion against the expected one.
    PeakStanceKnee,
    /// Peak plantarflexion torque against the expected one.
    PushTorque,
    /// Positive ankle work against the expected one.
    PushWork,
}

impl Figure {
    /// Every figure, in report order.
    pub const ALL: [Figure; 10] = [
        Figure::Fall,
        Figure::Hike,
        Figure::KneeStance,
        Figure::KneeSwing,
        Figure::AnkleStance,
        Figure::AnkleSwing,
        Figure::PeakSwingKnee,
        Figure::PeakStanceKnee,
        Figure::PushTorque,
        Figure::PushWork,
    ];

    /// Short name for tables and JSON keys.
    pub fn name(self) -> &'static str {
        match self {
            Figure::Fall => "fall",
            Figure::Hike => "hip_hike",
            Figure::KneeStance => "knee_rms_stance",
            Figure::KneeSwing => "knee_rms_swing",
            Figure::AnkleStance => "ankle_rms_stance",
            Figure::AnkleSwing => "ankle_rms_swing",
            Figure::PeakSwingKnee => "peak_swing_knee",
            Figure::PeakStanceKnee => "peak_stance_knee",
            Figure::PushTorque => "push_torque",
            Figure::PushWork => "push_work",
        }
    }
}

/// The gait-quality figures of one completed (or fallen) walking stride, from truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StrideScore {
    /// The stride's mode (its stance mode).
    pub mode: Mode,
    /// Simulated time of the stride's heel strike, s.
    pub t_start_s: f64,
    /// The knee buckled under load.
    pub buckled: bool,
    /// The foot touched the surface or a nosing in swing beyond what hiking could avoid.
    pub tripped: bool,
    /// Stairs: the heel was not over the landing tread at the planned heel strike.
    pub missed_step: bool,
    /// A steady stride: one gait from heel strike to heel strike, neither entering nor leaving
    /// its mode nor blending from the previous gait.
    pub steady: bool,
    /// Clearance was judged (a steady stride of one surface; see the module docs).
    pub clearance_judged: bool,
    /// Smallest clearance of the sole over the surface from 10 to 85 % of swing without hiking, m
    /// (negative: the leg alone would have gone into the surface). `f32::INFINITY` if not judged.
    pub min_clearance_m: f32,
    /// The same for the user's expected trajectory (the reference knee and ankle), m.
    pub ref_min_clearance_m: f32,
    /// Largest pelvis rise the user needed in that window, m (capped at [`Bands::max_hike_m`]).
    pub hike_m: f32,
    /// RMS knee deviation from the expected trajectory over stance, degrees.
    pub knee_rms_stance_deg: f32,
    /// RMS knee deviation over swing, degrees.
    pub knee_rms_swing_deg: f32,
    /// RMS ankle deviation over stance, degrees.
    pub ankle_rms_stance_deg: f32,
    /// RMS ankle deviation over swing, degrees.
    pub ankle_rms_swing_deg: f32,
    /// Peak knee flexion in swing, degrees, and the expected one.
    pub peak_swing_knee_deg: [f32; 2],
    /// Peak knee flexion in stance, degrees, and the expected one.
    pub peak_stance_knee_deg: [f32; 2],
    /// Peak plantarflexion torque of the actuator in stance, Nm/kg, and the expected one.
    pub push_torque_nm_per_kg: [f32; 2],
    /// Positive ankle work over stance, J/kg, and the expected one.
    pub push_work_j_per_kg: [f32; 2],
}

impl Default for StrideScore {
    fn default() -> Self {
        StrideScore {
            mode: Mode::Unknown,
            t_start_s: 0.0,
            buckled: false,
            tripped: false,
            missed_step: false,
            steady: false,
            clearance_judged: false,
            min_clearance_m: f32::INFINITY,
            ref_min_clearance_m: f32::INFINITY,
            hike_m: 0.0,
            knee_rms_stance_deg: 0.0,
            knee_rms_swing_deg: 0.0,
            ankle_rms_stance_deg: 0.0,
            ankle_rms_swing_deg: 0.0,
            peak_swing_knee_deg: [0.0; 2],
            peak_stance_knee_deg: [0.0; 2],
            push_torque_nm_per_kg: [0.0; 2],
            push_work_j_per_kg: [0.0; 2],
        }
    }
}

impl StrideScore {
    /// How far `f` is outside its band, in the figure's unit (0 or less: inside). Figures that
    /// are not judged for this stride (push-off where little is expected) read `f32::NEG_INFINITY`.
    pub fn excess(&self, f: Figure, b: &Bands) -> f32 {
        match f {
            Figure::Fall => {
                if self.buckled || self.tripped || self.missed_step {
                    1.0
                } else {
                    0.0
                }
            }
            Figure::Hike => self.hike_m - b.ok_hike_m,
            Figure::KneeStance => self.knee_rms_stance_deg - b.knee_rms_stance_deg,
            Figure::KneeSwing => self.knee_rms_swing_deg - b.knee_rms_swing_deg,
            Figure::AnkleStance => self.ankle_rms_stance_deg - b.ankle_rms_stance_deg,
            Figure::AnkleSwing => self.ankle_rms_swing_deg - b.ankle_rms_swing_deg,
            Figure::PeakSwingKnee => {
                let [got, want] = self.peak_swing_knee_deg;
                (want - got - b.peak_swing_short_deg).max(got - want - b.peak_swing_over_deg)
            }
            Figure::PeakStanceKnee => {
                let [got, want] = self.peak_stance_knee_deg;
                got - want - b.peak_stance_over_deg
            }
            Figure::PushTorque => {
                let [got, want] = self.push_torque_nm_per_kg;
                if want < PUSH_TORQUE_MIN_NM_PER_KG {
                    f32::NEG_INFINITY
                } else {
                    b.push_torque_frac - got / want
                }
            }
            Figure::PushWork => {
                let [got, want] = self.push_work_j_per_kg;
                if want < PUSH_WORK_MIN_J_PER_KG {
                    f32::NEG_INFINITY
                } else {
                    b.push_work_frac - got / want
                }
            }
        }
    }

    /// Whether `f` is out of its band.
    pub fn fails(&self, f: Figure, b: &Bands) -> bool {
        self.excess(f, b) > 0.0
    }

    /// Whether the stride walks well: no fall and every figure inside its band.
    pub fn walks_well(&self, b: &Bands) -> bool {
        Figure::ALL.iter().all(|&f| !self.fails(f, b))
    }
}

/// Scorecard of one mode: counts, band failures and the worst stride of each figure.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ModeScore {
    /// Walking strides scored (completed or fallen).
    pub strides: u32,
    /// Strides that walk well.
    pub walks_well: u32,
    /// Steady strides ([`StrideScore::steady`]): the ones that decide whether the mode passes.
    pub steady: u32,
    /// Steady strides that walk well.
    pub steady_walks_well: u32,
    /// Strides whose knee buckled.
    pub buckles: u32,
    /// Strides with a trip.
    pub trips: u32,
    /// Stair strides with a missed step.
    pub missed_steps: u32,
    /// Strides judged for clearance.
    pub clearance_judged: u32,
    /// Strides out of band, per [`Figure::ALL`].
    pub failures: [u32; 10],
    /// Sum of each figure's stride value (for means), per [`Figure::ALL`]; see [`ModeScore::mean`].
    pub sums: [f64; 10],
    /// Strides that contribute to each sum.
    pub counted: [u32; 10],
    /// The worst stride of each figure: its excess over the band and its heel-strike time, s.
    pub worst: [(f32, f64); 10],
    /// Smallest clearance without hiking over all judged strides, m.
    pub min_clearance_m: f32,
    /// Largest hip hike used, m.
    pub max_hike_m: f32,
}

impl ModeScore {
    /// Share of steady strides that walk well (0 with none).
    pub fn share_steady_walking_well(&self) -> f64 {
        if self.steady == 0 {
            0.0
        } else {
            f64::from(self.steady_walks_well) / f64::from(self.steady)
        }
    }

    /// Mean over the scored strides of a figure's stride value (the one [`figure_value`] gives).
    pub fn mean(&self, f: Figure) -> Option<f64> {
        let i = f as usize;
        (self.counted[i] > 0).then(|| self.sums[i] / f64::from(self.counted[i]))
    }

    fn add(&mut self, s: &StrideScore, b: &Bands) {
        if self.strides == 0 {
            self.min_clearance_m = f32::INFINITY;
            self.worst = [(f32::NEG_INFINITY, 0.0); 10];
        }
        self.strides += 1;
        self.walks_well += u32::from(s.walks_well(b));
        self.steady += u32::from(s.steady);
        self.steady_walks_well += u32::from(s.steady && s.walks_well(b));
        self.buckles += u32::from(s.buckled);
        self.trips += u32::from(s.tripped);
        self.missed_steps += u32::from(s.missed_step);
        self.clearance_judged += u32::from(s.clearance_judged);
        if s.clearance_judged {
            self.min_clearance_m = self.min_clearance_m.min(s.min_clearance_m);
        }
        self.max_hike_m = self.max_hike_m.max(s.hike_m);
        for (i, &f) in Figure::ALL.iter().enumerate() {
            let e = s.excess(f, b);
            if e > 0.0 {
                self.failures[i] += 1;
            }
            if e > self.worst[i].0 {
                self.worst[i] = (e, s.t_start_s);
            }
            if let Some(v) = figure_value(s, f) {
                self.sums[i] += f64::from(v);
                self.counted[i] += 1;
            }
        }
    }
}

impl ModeScore {
    /// Adds `o`'s strides (another run's, judged against the same bands): counts and sums add,
    /// the extremes and each figure's worst stride are the more extreme of the two.
    pub fn merge(&mut self, o: &ModeScore) {
        if o.strides == 0 {
            return;
        }
        if self.strides == 0 {
            *self = *o;
            return;
        }
        self.strides += o.strides;
        self.walks_well += o.walks_well;
        self.steady += o.steady;
        self.steady_walks_well += o.steady_walks_well;
        self.buckles += o.buckles;
        self.trips += o.trips;
        self.missed_steps += o.missed_steps;
        self.clearance_judged += o.clearance_judged;
        self.min_clearance_m = self.min_clearance_m.min(o.min_clearance_m);
        self.max_hike_m = self.max_hike_m.max(o.max_hike_m);
        for i in 0..Figure::ALL.len() {
            self.failures[i] += o.failures[i];
            self.sums[i] += o.sums[i];
            self.counted[i] += o.counted[i];
            if o.worst[i].0 > self.worst[i].0 {
                self.worst[i] = o.worst[i];
            }
        }
    }
}

/// The stride value a figure's mean is taken over: 0/1 for falls, the hike in m, RMS deviations in
/// degrees, peak differences (got - expected) in degrees, push-off as the fraction of the expected.
/// `None` where the figure is not judged for the stride.
pub fn figure_value(s: &StrideScore, f: Figure) -> Option<f32> {
    Some(match f {
        Figure::Fall => f32::from(u8::from(s.buckled || s.tripped || s.missed_step)),
        Figure::Hike => {
            if !s.clearance_judged {
                return None;
            }
            s.hike_m
        }
        Figure::KneeStance => s.knee_rms_stance_deg,
        Figure::KneeSwing => s.knee_rms_swing_deg,
        Figure::AnkleStance => s.ankle_rms_stance_deg,
        Figure::AnkleSwing => s.ankle_rms_swing_deg,
        Figure::PeakSwingKnee => s.peak_swing_knee_deg[0] - s.peak_swing_knee_deg[1],
        Figure::PeakStanceKnee => s.peak_stance_knee_deg[0] - s.peak_stance_knee_deg[1],
        Figure::PushTorque => {
            let [got, want] = s.push_torque_nm_per_kg;
            if want < PUSH_TORQUE_MIN_NM_PER_KG {
                return None;
            }
            got / want
        }
        Figure::PushWork => {
            let [got, want] = s.push_work_j_per_kg;
            if want < PUSH_WORK_MIN_J_PER_KG {
                return None;
            }
            got / want
        }
    })
}

/// The scorecard of a run: one [`ModeScore`] per [`Mode`] (index `Mode as usize`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Scorecard {
    /// Per mode; only walking modes get strides.
    pub per_mode: [ModeScore; 7],
    /// The bands the strides were judged against.
    pub bands: Bands,
}

impl Scorecard {
    /// An empty scorecard judging against `bands`.
    pub fn new(bands: Bands) -> Self {
        Scorecard {
            per_mode: [ModeScore::default(); 7],
            bands,
        }
    }

    /// Adds one stride.
    pub fn add(&mut self, s: &StrideScore) {
        let b = self.bands;
        self.per_mode[s.mode as usize].add(s, &b);
    }

    /// Adds another run's strides, mode by mode ([`ModeScore::merge`]); the bands stay this
    /// card's (both must have judged against the same).
    pub fn merge(&mut self, o: &Scorecard) {
        for (a, b) in self.per_mode.iter_mut().zip(&o.per_mode) {
            a.merge(b);
        }
    }

    /// The scorecard of `m`.
    pub fn mode(&self, m: Mode) -> &ModeScore {
        &self.per_mode[m as usize]
    }

    /// Whether `m` passes: it was walked in steady strides, without a fall in any stride, and at
    /// least [`Bands::pass_share`] of its steady strides walk well.
    pub fn passes(&self, m: Mode) -> bool {
        let s = self.mode(m);
        s.steady > 0
            && s.buckles + s.trips + s.missed_steps == 0
            && s.share_steady_walking_well() >= f64::from(self.bands.pass_share)
    }
}

/// One line per walking mode: strides, how many walk well, falls by kind, the smallest clearance
/// and the most hiking, and how many strides fail each figure.
impl std::fmt::Display for Scorecard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for m in Mode::WALKING {
            let ms = self.mode(m);
            write!(
                f,
                "{}: strides {} well {} steady {} well {} passes {} buckles {} trips {} missed {} min_clear {:.3} hike {:.3}",
                m.abbrev(),
                ms.strides,
                ms.walks_well,
                ms.steady,
                ms.steady_walks_well,
                self.passes(m),
                ms.buckles,
                ms.trips,
                ms.missed_steps,
                ms.min_clearance_m,
                ms.max_hike_m
            )?;
            if ms.failures.iter().any(|&n| n > 0) {
                write!(f, " fails")?;
            }
            for (i, fig) in Figure::ALL.iter().enumerate() {
                if ms.failures[i] > 0 {
                    write!(f, " {}={}", fig.name(), ms.failures[i])?;
                }
            }
            writeln!(f)?;
        }
        Ok(())
    }
}

/// Planar point (x anterior, z up), m.
pub(crate) type P2 = [f64; 2];

/// The sole of the foot: heel and toe points.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct Sole {
    pub heel: P2,
    pub toe: P2,
}

/// Heel offset behind the ankle as a fraction of the foot length.
const HEEL_FRAC: f64 = 0.25;

/// The sole for a hip at `hip`, thigh angle `thigh` (flexion +, from vertical), knee `knee`
/// (flexion +) and ankle `ankle` (dorsiflexion +), rad.
pub(crate) fn sole(seg: &Segments, hip: P2, thigh: f64, knee: f64, ankle: f64) -> Sole {
    let knee_p = [
        hip[0] + seg.thigh_len_m * thigh.sin(),
        hip[1] - seg.thigh_len_m * thigh.cos(),
    ];
    // Shank and foot angles from vertical / horizontal, forward and toe-up positive.
    let beta = thigh - knee;
    let ankle_p = [
        knee_p[0] + seg.shank_len_m * beta.sin(),
        knee_p[1] - seg.shank_len_m * beta.cos(),
    ];
    let gamma = beta + ankle;
    let (s, c) = gamma.sin_cos();
    let centre = [
        ankle_p[0] + seg.ankle_height_m * s,
        ankle_p[1] - seg.ankle_height_m * c,
    ];
    let back = HEEL_FRAC * seg.foot_len_m;
    let front = seg.foot_len_m - back;
    Sole {
        heel: [centre[0] - back * c, centre[1] - back * s],
        toe: [centre[0] + front * c, centre[1] + front * s],
    }
}

/// Hip position that puts the lower of heel and toe of the posture at `contact`.
fn hip_over(seg: &Segments, contact: P2, thigh: f64, knee: f64, ankle: f64) -> P2 {
    let s = sole(seg, [0.0, 0.0], thigh, knee, ankle);
    let low = if s.heel[1] <= s.toe[1] { s.heel } else { s.toe };
    [contact[0] - low[0], contact[1] - low[1]]
}

/// The walking surface of one stride's swing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Surface {
    /// Level ground or a ramp: `z = slope x`.
    Plane { slope: f64 },
    /// Stairs: tread `k` (k = 0 under the stance foot) has height `k rise` (descent: `-k rise`) and
    /// ends at its nosing `x = nose0 + k going`.
    Stairs { rise: f64, going: f64, nose0: f64 },
}

impl Surface {
    /// Height of the surface at `x`.
    fn height(&self, x: f64) -> f64 {
        match *self {
            Surface::Plane { slope } => slope * x,
            Surface::Stairs { rise, going, nose0 } => rise * self.tread(x, going, nose0) as f64,
        }
    }

    /// Tread index under `x` (0 under the stance foot).
    fn tread(&self, x: f64, going: f64, nose0: f64) -> i32 {
        if x < nose0 {
            0
        } else {
            1 + ((x - nose0) / going).floor() as i32
        }
    }

    /// Clearance of the sole over the surface and the surface height where it is smallest.
    ///
    /// Over each tread (or the plane) the part of the sole above it is measured against the
    /// tread's top: its lowest point's height over it, the corner of a nosing included where the
    /// sole crosses one. A sole that reaches into a step is as deep as the shorter way out: up,
    /// or horizontally until the part below the tread's top has left it: back behind the riser
    /// up stairs, forward over the nosing down stairs. A toe 1 cm into a riser is 1 cm deep, not as
    /// deep as the tread above it is high; and a sole is as deep the moment its toe has crossed a
    /// nosing as the moment before, so that the measure has no jump at an edge.
    fn clearance(&self, s: &Sole) -> (f64, f64) {
        let Surface::Stairs { rise, going, nose0 } = *self else {
            let h = |p: P2| (p[1] - self.height(p[0]), self.height(p[0]));
            let (a, b) = (h(s.heel), h(s.toe));
            return if b.0 < a.0 { b } else { a };
        };
        let (p, q) = if s.heel[0] <= s.toe[0] {
            (s.heel, s.toe)
        } else {
            (s.toe, s.heel)
        };
        let dx = q[0] - p[0];
        let z_at = |x: f64| {
            if dx < 1e-12 {
                p[1].min(q[1])
            } else {
                p[1] + (x - p[0]) * (q[1] - p[1]) / dx
            }
        };
        // Where the sole is at height `z` (between `lo` and `hi`; the sole is not level there).
        let x_at = |z: f64, lo: f64, hi: f64| {
            if dx < 1e-12 || (q[1] - p[1]).abs() < 1e-15 {
                lo
            } else {
                (p[0] + (z - p[1]) * dx / (q[1] - p[1])).clamp(lo, hi)
            }
        };
        let edge = |k: i32| nose0 + f64::from(k) * going;
        let mut best = (f64::INFINITY, 0.0);
        for k in self.tread(p[0], going, nose0)..=self.tread(q[0], going, nose0) {
            let lo = if k == 0 { p[0] } else { p[0].max(edge(k - 1)) };
            let hi = q[0].min(edge(k));
            let top = rise * f64::from(k);
            let (za, zb) = (z_at(lo), z_at(hi));
            let low = za.min(zb);
            let mut c = low - top;
            if c < 0.0 {
                // The stretch [u, v] of the sole below the top, and its ways out.
                let (u, v) = match (za < top, zb < top) {
                    (true, true) => (lo, hi),
                    (true, false) => (lo, x_at(top, lo, hi)),
                    _ => (x_at(top, lo, hi), hi),
                };
                let mut way = -c;
                if rise > 0.0 {
                    // Back until that stretch is over a tread whose top is below it.
                    let j = ((low / rise).floor() as i32).min(k - 1);
                    if j >= 0 {
                        way = way.min(v - edge(j));
                    }
                } else if rise < 0.0 {
                    // Forward over the nosing until it is over a tread below it.
                    let j = ((low / rise).ceil() as i32).max(k + 1);
                    way = way.min(edge(j - 1) - u);
                }
                c = -way.max(0.0);
            }
            if c < best.0 {
                best = (c, top);
            }
        }
        best
    }
}

/// Prescribed hip path of one swing and the surface it crosses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SwingPlan {
    pub surface: Surface,
    hip_to: P2,
    hip_hs: P2,
    /// The intact leg as an inverted pendulum (level and ramps): its ankle height, its length
    /// and its angle from vertical at toe-off (it swings to minus that at heel strike).
    intact: Option<(f64, f64, f64)>,
    /// Landing: surface height, and on stairs the heel's allowed x range.
    pub landing_z: f64,
    pub landing_x: Option<(f64, f64)>,
    /// Clearance of the expected sole (the user's reference knee and ankle under this hip path)
    /// at swing fractions `i / EXPECTED_SAMPLES`, m; filled by [`SwingPlan::expect`].
    expected: [f64; EXPECTED_SAMPLES + 1],
}

/// Samples of the expected clearance over one swing.
const EXPECTED_SAMPLES: usize = 100;

/// Half-width of the swing fraction over which the user's pelvis anticipates the expected foot
/// path's lowest passage: 5 % of swing (20-30 ms). Pelvic obliquity and the intact leg's heel rise
/// change over tens of milliseconds, so the pelvis is up for the whole passage over a nosing, not
/// for the one instant the expected foot is lowest; a foot a few millimetres behind the expected
/// one then passes the same edge as freely.
const ANTICIPATION_W: f64 = 0.05;

/// The posture of a reference instant: thigh, knee, ankle (rad).
pub(crate) type Posture = [f64; 3];

impl SwingPlan {
    /// Plans the swing of a steady stride of `mode`. `toe_off` and `landing` are the reference
    /// postures at toe-off and at the planned heel strike; `stride_m` the horizontal stride length
    /// on level ground and ramps; `grade_deg`, `rise_m`, `going_m` the terrain.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        seg: &Segments,
        mode: Mode,
        toe_off: Posture,
        landing: Posture,
        stride_m: f64,
        grade_deg: f64,
        rise_m: f64,
        going_m: f64,
    ) -> Option<SwingPlan> {
        // The same placement on every tread. Up stairs the stance toe and the landing heel share
        // the slack the going leaves beyond the foot (a foot longer than the tread overhangs the
        // nosing); down stairs the foot is placed forward, its toes 1 cm over the nosing, which
        // lets the swinging heel pass the tread in between.
        let nose0 = if mode == Mode::StairDescent {
            seg.foot_len_m - 0.01
        } else {
            (0.5 * (seg.foot_len_m + going_m)).min(going_m - 0.005)
        };
        let (surface, land_x) = match mode {
            Mode::LevelWalk => (Surface::Plane { slope: 0.0 }, stride_m),
            Mode::RampAscent => (
                Surface::Plane {
                    slope: grade_deg.to_radians().tan(),
                },
                stride_m,
            ),
            Mode::RampDescent => (
                Surface::Plane {
                    slope: -grade_deg.to_radians().tan(),
                },
                stride_m,
            ),
            Mode::StairAscent | Mode::StairDescent => {
                let rise = if mode == Mode::StairAscent {
                    rise_m
                } else {
                    -rise_m
                };
                (
                    Surface::Stairs {
                        rise,
                        going: going_m,
                        nose0,
                    },
                    2.0 * going_m,
                )
            }
            _ => return None,
        };
        let stance_sole = sole(seg, [0.0, 0.0], toe_off[0], toe_off[1], toe_off[2]);
        // The stance foot's lower end at toe-off sits on tread 0 where a flat foot would put it.
        let to_contact = if stance_sole.heel[1] <= stance_sole.toe[1] {
            [0.0, surface.height(0.0)]
        } else {
            [
                seg.foot_len_m,
                surface.height(seg.foot_len_m.min(nose0 - 1e-6)),
            ]
        };
        let hip_to = hip_over(seg, to_contact, toe_off[0], toe_off[1], toe_off[2]);
        let landing_sole = sole(seg, [0.0, 0.0], landing[0], landing[1], landing[2]);
        let landing_z = surface.height(land_x + 1e-6);
        let hs_contact = if landing_sole.heel[1] <= landing_sole.toe[1] {
            [land_x, landing_z]
        } else {
            [land_x + seg.foot_len_m, landing_z]
        };
        let hip_hs = hip_over(seg, hs_contact, landing[0], landing[1], landing[2]);
        let intact = match surface {
            Surface::Plane { .. } => {
                let (lt, ls) = (seg.thigh_len_m, seg.shank_len_m);
                let leg = (lt * lt + ls * ls + 2.0 * lt * ls * 10f64.to_radians().cos()).sqrt();
                // The intact foot lands half a stride ahead; its leg sweeps the step's angle.
                let half_step = 0.25 * land_x;
                let angle = (half_step / leg).clamp(0.0, 0.9).asin();
                let xi = 0.5 * land_x;
                Some((surface.height(xi) + seg.ankle_height_m, leg, angle))
            }
            Surface::Stairs { .. } => None,
        };
        let landing_x = match surface {
            // The heel over the landing tread, up to 3 cm back over its nosing edge, and at least
            // a quarter foot short of its front.
            Surface::Stairs { going, nose0, .. } => Some((
                nose0 + going - 0.03,
                nose0 + 2.0 * going - 0.25 * seg.foot_len_m,
            )),
            Surface::Plane { .. } => None,
        };
        Some(SwingPlan {
            surface,
            hip_to,
            hip_hs,
            intact,
            landing_z,
            landing_x,
            expected: [f64::INFINITY; EXPECTED_SAMPLES + 1],
        })
    }

    /// Fills the expected clearance from the user's reference posture at each swing fraction.
    pub(crate) fn expect(&mut self, seg: &Segments, posture: impl Fn(f64) -> Posture) {
        for i in 0..=EXPECTED_SAMPLES {
            let w = i as f64 / EXPECTED_SAMPLES as f64;
            let [thigh, knee, ankle] = posture(w);
            self.expected[i] = self
                .clearance(&sole(seg, self.hip(w), thigh, knee, ankle))
                .0;
        }
    }

    /// How much the user's normal pelvis motion raises the hip at swing fraction `w` so that the
    /// expected foot path stays `want` clear: the most the expected path falls short of `want`
    /// within [`ANTICIPATION_W`] of `w`.
    pub(crate) fn expected_lift(&self, w: f64, want: f64) -> f64 {
        let n = EXPECTED_SAMPLES as f64;
        let lo = ((w - ANTICIPATION_W).max(0.0) * n).floor() as usize;
        let hi = (((w + ANTICIPATION_W).min(1.0) * n).ceil() as usize).min(EXPECTED_SAMPLES);
        self.expected[lo..=hi]
            .iter()
            .fold(0.0f64, |a, &c| a.max(want - c))
    }

    /// The prescribed hip at swing fraction `w` in [0, 1].
    pub(crate) fn hip(&self, w: f64) -> P2 {
        let x = self.hip_to[0] + w * (self.hip_hs[0] - self.hip_to[0]);
        let lin = self.hip_to[1] + w * (self.hip_hs[1] - self.hip_to[1]);
        let z = match self.intact {
            Some((ankle_z, leg, angle)) => {
                // Over the intact leg: highest at its mid stance, matched to both ends.
                let arc = |w: f64| ankle_z + leg * (angle * (1.0 - 2.0 * w)).cos();
                let (a0, a1) = (arc(0.0), arc(1.0));
                lin + arc(w) - (a0 + w * (a1 - a0))
            }
            None => lin,
        };
        [x, z]
    }

    /// Clearance of `sole` and the surface height at its closest point.
    pub(crate) fn clearance(&self, s: &Sole) -> (f64, f64) {
        self.surface.clearance(s)
    }
}

/// Running sums of one stride, turned into a [`StrideScore`] at its end.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct StrideAcc {
    pub t_start: f64,
    pub mode: Option<Mode>,
    pub buckled: bool,
    pub tripped: bool,
    pub missed_step: bool,
    pub steady: bool,
    pub judged: bool,
    pub min_clear: f64,
    pub ref_min_clear: f64,
    pub hike: f64,
    /// Sum of squared deviations × dt: knee stance, knee swing, ankle stance, ankle swing.
    pub sq: [f64; 4],
    /// Time in stance and in swing.
    pub dt: [f64; 2],
    pub peak_swing: [f64; 2],
    pub peak_stance: [f64; 2],
    pub push_torque: [f64; 2],
    pub push_work: [f64; 2],
}

impl StrideAcc {
    pub(crate) fn start(t: f64, mode: Option<Mode>, steady: bool, judged: bool) -> Self {
        StrideAcc {
            t_start: t,
            mode,
            steady,
            judged,
            min_clear: f64::INFINITY,
            ref_min_clear: f64::INFINITY,
            peak_swing: [f64::NEG_INFINITY; 2],
            peak_stance: [f64::NEG_INFINITY; 2],
            ..Default::default()
        }
    }

    /// One internal step: the joint angles and their references (rad), the ankle torque and
    /// power and their references (per kg), in stance or swing.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn sample(
        &mut self,
        stance: bool,
        h: f64,
        knee: [f64; 2],
        ankle: [f64; 2],
        pf_torque: [f64; 2],
        power: [f64; 2],
    ) {
        let dk = (knee[0] - knee[1]).to_degrees();
        let da = (ankle[0] - ankle[1]).to_degrees();
        let i = usize::from(!stance);
        self.sq[i] += dk * dk * h;
        self.sq[2 + i] += da * da * h;
        self.dt[i] += h;
        let peak = if stance {
            &mut self.peak_stance
        } else {
            &mut self.peak_swing
        };
        peak[0] = peak[0].max(knee[0].to_degrees());
        peak[1] = peak[1].max(knee[1].to_degrees());
        if stance {
            self.push_torque[0] = self.push_torque[0].max(pf_torque[0]);
            self.push_torque[1] = self.push_torque[1].max(pf_torque[1]);
            self.push_work[0] += power[0].max(0.0) * h;
            self.push_work[1] += power[1].max(0.0) * h;
        }
    }

    /// The stride's score, if it was a walking stride.
    pub(crate) fn finish(&self) -> Option<StrideScore> {
        let mode = self.mode?;
        let rms = |i: usize, t: f64| {
            if t > 0.0 {
                (self.sq[i] / t).sqrt()
            } else {
                0.0
            }
        };
        let peak = |p: [f64; 2]| {
            if p[0].is_finite() {
                [p[0] as f32, p[1] as f32]
            } else {
                [0.0; 2]
            }
        };
        Some(StrideScore {
            mode,
            t_start_s: self.t_start,
            buckled: self.buckled,
            tripped: self.tripped,
            missed_step: self.missed_step,
            steady: self.steady,
            clearance_judged: self.judged,
            min_clearance_m: if self.judged {
                self.min_clear as f32
            } else {
                f32::INFINITY
            },
            ref_min_clearance_m: if self.judged {
                self.ref_min_clear as f32
            } else {
                f32::INFINITY
            },
            hike_m: self.hike as f32,
            knee_rms_stance_deg: rms(0, self.dt[0]) as f32,
            knee_rms_swing_deg: rms(1, self.dt[1]) as f32,
            ankle_rms_stance_deg: rms(2, self.dt[0]) as f32,
            ankle_rms_swing_deg: rms(3, self.dt[1]) as f32,
            peak_swing_knee_deg: peak(self.peak_swing),
            peak_stance_knee_deg: peak(self.peak_stance),
            push_torque_nm_per_kg: [self.push_torque[0] as f32, self.push_torque[1] as f32],
            push_work_j_per_kg: [self.push_work[0] as f32, self.push_work[1] as f32],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::subject::SubjectParams;

    #[test]
    fn the_judge_card_names_the_figures_in_this_order() {
        let names: Vec<&str> = Figure::ALL.iter().map(|f| f.name()).collect();
        assert_eq!(names, osl_msgs::JUDGE_FIGURE_NAMES);
    }

    #[test]
    fn a_straight_leg_under_the_hip_reaches_the_floor() {
        let seg = SubjectParams::nominal(0, 80.0, 1.75).segments();
        let s = sole(&seg, [0.0, 0.0], 0.0, 0.0, 0.0);
        let leg = seg.thigh_len_m + seg.shank_len_m + seg.ankle_height_m;
        assert!((s.heel[1] + leg).abs() < 1e-12 && (s.toe[1] + leg).abs() < 1e-12);
        assert!((s.toe[0] - s.heel[0] - seg.foot_len_m).abs() < 1e-12);
        // Knee flexion lifts the foot and moves it back.
        let f = sole(&seg, [0.0, 0.0], 0.0, 1.0, 0.0);
        assert!(f.heel[1] > s.heel[1] + 0.1 && f.heel[0] < -0.2);
    }

    #[test]
    fn stairs_clearance_sees_the_nosing_under_the_sole() {
        let s = Surface::Stairs {
            rise: 0.17,
            going: 0.28,
            nose0: 0.28,
        };
        // A flat sole 5 cm above tread 0 reaching 8 cm past the first nosing, which is 12 cm above
        // it: 8 cm deep (drawn back).
        let sole = Sole {
            heel: [0.1, 0.05],
            toe: [0.36, 0.05],
        };
        let (c, z) = s.clearance(&sole);
        assert!(
            (c + 0.08).abs() < 1e-12 && (z - 0.17).abs() < 1e-12,
            "{c} {z}"
        );
        // A sole tilted up over the nosing, its toe 12 cm past it and above tread 1: the nosing
        // is 3 cm into the sole (rising frees it).
        let tilted = Sole {
            heel: [0.1, 0.05],
            toe: [0.40, 0.20],
        };
        assert!((s.clearance(&tilted).0 + 0.03).abs() < 1e-12);
        let above = Sole {
            heel: [0.1, 0.2],
            toe: [0.36, 0.2],
        };
        assert!((s.clearance(&above).0 - 0.03).abs() < 1e-12);
        // A toe 1 cm into the first riser, 10 cm above tread 0: 1 cm deep, not 7 cm.
        let scuff = Sole {
            heel: [0.03, 0.10],
            toe: [0.29, 0.10],
        };
        assert!((s.clearance(&scuff).0 + 0.01).abs() < 1e-12);
        // Level with tread 0 the way out is up: a heel 2 cm into tread 0 is 2 cm deep.
        let low = Sole {
            heel: [0.0, -0.02],
            toe: [0.2, 0.05],
        };
        assert!((s.clearance(&low).0 + 0.02).abs() < 1e-12);
        // Down stairs a heel 1 cm into tread 0, 2 cm behind its nosing: 1 cm deep (up); a toe
        // below tread 0's top and 1 cm behind its nosing is 1 cm deep (forward, over the edge).
        let down = Surface::Stairs {
            rise: -0.17,
            going: 0.28,
            nose0: 0.28,
        };
        let p = |x: f64, z: f64| {
            down.clearance(&Sole {
                heel: [x, z],
                toe: [x, z],
            })
            .0
        };
        assert!((p(0.26, -0.01) + 0.01).abs() < 1e-12);
        assert!((p(0.27, -0.05) + 0.01).abs() < 1e-12);
        // Past the nosing, above tread 1: the height over tread 1.
        assert!((p(0.30, -0.05) - 0.12).abs() < 1e-12);
        // A sole sloping down from above tread 0 with its toe 3 cm below tread 0's top: as deep
        // 1 mm before its toe crosses the nosing as 1 mm after (no jump at the edge), about the
        // 3 cm the corner is into it.
        let down_sole = |toe_x: f64| {
            down.clearance(&Sole {
                heel: [toe_x - 0.19, 0.17],
                toe: [toe_x, -0.03],
            })
            .0
        };
        let (before, after) = (down_sole(0.279), down_sole(0.281));
        assert!((before - after).abs() < 0.003, "{before} {after}");
        assert!(before < -0.025 && before > -0.035, "{before}");
    }

    #[test]
    fn a_fall_fails_the_scorecard_and_an_empty_push_off_is_not_judged() {
        let b = Bands::default();
        let ok = StrideScore {
            mode: Mode::LevelWalk,
            push_torque_nm_per_kg: [1.0, 1.0],
            push_work_j_per_kg: [0.1, 0.1],
            peak_swing_knee_deg: [60.0, 60.0],
            peak_stance_knee_deg: [15.0, 15.0],
            ..Default::default()
        };
        assert!(ok.walks_well(&b));
        let tripped = StrideScore {
            tripped: true,
            ..ok
        };
        assert!(tripped.fails(Figure::Fall, &b) && !tripped.walks_well(&b));
        let weak = StrideScore {
            push_torque_nm_per_kg: [0.5, 1.0],
            ..ok
        };
        assert!(weak.fails(Figure::PushTorque, &b));
        let none_expected = StrideScore {
            push_torque_nm_per_kg: [0.0, 0.1],
            ..ok
        };
        assert!(!none_expected.fails(Figure::PushTorque, &b));
        let mut card = Scorecard::new(b);
        card.add(&ok);
        card.add(&tripped);
        let m = card.mode(Mode::LevelWalk);
        assert_eq!((m.strides, m.walks_well, m.trips), (2, 1, 1));
        assert_eq!(m.failures[0], 1);
        assert!(!card.passes(Mode::LevelWalk), "a fall fails the mode");
    }

    #[test]
    fn merging_two_runs_scorecards_equals_scoring_all_their_strides_in_one() {
        let b = Bands::default();
        let stride = |i: u32| StrideScore {
            mode: [Mode::LevelWalk, Mode::StairAscent][i as usize % 2],
            steady: !i.is_multiple_of(3),
            tripped: i.is_multiple_of(7),
            clearance_judged: i.is_multiple_of(2),
            min_clearance_m: 0.01 + 0.001 * i as f32,
            hike_m: 0.002 * (i % 5) as f32,
            knee_rms_swing_deg: (i % 11) as f32 * 2.0,
            push_torque_nm_per_kg: [1.0 - 0.04 * (i % 13) as f32, 1.0],
            peak_swing_knee_deg: [60.0, 60.0],
            peak_stance_knee_deg: [15.0, 15.0],
            t_start_s: f64::from(i),
            ..Default::default()
        };
        let (mut all, mut first, mut second) =
            (Scorecard::new(b), Scorecard::new(b), Scorecard::new(b));
        for i in 0..40 {
            all.add(&stride(i));
            if i < 17 { &mut first } else { &mut second }.add(&stride(i));
        }
        let mut merged = Scorecard::new(b);
        merged.merge(&first);
        merged.merge(&second);
        for m in Mode::WALKING {
            let (a, g) = (all.mode(m), merged.mode(m));
            assert_eq!(a.strides, g.strides, "{m:?}");
            assert_eq!(
                (a.trips, a.steady, a.walks_well),
                (g.trips, g.steady, g.walks_well)
            );
            assert_eq!((a.failures, a.counted), (g.failures, g.counted));
            assert_eq!(a.worst, g.worst, "{m:?}");
            assert_eq!(
                (a.min_clearance_m, a.max_hike_m),
                (g.min_clearance_m, g.max_hike_m)
            );
            for i in 0..10 {
                assert!((a.sums[i] - g.sums[i]).abs() < 1e-9);
            }
            assert_eq!(all.passes(m), merged.passes(m));
        }
        assert!(all.mode(Mode::LevelWalk).strides > 0 && all.mode(Mode::LevelWalk).trips > 0);
    }

    #[test]
    fn steady_strides_decide_a_mode_and_a_fall_in_a_transition_still_fails_it() {
        let b = Bands::default();
        let ok = StrideScore {
            mode: Mode::StairAscent,
            steady: true,
            peak_swing_knee_deg: [90.0, 90.0],
            peak_stance_knee_deg: [60.0, 60.0],
            ..Default::default()
        };
        let off_transition = StrideScore {
            steady: false,
            knee_rms_swing_deg: 30.0,
            ..ok
        };
        let mut card = Scorecard::new(b);
        for _ in 0..9 {
            card.add(&ok);
        }
        for _ in 0..6 {
            card.add(&off_transition);
        }
        let m = card.mode(Mode::StairAscent);
        assert_eq!((m.strides, m.walks_well), (15, 9));
        assert_eq!((m.steady, m.steady_walks_well), (9, 9));
        assert!(card.passes(Mode::StairAscent), "{card}");
        // One steady stride out of band in ten is the user's variability; two are not.
        let off_steady = StrideScore {
            knee_rms_swing_deg: 30.0,
            ..ok
        };
        card.add(&off_steady);
        assert!(card.passes(Mode::StairAscent), "9 of 10 steady walk well");
        card.add(&off_steady);
        assert!(!card.passes(Mode::StairAscent), "9 of 11 steady walk well");
        // Only transition strides: nothing decides the mode, so it does not pass.
        let mut only = Scorecard::new(b);
        only.add(&off_transition);
        assert!(!only.passes(Mode::StairAscent));
        // A trip in a transition stride fails the mode.
        let mut card = Scorecard::new(b);
        for _ in 0..20 {
            card.add(&ok);
        }
        card.add(&StrideScore {
            tripped: true,
            ..off_transition
        });
        assert!(!card.passes(Mode::StairAscent));
    }
}
