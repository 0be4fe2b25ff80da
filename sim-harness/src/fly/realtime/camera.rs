//! The camera thread: renders the world at camera rate and streams it, with the faults
//! the main loop sets; and the frames it sent, for the latency measure.

use super::*;

/// Camera faults set by the main loop, read by the camera thread.
#[derive(Default)]
pub(super) struct CameraFaults {
    pub(super) stall_until_us: AtomicU64,
    pub(super) zero_until_us: AtomicU64,
    /// While zeroing: the share of pixels that keep their depth, in millionths.
    pub(super) zero_keep_ppm: AtomicU32,
    pub(super) garbage: AtomicU32,
}

pub(super) struct CameraShared {
    pub(super) pose: Mutex<Option<(CameraPose, u64)>>,
    pub(super) faults: CameraFaults,
    pub(super) stop: AtomicBool,
}

/// What the camera thread reports at the end.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct CameraReport {
    /// Stream counters.
    pub stream: StreamStats,
    /// Render time per frame (ms).
    pub render_ms: Percentiles,
    /// Frame deadlines missed (render + send slower than the frame period).
    pub late_frames: u64,
}

pub(super) struct CameraThread {
    pub(super) shared: Arc<CameraShared>,
    pub(super) sent_rx: mpsc::Receiver<(u32, u32, Instant)>,
    pub(super) handle: Option<JoinHandle<CameraReport>>,
}

impl CameraThread {
    pub(super) fn spawn(
        world: World,
        cfg: CameraConfig,
        dest: SocketAddr,
        clock: RealtimeClock,
    ) -> Result<Self> {
        let mut cam = DepthCamera::new(cfg.clone()).map_err(anyhow::Error::msg)?;
        let mut streamer = DepthStreamer::new(dest).context("camera stream socket")?;
        let period_us = crate::sim::clock::period_us(cfg.rate_hz).map_err(anyhow::Error::msg)?;
        let shared = Arc::new(CameraShared {
            pose: Mutex::new(None),
            faults: CameraFaults::default(),
            stop: AtomicBool::new(false),
        });
        let (tx, rx) = mpsc::channel();
        let sh = shared.clone();
        let (w, h) = (cfg.width as u16, cfg.height as u16);
        let px = cfg.width.saturating_mul(cfg.height);
        if u16::try_from(cfg.width).is_err()
            || u16::try_from(cfg.height).is_err()
            || px > xnav_proto::camera::MAX_PIXELS
        {
            anyhow::bail!(
                "camera {}x{}: more than the {} pixels a streamed depth frame holds",
                cfg.width,
                cfg.height,
                xnav_proto::camera::MAX_PIXELS
            );
        }
        let scale_um = (cfg.depth_scale_m as f64 * 1e6).round().max(1.0) as u32;
        let handle = std::thread::Builder::new()
            .name("sim-camera".into())
            .spawn(move || {
                let mut rep = CameraReport::default();
                let mut render_ms = Vec::new();
                let mut zero = vec![0u16; w as usize * h as usize];
                let mut k: u64 = 1;
                while !sh.stop.load(Ordering::Relaxed) {
                    let deadline = k * period_us;
                    let now = clock.wall_us();
                    if deadline > now {
                        std::thread::sleep(Duration::from_micros((deadline - now).min(20_000)));
                        continue;
                    }
                    k += 1;
                    if clock.wall_us() > deadline + period_us {
                        rep.late_frames += 1;
                        k = clock.wall_us() / period_us + 1;
                    }
                    let g = sh.faults.garbage.swap(0, Ordering::Relaxed);
                    for i in 0..g {
                        streamer.send_garbage(i);
                    }
                    let Some((pose, stamp_us)) = *sh.pose.lock().expect("pose lock") else {
                        continue;
                    };
                    let t = clock.wall_us();
                    if t < sh.faults.stall_until_us.load(Ordering::Relaxed) {
                        streamer.stats.stalled += 1;
                        continue;
                    }
                    let t0 = Instant::now();
                    let frame: &[u16] = if t < sh.faults.zero_until_us.load(Ordering::Relaxed) {
                        let keep = sh.faults.zero_keep_ppm.load(Ordering::Relaxed);
                        if keep == 0 {
                            zero.fill(0);
                        } else {
                            zero.copy_from_slice(cam.render(&world, &pose));
                            blank_most(&mut zero, keep, k);
                        }
                        &zero
                    } else {
                        cam.render(&world, &pose)
                    };
                    render_ms.push(t0.elapsed().as_secs_f64() * 1e3);
                    // Announced before its first datagram leaves: a fast companion's setpoint
                    // made from this frame can reach the emulator before this thread runs
                    // again, and must be judged against this frame, not the one before.
                    // (`send_frame` refuses only a size that does not fit the stream,
                    // refused above before the thread starts.)
                    let id = streamer.next_frame_id();
                    let _ = tx.send((id, (stamp_us / 1000) as u32, Instant::now()));
                    let _ = streamer.send_frame(stamp_us, w, h, scale_um, frame);
                }
                rep.stream = streamer.stats;
                rep.render_ms = Percentiles::of(&render_ms);
                rep
            })
            .context("spawn camera thread")?;
        Ok(Self {
            shared,
            sent_rx: rx,
            handle: Some(handle),
        })
    }

    pub(super) fn set_pose(&self, pose: CameraPose, stamp_us: u64) {
        *self.shared.pose.lock().expect("pose lock") = Some((pose, stamp_us));
    }

