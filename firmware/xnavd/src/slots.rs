//! Preallocated hand-over between one I/O thread and the control loop.
//!
//! Two shapes, both single-producer/single-consumer, lock-free and allocation-free after
//! `new()`:
//!
//! - [`triple_buffer`]: latest value wins. For sensors (depth frames, snapshots): the
//!   producer always has a buffer to write into, the consumer always reads the newest
//!   complete one, nobody waits, nothing is copied across (buffers are swapped).
//! - [`spsc`]: a bounded FIFO queue of owned values that never blocks; a full queue hands the
//!   value back. For the recorder: boxes travel loop → recorder and back (a pool), so the
//!   loop never allocates.
//!
//! The `unsafe` here is the usual one for these structures; the invariants are stated at
//! each block and exercised by the threaded stress tests below.

use std::cell::UnsafeCell;
use std::mem::MaybeUninit;
use std::sync::atomic::{AtomicU8, AtomicUsize, Ordering};
use std::sync::Arc;

/// Bit in the shared state byte: the middle buffer holds a value the consumer has not seen.
const FRESH: u8 = 0b100;
/// Mask of the middle buffer's index in the shared state byte.
const INDEX: u8 = 0b011;

struct TripleShared<T> {
    bufs: [UnsafeCell<T>; 3],
    /// Index of the middle buffer (bits 0-1) and the [`FRESH`] bit.
    middle: AtomicU8,
}

// SAFETY: each of the three buffers is owned by exactly one party at any time (producer's
// back, the shared middle, consumer's front); ownership changes only through the atomic swap
// of `middle` with AcqRel ordering, which publishes the writes made to a buffer before it
// was handed over. `T: Send` is enough because a buffer is only ever accessed by one thread.
unsafe impl<T: Send> Sync for TripleShared<T> {}
unsafe impl<T: Send> Send for TripleShared<T> {}

/// Writing half of a triple buffer (owned by the I/O thread).
pub struct TripleProducer<T> {
    shared: Arc<TripleShared<T>>,
    back: u8,
}

/// Reading half of a triple buffer (owned by the control loop).
pub struct TripleConsumer<T> {
    shared: Arc<TripleShared<T>>,
    front: u8,
    /// Whether the consumer has ever received a published value.
    seen_any: bool,
}

/// A latest-value-wins slot built from three preallocated values (`init` is called three
/// times); returns its producer and consumer halves.
pub fn triple_buffer<T: Send>(
    mut init: impl FnMut() -> T,
) -> (TripleProducer<T>, TripleConsumer<T>) {
    let shared = Arc::new(TripleShared {
        bufs: [
            UnsafeCell::new(init()),
            UnsafeCell::new(init()),
            UnsafeCell::new(init()),
        ],
        middle: AtomicU8::new(1),
    });
    (
        TripleProducer {
            shared: shared.clone(),
            back: 0,
        },
        TripleConsumer {
            shared,
            front: 2,
            seen_any: false,
        },
    )
}

impl<T: Send> TripleProducer<T> {
    /// The buffer to fill next. It holds an older value (whatever was there): overwrite
    /// every field that matters before [`TripleProducer::publish`].
    pub fn back_mut(&mut self) -> &mut T {
        // SAFETY: `back` is owned by the producer alone (see TripleShared's invariant).
        unsafe { &mut *self.shared.bufs[self.back as usize].get() }
    }

    /// Hand the filled buffer to the consumer; an unread older value is replaced.
    pub fn publish(&mut self) {
        let prev = self.shared.middle.swap(self.back | FRESH, Ordering::AcqRel);
        self.back = prev & INDEX;
    }
}

impl<T: Send> TripleConsumer<T> {
    /// Take the newest published value if there is one the consumer has not seen yet.
    /// Returns whether the value changed; then [`TripleConsumer::get`] shows it.
    pub fn refresh(&mut self) -> bool {
        if self.shared.middle.load(Ordering::Acquire) & FRESH == 0 {
            return false;
        }
        let prev = self.shared.middle.swap(self.front, Ordering::AcqRel);
        self.front = prev & INDEX;
        self.seen_any = true;
        true
    }

