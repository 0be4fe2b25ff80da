//! One simulated vehicle in one world: the vehicle dynamics, rapier for collisions, the
//! crash rules, and simulated time. Camera rendering is separate (a [`DepthCamera`] renders
//! [`Sim::world`] from [`Sim::camera_pose`]), so any number of cameras can look.
//!
//! Time is an integer count of microseconds: lockstep runs advance it exactly, with no
//! floating-point drift, and a real-time driver paces the same calls with a wall clock
//! ([`crate::sim::clock::SimClock`]).
//!
//! [`DepthCamera`]: crate::sim::camera::DepthCamera

pub mod camera;
pub mod clock;
pub mod geom;
pub mod physics;
pub mod vehicle;
pub mod world;

use serde::{Deserialize, Serialize};

use crate::sim::camera::{CameraConfig, CameraPose};
use crate::sim::physics::Physics;
use crate::sim::vehicle::{Command, CommandError, Touchdown, Vehicle, VehicleParams, VehicleState};
use crate::sim::world::World;

/// Physics settings and crash rules.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Vehicle dynamics.
    pub vehicle: VehicleParams,
    /// Longest physics step (s); longer advances are split into equal substeps.
    pub physics_dt_max_s: f32,
    /// Nearer than this to an obstacle surface is a crash (m; the paper's d_min, 1 m).
    pub crash_distance_m: f32,
    /// A slow touchdown lands (flight controller emulation) instead of crashing
    /// (episodes: any ground contact is a crash).
    pub allow_landing: bool,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            vehicle: VehicleParams::default(),
            physics_dt_max_s: 0.01,
            crash_distance_m: 1.0,
            allow_landing: false,
        }
    }
}

/// Why the vehicle crashed.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CrashKind {
    /// rapier reported contact with obstacle `index`.
    Contact {
        /// Obstacle index in the world.
        index: usize,
    },
    /// Nearer than `crash_distance_m` to obstacle `index`.
    TooClose {
        /// Obstacle index in the world.
        index: usize,
        /// Distance at the time (m).
        distance_m: f32,
    },
    /// Hit the ground (too fast, or at all when landing is not allowed).
    Ground,
}

/// A crash: what, when, where.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Crash {
    /// What was hit.
    pub kind: CrashKind,
    /// Sim time (µs).
    pub time_us: u64,
    /// Vehicle position NED (m).
    pub pos_ned: [f32; 3],
}

/// Distance searched for the per-step nearest-obstacle tracking (m).
pub const NEAR_TRACK_M: f32 = 10.0;

/// A world, a vehicle and rapier, stepping together.
pub struct Sim {
    cfg: SimConfig,
    world: World,
    physics: Physics,
    vehicle: Vehicle,
    time_us: u64,
    crash: Option<Crash>,
    steps: u64,
    path_m: f32,
    nearest_m: f32,
    min_nearest_m: f32,
}

impl Sim {
    /// A sim with the vehicle hovering at the world's start (start heading), or resting
    /// on the ground below it when `landed`.
    pub fn new(cfg: SimConfig, world: World, landed: bool) -> Result<Sim, String> {
        if !(cfg.physics_dt_max_s.is_finite()
            && cfg.physics_dt_max_s >= 1e-4
            && cfg.physics_dt_max_s <= 0.1)
        {
            return Err(format!(
                "sim: physics_dt_max_s must be 1e-4..0.1 s, got {}",
                cfg.physics_dt_max_s
            ));
        }
        if !(cfg.crash_distance_m.is_finite() && cfg.crash_distance_m >= 0.0) {
            return Err(format!(
                "sim: crash_distance_m must be >= 0, got {}",
                cfg.crash_distance_m
            ));
        }
        let vehicle = Vehicle::new(
            cfg.vehicle.clone(),
            world.start(),
            world.start_yaw(),
            landed,
        )?;
        let s = *vehicle.state();
        let physics = Physics::new(&world, cfg.vehicle.radius, s.pos, s.attitude);
        let mut sim = Sim {
            cfg,
            world,
            physics,
            vehicle,
            time_us: 0,
            crash: None,
            steps: 0,
            path_m: 0.0,
            nearest_m: f32::INFINITY,
            min_nearest_m: f32::INFINITY,
        };
        sim.nearest_m = sim.query_nearest(NEAR_TRACK_M);
        sim.min_nearest_m = sim.nearest_m;
        Ok(sim)
    }

    /// The configuration.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// The world.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// rapier's side.
    pub fn physics(&self) -> &Physics {
        &self.physics
    }

