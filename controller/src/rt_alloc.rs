//! A global allocator that keeps the hard loop off the system heap.
//!
//! iceoryx2 0.10 allocates one small `Rc` per loaned sample (its per-sample shared state,
//! freed again at `send`), so every publish — controller state, abort events, frames on the
//! virtual CAN bus — would call `malloc` inside the loop. The loop thread marks its cyclic
//! phase with [`CyclicSection`]; while a thread is in it, every allocation of at most
//! [`BLOCK_BYTES`] is served from a pre-allocated, lock-free pool of fixed blocks (O(1), no
//! system call, no lock), and anything that would still reach the system allocator is
//! counted in [`RtAllocStats::system_allocations_in_cyclic`]. `tests/no_alloc.rs` runs the
//! real loop over real transports and asserts that count stays at zero.
//!
//! Outside cyclic sections, and for every other thread, allocation is the system's.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::{Cell, UnsafeCell};
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};

/// Size of one pool block (iceoryx2's sample state is well below this).
pub const BLOCK_BYTES: usize = 128;
/// Number of blocks: far more than the samples a loop iteration holds at once.
pub const BLOCKS: usize = 1024;
const BLOCK_ALIGN: usize = 64;

#[repr(C, align(64))]
struct Block([u8; BLOCK_BYTES]);

struct Pool {
    blocks: UnsafeCell<[Block; BLOCKS]>,
    /// `next[i]`: index + 1 of the block after `i` in the free list (0 = end).
    next: [AtomicU32; BLOCKS],
    /// Free-list head: low 32 bits index + 1 (0 = empty), high 32 bits an ABA tag.
    head: AtomicU64,
    initialised: AtomicU32,
}

// SAFETY: blocks are handed out exclusively through the atomic free list.
unsafe impl Sync for Pool {}

static POOL: Pool = Pool {
    blocks: UnsafeCell::new([const { Block([0; BLOCK_BYTES]) }; BLOCKS]),
    next: [const { AtomicU32::new(0) }; BLOCKS],
    head: AtomicU64::new(0),
    initialised: AtomicU32::new(0),
};

static POOL_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static POOL_EXHAUSTED: AtomicU64 = AtomicU64::new(0);
static SYSTEM_IN_CYCLIC: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static CYCLIC: Cell<bool> = const { Cell::new(false) };
}

fn in_cyclic() -> bool {
    CYCLIC.try_with(Cell::get).unwrap_or(false)
}

impl Pool {
    fn base(&self) -> usize {
        self.blocks.get() as usize
    }

    fn contains(&self, ptr: *mut u8) -> bool {
        let p = ptr as usize;
        p >= self.base() && p < self.base() + BLOCKS * BLOCK_BYTES
    }

    /// Links every block into the free list once (first use, any thread).
    fn ensure_initialised(&self) {
        if self.initialised.load(Ordering::Acquire) == 2 {
            return;
        }
        if self
            .initialised
            .compare_exchange(0, 1, Ordering::AcqRel, Ordering::Acquire)
            .is_ok()
        {
            for i in 0..BLOCKS {
                let next = if i + 1 < BLOCKS { i as u32 + 2 } else { 0 };
                self.next[i].store(next, Ordering::Relaxed);
            }
            self.head.store(1, Ordering::Release);
            self.initialised.store(2, Ordering::Release);
        } else {
            while self.initialised.load(Ordering::Acquire) != 2 {
                core::hint::spin_loop();
            }
        }
    }

    fn pop(&self) -> Option<*mut u8> {
        self.ensure_initialised();
        let mut head = self.head.load(Ordering::Acquire);
        loop {
            let index = (head & 0xFFFF_FFFF) as u32;
            if index == 0 {
                return None;
            }
            let next = self.next[index as usize - 1].load(Ordering::Relaxed) as u64;
            let tag = (head >> 32).wrapping_add(1);
            match self.head.compare_exchange_weak(
                head,
                (tag << 32) | next,
                Ordering::AcqRel,
                Ordering::Acquire,
            ) {
                Ok(_) => {
                    return Some((self.base() + (index as usize - 1) * BLOCK_BYTES) as *mut u8);
                }
                Err(actual) => head = actual,
            }
        }
    }

