//! LORD/MicroStrain 3DM-GX5-family IMU over a serial port, speaking MIP (the OSL SDK reads the same
//! unit through MSCL at 921600 baud on `/dev/ttyUSB0`).
//!
//! # Protocol facts used
//!
//! A MIP packet is `0x75 0x65` (sync), a descriptor-set byte, a payload-length byte, the payload,
//! and a 2-byte checksum. The payload is a sequence of fields, each `length, descriptor, data…`
//! where `length` counts itself and the descriptor (so a field is `length` bytes in all and an
//! empty field has length 2). The checksum is the 8-bit Fletcher sum over header and payload:
//! `sum1 += b; sum2 += sum1` (both mod 256) for every byte, sent `sum1` then `sum2` (the 16-bit
//! value `sum1 << 8 | sum2`, big-endian). The MIP reference's ping example `75 65 01 02 02 01`
//! ends in `E0 C6`, which this rule reproduces (see the tests). Multi-byte values are big-endian,
//! floats IEEE-754 single precision.
//!
//! Commands used (descriptor set / field descriptor): Ping `0x01/0x01`, Set to Idle `0x01/0x02`,
//! Resume `0x01/0x06`; in the 3DM set `0x0C`: Get IMU Data Base Rate `0x06` (reply field `0x83`,
//! u16 Hz), IMU (sensor) Message Format `0x08` (function selector `0x01` = apply, a count, then
//! per quantity its data descriptor and a u16 rate decimation of the base rate), and Datastream
//! Control `0x11` (function `0x01`, stream selector, enable byte; GX5-generation devices take the
//! legacy selector `0x01` for the IMU stream, not the descriptor set `0x80`). Every command is
//! answered by a packet in the command's descriptor set holding an ACK/NACK field `0xF1`: the
//! echoed command descriptor and an error code (0 ACK; 1 unknown command, 2 invalid checksum,
//! 3 invalid parameter, 4 command failed, 5 command timed out), possibly followed by reply fields.
//!
//! # Data: the IMU (sensor) set, and the filter's attitude on request
//!
//! The driver streams descriptor set `0x80` with scaled accelerometer `0x04` (3 × f32, g) and
//! scaled gyro `0x05` (3 × f32, rad/s): the specific force including gravity and the raw angular
//! rate the controller's IMU channels want, on every member of the family (including the
//! filter-less GX5-10). The estimation filter's "linear acceleration" has gravity removed, so it
//! is not used for the channels.
//!
//! With [`MipImuCfg::orientation`] the driver also streams the filter set `0x82` with the
//! attitude matrix `0x04` (9 × f32 row-major `M`, NED → sensor: `v_sensor = M · v_ned`, then a
//! u16 valid flag), set up with Get Estimation Filter Base Rate `0x0C/0x0B` (reply `0x8A`),
//! Estimation Filter Message Format `0x0C/0x0A` and Datastream Control with the legacy filter
//! selector `0x03`. Its third column is gravity's direction in chip axes, so [`Reading::up`] is
//! `-M · [0, 0, 1]` rotated by the mounting: the thigh's inclination without the thigh's own
//! acceleration that the accelerometer's gravity direction carries in swing. An attitude flagged
//! invalid (the filter initialising or diverged), malformed, or older than the staleness limit
//! leaves `up` empty and is counted; the sensor data stays valid.
//!
//! Counts are converted with g = 9.80665 m/s² and then rotated by the mounting matrix (chip axes
//! → segment frame). A value that is not finite, or beyond the widest range any GX5 option has
//! (±20 g, ±900 °/s) by a margin, cannot be a measurement and makes the sample
//! [`SensorError::Invalid`].
//!
//! # Rate
//!
//! Output rates are the device's base rate divided by a whole number (issue #384 of the SDK: on
//! the OSL's unit the base is 500 Hz). The driver asks the device for its base rate and refuses a
//! requested rate that does not divide it, naming the nearest valid rates, rather than truncating
//! the decimation as MSCL does. The default, 250 Hz, is valid for both 500 and 1000 Hz bases and
//! gives the 100 Hz control cycle two or three fresh samples per cycle.
//!
//! # Staleness
//!
//! [`SensorDevice::read`] is called once per control cycle. A cycle without a new packet returns
//! the last sample again with its age in cycles; [`DEFAULT_STALE_CYCLES`] = 3 such cycles in a
//! row is an error. Why 3: at 250 Hz every 10 ms cycle should bring 2–3 packets; a USB-serial
//! bridge's latency timer (16 ms by default on FTDI parts) can legitimately deliver nothing for
//! one, occasionally two, cycles; a 30 ms gap is beyond that and more lag than a held sample
//! should carry into the gait controller.
//!
//! # Wiring
//!
//! hwio (`i2c_sensors`, `[hw.imu.<segment>] kind = "mip"`) builds one [`MipImu`] per IMU at
//! start-up, outside the real-time loop because [`MipImu::open`] blocks for up to a few command
//! timeouts; then calls `read` once per cycle and copies [`Reading::block`] into the frame's IMU
//! block (acc x,y,z then gyro x,y,z, the osl-msgs channel order), mapping errors to the frame's
//! validity bits like the other sensors. On shutdown, [`MipImu::stop`] idles the device.
//! For the lowest latency on an FTDI bridge, set its `latency_timer` to 1 ms (a udev rule).

use std::path::Path;
use std::time::{Duration, Instant};

use crate::serial::{SerialOpenError, SerialPort};
use crate::{FailureRun, SensorDevice, SensorError};

/// First sync byte.
pub const SYNC1: u8 = 0x75;
/// Second sync byte.
pub const SYNC2: u8 = 0x65;
/// Header bytes (sync, descriptor set, payload length).
pub const HEADER_LEN: usize = 4;
/// Longest possible packet: header, a 255-byte payload, checksum.
pub const MAX_PACKET: usize = HEADER_LEN + 255 + 2;
/// Standard gravity, m/s² per g.
pub const G: f32 = 9.806_65;

/// Descriptor sets and field descriptors.
pub mod desc {
    /// Base command set.
    pub const BASE_SET: u8 = 0x01;
    /// Ping (base set).
    pub const PING: u8 = 0x01;
    /// Set to Idle (base set): stops streaming.
    pub const SET_IDLE: u8 = 0x02;
    /// Resume (base set): back to the mode before Set to Idle.
    pub const RESUME: u8 = 0x06;
    /// 3DM command set.
    pub const CMD_3DM_SET: u8 = 0x0C;
    /// Get IMU Data Base Rate (3DM set).
    pub const GET_IMU_BASE_RATE: u8 = 0x06;
    /// IMU (sensor) Message Format (3DM set).
    pub const IMU_MESSAGE_FORMAT: u8 = 0x08;
    /// Datastream Control (3DM set).
    pub const DATASTREAM_CONTROL: u8 = 0x11;
    /// Reply field: ACK/NACK.
    pub const REPLY_ACK: u8 = 0xF1;
    /// Reply field: IMU data base rate (u16, Hz).
    pub const REPLY_IMU_BASE_RATE: u8 = 0x83;
    /// Datastream Control selector for the IMU stream on GX5-generation devices.
    pub const LEGACY_IMU_STREAM: u8 = 0x01;
    /// IMU (sensor) data set.
    pub const SENSOR_SET: u8 = 0x80;
    /// Scaled accelerometer vector, 3 × f32, g.
    pub const SCALED_ACCEL: u8 = 0x04;
    /// Scaled gyro vector, 3 × f32, rad/s.
    pub const SCALED_GYRO: u8 = 0x05;
    /// Estimation Filter Message Format (3DM set).
    pub const FILTER_MESSAGE_FORMAT: u8 = 0x0A;
    /// Get Estimation Filter Base Rate (3DM set).
    pub const GET_FILTER_BASE_RATE: u8 = 0x0B;
    /// Reply field: estimation filter base rate (u16, Hz).
    pub const REPLY_FILTER_BASE_RATE: u8 = 0x8A;
    /// Datastream Control selector for the estimation-filter stream on GX5-generation devices.
    pub const LEGACY_FILTER_STREAM: u8 = 0x03;
    /// Estimation-filter data set.
    pub const FILTER_SET: u8 = 0x82;
    /// Attitude as a direction-cosine matrix `M` (NED → sensor, `v_sensor = M · v_ned`), 9 × f32
    /// row-major, then a u16 valid flag (1 valid).
    pub const ATT_MATRIX: u8 = 0x04;
}

