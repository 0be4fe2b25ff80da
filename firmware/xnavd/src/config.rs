//! The daemon's configuration: one TOML file, read once at start-up.
//!
//! Every table and field is `deny_unknown_fields`: a misspelt key is an error that names
//! it, never a silent default. Every field has a default that flies the paper's set-up
//! (60 Hz, 4 m/s, ±1 m/s vertical, ±60 deg/s yaw, goal 70 m ahead), so a minimal file
//! only says where the autopilot, the camera and the model are. After parsing,
//! [`Config::validate`] checks ranges and cross-field rules, and its messages start with
//! the dotted path of the bad field (`limits.max_v_xy: ...`).
//!
//! Relative paths (model, replay log, recorder directory, engagement state directory,
//! signing key) are taken relative to the directory of the config file, so a config and
//! its model can travel together.
//!
//! `deploy/xnavd.example.toml` is the complete, commented example; a test below parses it,
//! so it cannot drift from this file.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _};
use serde::{Deserialize, Serialize};

use crate::link::LinkConfig;
use xnav_logic::gcs::GcsConfig;
use xnav_logic::handshake::HandshakeConfig;
use xnav_logic::safety::{Geofence, Limits, SafetyConfig};

/// The whole file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// The ONNX actor (with its `xnav` metadata or a `<model>.xnav.json` sidecar).
    pub model: PathBuf,
    /// `[link]`: the MAVLink connection to the autopilot.
    pub link: LinkConfig,
    /// `[handshake]`: how control is taken and given back (PX4 OFFBOARD / ArduPilot GUIDED).
    pub handshake: HandshakeConfig,
    /// `[gcs]`: explanations to the ground station.
    pub gcs: GcsConfig,
    /// `[depth]`: where depth frames come from.
    pub depth: DepthConfig,
    /// `[control]`: the loop's rate.
    pub control: ControlConfig,
    /// `[goal]`: where to fly.
    pub goal: GoalConfig,
    /// `[limits]`: the envelope every setpoint is clamped to.
    pub limits: LimitsConfig,
    /// `[failsafe]`: stale inputs and what to do when they stay stale.
    pub failsafe: FailsafeConfig,
    /// `[geofence]`: a cylinder around home.
    pub geofence: GeofenceConfig,
    /// `[clearance]`: the minimum-clearance guard.
    pub clearance: ClearanceConfig,
    /// `[recorder]`: the flight log.
    pub recorder: RecorderConfig,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            model: PathBuf::from("/etc/xnav/actor.onnx"),
            link: LinkConfig::default(),
            handshake: HandshakeConfig::default(),
            gcs: GcsConfig::default(),
            depth: DepthConfig::default(),
            control: ControlConfig::default(),
            goal: GoalConfig::default(),
            limits: LimitsConfig::default(),
            failsafe: FailsafeConfig::default(),
            geofence: GeofenceConfig::default(),
            clearance: ClearanceConfig::default(),
            recorder: RecorderConfig::default(),
        }
    }
}

/// Which camera backend feeds the loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthKind {
    /// The sim-harness camera stream over UDP ([`xnav_proto::camera`] datagrams).
    Sim,
    /// The depth inputs of a recorded flight log, at their recorded pace.
    Replay,
    /// An Intel RealSense D435(i) (needs the `realsense` cargo feature).
    Realsense,
}

/// `[depth]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthConfig {
    /// `sim`, `replay` or `realsense`.
    pub source: DepthKind,
    /// `[depth.sim]`, used when `source = "sim"`.
    pub sim: SimDepthConfig,
    /// `[depth.replay]`, used when `source = "replay"`.
    pub replay: ReplayDepthConfig,
    /// `[depth.realsense]`, used when `source = "realsense"`.
    pub realsense: RealsenseConfig,
    /// The frame watchdog reports the camera stalled after this long without a new frame
    /// (ms) and asks the backend to restart it (librealsense's disconnect callback does
    /// not always fire). The loop itself holds much earlier, at `failsafe.depth_stale_ms`.
    pub watchdog_ms: u32,
    /// A frame without a single return is normally a covered or failed sensor (the ground
    /// is in view), so it is not flown on. Above this height (m, `-z` of
    /// LOCAL_POSITION_NED, i.e. above the autopilot's local origin) the ground is beyond
    /// the camera's range and a blank frame is open space: flown on. For a level D435 and a
    /// 10 m `depth_max_m` the ground leaves the range at 10 m x tan(29 deg) = 5.5 m. Absent
    /// (the default): a blank frame is never flown on. Opt-in, because a covered lens above
    /// this height looks the same as open sky.
    pub blank_frame_min_height_m: Option<f32>,
    /// A frame in which more than this fraction of the pixels have no return is not flown
    /// on below `blank_frame_min_height_m` (0..1; 1 = off): a mostly blank frame is a
    /// covered, fogged or sun-blinded lens as often as open space, and the policy would
    /// read it as open space. A level camera over open ground sees no return above the
    /// horizon and beyond its range, so normal frames are mostly blank too; the default
    /// 0.99 lies above every normal frame measured in the harness (its D435 stand-in at
    /// 212 x 120 with the D435-like noise of `models/eval/camera-noise.json`, 40 episodes
    /// each: stones model at 3-4.5 m max 0.912, trees model at its 5 m hold max 0.988 (p99
    /// 0.961), empty ground at 5 m max 0.962), below a covered lens (no return: 1.0). Up
    /// where the ground leaves the range (level D435, 10 m: from ~5.3 m) normal frames pass
    /// 0.99 and are held like blank ones, unless `blank_frame_min_height_m` says from where
    /// blank is open space. A camera pitched down at the ground can use 0.9.
    pub max_no_return_fraction: f32,
    /// The same bound for the central third of the image (the middle cell of a 3x3 grid):
    /// what is straight ahead matters most, and a smudge there hides an obstacle while
    /// the rest of the frame still looks fine. 1 (the default) = off: for a level camera
    /// the centre third is open space beyond the range, entirely without a return, in 69-100 %
    /// of normal frames (the same measurement), so no bound below 1 tells a smudge from it.
    pub max_no_return_fraction_centre: f32,
    /// The sensor's minimum range (m; D435 ~0.2-0.3 m). A return nearer than this is not
    /// a trustworthy distance but something right in front of the lens: the clearance
    /// guard counts it as an obstacle at this range, never as open space.
    pub min_range_m: f32,
}

