//! The daemon side of `sim-harness fly`: its config derived from the base one for each
//! episode, the process spawned with its log, stopped and reaped.

use std::process::{Child, Command, Stdio};

use super::*;

pub(super) fn abs(base: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    }
}

pub(super) struct Daemon {
    pub(super) child: Child,
    pub(super) log: Option<PathBuf>,
    /// How it was started, to start it again.
    pub(super) argv: Vec<std::ffi::OsString>,
    /// Environment of every start (the watchdog's `NOTIFY_SOCKET`, `WATCHDOG_USEC`).
    pub(super) env: Vec<(String, String)>,
}

impl Daemon {
    /// Start the same command again (after a kill), appending to the same log.
    pub(super) fn restart(&mut self) -> Result<()> {
        let log = self.log.as_ref().context("daemon log path")?;
        let logf = std::fs::OpenOptions::new().append(true).open(log)?;
        let (prog, args) = self.argv.split_first().context("daemon argv")?;
        self.child = Command::new(prog)
            .args(args)
            .envs(self.env.iter().map(|(k, v)| (k, v)))
            .stdin(Stdio::null())
            .stdout(logf.try_clone()?)
            .stderr(logf)
            .spawn()
            .context("cannot start xnavd again")?;
        Ok(())
    }

    /// SIGABRT (systemd's `WatchdogSignal=`), then reap it; SIGKILL if it is still there
    /// after `grace`.
    pub(super) fn abort(&mut self, grace: Duration) -> Option<std::process::ExitStatus> {
        self.signal_and_reap(nix::sys::signal::Signal::SIGABRT, grace)
    }

    /// Send `signal`, wait up to `grace` for the exit, then SIGKILL; the exit status.
    fn signal_and_reap(
        &mut self,
        signal: nix::sys::signal::Signal,
        grace: Duration,
    ) -> Option<std::process::ExitStatus> {
        let pid = nix::unistd::Pid::from_raw(self.child.id() as i32);
        let _ = nix::sys::signal::kill(pid, signal);
        let t0 = Instant::now();
        loop {
            match self.child.try_wait() {
                Ok(Some(st)) => return Some(st),
                Ok(None) if t0.elapsed() < grace => std::thread::sleep(Duration::from_millis(10)),
                _ => {
                    let _ = self.child.kill();
                    return self.child.wait().ok();
                }
            }
        }
    }

    /// SIGTERM, without waiting.
    pub(super) fn terminate(&self) {
        let pid = nix::unistd::Pid::from_raw(self.child.id() as i32);
        let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
    }

    /// SIGTERM, wait, SIGKILL; returns the exit code and the panics in its log.
    pub(super) fn stop(mut self, grace: Duration) -> (Option<i32>, u64) {
        let status = self.signal_and_reap(nix::sys::signal::Signal::SIGTERM, grace);
        let panics = self
            .log
            .as_ref()
            .and_then(|p| std::fs::read_to_string(p).ok())
            .map_or(0, |t| t.matches("panicked at").count() as u64);
        (status.and_then(|s| s.code()), panics)
    }
}

/// Write the episode's daemon config and start `xnavd --config` on it.
pub(super) fn spawn_daemon(
    cfg: &FlyConfig,
    base_dir: &Path,
    run_dir: Option<&Path>,
    ep: u32,
    hil: &Hil,
    link_address: &str,
    env: Vec<(String, String)>,
) -> Result<Daemon> {
    let base_cfg = abs(base_dir, cfg.xnavd.config.as_ref().context("xnavd.config")?);
    let text = std::fs::read_to_string(&base_cfg)
        .with_context(|| format!("cannot read xnavd config {}", base_cfg.display()))?;
    let cfg_dir = base_cfg.parent().map(Path::to_path_buf).unwrap_or_default();
    let out_dir = match run_dir {
        Some(d) => d.to_path_buf(),
        None => std::env::temp_dir().join(format!("sim-harness-fly-{}", std::process::id())),
    };
    std::fs::create_dir_all(&out_dir)?;
    let goal = hil.world().goal().to_array();
    let derived = derive_daemon_config(&text, &cfg_dir, &out_dir, ep, cfg, link_address, goal)?;
    let path = out_dir.join(format!("episode-{ep}.xnavd.toml"));
    std::fs::write(&path, derived)?;
    let log = out_dir.join(format!("episode-{ep}.xnavd.log"));
    let logf = std::fs::File::create(&log)?;
    let binary = {
        let b = abs(base_dir, &cfg.xnavd.binary);
        if b.exists() {
            b
        } else {
            cfg.xnavd.binary.clone()
        }
    };
    let mut argv: Vec<std::ffi::OsString> = cfg.xnavd.wrapper.iter().map(Into::into).collect();
    argv.push(binary.clone().into());
    argv.push("--config".into());
    argv.push(path.clone().into());
    let mut cmd = match cfg.xnavd.wrapper.split_first() {
        Some((w, rest)) => {
            let mut c = Command::new(w);
            c.args(rest).arg(&binary);
            c
        }
        None => Command::new(&binary),
    };
    let child = cmd
        .arg("--config")
        .arg(&path)
        .envs(env.iter().map(|(k, v)| (k, v)))
        .envs(&cfg.xnavd.first_start_env)
        .stdin(Stdio::null())
        .stdout(logf.try_clone()?)
        .stderr(logf)
        .spawn()
        .with_context(|| {
            let mut argv = cfg.xnavd.wrapper.clone();
            argv.push(binary.display().to_string());
            format!("cannot start xnavd ({})", argv.join(" "))
        })?;
    eprintln!(
        "fly: started {} (pid {}), log {}",
        binary.display(),
        child.id(),
        log.display()
    );
    Ok(Daemon {
        child,
        log: Some(log),
        argv,
        env,
    })
}

