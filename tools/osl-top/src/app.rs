//! What osl-top knows about the stack: fed with bus messages and process samples, independent of
//! the terminal (so a known state can be rendered in a test).

use std::collections::{BTreeMap, VecDeque};

use osl_msgs::{
    ActuatorCommand, CommandSource, Estimate, JudgeCard, Mode, RunState, SensorFrame, ServiceKind,
    ServiceStatus, SupervisorState, SystemState,
};

/// Samples kept for the charts (5 s at 100 Hz).
pub const HISTORY: usize = 500;
/// Events kept.
pub const EVENTS: usize = 200;
/// A process without a status or node for this long is shown as gone.
pub const GONE_AFTER_NS: u64 = 1_000_000_000;

/// One process as seen on the bus.
#[derive(Debug, Clone, Default)]
pub struct ProcRow {
    /// Node or service name.
    pub name: String,
    /// Process id.
    pub pid: u32,
    /// Last reported run state (None: no status seen, e.g. the supervisor).
    pub state: Option<RunState>,
    /// Last status.
    pub status: Option<ServiceStatus>,
    /// Loop rate from the last two statuses, Hz.
    pub rate_hz: Option<f64>,
    /// CPU use since the previous sample, % of one core.
    pub cpu_pct: Option<f64>,
    /// Resident set size, KiB.
    pub rss_kib: Option<u64>,
    /// Times a new pid took over this name while watching.
    pub restarts: u32,
    /// Last time it was seen (status or node list), monotonic ns.
    pub seen_ns: u64,
    /// Not seen for [`GONE_AFTER_NS`].
    pub gone: bool,
}

/// One chart sample.
#[derive(Debug, Clone, Copy, Default)]
pub struct Sample {
    /// Seconds since the first frame seen.
    pub t_s: f64,
    /// Knee angle measured, deg.
    pub knee_deg: f64,
    /// Knee angle commanded (impedance set-point), deg; None in torque mode.
    pub knee_cmd_deg: Option<f64>,
    /// Ankle angle measured, deg.
    pub ankle_deg: f64,
    /// Ankle angle commanded, deg.
    pub ankle_cmd_deg: Option<f64>,
    /// Knee torque commanded at the measured state, Nm.
    pub knee_tau: f64,
    /// Ankle torque commanded at the measured state, Nm.
    pub ankle_tau: f64,
}

/// The monitor's state.
#[derive(Debug, Clone, Default)]
pub struct App {
    /// Stack prefix.
    pub prefix: String,
    /// Processes by name.
    pub procs: BTreeMap<String, ProcRow>,
    /// Sensor frames received.
    pub frames_seen: u64,
    /// Latest frame.
    pub frame: Option<SensorFrame>,
    /// Latest command.
    pub command: Option<ActuatorCommand>,
    /// Latest estimate.
    pub estimate: Option<Estimate>,
    /// Latest supervisor state.
    pub supervisor: Option<SupervisorState>,
    /// Latest scorecard of the simulator's gait judge (simulated leg only).
    pub judge: Option<JudgeCard>,
    /// Chart history.
    pub history: VecDeque<Sample>,
    /// Recent events (wall-clock label, text), newest last.
    pub events: VecDeque<(String, String)>,
    /// Display frozen (data keeps being received).
    pub paused: bool,
    /// Key help shown.
    pub help: bool,
    first_frame_ns: Option<u64>,
    last_hwio_misses: Option<u64>,
}

/// Display name of a service kind.
pub fn kind_name(k: ServiceKind) -> &'static str {
    match k {
        ServiceKind::Hwio => "osl-hwio",
        ServiceKind::Infer => "osl-infer",
        ServiceKind::Supervisor => "osl-supervisor",
        ServiceKind::Logger => "osl-logger",
        ServiceKind::Bridge => "osl-bridge",
        ServiceKind::Unknown => "unknown",
    }
}

