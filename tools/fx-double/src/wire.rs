//! The wire protocol between the library double (host side, in the process that loads
//! `libfx_double.so`) and a simulated ActPack (`osl-actpack-sim`, device side), over one Unix
//! stream socket per ActPack.
//!
//! Every message is a frame: a `u16` little-endian body length, then the body, whose first byte
//! is the message tag and the rest fixed little-endian fields (labels and sample values are
//! counted arrays). Nothing is self-describing beyond the tag: both ends are built from this
//! module. Decoding borrows from the receive buffer, so the streaming path allocates nothing.
//!
//! | tag | direction | message | fields |
//! |---|---|---|---|
//! | 0x01 | host → device | [`Msg::Hello`] | baud u32, log level u32 |
//! | 0x02 | host → device | [`Msg::RequestFirmware`] | |
//! | 0x03 | host → device | [`Msg::StartStreaming`] | hz u32, log u8, safety u8, heartbeat ms u16 |
//! | 0x04 | host → device | [`Msg::StopStreaming`] | |
//! | 0x05 | host → device | [`Msg::SetGains`] | kp, ki, kd, k, b, ff: u32 each |
//! | 0x06 | host → device | [`Msg::MotorCommand`] | controller i32, value i32 |
//! | 0x07 | host → device | [`Msg::Heartbeat`] | |
//! | 0x08 | host → device | [`Msg::Close`] | |
//! | 0x81 | device → host | [`Msg::Welcome`] | count u8, then per label: length u8, bytes |
//! | 0x82 | device → host | [`Msg::Firmware`] | 4 × (major, minor, patch: u32): mn, ex, re, habs |
//! | 0x83 | device → host | [`Msg::Sample`] | count u8, then count × i32, in label order |

use std::fmt;

/// Largest body a frame may carry (a Welcome of 64 labels of 63 bytes fits).
pub const MAX_BODY: usize = 4096;
/// Most data labels (and values per sample) a device may have.
pub const MAX_ELEMENTS: usize = 64;
/// Longest label, bytes, including the terminating NUL the C ABI writes.
pub const MAX_LABEL_LEN: usize = 64;

const T_HELLO: u8 = 0x01;
const T_REQ_FW: u8 = 0x02;
const T_START: u8 = 0x03;
const T_STOP: u8 = 0x04;
const T_GAINS: u8 = 0x05;
const T_MOTOR: u8 = 0x06;
const T_HEARTBEAT: u8 = 0x07;
const T_CLOSE: u8 = 0x08;
const T_WELCOME: u8 = 0x81;
const T_FIRMWARE: u8 = 0x82;
const T_SAMPLE: u8 = 0x83;

/// A firmware version as the device states it.
pub type Version = [u32; 3];

/// Gains of `fxSetGains`, in the firmware's integer units.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Gains {
    /// Current (or position) loop proportional gain.
    pub kp: u32,
    /// Integral gain.
    pub ki: u32,
    /// Derivative gain.
    pub kd: u32,
    /// Impedance stiffness (firmware units; see the simulator for the conversion).
    pub k: u32,
    /// Impedance damping (firmware units).
    pub b: u32,
    /// Current feed-forward.
    pub ff: u32,
}

