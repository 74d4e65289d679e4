//! Real-time scheduling setup: SCHED_FIFO, `mlockall`, CPU pinning, timer slack, and a PM QoS
//! CPU wake-up latency request.
//!
//! Every step degrades gracefully: when the process lacks the privilege (no `CAP_SYS_NICE`,
//! no `CAP_IPC_LOCK`, a CPU outside the allowed set) the step is skipped and reported, so the
//! caller logs one clear warning and the loop still runs with normal scheduling.

/// What to ask the kernel for.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtRequest {
    /// SCHED_FIFO priority 1..=98, or `None` for normal scheduling.
    pub fifo_priority: Option<u8>,
    /// Lock current and future pages in RAM (no page faults on the 10 ms path).
    pub lock_memory: bool,
    /// CPUs to pin the calling thread to; empty means no pinning.
    pub cpus: Vec<usize>,
    /// Largest CPU wake-up latency to allow, µs (PM QoS, `/dev/cpu_dma_latency`), held for the
    /// rest of the process; `None` leaves the idle states alone.
    pub cpu_latency_us: Option<u32>,
}

/// What the kernel granted.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtOutcome {
    /// SCHED_FIFO is in effect with this priority.
    pub fifo_priority: Option<u8>,
    /// `mlockall` succeeded.
    pub memory_locked: bool,
    /// The thread is pinned to the requested CPUs.
    pub pinned: bool,
    /// The PM QoS CPU latency request in effect, µs.
    pub cpu_latency_us: Option<u32>,
    /// One line per step that was requested but not granted.
    pub refused: Vec<String>,
}

impl RtOutcome {
    /// One warning sentence covering every refused step, or `None` when all was granted.
    pub fn warning(&self) -> Option<String> {
        if self.refused.is_empty() {
            None
        } else {
            Some(format!(
                "real-time setup incomplete, running with reduced timing guarantees: {}",
                self.refused.join("; ")
            ))
        }
    }
}

fn errno_text() -> String {
    std::io::Error::last_os_error().to_string()
}

/// Applies `req` to the calling thread (priority, pinning) and process (memory lock).
///
/// Also sets the timer slack to 1 ns: under SCHED_OTHER the default 50 µs slack would otherwise
/// be added to every wake-up.
pub fn apply(req: &RtRequest) -> RtOutcome {
    let mut out = RtOutcome::default();
    // SAFETY: prctl with PR_SET_TIMERSLACK takes a plain integer argument.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) };

    if req.lock_memory {
        // SAFETY: mlockall takes flags only.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            out.memory_locked = true;
        } else {
            out.refused
                .push(format!("mlockall refused ({})", errno_text()));
        }
    }

    if !req.cpus.is_empty() {
        // SAFETY: cpu_set_t is plain data; CPU_SET indexes within its fixed size (checked below).
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        let mut ok = true;
        for &c in &req.cpus {
            if c >= libc::CPU_SETSIZE as usize {
                ok = false;
                out.refused.push(format!("cpu {c} out of range"));
                break;
            }
            // SAFETY: c < CPU_SETSIZE.
            unsafe { libc::CPU_SET(c, &mut set) };
        }
        if ok {
            // SAFETY: pid 0 = calling thread, set is a valid cpu_set_t.
            let rc =
                unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
            if rc == 0 {
                out.pinned = true;
            } else {
                out.refused.push(format!(
                    "pinning to cpus {:?} refused ({})",
                    req.cpus,
                    errno_text()
                ));
            }
        }
    }

    if let Some(us) = req.cpu_latency_us {
        match hold_cpu_latency(us) {
            Ok(()) => out.cpu_latency_us = Some(us),
            Err(e) => out
                .refused
                .push(format!("CPU latency request of {us} µs refused ({e})")),
        }
    }

    if let Some(p) = req.fifo_priority {
        let param = libc::sched_param {
            sched_priority: i32::from(p),
        };
        // SAFETY: pid 0 = calling thread, valid sched_param.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if rc == 0 {
            out.fifo_priority = Some(p);
        } else {
            out.refused.push(format!(
                "SCHED_FIFO priority {p} refused ({})",
                errno_text()
            ));
        }
    }
    out
}

/// Where the kernel takes PM QoS CPU latency requests.
pub const CPU_DMA_LATENCY: &str = "/dev/cpu_dma_latency";

