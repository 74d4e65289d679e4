//! Property tests over the I²C payload decoders: arbitrary register bytes never panic, packing
//! round-trips, and a decoded angle is always inside [-π, π).

use osl_sensors::as5048b;
use osl_sensors::strain_amp::{self, Format};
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
}
