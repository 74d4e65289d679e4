//! AK MIT (impedance) mode: standard identifier = controller id, 8-byte packed fixed-point command
//! `p(16) v(12) kp(12) kd(12) t(12)`; the reply carries the controller id in byte 0, then
//! `p(16) v(12) i(12)`, temperature + 40 and an error code.
//!
//! Every field maps linearly onto `[min, max]` with `2^bits - 1` steps, so encode and decode are
//! exact inverses at the range ends (the manual's example divides by `2^bits`, which overflows the
//! field at `max`). The model limits must be the motor firmware's own; [`super::AK80_9`] and
//! [`super::AK10_9`] carry the values published for them.

use super::{DecodeError, sat};
use crate::frame::CanFrame;

/// The ranges a model's firmware maps its fixed-point fields onto (all symmetric except gains).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MitLimits {
    /// Position range ±p_max, rad (output shaft).
    pub p_max: f32,
    /// Velocity range ±v_max, rad/s (output shaft).
    pub v_max: f32,
    /// Torque range ±t_max, Nm (output shaft).
    pub t_max: f32,
    /// Stiffness range 0..kp_max, Nm/rad.
    pub kp_max: f32,
    /// Damping range 0..kd_max, Nm s/rad.
    pub kd_max: f32,
}

/// Special 8-byte commands.
pub mod special {
    /// Enter motor control mode (power on).
    pub const ENTER: [u8; 8] = [0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFC];
    /// Exit motor control mode (power off).
    pub const EXIT: [u8; 8] = [0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFD];
    /// Set the present position as zero.
    pub const SET_ZERO: [u8; 8] = [0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFE];
}

/// One impedance command at the output shaft: `τ = t_ff + kp (p - θ) + kd (v - θ̇)`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MitCommand {
    /// Position set-point, rad.
    pub p: f32,
    /// Velocity set-point, rad/s.
    pub v: f32,
    /// Stiffness, Nm/rad.
    pub kp: f32,
    /// Damping, Nm s/rad.
    pub kd: f32,
    /// Feed-forward torque, Nm.
    pub t_ff: f32,
}

fn to_uint(x: f32, lo: f32, hi: f32, bits: u32) -> (u32, bool) {
    let (c, clamped) = if x.is_nan() {
        // NaN gains/torques become the range's zero-ish end: 0 for gains, the middle (0) for
        // symmetric fields (handled by the caller passing 0 for NaN).
        (lo.max(0.0).min(hi), true)
    } else {
        let c = x.clamp(lo, hi);
        (c, c != x)
    };
    let steps = ((1u32 << bits) - 1) as f32;
    (((c - lo) * steps / (hi - lo)).round() as u32, clamped)
}

fn to_float(u: u32, lo: f32, hi: f32, bits: u32) -> f32 {
    let steps = ((1u32 << bits) - 1) as f32;
    u as f32 * (hi - lo) / steps + lo
}

/// An encoded MIT command and whether a field was saturated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Encoded {
    /// The frame.
    pub frame: CanFrame,
    /// Some field was outside its range (or NaN) and was clamped.
    pub saturated: bool,
}

fn frame(id: u8, d: &[u8; 8]) -> CanFrame {
    CanFrame::new_std(u32::from(id), d).unwrap_or_else(|_| unreachable!("8 bytes, 8-bit id"))
}

/// A special command frame (enter, exit, set zero) for controller `id`.
pub fn special_frame(id: u8, which: &[u8; 8]) -> CanFrame {
    frame(id, which)
}

