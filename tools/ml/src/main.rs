//! `osl-ml`: generate the demonstration dataset, train and export the stance and swing TCNs,
//! evaluate them leave-one-subject-out, and write the report.
//!
//! `osl-ml all` regenerates everything the repository ships under `models/`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, ensure};
use clap::{Args, Parser, Subcommand};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use osl_ml::dagger::RoundSummary;
use osl_ml::dataset::{self, GenConfig, Recording};
use osl_ml::eval::{EvalReport, FoldResult, run_fold};
use osl_ml::export::{onnx_and_card, parity, write};
use osl_ml::train::{Init, RoleSpec, TrainConfig, Trained, train, train_from};
use osl_model::{ExecMode, Metric, Model, Provenance, Requirements, Role};
use osl_msgs::Mode;

#[derive(Parser)]
#[command(
    name = "osl-ml",
    about = "Dataset, TCN training, export and evaluation"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Record the demonstration dataset from the simulator, or build one from recordings
    /// (`--from-mcap`).
    Dataset {
        #[command(flatten)]
        data: DataArgs,
        #[command(flatten)]
        from: FromMcapArgs,
    },
    /// Train both models on dataset files in the osl-demos Parquet schema (the simulator's, a
    /// converted recording, a lab's own data) and write them with their cards. No on-policy
    /// rounds: those need the simulator (`all`).
    Train {
        /// Dataset files; their subjects are pooled (every subject id in one file only).
        #[arg(long, num_args = 1.., required = true)]
        data: Vec<PathBuf>,
        #[command(flatten)]
        train: TrainArgs,
        /// Subjects for early stopping (comma-separated; default: the two highest ids).
        #[arg(long, value_delimiter = ',')]
        val_subjects: Vec<u8>,
        /// Output directory for `stance.onnx`, `swing.onnx` and their cards.
        #[arg(long, default_value = "trained")]
        out: PathBuf,
    },
    /// Learn the output envelope (what the policy may ask for in a sensed state) from the
    /// demonstrations of a dataset and write it as JSON for `[envelope] file`.
    Envelope {
        /// Dataset file (osl-demos Parquet).
        #[arg(long, default_value = "data/demos.parquet")]
        data: PathBuf,
        /// Output file.
        #[arg(long, default_value = "models/envelope.json")]
        out: PathBuf,
        /// Tolerance to report the share of demonstration samples outside at, Nm/kg (as
        /// `[envelope] tol_nm_per_kg`).
        #[arg(long, default_value_t = 0.2)]
        tol: f32,
    },
    /// Leave-one-subject-out evaluation (writes eval.json and the plots).
    Eval {
        #[command(flatten)]
        eval: EvalArgs,
    },
    /// Everything: dataset, both shipped models with cards, evaluation, report.
    // `all` writes more into `--out` than `eval` does; its help says so.
    #[command(
        mut_arg("folds", |a| a.help("Folds of the evaluation (held-out subjects 1..=N)")),
        mut_arg("out", |a| a.help(
            "Output directory for models, cards, eval.json, plots and REPORT.md"
        )),
    )]
    All {
        #[command(flatten)]
        eval: EvalArgs,
        /// Read the dataset file instead of generating it (it must come from the same arguments).
        #[arg(long)]
        reuse_data: bool,
        #[command(flatten)]
        dagger: DaggerArgs,
    },
}

/// What `eval` and `all` both evaluate from: the dataset, the training settings, the folds and
/// where the results go (one declaration, so the two subcommands cannot drift apart).
#[derive(Args, Clone)]
struct EvalArgs {
    #[command(flatten)]
    data: DataArgs,
    #[command(flatten)]
    train: TrainArgs,
    /// Number of folds (held-out subjects 1..=N).
    #[arg(long, default_value_t = 18)]
    folds: u8,
    /// Output directory.
    #[arg(long, default_value = "models")]
    out: PathBuf,
}

#[derive(Args, Clone)]
struct DataArgs {
    /// Dataset file (written by `dataset`/`all`, read by `eval`).
    #[arg(long, default_value = "data/demos.parquet")]
    data: PathBuf,
    /// Seed of subjects, circuits and noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Subjects.
    #[arg(long, default_value_t = 18)]
    subjects: u8,
    /// Walking strides per subject.
    #[arg(long, default_value_t = 1650)]
    strides: u32,
    /// Simulator config the demonstrator's gains and the phase thresholds come from.
    #[arg(long, default_value = "rt-config/sim.toml")]
    config: PathBuf,
    /// Directory of each subject's own demonstrator tables (`subject-NN.toml`, written by
    /// `osl-analyze calibrate --per-subject`); an empty value walks every subject with the
    /// config's tables.
    #[arg(long, default_value = "rt-config/subjects", value_parser = dataset::path_or_empty)]
    subject_tables: PathBuf,
}

