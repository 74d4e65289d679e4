//! On-policy stance data (DAgger, Ross, Gordon & Bagnell 2011): the training subjects walk new
//! circuits with the TCN policy in the loop (the leg's control cycle, gate and checks included, as deployed), and
//! every visited state is labelled with what the demonstrator would have done there.
//!
//! Why: a network trained only on the demonstrator's own trajectories has never seen the states
//! its small errors lead to. Our stance model under-predicts knee extension torque on its own
//! states, the knee flexes further than in any demonstration, and on shallow ramps it buckles
//! (`reports/paper/`). The demonstrator is an impedance law, a function of the current state
//! and its own phase, so it can label any state: its command for the frame, evaluated at the
//! joint state the cycle ended in and clamped like the actuators clamp it, is the on-policy
//! counterpart of the delivered torque the demonstrations record (`tau_*`), and the label is
//! that torque [`STANCE_LEAD`](crate::dataset::STANCE_LEAD) samples later, exactly as in the
//! demonstrations.
//!
//!
//! The swing model's labels are future joint angles, a trajectory, which the states the TCN led
//! to do not tell by themselves: the angles that followed are the running policy's own. So at
//! every sample in the swing phase the simulated world is forked and the demonstrator drives the
//! fork for the 300 ms horizon ([`demonstrator_rollout`]); the angles it reaches are the labels.
//! Without them the swing network only ever learns from swings the demonstrator drove, never
//! from the over-flexed swings its own commands produce, and it has no answer to them: on the
//! demo circuit its knee reached 1.6 rad in stair-descent swings (the demonstrator's 0.8) and
//! landed flexed.

use std::ops::RangeInclusive;

use osl_backends::SimBackend;
use osl_config::RtConfig;
use osl_control::gate::JointLimits;
use osl_control::impedance::ImpedanceController;
use osl_control::tcn_law::phase::PhaseMachine;
use osl_cycle::Backend;
use osl_loop::{ClosedLoop, SafeEpisodes, config_for};
use osl_msgs::{ActuatorCommand, Estimate, Mode, Phase, SWING_HORIZON, SensorFrame};
use osl_policy::{ControlPolicy, ImpedancePolicy};
use osl_sim::SubjectParams;

use crate::dataset::{
    GenConfig, Recording, RecordingBuilder, SubjectInfo, SwingLabels, max_samples, subject_circuit,
    walking,
};

/// Samples before a fall that are left out of training, besides the
/// [`FALL_MARGIN`](crate::dataset::FALL_MARGIN) after it: the simulator catches the person at
/// the fall, and the last instants before that already carry the catch's discontinuity. The
/// approach to the fall stays in: those are the states where the demonstrator's corrective
/// torque matters most.
pub const PRE_FALL_MARGIN: usize = 10;

/// Circuit seed of on-policy round `round` (1, 2, …): a different circuit from the subject's
/// demonstration (round 0) and from every other round.
pub fn round_seed(seed: u64, round: u8) -> u64 {
    seed ^ (u64::from(round) << 48) ^ 0x0DA6_6E70_0000_0000
}

/// The knee and ankle angles the leg reaches 1..[`SWING_HORIZON`] cycles from now when the
/// demonstrator `demo` (in the internal state it has after the frames so far) drives `world`, a
/// fork of the simulated leg the caller made, from cycle `seq` on: the demonstrator's answer to
/// the state, as a trajectory. The fork's commands pass what the gate does to an accepted command
/// (clamped into `limits`, knee and ankle, then the joint-state guard at the frame's joint state)
/// and go to the simulated actuators, which clamp the torque.
pub fn demonstrator_rollout(
    mut world: SimBackend,
    mut demo: ImpedancePolicy,
    seq: u64,
    period_ns: u64,
    limits: &[JointLimits; 2],
) -> SwingLabels {
    let mut frame = SensorFrame::default();
    let mut cmd = ActuatorCommand::default();
    let mut est = Estimate::default();
    let period_s = period_ns as f32 * 1e-9;
    let angles: [[f32; 2]; SWING_HORIZON] = std::array::from_fn(|k| {
        let s = seq + k as u64;
        world.sense(&mut frame);
        world.stamp(&mut frame, s, s * period_ns);
        demo.step(&frame, &mut cmd, &mut est);
        let [kl, al] = limits;
        let knee = kl.accept(&cmd.knee, frame.knee_pos(), frame.knee_vel());
        let ankle = al.accept(&cmd.ankle, frame.ankle_pos(), frame.ankle_vel());
        world.actuate(&knee, &ankle, period_s);
        let js = world.simulator().joint_state();
        [js[0], js[2]]
    });
    [angles.map(|a| a[0]), angles.map(|a| a[1])]
}

