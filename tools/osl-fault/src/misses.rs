//! Missed cycles: the safe law at once against a bounded hold of the last command
//! (`[safe_law] hold_on_miss_cycles`, docs/supervision.md "A missed cycle").
//!
//! Each run walks two in-process twins of the leg's control cycle (the same ones as
//! [`crate::twin`]: osl-cycle's cycle on the simulated leg, the policy in-process, the
//! supervisor's miss latch and re-arm rule) over the same circuit. One loses the commands of a
//! miss pattern: the policy computes them, so its history stays whole, and hwio never sees them
//! in time, which is what a stalled inference process or a stalled machine does. The other
//! walks clean. Each hold is a config: `hold_on_miss_cycles = N` (the supervisor's latch counts
//! from the first miss past the hold, `osl_cycle::rearm::latch_counts`); hold 0 is the safe law
//! at once.
//!
//! Patterns: stalls of k consecutive missed cycles (1–5, and 50: half a second, an outage such
//! as a restart of osl-infer without a standby), one every 1.5–2.5 s after the last, and the misses a
//! real stack's live channel had on this machine (the armed cycles of a recorded run's cycle
//! trace, the ones its hot standby covered included, repeated over the run).

use std::path::Path;

use osl_config::{Policy, RtConfig};
use osl_msgs::{CommandSource, verdict};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::twin::{Twin, TwinParams, completed, stride_done};

/// A miss pattern.
#[derive(Debug, Clone, PartialEq)]
pub enum Pattern {
    /// Stalls of this many consecutive missed cycles, one every 150–250 cycles.
    Stalls(u32),
    /// A recorded run's misses, one flag per cycle from its first armed cycle.
    Measured(Vec<bool>),
}

impl Pattern {
    /// Name in reports.
    pub fn name(&self) -> String {
        match self {
            Pattern::Stalls(k) => format!("stalls of {k}"),
            Pattern::Measured(_) => "measured".into(),
        }
    }

    /// The miss flags of `n` cycles.
    fn mask(&self, n: usize, rng: &mut impl Rng) -> Vec<bool> {
        match self {
            Pattern::Stalls(k) => {
                let mut m = vec![false; n];
                let mut i = rng.random_range(0..150usize);
                while i < n {
                    for f in m.iter_mut().skip(i).take(*k as usize) {
                        *f = true;
                    }
                    i += *k as usize + rng.random_range(150..=250usize);
                }
                m
            }
            Pattern::Measured(v) if v.is_empty() => vec![false; n],
            Pattern::Measured(v) => {
                // A random phase into the recording, so runs differ.
                let o = rng.random_range(0..v.len());
                (0..n).map(|i| v[(o + i) % v.len()]).collect()
            }
        }
    }
}

/// A trace verdict of a command that missed its deadline (none, for another frame, late).
fn deadline_missed(v: u8) -> bool {
    matches!(v, verdict::MISSING | verdict::WRONG_SEQ | verdict::LATE)
}

/// The misses of a recorded run: from its first armed cycle, one flag per cycle, true where the
/// armed cycle's live channel missed its deadline (missing, for another frame, late), whether or
/// not a hot standby answered instead: the stalls themselves, for a stack without a standby.
pub fn measured_pattern(log: &Path) -> anyhow::Result<Vec<bool>> {
    let log = osl_record::reader::read_log(log, osl_record::reader::Completeness::UpToDamage)?;
    let first = log
        .traces
        .iter()
        .position(|t| t.msg.armed == 1)
        .ok_or_else(|| anyhow::anyhow!("the log has no armed cycle"))?;
    Ok(log.traces[first..]
        .iter()
        .map(|t| t.msg.armed == 1 && (t.msg.standby_used == 1 || deadline_missed(t.msg.verdict)))
        .collect())
}