impl DepthConfig {
    /// Ranges of the depth keys and the chosen source's own settings.
    pub fn validate(&self) -> anyhow::Result<()> {
        range_u32("depth.watchdog_ms", self.watchdog_ms, 50, 60_000)?;
        range(
            "depth.max_no_return_fraction",
            self.max_no_return_fraction,
            0.0,
            1.0,
        )?;
        range(
            "depth.max_no_return_fraction_centre",
            self.max_no_return_fraction_centre,
            0.0,
            1.0,
        )?;
        range("depth.min_range_m", self.min_range_m, 0.0, 5.0)?;
        match self.source {
            DepthKind::Sim => {
                self.sim.bind.parse::<SocketAddr>().map_err(|e| {
                    anyhow::anyhow!(
                        "depth.sim.bind: {:?} is not a host:port UDP address ({e})",
                        self.sim.bind
                    )
                })?;
            }
            DepthKind::Replay => {
                if self.replay.path.as_os_str().is_empty() {
                    bail!("depth.replay.path: source is \"replay\" but no log path is given");
                }
                if !self.replay.path.exists() {
                    bail!(
                        "depth.replay.path: {} does not exist",
                        self.replay.path.display()
                    );
                }
                range("depth.replay.speed", self.replay.speed, 0.01, 100.0)?;
            }
            DepthKind::Realsense => {
                if !cfg!(feature = "realsense") {
                    bail!(
                        "depth.source: \"realsense\" needs xnavd built with the `realsense` \
                         feature (cargo build --features realsense)"
                    );
                }
                range_u32("depth.realsense.width", self.realsense.width, 16, 1280)?;
                range_u32("depth.realsense.height", self.realsense.height, 16, 720)?;
                range_u32("depth.realsense.fps", self.realsense.fps, 1, 300)?;
            }
        }

        if let Some(h) = self.blank_frame_min_height_m {
            if !(h.is_finite() && h > 0.0 && h <= 1000.0) {
                bail!("depth.blank_frame_min_height_m: {h} m must be in (0, 1000]");
            }
        }
        Ok(())
    }
}

impl Default for DepthConfig {
    fn default() -> Self {
        Self {
            source: DepthKind::Sim,
            sim: SimDepthConfig::default(),
            replay: ReplayDepthConfig::default(),
            realsense: RealsenseConfig::default(),
            watchdog_ms: 1000,
            blank_frame_min_height_m: None,
            max_no_return_fraction: 0.99,
            max_no_return_fraction_centre: 1.0,
            min_range_m: 0.2,
        }
    }
}

/// `[depth.sim]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimDepthConfig {
    /// UDP address to receive the harness's camera datagrams on (`host:port`).
    pub bind: String,
}

impl Default for SimDepthConfig {
    fn default() -> Self {
        Self {
            bind: "127.0.0.1:14800".to_string(),
        }
    }
}

/// `[depth.replay]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayDepthConfig {
    /// A flight log (file or directory of rotated files) whose ticks carry `depth_input`.
    pub path: PathBuf,
    /// Playback speed (1 = as recorded).
    pub speed: f32,
    /// Start over at the end instead of stopping (a stopped replay makes the watchdog
    /// report a stalled camera, and the loop holds).
    pub repeat: bool,
}

impl Default for ReplayDepthConfig {
    fn default() -> Self {
        Self {
            path: PathBuf::new(),
            speed: 1.0,
            repeat: false,
        }
    }
}

/// `[depth.realsense]`: the D435 depth stream (z16).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealsenseConfig {
    /// Columns (D435: 848, 640, 480, 424, 256).
    pub width: u32,
    /// Rows (D435: 480, 360, 270, 240, 144).
    pub height: u32,
    /// Frames per second (D435: 6, 15, 30, 60, 90). Keep it below `control.rate_hz`: each
    /// frame drives one tick, and the rate is the cap.
    pub fps: u32,
    /// Serial number of the camera to open; empty = the first one found.
    pub serial: String,
}

impl Default for RealsenseConfig {
    fn default() -> Self {
        Self {
            width: 848,
            height: 480,
            fps: 30,
            serial: String::new(),
        }
    }
}

