//! Taking the leg back after SAFE: the shipped config's policies walk the demo circuit
//! in-process with SAFE episodes forced every few seconds ([`SafeEpisodes`]: a miss burst, the
//! safe law until the supervisor's re-arm rule allows ACTIVE again), and the policy must then
//! take the leg back. Falls are counted by who had the leg: under the safe law (it never lets
//! the knee buckle, `osl-cycle`'s `safe_law_walks`, but a swing under it on the stairs can trip)
//! or after a re-arm, under the policy. Only the second kind is the policy's. The demonstrator
//! must not fall at all; a policy that falls on its own (the shipped TCN, `reports/compare`)
//! must not fall more often in the first second after a re-arm than in the rest of its time.

use std::cell::Cell;
use std::path::{Path, PathBuf};
use std::rc::Rc;

use osl_backends::SimBackend;
use osl_config::{Policy, RtConfig};
use osl_loop::{ClosedLoop, SafeEpisodes};
use osl_msgs::{ActuatorCommand, Estimate, JointCommand, Mode, SensorFrame};
use osl_policy::ControlPolicy;

fn config_file() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml")
}

/// What a run with forced SAFE episodes did.
#[derive(Debug)]
struct Outcome {
    episodes: u32,
    rearms: u32,
    /// For each fall: ms since the last re-arm (None: under the safe law), the mode, and whether
    /// it was a buckle (else a trip or a missed step).
    falls: Vec<(Option<f64>, Mode, bool)>,
    safe_frac: f64,
    /// Length of the run, s.
    seconds: f64,
}

/// `seconds` of the demo circuit under the policies `make` builds, with an episode 3–7 s after
/// each re-arm (miss bursts of 20 ms to 1 s). With `restart` the policy is replaced by a fresh one
/// at the end of each burst (a crashed inference process back without history). Each re-arm
/// stores [`LIMP_CYCLES`] into `rearmed` (read by the negative control's [`LimpAfterRearm`]).
fn run(
    cfg: &RtConfig,
    make: &dyn Fn() -> Box<dyn ControlPolicy>,
    seconds: f64,
    seed: u64,
    restart: bool,
    rearmed: &Cell<u32>,
) -> Outcome {
    let mut lp = ClosedLoop::new(
        cfg,
        SimBackend::from_config(cfg).expect("[sim]"),
        make(),
        None,
    );
    let mut ep = SafeEpisodes::new(cfg, seed, 300..=700, 2..=100);
    let period_ms = cfg.period_ns() as f64 * 1e-6;
    let n = (seconds * 1e3 / period_ms) as u64;
    let mut falls = Vec::new();
    let (mut fell, mut buckled, mut rearms) = (0, 0, 0);
    for seq in 0..n {
        let (tick, burst_ended) = ep.step(&mut lp);
        if restart && burst_ended {
            lp.replace_policy(make());
        }
        if ep.rearms > rearms {
            rearms = ep.rearms;
            rearmed.set(LIMP_CYCLES);
        }
        if tick.falls > fell {
            fell = tick.falls;
            // Before the first episode the policy has had the leg since the start.
            let since = match ep.is_safe() {
                true => None,
                false => Some((seq - ep.last_rearm.unwrap_or(0)) as f64 * period_ms),
            };
            let buckles = lp.simulator().stats().buckles;
            falls.push((since, tick.mode, buckles > buckled));
            buckled = buckles;
        }
    }
    Outcome {
        episodes: ep.episodes,
        rearms: ep.rearms,
        falls,
        safe_frac: ep.safe_cycles as f64 / n as f64,
        seconds,
    }
}

/// The negative control's policy: the demonstrator, but with a limp knee (zero torque) for the
/// first [`LIMP_CYCLES`] cycles after each re-arm, a policy that cannot take the leg back.
struct LimpAfterRearm {
    inner: Box<dyn ControlPolicy>,
    rearmed: Rc<Cell<u32>>,
}

/// Cycles the negative control's knee stays limp after a re-arm (one stance).
const LIMP_CYCLES: u32 = 60;

impl ControlPolicy for LimpAfterRearm {
    fn step(&mut self, frame: &SensorFrame, cmd: &mut ActuatorCommand, est: &mut Estimate) -> bool {
        let ok = self.inner.step(frame, cmd, est);
        let left = self.rearmed.get();
        if left > 0 {
            self.rearmed.set(left - 1);
            cmd.knee = JointCommand::torque(0.0);
        }
        ok
    }
}

/// Length of the window after a re-arm in which a fall is charged to taking the leg back, ms.
const WINDOW_MS: f64 = 1000.0;

/// Falls of the policy after a re-arm (and from the start), split at [`WINDOW_MS`]: in the
/// window, and after it, with the policy's time in each (s).
#[derive(Debug, Default, Clone, Copy)]
struct Windowed {
    in_window: usize,
    window_s: f64,
    after: usize,
    after_s: f64,
}

impl Windowed {
    fn add(&mut self, o: &Outcome) {
        let w = WINDOW_MS * 1e-3;
        // The start counts as a take-over too; an episode comes 3 s or more after each.
        let windows = f64::from(o.rearms + 1) * w;
        self.window_s += windows;
        self.after_s += o.seconds * (1.0 - o.safe_frac) - windows;
        for &(since, _, _) in &o.falls {
            match since {
                Some(ms) if ms < WINDOW_MS => self.in_window += 1,
                Some(_) => self.after += 1,
                None => {}
            }
        }
    }