/// `dataset --from-mcap`: recordings instead of the simulator (`osl_ml::from_mcap`).
#[derive(Args, Clone)]
struct FromMcapArgs {
    /// Build the dataset from these recordings (MCAP files the stack wrote, in session order)
    /// instead of the simulator.
    #[arg(long, num_args = 1.., requires_all = ["subject", "mass", "out"])]
    from_mcap: Vec<PathBuf>,
    /// Subject id of the person in the recordings.
    #[arg(long, requires = "from_mcap")]
    subject: Option<u8>,
    /// The person's body mass, kg.
    #[arg(long, requires = "from_mcap")]
    mass: Option<f32>,
    /// The `mode` column: `auto` (the operator's choices if recorded, else the simulator's
    /// truth), `truth`, `operator`, or a file of `t_s,mode` lines (seconds from the first frame).
    #[arg(long, default_value = "auto")]
    modes: String,
    /// Dataset file to write.
    #[arg(long, requires = "from_mcap")]
    out: Option<PathBuf>,
}

/// `osl-ml dataset --from-mcap`: converts, writes the file, prints what was kept and left out
/// (JSON on stdout, a line on stderr).
fn from_recordings(a: &FromMcapArgs, config: &Path) -> anyhow::Result<()> {
    use osl_ml::from_mcap::{ModeSource, Options, convert, read_mode_file};
    let (Some(subject), Some(mass_kg), Some(out)) = (a.subject, a.mass, a.out.as_ref()) else {
        anyhow::bail!("--from-mcap needs --subject, --mass and --out");
    };
    let modes = match a.modes.as_str() {
        "auto" => ModeSource::Auto,
        "truth" => ModeSource::Truth,
        "operator" => ModeSource::Operator,
        file => ModeSource::File(read_mode_file(Path::new(file))?),
    };
    let opts = Options {
        subject,
        mass_kg,
        modes,
        rt: osl_config::RtConfig::load(config)?,
    };
    let (recs, counts) = convert(&a.from_mcap, &opts)?;
    ensure!(
        !recs.is_empty(),
        "no demonstrations in the recordings (an armed leg under the impedance controller): {}",
        serde_json::to_string(&counts)?
    );
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    dataset::write_parquet(out, &recs)?;
    eprintln!(
        "dataset: subject {subject}, {} trials, {} samples of {} frames ({} not armed, {} safe law, \
         {} TCN, {} guarded, {} without trace, {} unlabelled; {} falls), written to {}",
        counts.trials,
        counts.samples,
        counts.frames,
        counts.not_armed,
        counts.safe_law,
        counts.not_demonstration,
        counts.guarded,
        counts.no_trace,
        counts.unlabelled,
        counts.falls,
        out.display()
    );
    println!("{}", serde_json::to_string(&counts)?);
    Ok(())
}

#[derive(Args, Clone)]
struct TrainArgs {
    /// Batches per epoch.
    #[arg(long)]
    steps_per_epoch: Option<usize>,
    /// Largest number of epochs.
    #[arg(long)]
    max_epochs: Option<usize>,
    /// Sequences per batch.
    #[arg(long)]
    batch: Option<usize>,
    /// Validation sequences.
    #[arg(long)]
    val_sequences: Option<usize>,
    /// Loss-bearing steps per sequence.
    #[arg(long)]
    loss_steps: Option<usize>,
    /// Training seed.
    #[arg(long, default_value_t = 1)]
    train_seed: u64,
}

impl TrainArgs {
    fn config(&self) -> TrainConfig {
        let mut c = TrainConfig::shipped(self.train_seed);
        if let Some(v) = self.steps_per_epoch {
            c.steps_per_epoch = v;
        }
        if let Some(v) = self.max_epochs {
            c.max_epochs = v;
        }
        if let Some(v) = self.batch {
            c.batch = v;
        }
        if let Some(v) = self.val_sequences {
            c.val_sequences = v;
        }
        if let Some(v) = self.loss_steps {
            c.loss_steps = v;
        }
        c
    }
}

/// The generator settings of `a` with the control cycle, the demonstrator and the phase
/// thresholds of `cfg`, and the subjects' own tables.
fn gen_config(a: &DataArgs, cfg: &osl_config::RtConfig) -> anyhow::Result<GenConfig> {
    let ids: Vec<u8> = (1..=a.subjects).collect();
    let subject_tables = dataset::load_subject_tables(&a.subject_tables, &ids)?;
    Ok(GenConfig {
        seed: a.seed,
        subjects: a.subjects,
        strides_per_subject: a.strides,
        rt: cfg.clone(),
        subject_tables,
    })
}

