//! Which bus operations of the 10 ms path allocate once connections are established.
//!
//! Receiving, waiting and connection updates allocate nothing. Publishing allocates exactly one
//! block per sample inside iceoryx2 0.10 (`loan_uninit` wraps every loaned chunk in an `Rc`); this
//! test pins that number so any further allocation on the path is caught.
use osl_ipc::{Bus, samples_sent_by_this_thread, topic};
use osl_msgs::SensorFrame;
use osl_rt::alloc_count::{CountingAllocator, count_allocations};

#[global_allocator]
static A: CountingAllocator = CountingAllocator;

#[test]
fn bus_operations_allocate_only_the_iceoryx2_loan() {
    let prefix = format!("tna{}", std::process::id());
    let a = Bus::open(&prefix, "a").expect("bus");
    let b = Bus::open(&prefix, "b").expect("bus");
    let p = a
        .publisher::<SensorFrame>(&topic::SENSOR_FRAME)
        .expect("pub");
    let s = b
        .subscriber::<SensorFrame>(&topic::SENSOR_FRAME)
        .expect("sub");
    p.update_connections();
    let f = SensorFrame::default();
    for _ in 0..10 {
        p.send(&f).expect("send");
        let _ = s.wait_until(osl_rt::now_ns() + 1_000_000);
        let _ = s.latest();
    }
    let sent0 = samples_sent_by_this_thread();
    let (_, n_send) = count_allocations(|| {
        for _ in 0..100 {
            p.send(&f).expect("send");
        }
    });
    assert_eq!(samples_sent_by_this_thread() - sent0, 100);
    let (_, n_wait) = count_allocations(|| {
        for _ in 0..100 {
            let _ = s.wait_until(osl_rt::now_ns() + 1_000);
        }
    });
    let (_, n_recv) = count_allocations(|| {
        for _ in 0..100 {
            let _ = s.try_recv();
        }
    });
    let (_, n_upd) = count_allocations(|| {
        for _ in 0..100 {
            p.update_connections();
            s.update_connections();
        }
    });
    assert_eq!(
        (n_send, n_wait, n_recv, n_upd),
        (100, 0, 0, 0),
        "send (one iceoryx2 loan each), wait, receive, update_connections"
    );
}

#[test]
fn waits_end_at_tiny_and_past_deadlines() {
    // iceoryx2's own timed_wait would block forever on a sub-microsecond timeout.
    let prefix = format!("tnb{}", std::process::id());
    let b = Bus::open(&prefix, "b").expect("bus");
    let s = b
        .subscriber::<SensorFrame>(&topic::SENSOR_FRAME)
        .expect("sub");
    for rem in [0u64, 1, 500, 999, 1_000, 1_500] {
        let t = osl_rt::now_ns() + rem;
        assert_eq!(s.wait_until(t).expect("wait"), osl_ipc::Wake::Deadline);
    }
    assert_eq!(s.wait_until(0).expect("wait"), osl_ipc::Wake::Deadline);
}
