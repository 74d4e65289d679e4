//! The closed loop in one process, faster than real time: the leg's own control cycle
//! (`osl_cycle::ControlCycle::step`, the function osl-hwio runs) on the simulated leg, with the
//! policy (`osl-policy`) called in-process as its exchange. What is left out is only the
//! transport (iceoryx2) and the clock: every frame gets its command on time and the supervisor
//! is taken as ACTIVE unless the caller says otherwise ([`ClosedLoop::set_armed`],
//! [`SafeEpisodes`]), so a run here shows what the policy does, and the real-time multi-process
//! run (`osl-supervisor`) shows what the deployment adds.

use std::ops::RangeInclusive;
use std::path::Path;
use std::time::Instant;

use osl_backends::SimBackend;
use osl_config::{Policy, RtConfig};
use osl_control::gate::Verdict;
use osl_cycle::rearm::Rearm;
use osl_cycle::{Answer, Backend, ControlCycle, CycleCounts, CycleIo, Decision};
use osl_msgs::{ActuatorCommand, Estimate, Mode, SensorFrame, SystemState, verdict};
use osl_policy::ControlPolicy;
use osl_sim::{SimStats, Simulator};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One control cycle as the evaluation needs it.
#[derive(Debug, Clone, Copy)]
pub struct Tick {
    /// Simulated time, s.
    pub t_s: f32,
    /// The simulator's truth mode.
    pub mode: Mode,
    /// The prosthetic foot is loaded (truth).
    pub stance: bool,
    /// Knee and ankle angle, rad (truth).
    pub angles_rad: [f32; 2],
    /// Knee and ankle torque the actuators applied, Nm.
    pub tau_nm: [f32; 2],
    /// The gate's verdict on the policy's command.
    pub verdict: Verdict,
    /// The shadow policy's predictions for this frame (NaN without a shadow).
    pub shadow: ShadowTick,
    /// The running policy's own stance-torque estimate, knee and ankle, Nm/kg (NaN for a policy
    /// without one, such as the impedance demonstrator).
    pub predicted_tau_nm_per_kg: [f32; 2],
    /// Falls so far in the run.
    pub falls: u32,
}

/// What a policy run in shadow mode (stepped on every frame, its commands discarded) predicted.
#[derive(Debug, Clone, Copy)]
pub struct ShadowTick {
    /// Stance torque the card's lead ahead, knee and ankle, Nm/kg.
    pub stance_tau_nm_per_kg: [f32; 2],
    /// Swing position +10 ms, knee and ankle, rad.
    pub swing_10ms_rad: [f32; 2],
    /// Swing position +100 ms, knee and ankle, rad.
    pub swing_100ms_rad: [f32; 2],
    /// Torque the shadow's command would have applied at the joint state this cycle ended in
    /// (knee, ankle, Nm, after the actuators' clamp): what the shadow would have done in the
    /// state the running policy led to (on-policy labels for retraining).
    pub tau_at_state_nm: [f32; 2],
}

impl ShadowTick {
    /// A cycle without a shadow policy: every value NaN.
    pub const NONE: ShadowTick = ShadowTick {
        stance_tau_nm_per_kg: [f32::NAN; 2],
        swing_10ms_rad: [f32::NAN; 2],
        swing_100ms_rad: [f32::NAN; 2],
        tau_at_state_nm: [f32::NAN; 2],
    };
}

/// What the gate did over a run: the control cycle's own counts.
pub type GateCounts = CycleCounts;

/// A finished in-process run.
pub struct OfflineRun {
    /// The policy that ran.
    pub policy: Policy,
    /// Every cycle.
    pub ticks: Vec<Tick>,
    /// The simulator's statistics (strides, falls).
    pub stats: SimStats,
    /// The simulated user's gait scorecard of the run (docs/judge.md).
    pub scorecard: osl_sim::Scorecard,
    /// The gate's counts.
    pub gate: GateCounts,
    /// Body mass of the simulated user, kg.
    pub mass_kg: f32,
    /// Wall-clock time of the run, s.
    pub wall_s: f64,
    /// Every sensor frame's 28 channels (card order), when the run was asked to keep them.
    pub frames: Vec<[f32; osl_msgs::N_CHANNELS]>,
}

