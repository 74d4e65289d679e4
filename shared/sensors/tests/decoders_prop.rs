//! Property tests over the I²C payload decoders: arbitrary register bytes never panic, packing
//! round-trips, a decoded angle is always inside [-π, π), and a decoded IMU sample is finite and
//! within the `i16` span's physical range.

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
