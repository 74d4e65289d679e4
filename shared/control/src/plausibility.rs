//! Plausibility checks hwio runs every cycle on what it cannot trust: the policy's output (a
//! frozen command, live and standby channels that disagree) and the sensor frame (dropouts,
//! NaN, implausible values and jumps, a stuck device). Pure, allocation-free; their verdicts
//! feed [`crate::gate::Checks`].

use osl_msgs::{ActuatorCommand, JointCommand, JointMode, SensorFrame, valid};

/// Detects a policy whose output stopped changing.
///
/// Four rules, because a constant command is legitimate in impedance mode (the actuator closes
/// the loop and the finite-state controller holds its set-points for a whole gait state):
/// * a **torque-mode** joint whose feed-forward torque is bit-identical for `landing_limit`
///   cycles (a torque computed from noisy sensors never repeats exactly, so there is no reason
///   to wait longer: with `limit` cycles, 150 ms of a frozen stance torque on a ramp ascent let
///   the knee flex past recovery before the safe law came);
/// * a **moving target** (impedance mode with a non-zero velocity feed-forward, the TCN's swing
///   trajectory) bit-identical for `landing_limit` cycles: a set-point that moves does not stay;
/// * a command bit-identical from `limit` cycles before the last stance/swing transition of the
///   load cell to `limit` cycles after it (every policy changes its command around the moment
///   the foot lands or lifts off, though not necessarily exactly when this detector's thresholds
///   are crossed). Around a landing the window is `landing_limit` cycles on either side: a swing
///   command held under load flexes the knee while it carries the body;
/// * in swing, a command unchanged from (within `limit` cycles of) the lift-off until
///   `landing_limit` cycles after the knee stopped flexing (flexion velocity above
///   [`SWING_FLEXING_RAD_S`], then below zero). The knee must be extended again before the
///   landing, so no swing flexion command may outlast the flexion peak; a frozen one would land
///   the user on a flexed knee.
///
/// Not detectable here: an impedance command frozen after the flexion peak (its extension
/// target is where the user lands anyway); the landing rule fires 3 cycles after the landing.
#[derive(Debug, Clone)]
pub struct FrozenDetector {
    limit: u32,
    landing_limit: u32,
    stance_on_n: f32,
    swing_on_n: f32,
    prev: Option<[JointCommand; 2]>,
    /// Cycles the command has been identical to `prev`.
    unchanged: u32,
    loaded: bool,
    /// Cycles since the last phase transition (saturating).
    since_transition: u32,
    /// The knee has flexed faster than [`SWING_FLEXING_RAD_S`] in this swing and not yet
    /// stopped.
    flexing: bool,
    /// Cycles since the knee stopped flexing in this swing (`u32::MAX`: not yet).
    since_peak: u32,
}

/// Knee flexion velocity, rad/s, above which a swing counts as flexing (toe-off flexes the knee
/// at several rad/s; the velocity noise of the encoders is two orders of magnitude smaller).
pub const SWING_FLEXING_RAD_S: f32 = 1.0;

impl FrozenDetector {
    /// `limit` and `landing_limit` cycles; the load thresholds of the phase machine in N.
    pub fn new(limit: u32, landing_limit: u32, stance_on_n: f32, swing_on_n: f32) -> Self {
        FrozenDetector {
            limit: limit.max(2),
            landing_limit: landing_limit.clamp(1, limit.max(2)),
            stance_on_n,
            swing_on_n,
            prev: None,
            unchanged: 0,
            loaded: true,
            since_transition: u32::MAX,
            flexing: false,
            since_peak: u32::MAX,
        }
    }

