//! `sim-harness fly --config FILE`: real-time HIL with the real `xnavd` binary (spawned
//! per episode, or already running), over UDP or a pty serial link. Prints `eval`'s JSON
//! summary line last on stdout, extended with what the vehicle saw (setpoints, unsafe
//! setpoints, latency, mode changes). Progress goes to stderr.
//!
//! The config file (TOML; every key optional, unknown keys are errors):
//!
//! ```toml
//! episodes = 1            # seeds seed, seed+1, ... each make a world and a goal
//! seed = 0
//! duration_s = 120.0      # per episode (wall = sim time)
//! stop_on_outcome = true  # end an episode at success / crash / out of area
//! physics_hz = 250.0
//! start_airborne = true   # armed, hovering at flight height in POSCTL/LOITER
//! success_radius_m = 2.0
//! max_height_m = 12.0
//! run_dir = "hil-run"     # per-episode files (see below); absent = none written
//! model = "models/xnav-trees.onnx"  # the daemon's policy: a height-hold model's
//!                         # hold_height_m becomes [world] flight_height_m (as in `eval`)
//!
//! [world]                 # sim_harness::sim::world::WorldConfig
//! kind = "stones"         # stones | trees | empty
//! density = 1.0
//!
//! [sim]                   # sim_harness::sim::SimConfig (vehicle dynamics, crash rules)
//!
//! [camera]                # sim_harness::sim::camera::CameraConfig
//! width = 212
//! height = 120
//! rate_hz = 30.0
//!
//! [link]
//! emulator = "udpin:127.0.0.1:14540"  # or udpout:HOST:PORT, pty, pty:/tmp/xnav-fc
//! depth = "127.0.0.1:14800"           # where camera datagrams go
//!
//! [fc]                    # sim_harness::fc::FcConfig (flavour, signing, limits, failsafes)
//! flavour = "px4"         # px4 | ardupilot
//! offboard_loss_action = "hold"
//! # [fc.signing]  key_hex = "<64 hex>"  link_id = 0
//! # [fc.limits]   max_v_xy = 4.0  max_v_up = 1.0  max_v_down = 1.0  max_yaw_rate = 1.0472
//!
//! [xnavd]
//! mode = "spawn"          # spawn | running | none
//! binary = "target/debug/xnavd"
//! config = "deploy/xnavd-sim.toml"
//! startup_timeout_s = 20.0
//! stop_timeout_s = 5.0
//! wrapper = []           # argv prefix, e.g. ["qemu-aarch64"] or ["prlimit", "--fsize=1000000"]
//!
//! [external]              # present = external-pose mode (a SITL autopilot flies; no emulator)
//! link = "udpin:0.0.0.0:14556"   # the default: clear of QGC (14550) and MAVProxy (14550/14551)
//! origin_ned = [0.0, 0.0, 0.0]
//! autopilot_system_id = 0
//!
//! [[events]]              # fc::ScriptedEvent: pilot_mode, arm_takeoff, reboot, link_drop,
//! at = 30.0               # telemetry_stall, corrupt, spoof, camera_stall, camera_zero,
//! kind = "pilot_mode"     # camera_garbage
//! mode = "posctl"
//! ```
//!
//! With `mode = "spawn"`, the daemon config is copied per episode with these keys set:
//! `link.address` (the address of our link, e.g. `udpout:127.0.0.1:14540` or
//! `serial:/dev/pts/N:921600`), `link.autopilot_system_id`/`_component_id`,
//! `depth.source = "sim"`, `depth.sim.bind`, `goal` (`ned`, the world's goal),
//! `handshake.flavour`, `link.signing` (a key file written from `fc.signing` when the
//! base config has none), and `recorder.dir` (inside `run_dir` when set); relative paths
//! are made absolute against the base config's directory.
//!
//! `run_dir` receives per episode `episode-N.fc.jsonl` (every setpoint the vehicle received,
//! mode changes, commands, notes), `episode-N.json` (the episode's full result),
//! `episode-N.xnavd.toml`, `episode-N.xnavd.log` and `episode-N.recorder/`.