/// `[control]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Control-loop rate (Hz): one explained setpoint per tick. Frame-driven, the most
    /// ticks per second (set it above the camera's frame rate, or early frames wait for
    /// their turn); else the fixed deadline rate. PX4 needs > 2 Hz.
    pub rate_hz: f32,
    /// Tick when a new depth frame arrives (its setpoint leaves at once) instead of on the
    /// next fixed deadline.
    pub frame_driven: bool,
    /// Frame-driven: a tick runs at least this often without new frames (Hz), so the
    /// safety checks and the setpoint stream go on when the camera stalls. Below the
    /// camera's frame rate, or it ticks between frames on an old one.
    pub fallback_hz: f32,
    /// Log a deadline overrun at most once per this many seconds (they are all counted).
    pub overrun_log_interval_s: f32,
    /// Exact head Shapley values (all 2^14 coalitions) per second, computed on their own
    /// thread beside the loop and recorded next to DeepSHAP; 0 turns it off.
    pub exact_head_shapley_hz: f32,
    /// SCHED_FIFO priority (1-99) of the control-loop thread, so that nothing else on the
    /// companion delays a tick; 0 (the default) keeps normal scheduling. The shipped unit
    /// forbids real-time scheduling: install `deploy/xnavd-realtime.conf` beside it (see
    /// `deploy/README.md`) when this is on, or the request is refused and logged.
    pub realtime_priority: u8,
    /// Longest wake-up latency (µs) any CPU's idle state may have while the daemon runs
    /// (the kernel's PM QoS request, `/dev/cpu_dma_latency`), so that a frame handed from
    /// one thread to the next does not wait for a deeply sleeping core; absent (the
    /// default) leaves idle to the kernel. Costs power: 0 keeps every core polling. The
    /// shipped unit cannot open the device: see `deploy/xnavd-realtime.conf`.
    pub cpu_wake_latency_us: Option<u32>,
}

impl ControlConfig {
    /// Rates and scheduling of the control loop.
    pub fn validate(&self) -> anyhow::Result<()> {
        range("control.rate_hz", self.rate_hz, 5.0, 500.0)?;
        range("control.fallback_hz", self.fallback_hz, 5.0, self.rate_hz)?;
        range(
            "control.exact_head_shapley_hz",
            self.exact_head_shapley_hz,
            0.0,
            self.rate_hz,
        )?;
        if self.realtime_priority > 99 {
            bail!(
                "control.realtime_priority: {} is not a SCHED_FIFO priority (1-99, or 0 for normal scheduling)",
                self.realtime_priority
            );
        }
        if let Some(us) = self.cpu_wake_latency_us {
            if us > 1_000_000 {
                bail!(
                    "control.cpu_wake_latency_us: {us} is over 1 s; leave it out to let the kernel choose"
                );
            }
        }
        range(
            "control.overrun_log_interval_s",
            self.overrun_log_interval_s,
            0.1,
            3600.0,
        )?;

        Ok(())
    }
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            rate_hz: 60.0,
            frame_driven: true,
            fallback_hz: 20.0,
            overrun_log_interval_s: 5.0,
            exact_head_shapley_hz: 10.0,
            realtime_priority: 0,
            cpu_wake_latency_us: None,
        }
    }
}

/// `[limits]`: applied after the policy, whatever the model's action ranges say.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsConfig {
    /// Largest forward speed (m/s). Backwards is never commanded (the camera looks ahead).
    pub max_v_xy: f32,
    /// Largest climb rate (m/s, up).
    pub max_climb: f32,
    /// Largest descent rate (m/s, down).
    pub max_descent: f32,
    /// Largest yaw rate either way (deg/s).
    pub max_yaw_rate_deg_s: f32,
    /// Lowest height above the ground (m) the loop descends to; 0 turns the floor off.
    /// At or below it a descent becomes 0 vertical speed (climbing stays allowed): the
    /// policy was trained above the ground and the depth camera does not look down, so
    /// nothing else stops it from flying into the ground. The height is the downward
    /// rangefinder's (DISTANCE_SENSOR, PITCH_270) when the autopilot sends one, else the
    /// height above the local origin (`-z` of LOCAL_POSITION_NED, the take-off point).
    pub min_height_m: f32,
}

impl LimitsConfig {
    /// Speed and height limits within what a small drone can fly.
    pub fn validate(&self) -> anyhow::Result<()> {
        range("limits.max_v_xy", self.max_v_xy, 0.0, 20.0)?;
        range("limits.max_climb", self.max_climb, 0.0, 10.0)?;
        range("limits.max_descent", self.max_descent, 0.0, 10.0)?;
        range(
            "limits.max_yaw_rate_deg_s",
            self.max_yaw_rate_deg_s,
            0.0,
            360.0,
        )?;
        range("limits.min_height_m", self.min_height_m, 0.0, 1000.0)?;
        Ok(())
    }
}

impl Default for LimitsConfig {
    fn default() -> Self {
        Self {
            max_v_xy: 4.0,
            max_climb: 1.0,
            max_descent: 1.0,
            max_yaw_rate_deg_s: 60.0,
            min_height_m: 1.0,
        }
    }
}

/// What the supervisor asks the autopilot to do when a hold has lasted too long (the
/// supervisor's own type, in `xnav-logic`).
pub use xnav_logic::control::{GoalConfig, GoalFrame};
pub use xnav_logic::safety::FailsafeAction;

/// `[failsafe]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FailsafeConfig {
    /// A depth frame older than this (ms) is not flown on: zero-velocity hold.
    pub depth_stale_ms: u32,
    /// Telemetry older than this (ms) is not flown on: zero-velocity hold.
    pub telemetry_stale_ms: u32,
    /// A hold forced by the supervisor (stale input, non-finite value, geofence) that
    /// lasts this long (s) escalates to `action`.
    pub action_after_s: f32,
    /// `hold`, `land`, `return` or `stop`.
    pub action: FailsafeAction,
    /// A failsafe `hold` (zero setpoints) lasts at most this long (s; 0 = forever), then
    /// `hold_limit_action`: zero setpoints streamed forever would keep the autopilot's
    /// own offboard-loss failsafe from ever acting.
    pub hold_limit_s: f32,
    /// `stop` (hand back in `handshake.hand_back`, then no more setpoints), `land` or
    /// `return`.
    pub hold_limit_action: FailsafeAction,
    /// An input thread (camera producer, MAVLink link task) whose heartbeat counter has
    /// not moved for this long (ms) is stuck: logged, its input counts as stale.
    pub thread_stall_ms: u32,
}

