//! Taking the leg back after SAFE: the shipped config's default policy walks the demo circuit
//! in-process with SAFE episodes forced every few seconds ([`SafeEpisodes`]: a miss burst, the
//! safe law until the supervisor's re-arm rule allows ACTIVE again), and the policy must then
//! resume without a fall. Falls are counted by who had the leg: under the safe law (it never lets
//! the knee buckle, `osl-cycle`'s `safe_law_walks`, but a swing under it on the stairs can trip,
//! a fall with `[sim] trips_fall`) or after a re-arm, under the policy. Only the second kind is
//! the policy's.

use std::path::{Path, PathBuf};

use osl_backends::SimBackend;
use osl_config::{Policy, RtConfig};
use osl_loop::{ClosedLoop, SafeEpisodes};
use osl_msgs::Mode;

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
}

/// `seconds` of the demo circuit under `policy` with an episode 3–7 s after each re-arm (miss
/// bursts of 20 ms to 1 s). With `restart` the policy is replaced by a fresh one at the end of
/// each burst (a crashed inference process back without history).
fn run(cfg: &RtConfig, policy: Policy, seconds: f64, seed: u64, restart: bool) -> Outcome {
    let file = config_file();
    let make = || osl_policy::make_policy(cfg, &file, policy).expect("policy");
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
    let (mut fell, mut buckled) = (0, 0);
    for seq in 0..n {
        let (tick, burst_ended) = ep.step(&mut lp);
        if restart && burst_ended {
            lp.replace_policy(make());
        }
        if tick.falls > fell {
            fell = tick.falls;
            let since = match ep.is_safe() {
                true => None,
                false => ep.last_rearm.map(|r| (seq - r) as f64 * period_ms),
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

/// Every fall of `policy` after a re-arm over 300 s of each of seeds 1–3, with and without the
/// restart (all falls, under the safe law too, are printed).
fn falls_of(policy: Policy) -> AfterRearm {
    let cfg = RtConfig::load(&config_file()).expect("config");
    let mut total = AfterRearm::default();
    for restart in [false, true] {
        for seed in 1..=3 {
            let o = run(&cfg, policy, 300.0, seed, restart);
            eprintln!(
                "{policy:?}, restart {restart}, seed {seed}: {} episodes, {} re-arms, SAFE {:.1} % \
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
    eprintln!("{policy:?} after re-arms: {total:?}");
    total
}

/// The demonstrator takes the leg back from the safe law without a fall (and, restarted,
/// without a buckle): the episodes are survivable, so a fall of the default policy after them is
/// the policy's.
#[test]
fn the_impedance_controller_resumes_after_safe_episodes_without_falls() {
    let f = falls_of(Policy::Impedance);
    assert_eq!((f.kept, f.restarted_buckles), (0, 0), "{f:?}");
}

/// The shipped default policy (the TCN pair) takes the leg back after 300 SAFE episodes (miss
/// bursts of 20 ms to 1 s anywhere in the gait cycle, re-armed by the supervisor's rule, half of
/// them with the inference process restarted) without a fall (restarted, without a buckle).
#[test]
fn the_default_policy_resumes_after_safe_episodes_without_falls() {
    let cfg = RtConfig::load(&config_file()).expect("config");
    let f = falls_of(cfg.system.policy);
    assert_eq!((f.kept, f.restarted_buckles), (0, 0), "{f:?}");
}
