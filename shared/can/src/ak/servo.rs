//! AK servo mode: extended identifier `(packet_id << 8) | controller_id`, big-endian payloads.
//!
//! | packet | id | payload |
//! |---|---|---|
//! | SET_DUTY | 0 | int32 duty × 100 000 |
//! | SET_CURRENT | 1 | int32 A × 1000 |
//! | SET_CURRENT_BRAKE | 2 | int32 A × 1000 |
//! | SET_RPM | 3 | int32 ERPM |
//! | SET_POS | 4 | int32 deg × 10 000 |
//! | SET_ORIGIN_HERE | 5 | uint8 mode (0 temporary, 1 permanent, 2 restore default) |
//! | SET_POS_SPD | 6 | int32 deg × 10 000, int16 ERPM / 10, int16 ERPM/s / 10 |
//!
//! Power on / off are `FF FF FF FF FF FF FF FC` / `… FD` sent to identifier = controller id.
//! Feedback (the motor's upload, identifier low byte = controller id): int16 position × 0.1°,
//! int16 speed × 10 ERPM, int16 current × 0.01 A, int8 temperature °C, uint8 error code.
//!
//! The opensourceleg driver sends positions as deg × 10; the CubeMars manual's SET_POS_SPD example
//! (`pos * 10000.0`) is what this codec follows for both position packets.

use super::{AkModel, DecodeError, sat};
use crate::frame::CanFrame;

/// Servo-mode packet ids.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Packet {
    /// Duty cycle.
    SetDuty = 0,
    /// Current loop.
    SetCurrent = 1,
    /// Braking current.
    SetCurrentBrake = 2,
    /// Speed loop (electrical RPM).
    SetRpm = 3,
    /// Position loop.
    SetPos = 4,
    /// Set the origin at the present position.
    SetOriginHere = 5,
    /// Position loop with speed and acceleration limits.
    SetPosSpd = 6,
}

impl Packet {
    /// Every packet, in id order.
    pub const ALL: [Packet; 7] = [
        Packet::SetDuty,
        Packet::SetCurrent,
        Packet::SetCurrentBrake,
        Packet::SetRpm,
        Packet::SetPos,
        Packet::SetOriginHere,
        Packet::SetPosSpd,
    ];
}

/// Which origin SET_ORIGIN_HERE sets.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// Until power-off.
    Temporary = 0,
    /// Stored in flash.
    Permanent = 1,
    /// Back to the factory origin.
    RestoreDefault = 2,
}

/// A servo-mode command in physical units (motor side).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// Duty cycle, -1..1.
    Duty(f32),
    /// q-axis current, A.
    Current(f32),
    /// Braking current, A (magnitude; the sign is ignored by the motor).
    CurrentBrake(f32),
    /// Speed, ERPM.
    Rpm(f32),
    /// Output position, degrees.
    Position(f32),
    /// Set the origin.
    Origin(Origin),
    /// Position (deg) with speed (ERPM) and acceleration (ERPM/s) limits.
    PosSpd {
        /// Target, degrees.
        pos_deg: f32,
        /// Speed limit, ERPM.
        erpm: f32,
        /// Acceleration limit, ERPM/s.
        erpm_per_s: f32,
    },
    /// Enable the drive.
    PowerOn,
    /// Disable the drive (free-wheel).
    PowerOff,
}

/// The bytes of the power frames.
pub const POWER_ON: [u8; 8] = [0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFC];
/// See [`POWER_ON`].
pub const POWER_OFF: [u8; 8] = [0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFD];

/// An encoded command and whether any field had to be saturated to the model's limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Encoded {
    /// The frame to send.
    pub frame: CanFrame,
    /// A value was outside the protocol limits (or NaN) and was clamped.
    pub saturated: bool,
}

fn eid(packet: Packet, controller: u8) -> u32 {
    (u32::from(packet as u8) << 8) | u32::from(controller)
}

fn i32_scaled(x: f32, scale: f32) -> [u8; 4] {
    // `as` saturates at the i32 range, and the limits keep every value far inside it.
    ((x * scale).round() as i32).to_be_bytes()
}