/// Runs `policy` on the simulated circuit of `cfg` for `seconds` of simulated time, with
/// `shadow` (if any) stepped on the same frames and only its predictions kept. `progress` gets
/// the fraction done about once per simulated second.
pub fn run(
    cfg: &RtConfig,
    config_file: &Path,
    policy: Policy,
    shadow: Option<Policy>,
    seconds: f64,
    progress: impl FnMut(f64),
) -> anyhow::Result<OfflineRun> {
    let opts = RunOptions {
        policy,
        shadow,
        seconds,
        keep_frames: false,
    };
    run_on(
        cfg,
        config_file,
        SimBackend::from_config(cfg)?,
        opts,
        progress,
    )
}

/// `cfg` for simulating `s`: `[user]` holds the subject's mass and height (the law, the gate and
/// the sensor checks scale with them).
pub fn config_for(cfg: &RtConfig, s: &osl_sim::SubjectParams) -> RtConfig {
    let mut c = cfg.clone();
    c.user.body_mass_kg = f64::from(s.mass_kg);
    c.user.height_m = f64::from(s.height_m);
    c
}

/// What [`run_on`] runs and keeps.
#[derive(Debug, Clone, Copy)]
pub struct RunOptions {
    /// The policy whose commands drive the leg.
    pub policy: Policy,
    /// A policy stepped on the same frames whose commands are discarded.
    pub shadow: Option<Policy>,
    /// Simulated seconds.
    pub seconds: f64,
    /// Keep every frame's channels in [`OfflineRun::frames`] (for attribution and ablations).
    pub keep_frames: bool,
}

/// The policy side of the in-process cycle: the running policy answers every frame at once
/// (the shadow, if any, is stepped on the same frame and its command discarded).
struct InProcessIo {
    policy: Box<dyn ControlPolicy>,
    shadow: Option<Box<dyn ControlPolicy>>,
    cmd: ActuatorCommand,
    est: Estimate,
    shadow_cmd: ActuatorCommand,
    shadow_est: Estimate,
    period_ns: u64,
    armed: bool,
    next_stamp_ns: Option<u64>,
    /// How a recording says hwio saw the next cycle's answer (see [`ClosedLoop::replay_next`]).
    next_seen: Option<Seen>,
    /// The last few commands by frame seq (a recorded late answer judges an older one).
    recent: [(u64, Option<ActuatorCommand>); RECENT],
}

/// Commands kept for [`Seen::OtherFrame`]; a command older than this is taken as missing.
const RECENT: usize = 8;

/// What hwio saw of one cycle's answer, as its trace recorded it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Seen {
    /// The command for the frame, before the deadline.
    OnTime,
    /// The command for the frame, after the deadline.
    Late,
    /// No command at all.
    Missing,
    /// The newest command seen answers an earlier frame, seen before the deadline or not.
    OtherFrame {
        /// That frame's seq.
        seq: u64,
        /// Seen after the deadline.
        late: bool,
    },
}

impl Seen {
    /// From a recorded cycle trace's `verdict` and `cmd_seq`, for the frame `seq`.
    pub fn from_trace(seq: u64, verdict_code: u8, cmd_seq: u64) -> Seen {
        if cmd_seq == u64::MAX {
            Seen::Missing
        } else if cmd_seq != seq {
            Seen::OtherFrame {
                seq: cmd_seq,
                late: verdict_code == verdict::LATE,
            }
        } else if verdict_code == verdict::LATE {
            Seen::Late
        } else {
            Seen::OnTime
        }
    }
}

impl CycleIo for InProcessIo {
    fn stamp_ns(&mut self, seq: u64) -> u64 {
        self.next_stamp_ns.take().unwrap_or(seq * self.period_ns)
    }

