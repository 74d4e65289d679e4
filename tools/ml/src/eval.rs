//! Offline evaluation: leave-one-subject-out R² of both networks by mode (and by horizon for
//! swing), against a ridge regression on the current frame only (no history).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use burn::tensor::Device;
use nalgebra::{DMatrix, DVector};
use osl_model::Role;
use osl_msgs::{Mode, SWING_HORIZON};
use serde::{Deserialize, Serialize};

use crate::dataset::Recording;
use crate::train::{Prepared, RoleSpec, TrainConfig, Trained, predict, train};

/// Short names of the five walking modes, in [`Mode::WALKING`] order.
pub const MODE_NAMES: [&str; 5] = ["LW", "RA", "RD", "SA", "SD"];

/// Coefficient of determination of `yhat` against `y`; `None` with fewer than 2 samples or a
/// constant `y`.
pub fn r2(y: &[f64], yhat: &[f64]) -> Option<f64> {
    if y.len() < 2 {
        return None;
    }
    let mean = y.iter().sum::<f64>() / y.len() as f64;
    let ss_tot: f64 = y.iter().map(|v| (v - mean).powi(2)).sum();
    let ss_res: f64 = y.iter().zip(yhat).map(|(a, b)| (a - b).powi(2)).sum();
    (ss_tot > 0.0).then(|| 1.0 - ss_res / ss_tot)
}

/// R² of one held-out subject for one role: `[mode][output]`.
pub type Scores = Vec<Vec<Option<f64>>>;

/// Scores the predictions of each part (`[out][len]` for its [`Prepared`], e.g. the trials of
/// one subject) against that part's labels on this role's phase, t ≥ `warm` within each part,
/// pooled by mode.
pub fn score(parts: &[(Vec<f32>, &Prepared)], warm: usize) -> Scores {
    let o = parts.first().map_or(0, |(_, p)| p.y.len() / p.len.max(1));
    Mode::WALKING
        .iter()
        .map(|m| {
            (0..o)
                .map(|j| {
                    let (mut y, mut yh) = (Vec::new(), Vec::new());
                    for (pred, p) in parts {
                        for t in (warm..p.len).filter(|&t| p.in_phase[t] && p.mode[t] == *m as u8) {
                            y.push(f64::from(p.y[j * p.len + t]));
                            yh.push(f64::from(pred[j * p.len + t]));
                        }
                    }
                    r2(&y, &yh)
                })
                .collect()
        })
        .collect()
}

/// Ridge regression from the current (z-scored) frame to the labels: the no-history baseline.
#[derive(Debug, Clone)]
pub struct Ridge {
    /// `(in_ch + 1) × out_ch`; the last row is the intercept.
    beta: DMatrix<f64>,
}

impl Ridge {
    /// Fits on this role's phase samples of `data`, each walking mode weighted to the same mix
    /// the TCN's resampling uses, with penalty `lambda` on the (non-intercept) weights.
    pub fn fit(data: &[Prepared], mix: [f64; 5], lambda: f64) -> anyhow::Result<Ridge> {
        let c = data[0].x.len() / data[0].len;
        let o = data[0].y.len() / data[0].len;
        let mut counts = [0usize; 5];
        for p in data {
            for t in 0..p.len {
                if let Some(m) = mode_index(p.mode[t])
                    && p.in_phase[t]
                {
                    counts[m] += 1;
                }
            }
        }
        let mut xtx = DMatrix::<f64>::zeros(c + 1, c + 1);
        let mut xty = DMatrix::<f64>::zeros(c + 1, o);
        let mut f = DVector::<f64>::zeros(c + 1);
        for p in data {
            for t in 0..p.len {
                let Some(m) = mode_index(p.mode[t]) else {
                    continue;
                };
                if !p.in_phase[t] || counts[m] == 0 {
                    continue;
                }
                let w = mix[m] / counts[m] as f64;
                for i in 0..c {
                    f[i] = f64::from(p.x[i * p.len + t]);
                }
                f[c] = 1.0;
                xtx.ger(w, &f, &f, 1.0);
                for j in 0..o {
                    let y = f64::from(p.y[j * p.len + t]);
                    for i in 0..=c {
                        xty[(i, j)] += w * f[i] * y;
                    }
                }
            }
        }
        for i in 0..c {
            xtx[(i, i)] += lambda;
        }
        let beta = xtx
            .cholesky()
            .context("ridge normal equations are not positive definite")?
            .solve(&xty);
        Ok(Ridge { beta })
    }