    /// The vehicle (dynamics, command, refused-command count).
    pub fn vehicle(&self) -> &Vehicle {
        &self.vehicle
    }

    /// The vehicle's state.
    pub fn state(&self) -> &VehicleState {
        self.vehicle.state()
    }

    /// Sim time (µs since start).
    pub fn time_us(&self) -> u64 {
        self.time_us
    }

    /// Physics steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The crash, once there has been one (the vehicle is then frozen).
    pub fn crash(&self) -> Option<&Crash> {
        self.crash.as_ref()
    }

    /// Path flown so far (m).
    pub fn path_m(&self) -> f32 {
        self.path_m
    }

    /// Nearest obstacle surface after the last step (m; infinity beyond [`NEAR_TRACK_M`]).
    pub fn nearest_m(&self) -> f32 {
        self.nearest_m
    }

    /// Closest approach to any obstacle since start (m; infinity if never within [`NEAR_TRACK_M`]).
    pub fn min_nearest_m(&self) -> f32 {
        self.min_nearest_m
    }

    /// Nearest obstacle surface from the vehicle within `max_m` (infinity if none).
    pub fn query_nearest(&self, max_m: f32) -> f32 {
        self.world
            .nearest_obstacle(self.vehicle.state().pos, max_m)
            .map_or(f32::INFINITY, |x| x.1)
    }

    /// Give the vehicle a command; NaN/infinite ones are refused and counted.
    pub fn set_command(&mut self, cmd: Command) -> Result<(), CommandError> {
        self.vehicle.set_command(cmd)
    }

    /// Where a camera with `cfg` is, on this vehicle now.
    pub fn camera_pose(&self, cfg: &CameraConfig) -> CameraPose {
        cfg.pose_for(self.vehicle.state())
    }

    /// Advance by exactly `duration_us`, in equal substeps no longer than `physics_dt_max_s`.
    pub fn advance(&mut self, duration_us: u64) {
        let max_us = ((self.cfg.physics_dt_max_s as f64) * 1e6).round().max(1.0) as u64;
        let n = duration_us.div_ceil(max_us);
        let mut done = 0u64;
        for k in 1..=n {
            let upto = duration_us * k / n;
            self.step_us(upto - done);
            done = upto;
        }
    }

    /// One physics step of `dt_us` µs: dynamics, rapier, contacts, crash rules.
    pub fn step_us(&mut self, dt_us: u64) {
        if dt_us == 0 {
            return;
        }
        self.time_us += dt_us;
        self.steps += 1;
        let dt = dt_us as f32 * 1e-6;
        if self.crash.is_some() {
            let s = *self.vehicle.state();
            self.physics.step(dt, s.pos, s.attitude);
            return;
        }
        let p0 = self.vehicle.state().pos;
        let touchdown = self.vehicle.step(dt);
        let s = *self.vehicle.state();
        self.path_m += (s.pos - p0).length();
        self.physics.step(dt, s.pos, s.attitude);
        self.judge(touchdown);
    }

    /// External-pose mode: put the vehicle where another autopilot says it is, refresh
    /// contacts and judge collisions (no dynamics).
    pub fn set_external_state(&mut self, s: VehicleState, time_us: u64) {
        if !(s.pos.is_finite() && s.attitude.is_finite()) {
            return;
        }
        let p0 = self.vehicle.state().pos;
        self.vehicle.set_state(s);
        self.time_us = self.time_us.max(time_us);
        self.path_m += (s.pos - p0).length();
        self.physics.teleport(s.pos, s.attitude);
        let touchdown = if s.pos.z > -self.cfg.vehicle.radius {
            if s.vel.z > self.cfg.vehicle.land_speed_max {
                Touchdown::Hard
            } else {
                Touchdown::Landed
            }
        } else {
            Touchdown::None
        };
        if self.crash.is_none() {
            self.judge(touchdown);
        }
    }

