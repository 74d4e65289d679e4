//! The gait judge must fail legs a person could not walk on, where a person would fail, each run
//! on the demo circuit through the leg's own control cycle: a locked knee (more hip hiking than
//! normal gait in level walking, a trip on every steady stair-ascent stride), a limp knee
//! (buckles), the safe law alone, an ankle without push-off, and the shipped TCN with its commands
//! 100 ms late. Beside them the positive control: the shipped demonstrator passes in every mode.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use osl_backends::SimBackend;
use osl_config::{Policy, RtConfig};
use osl_control::impedance::{JointImpedance, ModeParams};
use osl_loop::ClosedLoop;
use osl_msgs::{ActuatorCommand, Estimate, JointCommand, Mode, SensorFrame};
use osl_policy::ControlPolicy;
use osl_sim::{Figure, Scorecard};

fn config_file() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml")
}

fn shipped() -> RtConfig {
    RtConfig::load(&config_file()).expect("config")
}

const SECONDS: f64 = 240.0;

/// Runs `policy` (armed unless `safe_only`) on the demo circuit and returns the scorecard.
fn walk(cfg: &RtConfig, policy: Box<dyn ControlPolicy>, safe_only: bool) -> Scorecard {
    walk_for(cfg, policy, safe_only, SECONDS)
}

/// [`walk`] for `seconds` of simulated time.
fn walk_for(
    cfg: &RtConfig,
    policy: Box<dyn ControlPolicy>,
    safe_only: bool,
    seconds: f64,
) -> Scorecard {
    let mut lp = ClosedLoop::new(
        cfg,
        SimBackend::from_config(cfg).expect("[sim]"),
        policy,
        None,
    );
    lp.set_armed(!safe_only);
    let n = (seconds / (cfg.period_ns() as f64 * 1e-9)) as u64;
    for _ in 0..n {
        lp.decide();
    }
    let card = *lp.backend().simulator().scorecard();
    println!("{card}");
    card
}

fn impedance(cfg: &RtConfig) -> Box<dyn ControlPolicy> {
    osl_policy::make_policy(cfg, &config_file(), Policy::Impedance).expect("impedance")
}

/// Every mode's impedance table edited by `f`.
fn with_tables(mut cfg: RtConfig, f: impl Fn(&mut ModeParams)) -> RtConfig {
    let p = &mut cfg.impedance;
    for m in [
        &mut p.standing,
        &mut p.level_walk,
        &mut p.ramp_ascent,
        &mut p.ramp_descent,
        &mut p.stair_ascent,
        &mut p.stair_descent,
    ] {
        f(m);
    }
    cfg
}

/// A policy whose knee command is replaced: zero torque (a limp knee).
struct LimpKnee(Box<dyn ControlPolicy>);

impl ControlPolicy for LimpKnee {
    fn step(&mut self, frame: &SensorFrame, cmd: &mut ActuatorCommand, est: &mut Estimate) -> bool {
        let ok = self.0.step(frame, cmd, est);
        cmd.knee = JointCommand::torque(0.0);
        ok
    }
}

/// A policy whose commands reach the leg `n` cycles late.
struct Delayed {
    inner: Box<dyn ControlPolicy>,
    queue: VecDeque<(ActuatorCommand, bool)>,
    n: usize,
}

impl ControlPolicy for Delayed {
    fn step(&mut self, frame: &SensorFrame, cmd: &mut ActuatorCommand, est: &mut Estimate) -> bool {
        let mut fresh = *cmd;
        let ok = self.inner.step(frame, &mut fresh, est);
        self.queue.push_back((fresh, ok));
        if self.queue.len() > self.n {
            let (old, ok) = self.queue.pop_front().expect("queued");
            *cmd = old;
            ok
        } else {
            false
        }
    }
}

fn fails_in(card: &Scorecard, m: Mode) -> bool {
    let ms = card.mode(m);
    !card.passes(m) && ms.strides > 0
}