/// SAFE episodes forced on an on-policy walk ([`osl_loop::SafeEpisodes`]): the supervisor's
/// latch and re-arm as deployed, so that the rounds also record the states the policy meets when
/// it takes the leg back from the safe law, labelled like all others. Off for the shipped models
/// (`osl-ml all --dagger-safe-gap-s`, default 0): since the supervisor re-arms at a landing, the
/// shipped pair takes the leg back without a fall (`tools/loop/tests/resume.rs`). While it still
/// re-armed in swing, a pair trained with episodes every 6 s fell after 17 of 306 re-arms on the
/// demo circuit, the shipped pair after 31 of 308.
#[derive(Debug, Clone)]
pub struct EpisodePlan {
    /// Cycles from a re-arm (or the start) to the next episode, drawn uniformly.
    pub gap_cycles: RangeInclusive<u64>,
    /// Length of an episode's miss burst, cycles, drawn uniformly.
    pub len_cycles: RangeInclusive<u64>,
}

/// One on-policy walk: whom, which round, how far, and with which SAFE episodes.
#[derive(Debug, Clone)]
pub struct OnPolicyWalk {
    /// Training subject (the same person as in the demonstrations).
    pub id: u8,
    /// Round number (1, 2, …; the validation walks have their own).
    pub round: u8,
    /// Walking strides.
    pub strides: u32,
    /// Forced SAFE episodes, if any.
    pub episodes: Option<EpisodePlan>,
}