    /// Feeds this cycle's frame and the command that answers it (`None` if none did); true when
    /// that command is frozen.
    pub fn update(&mut self, frame: &SensorFrame, cmd: Option<&ActuatorCommand>) -> bool {
        let load = frame.axial_load_n;
        let flipped = if self.loaded {
            load < self.swing_on_n
        } else {
            load > self.stance_on_n
        };
        if flipped {
            self.loaded = !self.loaded;
            self.since_transition = 0;
            self.flexing = false;
            self.since_peak = u32::MAX;
        } else {
            self.since_transition = self.since_transition.saturating_add(1);
        }
        if !self.loaded {
            let v = frame.knee_vel();
            if self.flexing && v < 0.0 {
                self.flexing = false;
                self.since_peak = 0;
            } else if self.since_peak == u32::MAX {
                self.flexing |= v > SWING_FLEXING_RAD_S;
            } else {
                self.since_peak = self.since_peak.saturating_add(1);
            }
        }
        let Some(c) = cmd.filter(|c| c.seq == frame.seq) else {
            return false;
        };
        let now = [c.knee, c.ankle];
        if self.prev.is_some_and(|p| bits_eq(&p, &now)) {
            self.unchanged = self.unchanged.saturating_add(1);
        } else {
            self.unchanged = 0;
        }
        self.prev = Some(now);
        let torque_frozen = self.unchanged >= self.landing_limit
            && now
                .iter()
                .any(|j| j.joint_mode() == Some(JointMode::Torque) && j.tau_ff_nm != 0.0);
        let target_frozen = self.unchanged >= self.landing_limit
            && now
                .iter()
                .any(|j| j.joint_mode() == Some(JointMode::Impedance) && j.vel_rad_s != 0.0);
        // Unchanged throughout the window around the transition: it did not react to it.
        let after = if self.loaded {
            self.landing_limit
        } else {
            self.limit
        };
        let phase_frozen = self.since_transition >= after
            && self.since_transition != u32::MAX
            && self.unchanged >= self.since_transition.saturating_add(after);
        // Still the lift-off's command after the flexion peak: it never turned to extension.
        let peak_frozen = !self.loaded
            && self.since_peak != u32::MAX
            && self.since_peak >= self.landing_limit
            && self.unchanged >= self.since_peak.saturating_add(self.landing_limit)
            && self.unchanged.saturating_add(self.limit) >= self.since_transition;
        torque_frozen || target_frozen || phase_frozen || peak_frozen
    }
}

fn bits_eq(a: &[JointCommand; 2], b: &[JointCommand; 2]) -> bool {
    a.iter().zip(b).all(|(x, y)| {
        x.mode == y.mode
            && [x.tau_ff_nm, x.pos_rad, x.vel_rad_s, x.kp, x.kd]
                .iter()
                .zip([y.tau_ff_nm, y.pos_rad, y.vel_rad_s, y.kp, y.kd])
                .all(|(u, v)| u.to_bits() == v.to_bits())
    })
}

/// Limits of a plausible sensor frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorLimits {
    /// Joint angles must lie in these ranges (rad, knee then ankle), with the margin applied.
    pub angle_rad: [(f32, f32); 2],
    /// Largest plausible joint velocity, rad/s.
    pub velocity_rad_s: f32,
    /// Largest plausible change of a joint velocity in one cycle, rad/s.
    pub velocity_step_rad_s: f32,
    /// Plausible axial load range, N (compression positive); a saturated load cell reads at its
    /// full scale, outside this range.
    pub axial_load_n: (f32, f32),
    /// Largest plausible rise of the axial load in one cycle, N.
    pub axial_load_step_n: f32,
    /// A frame whose 28 channels are all bit-identical to the previous one for this many cycles
    /// is stuck (real sensors always carry some noise).
    pub stuck_cycles: u32,
    /// The load cell's zero, judged while the foot is off the ground (`None`: not judged).
    pub load_zero: Option<LoadZeroLimits>,
}

/// What [`LoadZeroCheck`] takes for a load cell whose zero moved.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoadZeroLimits {
    /// An unloaded phase begins when the axial load falls below this, N (the phase machine's
    /// swing initiation).
    pub unloaded_below_n: f32,
    /// It ends when the load rises above this, N (past the phase machine's hysteresis band, so
    /// a zero moved by less than the band still ends it at the landing).
    pub loaded_above_n: f32,
    /// Largest plausible magnitude of an unloaded phase's median load, N.
    pub tol_n: f32,
    /// Unloaded phases in a row whose median is off before the zero counts as moved.
    pub phases: u32,
}

/// Why a frame was judged implausible.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SensorFault {
    /// A device needed for control reported no fresh reading (valid bit clear).
    Dropout,
    /// NaN or infinite values.
    NotFinite,
    /// A value outside its plausible range (includes a saturated load cell).
    OutOfRange,
    /// A jump no real joint or load makes in one cycle.
    Jump,
    /// Every channel identical for too long.
    Stuck,
    /// The load cell reads a load while the foot is off the ground: its zero moved
    /// ([`LoadZeroCheck`]).
    ZeroOffset,
}

impl SensorFault {
    /// Whether the frame's joint readings can still be trusted: only the load cell failed.
    pub fn joints_trusted(self) -> bool {
        self == SensorFault::ZeroOffset
    }
}

/// Judges each frame against [`SensorLimits`] and the previous good frame.
#[derive(Debug, Clone)]
pub struct SensorCheck {
    limits: SensorLimits,
    /// The previous frame and whether it was plausible (jumps are judged only from a plausible
    /// one).
    prev: Option<(SensorFrame, bool)>,
    identical: u32,
    zero: Option<LoadZeroCheck>,
}

