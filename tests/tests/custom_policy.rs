//! `services/infer/examples/custom_policy.rs` in the stack: a policy of one's own, run as the
//! inference process of a `[[process]]` entry, drives the simulated leg through hwio's gate.

use std::time::Duration;

use osl_system_tests::{Proc, STANDBY_ENTRY, bin, bin_dir, config_with, repo_root, unique_prefix};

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
    let summary = dir.path().join("run.json");
    let out = Proc::start(
        &bin("osl-supervisor"),
        &[
            "--config",
            cfg.to_str().expect("utf-8"),
            "--prefix",
            &unique_prefix("cus"),
            "--log-dir",
            dir.path().join("logs").to_str().expect("utf-8"),
            "--duration",
            "4s",
            "--summary-json",
            summary.to_str().expect("utf-8"),
        ],
    )
    .wait_timeout(Duration::from_secs(60))
    .expect("the run ends");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).expect("summary")).expect("json");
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
