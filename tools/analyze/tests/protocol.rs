//! The deployment protocol on the in-process loop: a configured protocol condition is the same
//! simulator as the in-process trial, and the stride metrics follow the demonstrations.

use std::path::PathBuf;

use osl_analyze::{offline, protocol};
use osl_config::{Policy, RtConfig};
use osl_sim::protocol::{Condition, cohort};

fn config() -> (RtConfig, PathBuf) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml");
    (RtConfig::load(&path).expect("config"), path)
}

#[test]
fn a_configured_protocol_condition_walks_the_in_process_trial() {
    let (cfg, path) = config();
    let tf01 = cohort()[3];
    let cond = Condition::Level(0.6);
    let walker = protocol::Walker::from((4, &tf01));
    let trial =
        protocol::walk(&cfg, &path, &walker, cond, Policy::Impedance, false).expect("walks");
    // What hwio's sim backend builds from `[sim] participant/condition`.
    let mut c = protocol::config_for(&cfg, &tf01.subject);
    let sim = c.sim.as_mut().expect("[sim]");
    sim.participant = Some("TF01".into());
    sim.condition = Some(cond.name());
    c.validate(&path).expect("a valid protocol config");
    let run = offline::run(
        &c,
        &path,
        Policy::Impedance,
        None,
        cond.duration_s(),
        |_| {},
    )
    .expect("runs");
    assert_eq!(run.ticks.len(), trial.run.ticks.len());
    assert!(
        run.ticks
            .iter()
            .zip(&trial.run.ticks)
            .all(|(a, b)| a.angles_rad == b.angles_rad && a.tau_nm == b.tau_nm),
        "the configured condition is not the in-process trial"
    );
    assert_eq!(run.stats, trial.run.stats);
    // One minute at 0.6 m/s: about 45 strides, all level walking, none fallen.
    let lw = trial.run.stats.strides[osl_msgs::Mode::LevelWalk as usize];
    assert!((35..=60).contains(&lw), "{lw} strides");
    assert_eq!(trial.run.stats.falls, 0);
    assert!(
        trial.strides.len() + 4 >= lw as usize,
        "{} metrics",
        trial.strides.len()
    );
}

#[test]
fn demonstrated_ankle_push_off_rises_with_speed_and_ramp_ascent_pre_flexes_the_knee() {
    let (cfg, path) = config();
    let w = protocol::training_walkers(1, &Default::default())[0].clone();
    let walk = |c| protocol::walk(&cfg, &path, &w, c, Policy::Impedance, true).expect("walks");
    let mean = |t: &protocol::Trial, f: fn(&protocol::StrideMetrics) -> f32| {
        t.strides.iter().map(f).sum::<f32>() / t.strides.len() as f32
    };
    let slow = walk(Condition::Level(0.4));
    let fast = walk(Condition::Level(0.8));
    let ramp = walk(Condition::RampAscent(12.4));
    let ankle = |s: &protocol::StrideMetrics| s.peak_ankle_nm_per_kg;
    let pre = |s: &protocol::StrideMetrics| s.preflexion_deg;
    let (a_slow, a_fast) = (mean(&slow, ankle), mean(&fast, ankle));
    assert!(
        a_slow > 0.2 && a_fast > a_slow + 0.1,
        "{a_slow} -> {a_fast} Nm/kg"
    );
    let (p_lw, p_ra) = (mean(&slow, pre), mean(&ramp, pre));
    assert!(p_ra > p_lw + 5.0, "pre-flexion LW {p_lw} vs RA {p_ra} deg");
    // Frames are kept on request, one per tick, and M_y is measured.
    assert_eq!(slow.run.frames.len(), slow.run.ticks.len());
    assert!(slow.strides.iter().all(|s| s.peak_my_nm_per_kg > 0.0));
    // The demonstrator has no stance network.
    assert!(
        slow.strides
            .iter()
            .all(|s| s.peak_pred_ankle_nm_per_kg.is_nan())
    );
}
