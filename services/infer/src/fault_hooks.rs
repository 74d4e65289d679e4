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
    /// The fault, and the frames it acts on: published from its request's send time until
    /// the request's duration is over. Judged by the frame's time stamp, not by when this
    /// process answers it, so that the live and the standby infer corrupt the same frames.
    active: Option<(CommandFault, u64, u64)>,
    ctx: CommandCtx,
    injected: u64,
    /// This process's command channel: a request for the other channel only is not for it.
    channel: u8,
}

impl InferHooks {
    /// Subscribes to the fault topic for the infer on command `channel`; `ctx` scales the
    /// faults (torque limit, body mass, period).
    pub fn open(bus: &Bus, channel: u8, ctx: CommandCtx) -> Result<Self, osl_ipc::IpcError> {
        Ok(InferHooks {
            requests: bus.subscriber::<FaultCommand>(&topic::FAULT)?,
            last: (0, 0),
            active: None,
            ctx,
            injected: 0,
            channel,
        })
    }

    /// Requests acted on so far.
    pub fn injected(&self) -> u64 {
        self.injected
    }

    fn poll(&mut self) {
        while let Ok(Some(r)) = self.requests.try_recv() {
            let for_me = r.channel == 0 || r.channel == self.channel + 1;
            if r.target != ServiceKind::Infer as u8 || !for_me || (r.t_mono_ns, r.seq) <= self.last
            {
                continue;
            }
            self.last = (r.t_mono_ns, r.seq);
            match FaultKind::from_u8(r.fault) {
                Some(FaultKind::Clear) => self.active = None,
                Some(k) if k.target() == ServiceKind::Infer => {
                    let until = r.t_mono_ns + u64::from(r.duration_ms) * 1_000_000;
                    self.active = Some((CommandFault::new(k, r.param), r.t_mono_ns, until));
                    self.injected += 1;
                }
                _ => {}
            }
        }
    }

    /// The fault acting on `frame`, if any (new requests taken first; an expired one dropped).
    fn acting(&mut self, frame: &SensorFrame) -> Option<&mut CommandFault> {
        self.poll();
        let t = frame.t_mono_ns;
        if self
            .active
            .as_ref()
            .is_some_and(|(_, _, until)| t >= *until)
        {
            self.active = None;
        }
        match self.active.as_mut() {
            Some((f, start, _)) if t >= *start && frame.valid & valid::SIM_TRUTH != 0 => Some(f),
            _ => None,
        }
    }

    /// The swing-horizon shift the policy is to apply to `frame` (steps; 0 without an active
    /// [`FaultKind::HorizonShift`]): asked before the policy's step.
    pub fn horizon_shift(&mut self, frame: &SensorFrame) -> usize {
        let ctx = self.ctx;
        self.acting(frame)
            .map_or(0, |f| f.horizon_shift_steps(&ctx))
    }

    /// Corrupts `cmd` (already stamped with the frame's seq) per the active fault.
    pub fn apply(&mut self, frame: &SensorFrame, cmd: &mut ActuatorCommand) -> Effect {
        cmd.fault_mark = 0;
        let ctx = self.ctx;
        self.acting(frame)
            .map_or(Effect::None, |f| f.apply(cmd, &ctx))
    }
}
