//! A simulated MicroStrain 3DM-GX5-25 (MIP protocol) for one `[hw.imu.<segment>] kind = "mip"`:
//! the device side of `osl_sensors::mip::MipImu`, fed from the leg simulator's frame. The
//! simulator (main.rs) serves it on a pty ([`crate::pty`]) from its 1 ms loop; this module is
//! the protocol and the values, without I/O.
//!
//! # Commands
//!
//! Each command field of a host packet is answered by a packet of its own in the command's
//! descriptor set: an ACK/NACK field `0xF1` (echoed descriptor, error code) and the reply data
//! where there is some. Known: Ping, Set to Idle (streaming stops), Resume (the enabled streams
//! run); in the 3DM set Get IMU / Estimation Filter Base Rate (both [`BASE_RATE_HZ`]), IMU
//! Message Format (scaled accel `0x04`, scaled gyro `0x05`), Estimation Filter Message Format
//! (attitude matrix `0x04`) and Datastream Control (legacy selectors `0x01` IMU, `0x03` filter).
//! A format entry of another quantity, a decimation of 0, entries with different decimations, a
//! function other than "apply" (`0x01`) or a length that disagrees with the count is NACKed
//! with 3 (invalid parameter); any other command with 1 (unknown command).
//!
//! Power-up state (a simplification of the real unit's saved settings): not idle, both streams
//! enabled, no message format, so nothing streams until a host sets a format. A sensor packet
//! always carries both accel and gyro, whichever of the two the format named.
//!
//! # Streams
//!
//! A free-running 500 Hz base clock, paced by the loop's clock: at every tick `k`, a stream of
//! decimation `d` sends a packet when `k % d == 0`, several per loop step when more ticks fell
//! due (decimation 1 at 1 ms steps), at most [`MAX_CATCH_UP_TICKS`] after a late step (the
//! process was descheduled; the rest are skipped, not burst). Packets carry the newest frame.
//! While more than [`MAX_BACKLOG`] bytes from earlier steps wait for the pty (its buffer is
//! full: the host does not read), a step's stream packets are dropped and counted.
//!
//! # Values
//!
//! The frame's IMU block is in the segment frame (acc m/s², gyro rad/s); with the config's
//! mounting R (`segment = R · chip`) the chip reads `Rᵀ · segment`, acc in g. The attitude
//! matrix M (NED → chip, `v_chip = M · v_ned`) has third column `-up` in chip axes, where up is
//! `[sin θ, 0, cos θ]` in the thigh's frame for the thigh (θ the frame's `thigh_tilt_rad`, so
//! hwio's `atan2(up_x, up_z)` gives θ back) and the direction of the segment's acc elsewhere; its
//! first column (north) is the segment's x axis made horizontal (Gram-Schmidt), the second their
//! cross product, so M is a proper rotation.

use osl_msgs::{SensorFrame, ch};
use osl_sensors::mip::{self, Packet, Parser, desc};
use serde_json::json;

/// IMU and estimation-filter base rate the device reports, Hz (the OSL's unit, SDK issue #384).
pub const BASE_RATE_HZ: u16 = 500;
/// One base-rate tick, ns.
pub const TICK_NS: u64 = 1_000_000_000 / BASE_RATE_HZ as u64;
/// Ticks a late loop step still serves; older ones are skipped.
pub const MAX_CATCH_UP_TICKS: u64 = 8;
/// A step's stream packets are dropped while more than this many bytes from earlier steps wait
/// for the pty, bytes.
pub const MAX_BACKLOG: usize = 256;
/// Command replies are dropped too beyond this (a host writing commands and never reading).
const MAX_REPLY_BACKLOG: usize = 16 * 1024;

/// Segments an `[hw.imu.<segment>]` can name, in channel order.
pub const SEGMENTS: [&str; 3] = ["shank", "thigh", "foot"];
/// The device names used in the event log, by segment.
pub const DEVICE_NAMES: [&str; 3] = ["shank_imu", "thigh_imu", "foot_imu"];

/// Index of a segment name in [`SEGMENTS`].
pub fn segment_index(name: &str) -> Option<usize> {
    SEGMENTS.iter().position(|s| *s == name)
}

/// NACK codes used.
const NACK_UNKNOWN: u8 = 1;
const NACK_INVALID: u8 = 3;