/// Devices control cannot do without.
const NEEDED: u32 = valid::KNEE_ENCODER | valid::ANKLE_ENCODER | valid::LOADCELL;

impl SensorCheck {
    /// The load cell's offset the zero check measured while it counts the zero as moved (the
    /// median load of the last unloaded phase judged, N); `None` otherwise.
    pub fn load_offset_n(&self) -> Option<f32> {
        self.zero
            .as_ref()
            .filter(|z| z.moved)
            .map(|z| z.last_median_n)
    }

    /// A checker with `limits`.
    pub fn new(limits: SensorLimits) -> Self {
        SensorCheck {
            limits,
            prev: None,
            identical: 0,
            zero: limits.load_zero.map(LoadZeroCheck::new),
        }
    }

    /// Judges `frame`; `Ok` when it is plausible.
    pub fn judge(&mut self, frame: &SensorFrame) -> Result<(), SensorFault> {
        let r = self.judge_inner(frame);
        self.prev = Some((*frame, r.is_ok()));
        r
    }

    fn judge_inner(&mut self, f: &SensorFrame) -> Result<(), SensorFault> {
        let l = &self.limits;
        if f.valid & NEEDED != NEEDED {
            return Err(SensorFault::Dropout);
        }
        if !(f.channels.iter().all(|v| v.is_finite())
            && f.axial_load_n.is_finite()
            && f.thigh_tilt_rad.is_finite())
        {
            return Err(SensorFault::NotFinite);
        }
        let angles = [f.knee_pos(), f.ankle_pos()];
        let vels = [f.knee_vel(), f.ankle_vel()];
        for j in 0..2 {
            let (lo, hi) = l.angle_rad[j];
            if !(lo..=hi).contains(&angles[j]) || vels[j].abs() > l.velocity_rad_s {
                return Err(SensorFault::OutOfRange);
            }
        }
        let (lo, hi) = l.axial_load_n;
        if !(lo..=hi).contains(&f.axial_load_n) {
            return Err(SensorFault::OutOfRange);
        }
        if let Some((p, p_ok)) = &self.prev {
            let pv = [p.knee_vel(), p.ankle_vel()];
            // Only a rise into compression is judged: a spike that fakes a heel strike is the
            // harmful one (impacts at the end stops give brief tension peaks in swing, and the
            // return from one is no jump).
            if *p_ok
                && ((0..2).any(|j| (vels[j] - pv[j]).abs() > l.velocity_step_rad_s)
                    || f.axial_load_n - p.axial_load_n.max(0.0) > l.axial_load_step_n)
            {
                return Err(SensorFault::Jump);
            }
            let same = f
                .channels
                .iter()
                .zip(&p.channels)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            self.identical = if same { self.identical + 1 } else { 0 };
            if self.identical >= l.stuck_cycles {
                return Err(SensorFault::Stuck);
            }
        }
        // Only plausible frames reach the zero check, so a spike or a dropout does not move a
        // phase's median.
        match self.zero.as_mut().map(|z| z.update(f.axial_load_n)) {
            Some(true) => Err(SensorFault::ZeroOffset),
            _ => Ok(()),
        }
    }
}

/// Samples of an unloaded phase a median is taken over (0.48 s at 100 Hz: a swing, or a slice
/// of a longer one).
pub const ZERO_WINDOW: usize = 48;

/// Fewest samples of an unloaded phase that are judged (0.15 s; a toe tap is shorter).
pub const ZERO_MIN_SAMPLES: usize = 15;

/// Judges the load cell's zero while the foot is off the ground.
///
/// Off the ground the cell carries only what hangs below it (the foot and the distal shank,
/// a few percent of body weight, with brief inertial peaks at the end stops), so the median
/// reading of an unloaded phase is close to zero. A zero moved by a knock, drift or a bad
/// re-zero shifts every reading: the median of each unloaded phase shows it at once, and the
/// phase machine, whose thresholds are fractions of body weight, switches at the wrong
/// loads. The median, not the mean or the minimum, so the end-stop peaks do not decide.
///
/// A phase is judged when it ends (after at least [`ZERO_MIN_SAMPLES`]) or every
/// [`ZERO_WINDOW`] samples of a long one. Once [`LoadZeroLimits::phases`] phases in a row are
/// off, every frame is refused until an unloaded phase reads near zero again. Not visible
/// here: a zero that moved by more than the swing-initiation threshold (the foot never reads
/// unloaded, so no phase is judged) and a moved zero while the user stands still.
#[derive(Debug, Clone)]
pub struct LoadZeroCheck {
    limits: LoadZeroLimits,
    unloaded: bool,
    buf: [f32; ZERO_WINDOW],
    n: usize,
    off_in_row: u32,
    moved: bool,
    judged: u64,
    last_median_n: f32,
}