/// The 2 checksum bytes of `bytes` (header and payload), in transmission order.
pub fn checksum(bytes: &[u8]) -> [u8; 2] {
    let (mut s1, mut s2) = (0u8, 0u8);
    for &b in bytes {
        s1 = s1.wrapping_add(b);
        s2 = s2.wrapping_add(s1);
    }
    [s1, s2]
}

/// One field of a packet's payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field<'a> {
    /// Field descriptor.
    pub descriptor: u8,
    /// Field data (after the length and descriptor bytes).
    pub data: &'a [u8],
}

/// Fields of a well-formed payload, in order.
#[derive(Debug, Clone)]
pub struct Fields<'a> {
    rest: &'a [u8],
}

impl<'a> Iterator for Fields<'a> {
    type Item = Field<'a>;

    fn next(&mut self) -> Option<Field<'a>> {
        let len = usize::from(*self.rest.first()?);
        if len < 2 || len > self.rest.len() {
            return None;
        }
        let f = Field {
            descriptor: self.rest[1],
            data: &self.rest[2..len],
        };
        self.rest = &self.rest[len..];
        Some(f)
    }
}

/// True when the fields exactly tile `payload` (every length ≥ 2, none overruns).
pub fn fields_well_formed(payload: &[u8]) -> bool {
    let mut i = 0;
    while i < payload.len() {
        let len = usize::from(payload[i]);
        if len < 2 || i + len > payload.len() {
            return false;
        }
        i += len;
    }
    true
}

/// A complete packet whose checksum and field structure have been checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Packet<'a> {
    bytes: &'a [u8],
}

/// Why a byte slice is not one packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PacketError {
    /// Too short, wrong sync bytes or a length that disagrees with the slice.
    #[error("not a MIP packet (framing)")]
    Framing,
    /// Checksum mismatch.
    #[error("MIP checksum mismatch")]
    Checksum,
    /// Fields do not tile the payload.
    #[error("MIP payload fields malformed")]
    Fields,
}

impl<'a> Packet<'a> {
    /// Checks that `bytes` is exactly one packet.
    pub fn parse(bytes: &'a [u8]) -> Result<Self, PacketError> {
        if bytes.len() < HEADER_LEN + 2 || bytes[0] != SYNC1 || bytes[1] != SYNC2 {
            return Err(PacketError::Framing);
        }
        let total = HEADER_LEN + usize::from(bytes[3]) + 2;
        if bytes.len() != total {
            return Err(PacketError::Framing);
        }
        if checksum(&bytes[..total - 2]) != bytes[total - 2..] {
            return Err(PacketError::Checksum);
        }
        if !fields_well_formed(&bytes[HEADER_LEN..total - 2]) {
            return Err(PacketError::Fields);
        }
        Ok(Packet { bytes })
    }

    /// Descriptor set.
    pub fn descriptor_set(&self) -> u8 {
        self.bytes[2]
    }

    /// Payload (the fields).
    pub fn payload(&self) -> &'a [u8] {
        &self.bytes[HEADER_LEN..self.bytes.len() - 2]
    }

    /// The whole packet as sent.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }

    /// The payload's fields.
    pub fn fields(&self) -> Fields<'a> {
        Fields {
            rest: self.payload(),
        }
    }

    /// The first field with `descriptor`.
    pub fn field(&self, descriptor: u8) -> Option<Field<'a>> {
        self.fields().find(|f| f.descriptor == descriptor)
    }

    /// The device's answer to command `command` of this packet's descriptor set, if the packet
    /// holds one (an ACK/NACK field echoing it).
    pub fn ack_for(&self, command: u8) -> Option<AckCode> {
        self.fields()
            .find(|f| f.descriptor == desc::REPLY_ACK && f.data.len() == 2 && f.data[0] == command)
            .map(|f| AckCode::from_byte(f.data[1]))
    }
}

/// The error code of an ACK/NACK field.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AckCode {
    /// 0x00: command accepted.
    Ok,
    /// 0x01: the device does not know the command.
    UnknownCommand,
    /// 0x02: the device computed a different checksum for the command.
    InvalidChecksum,
    /// 0x03: a parameter is missing, out of range or unsupported.
    InvalidParameter,
    /// 0x04: the command was understood but failed.
    CommandFailed,
    /// 0x05: the device timed out executing it.
    CommandTimeout,
    /// A code this driver does not know.
    Other(u8),
}

impl AckCode {
    /// The code for byte `b`.
    pub fn from_byte(b: u8) -> Self {
        match b {
            0 => AckCode::Ok,
            1 => AckCode::UnknownCommand,
            2 => AckCode::InvalidChecksum,
            3 => AckCode::InvalidParameter,
            4 => AckCode::CommandFailed,
            5 => AckCode::CommandTimeout,
            c => AckCode::Other(c),
        }
    }

    /// The wire byte.
    pub fn to_byte(self) -> u8 {
        match self {
            AckCode::Ok => 0,
            AckCode::UnknownCommand => 1,
            AckCode::InvalidChecksum => 2,
            AckCode::InvalidParameter => 3,
            AckCode::CommandFailed => 4,
            AckCode::CommandTimeout => 5,
            AckCode::Other(c) => c,
        }
    }
}

impl core::fmt::Display for AckCode {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let what = match self {
            AckCode::Ok => "ok",
            AckCode::UnknownCommand => "unknown command",
            AckCode::InvalidChecksum => "invalid checksum",
            AckCode::InvalidParameter => "invalid parameter",
            AckCode::CommandFailed => "command failed",
            AckCode::CommandTimeout => "command timed out",
            AckCode::Other(_) => "unknown error code",
        };
        write!(f, "{what} (0x{:02X})", self.to_byte())
    }
}

/// What the parser has seen.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ParserStats {
    /// Packets emitted.
    pub packets: u64,
    /// Candidates (sync bytes and a length) whose checksum did not match. A corrupted packet
    /// counts once; sync bytes occurring by chance in garbage count too.
    pub bad_checksums: u64,
    /// Packets with a good checksum whose fields do not tile the payload (dropped whole).
    pub malformed: u64,
    /// Bytes skipped while looking for a packet start.
    pub discarded_bytes: u64,
}

const PARSER_CAP: usize = 2 * MAX_PACKET;

/// Incremental MIP parser over a fixed buffer: feed it bytes as they arrive, in any chunking; it
/// hands out every complete packet with a good checksum. After a bad checksum it rescans from the
/// byte after the false sync, so a genuine packet that started inside the bad candidate is still
/// found.
pub struct Parser {
    buf: [u8; PARSER_CAP],
    start: usize,
    end: usize,
    /// Counters.
    pub stats: ParserStats,
}

impl Default for Parser {
    fn default() -> Self {
        Parser {
            buf: [0; PARSER_CAP],
            start: 0,
            end: 0,
            stats: ParserStats::default(),
        }
    }
}

impl Parser {
    /// An empty parser.
    pub fn new() -> Self {
        Self::default()
    }

    /// Bytes held, waiting for the rest of a packet.
    pub fn pending(&self) -> usize {
        self.end - self.start
    }

    /// Forgets buffered bytes (counters are kept).
    pub fn clear(&mut self) {
        self.start = 0;
        self.end = 0;
    }

