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
        g.applied + g.withheld + g.invalid + g.bad_sensors,
        g.cycles,
        "every cycle has one verdict: {g:?}"
    );
    assert_eq!(g.withheld + g.invalid, 0, "{g:?}");
    let st = strides::strides(&a.ticks, a.mass_kg);
    assert!(st.len() >= 15, "{} strides in 30 s", st.len());
    // The shadow's predictions are recorded and scored.
    let sh = compare::shadow_scores(&a).expect("a shadow ran");
    assert!(sh.stance_ticks > 500 && sh.swing_ticks > 500, "{sh:?}");
    assert!(sh.stance_r2.iter().all(|v| v.is_finite()));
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
