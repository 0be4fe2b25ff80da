//! The `fly` config file, typed: one section per table (see the module documentation of
//! [`super`] for the keys), read and checked once at start-up.

use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::fc::{FcConfig, LinkAddr, ScriptedEvent};
use crate::sim::camera::CameraConfig;
use crate::sim::world::WorldConfig;
use crate::sim::SimConfig;

/// `[link]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkSection {
    /// The emulator's end of the MAVLink link.
    pub emulator: String,
    /// Where camera datagrams go (`host:port`, the daemon's `[depth.sim] bind`).
    pub depth: String,
}

impl Default for LinkSection {
    fn default() -> Self {
        Self {
            emulator: "udpin:127.0.0.1:14540".into(),
            depth: "127.0.0.1:14800".into(),
        }
    }
}

/// How the daemon is run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum XnavdMode {
    /// Start it per episode with a derived config; stop it (SIGTERM) at the end.
    Spawn,
    /// It is already running, configured to reach our link (one episode only).
    Running,
    /// No daemon (the emulator and camera alone, e.g. to test another companion).
    None,
}

/// `[xnavd]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct XnavdSection {
    /// Spawn, already running, or none.
    pub mode: XnavdMode,
    /// The binary (relative to the fly config's directory, or on PATH).
    pub binary: PathBuf,
    /// The daemon's base config (relative to the fly config's directory).
    pub config: Option<PathBuf>,
    /// The episode (its duration and its scripted events) starts at the daemon's first
    /// HEARTBEAT; give up after this many seconds without one.
    pub startup_timeout_s: f64,
    /// Seconds between SIGTERM and SIGKILL at the end of an episode.
    pub stop_timeout_s: f64,
    /// Argument-vector prefix: the daemon runs as `wrapper... binary --config FILE` (an
    /// aarch64 binary under `qemu-aarch64`, or with a resource limit under `prlimit`). The
    /// wrapper must `exec` the daemon, so that SIGTERM reaches it.
    pub wrapper: Vec<String>,
    /// Kill the daemon (SIGKILL, like a crash) this many seconds after it was started and
    /// start it again at once with the same config (like systemd's `Restart=`); its log
    /// goes on in the same file. Times in increasing order.
    pub restart_after_s: Vec<f64>,
    /// Stop the daemon (SIGTERM, as `systemctl stop` does) this many seconds after it was
    /// started, while the episode goes on: the autopilot sees what it does on its way out.
    pub stop_after_s: Option<f64>,
    /// Play systemd's watchdog (`WatchdogSec=` of `deploy/xnavd.service`): the daemon gets
    /// `NOTIFY_SOCKET` and `WATCHDOG_USEC`; once it has fed the watchdog (or said
    /// `READY=1`), a silence this long ends in SIGABRT (systemd's `WatchdogSignal=`) and a
    /// new start after `restart_delay_s`. Checked ten times a second. Absent: no watchdog.
    pub watchdog_s: Option<f64>,
    /// Seconds from a watchdog kill to the new start (`RestartSec=`).
    pub restart_delay_s: f64,
    /// Environment of the daemon's first start only (fault injection such as
    /// `XNAVD_FAULT_LINK_STALL_S`): a restarted daemon is the healthy one.
    pub first_start_env: std::collections::BTreeMap<String, String>,
}

impl Default for XnavdSection {
    fn default() -> Self {
        Self {
            mode: XnavdMode::Spawn,
            binary: PathBuf::from("xnavd"),
            config: None,
            startup_timeout_s: 20.0,
            stop_timeout_s: 5.0,
            wrapper: Vec::new(),
            restart_after_s: Vec::new(),
            stop_after_s: None,
            watchdog_s: None,
            restart_delay_s: 1.0,
            first_start_env: Default::default(),
        }
    }
}

/// `[external]`: external-pose mode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExternalSection {
    /// Where the SITL autopilot's telemetry arrives.
    pub link: String,
    /// Where the autopilot's local origin is in the world (NED, m).
    pub origin_ned: [f32; 3],
    /// System id to follow (0 = first heard).
    pub autopilot_system_id: u8,
}

impl Default for ExternalSection {
    fn default() -> Self {
        Self {
            link: "udpin:0.0.0.0:14556".into(),
            origin_ned: [0.0; 3],
            autopilot_system_id: 0,
        }
    }
}