    /// Parses `data`, calling `on_packet` for each complete, valid packet in stream order.
    pub fn feed(&mut self, mut data: &[u8], mut on_packet: impl FnMut(Packet<'_>)) {
        while !data.is_empty() {
            if self.start > 0 {
                self.buf.copy_within(self.start..self.end, 0);
                self.end -= self.start;
                self.start = 0;
            }
            // After a scan at most one incomplete packet (< MAX_PACKET bytes) is held, so there
            // is always room here.
            let n = data.len().min(PARSER_CAP - self.end);
            self.buf[self.end..self.end + n].copy_from_slice(&data[..n]);
            self.end += n;
            data = &data[n..];
            self.scan(&mut on_packet);
        }
    }

    fn scan(&mut self, on_packet: &mut impl FnMut(Packet<'_>)) {
        loop {
            let avail = &self.buf[self.start..self.end];
            match avail.iter().position(|&b| b == SYNC1) {
                None => {
                    self.stats.discarded_bytes += avail.len() as u64;
                    self.start = 0;
                    self.end = 0;
                    return;
                }
                Some(i) => {
                    self.stats.discarded_bytes += i as u64;
                    self.start += i;
                }
            }
            let avail = &self.buf[self.start..self.end];
            if avail.len() < 2 {
                return;
            }
            if avail[1] != SYNC2 {
                self.stats.discarded_bytes += 1;
                self.start += 1;
                continue;
            }
            if avail.len() < HEADER_LEN {
                return;
            }
            let total = HEADER_LEN + usize::from(avail[3]) + 2;
            if avail.len() < total {
                return;
            }
            match Packet::parse(&avail[..total]) {
                Ok(p) => {
                    self.stats.packets += 1;
                    on_packet(p);
                    self.start += total;
                }
                Err(PacketError::Fields) => {
                    self.stats.malformed += 1;
                    self.start += total;
                }
                Err(_) => {
                    self.stats.bad_checksums += 1;
                    self.stats.discarded_bytes += 1;
                    self.start += 1;
                }
            }
        }
    }
}

/// An encoded packet in a fixed buffer (commands and simulated device output).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Encoded {
    buf: [u8; MAX_PACKET],
    len: usize,
}

impl Encoded {
    /// The packet's bytes.
    pub fn bytes(&self) -> &[u8] {
        &self.buf[..self.len]
    }

    /// Descriptor set.
    pub fn descriptor_set(&self) -> u8 {
        self.buf[2]
    }

    /// Descriptor of the first field (the command, for a command packet).
    pub fn first_field(&self) -> u8 {
        self.buf[5]
    }
}

/// Encodes a packet of `fields` (descriptor, data) in `descriptor_set`; `None` when they do not
/// fit in a 255-byte payload.
pub fn encode(descriptor_set: u8, fields: &[(u8, &[u8])]) -> Option<Encoded> {
    let mut e = Encoded {
        buf: [0; MAX_PACKET],
        len: HEADER_LEN,
    };
    e.buf[0] = SYNC1;
    e.buf[1] = SYNC2;
    e.buf[2] = descriptor_set;
    for (d, data) in fields {
        let flen = data.len() + 2;
        if flen > 255 || e.len + flen > HEADER_LEN + 255 {
            return None;
        }
        e.buf[e.len] = flen as u8;
        e.buf[e.len + 1] = *d;
        e.buf[e.len + 2..e.len + flen].copy_from_slice(data);
        e.len += flen;
    }
    e.buf[3] = (e.len - HEADER_LEN) as u8;
    let c = checksum(&e.buf[..e.len]);
    e.buf[e.len..e.len + 2].copy_from_slice(&c);
    e.len += 2;
    Some(e)
}

fn command(set: u8, cmd: u8, data: &[u8]) -> Encoded {
    encode(set, &[(cmd, data)]).expect("every command built here has under 60 bytes of data")
}

/// Ping.
pub fn ping() -> Encoded {
    command(desc::BASE_SET, desc::PING, &[])
}

/// Set to Idle.
pub fn set_idle() -> Encoded {
    command(desc::BASE_SET, desc::SET_IDLE, &[])
}

/// Resume.
pub fn resume() -> Encoded {
    command(desc::BASE_SET, desc::RESUME, &[])
}

/// Get IMU Data Base Rate.
pub fn get_imu_base_rate() -> Encoded {
    command(desc::CMD_3DM_SET, desc::GET_IMU_BASE_RATE, &[])
}

/// Get Estimation Filter Base Rate.
pub fn get_filter_base_rate() -> Encoded {
    command(desc::CMD_3DM_SET, desc::GET_FILTER_BASE_RATE, &[])
}

/// Most quantities one IMU Message Format command carries here.
pub const MAX_FORMAT_ENTRIES: usize = 8;

/// IMU Message Format, "apply new settings": each (data descriptor, decimation); `None` for more
/// than [`MAX_FORMAT_ENTRIES`].
pub fn imu_message_format(entries: &[(u8, u16)]) -> Option<Encoded> {
    message_format(desc::IMU_MESSAGE_FORMAT, entries)
}

/// Estimation Filter Message Format, "apply new settings", laid out as the IMU one.
pub fn filter_message_format(entries: &[(u8, u16)]) -> Option<Encoded> {
    message_format(desc::FILTER_MESSAGE_FORMAT, entries)
}

fn message_format(cmd: u8, entries: &[(u8, u16)]) -> Option<Encoded> {
    if entries.len() > MAX_FORMAT_ENTRIES {
        return None;
    }
    let mut data = [0u8; 2 + 3 * MAX_FORMAT_ENTRIES];
    data[0] = 0x01;
    data[1] = entries.len() as u8;
    for (i, (d, dec)) in entries.iter().enumerate() {
        data[2 + 3 * i] = *d;
        data[3 + 3 * i..5 + 3 * i].copy_from_slice(&dec.to_be_bytes());
    }
    Some(command(
        desc::CMD_3DM_SET,
        cmd,
        &data[..2 + 3 * entries.len()],
    ))
}

/// Datastream Control, "apply new settings", for stream selector `stream`.
pub fn datastream_control(stream: u8, enable: bool) -> Encoded {
    command(
        desc::CMD_3DM_SET,
        desc::DATASTREAM_CONTROL,
        &[0x01, stream, u8::from(enable)],
    )
}

/// A sensor-set packet with scaled accelerometer (g) and gyro (rad/s), as the device streams it
/// (for simulated devices and tests).
pub fn sensor_packet(accel_g: [f32; 3], gyro_rad_s: [f32; 3]) -> Encoded {
    let vec = |v: [f32; 3]| {
        let mut b = [0u8; 12];
        for (i, x) in v.iter().enumerate() {
            b[4 * i..4 * i + 4].copy_from_slice(&x.to_be_bytes());
        }
        b
    };
    let (a, g) = (vec(accel_g), vec(gyro_rad_s));
    encode(
        desc::SENSOR_SET,
        &[(desc::SCALED_ACCEL, &a), (desc::SCALED_GYRO, &g)],
    )
    .expect("two 14-byte fields fit a 255-byte payload")
}

/// Accelerometer and gyro as the chip reports them (chip axes, g and rad/s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSample {
    /// Scaled accelerometer, g.
    pub accel_g: [f32; 3],
    /// Scaled gyro, rad/s.
    pub gyro_rad_s: [f32; 3],
}

fn vec3(data: &[u8]) -> Option<[f32; 3]> {
    if data.len() != 12 {
        return None;
    }
    let f = |i: usize| f32::from_be_bytes([data[i], data[i + 1], data[i + 2], data[i + 3]]);
    Some([f(0), f(4), f(8)])
}

