//! A global allocator that keeps the 10 ms path off the system allocator.
//!
//! iceoryx2 0.10 allocates one small block (an `Rc` of 48 bytes) for every sample a publisher
//! loans, and frees it when the sample is sent. Everything else on our control path is
//! allocation-free; tract, which runs the TCNs, allocates its op outputs on every run.
//! [`RtAllocator`] serves such blocks from per-thread pools of a few size classes reserved at
//! start-up ([`reserve_pool_for_this_thread`]): a pop or push on a lock-free free list, no lock,
//! no system call, no page fault (the pool is touched when reserved, and `mlockall` keeps it
//! resident). Threads without a pool, and requests that do not fit a block, go to the system
//! allocator unchanged.
//!
//! Per-thread counters ([`thread_counts`]) tell tests how many requests of the calling thread
//! reached the system allocator and how many the pool served, so a test can prove the cycle makes
//! no system allocation at all and that the pool use is exactly what it should be.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::ptr::null_mut;
use std::sync::atomic::{AtomicPtr, AtomicUsize, Ordering};

/// Block sizes of the pool's size classes; a request goes to the smallest class that holds it.
pub const CLASS_SIZES: [usize; CLASSES] = [64, 256, 1024, 4096, 16384];
/// Number of size classes.
pub const CLASSES: usize = 5;
/// Largest alignment a pool block satisfies.
pub const BLOCK_ALIGN: usize = 64;
/// Number of (thread, size class) pools the process can have.
const SLOTS: usize = 64;
const NO_SLOT: usize = usize::MAX;

#[repr(C)]
struct FreeBlock {
    next: *mut FreeBlock,
}

/// One thread's pool of one size class: an address range and a free list. Only the owner pops (so
/// the Treiber stack has no ABA problem); any thread may push a block back.
struct Slot {
    start: AtomicUsize,
    end: AtomicUsize,
    head: AtomicPtr<FreeBlock>,
}

#[allow(clippy::declare_interior_mutable_const)]
const EMPTY_SLOT: Slot = Slot {
    start: AtomicUsize::new(0),
    end: AtomicUsize::new(0),
    head: AtomicPtr::new(null_mut()),
};

static REGISTRY: [Slot; SLOTS] = [EMPTY_SLOT; SLOTS];
static CLAIMED: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    // `const` initialisation: touching these never allocates, which matters inside an allocator.
    static MY_SLOTS: [Cell<usize>; CLASSES] = const { [const { Cell::new(NO_SLOT) }; CLASSES] };
    static SYSTEM_ALLOCS: Cell<u64> = const { Cell::new(0) };
    static POOL_ALLOCS: Cell<u64> = const { Cell::new(0) };
    static SYSTEM_BY_CLASS: [Cell<u64>; CLASSES + 1] =
        const { [const { Cell::new(0) }; CLASSES + 1] };
}

/// Why a pool could not be reserved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoolError {
    /// This thread already has a pool.
    AlreadyReserved,
    /// Every pool slot is taken.
    NoSlotLeft,
    /// The system allocator refused the arena.
    OutOfMemory,
}

impl std::fmt::Display for PoolError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            PoolError::AlreadyReserved => "this thread already has a real-time pool",
            PoolError::NoSlotLeft => "all real-time pool slots are taken",
            PoolError::OutOfMemory => "the system allocator refused the real-time pool",
        })
    }
}

impl std::error::Error for PoolError {}

