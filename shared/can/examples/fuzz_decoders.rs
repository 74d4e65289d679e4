//! Random-input fuzzing of every CAN decoder (AK servo feedback and commands, MIT replies and
//! requests, Linux error frames into the bus-health state machine): N random frames, each through
//! every decoder, counting outcomes. Not coverage-guided (cargo-fuzz needs a nightly toolchain);
//! the property tests in `tests/decoders_prop.rs` cover the structured cases and run in CI.
//!
//! `cargo run --release -p osl-can --example fuzz_decoders -- 10000000`

use osl_can::ak::{AK10_9, AK80_9, mit, servo};
use osl_can::{BusHealth, CanFrame, ErrorFrame};
use rand::{Rng, SeedableRng};

fn main() {
    let n: u64 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(1_000_000);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x05C4_0006);
    let (mut ok, mut rejected) = ([0u64; 4], [0u64; 4]);
    let mut health = BusHealth::default();
    let t0 = std::time::Instant::now();
    for _ in 0..n {
        let ext: bool = rng.random();
        let id = if ext {
            rng.random::<u32>() & 0x1FFF_FFFF
        } else {
            rng.random::<u32>() & 0x7FF
        };
        let len = rng.random_range(0..=8usize);
        let mut data = [0u8; 8];
        rng.fill(&mut data[..len]);
        // Bias a quarter of the frames toward the AK ids so the decoders get past the id checks.
        let id = if rng.random_range(0..4) == 0 {
            (id & !0xFF) | 0x68
        } else {
            id
        };
        let f = CanFrame::new(id, ext, &data[..len]).expect("id masked, len <= 8");
        let expect = 0x68;
        let m = if rng.random() { AK80_9 } else { AK10_9 };
        let r = [
            servo::decode_feedback(&f, expect).is_ok(),
            servo::decode_command(&f).is_ok(),
            mit::decode_reply(&f, expect, &m.mit).is_ok(),
            mit::decode_request(&f, &m.mit).is_ok(),
        ];
        for (i, good) in r.iter().enumerate() {
            if *good {
                ok[i] += 1;
            } else {
                rejected[i] += 1;
            }
        }
        health.on_error_frame(&ErrorFrame::from_raw(f.id(), f.data()));
    }
    let names = [
        "servo feedback",
        "servo command",
        "MIT reply",
        "MIT request",
    ];
    for i in 0..4 {
        println!(
            "{:15} {n} executions: {} decoded, {} rejected (counted), 0 panics",
            names[i], ok[i], rejected[i]
        );
    }
    println!(
        "error frames    {n} executions into BusHealth: {} counted, {} bus-off entries, {} restarts",
        health.error_frames, health.bus_off_events, health.restarts
    );
    println!("{:.1} s", t0.elapsed().as_secs_f64());
}
