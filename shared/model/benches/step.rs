//! Per-tick cost of the stance model: streaming (pulse 1) versus rerunning the full
//! 187-sample window, measured in the same process on the same inputs.
//!
//! `cargo bench -p osl-model --bench step` (release profile). Prints p50/p99/max in µs, and the
//! heap allocations tract makes per tick (counted, not timed), which the 10 ms path must get rid of
//! before a TCN policy runs on it.

use std::time::Instant;

use osl_model::{
    ExecMode, Model, ModelCard, PAPER_FILTERS, PAPER_KERNEL, PAPER_LEVELS, Prediction, Provenance,
    Requirements, Role, TcnWeights, tcn_onnx_bytes,
};

// The services' allocator: counts, per thread, what reaches the system allocator and what its
// pools serve (counts, not times: nothing is asserted here).
#[global_allocator]
static ALLOC: osl_rt::rt_alloc::RtAllocator = osl_rt::rt_alloc::RtAllocator;

/// (system, pool) allocations per tick over 100 ticks on the calling thread.
fn allocs_per_tick(m: &mut Model, inputs: &[Vec<f32>]) -> (f64, f64) {
    let (s0, p0) = osl_rt::rt_alloc::thread_counts();
    for x in &inputs[..100] {
        std::hint::black_box(m.step(x).expect("step runs"));
    }
    let (s1, p1) = osl_rt::rt_alloc::thread_counts();
    ((s1 - s0) as f64 / 100.0, (p1 - p0) as f64 / 100.0)
}

const WARMUP: usize = 200;
const TICKS: usize = 3000;

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn measure(model: &mut Model, inputs: &[Vec<f32>]) -> Vec<f64> {
    let mut times = Vec::with_capacity(inputs.len());
    for (t, x) in inputs.iter().enumerate() {
        let start = Instant::now();
        let y = model.step(x).expect("step runs");
        std::hint::black_box(y);
        if t >= WARMUP {
            times.push(start.elapsed().as_secs_f64() * 1e6);
        }
    }
    times.sort_by(f64::total_cmp);
    times
}

fn main() {
    let role = Role::Stance;
    let w = TcnWeights::random(
        0,
        role.channels().len(),
        role.output_count(),
        PAPER_FILTERS,
        PAPER_KERNEL,
        PAPER_LEVELS,
    );
    let onnx = tcn_onnx_bytes(&w).expect("valid weights");
    let c = w.in_ch();
    let card = ModelCard::for_role(
        role,
        &onnx,
        w.receptive_field(),
        vec![0.0; c],
        vec![1.0; c],
        Prediction::Lead { lead_s: 0.04 },
        Provenance {
            description: "benchmark, random weights".into(),
            metrics: vec![],
            ..Default::default()
        },
    );
    let req = Requirements::paper(role);
    // A deterministic, non-constant input so no op sees a degenerate case.
    let inputs: Vec<Vec<f32>> = (0..WARMUP + TICKS)
        .map(|t| {
            (0..c)
                .map(|i| ((t * 7 + i * 13) as f32 * 0.01).sin())
                .collect()
        })
        .collect();

    let mut stream =
        Model::from_bytes(&onnx, card.clone(), &req, ExecMode::Streaming).expect("stream loads");
    let mut window =
        Model::from_bytes(&onnx, card, &req, ExecMode::FullWindow).expect("window loads");
    let s = measure(&mut stream, &inputs);
    let f = measure(&mut window, &inputs);
    // This thread has no pool: everything goes to the system allocator.
    let (sa, _) = allocs_per_tick(&mut stream, &inputs);
    let (fa, _) = allocs_per_tick(&mut window, &inputs);
    // A thread with the services' pool, as the 10 ms thread of osl-infer would have.
    let pooled = std::thread::scope(|sc| {
        sc.spawn(|| {
            osl_rt::rt_alloc::reserve_pool_for_this_thread([256, 256, 128, 32, 8]).expect("pool");
            (
                allocs_per_tick(&mut stream, &inputs),
                allocs_per_tick(&mut window, &inputs),
            )
        })
        .join()
        .expect("pooled thread")
    });
    println!(
        "stance TCN 28->2, k=4, 5 levels, 64 filters, {TICKS} ticks after {WARMUP} warm-up, one thread"
    );
    for (name, t) in [("streaming (pulse 1)", &s), ("full window (187)", &f)] {
        println!(
            "{name:>20}: p50 {:8.1} µs  p99 {:8.1} µs  max {:8.1} µs",
            percentile(t, 0.5),
            percentile(t, 0.99),
            percentile(t, 1.0)
        );
    }
    println!("heap allocations per tick without a pool: streaming {sa:.1}, full window {fa:.1}");
    println!(
        "with the services' pool (system / pool): streaming {:.1} / {:.1}, full window {:.1} / {:.1}",
        pooled.0.0, pooled.0.1, pooled.1.0, pooled.1.1
    );
    println!(
        "full window / streaming: p50 {:.1}x  p99 {:.1}x",
        percentile(&f, 0.5) / percentile(&s, 0.5),
        percentile(&f, 0.99) / percentile(&s, 0.99)
    );
}
