//! The paper's mixed-model statistics on the stride metrics: slopes, mode contrasts, falls.

use std::collections::BTreeMap;

use osl_msgs::Mode;
use osl_sim::protocol::{Condition, RAMP_SPEED_MPS};
use osl_stats::Effect;

use super::results::{Fit, Results, SideBySide};
use crate::protocol::{StrideMetrics, Trial};

/// The LW speed whose strides the ramp contrasts use ("LW restricted to 0.4 m/s").
pub(super) const CONTRAST_LW_SPEED: f32 = RAMP_SPEED_MPS;

/// One observation for a model: outcome, predictor or group, subject.
struct Obs {
    y: Vec<f64>,
    x: Vec<f64>,
    b: Vec<bool>,
    s: Vec<u32>,
}

impl Obs {
    fn new() -> Self {
        Obs {
            y: vec![],
            x: vec![],
            b: vec![],
            s: vec![],
        }
    }
    fn push(&mut self, y: f32, x: f32, b: bool, s: u32) {
        if y.is_finite() {
            self.y.push(f64::from(y));
            self.x.push(f64::from(x));
            self.b.push(b);
            self.s.push(s);
        }
    }
}

fn strides_of<'a>(
    trials: &'a [Trial],
    keep: &'a dyn Fn(&Trial) -> bool,
    mode: Mode,
) -> impl Iterator<Item = (&'a Trial, &'a StrideMetrics)> + 'a {
    trials.iter().filter(move |t| keep(t)).flat_map(move |t| {
        t.strides
            .iter()
            .filter(move |s| s.mode == mode)
            .map(move |s| (t, s))
    })
}

fn slope_obs(
    trials: &[Trial],
    keep: &dyn Fn(&Trial) -> bool,
    mode: Mode,
    y: fn(&StrideMetrics) -> f32,
) -> Obs {
    let mut o = Obs::new();
    for (t, s) in strides_of(trials, keep, mode) {
        let x = match t.condition {
            Condition::Level(v) => v,
            Condition::RampAscent(g) | Condition::RampDescent(g) => g,
            Condition::Stairs { .. } => continue,
        };
        o.push(y(s), x, false, t.walker.index);
    }
    o
}

fn contrast_obs(
    trials: &[Trial],
    keep: &dyn Fn(&Trial) -> bool,
    mode_b: Mode,
    y: fn(&StrideMetrics) -> f32,
) -> Obs {
    let mut o = Obs::new();
    let lw = |t: &Trial| keep(t) && t.condition == Condition::Level(CONTRAST_LW_SPEED);
    for (t, s) in strides_of(trials, &lw, Mode::LevelWalk) {
        o.push(y(s), 0.0, false, t.walker.index);
    }
    let b = |t: &Trial| keep(t) && t.condition.mode() == mode_b;
    for (t, s) in strides_of(trials, &b, mode_b) {
        o.push(y(s), 0.0, true, t.walker.index);
    }
    o
}

fn note_err(
    notes: &mut Vec<String>,
    what: &str,
    r: Result<Effect, osl_stats::StatsError>,
) -> Option<Fit> {
    match r {
        Ok(e) => Some(e.into()),
        Err(e) => {
            notes.push(format!("{what}: {e}"));
            None
        }
    }
}

/// Slope fits on training, deployed and deployed without the atypical participant. With
/// `gate_on_training`, the deployed fits run only where training shows the effect (p < 0.05), as
/// in the paper.
fn slopes(
    training: &[Trial],
    deployed: &[Trial],
    mode: Mode,
    y: fn(&StrideMetrics) -> f32,
    gate_on_training: bool,
    deployed_too: bool,
) -> SideBySide {
    let all = |_: &Trial| true;
    let typical = |t: &Trial| !t.walker.atypical;
    let mut r = SideBySide::default();
    let fit = |trials: &[Trial], keep: &dyn Fn(&Trial) -> bool| {
        let o = slope_obs(trials, keep, mode, y);
        osl_stats::slope(&o.y, &o.x, &o.s)
    };
    r.training = note_err(&mut r.notes, "training", fit(training, &all));
    if !deployed_too {
        return r;
    }
    if gate_on_training && !r.training.as_ref().is_some_and(|f| f.p < 0.05) {
        r.notes.push(
            "deployed test omitted: the training data show no significant effect (as in the paper)"
                .into(),
        );
        return r;
    }
    r.deployed = note_err(&mut r.notes, "deployed", fit(deployed, &all));
    r.deployed_excl_atypical = note_err(
        &mut r.notes,
        "deployed_excl_atypical",
        fit(deployed, &typical),
    );
    r
}