/// Asks the kernel to keep every CPU's wake-up latency at or below `us` for as long as the
/// process lives. Why: a thread that sleeps most of its 10 ms period wakes from a halted CPU
/// (on a VM, a halted vCPU the host may deschedule), and the benchmark measured the paced infer
/// tick 4.9x slower than back to back; at 0 µs the idle loop polls and that ratio fell to 2.2x.
fn hold_cpu_latency(us: u32) -> std::io::Result<()> {
    use std::io::Write;
    let value = i32::try_from(us).map_err(|_| std::io::Error::other("above i32::MAX"))?;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open(CPU_DMA_LATENCY)?;
    f.write_all(&value.to_ne_bytes())?;
    // The request lasts while the descriptor is open: keep it open until the process exits.
    std::mem::forget(f);
    Ok(())
}

/// The CPU latency limit in effect over all requests, µs (reads `/dev/cpu_dma_latency`).
pub fn current_cpu_latency_us() -> std::io::Result<i32> {
    use std::io::Read;
    let mut b = [0u8; 4];
    std::fs::File::open(CPU_DMA_LATENCY)?.read_exact(&mut b)?;
    Ok(i32::from_ne_bytes(b))
}

/// The scheduling policy of the calling thread (`libc::SCHED_*`).
pub fn current_policy() -> i32 {
    // SAFETY: pid 0 = calling thread.
    unsafe { libc::sched_getscheduler(0) }
}

/// The calling thread's nice value.
pub fn current_nice() -> i32 {
    // SAFETY: getpriority has no memory effects; -1 is a valid value, so errno tells errors,
    // and for our own thread it cannot fail.
    unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) }
}

/// Runs `f` (start-up work: loading and optimizing models) on the calling thread at nice
/// `nice`, then returns to the thread's previous nice value, so a process starting beside a
/// running control loop takes its CPU time only when the loop does not need it. Lowered only when
/// the way back is allowed (root, or `RLIMIT_NICE` down to the old value): otherwise `f` runs at
/// the current priority, since a process left at a worse priority would be slower once it runs
/// a loop itself. Linux nice values are per thread. The text is a warning to log when the way
/// back failed after all.
pub fn at_background_priority<T>(nice: i32, f: impl FnOnce() -> T) -> (T, Option<String>) {
    let before = current_nice();
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes into the struct we own; geteuid has no side effects.
    let root = unsafe { libc::geteuid() } == 0;
    let allowed = unsafe { libc::getrlimit(libc::RLIMIT_NICE, &mut lim) } == 0
        && 20 - lim.rlim_cur.min(40) as i32 <= before;
    if nice <= before || !(root || allowed) {
        return (f(), None);
    }
    // SAFETY: setpriority on our own thread.
    unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) };
    let out = f();
    // SAFETY: as above; checked to be allowed.
    let back = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, before) } == 0;
    let warning = (!back).then(|| {
        format!(
            "could not return from nice {nice} to {before} after start-up: {}",
            std::io::Error::last_os_error()
        )
    });
    (out, warning)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_request_grants_nothing_and_warns_about_nothing() {
        let out = apply(&RtRequest::default());
        assert_eq!(out.warning(), None);
        assert!(!out.memory_locked && !out.pinned && out.fifo_priority.is_none());
    }

    #[test]
    fn impossible_cpu_is_refused_with_a_reason() {
        let out = apply(&RtRequest {
            cpus: vec![100_000],
            ..Default::default()
        });
        assert!(!out.pinned);
        let w = out.warning().expect("a warning");
        assert!(w.contains("cpu 100000"), "{w}");
    }

    #[test]
    fn cpu_latency_request_is_held_or_explained() {
        let out = apply(&RtRequest {
            cpu_latency_us: Some(0),
            ..Default::default()
        });
        match out.cpu_latency_us {
            // Held: the kernel's aggregate limit is now 0 (ours is the strictest possible).
            Some(0) => assert_eq!(current_cpu_latency_us().expect("readable"), 0),
            _ => assert!(out.warning().expect("warning").contains("CPU latency")),
        }
    }

    #[test]
    fn fifo_in_a_thread_is_granted_or_explained() {
        // Run in a throw-away thread so the test harness thread keeps normal scheduling.
        let out = std::thread::spawn(|| {
            let out = apply(&RtRequest {
                fifo_priority: Some(10),
                ..Default::default()
            });
            (out.clone(), current_policy())
        })
        .join()
        .expect("thread");
        match out.0.fifo_priority {
            Some(10) => assert_eq!(out.1, libc::SCHED_FIFO),
            _ => assert!(out.0.warning().expect("warning").contains("SCHED_FIFO")),
        }
    }

    #[test]
    fn background_priority_is_left_again() {
        std::thread::spawn(|| {
            let before = current_nice();
            let (during, warning) = at_background_priority(before + 5, current_nice);
            assert_eq!(warning, None);
            // Lowered only where the way back is allowed (root here); back afterwards either way.
            assert!(during == before + 5 || during == before, "{during}");
            assert_eq!(current_nice(), before);
        })
        .join()
        .expect("thread");
    }
}
