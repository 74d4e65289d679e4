//! Closed loop: the impedance controller walking the simulator's demo circuit.

use std::time::Instant;

use osl_control::impedance::{ImpedanceController, ImpedanceParams};
use osl_msgs::{JointCommand, Mode, SensorFrame};
use osl_sim::{SimConfig, SimStats, Simulator};

const DT: f32 = 0.01;

/// Peaks of one prosthetic-side stance.
#[derive(Debug, Clone, Copy)]
struct StancePeaks {
    mode: Mode,
    speed: f32,
    /// Largest plantarflexion (negative) ankle torque, Nm/kg, as a positive number.
    ankle_pf: f32,
    /// Largest extension (negative) knee torque, Nm/kg, as a positive number.
    knee_ext: f32,
    /// Largest knee flexion beyond the user's reference, deg.
    knee_excess_deg: f32,
    /// Knee minus reference at heel strike, deg.
    hs_err_deg: f32,
    /// Peak knee flexion in the swing before this stance, deg, and the reference's.
    swing_peak_deg: (f32, f32),
}

struct Run {
    stats: SimStats,
    stances: Vec<StancePeaks>,
    sim_s: f64,
    wall_s: f64,
}

/// Runs `seconds` of the demo circuit of `seed`; `policy` maps a frame to (knee, ankle) commands.
fn run(
    seed: u64,
    seconds: f64,
    mut policy: impl FnMut(&SensorFrame) -> (JointCommand, JointCommand),
) -> Run {
    let mut sim = Simulator::new(SimConfig::demo(seed));
    let mass = sim.subject().mass_kg;
    let mut frame = SensorFrame::default();
    let mut stances = Vec::new();
    let mut cur: Option<StancePeaks> = None;
    let t0 = Instant::now();
    let mut seq = 0u64;
    let mut swing_peak = (0.0f32, 0.0f32);
    while sim.time_s() < seconds {
        sim.sense(&mut frame);
        frame.seq = seq;
        frame.t_mono_ns = seq * 10_000_000;
        seq += 1;
        let (k, a) = policy(&frame);
        sim.step(&k, &a, DT);
        let stance = sim.in_stance();
        let tau = sim.applied_torque_nm();
        let js = sim.joint_state();
        let r = sim.reference();
        if stance {
            let c = cur.get_or_insert(StancePeaks {
                mode: sim.mode(),
                speed: frame.truth.speed_mps,
                ankle_pf: 0.0,
                knee_ext: 0.0,
                knee_excess_deg: -90.0,
                hs_err_deg: (js[0] - r.knee_rad).to_degrees(),
                swing_peak_deg: swing_peak,
            });
            c.ankle_pf = c.ankle_pf.max(-tau[1] / mass);
            c.knee_ext = c.knee_ext.max(-tau[0] / mass);
            if r.grf_bw > 0.3 {
                c.knee_excess_deg = c.knee_excess_deg.max((js[0] - r.knee_rad).to_degrees());
            }
        } else {
            if let Some(c) = cur.take() {
                stances.push(c);
                swing_peak = (0.0, 0.0);
            }
            swing_peak.0 = swing_peak.0.max(js[0].to_degrees());
            swing_peak.1 = swing_peak.1.max(r.knee_rad.to_degrees());
        }
    }
    Run {
        stats: sim.stats(),
        stances,
        sim_s: sim.time_s(),
        wall_s: t0.elapsed().as_secs_f64(),
    }
}

fn impedance_policy(seed: u64) -> impl FnMut(&SensorFrame) -> (JointCommand, JointCommand) {
    let mass = SimConfig::demo(seed).subject.mass_kg;
    let mut c = ImpedanceController::new(ImpedanceParams::default(), mass);
    move |f| {
        let o = c.step(f);
        (o.knee, o.ankle)
    }
}

fn mean(v: impl Iterator<Item = f32>) -> f32 {
    let (s, n) = v.fold((0.0, 0), |(s, n), x| (s + x, n + 1));
    if n == 0 { f32::NAN } else { s / n as f32 }
}

/// Least-squares slope of y over x.
fn slope(p: &[(f32, f32)]) -> f32 {
    let n = p.len() as f32;
    let mx = p.iter().map(|q| q.0).sum::<f32>() / n;
    let my = p.iter().map(|q| q.1).sum::<f32>() / n;
    let sxy: f32 = p.iter().map(|q| (q.0 - mx) * (q.1 - my)).sum();
    let sxx: f32 = p.iter().map(|q| (q.0 - mx).powi(2)).sum();
    sxy / sxx
}