fn i16_scaled(x: f32, scale: f32) -> [u8; 2] {
    ((x * scale).round() as i16).to_be_bytes()
}

fn frame(id: u32, data: &[u8]) -> CanFrame {
    // The identifier is at most 0x6FF and the payload at most 8 bytes: always a valid frame.
    CanFrame::new_ext(id, data).unwrap_or_else(|_| unreachable!("servo frames always fit"))
}

/// Encodes `cmd` for controller `id`, saturating at `model`'s limits.
pub fn encode(id: u8, cmd: &Command, model: &AkModel) -> Encoded {
    let mut saturated = false;
    let mut s = |x: f32, lim: f32| {
        let (v, c) = sat(x, lim);
        saturated |= c;
        v
    };
    let f = match *cmd {
        Command::Duty(d) => frame(eid(Packet::SetDuty, id), &i32_scaled(s(d, 1.0), 100_000.0)),
        Command::Current(a) => frame(
            eid(Packet::SetCurrent, id),
            &i32_scaled(s(a, model.servo_current_a), 1000.0),
        ),
        Command::CurrentBrake(a) => frame(
            eid(Packet::SetCurrentBrake, id),
            &i32_scaled(s(a, model.servo_current_a), 1000.0),
        ),
        Command::Rpm(r) => frame(
            eid(Packet::SetRpm, id),
            &i32_scaled(s(r, model.servo_erpm), 1.0),
        ),
        Command::Position(p) => frame(
            eid(Packet::SetPos, id),
            &i32_scaled(s(p, model.servo_pos_deg), 10_000.0),
        ),
        Command::Origin(o) => frame(eid(Packet::SetOriginHere, id), &[o as u8]),
        Command::PosSpd {
            pos_deg,
            erpm,
            erpm_per_s,
        } => {
            let mut d = [0u8; 8];
            d[..4].copy_from_slice(&i32_scaled(s(pos_deg, model.servo_pos_deg), 10_000.0));
            d[4..6].copy_from_slice(&i16_scaled(s(erpm, model.servo_erpm), 0.1));
            // int16 / 10 caps the acceleration field at 327 670 ERPM/s.
            d[6..8].copy_from_slice(&i16_scaled(s(erpm_per_s, 327_670.0), 0.1));
            frame(eid(Packet::SetPosSpd, id), &d)
        }
        Command::PowerOn => frame(u32::from(id), &POWER_ON),
        Command::PowerOff => frame(u32::from(id), &POWER_OFF),
    };
    Encoded {
        frame: f,
        saturated,
    }
}

fn be_i32(d: &[u8]) -> i32 {
    i32::from_be_bytes([d[0], d[1], d[2], d[3]])
}

fn be_i16(d: &[u8]) -> i16 {
    i16::from_be_bytes([d[0], d[1]])
}

/// Decodes a command frame (what the motor does with it): for simulated motors and bus monitors.
/// Returns the controller id and the command.
pub fn decode_command(f: &CanFrame) -> Result<(u8, Command), DecodeError> {
    if !f.is_extended() {
        return Err(DecodeError::IdFormat);
    }
    let id = (f.id() & 0xFF) as u8;
    let packet = f.id() >> 8;
    let d = f.data();
    if packet == 0 && d.len() == 8 && d[..7] == [0xFF; 7] {
        return match d[7] {
            0xFC => Ok((id, Command::PowerOn)),
            0xFD => Ok((id, Command::PowerOff)),
            _ => Err(DecodeError::UnknownPacket(packet)),
        };
    }
    let need = match packet {
        0..=4 => 4,
        5 => 1,
        6 => 8,
        _ => return Err(DecodeError::UnknownPacket(packet)),
    };
    if d.len() != need {
        return Err(DecodeError::Length(d.len()));
    }
    let cmd = match packet {
        0 => Command::Duty(be_i32(d) as f32 / 100_000.0),
        1 => Command::Current(be_i32(d) as f32 / 1000.0),
        2 => Command::CurrentBrake(be_i32(d) as f32 / 1000.0),
        3 => Command::Rpm(be_i32(d) as f32),
        4 => Command::Position(be_i32(d) as f32 / 10_000.0),
        5 => Command::Origin(match d[0] {
            0 => Origin::Temporary,
            1 => Origin::Permanent,
            2 => Origin::RestoreDefault,
            _ => return Err(DecodeError::UnknownPacket(packet)),
        }),
        _ => Command::PosSpd {
            pos_deg: be_i32(&d[..4]) as f32 / 10_000.0,
            erpm: f32::from(be_i16(&d[4..6])) * 10.0,
            erpm_per_s: f32::from(be_i16(&d[6..8])) * 10.0,
        },
    };
    Ok((id, cmd))
}

