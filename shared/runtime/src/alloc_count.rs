//! A counting global allocator, for the tests that hold a loop to no heap allocation (a test
//! binary installs it with `#[global_allocator] static A: CountingAllocator = CountingAllocator;`
//! and reads [`allocations`] around the loop). It counts per thread, so the test harness's own
//! threads do not show in the loop's figure, and it allocates nothing itself (a `const`
//! thread-local cell).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// The system allocator, counting this thread's allocations and reallocations.
pub struct CountingAllocator;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

fn count() {
    // `try_with`: a thread being torn down has no cell left, and must still allocate.
    let _ = ALLOCATIONS.try_with(|a| a.set(a.get() + 1));
}

// SAFETY: every call is forwarded unchanged to `System`, which upholds GlobalAlloc's contract;
// the counting touches only a thread-local integer.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Allocations (and reallocations) made on this thread so far, when [`CountingAllocator`] is
/// the global allocator; 0 otherwise.
pub fn allocations() -> u64 {
    ALLOCATIONS.try_with(|a| a.get()).unwrap_or(0)
}
