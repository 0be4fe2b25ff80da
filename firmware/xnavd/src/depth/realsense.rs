//! Intel RealSense D435(i) depth source (`source = "realsense"`, cargo feature `realsense`).
//!
//! Why it is shaped like this:
//! - **All of librealsense lives on one camera thread.** The context, the pipeline and every
//!   frame are created, used and dropped there; the control loop only ever sees
//!   [`FrameBuf`]s through a preallocated triple buffer ([`crate::slots::triple_buffer`]):
//!   [`xnav_logic::ports::DepthSource::latest`] takes no lock, makes no call into C and allocates nothing.
//! - **The frame watchdog decides, not the disconnect callback.** librealsense does not always
//!   report an unplugged camera, so the camera thread restarts the stream whenever no frame
//!   arrived for `depth.watchdog_ms`, or the loop's [`crate::depth::Watchdog`] calls the
//!   camera stalled: it drops the pipeline and the context, re-enumerates the devices once a
//!   second until the camera is back, and starts the same stream again. Meanwhile the loop
//!   sees frames age and holds.
//! - **The camera's depth scale is applied**, read from the first frame of each stream start
//!   (`RS2_OPTION_DEPTH_UNITS`, 1 mm on a D435 unless changed), into
//!   [`FrameBuf::depth_scale_m`]; the z16 values are copied as they are (0 = no return).
//! - **No camera is a clear start-up error** ([`RealsenseError::NoDevice`]) that says what
//!   to check, not a librealsense exception text.
//!
//! The frame copy ([`copy_z16`]) has no librealsense in it and is compiled and tested in every
//! build; the device part needs the `realsense` feature and a librealsense2 (>= 2.56) that
//! pkg-config finds (on the Jetson the real one, in CI `scripts/realsense-shim.sh`).

use xnav_logic::ports::{FrameBuf, MAX_FRAME_PIXELS};

/// Why a frame from the camera was not taken (the camera thread logs it, keeps the previous
/// frame in the slot, and the watchdog restarts the stream if it persists).
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum FrameCopyError {
    /// Not 16 bits per pixel: the stream is not z16.
    #[error("frame has {0} bits per pixel, z16 needs 16")]
    NotZ16(usize),
    /// Bigger than the preallocated buffers ([`MAX_FRAME_PIXELS`]).
    #[error("frame {width}x{height} exceeds the {max} pixel buffers")]
    TooLarge {
        /// Columns.
        width: usize,
        /// Rows.
        height: usize,
        /// [`MAX_FRAME_PIXELS`].
        max: usize,
    },
    /// A row stride shorter than a row.
    #[error("row stride {stride} bytes is shorter than a row of {width} z16 pixels")]
    BadStride {
        /// Bytes per row as reported.
        stride: usize,
        /// Columns.
        width: usize,
    },
    /// Fewer data bytes than `stride * (height - 1) + 2 * width`.
    #[error("frame data has {have} bytes, {need} needed")]
    ShortData {
        /// Bytes present.
        have: usize,
        /// Bytes needed.
        need: usize,
    },
    /// A depth scale that is not a finite positive number of metres per unit.
    #[error("depth scale {0} m/unit is not a positive finite number")]
    BadScale(f32),
    /// Zero columns or rows.
    #[error("empty frame {width}x{height}")]
    Empty {
        /// Columns.
        width: usize,
        /// Rows.
        height: usize,
    },
}

