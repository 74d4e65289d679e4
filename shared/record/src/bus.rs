//! Every topic of the stack, subscribed at once: what the recorder and the live bridge both
//! read (read-only: nothing here publishes).

use osl_ipc::{Bus, IpcError, Subscriber, topic};
use osl_msgs::{
    ActuatorCommand, CycleTrace, Estimate, FaultCommand, JudgeCard, OperatorMode, SensorFrame,
    ServiceStatus, SupervisorState,
};

use crate::record::BusMsg;

/// One subscriber per recorded topic ([`crate::record::Channel::ALL`]).
pub struct Topics {
    frames: Subscriber<SensorFrame>,
    commands: Subscriber<ActuatorCommand>,
    commands_b: Subscriber<ActuatorCommand>,
    estimates: Subscriber<Estimate>,
    status: Subscriber<ServiceStatus>,
    supervisor: Subscriber<SupervisorState>,
    traces: Subscriber<CycleTrace>,
    faults: Subscriber<FaultCommand>,
    judge: Subscriber<JudgeCard>,
    operator: Subscriber<OperatorMode>,
}

impl Topics {
    /// Subscribes to every topic with room for `buffer` samples each.
    pub fn open(bus: &Bus, buffer: usize) -> Result<Topics, IpcError> {
        let n = buffer;
        Ok(Topics {
            frames: bus.subscriber_with_buffer(&topic::SENSOR_FRAME, n)?,
            commands: bus.subscriber_with_buffer(&topic::COMMAND, n)?,
            commands_b: bus.subscriber_with_buffer(&topic::COMMAND_B, n)?,
            estimates: bus.subscriber_with_buffer(&topic::ESTIMATE, n)?,
            status: bus.subscriber_with_buffer(&topic::STATUS, n)?,
            supervisor: bus.subscriber_with_buffer(&topic::SUPERVISOR_STATE, n)?,
            traces: bus.subscriber_with_buffer(&topic::CYCLE_TRACE, n)?,
            faults: bus.subscriber_with_buffer(&topic::FAULT, n)?,
            judge: bus.subscriber_with_buffer(&topic::JUDGE, n)?,
            operator: bus.subscriber_with_buffer(&topic::OPERATOR_MODE, n)?,
        })
    }

    /// Waits for the next sensor frame until `deadline_ns` (CLOCK_MONOTONIC): the stack's pace.
    pub fn wait_frame_until(&self, deadline_ns: u64) {
        let _ = self.frames.wait_until(deadline_ns);
    }

    /// Takes every waiting message off the bus, oldest first per topic.
    pub fn drain(&self, mut each: impl FnMut(BusMsg)) {
        while let Ok(Some(m)) = self.frames.try_recv() {
            each(BusMsg::Frame(m));
        }
        while let Ok(Some(m)) = self.commands.try_recv() {
            each(BusMsg::Command(m));
        }
        while let Ok(Some(m)) = self.commands_b.try_recv() {
            each(BusMsg::CommandB(m));
        }
        while let Ok(Some(m)) = self.estimates.try_recv() {
            each(BusMsg::Estimate(m));
        }
        while let Ok(Some(m)) = self.status.try_recv() {
            each(BusMsg::Status(m));
        }
        while let Ok(Some(m)) = self.supervisor.try_recv() {
            each(BusMsg::Supervisor(m));
        }
        while let Ok(Some(m)) = self.traces.try_recv() {
            each(BusMsg::Trace(m));
        }
        while let Ok(Some(m)) = self.faults.try_recv() {
            each(BusMsg::Fault(m));
        }
        while let Ok(Some(m)) = self.judge.try_recv() {
            each(BusMsg::Judge(m));
        }
        while let Ok(Some(m)) = self.operator.try_recv() {
            each(BusMsg::Operator(m));
        }
    }
}
