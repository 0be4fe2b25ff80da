//! Test support shared by the workspace's test suites.
//!
//! [`CountingAlloc`]: the global allocator behind every zero-allocation proof (policy
//! engine, control tick, encoder, GCS, link hand-off). It counts per thread, so other test
//! threads and runtime workers never disturb a measurement, and it must be able to fail:
//! each suite first checks that a deliberate allocation is seen ([`count`] of a `Vec`).
//!
//! ```ignore
//! #[global_allocator]
//! static A: xnav_testkit::CountingAlloc = xnav_testkit::CountingAlloc;
//! let (_, a) = xnav_testkit::count(|| work());
//! assert_eq!(a.count, 0);
//! ```
#![warn(missing_docs)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// Allocations seen on one thread: calls (alloc, alloc_zeroed, realloc) and bytes asked for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Allocs {
    /// Allocation calls.
    pub count: u64,
    /// Bytes requested by them.
    pub bytes: u64,
}

impl std::ops::AddAssign for Allocs {
    fn add_assign(&mut self, o: Allocs) {
        self.count += o.count;
        self.bytes += o.bytes;
    }
}

thread_local! {
    static SEEN: Cell<Allocs> = const { Cell::new(Allocs { count: 0, bytes: 0 }) };
}

fn note(bytes: usize) {
    // `try_with`: allocations during thread-local teardown are not counted, never a panic.
    let _ = SEEN.try_with(|s| {
        let mut a = s.get();
        a.count += 1;
        a.bytes += bytes as u64;
        s.set(a);
    });
}

/// The system allocator, counting what each thread asks of it. Install it with
/// `#[global_allocator]` in the test crate that measures.
pub struct CountingAlloc;

// SAFETY: forwards every call to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        note(l.size());
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        note(l.size());
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        note(n);
        unsafe { System.realloc(p, l, n) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
}

/// What this thread has allocated so far (running totals; subtract two readings).
pub fn thread_allocs() -> Allocs {
    SEEN.with(Cell::get)
}

/// Run `f` and return what it allocated on this thread. Counts only while
/// [`CountingAlloc`] is the global allocator (else always zero: check with a probe).
pub fn count<R>(f: impl FnOnce() -> R) -> (R, Allocs) {
    let before = thread_allocs();
    let r = f();
    let after = thread_allocs();
    (
        r,
        Allocs {
            count: after.count - before.count,
            bytes: after.bytes - before.bytes,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[global_allocator]
    static A: CountingAlloc = CountingAlloc;

    #[test]
    fn counts_this_threads_allocations_only() {
        let (v, a) = count(|| std::hint::black_box(vec![0u8; 100]));
        assert!(a.count >= 1 && a.bytes >= 100, "{a:?}");
        let (_, none) = count(|| std::hint::black_box(1 + 1));
        assert_eq!(none, Allocs::default());
        let (_, other) = count(|| {
            std::thread::spawn(|| std::hint::black_box(vec![0u8; 1 << 20]))
                .join()
                .unwrap();
        });
        assert!(
            other.bytes < 1 << 20,
            "another thread's allocation counted: {other:?}"
        );
        drop(v);
    }
}