/// Decodes a sensor-set packet: `Ok(None)` for packets of other sets, `Err` when a sensor packet
/// lacks the accelerometer or gyro field or has one of the wrong size.
pub fn decode_sensor(p: &Packet<'_>) -> Result<Option<ImuSample>, &'static str> {
    if p.descriptor_set() != desc::SENSOR_SET {
        return Ok(None);
    }
    let a = p
        .field(desc::SCALED_ACCEL)
        .ok_or("MIP IMU packet without scaled accelerometer")?;
    let g = p
        .field(desc::SCALED_GYRO)
        .ok_or("MIP IMU packet without scaled gyro")?;
    Ok(Some(ImuSample {
        accel_g: vec3(a.data).ok_or("MIP scaled accelerometer field of wrong size")?,
        gyro_rad_s: vec3(g.data).ok_or("MIP scaled gyro field of wrong size")?,
    }))
}

/// An estimation-filter packet with the attitude matrix `dcm` (NED → sensor, row-major) and its
/// valid flag, as the device streams it (for simulated devices and tests).
pub fn filter_packet(dcm: [[f32; 3]; 3], valid: bool) -> Encoded {
    let mut b = [0u8; 38];
    for (i, x) in dcm.iter().flatten().enumerate() {
        b[4 * i..4 * i + 4].copy_from_slice(&x.to_be_bytes());
    }
    b[36..].copy_from_slice(&u16::from(valid).to_be_bytes());
    encode(desc::FILTER_SET, &[(desc::ATT_MATRIX, &b)]).expect("a 40-byte field fits")
}

/// Decodes a filter-set packet's attitude into the "up" direction in chip axes (the unit vector
/// opposite to gravity, what a still accelerometer reads): `Ok(None)` for packets of other sets
/// or filter packets without the attitude field, `Err` when the attitude is flagged invalid (the
/// filter has not converged), malformed, or not a rotation.
pub fn decode_up(p: &Packet<'_>) -> Result<Option<[f32; 3]>, &'static str> {
    if p.descriptor_set() != desc::FILTER_SET {
        return Ok(None);
    }
    let Some(f) = p.field(desc::ATT_MATRIX) else {
        return Ok(None);
    };
    if f.data.len() != 38 {
        return Err("MIP attitude matrix field of wrong size");
    }
    if u16::from_be_bytes([f.data[36], f.data[37]]) != 1 {
        return Err("MIP attitude flagged invalid (filter not running)");
    }
    let m = |i: usize| {
        let o = 4 * i;
        f32::from_be_bytes([f.data[o], f.data[o + 1], f.data[o + 2], f.data[o + 3]])
    };
    // `M · [0, 0, 1]` (NED down) is the third column; up is its opposite.
    let up = [-m(2), -m(5), -m(8)];
    if !up.iter().all(|x| x.is_finite()) {
        return Err("MIP attitude: non-finite value");
    }
    let n = up.iter().map(|x| x * x).sum::<f32>().sqrt();
    if (n - 1.0).abs() > 1e-2 {
        return Err("MIP attitude: not a rotation (column not of unit length)");
    }
    Ok(Some(up))
}

/// A proper rotation from the chip's axes to the segment frame: `v_segment = R · v_chip`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mounting {
    r: [[f32; 3]; 3],
}

impl Mounting {
    /// Chip axes are the segment axes.
    pub const IDENTITY: Mounting = Mounting {
        r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    };

    /// Checks `rows` is a rotation (orthonormal within 1e-3, determinant +1). A reflection is
    /// refused: accelerations and angular rates transform differently under one (the gyro
    /// would come out with the wrong sign), so a mirrored mounting is always a configuration
    /// error.
    pub fn new(rows: [[f32; 3]; 3]) -> Result<Self, &'static str> {
        for i in 0..3 {
            for j in 0..3 {
                let dot: f32 = (0..3).map(|k| rows[i][k] * rows[j][k]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                if !dot.is_finite() || (dot - want).abs() > 1e-3 {
                    return Err("mounting matrix is not orthonormal");
                }
            }
        }
        let r = rows;
        let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
            - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
        if det < 0.0 {
            return Err("mounting matrix is a reflection (determinant -1), not a rotation");
        }
        Ok(Mounting { r: rows })
    }

    /// `R · v`.
    pub fn apply(&self, v: [f32; 3]) -> [f32; 3] {
        let r = &self.r;
        [0, 1, 2].map(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
    }
}

/// Plausibility limits, segment frame, SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Largest believable |acceleration component|, m/s².
    pub acc_m_s2: f32,
    /// Largest believable |angular-rate component|, rad/s.
    pub gyro_rad_s: f32,
}

impl Default for Limits {
    /// The widest ranges of the GX5 options (±20 g, ±900 °/s) plus 10 %: beyond them the value
    /// cannot be a measurement.
    fn default() -> Self {
        Limits {
            acc_m_s2: 20.0 * G * 1.1,
            gyro_rad_s: 900.0_f32.to_radians() * 1.1,
        }
    }
}

/// One IMU sample in the segment frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// Specific force (gravity included), m/s², x y z.
    pub acc_m_s2: [f32; 3],
    /// Angular rate, rad/s, x y z.
    pub gyro_rad_s: [f32; 3],
    /// Cycles since this sample arrived (0: it came in this cycle).
    pub age_cycles: u32,
    /// The estimation filter's "up" (unit vector opposite to gravity) in the segment frame, when
    /// the orientation is streamed and its newest packet is valid and not stale; `None`
    /// otherwise.
    pub up: Option<[f32; 3]>,
}

impl Reading {
    /// As an IMU block: acc x, y, z then gyro x, y, z (the osl-msgs channel order).
    pub fn block(&self) -> [f32; 6] {
        let (a, g) = (self.acc_m_s2, self.gyro_rad_s);
        [a[0], a[1], a[2], g[0], g[1], g[2]]
    }
}

/// Converts a chip sample to SI units in the segment frame and checks it.
pub fn to_segment(s: &ImuSample, m: &Mounting, lim: &Limits) -> Result<Reading, &'static str> {
    if !s.accel_g.iter().chain(&s.gyro_rad_s).all(|x| x.is_finite()) {
        return Err("MIP IMU: non-finite value");
    }
    let acc = m.apply(s.accel_g.map(|x| x * G));
    let gyro = m.apply(s.gyro_rad_s);
    if acc.iter().any(|x| x.abs() > lim.acc_m_s2) {
        return Err("MIP IMU: acceleration beyond any sensor range");
    }
    if gyro.iter().any(|x| x.abs() > lim.gyro_rad_s) {
        return Err("MIP IMU: angular rate beyond any sensor range");
    }
    Ok(Reading {
        acc_m_s2: acc,
        gyro_rad_s: gyro,
        age_cycles: 0,
        up: None,
    })
}

/// Default consecutive cycles without a new packet before the IMU is stale (module docs).
pub const DEFAULT_STALE_CYCLES: u32 = 3;

/// Counters of the data path.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StreamStats {
    /// Parser counters.
    pub parser: ParserStats,
    /// Sensor packets decoded to a valid sample.
    pub samples: u64,
    /// Sensor packets refused (malformed fields, non-finite or implausible values).
    pub invalid: u64,
    /// Packets of other descriptor sets (late command replies, other streams), ignored.
    pub other: u64,
    /// Cycles that ended in the stale error.
    pub stale_cycles: u64,
    /// Filter packets with a valid attitude.
    pub orientations: u64,
    /// Filter packets whose attitude was refused (flagged invalid, malformed, not a rotation).
    pub orientation_invalid: u64,
    /// Cycles whose reading had no usable orientation although it is streamed.
    pub orientation_missing: u64,
}

/// The pure data path: bytes in, the newest sample out once per cycle, with the staleness rule.
pub struct ImuStream {
    parser: Parser,
    mounting: Mounting,
    limits: Limits,
    stale_after: u32,
    newest: Option<Result<Reading, &'static str>>,
    fresh: bool,
    age: u32,
    samples: u64,
    invalid: u64,
    other: u64,
    stale_total: u64,
    /// The newest filter attitude ("up", segment frame) or its refusal.
    up: Option<Result<[f32; 3], &'static str>>,
    up_fresh: bool,
    up_age: u32,
    orientations: u64,
    orientation_invalid: u64,
    orientation_missing: u64,
    /// The orientation is streamed: a reading without it counts as `orientation_missing`.
    orientation: bool,
}

