//! `xnavd`: the onboard navigation daemon.
//!
//! ```text
//! xnavd --config FILE         fly (until SIGTERM/SIGINT)
//! xnavd --check-config FILE   validate the file and the model it names, print a summary
//! ```
//!
//! Exit codes: 0 clean shutdown / config OK; 1 start-up or run-time failure (model,
//! camera, link, recorder, loop thread); 2 bad command line or bad config file.
//!
//! On every way out after the link is up (SIGTERM, SIGINT, the loop thread ending or
//! panicking, a panic on any thread: a panic hook, before the deploy profile's abort) a
//! daemon that flies the vehicle hands it back first ([`xnav_logic::handback`]): a
//! zero-velocity setpoint, the `handshake.hand_back` mode requested, a STATUSTEXT, and a
//! bounded wait for the heartbeat to confirm.
//!
//! Threads: the control loop on its own thread (`xnav-loop`), the MAVLink link on a small
//! tokio runtime, the camera's producer thread, the recorder thread, and systemd's
//! watchdog feeder when run under systemd. Logs go through `tracing`: to the systemd
//! journal with priorities and fields under systemd (`--log`, see [`xnavd::logging`]),
//! else to stderr (no colours unless stderr is a terminal); `RUST_LOG` filters them
//! (default `info`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context as _;
use clap::Parser;
use xnav_policy::Policy;
use xnav_proto::record::LogMeta;
use xnav_proto::recorder::WriterOptions;

use xnav_logic::control::{ControlLoop, LoopParts};
use xnav_logic::gcs::Gcs;
use xnav_logic::handshake::Handshake;
use xnav_logic::ports::{Clock, DepthSource, FlightLink};
use xnavd::config::{Config, DepthKind};
use xnavd::depth::{self, SlotSource, WatchdogHandle};
use xnavd::hw::{MavLink, MonotonicClock};
use xnavd::recording::{Recorder, RecorderOptions};
use xnavd::sdnotify::{spawn_watchdog_feeder, LoopHeartbeat, Notifier};

use xnav_logic::handback::{hand_back, HandBackOutcome, HandBackShare};

/// The way out: hands the vehicle back once, whoever asks first (the main thread after a
/// signal, or the panic hook on whatever thread panicked).
struct ExitPath {
    link: MavLink,
    share: Arc<HandBackShare>,
    cfg: xnav_logic::handshake::HandshakeConfig,
    done: AtomicBool,
}

impl ExitPath {
    fn run(&self, why: &str) -> Option<HandBackOutcome> {
        if self.done.swap(true, Ordering::SeqCst) {
            return None;
        }
        let mut enc = self.link.tx.encoder();
        let out = hand_back(
            &MonotonicClock,
            &self.link,
            &mut enc,
            &self.share,
            &self.cfg,
            why,
        );
        match out {
            HandBackOutcome::Confirmed { after_ms } => tracing::info!(
                "{why}: {} after {after_ms} ms ({:?})",
                out.describe(),
                self.cfg.hand_back
            ),
            HandBackOutcome::NotConfirmed => tracing::error!("{why}: {}", out.describe()),
            _ => tracing::info!("{why}: {}", out.describe()),
        }
        Some(out)
    }
}

/// The onboard navigation daemon: explained 60 Hz velocity control from depth images.
#[derive(Parser, Debug)]
#[command(name = "xnavd", version, about)]
#[command(group(clap::ArgGroup::new("mode").required(true).args(["config", "check_config"])))]
struct Args {
    /// Run with this configuration file.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Check this configuration file (and load its model), print a summary, and exit.
    #[arg(long, value_name = "FILE")]
    check_config: Option<PathBuf>,
    /// Where the log goes: `auto` = the systemd journal (priorities and fields) when
    /// started by systemd, else stderr; `journald` or `stderr` to force one.
    #[arg(long, value_enum, default_value = "auto")]
    log: xnavd::logging::LogFlag,
}

/// Failures sorted by exit code.
enum Failure {
    /// Exit 2: the configuration file is wrong.
    Config(anyhow::Error),
    /// Exit 1: anything else.
    Run(anyhow::Error),
}

