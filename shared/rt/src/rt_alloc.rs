//! A global allocator that keeps the 10 ms path off the system allocator.
//!
//! iceoryx2 0.10 allocates one small block (an `Rc` of 48 bytes) for every sample a publisher
//! loans, and frees it when the sample is sent. Everything else on our control path is
//! allocation-free. [`RtAllocator`] serves such small blocks from a per-thread pool reserved at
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

/// Size of a pool block; requests up to this size (and alignment up to [`BLOCK_ALIGN`]) are pooled.
pub const BLOCK_SIZE: usize = 64;
/// Largest alignment a pool block satisfies.
pub const BLOCK_ALIGN: usize = 64;
/// Number of threads that can own a pool.
const SLOTS: usize = 16;
const NO_SLOT: usize = usize::MAX;

#[repr(C)]
struct FreeBlock {
    next: *mut FreeBlock,
}

/// One thread's pool: an address range and a free list. Only the owner pops (so the Treiber
/// stack has no ABA problem); any thread may push a block back.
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
    static MY_SLOT: Cell<usize> = const { Cell::new(NO_SLOT) };
    static SYSTEM_ALLOCS: Cell<u64> = const { Cell::new(0) };
    static POOL_ALLOCS: Cell<u64> = const { Cell::new(0) };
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

/// Reserves a pool of `blocks` blocks for the calling thread. Call it once, at start-up, on each
/// thread that runs a 10 ms loop. Only effective when [`RtAllocator`] is the global allocator.
pub fn reserve_pool_for_this_thread(blocks: usize) -> Result<(), PoolError> {
    if MY_SLOT.with(|s| s.get()) != NO_SLOT {
        return Err(PoolError::AlreadyReserved);
    }
    let idx = CLAIMED.fetch_add(1, Ordering::SeqCst);
    if idx >= SLOTS {
        return Err(PoolError::NoSlotLeft);
    }
    let blocks = blocks.max(1);
    let layout = Layout::from_size_align(blocks * BLOCK_SIZE, BLOCK_ALIGN)
        .map_err(|_| PoolError::OutOfMemory)?;
    // SAFETY: non-zero size; the arena lives for the rest of the process (never freed).
    let arena = unsafe { System.alloc_zeroed(layout) };
    if arena.is_null() {
        return Err(PoolError::OutOfMemory);
    }
    // Thread the free list through the blocks (this also touches every page).
    let mut head: *mut FreeBlock = null_mut();
    for i in (0..blocks).rev() {
        // SAFETY: i < blocks, so the block lies inside the arena and is suitably aligned.
        let b = unsafe { arena.add(i * BLOCK_SIZE) }.cast::<FreeBlock>();
        // SAFETY: b points to BLOCK_SIZE writable bytes we own.
        unsafe { b.write(FreeBlock { next: head }) };
        head = b;
    }
    let slot = &REGISTRY[idx];
    slot.head.store(head, Ordering::Release);
    slot.end
        .store(arena as usize + blocks * BLOCK_SIZE, Ordering::Release);
    slot.start.store(arena as usize, Ordering::Release);
    MY_SLOT.with(|s| s.set(idx));
    Ok(())
}

/// (system allocations, pool allocations) made by the calling thread so far.
pub fn thread_counts() -> (u64, u64) {
    (
        SYSTEM_ALLOCS.with(|n| n.get()),
        POOL_ALLOCS.with(|n| n.get()),
    )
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

// SAFETY: pooled blocks are BLOCK_SIZE bytes aligned to BLOCK_ALIGN, handed out only for layouts
// that fit, returned to their own pool on dealloc (recognised by address); everything else is
// forwarded unchanged to the system allocator.
unsafe impl GlobalAlloc for RtAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() <= BLOCK_SIZE && layout.align() <= BLOCK_ALIGN {
            let idx = MY_SLOT.try_with(|s| s.get()).unwrap_or(NO_SLOT);
            if idx != NO_SLOT {
                let p = pop(&REGISTRY[idx]);
                if !p.is_null() {
                    bump(&POOL_ALLOCS);
                    return p;
                }
            }
        }
        bump(&SYSTEM_ALLOCS);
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
            reserve_pool_for_this_thread(2).expect("pool");
            assert_eq!(
                reserve_pool_for_this_thread(2),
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
                assert_eq!(thread_counts(), (1, 2));
                a.dealloc(p1, l);
                let p4 = a.alloc(l);
                assert_eq!(p4, p1, "a freed block is reused");
                let big = Layout::from_size_align(256, 8).expect("layout");
                let p5 = a.alloc(big);
                assert!(slot_of(p5).is_none(), "large requests go to the system");
                for (p, l) in [(p2, l), (p3, l), (p4, l), (p5, big)] {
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
            reserve_pool_for_this_thread(1).expect("pool");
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
