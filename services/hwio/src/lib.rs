//! The hwio cycle: the trusted core between the sensors/actuators and everything else.

use std::path::Path;

use anyhow::{Context, bail};
use osl_config::RtConfig;
use osl_control::gate::{Checks, Gate, JointLimits, SafeLaw, Verdict};
use osl_control::plausibility::{FrozenDetector, SensorCheck, SensorLimits};
use osl_ipc::{Bus, Publisher, Subscriber, topic};
use osl_msgs::{
    ActuatorCommand, CycleTrace, JointCommand, RunState, SensorFrame, ServiceKind, SupervisorState,
    SystemState, valid,
};
use osl_rt::{Histogram, PeriodicClock, now_ns};
use osl_svc::{CommonArgs, Percentiles, StatusReporter};
use serde::Serialize;

pub mod can_backend;
pub mod fault_hooks;
pub mod replay_backend;
pub mod sim_backend;

/// Which sensors and actuators hwio talks to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendKind {
    /// The in-process simulator (default).
    Sim,
    /// Sensor frames of an MCAP recording (`--backend replay FILE`).
    Replay,
    /// The real leg: AK actuators on SocketCAN, encoders, load cell and IMUs on Linux I²C (`[hw]`).
    Can,
}

/// The sensor/actuator side of hwio. Implementations must not allocate in `sense` or `actuate`.
pub trait Backend {
    /// Fills every field of `frame` except `seq` and `t_mono_ns` with the current readings.
    fn sense(&mut self, frame: &mut SensorFrame);
    /// Applies the commands for the next `dt_s` seconds.
    fn actuate(&mut self, knee: &JointCommand, ankle: &JointCommand, dt_s: f32);
    /// Backend-specific part of the exit report.
    fn report(&self) -> serde_json::Value;
    /// Sets the frame's `seq` and `t_mono_ns` (hwio's cycle count and clock; a replay keeps the
    /// recorded ones).
    fn stamp(&mut self, frame: &mut SensorFrame, seq: u64, now_ns: u64) {
        frame.seq = seq;
        frame.t_mono_ns = now_ns;
    }
    /// Whether cycles follow the clock (a fast replay runs them back to back).
    fn paced(&self) -> bool {
        true
    }
    /// How long to wait for the command after publishing a frame, given the configured deadline.
    fn command_wait_ns(&self, configured_ns: u64) -> u64 {
        configured_ns
    }
    /// Whether to publish nothing until the supervisor arms the stack (replay: so the policy
    /// sees the first frame first).
    fn waits_for_arming(&self) -> bool {
        false
    }
    /// Whether the backend has nothing more to deliver (end of a recording): the run ends.
    fn finished(&self) -> bool {
        false
    }
    /// Hardware fault bits (`osl_msgs::hw_fault`) for the status topic; 0 when healthy.
    fn hw_fault(&self) -> u8 {
        0
    }
    /// True while the backend holds policy commands off (after a bus fault, until the supervisor
    /// re-arms); given the supervisor's latest state each cycle.
    fn policy_blocked(&mut self, _supervisor: SystemState) -> bool {
        false
    }
    /// True only for a simulated leg: fault hooks are refused on anything else.
    fn is_simulated(&self) -> bool {
        false
    }
}

/// Counters of one hwio run (reported on exit).
#[derive(Debug, Default, Clone, Serialize)]
pub struct HwioCounters {
    /// Cycles executed since start.
    pub cycles_total: u64,
    /// Cycles executed while the supervisor allowed policy commands.
    pub cycles_active: u64,
    /// Active cycles without a fresh command by the deadline (missing, for another frame, or late).
    pub deadline_misses: u64,
    /// Active cycles whose command was refused for its content (not finite, unknown mode, beyond
    /// the limits, frozen).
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
}

