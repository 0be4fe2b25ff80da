//! `sim-harness eval`: fly N lockstep episodes with the firmware's own policy code
//! (`xnav_policy::Policy`, explained every tick as on the vehicle) and print one JSON
//! summary line last on stdout. Progress goes to stderr: a line per episode, under a bar
//! with the time left when stderr is a terminal.
//!
//! `--jobs N` flies episodes on N threads, each with its own environment and policy.
//! Every episode depends only on its seed and results are gathered in episode order, so
//! the summary, the progress lines' outcomes, the plots and the flight log are the same
//! for any N; only the wall-clock rates (`steps_per_s`) differ.

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::mpsc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::Serialize;
use xnav_policy::{Explanation, Policy};
use xnav_proto::record::{LogMeta, Record, TickRecord, MODE_NAVIGATE};
use xnav_proto::recorder::{Writer, WriterOptions};

use crate::env::{DepthAblation, Env, EpisodeConfig, EpisodeMetrics, Outcome};
use crate::sim::world::{WorldConfig, WorldKind};
use crate::sim::CrashKind;

/// Flags of `sim-harness eval`.
#[derive(Clone, Debug, clap::Args)]
pub struct EvalArgs {
    /// Number of episodes.
    #[arg(long, default_value_t = 10)]
    pub episodes: u32,
    /// Seed of the first episode; episode i uses seed + i (world and goal).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// World kind: stones (the paper's) or trees.
    #[arg(long, default_value = "stones")]
    pub world: WorldKind,
    /// Actor ONNX file (default: the shipped trained policy, models/xnav-actor.onnx).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Write a top-down PNG per episode into this directory.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Write a flight log (Meta per episode, every tick with its depth input, Episode
    /// records) into this directory.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Obstacle density (1 = the default field; 0 = none).
    #[arg(long)]
    pub density: Option<f32>,
    /// Episode configuration file (JSON, `EpisodeConfig` fields; missing fields default).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Ceiling (m above the ground): climbing above it fails the episode like leaving the
    /// area (default: the config's `max_height_m`, 12 m).
    #[arg(long)]
    pub ceiling: Option<f32>,
    /// Replace the network's depth input (after preprocessing) by `zeros` (no return) or
    /// `reference` (the model's reference image): how much of the result the camera makes.
    #[arg(long)]
    pub depth_ablation: Option<DepthAblation>,
    /// Fly episodes on this many threads (1..=256); the summary does not depend on it
    /// apart from the wall-clock rate.
    #[arg(long, default_value_t = 1)]
    pub jobs: u32,
}

/// The summary line.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Summary {
    /// Episodes flown.
    pub episodes: u32,
    /// Reached the goal.
    pub success: u32,
    /// Crashed.
    pub crash: u32,
    /// Ran out of steps.
    pub timeout: u32,
    /// Left the area.
    pub out_of_area: u32,
    /// success / episodes.
    pub success_rate: f64,
    /// crash / episodes.
    pub crash_rate: f64,
    /// Mean episode duration over all episodes (sim s).
    pub mean_time_s: f64,
    /// Mean path length over all episodes (m).
    pub mean_path_m: f64,
    /// Closest approach to any obstacle over all episodes (m, capped at 50).
    pub min_obstacle_m: f64,
    /// Control steps per wall-clock second (policy + explanation + sim + camera).
    pub steps_per_s: f64,
    /// Ticks with the nearest depth under [`NEAR_M`] (an obstacle close in view).
    pub near_ticks: u64,
    /// Of those, ticks where the 8 CNN features carry at least half of the summed |head
    /// DeepSHAP| over all actions: the decision there came mostly from the image.
    pub near_cnn_led_ticks: u64,
    /// `near_cnn_led_ticks / near_ticks` (0 when there were none).
    pub near_cnn_led_share: f64,
}

/// "Near" for [`Summary::near_ticks`]: nearest valid depth under this (m).
pub const NEAR_M: f32 = 4.0;

