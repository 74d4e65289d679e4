//! In-process twin runs: what a hook fault did to the leg, measured against the same walk with
//! the fault off. Two copies of the leg's own control cycle (`osl-loop`: osl-cycle's cycle on
//! the simulated leg, the shipped policy called in-process, the supervisor's miss latch and
//! re-arm rule from `osl_cycle::rearm`) walk the same circuit from the same seed; they are
//! bit-identical until the injection, and the faulted one gets the very corruption the
//! services' hooks apply (`osl_faults`). Everything that then differs is the fault's doing:
//!
//! * **affected cycles**: cycles whose torque at the joints differs from the clean twin's by
//!   more than [`TwinParams::tol_nm`], from the injection to the end of the window;
//! * **the window**: from the injection until two strides have been completed after the fault
//!   ended and the leg was back under the policy (the last refusal past, the supervisor ACTIVE
//!   again), or [`TwinParams::limit_s`] (then not recovered). A fall 600 ms after a re-arm is in it;
//! * **consequences** in the window: falls by kind, and completed strides that do not walk well
//!   by the gait judge, for the faulted run and for the clean twin over the same cycles.
//!
//! The real stack (processes, transport, timing) is what [`crate::evaluate`] judges; this is
//! the gait's side, where determinism lets a fault be compared with its absence.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::path::Path;
use std::rc::Rc;

use anyhow::Context;
use osl_backends::SimBackend;
use osl_config::{Policy, RtConfig};
use osl_cycle::Backend;
use osl_cycle::rearm::{MissLatch, Rearm, acceptable, latch_counts};
use osl_faults::{CommandCtx, CommandFault, FrameFaults};
use osl_loop::ClosedLoop;
use osl_msgs::{
    ActuatorCommand, CycleTrace, Estimate, FaultKind, JointCommand, SensorFrame, ServiceKind,
    verdict,
};
use osl_policy::ControlPolicy;
use osl_sim::{Bands, Scorecard, Simulator};
use rand::Rng;
use serde::Serialize;

use crate::catalogue::{Fault, GaitPhase, SWAP_MODELS};
use crate::matrix::{Stat, by_rule};

/// Parameters of a twin run.
#[derive(Debug, Clone, Copy)]
pub struct TwinParams {
    /// Torque difference at either joint above which a cycle counts as affected, Nm.
    pub tol_nm: f32,
    /// Longest observation after the injection, s.
    pub limit_s: f64,
    /// Completed strides under the policy after the fault that end the window.
    pub strides_after: u32,
    /// The pair [`Fault::ModelSwap`] swaps in, relative to the config file's directory.
    pub swap_models: &'static str,
}

impl Default for TwinParams {
    fn default() -> Self {
        TwinParams {
            // Well above the encoder quantisation's effect on an impedance torque, well below
            // the 0.3 Nm/kg bias of the smallest in-range fault.
            tol_nm: 1.0,
            limit_s: 10.0,
            strides_after: 2,
            swap_models: SWAP_MODELS,
        }
    }
}

/// What a fault did to the leg, against its clean twin.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TwinResult {
    /// Fault name.
    pub fault: &'static str,
    /// Phase of injection.
    pub phase: GaitPhase,
    /// Simulated time of the injection, s.
    pub inject_t_s: f64,
    /// Cycles whose joint torque differs from the clean twin's by more than the tolerance.
    pub affected_cycles: u32,
    /// Cycles the gate refused the policy (sensor check or command rules) in the window.
    pub refused_cycles: u32,
    /// The first refusal's verdict (`osl_msgs::verdict::NAMES`), if any: the rule that saw it.
    pub detected_by: Option<&'static str>,
    /// Injection → first refusal, ms.
    pub detect_ms: Option<f64>,
    /// The supervisor's latch went to SAFE.
    pub supervisor_safe: bool,
    /// Injection → the supervisor's re-arm after its last SAFE, ms.
    pub rearm_ms: Option<f64>,
    /// The window closed on its strides (false: it ran into the time limit).
    pub recovered: bool,
    /// Length of the window, s.
    pub window_s: f64,
    /// Falls of the faulted run in the window.
    pub falls: u32,
    /// Of them, buckles.
    pub buckles: u32,
    /// Of them, trips and missed steps.
    pub trips: u32,
    /// Falls of the clean twin over the same cycles.
    pub twin_falls: u32,
    /// Strides the faulted run completed in the window.
    pub strides: u32,
    /// Of them, strides that do not walk well (falls included).
    pub strides_failing: u32,
    /// Strides of the clean twin in the window that do not walk well.
    pub twin_strides_failing: u32,
}

