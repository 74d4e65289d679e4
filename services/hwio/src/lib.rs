//! The hwio process: the transport around the leg's control cycle. Each period it wakes on the
//! absolute clock and runs `osl_cycle::ControlCycle::step` with [`BusIo`] as its exchange
//! (publish the frame, wait for the command of the live or standby channel, read the
//! supervisor's state), then accounts, publishes the cycle trace and the status. The decision
//! itself is osl-cycle's, the same function the in-process loop runs (docs/architecture.md §2).

use std::path::Path;

use anyhow::{Context, bail};
use osl_config::{ProcessRole, RtConfig, WaitCfg};
use osl_control::gate::Verdict;
use osl_control::plausibility::ChannelAgreement;
use osl_cycle::{Answer, ControlCycle, CycleIo, Decision};
use osl_ipc::{Bus, PollWindow, Publisher, Subscriber, WaitStats, topic};
use osl_msgs::{
    ActuatorCommand, CycleTrace, JudgeCard, RunState, SensorFrame, ServiceKind, SupervisorState,
    SystemState,
};
use osl_rt::{Histogram, PeriodicClock, now_ns};
use osl_svc::{CommonArgs, CpuClock, CpuUse, Percentiles, StatusReporter, WaitReport};
use serde::Serialize;

pub use osl_cycle::Backend;

pub mod can_backend;
pub mod dephy_backend;
#[cfg(feature = "sim")]
pub mod fault_hooks;
pub mod i2c_sensors;

/// Which sensors and actuators hwio talks to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendKind {
    /// The in-process simulator (default; needs the `sim` feature).
    Sim,
    /// Sensor frames of an MCAP recording (`--backend replay FILE`; needs the `replay` feature).
    Replay,
    /// The real leg: AK actuators on SocketCAN, encoders, load cell and IMUs on Linux I²C (`[hw]`).
    Can,
    /// The paper's leg: Dephy ActPacks through the vendor's library (`[hw.dephy]`), encoders,
    /// load cell and IMUs on Linux I²C.
    Dephy,
}

/// Counters of one hwio run (reported on exit): the control cycle's counts under the report's
/// names, and what only the transport knows.
#[derive(Debug, Default, Clone, Serialize)]
pub struct HwioCounters {
    /// Cycles executed since start.
    pub cycles_total: u64,
    /// Cycles executed while the supervisor allowed policy commands.
    pub cycles_active: u64,
    /// Active cycles without a fresh command by the deadline (missing, for another frame, or late).
    pub deadline_misses: u64,
    /// Active cycles whose command was refused for its content (not finite, unknown mode, beyond
    /// the limits, frozen, the live and standby channels disagreeing).
    pub invalid_commands: u64,
    /// Cycles whose sensor frame was implausible (safe law on the last good state).
    pub sensor_faults: u64,
    /// Fault-injection requests acted on (always 0 unless `[faults] enabled`).
    pub faults_injected: u64,
    /// Switches from a policy command to the safe law while active.
    pub safe_entries: u64,
    /// Cycles on which the joint-state guard replaced a command (a joint past its angle range
    /// or over its velocity limit, being pushed further), whatever the command's source.
    pub joint_limited_cycles: u64,
    /// Active cycles the live inference channel missed and its hot standby answered (its
    /// command for the same frame was judged instead; no safe law).
    pub standby_commands: u64,
    /// Clock deadlines skipped because a cycle overran.
    pub overruns: u64,
    /// The first deadline misses (up to 16), to tell start-up from steady state and a late
    /// policy from a preempted hwio.
    pub first_misses: MissLog,
}

/// The first few deadline misses (fixed size: no allocation): when they happened and what the
/// command's own time stamp says, to tell a late policy from a preempted hwio.
#[derive(Debug, Default, Clone, Copy)]
pub struct MissLog {
    at: [MissRecord; 16],
    n: usize,
}