/// Packs `c` for controller `id`.
pub fn encode(id: u8, c: &MitCommand, l: &MitLimits) -> Encoded {
    let mut saturated = false;
    let mut sym = |x: f32, m: f32, bits: u32| {
        let (x, s0) = sat(x, m);
        let (u, s1) = to_uint(x, -m, m, bits);
        saturated |= s0 | s1;
        u
    };
    let p = sym(c.p, l.p_max, 16);
    let v = sym(c.v, l.v_max, 12);
    let t = sym(c.t_ff, l.t_max, 12);
    let (kp, s_kp) = to_uint(c.kp, 0.0, l.kp_max, 12);
    let (kd, s_kd) = to_uint(c.kd, 0.0, l.kd_max, 12);
    saturated |= s_kp | s_kd;
    let mut d = [
        (p >> 8) as u8,
        (p & 0xFF) as u8,
        (v >> 4) as u8,
        (((v & 0xF) << 4) | (kp >> 8)) as u8,
        (kp & 0xFF) as u8,
        (kd >> 4) as u8,
        (((kd & 0xF) << 4) | (t >> 8)) as u8,
        (t & 0xFF) as u8,
    ];
    // With every other field at its maximum, a torque within 3 LSB of t_max packs into one of the
    // special frames (enter/exit/zero): the motor would switch mode instead. One LSB less torque.
    if d[..7] == [0xFF; 7] && (0xFC..=0xFE).contains(&d[7]) {
        d[7] = 0xFB;
        saturated = true;
    }
    Encoded {
        frame: frame(id, &d),
        saturated,
    }
}

/// What a MIT-mode frame to a motor means.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Request {
    /// Enter motor control mode.
    Enter,
    /// Exit motor control mode.
    Exit,
    /// Zero the position.
    SetZero,
    /// An impedance command.
    Command(MitCommand),
}

/// Decodes a frame sent to a motor (for simulated motors and bus monitors): controller id and
/// request.
pub fn decode_request(f: &CanFrame, l: &MitLimits) -> Result<(u8, Request), DecodeError> {
    if f.is_extended() {
        return Err(DecodeError::IdFormat);
    }
    let d: [u8; 8] = f
        .data()
        .try_into()
        .map_err(|_| DecodeError::Length(f.data().len()))?;
    let id = (f.id() & 0xFF) as u8;
    let r = match d {
        special::ENTER => Request::Enter,
        special::EXIT => Request::Exit,
        special::SET_ZERO => Request::SetZero,
        _ => {
            let d = d.map(u32::from);
            let p = (d[0] << 8) | d[1];
            let v = (d[2] << 4) | (d[3] >> 4);
            let kp = ((d[3] & 0xF) << 8) | d[4];
            let kd = (d[5] << 4) | (d[6] >> 4);
            let t = ((d[6] & 0xF) << 8) | d[7];
            Request::Command(MitCommand {
                p: to_float(p, -l.p_max, l.p_max, 16),
                v: to_float(v, -l.v_max, l.v_max, 12),
                kp: to_float(kp, 0.0, l.kp_max, 12),
                kd: to_float(kd, 0.0, l.kd_max, 12),
                t_ff: to_float(t, -l.t_max, l.t_max, 12),
            })
        }
    };
    Ok((id, r))
}

/// MIT-mode error codes (reply byte 7).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MitFault {
    /// 0: none.
    None,
    /// 1: motor over-temperature.
    OverTemperature,
    /// 2: over-current.
    OverCurrent,
    /// 3: over-voltage.
    OverVoltage,
    /// 4: under-voltage.
    UnderVoltage,
    /// 5: encoder fault.
    Encoder,
    /// 6: MOSFET over-temperature.
    MosfetOverTemperature,
    /// 7: motor stall (locked rotor).
    Stall,
    /// A code the manual does not list.
    Unknown(u8),
}

impl MitFault {
    /// Decodes byte 7.
    pub fn from_code(c: u8) -> MitFault {
        match c {
            0 => MitFault::None,
            1 => MitFault::OverTemperature,
            2 => MitFault::OverCurrent,
            3 => MitFault::OverVoltage,
            4 => MitFault::UnderVoltage,
            5 => MitFault::Encoder,
            6 => MitFault::MosfetOverTemperature,
            7 => MitFault::Stall,
            x => MitFault::Unknown(x),
        }
    }

    /// The wire value.
    pub fn code(self) -> u8 {
        match self {
            MitFault::None => 0,
            MitFault::OverTemperature => 1,
            MitFault::OverCurrent => 2,
            MitFault::OverVoltage => 3,
            MitFault::UnderVoltage => 4,
            MitFault::Encoder => 5,
            MitFault::MosfetOverTemperature => 6,
            MitFault::Stall => 7,
            MitFault::Unknown(x) => x,
        }
    }

    /// True for any fault.
    pub fn is_fault(self) -> bool {
        self != MitFault::None
    }
}