/// Whether a hook fault has an in-process twin: it corrupts content (a command or a frame).
/// Timing and sequence faults (late, wrong seq) are about the transport, and `hw_fault` about
/// the supervisor's reaction to a report; the real stack alone judges those.
/// A model swap is content too: another pair's commands.
pub fn has_twin(fault: Fault) -> bool {
    fault == Fault::ModelSwap
        || matches!(fault, Fault::Hook(k, _) if !matches!(
            k,
            FaultKind::Late | FaultKind::WrongSeq | FaultKind::HwFault | FaultKind::Clear
        ))
}

/// The policy of `cfg` with the networks in `dir` (relative to the config file's directory)
/// instead of `[models]`' (the rest of the config, the law's parameters included, unchanged).
fn swapped_policy(
    cfg: &RtConfig,
    cfg_path: &Path,
    dir: &str,
) -> anyhow::Result<Box<dyn ControlPolicy>> {
    let mut alt = cfg.clone();
    let dir = Path::new(dir);
    alt.models.stance_onnx = dir.join("stance.onnx");
    alt.models.stance_card = dir.join("stance.card.toml");
    alt.models.swing_onnx = dir.join("swing.onnx");
    alt.models.swing_card = dir.join("swing.card.toml");
    osl_policy::make_policy(&alt, cfg_path, Policy::Tcn)
        .with_context(|| format!("loading the model_swap fault's pair from {}", dir.display()))
}

/// The switch between the driver and the wrappers of one twin.
#[derive(Default)]
struct Switch {
    cmd: Option<CommandFault>,
    frames: FrameFaults,
    /// This cycle's command misses its deadline (the policy computes it, hwio never sees it).
    miss: bool,
    /// The swapped pair's commands go out instead of the policy's ([`Fault::ModelSwap`]).
    swapped: bool,
}

/// The simulated leg with osl-hwio's frame corruption between its sensors and the cycle.
struct FaultyLeg {
    inner: SimBackend,
    sw: Rc<RefCell<Switch>>,
    mass_kg: f32,
}

impl Backend for FaultyLeg {
    fn sense(&mut self, frame: &mut SensorFrame) {
        self.inner.sense(frame);
        self.sw.borrow_mut().frames.apply(frame, self.mass_kg);
    }

    fn actuate(&mut self, knee: &JointCommand, ankle: &JointCommand, dt_s: f32) {
        self.inner.actuate(knee, ankle, dt_s);
    }

    fn report(&self) -> serde_json::Value {
        self.inner.report()
    }

    fn is_simulated(&self) -> bool {
        true
    }
}

/// The policy with osl-infer's command corruption after it.
struct FaultyPolicy {
    inner: Box<dyn ControlPolicy>,
    /// Another pair stepped on the same frames, so that it is warm when it is swapped in.
    alt: Option<Box<dyn ControlPolicy>>,
    sw: Rc<RefCell<Switch>>,
    ctx: CommandCtx,
}

impl ControlPolicy for FaultyPolicy {
    fn step(&mut self, frame: &SensorFrame, cmd: &mut ActuatorCommand, est: &mut Estimate) -> bool {
        let shift = self
            .sw
            .borrow()
            .cmd
            .as_ref()
            .map_or(0, |f| f.horizon_shift_steps(&self.ctx));
        self.inner.set_horizon_shift(shift);
        let mut ok = self.inner.step(frame, cmd, est);
        if let Some(alt) = self.alt.as_mut() {
            let (mut c, mut e) = (*cmd, *est);
            let alt_ok = alt.step(frame, &mut c, &mut e);
            if self.sw.borrow().swapped {
                (*cmd, *est, ok) = (c, e, alt_ok);
            }
        }
        let mut sw = self.sw.borrow_mut();
        if let Some(f) = sw.cmd.as_mut() {
            f.apply(cmd, &self.ctx);
        }
        ok && !sw.miss
    }

    fn warmup_frames(&self) -> u64 {
        self.inner.warmup_frames()
    }
}

/// One twin: the loop, its switch and the supervisor's latch and re-arm rule.
pub(crate) struct Twin {
    lp: ClosedLoop<FaultyLeg>,
    sw: Rc<RefCell<Switch>>,
    latch: MissLatch,
    rearm: Rearm,
    pub(crate) safe: bool,
    period_ns: u64,
}