/// Runs of consecutive misses in `mask`: (length, count), by length.
pub fn stall_lengths(mask: &[bool]) -> Vec<(u32, u32)> {
    let mut h = std::collections::BTreeMap::new();
    let mut run = 0u32;
    for &m in mask.iter().chain([&false]) {
        if m {
            run += 1;
        } else if run > 0 {
            *h.entry(run).or_insert(0u32) += 1;
            run = 0;
        }
    }
    h.into_iter().collect()
}

/// `cfg` with a hold of `hold` cycles.
pub fn with_hold(cfg: &RtConfig, hold: u32) -> RtConfig {
    let mut c = cfg.clone();
    c.safe_law.hold_on_miss_cycles = hold;
    c
}

/// What the misses of one run (or the sum over runs) did, after the warm-up.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct MissCounts {
    /// Armed cycles whose command missed its deadline.
    pub misses: u32,
    /// Of them, cycles the gate held the last command.
    pub held: u32,
    /// Cycles under the safe law.
    pub safe_cycles: u32,
    /// Times the supervisor's latch went to SAFE.
    pub latches: u32,
    /// Cycles whose joint torque differs from the clean twin's by more than the twins'
    /// tolerance ([`TwinParams::tol_nm`]).
    pub affected_cycles: u32,
    /// Falls.
    pub falls: u32,
    /// Of them, buckles.
    pub buckles: u32,
    /// Of them, trips and missed steps.
    pub trips: u32,
    /// The clean twin's falls over the same cycles.
    pub twin_falls: u32,
    /// Strides completed.
    pub strides: u32,
    /// Of them, strides that do not walk well.
    pub strides_failing: u32,
    /// The clean twin's strides that do not walk well.
    pub twin_strides_failing: u32,
}

impl MissCounts {
    fn add(&mut self, o: &MissCounts) {
        let pairs = [
            (&mut self.misses, o.misses),
            (&mut self.held, o.held),
            (&mut self.safe_cycles, o.safe_cycles),
            (&mut self.latches, o.latches),
            (&mut self.affected_cycles, o.affected_cycles),
            (&mut self.falls, o.falls),
            (&mut self.buckles, o.buckles),
            (&mut self.trips, o.trips),
            (&mut self.twin_falls, o.twin_falls),
            (&mut self.strides, o.strides),
            (&mut self.strides_failing, o.strides_failing),
            (&mut self.twin_strides_failing, o.twin_strides_failing),
        ];
        for (a, b) in pairs {
            *a += b;
        }
    }

    /// What the misses cost against the clean twin: falls, then failing strides (each can be
    /// negative by chance: a perturbed walk may miss a fall its twin has).
    pub fn cost(&self) -> (i64, i64) {
        (
            i64::from(self.falls) - i64::from(self.twin_falls),
            i64::from(self.strides_failing) - i64::from(self.twin_strides_failing),
        )
    }
}

/// One run: a miss pattern against the clean twin.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct MissRun {
    /// Hold, cycles.
    pub hold: u32,
    /// Pattern name.
    pub pattern: String,
    /// What it did.
    #[serde(flatten)]
    pub n: MissCounts,
}

/// Parameters of the comparison.
#[derive(Debug, Clone)]
pub struct MissParams {
    /// Policy of the twins.
    pub policy: Policy,
    /// Holds to compare, cycles.
    pub holds: Vec<u32>,
    /// Runs per hold and pattern (each with its own draw of the pattern).
    pub runs: usize,
    /// Seconds walked per run, warm-up included.
    pub seconds: f64,
    /// Seconds of the circuit before misses start (the leg is armed and walking by then).
    pub warmup_s: f64,
    /// Seed of the patterns.
    pub seed: u64,
    /// Longest time from a dead inference's last answer to the safe law, ms: a hold that
    /// postpones the safe law past it is not chosen (docs/architecture.md §4.1).
    pub budget_ms: f64,
    /// Control period, ms.
    pub period_ms: f64,
}

