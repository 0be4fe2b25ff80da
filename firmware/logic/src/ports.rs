//! What the control loop is driven by and what it hands its results to: a clock, a depth
//! source, the flight link, and the sinks for its records, its exact explanations and its
//! engagement. All are traits here and implemented by the daemon (`xnavd`), which does the
//! I/O behind them; tests drive the loop with a mock clock and fakes.
//!
//! They name no I/O type. [`Clock::sleep_until`] and [`DepthSource::wait_frame`] are the
//! only waits, and the loop's run function calls them; the tick itself never waits.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use xnav_policy::preprocess::DepthFrame;
use xnav_policy::{HEAD_INPUTS, MAX_ACTIONS};
use xnav_proto::mav::{OutFrame, Setpoint};

use crate::control::TickSnapshot;
use crate::engagement::Engagement;
use crate::vehicle::VehicleSnapshot;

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
/// triple buffer (`xnavd::slots`); the loop reads them in place.
#[derive(Clone, Debug)]
pub struct FrameBuf {
    /// The source's frame counter (wraps; used to tell a new frame from the same one).
    pub frame_id: u32,
    /// When this daemon had the complete frame, on its [`Clock`] (µs). Ages are measured
    /// from here: a sensor's own clock is not comparable to ours.
    pub received_us: u64,
    /// The sensor's own time stamp (µs, its clock), for the log only.
    pub sensor_us: u64,
    /// When the sensor exposed the frame, on the daemon's [`Clock`] (µs), where the backend
    /// can tell (RealSense: the frame time stamp in the host-clock domain); `None` where it
    /// cannot (the harness camera's stamp is sim time), and ages count from `received_us`.
    pub captured_us: Option<u64>,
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
            captured_us: None,
            width: 0,
            height: 0,
            depth_scale_m: 0.001,
            pixels: vec![0; MAX_FRAME_PIXELS].into_boxed_slice(),
        }
    }

    /// The instant the frame's age counts from: its exposure where the backend gave it
    /// (never later than its receipt), else its receipt. Staleness is a property of what
    /// the sensor saw, not of when the daemon got to it.
    pub fn age_origin_us(&self) -> u64 {
        self.captured_us
            .map_or(self.received_us, |c| c.min(self.received_us))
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
/// triple buffer (`xnavd::slots`) of [`FrameBuf`]s is the usual shape) and must not block,
/// allocate or do I/O in [`DepthSource::latest`]: it is called from the 60 Hz tick.
pub trait DepthSource: Send {
    /// The newest complete frame, `None` until the first. The same frame is returned again
    /// until a newer one arrives: the caller tells them apart by `frame_id`/`received_us`
    /// (the [`crate::camera::Watchdog`] does this for the loop).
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

/// The autopilot, as the control loop sees it: the newest vehicle state and two
/// never-blocking hand-offs, one for the setpoint and one for every other frame.
/// `xnavd::link` implements it over MAVLink (`LinkRx` + `LinkTx`); tests use a fake.
pub trait FlightLink {
    /// A copy of the newest vehicle state; must not block or allocate.
    fn snapshot(&self) -> VehicleSnapshot;
    /// Hand the tick's setpoint to the writer, which encodes, stamps and signs it once, as
    /// it leaves. Setpoints never queue: the newest replaces one not yet written, so a slow
    /// link never flies an old command. `false` if it was refused. Must not block or
    /// allocate.
    fn send_setpoint(&self, sp: &Setpoint) -> bool;
    /// Hand one encoded frame (a command, a GCS message) to the writer; `false` if it was
    /// refused (queue full). Must not block or allocate. The frame is sent at most once.
    fn try_send(&self, frame: &OutFrame) -> bool;

    /// The I/O task's heartbeat counter, if it has one (moves several times a second
    /// while the task runs and the link is up).
    fn io_beats(&self) -> Option<u64> {
        None
    }

    /// The `MAV_STATE` our own HEARTBEAT reports (the daemon's health for the GCS); must
    /// not block or allocate.
    fn set_status(&self, _status: u8) {}
}

/// The control loop's sign of life, shared with whoever watches it (the systemd watchdog
/// feeder).
///
/// The loop calls [`beat`](Self::beat) once per tick: one relaxed atomic add, no allocation,
/// no system call, nothing that can block.
#[derive(Debug, Default)]
pub struct LoopHeartbeat {
    ticks: AtomicU64,
}

impl LoopHeartbeat {
    /// A heartbeat that has not beaten yet (the feeder sends nothing until the first tick).
    pub fn new() -> Self {
        Self::default()
    }

    /// Record one completed control-loop tick. Call it from the loop, after the tick's work.
    #[inline]
    pub fn beat(&self) {
        self.ticks.fetch_add(1, Ordering::Relaxed);
    }

    /// Ticks counted so far (for the feeder and for tests).
    pub fn ticks(&self) -> u64 {
        self.ticks.load(Ordering::Relaxed)
    }
}

/// Where the loop's records go (the daemon's flight recorder): a pooled snapshot per tick
/// and events, both handed over without waiting or allocating.
pub trait TickSink: Send {
    /// Fill a pooled snapshot with `fill` and queue it; `false` if it was dropped (the
    /// writer is behind).
    fn push_tick(&mut self, fill: &mut dyn FnMut(&mut TickSnapshot)) -> bool;
    /// Queue an event at `t_us` (since the loop started); `false` if it was dropped.
    fn event(&mut self, t_us: u64, name: &'static str, detail: core::fmt::Arguments<'_>) -> bool;
}

/// The newest exact head Shapley values of an earlier tick.
#[derive(Clone, Copy, Debug, Default)]
pub struct ExactResult {
    /// The tick it explains.
    pub tick: u64,
    /// Exact Shapley values, `[action][head input]` (rows past the model's count are 0).
    pub values: [[f32; HEAD_INPUTS]; MAX_ACTIONS],
}

/// Exact head Shapley values computed beside the loop (`control.exact_head_shapley_hz`):
/// the loop posts a tick's head inputs and takes the newest answer, never waiting.
pub trait ExactShapley: Send {
    /// Hand over this tick's head inputs and the reference's (replaces an older request).
    fn post(&mut self, tick: u64, x: &[f32; HEAD_INPUTS], r: &[f32; HEAD_INPUTS]);
    /// The newest result not taken yet.
    fn take(&mut self) -> Option<ExactResult>;
}

/// Where engagement changes go to be kept across a restart (the daemon's writer thread).
pub trait EngagementSink: Send {
    /// Queue `e` for writing; `false` if the writer is behind or gone.
    fn post(&self, e: Engagement) -> bool;
}
