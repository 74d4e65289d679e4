//! Absolute-deadline periodic clock.

/// Current `CLOCK_MONOTONIC` time in nanoseconds.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until the absolute `CLOCK_MONOTONIC` time `t_ns` (returns at once if it has passed).
///
/// Restarts after signal interruptions: the target is absolute, so a restart cannot stretch the
/// period.
pub fn sleep_until_ns(t_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (t_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (t_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: plain syscall with a valid timespec and a null remainder (unused with TIMER_ABSTIME).
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// One wake-up of a [`PeriodicClock`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Slot of the schedule this wake-up belongs to (slot `n` is due at `start + (n+1) * period`).
    pub slot: u64,
    /// When the wake-up was due, CLOCK_MONOTONIC ns.
    pub scheduled_ns: u64,
    /// When the thread actually woke, CLOCK_MONOTONIC ns.
    pub woke_ns: u64,
    /// Slots skipped just before this one because the previous cycle overran them.
    pub skipped: u64,
}

impl Tick {
    /// Wake-up lateness against the absolute schedule, ns.
    pub fn lateness_ns(&self) -> u64 {
        self.woke_ns.saturating_sub(self.scheduled_ns)
    }
}

/// A periodic clock: `wait` returns at `start + period`, `start + 2 period`, ... on absolute
/// deadlines. When a cycle overruns one or more deadlines they are skipped (counted in
/// [`PeriodicClock::overruns`]) rather than fired back to back, because a burst of stale cycles
/// is worse for a controller than one missing cycle.
#[derive(Debug, Clone)]
pub struct PeriodicClock {
    period_ns: u64,
    next_ns: u64,
    slot: u64,
    overruns: u64,
}

impl PeriodicClock {
    /// A clock whose first deadline is one period from now.
    ///
    /// # Panics
    /// If `period_ns` is zero.
    pub fn new(period_ns: u64) -> Self {
        Self::starting_at(now_ns() + period_ns, period_ns)
    }

    /// A clock whose first deadline is `first_ns`.
    ///
    /// # Panics
    /// If `period_ns` is zero.
    pub fn starting_at(first_ns: u64, period_ns: u64) -> Self {
        assert!(period_ns > 0, "period must be positive");
        PeriodicClock {
            period_ns,
            next_ns: first_ns,
            slot: 0,
            overruns: 0,
        }
    }

    /// The period, ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The next deadline, CLOCK_MONOTONIC ns.
    pub fn next_deadline_ns(&self) -> u64 {
        self.next_ns
    }

    /// Deadlines skipped so far because a cycle overran them.
    pub fn overruns(&self) -> u64 {
        self.overruns
    }

    /// Sleeps until the next deadline and advances the schedule.
    pub fn wait(&mut self) -> Tick {
        sleep_until_ns(self.next_ns);
        let woke = now_ns();
        self.advance(woke)
    }

    /// Advances the schedule for a wake-up at `woke_ns` (split out so the skipping rule is testable
    /// without sleeping).
    pub fn advance(&mut self, woke_ns: u64) -> Tick {
        // If we woke a whole period or more after the due time, the slots in between are lost;
        // jump over them so the next deadline lies in the future.
        let behind = woke_ns.saturating_sub(self.next_ns) / self.period_ns;
        let scheduled = self.next_ns + behind * self.period_ns;
        let tick = Tick {
            slot: self.slot + behind,
            scheduled_ns: scheduled,
            woke_ns,
            skipped: behind,
        };
        self.overruns += behind;
        self.slot += behind + 1;
        self.next_ns = scheduled + self.period_ns;
        tick
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn on_time_wakeups_advance_one_slot() {
        let mut c = PeriodicClock::starting_at(1_000, 100);
        let t = c.advance(1_010);
        assert_eq!(
            (t.slot, t.scheduled_ns, t.skipped, t.lateness_ns()),
            (0, 1_000, 0, 10)
        );
        assert_eq!(c.next_deadline_ns(), 1_100);
        let t = c.advance(1_100);
        assert_eq!((t.slot, t.skipped), (1, 0));
        assert_eq!(c.overruns(), 0);
    }

    #[test]
    fn overruns_are_skipped_not_bunched() {
        let mut c = PeriodicClock::starting_at(1_000, 100);
        c.advance(1_000);
        // The cycle for slot 1 (due 1100) only woke at 1350: slots 1 and 2 are lost, we run slot 3.
        let t = c.advance(1_350);
        assert_eq!(t.skipped, 2);
        assert_eq!(t.slot, 3);
        assert_eq!(t.scheduled_ns, 1_300);
        assert_eq!(
            c.next_deadline_ns(),
            1_400,
            "next deadline is in the future"
        );
        assert_eq!(c.overruns(), 2);
    }

    #[test]
    fn real_sleeps_follow_the_absolute_schedule() {
        let mut c = PeriodicClock::new(2_000_000);
        let first = c.next_deadline_ns();
        for i in 0..5u64 {
            let t = c.wait();
            assert!(t.woke_ns >= t.scheduled_ns, "never wakes early");
            if t.skipped == 0 {
                assert_eq!(t.scheduled_ns, first + t.slot * 2_000_000);
            }
            assert!(t.slot >= i);
        }
    }
}