    fn push(&self, ptr: *mut u8) {
        let index = ((ptr as usize - self.base()) / BLOCK_BYTES) as u32 + 1;
        let mut head = self.head.load(Ordering::Acquire);
        loop {
            self.next[index as usize - 1].store((head & 0xFFFF_FFFF) as u32, Ordering::Relaxed);
            let tag = (head >> 32).wrapping_add(1);
            match self.head.compare_exchange_weak(
                head,
                (tag << 32) | index as u64,
                Ordering::AcqRel,
                Ordering::Acquire,
            ) {
                Ok(_) => return,
                Err(actual) => head = actual,
            }
        }
    }
}

/// Called for every allocation that reaches the system heap inside a cyclic section: set a
/// debugger breakpoint here (`break markcell_system_allocation_in_cyclic`) to see who did it.
#[inline(never)]
#[unsafe(no_mangle)]
pub extern "C" fn markcell_system_allocation_in_cyclic(size: usize) {
    core::hint::black_box(size);
}

fn system_allocation_in_cyclic(size: usize) {
    markcell_system_allocation_in_cyclic(size);
}

/// The allocator; install with `#[global_allocator]` in the controller's binaries.
pub struct RtAllocator;

fn fits(layout: Layout) -> bool {
    layout.size() <= BLOCK_BYTES && layout.align() <= BLOCK_ALIGN
}

// SAFETY: pool blocks are exclusive (atomic free list), aligned to 64 and 128 bytes long, so
// they satisfy every layout `fits` accepts; everything else goes to the system allocator.
unsafe impl GlobalAlloc for RtAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if in_cyclic() {
            if fits(layout)
                && let Some(p) = POOL.pop()
            {
                POOL_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
                return p;
            }
            if fits(layout) {
                POOL_EXHAUSTED.fetch_add(1, Ordering::Relaxed);
            }
            SYSTEM_IN_CYCLIC.fetch_add(1, Ordering::Relaxed);
            system_allocation_in_cyclic(layout.size());
        }
        // SAFETY: same contract as our caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if POOL.contains(ptr) {
            POOL.push(ptr);
        } else {
            // SAFETY: not a pool block, so it came from the system allocator.
            unsafe { System.dealloc(ptr, layout) }
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if POOL.contains(ptr) || in_cyclic() {
            // SAFETY: the caller guarantees a valid layout for new_size.
            let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
            // SAFETY: forwarded contracts; copy the smaller of the two sizes.
            unsafe {
                let new = self.alloc(new_layout);
                if !new.is_null() {
                    core::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size));
                    self.dealloc(ptr, layout);
                }
                return new;
            }
        }
        // SAFETY: a system block outside cyclic sections.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Counters since process start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RtAllocStats {
    /// Allocations served from the pool inside cyclic sections.
    pub pool_allocations: u64,
    /// Small allocations that found the pool empty.
    pub pool_exhausted: u64,
    /// Allocations inside cyclic sections that reached the system allocator. Must stay 0.
    pub system_allocations_in_cyclic: u64,
}

pub fn stats() -> RtAllocStats {
    RtAllocStats {
        pool_allocations: POOL_ALLOCATIONS.load(Ordering::Relaxed),
        pool_exhausted: POOL_EXHAUSTED.load(Ordering::Relaxed),
        system_allocations_in_cyclic: SYSTEM_IN_CYCLIC.load(Ordering::Relaxed),
    }
}

/// Marks the calling thread as inside the loop's cyclic phase until dropped.
pub struct CyclicSection {
    previous: bool,
}

impl CyclicSection {
    pub fn enter() -> Self {
        POOL.ensure_initialised();
        let previous = CYCLIC.with(|c| c.replace(true));
        Self { previous }
    }
}

impl Drop for CyclicSection {
    fn drop(&mut self) {
        let previous = self.previous;
        let _ = CYCLIC.try_with(|c| c.set(previous));
    }
}
