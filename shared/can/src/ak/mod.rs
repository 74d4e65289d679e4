//! CubeMars / T-Motor AK-series actuators: wire codecs for servo mode ([`servo`], extended IDs,
//! VESC-style packets) and MIT mode ([`mit`], standard IDs, packed fixed-point impedance commands).
//!
//! Sources: the CubeMars "AK Series Module Driver User Manual" (servo packets §5.1–5.2, MIT mode
//! §5.3) and the opensourceleg 3.5.0 T-Motor driver (model limits, error-code table, power frames).
//! Codecs are pure: no I/O, no allocation; out-of-range requests saturate at the model's protocol
//! limits and say so.

pub mod mit;
pub mod servo;

/// An AK model's protocol limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AkModel {
    /// Name as in the config (`"AK80-9"`).
    pub name: &'static str,
    /// Servo mode: |current| limit, A.
    pub servo_current_a: f32,
    /// Servo mode: |speed| limit, ERPM.
    pub servo_erpm: f32,
    /// Servo mode: |position| limit of the feedback and position commands, degrees.
    pub servo_pos_deg: f32,
    /// MIT mode ranges (position rad, velocity rad/s, torque Nm, kp Nm/rad, kd Nm s/rad).
    pub mit: mit::MitLimits,
    /// Internal planetary ratio (output turns per rotor turn = 1 / this).
    pub gear_ratio: f32,
    /// Rotor pole pairs (ERPM = mechanical RPM × pole pairs).
    pub pole_pairs: u8,
}

/// AK80-9: the actuator the OSL T-Motor configuration uses.
pub const AK80_9: AkModel = AkModel {
    name: "AK80-9",
    servo_current_a: 60.0,
    servo_erpm: 32_000.0,
    servo_pos_deg: 3_200.0,
    mit: mit::MitLimits {
        p_max: 12.5,
        v_max: 50.0,
        t_max: 18.0,
        kp_max: 500.0,
        kd_max: 5.0,
    },
    gear_ratio: 9.0,
    pole_pairs: 21,
};

/// AK10-9.
pub const AK10_9: AkModel = AkModel {
    name: "AK10-9",
    servo_current_a: 60.0,
    servo_erpm: 100_000.0,
    servo_pos_deg: 3_200.0,
    mit: mit::MitLimits {
        p_max: 12.5,
        v_max: 50.0,
        t_max: 65.0,
        kp_max: 500.0,
        kd_max: 5.0,
    },
    gear_ratio: 9.0,
    pole_pairs: 21,
};

/// Every model the codecs know.
pub const MODELS: [AkModel; 2] = [AK80_9, AK10_9];

/// The model called `name`.
pub fn model(name: &str) -> Option<AkModel> {
    MODELS.iter().copied().find(|m| m.name == name)
}

/// Why a received frame was not accepted as feedback.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Wrong identifier format for this mode.
    #[error("identifier format does not match the mode")]
    IdFormat,
    /// Not from the expected motor.
    #[error("frame from motor {0}, not the expected one")]
    OtherMotor(u8),
    /// Wrong number of data bytes.
    #[error("{0} data bytes, expected 8")]
    Length(usize),
    /// Not a packet this codec knows.
    #[error("unknown packet id {0}")]
    UnknownPacket(u32),
}

/// Saturates `x` to `[-lim, lim]`; NaN maps to 0 (the safe value of every field here).
fn sat(x: f32, lim: f32) -> (f32, bool) {
    if x.is_nan() {
        (0.0, true)
    } else if x > lim {
        (lim, true)
    } else if x < -lim {
        (-lim, true)
    } else {
        (x, false)
    }
}