/// Walks `walk.id` over a new circuit of `walk.strides` walking strides with the policy
/// `make_policy` builds for the subject's config driving the leg and the demonstrator in shadow;
/// returns the recording with [`SubjectInfo::on_policy_round`] = `walk.round`. `progress` gets
/// the stride count as it grows.
pub fn record_on_policy(
    rt: &RtConfig,
    demo: &GenConfig,
    walk: &OnPolicyWalk,
    make_policy: &dyn Fn(&RtConfig) -> anyhow::Result<Box<dyn ControlPolicy>>,
    mut progress: impl FnMut(u32),
) -> anyhow::Result<Recording> {
    let (id, round, strides) = (walk.id, walk.round, walk.strides);
    let subject = SubjectParams::sample(demo.seed, id);
    let seed = round_seed(demo.seed, round);
    let circuit = subject_circuit(seed, id, strides);
    let mut cfg = config_for(rt, &subject);
    if let Some(sim) = cfg.sim.as_mut() {
        sim.seed = seed ^ u64::from(id).wrapping_mul(0x9E37_79B9);
    }
    let mass = subject.mass_kg;
    let backend = SimBackend::for_subject(&cfg, subject, circuit)?;
    let shadow = ImpedancePolicy(ImpedanceController::new(
        demo.demonstrator(id).clone(),
        mass,
    ));
    // A second copy of the shadow, stepped on the same frames (so in the same state), that the
    // swing rollouts fork from.
    let mut twin = shadow.clone();
    let (mut twin_cmd, mut twin_est) = (ActuatorCommand::default(), Estimate::default());
    let period_ns = cfg.period_ns();
    let limits = osl_cycle::joint_limits(&cfg);
    let mut lp = ClosedLoop::new(&cfg, backend, make_policy(&cfg)?, Some(Box::new(shadow)));
    let mut episodes = walk.episodes.as_ref().map(|p| {
        SafeEpisodes::new(
            &cfg,
            seed ^ u64::from(id).wrapping_mul(0x5AFE),
            p.gap_cycles.clone(),
            p.len_cycles.clone(),
        )
    });
    let mut pm = PhaseMachine::new(demo.rt.phase.thresholds(), mass);
    let mut rec = RecordingBuilder::default();
    // The demonstrator's torque at each visited state, Nm/kg (the on-policy `tau_*`).
    let mut demo_tau: [Vec<f32>; 2] = [Vec::new(), Vec::new()];
    let max_samples = max_samples(strides);
    // The true angles at the frame's instant are those the previous cycle ended in.
    let js = lp.simulator().joint_state();
    let mut angles = [js[0], js[2]];
    let (mut falls, mut t, mut last_reported) = (0u32, 0u64, 0u32);
    while walking(&lp.simulator().stats()) < strides && t < max_samples {
        let before = (lp.backend().clone(), twin.clone(), lp.next_seq());
        let tick = match episodes.as_mut() {
            Some(e) => e.step(&mut lp).0,
            None => lp.step(),
        };
        let frame = lp.frame();
        twin.step(frame, &mut twin_cmd, &mut twin_est);
        if tick.falls > falls {
            falls = tick.falls;
            rec.fall();
        }
        let phase = pm.step(frame.axial_load_n, frame.t_mono_ns);
        rec.push(frame, phase as u8, angles, tick.tau_nm.map(|x| x / mass));
        if phase == Phase::Swing {
            let (world, demo_then, seq) = before;
            rec.set_swing_labels(demonstrator_rollout(
                world, demo_then, seq, period_ns, &limits,
            ));
        }
        for (d, x) in demo_tau.iter_mut().zip(tick.shadow.tau_at_state_nm) {
            d.push(x / mass);
        }
        angles = tick.angles_rad;
        t += 1;
        let w = walking(&lp.simulator().stats());
        if w != last_reported {
            last_reported = w;
            progress(w);
        }
    }
    let sim = lp.simulator();
    let info = SubjectInfo::of(id, &subject, &sim.stats(), sim.scorecard(), round);
    Ok(rec.finish(info, Some(demo_tau), PRE_FALL_MARGIN))
}

/// What one on-policy round saw (for the report): the running stance model's falls on the
/// training subjects are the learning curve of the rounds.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RoundSummary {
    /// Round number from 1.
    pub round: u8,
    /// Subjects walked.
    pub subjects: usize,
    /// Walking strides per mode (LW, RA, RD, SA, SD), all subjects.
    pub strides: [u32; 5],
    /// Falls per mode (LW, RA, RD, SA, SD), all subjects.
    pub falls: [u32; 5],
    /// Falls while standing, all subjects.
    pub standing_falls: u32,
    /// Steady strides the gait judge scored per mode (LW, RA, RD, SA, SD), all subjects.
    pub steady: [u32; 5],
    /// Of those, the strides that walk well.
    pub steady_walks_well: [u32; 5],
    /// Samples recorded.
    pub samples: usize,
    /// Wall time, s.
    pub wall_s: f64,
}

impl RoundSummary {
    /// Every fall, walking and standing.
    pub fn total_falls(&self) -> u32 {
        self.falls.iter().sum::<u32>() + self.standing_falls
    }

    /// Share of the steady strides, over every mode, that walk well (0 with none).
    pub fn share_walking_well(&self) -> f64 {
        let n: u32 = self.steady.iter().sum();
        if n == 0 {
            0.0
        } else {
            f64::from(self.steady_walks_well.iter().sum::<u32>()) / f64::from(n)
        }
    }

    /// Orders candidates by the gait judge: fewer falls (buckles, trips, missed steps) first,
    /// then a larger share of steady strides walking well.
    pub fn better_than(&self, other: &RoundSummary) -> bool {
        let (a, b) = (self.total_falls(), other.total_falls());
        a < b || (a == b && self.share_walking_well() > other.share_walking_well())
    }

