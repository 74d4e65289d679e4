//! Sensor fault-injection hooks (simulator only): `osl-fault` requests arrive over the bus and
//! corrupt the frame after the backend filled it, before hwio's plausibility checks see it.
//!
//! Compiled in, but constructed only when the rt-config says `[faults] enabled = true`, which
//! the config loader refuses unless hwio runs the simulator, and [`crate::Hwio::new`] refuses
//! on any backend that is not simulated.

use osl_faults::FrameFaults;
use osl_ipc::{Bus, Subscriber, topic};
use osl_msgs::{FaultCommand, FaultKind, SensorFrame, ServiceKind};

/// The active sensor fault and how to apply it.
pub struct SensorHooks {
    requests: Subscriber<FaultCommand>,
    /// (send time, request seq) of the newest request acted on: every `osl-fault` process
    /// numbers its requests from 1, so the seq alone would drop a second injector's request;
    /// CLOCK_MONOTONIC orders requests of all injectors on the machine.
    last: (u64, u64),
    active: Option<(FaultKind, f32, u64)>,
    frames: FrameFaults,
    mass_kg: f32,
    injected: u64,
}

impl SensorHooks {
    /// Subscribes to the fault topic of `bus`; `mass_kg` (the user's) scales load offsets.
    pub fn open(bus: &Bus, mass_kg: f32) -> Result<Self, osl_ipc::IpcError> {
        Ok(SensorHooks {
            requests: bus.subscriber::<FaultCommand>(&topic::FAULT)?,
            last: (0, 0),
            active: None,
            frames: FrameFaults::default(),
            mass_kg,
            injected: 0,
        })
    }

    /// Requests acted on so far.
    pub fn injected(&self) -> u64 {
        self.injected
    }

    /// Hardware-fault bits an active [`FaultKind::HwFault`] makes hwio report at `now`
    /// (CLOCK_MONOTONIC ns), 0 otherwise.
    pub fn hw_fault(&self, now: u64) -> u8 {
        match self.active {
            Some((FaultKind::HwFault, param, until)) if now < until => {
                if (1.0..=255.0).contains(&param) {
                    param as u8
                } else {
                    osl_msgs::hw_fault::BUS
                }
            }
            _ => 0,
        }
    }

    /// Takes new requests and corrupts `frame` per the active fault (`now` in CLOCK_MONOTONIC
    /// ns); true when it did.
    pub fn apply(&mut self, frame: &mut SensorFrame, now: u64) -> bool {
        while let Ok(Some(r)) = self.requests.try_recv() {
            if r.target != ServiceKind::Hwio as u8 || (r.t_mono_ns, r.seq) <= self.last {
                continue;
            }
            self.last = (r.t_mono_ns, r.seq);
            match FaultKind::from_u8(r.fault) {
                Some(FaultKind::Clear) => {
                    self.active = None;
                    self.frames.clear();
                }
                Some(k) if k.target() == ServiceKind::Hwio => {
                    let until = r.t_mono_ns + u64::from(r.duration_ms) * 1_000_000;
                    self.active = Some((k, r.param, until));
                    self.frames.start(k, r.param);
                    self.injected += 1;
                }
                _ => {}
            }
        }
        if self.active.is_some_and(|(_, _, until)| now >= until) {
            self.active = None;
            self.frames.clear();
        }
        self.frames.apply(frame, self.mass_kg)
    }
}
