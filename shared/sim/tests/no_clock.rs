//! No sensor channel may be a cleaner clock than the leg's own sagittal motion. For every channel,
//! per walking stride, the best two-harmonic function of the simulator's true stride phase is
//! fitted by least squares; the out-of-plane channels (acc y, gyro x and z of the three IMUs; Fy,
//! Mx, Mz of the load cell) must have a median R² below the knee angle's and below 0.8.
//!
//! The leg is driven by a stiff tracker of the user's reference, so the walk is clean and every
//! mode of the demo circuit is covered.

use osl_msgs::{CHANNEL_NAMES, JointCommand, Mode, N_CHANNELS, SensorFrame, ch};
use osl_sim::{SimConfig, Simulator};

/// The out-of-plane channels.
fn out_of_plane() -> Vec<usize> {
    ch::OUT_OF_PLANE.to_vec()
}

/// R² of the best `a0 + Σ_{k=1,2} a_k cos(2πkφ) + b_k sin(2πkφ)` through `(φ, y)`.
// Gauss-Jordan elimination reads clearest with row and column indices.
#[allow(clippy::needless_range_loop)]
fn harmonic_r2(phase: &[f32], y: &[f32]) -> f64 {
    let basis = |p: f64| {
        let w = std::f64::consts::TAU * p;
        [1.0, w.cos(), w.sin(), (2.0 * w).cos(), (2.0 * w).sin()]
    };
    let mut a = [[0.0f64; 6]; 5];
    for (&p, &v) in phase.iter().zip(y) {
        let b = basis(f64::from(p));
        for i in 0..5 {
            for j in 0..5 {
                a[i][j] += b[i] * b[j];
            }
            a[i][5] += b[i] * f64::from(v);
        }
    }
    // Gauss-Jordan with partial pivoting on the 5x5 normal equations.
    for c in 0..5 {
        let p = (c..5)
            .max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))
            .expect("rows");
        a.swap(c, p);
        let d = a[c][c];
        if d.abs() < 1e-12 {
            return 0.0;
        }
        for j in c..6 {
            a[c][j] /= d;
        }
        for i in 0..5 {
            if i != c {
                let f = a[i][c];
                for j in c..6 {
                    a[i][j] -= f * a[c][j];
                }
            }
        }
    }
    let coef: Vec<f64> = (0..5).map(|i| a[i][5]).collect();
    let n = y.len() as f64;
    let mean = y.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    let (mut res, mut tot) = (0.0, 0.0);
    for (&p, &v) in phase.iter().zip(y) {
        let b = basis(f64::from(p));
        let fit: f64 = b.iter().zip(&coef).map(|(x, c)| x * c).sum();
        res += (f64::from(v) - fit).powi(2);
        tot += (f64::from(v) - mean).powi(2);
    }
    if tot <= 0.0 { 1.0 } else { 1.0 - res / tot }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median per-stride R² of the knee angle and of every out-of-plane channel, over 240 s of the
/// demo circuit with the sensor model chosen by `clockless`; prints them.
fn medians(clockless: bool) -> (f64, Vec<(&'static str, f64)>) {
    let mut cfg = SimConfig::demo(7);
    cfg.clockless_sensors = clockless;
    let mass = cfg.subject.mass_kg;
    let mut sim = Simulator::new(cfg);
    let mut f = SensorFrame::default();
    // Per stride: phases and every channel.
    let mut strides: Vec<(Vec<f32>, Vec<[f32; N_CHANNELS]>)> = Vec::new();
    let mut cur: (Vec<f32>, Vec<[f32; N_CHANNELS]>) = (Vec::new(), Vec::new());
    let mut last_phase = 0.0f32;
    let mut cur_walking = false;
    while sim.time_s() < 240.0 {
        sim.sense(&mut f);
        let phase = f.truth.gait_phase;
        if phase < last_phase {
            if cur_walking && cur.0.len() > 60 {
                strides.push(std::mem::take(&mut cur));
            }
            cur = (Vec::new(), Vec::new());
            cur_walking = true;
        }
        let walking = !matches!(Mode::from_u8(f.truth.mode), Mode::Standing | Mode::Unknown);
        cur_walking &= walking;
        last_phase = phase;
        cur.0.push(phase);
        cur.1.push(f.channels);
        let r = sim.reference();
        let ff = |tau_per_kg: f32| {
            if f.truth.stance == 1 {
                tau_per_kg * mass
            } else {
                0.0
            }
        };
        let knee = JointCommand::impedance(r.knee_rad, 0.0, 600.0, 10.0, ff(r.knee_tau_nm_per_kg));
        let ankle =
            JointCommand::impedance(r.ankle_rad, 0.0, 600.0, 6.0, ff(r.ankle_tau_nm_per_kg));
        sim.step(&knee, &ankle, 0.01);
    }
    assert!(strides.len() > 80, "{} strides", strides.len());
    let r2 = |c: usize| {
        median(
            strides
                .iter()
                .map(|(p, x)| harmonic_r2(p, &x.iter().map(|v| v[c]).collect::<Vec<_>>()))
                .collect(),
        )
    };
    let knee = r2(ch::KNEE_POS);
    println!("knee angle median R² {knee:.3}");
    let channels = out_of_plane()
        .into_iter()
        .map(|c| {
            let v = r2(c);
            println!("{:>14} median R² {v:.3}", CHANNEL_NAMES[c]);
            (CHANNEL_NAMES[c], v)
        })
        .collect();
    (knee, channels)
}

#[test]
fn no_out_of_plane_channel_is_a_cleaner_clock_than_the_knee() {
    let (knee, channels) = medians(true);
    let bad: Vec<_> = channels
        .into_iter()
        .filter(|&(_, v)| !(v < knee && v < 0.8))
        .collect();
    assert!(knee > 0.8, "the knee angle is the leg's clock: {knee}");
    assert!(
        bad.is_empty(),
        "cleaner clocks than the knee ({knee:.3}): {bad:?}"
    );
}

/// Negative control on the simulator itself: the legacy sensor model, whose out-of-plane axes are
/// functions of the gait phase, must fail the check above.
#[test]
fn the_legacy_sensor_model_leaks_the_phase() {
    let (knee, channels) = medians(false);
    let leaks = channels
        .iter()
        .filter(|&&(_, v)| !(v < knee && v < 0.8))
        .count();
    assert!(leaks >= 6, "knee {knee:.3}: {channels:?}");
}

/// The fit must be able to fail a channel: the old sensor model's out-of-plane axes (a fixed
/// function of the phase plus white noise) score near 1, white noise near 0.
#[test]
fn the_harmonic_fit_catches_a_phase_clock() {
    let phase: Vec<f32> = (0..120).map(|i| i as f32 / 120.0).collect();
    let mut x = 0x2545_F491_4F6C_DD1Du64;
    let mut white = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f32 / (1u64 << 53) as f32 - 0.5
    };
    let clock: Vec<f32> = phase
        .iter()
        .map(|&p| 0.3 * (std::f32::consts::TAU * p + 1.0).sin() + 0.04 * white())
        .collect();
    let noise: Vec<f32> = phase.iter().map(|_| white()).collect();
    assert!(harmonic_r2(&phase, &clock) > 0.95);
    assert!(harmonic_r2(&phase, &noise) < 0.2);
}
