//! The shipped hardware config and the `[hw]` checks.

use std::path::Path;

use osl_config::RtConfig;
use osl_config::hw::ActuatorMode;

fn hw_toml() -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/osl-hw.toml");
    std::fs::read_to_string(p).expect("rt-config/osl-hw.toml")
}

fn parse(text: &str) -> Result<RtConfig, String> {
    RtConfig::parse(text, Path::new("osl-hw.toml")).map_err(|e| e.to_string())
}

#[test]
fn shipped_hardware_config_names_every_device() {
    let cfg = parse(&hw_toml()).expect("valid");
    let hw = cfg.hw.clone().expect("[hw]");
    assert_eq!(hw.can.interface, "can0");
    assert_eq!(hw.can.bitrate, 1_000_000);
    assert_eq!(hw.can.mode, ActuatorMode::Servo);
    assert_eq!(
        (hw.knee.actuator.can_id, hw.ankle.actuator.can_id),
        (0x68, 0x69)
    );
    for a in [&hw.knee.actuator, &hw.ankle.actuator] {
        assert_eq!(a.model, "AK80-9");
        // 9 (AK80-9 planetary) x 83/18 (belt) = 41.5.
        assert!((9.0 * a.belt_ratio - 41.5).abs() < 1e-4);
    }
    let (k, a) = (
        hw.knee.encoder.expect("knee encoder"),
        hw.ankle.encoder.expect("ankle encoder"),
    );
    assert_eq!((k.bus.as_str(), k.address), ("/dev/i2c-2", 0x41));
    assert_eq!((a.bus.as_str(), a.address), ("/dev/i2c-3", 0x42));
    assert_eq!(hw.loadcell.address, 0x66);
    assert!(!hw.loadcell.allow_example_calibration);
    let cal = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../rt-config")
        .join(&hw.loadcell.calibration_file);
    assert!(cal.is_file(), "{} named and present", cal.display());
    let hwio = cfg.process("osl-hwio").expect("hwio");
    assert_eq!(hwio.args, ["--backend", "can"]);
}

#[test]
fn sim_config_has_no_hw_section() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml");
    let cfg = RtConfig::load(&p).expect("valid");
    assert!(cfg.hw.is_none());
}

#[test]
fn hw_errors_name_the_key_and_range() {
    let base = hw_toml();
    let cases = [
        (
            "address = 0x41",
            "address = 0x50",
            "hw.knee.encoder.address",
            "0x40 ..= 0x43",
        ),
        (
            "can_id = 105",
            "can_id = 104",
            "hw.ankle.actuator.can_id",
            "different from",
        ),
        (
            "bitrate = 1000000",
            "bitrate = 1000",
            "hw.can.bitrate",
            "1000000",
        ),
        (
            "model = \"AK80-9\"",
            "model = \"AK60-6\"",
            "hw.knee.actuator.model",
            "AK10-9",
        ),
        (
            "kt_nm_per_a = 0.115",
            "kt_nm_per_a = 0.0",
            "hw.knee.actuator.kt_nm_per_a",
            "0.01",
        ),
        (
            "bus = \"/dev/i2c-2\"",
            "bus = \"i2c-2\"",
            "hw.knee.encoder.bus",
            "/dev/i2c-N",
        ),
        (
            "format = \"packed12\"",
            "format = \"x\"",
            "hw.loadcell.format",
            "legacy16",
        ),
        (
            "direction = 1\nzero_deg",
            "direction = 2\nzero_deg",
            "hw.knee.actuator.direction",
            "1 or -1",
        ),
    ];
    for (from, to, key, allowed) in cases {
        assert!(base.contains(from), "{from}");
        let e = parse(&base.replacen(from, to, 1)).expect_err(to);
        assert!(e.contains(key) && e.contains(allowed), "{to}: {e}");
        assert!(e.contains("osl-hw.toml"), "{e}");
    }
    let e = parse(&base.replacen("mode = \"servo\"", "mode = \"servo\"\ntypo = 1", 1))
        .expect_err("unknown key");
    assert!(e.contains("typo"), "{e}");
}
