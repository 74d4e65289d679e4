//! The supervisor's SAFE latch and re-arm rule, pure: fed the cycle traces hwio publishes, they
//! say when the system must go to SAFE and when it may go back to ACTIVE. Shared by the
//! supervisor, the in-process loop's forced SAFE episodes (`osl_loop::SafeEpisodes`) and
//! osl-fault's in-process twin runs, so all of them latch and hand the leg back at the same moment.

use std::collections::VecDeque;

use osl_config::{RtConfig, SupervisorCfg};
use osl_msgs::{CommandSource, CycleTrace, verdict};

/// True for a trace verdict the gate would apply (or did): the command itself was acceptable.
pub fn acceptable(v: u8) -> bool {
    v == verdict::APPLIED || v == verdict::NOT_ARMED
}

/// Whether the miss latch counts this cycle: its command was not acceptable and the gate did not
/// hold the last one either. A missed deadline within `[safe_law] hold_on_miss_cycles` is not
/// counted: the leg followed a valid command; the latch counts from the first miss past the hold
/// (so a dead inference latches `latch_consecutive_misses` cycles after the hold ran out).
pub fn latch_counts(t: &CycleTrace) -> bool {
    !acceptable(t.verdict) && t.source != CommandSource::Hold as u8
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

/// SAFE latch on repeated misses: `consecutive` in a row, or more than `window_misses` within
/// `window_ns`. Counts armed cycles whose command the gate neither applied nor held
/// ([`latch_counts`]).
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

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn cfg() -> SupervisorCfg {
        SupervisorCfg::default()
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
}
