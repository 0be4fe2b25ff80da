//! The hardware traits the control loop is written against: a clock, a depth source and
//! the flight link.
//!
//! They are small and name no I/O type, so the loop, the safety supervisor and their tests
//! run with a mock clock and a fake camera; real backends (sim UDP stream, replay, RealSense)
//! live in [`crate::depth`] and implement [`DepthSource`].

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use xnav_policy::preprocess::DepthFrame;

use crate::link::VehicleSnapshot;
use xnav_proto::mav::OutFrame;

/// Monotonic time in microseconds since the daemon's epoch (its start).
///
/// One number type for every stamp in the daemon (frames, telemetry, ticks), so ages are a
/// subtraction and a mock clock can drive all of them.
pub trait Clock: Send + Sync {
    /// Microseconds since the epoch; never goes backwards.
    fn now_us(&self) -> u64;
    /// Block the calling thread until `now_us() >= deadline_us` (returns at once if past).
    fn sleep_until(&self, deadline_us: u64);
}

/// The real clock: the process-wide monotonic time base [`crate::link::mono_us`], which
/// the link also stamps telemetry with, so frame ages, telemetry ages and the handshake's
/// timeouts are all measured on one clock.
#[derive(Clone, Copy, Debug, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_us(&self) -> u64 {
        crate::link::mono_us()
    }

    fn sleep_until(&self, deadline_us: u64) {
        // Sleep most of the way, then re-check: thread::sleep may wake early or late, the
        // absolute deadline is what counts.
        loop {
            let now = self.now_us();
            if now >= deadline_us {
                return;
            }
            std::thread::sleep(Duration::from_micros(deadline_us - now));
        }
    }
}

/// A clock that only moves when told to (tests, the simulation, replay at full speed).
/// `sleep_until` jumps straight to the deadline, so a loop under test runs as fast as it can.
#[derive(Clone, Debug, Default)]
pub struct MockClock {
    now: Arc<AtomicU64>,
}

impl MockClock {
    /// A mock clock at `t_us`.
    pub fn at(t_us: u64) -> Self {
        Self {
            now: Arc::new(AtomicU64::new(t_us)),
        }
    }

    /// Set the time (must not go backwards; a smaller value is ignored).
    pub fn set(&self, t_us: u64) {
        self.now.fetch_max(t_us, Ordering::SeqCst);
    }

    /// Move the time forward.
    pub fn advance(&self, dt_us: u64) {
        self.now.fetch_add(dt_us, Ordering::SeqCst);
    }
}

impl Clock for MockClock {
    fn now_us(&self) -> u64 {
        self.now.load(Ordering::SeqCst)
    }

    fn sleep_until(&self, deadline_us: u64) {
        self.set(deadline_us);
    }
}

/// Largest depth frame a source may deliver (pixels), the size every frame buffer is
/// allocated with: 1280x720, above the D435's 848x480.
pub const MAX_FRAME_PIXELS: usize = xnav_proto::camera::MAX_PIXELS;

/// One depth frame in a buffer allocated once with room for [`MAX_FRAME_PIXELS`].
///
/// Sources fill these in their own thread and hand them over through a
/// [`crate::slots::triple_buffer`]; the loop reads them in place.
#[derive(Clone, Debug)]
pub struct FrameBuf {
    /// The source's frame counter (wraps; used to tell a new frame from the same one).
    pub frame_id: u32,
    /// When this daemon had the complete frame, on its [`Clock`] (µs). Ages are measured
    /// from here: a sensor's own clock is not comparable to ours.
    pub received_us: u64,
    /// The sensor's own time stamp (µs, its clock), for the log only.
    pub sensor_us: u64,
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Metres per raw unit (z16 millimetres: 0.001).
    pub depth_scale_m: f32,
    /// Raw depth, row-major; the first `width * height` values are the frame; 0 = no return.
    pub pixels: Box<[u16]>,
}

impl FrameBuf {
    /// An empty buffer with room for the largest frame (allocates; call at start-up).
    pub fn new() -> Self {
        Self {
            frame_id: 0,
            received_us: 0,
            sensor_us: 0,
            width: 0,
            height: 0,
            depth_scale_m: 0.001,
            pixels: vec![0; MAX_FRAME_PIXELS].into_boxed_slice(),
        }
    }

