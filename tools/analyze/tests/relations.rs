//! The relations the demonstrator puts into the training labels (`osl-analyze relations`): the
//! shipped subject tables carry the paper's ramp pre-flexion slope, and the same tables without
//! their condition scaling (one knee landing angle at every grade) must not.

use std::path::PathBuf;

use osl_analyze::paper::{self, relations};
use osl_config::RtConfig;

#[test]
fn the_shipped_demonstrator_carries_the_papers_ramp_slope_and_an_unscaled_one_does_not() {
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
}
