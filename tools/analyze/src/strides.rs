//! Strides of a run: cut at prosthetic heel strikes, normalised to 0–100 % of the stride, and
//! averaged per mode.

use osl_msgs::Mode;

use crate::offline::Tick;

/// Samples of a normalised stride (0, 1, …, 100 %).
pub const POINTS: usize = 101;

/// Strides longer than this are pauses (standing), not gait, s.
const MAX_STRIDE_S: f32 = 3.0;

/// One stride, resampled to [`POINTS`] samples from heel strike to the next heel strike.
#[derive(Debug, Clone)]
pub struct Stride {
    /// Truth mode at heel strike (the stride's mode).
    pub mode: Mode,
    /// Duration, s.
    pub duration_s: f32,
    /// Knee and ankle angle, deg.
    pub angles_deg: [[f32; POINTS]; 2],
    /// Knee and ankle torque, Nm/kg.
    pub tau_nm_per_kg: [[f32; POINTS]; 2],
}

/// The walking strides of `ticks` (standing and over-long strides left out).
pub fn strides(ticks: &[Tick], mass_kg: f32) -> Vec<Stride> {
    let strikes: Vec<usize> = (1..ticks.len())
        .filter(|&i| ticks[i].stance && !ticks[i - 1].stance)
        .collect();
    strikes
        .windows(2)
        .filter_map(|w| {
            let seg = &ticks[w[0]..=w[1]];
            let duration_s = seg[seg.len() - 1].t_s - seg[0].t_s;
            let mode = seg[0].mode;
            if !Mode::WALKING.contains(&mode) || duration_s > MAX_STRIDE_S || seg.len() < 10 {
                return None;
            }
            let resample = |f: &dyn Fn(&Tick) -> f32| -> [f32; POINTS] {
                std::array::from_fn(|k| {
                    let x = k as f32 / (POINTS - 1) as f32 * (seg.len() - 1) as f32;
                    let i = (x.floor() as usize).min(seg.len() - 2);
                    let a = x - i as f32;
                    f(&seg[i]) * (1.0 - a) + f(&seg[i + 1]) * a
                })
            };
            Some(Stride {
                mode,
                duration_s,
                angles_deg: [
                    resample(&|t| t.angles_rad[0].to_degrees()),
                    resample(&|t| t.angles_rad[1].to_degrees()),
                ],
                tau_nm_per_kg: [
                    resample(&|t| t.tau_nm[0] / mass_kg),
                    resample(&|t| t.tau_nm[1] / mass_kg),
                ],
            })
        })
        .collect()
}

/// Mean profiles of one mode's strides.
#[derive(Debug, Clone)]
pub struct ModeMean {
    /// Strides averaged.
    pub n: usize,
    /// Mean knee and ankle angle, deg.
    pub angles_deg: [[f32; POINTS]; 2],
    /// Mean knee and ankle torque, Nm/kg.
    pub tau_nm_per_kg: [[f32; POINTS]; 2],
}

/// The mean of the strides of `mode`, or None when there is none.
pub fn mode_mean(strides: &[Stride], mode: Mode) -> Option<ModeMean> {
    let of: Vec<&Stride> = strides.iter().filter(|s| s.mode == mode).collect();
    if of.is_empty() {
        return None;
    }
    let n = of.len() as f32;
    let mean = |f: &dyn Fn(&Stride) -> &[f32; POINTS]| -> [f32; POINTS] {
        std::array::from_fn(|k| of.iter().map(|s| f(s)[k]).sum::<f32>() / n)
    };
    Some(ModeMean {
        n: of.len(),
        angles_deg: [mean(&|s| &s.angles_deg[0]), mean(&|s| &s.angles_deg[1])],
        tau_nm_per_kg: [
            mean(&|s| &s.tau_nm_per_kg[0]),
            mean(&|s| &s.tau_nm_per_kg[1]),
        ],
    })
}

/// Root-mean-square difference of two profiles.
pub fn rms_diff(a: &[f32; POINTS], b: &[f32; POINTS]) -> f32 {
    (a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>() / POINTS as f32).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use osl_control::gate::Verdict;

    fn tick(t_s: f32, stance: bool, knee: f32) -> Tick {
        Tick {
            t_s,
            mode: Mode::LevelWalk,
            stance,
            angles_rad: [knee, 0.0],
            tau_nm: [10.0, -20.0],
            verdict: Verdict::Applied,
            shadow: crate::offline::ShadowTick::NONE,
            predicted_tau_nm_per_kg: [f32::NAN; 2],
            falls: 0,
        }
    }

    #[test]
    fn strides_are_cut_at_heel_strikes_and_resampled() {
        // Three strides of 1 s (60 stance, 40 swing ticks); the knee angle ramps within each.
        let mut ticks = Vec::new();
        for s in 0..3 {
            for i in 0..100 {
                ticks.push(tick((s * 100 + i) as f32 * 0.01, i < 60, i as f32 * 0.01));
            }
        }
        // The first heel strike is at tick 0 with nothing before it, so strikes are at 100, 200:
        // one complete stride in between.
        let st = strides(&ticks, 50.0);
        assert_eq!(st.len(), 1);
        let s = &st[0];
        assert!((s.duration_s - 1.0).abs() < 1e-4);
        assert!(s.angles_deg[0][0].abs() < 1e-4, "starts at the strike");
        // Halfway through the stride is tick 150 (knee 0.5 rad).
        assert!((s.angles_deg[0][50] - 0.5f32.to_degrees()).abs() < 1e-3);
        assert!((s.tau_nm_per_kg[1][10] + 0.4).abs() < 1e-6);
        let m = mode_mean(&st, Mode::LevelWalk).expect("a LW stride");
        assert_eq!(m.n, 1);
        assert!(mode_mean(&st, Mode::RampAscent).is_none());
        assert_eq!(rms_diff(&m.angles_deg[0], &s.angles_deg[0]), 0.0);
        let shifted: [f32; POINTS] = std::array::from_fn(|k| s.angles_deg[0][k] + 2.0);
        assert!((rms_diff(&shifted, &s.angles_deg[0]) - 2.0).abs() < 1e-4);
    }

    #[test]
    fn standing_pauses_are_not_strides() {
        let mut ticks = vec![tick(0.0, false, 0.0)];
        ticks.extend((1..500).map(|i| tick(i as f32 * 0.01, i < 450, 0.0)));
        ticks.push(tick(5.0, true, 0.0));
        assert!(strides(&ticks, 70.0).is_empty(), "a 5 s stride is a pause");
    }
}
