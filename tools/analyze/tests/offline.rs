//! The in-process loop: the demonstrator walks, the run is deterministic, and the gate's counts
//! add up.

use std::path::PathBuf;

use osl_analyze::{compare, offline, strides};
use osl_config::{Policy, RtConfig};

fn config() -> (RtConfig, PathBuf) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml");
    (RtConfig::load(&path).expect("config"), path)
}

#[test]
fn demonstrator_walks_deterministically_with_the_tcn_in_shadow() {
    let (cfg, path) = config();
    let run = || {
        offline::run(
            &cfg,
            &path,
            Policy::Impedance,
            Some(Policy::Tcn),
            30.0,
            |_| {},
        )
        .expect("runs")
    };
    let a = run();
    assert_eq!(a.gate.cycles, 3000);
    assert_eq!(a.stats.falls, 0);
    let g = a.gate;
    assert_eq!(
        g.applied + g.missing + g.invalid() + g.bad_sensors,
        g.cycles,
        "every cycle has one verdict: {g:?}"
    );
    assert_eq!(g.missing + g.invalid(), 0, "{g:?}");
    let st = strides::strides(&a.ticks, a.mass_kg);
    assert!(st.len() >= 15, "{} strides in 30 s", st.len());
    // The shadow's predictions are recorded and scored.
    let sh = compare::shadow_scores(&a).expect("a shadow ran");
    assert!(sh.stance_ticks > 500 && sh.swing_ticks > 500, "{sh:?}");
    assert!(sh.stance_r2.iter().all(|v| v.is_finite()));
    // The report carries the simulated user's scorecard per policy and mode.
    let (c, _) = compare::compare(&a, &a);
    let md = compare::markdown(&c);
    for m in ["LW", "RA", "RD", "SA", "SD"] {
        assert!(md.contains(&format!("| impedance | {m} |")), "{md}");
    }
    let lw = &c.policies[0].scorecard["LW"];
    assert!(lw["strides"].as_u64().is_some_and(|n| n > 0), "{lw}");
    assert!(lw["figures"]["hip_hike"]["out_of_band"].is_u64(), "{lw}");
    let b = run();
    assert_eq!(a.ticks.len(), b.ticks.len());
    assert!(
        a.ticks
            .iter()
            .zip(&b.ticks)
            .all(|(x, y)| x.angles_rad == y.angles_rad && x.tau_nm == y.tau_nm),
        "two runs of the same config differ"
    );
    assert!(
        compare::shadow_scores(
            &offline::run(&cfg, &path, Policy::Impedance, None, 1.0, |_| {}).expect("runs")
        )
        .is_none()
    );
}

/// The default policy of the shipped config, with the shipped models, on its demo circuit for
/// 300 s: every mode reached, every command applied, no safe entry, and the gait scorecard,
/// falls and verdicts exactly those `reports/compare/compare.json` states for it (the report is
/// what the code does with the shipped models; `osl-analyze compare` rewrites it). Whether the
/// TCN walks *well* is that report's finding, not this test's assertion.
#[test]
fn shipped_tcn_runs_the_demo_circuit_and_scores_as_its_committed_report_says() {
    let (cfg, path) = config();
    assert_eq!(cfg.system.policy, Policy::Tcn, "the shipped default policy");
    let r = offline::run(&cfg, &path, Policy::Tcn, None, 300.0, |_| {}).expect("runs");
    let g = r.gate;
    assert_eq!(g.cycles, 30_000);
    assert_eq!(g.applied, g.cycles, "{g:?}");
    assert_eq!(g.safe_entries, 0, "{g:?}");
    // Every mode was reached: a stride in it completed or ended in a fall (the shipped pair
    // falls in every stair-ascent stride; that is the report's finding).
    let lw = osl_msgs::Mode::LevelWalk as usize;
    let reached: Vec<u32> = (lw..7)
        .map(|m| r.stats.strides[m] + r.stats.falls_per_mode[m])
        .collect();
    assert!(
        reached.iter().all(|&n| n > 0),
        "strides + falls LW RA RD SA SD {reached:?}"
    );
    let report =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../reports/compare/compare.json");
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&report).expect("reports/compare/compare.json"),
    )
    .expect("JSON");
    let committed = &report["policies"][1];
    assert_eq!(committed["policy"], "tcn");
    // Through text, as the report was written, so floats parse the same way on both sides.
    let now = serde_json::to_string(&compare::row(&r)).expect("row");
    let mut now: serde_json::Value = serde_json::from_str(&now).expect("JSON");
    // Only the wall time depends on the machine.
    now["wall_s"] = committed["wall_s"].clone();
    for key in ["strides", "falls", "falls_per_mode", "gate", "scorecard"] {
        assert_eq!(
            now[key], committed[key],
            "{key} differs from reports/compare/compare.json: rerun `osl-analyze compare --config \
             rt-config/sim.toml --seconds 300`"
        );
    }
}
