//! The supervisor's decisions, pure (no I/O, no clock of their own: every input carries its
//! CLOCK_MONOTONIC time), so the state machine, the miss latch, the restart intensity and the
//! re-arm rule are unit-tested exactly as the running supervisor uses them.
//!
//! # System states and transitions
//!
//! | from | event | to |
//! |---|---|---|
//! | STANDBY | every process of the table started and reported ready | ACTIVE |
//! | ACTIVE | miss latch: `latch_consecutive_misses` refused or missing commands in a row, or more than `latch_window_misses` in `latch_window_ms` (missed cycles the gate held are not counted) | SAFE (misses) |
//! | ACTIVE | a process exited or stopped making progress (restart policy `permanent`, within the intensity) | SAFE (process_exited / process_hung) |
//! | ACTIVE, SAFE | the live inference process exited or hung while the hot standby is warm and progressing ([`InferFailure::Promote`]) | unchanged: the channels swap, the failed one restarts as the new standby |
//! | ACTIVE, SAFE | the hot standby exited or hung ([`InferFailure::StandbyLost`]) | unchanged: it restarts |
//! | ACTIVE | hwio's status reports hardware-fault bits (`hw_fault` ≠ 0: bus, actuator, sensor) | SAFE (hardware_fault) |
//! | SAFE | another latch or failure | SAFE (reason updated; re-arm timer restarts) |
//! | SAFE | every process ready and progressing, hwio reporting no hardware fault, every command acceptable for `rearm_hold_ms`, and the leg where the policy can take it: at a landing (foot unloaded, then loaded past the stance entry, within `rearm_landing_window_ms`) or standing still (knee and ankle still for the hold) | ACTIVE |
//! | STANDBY, ACTIVE, SAFE | a restart beyond the intensity (`restart_intensity` in `restart_period_s`), or a restarted process that does not become ready | FAULT |
//! | FAULT | anything but a stop | FAULT (the safe law stays; an operator restarts the stack) |
//! | any | stop (Ctrl-C, SIGTERM, end of a timed run) | STANDBY, then the processes stop |
//!
//! hwio applies policy commands only in a fresh ACTIVE; STANDBY, SAFE, FAULT and a stale state
//! (older than `system.supervisor_state_timeout_ms`) all mean its safe law.

use std::collections::VecDeque;

use osl_config::SupervisorCfg;
use osl_msgs::{StateReason, SystemState};

/// The re-arm rule and what counts as an acceptable command live below the services, so the
/// in-process loop applies the very same rule (docs/architecture.md §4).
pub use osl_cycle::rearm::{MissLatch, Rearm, acceptable, latch_counts};

/// What can happen to the system state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// Every process started and is ready.
    AllReady,
    /// Something makes policy commands untrustworthy for now (misses, a failed process).
    Latch(StateReason),
    /// The re-arm conditions hold.
    Rearm,
    /// Unrecoverable without an operator.
    GiveUp(StateReason),
    /// The stack is being stopped.
    Stop,
}

/// One state change, for the run summary.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    /// When (CLOCK_MONOTONIC ns).
    pub t_ns: u64,
    /// Old state.
    pub from: SystemState,
    /// New state.
    pub to: SystemState,
    /// Why.
    pub reason: StateReason,
}

/// The system state machine (see the module docs for the table).
#[derive(Debug, Clone)]
pub struct Fsm {
    state: SystemState,
    reason: StateReason,
    /// Every transition so far.
    pub transitions: Vec<Transition>,
    /// Entries into SAFE.
    pub safe_entries: u32,
}

impl Default for Fsm {
    fn default() -> Self {
        Fsm {
            state: SystemState::Standby,
            reason: StateReason::None,
            transitions: Vec::new(),
            safe_entries: 0,
        }
    }
}

impl Fsm {
    /// Current state.
    pub fn state(&self) -> SystemState {
        self.state
    }

    /// Why the system is in it.
    pub fn reason(&self) -> StateReason {
        self.reason
    }

    /// The state `event` leads to from `from`, `None` when it changes nothing.
    pub fn next(from: SystemState, event: Event) -> Option<(SystemState, StateReason)> {
        use SystemState::*;
        match (from, event) {
            (_, Event::Stop) if from != Standby => Some((Standby, StateReason::None)),
            (Fault, _) => None,
            (Standby, Event::AllReady) => Some((Active, StateReason::None)),
            (Active | Safe, Event::Latch(r)) => Some((Safe, r)),
            (Safe, Event::Rearm) => Some((Active, StateReason::None)),
            (_, Event::GiveUp(r)) => Some((Fault, r)),
            _ => None,
        }
    }

    /// Applies `event` at `t_ns`; true when the state (or its reason) changed.
    pub fn apply(&mut self, event: Event, t_ns: u64) -> bool {
        let Some((to, reason)) = Self::next(self.state, event) else {
            return false;
        };
        if to == self.state && reason == self.reason {
            return false;
        }
        if to == SystemState::Safe && self.state != SystemState::Safe {
            self.safe_entries += 1;
        }
        self.transitions.push(Transition {
            t_ns,
            from: self.state,
            to,
            reason,
        });
        self.state = to;
        self.reason = reason;
        true
    }
}

/// OTP-style restart intensity: at most `intensity` restarts within `period_ns`.
#[derive(Debug, Clone)]
pub struct RestartBudget {
    intensity: u32,
    period_ns: u64,
    times: VecDeque<u64>,
}

impl RestartBudget {
    /// The budget configured by `[supervisor]`.
    pub fn new(cfg: &SupervisorCfg) -> Self {
        RestartBudget {
            intensity: cfg.restart_intensity,
            period_ns: (cfg.restart_period_s * 1e9) as u64,
            times: VecDeque::new(),
        }
    }