impl MissParams {
    /// The longest hold within the budget: an inference that dies just after answering a cycle
    /// misses the next one, which the hold and its followers cover; the safe law comes
    /// `hold + 1` periods after the last answer.
    pub fn max_hold(&self) -> u32 {
        ((self.budget_ms / self.period_ms).floor() as u32).saturating_sub(1)
    }
}

/// One run of `pattern` with a hold of `hold` cycles; `draw` selects the pattern's draw.
pub fn miss_run(
    cfg: &RtConfig,
    cfg_path: &Path,
    p: &MissParams,
    hold: u32,
    pattern: &Pattern,
    draw: u64,
) -> anyhow::Result<MissRun> {
    let cfg = with_hold(cfg, hold);
    cfg.validate(cfg_path)?;
    let mut a = Twin::new(&cfg, cfg_path, p.policy, None)?;
    let mut b = Twin::new(&cfg, cfg_path, p.policy, None)?;
    let period_s = cfg.period_ns() as f64 * 1e-9;
    let warm = (p.warmup_s / period_s) as usize;
    let n = (p.seconds / period_s) as usize;
    anyhow::ensure!(n > warm, "the run is shorter than its warm-up");
    // The same draw for every hold: the holds see the same misses.
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed ^ draw.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let mask = pattern.mask(n - warm, &mut rng);
    for _ in 0..warm {
        a.step();
        b.step();
    }
    let bands = a.sim().scorecard().bands;
    let (fa0, fb0) = (a.sim().stats(), b.sim().stats());
    let (mut seen_a, mut seen_b) = (
        completed(a.sim().scorecard()),
        completed(b.sim().scorecard()),
    );
    let tol_nm = TwinParams::default().tol_nm;
    let mut r = MissCounts::default();
    for &miss in &mask {
        // A stall or an outage happens whatever the supervisor's state; in SAFE it also holds
        // the re-arm off (the commands it waits for do not arrive).
        a.set_miss(miss);
        let (sa, sb) = (a.step(), b.step());
        let t = &sa.trace;
        r.misses += u32::from(t.armed == 1 && deadline_missed(t.verdict));
        r.held += u32::from(t.source == CommandSource::Hold as u8);
        r.safe_cycles += u32::from(t.source == CommandSource::SafeLaw as u8);
        r.latches += u32::from(sa.latched);
        let d = (0..2).map(|j| (t.tau_nm[j] - sb.trace.tau_nm[j]).abs());
        if d.into_iter().any(|x| x.is_nan() || x > tol_nm) {
            r.affected_cycles += 1;
        }
        if let Some((failed, _)) = stride_done(a.sim(), &mut seen_a, &bands) {
            r.strides += 1;
            r.strides_failing += u32::from(failed);
        }
        if let Some((failed, _)) = stride_done(b.sim(), &mut seen_b, &bands) {
            r.twin_strides_failing += u32::from(failed);
        }
    }
    let (fa, fb) = (a.sim().stats(), b.sim().stats());
    r.falls = fa.falls - fa0.falls;
    r.buckles = fa.buckles - fa0.buckles;
    r.trips = (fa.trips + fa.missed_steps) - (fa0.trips + fa0.missed_steps);
    r.twin_falls = fb.falls - fb0.falls;
    Ok(MissRun {
        hold,
        pattern: pattern.name(),
        n: r,
    })
}

/// A hold and a pattern over their runs.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct MissRow {
    /// Hold, cycles.
    pub hold: u32,
    /// Pattern name.
    pub pattern: String,
    /// Runs.
    pub runs: usize,
    /// Sums over the runs.
    #[serde(flatten)]
    pub n: MissCounts,
}

impl MissRow {
    /// The row of `runs` (one hold, one pattern).
    pub fn of(runs: &[MissRun]) -> MissRow {
        let mut n = MissCounts::default();
        for r in runs {
            n.add(&r.n);
        }
        MissRow {
            hold: runs.first().map_or(0, |r| r.hold),
            pattern: runs.first().map_or_else(String::new, |r| r.pattern.clone()),
            runs: runs.len(),
            n,
        }
    }
}