/// One message, borrowing its variable-length parts from the buffer it was decoded from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Msg<'a> {
    /// The host opened the port (`fxOpen`); the device answers with [`Msg::Welcome`].
    Hello {
        /// Baud rate the host asked for.
        baud: u32,
        /// The library's log level.
        log_level: u32,
    },
    /// `fxRequestFirmwareVersion`; answered with [`Msg::Firmware`].
    RequestFirmware,
    /// `fxStartStreaming` / `fxStartStreamingWithSafety`.
    StartStreaming {
        /// Samples per second.
        hz: u32,
        /// The host asked the library to log to a file (recorded only).
        log: bool,
        /// With safety: the device expects a [`Msg::Heartbeat`] every `heartbeat_ms`.
        safety: bool,
        /// Heartbeat period, ms (0 without safety).
        heartbeat_ms: u16,
    },
    /// `fxStopStreaming`.
    StopStreaming,
    /// `fxSetGains`.
    SetGains(Gains),
    /// `fxSendMotorCommand`.
    MotorCommand {
        /// 0 position, 1 voltage, 2 current, 3 impedance, 4 none.
        controller: i32,
        /// Setpoint in the controller's unit.
        value: i32,
    },
    /// Sent by the library's own thread every heartbeat period while streaming with safety.
    Heartbeat,
    /// `fxClose`.
    Close,
    /// The device's answer to [`Msg::Hello`]: its data labels in sample order.
    Welcome(Labels<'a>),
    /// The device's firmware versions: mn, ex, re, habs.
    Firmware([Version; 4]),
    /// One streamed sample: one value per label.
    Sample(Values<'a>),
}

/// The labels of a [`Msg::Welcome`], still encoded.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Labels<'a> {
    count: usize,
    bytes: &'a [u8],
}

impl<'a> Labels<'a> {
    /// Number of labels.
    pub fn len(&self) -> usize {
        self.count
    }

    /// True without labels.
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// The labels in order (bytes; validated as UTF-8 when decoded).
    pub fn iter(&self) -> impl Iterator<Item = &'a str> + 'a {
        let mut rest = self.bytes;
        (0..self.count).map(move |_| {
            let n = usize::from(rest[0]);
            let s = std::str::from_utf8(&rest[1..1 + n]).unwrap_or("");
            rest = &rest[1 + n..];
            s
        })
    }
}

impl fmt::Debug for Labels<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_list().entries(self.iter()).finish()
    }
}

/// The values of a [`Msg::Sample`], still encoded.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Values<'a> {
    bytes: &'a [u8],
}

impl<'a> Values<'a> {
    /// Number of values.
    pub fn len(&self) -> usize {
        self.bytes.len() / 4
    }

    /// True without values.
    pub fn is_empty(&self) -> bool {
        self.bytes.is_empty()
    }

    /// The values in label order.
    pub fn iter(&self) -> impl Iterator<Item = i32> + 'a {
        self.bytes
            .chunks_exact(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
    }
}

impl fmt::Debug for Values<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_list().entries(self.iter()).finish()
    }
}

/// A frame that is not a message of this protocol; the receiver drops the connection.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WireError {
    /// Body length 0 or above [`MAX_BODY`].
    Length(usize),
    /// Unknown tag.
    Tag(u8),
    /// The body does not match its tag's layout.
    Layout(u8),
    /// More labels or values than [`MAX_ELEMENTS`], or a label too long or empty.
    TooMany,
}

impl fmt::Display for WireError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            WireError::Length(n) => write!(f, "frame body of {n} bytes (1 ..= {MAX_BODY})"),
            WireError::Tag(t) => write!(f, "unknown message tag {t:#04x}"),
            WireError::Layout(t) => write!(f, "malformed body for tag {t:#04x}"),
            WireError::TooMany => write!(
                f,
                "more than {MAX_ELEMENTS} elements or a label of 0 or {MAX_LABEL_LEN}+ bytes"
            ),
        }
    }
}

impl std::error::Error for WireError {}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn begin(out: &mut Vec<u8>, tag: u8) -> usize {
    let at = out.len();
    out.extend_from_slice(&[0, 0, tag]);
    at
}

fn finish(out: &mut [u8], at: usize) {
    // Bodies are bounded by construction (fixed layouts, MAX_ELEMENTS), far below u16::MAX.
    let len = (out.len() - at - 2) as u16;
    out[at..at + 2].copy_from_slice(&len.to_le_bytes());
}