/// A MIT-mode reply at the output shaft.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MitReply {
    /// Controller id (byte 0).
    pub id: u8,
    /// Position, rad.
    pub p: f32,
    /// Velocity, rad/s.
    pub v: f32,
    /// Torque, Nm (the 12-bit current field scaled to ±t_max, as the firmware packs it).
    pub t: f32,
    /// Temperature, °C (byte 6 − 40).
    pub temp_c: i16,
    /// Error code.
    pub fault: MitFault,
}

/// Decodes a reply, checking it comes from controller `expect_id`.
pub fn decode_reply(f: &CanFrame, expect_id: u8, l: &MitLimits) -> Result<MitReply, DecodeError> {
    if f.is_extended() {
        return Err(DecodeError::IdFormat);
    }
    let d = f.data();
    if d.len() != 8 {
        return Err(DecodeError::Length(d.len()));
    }
    if d[0] != expect_id {
        return Err(DecodeError::OtherMotor(d[0]));
    }
    let b = |i: usize| u32::from(d[i]);
    let p = (b(1) << 8) | b(2);
    let v = (b(3) << 4) | (b(4) >> 4);
    let i = ((b(4) & 0xF) << 8) | b(5);
    Ok(MitReply {
        id: d[0],
        p: to_float(p, -l.p_max, l.p_max, 16),
        v: to_float(v, -l.v_max, l.v_max, 12),
        t: to_float(i, -l.t_max, l.t_max, 12),
        temp_c: i16::from(d[6]) - 40,
        fault: MitFault::from_code(d[7]),
    })
}

