//! `services/infer/examples/custom_policy.rs` in the stack: a policy of one's own, run as the
//! inference process of a `[[process]]` entry, drives the simulated leg through hwio's gate.

use osl_system_tests::{STANDBY_ENTRY, bin_dir, config_with, repo_root, timed_run, unique_prefix};

#[test]
fn a_custom_policy_drives_the_leg_through_the_stack() {
    let example = bin_dir().join("examples/custom_policy");
    assert!(
        example.is_file(),
        "{} not built (cargo build --release --workspace --all-targets)",
        example.display()
    );
    let dir = tempfile::tempdir().expect("tempdir");
    let sim = std::fs::read_to_string(repo_root().join("rt-config/sim.toml")).expect("sim.toml");
    let standby = &sim[sim.find(STANDBY_ENTRY).expect("standby entry")..];
    let cfg = config_with(
        dir.path(),
        &[
            (standby, "\n"),
            (
                "command = \"osl-infer\"",
                &format!("command = \"{}\"", example.display()),
            ),
        ],
    );
    let log_dir = dir.path().join("logs");
    let log_dir = log_dir.to_str().expect("utf-8");
    let prefix = unique_prefix("cus");
    let (_, j) = timed_run(&cfg, &prefix, "4s", dir.path(), &["--log-dir", log_dir]);
    assert_eq!(j["ok"], true, "{j}");
    assert_eq!(j["cycles"], 400, "{j}");
    assert_eq!(j["invalid_commands"], 0, "{j}");
    // The example's phases, as it reported them: the load cell saw both.
    let (st, sw) = (&j["phases"]["stance"], &j["phases"]["swing"]);
    assert!(
        st.as_u64().is_some_and(|n| n > 0) && sw.as_u64().is_some_and(|n| n > 0),
        "{j}"
    );
    // Its commands were applied: most cycles are neither misses nor safe law.
    let misses = j["deadline_misses"].as_u64().expect("misses");
    assert!(misses < 40, "{misses} of 400 cycles missed: {j}");
}