impl Msg<'_> {
    /// Appends this message as one frame to `out`.
    pub fn encode(&self, out: &mut Vec<u8>) {
        let put = |out: &mut Vec<u8>, v: u32| out.extend_from_slice(&v.to_le_bytes());
        let at;
        match *self {
            Msg::Hello { baud, log_level } => {
                at = begin(out, T_HELLO);
                put(out, baud);
                put(out, log_level);
            }
            Msg::RequestFirmware => at = begin(out, T_REQ_FW),
            Msg::StartStreaming {
                hz,
                log,
                safety,
                heartbeat_ms,
            } => {
                at = begin(out, T_START);
                put(out, hz);
                out.push(u8::from(log));
                out.push(u8::from(safety));
                out.extend_from_slice(&heartbeat_ms.to_le_bytes());
            }
            Msg::StopStreaming => at = begin(out, T_STOP),
            Msg::SetGains(g) => {
                at = begin(out, T_GAINS);
                for v in [g.kp, g.ki, g.kd, g.k, g.b, g.ff] {
                    put(out, v);
                }
            }
            Msg::MotorCommand { controller, value } => {
                at = begin(out, T_MOTOR);
                out.extend_from_slice(&controller.to_le_bytes());
                out.extend_from_slice(&value.to_le_bytes());
            }
            Msg::Heartbeat => at = begin(out, T_HEARTBEAT),
            Msg::Close => at = begin(out, T_CLOSE),
            Msg::Welcome(l) => {
                at = begin(out, T_WELCOME);
                out.push(l.count as u8);
                out.extend_from_slice(l.bytes);
            }
            Msg::Firmware(v) => {
                at = begin(out, T_FIRMWARE);
                for x in v.iter().flatten() {
                    put(out, *x);
                }
            }
            Msg::Sample(v) => {
                at = begin(out, T_SAMPLE);
                out.push(v.len() as u8);
                out.extend_from_slice(v.bytes);
            }
        }
        finish(out, at);
    }
}

/// Appends a [`Msg::Welcome`] frame for `labels` to `out`. Labels beyond [`MAX_ELEMENTS`] are
/// dropped and each is cut to `MAX_LABEL_LEN - 1` bytes, so the frame always decodes.
pub fn encode_welcome<'s>(labels: impl IntoIterator<Item = &'s str>, out: &mut Vec<u8>) {
    let at = begin(out, T_WELCOME);
    let count_at = out.len();
    out.push(0);
    let mut n = 0u8;
    for l in labels.into_iter().take(MAX_ELEMENTS) {
        let mut end = l.len().min(MAX_LABEL_LEN - 1);
        while !l.is_char_boundary(end) {
            end -= 1;
        }
        out.push(end as u8);
        out.extend_from_slice(&l.as_bytes()[..end]);
        n += 1;
    }
    out[count_at] = n;
    finish(out, at);
}

/// Appends a [`Msg::Sample`] frame of `values` (at most [`MAX_ELEMENTS`]) to `out`.
pub fn encode_sample(values: &[i32], out: &mut Vec<u8>) {
    let values = &values[..values.len().min(MAX_ELEMENTS)];
    let at = begin(out, T_SAMPLE);
    out.push(values.len() as u8);
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    finish(out, at);
}

