//! The real-time check: one condition run by `osl-supervisor` (a subprocess) beside in-process.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use osl_msgs::Mode;
use osl_sim::protocol::Condition;
use serde::Serialize;

use crate::protocol::Trial;

/// The `osl-supervisor` beside this executable, which the real-time check runs; an error saying
/// how to build it when it is not there (checked before the protocol starts, so that two minutes
/// of simulation are not lost to it).
pub fn supervisor_exe() -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let sup = exe
        .parent()
        .context("executable directory")?
        .join("osl-supervisor");
    anyhow::ensure!(
        sup.exists(),
        "{} not found: the real-time check runs the stack's own binaries. Build them with \
         `cargo build --release --workspace --all-targets`, or pass --no-realtime-check",
        sup.display()
    );
    Ok(sup)
}

/// The real-time multi-process run of one condition next to the in-process run.
#[derive(Debug, Clone, Serialize)]
pub struct RtCheck {
    /// Participant.
    pub participant: String,
    /// Condition.
    pub condition: String,
    /// Completed strides per mode in-process.
    pub offline_strides: BTreeMap<String, u64>,
    /// Completed strides per mode in the real-time run.
    pub realtime_strides: BTreeMap<String, u64>,
    /// Falls in-process / in real time.
    pub falls: [u64; 2],
    /// Deadline misses of the real-time run.
    pub deadline_misses: u64,
    /// Gate safe entries of the real-time run.
    pub safe_entries: u64,
}

/// Runs `condition` with `participant` as a real-time multi-process run (`osl-supervisor` next
/// to this executable, a unique iceoryx2 prefix, logger recording into `work`), and returns the
/// run summary.
pub fn realtime_run(
    config_file: &Path,
    participant: &osl_sim::protocol::Participant,
    condition: Condition,
    work: &Path,
) -> anyhow::Result<serde_json::Value> {
    let text = std::fs::read_to_string(config_file)
        .with_context(|| format!("reading {}", config_file.display()))?;
    let mut doc: toml::Table =
        toml::from_str(&text).with_context(|| format!("parsing {}", config_file.display()))?;
    let base = config_file.parent().unwrap_or(Path::new("."));
    let base = std::fs::canonicalize(base).unwrap_or(base.to_path_buf());
    let set = |doc: &mut toml::Table, table: &str, key: &str, v: toml::Value| {
        if let Some(toml::Value::Table(t)) = doc.get_mut(table) {
            t.insert(key.to_string(), v);
        }
    };
    if let Some(toml::Value::Table(models)) = doc.get_mut("models") {
        for key in ["stance_onnx", "stance_card", "swing_onnx", "swing_card"] {
            if let Some(toml::Value::String(p)) = models.get(key).cloned() {
                let abs = base.join(p);
                models.insert(key.into(), toml::Value::String(abs.display().to_string()));
            }
        }
    }
    let s = &participant.subject;
    set(&mut doc, "system", "policy", "tcn".into());
    set(
        &mut doc,
        "user",
        "body_mass_kg",
        f64::from(s.mass_kg).into(),
    );
    set(&mut doc, "user", "height_m", f64::from(s.height_m).into());
    set(&mut doc, "sim", "participant", participant.name.into());
    set(&mut doc, "sim", "condition", condition.name().into());
    std::fs::create_dir_all(work)?;
    let cfg_path = work.join("rt-check.toml");
    std::fs::write(&cfg_path, toml::to_string(&doc)?)?;
    let sup = supervisor_exe()?;
    let summary = work.join("rt-check.json");
    let prefix = format!("paper{}", std::process::id());
    let status = std::process::Command::new(&sup)
        .arg("--config")
        .arg(&cfg_path)
        .arg("--duration")
        .arg(format!("{}s", condition.duration_s().ceil()))
        .arg("--prefix")
        .arg(&prefix)
        .arg("--log-dir")
        .arg(work.join("logs"))
        .arg("--summary-json")
        .arg(&summary)
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(work.join("rt-check.log"))?)
        .status()
        .with_context(|| format!("running {}", sup.display()))?;
    let text = std::fs::read_to_string(&summary)
        .with_context(|| format!("osl-supervisor ({status}) wrote no summary"))?;
    Ok(serde_json::from_str(&text)?)
}

/// Runs condition `c` with participant `p` through [`realtime_run`] (in a scratch directory under
/// `out`, removed afterwards) and puts its counts beside those of the same trial in `deployed`.
pub(super) fn realtime_check(
    config_file: &Path,
    out: &Path,
    p: &osl_sim::protocol::Participant,
    c: Condition,
    deployed: &[Trial],
    progress: &dyn Fn(&str, usize, usize),
) -> anyhow::Result<RtCheck> {
    progress("real-time check", 0, 1);
    let work = out.join(".rt-check");
    let j = realtime_run(config_file, p, c, &work)?;
    let _ = std::fs::remove_dir_all(&work);
    progress("real-time check", 1, 1);
    let off = deployed
        .iter()
        .find(|t| t.walker.name == p.name && t.condition == c)
        .context("the in-process trial of the real-time check")?;
    let offline_strides = Mode::WALKING
        .iter()
        .map(|m| {
            (
                m.abbrev().to_string(),
                u64::from(off.run.stats.strides[*m as usize]),
            )
        })
        .collect();
    let realtime_strides = j["strides"]
        .as_object()
        .map(|m| {
            m.iter()
                .map(|(k, v)| (k.clone(), v.as_u64().unwrap_or(0)))
                .collect()
        })
        .unwrap_or_default();
    Ok(RtCheck {
        participant: p.name.to_string(),
        condition: c.name(),
        offline_strides,
        realtime_strides,
        falls: [
            u64::from(off.run.stats.falls),
            j["falls"].as_u64().unwrap_or(0),
        ],
        deadline_misses: j["deadline_misses"].as_u64().unwrap_or(0),
        safe_entries: j["safe_entries"].as_u64().unwrap_or(0),
    })
}
