//! Property tests over every CAN decoder: arbitrary frames never panic, and every value a codec
//! can encode decodes back within one quantisation step. (`PROPTEST_CASES` raises the count for a
//! long fuzzing run; CI runs the default 256 per property.)

use osl_can::ak::{AK10_9, AK80_9, mit, servo};
use osl_can::{CanFrame, ErrorFrame};
use proptest::prelude::*;

fn any_frame() -> impl Strategy<Value = CanFrame> {
    (
        any::<bool>(),
        any::<u32>(),
        proptest::collection::vec(any::<u8>(), 0..=8),
    )
        .prop_map(|(ext, id, data)| {
            let id = if ext { id & 0x1FFF_FFFF } else { id & 0x7FF };
            CanFrame::new(id, ext, &data).expect("id masked, len <= 8")
        })
}

proptest! {
    #[test]
    fn decoders_never_panic(f in any_frame(), expect in any::<u8>()) {
        for m in [AK80_9, AK10_9] {
            let _ = servo::decode_feedback(&f, expect);
            let _ = servo::decode_command(&f);
            let _ = mit::decode_reply(&f, expect, &m.mit);
            let _ = mit::decode_request(&f, &m.mit);
        }
        let e = ErrorFrame::from_raw(f.id(), f.data());
        let mut h = osl_can::BusHealth::default();
        h.on_error_frame(&e);
        prop_assert_eq!(h.error_frames, 1);
    }

    #[test]
    fn servo_feedback_round_trip(pos in -32768i16..=32767, spd in any::<i16>(), cur in any::<i16>(),
                                 temp in any::<i8>(), code in 0u8..=18, id in any::<u8>()) {
        let mut d = [0u8; 8];
        d[0..2].copy_from_slice(&pos.to_be_bytes());
        d[2..4].copy_from_slice(&spd.to_be_bytes());
        d[4..6].copy_from_slice(&cur.to_be_bytes());
        d[6] = temp as u8;
        d[7] = code;
        let f = CanFrame::new_ext((servo::FEEDBACK_PACKET << 8) | u32::from(id), &d).expect("fits");
        let fb = servo::decode_feedback(&f, id).expect("valid feedback");
        prop_assert_eq!(servo::encode_feedback(&fb), f);
    }

    #[test]
    fn servo_current_round_trip(a in -60.0f32..=60.0, id in any::<u8>()) {
        let e = servo::encode(id, &servo::Command::Current(a), &AK80_9);
        prop_assert!(!e.saturated);
        let (rid, c) = servo::decode_command(&e.frame).expect("decodes");
        prop_assert_eq!(rid, id);
        match c {
            servo::Command::Current(b) => prop_assert!((a - b).abs() <= 0.0005 + 1e-6 * a.abs()),
            other => prop_assert!(false, "not a current command: {:?}", other),
        }
    }

    #[test]
    fn servo_current_saturates(a in prop_oneof![-1e12f32..-60.001, 60.001f32..1e12]) {
        let e = servo::encode(1, &servo::Command::Current(a), &AK80_9);
        prop_assert!(e.saturated);
        let (_, c) = servo::decode_command(&e.frame).expect("decodes");
        prop_assert_eq!(c, servo::Command::Current(60.0f32.copysign(a)));
    }

    #[test]
    fn mit_round_trip(p in -12.5f32..=12.5, v in -50.0f32..=50.0, kp in 0.0f32..=500.0,
                      kd in 0.0f32..=5.0, t in -18.0f32..=18.0) {
        let l = AK80_9.mit;
        let c = mit::MitCommand { p, v, kp, kd, t_ff: t };
        let e = mit::encode(5, &c, &l);
        let (_, r) = mit::decode_request(&e.frame, &l).expect("decodes");
        let mit::Request::Command(b) = r else {
            // The encoder never produces the special frames (enter/exit/zero).
            prop_assert!(false, "command decoded as {:?}", r);
            return Ok(());
        };
        let half_step = |span: f32, bits: u32| 0.5 * span / ((1u32 << bits) - 1) as f32 + 1e-4;
        prop_assert!((b.p - p).abs() <= half_step(25.0, 16));
        prop_assert!((b.v - v).abs() <= half_step(100.0, 12));
        prop_assert!((b.kp - kp).abs() <= half_step(500.0, 12));
        prop_assert!((b.kd - kd).abs() <= half_step(5.0, 12));
        prop_assert!((b.t_ff - t).abs() <= half_step(36.0, 12));
    }
}