    fn exchange(&mut self, frame: &SensorFrame) -> Answer {
        self.est.stance_tau_nm_per_kg = [f32::NAN; 2];
        let usable = self.policy.step(frame, &mut self.cmd, &mut self.est);
        if let Some(s) = self.shadow.as_mut() {
            s.step(frame, &mut self.shadow_cmd, &mut self.shadow_est);
        }
        self.cmd.seq = frame.seq;
        let own = usable.then_some(self.cmd);
        self.recent[(frame.seq as usize) % RECENT] = (frame.seq, own);
        let (cmd, on_time) = match self.next_seen.take().unwrap_or(Seen::OnTime) {
            Seen::OnTime => (own, true),
            Seen::Late => (own, false),
            Seen::Missing => (None, false),
            Seen::OtherFrame { seq, late } => {
                let (at, c) = self.recent[(seq as usize) % RECENT];
                ((at == seq).then_some(c).flatten(), !late)
            }
        };
        Answer {
            cmd,
            on_time,
            armed: self.armed,
            supervisor: if self.armed {
                SystemState::Active
            } else {
                SystemState::Safe
            },
            // One channel in-process: nothing to compare it with.
            disagree: false,
        }
    }
}

/// The loop one cycle at a time: the leg's control cycle on a backend (the simulated leg unless
/// said otherwise: any [`Backend`], a recording's frames included), the running policy and an
/// optional shadow policy.
pub struct ClosedLoop<B: Backend = SimBackend> {
    backend: B,
    cycle: ControlCycle,
    io: InProcessIo,
    frame: SensorFrame,
    last: Option<Decision>,
}

impl<B: Backend> ClosedLoop<B> {
    /// The loop on `backend` with the control cycle of `cfg` (whose `[user]` must be the
    /// simulated person's), driven by `policy`, with `shadow` stepped on the same frames.
    pub fn new(
        cfg: &RtConfig,
        backend: B,
        policy: Box<dyn ControlPolicy>,
        shadow: Option<Box<dyn ControlPolicy>>,
    ) -> Self {
        ClosedLoop {
            backend,
            cycle: ControlCycle::from_config(cfg),
            io: InProcessIo {
                policy,
                shadow,
                cmd: ActuatorCommand::default(),
                est: Estimate::default(),
                shadow_cmd: ActuatorCommand::default(),
                shadow_est: Estimate::default(),
                period_ns: cfg.period_ns(),
                armed: true,
                next_stamp_ns: None,
                next_seen: None,
                recent: [(u64::MAX, None); RECENT],
            },
            frame: SensorFrame::default(),
            last: None,
        }
    }

    /// Whether the gate may apply policy commands from the next cycle on: what a fresh ACTIVE
    /// supervisor state means to hwio (false: STANDBY, SAFE or FAULT, so the safe law runs while
    /// the policy keeps stepping on every frame, as osl-infer does). Armed from the start.
    pub fn set_armed(&mut self, armed: bool) {
        self.io.armed = armed;
    }

    /// Stamps the next cycle's frame with `t_mono_ns` instead of `seq` periods: a recorded
    /// session's clock, for the policies and phase machines that time their states by the
    /// frames' stamps (a real-time run's stamps jitter around the 10 ms grid).
    pub fn stamp_next(&mut self, t_mono_ns: u64) {
        self.io.next_stamp_ns = Some(t_mono_ns);
    }

    /// Answers the next cycle as hwio saw it in a recording (`Seen::from_trace`): a deadline
    /// the real stack missed is missed here too, so the world follows the recording through
    /// it. The policy steps on the frame either way, as osl-infer does. Otherwise every answer
    /// is on time.
    pub fn replay_next(&mut self, seen: Seen) {
        self.io.next_seen = Some(seen);
    }

    /// Replaces the running policy by `policy` from the next cycle on (an inference process
    /// restarted after a crash: its models start without history).
    pub fn replace_policy(&mut self, policy: Box<dyn ControlPolicy>) {
        self.io.policy = policy;
    }

