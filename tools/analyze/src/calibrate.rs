//! `osl-analyze calibrate`: tunes the impedance demonstrator's tables against the gait judge.
//!
//! The judge's scorecard counts strides that walk well, which is flat almost everywhere in the
//! parameters; the calibration minimises a continuous cost instead: per stride, each figure's
//! distance from the inside of its band ([`stride_cost`]), and per fall (buckle, trip, missed
//! step) as much as fifty figures at their band's edge. It walks the demo circuit of the
//! configured user and of other simulated users (sim seeds, each a different person and circuit,
//! and the demonstration dataset's subjects on their own circuits, [`User`]): the tables are
//! tuned for the first user, as a clinician tunes a leg for its wearer, while a fall of any other
//! user costs as much as the wearer's own, so that tables that walk one person well and make the
//! next one fall are not chosen (the other users' figures count with a smaller weight). A dataset
//! subject tuned for stairs or ramps walks only its circuit's segments of those modes: every
//! height and grade the recording has, at a fraction of the walk. One parameter of one mode
//! changes at a time (coordinate descent with shrinking steps, the first round also with double
//! steps), and a change is kept only when the total cost falls. Every candidate table passes
//! [`ImpedanceParams::validate`] before it is walked.

use std::path::Path;

use osl_backends::SimBackend;
use osl_config::{Policy, RtConfig};
use osl_control::impedance::{ConditionScaling, ImpedanceParams, JointImpedance, ModeParams};
use osl_loop::ClosedLoop;
use osl_msgs::Mode;
use osl_sim::{Bands, Figure, StrideScore};

/// The walking modes a table exists for, in report order.
pub const MODES: [Mode; 5] = [
    Mode::LevelWalk,
    Mode::RampAscent,
    Mode::RampDescent,
    Mode::StairAscent,
    Mode::StairDescent,
];

/// Weight of a transition stride's quality cost against a steady stride's: the scorecard's pass
/// share counts steady strides only, but a leg that walks transitions badly is still worse.
const TRANSITION_WEIGHT: f64 = 0.3;
/// Cost of a fall, in units of one figure at its band's edge.
const FALL_COST: f64 = 50.0;
/// A figure costs from this far inside its band (in units of its scale), so that the
/// calibration keeps a margin rather than stopping on the band's edge.
const MARGIN: f64 = 0.3;

/// The unit a figure's excess is measured in: how far outside its band is as bad as another
/// figure that far outside its own (1.5 cm of hiking, 3° of RMS or peak deviation, 10 % of the
/// expected push-off).
fn scale(f: Figure) -> f64 {
    match f {
        Figure::Fall => 1.0,
        Figure::Hike => 0.015,
        Figure::PushTorque | Figure::PushWork => 0.1,
        _ => 3.0,
    }
}

/// The quality cost of one stride that did not fall: 0 when every figure is well inside its
/// band. Falls are counted apart ([`ModeCost::falls`]).
pub fn stride_cost(s: &StrideScore, b: &Bands) -> f64 {
    Figure::ALL
        .iter()
        .filter(|&&f| f != Figure::Fall)
        .map(|&f| {
            let e = f64::from(s.excess(f, b));
            if e.is_finite() {
                (e / scale(f) + MARGIN).max(0.0)
            } else {
                0.0
            }
        })
        .sum()
}

/// One mode's result on the walked users.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ModeCost {
    /// Sum of the quality costs of the strides that did not fall (transition strides weighted by
    /// `TRANSITION_WEIGHT`).
    pub cost: f64,
    /// Steady strides (the ones the scorecard's pass share counts).
    pub strides: u32,
    /// Steady strides that walk well.
    pub walks_well: u32,
    /// Buckles, trips and missed steps.
    pub falls: u32,
}

/// The result of one table on every user, per mode (index of [`MODES`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Evaluation {
    /// Per mode.
    pub modes: [ModeCost; 5],
}

impl Evaluation {
    /// The cost over every mode: the quality costs plus [`FALL_COST`] per fall.
    pub fn total(&self) -> f64 {
        self.modes
            .iter()
            .map(|m| m.cost + FALL_COST * f64::from(m.falls))
            .sum()
    }