use std::io::Write as _;
use std::net::{SocketAddr, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::env::eval::Summary;
use crate::env::EpisodeMetrics;
use crate::fc::record::ModeChange;
use crate::fc::{FcConfig, LinkAddr, ScriptedEvent};
use crate::fly::realtime::{ExternalPose, ExternalPoseConfig, Hil, HilConfig, Percentiles};
use crate::sim::camera::CameraConfig;
use crate::sim::world::{World, WorldConfig};
use crate::sim::SimConfig;

mod daemon;
pub mod realtime;
pub mod stream;

pub use daemon::derive_daemon_config;
use daemon::{abs, spawn_daemon};

/// Flags of `sim-harness fly`.
#[derive(Clone, Debug, clap::Args)]
pub struct FlyArgs {
    /// HIL configuration file (TOML, see the module documentation).
    #[arg(long)]
    pub config: PathBuf,
    /// Print each episode's start and goal in the daemon's `[goal]` frames (one JSON line
    /// per episode, with `[external] origin_ned` applied) and exit without flying: what a
    /// SITL run's xnavd config needs before it starts.
    #[arg(long)]
    pub print_goal: bool,
}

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
        Ok(())
    }
}

fn resolve(a: &str) -> Result<SocketAddr> {
    a.to_socket_addrs()
        .with_context(|| format!("address {a:?}"))?
        .next()
        .with_context(|| format!("address {a:?} does not resolve"))
}

/// The summary line: `eval`'s keys first, then the HIL fields.
#[derive(Clone, Debug, Serialize)]
pub struct FlySummary {
    /// The same fields as `eval`.
    #[serde(flatten)]
    pub eval: Summary,
    /// "hil" (emulator) or "external" (SITL autopilot).
    pub mode: &'static str,
    /// px4 / ardupilot: the emulator's in HIL mode; in external mode what the autopilot's
    /// HEARTBEAT said (`other`, `unseen`, or `mixed` over episodes otherwise).
    pub flavour: &'static str,
    /// "udp" or "pty".
    pub link: &'static str,
    /// SET_POSITION_TARGET_LOCAL_NED received by the vehicle.
    pub setpoints_received: u64,
    /// Of which flown.
    pub setpoints_applied: u64,
    /// Setpoints judged unsafe (over limits, non-finite, sent while the pilot had control).
    pub unsafe_setpoints: u64,
    /// Unsafe setpoints by reason.
    pub unsafe_reasons: std::collections::BTreeMap<&'static str, u64>,
    /// Setpoints sent while the pilot had control (grace window included).
    pub setpoints_while_pilot: u64,
    /// Companion requests for OFFBOARD/GUIDED while the pilot had control.
    pub control_grab_attempts: u64,
    /// Setpoints ignored by reason.
    pub setpoints_ignored: std::collections::BTreeMap<&'static str, u64>,
    /// Frame-to-setpoint latency (ms) over all episodes: a setpoint's arrival at the vehicle
    /// (on UDP where the kernel stamped it into the emulator's socket) minus the departure
    /// from the harness of the depth frame it was computed from.
    pub latency_ms: Percentiles,
    /// The same to when the emulator's thread read each setpoint (`flight_log` only): its
    /// own wake-up included, the figure before arrivals were kernel-stamped.
    pub latency_read_ms: Percentiles,
    /// How the frame behind each setpoint was known: `frame_stamp` (the companion echoes the
    /// frame's stamp in `time_boot_ms`), `flight_log` (ticks of the daemon's flight log,
    /// matched to setpoints), or `none`.
    pub latency_source: &'static str,
    /// Fraction of setpoints matched to a frame.
    pub latency_matched_fraction: f64,
    /// Frames the vehicle's parser rejected (CRC, unsigned, bad signature, ...).
    pub rx_rejected: u64,
    /// Autopilot failsafes (offboard loss) + GUIDED timeouts.
    pub failsafes: u64,
    /// Mode changes, all episodes.
    pub mode_changes: Vec<EpisodeModeChange>,
    /// Camera frames streamed.
    pub camera_frames: u64,
    /// Daemon exit codes per episode (None = killed by a signal or not spawned).
    pub daemon_exit_codes: Vec<Option<i32>>,
    /// Daemon panics seen on its stderr.
    pub daemon_panics: u64,
    /// Episodes in which the daemon never sent a HEARTBEAT (within `startup_timeout_s`).
    pub episodes_without_daemon: u32,
}

