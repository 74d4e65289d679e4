//! One injection on a running stack (waiting for the phase, injecting, watching the recovery), and runs of several.

use std::path::Path;
use std::time::Duration;

use anyhow::bail;
use osl_config::RtConfig;
use rand::Rng;

use crate::catalogue::{CPU_HOG, Fault, GaitPhase, SUPERVISOR_GAP};
use crate::evaluation::{EvalParams, RunResult, evaluate, window_closed};
use crate::hog::CpuHog;
use crate::observer::Observer;
use crate::stack::{StackRun, SwapFiles, faults_config, infer_names, signal_node};

/// What one injection needs.
pub struct Harness<'a> {
    /// The running stack.
    pub stack: &'a mut StackRun,
    /// The observer on it.
    pub obs: &'a mut Observer,
    /// Evaluation parameters.
    pub params: EvalParams,
    /// Longest observation after an injection (the window normally closes two strides after
    /// the leg is back under the policy, [`window_closed`]).
    pub observe: Duration,
    /// Names of the inference processes by command channel (one, or two with a hot standby).
    pub infer_names: Vec<String>,
    /// Heel strikes under the policy that close the observation ([`window_closed`]; 0: a
    /// short one).
    pub window_strikes: u32,
    /// The model files [`Fault::ModelSwap`] replaces.
    pub swap: SwapFiles,
}

/// How long a restarted infer may take to load its models and answer again.
const RESTART_LIMIT: Duration = Duration::from_secs(20);
/// How long a [`Fault::ModelSwap`] is watched at least after the restarted infer answers: its
/// history fills and, with a standby, the channels' resync passes before a rule can see it.
const SWAP_OBSERVE: Duration = Duration::from_secs(8);

impl Harness<'_> {
    /// Injects `fault` at a random point of `phase` and judges the reaction. The stack must be
    /// ACTIVE and applying commands.
    pub fn inject(
        &mut self,
        fault: Fault,
        phase: GaitPhase,
        rng: &mut impl Rng,
    ) -> anyhow::Result<RunResult> {
        if !self.obs.wait_applied(30, Duration::from_secs(20)) {
            bail!("the stack is not applying policy commands before the injection");
        }
        // With a hot standby every injection meets a warm one (a restarted infer needs its
        // models' history, about 2 s): the matrix measures one configuration, not a mixture.
        if self.infer_names.len() > 1
            && !self.obs.until(Duration::from_secs(20), |l| {
                l.states.last().is_some_and(|s| s.standby_ok == 1)
            })
        {
            bail!("the hot standby never became warm before the injection");
        }
        // A fault of one channel meets channels in step: past the agreement's grace after the
        // standby's start (it starts within the first second; twice the grace is conservative).
        if matches!(fault, Fault::LiveOnly(..))
            && !self.obs.until(Duration::from_secs(30), |l| {
                l.traces
                    .last()
                    .is_some_and(|t| t.seq >= 2 * self.params.resync_cycles)
            })
        {
            bail!("the stack never ran past the channels' resync after its start");
        }
        if !self.obs.wait_phase(phase, rng, Duration::from_secs(10)) {
            bail!("the leg never reached {} while armed", phase.name());
        }
        let live = self
            .obs
            .log
            .states
            .last()
            .map_or(0, |s| usize::from(s.live_channel));
        let infer = self
            .infer_names
            .get(live)
            .map_or("osl-infer", String::as_str)
            .to_string();
        let t_f = osl_rt::now_ns();
        let prefix = self.stack.prefix.clone();
        match fault {
            Fault::Hook(k, _) => self
                .obs
                .inject(k, fault.hook_duration_ms(), fault.param())?,
            Fault::LiveOnly(k, _) => {
                self.obs
                    .inject_on(k, fault.hook_duration_ms(), fault.param(), live as u8 + 1)?
            }
            Fault::InferKill => {
                signal_node(&prefix, &infer, libc::SIGKILL)?;
            }
            Fault::InferHang => {
                signal_node(&prefix, &infer, libc::SIGSTOP)?;
            }
            Fault::HwioKill => {
                signal_node(&prefix, "osl-hwio", libc::SIGKILL)?;
            }
            Fault::SupervisorKill => {
                self.stack.kill_supervisor();
                self.obs.run_for(SUPERVISOR_GAP);
                self.stack.restart_supervisor()?;
            }
            Fault::CpuHog => {
                let hog = CpuHog::start();
                self.obs.run_for(CPU_HOG);
                drop(hog);
            }
            Fault::ModelSwap => self.swap_models(live)?,
            Fault::StaleState => {
                self.stack.kill_everything();
                self.obs.run_for(Duration::from_millis(100));
                self.stack.spawn_supervisor()?;
            }
        }
        let observe = self.observe;
        // The fault is over when its hook's duration ends (signals and load: once injected).
        let fault_end = match fault {
            Fault::Hook(..) | Fault::LiveOnly(..) => {
                t_f + u64::from(fault.hook_duration_ms()) * 1_000_000
            }
            _ => osl_rt::now_ns(),
        };
        let t0 = std::time::Instant::now();
        self.obs.until(observe, |l| {
            window_closed(l, t_f, fault_end, self.window_strikes)
        });
        // Faults that may cause no refusal at all (CPU hog) are watched for at least 500 ms, a
        // model swap until the restarted channel can be in step.
        let least = if fault == Fault::ModelSwap {
            SWAP_OBSERVE
        } else {
            Duration::from_millis(500)
        };
        if t0.elapsed() < least {
            self.obs.run_for(least - t0.elapsed());
        }
        let r = evaluate(&self.obs.log, t_f, fault, phase, self.params);
        if r.hook_acted == Some(false) {
            bail!(
                "the {} hook never acted: no marked command or frame reached hwio while it lasted",
                fault.name()
            );
        }
        Ok(r)
    }
}

