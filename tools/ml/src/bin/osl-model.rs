//! `osl-model`: the model contract as a user checks it before going to the leg, and a card
//! written for an ONNX file from its graph so that nobody writes the TOML by hand.
//!
//! - `osl-model check MODEL.onnx CARD.toml [--frames LOG.mcap]`: card against graph (both
//!   execution plans load), the receptive field the graph really has against the card's,
//!   streaming against the full window on random and on recorded input, the per-tick cost on
//!   this machine and the allocations per tick. One verdict; exit 0 when accepted, 1 when
//!   refused (the message names the field), 2 when the check could not run.
//! - `osl-model card MODEL.onnx --role stance --stats-from data.parquet`: writes the card
//!   (hash of the `.onnx` and of every data file it reads, the measured receptive field, the
//!   role's channels and outputs, z-score statistics) and loads the pair before saving it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::{Parser, Subcommand, ValueEnum};
use osl_ml::dataset;
use osl_ml::export::prediction;
use osl_ml::train::{Norm, RoleSpec};
use osl_model::{
    ExecMode, Model, ModelCard, ModelError, Prediction, Provenance, Requirements, Role,
    external_files,
};
use osl_msgs::SensorFrame;
use osl_record::reader::{Completeness, read_log};
use osl_rt::rt_alloc::{
    CLASS_SIZES, RtAllocator, reserve_pool_for_this_thread, thread_counts,
    thread_system_allocs_by_class,
};
use rand::distr::Uniform;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

// The services' allocator, so the check sees what a tick asks of infer's 10 ms thread pool.
#[global_allocator]
static ALLOC: RtAllocator = RtAllocator;

/// The paper's receptive field, what the inference service requires (`Requirements::paper`).
const RUNTIME_RECEPTIVE_FIELD: usize = 187;
/// Largest difference allowed between the plans once warm, relative to the outputs' scale.
const PARITY: f32 = 1e-5;

#[derive(Parser)]
#[command(
    name = "osl-model",
    about = "Check a model against its card; write a card"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum RoleArg {
    Stance,
    Swing,
}

impl From<RoleArg> for Role {
    fn from(r: RoleArg) -> Role {
        match r {
            RoleArg::Stance => Role::Stance,
            RoleArg::Swing => Role::Swing,
        }
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// Check MODEL.onnx and CARD.toml as the inference service will load them, and more
    Check {
        /// The ONNX file (its external data files are read from beside it)
        model: PathBuf,
        /// Its card
        card: PathBuf,
        /// A stack recording (MCAP) whose sensor frames are also streamed through both plans
        #[arg(long)]
        frames: Option<PathBuf>,
        /// Receptive field the runtime requires, samples
        #[arg(long, default_value_t = RUNTIME_RECEPTIVE_FIELD)]
        receptive_field: usize,
        /// Deployment config whose 10 ms thread pool (`[system] rt_pool_blocks`) a tick must fit
        #[arg(long, default_value = "rt-config/sim.toml")]
        config: PathBuf,
        /// Random-input ticks compared and timed after the warm-up
        #[arg(long, default_value_t = 2000)]
        ticks: usize,
    },
    /// Write a card for MODEL.onnx from its graph
    Card {
        /// The ONNX file
        model: PathBuf,
        /// The controller the model serves (fixes the input channels and the outputs)
        #[arg(long)]
        role: RoleArg,
        /// z-score statistics as JSON: {"mean": [...], "std": [...]}, one value per input
        /// channel in the role's order
        #[arg(
            long,
            conflicts_with = "stats_from",
            required_unless_present = "stats_from"
        )]
        stats: Option<PathBuf>,
        /// Compute the statistics from a training set in the osl-demos Parquet schema
        #[arg(long)]
        stats_from: Option<PathBuf>,
        /// Stance: how far ahead the outputs are, ms
        #[arg(long, default_value_t = 0.0)]
        lead_ms: f64,
        /// Provenance: who trained it on what
        #[arg(long)]
        description: Option<String>,
        /// Where to write the card (default: MODEL with `.card.toml` for `.onnx`)
        #[arg(long)]
        out: Option<PathBuf>,
        /// Overwrite an existing card
        #[arg(long)]
        force: bool,
    },
}

/// A check that refused: the field it names and why.
struct Refusal(String);

