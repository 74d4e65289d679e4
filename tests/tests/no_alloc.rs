//! The 10 ms paths of hwio and infer make no system allocation after warm-up.
//!
//! The only allocation on the path is the block iceoryx2 0.10 allocates inside every sample loan
//! (pinned by `shared/ipc/tests/no_alloc.rs`); with the services' allocator
//! (`osl_rt::rt_alloc::RtAllocator`, installed here as in the binaries) it is served from the
//! thread's pre-reserved pool. So: zero system allocations, and pool allocations exactly equal to
//! the samples published.
//!
//! The TCN policy is not covered yet: with both shipped models stepped per tick it was measured
//! at 8 system allocations per tick beyond the pool (open in issue 4).
//!
//! Both services run their real cycles over real iceoryx2 on a private stack, each in its own
//! thread (iceoryx2 ports are per thread, as they would be per process), while this thread plays
//! the supervisor and arms the stack. The counting allocator counts per thread, so each service's
//! count covers exactly its own cycles.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use osl_config::{Policy, RtConfig};
use osl_ipc::{Bus, topic};
use osl_msgs::{SupervisorState, SystemState};
use osl_rt::rt_alloc::{RtAllocator, reserve_pool_for_this_thread, thread_counts};
use osl_system_tests::{repo_root, unique_prefix};

#[global_allocator]
static A: RtAllocator = RtAllocator;

/// Runs `f`; returns its result with the system and pool allocations of this thread meanwhile.
fn count<R>(f: impl FnOnce() -> R) -> (R, u64, u64) {
    let (s0, p0) = thread_counts();
    let r = f();
    let (s1, p1) = thread_counts();
    (r, s1 - s0, p1 - p0)
}

const WARMUP: usize = 100;

const COUNTED: usize = 300;

struct Counts {
    applied: usize,
    answered: usize,
    hw_allocs: u64,
    hw_pooled: u64,
    hw_sent: u64,
    inf_allocs: u64,
    inf_pooled: u64,
    inf_sent: u64,
}

fn run_stack(policy: Policy) -> Counts {
    let cfg_path = repo_root().join("rt-config/sim.toml");
    let cfg = RtConfig::load(&cfg_path).expect("config");
    let prefix = unique_prefix("alloc");
    let bus = Bus::open(&prefix, "test-supervisor").expect("bus");
    let state = bus
        .publisher::<SupervisorState>(&topic::SUPERVISOR_STATE)
        .expect("state");
    let stop = Arc::new(AtomicBool::new(false));

    let (c1, p1, s1, f1) = (cfg.clone(), prefix.clone(), stop.clone(), cfg_path.clone());
    let infer = std::thread::spawn(move || {
        let mut inf = osl_infer::Infer::new(&c1, &f1, &p1, policy).expect("infer");
        reserve_pool_for_this_thread(osl_svc::RT_POOL_BLOCKS).expect("pool");
        let mut answered = 0usize;
        while answered < WARMUP && !s1.load(Ordering::Relaxed) {
            answered += usize::from(inf.cycle().is_some());
        }
        let sent0 = osl_ipc::samples_sent_by_this_thread();
        let (n, allocs, pooled) = count(|| {
            // Keep answering until hwio is done, so every counted hwio cycle has a partner.
            let mut n = 0usize;
            while !s1.load(Ordering::Relaxed) {
                n += usize::from(inf.cycle().is_some());
            }
            n
        });
        (
            n,
            allocs,
            pooled,
            osl_ipc::samples_sent_by_this_thread() - sent0,
        )
    });
    let (c2, p2) = (cfg.clone(), prefix.clone());
    let hwio = std::thread::spawn(move || {
        let backend = osl_hwio::sim_backend::SimBackend::from_config(&c2);
        let mut hw = osl_hwio::Hwio::new(&c2, &p2, backend).expect("hwio");
        reserve_pool_for_this_thread(osl_svc::RT_POOL_BLOCKS).expect("pool");
        hw.announce_ready();
        let mut applied_warm = 0;
        for _ in 0..WARMUP + 50 {
            let o = hw.cycle();
            applied_warm += usize::from(o.verdict == osl_control::gate::Verdict::Applied);
        }
        let sent0 = osl_ipc::samples_sent_by_this_thread();
        let (applied, allocs, pooled) = count(|| {
            let mut applied = 0usize;
            for _ in 0..COUNTED {
                let o = hw.cycle();
                applied += usize::from(o.verdict == osl_control::gate::Verdict::Applied);
            }
            applied
        });
        (
            applied_warm,
            applied,
            allocs,
            pooled,
            osl_ipc::samples_sent_by_this_thread() - sent0,
        )
    });

    // Arm the stack, as the supervisor would, until hwio is done.
    let mut s = SupervisorState {
        state: SystemState::Active as u8,
        ..Default::default()
    };
    while !hwio.is_finished() {
        s.seq += 1;
        s.t_mono_ns = osl_rt::now_ns();
        state.update_connections();
        let _ = state.send(&s);
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let (_, applied, hw_allocs, hw_pooled, hw_sent) = hwio.join().expect("hwio thread");
    stop.store(true, Ordering::Relaxed);
    let (answered, inf_allocs, inf_pooled, inf_sent) = infer.join().expect("infer thread");
    Counts {
        applied,
        answered,
        hw_allocs,
        hw_pooled,
        hw_sent,
        inf_allocs,
        inf_pooled,
        inf_sent,
    }
}

fn check_common(c: &Counts) {
    let Counts {
        applied,
        answered,
        hw_allocs,
        hw_pooled,
        hw_sent,
        inf_allocs,
        inf_sent,
        ..
    } = *c;
    assert!(
        applied >= COUNTED / 2,
        "the counted hwio cycles applied policy commands ({applied}/{COUNTED})"
    );
    assert!(
        answered >= COUNTED,
        "infer answered frames while counted ({answered})"
    );
    // One frame per cycle plus a status every 10 cycles; each answer is a command and an estimate.
    assert!(hw_sent >= COUNTED as u64 && inf_sent >= 2 * answered as u64);
    assert_eq!(hw_allocs, 0, "hwio: system allocations in {COUNTED} cycles");
    assert_eq!(
        inf_allocs, 0,
        "infer: system allocations in {answered} cycles"
    );
    assert_eq!(
        hw_pooled, hw_sent,
        "hwio: pool allocations other than the iceoryx2 loans"
    );
}

#[test]
fn hwio_and_infer_cycles_do_not_allocate_impedance() {
    let c = run_stack(Policy::Impedance);
    check_common(&c);
    assert_eq!(
        c.inf_pooled, c.inf_sent,
        "infer: pool allocations other than the iceoryx2 loans"
    );
}
