//! The desktop stand-in for the RealSense camera and the Pixhawk: a rapier3d world,
//! a PX4-like quadrotor, a fast ray-cast depth camera, the paper's episodes, and the
//! commands that fly the firmware's own policy code in it.
//!
//! Four rooms, one role each:
//! - [`sim`]: the simulator. [`sim::geom`], [`sim::world`]: worlds from a seed (stones,
//!   trees), as analytic primitives in NED; [`sim::physics`]: the world mirrored into
//!   rapier (ground cuboid, obstacle colliders, a kinematic vehicle body) for contacts and
//!   reference ray casts; [`sim::vehicle`]: PX4-like velocity/position control with
//!   acceleration, jerk, tilt and yaw-rate limits and a first-order lag; [`sim::Sim`]:
//!   vehicle + rapier + crash rules + integer sim time; [`sim::clock`]: lockstep time;
//!   [`sim::camera`]: the D435 stand-in (z16 frames, the network input via the firmware's
//!   preprocessing, optional noise), fast analytic caster checked against rapier's.
//! - [`env`](mod@env): the paper's episodes. Rules, reward and metrics, the lockstep [`env::Env`],
//!   and the commands on top of it: [`env::eval`], [`env::bench`], with episode pictures
//!   ([`env::plot`]) and the progress bar ([`env::progress`]).
//! - [`fc`]: the MAVLink flight-controller emulator (PX4 or ArduPilot flavour).
//! - [`fly`]: the `fly` command (real-time HIL against the real daemon): its config, the
//!   real-time drivers ([`fly::realtime`]) and the camera stream ([`fly::stream`]).
//!
//! Frames: everything is local NED (x north, y east, z down; the ground top is z = 0, so a
//! height is `-z`), the body is FRD, the camera optical frame is x right, y down, z forward.
//!
//! # Training and evaluation: the lockstep [`env::Env`]
//!
//! ```
//! use sim_harness::env::{EpisodeConfig, Env};
//!
//! let mut env = Env::new(EpisodeConfig::default()).unwrap(); // the paper's setup
//! let obs = env.reset(42).unwrap(); // world and goal from seed 42
//! assert_eq!(obs.depth.len(), 80 * 100); // exactly the daemon's network input
//! // actions in tanh units: forward speed, vertical speed (up +), yaw rate (right +)
//! let t = env.step([0.0, 0.0, 0.1]).unwrap();
//! assert!(!t.terminated && !t.truncated && t.reward.is_finite());
//! assert_eq!(env.metrics().steps, 1);
//! ```
//!
//! # Building on the simulation: [`sim::Sim`] and [`sim::camera::DepthCamera`]
//!
//! ```
//! use sim_harness::sim::camera::{CameraConfig, DepthCamera};
//! use sim_harness::sim::{Sim, SimConfig};
//! use sim_harness::sim::vehicle::{Command, Frame};
//! use sim_harness::sim::world::{World, WorldConfig};
//!
//! let world = World::generate(&WorldConfig::default(), 7).unwrap();
//! let mut sim = Sim::new(SimConfig::default(), world, false).unwrap(); // hovering at start
//! let mut cam = DepthCamera::new(CameraConfig::d435(212, 120)).unwrap();
//! sim.set_command(Command::Velocity { frame: Frame::BodyNed, vel: [1.0, 0.0, 0.0], yaw_rate: 0.0 })
//!     .unwrap();
//! sim.advance(100_000); // 0.1 s in 10 ms physics steps
//! let frame: &[u16] = cam.render(sim.world(), &sim.camera_pose(cam.config())); // z16 mm
//! assert_eq!(frame.len(), 212 * 120);
//! assert!(sim.crash().is_none() && sim.state().vel.x > 0.0);
//! ```
#![warn(missing_docs)]

pub mod env;
pub mod fc;
pub mod fly;
pub mod sim;
