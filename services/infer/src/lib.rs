//! The inference service: frame in, command and estimate out, over the bus. The policies
//! themselves are `osl-policy`'s.

use std::path::Path;

use anyhow::Context;
use osl_config::{Policy, RtConfig, WaitCfg};
use osl_ipc::{Bus, PollWindow, Publisher, Subscriber, WaitStats, Wake, topic};
use osl_msgs::{
    ActuatorCommand, Estimate, Mode, OperatorMode, Phase, RunState, SensorFrame, ServiceKind,
    SupervisorState,
};
use osl_policy::{ControlPolicy, make_policy};
use osl_rt::{Histogram, now_ns};
use osl_svc::{CommonArgs, CpuClock, CpuUse, Percentiles, StatusReporter, WaitReport};
use serde::Serialize;

#[cfg(feature = "faults")]
pub mod fault_hooks;

/// `--policy` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PolicyArg {
    /// Finite-state impedance controller.
    Impedance,
    /// TCN controller.
    Tcn,
}

/// Exit report of osl-infer.
#[derive(Debug, Default, Serialize)]
pub struct InferReport {
    /// Report schema.
    pub schema: &'static str,
    /// Process id.
    pub pid: u32,
    /// Policy name.
    pub policy: &'static str,
    /// Command channel (0 or 1, see `osl_config::RtConfig::infer_processes`).
    pub channel: u8,
    /// Frames answered while this channel was the live one.
    pub live_cycles: u64,
    /// Frames answered.
    pub cycles: u64,
    /// Answers published after the command deadline of their frame.
    pub late_answers: u64,
    /// Ticks whose policy computation exceeded `models.compute_deadline_ms`.
    pub compute_overruns: u64,
    /// Frames whose sample the models refused (non-finite input); no command was published for
    /// them, so hwio applied its safe law.
    pub refused_samples: u64,
    /// Frames on which a model output was NaN or infinite; no command was published for them.
    pub nonfinite_outputs: u64,
    /// Frames answered without a command (the two counts above).
    pub withheld_commands: u64,
    /// Frames that were overwritten before infer could read them.
    pub frames_skipped: u64,
    /// Policy compute time per frame up to the command, µs.
    pub infer_tick_us: Percentiles,
    /// Time per frame from the command's computation to the end of the policy's work on the
    /// frame (publishing the command, then `ControlPolicy::finish`), µs.
    pub after_command_us: Percentiles,
    /// Frames answered in each phase.
    pub phases: PhaseCounts,
    /// How it waited for frames and what polling cost.
    pub wait: WaitReport,
    /// CPU used since the models were loaded.
    pub cpu: CpuUse,
}

/// Ticks per phase.
#[derive(Debug, Default, Clone, Copy, Serialize)]
pub struct PhaseCounts {
    /// Stance ticks.
    pub stance: u64,
    /// Swing ticks.
    pub swing: u64,
}

/// infer's ports, policy and statistics.
pub struct Infer {
    _bus: Bus,
    frames: Subscriber<SensorFrame>,
    commands: Publisher<ActuatorCommand>,
    estimates: Publisher<Estimate>,
    supervisor: Subscriber<SupervisorState>,
    /// The experimenter's mode choices (`osl-mode`), and the latest of them.
    operator: Subscriber<OperatorMode>,
    operator_mode: Mode,
    channel: u8,
    live: bool,
    live_cycles: u64,
    warmup: u64,
    status: StatusReporter,
    policy: Box<dyn ControlPolicy>,
    policy_name: &'static str,
    deadline_ns: u64,
    compute_deadline_ns: u64,
    overruns: u64,
    withheld: u64,
    wait_ns: u64,
    /// How it waits for frames, when the next is due and what waiting cost.
    wait: WaitCfg,
    period_ns: u64,
    schedule: osl_ipc::ArrivalSchedule,
    wait_stats: WaitStats,
    cpu: CpuClock,
    status_every: u64,
    last_seq: Option<u64>,
    cmd: ActuatorCommand,
    est: Estimate,
    compute: Histogram,
    after_command: Histogram,
    /// Frames answered.
    pub cycles: u64,
    late: u64,
    skipped: u64,
    phases: PhaseCounts,
    ready: bool,
    last_status_ns: u64,
    #[cfg(feature = "faults")]
    hooks: Option<fault_hooks::InferHooks>,
}

