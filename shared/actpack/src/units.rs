//! ActPack units ↔ joint units, with the scale factors the opensourceleg SDK uses (to be checked
//! on the bench: docs/hardware.md).

use std::f64::consts::PI;

/// Motor encoder counts per motor revolution.
pub const COUNTS_PER_REV: f64 = 16384.0;
/// Accelerometer LSB per g.
pub const ACC_LSB_PER_G: f32 = 8192.0;
/// Gyroscope LSB per deg/s.
pub const GYRO_LSB_PER_DEG_S: f32 = 32.8;
/// Standard gravity, m/s².
pub const G: f32 = 9.806_65;
/// The SDK's constants between Nm·s/rad, Nm/rad and the firmware's impedance gains.
const IMPEDANCE_A: f64 = 0.000_284_44;
const IMPEDANCE_C: f64 = 0.000_781_2;

/// Accelerometer LSB → m/s².
pub fn acc_m_s2(lsb: i32) -> f32 {
    lsb as f32 / ACC_LSB_PER_G * G
}

/// Gyroscope LSB → rad/s.
pub fn gyro_rad_s(lsb: i32) -> f32 {
    (lsb as f32 / GYRO_LSB_PER_DEG_S).to_radians()
}

/// One ActPack between its motor and the joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Motor {
    /// Motor turns per joint turn.
    pub gear_ratio: f64,
    /// Motor-side torque constant, Nm/A.
    pub kt_nm_per_a: f64,
    /// +1 or -1: joint direction per positive motor direction.
    pub direction: f64,
    /// Largest commanded current, mA.
    pub max_current_ma: f64,
}

/// A current command in whole mA, and whether it was clamped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Current {
    /// mA.
    pub ma: i32,
    /// The requested current exceeded the limit.
    pub saturated: bool,
}

impl Motor {
    fn counts_per_joint_rad(&self) -> f64 {
        self.gear_ratio * COUNTS_PER_REV / (2.0 * PI)
    }

    /// Joint angle, rad, from the motor counts and the counts at the joint's zero.
    pub fn joint_angle_rad(&self, counts: i32, zero_counts: i64) -> f32 {
        (self.direction * (i64::from(counts) - zero_counts) as f64 / self.counts_per_joint_rad())
            as f32
    }

    /// The counts at the joint's zero, given the motor counts while the joint is at `angle_rad`.
    pub fn zero_counts(&self, counts: i32, angle_rad: f64) -> i64 {
        i64::from(counts)
            - (self.direction * angle_rad * self.counts_per_joint_rad()).round() as i64
    }

    /// Motor counts for a joint angle; `None` beyond the firmware's `int`.
    pub fn counts_for_angle(&self, angle_rad: f64, zero_counts: i64) -> Option<i32> {
        if !angle_rad.is_finite() {
            return None;
        }
        let c = zero_counts as f64 + self.direction * angle_rad * self.counts_per_joint_rad();
        (c.abs() < f64::from(i32::MAX)).then(|| c.round() as i32)
    }

    /// Joint velocity, rad/s, from the motor's deg/s.
    pub fn joint_velocity_rad_s(&self, mot_vel_deg_s: i32) -> f32 {
        (self.direction * f64::from(mot_vel_deg_s).to_radians() / self.gear_ratio) as f32
    }

    /// Joint torque, Nm, of a motor current in mA.
    pub fn torque_for_current(&self, ma: f64) -> f64 {
        self.direction * self.gear_ratio * self.kt_nm_per_a * ma * 1e-3
    }

    /// The current, mA, for a joint torque, clamped to the limit. A torque that is not finite
    /// gives 0 (callers pass gated commands; this keeps a bug from becoming a current).
    pub fn current_for_torque(&self, tau_nm: f64) -> Current {
        if !tau_nm.is_finite() {
            return Current {
                ma: 0,
                saturated: true,
            };
        }
        let ma = tau_nm / (self.direction * self.gear_ratio * self.kt_nm_per_a) * 1e3;
        let lim = self.max_current_ma;
        Current {
            ma: ma.clamp(-lim, lim).round() as i32,
            saturated: ma.abs() > lim,
        }
    }