fn main() -> ExitCode {
    let args = Args::parse();
    xnavd::logging::init(xnavd::logging::choose(
        args.log,
        std::env::var_os("JOURNAL_STREAM").as_deref(),
    ));
    let result = match (&args.check_config, &args.config) {
        (Some(path), _) => check_config(path),
        (None, Some(path)) => run(path),
        (None, None) => unreachable!("clap requires one of the two"),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure::Config(e)) => {
            eprintln!("xnavd: {e:#}");
            ExitCode::from(2)
        }
        Err(Failure::Run(e)) => {
            // One message, through tracing (stderr, and journald's error priority under
            // systemd); the same text on stderr again would only repeat it.
            tracing::error!("{e:#}");
            ExitCode::from(1)
        }
    }
}

fn load_config(path: &Path) -> Result<Config, Failure> {
    Config::load(path).map_err(Failure::Config)
}

fn load_policy(cfg: &Config) -> anyhow::Result<Policy> {
    Policy::load(&cfg.model).map_err(|e| anyhow::anyhow!("model: {}: {e}", cfg.model.display()))
}

fn check_config(path: &Path) -> Result<(), Failure> {
    let cfg = load_config(path)?;
    // A model that will not load is a bad config too: it names the file to fix.
    let policy = load_policy(&cfg).map_err(Failure::Config)?;
    let m = policy.meta();
    let report = format!(
        "{}: OK\n{}\nmodel ok:  {} actions [{}], depth_max {} m\n",
        path.display(),
        cfg.summary(),
        m.format,
        m.actions
            .iter()
            .map(|a| format!("{} {}..{} {}", a.name, a.low, a.high, a.unit))
            .collect::<Vec<_>>()
            .join(", "),
        m.depth_max_m
    );
    // A closed stdout (`| head`) is not a config error: write without panicking.
    use std::io::Write as _;
    let _ = std::io::stdout().lock().write_all(report.as_bytes());
    Ok(())
}

fn open_depth(
    cfg: &Config,
    depth_max_m: f32,
    clock: Arc<dyn Clock>,
    watchdog: WatchdogHandle,
) -> anyhow::Result<SlotSource> {
    match cfg.depth.source {
        DepthKind::Sim => depth::sim::spawn(&cfg.depth.sim.bind, clock),
        DepthKind::Replay => depth::replay::spawn(
            &cfg.depth.replay.path,
            depth_max_m,
            cfg.depth.replay.speed,
            cfg.depth.replay.repeat,
            clock,
        ),
        DepthKind::Realsense => open_realsense(cfg, clock, watchdog),
    }
}

#[cfg(feature = "realsense")]
fn open_realsense(
    cfg: &Config,
    clock: Arc<dyn Clock>,
    watchdog: WatchdogHandle,
) -> anyhow::Result<SlotSource> {
    depth::realsense::spawn(
        &cfg.depth.realsense,
        Duration::from_millis(cfg.depth.watchdog_ms as u64),
        watchdog,
        clock,
    )
    .map_err(|e| anyhow::anyhow!("depth.realsense: {e}"))
}

#[cfg(not(feature = "realsense"))]
fn open_realsense(
    _cfg: &Config,
    _clock: Arc<dyn Clock>,
    _watchdog: WatchdogHandle,
) -> anyhow::Result<SlotSource> {
    anyhow::bail!("depth.source: \"realsense\" needs xnavd built with `--features realsense`")
}

/// Open the engagement store (`handshake.state_dir`), hand the loop what a previous run
/// left for this flight, and start its writer. Without a usable store the daemon still
/// flies, and says loudly what that costs.
fn attach_engagement<C: Clock, D: DepthSource, L: FlightLink>(
    cfg: &Config,
    control: &mut ControlLoop<C, D, L>,
    model_hash: u64,
) {
    let dir = &cfg.handshake.state_dir;
    if dir.as_os_str().is_empty() {
        tracing::warn!(
            "handshake.state_dir is empty: engagement is not kept; a restarted xnavd may take the vehicle again after the pilot took it"
        );
        return;
    }
    let opened =
        xnavd::engagement::EngagementStore::open(dir, cfg.link.autopilot()).and_then(|store| {
            let offset = xnavd::engagement::uptime_us()? - xnavd::link::mono_us() as i64;
            let prior = store.load();
            let tx = xnavd::engagement::spawn_writer(store.clone())
                .context("starting the engagement writer")?;
            Ok((store, prior, tx, offset))
        });
    match opened {
        Ok((store, prior, tx, offset)) => {
            match &prior {
                Some(p) => tracing::warn!(
                    "{}: a previous run left control {:?} in this companion boot; judged against the autopilot's boot time before anything is engaged",
                    store.path().display(),
                    p.status
                ),
                None => tracing::info!("engagement state: {}", store.path().display()),
            }
            if let Some(p) = prior.filter(|p| p.model_hash != model_hash) {
                tracing::error!(
                    "{}: the previous run flew another model (hash {:016x}, this one {model_hash:016x}): it is never resumed with this one",
                    store.path().display(),
                    p.model_hash
                );
            }
            control.set_engagement(Some(tx), prior, offset);
        }
        Err(e) => tracing::error!(
            "engagement state unavailable ({e:#}): a restarted xnavd may take the vehicle again after the pilot took it"
        ),
    }
}

