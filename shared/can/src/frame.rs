//! Classic CAN frames and Linux error frames as plain fixed-size values.

/// Largest standard (11-bit) identifier.
pub const STD_ID_MAX: u32 = 0x7FF;
/// Largest extended (29-bit) identifier.
pub const EXT_ID_MAX: u32 = 0x1FFF_FFFF;

/// Why a frame could not be built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// The identifier does not fit the chosen format.
    #[error("CAN id {id:#x} does not fit an {} identifier (max {max:#x})", if *.extended { "extended" } else { "standard" })]
    IdRange {
        /// The identifier.
        id: u32,
        /// Extended format requested.
        extended: bool,
        /// The largest identifier of that format.
        max: u32,
    },
    /// More than 8 data bytes.
    #[error("{0} data bytes do not fit a classic CAN frame (max 8)")]
    TooLong(usize),
}

/// A classic CAN data frame (no RTR, no FD).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanFrame {
    id: u32,
    extended: bool,
    len: u8,
    data: [u8; 8],
}

impl CanFrame {
    /// A frame with a 29-bit identifier.
    pub fn new_ext(id: u32, data: &[u8]) -> Result<Self, FrameError> {
        Self::new(id, true, data)
    }

    /// A frame with an 11-bit identifier.
    pub fn new_std(id: u32, data: &[u8]) -> Result<Self, FrameError> {
        Self::new(id, false, data)
    }

    /// A frame with the given identifier format.
    pub fn new(id: u32, extended: bool, data: &[u8]) -> Result<Self, FrameError> {
        let max = if extended { EXT_ID_MAX } else { STD_ID_MAX };
        if id > max {
            return Err(FrameError::IdRange { id, extended, max });
        }
        if data.len() > 8 {
            return Err(FrameError::TooLong(data.len()));
        }
        let mut d = [0u8; 8];
        d[..data.len()].copy_from_slice(data);
        Ok(CanFrame {
            id,
            extended,
            len: data.len() as u8,
            data: d,
        })
    }

    /// The identifier (11 or 29 bits, without flags).
    pub fn id(&self) -> u32 {
        self.id
    }

    /// True for a 29-bit identifier.
    pub fn is_extended(&self) -> bool {
        self.extended
    }

    /// The data bytes (`len` of them).
    pub fn data(&self) -> &[u8] {
        &self.data[..usize::from(self.len)]
    }
}

/// An error frame as the Linux CAN stack reports it (`CAN_ERR_FLAG` set): the error class bits of
/// the identifier and the 8 data bytes of `linux/can/error.h`.
///
/// Classified from the raw bits rather than through `socketcan::CanError`, whose cause list may
/// allocate when a frame carries many classes; this type is `Copy` and used inside the 10 ms cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ErrorFrame {
    /// Error class bits (`CAN_ERR_*`, the identifier without `CAN_ERR_FLAG`).
    pub class: u32,
    /// Detail bytes.
    pub data: [u8; 8],
}

/// Controller status bits of `data[1]` (`CAN_ERR_CRTL_*`).
pub mod ctrl {
    /// RX buffer overflow.
    pub const RX_OVERFLOW: u8 = libc::CAN_ERR_CRTL_RX_OVERFLOW as u8;
    /// TX buffer overflow.
    pub const TX_OVERFLOW: u8 = libc::CAN_ERR_CRTL_TX_OVERFLOW as u8;
    /// RX error counter reached the warning level (96).
    pub const RX_WARNING: u8 = libc::CAN_ERR_CRTL_RX_WARNING as u8;
    /// TX error counter reached the warning level (96).
    pub const TX_WARNING: u8 = libc::CAN_ERR_CRTL_TX_WARNING as u8;
    /// RX error-passive (counter ≥ 128).
    pub const RX_PASSIVE: u8 = libc::CAN_ERR_CRTL_RX_PASSIVE as u8;
    /// TX error-passive (counter ≥ 128).
    pub const TX_PASSIVE: u8 = libc::CAN_ERR_CRTL_TX_PASSIVE as u8;
    /// Back to error-active.
    pub const ACTIVE: u8 = libc::CAN_ERR_CRTL_ACTIVE as u8;
}

