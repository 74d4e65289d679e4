//! Bad input: one clear error, a non-zero exit, and no process left running.

use std::time::Duration;

use osl_system_tests::{
    Proc, bin, config_with, repo_root, stack_pids, tempdir, unique_prefix, wait_for,
};

/// Runs the supervisor, expects failure, returns stderr+stdout.
fn refused(args: &[&str], prefix: &str) -> String {
    let mut all = args.to_vec();
    all.extend_from_slice(&["--prefix", prefix, "--duration", "2s"]);
    let out = Proc::start(&bin("osl-supervisor"), &all)
        .wait_timeout(Duration::from_secs(30))
        .expect("supervisor exits");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stderr),
        String::from_utf8_lossy(&out.stdout)
    );
    assert!(
        !out.status.success(),
        "expected failure, got success:\n{text}"
    );
    assert!(
        stack_pids(prefix).is_empty(),
        "nothing may stay alive on {prefix}"
    );
    text
}

#[test]
fn missing_config_file_is_named() {
    let t = refused(
        &["--config", "no/such/dir/sim.toml"],
        &unique_prefix("miss"),
    );
    assert!(
        t.contains("no/such/dir/sim.toml") && t.contains("cannot read"),
        "{t}"
    );
}

#[test]
fn malformed_toml_is_refused() {
    let dir = tempdir();
    let p = dir.path().join("broken.toml");
    std::fs::write(&p, "[system\nperiod_ms = 10\n").expect("write");
    let t = refused(
        &["--config", p.to_str().expect("utf-8")],
        &unique_prefix("synt"),
    );
    assert!(t.contains("broken.toml"), "{t}");
}

#[test]
fn unknown_key_is_refused_with_its_path() {
    let dir = tempdir();
    let p = config_with(dir.path(), &[("[user]\n", "[user]\nbody_weight_kg = 80\n")]);
    let t = refused(
        &["--config", p.to_str().expect("utf-8")],
        &unique_prefix("unk"),
    );
    assert!(
        t.contains("test.toml") && t.contains("body_weight_kg"),
        "{t}"
    );
}

#[test]
fn out_of_range_value_names_key_and_range() {
    let dir = tempdir();
    let p = config_with(dir.path(), &[("period_ms = 10.0", "period_ms = 0.0")]);
    let t = refused(
        &["--config", p.to_str().expect("utf-8")],
        &unique_prefix("rng"),
    );
    assert!(
        t.contains("system.period_ms") && t.contains("1 ..= 100"),
        "{t}"
    );
}

#[test]
fn missing_executable_is_refused_before_anything_starts() {
    let dir = tempdir();
    let p = config_with(
        dir.path(),
        &[("command = \"osl-infer\"", "command = \"osl-infer-missing\"")],
    );
    let t = refused(
        &["--config", p.to_str().expect("utf-8")],
        &unique_prefix("exe"),
    );
    assert!(
        t.contains("osl-infer-missing") && t.contains("does not exist"),
        "{t}"
    );
}

/// A config whose `[models]` point at the shipped models, except the stance card, which is a copy
/// edited by `edit`.
fn config_with_stance_card(dir: &std::path::Path, edit: impl FnOnce(String) -> String) -> String {
    let models = repo_root().join("models");
    let card = std::fs::read_to_string(models.join("stance.card.toml")).expect("shipped card");
    let bad = dir.join("stance.card.toml");
    std::fs::write(&bad, edit(card)).expect("write card");
    let abs = |p: std::path::PathBuf| p.to_str().expect("utf-8").to_string();
    let cfg = config_with(
        dir,
        &[
            (
                "stance_onnx = \"../models/stance.onnx\"",
                &format!("stance_onnx = {:?}", abs(models.join("stance.onnx"))),
            ),
            (
                "stance_card = \"../models/stance.card.toml\"",
                &format!("stance_card = {:?}", abs(bad)),
            ),
            (
                "swing_onnx = \"../models/swing.onnx\"",
                &format!("swing_onnx = {:?}", abs(models.join("swing.onnx"))),
            ),
            (
                "swing_card = \"../models/swing.card.toml\"",
                &format!("swing_card = {:?}", abs(models.join("swing.card.toml"))),
            ),
        ],
    );
    abs(cfg)
}

#[test]
fn a_model_card_that_disagrees_with_its_onnx_stops_the_start_naming_the_field() {
    let dir = tempdir();
    // Wrong hash.
    let cfg = config_with_stance_card(dir.path(), |c| {
        let i = c.find("onnx_sha256 = \"").expect("hash line") + 15;
        format!("{}{}{}", &c[..i], "0".repeat(64), &c[i + 64..])
    });
    let t = refused(
        &["--config", &cfg, "--policy", "tcn"],
        &unique_prefix("hash"),
    );
    assert!(
        t.contains("onnx_sha256") && t.contains("stance.card.toml"),
        "{t}"
    );
    // A zero standard deviation.
    let dir = tempdir();
    let cfg = config_with_stance_card(dir.path(), |c| {
        let i = c.find("norm_std = [").expect("norm_std") + 12;
        let j = i + c[i..].find(',').expect("comma");
        format!("{}0.0{}", &c[..i], &c[j..])
    });
    let t = refused(
        &["--config", &cfg, "--policy", "tcn"],
        &unique_prefix("std"),
    );
    assert!(t.contains("norm_std"), "{t}");
}

#[test]
fn second_stack_on_the_same_prefix_is_refused() {
    let cfg = repo_root().join("rt-config/sim.toml");
    let cfg = cfg.to_str().expect("utf-8");
    let prefix = unique_prefix("dup");
    let first = Proc::start(
        &bin("osl-supervisor"),
        &["--config", cfg, "--prefix", &prefix],
    );
    // The whole first stack (supervisor, logger, hwio, infer) must be up before the snapshot: a
    // process still starting would look like one the second supervisor started.
    let up = wait_for(Duration::from_secs(20), || {
        (stack_pids(&prefix).len() >= 4).then_some(())
    });
    assert!(up.is_some(), "first stack did not come up");
    let before = stack_pids(&prefix);
    let out = Proc::start(
        &bin("osl-supervisor"),
        &["--config", cfg, "--prefix", &prefix, "--duration", "2s"],
    )
    .wait_timeout(Duration::from_secs(30))
    .expect("second supervisor exits");
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        text.contains("another osl-rt stack is running") && text.contains(&prefix),
        "{text}"
    );
    let mut after = stack_pids(&prefix);
    let mut b = before.clone();
    after.sort();
    b.sort();
    assert_eq!(
        after, b,
        "the second supervisor started nothing and disturbed nothing"
    );
    first.signal(libc::SIGTERM);
    let out = first
        .wait_timeout(Duration::from_secs(20))
        .expect("first stack stops");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
}