impl Infer {
    /// Creates the ports on stack `prefix` as the process `name` (its iceoryx2 node name; its
    /// place among the table's inference processes gives its command channel).
    /// `config_file` is where `cfg` was read from (anchors the model paths).
    pub fn new(
        cfg: &RtConfig,
        config_file: &Path,
        prefix: &str,
        name: &str,
        policy: Policy,
    ) -> anyhow::Result<Self> {
        let pol = make_policy(cfg, config_file, policy)?;
        Self::with_policy(cfg, prefix, name, pol, policy.as_str())
    }

    /// [`Infer::new`] with a policy of one's own (`examples/custom_policy.rs`), named
    /// `policy_name` in the report and the run summary.
    pub fn with_policy(
        cfg: &RtConfig,
        prefix: &str,
        name: &str,
        pol: Box<dyn ControlPolicy>,
        policy_name: &'static str,
    ) -> anyhow::Result<Self> {
        let channel = cfg.infer_channel(name).unwrap_or(0);
        let bus = Bus::open(prefix, name)?;
        let frames = bus.subscriber_with_buffer::<SensorFrame>(
            &topic::SENSOR_FRAME,
            cfg.ipc.frame_buffer as usize,
        )?;
        let commands =
            bus.publisher::<ActuatorCommand>(&topic::COMMANDS[usize::from(channel.min(1))])?;
        let supervisor = bus.subscriber_with_buffer::<SupervisorState>(
            &topic::SUPERVISOR_STATE,
            cfg.ipc.state_buffer as usize,
        )?;
        let estimates = bus.publisher::<Estimate>(&topic::ESTIMATE)?;
        let operator = bus.subscriber::<OperatorMode>(&topic::OPERATOR_MODE)?;
        let status = StatusReporter::open(&bus, ServiceKind::Infer)?;
        #[cfg(feature = "faults")]
        let hooks = if cfg.faults.enabled {
            tracing::warn!("fault-injection hooks enabled (simulator)");
            Some(fault_hooks::InferHooks::open(
                &bus,
                channel,
                osl_faults::CommandCtx {
                    knee_torque_limit_nm: cfg.limits.knee.torque_nm as f32,
                    mass_kg: cfg.user.body_mass_kg as f32,
                    period_s: cfg.period_ns() as f32 * 1e-9,
                },
            )?)
        } else {
            None
        };
        #[cfg(not(feature = "faults"))]
        if cfg.faults.enabled {
            anyhow::bail!(
                "[faults] enabled = true: this osl-infer is built without the fault hooks"
            );
        }
        let warmup = pol.warmup_frames();
        Ok(Infer {
            _bus: bus,
            frames,
            commands,
            estimates,
            supervisor,
            operator,
            operator_mode: Mode::Unknown,
            channel,
            // Until a supervisor says otherwise channel 0 is live (a stack without one).
            live: channel == 0,
            live_cycles: 0,
            warmup,
            status,
            policy: pol,
            policy_name,
            deadline_ns: cfg.command_deadline_ns(),
            compute_deadline_ns: (cfg.models.compute_deadline_ms * 1e6) as u64,
            overruns: 0,
            withheld: 0,
            wait_ns: (cfg.system.infer_idle_wake_ms * 1e6) as u64,
            wait: cfg.process(name).map_or(WaitCfg::Event, |p| p.wait),
            period_ns: cfg.period_ns(),
            schedule: osl_ipc::ArrivalSchedule::default(),
            wait_stats: WaitStats::default(),
            cpu: CpuClock::start(),
            status_every: u64::from(cfg.system.status_every_cycles),
            last_seq: None,
            cmd: ActuatorCommand::default(),
            est: Estimate::default(),
            compute: Histogram::new(),
            after_command: Histogram::new(),
            cycles: 0,
            late: 0,
            skipped: 0,
            phases: PhaseCounts::default(),
            ready: false,
            last_status_ns: 0,
            #[cfg(feature = "faults")]
            hooks,
        })
    }