/// Joint-side view of an AK actuator on the leg: the transmission and torque constant from
/// rt-config, and the conversions between joint torque and motor q-axis current.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transmission {
    /// Belt (or other) ratio between the AK output shaft and the joint; the OSL's is 83/18 ≈ 4.61,
    /// so with the AK's internal 9:1 the joint sees 9 × 83/18 = 41.5:1.
    pub belt_ratio: f32,
    /// Rotor-side q-axis torque constant, Nm/A, in the CubeMars driver's current convention (the
    /// current the servo protocol sends and reports). The SDK's default for the AK80-9 is 0.115;
    /// its setup guide argues for 0.095 for the delta-wound AK80-9 on the CubeMars driver. Which
    /// one is right for a given unit is a bench measurement; the value is per joint in rt-config.
    pub kt_nm_per_a: f32,
    /// Sign of joint motion per positive motor motion (+1 or -1): mounting.
    pub direction: f32,
    /// The motor model.
    pub model: AkModel,
}

impl Transmission {
    /// Motor-to-joint ratio (rotor turns per joint turn): internal gear × belt.
    pub fn total_ratio(&self) -> f32 {
        self.model.gear_ratio * self.belt_ratio
    }

    /// q-axis current for a joint torque: τ_joint = I · Kt · N_total (no efficiency term).
    pub fn current_for_torque(&self, tau_joint_nm: f32) -> f32 {
        self.direction * tau_joint_nm / (self.kt_nm_per_a * self.total_ratio())
    }

    /// Joint torque produced by a q-axis current.
    pub fn torque_for_current(&self, current_a: f32) -> f32 {
        self.direction * current_a * self.kt_nm_per_a * self.total_ratio()
    }

    /// Joint angle (rad) from the AK output position (degrees, servo feedback).
    pub fn joint_angle_from_output_deg(&self, deg: f32) -> f32 {
        self.direction * deg.to_radians() / self.belt_ratio
    }

    /// Joint velocity (rad/s) from electrical RPM.
    pub fn joint_velocity_from_erpm(&self, erpm: f32) -> f32 {
        let rotor_rad_s = erpm / f32::from(self.model.pole_pairs) * core::f32::consts::TAU / 60.0;
        self.direction * rotor_rad_s / self.total_ratio()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn osl_knee() -> Transmission {
        Transmission {
            belt_ratio: 83.0 / 18.0,
            kt_nm_per_a: 0.115,
            direction: 1.0,
            model: AK80_9,
        }
    }

    #[test]
    fn osl_transmission_is_41_5() {
        assert!((osl_knee().total_ratio() - 41.5).abs() < 1e-4);
    }

    #[test]
    fn torque_current_round_trip() {
        let t = osl_knee();
        // 47.725 Nm at the joint = 10 A × 0.115 Nm/A × 41.5.
        assert!((t.current_for_torque(47.725) - 10.0).abs() < 1e-4);
        for tau in [-120.0f32, -1.0, 0.0, 0.5, 33.0, 120.0] {
            let back = t.torque_for_current(t.current_for_torque(tau));
            assert!((back - tau).abs() < 1e-3, "{tau} -> {back}");
        }
        let flipped = Transmission {
            direction: -1.0,
            ..t
        };
        assert!((flipped.current_for_torque(47.725) + 10.0).abs() < 1e-4);
    }

    #[test]
    fn kinematics() {
        let t = osl_knee();
        // One AK output turn is 1/4.611 joint turns.
        let a = t.joint_angle_from_output_deg(360.0);
        assert!((a - core::f32::consts::TAU * 18.0 / 83.0).abs() < 1e-5);
        // 21 pole pairs × 41.5 × 60 ERPM = 1 joint rev/s.
        let w = t.joint_velocity_from_erpm(21.0 * 41.5 * 60.0);
        assert!((w - core::f32::consts::TAU).abs() < 1e-3);
    }

    #[test]
    fn models_by_name() {
        assert_eq!(model("AK80-9"), Some(AK80_9));
        assert_eq!(model("AK10-9").map(|m| m.mit.t_max), Some(65.0));
        assert_eq!(model("AK60-6"), None);
    }
}
