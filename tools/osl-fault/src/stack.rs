//! Starting, signalling and stopping an osl-rt stack (its supervisor and the nodes it runs).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use osl_config::RtConfig;

/// Writes `config` with `[faults] enabled = true` into `dir` and returns its path; refuses a
/// hardware configuration (the loader does).
pub fn faults_config(config: &Path, dir: &Path) -> anyhow::Result<PathBuf> {
    let mut cfg = RtConfig::load(config)?;
    cfg.faults.enabled = true;
    let abs = std::fs::canonicalize(config).unwrap_or_else(|_| config.to_path_buf());
    cfg.models.anchor(&abs);
    if let Some(t) = &mut cfg.bridge.token_file {
        *t = osl_config::ModelsCfg::resolve(&abs, t);
    }
    if let Some(e) = &mut cfg.envelope {
        e.file = osl_config::ModelsCfg::resolve(&abs, &e.file);
    }
    // The stack's own copy of the models, so that `model_swap` can replace them on disk.
    let models = dir.join("models");
    std::fs::create_dir_all(&models).with_context(|| format!("creating {}", models.display()))?;
    for p in [
        &mut cfg.models.stance_onnx,
        &mut cfg.models.stance_card,
        &mut cfg.models.swing_onnx,
        &mut cfg.models.swing_card,
    ] {
        // A policy without networks may name no files that exist.
        if !p.exists() {
            continue;
        }
        let name = p
            .file_name()
            .context("a [models] path without a file name")?;
        let to = models.join(name);
        std::fs::copy(&*p, &to)
            .with_context(|| format!("copying {} to {}", p.display(), to.display()))?;
        *p = to;
    }
    let text = toml::to_string(&cfg).context("writing the fault-injection config")?;
    let p = dir.join("faults.toml");
    std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
    RtConfig::load(&p).with_context(|| {
        format!(
            "{} cannot run with fault hooks (they are only for the simulator)",
            config.display()
        )
    })?;
    Ok(p)
}

/// A supervisor (and so a stack) started by the harness. Dropping it kills whatever of the stack
/// still runs.
pub struct StackRun {
    exe: PathBuf,
    config: PathBuf,
    /// Crate-visible: the harness signals nodes of this prefix.
    pub(crate) prefix: String,
    sup: Option<Child>,
}

impl StackRun {
    /// Starts `osl-supervisor` (`exe`) with `config` on `prefix`, output discarded.
    pub fn start(exe: &Path, config: &Path, prefix: &str) -> anyhow::Result<StackRun> {
        let mut s = StackRun {
            exe: exe.to_path_buf(),
            config: config.to_path_buf(),
            prefix: prefix.to_string(),
            sup: None,
        };
        s.spawn_supervisor()?;
        Ok(s)
    }

    /// Crate-visible: [`crate::Fault::StaleState`] starts a supervisor after killing everything.
    pub(crate) fn spawn_supervisor(&mut self) -> anyhow::Result<()> {
        let child = Command::new(&self.exe)
            .arg("--config")
            .arg(&self.config)
            .arg("--prefix")
            .arg(&self.prefix)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .with_context(|| format!("starting {}", self.exe.display()))?;
        self.sup = Some(child);
        Ok(())
    }

    /// The supervisor's pid.
    pub fn supervisor_pid(&self) -> Option<u32> {
        self.sup.as_ref().map(Child::id)
    }