impl Harness<'_> {
    /// [`Fault::ModelSwap`]: the model files replaced, then the standby's infer (or, without
    /// one, the live infer) killed, so that the supervisor's restart loads the swapped pair;
    /// the originals are put back once it answers again (it keeps what it loaded).
    fn swap_models(&mut self, live: usize) -> anyhow::Result<()> {
        let standby = self.infer_names.len() > 1;
        let victim = if standby { 1 - live.min(1) } else { live };
        let name = self
            .infer_names
            .get(victim)
            .cloned()
            .unwrap_or_else(|| "osl-infer".into());
        self.swap.swap()?;
        let killed = signal_node(&self.stack.prefix, &name, libc::SIGKILL);
        let back = killed.is_ok()
            && if standby {
                // The standby leaves `standby_ok`, then comes back warm.
                let mut gone = false;
                self.obs.until(RESTART_LIMIT, |l| {
                    let ok = l.states.last().is_some_and(|s| s.standby_ok == 1);
                    gone |= !ok;
                    gone && ok
                })
            } else {
                self.obs.wait_applied(30, RESTART_LIMIT)
            };
        self.swap.restore()?;
        killed?;
        if !back {
            bail!("{name} did not answer again within {RESTART_LIMIT:?} after its restart");
        }
        Ok(())
    }
}

/// Runs `cases` one after the other on one fresh stack of `config` (hooks enabled in a derived
/// copy) on `prefix`, each observed a short while after the recovery; the system tests' entry
/// point.
pub fn run_cases(
    supervisor: &Path,
    config: &Path,
    prefix: &str,
    cases: &[(Fault, GaitPhase)],
    seed: u64,
) -> anyhow::Result<Vec<RunResult>> {
    use rand::SeedableRng;
    let dir = tempfile::tempdir()?;
    let cfg_path = faults_config(config, dir.path())?;
    let cfg = RtConfig::load(&cfg_path)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut stack = StackRun::start(supervisor, &cfg_path, prefix)?;
    let mut obs = Observer::open(prefix)?;
    let mut h = Harness {
        stack: &mut stack,
        obs: &mut obs,
        params: EvalParams::of(&cfg),
        observe: Duration::from_secs(4),
        infer_names: infer_names(&cfg),
        window_strikes: 0,
        swap: SwapFiles::of(config, &cfg),
    };
    let mut out = Vec::new();
    for (f, p) in cases {
        out.push(h.inject(*f, *p, &mut rng)?);
    }
    drop(obs);
    stack.stop();
    Ok(out)
}