impl Refusal {
    /// The error's text, led by the field it names when the text does not start with it.
    fn from_error(e: &ModelError) -> String {
        match e.field() {
            Some(f) if !e.to_string().starts_with(f) => format!("{f}: {e}"),
            _ => e.to_string(),
        }
    }
}

impl From<ModelError> for Refusal {
    fn from(e: ModelError) -> Self {
        Refusal(Refusal::from_error(&e))
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.cmd {
        Cmd::Check {
            model,
            card,
            frames,
            receptive_field,
            config,
            ticks,
        } => check(
            &model,
            &card,
            frames.as_deref(),
            receptive_field,
            &config,
            ticks,
        ),
        Cmd::Card {
            model,
            role,
            stats,
            stats_from,
            lead_ms,
            description,
            out,
            force,
        } => write_card(
            &model,
            role.into(),
            stats.as_deref(),
            stats_from.as_deref(),
            lead_ms,
            description,
            out,
            force,
        )
        .map(Ok),
    };
    match result {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(Refusal(why))) => {
            println!("REFUSED  {why}");
            ExitCode::from(1)
        }
        // A model the card writer cannot load is a refusal too, not a failure to run.
        Err(e) => match e.downcast_ref::<ModelError>() {
            Some(m) => {
                println!("REFUSED  {}", Refusal::from_error(m));
                ExitCode::from(1)
            }
            None => {
                eprintln!("osl-model: error: {e:#}");
                ExitCode::from(2)
            }
        },
    }
}

/// The role's input vector of a recorded frame (the swing model adds the thigh tilt).
fn inputs_of(frame: &SensorFrame, role: Role) -> Vec<f32> {
    let mut v = frame.channels.to_vec();
    if role == Role::Swing {
        v.push(frame.thigh_tilt_rad);
    }
    v
}

/// Seeded samples around the card's statistics (mean ± std, uniform in z), `[t][channel]`.
fn random_samples(card: &ModelCard, len: usize) -> Vec<Vec<f32>> {
    let mut rng = ChaCha8Rng::seed_from_u64(0x2545_f491_4f6c_dd1d);
    let z = Uniform::new_inclusive(-1.7f32, 1.7).expect("a finite range");
    (0..len)
        .map(|_| {
            card.input
                .mean
                .iter()
                .zip(&card.input.std)
                .map(|(m, s)| m + s * rng.sample(z))
                .collect()
        })
        .collect()
}

/// What streaming both plans over `samples` showed.
struct Parity {
    /// Largest |stream − window| once warm.
    worst: f32,
    /// Largest |output| of the window once warm (the scale of the tolerance).
    scale: f32,
    /// Samples compared.
    compared: usize,
    /// Samples neither plan took (non-finite channel), skipped in both.
    skipped: usize,
}

