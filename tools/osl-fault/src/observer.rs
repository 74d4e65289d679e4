//! Observing a running stack on the bus (cycle traces, supervisor states, falls) and sending it hook faults.

use std::time::{Duration, Instant};

use anyhow::bail;
use osl_ipc::{Bus, Publisher, Subscriber, topic};
use osl_msgs::{CycleTrace, FaultCommand, FaultKind, SensorFrame, SupervisorState, verdict};
use rand::Rng;

use crate::catalogue::{GaitPhase, target_name};

/// Everything observed on the bus.
#[derive(Debug, Default, Clone)]
pub struct Log {
    /// hwio's cycle traces in arrival order.
    pub traces: Vec<CycleTrace>,
    /// Supervisor states with their own time stamps.
    pub states: Vec<SupervisorState>,
    /// (time, falls counted by the simulator so far); restarts of hwio reset the count.
    pub falls: Vec<(u64, u32)>,
}

impl Log {
    /// Falls that happened after `t_ns` (across hwio restarts).
    pub fn falls_after(&self, t_ns: u64) -> u32 {
        let mut n = 0;
        let mut prev: Option<u32> = None;
        for (t, f) in &self.falls {
            if let Some(p) = prev
                && *t > t_ns
            {
                n += f.saturating_sub(p);
            }
            prev = Some(*f);
        }
        n
    }
}

/// Watches a stack and injects hook faults into it.
pub struct Observer {
    bus: Bus,
    traces: Subscriber<CycleTrace>,
    states: Subscriber<SupervisorState>,
    frames: Subscriber<SensorFrame>,
    faults: Publisher<FaultCommand>,
    seq: u64,
    /// What was observed so far.
    pub log: Log,
}

impl Observer {
    /// Joins stack `prefix` as node `osl-fault`.
    pub fn open(prefix: &str) -> anyhow::Result<Observer> {
        let bus = Bus::open(prefix, "osl-fault")?;
        Ok(Observer {
            traces: bus.subscriber::<CycleTrace>(&topic::CYCLE_TRACE)?,
            states: bus.subscriber::<SupervisorState>(&topic::SUPERVISOR_STATE)?,
            frames: bus.subscriber::<SensorFrame>(&topic::SENSOR_FRAME)?,
            faults: bus.publisher::<FaultCommand>(&topic::FAULT)?,
            seq: 0,
            log: Log::default(),
            bus,
        })
    }

    /// Waits (at most 5 ms) for traffic and records it.
    pub fn poll(&mut self) {
        let _ = self.traces.wait_until(osl_rt::now_ns() + 5_000_000);
        self.traces.update_connections();
        self.states.update_connections();
        self.frames.update_connections();
        while let Ok(Some(t)) = self.traces.try_recv() {
            self.log.traces.push(t);
        }
        while let Ok(Some(s)) = self.states.try_recv() {
            self.log.states.push(s);
        }
        while let Ok(Some(f)) = self.frames.try_recv() {
            self.log.falls.push((f.t_mono_ns, f.truth.falls));
        }
    }

    /// Records for `d`.
    pub fn run_for(&mut self, d: Duration) {
        let t0 = Instant::now();
        while t0.elapsed() < d {
            self.poll();
        }
    }

