//! What every training stage shares: the two tasks, the judge (`sim-harness eval`'s own
//! code on the exported file), progress with an ETA, held-out curves as CSV + PNG, and
//! provenance.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use sim_harness::env::eval::{EvalArgs, Summary};
use sim_harness::env::{Env, EpisodeConfig};
use sim_harness::sim::world::WorldKind;

/// A training task: world, action set and the heights that go with it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Task {
    /// Trees, 2 actions (forward speed, yaw rate), height held at 5 m.
    Trees,
    /// The paper's stones, 3 actions, trained under a 4 m ceiling.
    Stones,
}

impl Task {
    /// Network outputs.
    pub fn actions(self) -> usize {
        match self {
            Task::Trees => 2,
            Task::Stones => 3,
        }
    }
    /// The world's kind.
    pub fn world(self) -> WorldKind {
        match self {
            Task::Trees => WorldKind::Trees,
            Task::Stones => WorldKind::Stones,
        }
    }
    /// `sim-harness eval --world` value.
    pub fn world_name(self) -> &'static str {
        match self {
            Task::Trees => "trees",
            Task::Stones => "stones",
        }
    }
    /// Height the controller holds (2 actions only).
    pub fn hold_height_m(self) -> Option<f32> {
        match self {
            Task::Trees => Some(5.0),
            Task::Stones => None,
        }
    }
    /// The episode configuration the task trains in (`ceiling` overrides the default:
    /// stones trains under 4 m).
    pub fn episode_config(self, ceiling: Option<f32>) -> EpisodeConfig {
        let mut cfg = EpisodeConfig::default();
        cfg.world.kind = self.world();
        let meta = crate::export::meta_for(
            self.actions(),
            self.hold_height_m(),
            &[0.0; xnav_policy::DEPTH_LEN],
            Default::default(),
        )
        .expect("the task's own metadata is valid");
        let mut cfg = cfg.with_model_meta(&meta);
        if let Some(c) = ceiling {
            cfg.max_height_m = c;
        }
        cfg
    }
    /// The default training ceiling.
    pub fn default_ceiling(self) -> Option<f32> {
        match self {
            Task::Trees => None,
            Task::Stones => Some(4.0),
        }
    }
    /// A fresh environment.
    pub fn env(self, ceiling: Option<f32>) -> Result<Env> {
        let cfg = self.episode_config(ceiling);
        cfg.validate().map_err(anyhow::Error::msg)?;
        Env::new(cfg).map_err(anyhow::Error::msg)
    }
}

#[derive(Parser)]
struct EvalCli {
    #[command(flatten)]
    args: EvalArgs,
}

/// Fly `model` with `sim-harness eval`'s code (the firmware's policy engine) on `episodes`
/// seeds from `seed`.
pub fn judge(
    model: &Path,
    task: Task,
    seed: u64,
    episodes: u32,
    ceiling: Option<f32>,
    jobs: u32,
) -> Result<Summary> {
    let mut argv: Vec<String> = vec![
        "eval".into(),
        "--model".into(),
        model.display().to_string(),
        "--world".into(),
        task.world_name().into(),
        "--seed".into(),
        seed.to_string(),
        "--episodes".into(),
        episodes.to_string(),
        "--jobs".into(),
        jobs.to_string(),
    ];
    if let Some(c) = ceiling {
        argv.push("--ceiling".into());
        argv.push(c.to_string());
    }
    let cli = EvalCli::try_parse_from(argv).context("eval arguments")?;
    sim_harness::env::eval::evaluate(&cli.args)
}

/// A progress line with an ETA on stderr: redrawn in place on a terminal, one line per
/// tenth otherwise (logs stay readable).
pub struct Progress {
    label: String,
    total: u64,
    done: u64,
    t0: Instant,
    last: Instant,
    tty: bool,
    next_tenth: u64,
}

impl Progress {
    /// A bar for `total` units of work.
    pub fn new(label: &str, total: u64) -> Progress {
        Progress {
            label: label.into(),
            total: total.max(1),
            done: 0,
            t0: Instant::now(),
            last: Instant::now(),
            tty: std::io::stderr().is_terminal(),
            next_tenth: 1,
        }
    }

