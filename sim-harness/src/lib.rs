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
//! - [`eval`], [`bench`], [`plot`]: the `eval` and `bench` commands and episode pictures;
//!   [`cli_fly`]: the `fly` command (real-time HIL).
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
pub mod sim;
pub mod vehicle;
pub mod world;

pub mod fc;
pub mod realtime;
pub mod stream;