impl ImuStream {
    /// A stream with this mounting and limits, stale after `stale_after` (≥ 1) empty cycles.
    pub fn new(mounting: Mounting, limits: Limits, stale_after: u32) -> Self {
        ImuStream {
            parser: Parser::new(),
            mounting,
            limits,
            stale_after: stale_after.max(1),
            newest: None,
            fresh: false,
            age: 0,
            samples: 0,
            invalid: 0,
            other: 0,
            stale_total: 0,
            up: None,
            up_fresh: false,
            up_age: 0,
            orientations: 0,
            orientation_invalid: 0,
            orientation_missing: 0,
            orientation: false,
        }
    }

    /// The same stream expecting the filter's attitude too (counts the cycles without it).
    pub fn with_orientation(mut self, on: bool) -> Self {
        self.orientation = on;
        self
    }

    /// Parses bytes from the port; the newest sensor packet wins.
    pub fn feed(&mut self, bytes: &[u8]) {
        let (m, lim) = (self.mounting, self.limits);
        let mut newest = None;
        let mut up = None;
        let (mut samples, mut invalid, mut other) = (0, 0, 0);
        let (mut ups, mut up_bad) = (0, 0);
        self.parser.feed(bytes, |p| match decode_sensor(&p) {
            Ok(None) if p.descriptor_set() == desc::FILTER_SET => match decode_up(&p) {
                Ok(Some(u)) => {
                    ups += 1;
                    up = Some(Ok(m.apply(u)));
                }
                Ok(None) => other += 1,
                Err(why) => {
                    up_bad += 1;
                    up = Some(Err(why));
                }
            },
            Ok(Some(s)) => {
                let r = to_segment(&s, &m, &lim);
                if r.is_ok() {
                    samples += 1;
                } else {
                    invalid += 1;
                }
                newest = Some(r);
            }
            Ok(None) => other += 1,
            Err(why) => {
                invalid += 1;
                newest = Some(Err(why));
            }
        });
        self.samples += samples;
        self.invalid += invalid;
        self.other += other;
        self.orientations += ups;
        self.orientation_invalid += up_bad;
        if newest.is_some() {
            self.newest = newest;
            self.fresh = true;
        }
        if up.is_some() {
            self.up = up;
            self.up_fresh = true;
        }
    }

    /// Ends a cycle: the newest sample (held, with its age, when nothing new came), the newest
    /// packet's refusal, or [`SensorError::NotResponding`] after `stale_after` empty cycles.
    pub fn take(&mut self) -> Result<Reading, SensorError> {
        if self.fresh {
            self.fresh = false;
            self.age = 0;
        } else {
            self.age = self.age.saturating_add(1);
        }
        if self.up_fresh {
            self.up_fresh = false;
            self.up_age = 0;
        } else {
            self.up_age = self.up_age.saturating_add(1);
        }
        if self.age >= self.stale_after {
            self.stale_total += 1;
            return Err(SensorError::NotResponding(self.age));
        }
        match self.newest {
            None => Err(SensorError::Invalid("MIP IMU: no sample received yet")),
            Some(Err(why)) => Err(SensorError::Invalid(why)),
            Some(Ok(r)) => {
                let up = match self.up {
                    Some(Ok(u)) if self.up_age < self.stale_after => Some(u),
                    _ => None,
                };
                if up.is_none() && self.orientation {
                    self.orientation_missing += 1;
                }
                Ok(Reading {
                    age_cycles: self.age,
                    up,
                    ..r
                })
            }
        }
    }

    /// Forgets samples and buffered bytes (after setup, whose traffic is not data).
    pub fn reset(&mut self) {
        self.parser.clear();
        self.newest = None;
        self.fresh = false;
        self.age = 0;
        self.up = None;
        self.up_fresh = false;
        self.up_age = 0;
    }

    /// Counters.
    pub fn stats(&self) -> StreamStats {
        StreamStats {
            parser: self.parser.stats,
            samples: self.samples,
            invalid: self.invalid,
            other: self.other,
            stale_cycles: self.stale_total,
            orientations: self.orientations,
            orientation_invalid: self.orientation_invalid,
            orientation_missing: self.orientation_missing,
        }
    }
}

/// Why a rate cannot be set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error(
    "{rate_hz} Hz is not the {base_hz} Hz base rate divided by a whole number (nearest valid: {below} Hz below, {above} Hz above)"
)]
pub struct RateError {
    /// Requested rate.
    pub rate_hz: u16,
    /// The device's base rate.
    pub base_hz: u16,
    /// Nearest valid whole-Hz rate below (0 if none).
    pub below: u16,
    /// Nearest valid whole-Hz rate above (the base rate at most).
    pub above: u16,
}

/// The decimation giving `rate_hz` from `base_hz`, or why there is none.
pub fn decimation(base_hz: u16, rate_hz: u16) -> Result<u16, RateError> {
    if base_hz > 0 && rate_hz > 0 && rate_hz <= base_hz && base_hz.is_multiple_of(rate_hz) {
        return Ok(base_hz / rate_hz);
    }
    let valid = |r: &u16| *r > 0 && base_hz.is_multiple_of(*r);
    Err(RateError {
        rate_hz,
        base_hz,
        below: (1..rate_hz.min(base_hz.saturating_add(1)))
            .rev()
            .find(valid)
            .unwrap_or(0),
        above: (rate_hz.saturating_add(1)..=base_hz)
            .find(valid)
            .unwrap_or(base_hz),
    })
}

/// Why the IMU could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum MipError {
    /// The port could not be opened or configured.
    #[error(transparent)]
    Open(#[from] SerialOpenError),
    /// A read or write on the port failed.
    #[error("MIP IMU: {step}: OS error {errno}")]
    Io {
        /// What the driver was doing.
        step: &'static str,
        /// `errno`.
        errno: i32,
    },
    /// No answer to a command in time.
    #[error("MIP IMU: no answer to {command} within {ms} ms")]
    Timeout {
        /// The command.
        command: &'static str,
        /// The timeout.
        ms: u32,
    },
    /// The device refused a command.
    #[error("MIP IMU: {command} refused: {code}")]
    Nack {
        /// The command.
        command: &'static str,
        /// The device's error code.
        code: AckCode,
    },
    /// The device's reply lacked the expected data.
    #[error("MIP IMU: {command}: {what}")]
    BadReply {
        /// The command.
        command: &'static str,
        /// What was wrong.
        what: &'static str,
    },
    /// The requested rate is not a decimation of the base rate.
    #[error("MIP IMU: {0}")]
    Rate(RateError),
    /// Configuration refused before talking to the device.
    #[error("MIP IMU: {0}")]
    Config(&'static str),
}

/// Configuration of one IMU.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MipImuCfg {
    /// Report name (`"shank_imu"`).
    pub name: &'static str,
    /// Serial speed (the OSL unit: 921600).
    pub baud: u32,
    /// Output rate, Hz; must divide the device's base rate.
    pub rate_hz: u16,
    /// Chip axes → segment frame.
    pub mounting: Mounting,
    /// Plausibility limits.
    pub limits: Limits,
    /// Empty cycles before the IMU is stale.
    pub stale_cycles: u32,
    /// Consecutive failed port reads before the IMU is not responding.
    pub fail_limit: u32,
    /// How long each setup command may wait for its answer, ms.
    pub command_timeout_ms: u32,
    /// Also stream the estimation filter's attitude (set `0x82`) at `rate_hz`, for
    /// [`Reading::up`]; for AHRS models (3DM-GX5-25 and up), not the filter-less GX5-10.
    pub orientation: bool,
}

impl MipImuCfg {
    /// The defaults: 921600 baud, 250 Hz, identity mounting, 3 stale cycles, 200 ms per command.
    pub fn new(name: &'static str) -> Self {
        MipImuCfg {
            name,
            baud: 921_600,
            rate_hz: 250,
            mounting: Mounting::IDENTITY,
            limits: Limits::default(),
            stale_cycles: DEFAULT_STALE_CYCLES,
            fail_limit: 5,
            command_timeout_ms: 200,
            orientation: false,
        }
    }
}