impl LoadZeroCheck {
    /// A check with `limits`; the first frame decides nothing (it starts loaded).
    pub fn new(limits: LoadZeroLimits) -> Self {
        LoadZeroCheck {
            limits,
            unloaded: false,
            buf: [0.0; ZERO_WINDOW],
            n: 0,
            off_in_row: 0,
            moved: false,
            judged: 0,
            last_median_n: 0.0,
        }
    }

    /// Unloaded phases (or windows of one) judged so far.
    pub fn judged(&self) -> u64 {
        self.judged
    }

    /// The median load of the phase judged last, N (0 before the first).
    pub fn last_median_n(&self) -> f32 {
        self.last_median_n
    }

    /// Feeds one plausible frame's axial load, N; true while the zero counts as moved.
    pub fn update(&mut self, load_n: f32) -> bool {
        if self.unloaded {
            if load_n > self.limits.loaded_above_n {
                self.unloaded = false;
                if self.n >= ZERO_MIN_SAMPLES {
                    self.judge();
                }
                self.n = 0;
            } else {
                self.buf[self.n] = load_n;
                self.n += 1;
                if self.n == ZERO_WINDOW {
                    self.judge();
                    self.n = 0;
                }
            }
        } else if load_n < self.limits.unloaded_below_n {
            self.unloaded = true;
            self.buf[0] = load_n;
            self.n = 1;
        }
        self.moved
    }

    /// Median of `buf[..n]` against the tolerance.
    fn judge(&mut self) {
        let s = &mut self.buf[..self.n];
        let mid = s.len() / 2;
        let (_, m, _) = s.select_nth_unstable_by(mid, f32::total_cmp);
        self.judged += 1;
        self.last_median_n = *m;
        if m.abs() > self.limits.tol_n {
            self.off_in_row = self.off_in_row.saturating_add(1);
            self.moved |= self.off_in_row >= self.limits.phases;
        } else {
            self.off_in_row = 0;
            self.moved = false;
        }
    }
}

/// Limits of [`ChannelAgreement`] (`[system] standby_agreement_*`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgreementLimits {
    /// Torque difference at either joint, at the frame's joint state, beyond which two
    /// commands for one frame disagree, Nm.
    pub tol_nm: f32,
    /// Compared frames after a channel starts or skips a frame during which a disagreement is
    /// taken for the histories refilling (at least the models' receptive field, and the law's
    /// phase re-aligning), not a fault.
    pub resync_cycles: u32,
}

/// Commands kept per channel to pair with the other channel's (a slower channel's answer to a
/// frame comes up to a few cycles later).
const PAIR_DEPTH: usize = 4;

/// Agreement of the live and the hot-standby inference channels.
///
/// Both run the same models and law on the same frames, so once their histories hold the same
/// frames their commands are the same (bit-identical on one machine: `tests/tests/logger.rs`
/// compares the recorded channels; docs/supervision.md, "Agreement of the channels"). A command of one channel that differs
/// from the other's for the same frame by more than [`AgreementLimits::tol_nm`] then means that
/// one of them is wrong; which one cannot be told from two, so the gate applies neither
/// ([`crate::gate::Verdict::Disagree`]) until they agree again.
///
/// After a channel starts, or skips a frame (its history lost one), the commands may differ
/// until the histories are equal again: for [`AgreementLimits::resync_cycles`] compared frames a
/// difference is not judged. A disagreement that outlasts them is. Without a standby the supervisor
/// vouches for, nothing is judged.
///
/// A command is judged when both channels' answers to its frame are in: one that arrives before
/// the other's is compared a cycle later, so the first command of a disagreement may have been
/// applied (10 ms) before the refusals start.
#[derive(Debug, Clone)]
pub struct ChannelAgreement {
    limits: AgreementLimits,
    /// The newest commands of each channel, by seq (ring).
    recent: [[Option<ActuatorCommand>; PAIR_DEPTH]; 2],
    next: [usize; 2],
    last_seq: [Option<u64>; 2],
    /// Compared frames left before a difference is judged.
    grace: u32,
    /// The last compared frame disagreed (past the grace).
    disagree: bool,
    /// Seq of the last compared frame.
    compared_seq: Option<u64>,
    disagreements: u64,
}

