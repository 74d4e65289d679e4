//! The data fields of an ActPack sample, found by name once at start-up.
//!
//! A read returns one `i32` per data label, in an order that depends on the firmware; the driver
//! therefore maps the labels it needs to their positions when it opens a device and refuses one
//! that lacks any of them, naming the label.

/// The labels the driver reads, with what each carries (units as the opensourceleg SDK reads
/// them).
pub const REQUIRED: [&str; 13] = [
    "state_time",  // ms since the device started
    "accelx",      // 8192 LSB per g
    "accely",      //
    "accelz",      //
    "gyrox",       // 32.8 LSB per deg/s
    "gyroy",       //
    "gyroz",       //
    "mot_ang",     // motor encoder, 16384 counts per revolution, multi-turn
    "mot_vel",     // deg/s of the motor
    "mot_cur",     // mA
    "batt_volt",   // mV
    "temperature", // case, °C
    "status_ex",   // execute status: bit 1 is the I²t limit
];

/// Where each required field sits in a read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Fields {
    idx: [usize; REQUIRED.len()],
    /// One past the highest index: a read shorter than this is not a sample.
    min_len: usize,
}

/// One decoded sample (raw firmware units; see [`REQUIRED`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Sample {
    /// Device clock, ms.
    pub state_time_ms: i32,
    /// Accelerometer, chip axes, LSB.
    pub accel: [i32; 3],
    /// Gyroscope, chip axes, LSB.
    pub gyro: [i32; 3],
    /// Motor angle, counts.
    pub mot_ang: i32,
    /// Motor velocity, deg/s.
    pub mot_vel: i32,
    /// Motor current, mA.
    pub mot_cur: i32,
    /// Battery voltage, mV.
    pub batt_volt: i32,
    /// Case temperature, °C.
    pub temperature: i32,
    /// Execute status bits.
    pub status_ex: i32,
}

/// `status_ex` bit of the I²t limit (the opensourceleg SDK checks the same bit).
pub const STATUS_EX_I2T: i32 = 0b10;

impl Fields {
    /// Maps `labels` (as the library lists them); the first required label missing is the error.
    pub fn map<S: AsRef<str>>(labels: &[S]) -> Result<Self, &'static str> {
        let mut idx = [0usize; REQUIRED.len()];
        for (slot, name) in idx.iter_mut().zip(REQUIRED) {
            *slot = labels.iter().position(|l| l.as_ref() == name).ok_or(name)?;
        }
        let min_len = idx.iter().max().map_or(0, |m| m + 1);
        Ok(Fields { idx, min_len })
    }

    /// Decodes one read of `raw` values; `None` when the read is too short to hold every field.
    pub fn decode(&self, raw: &[i32]) -> Option<Sample> {
        if raw.len() < self.min_len {
            return None;
        }
        let f = |i: usize| raw[self.idx[i]];
        Some(Sample {
            state_time_ms: f(0),
            accel: [f(1), f(2), f(3)],
            gyro: [f(4), f(5), f(6)],
            mot_ang: f(7),
            mot_vel: f(8),
            mot_cur: f(9),
            batt_volt: f(10),
            temperature: f(11),
            status_ex: f(12),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_are_found_by_name_in_any_order() {
        let mut labels: Vec<String> = REQUIRED.iter().rev().map(|s| s.to_string()).collect();
        labels.insert(3, "genvar_0".into());
        let f = Fields::map(&labels).expect("all present");
        let raw: Vec<i32> = (0..labels.len() as i32).collect();
        let s = f.decode(&raw).expect("long enough");
        let at = |name: &str| labels.iter().position(|l| l == name).expect("listed") as i32;
        assert_eq!(s.mot_ang, at("mot_ang"));
        assert_eq!(s.status_ex, at("status_ex"));
        assert_eq!(s.accel, [at("accelx"), at("accely"), at("accelz")]);
        assert_eq!(
            f.decode(&raw[..raw.len() - 1]),
            None,
            "a short read is no sample"
        );
    }

    #[test]
    fn a_missing_label_is_named() {
        let labels: Vec<&str> = REQUIRED
            .iter()
            .copied()
            .filter(|l| *l != "mot_cur")
            .collect();
        assert_eq!(Fields::map(&labels), Err("mot_cur"));
    }
}