/// Bytes one port read takes.
const READ_CHUNK: usize = 256;
/// Port reads per cycle at most: 16 × 256 B is 4 kB, four times what 921600 baud can deliver in
/// 10 ms, so a cycle drains the port but a runaway stream cannot hold the cycle.
const MAX_READS_PER_CYCLE: usize = 16;

/// A MIP IMU on a serial port, streaming the sensor set.
pub struct MipImu {
    port: SerialPort,
    cfg: MipImuCfg,
    stream: ImuStream,
    fails: FailureRun,
    base_rate_hz: u16,
}

impl MipImu {
    /// Opens `path` and sets the device up: ping, idle, base rate, message format at the
    /// configured rate, IMU stream on, resume. Blocks for at most one command timeout per step.
    pub fn open(path: &Path, cfg: MipImuCfg) -> Result<Self, MipError> {
        if cfg.rate_hz == 0 {
            return Err(MipError::Config("rate must be above 0 Hz"));
        }
        let port = SerialPort::open(path, cfg.baud)?;
        let mut imu = MipImu {
            port,
            cfg,
            stream: ImuStream::new(cfg.mounting, cfg.limits, cfg.stale_cycles)
                .with_orientation(cfg.orientation),
            fails: FailureRun::default(),
            base_rate_hz: 0,
        };
        imu.transact(&ping(), "ping", |_| Some(()))?;
        imu.transact(&set_idle(), "set to idle", |_| Some(()))?;
        let base = imu
            .transact(&get_imu_base_rate(), "get IMU base rate", |p| {
                let f = p.field(desc::REPLY_IMU_BASE_RATE)?;
                (f.data.len() == 2).then(|| u16::from_be_bytes([f.data[0], f.data[1]]))
            })?
            .ok_or(MipError::BadReply {
                command: "get IMU base rate",
                what: "ACK without a base-rate field",
            })?;
        imu.base_rate_hz = base;
        let dec = decimation(base, cfg.rate_hz).map_err(MipError::Rate)?;
        let fmt = imu_message_format(&[(desc::SCALED_ACCEL, dec), (desc::SCALED_GYRO, dec)])
            .ok_or(MipError::Config("message format too long"))?;
        imu.transact(&fmt, "IMU message format", |_| Some(()))?;
        imu.transact(
            &datastream_control(desc::LEGACY_IMU_STREAM, true),
            "enable IMU stream",
            |_| Some(()),
        )?;
        if cfg.orientation {
            let base = imu
                .transact(&get_filter_base_rate(), "get filter base rate", |p| {
                    let f = p.field(desc::REPLY_FILTER_BASE_RATE)?;
                    (f.data.len() == 2).then(|| u16::from_be_bytes([f.data[0], f.data[1]]))
                })?
                .ok_or(MipError::BadReply {
                    command: "get filter base rate",
                    what: "ACK without a base-rate field",
                })?;
            let dec = decimation(base, cfg.rate_hz).map_err(MipError::Rate)?;
            let fmt = filter_message_format(&[(desc::ATT_MATRIX, dec)])
                .ok_or(MipError::Config("filter message format too long"))?;
            imu.transact(&fmt, "filter message format", |_| Some(()))?;
            imu.transact(
                &datastream_control(desc::LEGACY_FILTER_STREAM, true),
                "enable filter stream",
                |_| Some(()),
            )?;
        }
        imu.transact(&resume(), "resume", |_| Some(()))?;
        imu.stream.reset();
        Ok(imu)
    }

    /// The device's IMU base rate, Hz.
    pub fn base_rate_hz(&self) -> u16 {
        self.base_rate_hz
    }

    /// Data-path counters.
    pub fn stats(&self) -> StreamStats {
        self.stream.stats()
    }

    /// Failed port reads so far.
    pub fn failed_reads(&self) -> u64 {
        self.fails.total
    }

    /// Stops the stream (Set to Idle), for shutdown; blocks up to one command timeout.
    pub fn stop(&mut self) -> Result<(), MipError> {
        self.transact(&set_idle(), "set to idle", |_| Some(()))?;
        self.stream.reset();
        Ok(())
    }

    /// Sends `cmd` and waits for its ACK; `extract` reads reply data from the ACK's packet.
    fn transact<T>(
        &mut self,
        cmd: &Encoded,
        name: &'static str,
        mut extract: impl FnMut(&Packet<'_>) -> Option<T>,
    ) -> Result<Option<T>, MipError> {
        let ms = self.cfg.command_timeout_ms;
        let timeout = Duration::from_millis(u64::from(ms));
        let deadline = Instant::now() + timeout;
        self.port
            .write_all(cmd.bytes(), timeout)
            .map_err(|errno| match errno {
                libc::ETIMEDOUT => MipError::Timeout { command: name, ms },
                errno => MipError::Io {
                    step: "write command",
                    errno,
                },
            })?;
        let (set, field) = (cmd.descriptor_set(), cmd.first_field());
        let mut buf = [0u8; READ_CHUNK];
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(MipError::Timeout { command: name, ms });
            }
            self.port
                .wait_readable(left)
                .map_err(|errno| MipError::Io {
                    step: "wait for reply",
                    errno,
                })?;
            let n = self
                .port
                .read_available(&mut buf)
                .map_err(|errno| MipError::Io {
                    step: "read reply",
                    errno,
                })?;
            if n == 0 {
                // A hung-up port polls readable with nothing to read; don't spin on it.
                std::thread::sleep(Duration::from_millis(1).min(left));
                continue;
            }
            let mut answer = None;
            // Stream packets still arriving before Set to Idle takes effect are skipped here.
            self.stream.parser.feed(&buf[..n], |p| {
                if answer.is_none()
                    && p.descriptor_set() == set
                    && let Some(code) = p.ack_for(field)
                {
                    answer = Some((code, extract(&p)));
                }
            });
            match answer {
                Some((AckCode::Ok, data)) => return Ok(data),
                Some((code, _)) => {
                    return Err(MipError::Nack {
                        command: name,
                        code,
                    });
                }
                None => {}
            }
        }
    }
}

impl SensorDevice for MipImu {
    type Reading = Reading;