    /// Predictions `[out][len]` for every sample of `p`.
    pub fn predict(&self, p: &Prepared) -> Vec<f32> {
        let c = self.beta.nrows() - 1;
        let o = self.beta.ncols();
        let mut out = vec![0f32; o * p.len];
        for t in 0..p.len {
            for j in 0..o {
                let mut s = self.beta[(c, j)];
                for i in 0..c {
                    s += self.beta[(i, j)] * f64::from(p.x[i * p.len + t]);
                }
                out[j * p.len + t] = s as f32;
            }
        }
        out
    }
}

fn mode_index(m: u8) -> Option<usize> {
    Mode::WALKING.iter().position(|w| *w as u8 == m)
}

/// Mean and standard deviation across subjects.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeanSd {
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation (0 with one subject).
    pub sd: f64,
}

fn mean_sd(v: &[f64]) -> Option<MeanSd> {
    if v.is_empty() {
        return None;
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let sd = if v.len() > 1 {
        (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        0.0
    };
    Some(MeanSd { mean, sd })
}

/// Both networks' and the baseline's scores for one held-out subject.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FoldResult {
    /// Held-out subject.
    pub subject: u8,
    /// Stance TCN, `[mode][knee, ankle]`.
    pub stance_tcn: Scores,
    /// Stance baseline.
    pub stance_base: Scores,
    /// Swing TCN, `[mode][knee +1, ankle +1, knee +2, …]` (the model's output order).
    pub swing_tcn: Scores,
    /// Swing baseline.
    pub swing_base: Scores,
    /// Epochs trained (stance, swing).
    pub epochs: (usize, usize),
    /// Wall time of the fold, s.
    pub wall_s: f64,
}

/// A finished fold as the evaluation keeps it, `<out>/folds/subject-NN.json`, with what it was
/// computed from: a fold trains two networks from scratch (tens of minutes here), so an
/// interrupted `osl-ml eval` or `all` picks up at the first fold it has no result for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeptFold {
    /// sha256 of the dataset file the fold was trained and scored on.
    pub dataset_sha256: String,
    /// The training settings, as JSON.
    pub train_config: serde_json::Value,
    /// The result.
    pub result: FoldResult,
}

/// Where the fold holding out `subject` is kept under `out`.
pub fn kept_fold_path(out: &Path, subject: u8) -> std::path::PathBuf {
    out.join("folds").join(format!("subject-{subject:02}.json"))
}

/// The kept result of the fold holding out `subject`, if there is one computed from the same
/// dataset (`dataset_sha256`) and settings; a file from other inputs is ignored (and later
/// overwritten), an unreadable one is an error.
pub fn kept_fold(
    out: &Path,
    subject: u8,
    dataset_sha256: &str,
    cfg: &TrainConfig,
) -> anyhow::Result<Option<FoldResult>> {
    let p = kept_fold_path(out, subject);
    let text = match std::fs::read_to_string(&p) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("reading {}", p.display())),
    };
    let k: KeptFold =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
    let same = k.dataset_sha256 == dataset_sha256
        && k.train_config == serde_json::to_value(cfg)?
        && k.result.subject == subject;
    Ok(same.then_some(k.result))
}

/// Keeps `r` under `out` ([`kept_fold`] reads it back).
pub fn keep_fold(
    out: &Path,
    dataset_sha256: &str,
    cfg: &TrainConfig,
    r: &FoldResult,
) -> anyhow::Result<()> {
    let p = kept_fold_path(out, r.subject);
    if let Some(d) = p.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let k = KeptFold {
        dataset_sha256: dataset_sha256.to_string(),
        train_config: serde_json::to_value(cfg)?,
        result: r.clone(),
    };
    std::fs::write(&p, serde_json::to_string_pretty(&k)? + "\n")
        .with_context(|| format!("writing {}", p.display()))
}