impl FailsafeConfig {
    /// Staleness limits (fresh means within a second, and within one control period at `rate_hz`) and what a hold ends in.
    pub fn validate(&self, rate_hz: f32) -> anyhow::Result<()> {
        // Older than a second is not "fresh" at flight speeds (4 m at 4 m/s).
        range_u32("failsafe.depth_stale_ms", self.depth_stale_ms, 10, 1_000)?;
        range_u32(
            "failsafe.telemetry_stale_ms",
            self.telemetry_stale_ms,
            10,
            1_000,
        )?;
        range("failsafe.action_after_s", self.action_after_s, 0.1, 600.0)?;
        range("failsafe.hold_limit_s", self.hold_limit_s, 0.0, 600.0)?;
        if self.hold_limit_action == FailsafeAction::Hold {
            bail!("failsafe.hold_limit_action: \"hold\" is what the limit ends; use \"stop\", \"land\" or \"return\"");
        }
        range_u32(
            "failsafe.thread_stall_ms",
            self.thread_stall_ms,
            500,
            60_000,
        )?;
        let period_ms = 1000.0 / rate_hz;
        if (self.depth_stale_ms as f32) < period_ms {
            bail!(
                "failsafe.depth_stale_ms: {} ms is shorter than one control period ({period_ms:.1} ms)",
                self.depth_stale_ms
            );
        }
        Ok(())
    }
}

impl Default for FailsafeConfig {
    fn default() -> Self {
        Self {
            depth_stale_ms: 100,
            telemetry_stale_ms: 200,
            action_after_s: 5.0,
            action: FailsafeAction::Hold,
            hold_limit_s: 5.0,
            hold_limit_action: FailsafeAction::Stop,
            thread_stall_ms: 3000,
        }
    }
}

/// `[geofence]`: a cylinder around home (where navigation started).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeofenceConfig {
    /// Check the fence at all.
    pub enabled: bool,
    /// Horizontal radius around home (m; the paper's area is a 200 m square).
    pub radius_m: f32,
    /// Lowest allowed altitude relative to home (m, up positive; negative = below home).
    /// Default 0: never below the height where navigation started.
    pub min_rel_alt_m: f32,
    /// Highest allowed altitude relative to home (m, up positive).
    pub max_rel_alt_m: f32,
}

impl GeofenceConfig {
    /// A fence with its floor below its ceiling.
    pub fn validate(&self) -> anyhow::Result<()> {
        range("geofence.radius_m", self.radius_m, 1.0, 100_000.0)?;
        range(
            "geofence.min_rel_alt_m",
            self.min_rel_alt_m,
            -100.0,
            10_000.0,
        )?;
        range(
            "geofence.max_rel_alt_m",
            self.max_rel_alt_m,
            -10_000.0,
            10_000.0,
        )?;
        if self.min_rel_alt_m >= self.max_rel_alt_m {
            bail!(
                "geofence.min_rel_alt_m: {} must be below geofence.max_rel_alt_m ({})",
                self.min_rel_alt_m,
                self.max_rel_alt_m
            );
        }
        Ok(())
    }
}

impl Default for GeofenceConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            radius_m: 100.0,
            min_rel_alt_m: 0.0,
            max_rel_alt_m: 10.0,
        }
    }
}

/// `[clearance]`: the forward speed is held to what stops short of the nearest depth,
/// keeping `d_min_m` (guard = v·(latency + velocity_lag) + v²/(2·brake_decel) + d_min_m);
/// nothing nearer than `d_min_m`, ever.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClearanceConfig {
    /// Apply the guard.
    pub enabled: bool,
    /// Clearance kept at standstill (m; the paper's crash distance is 1 m).
    pub d_min_m: f32,
    /// The autopilot's braking deceleration (m/s²): PX4 `MPC_ACC_HOR`, ArduPilot
    /// `LOIT_BRK_ACCEL` / `WPNAV_ACCEL`, or less.
    pub brake_decel_m_s2: f32,
    /// From the depth frame's exposure to the autopilot acting on the setpoint (s): the
    /// frame-to-setpoint latency the HIL measures plus the autopilot's reaction.
    pub latency_s: f32,
    /// The autopilot's velocity-loop time constant (s): 1 / PX4 `MPC_XY_VEL_P_ACC`
    /// (default 1.8: 0.56 s), 1 / ArduPilot `PSC_VELXY_P` (default 2: 0.5 s). A loop that
    /// brakes in proportion to its speed error trails the guard's falling speed cap; the
    /// guard allows for it (without, a blind 3.9 m/s run at a wall in the harness reached
    /// the crash distance).
    pub velocity_lag_s: f32,
    /// How far the camera sees obstacles reliably (m): the stopping distance at
    /// `limits.max_v_xy` must fit within it.
    pub sensor_range_m: f32,
}

impl Default for ClearanceConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            d_min_m: 1.0,
            brake_decel_m_s2: 2.5,
            latency_s: 0.15,
            velocity_lag_s: 0.56,
            sensor_range_m: 10.0,
        }
    }
}

