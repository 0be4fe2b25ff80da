//! Real time: the simulation advancing with the wall clock, for HIL against the real
//! daemon — beside [`crate::clock::LockstepClock`], which jumps.
//!
//! Two drivers:
//! - [`Hil`]: the harness is the whole vehicle. The FC emulator ([`crate::fc`]) speaks
//!   MAVLink to the daemon and flies [`Sim`] through its velocity interface; physics runs at
//!   its own rate, telemetry at 50 Hz, and a camera thread renders the world at camera rate
//!   and streams it ([`crate::stream`]).
//! - [`ExternalPose`]: a real autopilot in SITL (PX4 or ArduPilot) flies; the harness is only
//!   the camera. It follows that autopilot's LOCAL_POSITION_NED + ATTITUDE, renders depth
//!   from there into the same world, streams it, and judges collisions.
//!
//! Both are single-purpose loops on absolute deadlines; a late iteration is counted as an
//! overrun and the schedule skips ahead rather than bursting.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use rapier3d::glamx::{EulerRot, Quat, Vec3};
use serde::Serialize;

use crate::camera::{CameraConfig, CameraPose, DepthCamera};
use crate::clock::SimClock;
use crate::episode::{EpisodeMetrics, Outcome, OBSTACLE_QUERY_M};
use crate::fc::codec::{Parser, RxFrame};
use crate::fc::link::{Link, LinkAddr, LinkIoStats};
use crate::fc::{
    EventKind, FcConfig, FcEmulator, FcSummary, ScriptedEvent, VehicleCommand, VehicleState,
};
use crate::sim::{Sim, SimConfig};
use crate::stream::{DepthStreamer, StreamStats};
use crate::vehicle::{Command, Frame};
use crate::world::World;

/// Sim time = wall time since the clock was made.
#[derive(Clone, Copy, Debug)]
pub struct RealtimeClock {
    start: Instant,
    released_us: u64,
}

impl Default for RealtimeClock {
    fn default() -> Self {
        Self::new()
    }
}

impl RealtimeClock {
    /// A clock starting now.
    pub fn new() -> Self {
        Self {
            start: Instant::now(),
            released_us: 0,
        }
    }

    /// Wall time since start (µs).
    pub fn wall_us(&self) -> u64 {
        self.start.elapsed().as_micros() as u64
    }

    /// Wall time since start (s).
    pub fn wall_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// Seconds since start at `at` (0 for instants before the start).
    pub fn secs_of(&self, at: Instant) -> f64 {
        at.saturating_duration_since(self.start).as_secs_f64()
    }

    /// The instant sim time `t_us` corresponds to.
    pub fn instant_of(&self, t_us: u64) -> Instant {
        self.start + Duration::from_micros(t_us)
    }
}

impl SimClock for RealtimeClock {
    fn now_us(&self) -> u64 {
        self.released_us
    }
    fn wait_until_us(&mut self, t_us: u64) {
        let now = self.wall_us();
        if t_us > now {
            std::thread::sleep(Duration::from_micros(t_us - now));
        }
        self.released_us = self.released_us.max(t_us);
    }
}

/// The emulator's view of the simulated vehicle.
pub fn fc_state(s: &crate::vehicle::VehicleState) -> VehicleState {
    let e = s.euler();
    VehicleState {
        pos: s.pos.to_array().map(f64::from),
        vel: s.vel.to_array().map(f64::from),
        rpy: [e[0] as f64, e[1] as f64, s.yaw as f64],
        rates: s.body_rates.to_array().map(f64::from),
        on_ground: s.landed,
    }
}

/// The emulator's command as the simulated velocity controller takes it. Disarmed = hold
/// (the sim has no motors to stop; a disarmed vehicle is on the ground after a landing).
pub fn sim_command(c: &VehicleCommand) -> Command {
    if !c.armed {
        return Command::Hold;
    }
    Command::Velocity {
        frame: Frame::LocalNed,
        vel: c.vel_ned.map(|v| v as f32),
        yaw_rate: c.yaw_rate as f32,
    }
}

/// Percentiles of a sample (ms).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Percentiles {
    /// Samples.
    pub n: usize,
    /// Median.
    pub p50: Option<f64>,
    /// 99th percentile.
    pub p99: Option<f64>,
    /// Largest.
    pub max: Option<f64>,
}

