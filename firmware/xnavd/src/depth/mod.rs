//! Depth sources behind [`xnav_logic::ports::DepthSource`]; the frame watchdog every source gets
//! is [`xnav_logic::camera`]'s, re-exported here.
//!
//! Each backend runs its I/O on a producer thread of its own that fills a
//! [`crate::slots::triple_buffer`] of preallocated [`FrameBuf`]s; the loop reads the
//! newest frame in place through [`SlotSource`], which never blocks or allocates.
//! Backends: [`sim`] (the harness's UDP camera stream), [`replay`] (a flight log's
//! recorded inputs) and [`realsense`] (its device part behind the `realsense` feature),
//! which polls [`WatchdogHandle::stalled`] to restart a silent camera: `main.rs` gives
//! it the same handle as the control loop's watchdog.
//!
//! The [`Watchdog`] (in the logic crate) is what decides that a camera is gone; it shares
//! that verdict with the backend through a [`WatchdogHandle`] so the backend can restart
//! its device.

pub mod realsense;
pub mod replay;
pub mod sim;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::Duration;

pub use xnav_logic::camera::{FrameStatus, NoReturn, Watchdog, WatchdogEvent, WatchdogHandle};

use crate::slots::{triple_buffer, TripleConsumer, TripleProducer};
use xnav_logic::ports::{Clock, DepthSource, FrameBuf};

/// Counters a producer thread keeps (read by anyone, e.g. the recorder's health events).
#[derive(Debug, Default)]
pub struct SourceStats {
    /// Complete frames published.
    pub frames: AtomicU64,
    /// Datagrams/records rejected as malformed.
    pub rejected: AtomicU64,
    /// Frames abandoned incomplete.
    pub incomplete: AtomicU64,
    /// Frames larger than the frame buffer (dropped).
    pub oversized: AtomicU64,
    /// Device or socket errors.
    pub errors: AtomicU64,
}

/// Rung by a producer each time it publishes a frame, so the loop can tick on the frame
/// instead of on the next deadline. A counter under a mutex and a condition variable:
/// futex-based, so waiting and ringing allocate nothing.
#[derive(Debug, Default)]
pub struct FrameBell {
    published: Mutex<u64>,
    rung: Condvar,
}

impl FrameBell {
    /// Frames published so far.
    pub fn count(&self) -> u64 {
        *self
            .published
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
    }

    /// One more frame is published.
    pub fn ring(&self) {
        let mut n = self
            .published
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        *n += 1;
        self.rung.notify_one();
    }

    /// Wait until more than `seen` frames are published or `timeout` has passed; whether
    /// there are.
    pub fn wait_past(&self, seen: u64, timeout: Duration) -> bool {
        let n = self
            .published
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        let (n, _) = self
            .rung
            .wait_timeout_while(n, timeout, |n| *n <= seen)
            .unwrap_or_else(PoisonError::into_inner);
        *n > seen
    }
}

/// The loop's side of a producer-thread backend: the newest frame from a triple buffer.
pub struct SlotSource {
    name: &'static str,
    rx: TripleConsumer<FrameBuf>,
    bell: Arc<FrameBell>,
    /// The bell's count when the loop last took a frame.
    seen: u64,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    stats: Arc<SourceStats>,
    beat: Arc<std::sync::atomic::AtomicU64>,
}

/// What a backend's producer thread gets: where to put frames, when to stop, what to count.
pub struct Producer {
    /// Fill `tx.back_mut()`, then [`Producer::publish`].
    pub tx: TripleProducer<FrameBuf>,
    /// Wakes the loop for each published frame.
    pub bell: Arc<FrameBell>,
    /// Set when the source is dropped: the thread must return soon after (poll it at
    /// least every 100 ms).
    pub stop: Arc<AtomicBool>,
    /// Counters.
    pub stats: Arc<SourceStats>,
    /// Bumped by [`Producer::running`]: the thread's heartbeat, which the loop watches so
    /// that a thread stuck in a driver call (librealsense `stop()`) does not go unnoticed.
    pub beat: Arc<std::sync::atomic::AtomicU64>,
}

impl Producer {
    /// Beat, then whether to go on (the source has not been dropped). Call it in every
    /// loop iteration, at least every 100 ms.
    pub fn running(&self) -> bool {
        self.beat.fetch_add(1, Ordering::Relaxed);
        !self.stop.load(Ordering::Relaxed)
    }
}

impl Producer {
    /// Hand the frame in `tx.back_mut()` to the loop and wake it.
    pub fn publish(&mut self) {
        self.tx.publish();
        self.bell.ring();
    }
}

impl SlotSource {
    /// Allocate the three frame buffers and start `run` on a thread named `xnav-<name>`.
    pub fn spawn(
        name: &'static str,
        run: impl FnOnce(Producer) + Send + 'static,
    ) -> std::io::Result<SlotSource> {
        let (tx, rx) = triple_buffer(FrameBuf::new);
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(SourceStats::default());
        let bell = Arc::new(FrameBell::default());
        let beat = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let p = Producer {
            tx,
            bell: bell.clone(),
            stop: stop.clone(),
            stats: stats.clone(),
            beat: beat.clone(),
        };
        let thread = std::thread::Builder::new()
            .name(format!("xnav-{name}"))
            .spawn(move || run(p))?;
        Ok(SlotSource {
            name,
            rx,
            bell,
            seen: 0,
            stop,
            thread: Some(thread),
            stats,
            beat,
        })
    }

    /// The producer's counters.
    pub fn stats(&self) -> &Arc<SourceStats> {
        &self.stats
    }
}

impl DepthSource for SlotSource {
    fn latest(&mut self) -> Option<&FrameBuf> {
        // Counted before taking: a frame published in between wakes the next wait at once
        // (at worst one tick on a frame already seen), never sleeps through.
        self.seen = self.bell.count();
        self.rx.latest()
    }

    fn wait_frame(&mut self, clock: &dyn Clock, deadline_us: u64) -> bool {
        let left = deadline_us.saturating_sub(clock.now_us());
        self.bell.wait_past(self.seen, Duration::from_micros(left))
    }

    fn name(&self) -> &'static str {
        self.name
    }

    fn beats(&self) -> Option<u64> {
        Some(self.beat.load(Ordering::Relaxed))
    }
}

impl Drop for SlotSource {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slot_source_delivers_the_producers_frames_and_stops_its_thread() {
        let mut src = SlotSource::spawn("test", |mut p| {
            let b = p.tx.back_mut();
            b.frame_id = 42;
            b.width = 2;
            b.height = 1;
            b.pixels[..2].copy_from_slice(&[1000, 2000]);
            p.publish();
            while p.running() {
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
        })
        .unwrap();
        let t0 = std::time::Instant::now();
        loop {
            if let Some(f) = src.latest() {
                assert_eq!(f.frame_id, 42);
                assert_eq!(f.as_frame().data, &[1000, 2000]);
                break;
            }
            assert!(t0.elapsed().as_secs() < 5, "no frame");
            std::thread::yield_now();
        }
        assert_eq!(src.name(), "test");
        drop(src); // joins the thread: the test would hang if stop were ignored
    }
}