/// Decodes one frame body (tag first).
pub fn decode_body(body: &[u8]) -> Result<Msg<'_>, WireError> {
    let (&tag, b) = body.split_first().ok_or(WireError::Length(0))?;
    let fixed = |n: usize| {
        if b.len() == n {
            Ok(())
        } else {
            Err(WireError::Layout(tag))
        }
    };
    Ok(match tag {
        T_HELLO => {
            fixed(8)?;
            Msg::Hello {
                baud: u32_at(b, 0),
                log_level: u32_at(b, 4),
            }
        }
        T_REQ_FW => {
            fixed(0)?;
            Msg::RequestFirmware
        }
        T_START => {
            fixed(8)?;
            Msg::StartStreaming {
                hz: u32_at(b, 0),
                log: b[4] != 0,
                safety: b[5] != 0,
                heartbeat_ms: u16::from_le_bytes([b[6], b[7]]),
            }
        }
        T_STOP => {
            fixed(0)?;
            Msg::StopStreaming
        }
        T_GAINS => {
            fixed(24)?;
            let g = |i: usize| u32_at(b, 4 * i);
            Msg::SetGains(Gains {
                kp: g(0),
                ki: g(1),
                kd: g(2),
                k: g(3),
                b: g(4),
                ff: g(5),
            })
        }
        T_MOTOR => {
            fixed(8)?;
            Msg::MotorCommand {
                controller: u32_at(b, 0) as i32,
                value: u32_at(b, 4) as i32,
            }
        }
        T_HEARTBEAT => {
            fixed(0)?;
            Msg::Heartbeat
        }
        T_CLOSE => {
            fixed(0)?;
            Msg::Close
        }
        T_WELCOME => {
            let (&count, rest) = b.split_first().ok_or(WireError::Layout(tag))?;
            let count = usize::from(count);
            if count > MAX_ELEMENTS {
                return Err(WireError::TooMany);
            }
            // Walk the labels once so that `Labels::iter` can index without checks.
            let mut at = 0;
            for _ in 0..count {
                let n = usize::from(*rest.get(at).ok_or(WireError::Layout(tag))?);
                if n == 0 || n >= MAX_LABEL_LEN {
                    return Err(WireError::TooMany);
                }
                let s = rest.get(at + 1..at + 1 + n).ok_or(WireError::Layout(tag))?;
                std::str::from_utf8(s).map_err(|_| WireError::Layout(tag))?;
                at += 1 + n;
            }
            if at != rest.len() {
                return Err(WireError::Layout(tag));
            }
            Msg::Welcome(Labels { count, bytes: rest })
        }
        T_FIRMWARE => {
            fixed(48)?;
            let v = |i: usize| {
                [
                    u32_at(b, 12 * i),
                    u32_at(b, 12 * i + 4),
                    u32_at(b, 12 * i + 8),
                ]
            };
            Msg::Firmware([v(0), v(1), v(2), v(3)])
        }
        T_SAMPLE => {
            let (&count, rest) = b.split_first().ok_or(WireError::Layout(tag))?;
            let count = usize::from(count);
            if count > MAX_ELEMENTS {
                return Err(WireError::TooMany);
            }
            if rest.len() != 4 * count {
                return Err(WireError::Layout(tag));
            }
            Msg::Sample(Values { bytes: rest })
        }
        t => return Err(WireError::Tag(t)),
    })
}

/// Reassembles frames from a byte stream that arrives in arbitrary pieces. Its buffer grows to
/// the largest backlog once and is then reused: feeding and decoding allocate nothing.
#[derive(Debug, Default)]
pub struct Decoder {
    buf: Vec<u8>,
    start: usize,
}

impl Decoder {
    /// An empty decoder with room for a few frames.
    pub fn new() -> Self {
        Decoder {
            buf: Vec::with_capacity(4 * (MAX_BODY + 2)),
            start: 0,
        }
    }