    /// Runs one control cycle (sense, both policies, gate, actuate for one period) and returns
    /// its decision.
    pub fn decide(&mut self) -> Decision {
        let d = self
            .cycle
            .step(&mut self.backend, &mut self.frame, &mut self.io);
        self.last = Some(d);
        d
    }

    /// The decision of the last cycle (None before the first).
    pub fn decision(&self) -> Option<&Decision> {
        self.last.as_ref()
    }

    /// The sensor frame the last cycle answered.
    pub fn frame(&self) -> &SensorFrame {
        &self.frame
    }

    /// The backend as the next cycle will find it (clone a simulated one to fork the world for
    /// a counterfactual rollout).
    pub fn backend(&self) -> &B {
        &self.backend
    }

    /// Sequence number of the next cycle (its frame's `seq`; its time stamp is `seq` periods).
    pub fn next_seq(&self) -> u64 {
        self.cycle.counts().cycles
    }

    /// What the gate did so far.
    pub fn counts(&self) -> GateCounts {
        *self.cycle.counts()
    }
}

impl ClosedLoop<SimBackend> {
    /// Runs one control cycle on the simulated leg: [`decide`](Self::decide), then what the
    /// evaluation reads of the simulator.
    pub fn step(&mut self) -> Tick {
        let out = self.decide().out;
        let sim = self.backend.simulator();
        let js = sim.joint_state();
        let io = &self.io;
        let shadow = match io.shadow {
            Some(_) => {
                let h = &io.shadow_est.swing_horizon_rad;
                let lim = sim.config().torque_limit_nm;
                let at = |c: &osl_msgs::JointCommand, q: f32, qd: f32, lim: f32| {
                    c.torque_at(q, qd)
                        .filter(|t| t.is_finite())
                        .map_or(0.0, |t| t.clamp(-lim.abs(), lim.abs()))
                };
                ShadowTick {
                    stance_tau_nm_per_kg: io.shadow_est.stance_tau_nm_per_kg,
                    swing_10ms_rad: h[0],
                    swing_100ms_rad: h[9],
                    tau_at_state_nm: [
                        at(&io.shadow_cmd.knee, js[0], js[1], lim[0]),
                        at(&io.shadow_cmd.ankle, js[2], js[3], lim[1]),
                    ],
                }
            }
            None => ShadowTick::NONE,
        };
        Tick {
            t_s: sim.time_s() as f32,
            mode: sim.mode(),
            stance: sim.in_stance(),
            angles_rad: [js[0], js[2]],
            tau_nm: sim.applied_torque_nm(),
            verdict: out.verdict,
            shadow,
            predicted_tau_nm_per_kg: io.est.stance_tau_nm_per_kg,
            falls: sim.stats().falls,
        }
    }

    /// The simulator (truth, statistics).
    pub fn simulator(&self) -> &Simulator {
        self.backend.simulator()
    }
}

/// Runs the loop on `backend` (any simulated user and circuit) with the gate, sensor check,
/// frozen-command detector and policies of `cfg`.
pub fn run_on(
    cfg: &RtConfig,
    config_file: &Path,
    backend: SimBackend,
    opts: RunOptions,
    mut progress: impl FnMut(f64),
) -> anyhow::Result<OfflineRun> {
    let RunOptions {
        policy,
        shadow,
        seconds,
        keep_frames,
    } = opts;
    let pol = osl_policy::make_policy(cfg, config_file, policy)?;
    let shadow = shadow
        .map(|p| osl_policy::make_policy(cfg, config_file, p))
        .transpose()?;
    let mut lp = ClosedLoop::new(cfg, backend, pol, shadow);
    let period_s = cfg.period_ns() as f64 * 1e-9;
    let n = (seconds / period_s).round() as u64;
    let per_second = (1.0 / period_s).round().max(1.0) as u64;
    let mut ticks = Vec::with_capacity(n as usize);
    let mut frames = Vec::with_capacity(if keep_frames { n as usize } else { 0 });
    let t0 = Instant::now();
    for seq in 0..n {
        ticks.push(lp.step());
        if keep_frames {
            frames.push(lp.frame().channels);
        }
        if seq % per_second == 0 {
            progress(seq as f64 / n as f64);
        }
    }
    progress(1.0);
    let sim = lp.simulator();
    Ok(OfflineRun {
        policy,
        ticks,
        stats: sim.stats(),
        scorecard: *sim.scorecard(),
        gate: lp.counts(),
        mass_kg: sim.subject().mass_kg,
        wall_s: t0.elapsed().as_secs_f64(),
        frames,
    })
}