/// One deadline miss.
#[derive(Debug, Default, Clone, Copy, Serialize)]
pub struct MissRecord {
    /// Active-cycle index.
    pub cycle: u64,
    /// "missing", "wrong_seq" or "late".
    pub kind: &'static str,
    /// Frame published → the newest command's publication (sender's time stamp), µs; -1 if none.
    pub sent_after_us: f64,
    /// Frame published → hwio saw that command (or gave up), µs.
    pub seen_after_us: f64,
}

impl MissLog {
    fn push(&mut self, r: MissRecord) {
        if self.n < self.at.len() {
            self.at[self.n] = r;
            self.n += 1;
        }
    }

    /// The recorded misses.
    pub fn as_slice(&self) -> &[MissRecord] {
        &self.at[..self.n]
    }
}

impl Serialize for MissLog {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.as_slice().serialize(s)
    }
}

/// Exit report of osl-hwio.
#[derive(Debug, Serialize)]
pub struct HwioReport {
    /// Report schema.
    pub schema: &'static str,
    /// Process id.
    pub pid: u32,
    /// Counters.
    pub counters: HwioCounters,
    /// Frame published → command accepted, µs (active cycles with an applied command).
    pub latency_us: Percentiles,
    /// Wake-up lateness against the absolute schedule, µs.
    pub tick_lateness_us: Percentiles,
    /// Whether the requested number of active cycles was completed.
    pub completed: bool,
    /// Backend report (simulator statistics).
    pub backend: serde_json::Value,
    /// How it waited for commands and what polling cost.
    pub wait: WaitReport,
    /// CPU used since set-up.
    pub cpu: CpuUse,
}

/// The frame's way out and the command's way back: hwio's side of [`CycleIo`].
pub struct BusIo {
    frames: Publisher<SensorFrame>,
    /// Command channels 0 and 1 (the hot standby's); both notify on channel 0's event.
    commands: [Subscriber<ActuatorCommand>; 2],
    supervisor: Subscriber<SupervisorState>,
    #[cfg(feature = "sim")]
    hooks: Option<fault_hooks::SensorHooks>,
    /// How long after publishing a frame its command may come (the backend's say on the deadline).
    wait_ns: u64,
    /// Fraction of the wait after which the standby's command stands in for a silent live channel.
    failover_frac: f64,
    sup_timeout_ns: u64,
    sup_state: SystemState,
    sup_seen_ns: u64,
    /// The channel whose commands count, and whether the other one may stand in.
    live_channel: usize,
    standby_ok: bool,
    /// The live channel missed the previous cycle and the standby answered it: take the
    /// standby's command as soon as it is there instead of waiting for the failover point.
    live_missed: bool,
    /// Agreement of the two channels' commands (None: `standby_agreement_tol_nm` is 0).
    agreement: Option<ChannelAgreement>,
    /// This cycle: when it started (the hooks' clock), when its frame went out, when hwio took
    /// the command, and where the command came from.
    t0: u64,
    sent_ns: u64,
    seen_ns: u64,
    channel: usize,
    standby_used: bool,
    /// How hwio waits for the command (`[[process]].wait` of the hwio entry), the latest live
    /// answers' delays after the frame (the poll window's place), and what waiting cost.
    wait: WaitCfg,
    answer_delays: [u64; 16],
    answers: usize,
    wait_stats: WaitStats,
}

impl BusIo {
    /// When the live command is expected: the quickest of the latest live answers after the
    /// frame (a late answer does not move the window later; a slower policy does within 16
    /// cycles). Before any answer: at once.
    fn expected_answer_ns(&self) -> u64 {
        let n = self.answers.min(self.answer_delays.len());
        self.sent_ns + self.answer_delays[..n].iter().copied().min().unwrap_or(0)
    }

