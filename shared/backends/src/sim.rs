//! `--backend sim`: the simulated user and leg, stepped in real time by hwio's clock or as fast
//! as the in-process loop runs.

use osl_config::{RtConfig, SimCfg};
use osl_msgs::{JointCommand, JudgeCard, Mode, ModeJudge, SensorFrame};
use osl_sim::{Circuit, SimConfig, Simulator, SubjectParams};

use osl_cycle::Backend;

/// `[sim]`, or why the simulated leg cannot run without it.
fn sim_cfg(cfg: &RtConfig) -> anyhow::Result<&SimCfg> {
    cfg.sim
        .as_ref()
        .ok_or_else(|| anyhow::anyhow!("the simulated leg needs a [sim] table in the config"))
}

/// `sc` with the configured sensor noise and actuator torque limits.
fn with_plant(cfg: &RtConfig, sim: &SimCfg, mut sc: SimConfig) -> SimConfig {
    sim.apply(&mut sc);
    sc.torque_limit_nm = [
        cfg.limits.knee.torque_nm as f32,
        cfg.limits.ankle.torque_nm as f32,
    ];
    sc
}

/// The simulator as an hwio backend. Cloning it forks the simulated world (user, leg, circuit,
/// noise generator) at its current instant, for counterfactual rollouts.
#[derive(Clone)]
pub struct SimBackend {
    sim: Simulator,
}

impl SimBackend {
    /// The demo circuit with the configured seed, user and actuator torque limits; or, when
    /// `[sim] participant` and `condition` are set, that protocol participant walking that
    /// condition once (the same simulator `osl-analyze paper` builds in-process).
    pub fn from_config(cfg: &RtConfig) -> anyhow::Result<Self> {
        let sim = sim_cfg(cfg)?;
        match sim.protocol() {
            Some((p, c)) => Self::for_subject(cfg, p.subject, c.circuit()),
            None => {
                let mut sc = SimConfig::demo(sim.seed);
                sc.subject.mass_kg = cfg.user.body_mass_kg as f32;
                sc.subject.height_m = cfg.user.height_m as f32;
                Ok(Self::new(with_plant(cfg, sim, sc)))
            }
        }
    }

    /// `subject` walking `circuit` with the configured seed, sensor noise and actuator torque
    /// limits.
    pub fn for_subject(
        cfg: &RtConfig,
        subject: SubjectParams,
        circuit: Circuit,
    ) -> anyhow::Result<Self> {
        let sim = sim_cfg(cfg)?;
        Ok(Self::new(with_plant(
            cfg,
            sim,
            SimConfig::new(sim.seed, subject, circuit),
        )))
    }

    /// The simulator of `sc` as it is.
    pub fn new(sc: SimConfig) -> Self {
        SimBackend {
            sim: Simulator::new(sc),
        }
    }
}

impl SimBackend {
    /// The simulator, for in-process evaluation (truth, reference, statistics).
    pub fn simulator(&self) -> &Simulator {
        &self.sim
    }
}

impl Backend for SimBackend {
    fn sense(&mut self, frame: &mut SensorFrame) {
        self.sim.sense(frame);
    }

    fn actuate(&mut self, knee: &JointCommand, ankle: &JointCommand, dt_s: f32) {
        self.sim.step(knee, ankle, dt_s);
    }

    fn is_simulated(&self) -> bool {
        true
    }

    fn report(&self) -> serde_json::Value {
        let s = self.sim.stats();
        let mut strides = serde_json::Map::new();
        for m in Mode::WALKING {
            strides.insert(
                m.abbrev().to_string(),
                serde_json::json!(s.strides[m as usize]),
            );
        }
        serde_json::json!({
            "kind": "sim",
            "sim_time_s": self.sim.time_s(),
            "falls": s.falls,
            "buckles": s.buckles,
            "trips": s.trips,
            "missed_steps": s.missed_steps,
            "strides": strides,
            "scorecard": scorecard_json(self.sim.scorecard()),
        })
    }

    fn judge(&self, card: &mut JudgeCard) -> bool {
        let sc = self.sim.scorecard();
        card.sim_time_s = self.sim.time_s();
        for (out, m) in card.modes.iter_mut().zip(Mode::WALKING) {
            let s = sc.mode(m);
            let top = (0..s.failures.len())
                .filter(|&i| s.failures[i] > 0)
                .max_by_key(|&i| s.failures[i]);
            *out = ModeJudge {
                strides: s.strides,
                steady: s.steady,
                steady_walks_well: s.steady_walks_well,
                buckles: s.buckles,
                trips: s.trips,
                missed_steps: s.missed_steps,
                top_failure: top.map_or(0, |i| i as u8 + 1),
                passes: u8::from(sc.passes(m)),
                _reserved: [0; 2],
            };
        }
        true
    }
}

/// A finite figure as JSON (infinities and NaN, figures not judged, as null).
fn finite(v: f64) -> serde_json::Value {
    if v.is_finite() {
        serde_json::json!((v * 1e4).round() / 1e4)
    } else {
        serde_json::Value::Null
    }
}

/// The gait scorecard per walking mode, as the run summary and the reports carry it: strides,
/// how many walk well, the steady strides and how many of those walk well (they decide the mode),
/// whether the mode passes, falls by kind, the smallest clearance and largest
/// hip hike, and per figure the strides out of band, the mean and the worst stride (its excess
/// over the band and its heel-strike time).
pub fn scorecard_json(card: &osl_sim::Scorecard) -> serde_json::Value {
    let mut modes = serde_json::Map::new();
    for m in Mode::WALKING {
        let ms = card.mode(m);
        let mut figures = serde_json::Map::new();
        for (i, f) in osl_sim::Figure::ALL.iter().enumerate() {
            let (excess, t) = ms.worst[i];
            figures.insert(
                f.name().into(),
                serde_json::json!({
                    "out_of_band": ms.failures[i],
                    "mean": ms.mean(*f).map_or(serde_json::Value::Null, finite),
                    "worst_excess": finite(f64::from(excess)),
                    "worst_t_s": if excess.is_finite() { finite(t) } else { serde_json::Value::Null },
                }),
            );
        }
        modes.insert(
            m.abbrev().into(),
            serde_json::json!({
                "strides": ms.strides,
                "walks_well": ms.walks_well,
                "steady": ms.steady,
                "steady_walks_well": ms.steady_walks_well,
                "passes": card.passes(m),
                "buckles": ms.buckles,
                "trips": ms.trips,
                "missed_steps": ms.missed_steps,
                "clearance_judged": ms.clearance_judged,
                "min_clearance_m": finite(f64::from(ms.min_clearance_m)),
                "max_hike_m": finite(f64::from(ms.max_hike_m)),
                "figures": figures,
            }),
        );
    }
    serde_json::Value::Object(modes)
}
