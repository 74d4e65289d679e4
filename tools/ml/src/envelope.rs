//! Learns the output envelope ([`osl_control::envelope`]) from the demonstrations: per cell of
//! axial load, knee and ankle angle and knee velocity, the range of the torque per kg the demonstrator delivered.

use crate::dataset::{Recording, col};
use osl_control::envelope::{EnvelopeTable, SCHEMA};
use osl_msgs::ch;

/// Axial-load bin edges, body weights: swing, the loading and unloading ramps, full stance.
pub const LOAD_EDGES_BW: [f32; 7] = [0.05, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2];
/// Knee-angle bin edges, degrees.
pub const KNEE_EDGES_DEG: [f32; 9] = [5.0, 10.0, 15.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0];
/// Ankle-angle bin edges, degrees (dorsiflexion +).
pub const ANKLE_EDGES_DEG: [f32; 7] = [-15.0, -10.0, -5.0, 0.0, 5.0, 10.0, 15.0];
/// Knee-velocity bin edges, rad/s: extending, about still, flexing (the same state asks for
/// different torques on the way in and out: loading response against push-off, swing flexion
/// against extension).
pub const KNEE_VEL_EDGES_RAD_S: [f32; 2] = [-1.0, 1.0];
/// Samples a cell needs to keep its own range; fewer and it gets its load band's.
pub const MIN_CELL_SAMPLES: u32 = 50;

/// The envelope of the demonstrations in `recs` (on-policy rounds and the samples near a fall
/// left out: those are not the demonstrator walking well). `source` names the data.
pub fn learn(recs: &[Recording], source: &str) -> anyhow::Result<EnvelopeTable> {
    let deg = |e: &[f32]| e.iter().map(|d| d.to_radians()).collect::<Vec<_>>();
    let mut t = EnvelopeTable {
        schema: SCHEMA.into(),
        load_edges_bw: LOAD_EDGES_BW.to_vec(),
        knee_edges_rad: deg(&KNEE_EDGES_DEG),
        ankle_edges_rad: deg(&ANKLE_EDGES_DEG),
        knee_vel_edges_rad_s: KNEE_VEL_EDGES_RAD_S.to_vec(),
        cells: Vec::new(),
        samples: Vec::new(),
        source: String::new(),
    };
    let n = t.cell_count();
    let empty = [
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
    ];
    let mut cells = vec![empty; n];
    let mut samples = vec![0u32; n];
    let bands = LOAD_EDGES_BW.len() + 1;
    let per_band = n / bands;
    let mut band = vec![empty; bands];
    let mut used = 0u64;
    let widen = |r: &mut [f32; 4], k: f32, a: f32| {
        *r = [r[0].min(k), r[1].max(k), r[2].min(a), r[3].max(a)];
    };
    for r in recs.iter().filter(|r| r.info.on_policy_round == 0) {
        let bw = r.info.mass_kg * osl_cycle::G as f32;
        let c = &r.cols;
        for i in (0..r.len()).filter(|&i| r.near_fall[i] == 0) {
            let (k, a) = (c[col::TAU_KNEE][i], c[col::TAU_ANKLE][i]);
            let load = c[col::AXIAL_LOAD][i] / bw;
            let (knee, ankle) = (
                c[col::CH0 + ch::KNEE_POS][i],
                c[col::CH0 + ch::ANKLE_POS][i],
            );
            let vel = c[col::CH0 + ch::KNEE_VEL][i];
            if ![k, a, load, knee, ankle, vel].iter().all(|x| x.is_finite()) {
                continue;
            }
            let cell = t.cell(load, knee, ankle, vel);
            widen(&mut cells[cell], k, a);
            widen(&mut band[cell / per_band], k, a);
            samples[cell] += 1;
            used += 1;
        }
    }
    anyhow::ensure!(used > 0, "{source}: no demonstration samples to learn from");
    for (i, cell) in cells.iter_mut().enumerate() {
        if samples[i] < MIN_CELL_SAMPLES {
            samples[i] = 0;
            let b = band[i / per_band];
            // A load band the demonstrator never reached: nothing is trusted there but the
            // range of every band together.
            *cell = if b[0].is_finite() {
                b
            } else {
                band.iter()
                    .filter(|b| b[0].is_finite())
                    .fold(empty, |acc, b| {
                        [
                            acc[0].min(b[0]),
                            acc[1].max(b[1]),
                            acc[2].min(b[2]),
                            acc[3].max(b[3]),
                        ]
                    })
            };
        }
    }
    t.cells = cells;
    t.samples = samples;
    t.source = format!("{source}: {used} demonstration samples");
    t.validate().map_err(|e| anyhow::anyhow!("{source}: {e}"))?;
    Ok(t)
}