/// Lower-case hexadecimal.
fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// `SIGXFSZ` (file size limit exceeded): 25 on Linux x86_64 and aarch64.
const SIGXFSZ: i32 = 25;

fn unix_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
}

/// The daemon's life, step by step: every step below is one named function.
fn run(path: &Path) -> Result<(), Failure> {
    let cfg = load_config(path)?;
    tracing::info!(
        "xnavd {} starting with {}",
        env!("CARGO_PKG_VERSION"),
        path.display()
    );
    for line in cfg.summary().lines() {
        tracing::info!("  {line}");
    }
    let model = LoadedModel::load(&cfg).map_err(Failure::Run)?;
    // Before any thread starts, for the daemon's whole life (released when it exits).
    let _cpu_wake = hold_cpu_wake_latency(&cfg);
    let rt = io_runtime().map_err(Failure::Run)?;
    let _xfsz = survive_file_size_limit(&rt).map_err(Failure::Run)?;
    let (rx, tx) = xnavd::link::spawn(&cfg.link, rt.handle()).map_err(Failure::Run)?;
    // From here on every way out hands the vehicle back, a panic on any thread included.
    let exit = install_exit_path(&cfg, &rx, &tx);
    // A setpoint older than one tick when the link can take it is dropped, never flown.
    tx.set_setpoint_max_age_us((1e6 / cfg.control.rate_hz as f64).round() as u64);
    let watchdog = WatchdogHandle::default();
    let depth = open_depth(
        &cfg,
        model.policy.meta().depth_max_m,
        Arc::new(MonotonicClock),
        watchdog.clone(),
    )
    .map_err(Failure::Run)?;
    let (recorder, rec_tx, recorder_off) = start_recorder(&cfg, &model).map_err(Failure::Run)?;
    let exact_explainer =
        (cfg.control.exact_head_shapley_hz > 0.0).then(|| model.policy.exact_head_shapley());
    let mut control = assemble_loop(&cfg, model, depth, MavLink { rx, tx }, rec_tx, &exit);
    if recorder_off {
        control.set_notice("xnavd: no flight log (recorder unavailable)");
    }
    let notifier = systemd_notifier();
    control.set_watchdog_handle(watchdog);
    let feeder = start_watchdog_feeder(&mut control, &notifier).map_err(Failure::Run)?;
    let counters = control.counters();
    let stop = Arc::new(AtomicBool::new(false));
    let exact_thread =
        start_exact_explainer(&cfg, exact_explainer, &mut control, &stop).map_err(Failure::Run)?;
    let loop_thread =
        spawn_loop(control, cfg.control.realtime_priority, &stop).map_err(Failure::Run)?;
    let _ = notifier.ready("control loop running");
    tracing::info!("control loop running at {} Hz", cfg.control.rate_hz);

    let why = match wait_for_stop(&rt, &loop_thread) {
        Ok(w) => w,
        Err(e) => {
            stop.store(true, Ordering::SeqCst);
            let _ = loop_thread.join();
            exit.run("fatal error");
            return Err(Failure::Run(e));
        }
    };
    tracing::info!("{why}: stopping; the loop ends, then the vehicle is handed back if we fly it");
    let _ = notifier.stopping();
    stop.store(true, Ordering::SeqCst);
    let joined = loop_thread.join();
    // The loop sends nothing any more: hand back (a panicking loop's hook already did).
    exit.run(why);
    if let Some(h) = exact_thread {
        let _ = h.join();
    }
    drop(feeder);
    let control =
        joined.map_err(|_| Failure::Run(anyhow::anyhow!("the control-loop thread panicked")))?;
    log_loop_totals(&control, &counters);
    // The loop (and with it the link handles, the camera and the recorder's queue) goes
    // first; then the recorder drains and closes the log.
    drop(control);
    close_recorder(recorder);
    rt.shutdown_timeout(Duration::from_millis(500));
    if why == "loop ended" {
        return Err(Failure::Run(anyhow::anyhow!(
            "the control loop ended unexpectedly"
        )));
    }
    Ok(())
}