    /// Waits (bounded) for the next frame and answers it. Returns the seq answered, if any.
    /// Allocation-free after the first cycles.
    pub fn cycle(&mut self) -> Option<u64> {
        let now = now_ns();
        let deadline = now + self.wait_ns;
        match (self.wait, self.schedule.next_due(self.period_ns)) {
            // hwio's clock does not drift: the next frame is due where the latest ones put it.
            // A stale expectation (hwio paused) waits on the event as in event mode.
            (
                WaitCfg::Poll {
                    lead_us,
                    window_us,
                    warm_ticks,
                },
                Some(due),
            ) if due + u64::from(window_us) * 1000 >= now => {
                let w =
                    PollWindow::around(due, u64::from(lead_us) * 1000, u64::from(window_us) * 1000);
                let frames = &self.frames;
                let mut early = false;
                if warm_ticks > 0 {
                    // Sleep on the event until the window opens; an early frame needs no warm
                    // tick, one on time finds the policy warmed. The notification of a frame
                    // taken by polling is still pending: drained first, it does not end the
                    // sleep; a frame that came before the drain is seen by the peek after it.
                    if now < w.from_ns {
                        early = frames.drain_notifications().is_err()
                            || frames.has_samples().unwrap_or(true)
                            || matches!(
                                frames.wait_until(w.from_ns.min(deadline)),
                                Ok(Wake::Notified)
                            );
                    }
                    if early {
                        self.wait_stats.waits += 1;
                        self.wait_stats.by_event += 1;
                    } else {
                        // A frame that comes meanwhile waits for one warm tick at most.
                        for k in 1..=warm_ticks {
                            if frames.has_samples().unwrap_or(true) {
                                break;
                            }
                            self.policy.warm(k == warm_ticks);
                        }
                    }
                }
                if !early {
                    // A peek that fails ends the poll; `latest` below reports nothing either way.
                    let ready = || frames.has_samples().unwrap_or(true);
                    let _ = frames.wait_scheduled(w, deadline, ready, &mut self.wait_stats);
                }
            }
            _ => {
                let _ = self.frames.wait_until(deadline);
            }
        }
        let answered = match self.frames.latest() {
            Ok((Some(frame), n)) if self.last_seq.is_none_or(|s| frame.seq != s) => {
                self.skipped += n.saturating_sub(1) as u64;
                self.answer(&frame);
                Some(frame.seq)
            }
            _ => None,
        };
        self.housekeeping(answered.is_some());
        answered
    }

    fn answer(&mut self, frame: &SensorFrame) {
        #[cfg(feature = "faults")]
        if let Some(h) = self.hooks.as_mut() {
            self.policy.set_horizon_shift(h.horizon_shift(frame));
        }
        // The latest choice stays in force until another arrives (latest keeps the last one).
        if let Ok((Some(m), _)) = self.operator.latest() {
            self.operator_mode = Mode::from_u8(m.mode);
        }
        self.policy.set_operator_mode(self.operator_mode);
        let t0 = now_ns();
        let usable = self
            .policy
            .step_command(frame, &mut self.cmd, &mut self.est);
        let t1 = now_ns();
        self.cmd.seq = frame.seq;
        self.cmd.compute_ns = (t1 - t0).min(u64::from(u32::MAX)) as u32;
        #[cfg(feature = "faults")]
        if let Some(h) = self.hooks.as_mut()
            && let fault_hooks::Effect::Delay(d) = h.apply(frame, &mut self.cmd)
        {
            std::thread::sleep(d);
        }
        self.cmd.t_mono_ns = now_ns();
        self.est.seq = frame.seq;
        if usable {
            let _ = self.commands.send(&self.cmd);
        } else {
            self.withheld += 1;
        }
        // What the command did not need (the TCN's other model) runs once it is out.
        self.policy.finish(frame, &mut self.est);
        let t2 = now_ns();
        self.after_command.record(t2 - t1);
        if let Ok((Some(s), _)) = self.supervisor.latest() {
            self.live = s.live_channel == self.channel;
        }
        // One estimate per frame on the topic: the standby's would duplicate the live one's.
        if self.live {
            let _ = self.estimates.send(&self.est);
            self.live_cycles += 1;
        }
        if self.cmd.t_mono_ns > frame.t_mono_ns + self.deadline_ns {
            self.late += 1;
        }
        if t1 - t0 > self.compute_deadline_ns {
            self.overruns += 1;
        }
        self.compute.record(t1 - t0);
        self.status.record_cycle_ns(t1 - t0);
        if self.cmd.phase == Phase::Stance as u8 {
            self.phases.stance += 1;
        } else {
            self.phases.swing += 1;
        }
        self.cycles += 1;
        self.last_seq = Some(frame.seq);
        // From hwio's stamp when it is this period's (a replay keeps recorded stamps), else
        // from when the frame was taken.
        let sent = if frame.t_mono_ns <= t0 && t0 - frame.t_mono_ns < self.period_ns {
            frame.t_mono_ns
        } else {
            t0
        };
        self.schedule.record(frame.seq, sent);
    }

