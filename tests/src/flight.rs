//! One flight described ([`Flight`]), its configs written and `sim-harness fly` run.

use crate::*;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The MAVLink link between emulator and daemon.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LinkKind {
    /// UDP on loopback (the emulator listens, the daemon sends to it).
    Udp,
    /// A pseudo-terminal pair (the daemon opens `serial:/dev/pts/N:921600`).
    Pty,
    /// UDP the other way round, as PX4 SITL's onboard link: the daemon listens
    /// (`udpin:0.0.0.0:PORT`), the emulator sends to `127.0.0.1:PORT` from an ephemeral port.
    DaemonListens(u16),
}

/// The RC channel of the pilot's hand-over switch in the HIL flights
/// (`handshake.handover_switch_channel` in `deploy/xnavd-sim.toml`).
pub const HANDOVER_CHANNEL: u8 = 8;

/// One HIL flight to run.
#[derive(Clone, Debug)]
pub struct Flight {
    /// Run directory name under [`runs_dir`].
    pub name: String,
    /// `px4` or `ardupilot`.
    pub flavour: &'static str,
    /// UDP or pty.
    pub link: LinkKind,
    /// MAVLink 2 signing on both sides.
    pub signing: bool,
    /// World seed.
    pub seed: u64,
    /// `[world]` table body (TOML lines).
    pub world: String,
    /// Episode length (s, from the daemon's first HEARTBEAT).
    pub duration_s: f64,
    /// End at success / crash / out of area.
    pub stop_on_outcome: bool,
    /// Camera rate (Hz).
    pub camera_hz: f64,
    /// `[[events]]` as TOML inline tables, e.g. `{ at = 5.0, kind = "camera_stall", duration_s = 0.6 }`.
    pub events: Vec<String>,
    /// TOML merged over `deploy/xnavd-sim.toml` (tables merge key by key).
    pub xnavd_overrides: String,
    /// Extra `[fc]` keys (TOML lines).
    pub fc_extra: String,
    /// Extra `[camera]` keys (TOML lines), e.g. `max_m = 7.1` for a camera that sees less
    /// far than the daemon's `clearance.sensor_range_m` says.
    pub camera_extra: String,
    /// The model the daemon loads.
    pub model: PathBuf,
    /// The daemon binary (default: this profile's `xnavd`).
    pub xnavd: Option<PathBuf>,
    /// Argument-vector prefix for the daemon (`qemu-aarch64`, `prlimit --fsize=…`).
    pub wrapper: Vec<String>,
    /// Seconds the harness waits for the daemon's first HEARTBEAT.
    pub startup_timeout_s: f64,
    /// Files (name, contents) put into the run directory before the flight, e.g. a plain
    /// file where the daemon's recorder directory would go.
    pub files: Vec<(String, Vec<u8>)>,
    /// Run `sim-harness fly --config fly.toml` from the run directory with every path in
    /// both configs relative (the way a user types it), instead of absolute paths.
    pub relative: bool,
    /// Start armed and hovering at flight height (default); false: disarmed on the ground.
    pub start_airborne: bool,
    /// With `start_airborne`: the pilot flips the hand-over switch (RC channel
    /// [`HANDOVER_CHANNEL`], which `deploy/xnavd-sim.toml` names) this many seconds after
    /// the daemon's first HEARTBEAT; `None`: nobody hands the vehicle over.
    pub handover_at_s: Option<f64>,
    /// SIGKILL the daemon this many seconds after its start and start it again
    /// (`[xnavd] restart_after_s`).
    pub restart_after_s: Vec<f64>,
    /// SIGTERM the daemon this many seconds after its start, while the episode goes on
    /// (`[xnavd] stop_after_s`).
    pub stop_after_s: Option<f64>,
    /// Extra `[xnavd]` keys of the fly config (TOML lines), e.g. `watchdog_s = 2.0`.
    pub xnavd_extra: String,
}