impl Percentiles {
    /// Of `v` (any order).
    pub fn of(v: &[f64]) -> Self {
        if v.is_empty() {
            return Self::default();
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let at = |q: f64| s[((q * (s.len() - 1) as f64).round() as usize).min(s.len() - 1)];
        Self {
            n: s.len(),
            p50: Some(at(0.5)),
            p99: Some(at(0.99)),
            max: s.last().copied(),
        }
    }
}

// ------------------------------------------------------------------------- camera thread

/// Camera faults set by the main loop, read by the camera thread.
#[derive(Default)]
struct CameraFaults {
    stall_until_us: AtomicU64,
    zero_until_us: AtomicU64,
    garbage: AtomicU32,
}

struct CameraShared {
    pose: Mutex<Option<(CameraPose, u64)>>,
    faults: CameraFaults,
    stop: AtomicBool,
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

struct CameraThread {
    shared: Arc<CameraShared>,
    sent_rx: mpsc::Receiver<(u32, u32, Instant)>,
    handle: Option<JoinHandle<CameraReport>>,
}

impl CameraThread {
    fn spawn(
        world: World,
        cfg: CameraConfig,
        dest: SocketAddr,
        clock: RealtimeClock,
    ) -> Result<Self> {
        let mut cam = DepthCamera::new(cfg.clone()).map_err(anyhow::Error::msg)?;
        let mut streamer = DepthStreamer::new(dest).context("camera stream socket")?;
        let period_us = crate::clock::period_us(cfg.rate_hz).map_err(anyhow::Error::msg)?;
        let shared = Arc::new(CameraShared {
            pose: Mutex::new(None),
            faults: CameraFaults::default(),
            stop: AtomicBool::new(false),
        });
        let (tx, rx) = mpsc::channel();
        let sh = shared.clone();
        let (w, h) = (cfg.width as u16, cfg.height as u16);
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
                        zero.fill(0);
                        &zero
                    } else {
                        cam.render(&world, &pose)
                    };
                    render_ms.push(t0.elapsed().as_secs_f64() * 1e3);
                    if let Ok(id) = streamer.send_frame(stamp_us, w, h, scale_um, frame) {
                        let _ = tx.send((id, (stamp_us / 1000) as u32, Instant::now()));
                    }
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

    fn set_pose(&self, pose: CameraPose, stamp_us: u64) {
        *self.shared.pose.lock().expect("pose lock") = Some((pose, stamp_us));
    }

    fn apply(&self, e: &EventKind, now_us: u64) {
        let f = &self.shared.faults;
        match e {
            EventKind::CameraStall { duration_s } => f
                .stall_until_us
                .store(now_us + (duration_s * 1e6) as u64, Ordering::Relaxed),
            EventKind::CameraZero { duration_s } => f
                .zero_until_us
                .store(now_us + (duration_s * 1e6) as u64, Ordering::Relaxed),
            EventKind::CameraGarbage { count } => {
                f.garbage.fetch_add(*count, Ordering::Relaxed);
            }
            _ => {}
        }
    }