/// A fault set on the control socket (`mip <segment> …`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// Ignore commands and send nothing while set.
    Silent(bool),
    /// Answer commands but send no stream packets while set.
    Stall(bool),
    /// Filter packets carry valid = false while set.
    OrientationInvalid(bool),
    /// The next N stream packets go out with one payload byte flipped (bad checksum).
    Corrupt(u32),
}

impl Fault {
    /// Name and value for the log.
    pub fn describe(&self) -> (&'static str, u32) {
        match *self {
            Fault::Silent(b) => ("silent", b.into()),
            Fault::Stall(b) => ("stall", b.into()),
            Fault::OrientationInvalid(b) => ("orientation_invalid", b.into()),
            Fault::Corrupt(n) => ("corrupt", n),
        }
    }
}

/// A command the device received.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Command {
    /// Descriptor set.
    pub set: u8,
    /// Field (command) descriptor.
    pub descriptor: u8,
    /// The ACK/NACK code answered; `None` when the device was silent.
    pub code: Option<u8>,
}

/// Counters for the report.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Commands received (answered or not).
    pub commands: u64,
    /// Sensor-set packets sent (corrupted ones included).
    pub sensor_packets: u64,
    /// Filter-set packets sent (corrupted ones included).
    pub filter_packets: u64,
    /// Stream packets dropped because the pty did not take the earlier ones.
    pub dropped: u64,
    /// Stream packets sent with a flipped byte.
    pub corrupted: u64,
    /// Command replies dropped (see [`MAX_BACKLOG`]).
    pub replies_dropped: u64,
}

/// One stream's settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct StreamCfg {
    enabled: bool,
    decimation: Option<u16>,
}

/// One simulated 3DM-GX5-25.
pub struct Device {
    segment: usize,
    /// `segment = r · chip`.
    r: [[f64; 3]; 3],
    parser: Parser,
    out: Vec<u8>,
    idle: bool,
    imu: StreamCfg,
    filter: StreamCfg,
    tick: u64,
    next_tick_ns: u64,
    silent: bool,
    stalled: bool,
    orientation_invalid: bool,
    corrupt_left: u32,
    host: bool,
    /// The last usable up direction in chip axes (kept through a free fall).
    up_chip: [f64; 3],
    seen: Vec<Command>,
    /// Counters.
    pub counters: Counters,
}

/// `Rᵀ · v`: segment frame to chip axes.
pub fn to_chip(r: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|k| (0..3).map(|j| r[j][k] * v[j]).sum())
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

/// The attitude matrix M (NED → chip, row-major) whose third column is `-up` and whose first is
/// `forward` made perpendicular to it (or `side` when `forward` is nearly vertical); `up` need
/// not be of unit length. A proper rotation: orthonormal, determinant +1.
pub fn dcm_from_up(up: [f64; 3], forward: [f64; 3], side: [f64; 3]) -> [[f64; 3]; 3] {
    let n = norm(up);
    let down = up.map(|x| -x / n);
    let horizontal = |v: [f64; 3]| {
        let k = dot(v, down);
        [v[0] - k * down[0], v[1] - k * down[1], v[2] - k * down[2]]
    };
    let mut north = horizontal(forward);
    if norm(north) < 0.3 {
        north = horizontal(side);
    }
    let nn = norm(north);
    let north = north.map(|x| x / nn);
    // N × E = D for a right-handed NED frame, so E = D × N.
    let east = cross(down, north);
    [0, 1, 2].map(|i| [north[i], east[i], down[i]])
}

/// Flips one payload byte of a packet so that its checksum fails; picks a byte whose flip leaves
/// no false sync (`75 65`) after the first byte, so the host's parser counts exactly one bad
/// checksum for it (unless its checksum bytes happen to be one: 1 in 65536 packets).
fn corrupt(pkt: &mut [u8]) {
    let n = pkt.len();
    let clean = |p: &[u8]| !p[1..].windows(2).any(|w| w == [mip::SYNC1, mip::SYNC2]);
    for i in mip::HEADER_LEN + 2..n - 2 {
        pkt[i] ^= 0xFF;
        if clean(pkt) {
            return;
        }
        pkt[i] ^= 0xFF;
    }
    pkt[mip::HEADER_LEN + 2] ^= 0xFF;
}