/// A mode change with its episode.
#[derive(Clone, Debug, Serialize)]
pub struct EpisodeModeChange {
    /// Episode index.
    pub episode: u32,
    /// The change.
    #[serde(flatten)]
    pub change: ModeChange,
}

/// Run the fly command.
pub fn run(args: FlyArgs) -> Result<()> {
    let text = std::fs::read_to_string(&args.config)
        .with_context(|| format!("cannot read fly config {}", args.config.display()))?;
    let mut cfg = FlyConfig::parse(&text)
        .with_context(|| format!("bad fly config {}", args.config.display()))?;
    // `fly.toml` has the parent "" (not None): the current directory.
    let base_dir = args
        .config
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    if let Some(m) = &cfg.model {
        let path = abs(&base_dir, m);
        let policy = xnav_policy::Policy::load(&path)
            .map_err(|e| anyhow::anyhow!("model {}: {e}", path.display()))?;
        if let Some(h) = policy.meta().hold_height_m {
            cfg.world.flight_height_m = h;
        }
        cfg.validate()
            .with_context(|| format!("bad fly config {}", args.config.display()))?;
    }
    if args.print_goal {
        let origin = cfg.external.as_ref().map_or([0.0; 3], |x| x.origin_ned);
        let mut out = std::io::stdout().lock();
        for ep in 0..cfg.episodes {
            let seed = cfg.seed + ep as u64;
            let world = World::generate(&cfg.world, seed).map_err(anyhow::Error::msg)?;
            let mut v = serde_json::to_value(crate::fly::realtime::GoalFrames::of(&world, origin))?;
            v["episode"] = ep.into();
            v["seed"] = seed.into();
            writeln!(out, "{v}")?;
        }
        return Ok(());
    }
    let summary = fly(&cfg, &base_dir)?;
    let line = serde_json::to_string(&summary)?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "{line}")?;
    Ok(())
}