/// Every hold against every pattern; `progress` is told each run as it completes.
pub fn compare(
    cfg: &RtConfig,
    cfg_path: &Path,
    p: &MissParams,
    patterns: &[Pattern],
    mut progress: impl FnMut(&MissRun),
) -> anyhow::Result<Vec<MissRow>> {
    let mut rows = Vec::new();
    for (pi, pat) in patterns.iter().enumerate() {
        for &hold in &p.holds {
            let mut runs = Vec::with_capacity(p.runs);
            for k in 0..p.runs {
                let r = miss_run(cfg, cfg_path, p, hold, pat, (pi * 1000 + k) as u64)?;
                progress(&r);
                runs.push(r);
            }
            rows.push(MissRow::of(&runs));
        }
    }
    Ok(rows)
}

/// The hold the comparison supports: among holds up to `max_hold`, over all patterns, the fewest
/// falls caused by the misses, then the fewest failing strides caused, then the shortest hold.
pub fn choose(rows: &[MissRow], max_hold: u32) -> Option<u32> {
    let mut holds: Vec<u32> = rows
        .iter()
        .map(|r| r.hold)
        .filter(|&h| h <= max_hold)
        .collect();
    holds.sort_unstable();
    holds.dedup();
    holds.into_iter().min_by_key(|&h| {
        let (f, s) = rows
            .iter()
            .filter(|r| r.hold == h)
            .map(|r| r.n.cost())
            .fold((0, 0), |a, c| (a.0 + c.0, a.1 + c.1));
        (f, s, h)
    })
}

