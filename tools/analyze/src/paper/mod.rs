//! `osl-analyze paper`: the paper's evaluation re-run on our loop (statistics, integrated
//! gradients, the M_y ablation) and its report.

mod attribution;
mod figures;
mod realtime;
pub mod relations;
mod report;
mod results;
mod statistics;

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use osl_config::RtConfig;
use osl_sim::protocol::Condition;

use crate::protocol::Trial;
use realtime::realtime_check;

// Every item keeps the path it had when this module was one file (`paper::run_paper`, ...).
pub use attribution::{
    AblationRow, IG_STEPS, IG_STRIDES_PER_TRIAL, ablation, attribution, my_ablation, stance_model,
    standing_baseline, zeroing_drop,
};
pub use figures::{Points, by_condition, figures};
pub use realtime::{RtCheck, realtime_run, supervisor_exe};
pub use report::{ReportInputs, discussion, markdown};
pub use results::{ChannelShare, Fit, IgSummary, Results, SideBySide};
pub use statistics::{mean, statistics};

/// What `osl-analyze paper` runs.
pub struct PaperOptions<'a> {
    /// rt-config (limits, law, models, sim seed and noise).
    pub config_file: &'a Path,
    /// Output directory.
    pub out: &'a Path,
    /// Population seed of the training subjects (the shipped models' dataset seed).
    pub training_seed: u64,
    /// The training subjects' own demonstrator tables (`osl-ml --subject-tables`); empty: the
    /// config's tables for every subject.
    pub subject_tables: &'a Path,
    /// Worker threads for the simulations.
    pub threads: usize,
    /// Also run one condition in real time through `osl-supervisor`.
    pub realtime_check: bool,
    /// The command line, for the report.
    pub command: String,
}

/// The protocol's conditions the training data has (the reverse stair leads left out).
fn training_conditions() -> Vec<Condition> {
    osl_sim::protocol::conditions()
        .into_iter()
        .filter(|c| {
            !matches!(
                c,
                Condition::Stairs {
                    ascent: osl_sim::Lead::Prosthetic,
                    ..
                }
            )
        })
        .collect()
}

/// The training subjects under the demonstrator on the protocol's conditions: the trials the
/// training column of the paper's statistics is fitted on. `tables` are the subjects' own
/// demonstrator tables (`osl_ml::dataset::load_subject_tables`); a subject without one walks
/// with `cfg`'s.
pub fn training_trials(
    cfg: &RtConfig,
    config_file: &Path,
    training_seed: u64,
    tables: &BTreeMap<u8, osl_config::ImpedanceParams>,
    threads: usize,
    progress: &(dyn Fn(&str, usize, usize) + Sync),
) -> anyhow::Result<Vec<Trial>> {
    use crate::protocol::{training_walkers, walk_all};
    walk_all(
        cfg,
        config_file,
        &training_walkers(training_seed, tables),
        &training_conditions(),
        osl_config::Policy::Impedance,
        false,
        threads,
        true,
        &|d, n| progress("training (demonstrator)", d, n),
    )
}

/// The subject tables of the 18 training subjects in `dir` (empty: none).
pub fn training_tables(dir: &Path) -> anyhow::Result<BTreeMap<u8, osl_config::ImpedanceParams>> {
    osl_ml::dataset::load_subject_tables(dir, &(1..=18).collect::<Vec<u8>>())
}

/// The training column alone (`osl-analyze relations`): the relations the demonstrator puts
/// into its labels, and the trials they are fitted on.
pub fn training_relations(
    cfg: &RtConfig,
    config_file: &Path,
    training_seed: u64,
    tables: &BTreeMap<u8, osl_config::ImpedanceParams>,
    threads: usize,
    progress: &(dyn Fn(&str, usize, usize) + Sync),
) -> anyhow::Result<(Results, Vec<Trial>)> {
    let training = training_trials(cfg, config_file, training_seed, tables, threads, progress)?;
    Ok((statistics(&training, &[]), training))
}

/// The whole evaluation: simulate, fit, attribute, draw, write `REPORT.md` and `results.json`.
pub fn run_paper(
    o: &PaperOptions<'_>,
    progress: &(dyn Fn(&str, usize, usize) + Sync),
) -> anyhow::Result<Results> {
    use crate::protocol::{Walker, walk_all};
    let t0 = std::time::Instant::now();
    let cfg = RtConfig::load(o.config_file)?;
    // Refused before anything is walked.
    let tables = training_tables(o.subject_tables)?;
    std::fs::create_dir_all(o.out).with_context(|| format!("creating {}", o.out.display()))?;
    let cohort = osl_sim::protocol::cohort();
    let walkers: Vec<Walker> = cohort
        .iter()
        .enumerate()
        .map(|(i, p)| Walker::from((i as u32 + 1, p)))
        .collect();
    let names: BTreeMap<u32, &'static str> = walkers.iter().map(|w| (w.index, w.name)).collect();
    let conditions = osl_sim::protocol::conditions();
    let deployed = walk_all(
        &cfg,
        o.config_file,
        &walkers,
        &conditions,
        osl_config::Policy::Tcn,
        true,
        o.threads,
        false,
        &|d, n| progress("deployed (TCN)", d, n),
    )?;
    let training = training_trials(
        &cfg,
        o.config_file,
        o.training_seed,
        &tables,
        o.threads,
        progress,
    )?;
    let mut results = statistics(&training, &deployed);
    let (rows, identical) = ablation(&cfg, o.config_file, &deployed)?;
    results.my_zeroing_drop = Some(zeroing_drop(&rows));
    results.my_replay_bit_identical = identical;
    let ig = attribution(&cfg, o.config_file, &deployed, &|d, n| {
        progress("integrated gradients", d, n)
    })?;
    results.ig = Some(ig);
    figures(
        o.out,
        &training,
        &deployed,
        &names,
        &rows,
        results.ig.as_ref(),
    )?;
    let rt_check = if o.realtime_check {
        let p = &cohort[3];
        let c = Condition::Level(0.6);
        Some(realtime_check(
            o.config_file,
            o.out,
            p,
            c,
            &deployed,
            progress,
        )?)
    } else {
        None
    };
    let simulated = |t: &[Trial]| t.iter().map(|t| t.condition.duration_s()).sum::<f64>();
    let json = o.out.join("results.json");
    let mut value = serde_json::to_value(&results)?;
    if let Some(c) = &rt_check {
        value["realtime_check"] = serde_json::to_value(c)?;
    }
    std::fs::write(&json, serde_json::to_string_pretty(&value)?)
        .with_context(|| format!("writing {}", json.display()))?;
    let md = markdown(&ReportInputs {
        command: o.command.clone(),
        results: &results,
        wall_s: t0.elapsed().as_secs_f64(),
        simulated_s: (simulated(&deployed), simulated(&training)),
        rt_check,
    });
    let path = o.out.join("REPORT.md");
    std::fs::write(&path, md).with_context(|| format!("writing {}", path.display()))?;
    Ok(results)
}