impl ChannelAgreement {
    /// A check with `limits`, in its grace (nothing compared yet).
    pub fn new(limits: AgreementLimits) -> Self {
        ChannelAgreement {
            limits,
            recent: [[None; PAIR_DEPTH]; 2],
            next: [0; 2],
            last_seq: [None; 2],
            grace: limits.resync_cycles,
            disagree: false,
            compared_seq: None,
            disagreements: 0,
        }
    }

    /// Whether the channels disagree: the last frame both answered got different torques past
    /// the grace.
    pub fn disagree(&self) -> bool {
        self.disagree
    }

    /// Compared frames judged as disagreeing so far.
    pub fn disagreements(&self) -> u64 {
        self.disagreements
    }

    /// The standby is not vouched for (not warm, not running, the supervisor's state stale):
    /// nothing is judged, and once it is, the grace starts again.
    pub fn standby_not_vouched(&mut self) {
        self.grace = self.limits.resync_cycles;
        self.disagree = false;
    }

    /// A command of channel `ch` (0 or 1) has arrived; `theta`/`theta_dot` are the newest
    /// frame's knee and ankle angles and velocities, at which torques are compared.
    pub fn command(
        &mut self,
        ch: usize,
        cmd: &ActuatorCommand,
        theta: [f32; 2],
        theta_dot: [f32; 2],
    ) {
        let ch = ch.min(1);
        match self.last_seq[ch] {
            // An answer to an older frame (late): pairs, but says nothing about gaps.
            Some(last) if cmd.seq <= last => {}
            // A skipped frame, or the channel's first command: its history differs.
            Some(last) if cmd.seq > last + 1 => self.grace = self.limits.resync_cycles,
            None => self.grace = self.limits.resync_cycles,
            _ => {}
        }
        self.last_seq[ch] = Some(self.last_seq[ch].map_or(cmd.seq, |l| l.max(cmd.seq)));
        self.recent[ch][self.next[ch]] = Some(*cmd);
        self.next[ch] = (self.next[ch] + 1) % PAIR_DEPTH;
        let other = self.recent[1 - ch]
            .iter()
            .flatten()
            .find(|c| c.seq == cmd.seq)
            .copied();
        let Some(other) = other else { return };
        if self.compared_seq.is_some_and(|s| cmd.seq <= s) {
            return;
        }
        self.compared_seq = Some(cmd.seq);
        let differ = |a: &JointCommand, b: &JointCommand, th: f32, thd: f32| match (
            a.torque_at(th, thd),
            b.torque_at(th, thd),
        ) {
            // Equal non-finite torques agree (the gate refuses them as such); a NaN against a
            // number differs.
            (Some(x), Some(y)) => {
                let (same, close) = (
                    x.to_bits() == y.to_bits(),
                    (x - y).abs() <= self.limits.tol_nm,
                );
                !(same || close)
            }
            (None, None) => false,
            _ => true,
        };
        let d = differ(&cmd.knee, &other.knee, theta[0], theta_dot[0])
            || differ(&cmd.ankle, &other.ankle, theta[1], theta_dot[1]);
        if self.grace > 0 {
            self.grace -= 1;
            self.disagree = false;
        } else {
            self.disagree = d;
            self.disagreements += u64::from(d);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use osl_msgs::ch;

    fn frame(seq: u64, load: f32, knee_vel: f32) -> SensorFrame {
        let mut f = SensorFrame {
            seq,
            valid: valid::ALL_DEVICES,
            axial_load_n: load,
            ..Default::default()
        };
        f.channels[ch::KNEE_POS] = 0.2;
        f.channels[ch::KNEE_VEL] = knee_vel;
        f.channels[ch::LC_FZ] = load;
        // Noise, as every real sensor has.
        f.channels[ch::IMU_SHANK] = (seq as f32 * 0.37).sin();
        f
    }

    fn imp(seq: u64, pos: f32) -> ActuatorCommand {
        ActuatorCommand {
            seq,
            knee: JointCommand::impedance(pos, 0.0, 300.0, 5.0, 0.0),
            ankle: JointCommand::impedance(0.0, 0.0, 300.0, 5.0, 0.0),
            ..Default::default()
        }
    }

    #[test]
    fn constant_impedance_within_a_phase_is_not_frozen_but_ignoring_a_transition_is() {
        let mut d = FrozenDetector::new(10, 3, 120.0, 200.0);
        // 50 cycles of stance with a constant impedance command: legitimate.
        for s in 0..50 {
            assert!(!d.update(&frame(s, 800.0, 0.1), Some(&imp(s, 0.1))));
        }
        // The command changes 4 cycles before the load says the foot lifted off (the policy
        // has its own idea of toe-off): a working policy.
        for s in 50..54 {
            assert!(!d.update(&frame(s, 800.0, 0.1), Some(&imp(s, 0.9))));
        }
        for s in 54..120 {
            assert!(!d.update(&frame(s, 10.0, 0.1), Some(&imp(s, 0.9))));
        }
        // Heel strike, but the command stays: frozen once the 3 landing cycles have passed.
        let mut first = None;
        for s in 120..140 {
            if d.update(&frame(s, 800.0, 0.1), Some(&imp(s, 0.9))) && first.is_none() {
                first = Some(s);
            }
        }
        assert_eq!(first, Some(123));
    }

    /// A swing: lift-off at cycle 100, knee flexing at 3 rad/s until cycle 125, extending after.
    /// `cmd(s)` is the policy's knee target in cycle `s`; returns the first frozen cycle.
    fn swing(cmd: impl Fn(u64) -> f32) -> Option<u64> {
        let mut d = FrozenDetector::new(15, 3, 120.0, 200.0);
        for s in 0..100 {
            assert!(!d.update(&frame(s, 800.0, 0.0), Some(&imp(s, 0.1))));
        }
        (100..160).find(|&s| {
            let v = if s < 125 { 3.0 } else { -2.0 };
            d.update(&frame(s, 10.0, v), Some(&imp(s, cmd(s))))
        })
    }

    #[test]
    fn a_swing_flexion_command_held_past_the_flexion_peak_is_frozen() {
        // The impedance controller: flexion target from lift-off, extension at the peak.
        assert_eq!(swing(|s| if s < 125 { 1.1 } else { 0.05 }), None);
        // ... or extension on its flexion timer before the peak: also legitimate.
        assert_eq!(swing(|s| if s < 120 { 1.1 } else { 0.05 }), None);
        // Its flexion command frozen: caught 3 cycles after the peak, long before the landing.
        assert_eq!(swing(|_| 1.1), Some(128));
        // A flexion command taken up 10 cycles after this detector's lift-off (the policy's
        // own threshold) and then frozen: caught as well.
        assert_eq!(swing(|s| if s < 110 { 0.1 } else { 1.1 }), Some(128));
    }

    #[test]
    fn a_moving_target_that_stops_moving_is_frozen() {
        let mut d = FrozenDetector::new(15, 3, 120.0, 200.0);
        let traj = |s: u64, pos: f32| ActuatorCommand {
            seq: s,
            knee: JointCommand::impedance(pos, -1.5, 300.0, 5.0, 0.0),
            ankle: JointCommand::impedance(0.0, 0.0, 300.0, 5.0, 0.0),
            ..Default::default()
        };
        for s in 0..30 {
            let pos = 1.0 - 0.015 * s as f32;
            assert!(!d.update(&frame(s, 10.0, -1.5), Some(&traj(s, pos))));
        }
        let hits: Vec<bool> = (30..40)
            .map(|s| d.update(&frame(s, 10.0, -1.5), Some(&traj(s, 0.55))))
            .collect();
        assert_eq!(hits.iter().position(|h| *h), Some(3));
    }

    #[test]
    fn repeated_torque_is_frozen() {
        let mut d = FrozenDetector::new(15, 3, 120.0, 200.0);
        let t = |s: u64, tau: f32| ActuatorCommand {
            seq: s,
            knee: JointCommand::torque(tau),
            ankle: JointCommand::torque(tau),
            ..Default::default()
        };
        for s in 0..20 {
            assert!(!d.update(&frame(s, 800.0, 0.1), Some(&t(s, s as f32))));
        }
        let hits: Vec<bool> = (20..30)
            .map(|s| d.update(&frame(s, 800.0, 0.1), Some(&t(s, 7.5))))
            .collect();
        assert_eq!(hits.iter().position(|h| *h), Some(3));
    }

    fn limits() -> SensorLimits {
        SensorLimits {
            angle_rad: [(-0.2, 2.3), (-0.7, 0.6)],
            velocity_rad_s: 24.0,
            velocity_step_rad_s: 15.0,
            axial_load_n: (-800.0, 2000.0),
            axial_load_step_n: 500.0,
            stuck_cycles: 3,
            load_zero: None,
        }
    }

    #[test]
    fn sensor_faults_are_recognised() {
        let mut c = SensorCheck::new(limits());
        assert_eq!(c.judge(&frame(0, 700.0, 0.5)), Ok(()));
        let mut f = frame(1, 700.0, 0.5);
        f.valid &= !valid::KNEE_ENCODER;
        assert_eq!(c.judge(&f), Err(SensorFault::Dropout));
        let mut f = frame(2, 700.0, 0.5);
        f.channels[ch::ANKLE_VEL] = f32::NAN;
        assert_eq!(c.judge(&f), Err(SensorFault::NotFinite));
        assert_eq!(
            c.judge(&frame(3, 5000.0, 0.5)),
            Err(SensorFault::OutOfRange)
        );
        assert_eq!(c.judge(&frame(4, 700.0, 0.5)), Ok(()));
        assert_eq!(c.judge(&frame(5, 700.0, 20.0)), Err(SensorFault::Jump));
        // After an implausible frame, no jump is judged against it.
        assert_eq!(c.judge(&frame(6, 700.0, 0.6)), Ok(()));
        assert_eq!(c.judge(&frame(7, 1300.0, 0.5)), Err(SensorFault::Jump));
        assert_eq!(c.judge(&frame(8, 1300.0, 0.5)), Ok(()));
        // A fall of the load (tension peak) is no jump.
        assert_eq!(c.judge(&frame(9, 100.0, 0.5)), Ok(()));
        let stuck = frame(10, 100.0, 0.6);
        // The first copy of a frame plus 3 repeats.
        let got: Vec<_> = (0..5).map(|_| c.judge(&stuck)).collect();
        assert_eq!(got[..3], [Ok(()), Ok(()), Ok(())]);
        assert_eq!(got[3..], [Err(SensorFault::Stuck), Err(SensorFault::Stuck)]);
        assert_eq!(c.judge(&frame(11, 100.0, 0.6)), Ok(()));
    }

    /// One stride's axial loads, N: 60 loaded samples (350 N, so even an offset landing is no jump for
    /// `limits()`), then 40 off the ground reading the
    /// hanging foot (-20 N) with noise and a two-sample end-stop peak, all shifted by `offset`.
    fn stride(k: u64, loaded: f32, offset: f32) -> impl Iterator<Item = f32> {
        (0..100u64).map(move |i| {
            let noise = ((k * 100 + i) as f32 * 0.77).sin() * 8.0;
            let load = match i {
                0..60 => loaded,
                78 | 79 => -5000.0,
                _ => -20.0,
            };
            load + noise + offset
        })
    }

    fn zero_check() -> LoadZeroCheck {
        // An 80 kg user: swing below 25 % BW, loaded above 35 %, tolerance 8 %, two phases.
        LoadZeroCheck::new(LoadZeroLimits {
            unloaded_below_n: 196.0,
            loaded_above_n: 275.0,
            tol_n: 63.0,
            phases: 2,
        })
    }

    /// Strides at which the check first says the zero moved, per stride's offset.
    fn first_moved(z: &mut LoadZeroCheck, offsets: &[f32]) -> Vec<bool> {
        offsets
            .iter()
            .enumerate()
            .map(|(k, &o)| stride(k as u64, 700.0, o).fold(false, |_, x| z.update(x)))
            .collect()
    }

    #[test]
    fn a_moved_load_cell_zero_is_seen_off_the_ground_and_a_clean_walk_is_left_alone() {
        // Clean: 50 strides with end-stop peaks, never judged moved.
        let mut z = zero_check();
        assert!(first_moved(&mut z, &[0.0; 50]).iter().all(|m| !m));
        // +15 % BW (118 N) and -15 % BW in strides 3-7. A phase is judged when the foot lands
        // on the next stride, so the second off phase (stride 4's) latches at stride 5's landing,
        // and the clean phase of stride 8 clears it at stride 9's.
        for offset in [118.0, -118.0] {
            let mut z = zero_check();
            let mut offs = [0.0; 10];
            offs[3..8].fill(offset);
            let moved = first_moved(&mut z, &offs);
            assert_eq!(
                moved,
                [
                    false, false, false, false, false, true, true, true, true, false
                ],
                "offset {offset}"
            );
        }
        // Half the tolerance is no fault.
        let mut z = zero_check();
        assert!(first_moved(&mut z, &[30.0; 20]).iter().all(|m| !m));
        // A foot that stays unloaded (the user sits, the leg hangs) is judged every window.
        let mut z = zero_check();
        let hanging = |o: f32| std::iter::repeat_n(-20.0 + o, 3 * ZERO_WINDOW);
        assert!(!hanging(0.0).fold(false, |_, x| z.update(x)));
        assert!(hanging(118.0).fold(false, |_, x| z.update(x)));
        // A phase cut short (fewer than ZERO_MIN_SAMPLES more samples) neither clears nor latches.
        for x in std::iter::repeat_n(150.0, 5).chain(std::iter::repeat_n(700.0, 10)) {
            assert!(z.update(x));
        }
    }

    #[test]
    fn the_sensor_check_refuses_frames_once_the_zero_moved() {
        let mut c = SensorCheck::new(SensorLimits {
            load_zero: Some(LoadZeroLimits {
                unloaded_below_n: 196.0,
                loaded_above_n: 275.0,
                tol_n: 63.0,
                phases: 1,
            }),
            ..limits()
        });
        let mut seq = 0;
        let mut verdicts = Vec::new();
        for (k, offset) in [0.0, 118.0, 0.0, 0.0].into_iter().enumerate() {
            // 350 N of stance, so that even an offset landing is no jump for `limits()`.
            for load in stride(k as u64, 350.0, offset).map(|x| x.max(-700.0)) {
                // Vary the knee velocity a little so no jump is judged across the peaks.
                verdicts.push(c.judge(&frame(seq, load, 0.5)));
                seq += 1;
            }
        }
        // The end-stop peaks, clipped into the plausible range, pass like the rest of the clean
        // stride and of the offset stride until its swing is judged.
        assert!(verdicts[..200].iter().all(|v| v.is_ok()), "{verdicts:?}");
        // The offset stride's swing is judged when the foot lands on the third stride.
        assert_eq!(verdicts[200], Err(SensorFault::ZeroOffset));
        // The third stride's swing reads zero again: from the fourth's landing on, frames pass.
        assert!(
            verdicts[201..300]
                .iter()
                .all(|v| *v == Err(SensorFault::ZeroOffset))
        );
        assert!(
            verdicts[300..].iter().all(|v| v.is_ok()),
            "{:?}",
            &verdicts[300..]
        );
    }

    fn torque(seq: u64, knee_nm: f32) -> ActuatorCommand {
        ActuatorCommand {
            seq,
            knee: JointCommand::torque(knee_nm),
            ankle: JointCommand::torque(-knee_nm),
            ..Default::default()
        }
    }

    /// Equal channels are left alone; once past the grace, one channel's 0.3 Nm/kg bias (24 Nm
    /// on an 80 kg user) is a disagreement on every compared frame whichever channel answers
    /// first, and the verdict clears when they agree again. During the grace after a start or a
    /// skipped frame a difference is not judged, and one that outlasts it is.
    #[test]
    fn channels_that_stop_agreeing_are_seen_after_the_grace_and_not_before() {
        let limits = AgreementLimits {
            tol_nm: 1.0,
            resync_cycles: 20,
        };
        let th = ([0.3, 0.0], [0.0, 0.0]);
        let mut a = ChannelAgreement::new(limits);
        let tau = |s: u64| 10.0 * (s as f32 * 0.1).sin();
        let step = |a: &mut ChannelAgreement, s: u64, bias: f32, standby_first: bool| {
            let (live, standby) = (torque(s, tau(s) + bias), torque(s, tau(s)));
            if standby_first {
                a.command(1, &standby, th.0, th.1);
                a.command(0, &live, th.0, th.1);
            } else {
                a.command(0, &live, th.0, th.1);
                a.command(1, &standby, th.0, th.1);
            }
            a.disagree()
        };
        // Start: a difference within the grace is not judged.
        for s in 0..20 {
            assert!(!step(&mut a, s, 24.0, s % 2 == 0), "grace, seq {s}");
        }
        for s in 20..100 {
            assert!(!step(&mut a, s, 0.0, s % 3 == 0), "equal, seq {s}");
        }
        for s in 100..110 {
            assert!(step(&mut a, s, 24.0, s % 2 == 0), "biased live, seq {s}");
        }
        assert_eq!(a.disagreements(), 10);
        // Half the tolerance is agreement.
        assert!(!step(&mut a, 110, 0.5, false));
        // The standby's answer one cycle late still pairs with the live one's.
        a.command(0, &torque(111, 30.0), th.0, th.1);
        a.command(0, &torque(112, 30.0), th.0, th.1);
        a.command(1, &torque(111, 6.0), th.0, th.1);
        assert!(a.disagree(), "late pair compared");
        a.command(1, &torque(112, 30.0), th.0, th.1);
        assert!(!a.disagree());
        // The standby skips a frame: its history differs for a while, not judged...
        for s in 114..130 {
            assert!(!step(&mut a, s, 24.0, false), "resync, seq {s}");
        }
        // ...unless the difference outlasts the grace.
        let mut seen = false;
        for s in 130..140 {
            seen |= step(&mut a, s, 24.0, false);
        }
        assert!(seen, "a disagreement that outlasts the grace is judged");
        // Without a vouched standby nothing is judged, and the grace starts again.
        a.standby_not_vouched();
        assert!(!a.disagree());
        assert!(!step(&mut a, 140, 24.0, false));
    }
}
