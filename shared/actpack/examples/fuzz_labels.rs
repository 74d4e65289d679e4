//! Random-input fuzzing of what the Dephy driver takes from the vendor's library: label lists
//! (shuffled, missing, duplicated, garbled names) through the label mapping, reads of any length
//! and content through the sample decoder, encoded firmware versions through the decoder, and
//! raw samples through the unit conversions. Counts outcomes; a panic aborts the run. Not
//! coverage-guided (cargo-fuzz needs a nightly toolchain); `tests/labels_prop.rs` runs in CI.
//!
//! `cargo run --release -p osl-actpack --example fuzz_labels -- 10000000`

use osl_actpack::ffi::decode_version;
use osl_actpack::labels::{Fields, REQUIRED};
use osl_actpack::units::{self, Motor};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};

const EXTRA: [&str; 6] = [
    "genvar_0",
    "mot_acc",
    "batt_curr",
    "status_mn",
    "status_re",
    "ank_ang",
];

fn main() {
    let n: u64 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(1_000_000);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0xD3F4_0021);
    let motor = Motor {
        gear_ratio: 41.5,
        kt_nm_per_a: 0.1133,
        direction: -1.0,
        max_current_ma: 25_000.0,
    };
    let (mut mapped, mut refused, mut decoded, mut short, mut versions) =
        (0u64, 0u64, 0u64, 0u64, 0u64);
    let mut raw = vec![0i32; 64];
    let t0 = std::time::Instant::now();
    for _ in 0..n {
        let mut labels: Vec<String> = REQUIRED
            .iter()
            .chain(EXTRA.iter())
            .map(|s| s.to_string())
            .collect();
        labels.shuffle(&mut rng);
        match rng.random_range(0..6) {
            0 => {
                let i = rng.random_range(0..labels.len());
                labels.remove(i);
            }
            1 => {
                let i = rng.random_range(0..labels.len());
                let dup = labels[i].clone();
                labels.push(dup);
            }
            2 => {
                let i = rng.random_range(0..labels.len());
                let mut b = labels[i].clone().into_bytes();
                let j = rng.random_range(0..b.len());
                b[j] = rng.random_range(b'a'..=b'z');
                labels[i] = String::from_utf8_lossy(&b).into_owned();
            }
            _ => {}
        }
        let f = match Fields::map(&labels) {
            Ok(f) => {
                mapped += 1;
                f
            }
            Err(_) => {
                refused += 1;
                continue;
            }
        };
        let len = rng.random_range(0..=raw.len());
        rng.fill(&mut raw[..len]);
        match f.decode(&raw[..len]) {
            Some(s) => {
                decoded += 1;
                let zero = i64::from(rng.random::<i32>());
                let a = motor.joint_angle_rad(s.mot_ang, zero);
                let _ = motor.counts_for_angle(f64::from(a), zero);
                let _ = motor.joint_velocity_rad_s(s.mot_vel);
                let _ = motor.torque_for_current(f64::from(s.mot_cur));
                let _ = s.accel.map(units::acc_m_s2);
                let _ = s.gyro.map(units::gyro_rad_s);
                let _ = motor.current_for_torque(f64::from(f32::from_bits(rng.random())));
                let _ = motor.impedance_gains(
                    f64::from(f32::from_bits(rng.random())),
                    f64::from(s.mot_vel),
                );
            }
            None => short += 1,
        }
        if decode_version(rng.random()).is_some() {
            versions += 1;
        }
    }
    println!(
        "{n} inputs in {:.1} s: label lists mapped {mapped}, refused {refused}; reads decoded {decoded}, \
         too short {short}; random words that are versions {versions}; 0 panics",
        t0.elapsed().as_secs_f64()
    );
}