/// Error codes of the servo-mode feedback (byte 7), as the opensourceleg driver lists them (the
/// VESC fault codes the CubeMars servo firmware reports).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// 0: no fault.
    None,
    /// 1: over voltage.
    OverVoltage,
    /// 2: under voltage.
    UnderVoltage,
    /// 3: DRV (gate driver IC) fault.
    Drv,
    /// 4: absolute over-current.
    AbsOverCurrent,
    /// 5: FET over-temperature.
    OverTempFet,
    /// 6: motor over-temperature.
    OverTempMotor,
    /// 7: gate driver over voltage.
    GateDriverOverVoltage,
    /// 8: gate driver under voltage.
    GateDriverUnderVoltage,
    /// 9: MCU under voltage.
    McuUnderVoltage,
    /// 10: booted from a watchdog reset.
    WatchdogReset,
    /// 11: encoder SPI fault.
    EncoderSpi,
    /// 12: encoder sin/cos amplitude below minimum.
    EncoderSincosBelowMin,
    /// 13: encoder sin/cos amplitude above maximum.
    EncoderSincosAboveMax,
    /// 14: flash corruption.
    FlashCorruption,
    /// 15: high offset on current sensor 1.
    CurrentSensorOffset1,
    /// 16: high offset on current sensor 2.
    CurrentSensorOffset2,
    /// 17: high offset on current sensor 3.
    CurrentSensorOffset3,
    /// 18: unbalanced phase currents.
    UnbalancedCurrents,
    /// A code the table does not list.
    Unknown(u8),
}

impl Fault {
    /// Decodes byte 7.
    pub fn from_code(c: u8) -> Fault {
        use Fault::*;
        match c {
            0 => None,
            1 => OverVoltage,
            2 => UnderVoltage,
            3 => Drv,
            4 => AbsOverCurrent,
            5 => OverTempFet,
            6 => OverTempMotor,
            7 => GateDriverOverVoltage,
            8 => GateDriverUnderVoltage,
            9 => McuUnderVoltage,
            10 => WatchdogReset,
            11 => EncoderSpi,
            12 => EncoderSincosBelowMin,
            13 => EncoderSincosAboveMax,
            14 => FlashCorruption,
            15 => CurrentSensorOffset1,
            16 => CurrentSensorOffset2,
            17 => CurrentSensorOffset3,
            18 => UnbalancedCurrents,
            x => Unknown(x),
        }
    }

    /// The wire value.
    pub fn code(self) -> u8 {
        use Fault::*;
        match self {
            None => 0,
            OverVoltage => 1,
            UnderVoltage => 2,
            Drv => 3,
            AbsOverCurrent => 4,
            OverTempFet => 5,
            OverTempMotor => 6,
            GateDriverOverVoltage => 7,
            GateDriverUnderVoltage => 8,
            McuUnderVoltage => 9,
            WatchdogReset => 10,
            EncoderSpi => 11,
            EncoderSincosBelowMin => 12,
            EncoderSincosAboveMax => 13,
            FlashCorruption => 14,
            CurrentSensorOffset1 => 15,
            CurrentSensorOffset2 => 16,
            CurrentSensorOffset3 => 17,
            UnbalancedCurrents => 18,
            Unknown(x) => x,
        }
    }