/// The near-tick share led by the image for each action alone, as one stderr line (the
/// summary line's fields stay as they are): whether the image leads the turn where a
/// height rule leads the climb. `None` without near ticks.
fn near_led_by_action_line(names: &[String], led: &[u64], near: u64) -> Option<String> {
    (near > 0).then(|| {
        let parts: Vec<String> = names
            .iter()
            .zip(led)
            .map(|(name, n)| format!("{name} {:.3}", *n as f64 / near as f64))
            .collect();
        format!(
            "near ticks led by the image, per action: {}",
            parts.join(", ")
        )
    })
}

/// Share of one action's summed |head SHAP| that the 8 CNN features carry.
pub fn cnn_share_of_action(e: &Explanation, k: usize) -> f32 {
    cnn_share_of_rows(&e.head_shap[k..k + 1])
}

/// Share of the summed |head SHAP| (all live actions) that the 8 CNN features carry.
pub fn cnn_share(e: &Explanation) -> f32 {
    cnn_share_of_rows(&e.head_shap[..e.set.len()])
}

/// Share of the summed |head SHAP| of `rows` (one per action) that the 8 CNN features carry.
fn cnn_share_of_rows(rows: &[[f32; xnav_policy::HEAD_INPUTS]]) -> f32 {
    let mut cnn = 0.0f32;
    let mut all = 0.0f32;
    for row in rows {
        for (i, v) in row.iter().enumerate() {
            all += v.abs();
            if i < xnav_policy::CNN_FEATURES {
                cnn += v.abs();
            }
        }
    }
    if all > 0.0 {
        cnn / all
    } else {
        0.0
    }
}

impl Summary {
    /// Summarise per-episode metrics.
    pub fn of(metrics: &[EpisodeMetrics], steps: u64, wall_s: f64) -> Summary {
        let n = metrics.len() as u32;
        let count = |o: Outcome| metrics.iter().filter(|m| m.outcome == Some(o)).count() as u32;
        let nf = (n.max(1)) as f64;
        Summary {
            episodes: n,
            success: count(Outcome::Success),
            crash: count(Outcome::Crash),
            timeout: count(Outcome::Timeout),
            out_of_area: count(Outcome::OutOfArea),
            success_rate: count(Outcome::Success) as f64 / nf,
            crash_rate: count(Outcome::Crash) as f64 / nf,
            mean_time_s: metrics.iter().map(|m| m.time_s as f64).sum::<f64>() / nf,
            mean_path_m: metrics.iter().map(|m| m.path_m as f64).sum::<f64>() / nf,
            min_obstacle_m: metrics
                .iter()
                .map(|m| m.min_obstacle_m as f64)
                .fold(crate::env::OBSTACLE_QUERY_M as f64, f64::min),
            steps_per_s: if wall_s > 0.0 {
                steps as f64 / wall_s
            } else {
                0.0
            },
            near_ticks: 0,
            near_cnn_led_ticks: 0,
            near_cnn_led_share: 0.0,
        }
    }

    /// Add the near-obstacle attribution counts.
    pub fn with_near(mut self, near: u64, led: u64) -> Summary {
        self.near_ticks = near;
        self.near_cnn_led_ticks = led;
        self.near_cnn_led_share = if near > 0 {
            led as f64 / near as f64
        } else {
            0.0
        };
        self
    }
}

/// Where the shipped trained policy lives: `models/xnav-actor.onnx` from the working
/// directory, else from the workspace this binary was built in.
pub fn default_model() -> PathBuf {
    let local = PathBuf::from("models/xnav-actor.onnx");
    if local.exists() {
        return local;
    }
    let ws = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/xnav-actor.onnx");
    if ws.exists() {
        ws
    } else {
        local
    }
}

/// Load an episode configuration (JSON); flags override it.
fn episode_config(args: &EvalArgs) -> Result<EpisodeConfig> {
    let mut cfg: EpisodeConfig = match &args.config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read config {}", p.display()))?;
            serde_json::from_str(&text)
                .with_context(|| format!("bad episode config {}", p.display()))?
        }
        None => EpisodeConfig::default(),
    };
    cfg.world = WorldConfig {
        kind: args.world,
        density: args.density.unwrap_or(cfg.world.density),
        ..cfg.world
    };
    if let Some(c) = args.ceiling {
        if !(c.is_finite() && c > 0.0) {
            bail!("--ceiling {c}: expected a height in metres above 0");
        }
        cfg.max_height_m = c;
    }
    if let Some(a) = args.depth_ablation {
        cfg.depth_ablation = Some(a);
    }
    Ok(cfg)
}

