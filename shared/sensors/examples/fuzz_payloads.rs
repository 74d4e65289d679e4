//! Random-input fuzzing of the I²C payload decoders (AS5048B register block, strain amplifier in
//! both firmware layouts, the load-cell driver's read path on a register file that returns
//! random bytes, and the BNO055 driver's read path the same way; the MicroStrain MIP stream parser
//! and sensor-packet decoder on random bytes mixed with valid and corrupted packets): N executions
//! each, outcomes counted. Not coverage-guided.
//!
//! `cargo run --release -p osl-sensors --example fuzz_payloads -- 10000000`

use std::path::Path;

use osl_sensors::as5048b;
use osl_sensors::bno055::{self, Bno055, ImuCfg};
use osl_sensors::i2c::MemI2c;
use osl_sensors::loadcell::{Calibration, Loadcell, LoadcellCfg, OSL_STANDARD_MOUNTING};
use osl_sensors::mip::{self, Parser};
use osl_sensors::strain_amp::{self, Format};
use osl_sensors::{SensorDevice, SensorError};
use rand::{Rng, SeedableRng};

fn main() {
    let n: u64 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(1_000_000);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x12C0_0006);
    let cal = Calibration::parse(
        "model = \"f\"\nserial = \"f\"\nmatrix = [[1,2,3,4,5,6],[6,5,4,3,2,1],[1,0,1,0,1,0],\
         [0,1,0,1,0,1],[1,1,1,1,1,1],[-1,2,-3,4,-5,6]]\n",
        Path::new("fuzz.toml"),
    )
    .expect("calibration");
    let regs = MemI2c::new();
    let mut lc = Loadcell::new(
        regs.clone(),
        LoadcellCfg {
            calibration: cal,
            gain: 125.0,
            format: Format::Packed12,
            axes: OSL_STANDARD_MOUNTING,
            fail_limit: 5,
            broken_wire_samples: 1_000_000_000,
        },
    );
    lc.start_zeroing(1000);
    let imu_regs = MemI2c::new();
    let mut imu = Bno055::new(
        imu_regs.clone(),
        ImuCfg {
            name: "fuzz_imu",
            // A 30° rotation about y: the products are not trivial.
            mounting: [
                [0.866_025, 0.0, 0.5],
                [0.0, 1.0, 0.0],
                [-0.5, 0.0, 0.866_025],
            ],
            external_crystal: false,
            fail_limit: 5,
            stuck_reads: bno055::STUCK_READS,
        },
    );
    let (mut imu_ok, mut imu_bad) = (0u64, 0u64);
    let mut parser = Parser::new();
    let (mut mip_samples, mut mip_refused, mut mip_injected) = (0u64, 0u64, 0u64);
    let mut mip_attitudes = 0u64;
    let (mut enc_ok, mut enc_bad, mut amp_ok, mut lc_ok, mut lc_bad) =
        (0u64, 0u64, 0u64, 0u64, 0u64);
    let t0 = std::time::Instant::now();
    for _ in 0..n {
        let mut b = [0u8; 12];
        rng.fill(&mut b);
        match as5048b::decode(&[b[0], b[1], b[2], b[3], b[4], b[5]]) {
            Ok(r) => {
                assert!(r.angle < 16384);
                enc_ok += 1;
            }
            Err(_) => enc_bad += 1,
        }
        let len = rng.random_range(0..=12usize);
        for f in [Format::Packed12, Format::Legacy16] {
            if let Some(ch) = strain_amp::unpack(f, &b[..len]) {
                assert!(ch.iter().all(|c| *c <= strain_amp::FULL_SCALE));
                amp_ok += 1;
            }
        }
        regs.set(strain_amp::REG_CH1_H, &b[..10]);
        match lc.read(0) {
            Ok(r) => {
                assert!(r.wrench.iter().all(|x| x.is_finite()));
                lc_ok += 1;
            }
            Err(SensorError::Saturated(_) | SensorError::BrokenWire(_)) => lc_bad += 1,
            Err(e) => panic!("unexpected {e}"),
        }
        // Random data, and a status block that is random half of the time.
        let mut d = [0u8; bno055::DATA_LEN];
        rng.fill(&mut d);
        imu_regs.set(bno055::reg::ACC_DATA_X_LSB, &d);
        let mut st = bno055::RUNNING_STATUS;
        if rng.random::<bool>() {
            rng.fill(&mut st);
        }
        imu_regs.set(bno055::reg::SYS_STATUS, &st);
        match imu.read(0) {
            Ok(r) => {
                assert!(
                    r.acc_m_s2
                        .iter()
                        .chain(&r.gyro_rad_s)
                        .all(|x| x.is_finite())
                );
                assert!(bno055::sagittal_tilt_rad(r.acc_m_s2).is_finite());
                imu_ok += 1;
            }
            Err(SensorError::Saturated(_) | SensorError::Invalid(_)) => imu_bad += 1,
            Err(e) => panic!("unexpected {e}"),
        }
        // A serial chunk: random bytes, sometimes a sensor packet (intact or with one byte
        // flipped) at a random point, so that the parser's resync and rescan paths all run.
        let mut chunk = [0u8; 128];
        let len = rng.random_range(0..=64usize);
        rng.fill(&mut chunk[..len]);
        let mut used = len;
        if rng.random_range(0..4u8) == 0 {
            let f = |r: &mut rand_chacha::ChaCha8Rng| f32::from_bits(r.random::<u32>());
            // Half sensor packets, half filter attitudes (random matrices, random valid flag).
            let pkt = if rng.random::<bool>() {
                mip::sensor_packet(
                    [f(&mut rng), f(&mut rng), f(&mut rng)],
                    [f(&mut rng), f(&mut rng), f(&mut rng)],
                )
            } else {
                // Random bits, or a real attitude (pitch about y) so the accepted path runs too.
                let m = if rng.random::<bool>() {
                    [0; 3].map(|_| [f(&mut rng), f(&mut rng), f(&mut rng)])
                } else {
                    let (sn, cs) = rng.random_range(-3.2f32..3.2).sin_cos();
                    [[cs, 0.0, -sn], [0.0, -1.0, 0.0], [-sn, 0.0, -cs]]
                };
                mip::filter_packet(m, rng.random::<bool>())
            };
            let b = pkt.bytes();
            let at = rng.random_range(0..=len);
            chunk.copy_within(at..len, at + b.len());
            chunk[at..at + b.len()].copy_from_slice(b);
            if rng.random::<bool>() {
                let k = at + rng.random_range(0..b.len());
                chunk[k] ^= 1 << rng.random_range(0..8u32);
            }
            used = len + b.len();
            mip_injected += 1;
        }
        parser.feed(&chunk[..used], |p| {
            let bytes = p.bytes();
            let n = bytes.len();
            assert_eq!(mip::checksum(&bytes[..n - 2]), [bytes[n - 2], bytes[n - 1]]);
            match mip::decode_sensor(&p) {
                Ok(Some(_)) => mip_samples += 1,
                Ok(None) | Err(_) => mip_refused += 1,
            }
            if let Ok(Some(up)) = mip::decode_up(&p) {
                assert!(up.iter().all(|x| x.is_finite()));
                assert!(bno055::sagittal_tilt_rad(up).is_finite());
                mip_attitudes += 1;
            }
        });
    }
    println!(
        "AS5048B block   {n} executions: {enc_ok} valid, {enc_bad} refused (OCF/COF), 0 panics"
    );
    println!(
        "strain amp      {} executions (both layouts): {amp_ok} unpacked, rest too short, 0 panics",
        2 * n
    );
    println!(
        "load-cell read  {n} executions: {lc_ok} finite wrenches, {lc_bad} at a rail (counted), 0 panics"
    );
    println!(
        "BNO055 read     {n} executions: {imu_ok} finite samples, {imu_bad} refused (status, rail, stuck), 0 panics"
    );
    let st = parser.stats;
    println!(
        "MIP stream      {n} chunks ({mip_injected} with a packet, half of them corrupted): \
         {} packets ({mip_samples} sensor samples, {mip_attitudes} valid attitudes, \
         {mip_refused} other or refused), {} bad checksums, {} malformed, {} bytes discarded, \
         0 panics",
        st.packets, st.bad_checksums, st.malformed, st.discarded_bytes
    );
    println!("{:.1} s", t0.elapsed().as_secs_f64());
}