    /// Short name for reports.
    pub fn as_str(self) -> &'static str {
        use Fault::*;
        match self {
            None => "none",
            OverVoltage => "over_voltage",
            UnderVoltage => "under_voltage",
            Drv => "drv",
            AbsOverCurrent => "abs_over_current",
            OverTempFet => "over_temp_fet",
            OverTempMotor => "over_temp_motor",
            GateDriverOverVoltage => "gate_driver_over_voltage",
            GateDriverUnderVoltage => "gate_driver_under_voltage",
            McuUnderVoltage => "mcu_under_voltage",
            WatchdogReset => "watchdog_reset",
            EncoderSpi => "encoder_spi",
            EncoderSincosBelowMin => "encoder_sincos_below_min",
            EncoderSincosAboveMax => "encoder_sincos_above_max",
            FlashCorruption => "flash_corruption",
            CurrentSensorOffset1 => "current_sensor_offset_1",
            CurrentSensorOffset2 => "current_sensor_offset_2",
            CurrentSensorOffset3 => "current_sensor_offset_3",
            UnbalancedCurrents => "unbalanced_currents",
            Unknown(_) => "unknown",
        }
    }

    /// True for any fault. Every listed fault means the drive cannot be trusted to produce the
    /// commanded torque (the SDK zeroes current on 4–6; hwio stops commanding on all of them).
    pub fn is_fault(self) -> bool {
        self != Fault::None
    }
}

/// Servo-mode feedback in physical units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Feedback {
    /// Controller id (identifier low byte).
    pub id: u8,
    /// Output position, degrees (0.1° resolution).
    pub pos_deg: f32,
    /// Speed, ERPM (10 ERPM resolution).
    pub erpm: f32,
    /// q-axis current, A (0.01 A resolution).
    pub current_a: f32,
    /// Driver temperature, °C.
    pub temp_c: i8,
    /// Error code.
    pub fault: Fault,
}

/// Decodes a feedback frame, checking that it comes from controller `expect_id`.
pub fn decode_feedback(f: &CanFrame, expect_id: u8) -> Result<Feedback, DecodeError> {
    if !f.is_extended() {
        return Err(DecodeError::IdFormat);
    }
    let id = (f.id() & 0xFF) as u8;
    if id != expect_id {
        return Err(DecodeError::OtherMotor(id));
    }
    let d = f.data();
    if d.len() != 8 {
        return Err(DecodeError::Length(d.len()));
    }
    Ok(Feedback {
        id,
        pos_deg: f32::from(be_i16(&d[0..2])) * 0.1,
        erpm: f32::from(be_i16(&d[2..4])) * 10.0,
        current_a: f32::from(be_i16(&d[4..6])) * 0.01,
        temp_c: d[6] as i8,
        fault: Fault::from_code(d[7]),
    })
}

/// The upload packet id CubeMars servo firmware uses for feedback (`0x29 << 8 | id`).
pub const FEEDBACK_PACKET: u32 = 0x29;