    /// `self` with the other users' walks added, their quality costs weighted by `weight` (their
    /// falls at full cost).
    fn with_others(mut self, others: &[Evaluation], weight: f64) -> Evaluation {
        for o in others {
            for (a, b) in self.modes.iter_mut().zip(o.modes) {
                a.cost += weight * b.cost;
                a.falls += b.falls;
            }
        }
        self
    }
}

/// A simulated person the tables are walked on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum User {
    /// The demo user and circuit of a sim seed (the configured user is the config's own seed).
    Demo(u64),
    /// Subject `id` of the demonstration dataset of `seed` (`osl-ml dataset --seed`) on its own
    /// circuit ([`osl_ml::dataset::subject_circuit`]): the people the dataset is recorded from,
    /// with its stair heights and grades.
    Subject {
        /// The dataset's seed.
        seed: u64,
        /// Subject id (1-based).
        id: u8,
    },
}

/// How much of a circuit a user walks per evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Walk {
    /// Simulated seconds of a demo circuit.
    pub seconds: f64,
    /// Walking strides of a dataset subject's circuit.
    pub strides: u32,
}

/// Walks `user` with the impedance demonstrator of `cfg` for `len` of its circuit; a dataset
/// subject walks only the part of it with `modes`' conditions
/// ([`osl_ml::dataset::subject_circuit_of`]: all of it when level walking is among them).
fn walk(
    cfg: &RtConfig,
    file: &Path,
    user: User,
    len: Walk,
    modes: &[Mode],
) -> anyhow::Result<Evaluation> {
    let (c, backend, strides) = match user {
        User::Demo(seed) => {
            let mut c = cfg.clone();
            if let Some(sim) = c.sim.as_mut() {
                sim.seed = seed;
            }
            let b = SimBackend::from_config(&c)?;
            (c, b, None)
        }
        User::Subject { seed, id } => {
            let subject = osl_sim::SubjectParams::sample(seed, id);
            let (circuit, planned) =
                osl_ml::dataset::subject_circuit_of(seed, id, len.strides, modes);
            let c = osl_loop::config_for(cfg, &subject);
            let b = SimBackend::for_subject(&c, subject, circuit)?;
            (c, b, Some(planned.min(len.strides)))
        }
    };
    let mut lp = ClosedLoop::new(
        &c,
        backend,
        osl_policy::make_policy(&c, file, Policy::Impedance)?,
        None,
    );
    lp.set_armed(true);
    let mut ev = Evaluation::default();
    let mut last = None;
    let n = match strides {
        None => (len.seconds / (c.period_ns() as f64 * 1e-9)) as u64,
        Some(s) => osl_ml::dataset::max_samples(s),
    };
    for _ in 0..n {
        lp.decide();
        // Done when the planned strides are walked, fallen ones included (a fallen stride is
        // not a completed one).
        if let Some(s) = strides {
            let st = lp.backend().simulator().stats();
            let fallen: u32 = Mode::WALKING
                .iter()
                .map(|m| st.falls_per_mode[*m as usize])
                .sum();
            if osl_ml::dataset::walking(&st) + fallen >= s {
                break;
            }
        }
        let sim = lp.backend().simulator();
        let Some(s) = sim.last_stride_score() else {
            continue;
        };
        if last == Some(s.t_start_s) {
            continue;
        }
        last = Some(s.t_start_s);
        let Some(i) = MODES.iter().position(|&m| m == s.mode) else {
            continue;
        };
        let b = sim.scorecard().bands;
        let m = &mut ev.modes[i];
        if s.steady {
            m.strides += 1;
            m.walks_well += u32::from(s.walks_well(&b));
        }
        if s.buckled || s.tripped || s.missed_step {
            m.falls += 1;
        } else {
            let w = if s.steady { 1.0 } else { TRANSITION_WEIGHT };
            m.cost += w * stride_cost(s, &b);
        }
    }
    Ok(ev)
}

/// Walks every user (on up to `threads` threads) for tuning `modes`; one evaluation per user,
/// in order.
pub fn evaluate(
    cfg: &RtConfig,
    file: &Path,
    users: &[User],
    len: Walk,
    threads: usize,
    modes: &[Mode],
) -> anyhow::Result<Vec<Evaluation>> {
    par_map(users, threads, |&user| walk(cfg, file, user, len, modes))
}