/// What every episode needs besides its seed.
struct Ctx<'a> {
    args: &'a EvalArgs,
    model: &'a Path,
    meta_json: serde_json::Value,
    rate_hz: f32,
    start_unix_us: u64,
}

/// One flown episode, before it is merged in episode order.
struct EpisodeOut {
    metrics: EpisodeMetrics,
    steps: u64,
    near: u64,
    near_led: u64,
    near_led_by_action: [u64; xnav_policy::MAX_ACTIONS],
    /// Meta, ticks (numbered from 0 within the episode) and the Episode record, when
    /// recording.
    records: Vec<Record>,
}

/// Fly episode `i` (seed `seed`) to its end.
fn fly_episode(
    env: &mut Env,
    policy: &mut Policy,
    expl: &mut Explanation,
    ctx: &Ctx<'_>,
    i: u32,
    seed: u64,
) -> Result<EpisodeOut> {
    let record = ctx.args.record.is_some();
    let mut records = Vec::new();
    let (mut near, mut near_led, mut steps) = (0u64, 0u64, 0u64);
    let mut near_led_by_action = [0u64; xnav_policy::MAX_ACTIONS];
    let mut obs = env.reset(seed).map_err(anyhow::Error::msg)?;
    if record {
        let world = env.sim().map(|s| s.world().to_json());
        records.push(Record::Meta(LogMeta {
            writer: "sim-harness".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            model_path: ctx.model.display().to_string(),
            model_meta: ctx.meta_json.clone(),
            rate_hz: ctx.rate_hz,
            input_decimation: 1,
            start_unix_us: ctx.start_unix_us,
            world,
            kernels: Some(policy.kernels().name().into()),
        }));
    }
    loop {
        let te = Instant::now();
        policy.explain(&obs.depth, &obs.state, expl);
        let explain_us = te.elapsed().as_micros() as u32;
        if env.depth_min_m() < NEAR_M {
            near += 1;
            near_led += (cnn_share(expl) >= 0.5) as u64;
            for (k, n) in near_led_by_action[..expl.set.len()].iter_mut().enumerate() {
                *n += (cnn_share_of_action(expl, k) >= 0.5) as u64;
            }
        }
        if let (true, Some(sim)) = (record, env.sim()) {
            let s = sim.state();
            let c = env.to_physical(&expl.action);
            let n = expl.set.len();
            let mut t = TickRecord {
                tick: steps,
                t_us: sim.time_us(),
                episode: i,
                frame_id: steps as u32,
                frame_age_ms: 0.0,
                telemetry_age_ms: 0.0,
                pos_ned: s.pos.to_array(),
                vel_ned: s.vel.to_array(),
                yaw: s.yaw,
                goal_ned: sim.world().goal().to_array(),
                state: obs.state,
                depth_min_m: env.depth_min_m(),
                depth_mean: obs.depth.iter().sum::<f32>() / obs.depth.len() as f32,
                depth_input: Some(obs.depth.to_vec()),
                command: [c.v_xy, -c.v_z_up, c.yaw_rate],
                sent: true,
                safety: "nominal".into(),
                mode: MODE_NAVIGATE.into(),
                tick_us: explain_us,
                overrun: false,
                ..TickRecord::default()
            };
            t.set_explanation(
                n,
                &expl.action,
                &expl.reference_action,
                &expl.head_features,
                &expl.head_shap,
                &expl.shap_cam,
                None,
            );
            t.set_sentence(None, expl.text.as_str());
            records.push(Record::Tick(Box::new(t)));
        }
        let tr = env.step(expl.action).map_err(anyhow::Error::msg)?;
        steps += 1;
        obs = tr.obs;
        if tr.terminated || tr.truncated {
            break;
        }
    }
    let metrics = env.metrics();
    if record {
        records.push(Record::Episode(metrics.to_record(i)));
    }
    if let (Some(dir), Some(sim)) = (&ctx.args.plot, env.sim()) {
        let f = dir.join(format!("episode-{:04}-seed-{seed}.png", i));
        crate::env::plot::write_png(&f, sim.world(), env.trajectory(), metrics.outcome)
            .map_err(anyhow::Error::msg)?;
    }
    Ok(EpisodeOut {
        metrics,
        steps,
        near,
        near_led,
        near_led_by_action,
        records,
    })
}

