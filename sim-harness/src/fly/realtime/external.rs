//! External pose: a real autopilot in SITL flies; the harness is only the camera.

use super::*;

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
    pub(super) cfg: ExternalPoseConfig,
    pub(super) seed: u64,
    pub(super) sim: Sim,
    pub(super) link: Link,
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
                            let s = crate::sim::vehicle::VehicleState {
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
                min_obstacle = min_obstacle.min(self.sim.nearest_m());
                // External-pose flights have no height ceiling (their config has none).
                outcome = Outcome::of(&self.sim, self.cfg.success_radius_m, f32::INFINITY);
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