/// `f` of every item, on up to `threads` scoped threads (contiguous chunks), in `items` order;
/// the first error, if any.
fn par_map<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    f: impl Fn(&T) -> anyhow::Result<R> + Sync,
) -> anyhow::Result<Vec<R>> {
    let chunk = items.len().div_ceil(threads.max(1)).max(1);
    let f = &f;
    let results: Vec<anyhow::Result<R>> = std::thread::scope(|s| {
        let handles: Vec<_> = items
            .chunks(chunk)
            .map(|part| s.spawn(move || part.iter().map(f).collect::<Vec<_>>()))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("worker thread"))
            .collect()
    });
    results.into_iter().collect()
}

/// What one parameter of a table is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    /// A stiffness or damping: changed by a factor.
    Gain,
    /// An angle: changed by degrees.
    Angle,
}

/// Number of parameters of one mode's table.
const PARAMS: usize = 25;

/// Parameter `i` of a table: its name, kind and a mutable reference.
fn param(m: &mut ModeParams, i: usize) -> (String, Kind, &mut f32) {
    if i == PARAMS - 1 {
        return (
            "late_stance_ankle_deg".into(),
            Kind::Angle,
            &mut m.late_stance_ankle_deg,
        );
    }
    let (state, sp) = match i / 6 {
        0 => ("early_stance", &mut m.early_stance),
        1 => ("late_stance", &mut m.late_stance),
        2 => ("swing_flexion", &mut m.swing_flexion),
        _ => ("swing_extension", &mut m.swing_extension),
    };
    let (joint, ji) = if i % 6 < 3 {
        ("knee", &mut sp.knee)
    } else {
        ("ankle", &mut sp.ankle)
    };
    let (field, kind, v) = match i % 3 {
        0 => ("k", Kind::Gain, &mut ji.k),
        1 => ("b", Kind::Gain, &mut ji.b),
        _ => ("theta_eq_deg", Kind::Angle, &mut ji.theta_eq_deg),
    };
    (format!("{state}.{joint}.{field}"), kind, v)
}

/// What `osl-analyze calibrate` does.
#[derive(Debug, Clone)]
pub struct CalibrateOptions {
    /// Modes whose tables are tuned.
    pub modes: Vec<Mode>,
    /// The users walked; the tables are tuned for the first, the others' falls count in full.
    pub users: Vec<User>,
    /// How much each user walks per evaluation.
    pub walk: Walk,
    /// Rounds over every parameter; the steps shrink by a quarter each round.
    pub rounds: usize,
    /// Weight of the other users' quality costs against the first user's (their falls count
    /// in full).
    pub others_weight: f64,
    /// Worker threads.
    pub threads: usize,
    /// Per subject ([`calibrate_each`]) with tables of its own to start from: also tune from
    /// the config's tables of `modes` and keep whichever ends at the lower cost (a second start:
    /// coordinate descent stops in the nearest minimum, and a subject's tables can sit in one
    /// that still falls).
    pub also_from_config: bool,
}

/// The calibration's outcome.
#[derive(Debug, Clone)]
pub struct Calibration {
    /// The tuned tables (the config's own for the modes not tuned).
    pub params: ImpedanceParams,
    /// The config's tables, one evaluation per user (`users` order).
    pub before: Vec<Evaluation>,
    /// The tuned tables on the same users.
    pub after: Vec<Evaluation>,
    /// The calibration cost of the config's tables.
    pub cost_before: f64,
    /// The calibration cost of the tuned tables.
    pub cost_after: f64,
    /// Evaluations walked.
    pub evaluations: usize,
}

