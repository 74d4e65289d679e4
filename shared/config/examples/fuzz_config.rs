//! Random-mutation fuzzing of the rt-config parser on the shipped hardware config: each execution
//! flips, inserts or deletes a few bytes of `rt-config/osl-hw.toml` and parses it; every outcome is
//! a config or an error naming the file, never a panic. Not coverage-guided.
//!
//! `cargo run --release -p osl-config --example fuzz_config -- 100000`

use std::path::Path;

use osl_config::RtConfig;
use rand::{Rng, SeedableRng};

fn main() {
    let n: u64 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(10_000);
    let base = include_str!("../../../rt-config/osl-hw.toml")
        .as_bytes()
        .to_vec();
    // Named as a file beside sim.toml, so the copy's `extends` resolves as the shipped one's.
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config");
    let named = dir.join("fuzz.toml");
    let base_file = dir.join("sim.toml").display().to_string();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0xC0F1_0006);
    let (mut ok, mut refused) = (0u64, 0u64);
    let t0 = std::time::Instant::now();
    for _ in 0..n {
        let mut t = base.clone();
        for _ in 0..rng.random_range(1..=4) {
            let i = rng.random_range(0..t.len());
            match rng.random_range(0..3) {
                0 => t[i] = rng.random_range(0x20..0x7F),
                1 => t.insert(i, rng.random_range(0x20..0x7F)),
                _ => {
                    t.remove(i);
                }
            }
        }
        let text = String::from_utf8_lossy(&t);
        match RtConfig::parse(&text, &named) {
            Ok(_) => ok += 1,
            Err(e) => {
                let m = e.to_string();
                // A mutated `extends` names a missing base, which is the error's file.
                assert!(
                    m.starts_with(&named.display().to_string())
                        || m.starts_with(&base_file)
                        || m.contains("cannot read"),
                    "{m}"
                );
                refused += 1;
            }
        }
    }
    println!(
        "rt-config parse {n} executions: {ok} accepted, {refused} refused with file/key, 0 panics"
    );
    println!("{:.1} s", t0.elapsed().as_secs_f64());
}
