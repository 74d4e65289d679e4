//! The paper's controller: both TCNs stepped on every frame (so neither's history goes stale),
//! then the TCN control law (phase machine, stance torque with damping and wall, C1 swing fit).

use std::path::Path;

use anyhow::Context;
use osl_config::{ModelExec, ModelsCfg, RtConfig};
use osl_control::tcn_law::TcnLaw;
use osl_model::{ExecMode, Model, ModelError, Requirements, Role};
use osl_msgs::{
    ActuatorCommand, CommandSource, Estimate, Mode, N_CHANNELS, SWING_HORIZON, SensorFrame,
};

use crate::ControlPolicy;

/// The TCN policy.
pub struct TcnPolicy {
    stance: Model,
    swing: Model,
    law: TcnLaw,
    swing_in: [f32; N_CHANNELS + 1],
    horizon: [[f32; 2]; SWING_HORIZON],
    refused: u64,
    nonfinite: u64,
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
        Ok(TcnPolicy {
            stance: load(Role::Stance, &m.stance_onnx, &m.stance_card)?,
            swing: load(Role::Swing, &m.swing_onnx, &m.swing_card)?,
            law: TcnLaw::new(
                &cfg.tcn_law,
                cfg.phase.thresholds(),
                cfg.user.body_mass_kg as f32,
            ),
            swing_in: [0.0; N_CHANNELS + 1],
            horizon: [[0.0; 2]; SWING_HORIZON],
            refused: 0,
            nonfinite: 0,
        })
    }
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
    fn step(
        &mut self,
        frame: &SensorFrame,
        cmd: &mut ActuatorCommand,
        est: &mut Estimate,
    ) -> bool {
        // Both models are stepped whatever the other did, so neither's history goes stale. A
        // refused sample (non-finite channel) leaves a model's history untouched; a non-finite
        // output is never passed on: no command is published for this frame, and hwio's gate
        // applies its safe law.
        let r = self.stance.step(&frame.channels).map(|o| [o[0], o[1]]);
        let stance_fail = failure(&r);
        let tau = r.unwrap_or([f32::NAN; 2]);
        self.swing_in[..N_CHANNELS].copy_from_slice(&frame.channels);
        self.swing_in[N_CHANNELS] = frame.thigh_tilt_rad;
        let r = self.swing.step(&self.swing_in).map(|o| {
            for (k, h) in self.horizon.iter_mut().enumerate() {
                *h = [o[2 * k], o[2 * k + 1]];
            }
        });
        let swing_fail = failure(&r);
        if swing_fail.is_some() {
            self.horizon = [[f32::NAN; 2]; SWING_HORIZON];
        }
        est.source = CommandSource::Tcn as u8;
        est.mode = Mode::Unknown as u8;
        est.stance_tau_nm_per_kg = tau;
        est.swing_horizon_rad = self.horizon;
        match (stance_fail, swing_fail) {
            (None, None) => {}
            (Some(true), _) | (_, Some(true)) => {
                self.nonfinite += 1;
                est.tau_cmd_nm = [f32::NAN; 2];
                return false;
            }
            _ => {
                self.refused += 1;
                est.tau_cmd_nm = [f32::NAN; 2];
                return false;
            }
        }
        let out = self.law.step(frame, tau, &self.horizon);
        cmd.knee = out.knee;
        cmd.ankle = out.ankle;
        cmd.source = CommandSource::Tcn as u8;
        cmd.phase = out.phase as u8;
        est.phase = out.phase as u8;
        est.substate = u8::from(self.law.phase_machine().armed());
        est.tau_cmd_nm = [
            out.knee
                .torque_at(frame.knee_pos(), frame.knee_vel())
                .unwrap_or(f32::NAN),
            out.ankle
                .torque_at(frame.ankle_pos(), frame.ankle_vel())
                .unwrap_or(f32::NAN),
        ];
        true
    }

    fn refused_samples(&self) -> u64 {
        self.refused
    }

    fn nonfinite_outputs(&self) -> u64 {
        self.nonfinite
    }
}