    /// Records until `f` holds (true) or `timeout` passes (false).
    pub fn until(&mut self, timeout: Duration, mut f: impl FnMut(&Log) -> bool) -> bool {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            self.poll();
            if f(&self.log) {
                return true;
            }
        }
        false
    }

    /// Attaches to stack `prefix` once its bus exists and waits until it applies policy commands
    /// (50 cycles in a row), all within `timeout`: a started stack that is up and driving.
    pub fn attach_when_applied(prefix: &str, timeout: Duration) -> anyhow::Result<Observer> {
        let t0 = Instant::now();
        let mut obs = loop {
            match Observer::open(prefix) {
                Ok(o) => break o,
                Err(e) if t0.elapsed() > timeout => return Err(e),
                Err(_) => std::thread::sleep(Duration::from_millis(100)),
            }
        };
        if !obs.wait_applied(50, timeout.saturating_sub(t0.elapsed())) {
            bail!("stack {prefix} did not apply policy commands within {timeout:?}");
        }
        Ok(obs)
    }

    /// Waits until the last `cycles` traces were all applied policy commands.
    pub fn wait_applied(&mut self, cycles: usize, timeout: Duration) -> bool {
        self.until(timeout, |l| {
            l.traces.len() >= cycles
                && l.traces[l.traces.len() - cycles..]
                    .iter()
                    .all(|t| t.verdict == verdict::APPLIED)
        })
    }

    /// Waits for the start of `phase` (simulator truth), then a random part of it; true when
    /// the leg is still in `phase` then.
    pub fn wait_phase(&mut self, phase: GaitPhase, rng: &mut impl Rng, timeout: Duration) -> bool {
        let want = u8::from(phase == GaitPhase::Stance);
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            let n = self.log.traces.len();
            // The phase must begin after now: wait for the opposite phase, then for `phase`.
            if !self.until(timeout, |l| {
                l.traces.len() > n && l.traces.last().is_some_and(|t| t.truth_stance != want)
            }) {
                return false;
            }
            if !self.until(timeout, |l| {
                l.traces.last().is_some_and(|t| t.truth_stance == want)
            }) {
                return false;
            }
            // Stance lasts about 0.8 s and swing 0.5 s in level walking.
            let max_ms = if want == 1 { 400 } else { 250 };
            self.run_for(Duration::from_millis(rng.random_range(0..max_ms)));
            if self
                .log
                .traces
                .last()
                .is_some_and(|t| t.truth_stance == want && t.armed == 1)
            {
                return true;
            }
        }
        false
    }

    /// Requests hook fault `kind` for `duration_ms` with `param` (0: the hook's default), of
    /// every inference channel for an infer fault.
    pub fn inject(&mut self, kind: FaultKind, duration_ms: u32, param: f32) -> anyhow::Result<()> {
        self.inject_on(kind, duration_ms, param, 0)
    }

    /// [`Observer::inject`] for one inference channel only: `channel` 0 every one, `k + 1`
    /// channel `k` (`osl_msgs::FaultCommand::channel`).
    pub fn inject_on(
        &mut self,
        kind: FaultKind,
        duration_ms: u32,
        param: f32,
        channel: u8,
    ) -> anyhow::Result<()> {
        self.seq += 1;
        let cmd = FaultCommand {
            seq: self.seq,
            t_mono_ns: osl_rt::now_ns(),
            duration_ms,
            param,
            target: kind.target() as u8,
            fault: kind as u8,
            channel,
            _reserved: [0; 5],
        };
        // Asked by name, not by counting receivers: the logger records fault requests too, so a
        // delivered request says nothing about whether the target's hooks exist.
        let target = target_name(kind);
        if !self
            .bus
            .subscriber_nodes(&self.faults)
            .iter()
            .any(|n| n.name == target)
        {
            bail!(
                "{target} does not listen for fault requests: is `[faults] enabled = true` in the stack's config?"
            );
        }
        self.faults.update_connections();
        self.faults.send(&cmd)?;
        Ok(())
    }
}

/// Sends a hook fault to stack `prefix` from a fresh node (the `osl-fault inject` command).
pub fn inject_once(
    prefix: &str,
    kind: FaultKind,
    duration_ms: u32,
    param: f32,
) -> anyhow::Result<()> {
    let mut o = Observer::open(prefix)?;
    // The services' subscribers must see the new publisher before the request is sent.
    std::thread::sleep(Duration::from_millis(50));
    o.inject(kind, duration_ms, param)?;
    // Stay on the bus until the request has been taken.
    std::thread::sleep(Duration::from_millis(50));
    Ok(())
}