/// hwio's ports, gate, clock and statistics.
pub struct Hwio<B: Backend> {
    _bus: Bus,
    frames: Publisher<SensorFrame>,
    /// Command channels 0 and 1 (the hot standby's); both notify on channel 0's event.
    commands: [Subscriber<ActuatorCommand>; 2],
    supervisor: Subscriber<SupervisorState>,
    trace_pub: Publisher<CycleTrace>,
    status: StatusReporter,
    backend: B,
    gate: Gate,
    frozen: FrozenDetector,
    sensors: SensorCheck,
    hooks: Option<fault_hooks::SensorHooks>,
    clock: PeriodicClock,
    period_s: f32,
    deadline_ns: u64,
    sup_timeout_ns: u64,
    status_every: u64,
    frame: SensorFrame,
    sup_state: SystemState,
    sup_seen_ns: u64,
    /// The channel whose commands count, and whether the other one may stand in.
    live_channel: usize,
    standby_ok: bool,
    /// The live channel missed the previous cycle and the standby answered it: take the
    /// standby's command as soon as it is there instead of waiting for the failover point.
    live_missed: bool,
    playing: bool,
    hold_ticks: u64,
    /// Counters so far.
    pub counters: HwioCounters,
    latency: Histogram,
    lateness: Histogram,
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

fn limits(l: &osl_config::JointLimitsCfg) -> JointLimits {
    JointLimits {
        torque_nm: l.torque_nm as f32,
        velocity_rad_s: l.velocity_rad_s as f32,
        angle_min_rad: l.angle_min_rad as f32,
        angle_max_rad: l.angle_max_rad as f32,
        kp_max: l.kp_max as f32,
        kd_max: l.kd_max as f32,
    }
}

/// Cycles a policy command may stay bit-identical after a stance/swing transition before it
/// counts as frozen: longer than the impedance controller's dwell in a state after the load
/// crosses its threshold.
pub const FROZEN_CYCLES: u32 = 15;
/// Cycles a policy command may stay bit-identical after a landing (a swing command held under
/// load flexes the knee while it carries the body, so the policy must react at once), and a
/// torque-mode command at all.
pub const FROZEN_LANDING_CYCLES: u32 = 3;

/// The frozen-command detector configured from `cfg` (load thresholds of `[phase]`).
pub fn frozen_detector_from_config(cfg: &RtConfig) -> FrozenDetector {
    let bw = (cfg.user.body_mass_kg * osl_sim::G) as f32;
    FrozenDetector::new(
        FROZEN_CYCLES,
        FROZEN_LANDING_CYCLES,
        cfg.phase.stance_entry_frac_bw as f32 * bw,
        cfg.phase.swing_entry_frac_bw as f32 * bw,
    )
}

/// The sensor plausibility limits for `cfg`: joint ranges of `[limits]` with a 0.2 rad margin;
/// velocities and load-cell bounds wide enough for what the simulated leg really does under the
/// impedance baseline (swing knee velocities up to 27 rad/s with 29 rad/s changes in one cycle at
/// the end stops, inertial tension peaks of 16 body weights): these catch broken sensors, the
/// gate's limits judge commands.
pub fn sensor_check_from_config(cfg: &RtConfig) -> SensorCheck {
    let bw = (cfg.user.body_mass_kg * osl_sim::G) as f32;
    let r = |l: &osl_config::JointLimitsCfg| {
        (l.angle_min_rad as f32 - 0.2, l.angle_max_rad as f32 + 0.2)
    };
    let (k, a) = (&cfg.limits.knee, &cfg.limits.ankle);
    SensorCheck::new(SensorLimits {
        angle_rad: [r(k), r(a)],
        velocity_rad_s: 40.0,
        velocity_step_rad_s: 35.0,
        axial_load_n: (-25.0 * bw, 2.5 * bw),
        axial_load_step_n: 0.8 * bw,
        stuck_cycles: 5,
    })
}

/// The gate configured from `cfg`.
pub fn gate_from_config(cfg: &RtConfig) -> Gate {
    let m = cfg.user.body_mass_kg as f32;
    let s = &cfg.safe_law;
    let safe = SafeLaw {
        knee_flexion_damping: s.knee_flexion_damping_per_kg as f32 * m,
        knee_extension_damping: s.knee_extension_damping_per_kg as f32 * m,
        ankle_stiffness: s.ankle_stiffness_per_kg as f32 * m,
        ankle_damping: s.ankle_damping_per_kg as f32 * m,
        knee_stance_stiffness: s.knee_stance_stiffness_per_kg as f32 * m,
        knee_swing_stiffness: s.knee_swing_stiffness_per_kg as f32 * m,
        stance_load_n: (cfg.phase.stance_entry_frac_bw * cfg.user.body_mass_kg * osl_sim::G) as f32,
    };
    Gate::new(
        limits(&cfg.limits.knee),
        limits(&cfg.limits.ankle),
        safe,
        s.ramp_cycles,
    )
}

impl<B: Backend> Hwio<B> {
    /// Creates the ports on stack `prefix` and reports Starting. Refuses `[faults] enabled` on a
    /// backend that is not simulated (the config loader refuses it too: two independent checks).
    pub fn new(cfg: &RtConfig, prefix: &str, backend: B) -> anyhow::Result<Self> {
        if cfg.faults.enabled && !backend.is_simulated() {
            bail!(
                "[faults] enabled = true with a hardware backend: fault hooks exist only for the \
                 simulator"
            );
        }
        let bus = Bus::open(prefix, "osl-hwio")?;
        let frames = bus.publisher::<SensorFrame>(&topic::SENSOR_FRAME)?;
        let [a, b] = &topic::COMMANDS;
        let commands = [
            bus.subscriber::<ActuatorCommand>(a)?,
            bus.subscriber::<ActuatorCommand>(b)?,
        ];
        let supervisor = bus.subscriber::<SupervisorState>(&topic::SUPERVISOR_STATE)?;
        let trace_pub = bus.publisher::<CycleTrace>(&topic::CYCLE_TRACE)?;
        let status = StatusReporter::open(&bus, ServiceKind::Hwio)?;
        let backend_waits = backend.waits_for_arming();
        let hooks = if cfg.faults.enabled {
            tracing::warn!("fault-injection hooks enabled (simulator)");
            Some(fault_hooks::SensorHooks::open(&bus)?)
        } else {
            None
        };
        Ok(Hwio {
            _bus: bus,
            frames,
            commands,
            supervisor,
            trace_pub,
            status,
            backend,
            gate: gate_from_config(cfg),
            frozen: frozen_detector_from_config(cfg),
            sensors: sensor_check_from_config(cfg),
            hooks,
            clock: PeriodicClock::new(cfg.period_ns()),
            period_s: cfg.period_ns() as f32 * 1e-9,
            deadline_ns: cfg.command_deadline_ns(),
            sup_timeout_ns: (cfg.system.supervisor_state_timeout_ms * 1e6) as u64,
            status_every: u64::from(cfg.system.status_every_cycles),
            frame: SensorFrame::default(),
            sup_state: SystemState::Standby,
            sup_seen_ns: 0,
            live_channel: 0,
            standby_ok: false,
            live_missed: false,
            playing: !backend_waits,
            hold_ticks: 0,
            counters: HwioCounters::default(),
            latency: Histogram::new(),
            lateness: Histogram::new(),
        })
    }