    /// Waits for either channel's next command until `until`, as `[[process]].wait` says.
    fn wait_for_command(&mut self, until: u64) -> Result<osl_ipc::Wake, osl_ipc::IpcError> {
        let live = self.live_channel;
        match self.wait {
            WaitCfg::Event => self.commands[live].wait_until(until),
            WaitCfg::Poll {
                lead_us, window_us, ..
            } => {
                let w = PollWindow::around(
                    self.expected_answer_ns(),
                    u64::from(lead_us) * 1000,
                    u64::from(window_us) * 1000,
                );
                let cmds = &self.commands;
                // A peek that fails ends the poll; the drain reports nothing either way.
                let ready = || cmds.iter().any(|c| c.has_samples().unwrap_or(true));
                cmds[live].wait_scheduled(w, until, ready, &mut self.wait_stats)
            }
        }
    }

    /// Takes every command of channel `other`: each goes to the agreement check, and the one for
    /// `seq` becomes `standby` when the supervisor vouches for that channel. Drained even when
    /// it may not stand in, so a promoted channel starts fresh.
    fn drain_standby(
        &mut self,
        other: usize,
        seq: u64,
        standby: &mut Option<ActuatorCommand>,
        state: ([f32; 2], [f32; 2]),
    ) {
        while let Ok(Some(c)) = self.commands[other].try_recv() {
            if let Some(a) = self.agreement.as_mut() {
                a.command(other, &c, state.0, state.1);
            }
            if c.seq == seq && self.standby_ok {
                *standby = Some(c);
            }
        }
    }

    /// True when the latest supervisor state is ACTIVE and fresh.
    fn armed(&mut self, now: u64) -> bool {
        if let Ok((Some(s), _)) = self.supervisor.latest() {
            self.sup_state = SystemState::from_u8(s.state);
            self.sup_seen_ns = now;
            self.live_channel = usize::from(s.live_channel.min(1));
            self.standby_ok = s.standby_ok == 1;
        }
        let fresh = now.saturating_sub(self.sup_seen_ns) < self.sup_timeout_ns;
        if !fresh {
            // Whatever the supervisor said about the standby is as stale as the rest.
            self.standby_ok = false;
        }
        self.sup_state == SystemState::Active && fresh
    }

    /// Waits for the command answering `seq` until `deadline`. Returns the live channel's
    /// command for `seq`; failing that, from `failover_at` on (at once if the live channel missed
    /// the last cycle), the hot standby's command for `seq`, when the supervisor vouches for it;
    /// otherwise the live channel's newest command (a late answer), with the channel it came from
    /// and whether it is the standby's.
    fn await_command(
        &mut self,
        frame: &SensorFrame,
        failover_at: u64,
        deadline: u64,
    ) -> Option<(ActuatorCommand, usize, bool)> {
        let seq = frame.seq;
        let (live, other) = (self.live_channel, 1 - self.live_channel);
        let state = (
            [frame.knee_pos(), frame.ankle_pos()],
            [frame.knee_vel(), frame.ankle_vel()],
        );
        let mut newest: Option<ActuatorCommand> = None;
        let mut standby: Option<ActuatorCommand> = None;
        loop {
            // Drain: only a command for this frame counts; older ones are late answers.
            while let Ok(Some(c)) = self.commands[live].try_recv() {
                newest = Some(c);
                if let Some(a) = self.agreement.as_mut() {
                    a.command(live, &c, state.0, state.1);
                }
                if c.seq == seq {
                    self.live_missed = false;
                    let slot = self.answers % self.answer_delays.len();
                    self.answer_delays[slot] = now_ns().saturating_sub(self.sent_ns);
                    self.answers += 1;
                    // The standby's answers so far, for the agreement (and a fresh promotion).
                    self.drain_standby(other, seq, &mut standby, state);
                    return Some((c, live, false));
                }
            }
            self.drain_standby(other, seq, &mut standby, state);
            let now = now_ns();
            if let Some(c) = standby
                && (now >= failover_at || self.live_missed)
            {
                self.live_missed = true;
                return Some((c, other, true));
            }
            if now >= deadline {
                return newest.map(|c| (c, live, false));
            }
            let until = if standby.is_some() {
                failover_at
            } else {
                deadline
            };
            // Both channels notify the same event, so this wakes for either.
            match self.wait_for_command(until) {
                Ok(_) => continue,
                Err(_) => return newest.map(|c| (c, live, false)),
            }
        }
    }
}

