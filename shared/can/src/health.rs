//! Bus state from error frames and I/O results.
//!
//! The policy for a prosthesis (safety notes §5.3): no silent auto-restart. Bus-off is latched
//! until the controller reports a restart (`CAN_ERR_RESTARTED`, or its "back to error-active"
//! status), an interface that is down until a transmission succeeds again, and a vanished interface
//! until the socket is reopened. Whoever uses the bus decides what to do with the state; hwio stops
//! commanding and reports the fault.

use crate::bus::BusError;
use crate::frame::{ErrorFrame, ctrl};

/// Fault confinement state of the bus as seen from this node.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum BusState {
    /// Normal operation.
    ErrorActive,
    /// An error counter reached 96.
    ErrorWarning,
    /// An error counter reached 128: this node may no longer signal errors actively.
    ErrorPassive,
    /// The controller left the bus (TX counter > 255); nothing is sent or received until restart.
    BusOff,
    /// The interface is down or gone.
    Down,
}

impl BusState {
    /// True when frames can still be exchanged (active, warning, passive).
    pub fn is_usable(self) -> bool {
        self <= BusState::ErrorPassive
    }

    /// Short name for reports.
    pub fn as_str(self) -> &'static str {
        match self {
            BusState::ErrorActive => "error_active",
            BusState::ErrorWarning => "error_warning",
            BusState::ErrorPassive => "error_passive",
            BusState::BusOff => "bus_off",
            BusState::Down => "down",
        }
    }
}

/// Counters and the current [`BusState`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BusHealth {
    state: BusState,
    /// Error frames seen.
    pub error_frames: u64,
    /// Bus-off entries.
    pub bus_off_events: u32,
    /// Restarts reported by the controller (or recoveries of a downed interface).
    pub restarts: u32,
    /// Transmissions refused by the OS (queue full, down, gone, other).
    pub tx_failures: u64,
    /// Transmissions refused because the queue was full.
    pub tx_queue_full: u64,
    /// Unacknowledged transmissions reported by the controller.
    pub no_acks: u64,
    /// Last error counters reported (tx, rx).
    pub counters: (u8, u8),
}

impl Default for BusHealth {
    fn default() -> Self {
        BusHealth {
            state: BusState::ErrorActive,
            error_frames: 0,
            bus_off_events: 0,
            restarts: 0,
            tx_failures: 0,
            tx_queue_full: 0,
            no_acks: 0,
            counters: (0, 0),
        }
    }
}

impl BusHealth {
    /// The current state.
    pub fn state(&self) -> BusState {
        self.state
    }

    fn leave_fault(&mut self) {
        if !self.state.is_usable() {
            self.restarts += 1;
        }
        self.state = BusState::ErrorActive;
    }

    /// Takes an error frame into account.
    pub fn on_error_frame(&mut self, e: &ErrorFrame) {
        self.error_frames += 1;
        if e.is_no_ack() {
            self.no_acks += 1;
        }
        if let Some(c) = e.counters() {
            self.counters = c;
        }
        if e.is_bus_off() {
            if self.state != BusState::BusOff {
                self.bus_off_events += 1;
            }
            self.state = BusState::BusOff;
            return;
        }
        let c = e.controller();
        if e.is_restarted() || c & ctrl::ACTIVE != 0 {
            // A restart only clears bus-off; an interface that is down stays down until it carries
            // a frame again.
            if self.state != BusState::Down {
                self.leave_fault();
            }
            return;
        }
        if self.state.is_usable() {
            let level = if c & (ctrl::RX_PASSIVE | ctrl::TX_PASSIVE) != 0 {
                Some(BusState::ErrorPassive)
            } else if c & (ctrl::RX_WARNING | ctrl::TX_WARNING) != 0 {
                Some(BusState::ErrorWarning)
            } else {
                None
            };
            if let Some(l) = level {
                self.state = l;
            }
        }
    }