impl ClearanceConfig {
    /// The guard's numbers in range, and a guard that can stop within what the camera sees
    /// at `limits.max_v_xy` and acts on returns nearer than the sensor's minimum range.
    pub fn validate(&self, limits: &LimitsConfig, depth: &DepthConfig) -> anyhow::Result<()> {
        range("clearance.d_min_m", self.d_min_m, 0.0, 50.0)?;
        range(
            "clearance.brake_decel_m_s2",
            self.brake_decel_m_s2,
            0.5,
            10.0,
        )?;
        range("clearance.latency_s", self.latency_s, 0.02, 1.0)?;
        range("clearance.velocity_lag_s", self.velocity_lag_s, 0.0, 2.0)?;
        range("clearance.sensor_range_m", self.sensor_range_m, 1.0, 100.0)?;
        if self.enabled {
            if self.d_min_m < 0.3 {
                bail!(
                    "clearance.d_min_m: {} m with the guard enabled would let the vehicle touch what it sees (at least 0.3 m; or clearance.enabled = false)",
                    self.d_min_m
                );
            }
            let v = limits.max_v_xy;
            let need = self.guard().guard_m(v);
            if need > self.sensor_range_m {
                bail!(
                    "limits.max_v_xy: {v} m/s cannot stop within what the camera sees: {need:.1} m needed ({} s latency, {} s velocity lag, braking at {} m/s², {} m clearance) > clearance.sensor_range_m {} m; the most is {:.1} m/s",
                    self.latency_s,
                    self.velocity_lag_s,
                    self.brake_decel_m_s2,
                    self.d_min_m,
                    self.sensor_range_m,
                    self.guard().max_speed(self.sensor_range_m)
                );
            }
        }
        if self.enabled && self.d_min_m > 0.0 && depth.min_range_m >= self.d_min_m {
            bail!(
                "depth.min_range_m: {} m must be below clearance.d_min_m ({} m), or a return \
                 nearer than the sensor's range would not stop the vehicle",
                depth.min_range_m,
                self.d_min_m
            );
        }
        Ok(())
    }

    /// The guard's numbers.
    pub fn guard(&self) -> xnav_logic::safety::ClearanceGuard {
        xnav_logic::safety::ClearanceGuard {
            margin_m: self.d_min_m,
            decel_m_s2: self.brake_decel_m_s2,
            latency_s: self.latency_s,
            lag_s: self.velocity_lag_s,
        }
    }
}

/// `[recorder]`: the flight log ([`xnav_proto::recorder`] container).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecorderConfig {
    /// Write a flight log at all.
    pub enabled: bool,
    /// Directory of the logs; each run writes `xnavd-<unix seconds>-NNNN.xnlog` files.
    pub dir: PathBuf,
    /// Store the 80x100 network input every this many ticks (1 = every tick, needed for
    /// `xnav replay` on every tick; 0 = never).
    pub input_decimation: u32,
    /// Start a new file after this many MiB.
    pub max_file_mb: u32,
    /// All logs in `dir` together stay within this many MiB: the oldest files are deleted
    /// first (at start-up and at each new file). 0 = no bound.
    pub max_total_mb: u32,
    /// Ticks the queue between loop and writer holds; when it is full, ticks are dropped
    /// (counted, and recorded as a `records_dropped` event), the loop never waits.
    pub queue_len: u32,
    /// `fdatasync` at least this often (s): what a power loss can lose.
    pub sync_interval_s: f32,
}

impl RecorderConfig {
    /// Sizes and rates of the flight log.
    pub fn validate(&self) -> anyhow::Result<()> {
        if self.enabled && self.dir.as_os_str().is_empty() {
            bail!("recorder.dir: the recorder is enabled but no directory is given");
        }
        range_u32(
            "recorder.input_decimation",
            self.input_decimation,
            0,
            100_000,
        )?;
        range_u32("recorder.max_file_mb", self.max_file_mb, 1, 1_000_000)?;
        if self.max_total_mb != 0 && self.max_total_mb < self.max_file_mb.saturating_mul(2) {
            bail!(
                "recorder.max_total_mb: {} MiB leaves no room for two files of recorder.max_file_mb ({} MiB); 0 = no bound",
                self.max_total_mb,
                self.max_file_mb
            );
        }
        range_u32("recorder.queue_len", self.queue_len, 2, 10_000)?;
        range("recorder.sync_interval_s", self.sync_interval_s, 0.05, 60.0)?;
        Ok(())
    }
}

impl Default for RecorderConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            dir: PathBuf::from("/var/log/xnav"),
            input_decimation: 6,
            max_file_mb: 64,
            max_total_mb: 2048,
            queue_len: 120,
            sync_interval_s: 1.0,
        }
    }
}

fn range(field: &str, v: f32, lo: f32, hi: f32) -> anyhow::Result<()> {
    if !(v.is_finite() && v >= lo && v <= hi) {
        bail!("{field}: {v} is outside {lo}..{hi}");
    }
    Ok(())
}

fn range_u32(field: &str, v: u32, lo: u32, hi: u32) -> anyhow::Result<()> {
    if !(lo..=hi).contains(&v) {
        bail!("{field}: {v} is outside {lo}..{hi}");
    }
    Ok(())
}

