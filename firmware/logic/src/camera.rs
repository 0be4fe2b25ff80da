//! The camera as the loop judges it: whether a frame is blank (no returns), and the frame
//! watchdog that decides a camera is gone.
//!
//! The [`Watchdog`] sees every frame the loop takes, reports a stall once no new frame came
//! for its timeout (librealsense's disconnect callback does not always fire) and the resume
//! when frames come back, and shares that verdict through a [`WatchdogHandle`] so the
//! daemon's camera backend can restart its device.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use crate::ports::FrameBuf;

/// How much of a frame has no return (raw value 0), over the whole image and over its
/// central third (the middle cell of a 3x3 grid, where what is straight ahead is).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NoReturn {
    /// Fraction of all pixels without a return (0..1).
    pub whole: f32,
    /// Fraction of the central third's pixels without a return (0..1).
    pub centre: f32,
}

impl NoReturn {
    /// The share of a row-major `width` x `height` frame's pixels without a return. Why
    /// the loop needs it: the network input averages "no return" into "far" and cannot
    /// tell a blank frame from open space; the raw count lets the loop refuse one. An empty
    /// or mis-sized frame counts as all blank.
    pub fn measure(width: usize, height: usize, data: &[u16]) -> NoReturn {
        if width == 0 || height == 0 || width.checked_mul(height) != Some(data.len()) {
            return NoReturn {
                whole: 1.0,
                centre: 1.0,
            };
        }
        let (all, mid) =
            xnav_policy::preprocess::no_return_counts(width, data).unwrap_or((data.len(), 0));
        let (cols, rows) = xnav_policy::preprocess::centre_third(width, height);
        let centre_px = cols.len() * rows.len();
        NoReturn {
            whole: all as f32 / data.len() as f32,
            centre: if centre_px == 0 {
                1.0
            } else {
                mid as f32 / centre_px as f32
            },
        }
    }
}

/// The nearest return (m) in the central third of a row-major `width` x `height` frame of
/// raw depth in `scale_m` units: what lies in the flight path ahead. The ground below a
/// level camera enters the central third only beyond `height x 5.8` (its lower edge looks
/// 9.7 deg down), so the stopping distance is judged on obstacles ahead, not on the ground
/// passing underneath. `f32::INFINITY` without a return there (or a mis-sized frame).
pub fn nearest_ahead_m(width: usize, height: usize, data: &[u16], scale_m: f32) -> f32 {
    if width == 0 || height == 0 || width.checked_mul(height) != Some(data.len()) {
        return f32::INFINITY;
    }
    let (cols, rows) = xnav_policy::preprocess::centre_third(width, height);
    let mut nearest = u16::MAX;
    for y in rows {
        let row = &data[y * width + cols.start..y * width + cols.end];
        // No return (0) as the largest value, so that the minimum vectorises.
        let m = row
            .iter()
            .map(|&v| v.wrapping_sub(1))
            .min()
            .unwrap_or(u16::MAX);
        nearest = nearest.min(m);
    }
    if nearest == u16::MAX {
        f32::INFINITY
    } else {
        f32::from(nearest.wrapping_add(1)) * scale_m
    }
}

/// What the watchdog saw this tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WatchdogEvent {
    /// The first frame ever.
    FirstFrame,
    /// No new frame for the timeout: the camera counts as stalled (ms since the last one).
    Stalled {
        /// Time since the last new frame (ms).
        since_ms: u64,
    },
    /// Frames are back after a stall.
    Resumed {
        /// How long the stall lasted (ms).
        after_ms: u64,
    },
}

#[derive(Debug, Default)]
struct WatchdogShared {
    stalled: AtomicBool,
    last_frame_us: AtomicU64,
    stalls: AtomicU64,
}

/// The watchdog's verdict, shared with a backend (to restart its device) and the health
/// report. Cheap to clone.
#[derive(Clone, Debug, Default)]
pub struct WatchdogHandle(Arc<WatchdogShared>);

impl WatchdogHandle {
    /// Whether the camera is stalled now.
    pub fn stalled(&self) -> bool {
        self.0.stalled.load(Ordering::Relaxed)
    }

    /// When the last new frame was seen (daemon clock, µs; 0 = never).
    pub fn last_frame_us(&self) -> u64 {
        self.0.last_frame_us.load(Ordering::Relaxed)
    }

    /// Stalls since start.
    pub fn stalls(&self) -> u64 {
        self.0.stalls.load(Ordering::Relaxed)
    }
}

/// Freshness of the depth stream, as the loop sees it.
#[derive(Debug)]
pub struct Watchdog {
    timeout_us: u64,
    last: Option<(u32, u64)>,
    stalled: bool,
    started_us: u64,
    shared: WatchdogHandle,
}

/// [`Watchdog::observe`]'s answer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameStatus {
    /// This is a frame the loop has not seen before.
    pub new_frame: bool,
    /// Age of the newest frame (µs); `None` if there never was one.
    pub age_us: Option<u64>,
    /// A state change worth logging and recording.
    pub event: Option<WatchdogEvent>,
}

impl Watchdog {
    /// A watchdog that calls the camera stalled after `timeout_us` without a new frame
    /// (counted from `now_us` before the first frame).
    pub fn new(timeout_us: u64, now_us: u64) -> Self {
        Self {
            timeout_us,
            last: None,
            stalled: false,
            started_us: now_us,
            shared: WatchdogHandle::default(),
        }
    }