/// Copy one z16 frame (`height` rows of `stride` bytes, little-endian `u16` per pixel) into a
/// preallocated [`FrameBuf`], with its size and depth scale. Allocation-free; on error `dst`'s
/// size fields are left as they were, so a half-written buffer is never published as valid.
///
/// The identity fields (`frame_id`, `received_us`, `sensor_us`) are the caller's to set.
pub fn copy_z16(
    data: &[u8],
    width: usize,
    height: usize,
    stride: usize,
    bits_per_pixel: usize,
    depth_scale_m: f32,
    dst: &mut FrameBuf,
) -> Result<(), FrameCopyError> {
    if bits_per_pixel != 16 {
        return Err(FrameCopyError::NotZ16(bits_per_pixel));
    }
    if width == 0 || height == 0 {
        return Err(FrameCopyError::Empty { width, height });
    }
    let pixels = width.saturating_mul(height);
    if pixels > MAX_FRAME_PIXELS || pixels > dst.pixels.len() {
        return Err(FrameCopyError::TooLarge {
            width,
            height,
            max: MAX_FRAME_PIXELS.min(dst.pixels.len()),
        });
    }
    let row_bytes = 2 * width;
    if stride < row_bytes {
        return Err(FrameCopyError::BadStride { stride, width });
    }
    let need = stride * (height - 1) + row_bytes;
    if data.len() < need {
        return Err(FrameCopyError::ShortData {
            have: data.len(),
            need,
        });
    }
    if !(depth_scale_m.is_finite() && depth_scale_m > 0.0) {
        return Err(FrameCopyError::BadScale(depth_scale_m));
    }
    for (row, out) in dst.pixels[..pixels].chunks_exact_mut(width).enumerate() {
        let src = &data[row * stride..row * stride + row_bytes];
        for (o, b) in out.iter_mut().zip(src.chunks_exact(2)) {
            *o = u16::from_le_bytes([b[0], b[1]]);
        }
    }
    dst.width = width;
    dst.height = height;
    dst.depth_scale_m = depth_scale_m;
    Ok(())
}

/// Longest exposure-to-dequeue delay believed (ms): a host-clock stamp further back than
/// this, or in the future, says the clocks disagree (a wall-clock step), not that the frame
/// is that old; the frame then ages from its receipt.
pub const MAX_CAPTURE_DELAY_MS: f64 = 1000.0;

/// The frame's exposure on the daemon's clock (µs), from librealsense's frame time stamp.
///
/// Only a stamp in a host-clock domain (`GLOBAL_TIME`: the camera's clock mapped to the
/// host's, the default on a D435; `SYSTEM_TIME`: the host's arrival time) is comparable
/// with the host: its distance from the wall clock now (`wall_now_ms`), taken at the
/// receipt (`received_us`, our monotonic clock), is how long ago the frame was exposed. A
/// `HARDWARE_CLOCK` stamp (`host_domain = false`) is the camera's own and gives `None`, as
/// does a delay outside 0..[`MAX_CAPTURE_DELAY_MS`] (a jitter of up to 2 ms into the future
/// is taken as 0).
pub fn capture_on_our_clock(
    stamp_ms: f64,
    host_domain: bool,
    wall_now_ms: f64,
    received_us: u64,
) -> Option<u64> {
    if !host_domain || !stamp_ms.is_finite() || stamp_ms <= 0.0 {
        return None;
    }
    let delay_ms = wall_now_ms - stamp_ms;
    if !(-2.0..=MAX_CAPTURE_DELAY_MS).contains(&delay_ms) {
        return None;
    }
    let delay_us = (delay_ms.max(0.0) * 1000.0) as u64;
    Some(received_us.saturating_sub(delay_us))
}

#[cfg(feature = "realsense")]
pub use device::{spawn, RealsenseError};

#[cfg(feature = "realsense")]
mod device {
    use std::collections::HashSet;
    use std::ffi::CString;
    use std::sync::atomic::Ordering;
    use std::sync::{mpsc, Arc};
    use std::time::Duration;

    use realsense_rust::config::Config;
    use realsense_rust::context::Context;
    use realsense_rust::device::Device;
    use realsense_rust::frame::DepthFrame;
    use realsense_rust::kind::{Rs2CameraInfo, Rs2Format, Rs2StreamKind, Rs2TimestampDomain};
    use realsense_rust::pipeline::{ActivePipeline, FrameWaitError, InactivePipeline};
    use realsense_rust::prelude::FrameEx;

    use super::copy_z16;
    use crate::config::RealsenseConfig;
    use crate::depth::{Producer, SlotSource, WatchdogHandle};
    use xnav_logic::ports::Clock;

    /// How long one wait for a frame blocks the camera thread (then it checks stop/restart;
    /// [`Producer::stop`] must be seen within 100 ms).
    const WAIT: Duration = Duration::from_millis(100);
    /// Between two attempts to find the camera again after it went away.
    const RETRY: Duration = Duration::from_secs(1);
    /// How long [`spawn`] waits for the first stream start.
    const OPEN_TIMEOUT: Duration = Duration::from_secs(15);
    /// The same complaint is logged at most this often (µs).
    const LOG_EVERY_US: u64 = 10_000_000;
    /// What a D435 reports unless reconfigured, used if the first frame cannot tell.
    const DEFAULT_DEPTH_SCALE_M: f32 = 0.001;