    fn judge(&mut self, touchdown: Touchdown) {
        let s = *self.vehicle.state();
        let near = self.world.nearest_obstacle(s.pos, NEAR_TRACK_M);
        self.nearest_m = near.map_or(f32::INFINITY, |x| x.1);
        self.min_nearest_m = self.min_nearest_m.min(self.nearest_m);
        let contacts = self.physics.contacts();
        let kind = if let Some(index) = contacts.obstacle {
            Some(CrashKind::Contact { index })
        } else if let Some((index, d)) = near.filter(|x| x.1 < self.cfg.crash_distance_m) {
            Some(CrashKind::TooClose {
                index,
                distance_m: d,
            })
        } else if touchdown == Touchdown::Hard
            || (!self.cfg.allow_landing && (touchdown == Touchdown::Landed || contacts.ground))
        {
            Some(CrashKind::Ground)
        } else {
            None
        };
        if let Some(kind) = kind {
            self.crash = Some(Crash {
                kind,
                time_us: self.time_us,
                pos_ned: s.pos.to_array(),
            });
            self.vehicle.freeze();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::geom::Obstacle;
    use crate::sim::vehicle::Frame;
    use crate::sim::world::{WorldConfig, WorldKind};

    fn world_with(obstacles: Vec<Obstacle>) -> World {
        let mut d = World::generate(
            &WorldConfig {
                kind: WorldKind::Empty,
                random_start_yaw: false,
                ..Default::default()
            },
            0,
        )
        .unwrap()
        .desc()
        .clone();
        d.obstacles = obstacles;
        World::from_desc(d).unwrap()
    }

    fn forward(v: f32) -> Command {
        Command::Velocity {
            frame: Frame::BodyNed,
            vel: [v, 0.0, 0.0],
            yaw_rate: 0.0,
        }
    }

    #[test]
    fn flying_into_a_rock_is_a_crash_at_d_min() {
        let w = world_with(vec![Obstacle::Sphere {
            center: [15.0, 0.0, -2.0],
            radius: 2.0,
        }]);
        let mut sim = Sim::new(SimConfig::default(), w, false).unwrap();
        sim.set_command(forward(3.0)).unwrap();
        for _ in 0..100 {
            sim.advance(100_000);
        }
        let c = sim.crash().expect("crashed");
        assert!(
            matches!(c.kind, CrashKind::TooClose { index: 0, .. }),
            "{c:?}"
        );
        assert!((c.pos_ned[0] - 12.0).abs() < 0.1, "{c:?}");
        let p = sim.state().pos;
        sim.advance(1_000_000);
        assert_eq!(sim.state().pos, p, "frozen after a crash");
        assert!(sim.min_nearest_m() < 1.0 && sim.min_nearest_m() > 0.9);
    }

    #[test]
    fn rapier_contact_crash_when_d_min_is_zero() {
        let w = world_with(vec![Obstacle::Box {
            center: [10.0, 0.0, -2.0],
            half_extents: [1.0, 5.0, 3.0],
            rotation: [0.0, 0.0, 0.0, 1.0],
        }]);
        let cfg = SimConfig {
            crash_distance_m: 0.0,
            ..Default::default()
        };
        let mut sim = Sim::new(cfg, w, false).unwrap();
        sim.set_command(forward(2.0)).unwrap();
        for _ in 0..200 {
            sim.advance(100_000);
        }
        let c = sim.crash().expect("crashed");
        assert_eq!(c.kind, CrashKind::Contact { index: 0 });
        assert!((c.pos_ned[0] - 8.75).abs() < 0.1, "{c:?}");
    }

    #[test]
    fn descending_into_ground_crashes_unless_landing_allowed() {
        let down = Command::Velocity {
            frame: Frame::LocalNed,
            vel: [0.0, 0.0, 0.8],
            yaw_rate: 0.0,
        };
        let mut sim = Sim::new(SimConfig::default(), world_with(vec![]), false).unwrap();
        sim.set_command(down).unwrap();
        sim.advance(10_000_000);
        assert_eq!(sim.crash().map(|c| c.kind), Some(CrashKind::Ground));
        let cfg = SimConfig {
            allow_landing: true,
            ..Default::default()
        };
        let mut sim = Sim::new(cfg, world_with(vec![]), false).unwrap();
        sim.set_command(down).unwrap();
        sim.advance(10_000_000);
        assert!(sim.crash().is_none());
        assert!(sim.state().landed);
    }

    #[test]
    fn advance_splits_exactly_and_counts_time() {
        let mut sim = Sim::new(SimConfig::default(), world_with(vec![]), false).unwrap();
        sim.advance(100_000);
        assert_eq!(sim.steps(), 10);
        sim.advance(16_667);
        assert_eq!(sim.steps(), 12);
        assert_eq!(sim.time_us(), 116_667);
        sim.advance(0);
        assert_eq!(sim.time_us(), 116_667);
    }

    #[test]
    fn bad_config_refused() {
        for cfg in [
            SimConfig {
                physics_dt_max_s: f32::NAN,
                ..Default::default()
            },
            SimConfig {
                crash_distance_m: -1.0,
                ..Default::default()
            },
        ] {
            assert!(Sim::new(cfg, world_with(vec![]), false).is_err());
        }
    }
}
