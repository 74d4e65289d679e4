//! The supervisor's decisions, pure (no I/O, no clock of their own: every input carries its
//! CLOCK_MONOTONIC time), so the state machine, the miss latch, the restart intensity and the
//! re-arm rule are unit-tested exactly as the running supervisor uses them.
//!
//! # System states and transitions
//!
//! | from | event | to |
//! |---|---|---|
//! | STANDBY | every process of the table started and reported ready | ACTIVE |
//! | ACTIVE | miss latch: `latch_consecutive_misses` in a row, or more than `latch_window_misses` in `latch_window_ms` | SAFE (misses) |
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

use osl_config::{RtConfig, SupervisorCfg};
use osl_msgs::{CycleTrace, StateReason, SystemState, verdict};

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

/// True for a trace verdict the gate would apply (or did): the command itself was acceptable.
pub fn acceptable(v: u8) -> bool {
    v == verdict::APPLIED || v == verdict::NOT_ARMED
}

/// SAFE latch on repeated misses: `consecutive` in a row, or more than `window_misses` within
/// `window_ns`. Counts armed cycles whose command the gate did not apply.
#[derive(Debug, Clone)]
pub struct MissLatch {
    consecutive_limit: u32,
    window_ns: u64,
    window_limit: u32,
    consecutive: u32,
    times: VecDeque<u64>,
}

impl MissLatch {
    /// The latch configured by `[supervisor]`.
    pub fn new(cfg: &SupervisorCfg) -> Self {
        MissLatch {
            consecutive_limit: cfg.latch_consecutive_misses.max(1),
            window_ns: (cfg.latch_window_ms * 1e6) as u64,
            window_limit: cfg.latch_window_misses,
            consecutive: 0,
            times: VecDeque::new(),
        }
    }

    /// Feeds one armed cycle at `t_ns`; true when SAFE must latch.
    pub fn feed(&mut self, t_ns: u64, miss: bool) -> bool {
        while self
            .times
            .front()
            .is_some_and(|t| t_ns.saturating_sub(*t) > self.window_ns)
        {
            self.times.pop_front();
        }
        if !miss {
            self.consecutive = 0;
            return false;
        }
        self.consecutive += 1;
        self.times.push_back(t_ns);
        self.consecutive >= self.consecutive_limit || self.times.len() > self.window_limit as usize
    }