    fn housekeeping(&mut self, answered: bool) {
        let now = now_ns();
        if !self.ready {
            self.frames.update_connections();
            self.commands.update_connections();
            self.ready = self.frames.publishers() > 0 && self.commands.subscribers() > 0;
        }
        let due = if answered {
            self.cycles.is_multiple_of(self.status_every)
        } else {
            now.saturating_sub(self.last_status_ns) > 100_000_000
        };
        if due || (self.ready && self.last_status_ns == 0) {
            self.status.set_counters(
                self.cycles,
                self.cycles,
                self.late,
                self.last_seq.unwrap_or(0),
            );
            self.status.set_warm(self.cycles >= self.warmup);
            self.status.publish(if self.ready {
                RunState::Ready
            } else {
                RunState::Starting
            });
            self.last_status_ns = now;
        }
    }

    /// The exit report.
    pub fn report(&self) -> InferReport {
        InferReport {
            schema: "osl-infer-report/1",
            pid: std::process::id(),
            policy: self.policy_name,
            channel: self.channel,
            live_cycles: self.live_cycles,
            cycles: self.cycles,
            late_answers: self.late,
            compute_overruns: self.overruns,
            refused_samples: self.policy.refused_samples(),
            nonfinite_outputs: self.policy.nonfinite_outputs(),
            withheld_commands: self.withheld,
            frames_skipped: self.skipped,
            infer_tick_us: Percentiles::of_ns(&self.compute),
            after_command_us: Percentiles::of_ns(&self.after_command),
            phases: self.phases,
            wait: WaitReport::new(self.wait, self.wait_stats, self.cpu.wall_ns()),
            cpu: self.cpu.read(),
        }
    }

    /// Reports Stopping on the bus.
    pub fn announce_stopping(&mut self) {
        self.status.publish(RunState::Stopping);
    }
}

/// The whole process: set up, answer frames until SIGTERM, write the report.
pub fn run(args: &CommonArgs, policy: Option<PolicyArg>) -> anyhow::Result<()> {
    run_policy(args, |cfg| {
        let policy = match policy {
            Some(PolicyArg::Impedance) => Policy::Impedance,
            Some(PolicyArg::Tcn) => Policy::Tcn,
            None => cfg.system.policy,
        };
        Ok((make_policy(cfg, &args.config, policy)?, policy.as_str()))
    })
}

/// The whole process with the policy `make` builds: an inference process of the stack for any
/// [`ControlPolicy`] (see `examples/custom_policy.rs`).
pub fn run_policy(
    args: &CommonArgs,
    make: impl FnOnce(&RtConfig) -> anyhow::Result<(Box<dyn ControlPolicy>, &'static str)>,
) -> anyhow::Result<()> {
    osl_rt::signals::install_stop_handlers();
    let (cfg, prefix) = osl_svc::load(args)?;
    let name = args.name.as_deref().unwrap_or("osl-infer");
    // Loading and optimizing the models takes a few hundred ms of CPU; beside a running loop
    // (a restarted or a second infer) that time must not be taken from it. With two cores, a
    // restart at normal priority made the live infer miss a cycle in 5 of 80 fault runs.
    let (infer, warning) = osl_rt::sched::at_background_priority(10, || {
        let (pol, policy_name) = make(&cfg)?;
        Infer::with_policy(&cfg, &prefix, name, pol, policy_name)
    });
    if let Some(w) = warning {
        tracing::warn!("{w}");
    }
    let mut infer = infer.context("setting up osl-infer")?;
    osl_svc::apply_rt(&cfg, name);
    tracing::info!(
        prefix,
        name,
        channel = infer.channel,
        policy = infer.policy_name,
        "osl-infer running"
    );
    while !osl_rt::signals::stop_requested() {
        infer.cycle();
    }
    infer.announce_stopping();
    let report = infer.report();
    tracing::info!(
        cycles = report.cycles,
        late = report.late_answers,
        "osl-infer stopping"
    );
    if let Some(p) = &args.report {
        osl_svc::write_report(Path::new(p), &report)?;
    }
    Ok(())
}