    /// The newest value taken by [`TripleConsumer::refresh`]; `None` before the first one.
    pub fn get(&self) -> Option<&T> {
        if !self.seen_any {
            return None;
        }
        // SAFETY: `front` is owned by the consumer alone.
        Some(unsafe { &*self.shared.bufs[self.front as usize].get() })
    }

    /// [`TripleConsumer::refresh`] then [`TripleConsumer::get`]: the newest value, without waiting.
    pub fn latest(&mut self) -> Option<&T> {
        self.refresh();
        self.get()
    }
}

struct SpscShared<T> {
    slots: Box<[UnsafeCell<MaybeUninit<T>>]>,
    /// Next slot to read (only the consumer stores it).
    head: AtomicUsize,
    /// Next slot to write (only the producer stores it).
    tail: AtomicUsize,
}

// SAFETY: slot `i` is written by the producer only while `i` lies in the free range
// (tail - head < capacity) and read by the consumer only while it lies in the filled range;
// the Release store of `tail` (resp. `head`) after the access and the Acquire load on the
// other side order the slot contents. Values move between threads, so `T: Send`.
unsafe impl<T: Send> Sync for SpscShared<T> {}
unsafe impl<T: Send> Send for SpscShared<T> {}

impl<T> Drop for SpscShared<T> {
    fn drop(&mut self) {
        let head = *self.head.get_mut();
        let tail = *self.tail.get_mut();
        let cap = self.slots.len();
        for i in head..tail {
            // SAFETY: slots in head..tail are initialised and owned by the queue.
            unsafe { self.slots[i % cap].get_mut().assume_init_drop() };
        }
    }
}

/// Sending half of a bounded SPSC queue.
pub struct SpscSender<T> {
    shared: Arc<SpscShared<T>>,
}

/// Receiving half of a bounded SPSC queue.
pub struct SpscReceiver<T> {
    shared: Arc<SpscShared<T>>,
}

/// A bounded FIFO of `capacity` values (allocated here, never again).
pub fn spsc<T: Send>(capacity: usize) -> (SpscSender<T>, SpscReceiver<T>) {
    assert!(capacity > 0, "spsc capacity must be positive");
    let slots = (0..capacity)
        .map(|_| UnsafeCell::new(MaybeUninit::uninit()))
        .collect::<Vec<_>>()
        .into_boxed_slice();
    let shared = Arc::new(SpscShared {
        slots,
        head: AtomicUsize::new(0),
        tail: AtomicUsize::new(0),
    });
    (
        SpscSender {
            shared: shared.clone(),
        },
        SpscReceiver { shared },
    )
}

impl<T: Send> SpscSender<T> {
    /// Enqueue without waiting; a full queue gives the value back.
    pub fn try_push(&mut self, value: T) -> Result<(), T> {
        let s = &*self.shared;
        let tail = s.tail.load(Ordering::Relaxed);
        let head = s.head.load(Ordering::Acquire);
        if tail.wrapping_sub(head) >= s.slots.len() {
            return Err(value);
        }
        // SAFETY: the slot at `tail` is free (checked above) and only the producer writes it.
        unsafe { (*s.slots[tail % s.slots.len()].get()).write(value) };
        s.tail.store(tail.wrapping_add(1), Ordering::Release);
        Ok(())
    }

    /// Values currently queued (a snapshot; may change at once).
    pub fn len(&self) -> usize {
        let s = &*self.shared;
        s.tail
            .load(Ordering::Acquire)
            .wrapping_sub(s.head.load(Ordering::Acquire))
    }