    pub(super) fn apply(&self, e: &EventKind, now_us: u64) {
        let f = &self.shared.faults;
        match e {
            EventKind::CameraStall { duration_s } => f
                .stall_until_us
                .store(now_us + (duration_s * 1e6) as u64, Ordering::Relaxed),
            EventKind::CameraZero { duration_s, keep } => {
                f.zero_keep_ppm
                    .store((keep * 1e6).round() as u32, Ordering::Relaxed);
                f.zero_until_us
                    .store(now_us + (duration_s * 1e6) as u64, Ordering::Relaxed)
            }
            EventKind::CameraGarbage { count } => {
                f.garbage.fetch_add(*count, Ordering::Relaxed);
            }
            _ => {}
        }
    }

    pub(super) fn finish(&mut self) -> CameraReport {
        self.shared.stop.store(true, Ordering::Relaxed);
        self.handle
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default()
    }
}

impl Drop for CameraThread {
    fn drop(&mut self) {
        self.finish();
    }
}

/// Zero every pixel of `frame` but about `keep_ppm` millionths of them, chosen afresh for
/// each frame `k` (a hash of pixel index and frame: reproducible, no generator state).
pub(super) fn blank_most(frame: &mut [u16], keep_ppm: u32, k: u64) {
    for (i, px) in frame.iter_mut().enumerate() {
        let mut x = (i as u64) ^ k.wrapping_mul(0x9e37_79b9_7f4a_7c15);
        x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        x ^= x >> 31;
        if x % 1_000_000 >= u64::from(keep_ppm) {
            *px = 0;
        }
    }
}

/// Remembers when frames left: recent ones by stamp (to turn echoed stamps into latencies),
/// all of them by id (for [`latency_from_flight_log`]).
pub(super) struct SentFrames {
    pub(super) ring: std::collections::VecDeque<(u32, Instant)>,
    pub(super) by_id: Vec<(u32, f64)>,
}

impl SentFrames {
    pub(super) fn new() -> Self {
        Self {
            ring: std::collections::VecDeque::with_capacity(1024),
            by_id: Vec::new(),
        }
    }
    /// Take the camera thread's reports; returns the newest departure (s), if any.
    pub(super) fn pull(
        &mut self,
        rx: &mpsc::Receiver<(u32, u32, Instant)>,
        clock: &RealtimeClock,
    ) -> Option<f64> {
        let mut newest = None;
        while let Ok((id, ms, at)) = rx.try_recv() {
            newest = Some(clock.secs_of(at));
            if self.ring.len() == 1024 {
                self.ring.pop_front();
            }
            self.ring.push_back((ms, at));
            if self.by_id.len() < 10_000_000 {
                self.by_id.push((id, clock.secs_of(at)));
            }
        }
        newest
    }
    pub(super) fn find(&self, ms: u32) -> Option<Instant> {
        self.ring.iter().rev().find(|x| x.0 == ms).map(|x| x.1)
    }
}

/// Frame-to-setpoint latency without the companion's help, from its flight log.
///
/// `ticks`: the log's ticks that sent a setpoint, in order: (daemon time µs, id of the
/// depth frame used). `setpoints`: what the vehicle received, in order: (arrival s on our
/// clock, the setpoint's `time_boot_ms`). `frames`: (frame id, departure s on our clock).
///
/// The daemon stamps setpoints with its own clock, a constant offset from its tick clock.
/// `clock_sync_ms` is that offset as the daemon logged it (`clock_sync`, from the same
/// release time: exact to the millisecond); without it, the median difference over the
/// first setpoints paired in order, which is a whole tick wrong when an early setpoint
/// never reached the vehicle (every latency then reads one frame period too long). Every
/// setpoint is then matched to the tick within 3 ms of it. Latency = arrival - departure
/// of that tick's frame. Returns the latencies (ms) and the fraction of setpoints matched.
pub fn latency_from_flight_log(
    ticks: &[(u64, u32)],
    setpoints: &[(f64, u32)],
    frames: &[(u32, f64)],
    clock_sync_ms: Option<f64>,
) -> (Vec<f64>, f64) {
    if ticks.is_empty() || setpoints.is_empty() {
        return (Vec::new(), 0.0);
    }
    let c = clock_sync_ms.unwrap_or_else(|| {
        let n = ticks.len().min(setpoints.len()).min(200);
        let mut d: Vec<f64> = (0..n)
            .map(|i| setpoints[i].1 as f64 - ticks[i].0 as f64 / 1000.0)
            .collect();
        d.sort_by(f64::total_cmp);
        d[n / 2]
    });
    let departure: std::collections::HashMap<u32, f64> = frames.iter().copied().collect();
    let mut lat = Vec::new();
    for &(arrival, tbm) in setpoints {
        let want_us = (tbm as f64 - c) * 1000.0;
        let i = ticks.partition_point(|t| (t.0 as f64) < want_us);
        let best = [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter(|&k| k < ticks.len())
            .min_by(|&a, &b| {
                (ticks[a].0 as f64 - want_us)
                    .abs()
                    .total_cmp(&(ticks[b].0 as f64 - want_us).abs())
            });
        let Some(k) = best else { continue };
        if (ticks[k].0 as f64 - want_us).abs() > 3000.0 {
            continue;
        }
        if let Some(dep) = departure.get(&ticks[k].1) {
            let l = (arrival - dep) * 1e3;
            if (0.0..2000.0).contains(&l) {
                lat.push(l);
            }
        }
    }
    let f = lat.len() as f64 / setpoints.len() as f64;
    (lat, f)
}