/// Reserves `blocks[c]` blocks of size `CLASS_SIZES[c]` for the calling thread. Call it once, at
/// start-up, on each thread that runs a 10 ms loop. Only effective when [`RtAllocator`] is the
/// global allocator.
pub fn reserve_pool_for_this_thread(blocks: [usize; CLASSES]) -> Result<(), PoolError> {
    if MY_SLOTS.with(|s| s.iter().any(|c| c.get() != NO_SLOT)) {
        return Err(PoolError::AlreadyReserved);
    }
    for (class, &n) in blocks.iter().enumerate() {
        if n == 0 {
            continue;
        }
        let idx = CLAIMED.fetch_add(1, Ordering::SeqCst);
        if idx >= SLOTS {
            return Err(PoolError::NoSlotLeft);
        }
        let size = CLASS_SIZES[class];
        let layout =
            Layout::from_size_align(n * size, BLOCK_ALIGN).map_err(|_| PoolError::OutOfMemory)?;
        // SAFETY: non-zero size; the arena lives for the rest of the process (never freed).
        let arena = unsafe { System.alloc_zeroed(layout) };
        if arena.is_null() {
            return Err(PoolError::OutOfMemory);
        }
        // Thread the free list through the blocks (this also touches every page).
        let mut head: *mut FreeBlock = null_mut();
        for i in (0..n).rev() {
            // SAFETY: i < n, so the block lies inside the arena; sizes are multiples of 64.
            let b = unsafe { arena.add(i * size) }.cast::<FreeBlock>();
            // SAFETY: b points to `size` writable bytes we own.
            unsafe { b.write(FreeBlock { next: head }) };
            head = b;
        }
        let slot = &REGISTRY[idx];
        slot.head.store(head, Ordering::Release);
        slot.end.store(arena as usize + n * size, Ordering::Release);
        slot.start.store(arena as usize, Ordering::Release);
        MY_SLOTS.with(|s| s[class].set(idx));
    }
    Ok(())
}

/// (system allocations, pool allocations) made by the calling thread so far.
pub fn thread_counts() -> (u64, u64) {
    (
        SYSTEM_ALLOCS.with(|n| n.get()),
        POOL_ALLOCS.with(|n| n.get()),
    )
}

/// The calling thread's system allocations by the size class they would have used (index
/// `CLASSES`: larger than every class or over-aligned), so a test that finds system allocations
/// can say which pool class ran dry.
pub fn thread_system_allocs_by_class() -> [u64; CLASSES + 1] {
    SYSTEM_BY_CLASS.with(|c| std::array::from_fn(|i| c[i].get()))
}

fn bump(c: &'static std::thread::LocalKey<Cell<u64>>) {
    let _ = c.try_with(|n| n.set(n.get() + 1));
}

fn slot_of(ptr: *mut u8) -> Option<&'static Slot> {
    let p = ptr as usize;
    let n = CLAIMED.load(Ordering::Acquire).min(SLOTS);
    REGISTRY[..n].iter().find(|s| {
        let start = s.start.load(Ordering::Acquire);
        start != 0 && p >= start && p < s.end.load(Ordering::Acquire)
    })
}

fn pop(slot: &Slot) -> *mut u8 {
    let mut head = slot.head.load(Ordering::Acquire);
    while !head.is_null() {
        // SAFETY: head is a free block of this pool; only the owner thread pops, so it cannot be
        // handed out concurrently and its `next` is stable while it is on the list.
        let next = unsafe { (*head).next };
        match slot
            .head
            .compare_exchange_weak(head, next, Ordering::AcqRel, Ordering::Acquire)
        {
            Ok(_) => return head.cast(),
            Err(h) => head = h,
        }
    }
    null_mut()
}

fn push(slot: &Slot, ptr: *mut u8) {
    let b = ptr.cast::<FreeBlock>();
    let mut head = slot.head.load(Ordering::Acquire);
    loop {
        // SAFETY: the block was handed out by this pool and is being freed: we own its bytes.
        unsafe { (*b).next = head };
        match slot
            .head
            .compare_exchange_weak(head, b, Ordering::AcqRel, Ordering::Acquire)
        {
            Ok(_) => return,
            Err(h) => head = h,
        }
    }
}

/// The system allocator plus per-thread pools for small blocks (see the module docs).
pub struct RtAllocator;