/// Fly every episode of `cfg` (paths relative to `base_dir`); returns the summary.
pub fn fly(cfg: &FlyConfig, base_dir: &Path) -> Result<FlySummary> {
    // Absolute: the daemon resolves the derived config's relative paths against the run
    // directory, not our working directory.
    let base_dir = &std::path::absolute(base_dir)
        .with_context(|| format!("fly config directory {}", base_dir.display()))?;
    let depth_dest = resolve(&cfg.link.depth)?;
    let run_dir = cfg.run_dir.as_ref().map(|d| abs(base_dir, d));
    if let Some(d) = &run_dir {
        std::fs::create_dir_all(d).with_context(|| format!("create run_dir {}", d.display()))?;
    }
    let wall0 = Instant::now();
    let mut metrics: Vec<EpisodeMetrics> = Vec::new();
    let mut s = FlySummary {
        eval: Summary::of(&[], 0, 0.0),
        mode: if cfg.external.is_some() {
            "external"
        } else {
            "hil"
        },
        flavour: match cfg.fc.flavour {
            crate::fc::Flavour::Px4 => "px4",
            crate::fc::Flavour::Ardupilot => "ardupilot",
        },
        link: if cfg.link.emulator.starts_with("pty") {
            "pty"
        } else {
            "udp"
        },
        setpoints_received: 0,
        setpoints_applied: 0,
        unsafe_setpoints: 0,
        unsafe_reasons: Default::default(),
        setpoints_while_pilot: 0,
        control_grab_attempts: 0,
        setpoints_ignored: Default::default(),
        latency_ms: Percentiles::default(),
        latency_read_ms: Percentiles::default(),
        latency_source: "none",
        latency_matched_fraction: 0.0,
        rx_rejected: 0,
        failsafes: 0,
        mode_changes: Vec::new(),
        camera_frames: 0,
        daemon_exit_codes: Vec::new(),
        daemon_panics: 0,
        episodes_without_daemon: 0,
    };
    let mut lat_stamp: Vec<f64> = Vec::new();
    let mut lat_log: Vec<f64> = Vec::new();
    let mut lat_read: Vec<f64> = Vec::new();
    let (mut sp_total, mut sp_stamp, mut sp_log) = (0usize, 0usize, 0usize);
    let mut steps = 0u64;
    for ep in 0..cfg.episodes {
        let seed = cfg.seed + ep as u64;
        let world = World::generate(&cfg.world, seed).map_err(anyhow::Error::msg)?;
        let duration = Duration::from_secs_f64(cfg.duration_s);
        eprintln!("fly: episode {}/{} seed {seed}", ep + 1, cfg.episodes);
        if let Some(x) = &cfg.external {
            let g = crate::fly::realtime::GoalFrames::of(&world, x.origin_ned);
            let v = |a: [f32; 3]| format!("[{:.2}, {:.2}, {:.2}]", a[0], a[1], a[2]);
            eprintln!(
                "fly: seed {seed}: start at local NED {} (world - origin), yaw {:.1} deg; goal world NED {}, local NED {}\n\
                 fly: xnavd [goal]: frame = \"start_body\", position = {}  (or \"start_ned\" {}, \"ned\" {})",
                v(g.start_local_ned),
                g.start_yaw_deg,
                v(g.goal_world_ned),
                v(g.ned),
                v(g.start_body),
                v(g.start_ned),
                v(g.ned),
            );
            let mut run = ExternalPose::new(
                world,
                seed,
                ExternalPoseConfig {
                    link: x.link.parse().map_err(anyhow::Error::msg)?,
                    autopilot_system_id: x.autopilot_system_id,
                    origin_ned: x.origin_ned,
                    camera: cfg.camera.clone(),
                    depth_dest,
                    sim: cfg.sim.clone(),
                    success_radius_m: cfg.success_radius_m,
                    stop_on_outcome: cfg.stop_on_outcome,
                },
            )?;
            let r = run.run(duration, &mut || false)?;
            // The flavour the autopilot announced, not the config's.
            s.flavour = match (ep, s.flavour) {
                (0, _) => r.autopilot,
                (_, f) if f == r.autopilot => f,
                _ => "mixed",
            };
            s.camera_frames += r.camera.stream.frames;
            s.rx_rejected += r.rx.rejected();
            steps += r.pose_updates;
            if let Some(d) = &run_dir {
                std::fs::write(
                    d.join(format!("episode-{ep}.json")),
                    serde_json::to_vec_pretty(&r)?,
                )?;
            }
            metrics.push(r.metrics);
            continue;
        }
        let hil_cfg = HilConfig {
            fc: cfg.fc.clone(),
            events: cfg.events.clone(),
            link: cfg.link.emulator.parse().map_err(anyhow::Error::msg)?,
            camera: cfg.camera.clone(),
            depth_dest,
            sim: cfg.sim.clone(),
            start_airborne: cfg.start_airborne,
            physics_hz: cfg.physics_hz,
            success_radius_m: cfg.success_radius_m,
            max_height_m: cfg.max_height_m,
            stop_on_outcome: cfg.stop_on_outcome,
            wait_for_companion_s: match cfg.xnavd.mode {
                XnavdMode::None => None,
                _ => Some(cfg.xnavd.startup_timeout_s),
            },
        };
        let mut hil = Hil::new(world, seed, hil_cfg)?;
        let daemon_addr = hil.daemon_link_address();
        eprintln!("fly: emulator link ready; the daemon's [link] address = {daemon_addr}");
        let mut daemon = match cfg.xnavd.mode {
            XnavdMode::Spawn => Some(spawn_daemon(
                cfg,
                base_dir,
                run_dir.as_deref(),
                ep,
                &hil,
                &daemon_addr,
            )?),
            _ => None,
        };
        let mut last = Instant::now();
        let mut daemon_dead = false;
        let started = Instant::now();
        let mut restarts = cfg.xnavd.restart_after_s.iter().copied().peekable();
        let mut restart_error = None;
        let mut stop_after = cfg.xnavd.stop_after_s;
        let r = hil.run(duration, &mut || {
            if stop_after.is_some_and(|t| started.elapsed().as_secs_f64() >= t) {
                stop_after = None;
                if let Some(d) = daemon.as_ref() {
                    let pid = d.child.id();
                    d.terminate();
                    eprintln!(
                        "fly: sent SIGTERM to xnavd (pid {pid}) {:.2} s after its start",
                        started.elapsed().as_secs_f64()
                    );
                }
            }
            if last.elapsed() >= Duration::from_secs(5) {
                last = Instant::now();
                eprintln!("fly: episode {} running", ep + 1);
            }
            if restarts
                .peek()
                .is_some_and(|&t| started.elapsed().as_secs_f64() >= t)
            {
                restarts.next();
                if let Some(d) = daemon.as_mut() {
                    let pid = d.child.id();
                    let _ = d.child.kill();
                    let _ = d.child.wait();
                    eprintln!(
                        "fly: killed xnavd (pid {pid}) {:.2} s after its start; restarting",
                        started.elapsed().as_secs_f64()
                    );
                    match d.restart() {
                        Ok(()) => eprintln!("fly: restarted xnavd (pid {})", d.child.id()),
                        Err(e) => {
                            restart_error = Some(e);
                            return true;
                        }
                    }
                }
            }
            if let Some(d) = daemon.as_mut() {
                if let Ok(Some(st)) = d.child.try_wait() {
                    if !daemon_dead {
                        eprintln!("fly: xnavd exited early: {st}");
                    }
                    daemon_dead = true;
                }
            }
            false
        })?;
        if let Some(e) = restart_error {
            return Err(e.context("restarting xnavd"));
        }
        let (code, panics) = match daemon.take() {
            Some(d) => d.stop(Duration::from_secs_f64(cfg.xnavd.stop_timeout_s)),
            None => (None, 0),
        };
        s.daemon_exit_codes.push(code);
        if cfg.xnavd.mode != XnavdMode::None && r.companion_seen_at_s.is_none() {
            s.episodes_without_daemon += 1;
            eprintln!(
                "fly: episode {}: no HEARTBEAT from the daemon within {} s (see its log)",
                ep + 1,
                cfg.xnavd.startup_timeout_s
            );
        }
        s.daemon_panics += panics;
        let c = &r.fc.counters;
        s.setpoints_received += c.setpoints_received;
        s.setpoints_applied += c.setpoints_applied;
        s.unsafe_setpoints += c.unsafe_setpoints;
        s.setpoints_while_pilot += c.setpoints_while_pilot;
        s.control_grab_attempts += c.control_grab_attempts;
        for (k, v) in &c.unsafe_reasons {
            *s.unsafe_reasons.entry(k).or_insert(0) += v;
        }
        for (k, v) in &c.setpoints_ignored {
            *s.setpoints_ignored.entry(k).or_insert(0) += v;
        }
        s.rx_rejected += r.fc.rx_rejected;
        s.failsafes += c.failsafes + c.guided_timeouts;
        s.camera_frames += r.camera.stream.frames;
        for m in &r.fc.mode_changes {
            s.mode_changes.push(EpisodeModeChange {
                episode: ep,
                change: m.clone(),
            });
        }
        let n_sp = hil.fc().record().setpoints.len();
        sp_total += n_sp;
        if !r.latency_samples_ms.is_empty() {
            sp_stamp += r.latency_samples_ms.len();
            lat_stamp.extend_from_slice(&r.latency_samples_ms);
        } else if let Some(d) = &run_dir {
            let log = d.join(format!("episode-{ep}.recorder"));
            let (at_socket, at_read) = flight_log_latency(&log, &hil, &r);
            sp_log += at_socket.len();
            lat_log.extend(at_socket);
            lat_read.extend(at_read);
        }
        steps += c.setpoints_received;
        eprintln!(
            "fly: episode {} {} after {:.1} s: {} setpoints ({} unsafe), latency p50 {:?} ms",
            ep + 1,
            r.metrics.outcome.map_or("running", |o| o.as_str()),
            r.metrics.time_s,
            c.setpoints_received,
            c.unsafe_setpoints,
            r.latency_ms.p50
        );
        if let Some(d) = &run_dir {
            let mut f = std::io::BufWriter::new(std::fs::File::create(
                d.join(format!("episode-{ep}.fc.jsonl")),
            )?);
            hil.fc().record().write_jsonl(&mut f)?;
            f.flush()?;
            std::fs::write(
                d.join(format!("episode-{ep}.json")),
                serde_json::to_vec_pretty(&r)?,
            )?;
        }
        metrics.push(r.metrics);
    }
    s.eval = Summary::of(&metrics, steps, wall0.elapsed().as_secs_f64());
    let total = sp_total.max(1) as f64;
    if !lat_stamp.is_empty() {
        s.latency_ms = Percentiles::of(&lat_stamp);
        s.latency_source = "frame_stamp";
        s.latency_matched_fraction = sp_stamp as f64 / total;
    } else if !lat_log.is_empty() {
        s.latency_ms = Percentiles::of(&lat_log);
        s.latency_read_ms = Percentiles::of(&lat_read);
        s.latency_source = "flight_log";
        s.latency_matched_fraction = sp_log as f64 / total;
    }
    Ok(s)
}

