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
//! start_airborne = true   # armed, hovering at flight height in PX4 AUTO.LOITER / ArduPilot LOITER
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
//! # restart_after_s = [8.0]   # SIGKILL and start again (a crash under Restart=)
//! # stop_after_s = 10.0       # SIGTERM mid-episode (systemctl stop)
//! # watchdog_s = 2.0          # systemd's WatchdogSec: SIGABRT and restart when the pings stop
//! # restart_delay_s = 1.0     # RestartSec after a watchdog kill
//! # first_start_env = { XNAVD_FAULT_LINK_STALL_S = "4" }   # the first start only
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
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use crate::fly::realtime::{
    ExternalPose, ExternalPoseConfig, ExternalResult, Hil, HilConfig, HilResult, NoteSink,
};
use crate::sim::world::World;

mod config;
mod daemon;
pub mod realtime;
pub mod stream;
mod summary;
mod watchdog;

pub use config::{ExternalSection, FlyConfig, LinkSection, XnavdMode, XnavdSection};
pub use daemon::derive_daemon_config;
pub use summary::{EpisodeModeChange, FlySummary};

use config::resolve;
use daemon::{abs, spawn_daemon, Daemon};
use summary::Tally;
use watchdog::{Watchdog, WatchdogState};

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

/// Run the fly command: read the config, then print the goals or fly and print the summary.
pub fn run(args: FlyArgs) -> Result<()> {
    let (cfg, base_dir) = load_config(&args.config)?;
    if args.print_goal {
        return print_goals(&cfg);
    }
    let summary = fly(&cfg, &base_dir)?;
    let line = serde_json::to_string(&summary)?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "{line}")?;
    Ok(())
}

/// The config file, checked, with the world's flight height taken from the model's metadata
/// (a height-hold model), and the directory its relative paths start from.
fn load_config(path: &Path) -> Result<(FlyConfig, PathBuf)> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read fly config {}", path.display()))?;
    let mut cfg =
        FlyConfig::parse(&text).with_context(|| format!("bad fly config {}", path.display()))?;
    // `fly.toml` has the parent "" (not None): the current directory.
    let base_dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    if let Some(m) = &cfg.model {
        let model = abs(&base_dir, m);
        let policy = xnav_policy::Policy::load(&model)
            .map_err(|e| anyhow::anyhow!("model {}: {e}", model.display()))?;
        if let Some(h) = policy.meta().hold_height_m {
            cfg.world.flight_height_m = h;
        }
        cfg.validate()
            .with_context(|| format!("bad fly config {}", path.display()))?;
    }
    Ok((cfg, base_dir))
}

/// `--print-goal`: each episode's start and goal in the daemon's `[goal]` frames, one JSON
/// line per episode.
fn print_goals(cfg: &FlyConfig) -> Result<()> {
    let origin = cfg.external.as_ref().map_or([0.0; 3], |x| x.origin_ned);
    let mut out = std::io::stdout().lock();
    for ep in 0..cfg.episodes {
        let seed = cfg.seed + ep as u64;
        let world = World::generate(&cfg.world, seed).map_err(anyhow::Error::msg)?;
        let mut v = serde_json::to_value(realtime::GoalFrames::of(&world, origin))?;
        v["episode"] = ep.into();
        v["seed"] = seed.into();
        writeln!(out, "{v}")?;
    }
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
    let mut tally = Tally::new(cfg);
    for ep in 0..cfg.episodes {
        let seed = cfg.seed + ep as u64;
        let world = World::generate(&cfg.world, seed).map_err(anyhow::Error::msg)?;
        eprintln!("fly: episode {}/{} seed {seed}", ep + 1, cfg.episodes);
        let episode = Episode {
            cfg,
            base_dir,
            run_dir: run_dir.as_deref(),
            ep,
            seed,
            duration: Duration::from_secs_f64(cfg.duration_s),
            depth_dest,
        };
        match &cfg.external {
            Some(x) => fly_external(&episode, x, world, &mut tally)?,
            None => fly_hil(&episode, world, &mut tally)?,
        }
    }
    Ok(tally.finish(wall0.elapsed().as_secs_f64()))
}

/// One episode's place in the run.
struct Episode<'a> {
    cfg: &'a FlyConfig,
    base_dir: &'a Path,
    run_dir: Option<&'a Path>,
    ep: u32,
    seed: u64,
    duration: Duration,
    depth_dest: SocketAddr,
}

impl Episode<'_> {
    /// `run_dir/episode-N.<suffix>`, if there is a run directory.
    fn file(&self, suffix: &str) -> Option<PathBuf> {
        self.run_dir
            .map(|d| d.join(format!("episode-{}.{suffix}", self.ep)))
    }
}