fn parity(
    stream: &mut Model,
    window: &mut Model,
    samples: impl Iterator<Item = Vec<f32>>,
) -> Result<Parity, Refusal> {
    stream.reset()?;
    window.reset()?;
    let warm = stream.card().receptive_field.saturating_sub(1);
    let mut p = Parity {
        worst: 0.0,
        scale: 0.0,
        compared: 0,
        skipped: 0,
    };
    for (t, x) in samples.enumerate() {
        let a = match stream.step(&x) {
            Ok(a) => a.to_vec(),
            Err(ModelError::SampleNotFinite { .. }) => {
                p.skipped += 1;
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        let b = window.step(&x)?;
        if t >= warm {
            p.compared += 1;
            for (u, v) in a.iter().zip(b) {
                p.worst = p.worst.max((u - v).abs());
                p.scale = p.scale.max(v.abs());
            }
        }
    }
    Ok(p)
}

fn parity_verdict(what: &str, p: &Parity) -> Result<(), Refusal> {
    let limit = PARITY * p.scale.max(1.0);
    println!(
        "  parity       {what}: streaming vs full window, max |diff| {:.2e} over {} warm samples (limit {limit:.1e}){}",
        p.worst,
        p.compared,
        if p.skipped > 0 {
            format!(", {} non-finite samples skipped", p.skipped)
        } else {
            String::new()
        }
    );
    if p.worst.is_nan() || p.worst > limit {
        return Err(Refusal(format!(
            "streaming: on {what} the streaming plan differs from the full window by {:.2e} after the warm-up (limit {limit:.1e})",
            p.worst
        )));
    }
    Ok(())
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// What the check reads besides the model: the recording and the deployment's pool.
struct Inputs<'a> {
    frames: Option<(&'a Path, osl_record::reader::Log)>,
    pool: [usize; osl_rt::rt_alloc::CLASSES],
    config: &'a Path,
}

fn check(
    onnx: &Path,
    card: &Path,
    frames: Option<&Path>,
    receptive_field: usize,
    config: &Path,
    ticks: usize,
) -> anyhow::Result<Result<(), Refusal>> {
    let frames = match frames {
        Some(f) => Some((
            f,
            read_log(f, Completeness::UpToDamage)
                .with_context(|| format!("reading {}", f.display()))?,
        )),
        None => None,
    };
    let cfg = osl_config::RtConfig::load(config)?;
    let inputs = Inputs {
        frames,
        pool: cfg.system.rt_pool_blocks.map(|n| n as usize),
        config,
    };
    Ok(check_model(onnx, card, &inputs, receptive_field, ticks))
}

/// Time and pool use of every warm tick of `m` over `samples`, on a thread with the
/// deployment's pool, as infer's control thread runs it.
struct Cost {
    /// Tick durations, µs, sorted.
    us: Vec<f64>,
    /// Allocations served by the pool, per tick: least and most.
    pooled: (u64, u64),
    /// Allocations that reached the system allocator over all warm ticks, by size class
    /// (the last: larger than every class).
    system: [u64; osl_rt::rt_alloc::CLASSES + 1],
}

fn cost(
    m: &mut Model,
    samples: &[Vec<f32>],
    pool: [usize; osl_rt::rt_alloc::CLASSES],
) -> Result<Cost, Refusal> {
    m.reset()?;
    let warm = m.card().receptive_field;
    std::thread::scope(|s| {
        s.spawn(|| {
            reserve_pool_for_this_thread(pool)
                .map_err(|e| Refusal(format!("allocations: cannot reserve the pool: {e}")))?;
            let mut c = Cost {
                us: Vec::with_capacity(samples.len()),
                pooled: (u64::MAX, 0),
                system: [0; osl_rt::rt_alloc::CLASSES + 1],
            };
            // Warm-up ticks may allocate (tract sizes its buffers on the first runs); only
            // the warm ones are judged, from this snapshot on.
            let mut start_counts = thread_system_allocs_by_class();
            for (t, x) in samples.iter().enumerate() {
                if t == warm {
                    start_counts = thread_system_allocs_by_class();
                }
                let (_, p0) = thread_counts();
                let start = Instant::now();
                let r = m.step(x).map(|_| ());
                let dt = start.elapsed().as_secs_f64() * 1e6;
                let (_, p1) = thread_counts();
                r?;
                if t >= warm {
                    c.us.push(dt);
                    c.pooled = (c.pooled.0.min(p1 - p0), c.pooled.1.max(p1 - p0));
                }
            }
            let end = thread_system_allocs_by_class();
            for (k, v) in c.system.iter_mut().enumerate() {
                *v = end[k] - start_counts[k];
            }
            c.us.sort_by(f64::total_cmp);
            Ok(c)
        })
        .join()
        .unwrap_or_else(|_| Err(Refusal("the timing thread panicked".into())))
    })
}

fn check_model(
    onnx: &Path,
    card_path: &Path,
    inputs: &Inputs,
    receptive_field: usize,
    ticks: usize,
) -> Result<(), Refusal> {
    println!("osl-model check {} {}", onnx.display(), card_path.display());
    let card = ModelCard::read(card_path).map_err(ModelError::from)?;
    let role = card.role;
    let req = Requirements {
        receptive_field,
        ..Requirements::paper(role)
    };
    let pred = match card.prediction {
        Prediction::Lead { lead_s } => format!("lead {} ms", lead_s * 1e3),
        Prediction::Horizon { steps } => format!("horizon {steps} samples"),
    };
    let data = if card.external_data.is_empty() {
        "weights inside the .onnx".to_string()
    } else {
        let files: Vec<&str> = card.external_data.iter().map(|d| d.file.as_str()).collect();
        format!("external data {} (hashes match)", files.join(", "))
    };
    let mut stream = Model::load(onnx, card_path, &req, ExecMode::Streaming)?;
    let mut window = Model::load(onnx, card_path, &req, ExecMode::FullWindow)?;
    println!(
        "  card         {role}: {} inputs, {} outputs, receptive field {}, {pred}; {data}",
        card.input.channels.len(),
        card.outputs.len(),
        card.receptive_field
    );
    println!("  graph        loads as a streaming and as a full-window plan");

    let rf = card.receptive_field;
    let horizon = (4 * rf).max(512);
    match stream.measured_receptive_field(horizon)? {
        Some(r) if r == rf => {
            println!("  receptive    the outputs depend on the last {r} samples, as the card says")
        }
        Some(r) => {
            return Err(Refusal(format!(
                "receptive_field: the card says {rf}, the graph's outputs depend on the last {r} samples"
            )));
        }
        None => {
            return Err(Refusal(format!(
                "receptive_field: the graph's outputs still depend on the first sample after {horizon} samples (not a finite-window TCN)"
            )));
        }
    }

    let samples = random_samples(&card, rf + ticks);
    parity_verdict(
        "random input",
        &parity(&mut stream, &mut window, samples.iter().cloned())?,
    )?;
    if let Some((path, log)) = &inputs.frames {
        let recorded = log.frames.iter().map(|f| inputs_of(&f.msg, role));
        let what = format!("{} ({} frames)", path.display(), log.frames.len());
        parity_verdict(&what, &parity(&mut stream, &mut window, recorded)?)?;
    }

    let s = cost(&mut stream, &samples, inputs.pool)?;
    let w = cost(&mut window, &samples, inputs.pool)?;
    println!(
        "  cost         streaming tick p50 {:.1} us, p99 {:.1} us, max {:.1} us; full window p50 {:.1} us ({} warm ticks, this machine)",
        percentile(&s.us, 0.5),
        percentile(&s.us, 0.99),
        percentile(&s.us, 1.0),
        percentile(&w.us, 0.5),
        s.us.len()
    );
    let system: u64 = s.system.iter().sum();
    println!(
        "  allocations  per streaming tick: {}..={} served by the pool of {} ([system] rt_pool_blocks, this model alone), {system} reached the system allocator",
        s.pooled.0,
        s.pooled.1,
        inputs.config.display()
    );
    if system > 0 {
        let classes: Vec<String> = s
            .system
            .iter()
            .enumerate()
            .filter(|(_, n)| **n > 0)
            .map(|(k, n)| match CLASS_SIZES.get(k) {
                Some(b) => format!("{n} of up to {b} B"),
                None => format!("{n} larger than {} B", CLASS_SIZES[CLASS_SIZES.len() - 1]),
            })
            .collect();
        return Err(Refusal(format!(
            "allocations: warm streaming ticks made {system} system allocations ({}) with the pool of {}; the 10 ms path must not allocate",
            classes.join(", "),
            inputs.config.display()
        )));
    }
    println!("ACCEPTED");
    Ok(())
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct StatsFile {
    mean: Vec<f32>,
    std: Vec<f32>,
}

#[allow(clippy::too_many_arguments)]
fn write_card(
    onnx_path: &Path,
    role: Role,
    stats: Option<&Path>,
    stats_from: Option<&Path>,
    lead_ms: f64,
    description: Option<String>,
    out: Option<PathBuf>,
    force: bool,
) -> anyhow::Result<()> {
    let out = out.unwrap_or_else(|| {
        let stem = onnx_path.file_stem().unwrap_or_default().to_string_lossy();
        onnx_path.with_file_name(format!("{stem}.card.toml"))
    });
    if out.exists() && !force {
        bail!("{} exists (--force to overwrite)", out.display());
    }
    let onnx =
        std::fs::read(onnx_path).with_context(|| format!("reading {}", onnx_path.display()))?;
    let dir = onnx_path.parent().unwrap_or(Path::new(""));
    let mut files = BTreeMap::new();
    for f in external_files(&onnx)? {
        let bytes = std::fs::read(dir.join(&f)).with_context(|| {
            format!(
                "reading {f}, which {} reads its weights from",
                onnx_path.display()
            )
        })?;
        files.insert(f, bytes);
    }
    let n = role.channels().len();
    let (mean, std) = match (stats, stats_from) {
        (Some(p), _) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            let s: StatsFile = serde_json::from_str(&text).with_context(|| {
                format!(
                    "{}: expected {{\"mean\": [...], \"std\": [...]}}",
                    p.display()
                )
            })?;
            (s.mean, s.std)
        }
        (None, Some(p)) => {
            let recs = dataset::read_parquet(p)?;
            let all: Vec<&dataset::Recording> = recs.iter().collect();
            let norm = Norm::fit(&all, &RoleSpec { role }.inputs());
            (norm.mean, norm.std)
        }
        (None, None) => bail!("give --stats or --stats-from"),
    };
    if mean.len() != n || std.len() != n {
        bail!(
            "the statistics have {} means and {} standard deviations; the {role} role has {n} input channels ({})",
            mean.len(),
            std.len(),
            role.channels().join(", ")
        );
    }
    let pred = match role {
        Role::Stance => Prediction::Lead {
            lead_s: lead_ms * 1e-3,
        },
        Role::Swing => prediction(Role::Swing),
    };
    let provenance = Provenance {
        description: description.unwrap_or_else(|| {
            format!(
                "card written by osl-model card for {}",
                onnx_path.file_name().unwrap_or_default().to_string_lossy()
            )
        }),
        ..Default::default()
    };
    let card = |rf| {
        ModelCard::for_role(
            role,
            &onnx,
            rf,
            mean.clone(),
            std.clone(),
            pred.clone(),
            provenance.clone(),
        )
        .with_external_data(files.iter().map(|(k, v)| (k.as_str(), &v[..])))
    };
    let req = |rf| Requirements {
        receptive_field: rf,
        ..Requirements::paper(role)
    };
    // The receptive field is measured on the graph (the card's field is only for the window).
    let mut probe = Model::from_parts(&onnx, files.clone(), card(1), &req(1), ExecMode::Streaming)?;
    let rf = probe
        .measured_receptive_field(4096)?
        .context("the graph's outputs still depend on the first sample after 4096 samples: not a finite-window TCN")?;
    let card = card(rf);
    // Refuse to write a card the pair does not load with.
    for mode in [ExecMode::Streaming, ExecMode::FullWindow] {
        Model::from_parts(&onnx, files.clone(), card.clone(), &req(rf), mode)?;
    }
    card.write(&out)?;
    println!(
        "wrote {}: {role}, receptive field {rf}{}",
        out.display(),
        if files.is_empty() {
            String::new()
        } else {
            format!(
                ", covering {}",
                files.keys().cloned().collect::<Vec<_>>().join(", ")
            )
        }
    );
    if rf != RUNTIME_RECEPTIVE_FIELD {
        println!(
            "note: the inference service requires a receptive field of {RUNTIME_RECEPTIVE_FIELD}; `osl-model check` refuses this one for deployment"
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use osl_model::{PAPER_FILTERS, PAPER_KERNEL, PAPER_LEVELS, TcnWeights, tcn_onnx_bytes};

    fn model(seed: u64, mode: ExecMode) -> Model {
        let w = TcnWeights::random(seed, 28, 2, PAPER_FILTERS, PAPER_KERNEL, PAPER_LEVELS);
        let bytes = tcn_onnx_bytes(&w).expect("valid weights");
        let card = ModelCard::for_role(
            Role::Stance,
            &bytes,
            187,
            vec![0.0; 28],
            vec![1.0; 28],
            Prediction::Lead { lead_s: 0.0 },
            Provenance::default(),
        );
        Model::from_bytes(&bytes, card, &Requirements::paper(Role::Stance), mode).expect("loads")
    }

    #[test]
    fn parity_passes_the_two_plans_of_one_network_and_refuses_two_networks() {
        let (mut stream, mut window) = (
            model(1, ExecMode::Streaming),
            model(1, ExecMode::FullWindow),
        );
        let samples = random_samples(stream.card(), 400);
        let p = parity(&mut stream, &mut window, samples.iter().cloned())
            .ok()
            .expect("runs");
        assert_eq!(p.compared, 400 - 186);
        assert!(parity_verdict("same network", &p).is_ok(), "{}", p.worst);
        // The negative control: another network's window.
        let mut other = model(2, ExecMode::FullWindow);
        let p = parity(&mut stream, &mut other, samples.iter().cloned())
            .ok()
            .expect("runs");
        let Err(Refusal(why)) = parity_verdict("two networks", &p) else {
            panic!(
                "two different networks passed the parity check ({})",
                p.worst
            );
        };
        assert!(why.starts_with("streaming:"), "{why}");
    }
}