    /// Takes the result of a transmission into account.
    pub fn on_send(&mut self, r: &Result<(), BusError>) {
        match r {
            Ok(()) => {
                // The kernel accepts frames on a bus-off controller's queue only after restart, so a
                // successful send ends "down" but not "bus-off" (that needs the controller's word).
                if self.state == BusState::Down {
                    self.leave_fault();
                }
            }
            Err(e) => {
                self.tx_failures += 1;
                match e {
                    BusError::QueueFull => self.tx_queue_full += 1,
                    BusError::Down | BusError::NoDevice => self.state = BusState::Down,
                    BusError::Io { .. } => {}
                }
            }
        }
    }

    /// Takes a read failure into account (reads fail only when the interface is gone).
    pub fn on_recv_error(&mut self, e: &BusError) {
        if matches!(e, BusError::Down | BusError::NoDevice) {
            self.state = BusState::Down;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::class;

    fn ef(class: u32, c: u8) -> ErrorFrame {
        ErrorFrame::from_raw(class, &[0, c, 0, 0, 0, 0, 0, 0])
    }

    #[test]
    fn escalation_and_latched_bus_off() {
        let mut h = BusHealth::default();
        h.on_error_frame(&ef(class::CRTL, ctrl::TX_WARNING));
        assert_eq!(h.state(), BusState::ErrorWarning);
        h.on_error_frame(&ef(class::CRTL, ctrl::TX_PASSIVE));
        assert_eq!(h.state(), BusState::ErrorPassive);
        assert!(h.state().is_usable());
        h.on_error_frame(&ef(class::BUSOFF, 0));
        assert_eq!(h.state(), BusState::BusOff);
        assert!(!h.state().is_usable());
        // Neither a warning nor a successful send clears bus-off: only the controller's restart.
        h.on_error_frame(&ef(class::CRTL, ctrl::RX_WARNING));
        h.on_send(&Ok(()));
        assert_eq!(h.state(), BusState::BusOff);
        h.on_error_frame(&ef(class::BUSOFF, 0));
        assert_eq!(
            h.bus_off_events, 1,
            "a repeated bus-off frame is the same event"
        );
        h.on_error_frame(&ef(class::RESTARTED, 0));
        assert_eq!(h.state(), BusState::ErrorActive);
        assert_eq!(h.restarts, 1);
        assert_eq!(h.error_frames, 6);
    }

    #[test]
    fn back_to_active_bit_clears_passive() {
        let mut h = BusHealth::default();
        h.on_error_frame(&ef(class::CRTL, ctrl::RX_PASSIVE));
        h.on_error_frame(&ef(class::CRTL, ctrl::ACTIVE));
        assert_eq!(h.state(), BusState::ErrorActive);
        assert_eq!(h.restarts, 0, "leaving error-passive is not a restart");
    }

    #[test]
    fn down_until_a_send_succeeds() {
        let mut h = BusHealth::default();
        h.on_send(&Err(BusError::QueueFull));
        assert_eq!(h.state(), BusState::ErrorActive);
        h.on_send(&Err(BusError::Down));
        assert_eq!(h.state(), BusState::Down);
        h.on_error_frame(&ef(class::RESTARTED, 0));
        assert_eq!(
            h.state(),
            BusState::Down,
            "a controller restart does not raise a downed link"
        );
        h.on_send(&Ok(()));
        assert_eq!(h.state(), BusState::ErrorActive);
        assert_eq!((h.tx_failures, h.tx_queue_full, h.restarts), (2, 1, 1));
    }

    #[test]
    fn counters_and_no_ack() {
        let mut h = BusHealth::default();
        h.on_error_frame(&ErrorFrame::from_raw(
            class::CNT | class::ACK,
            &[0, 0, 0, 0, 0, 0, 97, 3],
        ));
        assert_eq!(h.counters, (97, 3));
        assert_eq!(h.no_acks, 1);
    }
}