impl Config {
    /// Parse a TOML document; relative paths are resolved against `base_dir`.
    ///
    /// `[depth] source` has no default in a file: a daemon that silently listened for
    /// simulator frames on a vehicle with a camera would never fly and never say why.
    pub fn from_toml(text: &str, base_dir: &Path) -> anyhow::Result<Config> {
        let table: toml::Table = text.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
        let source = table
            .get("depth")
            .and_then(|d| d.as_table())
            .and_then(|d| d.get("source"));
        if source.is_none() {
            bail!(
                "depth.source: missing; the file must say where depth frames come from: \
                 [depth] source = \"realsense\" (the camera), \"sim\" (sim-harness over UDP) \
                 or \"replay\" (a flight log)"
            );
        }
        let mut cfg: Config = table.try_into().map_err(|e| anyhow::anyhow!("{e}"))?;
        cfg.resolve_paths(base_dir);
        Ok(cfg)
    }

    /// Read, parse and validate the file at `path`: what `xnavd` does at start-up.
    pub fn load(path: &Path) -> anyhow::Result<Config> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read config file {}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        let cfg = Self::from_toml(&text, base)
            .with_context(|| format!("config file {}", path.display()))?;
        cfg.validate()
            .with_context(|| format!("config file {}", path.display()))?;
        Ok(cfg)
    }

    fn resolve_paths(&mut self, base: &Path) {
        let fix = |p: &mut PathBuf| {
            if !p.as_os_str().is_empty() && p.is_relative() {
                *p = base.join(&*p);
            }
        };
        fix(&mut self.model);
        fix(&mut self.depth.replay.path);
        fix(&mut self.recorder.dir);
        fix(&mut self.handshake.state_dir);
        if let Some(s) = self.link.signing.as_mut() {
            fix(&mut s.key_file);
        }
    }

    /// Check ranges and cross-field rules. Files are checked for existence (model, replay
    /// log), not loaded: loading the model is the start-up's job and has its own messages.
    pub fn validate(&self) -> anyhow::Result<()> {
        if self.model.as_os_str().is_empty() {
            bail!("model: no model path given");
        }
        if !self.model.is_file() {
            bail!("model: {} is not a file", self.model.display());
        }
        self.link.validate()?;
        self.handshake.validate()?;
        self.gcs.validate()?;
        self.depth.validate()?;
        self.control.validate()?;
        self.validate_goal()?;
        self.limits.validate()?;
        self.validate_bench_gates()?;
        self.failsafe.validate(self.control.rate_hz)?;
        self.geofence.validate()?;
        self.clearance.validate(&self.limits, &self.depth)?;
        self.recorder.validate()
    }

    /// The goal's numbers, and a goal given relative to the start inside the fence.
    fn validate_goal(&self) -> anyhow::Result<()> {
        for (i, v) in self.goal.position.iter().enumerate() {
            range(&format!("goal.position[{i}]"), *v, -10_000.0, 10_000.0)?;
        }
        range("goal.tolerance_m", self.goal.tolerance_m, 0.1, 100.0)?;

        let g = &self.geofence;
        if g.enabled && self.goal.frame != GoalFrame::Ned {
            let p = self.goal.position;
            let r = (p[0] * p[0] + p[1] * p[1]).sqrt();
            if r > g.radius_m {
                bail!(
                    "goal.position: the goal is {r:.1} m from the start, outside geofence.radius_m ({})",
                    g.radius_m
                );
            }
        }
        Ok(())
    }

    /// Gates that only a bench (props off) may open, and then no mode is ever requested.
    fn validate_bench_gates(&self) -> anyhow::Result<()> {
        if !self.handshake.bench_mode {
            let bench = "only with handshake.bench_mode = true (props off: no mode requests)";
            if !self.handshake.require_armed {
                bail!("handshake.require_armed: false is for a bench, {bench}");
            }
            if !self.handshake.require_airborne {
                bail!("handshake.require_airborne: false is for a bench, {bench}");
            }
            if self.limits.min_height_m < 0.5 {
                bail!(
                    "limits.min_height_m: {} m lets the vehicle descend into the ground; at least 0.5 m, or {bench}",
                    self.limits.min_height_m
                );
            }
        }
        Ok(())
    }

    /// A few lines for `--check-config` and the start-up log.
    pub fn summary(&self) -> String {
        let depth = match self.depth.source {
            DepthKind::Sim => format!("sim udp {}", self.depth.sim.bind),
            DepthKind::Replay => format!("replay {}", self.depth.replay.path.display()),
            DepthKind::Realsense => format!(
                "realsense {}x{} @ {} fps",
                self.depth.realsense.width, self.depth.realsense.height, self.depth.realsense.fps
            ),
        };
        let recorder = if self.recorder.enabled {
            format!(
                "{} (input every {} ticks, {} MiB files)",
                self.recorder.dir.display(),
                self.recorder.input_decimation,
                self.recorder.max_file_mb
            )
        } else {
            "off".to_string()
        };
        format!(
            "model:     {}\n\
             link:      {} (autopilot {}/{}, signing {})\n\
             handshake: {:?}, {:?}, at goal {:?}\n\
             depth:     {}\n\
             control:   {} Hz\n\
             goal:      {:?} {:?} (within {} m)\n\
             limits:    v_xy {} m/s, climb {} m/s, descent {} m/s, yaw {} deg/s, floor {} m\n\
             failsafe:  depth {} ms, telemetry {} ms, then {:?} after {} s\n\
             geofence:  {}\n\
             clearance: {}\n\
             recorder:  {}",
            self.model.display(),
            self.link.address,
            self.link.autopilot_system_id,
            self.link.autopilot_component_id,
            if self.link.signing.is_some() {
                "on"
            } else {
                "off"
            },
            self.handshake.flavour,
            self.handshake.engage,
            self.handshake.at_goal,
            depth,
            self.control.rate_hz,
            self.goal.frame,
            self.goal.position,
            self.goal.tolerance_m,
            self.limits.max_v_xy,
            self.limits.max_climb,
            self.limits.max_descent,
            self.limits.max_yaw_rate_deg_s,
            self.limits.min_height_m,
            self.failsafe.depth_stale_ms,
            self.failsafe.telemetry_stale_ms,
            self.failsafe.action,
            self.failsafe.action_after_s,
            if self.geofence.enabled {
                format!(
                    "radius {} m, altitude {}..{} m around home",
                    self.geofence.radius_m,
                    self.geofence.min_rel_alt_m,
                    self.geofence.max_rel_alt_m
                )
            } else {
                "off".to_string()
            },
            if self.clearance.enabled {
                format!(
                    "{} m kept; stops from {} m/s within {:.1} m ({} s, lag {} s, {} m/s²)",
                    self.clearance.d_min_m,
                    self.limits.max_v_xy,
                    self.clearance.guard().guard_m(self.limits.max_v_xy),
                    self.clearance.latency_s,
                    self.clearance.velocity_lag_s,
                    self.clearance.brake_decel_m_s2
                )
            } else {
                "off".to_string()
            },
            recorder,
        )
    }
}