    /// What can stop the RealSense source from starting. Each message says what to check.
    #[derive(Debug, thiserror::Error)]
    pub enum RealsenseError {
        /// librealsense sees no camera at all.
        #[error(
            "no RealSense camera found (librealsense lists no device). Check that the D435 is \
             plugged into a USB 3 port with a USB 3 cable, that `rs-enumerate-devices` lists it, \
             and that the udev rule deploy/99-xnav.rules is installed (the xnav user reaches the \
             camera through the plugdev and video groups)"
        )]
        NoDevice,
        /// Cameras are there, but not the one `depth.realsense.serial` names.
        #[error(
            "no RealSense camera with serial {serial} (depth.realsense.serial); connected: {found}"
        )]
        SerialNotFound {
            /// The configured serial number.
            serial: String,
            /// Serial numbers of the cameras that are there.
            found: String,
        },
        /// The configured stream cannot be started on this camera.
        #[error(
            "cannot start the depth stream {width}x{height} z16 at {fps} fps on {device}: \
             {reason}. A D435 on USB 3 supports 848x480 up to 90 fps; on a USB 2 link only \
             smaller modes (e.g. 640x480 at 30 fps) work (depth.realsense in the config)"
        )]
        Stream {
            /// Columns asked for.
            width: u32,
            /// Rows asked for.
            height: u32,
            /// Frame rate asked for.
            fps: u32,
            /// Name and serial of the camera.
            device: String,
            /// librealsense's reason.
            reason: String,
        },
        /// librealsense itself failed (for instance an API version mismatch: xnavd needs
        /// librealsense >= 2.56).
        #[error("librealsense: {0} (xnavd is built against the librealsense 2.56 API)")]
        Library(String),
        /// The camera thread did not report a started stream in time.
        #[error("the RealSense camera did not start streaming within {0:?}")]
        Timeout(Duration),
        /// The camera thread could not be spawned.
        #[error("cannot start the camera thread: {0}")]
        Thread(#[from] std::io::Error),
    }

    /// What the camera thread needs to (re)start the stream.
    #[derive(Clone, Debug)]
    struct Settings {
        width: u32,
        height: u32,
        fps: u32,
        serial: String,
        watchdog_us: u64,
    }

    /// One running stream. Field order is drop order: the pipeline goes before its context.
    struct Session {
        pipeline: Option<ActivePipeline>,
        _context: Context,
        device: String,
        depth_scale_m: Option<f32>,
    }

    impl Drop for Session {
        fn drop(&mut self) {
            if let Some(p) = self.pipeline.take() {
                drop(p.stop());
            }
        }
    }

    /// Find the camera, start the configured depth stream, and hand its frames to the loop
    /// through a [`SlotSource`] (name `realsense`).
    ///
    /// Blocks until the first stream start succeeded or failed (at most 15 s), so a missing
    /// camera is a start-up error ([`RealsenseError::NoDevice`]). Afterwards the camera thread
    /// restarts the stream by itself when no frame came for `watchdog` (`depth.watchdog_ms`)
    /// or when the loop's frame watchdog (`verdict`, from [`crate::depth::Watchdog::handle`])
    /// calls the camera stalled, and keeps looking for the camera once a second while it is
    /// gone. Frames are stamped on `clock`, the daemon's clock. In the [`SlotSource`]'s
    /// stats: `frames` published, `rejected` frames refused by [`copy_z16`], `errors` device
    /// errors and stream restarts.
    pub fn spawn(
        cfg: &RealsenseConfig,
        watchdog: Duration,
        verdict: WatchdogHandle,
        clock: Arc<dyn Clock>,
    ) -> Result<SlotSource, RealsenseError> {
        let settings = Settings {
            width: cfg.width,
            height: cfg.height,
            fps: cfg.fps,
            serial: cfg.serial.trim().to_string(),
            watchdog_us: u64::try_from(watchdog.as_micros())
                .unwrap_or(u64::MAX)
                .max(1),
        };
        let (started_tx, started_rx) = mpsc::channel::<Result<String, RealsenseError>>();
        let source = SlotSource::spawn("realsense", move |p| {
            // The first start is reported to spawn(); later ones are only logged.
            match start_stream(&settings) {
                Ok(session) => {
                    let _ = started_tx.send(Ok(session.device.clone()));
                    camera_thread(settings, session, p, verdict, clock);
                }
                Err(e) => {
                    let _ = started_tx.send(Err(e));
                }
            }
        })?;
        match started_rx.recv_timeout(OPEN_TIMEOUT) {
            Ok(Ok(device)) => {
                tracing::info!(
                    "realsense: {device}: depth {}x{} z16 at {} fps",
                    cfg.width,
                    cfg.height,
                    cfg.fps
                );
                Ok(source)
            }
            // Dropping the source stops and joins its thread (already returned here).
            Ok(Err(e)) => Err(e),
            Err(_) => {
                // The thread may be stuck inside librealsense: leak it rather than block
                // start-up on a join; the daemon exits with this error anyway.
                std::mem::forget(source);
                Err(RealsenseError::Timeout(OPEN_TIMEOUT))
            }
        }
    }

    fn info(device: &Device, what: Rs2CameraInfo) -> String {
        device
            .info(what)
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    }

    /// Create a context, find the camera and start the depth stream on it.
    fn start_stream(s: &Settings) -> Result<Session, RealsenseError> {
        let context = Context::new().map_err(|e| RealsenseError::Library(e.to_string()))?;
        let devices = context.query_devices(HashSet::new());
        if devices.is_empty() {
            return Err(RealsenseError::NoDevice);
        }
        let listed: Vec<(String, String)> = devices
            .iter()
            .map(|d| {
                (
                    info(d, Rs2CameraInfo::Name),
                    info(d, Rs2CameraInfo::SerialNumber),
                )
            })
            .collect();
        drop(devices);
        let chosen = if s.serial.is_empty() {
            listed.first()
        } else {
            listed.iter().find(|(_, serial)| *serial == s.serial)
        };
        let Some((name, serial)) = chosen.cloned() else {
            return Err(RealsenseError::SerialNotFound {
                serial: s.serial.clone(),
                found: listed
                    .iter()
                    .map(|(n, sn)| format!("{sn} ({n})"))
                    .collect::<Vec<_>>()
                    .join(", "),
            });
        };
        let device = format!("{name} serial {serial}");
        let stream_err = |reason: String| RealsenseError::Stream {
            width: s.width,
            height: s.height,
            fps: s.fps,
            device: device.clone(),
            reason,
        };

        let mut config = Config::new();
        config
            .enable_stream(
                Rs2StreamKind::Depth,
                None,
                s.width as usize,
                s.height as usize,
                Rs2Format::Z16,
                s.fps as usize,
            )
            .map_err(|e| stream_err(e.to_string()))?;
        if !serial.is_empty() {
            let c = CString::new(serial.clone())
                .map_err(|_| stream_err("serial number contains a NUL byte".into()))?;
            config
                .enable_device_from_serial(&c)
                .map_err(|e| stream_err(e.to_string()))?;
        }
        let pipeline = InactivePipeline::try_from(&context)
            .map_err(|e| RealsenseError::Library(e.to_string()))?;
        let pipeline = pipeline
            .start(Some(config))
            .map_err(|e| stream_err(e.to_string()))?;
        Ok(Session {
            pipeline: Some(pipeline),
            _context: context,
            device,
            depth_scale_m: None,
        })
    }

    /// Rate limit for repeated complaints: true if one is due now.
    fn due(last_us: &mut Option<u64>, now_us: u64) -> bool {
        match *last_us {
            Some(t) if now_us.saturating_sub(t) < LOG_EVERY_US => false,
            _ => {
                *last_us = Some(now_us);
                true
            }
        }
    }

    /// Whether to restart the stream now: silent for longer than the watchdog since the
    /// last frame or (re)start, or called stalled by the loop's watchdog and not restarted
    /// within the last watchdog period (one restart per period, however long the stall).
    pub(super) fn restart_due(
        now_us: u64,
        last_frame_us: u64,
        last_start_us: u64,
        watchdog_us: u64,
        loop_says_stalled: bool,
    ) -> bool {
        let since_start = now_us.saturating_sub(last_start_us);
        let silent = now_us.saturating_sub(last_frame_us.max(last_start_us));
        silent > watchdog_us || (loop_says_stalled && since_start > watchdog_us)
    }

    /// Sleep `total` in steps short enough to see `stop` within [`WAIT`].
    fn sleep_unless_stopped(p: &Producer, total: Duration) {
        let mut left = total;
        while !left.is_zero() && p.running() {
            let step = left.min(WAIT);
            std::thread::sleep(step);
            left -= step;
        }
    }

    /// The camera thread: wait for frames and publish them; restart on stall.
    fn camera_thread(
        settings: Settings,
        first: Session,
        mut p: Producer,
        verdict: WatchdogHandle,
        clock: Arc<dyn Clock>,
    ) {
        let mut session = Some(first);
        let mut last_frame_us = 0;
        let mut last_start_us = clock.now_us();
        let mut frame_id: u32 = 0;
        let mut last_wait_err = None;
        let mut last_bad_frame = None;
        let mut last_retry_log = None;
        while p.running() {
            let Some(s) = session.as_mut() else {
                // The camera went away: look for it again, once a second.
                match start_stream(&settings) {
                    Ok(s) => {
                        tracing::info!("realsense: {} streaming again", s.device);
                        session = Some(s);
                        last_start_us = clock.now_us();
                        last_retry_log = None;
                    }
                    Err(e) => {
                        if due(&mut last_retry_log, clock.now_us()) {
                            tracing::warn!("realsense: {e}; retrying every {RETRY:?}");
                        }
                        sleep_unless_stopped(&p, RETRY);
                    }
                }
                continue;
            };
            let Some(pipeline) = s.pipeline.as_mut() else {
                session = None;
                continue;
            };
            match pipeline.wait(Some(WAIT)) {
                Ok(composite) => {
                    for frame in composite.frames_of_type::<DepthFrame>() {
                        let scale = *s.depth_scale_m.get_or_insert_with(|| {
                            frame
                                .depth_units()
                                .ok()
                                .filter(|u| u.is_finite() && *u > 0.0)
                                .unwrap_or_else(|| {
                                    tracing::warn!(
                                        "realsense: camera reports no depth units; assuming \
                                         {DEFAULT_DEPTH_SCALE_M} m"
                                    );
                                    DEFAULT_DEPTH_SCALE_M
                                })
                        });
                        // SAFETY: librealsense guarantees `get_data_size()` readable bytes at
                        // `get_data()` for as long as the frame is alive; `frame` outlives
                        // `data`, which is dropped at the end of this iteration.
                        let data = unsafe {
                            std::slice::from_raw_parts(
                                (frame.get_data() as *const std::os::raw::c_void).cast::<u8>(),
                                frame.get_data_size(),
                            )
                        };
                        let buf = p.tx.back_mut();
                        match copy_z16(
                            data,
                            frame.width(),
                            frame.height(),
                            frame.stride(),
                            frame.bits_per_pixel(),
                            scale,
                            buf,
                        ) {
                            Ok(()) => {
                                // Our own counter: the camera's restarts at each stream start.
                                frame_id = frame_id.wrapping_add(1);
                                buf.frame_id = frame_id;
                                buf.received_us = clock.now_us();
                                let ts = frame.timestamp();
                                let wall_now_ms = std::time::SystemTime::now()
                                    .duration_since(std::time::UNIX_EPOCH)
                                    .map_or(0.0, |d| d.as_secs_f64() * 1000.0);
                                buf.captured_us = super::capture_on_our_clock(
                                    ts,
                                    matches!(
                                        frame.timestamp_domain(),
                                        Rs2TimestampDomain::GlobalTime
                                            | Rs2TimestampDomain::SystemTime
                                    ),
                                    wall_now_ms,
                                    buf.received_us,
                                );
                                buf.sensor_us = if ts.is_finite() && ts > 0.0 {
                                    (ts * 1000.0) as u64
                                } else {
                                    0
                                };
                                last_frame_us = buf.received_us;
                                p.publish();
                                p.stats.frames.fetch_add(1, Ordering::Relaxed);
                            }
                            Err(e) => {
                                p.stats.rejected.fetch_add(1, Ordering::Relaxed);
                                if due(&mut last_bad_frame, clock.now_us()) {
                                    tracing::warn!("realsense: frame refused: {e}");
                                }
                            }
                        }
                    }
                }
                Err(FrameWaitError::DidTimeoutBeforeFrameArrival) => {}
                Err(e) => {
                    p.stats.errors.fetch_add(1, Ordering::Relaxed);
                    if due(&mut last_wait_err, clock.now_us()) {
                        tracing::warn!("realsense: {e}");
                    }
                    // An error returns at once: do not spin on a dead device.
                    std::thread::sleep(WAIT);
                }
            }
            let now = clock.now_us();
            if restart_due(
                now,
                last_frame_us,
                last_start_us,
                settings.watchdog_us,
                verdict.stalled(),
            ) {
                tracing::warn!(
                    "realsense: no depth frame for {} ms (unplugged?): restarting the stream",
                    now.saturating_sub(last_frame_us.max(last_start_us)) / 1000
                );
                session = None; // stops the pipeline, drops the context
                p.stats.errors.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;
        use crate::hw::MonotonicClock;

        /// CI has no camera: what must come out is the clear "no camera" error, reached
        /// through the real librealsense (the pyrealsense2 shim in CI).
        #[test]
        fn no_camera_gives_the_clear_no_device_error() {
            let cfg = RealsenseConfig::default();
            let err = spawn(
                &cfg,
                Duration::from_secs(1),
                WatchdogHandle::default(),
                Arc::new(MonotonicClock),
            )
            .map(|_| ())
            .expect_err("a camera is connected: this test expects none");
            assert!(matches!(err, RealsenseError::NoDevice), "{err:?}");
            let msg = err.to_string();
            assert!(msg.starts_with("no RealSense camera found"), "{msg}");
            assert!(
                msg.contains("USB 3") && msg.contains("99-xnav.rules"),
                "{msg}"
            );
        }

        #[test]
        fn restart_when_silent_longer_than_the_watchdog() {
            let w = 1_000_000;
            // Frames flowing: no restart, whatever the start time.
            assert!(!restart_due(5_000_000, 4_990_000, 0, w, false));
            // Silent for just over the watchdog since the last frame: restart.
            assert!(restart_due(6_000_001, 5_000_000, 0, w, false));
            // Just restarted: the silence counts from the restart, not the last frame.
            assert!(!restart_due(6_500_000, 1_000_000, 6_000_000, w, false));
            assert!(restart_due(7_000_001, 1_000_000, 6_000_000, w, false));
        }

        #[test]
        fn the_loops_stall_verdict_restarts_once_per_watchdog_period() {
            let w = 1_000_000;
            // The loop calls it stalled (frames reach us but not it, or it timed out
            // first): restart, unless we restarted less than a period ago.
            assert!(restart_due(5_000_000, 4_990_000, 3_000_000, w, true));
            assert!(!restart_due(5_000_000, 4_990_000, 4_500_000, w, true));
        }

        #[test]
        fn repeated_complaints_are_rate_limited() {
            let mut last = None;
            assert!(due(&mut last, 5));
            assert!(!due(&mut last, 5 + LOG_EVERY_US - 1));
            assert!(due(&mut last, 5 + LOG_EVERY_US));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exposure_time_is_taken_from_a_host_clock_stamp_only() {
        let wall = 1_766_000_000_000.0;
        // Exposed 33 ms before the receipt: the age counts from there.
        assert_eq!(
            capture_on_our_clock(wall - 33.0, true, wall, 5_000_000),
            Some(4_967_000)
        );
        // The camera's own clock: not comparable, ages count from the receipt.
        assert_eq!(
            capture_on_our_clock(wall - 33.0, false, wall, 5_000_000),
            None
        );
        // A stamp in the future (beyond jitter) or far back: the clocks disagree.
        assert_eq!(
            capture_on_our_clock(wall + 50.0, true, wall, 5_000_000),
            None
        );
        assert_eq!(
            capture_on_our_clock(wall - 5_000.0, true, wall, 5_000_000),
            None
        );
        assert_eq!(
            capture_on_our_clock(wall + 1.0, true, wall, 5_000_000),
            Some(5_000_000)
        );
        assert_eq!(capture_on_our_clock(f64::NAN, true, wall, 5_000_000), None);
        // Early in the process: never below zero.
        assert_eq!(
            capture_on_our_clock(wall - 500.0, true, wall, 1_000),
            Some(0)
        );
    }

    fn z16_bytes(values: &[u16], width: usize, stride: usize) -> Vec<u8> {
        let mut out = Vec::new();
        for row in values.chunks(width) {
            let start = out.len();
            for v in row {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.resize(start + stride, 0xAB); // padding that must not be read
        }
        out
    }

    #[test]
    fn copies_rows_through_the_stride_and_sets_size_and_scale() {
        let values: Vec<u16> = (0..12).map(|i| i * 1000 + 1).collect();
        let data = z16_bytes(&values, 4, 10); // 4 px = 8 bytes + 2 padding
        let mut buf = FrameBuf::new();
        copy_z16(&data, 4, 3, 10, 16, 0.000_125, &mut buf).unwrap();
        assert_eq!((buf.width, buf.height), (4, 3));
        assert_eq!(buf.depth_scale_m, 0.000_125);
        assert_eq!(buf.as_frame().data, &values[..]);
    }

    #[test]
    fn zero_means_no_return_and_is_kept() {
        let data = z16_bytes(&[0, 65535, 0, 1], 2, 4);
        let mut buf = FrameBuf::new();
        copy_z16(&data, 2, 2, 4, 16, 0.001, &mut buf).unwrap();
        assert_eq!(buf.as_frame().data, &[0, 65535, 0, 1]);
    }

    #[test]
    fn d435_default_mode_fits_the_preallocated_buffers() {
        let (w, h) = (848, 480);
        let data = vec![0x11; 2 * w * h];
        let mut buf = FrameBuf::new();
        copy_z16(&data, w, h, 2 * w, 16, 0.001, &mut buf).unwrap();
        assert!(buf.as_frame().data.iter().all(|&v| v == 0x1111));
    }

    #[test]
    fn bad_frames_are_refused_and_leave_the_buffer_as_it_was() {
        let mut buf = FrameBuf::new();
        copy_z16(&z16_bytes(&[7; 4], 2, 4), 2, 2, 4, 16, 0.001, &mut buf).unwrap();
        let data = vec![0u8; 64];
        let cases = [
            (
                copy_z16(&data, 2, 2, 4, 8, 0.001, &mut buf),
                FrameCopyError::NotZ16(8),
            ),
            (
                copy_z16(&data, 0, 2, 4, 16, 0.001, &mut buf),
                FrameCopyError::Empty {
                    width: 0,
                    height: 2,
                },
            ),
            (
                copy_z16(&data, 4, 2, 6, 16, 0.001, &mut buf),
                FrameCopyError::BadStride {
                    stride: 6,
                    width: 4,
                },
            ),
            (
                copy_z16(&data, 8, 8, 16, 16, 0.001, &mut buf),
                FrameCopyError::ShortData {
                    have: 64,
                    need: 128,
                },
            ),
            (
                copy_z16(&data, 2, 2, 4, 16, f32::NAN, &mut buf).map_err(|e| {
                    // NaN != NaN: compare the variant only.
                    assert!(matches!(e, FrameCopyError::BadScale(s) if s.is_nan()));
                    FrameCopyError::BadScale(0.0)
                }),
                FrameCopyError::BadScale(0.0),
            ),
            (
                copy_z16(&data, 2, 2, 4, 16, -0.001, &mut buf),
                FrameCopyError::BadScale(-0.001),
            ),
            (
                copy_z16(&data, 4096, 4096, 8192, 16, 0.001, &mut buf),
                FrameCopyError::TooLarge {
                    width: 4096,
                    height: 4096,
                    max: MAX_FRAME_PIXELS,
                },
            ),
            (
                copy_z16(&data, usize::MAX, 2, 4, 16, 0.001, &mut buf),
                FrameCopyError::TooLarge {
                    width: usize::MAX,
                    height: 2,
                    max: MAX_FRAME_PIXELS,
                },
            ),
        ];
        for (got, want) in cases {
            assert_eq!(got, Err(want));
        }
        assert_eq!((buf.width, buf.height), (2, 2));
        assert_eq!(buf.as_frame().data, &[7, 7, 7, 7]);
    }
}
