//! The 10 ms paths of hwio and infer make no system allocation after warm-up.
//!
//! The only allocation on the path is the block iceoryx2 0.10 allocates inside every sample loan
//! (pinned by `shared/ipc/tests/no_alloc.rs`); with the services' allocator
//! (`osl_rt::rt_alloc::RtAllocator`, installed here as in the binaries) it is served from the
//! thread's pre-reserved pool. So: zero system allocations, and pool allocations exactly equal to
//! the samples published.
//!
//! The TCN policy additionally allocates inside tract on every `run` (each op's output tensor,
//! the per-turn value table): with the pool those are pool allocations too, so for it the claim
//! is zero system allocations, with both shipped models stepped on every tick.
//!
//! Both services run their real cycles over real iceoryx2 on a private stack, each in its own
//! thread (iceoryx2 ports are per thread, as they would be per process), while this thread plays
//! the supervisor and arms the stack. The counting allocator counts per thread, so each service's
//! count covers exactly its own cycles.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use osl_config::{Policy, RtConfig, WaitCfg};
use osl_ipc::{Bus, topic};
use osl_msgs::{SupervisorState, SystemState};
use osl_rt::rt_alloc::{
    RtAllocator, reserve_pool_for_this_thread, thread_counts, thread_system_allocs_by_class,
};
use osl_system_tests::{repo_root, unique_prefix};

#[global_allocator]
static A: RtAllocator = RtAllocator;

/// What one thread allocated while counted.
#[derive(Debug, Clone, Copy)]
struct Allocs {
    system: u64,
    pooled: u64,
    /// System allocations by the pool class that ran dry (last: larger than every class).
    system_by_class: [u64; osl_rt::rt_alloc::CLASSES + 1],
}

/// Runs `f`; returns its result with the allocations of this thread meanwhile.
fn count<R>(f: impl FnOnce() -> R) -> (R, Allocs) {
    let (s0, p0) = thread_counts();
    let c0 = thread_system_allocs_by_class();
    let r = f();
    let (s1, p1) = thread_counts();
    let c1 = thread_system_allocs_by_class();
    let a = Allocs {
        system: s1 - s0,
        pooled: p1 - p0,
        system_by_class: std::array::from_fn(|i| c1[i] - c0[i]),
    };
    (r, a)
}

const WARMUP: usize = 100;

const COUNTED: usize = 300;

struct Counts {
    applied: usize,
    answered: usize,
    hw: Allocs,
    hw_sent: u64,
    inf: Allocs,
    inf_sent: u64,
}

fn run_stack(policy: Policy) -> Counts {
    run_stack_on("rt-config/sim.toml", policy, |_| {})
}