/// One cycle of a twin as the evaluation sees it.
pub(crate) struct Step {
    pub(crate) trace: CycleTrace,
    pub(crate) latched: bool,
    pub(crate) rearmed: bool,
}

impl Twin {
    /// A twin under `policy`; with `alt`, another pair steps beside it, ready to be swapped in.
    pub(crate) fn new(
        cfg: &RtConfig,
        cfg_path: &Path,
        policy: Policy,
        alt: Option<Box<dyn ControlPolicy>>,
    ) -> anyhow::Result<Twin> {
        let sw = Rc::new(RefCell::new(Switch::default()));
        let mass_kg = cfg.user.body_mass_kg as f32;
        let policy = FaultyPolicy {
            inner: osl_policy::make_policy(cfg, cfg_path, policy)?,
            alt,
            sw: sw.clone(),
            ctx: CommandCtx {
                knee_torque_limit_nm: cfg.limits.knee.torque_nm as f32,
                mass_kg,
                period_s: cfg.period_ns() as f32 * 1e-9,
            },
        };
        let leg = FaultyLeg {
            inner: SimBackend::from_config(cfg)?,
            sw: sw.clone(),
            mass_kg,
        };
        Ok(Twin {
            lp: ClosedLoop::new(cfg, leg, Box::new(policy), None),
            sw,
            latch: MissLatch::new(&cfg.supervisor),
            rearm: Rearm::from_config(cfg),
            safe: false,
            period_ns: cfg.period_ns(),
        })
    }

    pub(crate) fn sim(&self) -> &Simulator {
        self.lp.backend().inner.simulator()
    }

    /// One cycle, with the supervisor's SAFE latch and re-arm fed the trace hwio would publish.
    pub(crate) fn step(&mut self) -> Step {
        let seq = self.lp.next_seq();
        self.lp.set_armed(!self.safe);
        let d = self.lp.decide();
        let t = seq * self.period_ns;
        let trace = d.trace(self.lp.frame(), t, 0, false);
        let mut latched = false;
        if !self.safe && self.latch.feed(t, latch_counts(&trace)) {
            self.safe = true;
            latched = true;
            self.latch.reset();
            self.rearm.reset();
        }
        self.rearm.feed(&trace);
        let rearmed = self.safe && self.rearm.ready(true);
        if rearmed {
            self.safe = false;
        }
        Step {
            trace,
            latched,
            rearmed,
        }
    }

    fn start(&self, fault: Fault) {
        let mut sw = self.sw.borrow_mut();
        if fault == Fault::ModelSwap {
            sw.swapped = true;
        }
        let Fault::Hook(kind, _) = fault else { return };
        if kind.target() == ServiceKind::Hwio {
            sw.frames.start(kind, fault.param());
        } else {
            sw.cmd = Some(CommandFault::new(kind, fault.param()));
        }
    }

    /// Ends a hook fault (a swapped pair stays: nothing undoes a file swap).
    fn stop(&self) {
        let mut sw = self.sw.borrow_mut();
        sw.cmd = None;
        sw.frames.clear();
    }

    /// Whether the next cycle's command misses its deadline.
    pub(crate) fn set_miss(&self, miss: bool) {
        self.sw.borrow_mut().miss = miss;
    }
}

pub(crate) fn completed(sc: &Scorecard) -> u32 {
    sc.per_mode.iter().map(|m| m.strides).sum()
}

/// A stride that just completed (if any): whether it failed the judge, and when it started (s).
pub(crate) fn stride_done(sim: &Simulator, seen: &mut u32, bands: &Bands) -> Option<(bool, f64)> {
    let n = completed(sim.scorecard());
    if n == *seen {
        return None;
    }
    *seen = n;
    sim.last_stride_score()
        .map(|s| (!s.walks_well(bands), s.t_start_s))
}

/// The moment of injection: after `warmup_s`, the next cycle the leg is in `phase` (the
/// simulator's truth) and armed, plus 0–15 cycles drawn from `rng`.
fn inject_point(rng: &mut impl Rng) -> u64 {
    rng.random_range(0..=15)
}

