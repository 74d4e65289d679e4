//! The positive control's leg: a stiff tracker of the user's own reference, shared by the
//! `reference_tracker` test and the `speed` bench.

use osl_msgs::{JointCommand, SensorFrame};
use osl_sim::Simulator;

/// Control period, s.
pub const DT: f32 = 0.01;

/// Tracks the reference with 600 Nm/rad, the reference's velocity and, in stance, its moments.
#[derive(Default)]
pub struct Tracker {
    frame: SensorFrame,
    prev: Option<(f32, f32)>,
}

impl Tracker {
    /// One control period of `sim` (sense, command, step) for a user of `mass` kg.
    pub fn step(&mut self, sim: &mut Simulator, mass: f32) {
        sim.sense(&mut self.frame);
        let r = sim.reference();
        let stance = self.frame.truth.stance == 1;
        let ff = |t: f32| if stance { t * mass } else { 0.0 };
        // The reference's velocity (backward difference): damping toward zero velocity would drag
        // a fast swing behind the reference.
        let (kv, av) = self.prev.map_or((0.0, 0.0), |(k, a)| {
            ((r.knee_rad - k) / DT, (r.ankle_rad - a) / DT)
        });
        self.prev = Some((r.knee_rad, r.ankle_rad));
        let knee = JointCommand::impedance(r.knee_rad, kv, 600.0, 10.0, ff(r.knee_tau_nm_per_kg));
        let ankle = JointCommand::impedance(r.ankle_rad, av, 600.0, 6.0, ff(r.ankle_tau_nm_per_kg));
        sim.step(&knee, &ankle, DT);
    }
}