impl Config {
    /// The safety supervisor's part of the configuration, in its units (µs, rad/s).
    pub fn safety_config(&self) -> SafetyConfig {
        let cfg = self;
        SafetyConfig {
            limits: Limits {
                max_v_xy: cfg.limits.max_v_xy,
                max_climb: cfg.limits.max_climb,
                max_descent: cfg.limits.max_descent,
                max_yaw_rate: cfg.limits.max_yaw_rate_deg_s.to_radians(),
                min_height_m: (cfg.limits.min_height_m > 0.0).then_some(cfg.limits.min_height_m),
            },
            depth_stale_us: cfg.failsafe.depth_stale_ms as u64 * 1000,
            telemetry_stale_us: cfg.failsafe.telemetry_stale_ms as u64 * 1000,
            action_after_us: (cfg.failsafe.action_after_s as f64 * 1e6) as u64,
            action: cfg.failsafe.action,
            hold_limit_us: (cfg.failsafe.hold_limit_s > 0.0)
                .then_some((cfg.failsafe.hold_limit_s as f64 * 1e6) as u64),
            hold_limit_action: cfg.failsafe.hold_limit_action,
            geofence: cfg.geofence.enabled.then_some(Geofence {
                radius_m: cfg.geofence.radius_m,
                min_rel_alt_m: cfg.geofence.min_rel_alt_m,
                max_rel_alt_m: cfg.geofence.max_rel_alt_m,
            }),
            clearance: cfg.clearance.enabled.then(|| cfg.clearance.guard()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file with a model and `extra`, plus `[depth] source = "sim"` unless `extra`
    /// names a source itself.
    fn with_model(extra: &str) -> (tempfile::TempDir, String) {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("m.onnx"), b"x").unwrap();
        let extra = if extra.contains("source =") {
            extra.to_string()
        } else if extra.contains("[depth]\n") {
            extra.replace("[depth]\n", "[depth]\nsource = \"sim\"\n")
        } else {
            format!("{extra}\n[depth]\nsource = \"sim\"\n")
        };
        (dir, format!("model = \"m.onnx\"\n{extra}"))
    }

    #[test]
    fn a_file_without_a_depth_source_is_refused_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        for text in [
            "model = \"m.onnx\"\n",
            "model = \"m.onnx\"\n[depth]\nmin_range_m = 0.3\n",
            "model = \"m.onnx\"\n[depth.sim]\nbind = \"127.0.0.1:5600\"\n",
        ] {
            let e = format!("{:#}", Config::from_toml(text, dir.path()).unwrap_err());
            assert!(
                e.starts_with("depth.source: missing") && e.contains("realsense"),
                "{text:?}: {e}"
            );
        }
        let cfg = Config::from_toml(
            "model = \"m.onnx\"\n[depth]\nsource = \"replay\"\n",
            dir.path(),
        )
        .unwrap();
        assert_eq!(cfg.depth.source, DepthKind::Replay);
    }

    fn check(extra: &str) -> anyhow::Result<Config> {
        let (dir, text) = with_model(extra);
        let cfg = Config::from_toml(&text, dir.path())?;
        cfg.validate()?;
        Ok(cfg)
    }

    fn err(extra: &str) -> String {
        format!("{:#}", check(extra).expect_err("should be refused"))
    }

    #[test]
    fn minimal_file_gets_the_paper_defaults() {
        let cfg = check("").unwrap();
        assert_eq!(cfg.control.rate_hz, 60.0);
        assert_eq!(cfg.limits.max_v_xy, 4.0);
        assert_eq!(cfg.limits.max_yaw_rate_deg_s, 60.0);
        assert_eq!(cfg.failsafe.depth_stale_ms, 100);
        assert_eq!(cfg.failsafe.telemetry_stale_ms, 200);
        assert_eq!(cfg.goal.position, [70.0, 0.0, 0.0]);
        assert!(cfg.model.is_absolute());
    }

    #[test]
    fn unknown_fields_are_errors_that_name_them() {
        let e = err("[limits]\nmax_vxy = 2.0\n");
        assert!(e.contains("max_vxy"), "{e}");
        let e = err("[link]\nadress = \"udpin:0.0.0.0:14540\"\n");
        assert!(e.contains("adress"), "{e}");
        let e = err("[depth.sim]\nport = 5\n");
        assert!(e.contains("port"), "{e}");
        let e = err("colour = 1\n");
        assert!(e.contains("colour"), "{e}");
    }

    #[test]
    fn bad_values_name_the_field() {
        for (toml, field) in [
            ("[control]\nrate_hz = 0.0\n", "control.rate_hz"),
            (
                "[control]\nrealtime_priority = 100\n",
                "control.realtime_priority",
            ),
            (
                "[control]\ncpu_wake_latency_us = 2000000\n",
                "control.cpu_wake_latency_us",
            ),
            ("[limits]\nmax_v_xy = -1.0\n", "limits.max_v_xy"),
            ("[limits]\nmax_climb = nan\n", "limits.max_climb"),
            ("[limits]\nmin_height_m = -1.0\n", "limits.min_height_m"),
            (
                "[failsafe]\ndepth_stale_ms = 5\n",
                "failsafe.depth_stale_ms",
            ),
            (
                "[geofence]\nmin_rel_alt_m = 5.0\nmax_rel_alt_m = 1.0\n",
                "geofence.min_rel_alt_m",
            ),
            ("[goal]\nposition = [500.0, 0.0, 0.0]\n", "goal.position"),
            ("[depth.sim]\nbind = \"nowhere\"\n", "depth.sim.bind"),
            ("[depth]\nsource = \"replay\"\n", "depth.replay.path"),
            ("[recorder]\nqueue_len = 1\n", "recorder.queue_len"),
            ("[link]\naddress = \"carrier-pigeon:1\"\n", "link.address"),
            ("[handshake]\nprestream_s = 0.1\n", "handshake.prestream_s"),
            ("[gcs]\nshap_hz = 0.0\n", "gcs.shap_hz"),
            (
                "[depth]\nmax_no_return_fraction = 1.5\n",
                "depth.max_no_return_fraction",
            ),
            (
                "[depth]\nmax_no_return_fraction_centre = -0.1\n",
                "depth.max_no_return_fraction_centre",
            ),
            ("[depth]\nmin_range_m = 1.5\n", "depth.min_range_m"),
        ] {
            let e = err(toml);
            assert!(e.contains(field), "{toml:?} gave {e:?}, wanted {field}");
        }
        let e = err("[failsafe]\naction = \"panic\"\n");
        assert!(e.contains("panic") && e.contains("land"), "{e}");
    }

    #[test]
    fn missing_model_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = Config::from_toml(
            "model = \"nope.onnx\"\n[depth]\nsource = \"sim\"\n",
            dir.path(),
        )
        .unwrap();
        let e = format!("{:#}", cfg.validate().unwrap_err());
        assert!(e.starts_with("model:"), "{e}");
    }