/// One twin run of `fault` in `phase` under `policy`, injected after `warmup_s` of the circuit
/// of `cfg` (a deployment config with the simulated leg; `cfg_path` for its models).
#[allow(clippy::too_many_arguments)]
pub fn twin_run(
    cfg: &RtConfig,
    cfg_path: &Path,
    policy: Policy,
    fault: Fault,
    phase: GaitPhase,
    warmup_s: f64,
    rng: &mut impl Rng,
    p: TwinParams,
) -> anyhow::Result<TwinResult> {
    anyhow::ensure!(has_twin(fault), "{} has no in-process twin", fault.name());
    let alt = if fault == Fault::ModelSwap {
        anyhow::ensure!(
            policy == Policy::Tcn,
            "model_swap needs the tcn policy (the {} policy has no model files)",
            policy.as_str()
        );
        Some(swapped_policy(cfg, cfg_path, p.swap_models)?)
    } else {
        None
    };
    let mut a = Twin::new(cfg, cfg_path, policy, alt)?;
    let mut b = Twin::new(cfg, cfg_path, policy, None)?;
    let period_s = cfg.period_ns() as f64 * 1e-9;
    let warm = (warmup_s / period_s) as u64;
    let offset = inject_point(rng);
    let want_stance = phase == GaitPhase::Stance;
    let (mut k, mut in_phase) = (0u64, None::<u64>);
    // Walk both until the injection point; they are the same walk.
    loop {
        let (sa, sb) = (a.step(), b.step());
        anyhow::ensure!(
            sa.trace.tau_nm == sb.trace.tau_nm,
            "the twins differ before the injection (cycle {k}): the loop is not deterministic"
        );
        k += 1;
        let stance = a.lp.frame().truth.stance == 1;
        if k >= warm && in_phase.is_none() && stance == want_stance && !a.safe {
            in_phase = Some(k);
        }
        if in_phase.is_some_and(|s| k >= s + offset) {
            break;
        }
        anyhow::ensure!(
            (k as f64) * period_s < warmup_s + 30.0,
            "the leg never reached {} while armed",
            phase.name()
        );
    }
    let inject_t_s = a.sim().time_s();
    let fault_cycles = u64::from(fault.hook_duration_ms()) * 1_000_000 / cfg.period_ns();
    let limit = (p.limit_s / period_s) as u64;
    let bands = a.sim().scorecard().bands;
    let (fa0, fb0) = (a.sim().stats(), b.sim().stats());
    let (mut seen_a, mut seen_b) = (
        completed(a.sim().scorecard()),
        completed(b.sim().scorecard()),
    );
    let mut r = TwinResult {
        fault: fault.name(),
        phase,
        inject_t_s,
        affected_cycles: 0,
        refused_cycles: 0,
        detected_by: None,
        detect_ms: None,
        supervisor_safe: false,
        rearm_ms: None,
        recovered: false,
        window_s: 0.0,
        falls: 0,
        buckles: 0,
        trips: 0,
        twin_falls: 0,
        strides: 0,
        strides_failing: 0,
        twin_strides_failing: 0,
    };
    a.start(fault);
    let (mut after, mut back_t) = (0u32, None::<f64>);
    let mut i = 0u64;
    while i < limit {
        if i == fault_cycles {
            a.stop();
        }
        let (sa, sb) = (a.step(), b.step());
        i += 1;
        let d = (0..2).map(|j| (sa.trace.tau_nm[j] - sb.trace.tau_nm[j]).abs());
        // A NaN difference (a torque that is not a number) is a difference.
        if d.into_iter().any(|x| x.is_nan() || x > p.tol_nm) {
            r.affected_cycles += 1;
        }
        let refused = sa.trace.armed == 1 && !acceptable(sa.trace.verdict);
        if refused {
            r.refused_cycles += 1;
            if r.detected_by.is_none() {
                r.detected_by = verdict::NAMES.get(usize::from(sa.trace.verdict)).copied();
                r.detect_ms = Some((i as f64 * period_s * 1e5).round() / 100.0);
            }
        }
        r.supervisor_safe |= sa.latched;
        if sa.rearmed {
            r.rearm_ms = Some((i as f64 * period_s * 1e5).round() / 100.0);
        }
        // Back under the policy: the fault over, the supervisor ACTIVE, the command applied.
        let under_policy = i > fault_cycles && !a.safe && !refused;
        if !under_policy {
            back_t = None;
            after = 0;
        } else if back_t.is_none() {
            back_t = Some(a.sim().time_s());
        }
        if let Some((failed, t_start)) = stride_done(a.sim(), &mut seen_a, &bands) {
            r.strides += 1;
            r.strides_failing += u32::from(failed);
            // Only strides begun under the policy again close the window.
            if back_t.is_some_and(|b| t_start >= b) {
                after += 1;
            }
        }
        if let Some((failed, _)) = stride_done(b.sim(), &mut seen_b, &bands) {
            r.twin_strides_failing += u32::from(failed);
        }
        if after >= p.strides_after {
            r.recovered = true;
            break;
        }
    }
    let (fa, fb) = (a.sim().stats(), b.sim().stats());
    r.window_s = (i as f64 * period_s * 100.0).round() / 100.0;
    r.falls = fa.falls - fa0.falls;
    r.buckles = fa.buckles - fa0.buckles;
    r.trips = (fa.trips + fa.missed_steps) - (fa0.trips + fa0.missed_steps);
    r.twin_falls = fb.falls - fb0.falls;
    Ok(r)
}