/// The policy and the file's SHA-256, which the log, the flight log and the engagement
/// record carry so that a resume never flies a different model.
struct LoadedModel {
    policy: Policy,
    sha256: [u8; 32],
}

impl LoadedModel {
    fn load(cfg: &Config) -> anyhow::Result<Self> {
        let policy = load_policy(cfg)?;
        let kernels = policy.kernels();
        let gain = match policy.depth_gain() {
            None => String::new(),
            Some(g) => format!(
                ", depth gain in front of conv 1 ({} of {} pixels zero)",
                g.iter().filter(|v| **v == 0.0).count(),
                g.len()
            ),
        };
        let sha256 = xnavd::engagement::file_sha256(&cfg.model)
            .with_context(|| format!("model: {}", cfg.model.display()))?;
        tracing::info!(
            "model loaded: {} ({kernels:?} kernels, {} actions{gain}), sha256 {}",
            cfg.model.display(),
            policy.action_set().len(),
            hex(&sha256)
        );
        Ok(Self { policy, sha256 })
    }
}

/// `control.cpu_wake_latency_us`: hold the CPU's idle states shallow (a warning when the
/// kernel refuses; the loop then runs with the default wake-up latency).
fn hold_cpu_wake_latency(cfg: &Config) -> Option<xnavd::sched::CpuWakeLatency> {
    let us = cfg.control.cpu_wake_latency_us?;
    let path = Path::new(xnavd::sched::PM_QOS_CPU_LATENCY);
    match xnavd::sched::hold_cpu_wake_latency(path, us) {
        Ok(h) => {
            tracing::info!("CPU idle states held to a wake-up latency of at most {us} us");
            Some(h)
        }
        Err(msg) => {
            tracing::warn!("{msg}");
            None
        }
    }
}

/// The small runtime the MAVLink link and the signal handlers run on.
fn io_runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("xnav-io")
        .enable_all()
        .build()
        .context("starting the I/O runtime")
}

/// A file-size limit (systemd's LimitFSIZE=, `ulimit -f`) must cost flight-log records,
/// not the flight: without a handler, SIGXFSZ kills the process at the first write past
/// the limit. With one installed, the write fails with EFBIG and the recorder counts it.
fn survive_file_size_limit(
    rt: &tokio::runtime::Runtime,
) -> anyhow::Result<tokio::signal::unix::Signal> {
    rt.block_on(async {
        tokio::signal::unix::signal(tokio::signal::unix::SignalKind::from_raw(SIGXFSZ))
    })
    .context("installing the SIGXFSZ handler")
}

/// The hand-back path, shared by the main thread and a panic hook on every thread.
fn install_exit_path(
    cfg: &Config,
    rx: &xnavd::link::LinkRx,
    tx: &xnavd::link::LinkTx,
) -> Arc<ExitPath> {
    let exit = Arc::new(ExitPath {
        link: MavLink {
            rx: rx.clone(),
            tx: tx.clone(),
        },
        share: Arc::new(HandBackShare::default()),
        cfg: cfg.handshake.clone(),
        done: AtomicBool::new(false),
    });
    let hook_exit = exit.clone();
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        default_hook(info);
        hook_exit.run("panic");
    }));
    exit
}