    /// SIGKILLs the supervisor (and reaps it).
    pub fn kill_supervisor(&mut self) {
        if let Some(mut c) = self.sup.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Starts a new supervisor on the same prefix (after [`StackRun::kill_supervisor`]).
    pub fn restart_supervisor(&mut self) -> anyhow::Result<()> {
        self.kill_supervisor();
        self.spawn_supervisor()
    }

    /// SIGKILLs every process of the stack at once (supervisor first).
    pub fn kill_everything(&mut self) {
        let pids = stack_pids(&self.prefix);
        self.kill_supervisor();
        for p in pids {
            // SAFETY: plain kill on pids the bus reports as nodes of our private stack.
            unsafe { libc::kill(p, libc::SIGKILL) };
        }
    }

    /// Stops the stack the normal way (SIGTERM to the supervisor) and waits for it.
    pub fn stop(mut self) -> Option<std::process::ExitStatus> {
        let mut c = self.sup.take()?;
        // SAFETY: kill on our own, unreaped child.
        unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGTERM) };
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(20) {
            if let Ok(Some(st)) = c.try_wait() {
                return Some(st);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = c.kill();
        c.wait().ok()
    }
}

impl Drop for StackRun {
    fn drop(&mut self) {
        if self.sup.is_some() || !stack_pids(&self.prefix).is_empty() {
            self.kill_everything();
        }
    }
}

/// Pids of the live nodes of `prefix`, without this process.
pub fn stack_pids(prefix: &str) -> Vec<i32> {
    let me = std::process::id() as i32;
    osl_ipc::list_alive(prefix)
        .map(|v| v.into_iter().map(|n| n.pid).filter(|p| *p != me).collect())
        .unwrap_or_default()
}

/// Sends `sig` to the process whose node is called `name` on `prefix`; returns its pid.
pub fn signal_node(prefix: &str, name: &str, sig: libc::c_int) -> anyhow::Result<i32> {
    let nodes = osl_ipc::list_alive(prefix)?;
    let Some(n) = nodes.iter().find(|n| n.name == name) else {
        bail!("no live {name} on prefix {prefix:?}");
    };
    // SAFETY: kill on a pid the bus reports as a live node of the stack.
    if unsafe { libc::kill(n.pid, sig) } != 0 {
        bail!("signal {sig} to {name} (pid {}) failed", n.pid);
    }
    Ok(n.pid)
}

/// What [`crate::Fault::ModelSwap`] copies over what on a stack: the swapped-in pair
/// ([`crate::catalogue::SWAP_MODELS`], beside the original config) and the stack's own copies
/// of its models ([`faults_config`]).
#[derive(Debug, Clone)]
pub struct SwapFiles {
    /// (from, to) for the stance ONNX and card, then the swing ONNX and card.
    pub pairs: Vec<(PathBuf, PathBuf)>,
}

impl SwapFiles {
    /// For the stack of `cfg` (a [`faults_config`] copy) made from the config file `config`.
    pub fn of(config: &Path, cfg: &RtConfig) -> SwapFiles {
        let from = config
            .parent()
            .unwrap_or(Path::new("."))
            .join(crate::catalogue::SWAP_MODELS);
        let m = &cfg.models;
        let pairs = [
            ("stance.onnx", &m.stance_onnx),
            ("stance.card.toml", &m.stance_card),
            ("swing.onnx", &m.swing_onnx),
            ("swing.card.toml", &m.swing_card),
        ]
        .into_iter()
        .map(|(name, to)| (from.join(name), to.clone()))
        .collect();
        SwapFiles { pairs }
    }

    /// Replaces the stack's model files, keeping each original beside it (`.orig`).
    pub fn swap(&self) -> anyhow::Result<()> {
        for (from, to) in &self.pairs {
            let keep = to.with_extension("orig");
            std::fs::copy(to, &keep).with_context(|| format!("keeping {}", to.display()))?;
            std::fs::copy(from, to)
                .with_context(|| format!("copying {} to {}", from.display(), to.display()))?;
        }
        Ok(())
    }

    /// Puts the originals back.
    pub fn restore(&self) -> anyhow::Result<()> {
        for (_, to) in &self.pairs {
            let keep = to.with_extension("orig");
            std::fs::rename(&keep, to).with_context(|| format!("restoring {}", to.display()))?;
        }
        Ok(())
    }
}

/// The inference processes' names by command channel.
pub fn infer_names(cfg: &RtConfig) -> Vec<String> {
    cfg.infer_processes()
        .iter()
        .map(|p| p.name.clone())
        .collect()
}