/// The whole `fly` config file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlyConfig {
    /// Episodes (seed, seed + 1, ...).
    pub episodes: u32,
    /// First seed.
    pub seed: u64,
    /// Per-episode duration (s).
    pub duration_s: f64,
    /// End an episode at its first outcome.
    pub stop_on_outcome: bool,
    /// Physics / emulator rate (Hz).
    pub physics_hz: f64,
    /// Start armed and hovering.
    pub start_airborne: bool,
    /// Success radius (m).
    pub success_radius_m: f32,
    /// Ceiling (m).
    pub max_height_m: f32,
    /// Per-episode output files.
    pub run_dir: Option<PathBuf>,
    /// The policy the daemon flies (relative to the fly config's directory): the world's
    /// flight height (its start and goal height) follows the model's metadata, so a
    /// height-hold model meets a goal at the height it holds.
    pub model: Option<PathBuf>,
    /// `[world]`.
    pub world: WorldConfig,
    /// `[sim]`.
    pub sim: SimConfig,
    /// `[camera]`.
    pub camera: CameraConfig,
    /// `[link]`.
    pub link: LinkSection,
    /// `[fc]`.
    pub fc: FcConfig,
    /// `[xnavd]`.
    pub xnavd: XnavdSection,
    /// `[external]`.
    pub external: Option<ExternalSection>,
    /// `[[events]]`.
    pub events: Vec<ScriptedEvent>,
}

impl Default for FlyConfig {
    fn default() -> Self {
        Self {
            episodes: 1,
            seed: 0,
            duration_s: 120.0,
            stop_on_outcome: true,
            physics_hz: 250.0,
            start_airborne: true,
            success_radius_m: 2.0,
            max_height_m: 12.0,
            run_dir: None,
            model: None,
            world: WorldConfig::default(),
            sim: SimConfig::default(),
            camera: CameraConfig {
                width: 212,
                height: 120,
                rate_hz: 30.0,
                ..CameraConfig::default()
            },
            link: LinkSection::default(),
            fc: FcConfig::default(),
            xnavd: XnavdSection::default(),
            external: None,
            events: Vec::new(),
        }
    }
}

impl FlyConfig {
    /// Parse and check; errors name the bad key.
    pub fn parse(text: &str) -> Result<Self> {
        let cfg: FlyConfig = toml::from_str(text).map_err(|e| anyhow::anyhow!("{e}"))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Cross-field checks.
    pub fn validate(&self) -> Result<()> {
        if self.episodes == 0 || self.episodes > 10_000 {
            bail!("episodes must be 1..10000, got {}", self.episodes);
        }
        if !(self.duration_s.is_finite() && self.duration_s > 0.0) {
            bail!("duration_s must be > 0, got {}", self.duration_s);
        }
        if !(self.physics_hz.is_finite() && (20.0..=2000.0).contains(&self.physics_hz)) {
            bail!("physics_hz must be 20..2000, got {}", self.physics_hz);
        }
        if !(self.success_radius_m.is_finite() && self.success_radius_m > 0.0) {
            bail!("success_radius_m must be > 0");
        }
        self.world
            .validate()
            .map_err(|e| anyhow::anyhow!("world: {e}"))?;
        self.camera
            .validate()
            .map_err(|e| anyhow::anyhow!("camera: {e}"))?;
        self.fc.validate().map_err(anyhow::Error::msg)?;
        for (i, e) in self.events.iter().enumerate() {
            e.validate(i).map_err(anyhow::Error::msg)?;
        }
        self.link
            .emulator
            .parse::<LinkAddr>()
            .map_err(|e| anyhow::anyhow!("link.emulator: {e}"))?;
        resolve(&self.link.depth).context("link.depth")?;
        if let Some(x) = &self.external {
            x.link
                .parse::<LinkAddr>()
                .map_err(|e| anyhow::anyhow!("external.link: {e}"))?;
        }
        if self.xnavd.mode == XnavdMode::Running && self.episodes != 1 {
            bail!("xnavd.mode = \"running\" flies one episode (the daemon's goal is its own config's); set episodes = 1");
        }
        if self.xnavd.mode == XnavdMode::Spawn && self.xnavd.config.is_none() {
            bail!("xnavd.config: the daemon's base config is needed to spawn it (or set xnavd.mode = \"running\")");
        }
        if let Some(w) = self.xnavd.watchdog_s {
            if !(w.is_finite() && (0.1..=600.0).contains(&w)) {
                bail!("xnavd.watchdog_s must be 0.1..600 s, got {w}");
            }
            if self.xnavd.mode != XnavdMode::Spawn {
                bail!("xnavd.watchdog_s: only a spawned daemon can be watched and restarted");
            }
        }
        if !(self.xnavd.restart_delay_s.is_finite()
            && (0.0..=60.0).contains(&self.xnavd.restart_delay_s))
        {
            bail!(
                "xnavd.restart_delay_s must be 0..60 s, got {}",
                self.xnavd.restart_delay_s
            );
        }
        Ok(())
    }
}

pub(super) fn resolve(a: &str) -> Result<SocketAddr> {
    a.to_socket_addrs()
        .with_context(|| format!("address {a:?}"))?
        .next()
        .with_context(|| format!("address {a:?} does not resolve"))
}