    /// Publishes a Ready status (ports exist; hwio needs no peer to run: without commands it
    /// applies the safe law).
    pub fn announce_ready(&mut self) {
        self.status.publish(RunState::Ready);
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
        seq: u64,
        failover_at: u64,
        deadline: u64,
    ) -> Option<(ActuatorCommand, usize, bool)> {
        let (live, other) = (self.live_channel, 1 - self.live_channel);
        let mut newest: Option<ActuatorCommand> = None;
        let mut standby: Option<ActuatorCommand> = None;
        loop {
            // Drain: only a command for this frame counts; older ones are late answers.
            while let Ok(Some(c)) = self.commands[live].try_recv() {
                newest = Some(c);
                if c.seq == seq {
                    self.live_missed = false;
                    return Some((c, live, false));
                }
            }
            // Drained even when the standby may not stand in, so a promoted channel starts fresh.
            while let Ok(Some(c)) = self.commands[other].try_recv() {
                if c.seq == seq && self.standby_ok {
                    standby = Some(c);
                }
            }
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
            match self.commands[live].wait_until(until) {
                Ok(_) => continue,
                Err(_) => return newest.map(|c| (c, live, false)),
            }
        }
    }

    /// One full control cycle. Allocation-free after the first cycles.
    pub fn cycle(&mut self) -> CycleOutcome {
        if self.backend.paced() || !self.playing {
            let tick = self.clock.wait();
            self.lateness.record(tick.lateness_ns());
            self.counters.overruns = self.clock.overruns();
        }
        let t0 = now_ns();
        if !self.playing {
            if self.armed(t0) {
                self.playing = true;
            } else {
                return self.hold();
            }
        }
        self.backend.sense(&mut self.frame);
        let mut frame_fault_mark = 0;
        if let Some(h) = self.hooks.as_mut() {
            frame_fault_mark = u8::from(h.apply(&mut self.frame, t0));
            self.counters.faults_injected = h.injected();
        }
        let sensors_ok = self.sensors.judge(&self.frame).is_ok();
        let sent_ns = now_ns();
        self.backend
            .stamp(&mut self.frame, self.counters.cycles_total, sent_ns);
        let seq = self.frame.seq;
        // A failed send only means nobody listens; the gate below still keeps the leg safe.
        let _ = self.frames.send(&self.frame);
        let wait_ns = self.backend.command_wait_ns(self.deadline_ns);
        let deadline = sent_ns + wait_ns;
        // Half the wait: a healthy live channel answers in well under a millisecond, and the
        // standby's command, already there, is then applied before the deadline.
        let failover_at = sent_ns + wait_ns / 2;
        let answer = self.await_command(seq, failover_at, deadline);
        let cmd = answer.map(|(c, _, _)| c);
        let (cmd_channel, standby_used) = answer.map_or((0, false), |(_, ch, s)| (ch, s));
        let accepted_ns = now_ns();
        // Judged by when hwio saw it, not by the sender's time stamp: the sender is untrusted, and
        // a command seen late (even because hwio itself was preempted) acts on a stale frame.
        let on_time = accepted_ns <= deadline;
        let sup_armed = self.armed(accepted_ns);
        // Asked every cycle (not only when armed): the backend must see the supervisor leave ACTIVE.
        let blocked = self.backend.policy_blocked(self.sup_state);
        let armed = sup_armed && !blocked;
        let frozen = self.frozen.update(&self.frame, cmd.as_ref());
        let checks = Checks {
            on_time,
            armed,
            frozen,
            sensors_ok,
        };
        let out = self.gate.decide_checked(&self.frame, cmd.as_ref(), checks);
        if !sensors_ok {
            self.counters.sensor_faults += 1;
        }
        if armed {
            self.counters.cycles_active += 1;
            if standby_used {
                self.counters.standby_commands += 1;
            }
            match out.verdict {
                Verdict::Applied => self.latency.record(accepted_ns - sent_ns),
                Verdict::Missing | Verdict::WrongSeq | Verdict::Late => {
                    self.counters.deadline_misses += 1;
                    let us = |t: u64| t.saturating_sub(sent_ns) as f64 / 1e3;
                    self.counters.first_misses.push(MissRecord {
                        cycle: self.counters.cycles_active,
                        kind: match out.verdict {
                            Verdict::Missing => "missing",
                            Verdict::WrongSeq => "wrong_seq",
                            _ => "late",
                        },
                        sent_after_us: cmd.map_or(-1.0, |c| us(c.t_mono_ns)),
                        seen_after_us: us(accepted_ns),
                    });
                }
                Verdict::NotFinite
                | Verdict::UnknownMode
                | Verdict::OutOfRange
                | Verdict::Frozen => self.counters.invalid_commands += 1,
                Verdict::NotArmed | Verdict::BadSensors => {}
            }
            if out.entered_safe {
                self.counters.safe_entries += 1;
            }
        }
        if out.limited != 0 {
            self.counters.joint_limited_cycles += 1;
        }
        self.backend.actuate(&out.knee, &out.ankle, self.period_s);
        let f = &self.frame;
        let trace = CycleTrace {
            seq,
            frame_t_mono_ns: sent_ns,
            t_mono_ns: now_ns(),
            cmd_seq: cmd.map_or(u64::MAX, |c| c.seq),
            tau_nm: [
                out.knee
                    .torque_at(f.knee_pos(), f.knee_vel())
                    .unwrap_or(0.0),
                out.ankle
                    .torque_at(f.ankle_pos(), f.ankle_vel())
                    .unwrap_or(0.0),
            ],
            axial_load_n: f.axial_load_n,
            knee_vel_rad_s: f.knee_vel(),
            ankle_vel_rad_s: f.ankle_vel(),
            verdict: out.verdict.code(),
            source: out.source as u8,
            armed: u8::from(armed),
            entered_safe: u8::from(out.entered_safe),
            cmd_fault_mark: cmd.map_or(0, |c| c.fault_mark),
            truth_stance: if f.valid & valid::SIM_TRUTH != 0 {
                f.truth.stance
            } else {
                0
            },
            frame_fault_mark,
            joint_limited: out.limited,
            cmd_channel: cmd_channel as u8,
            standby_used: u8::from(standby_used),
        };
        // Telemetry: a failed send changes nothing on the leg.
        let _ = self.trace_pub.send(&trace);
        self.counters.cycles_total += 1;
        self.status.record_cycle_ns(now_ns() - t0);
        if self.counters.cycles_total.is_multiple_of(self.status_every) {
            self.status.set_counters(
                self.counters.cycles_total,
                self.counters.cycles_total,
                self.counters.deadline_misses,
                seq,
            );
            let injected = self.hooks.as_ref().map_or(0, |h| h.hw_fault(now_ns()));
            self.status.set_hw_fault(self.backend.hw_fault() | injected);
            self.status.publish(RunState::Ready);
        }
        CycleOutcome {
            seq,
            verdict: out.verdict,
            armed,
        }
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
            counters: self.counters.clone(),
            latency_us: Percentiles::of_ns(&self.latency),
            tick_lateness_us: Percentiles::of_ns(&self.lateness),
            completed,
            backend: self.backend.report(),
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
        BackendKind::Sim => run_with(
            args,
            &cfg,
            &prefix,
            sim_backend::SimBackend::from_config(&cfg),
            cycles,
        ),
        BackendKind::Replay => {
            let Some(file) = &backend.replay_file else {
                anyhow::bail!(
                    "--backend replay needs the recording: osl-hwio --backend replay FILE"
                );
            };
            let b = replay_backend::ReplayBackend::load(file, backend.fast, backend.answered_only)?;
            run_with(args, &cfg, &prefix, b, cycles)
        }
        BackendKind::Can => {
            let b = can_backend::CanBackend::open(&cfg, &args.config)
                .context("starting the CAN backend")?;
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
            && hwio.counters.cycles_active >= n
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
