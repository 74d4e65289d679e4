//! The paper's controller: both TCNs stepped on every frame (so neither's history goes stale),
//! then the TCN control law (phase machine, stance torque with damping and wall, C1 swing fit).

use std::path::Path;

use anyhow::Context;
use osl_config::{ModelExec, ModelsCfg, RtConfig};
use osl_control::tcn_law::TcnLaw;
use osl_model::{ExecMode, Model, ModelError, Requirements, Role};
use osl_msgs::{
    ActuatorCommand, CommandSource, Estimate, JointCommand, Mode, N_CHANNELS, Phase, SWING_HORIZON,
    SensorFrame,
};

use crate::ControlPolicy;

/// The TCN policy.
pub struct TcnPolicy {
    stance: Model,
    swing: Model,
    law: TcnLaw,
    swing_in: [f32; N_CHANNELS + 1],
    horizon: [[f32; 2]; SWING_HORIZON],
    /// Injected horizon shift, samples (fault injection; 0 otherwise).
    shift: usize,
    refused: u64,
    nonfinite: u64,
    /// Torque and velocity set-point bounds per joint (knee, ankle) from `[limits]`.
    bounds: [(f32, f32); 2],
    /// The model [`ControlPolicy::finish`] still has to step for the current frame: the one
    /// whose output its command did not use.
    deferred: Option<Role>,
    /// The current frame's failure has been counted already.
    counted: bool,
    /// The deferred model's output was not finite: the next frame's command is withheld too,
    /// so a broken network goes to the safe law at its first non-finite output whichever phase
    /// the leg is in.
    deferred_nonfinite: bool,
}

fn exec(e: ModelExec) -> ExecMode {
    match e {
        ModelExec::Streaming => ExecMode::Streaming,
        ModelExec::FullWindow => ExecMode::FullWindow,
    }
}

impl TcnPolicy {
    /// Loads both models named by `[models]` (paths relative to `config_file`) and checks each
    /// card against its graph and against the paper's requirements; any mismatch is an error
    /// naming the file and the card field, before the leg can be armed.
    pub fn load(cfg: &RtConfig, config_file: &Path) -> anyhow::Result<Self> {
        let m = &cfg.models;
        let load = |role: Role, onnx: &Path, card: &Path| -> anyhow::Result<Model> {
            let onnx = ModelsCfg::resolve(config_file, onnx);
            let card = ModelsCfg::resolve(config_file, card);
            Model::load(&onnx, &card, &Requirements::paper(role), exec(m.exec)).with_context(|| {
                format!(
                    "{role} model {} with card {} (from [models] in {})",
                    onnx.display(),
                    card.display(),
                    config_file.display()
                )
            })
        };
        Ok(Self::from_models(
            cfg,
            load(Role::Stance, &m.stance_onnx, &m.stance_card)?,
            load(Role::Swing, &m.swing_onnx, &m.swing_card)?,
        ))
    }

    /// The policy on already validated models (the law's parameters come from `cfg`).
    pub fn from_models(cfg: &RtConfig, stance: Model, swing: Model) -> Self {
        TcnPolicy {
            stance,
            swing,
            law: TcnLaw::new(
                &cfg.tcn_law,
                cfg.phase.thresholds(),
                cfg.user.body_mass_kg as f32,
            ),
            swing_in: [0.0; N_CHANNELS + 1],
            horizon: [[0.0; 2]; SWING_HORIZON],
            shift: 0,
            refused: 0,
            nonfinite: 0,
            bounds: [&cfg.limits.knee, &cfg.limits.ankle]
                .map(|l| (l.torque_nm as f32, l.velocity_rad_s as f32)),
            deferred: None,
            counted: false,
            deferred_nonfinite: false,
        }
    }

    /// Steps the stance model on `frame`; its (knee, ankle) torque, Nm/kg, NaN on failure.
    fn step_stance(&mut self, frame: &SensorFrame, est: &mut Estimate) -> Option<bool> {
        let r = self.stance.step(&frame.channels).map(|o| [o[0], o[1]]);
        est.stance_tau_nm_per_kg = *r.as_ref().unwrap_or(&[f32::NAN; 2]);
        failure(&r)
    }

