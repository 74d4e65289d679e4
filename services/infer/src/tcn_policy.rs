//! The paper's controller: both TCNs stepped on every frame (so neither's history goes stale),
//! then the TCN control law (phase machine, stance torque with damping and wall, C1 swing fit).

use std::path::Path;

use anyhow::Context;
use osl_config::{ModelExec, ModelsCfg, RtConfig};
use osl_control::tcn_law::TcnLaw;
use osl_model::{ExecMode, Model, Requirements, Role};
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
        })
    }
}

impl ControlPolicy for TcnPolicy {
    fn step(&mut self, frame: &SensorFrame, cmd: &mut ActuatorCommand, est: &mut Estimate) {
        // A refused sample (non-finite channel) leaves the models' history untouched and gives
        // non-finite outputs, so the law's command is non-finite and hwio's gate answers with its
        // safe law.
        let tau = match self.stance.step(&frame.channels) {
            Ok(o) => [o[0], o[1]],
            Err(_) => {
                self.refused += 1;
                [f32::NAN; 2]
            }
        };
        self.swing_in[..N_CHANNELS].copy_from_slice(&frame.channels);
        self.swing_in[N_CHANNELS] = frame.thigh_tilt_rad;
        match self.swing.step(&self.swing_in) {
            Ok(o) => {
                for (k, h) in self.horizon.iter_mut().enumerate() {
                    *h = [o[2 * k], o[2 * k + 1]];
                }
            }
            Err(_) => {
                self.refused += 1;
                self.horizon = [[f32::NAN; 2]; SWING_HORIZON];
            }
        }
        let out = self.law.step(frame, tau, &self.horizon);
        cmd.knee = out.knee;
        cmd.ankle = out.ankle;
        cmd.source = CommandSource::Tcn as u8;
        cmd.phase = out.phase as u8;
        est.source = CommandSource::Tcn as u8;
        est.phase = out.phase as u8;
        est.mode = Mode::Unknown as u8;
        est.substate = u8::from(self.law.phase_machine().armed());
        est.stance_tau_nm_per_kg = tau;
        est.swing_horizon_rad = self.horizon;
        est.tau_cmd_nm = [
            out.knee
                .torque_at(frame.knee_pos(), frame.knee_vel())
                .unwrap_or(f32::NAN),
            out.ankle
                .torque_at(frame.ankle_pos(), frame.ankle_vel())
                .unwrap_or(f32::NAN),
        ];
    }

    fn refused_samples(&self) -> u64 {
        self.refused
    }
}
