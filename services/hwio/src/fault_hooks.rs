//! Sensor fault-injection hooks (simulator only): `osl-fault` requests arrive over the bus and
//! corrupt the frame after the backend filled it, before hwio's plausibility checks see it.
//!
//! Compiled in, but constructed only when the rt-config says `[faults] enabled = true`, which
//! the config loader refuses unless hwio runs the simulator, and [`crate::Hwio::new`] refuses
//! on any backend that is not simulated.

use osl_ipc::{Bus, Subscriber, topic};
use osl_msgs::{FaultCommand, FaultKind, SensorFrame, ServiceKind, ch};

/// Full-scale axial reading of the simulated load cell, N (what a saturated cell reports).
pub const LOADCELL_FULL_SCALE_N: f32 = 4500.0;

/// The active sensor fault and how to apply it.
pub struct SensorHooks {
    requests: Subscriber<FaultCommand>,
    /// (send time, request seq) of the newest request acted on: every `osl-fault` process
    /// numbers its requests from 1, so the seq alone would drop a second injector's request;
    /// CLOCK_MONOTONIC orders requests of all injectors on the machine.
    last: (u64, u64),
    active: Option<(FaultKind, f32, u64)>,
    stuck: Option<SensorFrame>,
    cycle: u64,
    injected: u64,
}

impl SensorHooks {
    /// Subscribes to the fault topic of `bus`.
    pub fn open(bus: &Bus) -> Result<Self, osl_ipc::IpcError> {
        Ok(SensorHooks {
            requests: bus.subscriber::<FaultCommand>(&topic::FAULT)?,
            last: (0, 0),
            active: None,
            stuck: None,
            cycle: 0,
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
                Some(FaultKind::Clear) => self.active = None,
                Some(k) if k.target() == ServiceKind::Hwio => {
                    let until = r.t_mono_ns + u64::from(r.duration_ms) * 1_000_000;
                    self.active = Some((k, r.param, until));
                    self.stuck = None;
                    self.injected += 1;
                }
                _ => {}
            }
        }
        self.cycle += 1;
        let Some((kind, param, until)) = self.active else {
            return false;
        };
        if now >= until {
            self.active = None;
            return false;
        }
        match kind {
            FaultKind::SensorDropout => frame.valid = 0,
            FaultKind::SensorStuck => {
                // The readings stick; the simulator's truth (for evaluation) stays current.
                let truth = frame.truth;
                *frame = *self.stuck.get_or_insert(*frame);
                frame.truth = truth;
            }
            FaultKind::SensorSpike => {
                if !self.cycle.is_multiple_of(2) {
                    return false;
                }
                let p = if param > 0.0 { param } else { 40.0 };
                frame.channels[ch::KNEE_VEL] += p;
                frame.channels[ch::LC_FZ] += 25.0 * p;
                frame.axial_load_n = frame.channels[ch::LC_FZ];
            }
            FaultKind::SensorNaN => {
                frame.channels[ch::KNEE_POS] = f32::NAN;
                frame.channels[ch::KNEE_VEL] = f32::NAN;
            }
            FaultKind::LoadSaturation => {
                frame.channels[ch::LC_FZ] = LOADCELL_FULL_SCALE_N;
                frame.axial_load_n = LOADCELL_FULL_SCALE_N;
            }
            _ => return false,
        }
        true
    }
}
