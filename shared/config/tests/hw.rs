//! The shipped hardware config and the `[hw]` checks.

use std::path::Path;

use osl_config::RtConfig;
use osl_config::hw::ActuatorMode;
use osl_config::hw::{ImuDevice, ImuKind, TiltSource};

fn hw_path() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/osl-hw.toml")
}

fn hw_toml() -> String {
    std::fs::read_to_string(hw_path()).expect("rt-config/osl-hw.toml")
}

/// `text` as if it were `rt-config/osl-hw.toml` (its `extends = "sim.toml"` resolves there).
fn parse(text: &str) -> Result<RtConfig, String> {
    RtConfig::parse(text, &hw_path()).map_err(|e| e.to_string())
}

#[test]
fn shipped_hardware_config_names_every_device() {
    let cfg = parse(&hw_toml()).expect("valid");
    let hw = cfg.hw.clone().expect("[hw]");
    let can = hw.can.as_ref().expect("[hw.can]");
    assert_eq!(can.interface, "can0");
    assert_eq!(can.bitrate, 1_000_000);
    assert_eq!(can.mode, ActuatorMode::Servo);
    let (knee, ankle) = (
        hw.knee.ak().expect("AK knee"),
        hw.ankle.ak().expect("AK ankle"),
    );
    assert_eq!((knee.can_id, ankle.can_id), (0x68, 0x69));
    assert!(hw.dephy.is_none() && hw.knee.actpack.is_none());
    for a in [knee, ankle] {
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
    // Three IMUs on two buses: only 0x28 and 0x29 exist.
    let imus = hw.imu.all().map(|(seg, c)| {
        let c = c.unwrap_or_else(|| panic!("{seg} IMU"));
        (
            seg,
            c.bus.clone().expect("bus"),
            c.address.expect("address"),
        )
    });
    assert_eq!(
        imus,
        [
            ("shank", "/dev/i2c-1".to_string(), 0x28),
            ("thigh", "/dev/i2c-2".to_string(), 0x28),
            ("foot", "/dev/i2c-1".to_string(), 0x29),
        ]
    );
}

#[test]
fn imu_tables_are_optional() {
    let base = hw_toml();
    let cut = base.find("[hw.imu.shank]").expect("imu tables");
    let cfg = parse(&base[..cut]).expect("valid without IMUs");
    let hw = cfg.hw.expect("[hw]");
    assert!(hw.imu.all().iter().all(|(_, c)| c.is_none()));
}

#[test]
fn imu_errors_name_the_key_and_allowed_values() {
    let base = hw_toml();
    let imu_at = base.find("[hw.imu.shank]").expect("imu tables");
    let (head, imus) = base.split_at(imu_at);
    let with = |from: &str, to: &str| {
        assert!(imus.contains(from), "{from}");
        format!("{head}{}", imus.replacen(from, to, 1))
    };
    let cases = [
        (
            "address = 0x28",
            "address = 0x30",
            "hw.imu.shank.address",
            "0x29",
        ),
        (
            "bus = \"/dev/i2c-1\"",
            "bus = \"i2c-1\"",
            "hw.imu.shank.bus",
            "/dev/i2c-N",
        ),
        // Not orthonormal.
        (
            "mounting = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]",
            "mounting = [[1, 0, 0], [0, 1, 0], [0, 1, 1]]",
            "hw.imu.shank.mounting",
            "rotation matrix",
        ),
        // A mirror image: one axis sign flipped.
        (
            "mounting = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]",
            "mounting = [[1, 0, 0], [0, -1, 0], [0, 0, 1]]",
            "hw.imu.shank.mounting",
            "determinant +1",
        ),
        // The foot moved onto the shank's address on the same bus.
        (
            "address = 0x29",
            "address = 0x28",
            "hw.imu.foot.address",
            "different from hw.imu.shank",
        ),
    ];
    for (from, to, key, allowed) in cases {
        let e = parse(&with(from, to)).expect_err(to);
        assert!(e.contains(key) && e.contains(allowed), "{to}: {e}");
        assert!(e.contains("osl-hw.toml"), "{e}");
    }
    // A signed permutation that is a rotation, and a rotation by 30° about y, are accepted.
    let perm = "mounting = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]";
    parse(&with("mounting = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]", perm)).expect("rotation");
    let rot = "mounting = [[0.8660, 0, 0.5], [0, 1, 0], [-0.5, 0, 0.8660]]";
    parse(&with("mounting = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]", rot)).expect("rotation");
    let e = parse(&with(
        "external_crystal = true",
        "external_crystal = true\ntypo = 1",
    ))
    .expect_err("unknown key");
    assert!(e.contains("typo"), "{e}");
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

fn paper_path() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/osl-paper-leg.toml")
}

fn paper_toml() -> String {
    std::fs::read_to_string(paper_path()).expect("rt-config/osl-paper-leg.toml")
}

/// `text` as if it were `rt-config/osl-paper-leg.toml`.
fn parse_paper(text: &str) -> Result<RtConfig, String> {
    RtConfig::parse(text, &paper_path()).map_err(|e| e.to_string())
}

#[test]
fn paper_leg_config_names_two_actpacks_and_streams_with_safety() {
    let cfg = parse_paper(&paper_toml()).expect("valid");
    let hw = cfg.hw.clone().expect("[hw]");
    assert_eq!(hw.actuator_kind(), "dephy");
    assert!(hw.can.is_none() && hw.knee.ak().is_none());
    let d = hw.dephy.as_ref().expect("[hw.dephy]");
    assert_eq!(osl_config::hw::parse_version(&d.firmware), Some([10, 5, 0]));
    assert!((50..=100).contains(&d.heartbeat_ms));
    let (k, a) = (
        hw.knee.actpack.as_ref().expect("knee"),
        hw.ankle.actpack.as_ref().expect("ankle"),
    );
    assert_ne!(k.port, a.port);
    // 9 (ActPack) x 83/18 (belt), the opensourceleg SDK's value.
    assert!((k.gear_ratio - 9.0 * 83.0 / 18.0).abs() < 0.01);
    assert_eq!(
        cfg.process("osl-hwio").expect("hwio").args,
        ["--backend", "dephy"]
    );
    assert_eq!(cfg.hardware_backend().as_deref(), Some("dephy"));
    // Two MicroStrain IMUs (thigh, foot); the shank block is the ankle ActPack's IMU.
    let (thigh, foot) = (
        hw.imu.thigh.as_ref().expect("thigh IMU"),
        hw.imu.foot.as_ref().expect("foot IMU"),
    );
    assert!(hw.imu.shank.is_none() && d.shank_imu == "ankle");
    for m in [thigh, foot] {
        assert_eq!(m.kind, ImuKind::Mip);
        assert!(matches!(
            m.device(),
            ImuDevice::Mip {
                baud: 921_600,
                rate_hz: 250,
                ..
            }
        ));
    }
    assert_eq!(thigh.tilt_source(), TiltSource::Orientation);
}

#[test]
fn mip_imu_errors_name_the_key_and_allowed_values() {
    let base = paper_toml();
    let at = base.find("[hw.imu.thigh]").expect("imu tables");
    let (head, imus) = base.split_at(at);
    let with = |from: &str, to: &str| {
        assert!(imus.contains(from), "{from}");
        format!("{head}{}", imus.replacen(from, to, 1))
    };
    let cases = [
        (
            "port = \"/dev/ttyACM2\" ",
            "",
            "hw.imu.thigh.port",
            "kind = \"mip\" needs it",
        ),
        (
            "baud = 921600 ",
            "baud = 9600 ",
            "hw.imu.thigh.baud",
            "921600",
        ),
        (
            "rate_hz = 250 ",
            "rate_hz = 50 ",
            "hw.imu.thigh.rate_hz",
            "100",
        ),
        (
            "thigh_tilt = \"orientation\" ",
            "",
            "hw.imu.thigh.thigh_tilt",
            "orientation",
        ),
        // A BNO055 key on a MIP IMU.
        (
            "rate_hz = 250 ",
            "rate_hz = 250\naddress = 0x28 ",
            "hw.imu.thigh.address",
            "other kind",
        ),
        (
            "port = \"/dev/ttyACM3\"",
            "port = \"/dev/ttyACM2\"",
            "hw.imu.foot.port",
            "different from hw.imu.thigh",
        ),
        (
            "port = \"/dev/ttyACM3\"",
            "port = \"/dev/ttyACM1\"",
            "hw.imu.foot.port",
            "different from hw.ankle.actpack.port",
        ),
        (
            "port = \"/dev/ttyACM3\"",
            "port = \"/dev/ttyACM3\"\nthigh_tilt = \"orientation\"",
            "hw.imu.foot.thigh_tilt",
            "outside [hw.imu.thigh]",
        ),
        (
            "kind = \"mip\"",
            "kind = \"bno055\"",
            "hw.imu.thigh.bus",
            "kind = \"bno055\" needs it",
        ),
    ];
    for (from, to, key, allowed) in cases {
        let e = parse_paper(&with(from, to)).expect_err(to);
        assert!(e.contains(key) && e.contains(allowed), "{to}: {e}");
        assert!(e.contains("osl-paper-leg.toml"), "{e}");
    }
    // A BNO055 thigh cannot take its tilt from an orientation it does not compute.
    let bno = hw_toml();
    let e = parse(&bno.replacen(
        "[hw.imu.thigh]\nkind = \"bno055\"",
        "[hw.imu.thigh]\nkind = \"bno055\"\nthigh_tilt = \"orientation\"",
        1,
    ))
    .expect_err("orientation on a BNO055");
    assert!(
        e.contains("hw.imu.thigh.thigh_tilt") && e.contains("without fusion"),
        "{e}"
    );
    let e = parse(&bno.replacen("kind = \"bno055\"\n", "", 1)).expect_err("no kind");
    assert!(e.contains("kind"), "{e}");
}

#[test]
fn dephy_errors_name_the_key_and_range() {
    let base = paper_toml();
    let cases = [
        (
            "heartbeat_ms = 50 ",
            "heartbeat_ms = 20 ",
            "hw.dephy.heartbeat_ms",
            "50",
        ),
        (
            "firmware = \"10.5.0\"",
            "firmware = \"10.5\"",
            "hw.dephy.firmware",
            "major.minor.patch",
        ),
        (
            "port = \"/dev/ttyACM1\"",
            "port = \"/dev/ttyACM0\"",
            "hw.ankle.actpack.port",
            "different from",
        ),
        (
            "shank_imu = \"ankle\"",
            "shank_imu = \"foot\"",
            "hw.dephy.shank_imu",
            "knee | ankle | none",
        ),
        (
            "gear_ratio = 41.5\nkt",
            "gear_ratio = 0.5\nkt",
            "hw.knee.actpack.gear_ratio",
            "1",
        ),
        ("baud = 230400", "baud = 230000", "hw.dephy.baud", "230400"),
        (
            "shank_imu_mounting = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]",
            "shank_imu_mounting = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]",
            "hw.dephy.shank_imu_mounting",
            "rotation",
        ),
        (
            "[hw.ankle.actpack]",
            "[hw.ankle.actuator]\nmodel = \"AK80-9\"\ncan_id = 105\nbelt_ratio = 4.6\n\
             kt_nm_per_a = 0.115\ndirection = 1\nzero_deg = 0.0\ndrive_timeout_ms = 100.0\n\n\
             [hw.ankle.actpack]",
            "hw.ankle",
            "exactly one of",
        ),
        (
            "args = [\"--backend\", \"dephy\"]",
            "args = [\"--backend\", \"can\"]",
            "process.args",
            "--backend dephy",
        ),
    ];
    for (from, to, key, allowed) in cases {
        assert!(base.contains(from), "{from}");
        let e = parse_paper(&base.replacen(from, to, 1)).expect_err(to);
        assert!(e.contains(key) && e.contains(allowed), "{to}: {e}");
        assert!(e.contains("osl-paper-leg.toml"), "{e}");
    }
    // Without [hw.dephy] the ActPacks have no library.
    let a = base.find("[hw.dephy]").expect("dephy table");
    let b = base.find("[hw.knee.actpack]").expect("knee table");
    let e = parse_paper(&format!("{}{}", &base[..a], &base[b..])).expect_err("no dephy");
    assert!(e.contains("hw.dephy") && e.contains("missing"), "{e}");
    // The AK leg refuses --backend dephy.
    let e = parse(&hw_toml().replacen("\"--backend\", \"can\"", "\"--backend\", \"dephy\"", 1))
        .expect_err("AK leg, dephy backend");
    assert!(
        e.contains("process.args") && e.contains("--backend can"),
        "{e}"
    );
}