/// Parses an IMU/filter message format's data: `Ok(None)` clears the format, `Ok(Some(d))` sets
/// decimation `d`, `Err(code)` refuses it.
fn parse_format(data: &[u8], allowed: &[u8]) -> Result<Option<u16>, u8> {
    let [func, count, rest @ ..] = data else {
        return Err(NACK_INVALID);
    };
    if *func != 0x01 || rest.len() != 3 * usize::from(*count) {
        return Err(NACK_INVALID);
    }
    let mut dec = None;
    for e in rest.chunks_exact(3) {
        let d = u16::from_be_bytes([e[1], e[2]]);
        if !allowed.contains(&e[0]) || d == 0 || dec.is_some_and(|x| x != d) {
            return Err(NACK_INVALID);
        }
        dec = Some(d);
    }
    Ok(dec)
}

impl Device {
    /// The device of `segment` (an index into [`SEGMENTS`]) mounted with `mounting`
    /// (`segment = mounting · chip`), its base clock starting at `now_ns`; `None` for a segment
    /// index out of range.
    pub fn new(segment: usize, mounting: [[f64; 3]; 3], now_ns: u64) -> Option<Self> {
        (segment < SEGMENTS.len()).then(|| Device {
            segment,
            r: mounting,
            parser: Parser::new(),
            out: Vec::with_capacity(4096),
            idle: false,
            imu: StreamCfg {
                enabled: true,
                decimation: None,
            },
            filter: StreamCfg {
                enabled: true,
                decimation: None,
            },
            tick: 0,
            next_tick_ns: now_ns,
            silent: false,
            stalled: false,
            orientation_invalid: false,
            corrupt_left: 0,
            host: false,
            up_chip: to_chip(&mounting, [0.0, 0.0, 1.0]),
            seen: Vec::new(),
            counters: Counters::default(),
        })
    }