    /// Steps the swing model on `frame` into the horizon (NaN on failure).
    fn step_swing(&mut self, frame: &SensorFrame, est: &mut Estimate) -> Option<bool> {
        self.swing_in[..N_CHANNELS].copy_from_slice(&frame.channels);
        self.swing_in[N_CHANNELS] = frame.thigh_tilt_rad;
        let shift = self.shift;
        let r = self.swing.step(&self.swing_in).map(|o| {
            for (k, h) in self.horizon.iter_mut().enumerate() {
                let i = (k + shift).min(SWING_HORIZON - 1);
                *h = [o[2 * i], o[2 * i + 1]];
            }
        });
        let fail = failure(&r);
        if fail.is_some() {
            self.horizon = [[f32::NAN; 2]; SWING_HORIZON];
        }
        est.swing_horizon_rad = self.horizon;
        fail
    }

    /// Counts a failure of the current frame once (`Some(true)`: a non-finite output, else a
    /// refused sample).
    fn count(&mut self, nonfinite: bool) {
        if !self.counted {
            self.counted = true;
            if nonfinite {
                self.nonfinite += 1;
            } else {
                self.refused += 1;
            }
        }
    }
}

/// `c` with its feed-forward torque and velocity set-point clamped to `(torque, velocity)`.
fn saturate(mut c: JointCommand, (torque, velocity): (f32, f32)) -> JointCommand {
    c.tau_ff_nm = c.tau_ff_nm.clamp(-torque, torque);
    c.vel_rad_s = c.vel_rad_s.clamp(-velocity, velocity);
    c
}

/// What went wrong with one model's step, for the per-frame counts.
fn failure<T>(r: &Result<T, ModelError>) -> Option<bool> {
    match r {
        Ok(_) => None,
        Err(ModelError::OutputNotFinite { .. }) => Some(true),
        Err(_) => Some(false),
    }
}

impl ControlPolicy for TcnPolicy {
    fn warmup_frames(&self) -> u64 {
        self.stance
            .card()
            .receptive_field
            .max(self.swing.card().receptive_field) as u64
    }

    fn warm(&mut self, last: bool) {
        // A failed warm tick changes nothing the real one computes (a twin that fails is given
        // up, never swapped in); the real tick reports.
        let _ = self.stance.warm(last);
        let _ = self.swing.warm(last);
    }

    fn step(&mut self, frame: &SensorFrame, cmd: &mut ActuatorCommand, est: &mut Estimate) -> bool {
        let usable = self.step_command(frame, cmd, est);
        self.finish(frame, est);
        usable
    }

    fn step_command(
        &mut self,
        frame: &SensorFrame,
        cmd: &mut ActuatorCommand,
        est: &mut Estimate,
    ) -> bool {
        // Both models are stepped on every frame, whatever the other did, so neither's history
        // goes stale: first the one the phase's command needs, the other in `finish` once the
        // command is out. A refused sample (non-finite channel) leaves a model's history
        // untouched; a non-finite output is never passed on: no command is published for this
        // frame (nor for the next when it was the deferred model's), and hwio's gate applies
        // its safe law.
        debug_assert!(
            self.deferred.is_none(),
            "finish was not called after step_command"
        );
        self.counted = false;
        let carried = std::mem::take(&mut self.deferred_nonfinite);
        let phase = self.law.next_phase(frame);
        let (fail, deferred) = match phase {
            Phase::Stance => (self.step_stance(frame, est), Role::Swing),
            Phase::Swing => (self.step_swing(frame, est), Role::Stance),
        };
        self.deferred = Some(deferred);
        est.source = CommandSource::Tcn as u8;
        est.mode = Mode::Unknown as u8;
        est.phase = phase as u8;
        if let Some(nonfinite) = fail {
            self.count(nonfinite);
        }
        if fail.is_some() || carried {
            est.tau_cmd_nm = [f32::NAN; 2];
            return false;
        }
        let out = self
            .law
            .command(phase, frame, est.stance_tau_nm_per_kg, &self.horizon);
        // The law saturates at the joint limits, as the actuators would: a fitted swing velocity
        // or a stance torque just past a limit is a legitimate command at the limit, not a broken
        // one (the gate refuses commands beyond the limits outright, which is for policies
        // producing garbage).
        cmd.knee = saturate(out.knee, self.bounds[0]);
        cmd.ankle = saturate(out.ankle, self.bounds[1]);
        cmd.source = CommandSource::Tcn as u8;
        cmd.phase = out.phase as u8;
        est.substate = u8::from(self.law.phase_machine().armed());
        est.tau_cmd_nm = [
            cmd.knee
                .torque_at(frame.knee_pos(), frame.knee_vel())
                .unwrap_or(f32::NAN),
            cmd.ankle
                .torque_at(frame.ankle_pos(), frame.ankle_vel())
                .unwrap_or(f32::NAN),
        ];
        true
    }