    /// The shared verdict, for the backend and the health report.
    pub fn handle(&self) -> WatchdogHandle {
        self.shared.clone()
    }

    /// Publish the verdict through `handle` (made before the backend was started).
    pub fn set_handle(&mut self, handle: WatchdogHandle) {
        self.shared = handle;
    }

    /// Look at the newest frame (as returned by [`crate::ports::DepthSource::latest`]) at `now_us`.
    pub fn observe(&mut self, now_us: u64, frame: Option<&FrameBuf>) -> FrameStatus {
        let key = frame.map(|f| (f.frame_id, f.received_us));
        let new_frame = key.is_some() && key != self.last;
        let mut event = None;
        if new_frame {
            let first = self.last.is_none();
            let prev_us = self.last.map(|l| l.1).unwrap_or(self.started_us);
            self.last = key;
            let t = key.map(|k| k.1).unwrap_or(now_us);
            self.shared.0.last_frame_us.store(t, Ordering::Relaxed);
            if self.stalled {
                self.stalled = false;
                self.shared.0.stalled.store(false, Ordering::Relaxed);
                event = Some(WatchdogEvent::Resumed {
                    after_ms: t.saturating_sub(prev_us) / 1000,
                });
            } else if first {
                event = Some(WatchdogEvent::FirstFrame);
            }
        }
        let last_us = self.last.map(|l| l.1).unwrap_or(self.started_us);
        let since = now_us.saturating_sub(last_us);
        if !self.stalled && since > self.timeout_us {
            self.stalled = true;
            self.shared.0.stalled.store(true, Ordering::Relaxed);
            self.shared.0.stalls.fetch_add(1, Ordering::Relaxed);
            event = Some(WatchdogEvent::Stalled {
                since_ms: since / 1000,
            });
        }
        FrameStatus {
            new_frame,
            age_us: self.last.map(|l| now_us.saturating_sub(l.1)),
            event,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(id: u32, t: u64) -> FrameBuf {
        let mut f = FrameBuf::new();
        f.frame_id = id;
        f.received_us = t;
        f
    }

    #[test]
    fn no_return_counts_the_whole_frame_and_its_central_third() {
        // 6 x 3: the centre third is columns 2..4 of row 1.
        let mut d = [1000u16; 18];
        let n = NoReturn::measure(6, 3, &d);
        assert_eq!((n.whole, n.centre), (0.0, 0.0));
        d[6 + 2] = 0;
        d[6 + 3] = 0;
        let n = NoReturn::measure(6, 3, &d);
        assert_eq!(n.centre, 1.0, "the centre is blank");
        assert!((n.whole - 2.0 / 18.0).abs() < 1e-6);
        // Blank outside the centre does not count for it.
        let mut d = [0u16; 18];
        d[8] = 500;
        d[9] = 500;
        let n = NoReturn::measure(6, 3, &d);
        assert_eq!(n.centre, 0.0);
        assert!((n.whole - 16.0 / 18.0).abs() < 1e-6);
        // A frame whose size does not add up is all blank, not all clear.
        assert_eq!(NoReturn::measure(6, 4, &d).whole, 1.0);
    }

    #[test]
    fn watchdog_reports_first_stall_and_resume_once_each() {
        let mut w = Watchdog::new(1_000_000, 0);
        let h = w.handle();
        let s = w.observe(10_000, None);
        assert_eq!(
            s,
            FrameStatus {
                new_frame: false,
                age_us: None,
                event: None
            }
        );
        let f1 = frame(1, 20_000);
        let s = w.observe(25_000, Some(&f1));
        assert!(s.new_frame);
        assert_eq!(s.age_us, Some(5_000));
        assert_eq!(s.event, Some(WatchdogEvent::FirstFrame));
        // Same frame again: not new, ages.
        let s = w.observe(525_000, Some(&f1));
        assert!(!s.new_frame);
        assert_eq!(s.age_us, Some(505_000));
        assert_eq!(s.event, None);
        let s = w.observe(1_020_001, Some(&f1));
        assert_eq!(s.event, Some(WatchdogEvent::Stalled { since_ms: 1000 }));
        assert!(h.stalled());
        assert_eq!(w.observe(1_500_000, Some(&f1)).event, None, "reported once");
        let f2 = frame(2, 2_020_000);
        let s = w.observe(2_021_000, Some(&f2));
        assert_eq!(s.event, Some(WatchdogEvent::Resumed { after_ms: 2000 }));
        assert!(!h.stalled());
        assert_eq!(h.stalls(), 1);
        assert_eq!(h.last_frame_us(), 2_020_000);
    }

    #[test]
    fn watchdog_stalls_when_no_frame_ever_comes() {
        let mut w = Watchdog::new(500_000, 1_000);
        assert_eq!(w.observe(400_000, None).event, None);
        assert_eq!(
            w.observe(501_001, None).event,
            Some(WatchdogEvent::Stalled { since_ms: 500 })
        );
    }

    #[test]
    fn a_restarted_source_with_the_same_id_counts_as_new() {
        // A camera that restarts its frame counter still gives new frames: the receive
        // time tells them apart.
        let mut w = Watchdog::new(1_000_000, 0);
        w.observe(10, Some(&frame(5, 10)));
        assert!(w.observe(20, Some(&frame(5, 20))).new_frame);
    }
}