/// Latency samples of one episode from the daemon's flight log (empty if there is none),
/// read once: to where the kernel stamped each setpoint into the emulator's socket (on a
/// stream, or without a stamp, to when the emulator read it), and to when it read it.
fn flight_log_latency(
    dir: &Path,
    hil: &Hil,
    r: &crate::fly::realtime::HilResult,
) -> (Vec<f64>, Vec<f64>) {
    let Ok(log) = xnav_proto::recorder::read_log(dir) else {
        return (Vec::new(), Vec::new());
    };
    let ticks: Vec<(u64, u32)> = log
        .records
        .iter()
        .filter_map(|rec| match rec {
            xnav_proto::record::Record::Tick(t) if t.sent => Some((t.t_us, t.frame_id)),
            _ => None,
        })
        .collect();
    let sync = xnav_proto::record::clock_sync_offset_ms(&log.records);
    let setpoints = &hil.fc().record().setpoints;
    let with = |arrival: &dyn Fn(&crate::fc::SetpointRecord) -> f64| {
        let sp: Vec<(f64, u32)> = setpoints
            .iter()
            .map(|s| (arrival(s), s.time_boot_ms))
            .collect();
        crate::fly::realtime::latency_from_flight_log(&ticks, &sp, &r.frames_sent, sync).0
    };
    (with(&|s| s.socket_t.unwrap_or(s.t)), with(&|s| s.t))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_empty_config_is_the_defaults_and_typos_are_errors() {
        let c = FlyConfig::parse("xnavd.mode = \"running\"").unwrap();
        assert_eq!(c.episodes, 1);
        assert_eq!(c.camera.width, 212);
        let e = FlyConfig::parse("episodse = 3").unwrap_err().to_string();
        assert!(e.contains("episodse"), "{e}");
        let e = FlyConfig::parse("xnavd.mode = \"running\"\n[fc]\nflavor = \"px4\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("flavor"), "{e}");
        let e = FlyConfig::parse(
            "xnavd.mode = \"running\"\n[[events]]\nat = 1.0\nkind = \"pilot_mode\"\nmdoe = \"posctl\"",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("mdoe"), "{e}");
        let e = FlyConfig::parse("[xnavd]\nmode = \"spawn\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("xnavd.config"), "{e}");
    }

    #[test]
    fn the_shipped_examples_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fly-examples");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                let text = std::fs::read_to_string(&p).unwrap();
                FlyConfig::parse(&text).unwrap_or_else(|e| panic!("{}: {e:#}", p.display()));
                n += 1;
            }
        }
        assert!(n >= 4, "{n} examples");
    }

    #[test]
    fn events_parse_from_toml() {
        let c = FlyConfig::parse(
            r#"
            xnavd.mode = "none"
            [[events]]
            at = 20
            kind = "pilot_mode"
            mode = "posctl"
            [[events]]
            at = 30.5
            kind = "corrupt"
            frames = 5
            how = "garbage"
            [[events]]
            at = 40
            kind = "camera_stall"
            duration_s = 2
            "#,
        )
        .unwrap();
        assert_eq!(c.events.len(), 3);
        assert!(c.events[2].kind.is_camera());
        assert!(FlyConfig::parse(
            "xnavd.mode = \"none\"\n[[events]]\nat = 1\nkind = \"pilot_mode\"\nmode = \"sport\""
        )
        .is_err());
    }

    #[test]
    fn derived_daemon_config_points_at_our_link_camera_and_goal() {
        let dir = tempfile::tempdir().unwrap();
        let base = r#"
            model = "models/actor.onnx"
            [link]
            address = "serial:/dev/ttyTHS1:921600"
            [recorder]
            dir = "logs"
        "#;
        let mut cfg = FlyConfig::default();
        cfg.fc.signing = Some(crate::fc::SigningSettings {
            key_hex: "ab".repeat(32),
            link_id: 2,
            allow_unsigned: false,
            sign_outgoing: true,
        });
        let out = derive_daemon_config(
            base,
            Path::new("/etc/xnav"),
            dir.path(),
            3,
            &cfg,
            "serial:/dev/pts/7:921600",
            [40.0, -20.0, -2.0],
        )
        .unwrap();
        let t: toml::Table = out.parse().unwrap();
        assert_eq!(t["model"].as_str(), Some("/etc/xnav/models/actor.onnx"));
        assert_eq!(
            t["link"]["address"].as_str(),
            Some("serial:/dev/pts/7:921600")
        );
        assert_eq!(t["depth"]["source"].as_str(), Some("sim"));
        assert_eq!(t["depth"]["sim"]["bind"].as_str(), Some("127.0.0.1:14800"));
        assert_eq!(t["goal"]["frame"].as_str(), Some("ned"));
        assert_eq!(t["goal"]["position"][1].as_float(), Some(-20.0));
        assert_eq!(t["recorder"]["dir"].as_str(), Some("/etc/xnav/logs"));
        let key = t["link"]["signing"]["key_file"].as_str().unwrap();
        assert_eq!(std::fs::read_to_string(key).unwrap(), "ab".repeat(32));
        {
            use std::os::unix::fs::PermissionsExt as _;
            let mode = std::fs::metadata(key).unwrap().permissions().mode();
            assert_eq!(
                mode & 0o077,
                0,
                "xnavd refuses a key others can read: {mode:o}"
            );
        }
        assert_eq!(t["link"]["signing"]["link_id"].as_integer(), Some(2));
    }
}