    fn finish(&mut self, frame: &SensorFrame, est: &mut Estimate) {
        let fail = match self.deferred.take() {
            Some(Role::Stance) => self.step_stance(frame, est),
            Some(Role::Swing) => self.step_swing(frame, est),
            None => None,
        };
        if let Some(nonfinite) = fail {
            self.count(nonfinite);
            self.deferred_nonfinite = nonfinite;
        }
    }

    fn refused_samples(&self) -> u64 {
        self.refused
    }

    fn nonfinite_outputs(&self) -> u64 {
        self.nonfinite
    }

    fn set_horizon_shift(&mut self, steps: usize) {
        self.shift = steps.min(SWING_HORIZON - 1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use osl_model::{
        ModelCard, PAPER_FILTERS, PAPER_KERNEL, PAPER_LEVELS, Prediction, Provenance, TcnWeights,
        tcn_onnx_bytes,
    };

    /// A paper-shaped model of `role` with random weights; with `overflow` its head weights and
    /// biases are all `f32::MAX`, so any positive activation overflows to infinity.
    fn model(role: Role, overflow: bool) -> Model {
        let c = role.channels().len();
        let mut w = TcnWeights::random(
            3,
            c,
            role.output_count(),
            PAPER_FILTERS,
            PAPER_KERNEL,
            PAPER_LEVELS,
        );
        if overflow {
            w.head.weight.fill(f32::MAX);
            w.head.bias.fill(f32::MAX);
        }
        let onnx = tcn_onnx_bytes(&w).expect("valid weights");
        let prediction = match role {
            Role::Stance => Prediction::Lead { lead_s: 0.04 },
            Role::Swing => Prediction::Horizon {
                steps: SWING_HORIZON,
            },
        };
        let card = ModelCard::for_role(
            role,
            &onnx,
            w.receptive_field(),
            vec![0.0; c],
            vec![1.0; c],
            prediction,
            Provenance::default(),
        );
        Model::from_bytes(&onnx, card, &Requirements::paper(role), ExecMode::Streaming)
            .expect("loads")
    }

    fn frame(seq: u64) -> SensorFrame {
        let mut f = SensorFrame {
            seq,
            t_mono_ns: seq * 10_000_000,
            axial_load_n: 600.0,
            ..Default::default()
        };
        for (i, v) in f.channels.iter_mut().enumerate() {
            *v = ((seq as usize * 7 + i * 13) as f32 * 0.01).sin();
        }
        f
    }

    fn policy(stance_overflows: bool) -> TcnPolicy {
        policy_with(stance_overflows, false)
    }

    fn policy_with(stance_overflows: bool, swing_overflows: bool) -> TcnPolicy {
        let cfg =
            RtConfig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml"))
                .expect("config");
        TcnPolicy::from_models(
            &cfg,
            model(Role::Stance, stance_overflows),
            model(Role::Swing, swing_overflows),
        )
    }

    /// Frames that walk: loaded (stance) and unloaded (swing) spells of 30 frames.
    fn walking_frame(seq: u64) -> SensorFrame {
        let mut f = frame(seq);
        f.axial_load_n = if (seq / 30).is_multiple_of(2) {
            600.0
        } else {
            0.0
        };
        f
    }

    /// `step_command` then `finish` (what infer does, publishing the command in between) gives
    /// the commands and estimates of `step`, bit for bit, in both phases.
    #[test]
    fn the_command_first_and_the_other_model_after_is_the_whole_step() {
        let mut whole = policy(false);
        let mut split = policy(false);
        let (mut c1, mut e1) = (ActuatorCommand::default(), Estimate::default());
        let (mut c2, mut e2) = (ActuatorCommand::default(), Estimate::default());
        // Negative control: the other model fed a different sample in `finish`.
        let mut wrong = policy(false);
        let (mut c3, mut e3) = (ActuatorCommand::default(), Estimate::default());
        let mut wrong_differs = false;
        let mut phases = [0; 2];
        for seq in 0..150 {
            let f = walking_frame(seq);
            wrong.step_command(&f, &mut c3, &mut e3);
            let mut other = f;
            other.channels[3] += 0.5;
            wrong.finish(&other, &mut e3);
            let a = whole.step(&f, &mut c1, &mut e1);
            let b = split.step_command(&f, &mut c2, &mut e2);
            // The command is final before the other model runs.
            let early = format!("{c2:?}");
            split.finish(&f, &mut e2);
            assert_eq!(early, format!("{c2:?}"), "seq {seq}");
            assert_eq!(a, b, "seq {seq}");
            assert_eq!(
                format!("{c1:?}{e1:?}"),
                format!("{c2:?}{e2:?}"),
                "seq {seq}"
            );
            phases[usize::from(c1.phase)] += 1;
            wrong_differs |= format!("{c1:?}") != format!("{c3:?}");
        }
        assert!(phases[0] > 30 && phases[1] > 30, "both phases: {phases:?}");
        assert!(wrong_differs, "the comparison cannot fail");
    }

    /// The deferred model's non-finite output is counted on its frame and withholds the next
    /// frame's command: in stance the swing model runs after the command, and a broken swing
    /// network still sends the leg to the safe law from the second frame on.
    #[test]
    fn a_non_finite_output_of_the_deferred_model_withholds_the_next_command() {
        let mut p = policy_with(false, true);
        let (mut cmd, mut est) = (ActuatorCommand::default(), Estimate::default());
        let usable: Vec<bool> = (0..20)
            .map(|seq| p.step(&frame(seq), &mut cmd, &mut est))
            .collect();
        assert!(
            usable[0],
            "the first stance command needs only the stance model"
        );
        assert!(usable[1..].iter().all(|u| !u), "{usable:?}");
        assert_eq!((p.nonfinite_outputs(), p.refused_samples()), (20, 0));
    }

    #[test]
    fn finite_models_give_a_command_every_frame() {
        let mut p = policy(false);
        let (mut cmd, mut est) = (ActuatorCommand::default(), Estimate::default());
        for seq in 0..50 {
            assert!(p.step(&frame(seq), &mut cmd, &mut est));
            assert!(cmd.knee.is_finite() && cmd.ankle.is_finite());
        }
        assert_eq!((p.refused_samples(), p.nonfinite_outputs()), (0, 0));
    }

    #[test]
    fn a_non_finite_network_output_is_counted_and_never_sent() {
        let mut p = policy(true);
        let (mut cmd, mut est) = (ActuatorCommand::default(), Estimate::default());
        let mut withheld = 0;
        for seq in 0..20 {
            if !p.step(&frame(seq), &mut cmd, &mut est) {
                withheld += 1;
                assert!(est.tau_cmd_nm.iter().all(|v| v.is_nan()));
            }
        }
        assert_eq!(withheld, 20, "every tick's output overflowed");
        assert_eq!((p.nonfinite_outputs(), p.refused_samples()), (20, 0));
    }

    #[test]
    fn a_non_finite_sample_is_refused_once_per_frame_and_leaves_history_alone() {
        let mut p = policy(false);
        let mut q = policy(false);
        let (mut cmd, mut est) = (ActuatorCommand::default(), Estimate::default());
        let (mut cmd_q, mut est_q) = (ActuatorCommand::default(), Estimate::default());
        for seq in 0..30 {
            if seq == 10 {
                let mut bad = frame(seq);
                bad.channels[4] = f32::NAN;
                assert!(!p.step(&bad, &mut cmd, &mut est));
            }
            assert!(p.step(&frame(seq), &mut cmd, &mut est));
            assert!(q.step(&frame(seq), &mut cmd_q, &mut est_q));
            assert_eq!(est.stance_tau_nm_per_kg, est_q.stance_tau_nm_per_kg);
        }
        assert_eq!((p.refused_samples(), p.nonfinite_outputs()), (1, 0));
    }

    /// The injected horizon shift moves the swing model's predictions earlier by whole steps,
    /// the last one repeated, and 0 restores the model's horizon; the models' histories are
    /// untouched throughout.
    #[test]
    fn an_injected_horizon_shift_moves_the_horizon_and_nothing_else() {
        let (mut p, mut q) = (policy(false), policy(false));
        let (mut cmd, mut est) = (ActuatorCommand::default(), Estimate::default());
        let (mut cmd_q, mut est_q) = (ActuatorCommand::default(), Estimate::default());
        for seq in 0..40 {
            p.set_horizon_shift(if (20..30).contains(&seq) { 10 } else { 0 });
            assert!(p.step(&frame(seq), &mut cmd, &mut est));
            assert!(q.step(&frame(seq), &mut cmd_q, &mut est_q));
            let (h, hq) = (&est.swing_horizon_rad, &est_q.swing_horizon_rad);
            if (20..30).contains(&seq) {
                for k in 0..SWING_HORIZON {
                    assert_eq!(h[k], hq[(k + 10).min(SWING_HORIZON - 1)], "seq {seq} k {k}");
                }
                assert_ne!(h, hq);
            } else {
                assert_eq!(h, hq, "seq {seq}");
            }
            assert_eq!(est.stance_tau_nm_per_kg, est_q.stance_tau_nm_per_kg);
        }
    }
}