/// External-pose mode: a SITL autopilot flies, the harness follows it with the camera.
fn fly_external(e: &Episode, x: &ExternalSection, world: World, tally: &mut Tally) -> Result<()> {
    let cfg = e.cfg;
    print_external_frames(e.seed, &world, x.origin_ned);
    let mut run = ExternalPose::new(
        world,
        e.seed,
        ExternalPoseConfig {
            link: x.link.parse().map_err(anyhow::Error::msg)?,
            autopilot_system_id: x.autopilot_system_id,
            origin_ned: x.origin_ned,
            camera: cfg.camera.clone(),
            depth_dest: e.depth_dest,
            sim: cfg.sim.clone(),
            success_radius_m: cfg.success_radius_m,
            stop_on_outcome: cfg.stop_on_outcome,
        },
    )?;
    let r: ExternalResult = run.run(e.duration, &mut || false)?;
    tally.add_external(e.ep, &r);
    if let Some(f) = e.file("json") {
        std::fs::write(f, serde_json::to_vec_pretty(&r)?)?;
    }
    tally.push_metrics(r.metrics);
    Ok(())
}

/// Where the episode starts and where its goal is, in every frame the daemon's `[goal]`
/// takes (stderr): what a SITL run's xnavd config needs.
fn print_external_frames(seed: u64, world: &World, origin_ned: [f32; 3]) {
    let g = realtime::GoalFrames::of(world, origin_ned);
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
}

/// HIL mode: the emulator is the vehicle, the daemon (spawned, running or none) flies it.
fn fly_hil(e: &Episode, world: World, tally: &mut Tally) -> Result<()> {
    let cfg = e.cfg;
    let mut hil = Hil::new(world, e.seed, hil_config(cfg, e.depth_dest)?)?;
    let daemon_addr = hil.daemon_link_address();
    eprintln!("fly: emulator link ready; the daemon's [link] address = {daemon_addr}");
    let watchdog = match cfg.xnavd.watchdog_s {
        // Short: a unix socket's path holds at most 107 bytes.
        Some(w) => Some(Watchdog::bind(
            &std::env::temp_dir().join(format!("xnav-fly-{}-{}.notify", std::process::id(), e.ep)),
            Duration::from_secs_f64(w),
        )?),
        None => None,
    };
    let env: Vec<(String, String)> = watchdog
        .iter()
        .flat_map(|w| w.env())
        .map(|(k, v)| (k.to_string(), v))
        .collect();
    let daemon = match cfg.xnavd.mode {
        XnavdMode::Spawn => Some(spawn_daemon(
            cfg,
            e.base_dir,
            e.run_dir,
            e.ep,
            &hil,
            &daemon_addr,
            env,
        )?),
        _ => None,
    };
    let mut supervisor = Supervisor::new(daemon, &cfg.xnavd, e.ep, watchdog);
    let r: HilResult = hil.run(e.duration, &mut |note| supervisor.poll(note))?;
    let (code, panics) = supervisor.finish(Duration::from_secs_f64(cfg.xnavd.stop_timeout_s))?;
    if cfg.xnavd.mode != XnavdMode::None && r.companion_seen_at_s.is_none() {
        eprintln!(
            "fly: episode {}: no HEARTBEAT from the daemon within {} s (see its log)",
            e.ep + 1,
            cfg.xnavd.startup_timeout_s
        );
    }
    let log = e.file("recorder");
    tally.add_hil(cfg, e.ep, &hil, &r, code, panics, log.as_deref());
    let c = &r.fc.counters;
    eprintln!(
        "fly: episode {} {} after {:.1} s: {} setpoints ({} unsafe), latency p50 {:?} ms",
        e.ep + 1,
        r.metrics.outcome.map_or("running", |o| o.as_str()),
        r.metrics.time_s,
        c.setpoints_received,
        c.unsafe_setpoints,
        r.latency_ms.p50
    );
    if let (Some(fc_log), Some(result)) = (e.file("fc.jsonl"), e.file("json")) {
        let mut f = std::io::BufWriter::new(std::fs::File::create(fc_log)?);
        hil.fc().record().write_jsonl(&mut f)?;
        f.flush()?;
        std::fs::write(result, serde_json::to_vec_pretty(&r)?)?;
    }
    tally.push_metrics(r.metrics);
    Ok(())
}

/// The real-time driver's settings from the fly config.
fn hil_config(cfg: &FlyConfig, depth_dest: SocketAddr) -> Result<HilConfig> {
    Ok(HilConfig {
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
    })
}

/// The spawned daemon during an episode, polled by the real-time loop: the scripted
/// SIGTERM (`stop_after_s`) and kill-and-restarts (`restart_after_s`), systemd's watchdog
/// (`watchdog_s`), a progress line every 5 s, and its early exit noticed.
struct Supervisor {
    daemon: Option<Daemon>,
    watchdog: Option<Watchdog>,
    restart_delay: Duration,
    /// After a watchdog kill: when to start the daemon again.
    restart_at: Option<Instant>,
    ep: u32,
    started: Instant,
    last_progress: Instant,
    restarts: std::iter::Peekable<std::vec::IntoIter<f64>>,
    stop_after: Option<f64>,
    restart_error: Option<anyhow::Error>,
    dead: bool,
}

