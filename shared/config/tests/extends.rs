//! Config layers: a deployment file `extends` a base and overrides only what differs; errors
//! name the file that set the offending key, and a chain that loops is refused.

use std::path::Path;

use osl_config::{ConfigError, Policy, RtConfig};

fn sim_toml() -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml");
    std::fs::read_to_string(p).expect("rt-config/sim.toml")
}

/// A directory with `base.toml` (the shipped sim.toml) and `leg.toml` = `extends` + `over`.
fn layered(over: &str) -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(dir.path().join("base.toml"), sim_toml()).expect("base");
    let leg = dir.path().join("leg.toml");
    std::fs::write(&leg, format!("extends = \"base.toml\"\n{over}")).expect("leg");
    (dir, leg)
}

#[test]
fn an_override_changes_only_its_keys_and_arrays_replace_whole() {
    let base = RtConfig::parse(&sim_toml(), Path::new("sim.toml")).expect("base");
    let (_d, leg) = layered(
        "[system]\npolicy = \"impedance\"\n\n[tcn_law.swing]\nknee = { kp = 100.0, kd = 6.0 }\n\n\
         [[process]]\nname = \"osl-hwio\"\ncommand = \"osl-hwio\"\nrole = \"hwio\"\n\
         start_order = 1\nready = \"status\"\nrestart = \"never\"\n",
    );
    let cfg = RtConfig::load(&leg).expect("layered config");
    assert_eq!(cfg.system.policy, Policy::Impedance);
    assert_eq!(base.system.policy, Policy::Tcn);
    // The rest of [system] and of [tcn_law.swing] is the base's.
    assert_eq!(cfg.system.period_ms, base.system.period_ms);
    assert_eq!(cfg.tcn_law.swing.ankle, base.tcn_law.swing.ankle);
    assert_ne!(cfg.tcn_law.swing.knee, base.tcn_law.swing.knee);
    assert_eq!(cfg.limits, base.limits);
    // [[process]] is replaced whole: one process, not the base's four plus one.
    assert_eq!(cfg.processes.len(), 1);
    assert!(base.processes.len() > 1);
}

#[test]
fn errors_name_the_file_that_set_the_key() {
    let (_d, leg) = layered("[user]\nbody_mass_kg = 500.0\n");
    let e = RtConfig::load(&leg).expect_err("out of range").to_string();
    assert!(
        e.contains("leg.toml") && e.contains("user.body_mass_kg") && e.contains("30 ..= 200"),
        "{e}"
    );
    let (_d, leg) = layered("[user]\nbody_mass_kgs = 80.0\n");
    let e = RtConfig::load(&leg).expect_err("unknown key").to_string();
    assert!(e.contains("leg.toml") && e.contains("body_mass_kgs"), "{e}");
    // A bad value in the base is the base's, even when loaded through the leg's file.
    let (d, leg) = layered("[system]\npolicy = \"impedance\"\n");
    let bad = sim_toml().replace("height_m = 1.75", "height_m = 9.0");
    std::fs::write(d.path().join("base.toml"), bad).expect("base");
    let e = RtConfig::load(&leg)
        .expect_err("base out of range")
        .to_string();
    assert!(
        e.contains("base.toml") && e.contains("user.height_m"),
        "{e}"
    );
}

#[test]
fn a_missing_base_or_a_loop_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let a = dir.path().join("a.toml");
    std::fs::write(&a, "extends = \"nowhere.toml\"\n").expect("a");
    let e = RtConfig::load(&a).expect_err("missing base");
    assert!(
        matches!(&e, ConfigError::Read { file, .. } if file.ends_with("nowhere.toml")),
        "{e}"
    );
    std::fs::write(&a, "extends = \"b.toml\"\n").expect("a");
    std::fs::write(dir.path().join("b.toml"), "extends = \"a.toml\"\n").expect("b");
    let e = RtConfig::load(&a).expect_err("loop").to_string();
    assert!(e.contains("extends") && e.contains("loop"), "{e}");
    std::fs::write(&a, "extends = 3\n").expect("a");
    let e = RtConfig::load(&a).expect_err("not a string").to_string();
    assert!(e.contains("extends") && e.contains("a string"), "{e}");
}

#[test]
fn the_shipped_hardware_config_keeps_only_what_differs() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config");
    let hw = RtConfig::load(&dir.join("osl-hw.toml")).expect("osl-hw.toml");
    let sim = RtConfig::load(&dir.join("sim.toml")).expect("sim.toml");
    assert_eq!(hw.limits, sim.limits);
    assert_eq!(hw.safe_law, sim.safe_law);
    assert_eq!(hw.sensor_check, sim.sensor_check);
    assert!(hw.hw.is_some() && sim.hw.is_none());
    assert_eq!(hw.hardware_backend().as_deref(), Some("can"));
    let lines = std::fs::read_to_string(dir.join("osl-hw.toml"))
        .expect("read")
        .lines()
        .count();
    assert!(lines < 120, "osl-hw.toml has {lines} lines");
}

/// The keys that were code constants are range-checked like every other: a value out of range
/// is refused, naming the file, the key and the allowed range.
#[test]
fn the_former_code_constants_are_range_checked() {
    for (from, to, key) in [
        (
            "angle_margin_rad = 0.2",
            "angle_margin_rad = 2.0",
            "sensor_check.angle_margin_rad",
        ),
        (
            "stuck_cycles = 5",
            "stuck_cycles = 1",
            "sensor_check.stuck_cycles",
        ),
        (
            "axial_load_max_bw = 2.5",
            "axial_load_max_bw = 0.1",
            "sensor_check.axial_load_max_bw",
        ),
        (
            "landing_cycles = 3",
            "landing_cycles = 16",
            "frozen.landing_cycles",
        ),
        (
            "standby_failover_frac = 0.5",
            "standby_failover_frac = 1.0",
            "system.standby_failover_frac",
        ),
        (
            "infer_idle_wake_ms = 20.0",
            "infer_idle_wake_ms = 1.0",
            "system.infer_idle_wake_ms",
        ),
        (
            "rt_pool_blocks = [256, 256, 128, 64, 32]",
            "rt_pool_blocks = [256, 256, 128, 64, 70000]",
            "system.rt_pool_blocks[4]",
        ),
        (
            "command_buffer = 4",
            "command_buffer = 0",
            "ipc.command_buffer",
        ),
        (
            "trace_buffer = 16",
            "trace_buffer = 257",
            "ipc.trace_buffer",
        ),
    ] {
        let text = sim_toml();
        assert!(text.contains(from), "sim.toml has {from}");
        let e = RtConfig::parse(&text.replace(from, to), Path::new("x/sim.toml"))
            .expect_err(to)
            .to_string();
        assert!(
            e.contains("x/sim.toml") && e.contains(key) && e.contains("allowed"),
            "{to}: {e}"
        );
    }
    // A missing table is named too.
    let text = sim_toml().replace("[frozen]", "[frozen_detector]");
    let e = RtConfig::parse(&text, Path::new("sim.toml"))
        .expect_err("renamed table")
        .to_string();
    assert!(e.contains("frozen"), "{e}");
}