    /// Forgets everything (after a latch: re-arming starts a fresh count).
    pub fn reset(&mut self) {
        self.consecutive = 0;
        self.times.clear();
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

/// Re-arm rule: acceptable commands and healthy processes for the hold time, and the leg where
/// the policy can take it over:
///
/// * **at a landing**: the foot was unloaded (swing), and the axial load has just risen past the
///   stance entry (`phase.stance_entry_frac_bw`), at most `rearm_landing_window_ms` ago. The
///   safe law finishes the swing it ran (its swing spring extends the knee for the landing) and
///   the policy starts with a stance.
/// * **standing still**: the knee and the ankle slower than `rearm_still_vel_rad_s` for the
///   hold. The knee alone does not tell: the safe law's stance spring holds a walking knee still
///   for most of a stance, while the shank rolls over the foot.
///
/// Never in swing, never mid-stance. Handing a swing to the TCN policy after the safe law drove
/// the stance and the push-off (the knee held toward extension, no flexion at the toe-off) landed
/// the swing flexed in 5–10 % of the re-arms on the demo circuit, with the models trained on
/// such histories too; at the landing it took the leg back 280 times without a fall
/// (`tools/loop/tests/resume.rs`).
#[derive(Debug, Clone)]
pub struct Rearm {
    hold_ns: u64,
    max_load_n: f32,
    landing_load_n: f32,
    landing_window_ns: u64,
    still_vel: f32,
    ok_since: Option<u64>,
    still_since: Option<u64>,
    /// The foot was unloaded since the last landing.
    swung: bool,
    landed_at: Option<u64>,
    last_t: u64,
}

impl Rearm {
    /// The rule configured by `[supervisor]`, with the stance entry at `stance_entry_frac_bw` of
    /// the body weight, for a user of `body_mass_kg`.
    pub fn new(cfg: &SupervisorCfg, stance_entry_frac_bw: f64, body_mass_kg: f64) -> Self {
        let bw = body_mass_kg * 9.81;
        Rearm {
            hold_ns: (cfg.rearm_hold_ms * 1e6) as u64,
            max_load_n: (cfg.rearm_max_load_frac_bw * bw) as f32,
            landing_load_n: (stance_entry_frac_bw * bw) as f32,
            landing_window_ns: (cfg.rearm_landing_window_ms * 1e6) as u64,
            still_vel: cfg.rearm_still_vel_rad_s as f32,
            ok_since: None,
            still_since: None,
            swung: false,
            landed_at: None,
            last_t: 0,
        }
    }

    /// The rule of a whole rt-config (`[supervisor]`, `[phase]`, `[user]`).
    pub fn from_config(cfg: &RtConfig) -> Self {
        Rearm::new(
            &cfg.supervisor,
            cfg.phase.stance_entry_frac_bw,
            cfg.user.body_mass_kg,
        )
    }

    /// Feeds one cycle's trace.
    pub fn feed(&mut self, t: &CycleTrace) {
        let now = t.t_mono_ns;
        self.last_t = now;
        if acceptable(t.verdict) {
            self.ok_since.get_or_insert(now);
        } else {
            self.ok_since = None;
        }
        if t.knee_vel_rad_s.abs() < self.still_vel && t.ankle_vel_rad_s.abs() < self.still_vel {
            self.still_since.get_or_insert(now);
        } else {
            self.still_since = None;
        }
        // A non-finite load is neither: no landing is seen through a broken load cell.
        let load = t.axial_load_n;
        if load < self.max_load_n {
            self.swung = true;
            self.landed_at = None;
        } else if self.swung && load >= self.landing_load_n {
            self.swung = false;
            self.landed_at = Some(now);
        }
    }

    /// Restarts the hold (on every latch or failure).
    pub fn reset(&mut self) {
        self.ok_since = None;
    }

    /// True when the system may re-arm now; `healthy` says every process is ready and
    /// progressing.
    pub fn ready(&self, healthy: bool) -> bool {
        let held =
            |s: Option<u64>| s.is_some_and(|s| self.last_t.saturating_sub(s) >= self.hold_ns);
        let landing = self
            .landed_at
            .is_some_and(|l| self.last_t.saturating_sub(l) <= self.landing_window_ns);
        healthy && held(self.ok_since) && (landing || held(self.still_since))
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

    fn trace(t_ms: u64, v: u8, load: f32, knee_vel: f32) -> CycleTrace {
        CycleTrace {
            t_mono_ns: t_ms * MS,
            verdict: v,
            axial_load_n: load,
            knee_vel_rad_s: knee_vel,
            ..Default::default()
        }
    }

    #[test]
    fn a_knee_held_still_in_a_walking_stance_is_not_standing() {
        let mut r = rearm();
        // The safe law's stance spring holds the knee; the shank rolls over the foot.
        for t in 0..100 {
            r.feed(&CycleTrace {
                ankle_vel_rad_s: 0.6,
                ..trace(t * 10, verdict::NOT_ARMED, 650.0, 0.02)
            });
        }
        assert!(!r.ready(true));
        // The ankle comes to rest too: standing, ready after the hold.
        for t in 100..119 {
            r.feed(&trace(t * 10, verdict::NOT_ARMED, 650.0, 0.02));
            assert!(!r.ready(true), "{t}");
        }
        r.feed(&trace(1200, verdict::NOT_ARMED, 650.0, 0.02));
        assert!(r.ready(true));
    }

    /// 80 kg: body weight 785 N, unloaded below 39 N, stance entry (25 %) at 196 N.
    fn rearm() -> Rearm {
        Rearm::new(&cfg(), 0.25, 80.0)
    }

    #[test]
    fn rearm_only_at_a_landing_or_standing_still_after_the_hold() {
        let mut r = rearm();
        // Walking stance: loaded, knee moving: never, however long the commands are fine.
        for t in 0..100 {
            r.feed(&trace(t * 10, verdict::NOT_ARMED, 700.0, 1.0));
        }
        assert!(!r.ready(true));
        // Swing: unloaded; the safe law finishes it.
        for t in 100..140 {
            r.feed(&trace(t * 10, verdict::NOT_ARMED, 5.0, 4.0));
            assert!(!r.ready(true), "in swing at {} ms", t * 10);
        }
        // The landing: below the stance entry not yet, past it ready for the window.
        r.feed(&trace(1400, verdict::NOT_ARMED, 150.0, -2.0));
        assert!(!r.ready(true));
        r.feed(&trace(1410, verdict::NOT_ARMED, 300.0, -1.0));
        assert!(r.ready(true));
        assert!(!r.ready(false), "unhealthy processes never re-arm");
        r.feed(&trace(1460, verdict::NOT_ARMED, 600.0, 0.5));
        assert!(r.ready(true), "50 ms after the crossing");
        r.feed(&trace(1470, verdict::NOT_ARMED, 700.0, 0.5));
        assert!(!r.ready(true), "60 ms after: mid-stance");
        // A refused command restarts the hold: a landing inside the new hold is not enough ...
        r.feed(&trace(1600, verdict::MISSING, 5.0, 4.0));
        r.feed(&trace(1700, verdict::NOT_ARMED, 5.0, 4.0));
        r.feed(&trace(1710, verdict::NOT_ARMED, 300.0, -1.0));
        assert!(!r.ready(true));
        // ... the next one after it is.
        r.feed(&trace(1900, verdict::NOT_ARMED, 5.0, 4.0));
        r.feed(&trace(1950, verdict::NOT_ARMED, 300.0, -1.0));
        assert!(r.ready(true));
        // A load that never left the ground is no landing, nor is a broken load cell's NaN.
        let mut r = rearm();
        for t in 0..40 {
            r.feed(&trace(
                t * 10,
                verdict::NOT_ARMED,
                100.0 + 20.0 * t as f32,
                1.0,
            ));
        }
        assert!(!r.ready(true));
        r.feed(&trace(400, verdict::NOT_ARMED, 5.0, 4.0));
        for t in 41..60 {
            r.feed(&trace(t * 10, verdict::NOT_ARMED, f32::NAN, 1.0));
            assert!(!r.ready(true));
        }
        // Standing still under load: after the hold.
        let mut r = rearm();
        r.feed(&trace(0, verdict::NOT_ARMED, 700.0, 0.05));
        r.feed(&trace(150, verdict::NOT_ARMED, 700.0, 0.05));
        assert!(!r.ready(true));
        r.feed(&trace(200, verdict::NOT_ARMED, 700.0, 0.05));
        assert!(r.ready(true));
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