/// Share of the samples (demonstrations, away from falls) whose torques at their state lie more
/// than `tol_nm_per_kg` outside `table`, and the number judged.
pub fn outside_share(recs: &[Recording], table: &EnvelopeTable, tol_nm_per_kg: f32) -> (f64, u64) {
    let (mut out, mut n) = (0u64, 0u64);
    for r in recs.iter().filter(|r| r.info.on_policy_round == 0) {
        let bw = r.info.mass_kg * osl_cycle::G as f32;
        let c = &r.cols;
        for i in (0..r.len()).filter(|&i| r.near_fall[i] == 0) {
            let cell = table.cell(
                c[col::AXIAL_LOAD][i] / bw,
                c[col::CH0 + ch::KNEE_POS][i],
                c[col::CH0 + ch::ANKLE_POS][i],
                c[col::CH0 + ch::KNEE_VEL][i],
            );
            let e = table.excess(cell, c[col::TAU_KNEE][i], c[col::TAU_ANKLE][i]);
            n += 1;
            out += u64::from(e > tol_nm_per_kg);
        }
    }
    (out as f64 / n.max(1) as f64, n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{RecordingBuilder, SubjectInfo};
    use osl_msgs::SensorFrame;

    /// A recording of `n` samples: stance at 1 BW with knee 0.2 rad, ankle 0.1 rad and torques
    /// `tau(i)`.
    fn rec(n: usize, tau: impl Fn(usize) -> [f32; 2]) -> Recording {
        let mut b = RecordingBuilder::default();
        for i in 0..n {
            let mut f = SensorFrame {
                axial_load_n: 70.0 * osl_cycle::G as f32,
                ..Default::default()
            };
            f.channels[ch::KNEE_POS] = 0.2;
            f.channels[ch::ANKLE_POS] = 0.1;
            b.push(&f, 0, [0.2, 0.1], tau(i));
        }
        b.finish(SubjectInfo::unscaled(1, 70.0), None, 0)
    }

    #[test]
    fn a_cell_holds_the_range_it_saw_and_unseen_cells_their_load_band() {
        let r = rec(200 + osl_msgs::SWING_HORIZON, |i| {
            [0.5 + 0.001 * i as f32, 1.0]
        });
        let t = learn(std::slice::from_ref(&r), "test").expect("learns");
        let c = t.cell(1.0, 0.2, 0.1, 0.0);
        assert!(t.samples[c] >= MIN_CELL_SAMPLES);
        assert!((t.cells[c][0] - 0.5).abs() < 1e-6 && (t.cells[c][1] - 0.699).abs() < 1e-3);
        // Another knee angle in the same load band: that band's range.
        let other = t.cell(1.0, 1.0, 0.1, 0.0);
        assert_eq!(t.samples[other], 0);
        assert_eq!(t.cells[other], t.cells[c]);
        // Its own samples are inside; a sample 0.3 Nm/kg higher is not.
        assert_eq!(outside_share(&[r], &t, 0.0).0, 0.0);
        let high = rec(200 + osl_msgs::SWING_HORIZON, |i| {
            [0.8 + 0.001 * i as f32 + 0.2, 1.0]
        });
        assert_eq!(outside_share(&[high], &t, 0.2).0, 1.0);
    }
}