    /// Falls per second of the policy's time: in the window, after it.
    fn rates(&self) -> (f64, f64) {
        (
            self.in_window as f64 / self.window_s,
            self.after as f64 / self.after_s,
        )
    }

    /// Taking the leg back is no riskier than walking: the fall rate in the window is at most
    /// twice the rate after it.
    fn takes_back_as_it_walks(&self) -> bool {
        let (w, a) = self.rates();
        w <= 2.0 * a
    }
}

/// Falls of a policy after re-arms, over 300 s of each of seeds 1–3, with and without the restart.
#[derive(Debug, Default, PartialEq)]
struct AfterRearm {
    /// Without the restart, falls of any kind.
    kept: usize,
    /// With the restart, buckles.
    restarted_buckles: usize,
    /// With the restart, trips and missed steps (a restarted policy has lost its history, so its
    /// first swing can be wrong for the terrain; counted, not failed on).
    restarted_trips: usize,
}

/// What the policies `make` builds do over 300 s of each of seeds 1–3, with and without the
/// restart (all falls, under the safe law too, are printed): the falls after re-arms by kind,
/// and the windowed falls without and with the restart.
fn falls_of(
    name: &str,
    make: &dyn Fn() -> Box<dyn ControlPolicy>,
    rearmed: &Cell<u32>,
) -> (AfterRearm, [Windowed; 2]) {
    let cfg = RtConfig::load(&config_file()).expect("config");
    let mut total = AfterRearm::default();
    let mut windowed = [Windowed::default(); 2];
    for restart in [false, true] {
        for seed in 1..=3 {
            let o = run(&cfg, make, 300.0, seed, restart, rearmed);
            eprintln!(
                "{name}, restart {restart}, seed {seed}: {} episodes, {} re-arms, SAFE {:.1} % \
                 of the time, falls (ms after the re-arm, mode, buckle) {:?}",
                o.episodes,
                o.rearms,
                100.0 * o.safe_frac,
                o.falls
            );
            assert!(o.episodes >= 40, "{} episodes", o.episodes);
            assert!(
                o.rearms + 1 >= o.episodes,
                "{} of {} re-armed",
                o.rearms,
                o.episodes
            );
            windowed[usize::from(restart)].add(&o);
            for &(since, _, buckle) in &o.falls {
                match (since.is_some(), restart, buckle) {
                    (false, _, _) => {}
                    (true, false, _) => total.kept += 1,
                    (true, true, true) => total.restarted_buckles += 1,
                    (true, true, false) => total.restarted_trips += 1,
                }
            }
        }
    }
    eprintln!("{name} after re-arms: {total:?}, windowed (kept, restarted) {windowed:?}");
    (total, windowed)
}

/// The shipped config's policy `policy`, built as osl-infer builds it.
fn shipped(policy: Policy) -> impl Fn() -> Box<dyn ControlPolicy> {
    let cfg = RtConfig::load(&config_file()).expect("config");
    move || osl_policy::make_policy(&cfg, &config_file(), policy).expect("policy")
}

/// The demonstrator takes the leg back from the safe law without a fall (and, restarted,
/// without a buckle): the episodes are survivable, so a fall of the default policy after them is
/// the policy's.
#[test]
fn the_impedance_controller_resumes_after_safe_episodes_without_falls() {
    let (f, w) = falls_of("impedance", &shipped(Policy::Impedance), &Cell::new(0));
    assert_eq!((f.kept, f.restarted_buckles), (0, 0), "{f:?}");
    assert!(w.iter().all(Windowed::takes_back_as_it_walks), "{w:?}");
}

/// The shipped default policy (the TCN pair) after 300 SAFE episodes (miss bursts of 20 ms to
/// 1 s anywhere in the gait cycle, re-armed by the supervisor's rule, half of them with the
/// inference process restarted): it falls on its own (`reports/compare`), so the test is that
/// taking the leg back adds no risk: in the first second after a re-arm it falls at most twice
/// as often as in the rest of its time, with and without the restart.
#[test]
fn the_default_policy_takes_the_leg_back_no_worse_than_it_walks() {
    let cfg = RtConfig::load(&config_file()).expect("config");
    let (_, w) = falls_of("default policy", &shipped(cfg.system.policy), &Cell::new(0));
    for (w, restart) in w.iter().zip(["kept", "restarted"]) {
        let (in_window, after) = w.rates();
        assert!(
            w.takes_back_as_it_walks(),
            "{restart}: {in_window:.3} falls/s in the window after a re-arm vs {after:.3} after \
             it ({w:?})"
        );
    }
}

/// Negative control: the demonstrator with a limp knee for the first 600 ms after each re-arm
/// falls in the window and not after it, so it fails the criterion.
#[test]
fn a_policy_limp_after_each_rearm_fails_the_take_back_criterion() {
    let rearmed = Rc::new(Cell::new(0));
    let base = shipped(Policy::Impedance);
    let r = rearmed.clone();
    let make = move || -> Box<dyn ControlPolicy> {
        Box::new(LimpAfterRearm {
            inner: base(),
            rearmed: r.clone(),
        })
    };
    let (_, w) = falls_of("limp after re-arm", &make, &rearmed);
    for w in &w {
        assert!(w.in_window > 0, "{w:?}");
        assert!(!w.takes_back_as_it_walks(), "{w:?}");
    }
}