impl CycleIo for BusIo {
    #[cfg(feature = "sim")]
    fn tamper(&mut self, frame: &mut SensorFrame) -> u8 {
        let t0 = self.t0;
        self.hooks
            .as_mut()
            .map_or(0, |h| u8::from(h.apply(frame, t0)))
    }

    fn stamp_ns(&mut self, _seq: u64) -> u64 {
        self.sent_ns = now_ns();
        self.sent_ns
    }

    fn exchange(&mut self, frame: &SensorFrame) -> Answer {
        // A failed send only means nobody listens; the gate still keeps the leg safe.
        let _ = self.frames.send(frame);
        let deadline = self.sent_ns + self.wait_ns;
        // A healthy live channel answers in well under a millisecond; at the failover point the
        // standby's command, already there, is still applied before the deadline.
        let failover_at = self.sent_ns + (self.wait_ns as f64 * self.failover_frac) as u64;
        if !self.standby_ok
            && let Some(a) = self.agreement.as_mut()
        {
            a.standby_not_vouched();
        }
        let answer = self.await_command(frame, failover_at, deadline);
        (self.channel, self.standby_used) = answer.map_or((0, false), |(_, ch, s)| (ch, s));
        self.seen_ns = now_ns();
        // Judged by when hwio saw it, not by the sender's time stamp: the sender is untrusted, and
        // a command seen late (even because hwio itself was preempted) acts on a stale frame.
        let on_time = self.seen_ns <= deadline;
        let armed = self.armed(self.seen_ns);
        Answer {
            cmd: answer.map(|(c, _, _)| c),
            on_time,
            armed,
            supervisor: self.sup_state,
            disagree: self
                .agreement
                .as_ref()
                .is_some_and(ChannelAgreement::disagree),
        }
    }
}

/// hwio's ports, control cycle, clock and statistics.
pub struct Hwio<B: Backend> {
    _bus: Bus,
    io: BusIo,
    trace_pub: Publisher<CycleTrace>,
    /// The simulator's gait judge (a backend with one only).
    judge_pub: Option<Publisher<JudgeCard>>,
    status: StatusReporter,
    backend: B,
    cycle: ControlCycle,
    clock: PeriodicClock,
    status_every: u64,
    frame: SensorFrame,
    playing: bool,
    hold_ticks: u64,
    /// Armed cycles the hot standby answered.
    standby_commands: u64,
    first_misses: MissLog,
    latency: Histogram,
    lateness: Histogram,
    cpu: CpuClock,
}

/// What one cycle did (for tests and the main loop).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleOutcome {
    /// Seq of the frame published.
    pub seq: u64,
    /// Gate verdict.
    pub verdict: Verdict,
    /// The supervisor allowed policy commands.
    pub armed: bool,
}