/// The daemon's config for one episode: the user's base config with the link, camera,
/// goal, flavour, signing and recorder keys set for this run.
pub fn derive_daemon_config(
    base: &str,
    base_dir: &Path,
    out_dir: &Path,
    ep: u32,
    cfg: &FlyConfig,
    link_address: &str,
    goal_ned: [f32; 3],
) -> Result<String> {
    use toml::Value;
    let mut doc: toml::Table = base
        .parse()
        .context("xnavd base config is not valid TOML")?;
    pub(super) fn table<'a>(t: &'a mut toml::Table, k: &str) -> Result<&'a mut toml::Table> {
        t.entry(k.to_string())
            .or_insert_with(|| Value::Table(Default::default()))
            .as_table_mut()
            .with_context(|| format!("xnavd config: `{k}` must be a table"))
    }
    let make_abs = |v: &mut Value| {
        if let Some(s) = v.as_str() {
            let p = Path::new(s);
            if !s.is_empty() && p.is_relative() {
                *v = Value::String(base_dir.join(p).display().to_string());
            }
        }
    };
    if let Some(m) = doc.get_mut("model") {
        make_abs(m);
    }
    {
        let link = table(&mut doc, "link")?;
        link.insert("address".into(), Value::String(link_address.into()));
        link.insert(
            "autopilot_system_id".into(),
            Value::Integer(cfg.fc.system_id as i64),
        );
        link.insert(
            "autopilot_component_id".into(),
            Value::Integer(cfg.fc.component_id as i64),
        );
        if let Some(sg) = link.get_mut("signing").and_then(Value::as_table_mut) {
            if let Some(k) = sg.get_mut("key_file") {
                make_abs(k);
            }
        } else if let Some(s) = &cfg.fc.signing {
            let key_path = out_dir.join(format!("episode-{ep}.signing.key"));
            // Readable by us only: xnavd refuses a key file the group or others can read.
            {
                use std::os::unix::fs::OpenOptionsExt as _;
                let mut f = std::fs::OpenOptions::new()
                    .write(true)
                    .create(true)
                    .truncate(true)
                    .mode(0o600)
                    .open(&key_path)?;
                f.write_all(s.key_hex.as_bytes())?;
            }
            {
                use std::os::unix::fs::PermissionsExt as _;
                std::fs::set_permissions(&key_path, std::fs::Permissions::from_mode(0o600))?;
            }
            let mut t = toml::Table::new();
            t.insert(
                "key_file".into(),
                Value::String(key_path.display().to_string()),
            );
            t.insert("link_id".into(), Value::Integer(s.link_id as i64));
            link.insert("signing".into(), Value::Table(t));
        }
        // The signing timestamps' mark of this episode, never the host's /var/lib/xnav.
        if let Some(sg) = link.get_mut("signing").and_then(Value::as_table_mut) {
            if !sg.contains_key("timestamp_file") {
                let mark = out_dir.join(format!("episode-{ep}.signing-timestamp"));
                sg.insert(
                    "timestamp_file".into(),
                    Value::String(mark.display().to_string()),
                );
            }
        }
    }
    {
        let hs = table(&mut doc, "handshake")?;
        let fl = match cfg.fc.flavour {
            crate::fc::Flavour::Px4 => "px4",
            crate::fc::Flavour::Ardupilot => "ardupilot",
        };
        hs.insert("flavour".into(), Value::String(fl.into()));
        // The engagement state of this episode only, never the host's /run/xnavd; a base
        // config that says `state_dir = ""` (kept nowhere, like a companion that rebooted
        // and lost its tmpfs) keeps that.
        let none = hs.get("state_dir").and_then(Value::as_str) == Some("");
        if !none {
            hs.insert(
                "state_dir".into(),
                Value::String(
                    out_dir
                        .join(format!("episode-{ep}.state"))
                        .display()
                        .to_string(),
                ),
            );
        }
    }
    {
        let depth = table(&mut doc, "depth")?;
        depth.insert("source".into(), Value::String("sim".into()));
        let sim = table(depth, "sim")?;
        sim.insert("bind".into(), Value::String(cfg.link.depth.clone()));
        if let Some(r) = depth.get_mut("replay").and_then(Value::as_table_mut) {
            if let Some(p) = r.get_mut("path") {
                make_abs(p);
            }
        }
    }
    {
        let goal = table(&mut doc, "goal")?;
        goal.insert("frame".into(), Value::String("ned".into()));
        goal.insert(
            "position".into(),
            Value::Array(goal_ned.iter().map(|v| Value::Float(*v as f64)).collect()),
        );
    }
    {
        let rec = table(&mut doc, "recorder")?;
        if cfg.run_dir.is_some() {
            rec.insert(
                "dir".into(),
                Value::String(
                    out_dir
                        .join(format!("episode-{ep}.recorder"))
                        .display()
                        .to_string(),
                ),
            );
        } else if let Some(d) = rec.get_mut("dir") {
            make_abs(d);
        }
    }
    toml::to_string(&doc).context("serialise the derived xnavd config")
}
