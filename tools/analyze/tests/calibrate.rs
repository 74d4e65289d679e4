//! The calibration finds its way back from a detuned table, and its cost ranks a table that
//! fails the judge above one that passes it.

use std::path::PathBuf;

use osl_analyze::calibrate::{self, CalibrateOptions};
use osl_config::RtConfig;
use osl_msgs::Mode;

fn config() -> (RtConfig, PathBuf) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml");
    (RtConfig::load(&path).expect("config"), path)
}

#[test]
fn a_knee_that_barely_flexes_in_swing_costs_more_and_is_tuned_back() {
    let (mut cfg, path) = config();
    // Swing flexion pulled to 10°: the knee hardly bends, the toe passes low.
    cfg.impedance.level_walk.swing_flexion.knee.theta_eq_deg = 10.0;
    let o = CalibrateOptions {
        modes: vec![Mode::LevelWalk],
        users: vec![calibrate::User::Demo(7)],
        walk: calibrate::Walk {
            seconds: 60.0,
            strides: 0,
        },
        rounds: 1,
        others_weight: 0.2,
        threads: 1,
        also_from_config: false,
    };
    let shipped = {
        let (c, p) = config();
        calibrate::evaluate(&c, &p, &o.users, o.walk, 1, &o.modes).expect("walks")[0]
    };
    let mut calls = 0;
    let c = calibrate::calibrate(&cfg, &path, &o, &mut |d, n, _| {
        calls += 1;
        assert!(d <= n);
    })
    .expect("calibrates");
    println!("before:\n{}", calibrate::summary(&c.before));
    println!("after:\n{}", calibrate::summary(&c.after));
    assert!(
        c.before[0].total() > shipped.total(),
        "the detuned knee costs more than the shipped one"
    );
    assert!(c.cost_after < c.cost_before, "the cost falls");
    assert_eq!(c.cost_after, c.after[0].total());
    assert!(
        c.params.level_walk.swing_flexion.knee.theta_eq_deg > 10.0,
        "swing flexion is raised again"
    );
    assert!(c.params.validate().is_ok());
    assert_eq!(calls, 25, "one progress call per parameter");
    // Only the tuned mode changes.
    assert_eq!(c.params.stair_ascent, cfg.impedance.stair_ascent);
}

/// Level walking tuned per subject over 24 strides of its circuit, one round.
fn per_subject_options(threads: usize) -> CalibrateOptions {
    CalibrateOptions {
        modes: vec![Mode::LevelWalk],
        users: Vec::new(),
        walk: calibrate::Walk {
            seconds: 0.0,
            strides: 24,
        },
        rounds: 1,
        others_weight: 0.2,
        threads,
        also_from_config: false,
    }
}

#[test]
fn each_dataset_subject_gets_a_table_of_its_own_tuned_on_its_own_walk() {
    let (cfg, path) = config();
    let o = per_subject_options(2);
    let calls = std::sync::atomic::AtomicUsize::new(0);
    let r = calibrate::calibrate_each(&cfg, &path, 1, &[5, 2], &Default::default(), &o, &|d, n| {
        calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        assert!(d <= n && n == 50, "{d}/{n}");
    })
    .expect("calibrates");
    assert_eq!(
        calls.into_inner(),
        50,
        "one progress call per parameter and subject"
    );
    assert_eq!(r.iter().map(|(id, _)| *id).collect::<Vec<_>>(), [5, 2]);
    for (id, c) in &r {
        println!("subject {id}:\n{}", calibrate::summary(&c.after));
        // Each walked only itself: one evaluation per table, the subject's own.
        assert_eq!(c.before.len(), 1);
        assert!(
            c.before[0].modes[0].strides > 0,
            "subject {id} walked level"
        );
        assert!(c.cost_after <= c.cost_before);
        assert!(c.params.validate().is_ok());
        assert_eq!(c.params.stair_ascent, cfg.impedance.stair_ascent);
    }
    // Two people, two walks: their starting costs differ.
    assert_ne!(r[0].1.cost_before, r[1].1.cost_before);
}

#[test]
fn a_second_start_from_the_config_keeps_the_better_table() {
    let (cfg, path) = config();
    let mut o = per_subject_options(1);
    // Subject 5 starts from a detuned table: swing flexion pulled to 10°.
    let mut detuned = cfg.impedance.clone();
    detuned.level_walk.swing_flexion.knee.theta_eq_deg = 10.0;
    let start = [(5u8, detuned)].into();
    let one = calibrate::calibrate_each(&cfg, &path, 1, &[5], &start, &o, &|_, _| {})
        .expect("calibrates");
    o.also_from_config = true;
    let calls = std::sync::atomic::AtomicUsize::new(0);
    let two = calibrate::calibrate_each(&cfg, &path, 1, &[5], &start, &o, &|d, n| {
        calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        assert!(d <= n && n == 50, "{d}/{n}: two starts of 25 parameters");
    })
    .expect("calibrates");
    assert_eq!(calls.into_inner(), 50);
    let (a, b) = (&one[0].1, &two[0].1);
    // Both report against the subject's own (detuned) tables; the second start walks more and
    // ends no worse. The config's table walks this subject better than the detuned one, so the
    // second start wins here and its swing flexion is near the config's, not 10° + a step.
    assert_eq!(a.cost_before, b.cost_before);
    assert!(b.evaluations > a.evaluations);
    assert!(
        b.cost_after <= a.cost_after,
        "{} > {}",
        b.cost_after,
        a.cost_after
    );
    assert!(
        b.cost_after < a.cost_after,
        "the config's start is the better one here"
    );
    let k = b.params.level_walk.swing_flexion.knee.theta_eq_deg;
    assert!(k > 30.0, "swing flexion {k}");
}