#[test]
fn a_locked_knee_trips_on_level_ground_and_cannot_climb_stairs() {
    let locked = JointImpedance {
        k: 6.0,
        b: 0.1,
        theta_eq_deg: 3.0,
    };
    let cfg = with_tables(shipped(), |m| {
        for s in [
            &mut m.early_stance,
            &mut m.late_stance,
            &mut m.swing_flexion,
            &mut m.swing_extension,
        ] {
            s.knee = locked;
        }
    });
    let card = walk(&cfg, impedance(&cfg), false);
    let lw = card.mode(Mode::LevelWalk);
    assert!(
        lw.trips > 0 || lw.max_hike_m > card.bands.ok_hike_m,
        "{}",
        card
    );
    assert!(fails_in(&card, Mode::LevelWalk), "{}", card);
    // Every steady stair-ascent stride (the ones judged for clearance) trips.
    let sa = card.mode(Mode::StairAscent);
    assert!(
        sa.clearance_judged > 0 && sa.trips >= sa.clearance_judged,
        "{}",
        card
    );
}

#[test]
fn a_limp_knee_buckles() {
    let cfg = shipped();
    let card = walk(&cfg, Box::new(LimpKnee(impedance(&cfg))), false);
    let buckles: u32 = Mode::WALKING.iter().map(|&m| card.mode(m).buckles).sum();
    assert!(buckles > 10, "{}", card);
    assert!(fails_in(&card, Mode::LevelWalk), "{}", card);
}

#[test]
fn the_safe_law_alone_fails_the_scorecard() {
    let cfg = shipped();
    let card = walk(&cfg, impedance(&cfg), true);
    assert!(fails_in(&card, Mode::LevelWalk), "{}", card);
}

#[test]
fn an_ankle_without_push_off_fails_the_push_off_band() {
    // A soft ankle dorsiflexed at rest through all of stance: whichever stance state a table
    // pushes off in, no spring is left to plantarflex the foot.
    let cfg = with_tables(shipped(), |m| {
        for a in [&mut m.early_stance.ankle, &mut m.late_stance.ankle] {
            a.theta_eq_deg = a.theta_eq_deg.max(5.0);
            a.k = a.k.min(1.0);
        }
    });
    let card = walk(&cfg, impedance(&cfg), false);
    let i = Figure::ALL
        .iter()
        .position(|&f| f == Figure::PushTorque)
        .expect("figure");
    // On level ground the soft ankle also lets the knee buckle in many strides (a fall, whatever
    // the push-off); up a ramp, where it does not, the push-off band fails nearly every stride.
    let (lw, ra) = (card.mode(Mode::LevelWalk), card.mode(Mode::RampAscent));
    assert!(ra.failures[i] > ra.strides / 2, "{}", card);
    assert!(lw.failures[i] + lw.buckles > lw.strides / 2, "{}", card);
    assert!(fails_in(&card, Mode::LevelWalk), "{}", card);
    assert!(fails_in(&card, Mode::RampAscent), "{}", card);
}

#[test]
fn the_tcn_with_commands_100_ms_late_fails_the_scorecard() {
    let cfg = shipped();
    let tcn = osl_policy::make_policy(&cfg, &config_file(), Policy::Tcn).expect("tcn");
    let late = Delayed {
        inner: tcn,
        queue: VecDeque::with_capacity(11),
        n: 10,
    };
    let card = walk(&cfg, Box::new(late), false);
    let failed: Vec<_> = Mode::WALKING
        .into_iter()
        .filter(|&m| fails_in(&card, m))
        .collect();
    assert!(!failed.is_empty(), "{}", card);
}

/// The positive control of the controls above: the shipped demonstrator, whose tables are tuned
/// for the configured user (`osl-analyze calibrate`), passes in every walking mode (no fall in any
/// stride, at least 90 % of the steady strides inside every band) over a longer walk than theirs.
/// With either sensor model (the clockless one of the shipped config, with trips counted as
/// falls, and the legacy one the earlier models ran on).
#[test]
fn the_shipped_demonstrator_passes_in_every_mode() {
    let clockless = shipped();
    let mut legacy = shipped();
    let sim = legacy.sim.as_mut().expect("[sim]");
    sim.sensors = osl_config::SensorModel::Legacy;
    sim.trips_fall = false;
    for cfg in [clockless, legacy] {
        let card = walk_for(&cfg, impedance(&cfg), false, 600.0);
        for m in Mode::WALKING {
            let sensors = cfg.sim.as_ref().map(|s| s.sensors);
            assert!(card.passes(m), "{sensors:?}: {} fails: {card}", m.abbrev());
        }
    }
}