/// Encodes feedback (what a motor sends): for simulated motors. Values saturate at the int16
/// fields' range.
pub fn encode_feedback(fb: &Feedback) -> CanFrame {
    let mut d = [0u8; 8];
    d[0..2].copy_from_slice(&i16_scaled(fb.pos_deg, 10.0));
    d[2..4].copy_from_slice(&i16_scaled(fb.erpm, 0.1));
    d[4..6].copy_from_slice(&i16_scaled(fb.current_a, 100.0));
    d[6] = fb.temp_c as u8;
    d[7] = fb.fault.code();
    frame((FEEDBACK_PACKET << 8) | u32::from(fb.id), &d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ak::{AK10_9, AK80_9};

    fn enc(cmd: Command) -> Encoded {
        encode(0x68, &cmd, &AK80_9)
    }

    #[test]
    fn vectors_from_the_protocol_tables() {
        // Current 1.5 A to the SDK's default controller 104: id (1 << 8) | 0x68, 1500 big-endian.
        let e = enc(Command::Current(1.5));
        assert_eq!(e.frame.id(), 0x168);
        assert!(e.frame.is_extended());
        assert_eq!(e.frame.data(), &[0x00, 0x00, 0x05, 0xDC]);
        assert!(!e.saturated);
        // Negative current: two's complement. -2.5 A -> -2500 = 0xFFFFF63C.
        assert_eq!(
            enc(Command::Current(-2.5)).frame.data(),
            &[0xFF, 0xFF, 0xF6, 0x3C]
        );
        assert_eq!(enc(Command::CurrentBrake(3.0)).frame.id(), 0x268);
        // Duty 0.2 -> 20000.
        let d = enc(Command::Duty(0.2)).frame;
        assert_eq!((d.id(), d.data()), (0x068, &[0x00, 0x00, 0x4E, 0x20][..]));
        // 5000 ERPM -> 0x1388.
        let r = enc(Command::Rpm(5000.0)).frame;
        assert_eq!((r.id(), r.data()), (0x368, &[0x00, 0x00, 0x13, 0x88][..]));
        // 90 deg -> 900000 = 0x000DBBA0.
        let p = enc(Command::Position(90.0)).frame;
        assert_eq!((p.id(), p.data()), (0x468, &[0x00, 0x0D, 0xBB, 0xA0][..]));
        let o = enc(Command::Origin(Origin::Permanent)).frame;
        assert_eq!((o.id(), o.data()), (0x568, &[0x01][..]));
        // Position-speed: 10 deg, 1000 ERPM (/10 = 100), 2000 ERPM/s (/10 = 200).
        let ps = enc(Command::PosSpd {
            pos_deg: 10.0,
            erpm: 1000.0,
            erpm_per_s: 2000.0,
        })
        .frame;
        assert_eq!(ps.id(), 0x668);
        assert_eq!(ps.data(), &[0x00, 0x01, 0x86, 0xA0, 0x00, 0x64, 0x00, 0xC8]);
        let on = enc(Command::PowerOn).frame;
        assert_eq!(
            (on.id(), on.is_extended(), on.data()),
            (0x68, true, &POWER_ON[..])
        );
        assert_eq!(enc(Command::PowerOff).frame.data(), &POWER_OFF);
    }

    #[test]
    fn every_packet_round_trips() {
        let cmds = [
            Command::Duty(-0.33333),
            Command::Current(12.345),
            Command::CurrentBrake(7.5),
            Command::Rpm(-12_000.0),
            Command::Position(-123.4567),
            Command::Origin(Origin::Temporary),
            Command::Origin(Origin::Permanent),
            Command::Origin(Origin::RestoreDefault),
            Command::PosSpd {
                pos_deg: 45.5,
                erpm: -3000.0,
                erpm_per_s: 10_000.0,
            },
            Command::PowerOn,
            Command::PowerOff,
        ];
        let mut packets_seen = [false; 7];
        for c in cmds {
            let e = encode(7, &c, &AK80_9);
            let (id, back) = decode_command(&e.frame).expect("decodes");
            assert_eq!(id, 7);
            if let Some(p) = Packet::ALL.iter().find(|p| **p as u32 == e.frame.id() >> 8)
                && !matches!(c, Command::PowerOn | Command::PowerOff)
            {
                packets_seen[*p as usize] = true;
            }
            let close = |a: f32, b: f32, tol: f32| (a - b).abs() <= tol;
            let ok = match (c, back) {
                (Command::Duty(a), Command::Duty(b)) => close(a, b, 1e-5),
                (Command::Current(a), Command::Current(b))
                | (Command::CurrentBrake(a), Command::CurrentBrake(b)) => close(a, b, 1e-3),
                (Command::Rpm(a), Command::Rpm(b)) => close(a, b, 0.5),
                (Command::Position(a), Command::Position(b)) => close(a, b, 1e-4),
                (
                    Command::PosSpd {
                        pos_deg: a,
                        erpm: b,
                        erpm_per_s: c,
                    },
                    Command::PosSpd {
                        pos_deg: x,
                        erpm: y,
                        erpm_per_s: z,
                    },
                ) => close(a, x, 1e-4) && close(b, y, 10.0) && close(c, z, 10.0),
                (a, b) => a == b,
            };
            assert!(ok, "{c:?} -> {back:?}");
        }
        assert_eq!(packets_seen, [true; 7], "every packet id covered");
    }

    #[test]
    fn saturation_at_model_limits() {
        let e = enc(Command::Current(75.0));
        assert!(e.saturated);
        assert_eq!(
            decode_command(&e.frame).expect("ok").1,
            Command::Current(60.0)
        );
        let e = enc(Command::Current(-1e9));
        assert_eq!(
            decode_command(&e.frame).expect("ok").1,
            Command::Current(-60.0)
        );
        let e = enc(Command::Current(f32::NAN));
        assert!(e.saturated);
        assert_eq!(
            decode_command(&e.frame).expect("ok").1,
            Command::Current(0.0)
        );
        let e = enc(Command::Current(60.0));
        assert!(!e.saturated, "the limit itself is allowed");
        // Model-specific speed limit.
        let r80 = decode_command(&encode(1, &Command::Rpm(50_000.0), &AK80_9).frame);
        let r10 = decode_command(&encode(1, &Command::Rpm(50_000.0), &AK10_9).frame);
        assert_eq!(r80.expect("ok").1, Command::Rpm(32_000.0));
        assert_eq!(r10.expect("ok").1, Command::Rpm(50_000.0));
        assert!(enc(Command::Duty(1.5)).saturated);
        assert!(enc(Command::Position(3_200.1)).saturated);
    }

    #[test]
    fn feedback_vector_and_every_error_code() {
        // 123.4 deg, -1500 ERPM, 2.5 A, 35 C, no fault.
        let f = CanFrame::new_ext(0x2968, &[0x04, 0xD2, 0xFF, 0x6A, 0x00, 0xFA, 0x23, 0x00])
            .expect("fits");
        let fb = decode_feedback(&f, 0x68).expect("decodes");
        assert!((fb.pos_deg - 123.4).abs() < 1e-4);
        assert_eq!(fb.erpm, -1500.0);
        assert!((fb.current_a - 2.5).abs() < 1e-6);
        assert_eq!((fb.temp_c, fb.fault), (35, Fault::None));
        assert_eq!(encode_feedback(&fb), f, "encoder matches the vector");
        // Boundaries of the int16 fields: ±3276.7 deg, ±327670 ERPM, ±327.67 A.
        let ext = CanFrame::new_ext(0x2968, &[0x80, 0x00, 0x7F, 0xFF, 0x80, 0x00, 0xF6, 0x00])
            .expect("fits");
        let e = decode_feedback(&ext, 0x68).expect("decodes");
        assert!((e.pos_deg + 3276.8).abs() < 1e-3);
        assert_eq!(e.erpm, 327_670.0);
        assert!((e.current_a + 327.68).abs() < 1e-3);
        assert_eq!(e.temp_c, -10);
        let mut names = std::collections::BTreeSet::new();
        for code in 0..=18u8 {
            let mut d = [0u8; 8];
            d[7] = code;
            let fb = decode_feedback(&CanFrame::new_ext(0x2968, &d).expect("fits"), 0x68)
                .expect("decodes");
            assert_eq!(fb.fault.code(), code);
            assert_eq!(fb.fault.is_fault(), code != 0);
            assert_ne!(fb.fault.as_str(), "unknown");
            names.insert(fb.fault.as_str());
        }
        assert_eq!(names.len(), 19, "19 distinct codes");
        assert_eq!(Fault::from_code(19), Fault::Unknown(19));
        assert!(Fault::from_code(200).is_fault());
    }

    #[test]
    fn feedback_rejects() {
        let d = [0u8; 8];
        let std = CanFrame::new_std(0x68, &d).expect("fits");
        assert_eq!(decode_feedback(&std, 0x68), Err(DecodeError::IdFormat));
        let other = CanFrame::new_ext(0x2969, &d).expect("fits");
        assert_eq!(
            decode_feedback(&other, 0x68),
            Err(DecodeError::OtherMotor(0x69))
        );
        let short = CanFrame::new_ext(0x2968, &d[..6]).expect("fits");
        assert_eq!(decode_feedback(&short, 0x68), Err(DecodeError::Length(6)));
        assert_eq!(
            decode_command(&CanFrame::new_ext(0x768, &d[..4]).expect("fits")),
            Err(DecodeError::UnknownPacket(7))
        );
        assert_eq!(
            decode_command(&CanFrame::new_ext(0x168, &d[..3]).expect("fits")),
            Err(DecodeError::Length(3))
        );
    }
}