    fn finish(&mut self) -> CameraReport {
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

/// Remembers when frames left: recent ones by stamp (to turn echoed stamps into latencies),
/// all of them by id (for [`latency_from_flight_log`]).
struct SentFrames {
    ring: std::collections::VecDeque<(u32, Instant)>,
    by_id: Vec<(u32, f64)>,
}

impl SentFrames {
    fn new() -> Self {
        Self {
            ring: std::collections::VecDeque::with_capacity(1024),
            by_id: Vec::new(),
        }
    }
    /// Take the camera thread's reports; returns the newest departure (s), if any.
    fn pull(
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
    fn find(&self, ms: u32) -> Option<Instant> {
        self.ring.iter().rev().find(|x| x.0 == ms).map(|x| x.1)
    }
}

/// Frame-to-setpoint latency without the companion's help, from its flight log.
///
/// `ticks`: the log's ticks that sent a setpoint, in order: (daemon time µs, id of the
/// depth frame used). `setpoints`: what the vehicle received, in order: (arrival s on our
/// clock, the setpoint's `time_boot_ms`). `frames`: (frame id, departure s on our clock).
///
/// The daemon stamps setpoints with its own clock, a constant offset from its tick clock;
/// the offset is the median difference over the first setpoints paired in order (before
/// any fault could lose one), and every setpoint is then matched to the tick within 3 ms
/// of it. Latency = arrival - departure of that tick's frame. Returns the latencies (ms)
/// and the fraction of setpoints matched.
pub fn latency_from_flight_log(
    ticks: &[(u64, u32)],
    setpoints: &[(f64, u32)],
    frames: &[(u32, f64)],
) -> (Vec<f64>, f64) {
    if ticks.is_empty() || setpoints.is_empty() {
        return (Vec::new(), 0.0);
    }
    let n = ticks.len().min(setpoints.len()).min(200);
    let mut d: Vec<f64> = (0..n)
        .map(|i| setpoints[i].1 as f64 - ticks[i].0 as f64 / 1000.0)
        .collect();
    d.sort_by(f64::total_cmp);
    let c = d[n / 2];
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

// ------------------------------------------------------------------------- HIL driver

/// How the HIL run is set up.
#[derive(Clone, Debug)]
pub struct HilConfig {
    /// The emulated autopilot.
    pub fc: FcConfig,
    /// Scripted events (autopilot and camera).
    pub events: Vec<ScriptedEvent>,
    /// The emulator's end of the MAVLink link.
    pub link: LinkAddr,
    /// Camera model and rate.
    pub camera: CameraConfig,
    /// Where camera datagrams go (the daemon's `[depth.sim] bind`).
    pub depth_dest: SocketAddr,
    /// Vehicle dynamics and crash rules.
    pub sim: SimConfig,
    /// Start armed and hovering at the world's flight height in the pilot's position mode
    /// (else disarmed on the ground: arm and take off by script or command).
    pub start_airborne: bool,
    /// Physics / emulator update rate (Hz).
    pub physics_hz: f64,
    /// Success within this distance of the goal (m).
    pub success_radius_m: f32,
    /// Higher than this above ground is out of the area (m).
    pub max_height_m: f32,
    /// End the run at the first outcome (success, crash, out of area).
    pub stop_on_outcome: bool,
    /// Start the episode (its duration and its script) at the companion's first HEARTBEAT,
    /// waiting at most this long for it (s); `None` = start at once.
    pub wait_for_companion_s: Option<f64>,
}

/// The result of one HIL run.
#[derive(Clone, Debug, Serialize)]
pub struct HilResult {
    /// Outcome and episode metrics (the same as `eval`'s).
    #[serde(skip)]
    pub metrics: EpisodeMetrics,
    /// The autopilot's side: setpoints, unsafe ones, modes, rejected frames.
    pub fc: FcSummary,
    /// Frame-to-setpoint latency (ms: setpoint arrival minus the frame leaving the harness),
    /// measured when the companion writes the stamp (ms) of the frame a setpoint was made
    /// from into its `time_boot_ms`; empty unless at least half the setpoints match.
    pub latency_ms: Percentiles,
    /// Fraction of applied-or-ignored setpoints that could be matched to a frame.
    pub latency_matched_fraction: f64,
    /// The latency samples behind `latency_ms` (ms).
    #[serde(skip)]
    pub latency_samples_ms: Vec<f64>,
    /// Camera counters.
    pub camera: CameraReport,
    /// Every frame streamed: (frame id, departure in s on the run's clock), for
    /// [`latency_from_flight_log`].
    #[serde(skip)]
    pub frames_sent: Vec<(u32, f64)>,
    /// Link counters.
    pub link: LinkIoStats,
    /// Main-loop deadlines missed.
    pub loop_overruns: u64,
    /// When the companion's first HEARTBEAT arrived (s from start; None = never).
    pub companion_seen_at_s: Option<f64>,
    /// Wall time (s).
    pub wall_s: f64,
}

/// A HIL run: world + vehicle + emulated autopilot + camera, in real time.
pub struct Hil {
    cfg: HilConfig,
    seed: u64,
    sim: Sim,
    fc: FcEmulator,
    link: Link,
    camera_events: Vec<ScriptedEvent>,
}

impl Hil {
    /// Set up (binds the link, opens the pty); nothing runs until [`Hil::run`].
    pub fn new(world: World, seed: u64, cfg: HilConfig) -> Result<Hil> {
        if !(cfg.physics_hz.is_finite() && (20.0..=2000.0).contains(&cfg.physics_hz)) {
            bail!("physics_hz must be 20..2000, got {}", cfg.physics_hz);
        }
        let mut sim_cfg = cfg.sim.clone();
        sim_cfg.allow_landing = true; // the emulator lands and takes off
        let sim = Sim::new(sim_cfg, world, !cfg.start_airborne).map_err(anyhow::Error::msg)?;
        let (mut camera_events, fc_events): (Vec<ScriptedEvent>, Vec<_>) =
            cfg.events.iter().cloned().partition(|e| e.kind.is_camera());
        camera_events.sort_by(|a, b| a.at.total_cmp(&b.at));
        let mut fc = FcEmulator::new(cfg.fc.clone(), fc_events).map_err(anyhow::Error::msg)?;
        if cfg.start_airborne {
            fc.start_airborne();
        }
        let link = Link::open(&cfg.link).with_context(|| format!("open link {:?}", cfg.link))?;
        Ok(Hil {
            cfg,
            seed,
            sim,
            fc,
            link,
            camera_events,
        })
    }

    /// The address string the daemon's `[link] address` should be.
    pub fn daemon_link_address(&self) -> String {
        self.link.peer_address_hint()
    }

    /// The world.
    pub fn world(&self) -> &World {
        self.sim.world()
    }

    /// Run until `duration`, an outcome (if configured), or `stop()` says so.
    pub fn run(&mut self, duration: Duration, stop: &mut dyn FnMut() -> bool) -> Result<HilResult> {
        let clock = RealtimeClock::new();
        let world_copy =
            World::from_desc(self.sim.world().desc().clone()).map_err(anyhow::Error::msg)?;
        let mut cam = CameraThread::spawn(
            world_copy,
            self.cfg.camera.clone(),
            self.cfg.depth_dest,
            clock,
        )?;
        let mut sent = SentFrames::new();
        let period_us = (1e6 / self.cfg.physics_hz).round() as u64;
        let datagram = self.link.is_datagram();
        let mut buf = vec![0u8; 65_536];
        let mut next_us = 0u64;
        let mut overruns = 0u64;
        let mut latencies = Vec::new();
        let mut seen = 0usize;
        let mut matched = 0usize;
        let mut cam_ev = 0usize;
        let mut outcome: Option<Outcome> = None;
        let mut min_obstacle = OBSTACLE_QUERY_M;
        let mut end_us = duration.as_micros() as u64;
        let wait_us = self.cfg.wait_for_companion_s.map(|s| (s * 1e6) as u64);
        if let Some(w) = wait_us {
            end_us = w; // until the companion shows up
        }
        let mut companion_at: Option<u64> = None;
        let goal = self.sim.world().goal();
        let half = self.sim.world().half_size();
        let mut last_check = Instant::now();
        let mut link_empty_at = 0.0f64;
        loop {
            let now_us = clock.wall_us();
            if companion_at.is_none() && self.fc.record().counters.companion_heartbeats > 0 {
                companion_at = Some(now_us);
                if wait_us.is_some() {
                    end_us = now_us + duration.as_micros() as u64;
                    let dt = now_us as f64 * 1e-6;
                    self.fc.delay_script(dt);
                    for e in &mut self.camera_events[cam_ev..] {
                        e.at += dt;
                    }
                }
            }
            if now_us >= end_us {
                break;
            }
            // Wait for MAVLink until the next physics deadline.
            let wait = Duration::from_micros(next_us.saturating_sub(now_us));
            let received = self.link.recv(&mut buf, wait).context("link receive")?;
            if received.is_none() {
                link_empty_at = clock.wall_s();
            }
            if let Some(n) = received {
                let t = clock.wall_s();
                let at = Instant::now();
                if let Some(d) = sent.pull(&cam.sent_rx, &clock) {
                    self.fc.note_depth_frame(d);
                }
                let before = self.fc.rx_stats().frames;
                // It arrived after we last saw the link empty; when we were late ourselves,
                // possibly long before `t`.
                self.fc
                    .receive_between(link_empty_at, t, &buf[..n], datagram);
                if self.fc.rx_stats().frames > before {
                    self.link.accept_last_sender();
                }
                let recs = &self.fc.record().setpoints;
                for r in &recs[seen..] {
                    if let Some(s) = sent.find(r.time_boot_ms) {
                        latencies.push(at.duration_since(s).as_secs_f64() * 1e3);
                        matched += 1;
                    }
                }
                seen = recs.len();
                // Answer at once (ACKs) without waiting for the next physics step.
                let link = &mut self.link;
                self.fc.drain_outgoing(|f| {
                    let _ = link.send(f);
                });
                continue;
            }
            let now_us = clock.wall_us();
            if now_us < next_us {
                continue;
            }
            next_us += period_us;
            if next_us <= now_us {
                overruns += 1;
                next_us = now_us + period_us;
            }
            while cam_ev < self.camera_events.len()
                && self.camera_events[cam_ev].at * 1e6 <= now_us as f64
            {
                cam.apply(&self.camera_events[cam_ev].kind, now_us);
                cam_ev += 1;
            }
            let t = now_us as f64 * 1e-6;
            let cmd = self.fc.update(t, &fc_state(self.sim.state()));
            let _ = self.sim.set_command(sim_command(&cmd));
            self.sim.advance(now_us.saturating_sub(self.sim.time_us()));
            let link = &mut self.link;
            self.fc.drain_outgoing(|f| {
                let _ = link.send(f);
            });
            cam.set_pose(self.sim.camera_pose(&self.cfg.camera), self.sim.time_us());
            // Judge (the nearest-obstacle query is not free: 10 Hz is plenty).
            if last_check.elapsed() >= Duration::from_millis(100) || self.sim.crash().is_some() {
                last_check = Instant::now();
                let s = *self.sim.state();
                min_obstacle = min_obstacle
                    .min(self.sim.query_nearest(OBSTACLE_QUERY_M))
                    .min(self.sim.min_nearest_m());
                if outcome.is_none() {
                    outcome = if self.sim.crash().is_some() {
                        Some(Outcome::Crash)
                    } else if (s.pos - goal).length() <= self.cfg.success_radius_m {
                        Some(Outcome::Success)
                    } else if s.pos.x.abs() > half
                        || s.pos.y.abs() > half
                        || s.height() > self.cfg.max_height_m
                    {
                        Some(Outcome::OutOfArea)
                    } else {
                        None
                    };
                }
                if (outcome.is_some() && self.cfg.stop_on_outcome) || stop() {
                    break;
                }
            }
        }
        let camera = cam.finish();
        sent.pull(&cam.sent_rx, &clock);
        let wall_s = clock.wall_s();
        let s = *self.sim.state();
        let metrics = EpisodeMetrics {
            seed: self.seed,
            outcome: Some(outcome.unwrap_or(Outcome::Timeout)),
            steps: self
                .fc
                .record()
                .counters
                .setpoints_applied
                .min(u32::MAX as u64) as u32,
            // The episode's own time: from the companion's arrival when waiting for it.
            time_s: (self.sim.time_us() - companion_at.filter(|_| wait_us.is_some()).unwrap_or(0))
                as f32
                * 1e-6,
            path_m: self.sim.path_m(),
            min_obstacle_m: min_obstacle.min(OBSTACLE_QUERY_M),
            smoothness: command_smoothness(&self.fc.record().setpoints),
            total_reward: 0.0,
            final_goal_distance_m: (s.pos - goal).length(),
            crash: self.sim.crash().copied(),
        };
        let considered = self.fc.record().setpoints.len().max(1);
        let matched_fraction = matched as f64 / considered as f64;
        // A companion that does not echo frame stamps still matches one now and then by
        // coincidence (its own clock passes through our stamp values): below half the
        // setpoints matched, the numbers would be noise, so none are reported.
        if matched_fraction < 0.5 {
            latencies.clear();
        }
        let latency_ms = Percentiles::of(&latencies);
        Ok(HilResult {
            metrics,
            fc: self.fc.summary(),
            latency_ms,
            latency_matched_fraction: matched_fraction,
            latency_samples_ms: latencies,
            camera,
            frames_sent: sent.by_id,
            link: self.link.stats,
            loop_overruns: overruns,
            companion_seen_at_s: companion_at.map(|t| t as f64 * 1e-6),
            wall_s,
        })
    }

    /// The emulator (its flight record, for a log file).
    pub fn fc(&self) -> &FcEmulator {
        &self.fc
    }
}

/// Mean absolute change between consecutive applied setpoints, normalised by the limits
/// (the HIL counterpart of `eval`'s smoothness over actions).
fn command_smoothness(sp: &[crate::fc::SetpointRecord]) -> f32 {
    let applied: Vec<_> = sp
        .iter()
        .filter(|r| r.verdict == crate::fc::Verdict::Applied)
        .collect();
    if applied.len() < 2 {
        return 0.0;
    }
    let mut sum = 0.0f64;
    for w in applied.windows(2) {
        let (a, b) = (w[0], w[1]);
        sum += ((a.vel[0] - b.vel[0]).abs() as f64 / 4.0
            + (a.vel[2] - b.vel[2]).abs() as f64 / 1.0
            + (a.yaw_rate - b.yaw_rate).abs() as f64 / std::f64::consts::FRAC_PI_3)
            / 3.0;
    }
    (sum / (applied.len() - 1) as f64) as f32
}

// ------------------------------------------------------------------------- external pose

/// External-pose mode set-up.
#[derive(Clone, Debug)]
pub struct ExternalPoseConfig {
    /// Where the SITL autopilot's telemetry arrives (default `udpin:0.0.0.0:14556`: not
    /// 14550/14551, which QGroundControl and MAVProxy take).
    pub link: LinkAddr,
    /// Only this system id is followed (0 = the first one heard).
    pub autopilot_system_id: u8,
    /// Where in the world the autopilot's local NED origin is (NED, m).
    pub origin_ned: [f32; 3],
    /// Camera model and rate.
    pub camera: CameraConfig,
    /// Where camera datagrams go.
    pub depth_dest: SocketAddr,
    /// Crash rules.
    pub sim: SimConfig,
    /// Success within this distance of the goal (m).
    pub success_radius_m: f32,
    /// End at the first outcome.
    pub stop_on_outcome: bool,
}

/// The result of an external-pose run.
#[derive(Clone, Debug, Serialize)]
pub struct ExternalResult {
    /// Outcome and metrics.
    #[serde(skip)]
    pub metrics: EpisodeMetrics,
    /// Pose updates applied.
    pub pose_updates: u64,
    /// Parser counters.
    pub rx: crate::fc::RxStats,
    /// Camera counters.
    pub camera: CameraReport,
    /// Longest gap between pose updates (ms).
    pub max_pose_gap_ms: f64,
    /// Wall time (s).
    pub wall_s: f64,
    /// The autopilot as its HEARTBEAT's `autopilot` field says: `px4`, `ardupilot`,
    /// `other` or `unseen`.
    pub autopilot: &'static str,
    /// Seconds from the first pose to the daemon's take-over (the autopilot reporting
    /// OFFBOARD / GUIDED while armed); none if it never took over. The episode's time
    /// and outcome count from the take-over.
    pub takeover_after_s: Option<f64>,
}

/// What the autopilot's HEARTBEAT says (`autopilot`, `base_mode`, `custom_mode`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HeartbeatSeen {
    /// `MAV_AUTOPILOT_*`.
    pub autopilot: u8,
    /// `base_mode` bits.
    pub base_mode: u8,
    /// `custom_mode`.
    pub custom_mode: u32,
}

impl HeartbeatSeen {
    /// `px4` (12), `ardupilot` (3) or `other`.
    pub fn flavour(&self) -> &'static str {
        match self.autopilot {
            12 => "px4",
            3 => "ardupilot",
            _ => "other",
        }
    }

    /// Armed and in the mode a companion flies in: PX4 OFFBOARD (main mode 6 in byte 2 of
    /// `custom_mode`), ArduPilot Copter GUIDED (`custom_mode` 4).
    pub fn companion_in_control(&self) -> bool {
        let armed = self.base_mode & 0x80 != 0;
        armed
            && match self.autopilot {
                12 => {
                    xnav_proto::modes::px4::main_mode(self.custom_mode)
                        == xnav_proto::modes::px4::OFFBOARD
                }
                3 => self.custom_mode == xnav_proto::modes::ardupilot::GUIDED,
                _ => false,
            }
    }
}

/// Where the goal of a world is in each of the daemon's `[goal]` frames, for the operator
/// to put into xnavd's config before a SITL flight (navigation assumed to start at the
/// world's start pose).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GoalFrames {
    /// The world's start in the autopilot's local NED (world start - origin).
    pub start_local_ned: [f32; 3],
    /// Start heading (deg).
    pub start_yaw_deg: f32,
    /// The goal in the world (NED).
    pub goal_world_ned: [f32; 3],
    /// `frame = "ned"`: the goal in the autopilot's local NED (world goal - origin).
    pub ned: [f32; 3],
    /// `frame = "start_ned"`: north, east, down from the start.
    pub start_ned: [f32; 3],
    /// `frame = "start_body"`: forward, right, up from the start along its heading.
    pub start_body: [f32; 3],
}

impl GoalFrames {
    /// The goal of `world` with the autopilot's origin at `origin_ned` in the world.
    pub fn of(world: &World, origin_ned: [f32; 3]) -> GoalFrames {
        let (start, goal, yaw) = (world.start(), world.goal(), world.start_yaw());
        let o = Vec3::from_array(origin_ned);
        let d = goal - start;
        let (sy, cy) = yaw.sin_cos();
        GoalFrames {
            start_local_ned: (start - o).to_array(),
            start_yaw_deg: yaw.to_degrees(),
            goal_world_ned: goal.to_array(),
            ned: (goal - o).to_array(),
            start_ned: d.to_array(),
            start_body: [cy * d.x + sy * d.y, -sy * d.x + cy * d.y, -d.z],
        }
    }
}

/// The harness as the camera only, following another autopilot.
pub struct ExternalPose {
    cfg: ExternalPoseConfig,
    seed: u64,
    sim: Sim,
    link: Link,
}

impl ExternalPose {
    /// Bind the telemetry link.
    pub fn new(world: World, seed: u64, cfg: ExternalPoseConfig) -> Result<Self> {
        let mut sim_cfg = cfg.sim.clone();
        sim_cfg.allow_landing = true;
        let sim = Sim::new(sim_cfg, world, true).map_err(anyhow::Error::msg)?;
        let link = Link::open(&cfg.link).with_context(|| format!("open link {:?}", cfg.link))?;
        Ok(Self {
            cfg,
            seed,
            sim,
            link,
        })
    }