    /// The firmware's impedance gains `(k, b)` for a joint stiffness (Nm/rad) and damping
    /// (Nm·s/rad): motor side through the square of the gear ratio, then the SDK's conversion.
    pub fn impedance_gains(&self, kp_nm_rad: f64, kd_nm_s_rad: f64) -> (u32, u32) {
        let g2 = self.gear_ratio * self.gear_ratio;
        let k_per = (2.0 * PI / COUNTS_PER_REV) / IMPEDANCE_C * 1e3 / self.kt_nm_per_a;
        let b_per = (PI / 180.0) / IMPEDANCE_A * 1e3 / self.kt_nm_per_a;
        let to_u32 = |v: f64| {
            if v.is_finite() && v > 0.0 {
                v.round().min(f64::from(u32::MAX)) as u32
            } else {
                0
            }
        };
        (
            to_u32(kp_nm_rad / g2 * k_per),
            to_u32(kd_nm_s_rad / g2 * b_per),
        )
    }

    /// The joint stiffness and damping the firmware gains `(k, b)` stand for (the inverse of
    /// [`Motor::impedance_gains`], for reports and tests).
    pub fn joint_impedance(&self, k: u32, b: u32) -> (f64, f64) {
        let g2 = self.gear_ratio * self.gear_ratio;
        let k_per = (2.0 * PI / COUNTS_PER_REV) / IMPEDANCE_C * 1e3 / self.kt_nm_per_a;
        let b_per = (PI / 180.0) / IMPEDANCE_A * 1e3 / self.kt_nm_per_a;
        (f64::from(k) / k_per * g2, f64::from(b) / b_per * g2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const M: Motor = Motor {
        gear_ratio: 41.5,
        kt_nm_per_a: 0.1133,
        direction: -1.0,
        max_current_ma: 25_000.0,
    };

    #[test]
    fn angles_round_trip_through_the_zero() {
        let zero = M.zero_counts(123_456, 0.3);
        assert!((M.joint_angle_rad(123_456, zero) - 0.3).abs() < 1e-5);
        let c = M.counts_for_angle(-0.5, zero).expect("in range");
        assert!((M.joint_angle_rad(c, zero) + 0.5).abs() < 1e-5);
        // One joint radian is 41.5 motor radians: 41.5 · 16384 / 2π counts, negative here.
        let c = |a: f64| M.counts_for_angle(a, 0).expect("in range");
        let per = (c(1.0) - c(0.0)) as f64;
        assert!((per + 41.5 * 16384.0 / (2.0 * PI)).abs() < 1.0);
        assert_eq!(M.counts_for_angle(f64::NAN, 0), None);
        assert_eq!(M.counts_for_angle(1e9, 0), None);
    }

    #[test]
    fn torque_and_current_are_inverse_and_clamped() {
        let c = M.current_for_torque(20.0);
        assert!(!c.saturated);
        assert!((M.torque_for_current(f64::from(c.ma)) - 20.0).abs() < 0.01);
        // 20 Nm / (41.5 · 0.1133 Nm/A) = 4.25 A, negative through the direction.
        assert_eq!(c.ma, -4254);
        let big = M.current_for_torque(500.0);
        assert!(big.saturated);
        assert_eq!(big.ma, -25_000);
        assert_eq!(M.current_for_torque(f64::INFINITY).ma, 0);
        // 1 Hz-class sanity: velocity 360 deg/s at the motor is 2π/41.5 rad/s at the joint.
        assert!((M.joint_velocity_rad_s(360) + (2.0 * PI / 41.5) as f32).abs() < 1e-5);
    }

    #[test]
    fn impedance_gains_match_the_sdk_and_invert() {
        // The SDK's formula at gear ratio 1 and kt = 0.1133 for its default motor impedance
        // (0.08922 Nm/rad, 0.003807 Nm·s/rad): k = 0.08922 · (2π/16384)/0.0007812 · 1e3/0.1133
        // = 386.6, b = 0.003807 · (π/180)/0.00028444 · 1e3/0.1133 = 2061.8.
        let unit = Motor {
            gear_ratio: 1.0,
            ..M
        };
        let (k, b) = unit.impedance_gains(0.08922, 0.003807);
        assert_eq!((k, b), (387, 2062));
        let (kp, kd) = M.impedance_gains(100.0, 6.0);
        let (kp2, kd2) = M.joint_impedance(kp, kd);
        assert!((kp2 - 100.0).abs() / 100.0 < 0.005, "{kp2}");
        assert!((kd2 - 6.0).abs() / 6.0 < 0.005, "{kd2}");
        assert_eq!(M.impedance_gains(-1.0, f64::NAN), (0, 0));
    }

    #[test]
    fn imu_scales() {
        assert!((acc_m_s2(8192) - G).abs() < 1e-6);
        assert!((gyro_rad_s(328) - 10f32.to_radians()).abs() < 1e-6);
    }
}