/// The flight log (`[recorder]`), or an events-only recorder when it is off or cannot
/// start: a full or unwritable disk costs the flight log, never the flight. The flag says
/// the log was wanted and is missing.
fn start_recorder(
    cfg: &Config,
    model: &LoadedModel,
) -> anyhow::Result<(Recorder, xnavd::recording::RecorderTx, bool)> {
    if !cfg.recorder.enabled {
        let (r, t) = Recorder::events_only()?;
        return Ok((r, t, false));
    }
    let start_unix_us = unix_us();
    let meta = LogMeta {
        writer: "xnavd".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        model_path: cfg.model.display().to_string(),
        model_meta: {
            let mut m = serde_json::to_value(model.policy.meta()).unwrap_or_default();
            if let Some(o) = m.as_object_mut() {
                o.insert("file_sha256".into(), hex(&model.sha256).into());
            }
            m
        },
        rate_hz: cfg.control.rate_hz,
        input_decimation: cfg.recorder.input_decimation,
        start_unix_us,
        world: None,
        // `xnav replay` reads them to re-run bit for bit.
        kernels: Some(model.policy.kernels().name().into()),
    };
    let opts = RecorderOptions {
        dir: cfg.recorder.dir.clone(),
        prefix: format!("xnavd-{}", start_unix_us / 1_000_000),
        queue_len: cfg.recorder.queue_len as usize,
        writer: WriterOptions {
            max_file_bytes: cfg.recorder.max_file_mb as u64 * 1024 * 1024,
            sync_interval: Some(Duration::from_secs_f32(cfg.recorder.sync_interval_s)),
        },
        max_total_bytes: (cfg.recorder.max_total_mb > 0)
            .then_some(cfg.recorder.max_total_mb as u64 * 1024 * 1024),
    };
    match Recorder::start(opts, meta) {
        Ok((r, t)) => {
            tracing::info!("flight log: {}", r.path().display());
            Ok((r, t, false))
        }
        Err(e) => {
            tracing::error!(
                "recorder: {e:#}; flying WITHOUT a flight log (events still go to this log)"
            );
            let (r, t) = Recorder::events_only()?;
            Ok((r, t, true))
        }
    }
}

/// The daemon's control loop.
type DaemonLoop = ControlLoop<MonotonicClock, SlotSource, MavLink>;

/// The control loop with its parts, the hand-back share, the model's hash and what a
/// previous run left in the engagement store.
fn assemble_loop(
    cfg: &Config,
    model: LoadedModel,
    depth: SlotSource,
    link: MavLink,
    recorder: xnavd::recording::RecorderTx,
    exit: &ExitPath,
) -> DaemonLoop {
    let encoder = link.tx.encoder();
    let mut control = ControlLoop::new(LoopParts {
        settings: xnavd::control::loop_settings(cfg),
        clock: MonotonicClock,
        depth,
        link,
        policy: model.policy,
        encoder,
        handshake: Handshake::new(&cfg.handshake),
        gcs: Gcs::new(&cfg.gcs),
        recorder: Some(Box::new(recorder)),
    });
    control.set_hand_back_share(exit.share.clone());
    let model_hash = xnavd::engagement::model_hash(&model.sha256);
    control.set_model_hash(model_hash);
    // Engagement across restarts: a restarted daemon never takes back what was taken away.
    attach_engagement(cfg, &mut control, model_hash);
    control
}

/// systemd's notification socket, or an inactive notifier outside systemd (or when the
/// socket is unusable: said, then ignored).
fn systemd_notifier() -> Arc<Notifier> {
    Arc::new(Notifier::from_env().unwrap_or_else(|e| {
        tracing::warn!("systemd notification socket unusable: {e}");
        Notifier::inactive()
    }))
}

/// systemd's watchdog is fed only while the loop ticks and the link task beats.
fn start_watchdog_feeder(
    control: &mut DaemonLoop,
    notifier: &Arc<Notifier>,
) -> anyhow::Result<Option<xnavd::sdnotify::WatchdogFeeder>> {
    let heartbeat = Arc::new(LoopHeartbeat::new());
    control.set_heartbeat(heartbeat.clone());
    let link_probe = Box::new(control.link().rx.beat_probe());
    spawn_watchdog_feeder(notifier.clone(), heartbeat, link_probe)
        .context("starting the systemd watchdog feeder")
}