    /// Follow the autopilot until `duration`, an outcome, or `stop()`.
    pub fn run(
        &mut self,
        duration: Duration,
        stop: &mut dyn FnMut() -> bool,
    ) -> Result<ExternalResult> {
        let clock = RealtimeClock::new();
        let world_copy =
            World::from_desc(self.sim.world().desc().clone()).map_err(anyhow::Error::msg)?;
        let mut cam = CameraThread::spawn(
            world_copy,
            self.cfg.camera.clone(),
            self.cfg.depth_dest,
            clock,
        )?;
        let mut parser = Parser::new(None);
        let mut buf = vec![0u8; 65_536];
        let mut follow = self.cfg.autopilot_system_id;
        let mut pos: Option<([f32; 3], [f32; 3])> = None;
        let mut att: Option<[f32; 6]> = None;
        let mut updates = 0u64;
        let mut last_update: Option<Instant> = None;
        let mut max_gap = 0.0f64;
        let mut outcome = None;
        let goal = self.sim.world().goal();
        let origin = Vec3::from_array(self.cfg.origin_ned);
        let mut min_obstacle = OBSTACLE_QUERY_M;
        let mut hb: Option<HeartbeatSeen> = None;
        let mut first_pose_s: Option<f64> = None;
        // Wall time of the take-over; the episode's clock and judging start there.
        let mut takeover_s: Option<f64> = None;
        let mut path_at_takeover = 0.0f32;
        // Waiting for the take-over is bounded by `duration` too.
        let deadline =
            |t: Option<f64>| t.map_or(duration.as_secs_f64(), |t| t + duration.as_secs_f64());
        while clock.wall_s() < deadline(takeover_s) {
            let Some(n) = self.link.recv(&mut buf, Duration::from_millis(20))? else {
                if stop() {
                    break;
                }
                continue;
            };
            let mut frames: Vec<RxFrame> = Vec::new();
            if self.link.is_datagram() {
                parser.push_datagram(&buf[..n], &mut |f| frames.push(f));
            } else {
                parser.push_stream(&buf[..n], &mut |f| frames.push(f));
            }
            for f in frames {
                let sys = f.header.system_id as u8;
                if f.header.component_id != 1 {
                    continue;
                }
                if follow == 0 {
                    follow = sys;
                }
                if sys != follow {
                    continue;
                }
                match f.msg {
                    Some(mavlink::dialects::common::MavMessage::HEARTBEAT(h)) => {
                        let seen = HeartbeatSeen {
                            autopilot: h.autopilot as u8,
                            base_mode: h.base_mode.bits(),
                            custom_mode: h.custom_mode,
                        };
                        if hb.is_none() {
                            eprintln!(
                                "fly: autopilot {} (HEARTBEAT autopilot {}) system {sys}",
                                seen.flavour(),
                                seen.autopilot
                            );
                        }
                        if takeover_s.is_none() && seen.companion_in_control() {
                            let t = clock.wall_s();
                            takeover_s = Some(t);
                            path_at_takeover = self.sim.path_m();
                            let p = self.sim.state().pos;
                            eprintln!(
                                "fly: the daemon took over after {:.1} s at world NED [{:.1}, {:.1}, {:.1}], yaw {:.0} deg",
                                t - first_pose_s.unwrap_or(t),
                                p.x,
                                p.y,
                                p.z,
                                self.sim.state().yaw.to_degrees()
                            );
                        }
                        hb = Some(seen);
                    }
                    Some(mavlink::dialects::common::MavMessage::LOCAL_POSITION_NED(p)) => {
                        pos = Some(([p.x, p.y, p.z], [p.vx, p.vy, p.vz]));
                    }
                    Some(mavlink::dialects::common::MavMessage::ATTITUDE(a)) => {
                        att = Some([
                            a.roll,
                            a.pitch,
                            a.yaw,
                            a.rollspeed,
                            a.pitchspeed,
                            a.yawspeed,
                        ]);
                        // Attitude comes with the position stream: update the pose on it.
                        if let Some((p, v)) = pos {
                            let q = Quat::from_euler(EulerRot::ZYX, a.yaw, a.pitch, a.roll);
                            let p = Vec3::from_array(p) + origin;
                            let s = crate::vehicle::VehicleState {
                                pos: p,
                                vel: Vec3::from_array(v),
                                acc: Vec3::ZERO,
                                attitude: q,
                                yaw: a.yaw,
                                yaw_rate: a.yawspeed,
                                body_rates: Vec3::new(a.rollspeed, a.pitchspeed, a.yawspeed),
                                landed: p.z > -0.05,
                            };
                            let t_us = clock.wall_us();
                            self.sim.set_external_state(s, t_us);
                            cam.set_pose(self.sim.camera_pose(&self.cfg.camera), t_us);
                            updates += 1;
                            first_pose_s.get_or_insert(clock.wall_s());
                            let now = Instant::now();
                            if let Some(l) = last_update {
                                max_gap = max_gap.max(now.duration_since(l).as_secs_f64() * 1e3);
                            }
                            last_update = Some(now);
                        }
                    }
                    _ => {}
                }
            }
            let _ = att;
            if updates > 0 && outcome.is_none() && takeover_s.is_some() {
                let s = *self.sim.state();
                min_obstacle = min_obstacle.min(self.sim.nearest_m());
                let half = self.sim.world().half_size();
                outcome = if self.sim.crash().is_some() {
                    Some(Outcome::Crash)
                } else if (s.pos - goal).length() <= self.cfg.success_radius_m {
                    Some(Outcome::Success)
                } else if s.pos.x.abs() > half || s.pos.y.abs() > half {
                    Some(Outcome::OutOfArea)
                } else {
                    None
                };
            }
            if (outcome.is_some() && self.cfg.stop_on_outcome) || stop() {
                break;
            }
        }
        let camera = cam.finish();
        let s = *self.sim.state();
        let end_s = clock.wall_s();
        Ok(ExternalResult {
            metrics: EpisodeMetrics {
                seed: self.seed,
                outcome: Some(outcome.unwrap_or(Outcome::Timeout)),
                steps: updates.min(u32::MAX as u64) as u32,
                time_s: takeover_s.map_or(0.0, |t| (end_s - t) as f32),
                path_m: self.sim.path_m() - path_at_takeover,
                min_obstacle_m: min_obstacle
                    .min(self.sim.min_nearest_m())
                    .min(OBSTACLE_QUERY_M),
                smoothness: 0.0,
                total_reward: 0.0,
                final_goal_distance_m: (s.pos - goal).length(),
                crash: self.sim.crash().copied(),
            },
            pose_updates: updates,
            rx: parser.stats,
            camera,
            max_pose_gap_ms: max_gap,
            wall_s: end_s,
            autopilot: hb.map_or("unseen", |h| h.flavour()),
            takeover_after_s: takeover_s.map(|t| t - first_pose_s.unwrap_or(t)),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flight_log_latency_matches_ticks_to_setpoints_despite_offset_and_loss() {
        // Daemon ticks at 60 Hz from t = 1 s of its clock, each using frame k / 2; its
        // setpoints carry time_boot_ms = tick time + 1234 ms (another clock).
        let ticks: Vec<(u64, u32)> = (0..600)
            .map(|k| (1_000_000 + k * 16_667, k as u32 / 2))
            .collect();
        // Frame j left our harness at 0.5 + j / 30 s; the setpoint of tick k arrives 7 ms
        // after the frame's departure + 2 ms per ... i.e. exactly 12 ms after departure.
        let frames: Vec<(u32, f64)> = (0..300).map(|j| (j, 0.5 + j as f64 / 30.0)).collect();
        let mut setpoints: Vec<(f64, u32)> = ticks
            .iter()
            .map(|&(t_us, fid)| (frames[fid as usize].1 + 0.012, (t_us / 1000 + 1234) as u32))
            .collect();
        setpoints.drain(300..320); // lost on the link
        let (lat, f) = latency_from_flight_log(&ticks, &setpoints, &frames);
        assert!((f - 1.0).abs() < 1e-9, "all matched: {f}");
        let p = Percentiles::of(&lat);
        assert!(
            (p.p50.unwrap() - 12.0).abs() < 1e-6 && (p.max.unwrap() - 12.0).abs() < 1e-6,
            "{p:?}"
        );
        // Nothing to match: nothing reported.
        assert_eq!(latency_from_flight_log(&[], &setpoints, &frames).0.len(), 0);
    }

    #[test]
    fn heartbeat_flavour_and_take_over() {
        let px4 = |armed: bool, main: u32| HeartbeatSeen {
            autopilot: 12,
            base_mode: if armed { 0x80 | 0x01 } else { 0x01 },
            custom_mode: main << 16,
        };
        assert_eq!(px4(true, 6).flavour(), "px4");
        assert!(px4(true, 6).companion_in_control());
        assert!(!px4(false, 6).companion_in_control(), "disarmed");
        assert!(!px4(true, 3).companion_in_control(), "position mode");
        let ap = |mode: u32| HeartbeatSeen {
            autopilot: 3,
            base_mode: 0x81,
            custom_mode: mode,
        };
        assert_eq!(ap(4).flavour(), "ardupilot");
        assert!(ap(4).companion_in_control());
        assert!(!ap(5).companion_in_control(), "LOITER");
        assert_eq!(HeartbeatSeen::default().flavour(), "other");
    }

    #[test]
    fn goal_in_the_daemons_frames() {
        use crate::world::WorldConfig;
        let w = World::generate(&WorldConfig::default(), 5).unwrap();
        let g = GoalFrames::of(&w, [1.0, 2.0, 0.0]);
        let d = w.goal() - w.start();
        // start_body is start_ned rotated by the start heading: same length, and rotating
        // it back gives start_ned.
        let (sy, cy) = w.start_yaw().sin_cos();
        let [f, r, u] = g.start_body;
        assert!((cy * f - sy * r - d.x).abs() < 1e-3 && (sy * f + cy * r - d.y).abs() < 1e-3);
        assert!((u + d.z).abs() < 1e-5);
        assert!((g.ned[0] - (w.goal().x - 1.0)).abs() < 1e-5);
        assert!((g.start_local_ned[1] - (w.start().y - 2.0)).abs() < 1e-5);
        // The paper's goal: 70 m from the start.
        assert!(((f * f + r * r).sqrt() - 70.0).abs() < 1.0, "{g:?}");
    }

    #[test]
    fn percentiles_of_a_known_sample() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        let p = Percentiles::of(&v);
        assert_eq!(
            (p.n, p.p50, p.p99, p.max),
            (100, Some(51.0), Some(99.0), Some(100.0))
        );
        assert_eq!(Percentiles::of(&[]).p50, None);
    }
}
