//! The HIL driver: the harness is the whole vehicle (FC emulator, physics, camera).

use super::*;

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

/// Where the `stop` callback of [`Hil::run`] writes notes (kind, detail) into the
/// emulator's record, at the emulator's clock: the harness's own actions on the daemon.
pub type NoteSink<'a> = dyn FnMut(&'static str, String) + 'a;

/// The result of one HIL run.
#[derive(Clone, Debug, Serialize)]
pub struct HilResult {
    /// Outcome and episode metrics (the same as `eval`'s).
    #[serde(skip)]
    pub metrics: EpisodeMetrics,
    /// The autopilot's side: setpoints, unsafe ones, modes, rejected frames.
    pub fc: FcSummary,
    /// Frame-to-setpoint latency (ms: the setpoint reaching the link's socket, by the
    /// kernel's receive stamp on UDP, minus the frame starting to leave the harness),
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
    pub(super) cfg: HilConfig,
    pub(super) seed: u64,
    pub(super) sim: Sim,
    pub(super) fc: FcEmulator,
    pub(super) link: Link,
    pub(super) camera_events: Vec<ScriptedEvent>,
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
    pub fn run(
        &mut self,
        duration: Duration,
        stop: &mut dyn FnMut(&mut NoteSink<'_>) -> bool,
    ) -> Result<HilResult> {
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
                // When it reached our socket (the kernel's stamp), not when this thread got
                // to it: the companion's latency, not the emulator's wake-up.
                let stamped = self.link.last_arrival();
                let at = stamped.unwrap_or_else(Instant::now);
                if let Some(d) = sent.pull(&cam.sent_rx, &clock) {
                    self.fc.note_depth_frame(d);
                }
                let before = self.fc.rx_stats().frames;
                // It arrived after we last saw the link empty; when we were late ourselves,
                // possibly long before `t`.
                self.fc.receive_between(
                    link_empty_at,
                    t,
                    &buf[..n],
                    datagram,
                    stamped.map(|a| clock.secs_of(a)),
                );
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
                min_obstacle = min_obstacle
                    .min(self.sim.query_nearest(OBSTACLE_QUERY_M))
                    .min(self.sim.min_nearest_m());
                if outcome.is_none() {
                    outcome =
                        Outcome::of(&self.sim, self.cfg.success_radius_m, self.cfg.max_height_m);
                }
                let fc = &mut self.fc;
                if (outcome.is_some() && self.cfg.stop_on_outcome)
                    || stop(&mut |kind, detail| fc.add_note(t, kind, detail))
                {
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
pub(super) fn command_smoothness(sp: &[crate::fc::SetpointRecord]) -> f32 {
    let applied: Vec<_> = sp
        .iter()
        .filter(|r| r.verdict == crate::fc::SetpointVerdict::Applied)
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