/// Tunes `cfg`'s impedance tables of `o.modes`; `progress(done, total, cost)` after each
/// parameter.
pub fn calibrate(
    cfg: &RtConfig,
    file: &Path,
    o: &CalibrateOptions,
    progress: &mut dyn FnMut(usize, usize, f64),
) -> anyhow::Result<Calibration> {
    anyhow::ensure!(!o.users.is_empty(), "calibrate: no user to walk");
    let eval = |p: &ImpedanceParams| {
        let mut c = cfg.clone();
        c.impedance = p.clone();
        evaluate(&c, file, &o.users, o.walk, o.threads, &o.modes)
    };
    let cost = |e: &[Evaluation]| e[0].with_others(&e[1..], o.others_weight).total();
    let mut best = cfg.impedance.clone();
    let before = eval(&best)?;
    let mut cur = before.clone();
    let mut evaluations = 1;
    let total = o.rounds * o.modes.len() * PARAMS;
    let mut done = 0;
    for round in 0..o.rounds {
        let shrink = 0.75f32.powi(round as i32);
        // The first round also tries steps twice as long (a gain squared): a fall is a cliff,
        // and the table that clears it can lie beyond the first short step's flat cost.
        let lengths: &[f32] = if round == 0 { &[2.0, 1.0] } else { &[1.0] };
        for &mode in &o.modes {
            for i in 0..PARAMS {
                for (sign, &len) in [-1.0f32, 1.0]
                    .into_iter()
                    .flat_map(|s| lengths.iter().map(move |l| (s, l)))
                {
                    let mut p = best.clone();
                    let (_, kind, v) = param(p.for_mode_mut(mode), i);
                    *v = match kind {
                        Kind::Angle => *v + sign * 4.0 * shrink * len,
                        Kind::Gain => {
                            let f = (1.0 + 0.4 * shrink).powf(len);
                            if sign > 0.0 { *v * f } else { *v / f }
                        }
                    };
                    if p.validate().is_err() {
                        continue;
                    }
                    let e = eval(&p)?;
                    evaluations += 1;
                    if cost(&e) < cost(&cur) - 1e-6 {
                        cur = e;
                        best = p;
                    }
                }
                done += 1;
                progress(done, total, cost(&cur));
            }
        }
    }
    Ok(Calibration {
        params: best,
        cost_before: cost(&before),
        cost_after: cost(&cur),
        before,
        after: cur,
        evaluations,
    })
}