/// Error class bits (`CAN_ERR_*`).
pub mod class {
    /// TX timeout (reported by the netdevice driver).
    pub const TX_TIMEOUT: u32 = libc::CAN_ERR_TX_TIMEOUT;
    /// Lost arbitration.
    pub const LOSTARB: u32 = libc::CAN_ERR_LOSTARB;
    /// Controller problem, details in `data[1]`.
    pub const CRTL: u32 = libc::CAN_ERR_CRTL;
    /// Protocol violation, details in `data[2..4]`.
    pub const PROT: u32 = libc::CAN_ERR_PROT;
    /// Transceiver status, details in `data[4]`.
    pub const TRX: u32 = libc::CAN_ERR_TRX;
    /// No ACK on transmission.
    pub const ACK: u32 = libc::CAN_ERR_ACK;
    /// Bus off.
    pub const BUSOFF: u32 = libc::CAN_ERR_BUSOFF;
    /// Bus error (may flood).
    pub const BUSERROR: u32 = libc::CAN_ERR_BUSERROR;
    /// Controller restarted.
    pub const RESTARTED: u32 = libc::CAN_ERR_RESTARTED;
    /// TX/RX error counters in `data[6]`/`data[7]`.
    pub const CNT: u32 = libc::CAN_ERR_CNT;
}

impl ErrorFrame {
    /// From the raw identifier word (with or without `CAN_ERR_FLAG`) and data bytes.
    pub fn from_raw(can_id: u32, data: &[u8]) -> Self {
        let mut d = [0u8; 8];
        let n = data.len().min(8);
        d[..n].copy_from_slice(&data[..n]);
        ErrorFrame {
            class: can_id & libc::CAN_ERR_MASK,
            data: d,
        }
    }

    /// The controller went bus-off.
    pub fn is_bus_off(&self) -> bool {
        self.class & class::BUSOFF != 0
    }

    /// The controller was restarted (after bus-off).
    pub fn is_restarted(&self) -> bool {
        self.class & class::RESTARTED != 0
    }

    /// Controller status bits (`ctrl::*`), 0 when the frame has no controller class.
    pub fn controller(&self) -> u8 {
        if self.class & class::CRTL != 0 {
            self.data[1]
        } else {
            0
        }
    }

    /// A frame went unacknowledged (nobody else on the bus, or a wiring fault).
    pub fn is_no_ack(&self) -> bool {
        self.class & class::ACK != 0
    }

    /// The driver timed out transmitting.
    pub fn is_tx_timeout(&self) -> bool {
        self.class & class::TX_TIMEOUT != 0
    }

    /// A protocol violation or bus error was seen.
    pub fn is_bus_error(&self) -> bool {
        self.class & (class::PROT | class::BUSERROR) != 0
    }

    /// TX and RX error counters, when the frame reports them.
    pub fn counters(&self) -> Option<(u8, u8)> {
        (self.class & class::CNT != 0).then_some((self.data[6], self.data[7]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_limits() {
        assert!(CanFrame::new_ext(EXT_ID_MAX, &[1; 8]).is_ok());
        assert_eq!(
            CanFrame::new_ext(EXT_ID_MAX + 1, &[]),
            Err(FrameError::IdRange {
                id: EXT_ID_MAX + 1,
                extended: true,
                max: EXT_ID_MAX
            })
        );
        assert!(CanFrame::new_std(0x800, &[]).is_err());
        assert_eq!(CanFrame::new_std(1, &[0; 9]), Err(FrameError::TooLong(9)));
        let f = CanFrame::new_std(0x123, &[1, 2, 3]).expect("fits");
        assert_eq!(
            (f.id(), f.is_extended(), f.data()),
            (0x123, false, &[1u8, 2, 3][..])
        );
    }

    #[test]
    fn error_frame_classes() {
        // The two frames the VM probe saw delivered on vcan (safety.md 5.2): bus-off 0x040 and
        // controller warning 0x204 with data[1] = 0x0C (RX+TX warning).
        let off = ErrorFrame::from_raw(libc::CAN_ERR_FLAG | 0x040, &[0; 8]);
        assert!(off.is_bus_off() && !off.is_restarted() && off.controller() == 0);
        let warn = ErrorFrame::from_raw(0x204, &[0, 0x0C, 0, 0, 0, 0, 0, 0]);
        assert!(!warn.is_bus_off());
        assert_eq!(warn.controller(), ctrl::RX_WARNING | ctrl::TX_WARNING);
        // 0x204 is CRTL | CNT: that frame also carried the (zero) error counters.
        assert_eq!(warn.counters(), Some((0, 0)));
        assert_eq!(ErrorFrame::from_raw(class::CRTL, &[]).counters(), None);
        let cnt = ErrorFrame::from_raw(class::CNT | class::CRTL, &[0, 0x20, 0, 0, 0, 0, 130, 7]);
        assert_eq!(cnt.counters(), Some((130, 7)));
        assert_eq!(cnt.controller(), ctrl::TX_PASSIVE);
        let r = ErrorFrame::from_raw(class::RESTARTED, &[]);
        assert!(r.is_restarted());
        assert!(ErrorFrame::from_raw(class::ACK, &[]).is_no_ack());
        assert!(ErrorFrame::from_raw(class::TX_TIMEOUT, &[]).is_tx_timeout());
        assert!(ErrorFrame::from_raw(class::PROT, &[]).is_bus_error());
    }
}
