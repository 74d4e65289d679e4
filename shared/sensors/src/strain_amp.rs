//! Dephy 6-channel strain amplifier (I²C address 0x66): six 12-bit bridge channels.
//!
//! Facts from the opensourceleg driver: one read is `read_i2c_block_data(0x66, 8, 10)` (register
//! 8 = CH1_H); current firmware packs the six 12-bit values into the first 9 bytes
//! (`ch1 = b0<<4 | b1>>4`, `ch2 = (b1 & 0x0F)<<8 | b2`, …); pre-2017 firmware sends 2 bytes per
//! channel, big-endian (12 bytes). Counts convert to bridge output as
//! `mV/V = (raw − 2048) / 4095 × 1000 / gain` (the SDK's `(raw−2048)/4095 × exc` volts over
//! `exc × gain`, where the excitation cancels), default gain 125.

/// Default I²C address.
pub const ADDR: u8 = 0x66;
/// First register of a reading (CH1_H).
pub const REG_CH1_H: u8 = 8;
/// Bytes one read transfers (the SDK reads 10; 9 carry data in the packed format).
pub const READ_LEN: usize = 10;
/// Largest count (12 bits).
pub const FULL_SCALE: u16 = 4095;
/// Mid-scale count (zero bridge output).
pub const MID: u16 = 2048;

/// Register layout of the amplifier's firmware.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    /// 6 × 12 bits in 9 bytes (current firmware).
    Packed12,
    /// 6 × 16-bit big-endian words, 12 significant bits (pre-2017 firmware).
    Legacy16,
}

impl Format {
    /// Bytes to read from [`REG_CH1_H`].
    pub fn read_len(self) -> usize {
        match self {
            Format::Packed12 => READ_LEN,
            Format::Legacy16 => 12,
        }
    }
}

/// Six channel counts from the bytes read at [`REG_CH1_H`].
pub fn unpack(format: Format, b: &[u8]) -> Option<[u16; 6]> {
    if b.len() < format.read_len() {
        return None;
    }
    let mut ch = [0u16; 6];
    match format {
        Format::Packed12 => {
            for i in 0..3 {
                let (x, y, z) = (
                    u16::from(b[3 * i]),
                    u16::from(b[3 * i + 1]),
                    u16::from(b[3 * i + 2]),
                );
                ch[2 * i] = (x << 4) | (y >> 4);
                ch[2 * i + 1] = ((y & 0x0F) << 8) | z;
            }
        }
        Format::Legacy16 => {
            for (i, c) in ch.iter_mut().enumerate() {
                *c = u16::from_be_bytes([b[2 * i], b[2 * i + 1]]) & 0x0FFF;
            }
        }
    }
    Some(ch)
}

/// The packed bytes for six counts (for simulated amplifiers and tests).
pub fn pack(ch: &[u16; 6]) -> [u8; READ_LEN] {
    let mut b = [0u8; READ_LEN];
    for i in 0..3 {
        let (p, q) = (ch[2 * i] & 0xFFF, ch[2 * i + 1] & 0xFFF);
        b[3 * i] = (p >> 4) as u8;
        b[3 * i + 1] = (((p & 0xF) << 4) | (q >> 8)) as u8;
        b[3 * i + 2] = (q & 0xFF) as u8;
    }
    b
}

/// Bridge output of one channel, mV/V, for amplifier gain `gain`.
pub fn counts_to_mv_per_v(raw: u16, gain: f32) -> f32 {
    (f32::from(raw) - f32::from(MID)) / f32::from(FULL_SCALE) * 1000.0 / gain
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packed_layout_from_the_sdk_formula() {
        // ch1 = b0<<4 | b1>>4, ch2 = (b1&0x0F)<<8 | b2.
        let b = [0xAB, 0xCD, 0xEF, 0x12, 0x34, 0x56, 0x80, 0x08, 0x00, 0x00];
        let ch = unpack(Format::Packed12, &b).expect("10 bytes");
        assert_eq!(ch, [0xABC, 0xDEF, 0x123, 0x456, 0x800, 0x800]);
        assert_eq!(pack(&ch), b);
        assert_eq!(unpack(Format::Packed12, &b[..9]), None);
    }

    #[test]
    fn legacy_layout() {
        let b = [0x0F, 0xFF, 0x00, 0x00, 0x08, 0x00, 0xF1, 0x23, 0, 1, 0, 2];
        let ch = unpack(Format::Legacy16, &b).expect("12 bytes");
        assert_eq!(ch, [4095, 0, 2048, 0x123, 1, 2]);
    }

    #[test]
    fn conversion() {
        assert_eq!(counts_to_mv_per_v(MID, 125.0), 0.0);
        // Full scale at gain 125: (4095-2048)/4095*1000/125 = 3.9990 mV/V.
        assert!((counts_to_mv_per_v(4095, 125.0) - 3.999_023).abs() < 1e-4);
        assert!((counts_to_mv_per_v(0, 125.0) + 4.000_977).abs() < 1e-4);
    }
}