// SAFETY: pooled blocks are CLASS_SIZES[c] bytes aligned to BLOCK_ALIGN, handed out only for
// layouts that fit, returned to their own pool on dealloc (recognised by address); everything else
// is forwarded unchanged to the system allocator.
unsafe impl GlobalAlloc for RtAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let mut class = CLASSES;
        if layout.align() <= BLOCK_ALIGN
            && let Some(c) = CLASS_SIZES.iter().position(|&c| layout.size() <= c)
        {
            class = c;
            let idx = MY_SLOTS.try_with(|s| s[c].get()).unwrap_or(NO_SLOT);
            if idx != NO_SLOT {
                let p = pop(&REGISTRY[idx]);
                if !p.is_null() {
                    bump(&POOL_ALLOCS);
                    return p;
                }
            }
        }
        bump(&SYSTEM_ALLOCS);
        let _ = SYSTEM_BY_CLASS.try_with(|c| c[class].set(c[class].get() + 1));
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        match slot_of(ptr) {
            Some(slot) => push(slot, ptr),
            // SAFETY: not a pool block, so it came from the system allocator with this layout.
            None => unsafe { System.dealloc(ptr, layout) },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pool_blocks_are_reused_and_exhaustion_falls_back() {
        // Not installed as the global allocator here: exercise it directly.
        std::thread::spawn(|| {
            let a = RtAllocator;
            reserve_pool_for_this_thread([2, 0, 0, 0, 1]).expect("pool");
            assert_eq!(
                reserve_pool_for_this_thread([2, 0, 0, 0, 0]),
                Err(PoolError::AlreadyReserved)
            );
            let l = Layout::from_size_align(48, 8).expect("layout");
            // SAFETY: valid layouts; every pointer is freed with its layout below.
            unsafe {
                let p1 = a.alloc(l);
                let p2 = a.alloc(l);
                let p3 = a.alloc(l); // pool of 2 exhausted: system
                assert!(slot_of(p1).is_some() && slot_of(p2).is_some());
                assert!(slot_of(p3).is_none());
                assert_eq!(p1 as usize % BLOCK_ALIGN, 0);
                assert_eq!(p2 as usize - p1 as usize, CLASS_SIZES[0]);
                assert_eq!(thread_counts(), (1, 2));
                a.dealloc(p1, l);
                let p4 = a.alloc(l);
                assert_eq!(p4, p1, "a freed block is reused");
                let mid = Layout::from_size_align(256, 8).expect("layout");
                let p5 = a.alloc(mid);
                assert!(
                    slot_of(p5).is_none(),
                    "a class without a pool goes to the system"
                );
                let big = Layout::from_size_align(10_000, 16).expect("layout");
                let p6 = a.alloc(big);
                assert!(
                    slot_of(p6).is_some(),
                    "the 16 KiB class serves a 10 kB request"
                );
                let huge = Layout::from_size_align(20_000, 16).expect("layout");
                let p7 = a.alloc(huge);
                assert!(slot_of(p7).is_none(), "larger than every class: system");
                assert_eq!(thread_counts(), (3, 4));
                assert_eq!(thread_system_allocs_by_class(), [1, 1, 0, 0, 0, 1]);
                for (p, l) in [(p2, l), (p3, l), (p4, l), (p5, mid), (p6, big), (p7, huge)] {
                    a.dealloc(p, l);
                }
            }
        })
        .join()
        .expect("thread");
    }

    #[test]
    fn blocks_freed_by_another_thread_return_to_their_pool() {
        let (tx, rx) = std::sync::mpsc::channel::<usize>();
        let owner = std::thread::spawn(move || {
            let a = RtAllocator;
            reserve_pool_for_this_thread([1, 0, 0, 0, 0]).expect("pool");
            let l = Layout::from_size_align(32, 8).expect("layout");
            // SAFETY: valid layout.
            let p = unsafe { a.alloc(l) };
            assert!(slot_of(p).is_some());
            tx.send(p as usize).expect("send");
            std::thread::sleep(std::time::Duration::from_millis(50));
            // SAFETY: valid layout; the block came back to our pool.
            let q = unsafe { a.alloc(l) };
            assert_eq!(q, p);
            // SAFETY: freeing what we allocated.
            unsafe { a.dealloc(q, l) };
        });
        let p = rx.recv().expect("recv") as *mut u8;
        // SAFETY: the owner handed the block over and does not touch it until we freed it.
        unsafe { RtAllocator.dealloc(p, Layout::from_size_align(32, 8).expect("layout")) };
        owner.join().expect("owner");
    }
}