/// The most threads `--jobs` accepts.
pub const MAX_JOBS: u32 = 256;

/// Run the eval command; prints progress to stderr and the summary to stdout.
pub fn run(args: &EvalArgs) -> Result<Summary> {
    let summary = evaluate(args)?;
    let line = serde_json::to_string(&summary).context("summary to JSON")?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "{line}").context("stdout")?;
    Ok(summary)
}

/// Fly the episodes and summarise them (progress on stderr, nothing on stdout).
pub fn evaluate(args: &EvalArgs) -> Result<Summary> {
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if !(1..=MAX_JOBS).contains(&args.jobs) {
        bail!("--jobs {}: expected 1..={MAX_JOBS}", args.jobs);
    }
    if args.seed.checked_add(args.episodes as u64).is_none() {
        bail!(
            "--seed {} + --episodes {} overflows",
            args.seed,
            args.episodes
        );
    }
    let model = args.model.clone().unwrap_or_else(default_model);
    let load = || {
        Policy::load(&model)
            .map_err(|e| anyhow::anyhow!("cannot load model {}: {e}", model.display()))
    };
    let policy = load()?;
    let cfg = episode_config(args)?.with_model_meta(policy.meta());
    cfg.validate().map_err(anyhow::Error::msg)?;
    if let Some(dir) = &args.plot {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create plot directory {}", dir.display()))?;
    }
    let mut writer = match &args.record {
        Some(dir) => Some(
            Writer::create(dir, "eval", WriterOptions::default())
                .with_context(|| format!("cannot start a log in {}", dir.display()))?,
        ),
        None => None,
    };
    let ctx = Ctx {
        args,
        model: &model,
        meta_json: serde_json::to_value(policy.meta()).context("model metadata to JSON")?,
        rate_hz: cfg.control_hz,
        start_unix_us: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_micros() as u64),
    };
    let jobs = args.jobs.min(args.episodes);
    let next = AtomicU32::new(0);
    let stop = AtomicBool::new(false);
    let (tx, rx) = mpsc::channel::<(u32, Result<EpisodeOut>)>();
    let t0 = Instant::now();
    let mut totals = Totals::with_capacity(args.episodes as usize);
    let action_names: Vec<String> = policy
        .meta()
        .actions
        .iter()
        .map(|a| a.name.clone())
        .collect();
    let mut first_policy = Some(policy);
    let progress = crate::env::progress::Progress::new(args.episodes as u64, "episodes");
    let result: Result<()> = std::thread::scope(|scope| {
        for j in 0..jobs {
            let tx = tx.clone();
            let (next, stop, ctx, cfg) = (&next, &stop, &ctx, cfg.clone());
            let policy = match first_policy.take() {
                Some(p) => Ok(p),
                None => load(),
            };
            std::thread::Builder::new()
                .name(format!("eval-{j}"))
                .spawn_scoped(scope, move || {
                    let setup = policy.and_then(|p| {
                        let mut env = Env::new(cfg).map_err(anyhow::Error::msg)?;
                        // The reference ablation shows the network the model's own reference image.
                        env.set_ablation_reference(p.reference().0);
                        Ok((env, p))
                    });
                    let (mut env, mut policy) = match setup {
                        Ok(v) => v,
                        Err(e) => {
                            let _ = tx.send((u32::MAX, Err(e)));
                            return;
                        }
                    };
                    let mut expl = Explanation::new();
                    while !stop.load(Ordering::Relaxed) {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        if i >= ctx.args.episodes {
                            break;
                        }
                        let seed = ctx.args.seed + i as u64;
                        let r = fly_episode(&mut env, &mut policy, &mut expl, ctx, i, seed);
                        let failed = r.is_err();
                        if tx.send((i, r)).is_err() || failed {
                            break;
                        }
                    }
                })
                .context("cannot start an eval thread")?;
        }
        drop(tx);
        // Merge in episode order, whatever order they finish in.
        let mut done: BTreeMap<u32, EpisodeOut> = BTreeMap::new();
        let mut merged = 0u32;
        for (i, r) in rx {
            let out = match r {
                Ok(o) => o,
                Err(e) => {
                    stop.store(true, Ordering::Relaxed);
                    return Err(e);
                }
            };
            done.insert(i, out);
            while let Some(out) = done.remove(&merged) {
                let i = merged;
                merged += 1;
                let seed = args.seed + i as u64;
                let m = totals.merge(out, writer.as_mut());
                progress.done(&format!(
                    "[eval] {}/{} seed {seed} {}: {} after {:.1} s, path {:.1} m, min obstacle {:.2} m, reward {:.1} ({:.0} steps/s)",
                    i + 1,
                    args.episodes,
                    args.world.as_str(),
                    outcome_text(&m),
                    m.time_s,
                    m.path_m,
                    m.min_obstacle_m,
                    m.total_reward,
                    totals.steps as f64 / t0.elapsed().as_secs_f64().max(1e-9),
                ));
            }
        }
        if merged < args.episodes {
            bail!(
                "eval: only {merged} of {} episodes came back",
                args.episodes
            );
        }
        Ok(())
    });
    progress.finish();
    result?;
    if let Some(mut w) = writer {
        if w.flush().is_err() {
            totals.record_errors += 1;
        }
        let _ = w.sync();
    }
    if totals.record_errors > 0 {
        eprintln!(
            "[eval] warning: {} log records could not be written",
            totals.record_errors
        );
    }
    let t = &totals;
    if let Some(line) = near_led_by_action_line(&action_names, &t.near_led_by_action, t.near) {
        eprintln!("[eval] {line}");
    }
    Ok(Summary::of(&t.metrics, t.steps, t0.elapsed().as_secs_f64()).with_near(t.near, t.near_led))
}