impl<B: Backend> Hwio<B> {
    /// Creates the ports on stack `prefix` and reports Starting. Refuses `[faults] enabled` on a
    /// backend that is not simulated (the config loader refuses it too: two independent checks),
    /// and in a build without the fault hooks.
    pub fn new(cfg: &RtConfig, prefix: &str, backend: B) -> anyhow::Result<Self> {
        if cfg.faults.enabled && !backend.is_simulated() {
            bail!(
                "[faults] enabled = true with a hardware backend: fault hooks exist only for the \
                 simulator"
            );
        }
        let bus = Bus::open(prefix, "osl-hwio")?;
        let [a, b] = &topic::COMMANDS;
        let n = |b: u32| b as usize;
        #[cfg(feature = "sim")]
        let hooks = if cfg.faults.enabled {
            tracing::warn!("fault-injection hooks enabled (simulator)");
            Some(fault_hooks::SensorHooks::open(
                &bus,
                cfg.user.body_mass_kg as f32,
            )?)
        } else {
            None
        };
        #[cfg(not(feature = "sim"))]
        if cfg.faults.enabled {
            bail!("[faults] enabled = true: this osl-hwio is built without the fault hooks");
        }
        let io = BusIo {
            frames: bus.publisher::<SensorFrame>(&topic::SENSOR_FRAME)?,
            commands: [
                bus.subscriber_with_buffer::<ActuatorCommand>(a, n(cfg.ipc.command_buffer))?,
                bus.subscriber_with_buffer::<ActuatorCommand>(b, n(cfg.ipc.command_buffer))?,
            ],
            supervisor: bus.subscriber_with_buffer::<SupervisorState>(
                &topic::SUPERVISOR_STATE,
                n(cfg.ipc.state_buffer),
            )?,
            #[cfg(feature = "sim")]
            hooks,
            wait_ns: backend.command_wait_ns(cfg.command_deadline_ns()),
            failover_frac: cfg.system.standby_failover_frac,
            sup_timeout_ns: (cfg.system.supervisor_state_timeout_ms * 1e6) as u64,
            sup_state: SystemState::Standby,
            sup_seen_ns: 0,
            live_channel: 0,
            standby_ok: false,
            live_missed: false,
            agreement: osl_cycle::agreement_limits(cfg).map(ChannelAgreement::new),
            t0: 0,
            sent_ns: 0,
            seen_ns: 0,
            channel: 0,
            standby_used: false,
            wait: cfg
                .processes
                .iter()
                .find(|p| p.role == ProcessRole::Hwio)
                .map_or(WaitCfg::Event, |p| p.wait),
            answer_delays: [0; 16],
            answers: 0,
            wait_stats: WaitStats::default(),
        };
        let trace_pub = bus.publisher::<CycleTrace>(&topic::CYCLE_TRACE)?;
        let judge_pub = if backend.judge(&mut JudgeCard::default()) {
            Some(bus.publisher::<JudgeCard>(&topic::JUDGE)?)
        } else {
            None
        };
        let status = StatusReporter::open(&bus, ServiceKind::Hwio)?;
        let playing = !backend.waits_for_arming();
        Ok(Hwio {
            _bus: bus,
            io,
            trace_pub,
            judge_pub,
            status,
            backend,
            cycle: ControlCycle::from_config(cfg),
            clock: PeriodicClock::new(cfg.period_ns()),
            status_every: u64::from(cfg.system.status_every_cycles),
            frame: SensorFrame::default(),
            playing,
            hold_ticks: 0,
            standby_commands: 0,
            first_misses: MissLog::default(),
            latency: Histogram::new(),
            lateness: Histogram::new(),
            cpu: CpuClock::start(),
        })
    }

    /// Publishes a Ready status (ports exist; hwio needs no peer to run: without commands it
    /// applies the safe law).
    pub fn announce_ready(&mut self) {
        self.status.publish(RunState::Ready);
    }

