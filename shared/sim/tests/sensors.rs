//! Sensor sanity and determinism of the simulator, driven by simple held impedance commands.

use osl_msgs::{JointCommand, Mode, SensorFrame, ch, valid};
use osl_sim::{Circuit, G, Segment, SegmentLength, SimConfig, Simulator, SubjectParams};

/// Segment pitch computed from a frame's angles.
type PitchFn = dyn Fn(&SensorFrame) -> f32;

/// A stiff pose-holding command: enough to stand and to walk a few strides badly.
fn hold(theta: f32) -> JointCommand {
    JointCommand::impedance(theta, 0.0, 400.0, 8.0, 0.0)
}

fn frames(cfg: SimConfig, seconds: f64) -> Vec<SensorFrame> {
    let mut sim = Simulator::new(cfg);
    let mut out = Vec::new();
    let mut f = SensorFrame::default();
    while sim.time_s() < seconds {
        sim.sense(&mut f);
        out.push(f);
        // Knee straight-ish in stance, flexed in swing, so the trace has real motion.
        let knee = if f.truth.stance == 1 {
            hold(0.08)
        } else {
            hold(0.2)
        };
        sim.step(&knee, &hold(0.0), 0.01);
    }
    out
}

#[test]
fn same_seed_same_frames_different_seed_different_frames() {
    let a = frames(SimConfig::demo(11), 20.0);
    let b = frames(SimConfig::demo(11), 20.0);
    assert_eq!(a.len(), b.len());
    assert!(
        a.iter().zip(&b).all(|(x, y)| x == y),
        "bit-identical frames"
    );
    let c = frames(SimConfig::demo(12), 20.0);
    let differing = a
        .iter()
        .zip(&c)
        .filter(|(x, y)| x.channels != y.channels)
        .count();
    assert!(
        differing > a.len() / 2,
        "different seeds differ ({differing} of {})",
        a.len()
    );
    // Noise off changes the readings but not the walk (independent random streams).
    let mut cfg = SimConfig::demo(11);
    cfg.noise = false;
    let d = frames(cfg, 20.0);
    assert!(a.iter().zip(&d).any(|(x, y)| x.channels != y.channels));
    assert!(
        a.iter()
            .zip(&d)
            .all(|(x, y)| x.truth.mode == y.truth.mode && x.truth.gait_phase == y.truth.gait_phase)
    );
}

#[test]
fn standing_still_reads_gravity_and_body_weight() {
    let subject = SubjectParams::nominal(0, 80.0, 1.75);
    let circuit = Circuit::new(vec![Segment::standing(5.0)], false).expect("valid circuit");
    let mut cfg = SimConfig::new(1, subject, circuit);
    cfg.noise = false;
    let mut sim = Simulator::new(cfg);
    let mut f = SensorFrame::default();
    for _ in 0..200 {
        sim.sense(&mut f);
        sim.step(&hold(0.05), &hold(0.017), 0.01);
    }
    sim.sense(&mut f);
    assert_eq!(f.valid, valid::ALL_DEVICES | valid::SIM_TRUTH);
    assert_eq!(f.true_mode(), Mode::Standing);
    let c = &f.channels;
    for imu in [ch::IMU_SHANK, ch::IMU_THIGH, ch::IMU_FOOT] {
        assert!(
            (c[imu + ch::ACC_Z] - G as f32).abs() < 0.15,
            "acc z {}",
            c[imu + ch::ACC_Z]
        );
        // A few degrees of knee flexion tilt the shank and foot: gravity shows on x.
        assert!(
            c[imu + ch::ACC_X].abs() < 1.0,
            "acc x {}",
            c[imu + ch::ACC_X]
        );
        assert!(c[imu + ch::GYRO_Y].abs() < 0.02);
    }
    let bw = 80.0 * G as f32;
    let share = subject.standing_share;
    assert!(
        (f.axial_load_n - share * bw).abs() < 0.08 * bw,
        "Fz {} vs {}",
        f.axial_load_n,
        share * bw
    );
    assert_eq!(f.axial_load_n, c[ch::LC_FZ]);
    assert!(f.thigh_tilt_rad.abs() < 0.01);
    assert!(
        (c[ch::KNEE_POS] - 0.05).abs() < 0.05,
        "knee {}",
        c[ch::KNEE_POS]
    );
    assert_eq!(f.truth.stance, 1);
}

