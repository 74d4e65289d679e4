//! `results.json`: the shape of the evaluation's results (fits, attribution, falls).

use std::collections::BTreeMap;

use osl_stats::Effect;
use serde::Serialize;

/// A fixed-effect result in the shape of `results.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Fit {
    /// Estimate.
    pub beta: f64,
    /// 95 % confidence interval.
    pub ci: [f64; 2],
    /// Satterthwaite denominator degrees of freedom.
    pub df: f64,
    /// p value of the two-sided t test.
    pub p: f64,
    /// The model that was fitted (a simpler one when the random-slope model was singular).
    pub formula: String,
    /// Strides.
    pub n_obs: usize,
    /// Subjects.
    pub n_subjects: usize,
}

impl From<Effect> for Fit {
    fn from(e: Effect) -> Self {
        Fit {
            beta: e.estimate,
            ci: e.ci,
            df: e.df,
            p: e.p,
            formula: e.formula,
            n_obs: e.n_obs,
            n_subjects: e.n_subjects,
        }
    }
}

/// A model fitted to the training data and to the deployed data.
#[derive(Debug, Clone, Serialize, Default)]
pub struct SideBySide {
    /// Training subjects under the demonstrator.
    pub training: Option<Fit>,
    /// Deployed participants under the TCN.
    pub deployed: Option<Fit>,
    /// Deployed participants without the atypical one.
    pub deployed_excl_atypical: Option<Fit>,
    /// Why a fit is missing (a failed fit, or a deployed test skipped because training shows no
    /// effect).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub notes: Vec<String>,
}

/// The integrated-gradients summary.
#[derive(Debug, Clone, Serialize)]
pub struct IgSummary {
    /// Largest completeness error over the windows, relative.
    pub completeness_error: f64,
    /// Mean completeness error over the windows, relative.
    pub completeness_error_mean: f64,
    /// Windows attributed.
    pub windows: usize,
    /// Mean rise of the predicted peak plantarflexion torque above the baseline, Nm/kg.
    pub mean_rise_nm_per_kg: f64,
    /// The ten channels with the largest mean |signed IG|, Nm/kg of plantarflexion torque.
    pub top10: Vec<ChannelShare>,
    /// M_y's mean signed IG as a share of the mean rise.
    pub my_share: f64,
    /// The out-of-plane channels' (`osl_msgs::ch::OUT_OF_PLANE`) share of the attribution: the
    /// sum of their mean |signed IG| over that of all channels. With the legacy sensors these
    /// channels carried the simulator's gait phase (docs/judge.md).
    pub out_of_plane_share: f64,
    /// Out-of-plane channels among the ten largest.
    pub out_of_plane_in_top10: usize,
    /// Largest |burn − tract| over the attributed windows' outputs (same weights check), Nm/kg.
    pub burn_vs_tract_max_abs: f64,
    /// Wall time per window, s.
    pub seconds_per_window: f64,
}

/// One channel's attribution.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelShare {
    /// Channel name (card order).
    pub channel: String,
    /// Mean signed IG, Nm/kg of plantarflexion torque.
    pub ig: f64,
}

/// `results.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Results {
    /// Schema tag.
    pub schema: &'static str,
    /// Peak ankle torque ~ speed + (speed | subject), level walking.
    pub lw_speed_slope: SideBySide,
    /// Pre-flexion ~ grade + (grade | subject), ramp ascent.
    pub ra_grade_slope: SideBySide,
    /// Peak resistive knee torque ~ grade + (grade | subject), ramp descent.
    pub rd_grade_slope: SideBySide,
    /// Peak resistive knee torque, RD − LW (0.4 m/s), `~ mode + (mode | subject)`.
    pub rd_minus_lw_knee: SideBySide,
    /// Pre-flexion, RA − LW (0.4 m/s).
    pub ra_minus_lw_preflex: SideBySide,
    /// Integrated gradients on the stance model.
    pub ig: Option<IgSummary>,
    /// Relative drop of the mean predicted peak plantarflexion torque with M_y zeroed.
    pub my_zeroing_drop: Option<f64>,
    /// The zeroing replay reproduced the loop's own predictions bit for bit (with M_y intact).
    pub my_replay_bit_identical: bool,
    /// Falls per cohort and mode.
    pub falls: BTreeMap<String, BTreeMap<String, u32>>,
    /// Completed strides per cohort and mode.
    pub strides: BTreeMap<String, BTreeMap<String, usize>>,
    /// Falls per cohort and condition (conditions without a fall left out).
    pub falls_by_condition: BTreeMap<String, BTreeMap<String, u32>>,
    /// The simulated user's gait scorecard per cohort (`training`, `deployed`), in the shape of
    /// `osl_backends::sim::scorecard_json` over all the cohort's trials; each figure also names
    /// its worst stride (`worst_stride`: participant, condition, heel-strike time).
    pub scorecard: BTreeMap<String, serde_json::Value>,
    /// Falls per cohort, participant and condition (participants and conditions without a fall
    /// left out): whether a condition's falls are everyone's or one person's.
    pub falls_by_participant: BTreeMap<String, BTreeMap<String, BTreeMap<String, u32>>>,
}