impl Supervisor {
    fn new(daemon: Option<Daemon>, x: &XnavdSection, ep: u32, watchdog: Option<Watchdog>) -> Self {
        let now = Instant::now();
        Self {
            daemon,
            watchdog,
            restart_delay: Duration::from_secs_f64(x.restart_delay_s),
            restart_at: None,
            ep,
            started: now,
            last_progress: now,
            restarts: x.restart_after_s.clone().into_iter().peekable(),
            stop_after: x.stop_after_s,
            restart_error: None,
            dead: false,
        }
    }

    /// One poll from the real-time loop; true ends the episode (a restart failed). What the
    /// watchdog did goes to `note` (kind, detail), the emulator's record at its clock.
    fn poll(&mut self, note: &mut NoteSink<'_>) -> bool {
        if self
            .stop_after
            .is_some_and(|t| self.started.elapsed().as_secs_f64() >= t)
        {
            self.stop_after = None;
            if let Some(d) = self.daemon.as_ref() {
                let pid = d.child.id();
                d.terminate();
                eprintln!(
                    "fly: sent SIGTERM to xnavd (pid {pid}) {:.2} s after its start",
                    self.started.elapsed().as_secs_f64()
                );
            }
        }
        if self.last_progress.elapsed() >= Duration::from_secs(5) {
            self.last_progress = Instant::now();
            eprintln!("fly: episode {} running", self.ep + 1);
        }
        if self
            .restarts
            .peek()
            .is_some_and(|&t| self.started.elapsed().as_secs_f64() >= t)
        {
            self.restarts.next();
            if let Some(d) = self.daemon.as_mut() {
                let pid = d.child.id();
                let _ = d.child.kill();
                let _ = d.child.wait();
                eprintln!(
                    "fly: killed xnavd (pid {pid}) {:.2} s after its start; restarting",
                    self.started.elapsed().as_secs_f64()
                );
                match d.restart() {
                    Ok(()) => eprintln!("fly: restarted xnavd (pid {})", d.child.id()),
                    Err(e) => {
                        self.restart_error = Some(e);
                        return true;
                    }
                }
            }
        }
        if self.watch(note) {
            return true;
        }
        if let (Some(d), None) = (self.daemon.as_mut(), self.restart_at) {
            if let Ok(Some(st)) = d.child.try_wait() {
                if !self.dead {
                    eprintln!("fly: xnavd exited early: {st}");
                }
                self.dead = true;
            }
        }
        false
    }

    /// systemd's watchdog: kill a daemon that stopped feeding it, start it again after the
    /// restart delay. True when the new start failed.
    fn watch(&mut self, note: &mut NoteSink<'_>) -> bool {
        let (Some(w), Some(d)) = (self.watchdog.as_mut(), self.daemon.as_mut()) else {
            return false;
        };
        let now = Instant::now();
        if let Some(at) = self.restart_at {
            if now >= at {
                self.restart_at = None;
                w.restarted();
                if let Err(e) = d.restart() {
                    self.restart_error = Some(e);
                    return true;
                }
                self.dead = false;
                eprintln!("fly: watchdog: restarted xnavd (pid {})", d.child.id());
                note("xnavd_restarted", format!("pid {}", d.child.id()));
            }
        } else if w.poll(now) == WatchdogState::Expired {
            let silent = w.silent_for(now).as_secs_f64();
            let pid = d.child.id();
            let st = d.abort(Duration::from_secs(5));
            let st = st.map_or("not reaped".to_string(), |s| s.to_string());
            eprintln!(
                "fly: watchdog: no WATCHDOG=1 from xnavd (pid {pid}) for {silent:.2} s; SIGABRT: {st}; restarting in {:?}",
                self.restart_delay
            );
            note(
                "watchdog_kill",
                format!(
                    "no WATCHDOG=1 for {silent:.3} s after {} pings; SIGABRT to pid {pid}: {st}",
                    w.pings()
                ),
            );
            self.restart_at = Some(now + self.restart_delay);
        }
        false
    }

    /// After the episode: a failed restart is the episode's error; otherwise the daemon is
    /// stopped (SIGTERM, SIGKILL after `grace`) and its exit code and panics returned.
    fn finish(mut self, grace: Duration) -> Result<(Option<i32>, u64)> {
        if let Some(e) = self.restart_error.take() {
            return Err(e.context("restarting xnavd"));
        }
        Ok(match self.daemon.take() {
            Some(d) => d.stop(grace),
            None => (None, 0),
        })
    }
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