    /// One full control cycle. Allocation-free after the first cycles.
    pub fn cycle(&mut self) -> CycleOutcome {
        if self.backend.paced() || !self.playing {
            let tick = self.clock.wait();
            self.lateness.record(tick.lateness_ns());
        }
        let t0 = now_ns();
        if !self.playing {
            if self.io.armed(t0) {
                self.playing = true;
            } else {
                return self.hold();
            }
        }
        self.io.t0 = t0;
        let d = self
            .cycle
            .step(&mut self.backend, &mut self.frame, &mut self.io);
        self.account(&d);
        let trace = d.trace(
            &self.frame,
            now_ns(),
            self.io.channel as u8,
            self.io.standby_used,
        );
        // Telemetry: a failed send changes nothing on the leg.
        let _ = self.trace_pub.send(&trace);
        self.status.record_cycle_ns(now_ns() - t0);
        let c = self.cycle.counts();
        if c.cycles.is_multiple_of(self.status_every) {
            self.status
                .set_counters(c.cycles, c.cycles, c.deadline_misses(), d.seq);
            self.status
                .set_hw_fault(self.backend.hw_fault() | self.injected_hw_fault());
            self.status.publish(RunState::Ready);
            let mut card = JudgeCard::default();
            if let Some(p) = &self.judge_pub
                && self.backend.judge(&mut card)
            {
                card.t_mono_ns = now_ns();
                let _ = p.send(&card);
            }
        }
        CycleOutcome {
            seq: d.seq,
            verdict: d.out.verdict,
            armed: d.armed,
        }
    }

    /// Accounts what only the transport knows of decision `d`: the standby's answers, the
    /// latency, the first misses' timing (the cycle counts the rest itself).
    fn account(&mut self, d: &Decision) {
        if !d.armed {
            return;
        }
        self.standby_commands += u64::from(self.io.standby_used);
        let seen = self.io.seen_ns;
        if d.out.verdict == Verdict::Applied {
            self.latency.record(seen - d.sent_ns);
        }
        if d.missed() {
            let us = |t: u64| t.saturating_sub(d.sent_ns) as f64 / 1e3;
            self.first_misses.push(MissRecord {
                cycle: self.cycle.counts().active,
                kind: match d.out.verdict {
                    Verdict::Missing => "missing",
                    Verdict::WrongSeq => "wrong_seq",
                    _ => "late",
                },
                sent_after_us: d.cmd.map_or(-1.0, |c| us(c.t_mono_ns)),
                seen_after_us: us(seen),
            });
        }
    }

    /// The counters so far.
    pub fn counters(&self) -> HwioCounters {
        let c = self.cycle.counts();
        #[cfg(feature = "sim")]
        let faults_injected = self.io.hooks.as_ref().map_or(0, |h| h.injected());
        #[cfg(not(feature = "sim"))]
        let faults_injected = 0;
        HwioCounters {
            cycles_total: c.cycles,
            cycles_active: c.active,
            deadline_misses: c.deadline_misses(),
            invalid_commands: c.invalid(),
            sensor_faults: c.bad_sensors,
            faults_injected,
            safe_entries: c.safe_entries,
            joint_limited_cycles: c.joint_limited,
            standby_commands: self.standby_commands,
            overruns: self.clock.overruns(),
            first_misses: self.first_misses,
        }
    }

    /// Hardware-fault bits a fault hook is faking (0 without hooks).
    fn injected_hw_fault(&self) -> u8 {
        #[cfg(feature = "sim")]
        if let Some(h) = &self.io.hooks {
            return h.hw_fault(now_ns());
        }
        0
    }

    /// A cycle of a backend waiting to be armed: no frame, nothing to actuate, status kept alive.
    fn hold(&mut self) -> CycleOutcome {
        self.hold_ticks += 1;
        if self.hold_ticks.is_multiple_of(self.status_every) {
            self.status.set_counters(self.hold_ticks, 0, 0, 0);
            self.status.publish(RunState::Ready);
        }
        CycleOutcome {
            seq: self.frame.seq,
            verdict: Verdict::NotArmed,
            armed: false,
        }
    }

    /// True when the backend has nothing more to deliver.
    pub fn backend_finished(&self) -> bool {
        self.backend.finished()
    }

    /// The exit report.
    pub fn report(&self, completed: bool) -> HwioReport {
        HwioReport {
            schema: "osl-hwio-report/1",
            pid: std::process::id(),
            counters: self.counters(),
            latency_us: Percentiles::of_ns(&self.latency),
            tick_lateness_us: Percentiles::of_ns(&self.lateness),
            completed,
            backend: self.backend.report(),
            wait: WaitReport::new(self.io.wait, self.io.wait_stats, self.cpu.wall_ns()),
            cpu: self.cpu.read(),
        }
    }

