//! Inference fault-injection hooks: `osl-fault` requests arrive over the bus and corrupt the
//! command after the policy computed it (late, NaN, out of range, frozen, wrong seq). Crash and
//! hang are injected from outside (SIGKILL, SIGSTOP) and need no hook.
//!
//! Compiled in, constructed only when the rt-config says `[faults] enabled = true` (refused by
//! the config loader unless hwio runs the simulator), and acting only on frames that carry the
//! simulator's truth bit: a frame from a real leg never meets an armed hook.

use osl_ipc::{Bus, Subscriber, topic};
use osl_msgs::{
    ActuatorCommand, FaultCommand, FaultKind, JointCommand, SensorFrame, ServiceKind, valid,
};

/// The active inference fault.
pub struct InferHooks {
    requests: Subscriber<FaultCommand>,
    /// (send time, request seq) of the newest request acted on: every `osl-fault` process
    /// numbers its requests from 1, so the seq alone would drop a second injector's request;
    /// CLOCK_MONOTONIC orders requests of all injectors on the machine.
    last: (u64, u64),
    active: Option<(FaultKind, f32, u64)>,
    frozen: Option<(JointCommand, JointCommand)>,
    knee_torque_limit_nm: f32,
    injected: u64,
}

/// What the hook wants done with this answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Effect {
    /// Publish as is.
    None,
    /// Sleep this long before publishing.
    Delay(std::time::Duration),
}

impl InferHooks {
    /// Subscribes to the fault topic; `knee_torque_limit_nm` scales the out-of-range fault.
    pub fn open(bus: &Bus, knee_torque_limit_nm: f32) -> Result<Self, osl_ipc::IpcError> {
        Ok(InferHooks {
            requests: bus.subscriber::<FaultCommand>(&topic::FAULT)?,
            last: (0, 0),
            active: None,
            frozen: None,
            knee_torque_limit_nm,
            injected: 0,
        })
    }

    /// Requests acted on so far.
    pub fn injected(&self) -> u64 {
        self.injected
    }

    fn poll(&mut self, now: u64) {
        while let Ok(Some(r)) = self.requests.try_recv() {
            if r.target != ServiceKind::Infer as u8 || (r.t_mono_ns, r.seq) <= self.last {
                continue;
            }
            self.last = (r.t_mono_ns, r.seq);
            match FaultKind::from_u8(r.fault) {
                Some(FaultKind::Clear) => self.active = None,
                Some(k) if k.target() == ServiceKind::Infer => {
                    let until = r.t_mono_ns + u64::from(r.duration_ms) * 1_000_000;
                    self.active = Some((k, r.param, until));
                    self.frozen = None;
                    self.injected += 1;
                }
                _ => {}
            }
        }
        if self.active.is_some_and(|(_, _, until)| now >= until) {
            self.active = None;
        }
    }

    /// Corrupts `cmd` (already stamped with the frame's seq) per the active fault.
    pub fn apply(&mut self, frame: &SensorFrame, cmd: &mut ActuatorCommand, now: u64) -> Effect {
        self.poll(now);
        cmd.fault_mark = 0;
        let Some((kind, param, _)) = self.active else {
            return Effect::None;
        };
        if frame.valid & valid::SIM_TRUTH == 0 {
            return Effect::None;
        }
        cmd.fault_mark = 1;
        match kind {
            FaultKind::Late => {
                let ms = if param > 0.0 { param } else { 8.0 };
                return Effect::Delay(std::time::Duration::from_secs_f32(ms / 1000.0));
            }
            FaultKind::NaN => cmd.knee.tau_ff_nm = f32::NAN,
            FaultKind::OutOfRange => {
                let k = if param > 0.0 { param } else { 10.0 };
                cmd.knee = JointCommand::torque(-k * self.knee_torque_limit_nm);
            }
            FaultKind::Frozen => {
                let (k, a) = *self.frozen.get_or_insert((cmd.knee, cmd.ankle));
                cmd.knee = k;
                cmd.ankle = a;
            }
            FaultKind::WrongSeq => cmd.seq = cmd.seq.wrapping_sub(1),
            _ => cmd.fault_mark = 0,
        }
        Effect::None
    }
}