fn generate(a: &DataArgs) -> anyhow::Result<Vec<Recording>> {
    let cfg = osl_config::RtConfig::load(&a.config)?;
    let gen_cfg = gen_config(a, &cfg)?;
    let t0 = Instant::now();
    let multi = MultiProgress::new();
    let total = ProgressBar::new(u64::from(a.subjects) * u64::from(a.strides));
    total.set_style(
        ProgressStyle::with_template(
            "dataset [{elapsed_precise}] {wide_bar} {pos}/{len} strides  {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let total = multi.add(total);
    // Subjects are independent simulations: two workers keep both cores busy.
    let ids: Vec<u8> = (1..=a.subjects).collect();
    let mut recs: Vec<Recording> = Vec::new();
    std::thread::scope(|s| -> anyhow::Result<()> {
        let chunks: Vec<Vec<u8>> = ids
            .chunks(ids.len().div_ceil(2).max(1))
            .map(|c| c.to_vec())
            .collect();
        let handles: Vec<_> = chunks
            .into_iter()
            .map(|chunk| {
                let total = total.clone();
                let gen_cfg = gen_cfg.clone();
                s.spawn(move || {
                    chunk
                        .into_iter()
                        .map(|id| {
                            let mut last = 0;
                            let r = dataset::record_subject(&gen_cfg, id, |n| {
                                total.inc(u64::from(n - last));
                                last = n;
                            });
                            total.set_message(format!("subject {id} done"));
                            r
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        for h in handles {
            for r in h
                .join()
                .map_err(|_| anyhow::anyhow!("a generator thread panicked"))?
            {
                recs.push(r?);
            }
        }
        Ok(())
    })?;
    total.finish();
    recs.sort_by_key(|r| r.info.id);
    let falls: u32 = recs.iter().map(|r| r.info.falls).sum();
    let strides: u32 = recs
        .iter()
        .map(|r| {
            Mode::WALKING
                .iter()
                .map(|m| r.info.strides[*m as usize])
                .sum::<u32>()
        })
        .sum();
    let mut per_mode = [0u32; 7];
    let mut strides_per_mode = [0u32; 7];
    for r in &recs {
        for (a, b) in per_mode.iter_mut().zip(r.info.falls_per_mode) {
            *a += b;
        }
        for (a, b) in strides_per_mode.iter_mut().zip(r.info.strides) {
            *a += b;
        }
    }
    // Strides with a fall are kept in the file (marked `near_fall`) but never trained on; a
    // demonstrator that falls often would leave too little of some mode, so refuse past 10 %.
    let by_mode = Mode::WALKING
        .iter()
        .map(|&m| {
            let (f, n) = (per_mode[m as usize], strides_per_mode[m as usize]);
            format!(
                "{} {f}/{n} ({:.2} %)",
                m.abbrev(),
                100.0 * f64::from(f) / f64::from(n.max(1))
            )
        })
        .collect::<Vec<_>>()
        .join(", ");
    eprintln!(
        "demonstrator falls: {falls} in {strides} strides; per mode, falls/completed strides: {by_mode}"
    );
    // Which people fall where: the subject to retune (`osl-analyze calibrate --per-subject`).
    for r in recs.iter().filter(|r| r.info.falls > 0) {
        let modes = Mode::WALKING
            .iter()
            .filter(|&&m| r.info.falls_per_mode[m as usize] > 0)
            .map(|&m| {
                format!(
                    "{} {}/{}",
                    m.abbrev(),
                    r.info.falls_per_mode[m as usize],
                    r.info.strides[m as usize]
                )
            })
            .collect::<Vec<_>>()
            .join(", ");
        eprintln!("  subject {:2}: {modes}", r.info.id);
    }
    ensure!(
        f64::from(falls) <= 0.1 * f64::from(strides),
        "the demonstrator fell in {falls} of {strides} strides; refusing to build a dataset from it"
    );
    if let Some(dir) = a.data.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    dataset::write_parquet(&a.data, &recs)?;
    eprintln!(
        "dataset: {} subjects, {} samples, written to {} in {:.0} s",
        recs.len(),
        recs.iter().map(|r| r.len()).sum::<usize>(),
        a.data.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(recs)
}

/// Stance and swing steps (phase-machine phases) per mode, for the report.
fn step_counts(recs: &[Recording]) -> ([u64; 5], [u64; 5]) {
    let mut st = [0u64; 5];
    let mut sw = [0u64; 5];
    for r in recs {
        for t in 1..r.len() {
            if r.phase[t] != r.phase[t - 1]
                && let Some(m) = Mode::WALKING.iter().position(|m| *m as u8 == r.mode[t])
            {
                if r.phase[t] == 0 {
                    st[m] += 1;
                } else {
                    sw[m] += 1;
                }
            }
        }
    }
    (st, sw)
}

/// Leave-one-subject-out over the first `folds` subjects of `recs` (read from `data`); a fold
/// already computed from the same file and settings is taken from `<out>/folds/`.
fn evaluate(
    recs: &[Recording],
    data: &Path,
    cfg: &TrainConfig,
    folds: u8,
    out: &Path,
) -> anyhow::Result<EvalReport> {
    let bytes = std::fs::read(data).with_context(|| format!("reading {}", data.display()))?;
    let sha = osl_model::sha256_hex(&bytes);
    let mut results: Vec<FoldResult> = Vec::new();
    for id in 1..=folds {
        if let Some(r) = osl_ml::eval::kept_fold(out, id, &sha, cfg)? {
            eprintln!(
                "fold {id}/{folds}: subject {id} kept from an earlier run ({}, {:.0} s)",
                osl_ml::eval::kept_fold_path(out, id).display(),
                r.wall_s
            );
            results.push(r);
            continue;
        }
        eprintln!("fold {id}/{folds}: holding out subject {id}");
        let r = run_fold(recs, id, cfg, true)?;
        eprintln!("fold {id}/{folds} done in {:.0} s", r.wall_s);
        osl_ml::eval::keep_fold(out, &sha, cfg, &r)?;
        results.push(r);
        // Written after every fold so an interrupted run keeps what it computed.
        let rep = EvalReport::new(&results, cfg);
        std::fs::create_dir_all(out)?;
        rep.write(&out.join("eval.json"))?;
    }
    let rep = EvalReport::new(&results, cfg);
    osl_ml::report::swing_horizon_png(&rep, &out.join("swing_horizon.png"))?;
    osl_ml::report::stance_bars_png(&rep, &out.join("stance_r2.png"))?;
    Ok(rep)
}

struct Shipped {
    role: Role,
    trained: Trained,
    bytes: Vec<u8>,
    parity: osl_ml::export::Parity,
    card: osl_model::ModelCard,
}

/// On-policy rounds of both models (see `osl_ml::dagger`).
#[derive(Args, Clone)]
struct DaggerArgs {
    /// On-policy rounds after the demonstration-only models (0: demonstrations only).
    #[arg(long, default_value_t = 3)]
    dagger_rounds: u8,
    /// Walking strides per training subject and round.
    #[arg(long, default_value_t = 300)]
    dagger_strides: u32,
    /// Largest number of epochs of each round's fine-tuning.
    #[arg(long, default_value_t = 4)]
    finetune_epochs: usize,
    /// Mean time between forced SAFE episodes in the on-policy and validation walks, s (drawn
    /// from half to one and a half times it after each re-arm; 0: none, as for the shipped
    /// models). Each episode is a miss burst of 20 ms to 1 s, then the safe law until the
    /// supervisor's re-arm rule allows.
    #[arg(long, default_value_t = 0.0)]
    dagger_safe_gap_s: f64,
}

impl DaggerArgs {
    /// The SAFE episodes of every on-policy and validation walk, for a control period of
    /// `period_ms`.
    fn episodes(&self, period_ms: f64) -> Option<osl_ml::dagger::EpisodePlan> {
        let mean = (self.dagger_safe_gap_s * 1e3 / period_ms).round() as u64;
        (mean > 0).then(|| osl_ml::dagger::EpisodePlan {
            gap_cycles: (mean / 2).max(1)..=mean + mean / 2,
            len_cycles: 2..=100,
        })
    }

    /// The training settings of round `round`'s fine-tuning: `base`'s, with at most
    /// `--finetune-epochs` epochs and the round in the seed (new sequences every round).
    fn finetune(&self, base: &TrainConfig, round: u8) -> TrainConfig {
        TrainConfig {
            max_epochs: self.finetune_epochs,
            seed: base.seed ^ (u64::from(round) << 32),
            ..base.clone()
        }
    }
}

/// What [`train_shipped`] produced: both models, the training and validation subject ids, and
/// the on-policy rounds.
struct TrainedSet {
    shipped: Vec<Shipped>,
    tr_ids: Vec<u8>,
    val_ids: Vec<u8>,
    rounds: Rounds,
}

/// The on-policy rounds and the candidates they produced.
struct Rounds {
    summaries: Vec<RoundSummary>,
    recordings: Vec<Recording>,
    /// Each candidate pair (0: demonstrations only, k: after round k) walked by the validation
    /// subjects over the same circuits.
    validation: Vec<RoundSummary>,
    /// The candidate shipped: fewest validation falls, then the most steady strides walking
    /// well, the later one on a tie.
    selected: usize,
}

/// Round number of the validation walks (one circuit per validation subject, the same for every
/// candidate so that their falls compare; never a training round's number).
const VALIDATION_ROUND: u8 = 200;

/// Exports `trained` and checks tract's streaming output against burn's on `val`.
fn export_checked(role: Role, trained: Trained, val: &Recording) -> anyhow::Result<Shipped> {
    let spec = RoleSpec { role };
    eprintln!(
        "{role:?}: {} epochs (best {}), val loss {:.5} from {:.5}, {:.0} s",
        trained.epochs.len(),
        trained.best_epoch,
        trained
            .best_epoch
            .checked_sub(1)
            .map_or(trained.initial_val_loss, |e| trained.epochs[e].val_loss),
        trained.initial_val_loss,
        trained.wall_s
    );
    let (bytes, card) = onnx_and_card(&trained.model, &trained.norm, role, Provenance::default())?;
    // Parity on a subject the network never trained on.
    let p = parity(&trained.model, &bytes, &card, spec, val, 3000)?;
    eprintln!(
        "{role:?}: tract streaming vs burn max |diff| {:.2e} over {} steps",
        p.max_abs_diff, p.steps
    );
    ensure!(
        p.max_abs_diff <= 1e-4,
        "{role:?}: parity {} > 1e-4",
        p.max_abs_diff
    );
    Ok(Shipped {
        role,
        trained,
        bytes,
        parity: p,
        card,
    })
}

/// The TCN policy on two exported networks, for the subject whose config is `cfg`.
fn tcn_policy(
    cfg: &osl_config::RtConfig,
    stance: &Shipped,
    swing: &Shipped,
) -> anyhow::Result<Box<dyn osl_policy::ControlPolicy>> {
    let load = |s: &Shipped| {
        Model::from_bytes(
            &s.bytes,
            s.card.clone(),
            &Requirements::paper(s.role),
            ExecMode::Streaming,
        )
    };
    Ok(Box::new(osl_policy::TcnPolicy::from_models(
        cfg,
        load(stance)?,
        load(swing)?,
    )))
}

/// `next`, a fine-tuning run from `prev`, as one training history: the epochs, the best epoch
/// and the wall time count from `prev`'s first epoch (what the report and the card state).
fn continued(prev: &Trained, mut next: Trained) -> Trained {
    let base = prev.epochs.len();
    let mut epochs = prev.epochs.clone();
    epochs.extend(next.epochs.drain(..).map(|mut e| {
        e.epoch += base;
        e
    }));
    next.best_epoch = if next.best_epoch == 0 {
        prev.best_epoch
    } else {
        next.best_epoch + base
    };
    next.epochs = epochs;
    next.initial_val_loss = prev.initial_val_loss;
    next.wall_s += prev.wall_s;
    next
}

/// One candidate of the shipped pair: the stance and swing models after the same round.
struct Pair {
    stance: Shipped,
    swing: Shipped,
}

/// `osl-ml train`: both models from the pooled subjects of `files`, early stopping on
/// `val_subjects` (default: the two highest ids), exported with their cards into `out`.
fn train_files(
    files: &[PathBuf],
    cfg: &TrainConfig,
    val_subjects: &[u8],
    out: &Path,
) -> anyhow::Result<()> {
    let mut recs: Vec<Recording> = Vec::new();
    // (subject, index of the file that holds it): by index, so a file named twice is refused too.
    let mut from: Vec<(u8, usize)> = Vec::new();
    for (i, f) in files.iter().enumerate() {
        for r in dataset::read_parquet(f).with_context(|| format!("reading {}", f.display()))? {
            // One file may hold several trials of a subject; a second file may not hold it.
            if let Some(&(_, g)) = from.iter().find(|(id, g)| *id == r.info.id && *g != i) {
                anyhow::bail!(
                    "subject {} is in {} and in {}: give each subject one id",
                    r.info.id,
                    files[g].display(),
                    f.display()
                );
            }
            from.push((r.info.id, i));
            recs.push(r);
        }
    }
    recs.sort_by_key(|r| r.info.id);
    let ids: Vec<u8> = recs.iter().map(|r| r.info.id).collect();
    let val_ids: Vec<u8> = if val_subjects.is_empty() {
        ids.iter().rev().take(2).rev().copied().collect()
    } else {
        val_subjects.to_vec()
    };
    for v in &val_ids {
        ensure!(
            ids.contains(v),
            "validation subject {v} is in none of the files (subjects {ids:?})"
        );
    }
    let (val, tr): (Vec<&Recording>, Vec<&Recording>) =
        recs.iter().partition(|r| val_ids.contains(&r.info.id));
    ensure!(
        !tr.is_empty() && !val.is_empty(),
        "need training and validation subjects: subjects {ids:?}, validation {val_ids:?}"
    );
    let tr_ids: Vec<u8> = tr.iter().map(|r| r.info.id).collect();
    let names: Vec<String> = files.iter().map(|f| f.display().to_string()).collect();
    for role in [Role::Stance, Role::Swing] {
        let s = export_checked(
            role,
            train(RoleSpec { role }, &tr, &val, cfg, true)?,
            val[0],
        )?;
        let prov = Provenance {
            description: format!(
                "osl-ml train on {}: trained on subjects {tr_ids:?}, early stopping on {val_ids:?}; \
                 best epoch {} of {}; streaming parity vs burn {:.1e}",
                names.join(", "),
                s.trained.best_epoch,
                s.trained.epochs.len(),
                s.parity.max_abs_diff
            ),
            seed: Some(cfg.seed),
            data: Some(format!("{} ({})", names.join(", "), dataset::SCHEMA)),
            epochs: Some(s.trained.epochs.len() as u32),
            ..Default::default()
        };
        let (bytes, card) = onnx_and_card(&s.trained.model, &s.trained.norm, role, prov)?;
        let name = match role {
            Role::Stance => "stance",
            Role::Swing => "swing",
        };
        let (onnx, card_path) = write(out, name, &bytes, &card)?;
        println!("wrote {} and {}", onnx.display(), card_path.display());
    }
    Ok(())
}

fn train_shipped(
    recs: &[Recording],
    cfg: &TrainConfig,
    data: &DataArgs,
    dagger: &DaggerArgs,
) -> anyhow::Result<TrainedSet> {
    let n = recs.len();
    ensure!(n >= 3, "need at least 3 subjects (training + 2 validation)");
    // The last two subjects are the validation set for early stopping; the rest train.
    let val: Vec<&Recording> = recs[n - 2..].iter().collect();
    let tr: Vec<&Recording> = recs[..n - 2].iter().collect();
    let tr_ids = tr.iter().map(|r| r.info.id).collect::<Vec<_>>();
    let val_ids = val.iter().map(|r| r.info.id).collect::<Vec<_>>();
    let swing_spec = RoleSpec { role: Role::Swing };
    let stance_spec = RoleSpec { role: Role::Stance };
    let swing = export_checked(
        Role::Swing,
        train(swing_spec, &tr, &val, cfg, true)?,
        val[0],
    )?;
    let stance = export_checked(
        Role::Stance,
        train(stance_spec, &tr, &val, cfg, true)?,
        val[0],
    )?;
    let mut pair = Pair { stance, swing };
    let rt = osl_config::RtConfig::load(&data.config)?;
    let demo_cfg = gen_config(data, &rt)?;
    let mut rounds = Rounds {
        summaries: Vec::new(),
        recordings: Vec::new(),
        validation: Vec::new(),
        selected: 0,
    };
    // The closed loop is what the models are for, and the validation loss of a retrain says
    // little about it (falls of successive rounds' models are not monotonic): every candidate
    // walks the validation subjects, and the one the gait judge prefers is shipped.
    let walk = |label: String,
                ids: &[u8],
                round: u8,
                strides: u32,
                pair: &Pair|
     -> anyhow::Result<(Vec<Recording>, RoundSummary)> {
        let t0 = Instant::now();
        let bar = ProgressBar::new(ids.len() as u64 * u64::from(strides));
        bar.set_style(
            ProgressStyle::with_template(&format!(
                "{label} [{{elapsed_precise}}] {{wide_bar}} {{pos}}/{{len}} strides"
            ))
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        let plan = osl_ml::dagger::RoundPlan {
            ids,
            round,
            strides,
            threads: 2,
            episodes: dagger.episodes(rt.system.period_ms),
        };
        let recs = osl_ml::dagger::record_round(
            &rt,
            &demo_cfg,
            plan,
            &|c| tcn_policy(c, &pair.stance, &pair.swing),
            &|walked| bar.set_position(walked),
        )?;
        bar.finish();
        let summary = RoundSummary::of(round, &recs, t0.elapsed().as_secs_f64());
        eprintln!(
            "{label}: strides {:?}, falls {:?} (LW RA RD SA SD) and {} standing in {:.0} s",
            summary.strides, summary.falls, summary.standing_falls, summary.wall_s
        );
        Ok((recs, summary))
    };
    let validate = |k: u8, candidate: &Pair| {
        let label = format!("validation of candidate {k}");
        let strides = 2 * dagger.dagger_strides;
        walk(label, &val_ids, VALIDATION_ROUND, strides, candidate)
    };
    // The validation subjects' walks with the TCN in the loop, labelled like the rounds: the
    // fine-tuning's early stopping judges on them too, not only on states the demonstrator
    // visited (which the rounds' corrections move away from).
    let mut val_walks: Vec<Recording> = Vec::new();
    let mut candidates = Vec::new();
    for round in 1..=dagger.dagger_rounds {
        let (walks, summary) = validate(round - 1, &pair)?;
        rounds.validation.push(summary);
        val_walks.extend(walks);
        let (recs_k, summary) = walk(
            format!("on-policy round {round}"),
            &tr_ids,
            round,
            dagger.dagger_strides,
            &pair,
        )?;
        rounds.summaries.push(summary);
        rounds.recordings.extend(recs_k);
        // Aggregated, as DAgger prescribes: every round so far plus the demonstrations; each
        // model continues from the previous round's (a fresh start would cost the full training
        // again per round).
        let mut all: Vec<&Recording> = tr.clone();
        all.extend(rounds.recordings.iter());
        let mut val_all: Vec<&Recording> = val.clone();
        val_all.extend(val_walks.iter());
        let ft = dagger.finetune(cfg, round);
        let tune = |spec: RoleSpec, prev: &Shipped| -> anyhow::Result<Shipped> {
            let t = train_from(spec, &all, &val_all, &ft, true, Init::From(&prev.trained))?;
            export_checked(spec.role, continued(&prev.trained, t), val[0])
        };
        let next = Pair {
            stance: tune(stance_spec, &pair.stance)?,
            swing: tune(swing_spec, &pair.swing)?,
        };
        candidates.push(std::mem::replace(&mut pair, next));
    }
    if dagger.dagger_rounds > 0 {
        rounds
            .validation
            .push(validate(dagger.dagger_rounds, &pair)?.1);
        candidates.push(pair);
        // The judge decides: fewest falls, then most steady strides walking well; the later
        // candidate on a full tie.
        let v = &rounds.validation;
        rounds.selected = (0..candidates.len())
            .rev()
            .reduce(|b, k| if v[k].better_than(&v[b]) { k } else { b })
            .unwrap_or(0);
        let chosen = &v[rounds.selected];
        eprintln!(
            "shipping candidate {} ({} validation falls, {:.0} % of steady strides walking well)",
            rounds.selected,
            chosen.total_falls(),
            100.0 * chosen.share_walking_well()
        );
        pair = candidates.swap_remove(rounds.selected);
    }
    Ok(TrainedSet {
        shipped: vec![pair.stance, pair.swing],
        tr_ids,
        val_ids,
        rounds,
    })
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Dataset { data, from } if !from.from_mcap.is_empty() => {
            from_recordings(&from, &data.config)?;
        }
        Cmd::Dataset { data, .. } => {
            generate(&data)?;
        }
        Cmd::Train {
            data,
            train: ta,
            val_subjects,
            out,
        } => train_files(&data, &ta.config(), &val_subjects, &out)?,
        Cmd::Envelope { data, out, tol } => {
            let bytes =
                std::fs::read(&data).with_context(|| format!("reading {}", data.display()))?;
            let recs = dataset::read_parquet(&data)?;
            let name = data.file_name().map_or(data.display().to_string(), |n| {
                n.to_string_lossy().into_owned()
            });
            let source = format!("{name} (sha256 {})", osl_model::sha256_hex(&bytes));
            let t = osl_ml::envelope::learn(&recs, &source)?;
            let (share, n) = osl_ml::envelope::outside_share(&recs, &t, tol);
            let own = t.samples.iter().filter(|s| **s > 0).count();
            std::fs::write(&out, serde_json::to_string_pretty(&t)? + "\n")
                .with_context(|| format!("writing {}", out.display()))?;
            println!(
                "{}: {} cells ({own} with samples of their own, the others their load band's); {}; \
                 {:.4} % of {n} samples more than {tol} Nm/kg outside",
                out.display(),
                t.cell_count(),
                t.source,
                share * 100.0
            );
        }
        Cmd::Eval { eval } => {
            let recs = dataset::read_parquet(&eval.data.data)?;
            evaluate(
                &recs,
                &eval.data.data,
                &eval.train.config(),
                eval.folds,
                &eval.out,
            )?;
        }
        Cmd::All {
            eval:
                EvalArgs {
                    data,
                    train,
                    folds,
                    out,
                },
            reuse_data,
            dagger,
        } => {
            let t_all = Instant::now();
            let t0 = Instant::now();
            let recs = if reuse_data {
                dataset::read_parquet(&data.data)?
            } else {
                generate(&data)?
            };
            let t_data = t0.elapsed().as_secs_f64();
            let cfg = train.config();
            // The evaluation first: its folds are kept as they finish, so an interrupted run
            // resumes at the fold it stopped in.
            let t0 = Instant::now();
            let rep = evaluate(&recs, &data.data, &cfg, folds, &out)?;
            // What the folds took when they ran (a kept fold's time is its first run's).
            let t_eval: f64 = rep.fold_wall_s.iter().sum();
            eprintln!(
                "evaluation: {:.1} min here, {:.1} min of fold training in all",
                t0.elapsed().as_secs_f64() / 60.0,
                t_eval / 60.0
            );
            let t0 = Instant::now();
            let TrainedSet {
                shipped,
                tr_ids,
                val_ids,
                rounds,
            } = train_shipped(&recs, &cfg, &data, &dagger)?;
            if !rounds.recordings.is_empty() {
                let p = data.data.with_file_name("onpolicy.parquet");
                dataset::write_parquet(&p, &rounds.recordings)?;
                eprintln!("on-policy recordings written to {}", p.display());
            }
            let t_train = t0.elapsed().as_secs_f64();
            let mut cards = Vec::new();
            for s in &shipped {
                let name = match s.role {
                    Role::Stance => "stance",
                    Role::Swing => "swing",
                };
                let metrics = card_metrics(&rep, s.role);
                let episodes = match dagger.dagger_safe_gap_s {
                    g if g > 0.0 => {
                        format!("; SAFE episodes forced every {g} s on average in every walk")
                    }
                    _ => String::new(),
                };
                let on_policy = match rounds.summaries.len() {
                    0 => String::new(),
                    k => format!(
                        " plus {} of {k} on-policy rounds of {} strides per training subject (TCN \
                         pair in the loop; labels: the demonstrator's torque at the visited \
                         states and its trajectory from them; each round fine-tunes both models \
                         for at most {} epochs{episodes}; of the {} candidate pairs the one the gait \
                         judge prefers on the validation subjects: fewest falls, then most steady \
                         strides walking well)",
                        rounds.selected,
                        dagger.dagger_strides,
                        dagger.finetune_epochs,
                        k + 1
                    ),
                };
                let prov = Provenance {
                    description: format!(
                        "osl-ml all: simulated demonstrations under the impedance controller \
                         (dataset seed {}, {} subjects x {} strides){on_policy}; trained on \
                         subjects {:?}, early stopping on {:?}; best epoch {} of {}; streaming \
                         parity vs burn {:.1e}",
                        data.seed,
                        data.subjects,
                        data.strides,
                        tr_ids,
                        val_ids,
                        s.trained.best_epoch,
                        s.trained.epochs.len(),
                        s.parity.max_abs_diff
                    ),
                    seed: Some(cfg.seed),
                    data: Some(format!(
                        "demos.parquet ({}), seed {}",
                        dataset::SCHEMA,
                        data.seed
                    )),
                    epochs: Some(s.trained.epochs.len() as u32),
                    folds: Some(u32::from(folds)),
                    metrics,
                };
                let (bytes, card) = onnx_and_card(&s.trained.model, &s.trained.norm, s.role, prov)?;
                ensure!(bytes == s.bytes, "export is not deterministic");
                write(&out, name, &bytes, &card)?;
                cards.push((name, card));
            }
            let (st, sw) = step_counts(&recs);
            let md = osl_ml::report::markdown(&osl_ml::report::ReportInputs {
                rep: &rep,
                stance_steps: st,
                swing_steps: sw,
                samples: recs.iter().map(|r| r.len()).sum(),
                subjects: recs.len(),
                strides: data.strides,
                dataset_s: t_data,
                train_s: t_train,
                eval_s: t_eval,
                shipped: shipped
                    .iter()
                    .map(|s| osl_ml::report::ShippedSummary {
                        role: s.role,
                        epochs: s.trained.epochs.clone(),
                        best_epoch: s.trained.best_epoch,
                        wall_s: s.trained.wall_s,
                        parity: s.parity,
                        sha256: osl_model::sha256_hex(&s.bytes),
                    })
                    .collect(),
                command: std::env::args().skip(1).collect::<Vec<_>>().join(" "),
                rounds: &rounds.summaries,
                finetune_epochs: dagger.finetune_epochs,
                safe_gap_s: dagger.dagger_safe_gap_s,
                validation: &rounds.validation,
                selected: rounds.selected,
            });
            std::fs::write(out.join("REPORT.md"), md)?;
            eprintln!("all done in {:.0} s", t_all.elapsed().as_secs_f64());
        }
    }
    Ok(())
}

fn card_metrics(rep: &EvalReport, role: Role) -> Vec<Metric> {
    let split = format!(
        "leave-one-subject-out, {} folds, mean over held-out subjects",
        rep.folds
    );
    let mut v = Vec::new();
    for mode in osl_ml::eval::MODE_NAMES {
        for joint in ["knee", "ankle"] {
            let value = match role {
                Role::Stance => rep.stance_cell("tcn", mode, joint).map(|c| c.mean),
                Role::Swing => rep
                    .swing_curve("tcn", mode, joint)
                    .last()
                    .copied()
                    .filter(|v| v.is_finite()),
            };
            if let Some(value) = value {
                v.push(Metric {
                    name: match role {
                        Role::Stance => format!("r2_{joint}_torque_{mode}"),
                        Role::Swing => format!("r2_{joint}_position_300ms_{mode}"),
                    },
                    value,
                    unit: "1".into(),
                    split: split.clone(),
                });
            }
        }
    }
    v
}