    /// `n` more units done; `note` is shown after the bar.
    pub fn inc(&mut self, n: u64, note: &str) {
        self.done = (self.done + n).min(self.total);
        let frac = self.done as f64 / self.total as f64;
        let el = self.t0.elapsed().as_secs_f64();
        let eta = if self.done > 0 { el / frac - el } else { 0.0 };
        let line = format!(
            "{} [{:<30}] {:5.1}% {}/{} {:.0}s elapsed, ETA {} {}",
            self.label,
            "#".repeat((frac * 30.0) as usize),
            frac * 100.0,
            self.done,
            self.total,
            el,
            fmt_s(eta),
            note
        );
        let mut e = std::io::stderr().lock();
        if self.tty {
            if self.last.elapsed().as_millis() > 250 || self.done == self.total {
                let _ = write!(e, "\r\x1b[2K{line}");
                if self.done == self.total {
                    let _ = writeln!(e);
                }
                self.last = Instant::now();
            }
        } else if self.done * 10 >= self.next_tenth * self.total {
            let _ = writeln!(e, "{line}");
            self.next_tenth = self.done * 10 / self.total + 1;
        }
    }
}

fn fmt_s(s: f64) -> String {
    let s = s.max(0.0) as u64;
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, s % 3600 / 60)
    } else {
        format!("{}m{:02}s", s / 60, s % 60)
    }
}

/// One held-out point of a curve.
#[derive(Clone, Debug, serde::Serialize)]
pub struct CurvePoint {
    /// Round (DAgger) or evaluation index (TD3).
    pub point: u32,
    /// Environment steps taken by training so far.
    pub env_steps: u64,
    /// Gradient steps so far.
    pub grad_steps: u64,
    /// Training loss or mean episode reward at this point.
    pub train_metric: f64,
    /// Held-out success / crash / timeout + out-of-area rates.
    pub success: f64,
    /// Crash rate.
    pub crash: f64,
    /// Timeout and out-of-area rate.
    pub other: f64,
    /// Wall seconds since the start.
    pub wall_s: f64,
}

/// Write the curve as CSV and PNG (`curve.csv`, `curve.png` in `dir`).
pub fn write_curve(dir: &Path, title: &str, pts: &[CurvePoint]) -> Result<()> {
    let mut csv =
        String::from("point,env_steps,grad_steps,train_metric,success,crash,other,wall_s\n");
    for p in pts {
        csv += &format!(
            "{},{},{},{:.6},{:.4},{:.4},{:.4},{:.1}\n",
            p.point,
            p.env_steps,
            p.grad_steps,
            p.train_metric,
            p.success,
            p.crash,
            p.other,
            p.wall_s
        );
    }
    std::fs::write(dir.join("curve.csv"), csv).context("curve.csv")?;
    plot_curve(&dir.join("curve.png"), title, pts)
}

/// DejaVu Sans, the font the report bundles (no system fonts needed).
static FONT: &[u8] = include_bytes!("../../../firmware/xnav/assets/fonts/DejaVuSans.ttf");

fn plot_curve(path: &Path, title: &str, pts: &[CurvePoint]) -> Result<()> {
    use plotters::prelude::*;
    static FONT_OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *FONT_OK.get_or_init(|| {
        plotters::style::register_font("sans-serif", plotters::style::FontStyle::Normal, FONT)
            .is_ok()
    });
    anyhow::ensure!(ok, "the bundled font could not be loaded");
    let root = BitMapBackend::new(path, (900, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    let xmax = pts.iter().map(|p| p.env_steps).max().unwrap_or(1).max(1) as f64;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0f64..xmax * 1.02, 0f64..100f64)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc("environment steps")
        .y_desc("held-out episodes (%)")
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let series: [(&str, RGBColor, fn(&CurvePoint) -> f64); 3] = [
        ("success", GREEN, |p| p.success),
        ("crash", RED, |p| p.crash),
        ("timeout / out of area", BLUE, |p| p.other),
    ];
    for (name, color, f) in series {
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|p| (p.env_steps as f64, 100.0 * f(p))),
                &color,
            ))
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
        chart
            .draw_series(
                pts.iter()
                    .map(|p| Circle::new((p.env_steps as f64, 100.0 * f(p)), 3, color.filled())),
            )
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}

/// The commit the trainer ran from (with `-dirty` when the tree had changes), read once
/// when a run starts, so every file of a run names the same commit.
pub fn git_commit() -> String {
    static AT_START: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    AT_START.get_or_init(git_commit_now).clone()
}

fn git_commit_now() -> String {
    let run = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let head = run(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into());
    let dirty =
        run(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    if dirty {
        format!("{head}-dirty")
    } else {
        head
    }
}

/// The command line as run.
pub fn command_line() -> String {
    std::env::args().collect::<Vec<_>>().join(" ")
}

/// Summary as JSON for logs.
pub fn summary_json(s: &Summary) -> serde_json::Value {
    serde_json::to_value(s).unwrap_or_default()
}

/// Create `dir` (and parents).
pub fn out_dir(dir: &Path) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(dir.to_path_buf())
}

/// Timeout + out-of-area share.
pub fn other_rate(s: &Summary) -> f64 {
    (s.timeout + s.out_of_area) as f64 / s.episodes.max(1) as f64
}