/// [`run_stack`] on the config `config` (relative to the repository), changed by `tweak`.
fn run_stack_on(config: &str, policy: Policy, tweak: fn(&mut RtConfig)) -> Counts {
    let cfg_path = repo_root().join(config);
    let mut cfg = RtConfig::load(&cfg_path).expect("config");
    tweak(&mut cfg);
    let prefix = unique_prefix("alloc");
    let bus = Bus::open(&prefix, "test-supervisor").expect("bus");
    let state = bus
        .publisher::<SupervisorState>(&topic::SUPERVISOR_STATE)
        .expect("state");
    let stop = Arc::new(AtomicBool::new(false));

    let (c1, p1, s1, f1) = (cfg.clone(), prefix.clone(), stop.clone(), cfg_path.clone());
    let infer = std::thread::spawn(move || {
        let mut inf = osl_infer::Infer::new(&c1, &f1, &p1, "osl-infer", policy).expect("infer");
        reserve_pool_for_this_thread(osl_svc::rt_pool_blocks(&c1)).expect("pool");
        let mut answered = 0usize;
        while answered < WARMUP && !s1.load(Ordering::Relaxed) {
            answered += usize::from(inf.cycle().is_some());
        }
        let sent0 = osl_ipc::samples_sent_by_this_thread();
        let (n, allocs) = count(|| {
            // Keep answering until hwio is done, so every counted hwio cycle has a partner.
            let mut n = 0usize;
            while !s1.load(Ordering::Relaxed) {
                n += usize::from(inf.cycle().is_some());
            }
            n
        });
        (n, allocs, osl_ipc::samples_sent_by_this_thread() - sent0)
    });
    let (c2, p2) = (cfg.clone(), prefix.clone());
    let hwio = std::thread::spawn(move || {
        let backend = osl_backends::SimBackend::from_config(&c2).expect("[sim]");
        let mut hw = osl_hwio::Hwio::new(&c2, &p2, backend).expect("hwio");
        reserve_pool_for_this_thread(osl_svc::rt_pool_blocks(&c2)).expect("pool");
        hw.announce_ready();
        for _ in 0..WARMUP + 50 {
            hw.cycle();
        }
        let sent0 = osl_ipc::samples_sent_by_this_thread();
        let (applied, allocs) = count(|| {
            let mut applied = 0usize;
            for _ in 0..COUNTED {
                let o = hw.cycle();
                applied += usize::from(o.verdict == osl_control::gate::Verdict::Applied);
            }
            applied
        });
        (
            applied,
            allocs,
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
    let (applied, hw, hw_sent) = hwio.join().expect("hwio thread");
    stop.store(true, Ordering::Relaxed);
    let (answered, inf, inf_sent) = infer.join().expect("infer thread");
    Counts {
        applied,
        answered,
        hw,
        hw_sent,
        inf,
        inf_sent,
    }
}

fn check_common(c: &Counts) {
    let Counts {
        applied,
        answered,
        hw,
        hw_sent,
        inf,
        inf_sent,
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
    assert_eq!(
        hw.system, 0,
        "hwio: system allocations in {COUNTED} cycles (by pool class: {:?})",
        hw.system_by_class
    );
    assert_eq!(
        inf.system, 0,
        "infer: system allocations in {answered} cycles (by pool class: {:?})",
        inf.system_by_class
    );
    assert_eq!(
        hw.pooled, hw_sent,
        "hwio: pool allocations other than the iceoryx2 loans"
    );
}

#[test]
fn hwio_and_infer_cycles_do_not_allocate_impedance() {
    let c = run_stack(Policy::Impedance);
    check_common(&c);
    assert_eq!(
        c.inf.pooled, c.inf_sent,
        "infer: pool allocations other than the iceoryx2 loans"
    );
}

#[test]
fn hwio_and_infer_cycles_do_not_allocate_tcn() {
    // As shipped: hwio polls for the command, infer polls for the frame after its warm ticks
    // (scratch ticks, then the twin state caught up and swapped in; docs/architecture.md §2).
    let cfg = RtConfig::load(&repo_root().join("rt-config/sim.toml")).expect("config");
    let infer = cfg.process("osl-infer").expect("infer");
    assert!(
        matches!(infer.wait, WaitCfg::Poll { warm_ticks, .. } if warm_ticks > 0),
        "sim.toml's infer warms its tick: {:?}",
        infer.wait
    );
    let c = run_stack(Policy::Tcn);
    check_common(&c);
    // tract's per-op tensors come from the pool: more pool blocks than published samples.
    assert!(
        c.inf.pooled > c.inf_sent,
        "the TCN tick ran tract ({} pooled, {} sent)",
        c.inf.pooled,
        c.inf_sent
    );
}

/// With the output envelope on, hwio's cycle judges every command against the table and still
/// allocates nothing.
#[test]
fn hwio_with_the_output_envelope_does_not_allocate() {
    let cfg = RtConfig::load(&repo_root().join("rt-config/envelope.toml")).expect("config");
    assert!(cfg.envelope_table.is_some(), "the envelope is on");
    let c = run_stack_on("rt-config/envelope.toml", Policy::Impedance, |_| {});
    check_common(&c);
}

/// hwio and infer waiting on their input's event (`wait = { mode = "event" }`, the default of
/// `[[process]].wait`): still no system allocation. (sim.toml ships polling with three warm
/// ticks: the tests above.)
#[test]
fn event_waiting_cycles_do_not_allocate_tcn() {
    let c = run_stack_on("rt-config/sim.toml", Policy::Tcn, |cfg| {
        for p in cfg.processes.iter_mut() {
            p.wait = WaitCfg::Event;
        }
    });
    check_common(&c);
    assert!(c.inf.pooled > c.inf_sent, "the TCN tick ran tract");
}
