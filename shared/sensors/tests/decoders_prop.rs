//! Property tests over the payload decoders: arbitrary register bytes never panic, packing
//! round-trips, a decoded angle is always inside [-π, π), and a decoded IMU sample is finite and
//! within the `i16` span's physical range; arbitrary byte streams never panic the MIP parser,
//! whatever it emits is a valid packet, and chunking does not change what it emits.

use osl_sensors::mip::{self, Packet, Parser};
use osl_sensors::strain_amp::{self, Format};
use osl_sensors::{SensorError, as5048b, bno055};
use proptest::prelude::*;

proptest! {
    #[test]
    fn encoder_block_never_panics(b in any::<[u8; 6]>()) {
        if let Ok(r) = as5048b::decode(&b) {
            prop_assert!(r.angle < 16384 && r.magnitude < 16384);
            let a = as5048b::counts_to_rad(r.angle);
            prop_assert!((-core::f32::consts::PI..core::f32::consts::PI).contains(&a));
        } else {
            prop_assert!(b[1] & as5048b::diag::OCF == 0 || b[1] & as5048b::diag::COF != 0);
        }
    }

    #[test]
    fn encoder_registers_round_trip(c in 0u16..16384, m in 0u16..16384, agc in any::<u8>()) {
        let r = as5048b::decode(&as5048b::registers(c, agc, as5048b::diag::OCF, m)).expect("valid");
        prop_assert_eq!((r.angle, r.magnitude, r.agc), (c, m, agc));
    }

    #[test]
    fn amplifier_payload_never_panics(b in proptest::collection::vec(any::<u8>(), 0..16)) {
        for f in [Format::Packed12, Format::Legacy16] {
            if let Some(ch) = strain_amp::unpack(f, &b) {
                prop_assert!(ch.iter().all(|c| *c <= strain_amp::FULL_SCALE));
            } else {
                prop_assert!(b.len() < f.read_len());
            }
        }
    }

    #[test]
    fn amplifier_pack_round_trip(ch in any::<[u16; 6]>()) {
        let ch = ch.map(|c| c & 0xFFF);
        prop_assert_eq!(strain_amp::unpack(Format::Packed12, &strain_amp::pack(&ch)), Some(ch));
    }

    #[test]
    fn mip_parser_never_panics_and_emits_only_valid_packets(
        stream in proptest::collection::vec(any::<u8>(), 0..2000),
        // Biasing towards sync bytes makes false headers (and so the rescan path) common.
        syncs in proptest::collection::vec((any::<prop::sample::Index>(), any::<bool>()), 0..40),
    ) {
        let mut stream = stream;
        if !stream.is_empty() {
            for (i, two) in &syncs {
                let at = i.index(stream.len());
                stream[at] = mip::SYNC1;
                if *two && at + 1 < stream.len() {
                    stream[at + 1] = mip::SYNC2;
                }
            }
        }
        let mut p = Parser::new();
        let mut emitted = 0u64;
        let mut ok = true;
        p.feed(&stream, |pk| {
            emitted += 1;
            let b = pk.bytes();
            let n = b.len();
            ok &= mip::checksum(&b[..n - 2]) == b[n - 2..]
                && Packet::parse(b).is_ok()
                && mip::fields_well_formed(pk.payload());
            // Decoding whatever came out must not panic either.
            let _ = mip::decode_sensor(&pk);
        });
        prop_assert!(ok, "an emitted packet failed its own checks");
        prop_assert_eq!(emitted, p.stats.packets);
        prop_assert!(p.pending() < mip::MAX_PACKET);
    }

    #[test]
    fn mip_parser_chunking_does_not_matter(
        stream in proptest::collection::vec(any::<u8>(), 0..1500),
        cuts in proptest::collection::vec(any::<prop::sample::Index>(), 0..20),
        accel in any::<[f32; 3]>(),
        gyro in any::<[f32; 3]>(),
    ) {
        // Garbage, a real packet, more garbage, in one piece and in arbitrary pieces.
        let mut s = stream.clone();
        s.extend_from_slice(mip::sensor_packet(accel, gyro).bytes());
        s.extend_from_slice(&stream);
        let whole = {
            let mut p = Parser::new();
            let mut v = Vec::new();
            p.feed(&s, |pk| v.push(pk.bytes().to_vec()));
            (v, p.stats)
        };
        let mut at: Vec<usize> = cuts.iter().map(|i| i.index(s.len() + 1)).collect();
        at.sort_unstable();
        let mut p = Parser::new();
        let mut v = Vec::new();
        let mut prev = 0;
        for c in at.into_iter().chain([s.len()]) {
            p.feed(&s[prev..c], |pk| v.push(pk.bytes().to_vec()));
            prev = c;
        }
        prop_assert_eq!(&v, &whole.0);
        prop_assert_eq!(p.stats, whole.1);
    }

    #[test]
    fn mip_packet_found_after_garbage_without_sync_bytes(
        garbage in proptest::collection::vec(any::<u8>().prop_filter("no sync", |b| *b != mip::SYNC1), 0..600),
        accel in any::<[f32; 3]>(),
        gyro in any::<[f32; 3]>(),
    ) {
        let pkt = mip::sensor_packet(accel, gyro);
        let mut s = garbage.clone();
        s.extend_from_slice(pkt.bytes());
        let mut p = Parser::new();
        let mut v = Vec::new();
        p.feed(&s, |pk| v.push(pk.bytes().to_vec()));
        prop_assert_eq!(v, vec![pkt.bytes().to_vec()]);
        prop_assert_eq!(p.stats.discarded_bytes, garbage.len() as u64);
        let got = mip::decode_sensor(&Packet::parse(pkt.bytes()).expect("valid"))
            .expect("sensor")
            .expect("set 0x80");
        // Bit-exact round trip, NaN payloads included.
        prop_assert_eq!(got.accel_g.map(f32::to_bits), accel.map(f32::to_bits));
        prop_assert_eq!(got.gyro_rad_s.map(f32::to_bits), gyro.map(f32::to_bits));
    }

    #[test]
    fn imu_block_never_panics(b in any::<[u8; 18]>()) {
        match bno055::decode(&b) {
            Ok(r) => {
                for v in r.acc {
                    let a = bno055::acc_m_s2(v);
                    prop_assert!(a.is_finite() && a.abs() < 327.67);
                }
                for v in r.gyr {
                    let g = bno055::gyr_rad_s(v);
                    // The i16 span is the ±1000 °/s range.
                    prop_assert!(g.is_finite() && g.abs() < 1000f32.to_radians());
                }
                let t = bno055::sagittal_tilt_rad(r.acc.map(bno055::acc_m_s2));
                prop_assert!(t.is_finite());
            }
            Err(SensorError::Saturated(ch)) => {
                prop_assert!(ch < 6);
                let off = if ch < 3 { 2 * ch as usize } else { 12 + 2 * (ch as usize - 3) };
                let v = i16::from_le_bytes([b[off], b[off + 1]]);
                prop_assert!(v == i16::MAX || v == i16::MIN);
            }
            Err(e) => prop_assert!(false, "unexpected {e:?}"),
        }
    }

    #[test]
    fn imu_registers_round_trip(acc in any::<[i16; 3]>(), gyr in any::<[i16; 3]>()) {
        let clamp = |v: [i16; 3]| v.map(|x| x.clamp(i16::MIN + 1, i16::MAX - 1));
        let (acc, gyr) = (clamp(acc), clamp(gyr));
        let r = bno055::decode(&bno055::registers(acc, gyr)).expect("off the rails");
        prop_assert_eq!((r.acc, r.gyr), (acc, gyr));
    }

    #[test]
    fn imu_status_block_never_panics(s in any::<[u8; 5]>()) {
        let r = bno055::check_status(&s);
        if s == bno055::RUNNING_STATUS {
            prop_assert!(r.is_ok());
        }
        if s[0] == bno055::SYS_STATUS_ERROR {
            prop_assert!(r.is_err());
        }
    }
}
