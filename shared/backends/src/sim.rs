//! `--backend sim`: the simulated user and leg, stepped in real time by hwio's clock or as fast
//! as the in-process loop runs.

use osl_config::{RtConfig, SimCfg};
use osl_msgs::{JointCommand, Mode, SensorFrame};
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
    sc.noise = sim.noise;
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
            "strides": strides,
        })
    }
}