    /// Whether the queue is empty right now.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl<T: Send> SpscReceiver<T> {
    /// Dequeue without waiting.
    pub fn try_pop(&mut self) -> Option<T> {
        let s = &*self.shared;
        let head = s.head.load(Ordering::Relaxed);
        let tail = s.tail.load(Ordering::Acquire);
        if head == tail {
            return None;
        }
        // SAFETY: the slot at `head` is filled (head != tail) and only the consumer reads it;
        // advancing `head` afterwards hands the now-uninitialised slot back to the producer.
        let v = unsafe { (*s.slots[head % s.slots.len()].get()).assume_init_read() };
        s.head.store(head.wrapping_add(1), Ordering::Release);
        Some(v)
    }

    /// Whether the sending half has been dropped (nothing more will arrive once empty).
    pub fn is_disconnected(&self) -> bool {
        Arc::strong_count(&self.shared) == 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn triple_buffer_reads_none_until_first_publish_then_latest() {
        let (mut p, mut c) = triple_buffer(|| 0u64);
        assert!(c.latest().is_none());
        *p.back_mut() = 1;
        p.publish();
        *p.back_mut() = 2;
        p.publish();
        assert_eq!(c.latest(), Some(&2));
        // No new value: refresh reports nothing, get keeps the last one.
        assert!(!c.refresh());
        assert_eq!(c.get(), Some(&2));
        *p.back_mut() = 3;
        p.publish();
        assert!(c.refresh());
        assert_eq!(c.get(), Some(&3));
    }

    #[test]
    fn triple_buffer_never_tears_under_contention() {
        // Every published buffer holds one value repeated; a torn read would mix values.
        let (mut p, mut c) = triple_buffer(|| vec![0u32; 4096]);
        let n = 20_000u32;
        let t = std::thread::spawn(move || {
            for i in 1..=n {
                p.back_mut().iter_mut().for_each(|x| *x = i);
                p.publish();
            }
        });
        let mut last = 0;
        let mut reads = 0u32;
        while last < n {
            if let Some(v) = c.latest() {
                let first = v[0];
                assert!(v.iter().all(|&x| x == first), "torn read");
                assert!(first >= last, "went back in time: {first} < {last}");
                last = first;
                reads += 1;
            }
        }
        t.join().unwrap();
        assert!(reads > 0);
    }

    #[test]
    fn spsc_is_fifo_bounded_and_returns_the_value_when_full() {
        let (mut tx, mut rx) = spsc::<Box<u32>>(2);
        assert!(tx.try_push(Box::new(1)).is_ok());
        assert!(tx.try_push(Box::new(2)).is_ok());
        assert_eq!(*tx.try_push(Box::new(3)).unwrap_err(), 3);
        assert_eq!(tx.len(), 2);
        assert_eq!(rx.try_pop().as_deref(), Some(&1));
        assert!(tx.try_push(Box::new(4)).is_ok());
        assert_eq!(rx.try_pop().as_deref(), Some(&2));
        assert_eq!(rx.try_pop().as_deref(), Some(&4));
        assert!(rx.try_pop().is_none());
        assert!(!rx.is_disconnected());
        drop(tx);
        assert!(rx.is_disconnected());
    }

    #[test]
    fn spsc_threaded_transfers_every_value_in_order() {
        let (mut tx, mut rx) = spsc::<u64>(8);
        let n = 100_000u64;
        let t = std::thread::spawn(move || {
            let mut i = 0;
            while i < n {
                if tx.try_push(i).is_ok() {
                    i += 1;
                }
            }
        });
        let mut want = 0;
        while want < n {
            if let Some(v) = rx.try_pop() {
                assert_eq!(v, want);
                want += 1;
            }
        }
        t.join().unwrap();
    }

    #[test]
    fn spsc_drops_queued_values_with_the_queue() {
        let marker = Arc::new(());
        let (mut tx, rx) = spsc::<Arc<()>>(4);
        tx.try_push(marker.clone()).unwrap();
        tx.try_push(marker.clone()).unwrap();
        assert_eq!(Arc::strong_count(&marker), 3);
        drop(tx);
        drop(rx);
        assert_eq!(Arc::strong_count(&marker), 1);
    }
}