/// The comparison as a Markdown page.
pub fn markdown(rows: &[MissRow], p: &MissParams, command: &str, notes: &[String]) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# A missed cycle: the safe law at once, or a bounded hold\n"
    );
    let _ = writeln!(s, "Made with `{command}`.\n");
    let _ = writeln!(
        s,
        "Policy **{}**; {} runs of {} s per hold and pattern (misses from {} s on, the clean \
         twin walking the same circuit beside). *held*: missed cycles the gate followed the last \
         command; *safe*: cycles under the safe law; *latches*: SAFE latches of the supervisor \
         (then a re-arm at a landing); *affected*: cycles whose joint torque differs from the \
         clean twin's by more than 1 Nm; falls and failing strides with the clean twin's in \
         parentheses.\n",
        p.policy.as_str(),
        p.runs,
        p.seconds,
        p.warmup_s
    );
    for n in notes {
        let _ = writeln!(s, "{n}\n");
    }
    let (clean_failing, strides) = rows.iter().fold((0, 0), |a, r| {
        (a.0 + r.n.twin_strides_failing, a.1 + r.n.strides)
    });
    if strides > 0 && clean_failing * 2 > strides {
        let _ = writeln!(
            s,
            "The clean twins fail {clean_failing} of {strides} strides: this policy does not walk \
             well on its own, so a cost here compares the safe law with the policy rather than a \
             miss with its absence (a negative cost: the safe law walked better). Choose the hold \
             from a policy that walks.\n"
        );
    }
    let max = p.max_hold();
    if let Some(h) = choose(rows, max) {
        let _ = writeln!(
            s,
            "**Supported hold: {h} cycles**: among the holds that start the safe law for a dead \
             inference within {} ms of its last answer (at most {max} cycles), the fewest \
             falls caused over all patterns, then the fewest failing strides caused, then the \
             shortest.\n",
            p.budget_ms
        );
    }
    let _ = writeln!(
        s,
        "| pattern | hold | misses | held | safe | latches | affected | falls (twin) | of them trips | strides failing (twin) | cost: falls, strides |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|");
    for r in rows {
        let (n, (cf, cs)) = (&r.n, r.n.cost());
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} ({}) | {} | {} of {} ({}) | {cf:+}, {cs:+} |",
            r.pattern,
            r.hold,
            n.misses,
            n.held,
            n.safe_cycles,
            n.latches,
            n.affected_cycles,
            n.falls,
            n.twin_falls,
            n.trips,
            n.strides_failing,
            n.strides,
            n.twin_strides_failing
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stalls_have_their_length_and_spacing() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let m = Pattern::Stalls(3).mask(10_000, &mut rng);
        let h = stall_lengths(&m);
        assert_eq!(h.len(), 1, "{h:?}");
        let (len, count) = h[0];
        assert_eq!(len, 3);
        // One every 153–253 cycles.
        assert!((39..=66).contains(&count), "{count}");
    }

    fn row(hold: u32, falls: u32, failing: u32) -> MissRow {
        MissRow {
            hold,
            pattern: "p".into(),
            runs: 1,
            n: MissCounts {
                falls,
                twin_falls: 1,
                strides: 10,
                strides_failing: failing,
                twin_strides_failing: 2,
                ..MissCounts::default()
            },
        }
    }

    /// The choice: the fewest falls caused, then failing strides, then the shortest, within the
    /// budget; a better hold beyond the budget is not taken.
    #[test]
    fn the_choice_ranks_falls_then_strides_within_the_budget() {
        let rows = [row(0, 5, 4), row(2, 1, 6), row(3, 1, 3), row(5, 0, 2)];
        assert_eq!(choose(&rows, 4), Some(3));
        assert_eq!(choose(&rows, 5), Some(5));
        assert_eq!(choose(&rows, 2), Some(2));
        assert_eq!(choose(&rows, 0), Some(0));
        // Equal costs: the shortest.
        let rows = [row(0, 1, 2), row(1, 1, 2)];
        assert_eq!(choose(&rows, 4), Some(0));
        let p = MissParams {
            policy: Policy::Impedance,
            holds: vec![],
            runs: 1,
            seconds: 1.0,
            warmup_s: 0.0,
            seed: 0,
            budget_ms: 50.0,
            period_ms: 10.0,
        };
        assert_eq!(p.max_hold(), 4);
    }

    /// The whole chain (config, gate, trace, the supervisor's latch) in-process: stalls of two
    /// cycles latch SAFE without a hold (the negative control) and are held through with one,
    /// without a single SAFE and with the clean twin's walk.
    #[test]
    fn two_cycle_stalls_latch_without_a_hold_and_are_bridged_with_one() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml");
        let cfg = RtConfig::load(&path).expect("sim.toml");
        let p = MissParams {
            policy: Policy::Impedance,
            holds: vec![],
            runs: 1,
            seconds: 25.0,
            warmup_s: 5.0,
            seed: 5,
            budget_ms: 50.0,
            period_ms: cfg.system.period_ms,
        };
        let pat = Pattern::Stalls(2);
        let none = miss_run(&cfg, &path, &p, 0, &pat, 0).expect("run").n;
        assert!(none.misses >= 10 && none.held == 0, "{none:?}");
        assert!(none.latches >= 5, "every stall latches: {none:?}");
        let held = miss_run(&cfg, &path, &p, 2, &pat, 0).expect("run").n;
        assert_eq!((held.latches, held.safe_cycles), (0, 0), "{held:?}");
        assert_eq!(held.held, held.misses);
        assert!(
            held.misses >= none.misses,
            "the same stalls: {held:?} {none:?}"
        );
        assert!(
            held.affected_cycles * 4 < none.affected_cycles,
            "{held:?} {none:?}"
        );
        assert_eq!(held.falls, held.twin_falls);
    }

    #[test]
    fn stall_lengths_counts_runs() {
        let m = [true, false, true, true, false, false, true];
        assert_eq!(stall_lengths(&m), vec![(1, 2), (2, 1)]);
    }
}
