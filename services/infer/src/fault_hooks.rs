//! Inference fault-injection hooks: `osl-fault` requests arrive over the bus and corrupt the
//! command after the policy computed it (`osl_faults::CommandFault`: late, NaN, out of range,
//! frozen, wrong seq, and the in-range bias, gain, sign flip and drift), or the swing horizon
//! inside the policy before it steps (the in-range horizon shift). Crash and
//! hang are injected from outside (SIGKILL, SIGSTOP) and need no hook.
//!
//! Compiled in, constructed only when the rt-config says `[faults] enabled = true` (refused by
//! the config loader unless hwio runs the simulator), and acting only on frames that carry the
//! simulator's truth bit: a frame from a real leg never meets an armed hook.

use osl_faults::{CommandCtx, CommandFault};
use osl_ipc::{Bus, Subscriber, topic};
use osl_msgs::{ActuatorCommand, FaultCommand, FaultKind, SensorFrame, ServiceKind, valid};

pub use osl_faults::Effect;

/// The active inference fault.
pub struct InferHooks {
    requests: Subscriber<FaultCommand>,
    /// (send time, request seq) of the newest request acted on: every `osl-fault` process
    /// numbers its requests from 1, so the seq alone would drop a second injector's request;
    /// CLOCK_MONOTONIC orders requests of all injectors on the machine.
    last: (u64, u64),
    active: Option<(CommandFault, u64)>,
    ctx: CommandCtx,
    injected: u64,
}

impl InferHooks {
    /// Subscribes to the fault topic; `ctx` scales the faults (torque limit, body mass, period).
    pub fn open(bus: &Bus, ctx: CommandCtx) -> Result<Self, osl_ipc::IpcError> {
        Ok(InferHooks {
            requests: bus.subscriber::<FaultCommand>(&topic::FAULT)?,
            last: (0, 0),
            active: None,
            ctx,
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
                    self.active = Some((CommandFault::new(k, r.param), until));
                    self.injected += 1;
                }
                _ => {}
            }
        }
        if self.active.as_ref().is_some_and(|(_, until)| now >= *until) {
            self.active = None;
        }
    }

    /// The swing-horizon shift the policy is to apply to `frame` (steps; 0 without an active
    /// [`FaultKind::HorizonShift`]): asked before the policy's step.
    pub fn horizon_shift(&mut self, frame: &SensorFrame, now: u64) -> usize {
        self.poll(now);
        match self.active.as_ref() {
            Some((f, _)) if frame.valid & valid::SIM_TRUTH != 0 => f.horizon_shift_steps(&self.ctx),
            _ => 0,
        }
    }

    /// Corrupts `cmd` (already stamped with the frame's seq) per the active fault.
    pub fn apply(&mut self, frame: &SensorFrame, cmd: &mut ActuatorCommand, now: u64) -> Effect {
        self.poll(now);
        cmd.fault_mark = 0;
        match self.active.as_mut() {
            Some((f, _)) if frame.valid & valid::SIM_TRUTH != 0 => f.apply(cmd, &self.ctx),
            _ => Effect::None,
        }
    }
}