/// Validation subjects for a fold: the two subjects after the held-out one (cyclically).
pub fn validation_for(ids: &[u8], held_out: u8) -> Vec<u8> {
    let i = ids.iter().position(|&s| s == held_out).unwrap_or(0);
    (1..=2)
        .map(|k| ids[(i + k) % ids.len()])
        .filter(|&s| s != held_out)
        .collect()
}

/// Trains both roles without `held_out` (early-stopping on its validation subjects) and scores
/// the held-out subject.
pub fn run_fold(
    recs: &[Recording],
    held_out: u8,
    cfg: &TrainConfig,
    progress: bool,
) -> anyhow::Result<FoldResult> {
    let t0 = std::time::Instant::now();
    // A subject may have several row groups (the trials of a recording): ids once each.
    let mut ids: Vec<u8> = recs.iter().map(|r| r.info.id).collect();
    ids.sort_unstable();
    ids.dedup();
    let val_ids = validation_for(&ids, held_out);
    let test: Vec<&Recording> = recs.iter().filter(|r| r.info.id == held_out).collect();
    anyhow::ensure!(
        !test.is_empty(),
        "held-out subject {held_out} not in the dataset"
    );
    let val: Vec<&Recording> = recs
        .iter()
        .filter(|r| val_ids.contains(&r.info.id))
        .collect();
    let tr: Vec<&Recording> = recs
        .iter()
        .filter(|r| r.info.id != held_out && !val_ids.contains(&r.info.id))
        .collect();
    let mut out = Vec::new();
    let mut epochs = Vec::new();
    for role in [Role::Stance, Role::Swing] {
        let spec = RoleSpec { role };
        let trained: Trained = train(spec, &tr, &val, cfg, progress)?;
        epochs.push(trained.epochs.len());
        let warm = spec.shape().receptive_field() - 1;
        let test_prep: Vec<Prepared> = test
            .iter()
            .map(|r| Prepared::new(r, spec, &trained.norm))
            .collect();
        let train_prep: Vec<Prepared> = tr
            .iter()
            .map(|r| Prepared::new(r, spec, &trained.norm))
            .collect();
        let ridge = Ridge::fit(&train_prep, cfg.mode_mix, 1.0)?;
        let (mut tcn, mut base) = (Vec::new(), Vec::new());
        for p in &test_prep {
            tcn.push((predict(&trained.model, p, &Device::default())?, p));
            base.push((ridge.predict(p), p));
        }
        out.push((score(&tcn, warm), score(&base, warm)));
    }
    let (swing_tcn, swing_base) = out.pop().context("swing result")?;
    let (stance_tcn, stance_base) = out.pop().context("stance result")?;
    Ok(FoldResult {
        subject: held_out,
        stance_tcn,
        stance_base,
        swing_tcn,
        swing_base,
        epochs: (epochs[0], epochs[1]),
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// Method → mode → joint → mean ± sd.
pub type StanceTable = BTreeMap<String, BTreeMap<String, BTreeMap<String, MeanSd>>>;
/// Method → mode → horizon (ms) → joint → mean R².
pub type SwingTable = BTreeMap<String, BTreeMap<String, BTreeMap<String, BTreeMap<String, f64>>>>;

/// `models/eval.json`.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// Stance R² by method, mode and joint.
    pub stance: StanceTable,
    /// Swing R² by method, mode, horizon (ms) and joint (mean across subjects).
    pub swing: SwingTable,
    /// Folds (held-out subjects) evaluated.
    pub folds: usize,
    /// The held-out subjects.
    pub held_out: Vec<u8>,
    /// Epochs per fold (stance, swing).
    pub epochs: Vec<(usize, usize)>,
    /// Wall time per fold, s.
    pub fold_wall_s: Vec<f64>,
    /// Training settings of every fold.
    pub train_config: TrainConfig,
}

fn collect(
    folds: &[FoldResult],
    pick: impl Fn(&FoldResult) -> &Scores,
    m: usize,
    j: usize,
) -> Vec<f64> {
    folds.iter().filter_map(|f| pick(f)[m][j]).collect()
}

impl EvalReport {
    /// Aggregates fold results.
    pub fn new(folds: &[FoldResult], cfg: &TrainConfig) -> Self {
        let joints = ["knee", "ankle"];
        let mut stance = BTreeMap::new();
        let mut swing = BTreeMap::new();
        type Pick = fn(&FoldResult) -> &Scores;
        let methods: [(&str, Pick, Pick); 2] = [
            ("tcn", |f| &f.stance_tcn, |f| &f.swing_tcn),
            ("baseline", |f| &f.stance_base, |f| &f.swing_base),
        ];
        for (name, st, sw) in methods {
            let mut by_mode = BTreeMap::new();
            let mut by_mode_sw = BTreeMap::new();
            for (m, mode) in MODE_NAMES.iter().enumerate() {
                let mut by_joint = BTreeMap::new();
                for (j, joint) in joints.iter().enumerate() {
                    if let Some(v) = mean_sd(&collect(folds, st, m, j)) {
                        by_joint.insert(joint.to_string(), v);
                    }
                }
                by_mode.insert(mode.to_string(), by_joint);
                let mut by_h = BTreeMap::new();
                for k in 0..SWING_HORIZON {
                    let mut by_joint = BTreeMap::new();
                    for (j, joint) in joints.iter().enumerate() {
                        if let Some(v) = mean_sd(&collect(folds, sw, m, 2 * k + j)) {
                            by_joint.insert(joint.to_string(), v.mean);
                        }
                    }
                    by_h.insert(format!("{}", (k + 1) * 10), by_joint);
                }
                by_mode_sw.insert(mode.to_string(), by_h);
            }
            stance.insert(name.to_string(), by_mode);
            swing.insert(name.to_string(), by_mode_sw);
        }
        EvalReport {
            stance,
            swing,
            folds: folds.len(),
            held_out: folds.iter().map(|f| f.subject).collect(),
            epochs: folds.iter().map(|f| f.epochs).collect(),
            fold_wall_s: folds.iter().map(|f| f.wall_s).collect(),
            train_config: cfg.clone(),
        }
    }

    /// Swing R² of `method` for `mode` and joint over the horizon (10..300 ms); NaN where absent.
    pub fn swing_curve(&self, method: &str, mode: &str, joint: &str) -> Vec<f64> {
        (1..=SWING_HORIZON)
            .map(|k| {
                self.swing
                    .get(method)
                    .and_then(|m| m.get(mode))
                    .and_then(|h| h.get(&format!("{}", k * 10)))
                    .and_then(|j| j.get(joint))
                    .copied()
                    .unwrap_or(f64::NAN)
            })
            .collect()
    }

    /// Stance R² of `method`, `mode`, `joint`.
    pub fn stance_cell(&self, method: &str, mode: &str, joint: &str) -> Option<MeanSd> {
        self.stance.get(method)?.get(mode)?.get(joint).copied()
    }

    /// Writes the JSON.
    pub fn write(&self, path: &Path) -> anyhow::Result<()> {
        std::fs::write(path, serde_json::to_string_pretty(self)? + "\n")
            .with_context(|| format!("writing {}", path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn r2_of_perfect_mean_and_bad_predictions() {
        let y = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(r2(&y, &y), Some(1.0));
        assert_eq!(r2(&y, &[2.5; 4]), Some(0.0));
        let r = r2(&y, &[4.0, 3.0, 2.0, 1.0]).expect("defined");
        assert!((r - (1.0 - 20.0 / 5.0)).abs() < 1e-12);
        assert_eq!(r2(&[1.0, 1.0], &[1.0, 1.0]), None);
        assert_eq!(r2(&[1.0], &[1.0]), None);
    }

    #[test]
    fn ridge_recovers_a_linear_map() {
        // y = 2 x0 - x1 + 0.5, exactly; a tiny penalty must recover it.
        let len = 200;
        let x0: Vec<f32> = (0..len).map(|t| (t as f32 * 0.1).sin()).collect();
        let x1: Vec<f32> = (0..len).map(|t| (t as f32 * 0.37).cos()).collect();
        let y: Vec<f32> = (0..len).map(|t| 2.0 * x0[t] - x1[t] + 0.5).collect();
        let p = Prepared {
            subject: 1,
            len,
            x: [x0, x1].concat(),
            y: y.clone(),
            mode: vec![Mode::LevelWalk as u8; len],
            in_phase: vec![true; len],
        };
        let r = Ridge::fit(std::slice::from_ref(&p), [0.6, 0.1, 0.1, 0.1, 0.1], 1e-9).expect("fit");
        let yh = r.predict(&p);
        for t in 0..len {
            assert!((yh[t] - y[t]).abs() < 1e-4, "t {t}: {} vs {}", yh[t], y[t]);
        }
    }

    #[test]
    fn a_subjects_trials_are_scored_pooled_each_after_its_own_warm_up() {
        let part = |y: Vec<f32>, mode: Mode| Prepared {
            subject: 1,
            len: y.len(),
            x: vec![0.0; y.len()],
            y,
            mode: vec![mode as u8; 4],
            in_phase: vec![true; 4],
        };
        let a = part(vec![9.0, 1.0, 2.0, 3.0], Mode::LevelWalk);
        let b = part(vec![9.0, 4.0, 5.0, 6.0], Mode::LevelWalk);
        let pred = |p: &Prepared, off: f32| p.y.iter().map(|v| v + off).collect::<Vec<f32>>();
        // Warm-up 1 drops each part's first sample (the 9s); the rest pool into one R².
        let s = score(&[(pred(&a, 0.5), &a), (pred(&b, -0.5), &b)], 1);
        let y = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let yh = [1.5, 2.5, 3.5, 3.5, 4.5, 5.5];
        assert_eq!(s[0][0], r2(&y, &yh));
        // Scoring only the first part is another number: the second trial counts.
        assert_ne!(score(&[(pred(&a, 0.5), &a)], 1)[0][0], s[0][0]);
        // Modes without samples have no score.
        assert_eq!(s[1][0], None);
    }

    #[test]
    fn a_kept_fold_is_reused_only_for_the_same_dataset_and_settings() {
        let out = std::env::temp_dir().join(format!("osl-ml-kept-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let cfg = TrainConfig::shipped(1);
        let r = FoldResult {
            subject: 3,
            stance_tcn: vec![vec![Some(0.5), None]; 5],
            stance_base: vec![vec![Some(0.25), Some(-1.0)]; 5],
            swing_tcn: vec![vec![Some(0.75); 4]; 5],
            swing_base: vec![vec![None; 4]; 5],
            epochs: (9, 11),
            wall_s: 1234.5,
        };
        assert_eq!(
            kept_fold(&out, 3, "abc", &cfg).expect("kept fold"),
            None,
            "nothing kept yet"
        );
        keep_fold(&out, "abc", &cfg, &r).expect("kept fold");
        assert_eq!(
            kept_fold(&out, 3, "abc", &cfg).expect("kept fold"),
            Some(r.clone())
        );
        // Another dataset, other settings or another subject's fold: computed again.
        assert_eq!(kept_fold(&out, 3, "abd", &cfg).expect("kept fold"), None);
        let other = TrainConfig {
            lr: 5e-4,
            ..cfg.clone()
        };
        assert_eq!(kept_fold(&out, 3, "abc", &other).expect("kept fold"), None);
        assert_eq!(kept_fold(&out, 4, "abc", &cfg).expect("kept fold"), None);
        // A damaged file is an error naming it, not a silent recomputation.
        std::fs::write(kept_fold_path(&out, 3), "{ not json").expect("kept fold");
        let e = kept_fold(&out, 3, "abc", &cfg).expect_err("damaged");
        assert!(format!("{e:#}").contains("subject-03.json"), "{e:#}");
        std::fs::remove_dir_all(&out).expect("kept fold");
    }

    #[test]
    fn validation_subjects_never_include_the_held_out_one() {
        let ids: Vec<u8> = (1..=18).collect();
        assert_eq!(validation_for(&ids, 1), vec![2, 3]);
        assert_eq!(validation_for(&ids, 18), vec![1, 2]);
        assert_eq!(validation_for(&[1, 2], 1), vec![2]);
    }
}
