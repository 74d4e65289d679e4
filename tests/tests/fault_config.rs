//! An rt-config that would allow fault injection on hardware, or whose process table is
//! inconsistent, is refused before anything starts, with the file and key named.

use osl_system_tests::{Proc, bin, config_with, tempdir, unique_prefix};

fn refused(replacements: &[(&str, &str)]) -> String {
    let dir = tempdir();
    let cfg = config_with(dir.path(), replacements);
    let prefix = unique_prefix("cfg");
    let out = Proc::start(
        &bin("osl-supervisor"),
        &[
            "--config",
            cfg.to_str().expect("utf-8"),
            "--prefix",
            &prefix,
        ],
    )
    .wait_timeout(std::time::Duration::from_secs(20))
    .expect("exits");
    assert_eq!(out.status.code(), Some(2), "refused before starting");
    String::from_utf8_lossy(&out.stderr).to_string()
}

#[test]
fn fault_hooks_on_a_hardware_backend_are_refused() {
    let e = refused(&[
        ("[faults]\nenabled = false", "[faults]\nenabled = true"),
        (
            "args = [\"--backend\", \"sim\"]",
            "args = [\"--backend\", \"can\"]",
        ),
    ]);
    assert!(
        e.contains("test.toml") && e.contains("faults.enabled"),
        "{e}"
    );
}

#[test]
fn dependency_cycles_and_missing_binaries_are_refused() {
    let e = refused(&[(
        "start_order = 1\n",
        "start_order = 1\ndepends_on = [\"osl-infer\"]\n",
    )]);
    assert!(e.contains("depends_on") && e.contains("cycle"), "{e}");
    let e = refused(&[(
        "command = \"osl-infer\"",
        "command = \"osl-no-such-binary\"",
    )]);
    assert!(
        e.contains("osl-no-such-binary") && e.contains("does not exist"),
        "{e}"
    );
}
