//! On-policy recordings (`osl_ml::dagger`): their labels are the demonstrator's torque at the
//! visited states, aligned like the demonstrations' labels; with the shipped TCN policy driving,
//! the leg follows the TCN, not the demonstrator.

use osl_config::RtConfig;
use osl_control::impedance::ImpedanceController;
use osl_ml::dagger::{OnPolicyWalk, record_on_policy};
use osl_ml::dataset::{GenConfig, Recording, STANCE_LEAD, col};
use osl_msgs::Phase;
use osl_policy::{ControlPolicy, ImpedancePolicy};

fn setup() -> (RtConfig, GenConfig) {
    let rt = osl_ml::shipped_config();
    let demo = GenConfig {
        seed: 1,
        subjects: 18,
        strides_per_subject: 30,
        rt: rt.clone(),
        subject_tables: Default::default(),
    };
    (rt, demo)
}

/// Subject 3's round 1, without SAFE episodes (the labels are compared with what was delivered).
fn walk(strides: u32) -> OnPolicyWalk {
    OnPolicyWalk {
        id: 3,
        round: 1,
        strides,
        episodes: None,
    }
}

/// Subject 3's on-policy round 1 of `strides` strides with the demonstrator itself driving.
fn with_the_demonstrator_driving(strides: u32) -> Recording {
    let (rt, demo) = setup();
    let imp = rt.impedance.clone();
    let make = move |c: &RtConfig| -> anyhow::Result<Box<dyn ControlPolicy>> {
        Ok(Box::new(ImpedancePolicy(ImpedanceController::new(
            imp.clone(),
            c.user.body_mass_kg as f32,
        ))))
    };
    record_on_policy(&rt, &demo, &walk(strides), &make, |_| {}).expect("record")
}

/// The same with the shipped TCN pair driving.
fn with_the_tcn_driving(strides: u32) -> Recording {
    let (rt, demo) = setup();
    let cfg_path = osl_ml::shipped_config_path();
    let make = |c: &RtConfig| osl_policy::make_policy(c, &cfg_path, osl_config::Policy::Tcn);
    record_on_policy(&rt, &demo, &walk(strides), &make, |_| {}).expect("record")
}

fn stance_rows(r: &Recording) -> impl Iterator<Item = usize> + '_ {
    (0..r.len()).filter(|&i| r.phase[i] == Phase::Stance as u8 && r.near_fall[i] == 0)
}

/// With the demonstrator itself driving, the on-policy label (its command evaluated at the state
/// each cycle ended in, `STANCE_LEAD` later) must match the torque the actuators delivered then
/// to within the change of state inside one 10 ms cycle; a label shifted by one cycle or in Nm
/// instead of Nm/kg would be far off.
#[test]
fn with_the_demonstrator_driving_labels_are_the_delivered_torque_a_lead_later() {
    let r = with_the_demonstrator_driving(30);
    assert_eq!(r.info.on_policy_round, 1);
    assert_eq!(r.info.falls, 0);
    let (mut worst_aligned, mut sum_aligned, mut sum_shifted, mut n) = (0f32, 0f64, 0f64, 0usize);
    for i in stance_rows(&r).filter(|&i| i + STANCE_LEAD + 1 < r.len()) {
        let y = r.cols[col::Y_KNEE_TAU][i];
        let d = (y - r.cols[col::TAU_KNEE][i + STANCE_LEAD]).abs();
        worst_aligned = worst_aligned.max(d);
        sum_aligned += f64::from(d);
        sum_shifted += f64::from((y - r.cols[col::TAU_KNEE][i + STANCE_LEAD + 1]).abs());
        n += 1;
    }
    assert!(n > 1000, "{n} stance samples");
    let (aligned, shifted) = (sum_aligned / n as f64, sum_shifted / n as f64);
    eprintln!("mean |label - delivered|: aligned {aligned:.5}, one cycle off {shifted:.5} Nm/kg");
    assert!(
        aligned < 0.5 * shifted,
        "mean |label - delivered(t+lead)| {aligned:.4} Nm/kg vs one cycle later {shifted:.4}"
    );
    assert!(
        aligned < 0.01,
        "mean deviation {aligned:.4} Nm/kg (worst {worst_aligned:.3})"
    );
}

