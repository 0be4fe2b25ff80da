//! Real time: the simulation advancing with the wall clock, for HIL against the real
//! daemon — beside [`crate::sim::clock::LockstepClock`], which jumps.
//!
//! Two drivers:
//! - [`Hil`]: the harness is the whole vehicle. The FC emulator ([`crate::fc`]) speaks
//!   MAVLink to the daemon and flies [`Sim`] through its velocity interface; physics runs at
//!   its own rate, telemetry at 50 Hz, and a camera thread renders the world at camera rate
//!   and streams it ([`crate::fly::stream`]).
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

use crate::env::{EpisodeMetrics, Outcome, OBSTACLE_QUERY_M};
use crate::fc::codec::{Parser, RxFrame};
use crate::fc::link::{Link, LinkAddr, LinkIoStats};
use crate::fc::{
    EventKind, FcConfig, FcEmulator, FcSummary, ScriptedEvent, VehicleCommand, VehicleState,
};
use crate::fly::stream::{DepthStreamer, StreamStats};
use crate::sim::camera::{CameraConfig, CameraPose, DepthCamera};
use crate::sim::clock::SimClock;
use crate::sim::vehicle::{Command, Frame};
use crate::sim::world::World;
use crate::sim::{Sim, SimConfig};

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
pub fn fc_state(s: &crate::sim::vehicle::VehicleState) -> VehicleState {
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

mod camera;
mod external;
mod hil;

pub use camera::*;
pub use external::*;
pub use hil::*;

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
        let (lat, f) = latency_from_flight_log(&ticks, &setpoints, &frames, None);
        assert!((f - 1.0).abs() < 1e-9, "all matched: {f}");
        let p = Percentiles::of(&lat);
        assert!(
            (p.p50.unwrap() - 12.0).abs() < 1e-6 && (p.max.unwrap() - 12.0).abs() < 1e-6,
            "{p:?}"
        );
        // Nothing to match: nothing reported.
        assert_eq!(
            latency_from_flight_log(&[], &setpoints, &frames, None)
                .0
                .len(),
            0
        );
    }

    #[test]
    fn flight_log_latency_takes_the_logged_clock_offset_when_an_early_setpoint_is_lost() {
        // A 60 Hz camera, a tick per frame from t = 1 s of the daemon's clock; each setpoint
        // arrives 0.5 ms after its frame left; time_boot_ms = tick time + 1234 ms.
        let ticks: Vec<(u64, u32)> = (0..600)
            .map(|k| (1_000_000 + k * 16_667, k as u32))
            .collect();
        let frames: Vec<(u32, f64)> = (0..600).map(|j| (j, 0.5 + j as f64 * 0.016_667)).collect();
        let mut setpoints: Vec<(f64, u32)> = ticks
            .iter()
            .map(|&(t_us, fid)| (frames[fid as usize].1 + 0.0005, (t_us / 1000 + 1234) as u32))
            .collect();
        // The first setpoint never reached the vehicle: paired in order, every later one
        // sits beside the tick before its own.
        setpoints.remove(0);
        let p_of =
            |sync| Percentiles::of(&latency_from_flight_log(&ticks, &setpoints, &frames, sync).0);
        let guessed = p_of(None);
        assert!(
            (guessed.p50.unwrap() - 17.17).abs() < 0.1,
            "one period too long: {guessed:?}"
        );
        // The daemon's clock_sync event (time_boot_ms=2234 t_us=1000000): exact.
        let synced = p_of(Some(2234.0 - 1_000_000.0 / 1000.0));
        assert!(
            (synced.p50.unwrap() - 0.5).abs() < 1e-6 && (synced.max.unwrap() - 0.5).abs() < 1e-6,
            "{synced:?}"
        );
    }

    #[test]
    fn mostly_blank_frames_keep_about_the_asked_share_of_returns() {
        let mut f = vec![1000u16; 212 * 120];
        camera::blank_most(&mut f, 20_000, 7);
        let kept = f.iter().filter(|&&v| v != 0).count() as f64 / f.len() as f64;
        assert!((0.015..0.025).contains(&kept), "kept {kept}");
        // Another frame, other pixels; a pixel without a return stays without.
        let mut g = vec![1000u16; 212 * 120];
        g[0] = 0;
        camera::blank_most(&mut g, 20_000, 8);
        assert_ne!(f, g);
        assert_eq!(g[0], 0);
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
        use crate::sim::world::WorldConfig;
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