#[test]
fn impedance_walks_the_demo_circuit() {
    // Two loops of ~45 s each, plus margin.
    let seconds = 100.0;
    let mut lw_points = Vec::new();
    // Seed 7 is the user of rt-config/sim.toml, for whom the default tables are tuned
    // (`osl-analyze calibrate`): they must walk without a fall. The other people walk on tables
    // tuned for someone else; their falls are printed, and their torques must still be those of
    // a knee and an ankle that support and push off.
    for seed in [7u64, 1, 2, 3, 4, 5, 6] {
        let r = run(seed, seconds, impedance_policy(seed));
        let cfg = SimConfig::demo(seed);
        println!(
            "seed {seed}: subject {} {:.0} kg {:.2} m, {:.0} sim-s in {:.2} wall-s ({:.0}x real time)",
            cfg.subject.id,
            cfg.subject.mass_kg,
            cfg.subject.height_m,
            r.sim_s,
            r.wall_s,
            r.sim_s / r.wall_s
        );
        println!(
            "  falls {} per mode {:?}, strides {:?}",
            r.stats.falls, r.stats.falls_per_mode, r.stats.strides
        );
        for m in Mode::WALKING {
            let st: Vec<_> = r.stances.iter().filter(|s| s.mode == m).collect();
            let ank = mean(st.iter().map(|s| s.ankle_pf));
            let kn = mean(st.iter().map(|s| s.knee_ext));
            let ex = st
                .iter()
                .map(|s| s.knee_excess_deg)
                .fold(f32::MIN, f32::max);
            let hs = mean(st.iter().map(|s| s.hs_err_deg));
            let sw = mean(st.iter().map(|s| s.swing_peak_deg.0));
            let swr = mean(st.iter().map(|s| s.swing_peak_deg.1));
            println!(
                "  {}: {} stances, peak ankle PF {ank:.2} Nm/kg, peak knee ext {kn:.2} Nm/kg, max knee excess {ex:.1} deg, \
                 HS knee err {hs:.1} deg, swing peak {sw:.0} (ref {swr:.0}) deg",
                m.abbrev(),
                st.len()
            );
        }
        if seed == 7 {
            assert_eq!(
                r.stats.falls, 0,
                "seed {seed}: falls {:?}",
                r.stats.falls_per_mode
            );
        }
        // A mode this person fell in has no completed strides to judge the torques by.
        let walked = |m: Mode| r.stats.falls_per_mode[m as usize] == 0;
        for m in Mode::WALKING.into_iter().filter(|&m| walked(m)) {
            assert!(
                r.stats.strides[m as usize] >= 4,
                "seed {seed}: {m:?} strides {:?}",
                r.stats.strides
            );
        }
        let by = |m: Mode| r.stances.iter().filter(move |s| s.mode == m);
        // Up to the 120 Nm actuator limit for the lightest subjects.
        let limit = (cfg.torque_limit_nm[0] / cfg.subject.mass_kg + 0.01).min(2.0);
        // Per mode: the ranges of the mean peak knee extension and ankle plantarflexion torques,
        // Nm/kg, wide enough for any tuning that supports and pushes off, narrow enough to catch a
        // torque in the wrong unit or sign (level walking's knee: up to the 1 Nm/kg of
        // able-bodied loading response plus a stiff heel strike).
        let ranges = [
            (Mode::LevelWalk, (0.1, 1.3), (0.5, 1.6)),
            (Mode::RampAscent, (0.2, limit), (0.2, 1.8)),
            (Mode::RampDescent, (0.2, 1.4), (0.2, 1.8)),
            (Mode::StairAscent, (0.5, limit), (0.2, 1.8)),
            (Mode::StairDescent, (0.5, 1.6), (0.2, 1.8)),
        ];
        for (m, knee, ankle) in ranges.into_iter().filter(|r| walked(r.0)) {
            let k = mean(by(m).map(|s| s.knee_ext));
            assert!(k > knee.0 && k <= knee.1, "seed {seed}: {m:?} knee {k}");
            let a = mean(by(m).map(|s| s.ankle_pf));
            assert!(a > ankle.0 && a < ankle.1, "seed {seed}: {m:?} ankle {a}");
        }
        lw_points.extend(
            by(Mode::LevelWalk)
                .filter(|s| (0.5..=0.9).contains(&s.speed))
                .map(|s| (s.speed, s.ankle_pf)),
        );
        // Speed is reported above (sim-s per wall-s), not asserted: timing belongs in measurements.
    }
    let b = slope(&lw_points);
    println!(
        "LW peak ankle torque vs speed: {b:.2} Nm/kg per m/s over {} stances",
        lw_points.len()
    );
    assert!(b > 0.4, "peak ankle torque increases with speed: slope {b}");
}

#[test]
fn unpowered_knee_in_stance_buckles() {
    let seed = 5;
    // Impedance everywhere except zero knee torque in stance.
    let mut imp = impedance_policy(seed);
    let r = run(seed, 60.0, move |f| {
        let (k, a) = imp(f);
        if f.truth.stance == 1 {
            (JointCommand::torque(0.0), a)
        } else {
            (k, a)
        }
    });
    println!(
        "zero knee torque in stance: falls {} {:?}",
        r.stats.falls, r.stats.falls_per_mode
    );
    assert!(r.stats.falls > 10, "falls {}", r.stats.falls);
    // Both joints limp.
    let r = run(seed, 30.0, |_| {
        (JointCommand::torque(0.0), JointCommand::torque(0.0))
    });
    println!(
        "zero torque: falls {} {:?}",
        r.stats.falls, r.stats.falls_per_mode
    );
    assert!(r.stats.falls > 5, "falls {}", r.stats.falls);
    // A confused driver (invalid mode) is zero torque too.
    let bad = JointCommand {
        mode: 7,
        ..JointCommand::impedance(0.0, 0.0, 500.0, 10.0, 0.0)
    };
    let r2 = run(seed, 30.0, move |_| (bad, bad));
    assert_eq!(
        r2.stats, r.stats,
        "invalid command mode acts as zero torque"
    );
}
