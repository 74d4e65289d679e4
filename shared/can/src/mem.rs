//! An in-memory CAN bus for unit tests: every endpoint sees every frame sent by the others (like
//! vcan without local loopback), error frames can be injected and the "interface" taken down.
//!
//! It locks a mutex and its queues grow, so it is for tests and simulations, not the 10 ms path of
//! a deployed process.

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Duration;

use osl_rt::now_ns;

use crate::bus::{BusError, CanBus, Event};
use crate::frame::{CanFrame, ErrorFrame};

#[derive(Default)]
struct Inner {
    queues: Vec<VecDeque<Event>>,
    down: bool,
    /// Every frame sent, in order, with the sending endpoint: an independent capture of the wire.
    log: Vec<(usize, CanFrame)>,
}

/// The shared medium. Clone it to hand it around; endpoints are created with [`MemHub::endpoint`].
#[derive(Clone, Default)]
pub struct MemHub {
    inner: Arc<(Mutex<Inner>, Condvar)>,
}

impl MemHub {
    /// An empty bus.
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A panicking test thread must not hide the bus from the others.
        self.inner.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A new node on the bus.
    pub fn endpoint(&self) -> MemBus {
        let mut g = self.lock();
        g.queues.push(VecDeque::new());
        MemBus {
            hub: self.clone(),
            index: g.queues.len() - 1,
        }
    }

    /// Delivers an error frame to every endpoint (what a controller driver does on a fault).
    pub fn inject_error(&self, e: ErrorFrame) {
        let mut g = self.lock();
        for q in &mut g.queues {
            q.push_back(Event::Error(e));
        }
        self.inner.1.notify_all();
    }

    /// Takes the interface down (sends fail with [`BusError::Down`]) or up again.
    pub fn set_down(&self, down: bool) {
        self.lock().down = down;
    }

    /// Every frame sent so far with its sender's endpoint index.
    pub fn wire_log(&self) -> Vec<(usize, CanFrame)> {
        self.lock().log.clone()
    }
}

/// One node on a [`MemHub`].
pub struct MemBus {
    hub: MemHub,
    index: usize,
}

impl MemBus {
    /// This endpoint's index in [`MemHub::wire_log`].
    pub fn index(&self) -> usize {
        self.index
    }
}

impl CanBus for MemBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        let mut g = self.hub.lock();
        if g.down {
            return Err(BusError::Down);
        }
        for (i, q) in g.queues.iter_mut().enumerate() {
            if i != self.index {
                q.push_back(Event::Frame(*frame));
            }
        }
        g.log.push((self.index, *frame));
        self.hub.inner.1.notify_all();
        Ok(())
    }

    fn recv_until(&mut self, deadline_ns: u64) -> Result<Option<Event>, BusError> {
        let mut g = self.hub.lock();
        loop {
            if let Some(e) = g.queues[self.index].pop_front() {
                return Ok(Some(e));
            }
            let now = now_ns();
            if now >= deadline_ns {
                return Ok(None);
            }
            let (ng, _) = self
                .hub
                .inner
                .1
                .wait_timeout(g, Duration::from_nanos(deadline_ns - now))
                .unwrap_or_else(|p| p.into_inner());
            g = ng;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::class;

    #[test]
    fn broadcast_error_frames_and_down() {
        let hub = MemHub::new();
        let mut a = hub.endpoint();
        let mut b = hub.endpoint();
        let mut c = hub.endpoint();
        let f = CanFrame::new_ext(0x168, &[1, 2]).expect("fits");
        a.send(&f).expect("up");
        assert_eq!(a.try_recv(), Ok(None), "no loopback to the sender");
        assert_eq!(b.try_recv(), Ok(Some(Event::Frame(f))));
        assert_eq!(c.try_recv(), Ok(Some(Event::Frame(f))));
        let e = ErrorFrame::from_raw(class::BUSOFF, &[]);
        hub.inject_error(e);
        assert_eq!(a.try_recv(), Ok(Some(Event::Error(e))));
        hub.set_down(true);
        assert_eq!(b.send(&f), Err(BusError::Down));
        hub.set_down(false);
        assert!(b.send(&f).is_ok());
        assert_eq!(hub.wire_log(), vec![(0, f), (1, f)]);
    }

    #[test]
    fn waits_for_a_frame_from_another_thread() {
        let hub = MemHub::new();
        let mut a = hub.endpoint();
        let mut b = hub.endpoint();
        let f = CanFrame::new_std(7, &[9]).expect("fits");
        let t = std::thread::spawn(move || b.send(&f));
        // Generous deadline: the test checks that the wake-up delivers the frame, not how fast.
        let got = a.recv_until(now_ns() + 5_000_000_000);
        t.join().expect("sender").expect("sent");
        assert_eq!(got, Ok(Some(Event::Frame(f))));
        assert_eq!(a.recv_until(now_ns() + 1_000_000), Ok(None));
    }
}