/// `control.exact_head_shapley_hz`: exact head Shapley values on their own thread.
fn start_exact_explainer(
    cfg: &Config,
    explainer: Option<xnav_policy::ExactHeadShapley>,
    control: &mut DaemonLoop,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<Option<std::thread::JoinHandle<()>>> {
    let Some(ex) = explainer else {
        return Ok(None);
    };
    let (lane, handle) = xnavd::exact::spawn(ex, cfg.control.exact_head_shapley_hz, stop.clone())
        .context("starting the exact head Shapley thread")?;
    control.set_exact_lane(lane);
    Ok(Some(handle))
}

/// The control loop on its own thread (under SCHED_FIFO when configured and allowed);
/// it returns the loop when `stop` is set.
fn spawn_loop(
    control: DaemonLoop,
    realtime_priority: u8,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<std::thread::JoinHandle<DaemonLoop>> {
    let stop = stop.clone();
    std::thread::Builder::new()
        .name("xnav-loop".into())
        .spawn(move || {
            match xnavd::sched::set_thread_fifo(realtime_priority) {
                Ok(true) => {
                    tracing::info!("control loop under SCHED_FIFO, priority {realtime_priority}")
                }
                Ok(false) => {}
                Err(msg) => tracing::warn!("{msg}"),
            }
            control.run(&stop)
        })
        .context("starting the control-loop thread")
}

/// Wait for SIGTERM or SIGINT, or for the loop thread to end on its own (a bug: it never
/// should).
fn wait_for_stop(
    rt: &tokio::runtime::Runtime,
    loop_thread: &std::thread::JoinHandle<DaemonLoop>,
) -> anyhow::Result<&'static str> {
    rt.block_on(async {
        use tokio::signal::unix::{signal, SignalKind};
        let (mut term, mut int) = match (
            signal(SignalKind::terminate()),
            signal(SignalKind::interrupt()),
        ) {
            (Ok(t), Ok(i)) => (t, i),
            _ => return Err(anyhow::anyhow!("cannot install signal handlers")),
        };
        let mut check = tokio::time::interval(Duration::from_millis(200));
        loop {
            tokio::select! {
                _ = term.recv() => return Ok("SIGTERM"),
                _ = int.recv() => return Ok("SIGINT"),
                _ = check.tick() => {
                    if loop_thread.is_finished() {
                        return Ok("loop ended");
                    }
                }
            }
        }
    })
}

/// The loop's and the link's totals, one line each, at the end of a run.
fn log_loop_totals(control: &DaemonLoop, counters: &xnav_logic::control::LoopCounters) {
    let h = control.histogram();
    tracing::info!(
        "{} ticks: p50 {} us, p99 {} us, max {} us; {} overruns, {} deadlines skipped; {} setpoints sent, {} refused; {} overrides; {} fallback ticks without a new frame",
        h.count(),
        h.percentile_us(50.0),
        h.percentile_us(99.0),
        h.max_us(),
        counters.overruns.load(Ordering::Relaxed),
        counters.missed_deadlines.load(Ordering::Relaxed),
        counters.setpoints_sent.load(Ordering::Relaxed),
        counters.setpoints_refused.load(Ordering::Relaxed),
        counters.overrides.load(Ordering::Relaxed),
        counters.deadline_ticks.load(Ordering::Relaxed),
    );
    let lc = control.link().rx.snapshot().counters;
    tracing::info!(
        "link: {} frames received, {} accepted; dropped {} bad CRC, {} unsigned, {} bad signature, {} replayed, {} from other systems, {} from other UDP endpoints, {} unknown, {} unparsable; {} bytes skipped; {} sent, {} send failures, {} reconnects; setpoints: {} written by the loop's own thread, {} superseded by a newer one, {} dropped older than a tick; {} queued frames dropped older than link.command_max_age_ms, {} writes held back by the serial backlog bound, {} second TCP peers refused",
        lc.rx_frames,
        lc.rx_accepted,
        lc.drop_bad_crc,
        lc.drop_unsigned,
        lc.drop_bad_signature,
        lc.drop_replayed,
        lc.drop_foreign,
        lc.drop_other_endpoint,
        lc.drop_unknown_msg,
        lc.drop_parse,
        lc.skipped_bytes,
        lc.tx_frames,
        lc.tx_dropped_full + lc.tx_failed,
        lc.reconnects,
        control.link().rx.setpoints_written_directly(),
        lc.setpoints_superseded,
        lc.setpoints_expired,
        lc.commands_expired,
        lc.tx_deferred,
        lc.tcp_peers_refused,
    );
}

/// Drain the recorder's queue, close the flight log and say what it holds.
fn close_recorder(recorder: Recorder) {
    let rs = recorder.stats().clone();
    let ws = recorder.finish();
    tracing::info!(
        "flight log closed: {} records, {} bytes, {} files, {} ticks dropped, {} write errors",
        ws.records_written,
        ws.bytes_written,
        ws.files_created,
        rs.ticks_dropped.load(Ordering::Relaxed),
        rs.records_failed.load(Ordering::Relaxed),
    );
}