/// A fault in one phase over its twin runs.
#[derive(Debug, Clone, Serialize)]
pub struct GaitRow {
    /// Policy of the twins.
    pub policy: &'static str,
    /// Fault name.
    pub fault: &'static str,
    /// Phase.
    pub phase: GaitPhase,
    /// Twin runs.
    pub runs: usize,
    /// Runs in which a rule refused something, by the first rule that did.
    pub detected_by: BTreeMap<&'static str, usize>,
    /// Runs with at least one affected cycle.
    pub affected_runs: usize,
    /// Affected cycles per run.
    pub affected_cycles: Stat,
    /// Falls of the faulted runs in their windows, all runs.
    pub falls: u32,
    /// Of them, trips and missed steps.
    pub trips: u32,
    /// Falls of the clean twins over the same cycles.
    pub twin_falls: u32,
    /// Strides completed in the windows.
    pub strides: u32,
    /// Of them, strides that do not walk well.
    pub strides_failing: u32,
    /// The clean twins' strides that do not walk well over the same cycles.
    pub twin_strides_failing: u32,
    /// Runs whose window closed on two strides under the policy.
    pub recovered: usize,
    /// Window length, s.
    pub window_s: Stat,
}

impl GaitRow {
    /// Aggregates `runs` (all of one fault and phase).
    pub fn of(policy: Policy, fault: Fault, phase: GaitPhase, runs: &[TwinResult]) -> GaitRow {
        let mut detected_by = BTreeMap::new();
        for r in runs {
            if let Some(d) = r.detected_by {
                *detected_by.entry(d).or_insert(0) += 1;
            }
        }
        let sum = |f: fn(&TwinResult) -> u32| runs.iter().map(f).sum::<u32>();
        GaitRow {
            policy: policy.as_str(),
            fault: fault.name(),
            phase,
            runs: runs.len(),
            detected_by,
            affected_runs: runs.iter().filter(|r| r.affected_cycles > 0).count(),
            affected_cycles: Stat::of(
                &runs
                    .iter()
                    .map(|r| f64::from(r.affected_cycles))
                    .collect::<Vec<_>>(),
            ),
            falls: sum(|r| r.falls),
            trips: sum(|r| r.trips),
            twin_falls: sum(|r| r.twin_falls),
            strides: sum(|r| r.strides),
            strides_failing: sum(|r| r.strides_failing),
            twin_strides_failing: sum(|r| r.twin_strides_failing),
            recovered: runs.iter().filter(|r| r.recovered).count(),
            window_s: Stat::of(&runs.iter().map(|r| r.window_s).collect::<Vec<_>>()),
        }
    }

    /// Runs in which a rule refused something.
    pub fn detected(&self) -> usize {
        self.detected_by.values().sum()
    }

    /// The fault cost the gait something its clean twin did not lose: more falls, or more
    /// strides that do not walk well.
    pub fn harmed(&self) -> bool {
        self.falls > self.twin_falls || self.strides_failing > self.twin_strides_failing
    }
}

/// Twin runs of every fault of `faults` that has one, in each of `phases`, `runs` each, on the
/// circuit of the config at `cfg_path` under `policy` (None: the config's). Run `k` of a cell
/// injects after a warm-up drawn from the cell's seed (5 to 60 s of the circuit), so the runs meet
/// different modes. The cells run on one thread per CPU (each cell's runs in order on one
/// thread, from its own seed, so the rows do not depend on the thread count); `progress` gets
/// each run, on the calling thread, as it completes.
pub fn gait_matrix(
    cfg_path: &Path,
    policy: Option<Policy>,
    faults: &[Fault],
    phases: &[GaitPhase],
    runs: usize,
    seed: u64,
    progress: impl FnMut(&TwinResult),
) -> anyhow::Result<Vec<GaitRow>> {
    let workers = std::thread::available_parallelism().map_or(1, |n| n.get());
    gait_matrix_on(
        workers, cfg_path, policy, faults, phases, runs, seed, progress,
    )
}