fn contrasts(
    training: &[Trial],
    deployed: &[Trial],
    mode_b: Mode,
    y: fn(&StrideMetrics) -> f32,
) -> SideBySide {
    let all = |_: &Trial| true;
    let typical = |t: &Trial| !t.walker.atypical;
    let mut r = SideBySide::default();
    let fit = |trials: &[Trial], keep: &dyn Fn(&Trial) -> bool| {
        let o = contrast_obs(trials, keep, mode_b, y);
        osl_stats::contrast(&o.y, &o.b, &o.s)
    };
    r.training = note_err(&mut r.notes, "training", fit(training, &all));
    r.deployed = note_err(&mut r.notes, "deployed", fit(deployed, &all));
    r.deployed_excl_atypical = note_err(
        &mut r.notes,
        "deployed_excl_atypical",
        fit(deployed, &typical),
    );
    r
}

/// The gait scorecard of a cohort's trials (`Null` without trials), each figure's worst stride
/// named by participant, condition and heel-strike time.
pub fn cohort_scorecard(trials: &[Trial]) -> serde_json::Value {
    let Some(first) = trials.first() else {
        return serde_json::Value::Null;
    };
    let mut card = osl_sim::Scorecard::new(first.run.scorecard.bands);
    let mut worst: [[(f32, String); 10]; 7] =
        std::array::from_fn(|_| std::array::from_fn(|_| (f32::NEG_INFINITY, String::new())));
    for t in trials {
        card.merge(&t.run.scorecard);
        for m in Mode::WALKING {
            let ms = t.run.scorecard.mode(m);
            for (w, &(e, at)) in worst[m as usize].iter_mut().zip(&ms.worst) {
                if ms.strides > 0 && e > w.0 {
                    *w = (
                        e,
                        format!("{} {} at {at:.1} s", t.walker.name, t.condition.name()),
                    );
                }
            }
        }
    }
    let mut v = osl_backends::sim::scorecard_json(&card);
    for m in Mode::WALKING {
        for (f, (_, at)) in osl_sim::Figure::ALL.iter().zip(&worst[m as usize]) {
            if !at.is_empty() {
                v[m.abbrev()]["figures"][f.name()]["worst_stride"] = at.clone().into();
            }
        }
    }
    v
}

/// Every model of the paper's statistical analysis.
pub fn statistics(training: &[Trial], deployed: &[Trial]) -> Results {
    let ankle = |s: &StrideMetrics| s.peak_ankle_nm_per_kg;
    let preflex = |s: &StrideMetrics| s.preflexion_deg;
    let knee = |s: &StrideMetrics| s.peak_knee_resist_nm_per_kg;
    let count = |trials: &[Trial]| {
        let mut falls = BTreeMap::new();
        let mut strides = BTreeMap::new();
        for t in trials {
            for m in Mode::WALKING {
                *falls.entry(m.abbrev().to_string()).or_insert(0) +=
                    t.run.stats.falls_per_mode[m as usize];
                *strides.entry(m.abbrev().to_string()).or_insert(0) +=
                    t.strides.iter().filter(|s| s.mode == m).count();
            }
        }
        (falls, strides)
    };
    let (tf, ts) = count(training);
    let (df, ds) = count(deployed);
    let by_condition = |trials: &[Trial]| {
        let mut m: BTreeMap<String, u32> = BTreeMap::new();
        for t in trials.iter().filter(|t| t.run.stats.falls > 0) {
            *m.entry(t.condition.name()).or_insert(0) += t.run.stats.falls;
        }
        m
    };
    let by_participant = |trials: &[Trial]| {
        let mut m: BTreeMap<String, BTreeMap<String, u32>> = BTreeMap::new();
        for t in trials.iter().filter(|t| t.run.stats.falls > 0) {
            *m.entry(t.walker.name.to_string())
                .or_default()
                .entry(t.condition.name())
                .or_insert(0) += t.run.stats.falls;
        }
        m
    };
    Results {
        schema: "osl-paper/1",
        lw_speed_slope: slopes(training, deployed, Mode::LevelWalk, ankle, false, true),
        ra_grade_slope: slopes(training, deployed, Mode::RampAscent, preflex, true, true),
        rd_grade_slope: slopes(training, deployed, Mode::RampDescent, knee, true, true),
        rd_minus_lw_knee: contrasts(training, deployed, Mode::RampDescent, knee),
        ra_minus_lw_preflex: contrasts(training, deployed, Mode::RampAscent, preflex),
        ig: None,
        my_zeroing_drop: None,
        my_replay_bit_identical: false,
        falls: BTreeMap::from([("training".into(), tf), ("deployed".into(), df)]),
        strides: BTreeMap::from([("training".into(), ts), ("deployed".into(), ds)]),
        falls_by_condition: BTreeMap::from([
            ("training".into(), by_condition(training)),
            ("deployed".into(), by_condition(deployed)),
        ]),
        scorecard: BTreeMap::from([
            ("training".into(), cohort_scorecard(training)),
            ("deployed".into(), cohort_scorecard(deployed)),
        ]),
        falls_by_participant: BTreeMap::from([
            ("training".into(), by_participant(training)),
            ("deployed".into(), by_participant(deployed)),
        ]),
    }
}

/// Mean of a slice (NaN when empty).
pub fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}