#[test]
fn encoder_is_quantised_to_14_bits() {
    let mut cfg = SimConfig::demo(2);
    cfg.noise = false;
    for f in frames(cfg, 3.0) {
        for q in [f.channels[ch::KNEE_POS], f.channels[ch::ANKLE_POS]] {
            let counts = f64::from(q) / osl_sim::ENCODER_LSB_RAD;
            assert!((counts - counts.round()).abs() < 1e-3, "{counts}");
        }
    }
}

#[test]
fn gyro_is_the_derivative_of_segment_pitch() {
    let subject = SubjectParams::nominal(0, 80.0, 1.75);
    let circuit =
        Circuit::new(vec![Segment::level(0.8, SegmentLength::Strides(8))], false).expect("valid");
    let mut cfg = SimConfig::new(3, subject, circuit);
    cfg.noise = false;
    let fr = frames(cfg, 10.0);
    // Pitch of each segment from the angles (osl-msgs frame convention): positive pitch turns z
    // toward x, so a flexing hip pitches the thigh negatively.
    let thigh = |f: &SensorFrame| -f.thigh_tilt_rad;
    let shank = |f: &SensorFrame| f.channels[ch::KNEE_POS] - f.thigh_tilt_rad;
    let foot =
        |f: &SensorFrame| f.channels[ch::KNEE_POS] - f.thigh_tilt_rad - f.channels[ch::ANKLE_POS];
    let pitches: [(usize, &PitchFn); 3] = [
        (ch::IMU_THIGH, &thigh),
        (ch::IMU_SHANK, &shank),
        (ch::IMU_FOOT, &foot),
    ];
    for (imu, pitch) in pitches {
        // Trapezoidal integral of the gyro over 100 ms windows against the change of pitch.
        let (mut err, mut mag, mut n) = (0.0f32, 0.0f32, 0);
        for w in fr.windows(11).skip(100).step_by(5) {
            let integral: f32 = w
                .windows(2)
                .map(|p| {
                    0.005 * (p[0].channels[imu + ch::GYRO_Y] + p[1].channels[imu + ch::GYRO_Y])
                })
                .sum();
            let d = pitch(&w[10]) - pitch(&w[0]);
            err += (integral - d).abs();
            mag += d.abs();
            n += 1;
        }
        let (err, mag) = (err / n as f32, mag / n as f32);
        println!(
            "imu {imu}: mean |∫gyro - Δpitch| {err:.4} rad, mean |Δpitch| {mag:.4} rad per 100 ms"
        );
        assert!(mag > 0.03, "segment moves");
        assert!(err < 0.05 * mag, "gyro integrates to the pitch");
    }
}

#[test]
fn level_walking_timing_and_load_are_plausible() {
    let subject = SubjectParams::nominal(0, 80.0, 1.75);
    for (v, lo, hi) in [(0.4, 1.5, 1.7), (0.9, 1.1, 1.3)] {
        let circuit =
            Circuit::new(vec![Segment::level(v, SegmentLength::Strides(6))], false).expect("valid");
        let mut cfg = SimConfig::new(4, subject, circuit);
        cfg.noise = false;
        let fr = frames(cfg, 6.0);
        let walking: Vec<_> = fr
            .iter()
            .filter(|f| f.true_mode() == Mode::LevelWalk)
            .collect();
        let stance =
            walking.iter().filter(|f| f.truth.stance == 1).count() as f32 / walking.len() as f32;
        assert!((0.55..0.68).contains(&stance), "stance share {stance}");
        let peak = fr.iter().map(|f| f.axial_load_n).fold(0.0, f32::max) / (80.0 * G as f32);
        assert!((0.95..1.4).contains(&peak), "peak load {peak} BW");
        // Stride time from the phase wrap-arounds.
        let wraps: Vec<usize> = fr
            .windows(2)
            .enumerate()
            .filter(|(_, w)| {
                w[1].truth.gait_phase < w[0].truth.gait_phase && w[1].true_mode() == Mode::LevelWalk
            })
            .map(|(i, _)| i)
            .collect();
        let t = (wraps[2] - wraps[1]) as f32 * 0.01;
        assert!((lo..hi).contains(&t), "stride {t} s at {v} m/s");
        // Forefoot loading in late stance gives My < 0 (osl-msgs convention).
        let my_min = fr.iter().map(|f| f.channels[ch::LC_MY]).fold(0.0, f32::min);
        assert!(my_min < -20.0, "My {my_min}");
    }
}