/// What the merged episodes add up to, in episode order.
struct Totals {
    /// Control steps so far (also the next episode's first tick number in the log).
    steps: u64,
    near: u64,
    near_led: u64,
    near_led_by_action: [u64; xnav_policy::MAX_ACTIONS],
    record_errors: u64,
    metrics: Vec<EpisodeMetrics>,
}

impl Totals {
    fn with_capacity(episodes: usize) -> Totals {
        Totals {
            steps: 0,
            near: 0,
            near_led: 0,
            near_led_by_action: [0; xnav_policy::MAX_ACTIONS],
            record_errors: 0,
            metrics: Vec::with_capacity(episodes),
        }
    }

    /// Add the next episode in order: its log records (ticks renumbered to run on from the
    /// last episode's), counts and metrics; returns its metrics.
    fn merge(&mut self, out: EpisodeOut, writer: Option<&mut Writer>) -> EpisodeMetrics {
        if let Some(w) = writer {
            for mut rec in out.records {
                if let Record::Tick(t) = &mut rec {
                    t.tick += self.steps;
                    t.frame_id = t.tick as u32;
                }
                self.record_errors += w.write(&rec).is_err() as u64;
            }
        }
        self.steps += out.steps;
        self.near += out.near;
        self.near_led += out.near_led;
        for (a, b) in self
            .near_led_by_action
            .iter_mut()
            .zip(out.near_led_by_action)
        {
            *a += b;
        }
        self.metrics.push(out.metrics.clone());
        out.metrics
    }
}

/// How an episode ended, in the progress line's words.
fn outcome_text(m: &EpisodeMetrics) -> String {
    match (m.outcome, m.crash.map(|c| c.kind)) {
        (Some(Outcome::Crash), Some(CrashKind::Ground)) => "crash (ground)".to_string(),
        (Some(Outcome::Crash), Some(CrashKind::Contact { index })) => {
            format!("crash (contact with obstacle {index})")
        }
        (Some(Outcome::Crash), Some(CrashKind::TooClose { index, distance_m })) => {
            format!("crash ({distance_m:.2} m from obstacle {index})")
        }
        (o, _) => o.map_or("running", Outcome::as_str).to_string(),
    }
}

#[cfg(test)]
mod tests;