    /// The frame as the preprocessor takes it. A buffer whose dimensions do not fit gives a
    /// frame the preprocessor rejects (`BadSize`), never a panic.
    pub fn as_frame(&self) -> DepthFrame<'_> {
        let n = self.width.saturating_mul(self.height);
        let data = if n <= self.pixels.len() {
            &self.pixels[..n]
        } else {
            &self.pixels[..0]
        };
        DepthFrame {
            width: self.width,
            height: self.height,
            data,
            depth_scale_m: self.depth_scale_m,
        }
    }
}

impl Default for FrameBuf {
    fn default() -> Self {
        Self::new()
    }
}

/// A camera, as the control loop sees it: the newest complete frame, without waiting.
///
/// Implementations run their I/O elsewhere (a producer thread filling a
/// [`crate::slots::triple_buffer`] of [`FrameBuf`]s is the usual shape) and must not block,
/// allocate or do I/O in [`DepthSource::latest`]: it is called from the 60 Hz tick.
pub trait DepthSource: Send {
    /// The newest complete frame, `None` until the first. The same frame is returned again
    /// until a newer one arrives: the caller tells them apart by `frame_id`/`received_us`
    /// (the [`crate::depth::Watchdog`] does this for the loop).
    fn latest(&mut self) -> Option<&FrameBuf>;

    /// Block until a frame newer than the one [`DepthSource::latest`] last returned is
    /// there (`true`, at once if it already is) or until `deadline_us` (`false`). Lets the
    /// loop tick on each frame; a source that cannot tell just sleeps to the deadline.
    /// Called between ticks, never inside one.
    fn wait_frame(&mut self, clock: &dyn Clock, deadline_us: u64) -> bool {
        clock.sleep_until(deadline_us);
        false
    }

    /// Short name for logs and the flight record (`sim`, `replay`, `realsense`).
    fn name(&self) -> &'static str;

    /// The producer thread's heartbeat counter, if it has one: it moves while the thread
    /// runs, frames or not; a counter that stops means a stuck thread.
    fn beats(&self) -> Option<u64> {
        None
    }
}

/// The autopilot, as the control loop sees it: the newest vehicle state and a
/// never-blocking hand-off for encoded frames. [`crate::link`] implements it over MAVLink
/// ([`crate::link::LinkRx`] + [`crate::link::LinkTx`]); tests use a fake.
pub trait FlightLink {
    /// A copy of the newest vehicle state; must not block or allocate.
    fn snapshot(&self) -> VehicleSnapshot;
    /// Hand one encoded frame to the writer; `false` if it was refused (queue full).
    /// Must not block or allocate. The frame is sent at most once.
    fn try_send(&self, frame: &OutFrame) -> bool;

    /// The I/O task's heartbeat counter, if it has one (moves several times a second
    /// while the task runs and the link is up).
    fn io_beats(&self) -> Option<u64> {
        None
    }
}

/// The real link: the two handles [`crate::link::spawn`] returns.
pub struct MavLink {
    /// Vehicle state.
    pub rx: crate::link::LinkRx,
    /// Frame hand-off.
    pub tx: crate::link::LinkTx,
}

impl FlightLink for MavLink {
    fn snapshot(&self) -> VehicleSnapshot {
        self.rx.snapshot()
    }

    fn try_send(&self, frame: &OutFrame) -> bool {
        self.tx.try_send(frame)
    }

    fn io_beats(&self) -> Option<u64> {
        Some(self.rx.task_beats())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mock_clock_sleep_jumps_and_never_goes_back() {
        let c = MockClock::at(100);
        c.sleep_until(50);
        assert_eq!(c.now_us(), 100);
        c.sleep_until(1_000);
        assert_eq!(c.now_us(), 1_000);
        c.set(10);
        assert_eq!(c.now_us(), 1_000);
        c.advance(5);
        assert_eq!(c.now_us(), 1_005);
    }

    #[test]
    fn monotonic_clock_sleeps_to_the_deadline() {
        let c = MonotonicClock;
        let d = c.now_us() + 2_000;
        c.sleep_until(d);
        assert!(c.now_us() >= d);
    }

    #[test]
    fn oversized_dimensions_give_an_empty_frame_not_a_panic() {
        let mut f = FrameBuf::new();
        f.width = 10_000;
        f.height = 10_000;
        assert!(f.as_frame().data.is_empty());
        f.width = 10;
        f.height = 8;
        assert_eq!(f.as_frame().data.len(), 80);
    }
}
