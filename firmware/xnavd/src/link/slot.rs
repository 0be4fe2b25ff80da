//! A latest-value slot for a `Copy` value: the writer never waits for the reader and the
//! reader practically never waits for the writer, without `unsafe`.
//!
//! Two mutex-protected copies; the writer fills the one that is not published, then
//! publishes it. A reader locks the published copy, which the writer only touches again
//! after a second update, so a reader blocks only if two updates happen during its copy.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, MutexGuard, PoisonError};

pub(crate) struct LatestSlot<T: Copy> {
    slots: [Mutex<T>; 2],
    published: AtomicUsize,
}

fn unpoison<G>(r: Result<G, PoisonError<G>>) -> G {
    r.unwrap_or_else(PoisonError::into_inner)
}

impl<T: Copy> LatestSlot<T> {
    pub(crate) fn new(v: T) -> Self {
        Self {
            slots: [Mutex::new(v), Mutex::new(v)],
            published: AtomicUsize::new(0),
        }
    }

    /// Publish `v` (one writer at a time: the link task).
    pub(crate) fn write(&self, v: &T) {
        let next = 1 - self.published.load(Ordering::Acquire);
        let mut g: MutexGuard<'_, T> = unpoison(self.slots[next].lock());
        *g = *v;
        drop(g);
        self.published.store(next, Ordering::Release);
    }

    /// Copy out the newest published value.
    pub(crate) fn read(&self) -> T {
        for _ in 0..4 {
            let i = self.published.load(Ordering::Acquire);
            if let Ok(g) = self.slots[i].try_lock() {
                return *g;
            }
            std::hint::spin_loop();
        }
        let i = self.published.load(Ordering::Acquire);
        *unpoison(self.slots[i].lock())
    }
}