/// Text of a system state.
pub fn state_name(s: SystemState) -> &'static str {
    match s {
        SystemState::Standby => "STANDBY",
        SystemState::Active => "ACTIVE",
        SystemState::Safe => "SAFE",
        SystemState::Fault => "FAULT",
    }
}

/// Text of a command source.
pub fn source_name(s: CommandSource) -> &'static str {
    match s {
        CommandSource::None => "none",
        CommandSource::Impedance => "impedance",
        CommandSource::Tcn => "tcn",
        CommandSource::SafeLaw => "safe law",
        CommandSource::Hold => "hold",
    }
}

impl App {
    /// A monitor of stack `prefix`.
    pub fn new(prefix: &str) -> App {
        App {
            prefix: prefix.to_string(),
            ..Default::default()
        }
    }

    /// Records an event labelled with wall-clock time `wall`.
    pub fn event(&mut self, wall: &str, text: impl Into<String>) {
        if self.events.len() == EVENTS {
            self.events.pop_front();
        }
        self.events.push_back((wall.to_string(), text.into()));
    }

    fn row(&mut self, name: &str, pid: u32, now_ns: u64, wall: &str) -> &mut ProcRow {
        let mut ev = None;
        let r = self.procs.entry(name.to_string()).or_insert_with(|| {
            ev = Some(format!("{name} appeared (pid {pid})"));
            ProcRow {
                name: name.to_string(),
                pid,
                ..Default::default()
            }
        });
        if r.pid != pid {
            ev = Some(format!("{name} restarted: pid {} -> {pid}", r.pid));
            r.restarts += 1;
            *r = ProcRow {
                name: name.to_string(),
                pid,
                restarts: r.restarts,
                ..Default::default()
            };
        } else if r.gone {
            ev = Some(format!("{name} is back (pid {pid})"));
        }
        r.gone = false;
        r.seen_ns = now_ns;
        if let Some(e) = ev {
            self.event(wall, e);
        }
        self.procs.get_mut(name).expect("inserted above")
    }

    /// A status message arrived at `now_ns`.
    pub fn on_status(&mut self, s: &ServiceStatus, now_ns: u64, wall: &str) {
        // The node list names a process exactly (a hot standby is a second osl-infer); the kind
        // names it only while no other live process has that name. A status of a second process
        // of the same kind (or of a restarted one) waits for the node list, instead of taking
        // over the other's row.
        let name = match self.procs.values().find(|r| r.pid == s.pid && !r.gone) {
            Some(r) => r.name.clone(),
            None => {
                let k = kind_name(ServiceKind::from_u8(s.kind));
                if self.procs.get(k).is_some_and(|r| !r.gone && r.pid != s.pid) {
                    return;
                }
                k.to_string()
            }
        };
        let r = self.row(&name, s.pid, now_ns, wall);
        if let Some(p) = r.status
            && s.t_mono_ns > p.t_mono_ns
            && s.cycles >= p.cycles
        {
            r.rate_hz =
                Some((s.cycles - p.cycles) as f64 * 1e9 / (s.t_mono_ns - p.t_mono_ns) as f64);
        }
        r.state = Some(match s.state {
            0 => RunState::Starting,
            1 => RunState::Ready,
            _ => RunState::Stopping,
        });
        r.status = Some(*s);
        if ServiceKind::from_u8(s.kind) == ServiceKind::Hwio {
            if let Some(m) = self.last_hwio_misses
                && s.deadline_misses > m
            {
                self.event(
                    wall,
                    format!(
                        "hwio: {} deadline miss(es), safe law applied",
                        s.deadline_misses - m
                    ),
                );
            }
            self.last_hwio_misses = Some(s.deadline_misses);
        }
    }

    /// A node is alive on the stack (from the node list).
    pub fn on_node(&mut self, name: &str, pid: u32, now_ns: u64, wall: &str) {
        self.row(name, pid, now_ns, wall);
    }