/// Tunes a table of its own for each dataset subject in `ids` (of dataset seed `seed`), as a
/// clinician tunes the leg for each person: `o`'s modes, walk and rounds, with the subject as the
/// only user (`o.users` is not used), on up to `o.threads` threads, each from its tables in
/// `start` (from `cfg`'s where it has none). `progress(done, total)` counts parameters over every
/// subject. One calibration per subject, in `ids` order.
pub fn calibrate_each(
    cfg: &RtConfig,
    file: &Path,
    seed: u64,
    ids: &[u8],
    start: &std::collections::BTreeMap<u8, ImpedanceParams>,
    o: &CalibrateOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> anyhow::Result<Vec<(u8, Calibration)>> {
    anyhow::ensure!(!ids.is_empty(), "calibrate: no subject to tune for");
    let per = o.rounds * o.modes.len() * PARAMS;
    let starts = |id: &u8| 1 + usize::from(o.also_from_config && start.contains_key(id));
    let total = per * ids.iter().map(starts).sum::<usize>();
    let done = std::sync::atomic::AtomicUsize::new(0);
    par_map(ids, o.threads, |&id| {
        let one = CalibrateOptions {
            users: vec![User::Subject { seed, id }],
            threads: 1,
            ..o.clone()
        };
        // From the subject's own tables where given, tuned as it will walk: with the subject's
        // own condition scaling.
        let base = cfg;
        let mut cfg = cfg.clone();
        if let Some(t) = start.get(&id) {
            cfg.impedance = t.clone();
        }
        let subject = osl_sim::SubjectParams::sample(seed, id);
        cfg.impedance.ramp_ascent.scaling = subject_scaling(&cfg.impedance, &subject);
        let mut tick = |_: usize, _: usize, _: f64| {
            let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            progress(d + 1, total);
        };
        let mut c = calibrate(&cfg, file, &one, &mut tick)?;
        if starts(&id) == 2 {
            // The second start: the subject's tables with the tuned modes' reset to the config's
            // (each mode's own condition scaling included, the subject's ramp slope again).
            let mut alt = cfg.clone();
            for &m in &o.modes {
                *alt.impedance.for_mode_mut(m) = *base.impedance.for_mode(m);
            }
            alt.impedance.ramp_ascent.scaling = subject_scaling(&alt.impedance, &subject);
            let c2 = calibrate(&alt, file, &one, &mut tick)?;
            if c2.cost_after < c.cost_after {
                // Reported against the subject's own tables as they were.
                c = Calibration {
                    before: c.before,
                    cost_before: c.cost_before,
                    evaluations: c.evaluations + c2.evaluations,
                    ..c2
                };
            } else {
                c.evaluations += c2.evaluations;
            }
        }
        Ok((id, c))
    })
}

/// The line a subject file's condition scaling starts at; everything from it on is what
/// [`with_subject_scaling`] rewrites.
pub const SCALING_MARK: &str = "# Condition scaling";

/// Subject `s`'s condition scaling: on ramps the knee lands as flexed as this person needs,
/// `s.preflexion_deg_per_deg` more degrees per degree of grade at the end of swing (the
/// clinician matches the leg to the wearer; the population's spread of that need is
/// [`osl_sim::SubjectParams::sample`]'s, docs/training.md). Reference, range and every other
/// slope are the base's `[impedance.ramp_ascent.scaling]`; `None` where it has none.
pub fn subject_scaling(
    base: &ImpedanceParams,
    s: &osl_sim::SubjectParams,
) -> Option<ConditionScaling> {
    let mut sc = base.ramp_ascent.scaling?;
    let g = round3(s.preflexion_deg_per_deg);
    sc.swing_extension.knee.theta_eq_deg = g;
    Some(sc)
}

/// [`subject_scaling`] as rt-config TOML, from [`SCALING_MARK`] on (empty without one).
pub fn subject_scaling_toml(base: &ImpedanceParams, s: &osl_sim::SubjectParams) -> String {
    let Some(sc) = subject_scaling(base, s) else {
        return String::new();
    };
    format!(
        "{SCALING_MARK}: subject {}'s knee flexion at landing on ramps, deg per deg of grade \
         (osl_sim::SubjectParams::preflexion_deg_per_deg)\n\
         [impedance.ramp_ascent.scaling]\nreference = {}\nrange = [{}, {}]\n\
         swing_extension.knee = {{ theta_eq_deg = {} }}\n",
        s.id, sc.reference, sc.range[0], sc.range[1], sc.swing_extension.knee.theta_eq_deg
    )
}

/// `text` (a subject file) with its condition scaling replaced by `scaling` (appended where it
/// had none).
pub fn with_subject_scaling(text: &str, scaling: &str) -> String {
    let head = match text.find(SCALING_MARK) {
        Some(i) => &text[..i],
        None => text,
    };
    format!(
        "{}

{scaling}",
        head.trim_end()
    )
}

/// The `[impedance.<mode>]` tables of `modes` in rt-config's own layout.
pub fn tables_toml(p: &ImpedanceParams, modes: &[Mode]) -> String {
    let mut s = String::new();
    for &mode in modes {
        let name = ImpedanceParams::key(mode);
        let m = p.for_mode(mode);
        s += &format!(
            "[impedance.{name}]\nlate_stance_ankle_deg = {}\n",
            round3(m.late_stance_ankle_deg)
        );
        if m.late_stance_load_gain != 0.0 {
            s += &format!(
                "late_stance_load_gain = {}\n",
                round3(m.late_stance_load_gain)
            );
        }
        for (state, sp) in [
            ("early_stance", &m.early_stance),
            ("late_stance", &m.late_stance),
            ("swing_flexion", &m.swing_flexion),
            ("swing_extension", &m.swing_extension),
        ] {
            for (joint, ji) in [("knee", &sp.knee), ("ankle", &sp.ankle)] {
                s += &format!("{state}.{joint} = {}\n", inline(ji));
            }
        }
        s += "\n";
    }
    s
}

fn round3(v: f32) -> f32 {
    let m = 10f32.powi(3 - v.abs().max(1e-6).log10().ceil() as i32);
    (v * m).round() / m
}

fn inline(j: &JointImpedance) -> String {
    format!(
        "{{ k = {}, b = {}, theta_eq_deg = {} }}",
        round3(j.k),
        round3(j.b),
        round3(j.theta_eq_deg)
    )
}

/// A line per mode: steady strides, how many walk well, and falls (in any stride) of the first
/// user and of the others.
pub fn summary(e: &[Evaluation]) -> String {
    let mut s =
        String::from("mode  user: steady  walk well  falls   others: steady  walk well  falls\n");
    for (i, m) in MODES.iter().enumerate() {
        let u = e.first().map(|e| e.modes[i]).unwrap_or_default();
        let o = e.iter().skip(1).fold(ModeCost::default(), |a, e| ModeCost {
            cost: a.cost + e.modes[i].cost,
            strides: a.strides + e.modes[i].strides,
            walks_well: a.walks_well + e.modes[i].walks_well,
            falls: a.falls + e.modes[i].falls,
        });
        s += &format!(
            "{:<4}  {:>12}  {:>9}  {:>5}   {:>14}  {:>9}  {:>5}\n",
            m.abbrev(),
            u.strides,
            u.walks_well,
            u.falls,
            o.strides,
            o.walks_well,
            o.falls
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_subjects_scaling_is_their_landing_need_and_replaces_the_old_one() {
        let base = ImpedanceParams::default();
        let mut s = osl_sim::SubjectParams::sample(1, 5);
        s.preflexion_deg_per_deg = 4.12;
        let sc = subject_scaling(&base, &s).expect("the defaults scale ramp ascent");
        assert_eq!(sc.swing_extension.knee.theta_eq_deg, 4.12);
        assert_eq!(
            sc.reference,
            base.ramp_ascent.scaling.map(|b| b.reference).unwrap_or(0.0)
        );
        let toml = subject_scaling_toml(&base, &s);
        assert!(
            toml.starts_with(SCALING_MARK) && toml.contains("theta_eq_deg = 4.12"),
            "{toml}"
        );
        // Appended where there was none; replaced (not added twice) where there was one.
        let file =
            "extends = \"../sim.toml\"\n\n[impedance.ramp_ascent]\nlate_stance_ankle_deg = 9\n";
        let once = with_subject_scaling(file, &toml);
        assert!(once.starts_with(file.trim_end()) && once.ends_with(&toml));
        s.preflexion_deg_per_deg = 2.5;
        let twice = with_subject_scaling(&once, &subject_scaling_toml(&base, &s));
        assert_eq!(twice.matches(SCALING_MARK).count(), 1);
        assert!(twice.contains("theta_eq_deg = 2.5") && !twice.contains("4.12"));
        // Without a base scaling there is nothing to scale a subject's from.
        let mut flat = base.clone();
        flat.ramp_ascent.scaling = None;
        assert_eq!(subject_scaling(&flat, &s), None);
        assert_eq!(subject_scaling_toml(&flat, &s), "");
    }

    #[test]
    fn every_parameter_of_a_table_is_reached_once() {
        let mut m = ImpedanceParams::default().level_walk;
        let names: std::collections::BTreeSet<String> =
            (0..PARAMS).map(|i| param(&mut m, i).0).collect();
        assert_eq!(names.len(), PARAMS);
        for i in 0..PARAMS {
            *param(&mut m, i).2 = i as f32 + 0.5;
        }
        assert_eq!(m.swing_extension.ankle.theta_eq_deg, 23.5);
        assert_eq!(m.early_stance.knee.k, 0.5);
        assert_eq!(m.late_stance_ankle_deg, 24.5);
    }

    #[test]
    fn a_stride_well_inside_every_band_costs_nothing_and_a_fall_costs_fifty() {
        let b = Bands::default();
        let good = StrideScore {
            mode: Mode::LevelWalk,
            ..StrideScore::default()
        };
        assert_eq!(stride_cost(&good, &b), 0.0, "{good:?}");
        let fell = Evaluation {
            modes: [ModeCost {
                falls: 1,
                ..ModeCost::default()
            }; 5],
        };
        assert_eq!(fell.total(), 5.0 * FALL_COST);
        let off = StrideScore {
            knee_rms_swing_deg: b.knee_rms_swing_deg + 3.0,
            ..good
        };
        let c = stride_cost(&off, &b);
        assert!((c - (1.0 + MARGIN)).abs() < 1e-6, "{c}");
    }

    #[test]
    fn tables_read_back_as_the_config_layout() {
        let p = ImpedanceParams::default();
        let text = tables_toml(&p, &[Mode::LevelWalk, Mode::StairAscent]);
        let v: toml::Table = toml::from_str(&text).expect("toml");
        let lw: ModeParams = v["impedance"]["level_walk"]
            .clone()
            .try_into()
            .expect("level_walk");
        let close = |a: f32, b: f32| (a - b).abs() <= 1e-3 * b.abs().max(1.0);
        assert!(close(
            lw.swing_flexion.knee.k,
            p.level_walk.swing_flexion.knee.k
        ));
        assert!(close(
            lw.late_stance.ankle.theta_eq_deg,
            p.level_walk.late_stance.ankle.theta_eq_deg
        ));
        assert!(v["impedance"].get("stair_ascent").is_some());
    }
}