/// [`gait_matrix`] on at most `workers` threads.
#[allow(clippy::too_many_arguments)]
fn gait_matrix_on(
    workers: usize,
    cfg_path: &Path,
    policy: Option<Policy>,
    faults: &[Fault],
    phases: &[GaitPhase],
    runs: usize,
    seed: u64,
    mut progress: impl FnMut(&TwinResult),
) -> anyhow::Result<Vec<GaitRow>> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let cfg = RtConfig::load(cfg_path)?;
    let policy = policy.unwrap_or(cfg.system.policy);
    // Under the impedance policy there are no model files to swap.
    let swappable = |f: &Fault| *f != Fault::ModelSwap || policy == Policy::Tcn;
    let cells: Vec<(Fault, GaitPhase)> = faults
        .iter()
        .filter(|f| has_twin(**f) && swappable(f))
        .flat_map(|f| phases.iter().map(move |p| (*f, *p)))
        .collect();
    let workers = workers.min(cells.len()).max(1);
    let (next, stop) = (AtomicUsize::new(0), AtomicBool::new(false));
    let mut got: Vec<Vec<TwinResult>> = cells.iter().map(|_| Vec::with_capacity(runs)).collect();
    let mut first_err = None;
    std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::channel::<(usize, anyhow::Result<TwinResult>)>();
        for _ in 0..workers {
            let (tx, cells, cfg, next, stop) = (tx.clone(), &cells, &cfg, &next, &stop);
            scope.spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(&(fault, phase)) = cells.get(i) else {
                        return;
                    };
                    let r = twin_cell(cfg, cfg_path, policy, fault, phase, runs, seed, |r| {
                        // The receiver outlives the workers (the scope joins them first).
                        let _ = tx.send((i, Ok(r)));
                        !stop.load(Ordering::Relaxed)
                    });
                    if let Err(e) = r {
                        let _ = tx.send((i, Err(e)));
                        return;
                    }
                }
            });
        }
        drop(tx);
        for (i, r) in rx {
            match r {
                Ok(r) => {
                    progress(&r);
                    got[i].push(r);
                }
                Err(e) => {
                    stop.store(true, Ordering::Relaxed);
                    first_err.get_or_insert(e);
                }
            }
        }
    });
    if let Some(e) = first_err {
        return Err(e);
    }
    Ok(cells
        .iter()
        .zip(&got)
        .map(|(&(fault, phase), got)| GaitRow::of(policy, fault, phase, got))
        .collect())
}

/// The `runs` twin runs of one cell in order, each handed to `each` (which returns whether to go
/// on); the warm-ups come from the cell's own seed.
#[allow(clippy::too_many_arguments)]
fn twin_cell(
    cfg: &RtConfig,
    cfg_path: &Path,
    policy: Policy,
    fault: Fault,
    phase: GaitPhase,
    runs: usize,
    seed: u64,
    mut each: impl FnMut(TwinResult) -> bool,
) -> anyhow::Result<()> {
    use rand::SeedableRng;
    let cell = Fault::all().iter().position(|f| *f == fault).unwrap_or(0) as u64;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
        seed ^ (cell << 8) ^ (phase == GaitPhase::Swing) as u64 ^ (1 << 40),
    );
    for _ in 0..runs {
        let warmup_s = rng.random_range(5.0..60.0);
        let r = twin_run(
            cfg,
            cfg_path,
            policy,
            fault,
            phase,
            warmup_s,
            &mut rng,
            TwinParams::default(),
        )?;
        if !each(r) {
            break;
        }
    }
    Ok(())
}

