//! The counting allocator sees allocations and nothing else.
use osl_rt::alloc_count::{CountingAllocator, count_allocations};

#[global_allocator]
static A: CountingAllocator = CountingAllocator;

#[test]
fn counts_allocations_of_this_thread_only() {
    let ((), n) = count_allocations(|| {
        let v: Vec<u8> = Vec::with_capacity(64);
        std::hint::black_box(&v);
    });
    assert_eq!(n, 1);
    let mut h = osl_rt::Histogram::new();
    let ((), n) = count_allocations(|| {
        for i in 0..1000 {
            h.record(i);
        }
        std::hint::black_box(h.quantile(0.99));
    });
    assert_eq!(n, 0, "recording into a histogram does not allocate");
}