    /// CPU and memory of `pid`.
    pub fn on_usage(&mut self, pid: u32, cpu_pct: f64, rss_kib: u64) {
        for r in self.procs.values_mut().filter(|r| r.pid == pid) {
            r.cpu_pct = Some(cpu_pct);
            r.rss_kib = Some(rss_kib);
        }
    }

    /// A supervisor state arrived.
    pub fn on_supervisor(&mut self, s: &SupervisorState, wall: &str) {
        if let Some(p) = self.supervisor {
            if p.state != s.state {
                let (a, b) = (SystemState::from_u8(p.state), SystemState::from_u8(s.state));
                self.event(
                    wall,
                    format!("state {} -> {}", state_name(a), state_name(b)),
                );
            }
            if s.safe_entries > p.safe_entries {
                self.event(wall, format!("safe entry #{}", s.safe_entries));
            }
            if s.restarts > p.restarts {
                self.event(wall, format!("supervisor restart #{}", s.restarts));
            }
        } else {
            let st = state_name(SystemState::from_u8(s.state));
            self.event(wall, format!("attached: stack is {st}"));
        }
        self.supervisor = Some(*s);
    }

    /// Takes the simulator's latest gait scorecard.
    pub fn on_judge(&mut self, j: &JudgeCard) {
        self.judge = Some(*j);
    }

    /// A sensor frame arrived.
    pub fn on_frame(&mut self, f: &SensorFrame) {
        self.frames_seen += 1;
        let t0 = *self.first_frame_ns.get_or_insert(f.t_mono_ns);
        self.frame = Some(*f);
        let deg = |r: f32| f64::from(r).to_degrees();
        let cmd_deg = |j: &osl_msgs::JointCommand| {
            (j.joint_mode() == Some(osl_msgs::JointMode::Impedance)).then(|| deg(j.pos_rad))
        };
        let (kc, ac) = match &self.command {
            Some(c) => (cmd_deg(&c.knee), cmd_deg(&c.ankle)),
            None => (None, None),
        };
        let (kt, at) = self
            .estimate
            .map(|e| (f64::from(e.tau_cmd_nm[0]), f64::from(e.tau_cmd_nm[1])))
            .unwrap_or((0.0, 0.0));
        if self.history.len() == HISTORY {
            self.history.pop_front();
        }
        self.history.push_back(Sample {
            t_s: f.t_mono_ns.saturating_sub(t0) as f64 * 1e-9,
            knee_deg: deg(f.knee_pos()),
            knee_cmd_deg: kc,
            ankle_deg: deg(f.ankle_pos()),
            ankle_cmd_deg: ac,
            knee_tau: kt,
            ankle_tau: at,
        });
    }

    /// A command arrived.
    pub fn on_command(&mut self, c: &ActuatorCommand) {
        self.command = Some(*c);
    }

    /// An estimate arrived.
    pub fn on_estimate(&mut self, e: &Estimate) {
        self.estimate = Some(*e);
    }

    /// Marks processes not seen for a while as gone.
    pub fn tick(&mut self, now_ns: u64, wall: &str) {
        let mut gone = Vec::new();
        for r in self.procs.values_mut() {
            if !r.gone && now_ns.saturating_sub(r.seen_ns) > GONE_AFTER_NS {
                r.gone = true;
                r.rate_hz = None;
                r.cpu_pct = None;
                gone.push(format!("{} (pid {}) is gone", r.name, r.pid));
            }
        }
        for g in gone {
            self.event(wall, g);
        }
    }

    /// Mode shown for the leg: the policy's, else the simulator's truth.
    pub fn mode(&self) -> Mode {
        match self.estimate.map(|e| Mode::from_u8(e.mode)) {
            Some(m) if m != Mode::Unknown => m,
            _ => self.frame.map(|f| f.true_mode()).unwrap_or(Mode::Unknown),
        }
    }
}
