//! A counting global allocator: proves that the control cycle allocates
//! nothing after start-up. Allocations are counted only on a thread while it
//! is inside a [`CycleScope`] (the cycle) or a [`ReceiverScope`] (the
//! tracker and scanner receiver threads: receive, stamp, publish), each
//! kind on its own counter.
//!
//! Install it in a binary or test with
//! `#[global_allocator] static A: CountingAlloc = CountingAlloc;`.
//!
//! ```
//! use mobiscan_rt_control::alloc_count::{cycle_allocations, CycleScope};
//! let before = cycle_allocations();
//! {
//!     let _scope = CycleScope::enter();
//!     let x = 1 + 1; // no allocation
//!     assert_eq!(x, 2);
//! }
//! // Counting only works where CountingAlloc is the global allocator.
//! assert_eq!(cycle_allocations(), before);
//! ```

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

static CYCLE_ALLOCS: AtomicU64 = AtomicU64::new(0);
static RECEIVER_ALLOCS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static IN_CYCLE: Cell<bool> = const { Cell::new(false) };
    static IN_RECEIVER: Cell<bool> = const { Cell::new(false) };
}

/// The system allocator, counting allocations made inside a cycle scope.
#[derive(Debug, Clone, Copy)]
pub struct CountingAlloc;

fn note() {
    // `try_with` never allocates for a const-initialised Cell and fails
    // silently during thread teardown.
    let inside = IN_CYCLE.try_with(Cell::get).unwrap_or(false);
    if inside {
        CYCLE_ALLOCS.fetch_add(1, Ordering::Relaxed);
    }
    if IN_RECEIVER.try_with(Cell::get).unwrap_or(false) {
        RECEIVER_ALLOCS.fetch_add(1, Ordering::Relaxed);
    }
}

// SAFETY: delegates to `System`, only adding a counter.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Allocations counted inside cycle scopes so far (all threads).
pub fn cycle_allocations() -> u64 {
    CYCLE_ALLOCS.load(Ordering::Relaxed)
}

/// Allocations counted inside receiver scopes so far (all threads).
pub fn receiver_allocations() -> u64 {
    RECEIVER_ALLOCS.load(Ordering::Relaxed)
}

/// Marks the current thread as a sensor receiver past its start-up until
/// dropped: what it allocates from then on is counted in
/// [`receiver_allocations`].
///
/// ```
/// use mobiscan_rt_control::alloc_count::{ReceiverScope, receiver_allocations};
/// let before = receiver_allocations();
/// {
///     let _scope = ReceiverScope::enter();
///     let buf = [0u8; 64]; // on the stack: no allocation
///     assert_eq!(buf.len(), 64);
/// }
/// assert_eq!(receiver_allocations(), before);
/// ```
#[derive(Debug)]
pub struct ReceiverScope {
    _private: (),
}

impl ReceiverScope {
    /// Enters the scope.
    pub fn enter() -> Self {
        IN_RECEIVER.with(|c| c.set(true));
        Self { _private: () }
    }
}

impl Drop for ReceiverScope {
    fn drop(&mut self) {
        IN_RECEIVER.with(|c| c.set(false));
    }
}

/// Marks the current thread as inside the real-time cycle until dropped.
#[derive(Debug)]
pub struct CycleScope {
    _private: (),
}

impl CycleScope {
    /// Enters the scope.
    pub fn enter() -> Self {
        IN_CYCLE.with(|c| c.set(true));
        Self { _private: () }
    }
}

impl Drop for CycleScope {
    fn drop(&mut self) {
        IN_CYCLE.with(|c| c.set(false));
    }
}