    fn name(&self) -> &'static str {
        self.cfg.name
    }

    fn read(&mut self, _now_ns: u64) -> Result<Reading, SensorError> {
        let mut buf = [0u8; READ_CHUNK];
        for _ in 0..MAX_READS_PER_CYCLE {
            let r = self.port.read_available(&mut buf);
            let n = self.fails.record(r, self.cfg.fail_limit)?;
            if n == 0 {
                break;
            }
            self.stream.feed(&buf[..n]);
        }
        self.stream.take()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn collect(p: &mut Parser, data: &[u8]) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        p.feed(data, |pk| out.push(pk.bytes().to_vec()));
        out
    }

    #[test]
    fn checksum_from_the_mip_reference() {
        // Sums over 75 65 01 02 02 01: sum1 = 0x1E0 mod 256 = 0xE0, sum2 = 1222 mod 256 = 0xC6.
        assert_eq!(
            checksum(&[0x75, 0x65, 0x01, 0x02, 0x02, 0x01]),
            [0xE0, 0xC6]
        );
        assert_eq!(
            ping().bytes(),
            [0x75, 0x65, 0x01, 0x02, 0x02, 0x01, 0xE0, 0xC6]
        );
        assert_eq!(
            set_idle().bytes(),
            [0x75, 0x65, 0x01, 0x02, 0x02, 0x02, 0xE1, 0xC7]
        );
        assert_eq!(
            resume().bytes(),
            [0x75, 0x65, 0x01, 0x02, 0x02, 0x06, 0xE5, 0xCB]
        );
        // The device's ACK to a ping: field 04 F1 01 00.
        assert_eq!(
            checksum(&[0x75, 0x65, 0x01, 0x04, 0x04, 0xF1, 0x01, 0x00]),
            [0xD5, 0x6A]
        );
        // Enable the IMU stream: 75 65 0C 05 05 11 01 01 01 → sum1 = 0x104 mod 256 = 0x04,
        // sum2 = 1050 mod 256 = 0x1A.
        assert_eq!(
            datastream_control(desc::LEGACY_IMU_STREAM, true).bytes(),
            [
                0x75, 0x65, 0x0C, 0x05, 0x05, 0x11, 0x01, 0x01, 0x01, 0x04, 0x1A
            ]
        );
        assert_eq!(
            get_imu_base_rate().bytes()[..6],
            [0x75, 0x65, 0x0C, 0x02, 0x02, 0x06]
        );
    }

    #[test]
    fn message_format_layout() {
        let f = imu_message_format(&[(desc::SCALED_ACCEL, 2), (desc::SCALED_GYRO, 0x0102)])
            .expect("fits");
        let b = f.bytes();
        // Field: length 10, descriptor 0x08, apply, 2 entries, (04, 0002), (05, 0102).
        assert_eq!(
            b[..14],
            [
                0x75, 0x65, 0x0C, 0x0A, 0x0A, 0x08, 0x01, 0x02, 0x04, 0x00, 0x02, 0x05, 0x01, 0x02
            ]
        );
        assert_eq!(b[14..], checksum(&b[..14]));
        assert!(imu_message_format(&[(4, 1); MAX_FORMAT_ENTRIES + 1]).is_none());
    }

    #[test]
    fn data_packet_round_trip() {
        let e = sensor_packet([0.5, -1.0, 2.0], [0.25, -0.125, 3.0]);
        // 1.0 g as f32 big-endian is 3F 80 00 00; -1.0 is BF 80 00 00.
        assert_eq!(e.bytes()[3], 28, "two 14-byte fields");
        assert_eq!(e.bytes()[4..6], [14, desc::SCALED_ACCEL]);
        assert_eq!(e.bytes()[10..14], [0xBF, 0x80, 0x00, 0x00]);
        let mut p = Parser::new();
        let got = collect(&mut p, e.bytes());
        assert_eq!(got, vec![e.bytes().to_vec()]);
        let pk = Packet::parse(&got[0]).expect("valid");
        let s = decode_sensor(&pk)
            .expect("sensor packet")
            .expect("set 0x80");
        assert_eq!(s.accel_g, [0.5, -1.0, 2.0]);
        assert_eq!(s.gyro_rad_s, [0.25, -0.125, 3.0]);
        assert_eq!(
            decode_sensor(&Packet::parse(ping().bytes()).expect("ok")),
            Ok(None)
        );
        // A sensor packet with only the accelerometer is refused, not half-used.
        let a = encode(desc::SENSOR_SET, &[(desc::SCALED_ACCEL, &[0u8; 12])]).expect("fits");
        assert_eq!(
            decode_sensor(&Packet::parse(a.bytes()).expect("ok")),
            Err("MIP IMU packet without scaled gyro")
        );
    }

    #[test]
    fn split_packets_at_every_point() {
        let e = sensor_packet([0.1, 0.2, 0.3], [0.4, 0.5, 0.6]);
        let mut two = e.bytes().to_vec();
        two.extend_from_slice(ping().bytes());
        for cut in 0..=two.len() {
            let mut p = Parser::new();
            let mut got = collect(&mut p, &two[..cut]);
            got.extend(collect(&mut p, &two[cut..]));
            assert_eq!(got.len(), 2, "cut at {cut}");
            assert_eq!(got[0], e.bytes());
            assert_eq!(got[1], ping().bytes());
            assert_eq!(p.stats.bad_checksums + p.stats.discarded_bytes, 0);
        }
        let mut p = Parser::new();
        let got: Vec<_> = two.iter().flat_map(|b| collect(&mut p, &[*b])).collect();
        assert_eq!(got.len(), 2, "byte by byte");
    }

    #[test]
    fn garbage_then_resync() {
        // Garbage with a lone sync byte, a false header (75 65) claiming a short payload, and a
        // true packet right after.
        let mut s = vec![0x00, 0x75, 0x11, 0xFF, 0x75, 0x65, 0x01, 0x00, 0x42, 0x42];
        s.extend_from_slice(ping().bytes());
        let mut p = Parser::new();
        let got = collect(&mut p, &s);
        assert_eq!(got, vec![ping().bytes().to_vec()]);
        // The false header: 75 65 01 00 + 2 checksum bytes 42 42 fails, once.
        assert_eq!(p.stats.bad_checksums, 1);
        assert_eq!(p.stats.discarded_bytes, 10);
        assert_eq!(p.pending(), 0);
        // A false header claiming a long payload that swallows a real packet: the rescan finds
        // the packet inside once enough bytes arrived.
        let mut s = vec![0x75, 0x65, 0x80, 20];
        s.extend_from_slice(ping().bytes());
        s.extend_from_slice(&[0u8; 20]);
        let mut p = Parser::new();
        let got = collect(&mut p, &s);
        assert_eq!(got, vec![ping().bytes().to_vec()]);
        assert_eq!(p.stats.bad_checksums, 1);
    }

    #[test]
    fn bad_checksum_is_counted_and_skipped() {
        let good = sensor_packet([1.0, 0.0, 0.0], [0.0, 0.0, 1.0]);
        let mut bad = sensor_packet([0.0, 1.0, 0.0], [0.0, 1.0, 0.0])
            .bytes()
            .to_vec();
        bad[8] ^= 0x40;
        let mut s = bad.clone();
        s.extend_from_slice(good.bytes());
        let mut p = Parser::new();
        let got = collect(&mut p, &s);
        assert_eq!(got, vec![good.bytes().to_vec()]);
        assert_eq!(p.stats.bad_checksums, 1);
        assert_eq!(p.stats.packets, 1);
        assert_eq!(Packet::parse(&bad), Err(PacketError::Checksum));
        // Good checksum but fields that overrun the payload: dropped whole, counted.
        let mut m = vec![0x75, 0x65, 0x80, 0x03, 0x05, 0x04, 0x00];
        let c = checksum(&m);
        m.extend_from_slice(&c);
        let mut p = Parser::new();
        assert!(collect(&mut p, &m).is_empty());
        assert_eq!((p.stats.malformed, p.stats.bad_checksums), (1, 0));
    }

    #[test]
    fn nack_decoding() {
        // The device refusing the message format: 75 65 0C 04 04 F1 08 03 + checksum.
        let e = encode(desc::CMD_3DM_SET, &[(desc::REPLY_ACK, &[0x08, 0x03])]).expect("fits");
        let p = Packet::parse(e.bytes()).expect("valid");
        assert_eq!(
            p.ack_for(desc::IMU_MESSAGE_FORMAT),
            Some(AckCode::InvalidParameter)
        );
        assert_eq!(p.ack_for(desc::DATASTREAM_CONTROL), None, "echo must match");
        assert_eq!(
            AckCode::InvalidParameter.to_string(),
            "invalid parameter (0x03)"
        );
        assert_eq!(AckCode::from_byte(1), AckCode::UnknownCommand);
        assert_eq!(
            AckCode::from_byte(0x7E).to_string(),
            "unknown error code (0x7E)"
        );
        // An ACK with reply data: base rate 500 Hz (0x01F4) after the ACK field.
        let e = encode(
            desc::CMD_3DM_SET,
            &[
                (desc::REPLY_ACK, &[0x06, 0x00]),
                (desc::REPLY_IMU_BASE_RATE, &[0x01, 0xF4]),
            ],
        )
        .expect("fits");
        let p = Packet::parse(e.bytes()).expect("valid");
        assert_eq!(p.ack_for(desc::GET_IMU_BASE_RATE), Some(AckCode::Ok));
        assert_eq!(
            p.field(desc::REPLY_IMU_BASE_RATE).map(|f| f.data),
            Some(&[0x01, 0xF4][..])
        );
    }

    #[test]
    fn rates_are_decimations_of_the_base() {
        assert_eq!(decimation(500, 250), Ok(2));
        assert_eq!(decimation(500, 100), Ok(5));
        assert_eq!(decimation(500, 500), Ok(1));
        assert_eq!(decimation(1000, 200), Ok(5));
        // The SDK's 200 Hz is not 500/n.
        let e = decimation(500, 200).expect_err("200 does not divide 500");
        assert_eq!((e.below, e.above), (125, 250));
        assert!(
            e.to_string()
                .contains("nearest valid: 125 Hz below, 250 Hz above")
        );
        let e = decimation(500, 600).expect_err("above the base");
        assert_eq!((e.below, e.above), (500, 500));
        assert!(decimation(500, 0).is_err());
        assert!(decimation(0, 100).is_err());
    }

    #[test]
    fn mounting_is_a_rotation() {
        // Chip x along the segment's y, chip y along the segment's -x (90° about z).
        let m = Mounting::new([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]).expect("rot");
        assert_eq!(m.apply([1.0, 2.0, 3.0]), [-2.0, 1.0, 3.0]);
        assert!(Mounting::new([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).is_err());
        assert!(Mounting::new([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).is_err());
        assert!(Mounting::new([[f32::NAN; 3]; 3]).is_err());
        assert_eq!(Mounting::IDENTITY.apply([1.0, 2.0, 3.0]), [1.0, 2.0, 3.0]);
    }

    #[test]
    fn si_conversion_and_plausibility() {
        let lim = Limits::default();
        let r = to_segment(
            &ImuSample {
                accel_g: [0.0, 0.0, -1.0],
                gyro_rad_s: [0.5, 0.0, 0.0],
            },
            &Mounting::IDENTITY,
            &lim,
        )
        .expect("valid");
        assert_eq!(r.acc_m_s2, [0.0, 0.0, -9.806_65]);
        assert_eq!(r.block(), [0.0, 0.0, -9.806_65, 0.5, 0.0, 0.0]);
        let bad = |a: [f32; 3], g: [f32; 3]| {
            to_segment(
                &ImuSample {
                    accel_g: a,
                    gyro_rad_s: g,
                },
                &Mounting::IDENTITY,
                &lim,
            )
        };
        assert_eq!(
            bad([f32::NAN, 0.0, 0.0], [0.0; 3]),
            Err("MIP IMU: non-finite value")
        );
        assert_eq!(
            bad([0.0; 3], [0.0, f32::INFINITY, 0.0]),
            Err("MIP IMU: non-finite value")
        );
        assert!(
            bad([20.0, 0.0, 0.0], [0.0; 3]).is_ok(),
            "±20 g is a real range"
        );
        assert_eq!(
            bad([0.0, 0.0, 1e6], [0.0; 3]),
            Err("MIP IMU: acceleration beyond any sensor range")
        );
        assert_eq!(
            bad([0.0; 3], [0.0, 0.0, -100.0]),
            Err("MIP IMU: angular rate beyond any sensor range")
        );
    }

    #[test]
    fn stream_holds_then_goes_stale() {
        let mut s = ImuStream::new(Mounting::IDENTITY, Limits::default(), 3);
        assert_eq!(
            s.take(),
            Err(SensorError::Invalid("MIP IMU: no sample received yet"))
        );
        // Two packets in one cycle: the newer one is reported.
        s.feed(sensor_packet([0.0, 0.0, 1.0], [0.1, 0.0, 0.0]).bytes());
        s.feed(sensor_packet([0.0, 0.0, 1.0], [0.2, 0.0, 0.0]).bytes());
        let r = s.take().expect("fresh");
        assert_eq!((r.gyro_rad_s[0], r.age_cycles), (0.2, 0));
        assert_eq!(s.take().expect("held").age_cycles, 1);
        assert_eq!(s.take().expect("held").age_cycles, 2);
        assert_eq!(s.take(), Err(SensorError::NotResponding(3)));
        assert_eq!(s.take(), Err(SensorError::NotResponding(4)));
        // A new packet ends the staleness.
        s.feed(sensor_packet([0.0, 0.0, 1.0], [0.3, 0.0, 0.0]).bytes());
        assert_eq!(s.take().expect("fresh again").gyro_rad_s[0], 0.3);
        // An implausible newest packet is an error, and is not replaced by the older good one.
        s.feed(sensor_packet([0.0, 0.0, 1.0], [0.4, 0.0, 0.0]).bytes());
        s.feed(sensor_packet([f32::NAN, 0.0, 1.0], [0.0; 3]).bytes());
        assert_eq!(
            s.take(),
            Err(SensorError::Invalid("MIP IMU: non-finite value"))
        );
        // Packets of other sets (a late ACK) are neither samples nor freshness.
        s.feed(
            encode(desc::BASE_SET, &[(desc::REPLY_ACK, &[0x01, 0x00])])
                .expect("fits")
                .bytes(),
        );
        assert_eq!(
            s.take(),
            Err(SensorError::Invalid("MIP IMU: non-finite value"))
        );
        let st = s.stats();
        assert_eq!(
            (st.samples, st.invalid, st.other, st.stale_cycles),
            (4, 1, 1, 2)
        );
    }

    #[test]
    fn attitude_gives_up_and_its_refusals() {
        // The thigh pitched 30° forward about y: up in chip axes is (sin 30°, 0, cos 30°), so
        // gravity's direction, M's third column, is its opposite.
        let (sn, cs) = (0.5_f32, 0.75_f32.sqrt());
        let dcm = [[cs, 0.0, -sn], [0.0, -1.0, 0.0], [-sn, 0.0, -cs]];
        let pk = filter_packet(dcm, true);
        assert_eq!(pk.bytes()[4..6], [40, desc::ATT_MATRIX]);
        let up = decode_up(&Packet::parse(pk.bytes()).expect("valid"))
            .expect("attitude")
            .expect("set 0x82");
        assert!((up[0] - sn).abs() < 1e-6 && up[1] == 0.0 && (up[2] - cs).abs() < 1e-6);
        assert_eq!(
            decode_up(&Packet::parse(filter_packet(dcm, false).bytes()).expect("ok")),
            Err("MIP attitude flagged invalid (filter not running)")
        );
        let squashed = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.5]];
        assert!(
            decode_up(&Packet::parse(filter_packet(squashed, true).bytes()).expect("ok")).is_err()
        );
        let sensor = sensor_packet([0.0; 3], [0.0; 3]);
        assert_eq!(
            decode_up(&Packet::parse(sensor.bytes()).expect("ok")),
            Ok(None)
        );

        // In the stream: up is rotated by the mounting, held while fresh enough, dropped when
        // stale or invalid, and the sensor data stays valid throughout.
        let quarter =
            Mounting::new([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]).expect("rot");
        let mut s = ImuStream::new(quarter, Limits::default(), 3).with_orientation(true);
        s.feed(sensor_packet([0.0, 0.0, 1.0], [0.0; 3]).bytes());
        s.feed(filter_packet(dcm, true).bytes());
        let r = s.take().expect("fresh");
        let u = r.up.expect("orientation");
        assert!(
            (u[0] - cs).abs() < 1e-6 && (u[2] + sn).abs() < 1e-6,
            "{u:?}"
        );
        for _ in 0..2 {
            s.feed(sensor_packet([0.0, 0.0, 1.0], [0.0; 3]).bytes());
            assert!(s.take().expect("fresh").up.is_some(), "held 1-2 cycles");
        }
        s.feed(sensor_packet([0.0, 0.0, 1.0], [0.0; 3]).bytes());
        assert_eq!(s.take().expect("fresh").up, None, "stale after 3 cycles");
        s.feed(filter_packet(dcm, false).bytes());
        s.feed(sensor_packet([0.0, 0.0, 1.0], [0.0; 3]).bytes());
        assert_eq!(s.take().expect("sensor data still valid").up, None);
        let st = s.stats();
        assert_eq!(
            (
                st.orientations,
                st.orientation_invalid,
                st.orientation_missing,
                st.samples
            ),
            (1, 1, 2, 5)
        );
    }
}