/// SAFE episodes forced on a [`ClosedLoop`], as the supervisor produces them: at random points
/// the policy's commands go missing for a while (the supervisor latches SAFE on the first miss),
/// the safe law drives the leg while the policy keeps stepping on every frame (as osl-infer
/// does), and the system is re-armed when the supervisor's own [`Rearm`] rule, fed the traces
/// hwio would publish, allows it. What the policy meets after a re-arm is a history it did not
/// make: the test of whether it can take the leg back.
pub struct SafeEpisodes {
    rng: ChaCha8Rng,
    gap: RangeInclusive<u64>,
    len: RangeInclusive<u64>,
    rearm: Rearm,
    period_ns: u64,
    next_start: u64,
    misses_end: u64,
    safe: bool,
    /// Episodes started so far.
    pub episodes: u32,
    /// Re-arms so far.
    pub rearms: u32,
    /// Cycles spent SAFE.
    pub safe_cycles: u64,
    /// Sequence number of the last re-arm.
    pub last_rearm: Option<u64>,
}

impl SafeEpisodes {
    /// Episodes for the loop of `cfg` (its `[supervisor]` re-arm rule, `[phase]` stance entry
    /// and `[user]` mass): the first starts after a gap drawn from `gap` (cycles), and each next
    /// one a gap after the previous re-arm; each has a miss burst of a length drawn from `len`
    /// (cycles). Deterministic in `seed`.
    pub fn new(
        cfg: &RtConfig,
        seed: u64,
        gap: RangeInclusive<u64>,
        len: RangeInclusive<u64>,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let next_start = rng.random_range(gap.clone());
        SafeEpisodes {
            rng,
            gap,
            len,
            rearm: Rearm::from_config(cfg),
            period_ns: cfg.period_ns(),
            next_start,
            misses_end: 0,
            safe: false,
            episodes: 0,
            rearms: 0,
            safe_cycles: 0,
            last_rearm: None,
        }
    }

    /// True while the supervisor is SAFE.
    pub fn is_safe(&self) -> bool {
        self.safe
    }

    /// One cycle of `lp` under the episodes; the flag is true on the cycle the miss burst ended
    /// (where a crashed inference process would be back: the caller may replace the policy).
    pub fn step(&mut self, lp: &mut ClosedLoop) -> (Tick, bool) {
        let seq = lp.next_seq();
        if !self.safe && seq >= self.next_start {
            self.safe = true;
            self.misses_end = seq + self.rng.random_range(self.len.clone());
            self.rearm.reset();
            self.episodes += 1;
        }
        let burst_ended = self.safe && seq == self.misses_end;
        lp.set_armed(!self.safe);
        let tick = lp.step();
        self.safe_cycles += u64::from(self.safe);
        // The trace hwio would publish, with the commands the burst withholds reported missing.
        if let Some(d) = lp.decision() {
            let mut trace = d.trace(lp.frame(), seq * self.period_ns, 0, false);
            if seq < self.misses_end {
                trace.verdict = verdict::MISSING;
            }
            self.rearm.feed(&trace);
        }
        if self.safe && seq >= self.misses_end && self.rearm.ready(true) {
            self.safe = false;
            self.rearms += 1;
            self.last_rearm = Some(seq);
            self.next_start = seq + self.rng.random_range(self.gap.clone());
        }
        (tick, burst_ended)
    }
}
