//! The relations the demonstrator puts into the training labels (`osl-analyze relations`): the
//! shipped subject tables carry the paper's ramp pre-flexion slope and its level-walking speed
//! slope; the same tables without their condition scaling (one knee landing angle at every
//! grade) must miss the first, and an ankle with no push-off in late stance the second.

use std::path::PathBuf;

use osl_analyze::paper::{self, relations};
use osl_config::RtConfig;

#[test]
fn the_shipped_demonstrator_carries_the_papers_slopes_and_known_bad_tables_do_not() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let config = root.join("rt-config/sim.toml");
    let cfg = RtConfig::load(&config).expect("config");
    let tables = paper::training_tables(&root.join("rt-config/subjects")).expect("tables");
    let walk = |cfg: &RtConfig, tables| {
        paper::training_relations(cfg, &config, 1, tables, 2, &|_, _, _| {})
            .expect("the training cohort walks")
            .0
    };
    let paper = &relations::PAPER_TRAINING[1];
    let shipped = walk(&cfg, &tables);
    let fit = shipped.ra_grade_slope.training.clone().expect("fitted");
    assert_eq!(
        relations::inside_paper_ci(Some(&fit), paper),
        Some(true),
        "RA pre-flexion slope {:.2} [{:.2}, {:.2}]",
        fit.beta,
        fit.ci[0],
        fit.ci[1]
    );
    assert!(fit.p < 0.05 && fit.ci[0] > 0.0, "positive and significant");
    assert!(
        tables.values().all(|t| t.ramp_ascent.scaling.is_some()),
        "every subject has a ramp scaling"
    );

    // Negative control: the same tables, each without its condition scaling.
    let mut flat_cfg = cfg.clone();
    flat_cfg.impedance.ramp_ascent.scaling = None;
    let mut flat = tables.clone();
    for t in flat.values_mut() {
        t.ramp_ascent.scaling = None;
    }
    let unscaled = walk(&flat_cfg, &flat);
    let u = unscaled.ra_grade_slope.training.clone().expect("fitted");
    assert_eq!(
        relations::inside_paper_ci(Some(&u), paper),
        Some(false),
        "one landing angle at every grade gives {:.2} deg per deg: inside the paper's CI?",
        u.beta
    );
    assert!(u.beta < fit.beta - 1.0, "{:.2} vs {:.2}", u.beta, fit.beta);

    // Level walking: peak ankle torque rises with speed as in the paper's training data.
    let speed = &relations::PAPER_TRAINING[0];
    let v = shipped.lw_speed_slope.training.clone().expect("fitted");
    assert_eq!(
        relations::inside_paper_ci(Some(&v), speed),
        Some(true),
        "LW speed slope {:.2} [{:.2}, {:.2}]",
        v.beta,
        v.ci[0],
        v.ci[1]
    );
    // Negative control: no push-off (late stance's ankle limp, no load feedback) for everybody.
    let limp = |t: &mut osl_config::ImpedanceParams| {
        t.level_walk.late_stance.ankle.k = 0.0;
        t.level_walk.late_stance.ankle.b = 0.0;
        t.level_walk.late_stance_load_gain = 0.0;
    };
    let mut limp_cfg = cfg.clone();
    limp(&mut limp_cfg.impedance);
    let mut limp_tables = tables.clone();
    limp_tables.values_mut().for_each(limp);
    let no_push = walk(&limp_cfg, &limp_tables);
    let n = no_push.lw_speed_slope.training.clone().expect("fitted");
    assert_eq!(
        relations::inside_paper_ci(Some(&n), speed),
        Some(false),
        "no push-off gives a speed slope of {:.2}: inside the paper's CI?",
        n.beta
    );
}
