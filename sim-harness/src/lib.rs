//! The desktop stand-in for the RealSense camera and the Pixhawk: a rapier3d world,
//! a PX4-like quadrotor, a fast ray-cast depth camera, the paper's episodes, and the
//! commands that fly the firmware's own policy code in it.
//!
//! Layers, bottom up:
//! - [`geom`], [`world`]: worlds from a seed (stones, trees), as analytic primitives in NED.
//! - [`physics`]: the world mirrored into rapier (ground cuboid, obstacle colliders, a
//!   kinematic vehicle body) for contacts and reference ray casts.
//! - [`vehicle`]: PX4-like velocity/position control with acceleration, jerk, tilt and
//!   yaw-rate limits and a first-order lag.
//! - [`sim`]: vehicle + rapier + crash rules + integer sim time; [`clock`]: lockstep time.
//! - [`camera`]: the D435 stand-in (z16 frames, the network input via the firmware's
//!   preprocessing, optional noise), fast analytic caster checked against rapier's.
//! - [`episode`]: the paper's rules, reward and metrics, and the lockstep [`episode::Env`].
//! - [`eval`], [`bench`], [`plot`], [`progress`]: the `eval` and `bench` commands, episode
//!   pictures and the progress bar;
//!   [`cli_fly`]: the `fly` command (real-time HIL); [`fc`], [`stream`], [`realtime`]: the
//!   MAVLink flight-controller emulator, camera streaming and the real-time driver.
//!
//! Frames: everything is local NED (x north, y east, z down; the ground top is z = 0, so a
//! height is `-z`), the body is FRD, the camera optical frame is x right, y down, z forward.
//!
//! # Training and evaluation: the lockstep [`episode::Env`]
//!
//! ```
//! use sim_harness::episode::{EpisodeConfig, Env};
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
//! # Building on the simulation: [`sim::Sim`] and [`camera::DepthCamera`]
//!
//! ```
//! use sim_harness::camera::{CameraConfig, DepthCamera};
//! use sim_harness::sim::{Sim, SimConfig};
//! use sim_harness::vehicle::{Command, Frame};
//! use sim_harness::world::{World, WorldConfig};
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

pub mod bench;
pub mod camera;
pub mod cli_fly;
pub mod clock;
pub mod episode;
pub mod eval;
pub mod geom;
pub mod physics;
pub mod plot;
pub mod progress;
pub mod sim;
pub mod vehicle;
pub mod world;

pub mod fc;
pub mod realtime;
pub mod stream;