    /// Appends received bytes.
    pub fn feed(&mut self, bytes: &[u8]) {
        if self.start > 0 {
            // Move the unread tail to the front rather than growing the buffer forever.
            self.buf.drain(..self.start);
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// Bytes received but not yet decoded.
    pub fn pending(&self) -> usize {
        self.buf.len() - self.start
    }

    /// The next complete message, `Ok(None)` when the buffer holds only part of one. After an
    /// error the stream is out of step: drop the connection.
    pub fn next_msg(&mut self) -> Result<Option<Msg<'_>>, WireError> {
        let avail = &self.buf[self.start..];
        if avail.len() < 2 {
            return Ok(None);
        }
        let len = usize::from(u16::from_le_bytes([avail[0], avail[1]]));
        if len == 0 || len > MAX_BODY {
            return Err(WireError::Length(len));
        }
        if avail.len() < 2 + len {
            return Ok(None);
        }
        let at = self.start + 2;
        self.start = at + len;
        decode_body(&self.buf[at..at + len]).map(Some)
    }
}

/// Encodes a version as the library reports it: 2^major · 3^minor · 5^patch (the vendor's
/// package decodes it by dividing out 2s, 3s and 5s); 0 when that does not fit in 32 bits.
pub fn encode_version(v: Version) -> u32 {
    let pow = |base: u32, e: u32| base.checked_pow(e);
    (|| {
        pow(2, v[0])?
            .checked_mul(pow(3, v[1])?)?
            .checked_mul(pow(5, v[2])?)
    })()
    .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn roundtrip(m: Msg<'_>) {
        let mut out = Vec::new();
        m.encode(&mut out);
        let mut d = Decoder::new();
        // Byte by byte: a frame split anywhere still decodes once complete.
        for (i, b) in out.iter().enumerate() {
            d.feed(std::slice::from_ref(b));
            if i + 1 < out.len() {
                assert_eq!(d.next_msg(), Ok(None));
            }
        }
        assert_eq!(d.next_msg(), Ok(Some(m)));
        assert_eq!(d.next_msg(), Ok(None));
    }

    #[test]
    fn every_message_survives_a_byte_by_byte_stream() {
        roundtrip(Msg::Hello {
            baud: 230_400,
            log_level: 4,
        });
        roundtrip(Msg::RequestFirmware);
        roundtrip(Msg::StartStreaming {
            hz: 500,
            log: false,
            safety: true,
            heartbeat_ms: 50,
        });
        roundtrip(Msg::StopStreaming);
        roundtrip(Msg::SetGains(Gains {
            kp: 40,
            ki: 400,
            kd: 0,
            k: 1,
            b: u32::MAX,
            ff: 128,
        }));
        roundtrip(Msg::MotorCommand {
            controller: 2,
            value: -3000,
        });
        roundtrip(Msg::Heartbeat);
        roundtrip(Msg::Close);
        roundtrip(Msg::Firmware([
            [10, 5, 0],
            [10, 5, 0],
            [9, 1, 0],
            [0, 0, 1],
        ]));
        let mut w = Vec::new();
        encode_welcome(["state_time", "mot_cur"], &mut w);
        let mut d = Decoder::new();
        d.feed(&w);
        let Ok(Some(Msg::Welcome(l))) = d.next_msg() else {
            panic!("a welcome");
        };
        assert_eq!(l.iter().collect::<Vec<_>>(), ["state_time", "mot_cur"]);
        roundtrip(Msg::Welcome(l));
        let mut s = Vec::new();
        encode_sample(&[1, -2, i32::MIN, i32::MAX], &mut s);
        let mut d = Decoder::new();
        d.feed(&s);
        let Ok(Some(Msg::Sample(v))) = d.next_msg() else {
            panic!("a sample");
        };
        assert_eq!(v.iter().collect::<Vec<_>>(), [1, -2, i32::MIN, i32::MAX]);
        roundtrip(Msg::Sample(v));
    }

    #[test]
    fn malformed_frames_are_errors_not_panics() {
        let mut d = Decoder::new();
        d.feed(&[0, 0]);
        assert_eq!(d.next_msg(), Err(WireError::Length(0)));
        let mut d = Decoder::new();
        d.feed(&[1, 0, 0x42]);
        assert_eq!(d.next_msg(), Err(WireError::Tag(0x42)));
        let mut d = Decoder::new();
        d.feed(&[2, 0, T_MOTOR, 1]);
        assert_eq!(d.next_msg(), Err(WireError::Layout(T_MOTOR)));
        // A welcome whose label runs past the body.
        let mut d = Decoder::new();
        d.feed(&[4, 0, T_WELCOME, 1, 5, b'a']);
        assert_eq!(d.next_msg(), Err(WireError::Layout(T_WELCOME)));
        let mut d = Decoder::new();
        d.feed(&[3, 0, T_SAMPLE, 1, 0]);
        assert_eq!(d.next_msg(), Err(WireError::Layout(T_SAMPLE)));
    }

    #[test]
    fn versions_encode_as_powers_of_two_three_and_five() {
        assert_eq!(encode_version([10, 5, 0]), 1024 * 243);
        assert_eq!(encode_version([9, 1, 0]), 512 * 3);
        assert_eq!(encode_version([0, 0, 2]), 25);
        assert_eq!(encode_version([40, 0, 0]), 0, "does not fit");
    }
}