    /// Reports Stopping on the bus.
    pub fn announce_stopping(&mut self) {
        self.status.publish(RunState::Stopping);
    }
}

/// Backend selection from the command line.
#[derive(Debug, Clone)]
pub struct BackendArgs {
    /// Which backend.
    pub kind: BackendKind,
    /// Recording to replay (`--backend replay`).
    pub replay_file: Option<std::path::PathBuf>,
    /// Replay as fast as the stack answers instead of at the configured period.
    pub fast: bool,
    /// Replay only the frames the recorded policy answered.
    pub answered_only: bool,
}

/// The whole process: set up, run until `cycles` active cycles, the end of a replay or SIGTERM,
/// write the report.
pub fn run(args: &CommonArgs, backend: &BackendArgs, cycles: Option<u64>) -> anyhow::Result<()> {
    osl_rt::signals::install_stop_handlers();
    let (cfg, prefix) = osl_svc::load(args)?;
    match backend.kind {
        BackendKind::Sim => {
            #[cfg(feature = "sim")]
            return run_with(
                args,
                &cfg,
                &prefix,
                osl_backends::SimBackend::from_config(&cfg)?,
                cycles,
            );
            #[cfg(not(feature = "sim"))]
            bail!(
                "--backend sim: this osl-hwio is built without the simulated leg (cargo feature \
                 `sim`); a hardware build drives only the real leg (--backend can)"
            );
        }
        BackendKind::Replay => {
            let Some(file) = &backend.replay_file else {
                bail!("--backend replay needs the recording: osl-hwio --backend replay FILE");
            };
            #[cfg(feature = "replay")]
            return run_with(
                args,
                &cfg,
                &prefix,
                osl_backends::ReplayBackend::load(file, backend.fast, backend.answered_only)?,
                cycles,
            );
            #[cfg(not(feature = "replay"))]
            bail!(
                "--backend replay {}: this osl-hwio is built without the replay backend (cargo \
                 feature `replay`)",
                file.display()
            );
        }
        BackendKind::Can => {
            let b = can_backend::CanBackend::open(&cfg, &args.config)
                .context("starting the CAN backend")?;
            run_with(args, &cfg, &prefix, b, cycles)
        }
        BackendKind::Dephy => {
            let name = args.name.as_deref().unwrap_or("osl-hwio");
            let b = dephy_backend::DephyBackend::open(&cfg, &args.config, name)
                .context("starting the Dephy backend")?;
            run_with(args, &cfg, &prefix, b, cycles)
        }
    }
}

fn run_with<B: Backend>(
    args: &CommonArgs,
    cfg: &RtConfig,
    prefix: &str,
    backend: B,
    cycles: Option<u64>,
) -> anyhow::Result<()> {
    let mut hwio = Hwio::new(cfg, prefix, backend).context("setting up the bus")?;
    osl_svc::apply_rt(cfg, args.name.as_deref().unwrap_or("osl-hwio"));
    hwio.announce_ready();
    tracing::info!(prefix, period_ms = cfg.system.period_ms, "osl-hwio running");
    let mut completed = false;
    while !osl_rt::signals::stop_requested() {
        hwio.cycle();
        if hwio.backend_finished() {
            completed = true;
            break;
        }
        if let Some(n) = cycles
            && hwio.cycle.counts().active >= n
        {
            completed = true;
            break;
        }
    }
    hwio.announce_stopping();
    let report = hwio.report(completed);
    tracing::info!(
        cycles = report.counters.cycles_active,
        misses = report.counters.deadline_misses,
        "osl-hwio stopping"
    );
    if let Some(p) = &args.report {
        osl_svc::write_report(Path::new(p), &report)?;
    }
    Ok(())
}