/// Encodes a reply (what a motor sends), identifier `host_id`: for simulated motors.
pub fn encode_reply(r: &MitReply, host_id: u8, l: &MitLimits) -> CanFrame {
    let sym = |x: f32, m: f32, bits: u32| to_uint(sat(x, m).0, -m, m, bits).0;
    let p = sym(r.p, l.p_max, 16);
    let v = sym(r.v, l.v_max, 12);
    let i = sym(r.t, l.t_max, 12);
    let d = [
        r.id,
        (p >> 8) as u8,
        (p & 0xFF) as u8,
        (v >> 4) as u8,
        (((v & 0xF) << 4) | (i >> 8)) as u8,
        (i & 0xFF) as u8,
        (r.temp_c + 40).clamp(0, 255) as u8,
        r.fault.code(),
    ];
    frame(host_id, &d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ak::AK80_9;

    const L: MitLimits = AK80_9.mit;

    #[test]
    fn vectors() {
        // All-zero set-points with zero gains: p, v, t at mid-range, gains at 0.
        // p: 0 -> 32767.5 -> 32768 (0x8000); v, t: 2047.5 -> 2048 (0x800).
        let e = encode(1, &MitCommand::default(), &L);
        assert_eq!(e.frame.id(), 1);
        assert!(!e.frame.is_extended());
        assert_eq!(
            e.frame.data(),
            &[0x80, 0x00, 0x80, 0x00, 0x00, 0x00, 0x08, 0x00]
        );
        // Every field at its maximum: all ones.
        let max = MitCommand {
            p: L.p_max,
            v: L.v_max,
            kp: L.kp_max,
            kd: L.kd_max,
            t_ff: L.t_max,
        };
        assert_eq!(encode(1, &max, &L).frame.data(), &[0xFF; 8]);
        // One to three torque LSB below the maximum would collide with ENTER/EXIT/SET_ZERO.
        let lsb = 2.0 * L.t_max / 4095.0;
        for k in 1..=3 {
            let c = MitCommand {
                t_ff: L.t_max - k as f32 * lsb,
                ..max
            };
            let e = encode(1, &c, &L);
            assert_eq!(e.frame.data()[7], 0xFB, "k = {k}");
            assert!(e.saturated);
            assert!(matches!(
                decode_request(&e.frame, &L),
                Ok((1, Request::Command(_)))
            ));
        }
        // Every field at its minimum: all zeros.
        let min = MitCommand {
            p: -L.p_max,
            v: -L.v_max,
            kp: 0.0,
            kd: 0.0,
            t_ff: -L.t_max,
        };
        assert_eq!(encode(1, &min, &L).frame.data(), &[0x00; 8]);
        assert!(!encode(1, &min, &L).saturated);
        // kp = 250 (half of 500) -> 2047.5 -> 2048 = 0x800 in bits [3].lo4 + [4].
        let half = MitCommand { kp: 250.0, ..min };
        let d = encode(1, &half, &L).frame;
        assert_eq!(&d.data()[3..5], &[0x08, 0x00]);
        assert_eq!(special_frame(3, &special::ENTER).data(), &special::ENTER);
    }

    #[test]
    fn round_trip_within_one_step() {
        let c = MitCommand {
            p: 1.234,
            v: -3.21,
            kp: 70.0,
            kd: 2.8,
            t_ff: -5.5,
        };
        let e = encode(9, &c, &L);
        let (id, r) = decode_request(&e.frame, &L).expect("decodes");
        assert_eq!(id, 9);
        let Request::Command(b) = r else {
            panic!("command expected, got {r:?}")
        };
        let step = |m: f32, bits: u32| m / ((1u32 << bits) - 1) as f32;
        assert!((b.p - c.p).abs() <= step(2.0 * L.p_max, 16));
        assert!((b.v - c.v).abs() <= step(2.0 * L.v_max, 12));
        assert!((b.kp - c.kp).abs() <= step(L.kp_max, 12));
        assert!((b.kd - c.kd).abs() <= step(L.kd_max, 12));
        assert!((b.t_ff - c.t_ff).abs() <= step(2.0 * L.t_max, 12));
        for (s, r) in [
            (special::ENTER, Request::Enter),
            (special::EXIT, Request::Exit),
            (special::SET_ZERO, Request::SetZero),
        ] {
            assert_eq!(decode_request(&special_frame(2, &s), &L), Ok((2, r)));
        }
    }

    #[test]
    fn saturation() {
        let c = MitCommand {
            p: 100.0,
            v: -1e6,
            kp: 900.0,
            kd: -1.0,
            t_ff: 30.0,
        };
        let e = encode(1, &c, &L);
        assert!(e.saturated);
        let (_, Request::Command(b)) = decode_request(&e.frame, &L).expect("ok") else {
            panic!("command expected")
        };
        assert_eq!(
            (b.p, b.v, b.kp, b.kd, b.t_ff),
            (12.5, -50.0, 500.0, 0.0, 18.0)
        );
        let nan = MitCommand {
            kp: f32::NAN,
            t_ff: f32::NAN,
            ..Default::default()
        };
        let e = encode(1, &nan, &L);
        assert!(e.saturated);
        let (_, Request::Command(b)) = decode_request(&e.frame, &L).expect("ok") else {
            panic!("command expected")
        };
        assert_eq!(b.kp, 0.0, "a NaN gain becomes no stiffness");
        assert!(b.t_ff.abs() < 0.01, "a NaN torque becomes ~0: {}", b.t_ff);
    }

    #[test]
    fn reply_vector_and_codes() {
        // id 1, p = 0x8000 (≈0 rad), v = 0x800 (≈0), i = 0xFFF (+18 Nm), 25 °C (65), no error.
        let f = CanFrame::new_std(0, &[0x01, 0x80, 0x00, 0x80, 0x0F, 0xFF, 65, 0]).expect("fits");
        let r = decode_reply(&f, 1, &L).expect("decodes");
        assert!(r.p.abs() < 2e-4 && r.v.abs() < 0.02);
        assert_eq!((r.t, r.temp_c, r.fault), (18.0, 25, MitFault::None));
        let back = encode_reply(&r, 0, &L);
        assert_eq!(back, f);
        for c in 0..=7u8 {
            assert_eq!(MitFault::from_code(c).code(), c);
            assert_eq!(MitFault::from_code(c).is_fault(), c != 0);
            assert!(!matches!(MitFault::from_code(c), MitFault::Unknown(_)));
        }
        assert_eq!(MitFault::from_code(8), MitFault::Unknown(8));
        assert_eq!(decode_reply(&f, 2, &L), Err(DecodeError::OtherMotor(1)));
        let ext = CanFrame::new_ext(0, &[0; 8]).expect("fits");
        assert_eq!(decode_reply(&ext, 1, &L), Err(DecodeError::IdFormat));
        let short = CanFrame::new_std(0, &[1, 2]).expect("fits");
        assert_eq!(decode_reply(&short, 1, &L), Err(DecodeError::Length(2)));
    }
}
