//! The run summary (`osl-run-summary/2`), merged from the exit reports of the processes.

use osl_config::{ProcessRole, RtConfig};
use serde_json::{Value, json};

/// One supervised process at the end of the run.
#[derive(Debug, Clone)]
pub struct ProcessSummary {
    /// Name from the process table.
    pub name: String,
    /// Role from the process table.
    pub role: ProcessRole,
    /// Process id.
    pub pid: u32,
    /// Restarts performed.
    pub restarts: u32,
    /// How it ended.
    pub exit: Option<String>,
    /// Its exit report, if it wrote one (a crashed process does not).
    pub report: Option<Value>,
}

/// What the supervisor itself saw and did.
#[derive(Debug, Clone, Default)]
pub struct SupervisorSummary {
    /// State changes: seconds since the first, from, to, reason.
    pub transitions: Vec<(f64, &'static str, &'static str, &'static str)>,
    /// Entries into SAFE.
    pub safe_entries: u32,
    /// Restarts of all processes.
    pub restarts: u32,
    /// hwio cycles the supervisor saw armed (ACTIVE), across hwio restarts.
    pub armed_cycles: u64,
    /// The supervisor's own CPU use over the run.
    pub cpu: Option<osl_svc::CpuUse>,
}

/// The whole run.
#[derive(Debug, Clone)]
pub struct RunSummary {
    /// Policy run by osl-infer.
    pub policy: String,
    /// Active cycles × period, s.
    pub duration_s: f64,
    /// Wall time spent ACTIVE, s.
    pub wall_active_s: f64,
    /// The processes.
    pub processes: Vec<ProcessSummary>,
    /// Why the run failed, if it did.
    pub failure: Option<String>,
    /// The supervisor's own account.
    pub supervisor: SupervisorSummary,
    period_s: f64,
}

fn of_role(procs: &[ProcessSummary], role: ProcessRole) -> Option<&Value> {
    procs
        .iter()
        .find(|p| p.role == role)
        .and_then(|p| p.report.as_ref())
}

/// The logger's report, found by its schema (loggers have role `other`).
fn logger_report(procs: &[ProcessSummary]) -> Option<&Value> {
    procs
        .iter()
        .filter_map(|p| p.report.as_ref())
        .find(|r| r.get("schema").and_then(Value::as_str) == Some("osl-logger-report/1"))
}

/// The live bridge's report (its last run's), found by its schema.
fn bridge_report(procs: &[ProcessSummary]) -> Option<&Value> {
    procs
        .iter()
        .filter_map(|p| p.report.as_ref())
        .find(|r| r.get("schema").and_then(Value::as_str) == Some("osl-bridge-report/1"))
}

fn num(v: Option<&Value>, path: &[&str]) -> Value {
    let mut cur = v;
    for k in path {
        cur = cur.and_then(|c| c.get(*k));
    }
    cur.cloned().unwrap_or(Value::Null)
}

impl RunSummary {
    /// Builds the summary from the process reports.
    pub fn collect(
        cfg: &RtConfig,
        policy: &str,
        processes: &[ProcessSummary],
        failure: Option<String>,
        wall_active_s: f64,
    ) -> RunSummary {
        let period_s = cfg.period_ns() as f64 * 1e-9;
        let cycles = num(
            of_role(processes, ProcessRole::Hwio),
            &["counters", "cycles_active"],
        )
        .as_f64()
        .unwrap_or(0.0);
        RunSummary {
            policy: policy.to_string(),
            duration_s: (cycles * period_s * 1000.0).round() / 1000.0,
            wall_active_s,
            processes: processes.to_vec(),
            failure,
            supervisor: SupervisorSummary::default(),
            period_s,
        }
    }

    /// The summary with the supervisor's account.
    pub fn with_supervisor(mut self, s: SupervisorSummary) -> Self {
        self.supervisor = s;
        self
    }