/// With the shipped TCN policy driving, the delivered torque is the TCN's, and the labels are
/// the demonstrator's answer to those states: the two differ, and both are finite.
#[test]
fn with_the_tcn_driving_the_labels_are_the_demonstrators_answer() {
    let r = with_the_tcn_driving(20);
    let mut diff = 0f64;
    let mut n = 0usize;
    for i in stance_rows(&r).filter(|&i| i + STANCE_LEAD < r.len()) {
        let y = r.cols[col::Y_KNEE_TAU][i];
        assert!(y.is_finite());
        diff += f64::from((y - r.cols[col::TAU_KNEE][i + STANCE_LEAD]).abs());
        n += 1;
    }
    assert!(n > 500, "{n} stance samples");
    let mean = diff / n as f64;
    eprintln!("mean |demonstrator label - TCN's delivered torque| {mean:.4} Nm/kg");
    assert!(
        mean > 0.01,
        "labels equal the TCN's own torque ({mean:.4} Nm/kg apart): not the demonstrator's"
    );
}

fn swing_rows(r: &Recording) -> impl Iterator<Item = usize> + '_ {
    (0..r.len()).filter(|&i| r.phase[i] == Phase::Swing as u8 && r.near_fall[i] == 0)
}

/// Largest |swing label − true angle that followed| over the horizon of sample `i`, rad.
fn label_vs_followed(r: &Recording, i: usize, shift: usize) -> f32 {
    let h = osl_msgs::SWING_HORIZON;
    (1..=h)
        .flat_map(|k| {
            [
                (r.cols[col::Y_POS0 + k - 1][i] - r.cols[col::KNEE_TRUE][i + k + shift]).abs(),
                (r.cols[col::Y_POS0 + h + k - 1][i] - r.cols[col::ANKLE_TRUE][i + k + shift]).abs(),
            ]
        })
        .fold(0.0, f32::max)
}

/// The swing labels are the demonstrator's trajectory from a fork of the world: with the
/// demonstrator itself driving, the fork must replay what really followed (same noise, same
/// commands), so the labels equal the true angles of the next 300 ms; a fork started one cycle
/// late, or without the demonstrator's internal state, would not.
#[test]
fn with_the_demonstrator_driving_the_swing_rollouts_replay_what_followed() {
    let r = with_the_demonstrator_driving(30);
    let h = osl_msgs::SWING_HORIZON;
    let rows: Vec<usize> = swing_rows(&r).filter(|&i| i + h + 1 < r.len()).collect();
    assert!(rows.len() > 1000, "{} swing samples", rows.len());
    let exact = rows
        .iter()
        .filter(|&&i| label_vs_followed(&r, i, 0) < 1e-5)
        .count();
    let shifted: f64 = rows
        .iter()
        .map(|&i| f64::from(label_vs_followed(&r, i, 1)))
        .sum::<f64>()
        / rows.len() as f64;
    eprintln!(
        "{exact} of {} swing samples replayed exactly; one cycle off: mean worst {shifted:.4} rad",
        rows.len()
    );
    // The fork applies the gate's clamp and joint-state guard too; the gate's other checks
    // (frozen commands, sensor plausibility) may still act on a few cycles of the real walk.
    assert!(
        exact as f64 >= 0.99 * rows.len() as f64,
        "only {exact} of {} rollouts replayed the demonstrator's own swing",
        rows.len()
    );
    assert!(
        shifted > 0.01,
        "labels one cycle off differ by only {shifted} rad"
    );
}

/// With the shipped TCN pair driving, the swing labels are the demonstrator's answer, not the
/// TCN's own trajectory: they differ from the angles that followed, and are finite.
#[test]
fn with_the_tcn_driving_the_swing_labels_are_the_demonstrators_trajectory() {
    let r = with_the_tcn_driving(20);
    let h = osl_msgs::SWING_HORIZON;
    let rows: Vec<usize> = swing_rows(&r).filter(|&i| i + h < r.len()).collect();
    assert!(rows.len() > 500, "{} swing samples", rows.len());
    for &i in &rows {
        for c in col::Y_POS0..col::Y_POS0 + 2 * h {
            assert!(r.cols[c][i].is_finite(), "label column {c} at {i}");
        }
    }
    let mean = rows
        .iter()
        .map(|&i| f64::from(label_vs_followed(&r, i, 0)))
        .sum::<f64>()
        / rows.len() as f64;
    eprintln!("mean worst |demonstrator trajectory - TCN's| {mean:.4} rad");
    assert!(
        mean > 0.01,
        "swing labels are the TCN's own angles ({mean:.4} rad apart)"
    );
}
