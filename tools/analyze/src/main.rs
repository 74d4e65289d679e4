//! `osl-analyze`: evaluation of the policies on the closed loop (see the crate docs).

use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Parser, Subcommand};
use osl_analyze::{calibrate, compare, offline, paper};
use osl_config::{Policy, RtConfig};

#[derive(Parser)]
#[command(
    about = "Evaluation of the policies on the closed loop, in-process and faster than real time"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

/// The training cohort `paper` and `relations` walk.
#[derive(clap::Args)]
struct TrainingArgs {
    /// Population seed of the training subjects: the dataset seed of the shipped models
    /// (their cards' `data` field; `osl-ml dataset --seed`).
    #[arg(long, default_value_t = 1)]
    training_seed: u64,
    /// The training subjects' own demonstrator tables (what `osl-ml --subject-tables`
    /// recorded the dataset with); an empty value: the config's tables for everybody.
    #[arg(long, default_value = "rt-config/subjects", value_parser = osl_ml::dataset::path_or_empty)]
    subject_tables: PathBuf,
    /// Simulation threads.
    #[arg(long, default_value_t = 2)]
    threads: usize,
}

#[derive(Subcommand)]
enum Cmd {
    /// The TCN policy against the impedance demonstrator on the configured user and circuit:
    /// writes compare.json, COMPARE.md and profiles.png.
    Compare {
        /// rt-config file (user, circuit seed, limits, models).
        #[arg(long, default_value = "rt-config/sim.toml")]
        config: PathBuf,
        /// Simulated seconds per policy.
        #[arg(long, default_value_t = 300.0)]
        seconds: f64,
        /// Output directory.
        #[arg(long, default_value = "reports/compare")]
        out: PathBuf,
    },
    /// The paper's evaluation on our loop: the deployment protocol with the TCN policy, the
    /// training subjects under the demonstrator, mixed models, integrated gradients, the M_y
    /// ablation; writes REPORT.md, results.json and the figures.
    Paper {
        /// rt-config file (limits, TCN law, models, sim seed).
        #[arg(long, default_value = "rt-config/sim.toml")]
        config: PathBuf,
        /// Output directory.
        #[arg(long, default_value = "reports/paper")]
        out: PathBuf,
        #[command(flatten)]
        training: TrainingArgs,
        /// Skip the real-time multi-process run of one condition (needs osl-supervisor next to
        /// this executable, and about 70 s).
        #[arg(long)]
        no_realtime_check: bool,
    },
    /// The training column of `paper` alone: the training subjects under the demonstrator on the
    /// protocol's conditions, the paper's relations fitted on them beside the paper's training
    /// data, and the demonstrator's falls per condition. Prints Markdown; `--json` keeps the fits.
    Relations {
        /// rt-config file (the demonstrator's tables, limits, sim seed).
        #[arg(long, default_value = "rt-config/sim.toml")]
        config: PathBuf,
        #[command(flatten)]
        training: TrainingArgs,
        /// Also write the fits (the `results.json` layout, training column only) here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Tunes the impedance demonstrator's tables against the gait judge on several simulated
    /// users; prints the scorecard before and after and writes the tuned tables as rt-config TOML.
    Calibrate {
        /// rt-config file whose tables are the starting point.
        #[arg(long, default_value = "rt-config/sim.toml")]
        config: PathBuf,
        /// Modes to tune (LW, RA, RD, SA, SD), comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "LW,RA,RD,SA,SD")]
        modes: Vec<String>,
        /// Sim seeds of the other users walked besides the config's own (each seed a different
        /// person and circuit), comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,2,3,4,5")]
        others: Vec<u64>,
        /// Subjects of the demonstration dataset walked too, on their own circuits (ids,
        /// comma-separated; e.g. 1,2,3 of `osl-ml dataset`'s 18): their falls count in full.
        #[arg(long, value_delimiter = ',')]
        subjects: Vec<u8>,
        /// The dataset's seed (`osl-ml dataset --seed`).
        #[arg(long, default_value_t = 1)]
        subject_seed: u64,
        /// Walking strides of each dataset subject's circuit per evaluation (`osl-ml dataset
        /// --strides` covers the whole recording). Without LW among `--modes`, only that stretch's
        /// segments of the tuned modes are walked, each from a short level approach.
        #[arg(long, default_value_t = 200)]
        strides: u32,
        /// Simulated seconds per demo user and evaluation.
        #[arg(long, default_value_t = 240.0)]
        seconds: f64,
        /// Rounds over every parameter.
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        /// Weight of the other users' figures against the first user's (their falls count in
        /// full).
        #[arg(long, default_value_t = 0.2)]
        others_weight: f64,
        /// Simulation threads.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Where the tuned `[impedance.<mode>]` tables are written.
        #[arg(long, default_value = "calibrated.toml")]
        out: PathBuf,
        /// Instead: tune a table of its own for each of `--subjects`, with that subject as the
        /// only user, and write each to `<DIR>/subject-NN.toml` (an rt-config extending
        /// `--config`; what `osl-ml --subject-tables` reads).
        #[arg(long, value_name = "DIR")]
        per_subject: Option<PathBuf>,
        /// With `--per-subject`: keep each subject file's tuned tables and rewrite only its
        /// condition scaling (from the subject's parameters; nothing is walked).
        #[arg(long, requires = "per_subject")]
        scaling_only: bool,
        /// With `--per-subject`: start each subject from its file in DIR instead of from
        /// `--config`'s tables (to retune some `--modes` and keep the others).
        #[arg(long, requires = "per_subject")]
        from_existing: bool,
        /// With `--from-existing`: also tune each subject from `--config`'s tables of `--modes`
        /// and keep whichever start ends at the lower cost.
        #[arg(long, requires = "from_existing")]
        also_from_config: bool,
    },
}

/// `osl-analyze calibrate --per-subject`: each subject's own tables, written to `dir`.
fn per_subject_tables(
    cfg: &RtConfig,
    config: &Path,
    dir: &Path,
    seed: u64,
    ids: &[u8],
    start: &std::collections::BTreeMap<u8, osl_config::ImpedanceParams>,
    o: &calibrate::CalibrateOptions,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let base = relative_to(dir, config)?;
    let report = job_progress();
    let results = calibrate::calibrate_each(cfg, config, seed, ids, start, o, &|d, n| {
        report("calibrate", d, n)
    })?;
    let modes: Vec<&str> = o.modes.iter().map(|m| m.abbrev()).collect();
    let sim = cfg.sim.as_ref().map_or_else(
        || "defaults".to_string(),
        |s| {
            format!(
                "noise = {}, sensors = {}, trips_fall = {}",
                s.noise,
                format!("{:?}", s.sensors).to_lowercase(),
                s.trips_fall
            )
        },
    );
    println!("subject  falls before -> after   steady walking well before -> after");
    for (id, c) in &results {
        let f = osl_ml::dataset::subject_tables_file(dir, *id);
        let text = format!(
            "# Subject {id}'s own demonstrator tables (dataset seed {seed}): osl-analyze \
             calibrate --config {} --per-subject {} --subjects {id} --subject-seed {seed} \
             --strides {} --modes {} --rounds {}{}\n# walked with [sim] {}\n# cost {:.1} -> {:.1} over {} \
             evaluations\n\n\
             extends = \"{}\"\n\n{}",
            config.display(),
            dir.display(),
            o.walk.strides,
            modes.join(","),
            o.rounds,
            match (start.contains_key(id), o.also_from_config) {
                (true, true) => " --from-existing --also-from-config",
                (true, false) => " --from-existing",
                _ => "",
            },
            sim,
            c.cost_before,
            c.cost_after,
            c.evaluations,
            base.display(),
            calibrate::tables_toml(&c.params, &calibrate::MODES)
        );
        let subject = osl_sim::SubjectParams::sample(seed, *id);
        let text = calibrate::with_subject_scaling(
            &text,
            &calibrate::subject_scaling_toml(&cfg.impedance, &subject),
        );
        std::fs::write(&f, text).with_context(|| format!("writing {}", f.display()))?;
        // What was written must load as the dataset will load it.
        osl_ml::dataset::load_subject_tables(dir, &[*id])?;
        let falls = |e: &[calibrate::Evaluation]| -> u32 {
            e.iter().flat_map(|e| e.modes.iter()).map(|m| m.falls).sum()
        };
        let well = |e: &[calibrate::Evaluation]| -> (u32, u32) {
            e.iter()
                .flat_map(|e| e.modes.iter())
                .fold((0, 0), |(w, n), m| (w + m.walks_well, n + m.strides))
        };
        let (wb, nb) = well(&c.before);
        let (wa, na) = well(&c.after);
        println!(
            "{id:>7}  {:>12} -> {:<5}   {wb:>13}/{nb} -> {wa}/{na}",
            falls(&c.before),
            falls(&c.after)
        );
    }
    println!("tables: {}", dir.display());
    Ok(())
}

/// `osl-analyze calibrate --per-subject DIR --scaling-only`: each subject file's condition
/// scaling rewritten from the subject's parameters, its tuned tables kept.
fn rescale_subject_tables(
    cfg: &RtConfig,
    config: &Path,
    dir: &Path,
    seed: u64,
    ids: &[u8],
) -> anyhow::Result<()> {
    for &id in ids {
        let f = osl_ml::dataset::subject_tables_file(dir, id);
        let text =
            std::fs::read_to_string(&f).with_context(|| format!("reading {}", f.display()))?;
        let subject = osl_sim::SubjectParams::sample(seed, id);
        let scaling = calibrate::subject_scaling_toml(&cfg.impedance, &subject);
        anyhow::ensure!(
            !scaling.is_empty(),
            "{}: no [impedance.ramp_ascent.scaling] to scale each subject's from",
            config.display()
        );
        std::fs::write(&f, calibrate::with_subject_scaling(&text, &scaling))
            .with_context(|| format!("writing {}", f.display()))?;
        osl_ml::dataset::load_subject_tables(dir, &[id])?;
        println!(
            "subject {id:>2}: ramp pre-flexion {:.3} deg per deg",
            subject.preflexion_deg_per_deg
        );
    }
    Ok(())
}

/// `file` as a path relative to directory `dir` (both must exist).
fn relative_to(dir: &Path, file: &Path) -> anyhow::Result<PathBuf> {
    let canon = |p: &Path| {
        p.canonicalize()
            .with_context(|| format!("resolving {}", p.display()))
    };
    let (d, f) = (canon(dir)?, canon(file)?);
    let common = d
        .components()
        .zip(f.components())
        .take_while(|(a, b)| a == b)
        .count();
    let mut r = PathBuf::new();
    for _ in d.components().skip(common) {
        r.push("..");
    }
    for c in f.components().skip(common) {
        r.push(c);
    }
    Ok(r)
}

/// Progress of a multi-step job on stderr: a bar on a terminal, else a line per 10 %.
fn job_progress() -> impl Fn(&str, usize, usize) + Sync {
    use std::io::IsTerminal;
    let tty = std::io::stderr().is_terminal();
    let last = std::sync::Mutex::new((String::new(), -1i64));
    move |label: &str, done: usize, total: usize| {
        let pct = (done * 100 / total.max(1)) as i64;
        let mut l = last.lock().unwrap_or_else(|e| e.into_inner());
        if tty {
            let bars = (pct * 40 / 100) as usize;
            eprint!("\r{label:>24} [{:<40}] {done}/{total}", "#".repeat(bars));
            if done >= total {
                eprintln!();
            }
            let _ = std::io::stderr().flush();
        } else if l.0 != label || pct / 10 != l.1 / 10 {
            eprintln!("{label}: {done}/{total}");
        }
        *l = (label.to_string(), pct);
    }
}

/// A one-line progress indicator on stderr (a bar when stderr is a terminal, else a line per
/// 10 %).
fn progress(label: &'static str) -> impl FnMut(f64) {
    use std::io::IsTerminal;
    let tty = std::io::stderr().is_terminal();
    let mut last = i64::MIN;
    move |f: f64| {
        let pct = (f * 100.0).round() as i64;
        if tty {
            let bars = (f * 40.0).round() as usize;
            eprint!("\r{label:>10} [{:<40}] {pct:3}%", "#".repeat(bars));
            if pct >= 100 {
                eprintln!();
            }
            let _ = std::io::stderr().flush();
        } else if pct / 10 != last / 10 {
            eprintln!("{label}: {pct}%");
        }
        last = pct;
    }
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().cmd {
        Cmd::Compare {
            config,
            seconds,
            out,
        } => {
            let cfg = RtConfig::load(&config)?;
            let demo = offline::run(
                &cfg,
                &config,
                Policy::Impedance,
                Some(Policy::Tcn),
                seconds,
                progress("impedance"),
            )?;
            let tcn = offline::run(&cfg, &config, Policy::Tcn, None, seconds, progress("tcn"))?;
            let (c, means) = compare::compare(&demo, &tcn);
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let json = out.join("compare.json");
            std::fs::write(&json, serde_json::to_string_pretty(&c)?)
                .with_context(|| format!("writing {}", json.display()))?;
            compare::profiles_png(&means, &out.join("profiles.png"))?;
            let md = compare::markdown(&c);
            let doc = format!(
                "# TCN policy vs impedance demonstrator\n\n`osl-analyze compare --config {} \
                 --seconds {seconds}`: both policies on the same simulated user and circuit, \
                 in-process (the leg's control cycle, osl-cycle, on the simulated leg, with the \
                 policies of osl-policy called directly; no transport, every command on time).\n\n{md}\n![mean stride profiles](profiles.png)\n",
                config.display()
            );
            let path = out.join("COMPARE.md");
            std::fs::write(&path, &doc).with_context(|| format!("writing {}", path.display()))?;
            print!("{md}");
        }
        Cmd::Paper {
            config,
            out,
            training,
            no_realtime_check,
        } => {
            if !no_realtime_check {
                paper::supervisor_exe()?;
            }
            let command = std::env::args()
                .skip(1)
                .fold("osl-analyze".to_string(), |a, b| a + " " + &b);
            let r = paper::run_paper(
                &paper::PaperOptions {
                    config_file: &config,
                    out: &out,
                    training_seed: training.training_seed,
                    subject_tables: &training.subject_tables,
                    threads: training.threads,
                    realtime_check: !no_realtime_check,
                    command,
                },
                &job_progress(),
            )?;
            println!("{}", serde_json::to_string_pretty(&r)?);
            println!("report: {}", out.join("REPORT.md").display());
        }
        Cmd::Relations {
            config,
            training,
            json,
        } => {
            let cfg = RtConfig::load(&config)?;
            let t0 = std::time::Instant::now();
            let tables = paper::training_tables(&training.subject_tables)?;
            let (r, trials) = paper::training_relations(
                &cfg,
                &config,
                training.training_seed,
                &tables,
                training.threads,
                &job_progress(),
            )?;
            if let Some(path) = json {
                std::fs::write(&path, serde_json::to_string_pretty(&r)?)
                    .with_context(|| format!("writing {}", path.display()))?;
            }
            let command = std::env::args()
                .skip(1)
                .fold("osl-analyze".to_string(), |a, b| a + " " + &b);
            print!(
                "# The demonstrator's training relations\n\n`{command}`: the 18 training \
                 subjects under the demonstrator on the paper protocol's conditions ({} trials, \
                 {:.0} s), fitted as in `osl-analyze paper`'s training column.\n\n{}\n{}",
                trials.len(),
                t0.elapsed().as_secs_f64(),
                paper::relations::markdown(&r, &trials),
                paper::relations::tuning_spread(&tables)
            );
        }
        Cmd::Calibrate {
            config,
            modes,
            others,
            subjects,
            subject_seed,
            strides,
            seconds,
            rounds,
            others_weight,
            threads,
            out,
            per_subject,
            scaling_only,
            from_existing,
            also_from_config,
        } => {
            let cfg = RtConfig::load(&config)?;
            let modes = modes
                .iter()
                .map(|m| {
                    calibrate::MODES
                        .into_iter()
                        .find(|x| x.abbrev() == m.trim())
                        .ok_or_else(|| {
                            anyhow::anyhow!("--modes: {m:?} is none of LW, RA, RD, SA, SD")
                        })
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            let own =
                cfg.sim.as_ref().map(|s| s.seed).ok_or_else(|| {
                    anyhow::anyhow!("{}: no [sim] table to walk", config.display())
                })?;
            let users: Vec<calibrate::User> = std::iter::once(own)
                .chain(others.iter().copied().filter(|&s| s != own))
                .map(calibrate::User::Demo)
                .chain(subjects.iter().map(|&id| calibrate::User::Subject {
                    seed: subject_seed,
                    id,
                }))
                .collect();
            let o = calibrate::CalibrateOptions {
                modes: modes.clone(),
                users,
                walk: calibrate::Walk { seconds, strides },
                rounds,
                others_weight,
                threads,
                also_from_config,
            };
            if let Some(dir) = per_subject {
                anyhow::ensure!(
                    !subjects.is_empty(),
                    "--per-subject needs the subjects to tune for (--subjects 1,2,...)"
                );
                if scaling_only {
                    return rescale_subject_tables(&cfg, &config, &dir, subject_seed, &subjects);
                }
                let start = if from_existing {
                    osl_ml::dataset::load_subject_tables(&dir, &subjects)?
                } else {
                    Default::default()
                };
                return per_subject_tables(
                    &cfg,
                    &config,
                    &dir,
                    subject_seed,
                    &subjects,
                    &start,
                    &o,
                );
            }
            let mut bar = progress("calibrate");
            let c = calibrate::calibrate(&cfg, &config, &o, &mut |d, n, _| {
                bar(d as f64 / n.max(1) as f64)
            })?;
            let toml = calibrate::tables_toml(&c.params, &modes);
            let head = format!(
                "# osl-analyze calibrate --config {} --modes {} --others {} --subjects {} --subject-seed {subject_seed} --strides {strides} --seconds {seconds} --rounds {rounds} --others-weight {others_weight}\n\
                 # cost {:.1} -> {:.1} over {} evaluations\n\n",
                config.display(),
                modes
                    .iter()
                    .map(|m| m.abbrev())
                    .collect::<Vec<_>>()
                    .join(","),
                others
                    .iter()
                    .map(u64::to_string)
                    .collect::<Vec<_>>()
                    .join(","),
                subjects
                    .iter()
                    .map(u8::to_string)
                    .collect::<Vec<_>>()
                    .join(","),
                c.cost_before,
                c.cost_after,
                c.evaluations
            );
            std::fs::write(&out, head + &toml)
                .with_context(|| format!("writing {}", out.display()))?;
            println!(
                "before (the config's tables):\n{}",
                calibrate::summary(&c.before)
            );
            println!("after:\n{}", calibrate::summary(&c.after));
            println!("tuned tables: {}", out.display());
        }
    }
    Ok(())
}