    /// The `osl-run-summary/2` JSON document.
    pub fn json(&self) -> Value {
        let hw = of_role(&self.processes, ProcessRole::Hwio);
        let inf = of_role(&self.processes, ProcessRole::Infer);
        let log = logger_report(&self.processes);
        json!({
            "schema": "osl-run-summary/2",
            "policy": self.policy,
            "duration_s": self.duration_s,
            "period_s": self.period_s,
            "cycles": num(hw, &["counters", "cycles_active"]),
            "deadline_misses": num(hw, &["counters", "deadline_misses"]),
            "first_misses": num(hw, &["counters", "first_misses"]),
            "invalid_commands": num(hw, &["counters", "invalid_commands"]),
            "safe_entries": num(hw, &["counters", "safe_entries"]),
            "standby_commands": num(hw, &["counters", "standby_commands"]),
            "clock_overruns": num(hw, &["counters", "overruns"]),
            "falls": num(hw, &["backend", "falls"]),
            "buckles": num(hw, &["backend", "buckles"]),
            "trips": num(hw, &["backend", "trips"]),
            "missed_steps": num(hw, &["backend", "missed_steps"]),
            "scorecard": num(hw, &["backend", "scorecard"]),
            "latency_us": num(hw, &["latency_us"]),
            "tick_lateness_us": num(hw, &["tick_lateness_us"]),
            "infer_tick_us": num(inf, &["infer_tick_us"]),
            "infer_after_command_us": num(inf, &["after_command_us"]),
            "infer_late_answers": num(inf, &["late_answers"]),
            "strides": num(hw, &["backend", "strides"]),
            "phases": num(inf, &["phases"]),
            "frames_logged": num(log, &["frames_logged"]),
            "frames_lost": num(log, &["frames_lost"]),
            "traces_lost": num(log, &["traces_lost"]),
            "log_files": num(log, &["files"]),
            // Who watched live and what they lost (null without a bridge).
            "bridge": bridge_report(&self.processes).map(|b| json!({
                "refused": b["refused"], "dropped": b["dropped"], "clients": b["clients"],
            })),
            "ok": self.failure.is_none(),
            "failure": self.failure,
            "supervisor": {
                "safe_entries": self.supervisor.safe_entries,
                "restarts": self.supervisor.restarts,
                "armed_cycles": self.supervisor.armed_cycles,
                "state_at_stop": self.supervisor.transitions.last().map_or("STANDBY", |t| t.1),
                "transitions": self.supervisor.transitions.iter().map(|t| json!({
                    "t_s": (t.0 * 1000.0).round() / 1000.0, "from": t.1, "to": t.2, "reason": t.3,
                })).collect::<Vec<_>>(),
            },
            // CPU share: CPU time over wall time since set-up, from each process's own report
            // (its last run's; null without one); `wait`: how hwio and infer waited on the
            // 10 ms path and what polling cost (docs/architecture.md §2).
            "processes": std::iter::once(json!({
                "name": "osl-supervisor", "pid": std::process::id(), "restarts": 0, "exit": null,
                "cpu_share": self.supervisor.cpu.map(|c| c.share),
            }))
            .chain(self.processes.iter().map(|p| json!({
                "name": p.name, "pid": p.pid, "restarts": p.restarts, "exit": p.exit,
                "cpu_share": num(p.report.as_ref(), &["cpu", "share"]),
                "wait": num(p.report.as_ref(), &["wait"]),
            })))
            .collect::<Vec<_>>(),
        })
    }