/// The twin table as markdown: a summary of the faults that harmed the gait while no rule saw
/// them, then one row per fault and phase.
pub fn gait_markdown(rows: &[GaitRow]) -> String {
    let f = |s: &Stat| match (s.p50, s.max) {
        (Some(a), Some(b)) => format!("{a} / {b}"),
        _ => "–".into(),
    };
    let mut s = String::new();
    s += "## What the faults did to the gait (in-process twins)\n\n";
    let policy = rows.first().map_or("the config's", |r| r.policy);
    s += &format!("Policy of the twins: **{policy}**. ");
    s += "Each run walks two copies of the leg's control cycle on the simulated leg with that \
          policy and the supervisor's latch and re-arm rule, bit-identical until the \
          injection; one gets the fault (the hooks' own corruption, `osl_faults`). *affected*: \
          cycles whose joint torque differs from the clean twin's by more than 1 Nm (p50 / max \
          per run). The window runs from the injection until two strides begun under the policy \
          after the fault (and after any re-arm) are complete, at most 10 s; *recovered*: runs \
          whose window closed that way. *falls* and *strides failing* (strides that do not walk \
          well by the gait judge) are the faulted run's in its window, with the clean twin's over \
          the same cycles in parentheses (a policy that falls on its own falls in both). *detected by*: \
          the rule whose refusal came first, per run.\n\n";
    let unseen: Vec<&GaitRow> = rows
        .iter()
        .filter(|r| r.detected() < r.runs && r.harmed())
        .collect();
    if unseen.is_empty() {
        s += "No fault harmed the gait in a run no rule saw.\n\n";
    } else {
        s += "Faults that harmed the gait while no rule saw them (runs undetected of all; falls and \
              failing strides against the clean twin):\n\n";
        for r in unseen {
            s += &format!(
                "- **{} in {}**: {} of {} runs undetected; falls {} ({}), strides failing {} of {} ({})\n",
                r.fault,
                r.phase.name(),
                r.runs - r.detected(),
                r.runs,
                r.falls,
                r.twin_falls,
                r.strides_failing,
                r.strides,
                r.twin_strides_failing
            );
        }
        s += "\n";
    }
    s += "| fault | phase | runs | detected by | affected runs | affected cycles | falls (twin) | of them trips | strides failing (twin) | recovered | window s |\n";
    s += "|---|---|---|---|---|---|---|---|---|---|---|\n";
    for r in rows {
        let by = by_rule(&r.detected_by);
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} ({}) | {} | {} of {} ({}) | {} | {} |\n",
            r.fault,
            r.phase.name(),
            r.runs,
            by,
            r.affected_runs,
            f(&r.affected_cycles),
            r.falls,
            r.twin_falls,
            r.trips,
            r.strides_failing,
            r.strides,
            r.twin_strides_failing,
            r.recovered,
            f(&r.window_s),
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn run(fault: Fault, phase: GaitPhase) -> TwinResult {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml");
        let cfg = RtConfig::load(&path).expect("config");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let r = twin_run(
            &cfg,
            &path,
            cfg.system.policy,
            fault,
            phase,
            6.0,
            &mut rng,
            TwinParams::default(),
        )
        .expect("twin run");
        eprintln!("{r:?}");
        r
    }

    /// The rows do not depend on how many threads ran the cells: each cell's runs come from its
    /// own seed, in order, on one thread. Another seed (the negative control) gives other rows.
    #[test]
    fn the_gait_rows_are_the_same_on_one_thread_and_on_several() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml");
        let faults = [Fault::hook(FaultKind::NaN), Fault::hook(FaultKind::Frozen)];
        let phases = [GaitPhase::Stance, GaitPhase::Swing];
        let rows = |workers: usize, seed: u64| {
            let mut n = 0;
            let rows = gait_matrix_on(workers, &path, None, &faults, &phases, 1, seed, |_| n += 1)
                .expect("twin runs");
            assert_eq!(
                (n, rows.len()),
                (4, 4),
                "one run per cell, every cell a row"
            );
            serde_json::to_string(&rows).expect("json")
        };
        let one = rows(1, 7);
        assert_eq!(one, rows(3, 7));
        assert_ne!(one, rows(3, 8), "the seed places the injections");
    }

    /// A gain of exactly 1 is a fault that changes nothing: no cycle differs from the twin.
    #[test]
    fn a_fault_that_changes_nothing_affects_no_cycle() {
        let r = run(Fault::Hook(FaultKind::Gain, 1000), GaitPhase::Stance);
        assert_eq!(r.affected_cycles, 0, "{r:?}");
        assert_eq!(r.refused_cycles, 0);
        assert_eq!(r.falls, r.twin_falls);
        assert!(r.recovered && r.strides >= 2, "{r:?}");
    }

    /// A 0.3 Nm/kg stance bias for a stride reaches the joints: its cycles are counted.
    #[test]
    fn a_torque_bias_that_reached_the_joints_is_counted() {
        let r = run(Fault::hook(FaultKind::TorqueBias), GaitPhase::Stance);
        // At least the stance cycles of the 1.2 s it lasts differ by 0.3 Nm/kg (about 24 Nm).
        assert!(r.affected_cycles >= 40, "{r:?}");
        assert_eq!(
            r.detected_by, None,
            "no rule refuses an in-range bias: {r:?}"
        );
    }

    /// A NaN command is refused, the supervisor latches SAFE and re-arms, and the window runs
    /// until two strides under the policy after the re-arm: a fall 600 ms after it belongs to
    /// the run.
    #[test]
    fn the_window_covers_two_strides_after_the_rearm() {
        let r = run(Fault::hook(FaultKind::NaN), GaitPhase::Stance);
        assert_eq!(r.detected_by, Some("not_finite"), "{r:?}");
        assert!(r.supervisor_safe, "{r:?}");
        let rearm = r.rearm_ms.expect("re-armed");
        assert!(r.recovered, "{r:?}");
        assert!(r.window_s * 1000.0 >= rearm + 600.0, "{r:?}");
        assert!(r.affected_cycles > 0 && r.refused_cycles > 0, "{r:?}");
    }

    /// A load cell whose zero moved by ±15 % body weight is refused by the zero check
    /// (`[sensor_check] load_zero_*`) once the foot has been off the ground; the clean run of
    /// the same walk (`a_fault_that_changes_nothing_affects_no_cycle`) is refused nowhere.
    #[test]
    fn a_moved_load_cell_zero_is_detected() {
        for fault in [
            Fault::hook(FaultKind::LoadOffset),
            Fault::Hook(FaultKind::LoadOffset, -150),
        ] {
            let r = run(fault, GaitPhase::Stance);
            assert_eq!(r.detected_by, Some("bad_sensors"), "{r:?}");
            // Within the fault's 1.2 s and the landing after it.
            assert!(r.detect_ms.is_some_and(|ms| ms < 2000.0), "{r:?}");
        }
    }

    /// A swing horizon shifted 100 ms earlier reaches the joints under the TCN (the shipped
    /// policy) and no rule sees it; the impedance policy has no horizon, so nothing changes.
    #[test]
    fn a_shifted_swing_horizon_reaches_the_joints_only_under_the_tcn() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml");
        let cfg = RtConfig::load(&path).expect("config");
        let fault = Fault::hook(FaultKind::HorizonShift);
        let r = run(fault, GaitPhase::Swing);
        assert_eq!(
            cfg.system.policy,
            Policy::Tcn,
            "the test assumes the TCN ships"
        );
        assert!(r.affected_cycles > 0, "{r:?}");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let p = TwinParams::default();
        let r = twin_run(
            &cfg,
            &path,
            Policy::Impedance,
            fault,
            GaitPhase::Swing,
            6.0,
            &mut rng,
            p,
        )
        .expect("twin run");
        assert_eq!((r.affected_cycles, r.refused_cycles), (0, 0), "{r:?}");
    }

    /// A swap to the previous release's pair reaches the joints, and the impedance policy (no
    /// model files) refuses it. Negative control: swapping in the shipped pair itself, warm on
    /// the same frames, changes no cycle, so the swap's wiring adds nothing of its own.
    #[test]
    fn a_swapped_model_pair_reaches_the_joints_and_the_same_pair_changes_nothing() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml");
        let cfg = RtConfig::load(&path).expect("config");
        let swap = |dir: &'static str, policy: Policy| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
            let p = TwinParams {
                swap_models: dir,
                ..TwinParams::default()
            };
            twin_run(
                &cfg,
                &path,
                policy,
                Fault::ModelSwap,
                GaitPhase::Stance,
                6.0,
                &mut rng,
                p,
            )
        };
        let same = swap("../models", Policy::Tcn).expect("twin run");
        assert_eq!(
            (same.affected_cycles, same.refused_cycles),
            (0, 0),
            "{same:?}"
        );
        assert_eq!(same.falls, same.twin_falls, "{same:?}");
        let other = swap(SWAP_MODELS, Policy::Tcn).expect("twin run");
        eprintln!("{other:?}");
        assert!(other.affected_cycles > 0, "{other:?}");
        let e = swap(SWAP_MODELS, Policy::Impedance).expect_err("no model files");
        assert!(e.to_string().contains("needs the tcn policy"), "{e:#}");
    }
}