    #[test]
    fn realsense_without_the_feature_says_how_to_get_it() {
        if cfg!(feature = "realsense") {
            return;
        }
        let e = err("[depth]\nsource = \"realsense\"\n");
        assert!(e.contains("--features realsense"), "{e}");
    }

    #[test]
    fn the_sim_config_validates_as_is() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/xnavd-sim.toml");
        let cfg = Config::load(&path).expect("deploy/xnavd-sim.toml is a valid config");
        assert_eq!(cfg.depth.source, DepthKind::Sim);
        assert_eq!(cfg.recorder.input_decimation, 1);
    }

    #[test]
    fn the_sitl_configs_validate_as_is() {
        for (name, address) in [
            ("xnavd-sitl-px4.toml", "udpin:0.0.0.0:14540"),
            ("xnavd-sitl-ardupilot.toml", "tcpout:127.0.0.1:5760"),
        ] {
            let path = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../../deploy")
                .join(name);
            let cfg = Config::load(&path).unwrap_or_else(|e| panic!("{name}: {e:#}"));
            assert_eq!(cfg.depth.source, DepthKind::Sim, "{name}");
            assert_eq!(cfg.link.address, address, "{name}");
            assert_eq!(cfg.goal.frame, GoalFrame::Ned, "{name}");
        }
    }

    #[test]
    fn the_example_config_parses_and_matches_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/xnavd.example.toml");
        let text = std::fs::read_to_string(&path).expect("deploy/xnavd.example.toml exists");
        let cfg = Config::from_toml(&text, Path::new("/etc/xnav")).expect("example parses");
        // The example spells out the defaults (and the deploy paths), so a change to one
        // without the other is caught here.
        let want = Config::default();
        assert_eq!(cfg.model, want.model);
        assert_eq!(cfg.handshake, want.handshake);
        assert_eq!(cfg.gcs, want.gcs);
        assert_eq!(cfg.control, want.control);
        assert_eq!(cfg.goal, want.goal);
        assert_eq!(cfg.limits, want.limits);
        assert_eq!(cfg.failsafe, want.failsafe);
        assert_eq!(cfg.geofence, want.geofence);
        assert_eq!(cfg.clearance, want.clearance);
        assert_eq!(cfg.recorder, want.recorder);
        assert_eq!(cfg.depth.realsense, want.depth.realsense);
        assert_eq!(cfg.depth.watchdog_ms, want.depth.watchdog_ms);
        assert_eq!(
            cfg.depth.max_no_return_fraction,
            want.depth.max_no_return_fraction
        );
        assert_eq!(
            cfg.depth.max_no_return_fraction_centre,
            want.depth.max_no_return_fraction_centre
        );
        assert_eq!(cfg.depth.min_range_m, want.depth.min_range_m);
    }
}