impl Flight {
    /// A PX4 flight over UDP in an empty world with the goal `goal_m` away, flying `model`.
    pub fn new(name: &str, model: &Path, goal_m: f64) -> Self {
        Self {
            name: name.to_string(),
            flavour: "px4",
            link: LinkKind::Udp,
            signing: false,
            seed: 7,
            world: format!(
                "kind = \"empty\"\ngoal_distance_m = {goal_m:.1}\nrandom_start_yaw = true"
            ),
            duration_s: 20.0,
            stop_on_outcome: true,
            camera_hz: 30.0,
            events: Vec::new(),
            xnavd_overrides: String::new(),
            fc_extra: String::new(),
            camera_extra: String::new(),
            model: model.to_path_buf(),
            xnavd: None,
            wrapper: Vec::new(),
            startup_timeout_s: 30.0,
            relative: false,
            start_airborne: true,
            handover_at_s: Some(0.8),
            restart_after_s: Vec::new(),
            stop_after_s: None,
            xnavd_extra: String::new(),
            files: Vec::new(),
        }
    }

    /// Add a scripted event (a TOML inline table).
    pub fn event(mut self, e: &str) -> Self {
        self.events.push(e.to_string());
        self
    }

    /// The run directory.
    pub fn run_dir(&self) -> PathBuf {
        runs_dir().join(&self.name)
    }