    /// The segment's name.
    pub fn segment(&self) -> &'static str {
        SEGMENTS[self.segment]
    }

    /// The name in the event log (`thigh_imu`).
    pub fn device_name(&self) -> &'static str {
        DEVICE_NAMES[self.segment]
    }

    /// Applies a fault.
    pub fn apply(&mut self, f: Fault) {
        match f {
            Fault::Silent(b) => self.silent = b,
            Fault::Stall(b) => self.stalled = b,
            Fault::OrientationInvalid(b) => self.orientation_invalid = b,
            Fault::Corrupt(n) => self.corrupt_left = n,
        }
    }

    /// Whether a host has the port open (the pty tells); while none has, nothing is sent and
    /// what was waiting is dropped with any partial command.
    pub fn set_host(&mut self, present: bool) {
        if !present {
            self.out.clear();
            self.parser.clear();
        }
        self.host = present;
    }

    /// Whether a host has the port open, as last set.
    pub fn host(&self) -> bool {
        self.host
    }

    /// Bytes from the host: every complete command is answered (queued in [`Device::pending`])
    /// and recorded for [`Device::take_commands`].
    pub fn receive(&mut self, data: &[u8]) {
        // Commands are copied out of the parser (they are short and rare) so that answering
        // may borrow the device.
        let mut got: Vec<(u8, u8, Vec<u8>)> = Vec::new();
        self.parser.feed(data, |p: Packet<'_>| {
            got.extend(
                p.fields()
                    .map(|f| (p.descriptor_set(), f.descriptor, f.data.to_vec())),
            );
        });
        for (set, descriptor, data) in got {
            self.counters.commands += 1;
            let code = (!self.silent).then(|| self.answer(set, descriptor, &data));
            self.seen.push(Command {
                set,
                descriptor,
                code,
            });
        }
    }

    /// Handles one command, queues the reply; returns the ACK/NACK code.
    fn answer(&mut self, set: u8, cmd: u8, data: &[u8]) -> u8 {
        let rate = BASE_RATE_HZ.to_be_bytes();
        let (code, extra): (u8, Option<(u8, &[u8])>) = match (set, cmd) {
            (desc::BASE_SET, desc::PING) => (0, None),
            (desc::BASE_SET, desc::SET_IDLE) => {
                self.idle = true;
                (0, None)
            }
            (desc::BASE_SET, desc::RESUME) => {
                self.idle = false;
                (0, None)
            }
            (desc::CMD_3DM_SET, desc::GET_IMU_BASE_RATE) => {
                (0, Some((desc::REPLY_IMU_BASE_RATE, &rate[..])))
            }
            (desc::CMD_3DM_SET, desc::GET_FILTER_BASE_RATE) => {
                (0, Some((desc::REPLY_FILTER_BASE_RATE, &rate[..])))
            }
            (desc::CMD_3DM_SET, desc::IMU_MESSAGE_FORMAT) => {
                match parse_format(data, &[desc::SCALED_ACCEL, desc::SCALED_GYRO]) {
                    Ok(d) => {
                        self.imu.decimation = d;
                        (0, None)
                    }
                    Err(c) => (c, None),
                }
            }
            (desc::CMD_3DM_SET, desc::FILTER_MESSAGE_FORMAT) => {
                match parse_format(data, &[desc::ATT_MATRIX]) {
                    Ok(d) => {
                        self.filter.decimation = d;
                        (0, None)
                    }
                    Err(c) => (c, None),
                }
            }
            (desc::CMD_3DM_SET, desc::DATASTREAM_CONTROL) => match *data {
                [0x01, sel, en @ (0 | 1)] if sel == desc::LEGACY_IMU_STREAM => {
                    self.imu.enabled = en == 1;
                    (0, None)
                }
                [0x01, sel, en @ (0 | 1)] if sel == desc::LEGACY_FILTER_STREAM => {
                    self.filter.enabled = en == 1;
                    (0, None)
                }
                _ => (NACK_INVALID, None),
            },
            _ => (NACK_UNKNOWN, None),
        };
        let ack = [cmd, code];
        let reply = match extra {
            Some((d, v)) => mip::encode(set, &[(desc::REPLY_ACK, &ack), (d, v)]),
            None => mip::encode(set, &[(desc::REPLY_ACK, &ack)]),
        };
        if let Some(r) = reply {
            if self.out.len() > MAX_REPLY_BACKLOG {
                self.counters.replies_dropped += 1;
            } else {
                self.out.extend_from_slice(r.bytes());
            }
        }
        code
    }

    /// The commands received since the last call, for the log.
    pub fn take_commands(&mut self) -> std::vec::Drain<'_, Command> {
        self.seen.drain(..)
    }

    /// Bytes waiting for the pty.
    pub fn pending(&self) -> &[u8] {
        &self.out
    }

    /// The pty took the first `n` pending bytes.
    pub fn consume(&mut self, n: usize) {
        self.out.drain(..n.min(self.out.len()));
    }

    /// Decimation of the IMU stream, if a format set one.
    pub fn imu_decimation(&self) -> Option<u16> {
        self.imu.decimation
    }

    /// Decimation of the filter stream, if a format set one.
    pub fn filter_decimation(&self) -> Option<u16> {
        self.filter.decimation
    }

    /// The segment's acc (g) and gyro (rad/s) in chip axes, from `frame`.
    pub fn chip_values(&self, frame: &SensorFrame) -> ([f32; 3], [f32; 3]) {
        let c = &frame.channels;
        let b = [ch::IMU_SHANK, ch::IMU_THIGH, ch::IMU_FOOT][self.segment];
        let acc = [ch::ACC_X, ch::ACC_Y, ch::ACC_Z].map(|k| f64::from(c[b + k]));
        let gyro = [ch::GYRO_X, ch::GYRO_Y, ch::GYRO_Z].map(|k| f64::from(c[b + k]));
        let g = f64::from(mip::G);
        (
            to_chip(&self.r, acc).map(|x| (x / g) as f32),
            to_chip(&self.r, gyro).map(|x| x as f32),
        )
    }

    /// The attitude matrix for `frame` (module docs).
    pub fn attitude(&mut self, frame: &SensorFrame) -> [[f32; 3]; 3] {
        let up_seg = if SEGMENTS[self.segment] == "thigh" {
            let t = f64::from(frame.thigh_tilt_rad);
            Some([t.sin(), 0.0, t.cos()])
        } else {
            let b = [ch::IMU_SHANK, ch::IMU_THIGH, ch::IMU_FOOT][self.segment];
            let a = [ch::ACC_X, ch::ACC_Y, ch::ACC_Z].map(|k| f64::from(frame.channels[b + k]));
            // In a free fall the acc has no direction: the last one stands.
            (norm(a) > 0.5).then_some(a)
        };
        if let Some(u) = up_seg.filter(|u| u.iter().all(|x| x.is_finite())) {
            self.up_chip = to_chip(&self.r, u);
        }
        let r = &self.r;
        // The segment's x and y axes in chip axes are the rows of R.
        dcm_from_up(self.up_chip, r[0], r[1]).map(|row| row.map(|x| x as f32))
    }

    /// Queues the stream packets due at `now_ns` with the values of `frame`.
    pub fn stream(&mut self, now_ns: u64, frame: &SensorFrame) {
        let mut due = 0u64;
        if now_ns >= self.next_tick_ns {
            let n = (now_ns - self.next_tick_ns) / TICK_NS + 1;
            let skipped = n.saturating_sub(MAX_CATCH_UP_TICKS);
            self.tick += skipped;
            self.next_tick_ns += n * TICK_NS;
            due = n - skipped;
        }
        // Bytes left from earlier steps are what the pty did not take: it is full.
        let behind = self.out.len() > MAX_BACKLOG;
        let running = !self.idle && !self.silent && !self.stalled && self.host;
        let on = |s: StreamCfg| {
            if running && s.enabled {
                s.decimation
            } else {
                None
            }
        };
        let (imu, filter) = (on(self.imu), on(self.filter));
        for _ in 0..due {
            self.tick += 1;
            let k = self.tick;
            if imu.is_some_and(|d| k.is_multiple_of(u64::from(d))) {
                let (a, g) = self.chip_values(frame);
                if self.send(mip::sensor_packet(a, g), behind) {
                    self.counters.sensor_packets += 1;
                }
            }
            if filter.is_some_and(|d| k.is_multiple_of(u64::from(d))) {
                let m = self.attitude(frame);
                if self.send(mip::filter_packet(m, !self.orientation_invalid), behind) {
                    self.counters.filter_packets += 1;
                }
            }
        }
    }

    /// Queues a stream packet unless the pty is `behind`; true when queued.
    fn send(&mut self, p: mip::Encoded, behind: bool) -> bool {
        if behind {
            self.counters.dropped += 1;
            return false;
        }
        let start = self.out.len();
        self.out.extend_from_slice(p.bytes());
        if self.corrupt_left > 0 {
            self.corrupt_left -= 1;
            self.counters.corrupted += 1;
            corrupt(&mut self.out[start..]);
        }
        true
    }

    /// State and counters for the report.
    pub fn summary(&self) -> serde_json::Value {
        let c = &self.counters;
        json!({
            "segment": self.segment(),
            "commands": c.commands,
            "sensor_packets_sent": c.sensor_packets,
            "filter_packets_sent": c.filter_packets,
            "dropped": c.dropped,
            "corrupted_sent": c.corrupted,
            "replies_dropped": c.replies_dropped,
            "imu_decimation": self.imu.decimation,
            "filter_decimation": self.filter.decimation,
            "imu_stream_enabled": self.imu.enabled,
            "filter_stream_enabled": self.filter.enabled,
            "idle": self.idle,
            "silent": self.silent,
            "stalled": self.stalled,
            "orientation_invalid": self.orientation_invalid,
            "host_connected": self.host,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use osl_sensors::mip::{Mounting, decode_sensor, decode_up};

    const IDENTITY: [[f64; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    /// Chip x along the segment's y, chip y along the segment's -x (90° about z).
    const QUARTER_Z: [[f64; 3]; 3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
    /// 90° about y, then the rows permuted: a rotation with no axis left in place.
    const TWISTED: [[f64; 3]; 3] = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
    const MS: u64 = 1_000_000;

    fn thigh(mounting: [[f64; 3]; 3]) -> Device {
        let mut d = Device::new(1, mounting, 0).expect("thigh");
        d.set_host(true);
        d
    }

    /// Takes every pending byte as the host would: the packets, in order.
    fn drain(d: &mut Device) -> Vec<Vec<u8>> {
        let mut p = Parser::new();
        let mut got = Vec::new();
        p.feed(d.pending(), |pk| got.push(pk.bytes().to_vec()));
        let n = d.pending().len();
        d.consume(n);
        assert_eq!(p.stats.bad_checksums, 0);
        got
    }

    fn command(d: &mut Device, e: mip::Encoded) -> Vec<u8> {
        d.receive(e.bytes());
        let mut got = drain(d);
        assert_eq!(got.len(), 1, "one reply");
        got.remove(0)
    }

    fn det(m: [[f64; 3]; 3]) -> f64 {
        dot(m[0], cross(m[1], m[2]))
    }

    #[test]
    fn commands_are_acked_nacked_and_logged() {
        let mut d = thigh(IDENTITY);
        // The ACK of a ping, as the MIP reference has it: 75 65 01 04 04 F1 01 00 D5 6A.
        assert_eq!(
            command(&mut d, mip::ping()),
            [0x75, 0x65, 0x01, 0x04, 0x04, 0xF1, 0x01, 0x00, 0xD5, 0x6A]
        );
        let r = command(&mut d, mip::get_imu_base_rate());
        assert_eq!(
            r[2..12],
            [0x0C, 0x08, 0x04, 0xF1, 0x06, 0x00, 0x04, 0x83, 0x01, 0xF4]
        );
        let r = command(&mut d, mip::get_filter_base_rate());
        assert_eq!(r[4..12], [0x04, 0xF1, 0x0B, 0x00, 0x04, 0x8A, 0x01, 0xF4]);
        // Unknown: a 3DM command this double does not know, and a whole unknown set.
        let r = command(&mut d, mip::encode(0x0C, &[(0x7E, &[])]).expect("fits"));
        assert_eq!(r[2..8], [0x0C, 0x04, 0x04, 0xF1, 0x7E, 0x01]);
        let r = command(&mut d, mip::encode(0x0D, &[(0x01, &[1])]).expect("fits"));
        assert_eq!(r[2..8], [0x0D, 0x04, 0x04, 0xF1, 0x01, 0x01]);
        // Message formats: accel and gyro at one decimation; anything else is refused with 3.
        let fmt = |e: &[(u8, u16)]| mip::imu_message_format(e).expect("fits");
        let nack3 = [0x0C, 0x04, 0x04, 0xF1, 0x08, 0x03];
        let mismatched = fmt(&[(desc::SCALED_ACCEL, 2), (desc::SCALED_GYRO, 5)]);
        assert_eq!(command(&mut d, mismatched)[2..8], nack3);
        let other = fmt(&[(desc::SCALED_ACCEL, 2), (0x06, 2)]);
        assert_eq!(command(&mut d, other)[2..8], nack3);
        assert_eq!(
            command(&mut d, fmt(&[(desc::SCALED_ACCEL, 0)]))[2..8],
            nack3
        );
        assert_eq!(d.imu_decimation(), None, "refusals change nothing");
        let ok = fmt(&[(desc::SCALED_ACCEL, 2), (desc::SCALED_GYRO, 2)]);
        assert_eq!(command(&mut d, ok)[7], 0x00);
        assert_eq!(d.imu_decimation(), Some(2));
        let f = mip::filter_message_format(&[(desc::ATT_MATRIX, 5)]).expect("fits");
        assert_eq!(command(&mut d, f)[6..8], [0x0A, 0x00]);
        assert_eq!(d.filter_decimation(), Some(5));
        // 0x05 in the filter set is Euler angles, which this double does not stream.
        let f = mip::filter_message_format(&[(0x05, 5)]).expect("fits");
        assert_eq!(command(&mut d, f)[6..8], [0x0A, 0x03]);
        let ctl = mip::datastream_control(desc::LEGACY_FILTER_STREAM, false);
        assert_eq!(command(&mut d, ctl)[6..8], [0x11, 0x00]);
        assert_eq!(
            command(&mut d, mip::datastream_control(0x02, true))[6..8],
            [0x11, 0x03]
        );
        let seen: Vec<_> = d.take_commands().collect();
        assert_eq!(seen.len(), 13);
        assert_eq!(
            seen[0],
            Command {
                set: 0x01,
                descriptor: 0x01,
                code: Some(0)
            }
        );
        assert!(d.take_commands().next().is_none(), "taken once");
        // Silent: commands are seen (and logged) but not answered.
        d.apply(Fault::Silent(true));
        d.receive(mip::ping().bytes());
        assert!(d.pending().is_empty());
        assert_eq!(d.take_commands().next().map(|c| c.code), Some(None));
        assert_eq!(d.counters.commands, 14);
    }

    /// Sensor packets per stream over `ms` steps of 1 ms, then filter packets.
    fn run(d: &mut Device, from_ms: u64, ms: u64) -> (usize, usize) {
        let frame = SensorFrame::default();
        let (mut s, mut f) = (0, 0);
        for t in from_ms..from_ms + ms {
            d.stream(t * MS, &frame);
            for p in drain(d) {
                match p[2] {
                    desc::SENSOR_SET => s += 1,
                    desc::FILTER_SET => f += 1,
                    other => panic!("set {other:#x}"),
                }
            }
        }
        (s, f)
    }

    fn configure(d: &mut Device, imu: u16, filter: u16) {
        let f = mip::imu_message_format(&[(desc::SCALED_ACCEL, imu), (desc::SCALED_GYRO, imu)]);
        d.receive(f.expect("fits").bytes());
        let f = mip::filter_message_format(&[(desc::ATT_MATRIX, filter)]);
        d.receive(f.expect("fits").bytes());
        d.receive(mip::resume().bytes());
        drain(d);
    }

    #[test]
    fn streams_follow_their_decimation_of_the_500_hz_base() {
        let mut d = thigh(IDENTITY);
        assert_eq!(run(&mut d, 0, 100), (0, 0), "no format, nothing streams");
        configure(&mut d, 2, 5);
        // 250 Hz and 100 Hz over 1 s of 1 ms steps.
        assert_eq!(run(&mut d, 100, 1000), (250, 100));
        // Decimation 1 (500 Hz) is one packet every other 1 ms step...
        configure(&mut d, 1, 1);
        assert_eq!(run(&mut d, 1100, 100), (50, 50));
        // ...and the ticks a late step missed, up to a limit: a step 10 ms after the last one
        // serves 5 ticks, one a second late the catch-up limit, not a burst of 500.
        let frame = SensorFrame::default();
        d.stream(1209 * MS, &frame);
        assert_eq!(drain(&mut d).len(), 2 * 5);
        d.stream(2210 * MS, &frame);
        assert_eq!(drain(&mut d).len(), 2 * MAX_CATCH_UP_TICKS as usize);
        assert_eq!(run(&mut d, 2211, 100), (50, 50), "back on the clock");
        // Idle, stall and silence stop the streams; disabling one stops only it.
        d.receive(mip::set_idle().bytes());
        drain(&mut d);
        assert_eq!(run(&mut d, 2311, 20), (0, 0));
        d.receive(mip::resume().bytes());
        d.receive(mip::datastream_control(desc::LEGACY_FILTER_STREAM, false).bytes());
        drain(&mut d);
        assert_eq!(run(&mut d, 2331, 20), (10, 0));
        d.apply(Fault::Stall(true));
        assert_eq!(run(&mut d, 2351, 20), (0, 0));
        assert_eq!(
            command(&mut d, mip::ping())[7],
            0x00,
            "a stalled device answers"
        );
        d.apply(Fault::Stall(false));
        d.apply(Fault::Silent(true));
        assert_eq!(run(&mut d, 2371, 20), (0, 0));
        d.apply(Fault::Silent(false));
        assert_eq!(run(&mut d, 2391, 20), (10, 0));
        // No host on the port: nothing is queued.
        d.set_host(false);
        assert_eq!(run(&mut d, 2411, 20), (0, 0));
        assert!(d.pending().is_empty());
    }

    #[test]
    fn a_full_pty_drops_stream_packets_and_corruption_costs_one_checksum_each() {
        let mut d = thigh(IDENTITY);
        configure(&mut d, 1, 1);
        let frame = SensorFrame::default();
        // Nobody takes the bytes: the backlog stays bounded, the rest is counted as dropped.
        for t in 0..100 {
            d.stream(t * MS, &frame);
        }
        let c = d.counters;
        assert!(d.pending().len() <= MAX_BACKLOG + 2 * mip::MAX_PACKET);
        assert_eq!(c.sensor_packets + c.filter_packets + c.dropped, 100);
        assert!(c.dropped > 80, "{c:?}");
        let n = d.pending().len();
        d.consume(n);
        // Three corrupted packets in a stream of good ones: three bad checksums, the rest whole.
        d.apply(Fault::Corrupt(3));
        let mut p = Parser::new();
        let mut good = 0;
        for t in 100..200 {
            d.stream(t * MS, &frame);
            p.feed(d.pending(), |_| good += 1);
            let n = d.pending().len();
            d.consume(n);
        }
        assert_eq!(p.stats.bad_checksums, 3);
        assert_eq!(d.counters.corrupted, 3);
        assert_eq!(good, 100 - 3);
    }

    #[test]
    fn the_attitude_is_a_proper_rotation_and_decodes_to_the_tilt() {
        for r in [IDENTITY, QUARTER_Z, TWISTED] {
            let mount = Mounting::new(r.map(|row| row.map(|x| x as f32))).expect("rotation");
            let mut d = thigh(r);
            for theta in [-1.2, -0.4, 0.0, 0.05, 0.3, 0.9, 1.5] {
                let frame = SensorFrame {
                    thigh_tilt_rad: theta,
                    ..SensorFrame::default()
                };
                let m = d.attitude(&frame).map(|row| row.map(f64::from));
                assert!((det(m) - 1.0).abs() < 1e-5, "det {} at {theta}", det(m));
                for i in 0..3 {
                    for j in 0..3 {
                        let col = |k: usize| [m[0][k], m[1][k], m[2][k]];
                        let want = if i == j { 1.0 } else { 0.0 };
                        assert!((dot(col(i), col(j)) - want).abs() < 1e-5, "{m:?}");
                    }
                }
                let pk = mip::filter_packet(d.attitude(&frame), true);
                let up = decode_up(&Packet::parse(pk.bytes()).expect("valid"))
                    .expect("valid attitude")
                    .expect("filter set");
                // As hwio does: to the segment frame, then the tilt.
                let u = mount.apply(up);
                let got = f64::from(u[0]).atan2(f64::from(u[2]));
                assert!((got - f64::from(theta)).abs() < 1e-5, "{got} vs {theta}");
                assert!(u[1].abs() < 1e-5);
            }
        }
        // The filter packet's valid flag follows the fault.
        let mut d = thigh(IDENTITY);
        configure(&mut d, 2, 2);
        d.apply(Fault::OrientationInvalid(true));
        let frame = SensorFrame::default();
        d.stream(0, &frame);
        d.stream(4 * MS, &frame);
        let ps = drain(&mut d);
        let f = ps
            .iter()
            .find(|p| p[2] == desc::FILTER_SET)
            .expect("a filter packet");
        assert!(decode_up(&Packet::parse(f).expect("valid packet")).is_err());
        // With a nearly vertical segment x (the thigh flexed 90°), north comes from y.
        let m = dcm_from_up([1.0, 0.0, 1e-9], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
        assert!(
            (det(m) - 1.0).abs() < 1e-9 && (m[1][0] - 1.0).abs() < 1e-9,
            "{m:?}"
        );
    }

    #[test]
    fn values_are_sent_in_chip_axes_and_come_back_through_the_mounting() {
        for r in [IDENTITY, QUARTER_Z, TWISTED] {
            let mount = Mounting::new(r.map(|row| row.map(|x| x as f32))).expect("rotation");
            let mut d = Device::new(2, r, 0).expect("foot");
            d.set_host(true);
            let mut frame = SensorFrame::default();
            let acc = [1.5f32, -2.0, 9.0];
            let gyro = [0.25f32, -0.5, 1.0];
            for k in 0..3 {
                frame.channels[ch::IMU_FOOT + ch::ACC_X + k] = acc[k];
                frame.channels[ch::IMU_FOOT + ch::GYRO_X + k] = gyro[k];
                // The thigh's block must not leak into the foot's packets.
                frame.channels[ch::IMU_THIGH + k] = 100.0;
            }
            let (a, g) = d.chip_values(&frame);
            let pk = mip::sensor_packet(a, g);
            let s = decode_sensor(&Packet::parse(pk.bytes()).expect("valid"))
                .expect("a sensor packet")
                .expect("sensor set");
            let back_acc = mount.apply(s.accel_g.map(|x| x * mip::G));
            let back_gyro = mount.apply(s.gyro_rad_s);
            for k in 0..3 {
                assert!((back_acc[k] - acc[k]).abs() < 1e-5, "{back_acc:?}");
                assert!((back_gyro[k] - gyro[k]).abs() < 1e-6, "{back_gyro:?}");
            }
            if r == QUARTER_Z {
                // segment = R · chip: chip x is the segment's y, chip y the segment's -x.
                assert!((a[0] + 2.0 / mip::G).abs() < 1e-6 && (a[1] + 1.5 / mip::G).abs() < 1e-6);
            }
            // The foot's attitude is its acc's direction.
            let up = decode_up(
                &Packet::parse(mip::filter_packet(d.attitude(&frame), true).bytes())
                    .expect("valid"),
            )
            .expect("valid")
            .expect("filter set");
            let u = mount.apply(up);
            let n = acc.iter().map(|x| x * x).sum::<f32>().sqrt();
            for k in 0..3 {
                assert!((u[k] - acc[k] / n).abs() < 1e-5, "{u:?}");
            }
        }
    }
}