    /// A few lines for a person.
    pub fn human(&self) -> String {
        let j = self.json();
        let p = |k: &str| {
            let v = &j[k];
            format!(
                "p50 {} µs, p99 {} µs, max {} µs",
                v["p50"], v["p99"], v["max"]
            )
        };
        let mut s = String::new();
        s += &format!(
            "osl-rt run summary: policy {}, {:.1} s simulated at real time, {} cycles\n",
            self.policy, self.duration_s, j["cycles"]
        );
        s += &format!(
            "  deadline misses {}, invalid commands {}, safe entries {}, falls {}\n",
            j["deadline_misses"], j["invalid_commands"], j["safe_entries"], j["falls"]
        );
        if j["standby_commands"].as_u64().is_some_and(|n| n > 0) {
            s += &format!(
                "  cycles answered by the hot standby (live channel missed): {}\n",
                j["standby_commands"]
            );
        }
        s += &format!("  frame -> command accepted: {}\n", p("latency_us"));
        s += &format!("  hwio wake-up lateness:     {}\n", p("tick_lateness_us"));
        s += &format!("  policy compute per tick:   {}\n", p("infer_tick_us"));
        s += &format!(
            "  after the command:         {}\n",
            p("infer_after_command_us")
        );
        s += &format!("  strides {}   phases {}\n", j["strides"], j["phases"]);
        if let Some(card) = j["scorecard"].as_object() {
            // The simulated user's judgement (docs/judge.md): steady strides that walk well per
            // mode (they decide whether it passes).
            let modes: Vec<String> = card
                .iter()
                .filter(|(_, m)| m["strides"].as_u64().is_some_and(|n| n > 0))
                .map(|(k, m)| {
                    let pass = if m["passes"].as_bool() == Some(true) {
                        ""
                    } else {
                        " (fails)"
                    };
                    format!("{k} {}/{}{pass}", m["steady_walks_well"], m["steady"])
                })
                .collect();
            s += &format!(
                "  gait scorecard, steady strides walking well: {}; trips {}, missed steps {}\n",
                if modes.is_empty() {
                    "none walked".to_string()
                } else {
                    modes.join(", ")
                },
                j["trips"],
                j["missed_steps"]
            );
        }
        if !j["frames_logged"].is_null() {
            s += &format!(
                "  frames logged {}, frames lost {}, files {}\n",
                j["frames_logged"], j["frames_lost"], j["log_files"]
            );
        }
        let sv = &self.supervisor;
        let unsafe_states: Vec<String> = sv
            .transitions
            .iter()
            .filter(|t| t.2 == "SAFE" || t.2 == "FAULT")
            .map(|t| format!("{} at {:.2} s ({})", t.2, t.0, t.3))
            .collect();
        s += &format!(
            "  supervisor: {} SAFE entries, {} restarts{}\n",
            sv.safe_entries,
            sv.restarts,
            if unsafe_states.is_empty() {
                String::new()
            } else {
                format!(": {}", unsafe_states.join(", "))
            }
        );
        let cpu = |share: Option<f64>| {
            share.map_or_else(
                || "cpu -".to_string(),
                |v| format!("cpu {:.1} %", v * 100.0),
            )
        };
        s += &format!(
            "  {:<16} pid {:<8} {:<11} (this process)\n",
            "osl-supervisor",
            std::process::id(),
            cpu(sv.cpu.map(|c| c.share))
        );
        for pr in &self.processes {
            let rep = pr.report.as_ref();
            let polled = match num(rep, &["wait", "mode"]).as_str() {
                Some("poll") => format!(
                    ", waits by poll {} / by event {}, spinning {:.1} %",
                    num(rep, &["wait", "by_poll"]),
                    num(rep, &["wait", "by_event"]),
                    num(rep, &["wait", "spin_share"]).as_f64().unwrap_or(0.0) * 100.0
                ),
                _ => String::new(),
            };
            s += &format!(
                "  {:<16} pid {:<8} {:<11} restarts {}  {}{polled}\n",
                pr.name,
                pr.pid,
                cpu(num(rep, &["cpu", "share"]).as_f64()),
                pr.restarts,
                pr.exit.as_deref().unwrap_or("running")
            );
        }
        match &self.failure {
            None => s += "  result: OK",
            Some(f) => s += &format!("  result: FAILED: {f}"),
        }
        s
    }
}