    /// Write the configs, fly, and read everything back. Panics (the test fails) when the
    /// harness cannot be run or its outputs are missing.
    pub fn fly(&self) -> Flown {
        let (xnavd, harness) = bins().clone();
        let dir = self.run_dir();
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("create run dir");
        for (name, bytes) in &self.files {
            std::fs::write(dir.join(name), bytes).expect("write a run-dir file");
        }
        // The daemon's base config: the shipped sim config with our overrides merged in.
        let base_path = workspace_root().join("deploy/xnavd-sim.toml");
        let base_text = std::fs::read_to_string(&base_path).expect("read deploy/xnavd-sim.toml");
        let mut base: toml::Table = base_text.parse().expect("deploy/xnavd-sim.toml is TOML");
        let model = if self.relative {
            relative_to(&self.model, &dir)
        } else {
            self.model.clone()
        };
        base.insert(
            "model".into(),
            toml::Value::String(model.display().to_string()),
        );
        // Small logs by default: the 80x100 input every 30th tick.
        merge(
            &mut base,
            "[recorder]\ninput_decimation = 30\n"
                .parse::<toml::Table>()
                .expect("toml"),
        );
        let over: toml::Table = self
            .xnavd_overrides
            .parse()
            .unwrap_or_else(|e| panic!("xnavd_overrides of {}: {e}", self.name));
        merge(&mut base, over);
        let base_cfg = dir.join("base.xnavd.toml");
        std::fs::write(&base_cfg, toml::to_string(&base).expect("serialise")).expect("write");

        let link = match self.link {
            LinkKind::Udp => format!("udpin:127.0.0.1:{}", free_udp_port()),
            LinkKind::Pty => "pty".to_string(),
            LinkKind::DaemonListens(port) => format!("udpout:127.0.0.1:{port}"),
        };
        let depth_port = free_udp_port();
        let signing = if self.signing {
            "[fc.signing]\nkey_hex = \"00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff\"\n"
        } else {
            ""
        };
        let wrapper = if self.wrapper.is_empty() {
            String::new()
        } else {
            format!(
                "wrapper = [{}]\n",
                self.wrapper
                    .iter()
                    .map(|w| format!("{w:?}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        };
        // One array of inline tables, at the top level (before any table header).
        let mut events = self.events.clone();
        if let (true, Some(t)) = (self.start_airborne, self.handover_at_s) {
            events.insert(
                0,
                format!("{{ at = {t:.3}, kind = \"rc_switch\", channel = {HANDOVER_CHANNEL}, pwm = 1900 }}"),
            );
        }
        let events = if events.is_empty() {
            String::new()
        } else {
            format!("events = [\n  {},\n]\n", events.join(",\n  "))
        };
        let fly = format!(
            "{events}episodes = 1\nstart_airborne = {airborne}\nseed = {seed}\nduration_s = {dur}\nstop_on_outcome = {stop}\nrun_dir = {run_dir:?}\n\
             [world]\n{world}\n\
             [camera]\nwidth = 212\nheight = 120\nrate_hz = {cam}\n{camera_extra}\n\
             [link]\nemulator = {link:?}\ndepth = \"127.0.0.1:{depth_port}\"\n\
             [fc]\nflavour = {flavour:?}\n{fc_extra}\n{signing}\
             [xnavd]\nmode = \"spawn\"\nbinary = {bin:?}\nconfig = {cfg:?}\nstartup_timeout_s = {st}\nstop_timeout_s = 10.0\nrestart_after_s = {restarts:?}\n{stop_after}{wrapper}{xnavd_extra}\n",
            seed = self.seed,
            airborne = self.start_airborne,
            dur = self.duration_s,
            stop = self.stop_on_outcome,
            run_dir = if self.relative {
                ".".to_string()
            } else {
                dir.display().to_string()
            },
            world = self.world,
            cam = self.camera_hz,
            camera_extra = self.camera_extra,
            flavour = self.flavour,
            fc_extra = self.fc_extra,
            bin = self.xnavd.clone().unwrap_or(xnavd).display().to_string(),
            cfg = if self.relative {
                "base.xnavd.toml".to_string()
            } else {
                base_cfg.display().to_string()
            },
            st = self.startup_timeout_s,
            restarts = self.restart_after_s,
            xnavd_extra = self.xnavd_extra,
            stop_after = self
                .stop_after_s
                .map(|t| format!("stop_after_s = {t}\n"))
                .unwrap_or_default(),
        );
        let fly_path = dir.join("fly.toml");
        std::fs::write(&fly_path, &fly).expect("write fly.toml");

        let _slot = take_slot();
        let t0 = Instant::now();
        eprintln!("hil[{}]: flying ({})", self.name, fly_path.display());
        let stdout = std::fs::File::create(dir.join("harness.stdout")).expect("create");
        let stderr = std::fs::File::create(dir.join("harness.stderr")).expect("create");
        let mut cmd = Command::new(&harness);
        if self.relative {
            cmd.current_dir(&dir).args(["fly", "--config", "fly.toml"]);
        } else {
            cmd.arg("fly").arg("--config").arg(&fly_path);
        }
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(stdout)
            .stderr(stderr)
            .spawn()
            .unwrap_or_else(|e| panic!("start {}: {e}", harness.display()));
        let limit = Duration::from_secs_f64(self.duration_s + self.startup_timeout_s + 60.0);
        let status = loop {
            if let Some(st) = child.try_wait().expect("wait harness") {
                break st;
            }
            if t0.elapsed() > limit {
                let _ = child.kill();
                let _ = child.wait();
                panic!(
                    "hil[{}]: sim-harness still running after {:?}; killed (see {})",
                    self.name,
                    limit,
                    dir.display()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        let wall_s = t0.elapsed().as_secs_f64();
        eprintln!("hil[{}]: flight done in {wall_s:.1} s", self.name);
        Flown::read(self.name.clone(), dir, status, wall_s)
    }
}

/// `path` relative to the directory `from` (both absolute), with `..` as needed.
pub fn relative_to(path: &Path, from: &Path) -> PathBuf {
    let p: Vec<_> = path.components().collect();
    let f: Vec<_> = from.components().collect();
    let common = p.iter().zip(&f).take_while(|(a, b)| a == b).count();
    let mut out = PathBuf::new();
    for _ in common..f.len() {
        out.push("..");
    }
    for c in &p[common..] {
        out.push(c);
    }
    out
}

/// Merge `over` into `base`: tables recursively, everything else replaced.
pub fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// The vehicle's records (`episode-N.fc.jsonl`), in the emulator's own types: a setpoint
/// received, a mode change, a command and the answer, a note.
pub use xnav_proto::fc::{
    CommandRecord as CommandRec, ModeChange, Note, SetpointRecord as Setpoint, SetpointVerdict,
    UnsafeReason,
};