    /// Restarts allowed per period.
    pub fn intensity(&self) -> u32 {
        self.intensity
    }

    /// The period, s.
    pub fn period_s(&self) -> f64 {
        self.period_ns as f64 * 1e-9
    }

    /// Asks for one restart at `t_ns`; true (and counted) when within the intensity.
    pub fn allow(&mut self, t_ns: u64) -> bool {
        while self
            .times
            .front()
            .is_some_and(|t| t_ns.saturating_sub(*t) >= self.period_ns)
        {
            self.times.pop_front();
        }
        if self.times.len() >= self.intensity as usize {
            return false;
        }
        self.times.push_back(t_ns);
        true
    }
}

/// What a failed (exited or hung) inference process means for the system state, with the
/// two command channels of a hot standby.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InferFailure {
    /// The live channel failed and the standby is warm and progressing: make it live at once
    /// (hwio has been answering the missed cycles with its commands already); no SAFE.
    Promote,
    /// The standby failed: the leg never had its commands; restart it, no SAFE.
    StandbyLost,
    /// The live channel failed with no usable standby: SAFE, as without one.
    Latch,
}

impl InferFailure {
    /// The decision for a failure of channel `failed` while `live` is live.
    pub fn of(failed: u8, live: u8, standby_ok: bool) -> InferFailure {
        if failed != live {
            InferFailure::StandbyLost
        } else if standby_ok {
            InferFailure::Promote
        } else {
            InferFailure::Latch
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn transitions_follow_the_table() {
        use SystemState::*;
        let r = StateReason::Misses;
        assert_eq!(
            Fsm::next(Standby, Event::AllReady),
            Some((Active, StateReason::None))
        );
        assert_eq!(Fsm::next(Active, Event::Latch(r)), Some((Safe, r)));
        assert_eq!(
            Fsm::next(Safe, Event::Rearm),
            Some((Active, StateReason::None))
        );
        assert_eq!(Fsm::next(Active, Event::Rearm), None);
        assert_eq!(Fsm::next(Standby, Event::Rearm), None);
        assert_eq!(Fsm::next(Standby, Event::Latch(r)), None);
        let g = StateReason::RestartIntensity;
        for s in [Standby, Active, Safe] {
            assert_eq!(Fsm::next(s, Event::GiveUp(g)), Some((Fault, g)));
        }
        // FAULT is left only by stopping.
        for e in [
            Event::AllReady,
            Event::Latch(r),
            Event::Rearm,
            Event::GiveUp(g),
        ] {
            assert_eq!(Fsm::next(Fault, e), None);
        }
        for s in [Active, Safe, Fault] {
            assert_eq!(
                Fsm::next(s, Event::Stop),
                Some((Standby, StateReason::None))
            );
        }
        let mut f = Fsm::default();
        assert!(f.apply(Event::AllReady, 1));
        assert!(f.apply(Event::Latch(r), 2));
        assert!(
            !f.apply(Event::Latch(r), 3),
            "same state and reason: no transition"
        );
        assert!(f.apply(Event::Latch(StateReason::ProcessExited), 4));
        assert!(f.apply(Event::Rearm, 5));
        assert!(f.apply(Event::Latch(r), 6));
        assert_eq!(f.safe_entries, 2);
        assert_eq!(f.transitions.len(), 5);
    }

    fn cfg() -> SupervisorCfg {
        SupervisorCfg::default()
    }

    #[test]
    fn latch_on_two_consecutive_misses() {
        let mut l = MissLatch::new(&cfg());
        let seq = [false, true, false, true, false, true, true];
        let got: Vec<bool> = seq
            .iter()
            .enumerate()
            .map(|(i, m)| l.feed(i as u64 * 10 * MS, *m))
            .collect();
        assert_eq!(got, [false, false, false, false, false, false, true][..]);
    }

    #[test]
    fn latch_on_more_than_three_isolated_misses_per_second() {
        let mut l = MissLatch::new(&cfg());
        // Misses at 0, 200, 400 ms: three, tolerated; the fourth at 600 ms latches.
        let mut latched = None;
        for i in 0..100u64 {
            let miss = i % 20 == 0;
            if l.feed(i * 10 * MS, miss) {
                latched = Some(i);
                break;
            }
        }
        assert_eq!(latched, Some(60));
        // Spread over more than the window: never.
        let mut l = MissLatch::new(&cfg());
        assert!((0..1000u64).all(|i| !l.feed(i * 10 * MS, i % 40 == 0)));
    }

    #[test]
    fn restart_intensity_three_in_thirty_seconds() {
        let mut b = RestartBudget::new(&cfg());
        let s = 1_000 * MS;
        assert!(b.allow(0));
        assert!(b.allow(s));
        assert!(b.allow(2 * s));
        assert!(!b.allow(3 * s), "a fourth restart within 30 s");
        // 30 s after the first, one slot is free again.
        assert!(b.allow(30 * s));
        // Within [1 s, 31 s): 1, 2 and 30 s; the 1 s restart expires at 31 s.
        assert!(!b.allow(30 * s + s / 2));
        assert!(b.allow(31 * s));
    }

    #[test]
    fn only_the_live_channel_without_a_warm_standby_latches() {
        assert_eq!(InferFailure::of(0, 0, true), InferFailure::Promote);
        assert_eq!(InferFailure::of(1, 1, true), InferFailure::Promote);
        assert_eq!(InferFailure::of(0, 0, false), InferFailure::Latch);
        assert_eq!(InferFailure::of(1, 0, true), InferFailure::StandbyLost);
        assert_eq!(InferFailure::of(1, 0, false), InferFailure::StandbyLost);
    }
}