    /// Totals over `recs` (the recordings of one round).
    pub fn of(round: u8, recs: &[Recording], wall_s: f64) -> Self {
        let mut strides = [0u32; 5];
        let mut falls = [0u32; 5];
        let mut standing_falls = 0;
        let (mut steady, mut steady_walks_well) = ([0u32; 5], [0u32; 5]);
        for r in recs {
            standing_falls += r.info.falls_per_mode[Mode::Standing as usize];
            for (k, m) in Mode::WALKING.iter().enumerate() {
                strides[k] += r.info.strides[*m as usize];
                falls[k] += r.info.falls_per_mode[*m as usize];
                steady[k] += r.info.steady[*m as usize];
                steady_walks_well[k] += r.info.steady_walks_well[*m as usize];
            }
        }
        RoundSummary {
            round,
            subjects: recs.len(),
            strides,
            falls,
            standing_falls,
            steady,
            steady_walks_well,
            samples: recs.iter().map(Recording::len).sum(),
            wall_s,
        }
    }
}

/// Which subjects one on-policy round walks, and how.
#[derive(Debug, Clone)]
pub struct RoundPlan<'a> {
    /// Training subjects (ids of the demonstration dataset).
    pub ids: &'a [u8],
    /// Round number from 1.
    pub round: u8,
    /// Walking strides per subject.
    pub strides: u32,
    /// Worker threads.
    pub threads: usize,
    /// Forced SAFE episodes in every walk, if any.
    pub episodes: Option<EpisodePlan>,
}

/// Runs [`record_on_policy`] for every subject of `plan` on its worker threads; the result is in
/// `plan.ids` order whatever the scheduling. `progress` gets strides walked so far in this call.
pub fn record_round(
    rt: &RtConfig,
    demo: &GenConfig,
    plan: RoundPlan<'_>,
    make_policy: &(dyn Fn(&RtConfig) -> anyhow::Result<Box<dyn ControlPolicy>> + Sync),
    progress: &(dyn Fn(u64) + Sync),
) -> anyhow::Result<Vec<Recording>> {
    let RoundPlan {
        ids,
        round,
        strides,
        threads,
        ref episodes,
    } = plan;
    let next = std::sync::atomic::AtomicUsize::new(0);
    let walked = std::sync::atomic::AtomicU64::new(0);
    let slots: std::sync::Mutex<Vec<Option<anyhow::Result<Recording>>>> =
        std::sync::Mutex::new((0..ids.len()).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..threads.max(1) {
            s.spawn(|| {
                loop {
                    let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(&id) = ids.get(k) else { break };
                    let mut last = 0u32;
                    let walk = OnPolicyWalk {
                        id,
                        round,
                        strides,
                        episodes: episodes.clone(),
                    };
                    let r = record_on_policy(rt, demo, &walk, make_policy, |n| {
                        let all = walked
                            .fetch_add(u64::from(n - last), std::sync::atomic::Ordering::Relaxed)
                            + u64::from(n - last);
                        last = n;
                        progress(all);
                    });
                    slots.lock().unwrap_or_else(|e| e.into_inner())[k] = Some(r);
                }
            });
        }
    });
    slots
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(anyhow::anyhow!("an on-policy worker died"))))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(falls: u32, steady_walks_well: u32) -> RoundSummary {
        RoundSummary {
            round: 1,
            subjects: 2,
            strides: [10; 5],
            falls: [falls, 0, 0, 0, 0],
            standing_falls: 0,
            steady: [10; 5],
            steady_walks_well: [steady_walks_well, 10, 10, 10, 10],
            samples: 0,
            wall_s: 0.0,
        }
    }

    #[test]
    fn the_judge_prefers_fewer_falls_then_more_steady_strides_walking_well() {
        // A candidate that walks better but falls more loses.
        assert!(summary(0, 0).better_than(&summary(1, 10)));
        assert!(!summary(1, 10).better_than(&summary(0, 0)));
        // Equal falls: the larger share of steady strides walking well wins.
        assert!(summary(2, 8).better_than(&summary(2, 5)));
        assert!(!summary(2, 5).better_than(&summary(2, 8)));
        // A full tie is not better (the selection then keeps the later candidate).
        assert!(!summary(2, 5).better_than(&summary(2, 5)));
    }
}
