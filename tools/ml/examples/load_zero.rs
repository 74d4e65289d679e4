//! The load-cell zero check (`[sensor_check] load_zero_*`, `osl_control::plausibility::LoadZeroCheck`)
//! on recorded walks: the median axial load of every unloaded phase it judges, in body weights,
//! as the check of `config` configured for each recording's subject computes it; how many
//! phases of the clean walks it takes for a moved zero (false alarms); and how many it catches
//! when the same walks are replayed with the zero moved by the fault catalogue's ±15 % body
//! weight (`load_offset`, `load_offset_neg`).
//!
//! `cargo run --release -p osl-ml --example load_zero -- [config] [recordings.parquet ...]`
//! (defaults: `rt-config/sim.toml`, `data/demos.parquet`; `osl-ml all` writes
//! `data/demos.parquet`, the demonstrator's walks, and `data/onpolicy.parquet`, the TCN's).
//!
//! Replaying recorded loads is exact for the clean walks. For a moved zero it is the reading
//! the check would have seen on the same walk; the walk itself would change once the phase
//! machine switched at the wrong loads, which the fault matrix measures.

use std::path::{Path, PathBuf};

use osl_config::RtConfig;
use osl_control::plausibility::LoadZeroCheck;
use osl_control::tcn_law::phase::G;
use osl_ml::dataset::{Recording, col, read_parquet};

/// What the check made of one recording's loads shifted by `offset_bw`.
struct Judged {
    /// Median of each judged phase, body weights.
    medians_bw: Vec<f32>,
    /// Phases judged off.
    off: usize,
}

fn judge(cfg: &RtConfig, rec: &Recording, offset_bw: f32) -> anyhow::Result<Judged> {
    let mut cfg = cfg.clone();
    cfg.user.body_mass_kg = f64::from(rec.info.mass_kg);
    let limits = osl_cycle::load_zero_limits(&cfg)
        .ok_or_else(|| anyhow::anyhow!("[sensor_check] load_zero_tol_bw is 0: nothing to judge"))?;
    let bw = rec.info.mass_kg * G;
    let mut z = LoadZeroCheck::new(limits);
    let (mut medians_bw, mut off) = (Vec::new(), 0);
    for &x in &rec.cols[col::AXIAL_LOAD] {
        let before = z.judged();
        z.update(x + offset_bw * bw);
        if z.judged() > before {
            let m = z.last_median_n();
            medians_bw.push(m / bw);
            off += usize::from(m.abs() > limits.tol_n);
        }
    }
    Ok(Judged { medians_bw, off })
}

fn quantiles(v: &mut [f32]) -> String {
    v.sort_by(f32::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    format!(
        "min {:+.3}  p1 {:+.3}  median {:+.3}  p99 {:+.3}  max {:+.3}",
        q(0.0),
        q(0.01),
        q(0.5),
        q(0.99),
        q(1.0)
    )
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let config = PathBuf::from(args.next().unwrap_or_else(|| "rt-config/sim.toml".into()));
    let mut files: Vec<PathBuf> = args.map(PathBuf::from).collect();
    if files.is_empty() {
        files.push("data/demos.parquet".into());
    }
    let cfg = RtConfig::load(&config)?;
    let s = &cfg.sensor_check;
    println!(
        "# load-cell zero check on recorded walks ({}: load_zero_tol_bw = {}, load_zero_phases = {})",
        config.display(),
        s.load_zero_tol_bw,
        s.load_zero_phases
    );
    println!("# median axial load of each judged unloaded phase, body weights\n");
    for f in &files {
        let recs =
            read_parquet(Path::new(f)).map_err(|e| anyhow::anyhow!("{}: {e:#}", f.display()))?;
        println!("## {}: {} recordings\n", f.display(), recs.len());
        let mut all = Vec::new();
        let mut off = 0;
        for r in &recs {
            let mut j = judge(&cfg, r, 0.0)?;
            println!(
                "subject {:2} round {} ({:5.1} kg): {:5} phases, {} off; {}",
                r.info.id,
                r.info.on_policy_round,
                r.info.mass_kg,
                j.medians_bw.len(),
                j.off,
                quantiles(&mut j.medians_bw)
            );
            off += j.off;
            all.extend(j.medians_bw);
        }
        println!(
            "\nclean: {} phases, {off} judged off (false alarms); {}",
            all.len(),
            quantiles(&mut all)
        );
        for offset in [0.15, -0.15] {
            let (mut n, mut off) = (0, 0);
            for r in &recs {
                let j = judge(&cfg, r, offset)?;
                n += j.medians_bw.len();
                off += j.off;
            }
            println!(
                "zero moved by {offset:+} BW: {off} of {n} phases judged off ({:.2} %)",
                100.0 * off as f64 / n.max(1) as f64
            );
        }
        println!();
    }
    Ok(())
}
