//! `xnav report LOG --out DIR [--tick N] [--episode E] [--model M]`: the paper's figures
//! (section V) drawn from a flight log, as PNG files plus one `index.html` tying them
//! together, for the operator after a flight and the designer improving the network.
//!
//! Figures: the explanation of one tick (depth, three SHAP-CAM overlays, the sentence,
//! head SHAP bars), the episode strip of SHAP-CAM maps, the state and action traces, the
//! last-conv activation maps, the global summary and dependence plots over every tick
//! of the log, and the top-down trajectory coloured by the dominant reason.
//!
//! A damaged log is drawn as far as it reads (the page says where it ends); a figure
//! that cannot be drawn is listed with the reason instead of stopping the report.
//! stdout gets one JSON document naming what was written. Progress (ticks read, figures
//! written) goes to stderr: a spinner and then a bar with the time left on a terminal, plain
//! lines with `--progress` when it is not one.

mod data;
mod draw;
mod global;
mod html;
mod local;
mod traces;
mod trajectory;

#[cfg(test)]
mod tests;

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Serialize;
use xnav_policy::{Explanation, Policy, DEPTH_LEN, STATE_LEN};
use xnav_proto::record::TickRecord;

use data::{LogData, Selection};

/// Command-line arguments of `xnav report`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Flight log: one .xnlog file, or a directory of rotated log files.
    pub log: PathBuf,
    /// Directory for index.html and the PNG figures (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Tick (its `tick` counter) of the per-tick figures. Default: the tick of the episode
    /// where the depth image drove the command most (stored image, >= 1 m from obstacles).
    #[arg(long)]
    pub tick: Option<u64>,
    /// Episode of the strip, traces and trajectory. Default: that of --tick, or the first.
    #[arg(long)]
    pub episode: Option<u32>,
    /// Model to re-run for the activation maps. Default: the log's `model_path`.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Show progress (ticks read, figures written) on stderr even when it is not a
    /// terminal (it is shown on a terminal anyway).
    #[arg(long)]
    pub progress: bool,
}

/// Figures the report draws (the `FigureOut` ids), for the progress count.
pub const FIGURES: usize = 7;

/// Where progress lines go.
enum Sink {
    Off,
    /// stderr, plain lines (not a terminal, `--progress`).
    Lines,
    /// A terminal: an `indicatif` spinner while the log loads, then a bar over the figures
    /// with the time left; the finished lines stay above.
    Bar(Option<indicatif::ProgressBar>),
    /// Kept for tests.
    #[cfg(test)]
    Capture(Vec<String>),
}

/// Progress of one report: ticks read while loading, then figures written.
pub struct Progress {
    sink: Sink,
    last: Option<std::time::Instant>,
}

/// Show progress? With `--progress` always, else only when stderr is a terminal (a
/// script or CI reading stderr gets no carriage-return noise).
pub fn progress_wanted(flag: bool, stderr_is_terminal: bool) -> bool {
    flag || stderr_is_terminal
}

fn styled(bar: indicatif::ProgressBar, template: &str) -> indicatif::ProgressBar {
    let style = indicatif::ProgressStyle::with_template(template)
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> ");
    bar.with_style(style)
}

impl Progress {
    /// Progress as the command line asks for it.
    pub fn for_args(args: &Args) -> Progress {
        use std::io::IsTerminal;
        let tty = std::io::stderr().is_terminal();
        Progress {
            sink: match (progress_wanted(args.progress, tty), tty) {
                (false, _) => Sink::Off,
                (true, true) => Sink::Bar(None),
                (true, false) => Sink::Lines,
            },
            last: None,
        }
    }

    /// No output.
    #[cfg(test)]
    pub fn off() -> Progress {
        Progress {
            sink: Sink::Off,
            last: None,
        }
    }

    #[cfg(test)]
    fn capture() -> Progress {
        Progress {
            sink: Sink::Capture(Vec::new()),
            last: None,
        }
    }

    #[cfg(test)]
    fn lines(&self) -> &[String] {
        match &self.sink {
            Sink::Capture(v) => v,
            _ => &[],
        }
    }

    /// A line that stays (printed above a bar on a terminal).
    fn emit(&mut self, line: String) {
        match &mut self.sink {
            Sink::Off => {}
            Sink::Lines => eprintln!("{line}"),
            Sink::Bar(Some(b)) => b.println(line),
            Sink::Bar(None) => eprintln!("{line}"),
            #[cfg(test)]
            Sink::Capture(v) => v.push(line),
        }
    }

    /// `n` tick records read so far: the spinner's count on a terminal, else a line at
    /// most every second.
    fn ticks(&mut self, n: u64) {
        if let Sink::Bar(bar) = &mut self.sink {
            let b = bar.get_or_insert_with(|| {
                let b = indicatif::ProgressBar::new_spinner();
                b.enable_steady_tick(std::time::Duration::from_millis(200));
                styled(
                    b,
                    "{spinner} xnav report: {pos} ticks read ({per_sec}, {elapsed})",
                )
            });
            b.set_position(n);
            return;
        }
        if matches!(self.sink, Sink::Off) {
            return;
        }
        let now = std::time::Instant::now();
        if self
            .last
            .is_some_and(|t| now.duration_since(t).as_secs_f64() < 1.0)
        {
            return;
        }
        self.last = Some(now);
        self.emit(format!("xnav report: {n} ticks read"));
    }

    fn loaded(&mut self, ticks: usize, files: usize) {
        if let Sink::Bar(bar) = &mut self.sink {
            if let Some(b) = bar.take() {
                b.finish_and_clear();
            }
        }
        self.emit(format!(
            "xnav report: {ticks} ticks read from {files} file(s)"
        ));
        if let Sink::Bar(bar) = &mut self.sink {
            *bar = Some(styled(
                indicatif::ProgressBar::new(FIGURES as u64),
                "xnav report: [{wide_bar}] {pos}/{len} figures, ETA {eta} {msg}",
            ));
        }
    }

    fn figure(&mut self, done: usize, id: &str, skipped: bool) {
        let what = if skipped { "skipped" } else { "written" };
        let line = format!("xnav report: {done}/{FIGURES} figures ({id} {what})");
        if let Sink::Bar(Some(b)) = &mut self.sink {
            b.set_position(done as u64);
            b.set_message(format!("({id} {what})"));
            if done == FIGURES {
                b.finish_and_clear();
                eprintln!("{line}");
            }
            return;
        }
        self.emit(line);
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        if let Sink::Bar(Some(b)) = &self.sink {
            b.finish_and_clear();
        }
    }
}

/// One figure on the page: written, or why not.
#[derive(Clone, Debug, Serialize)]
pub struct FigureOut {
    /// Short id (`tick`, `strip`, `traces`, `activations`, `summary`, `dependence`, `trajectory`).
    pub id: &'static str,
    /// The paper's figure it stands for.
    pub title: String,
    /// PNG file name in the output directory, when written.
    pub file: Option<String>,
    /// What the figure shows (caption), or why it is missing.
    pub caption: String,
    /// Set when the figure could not be made.
    pub skipped: Option<String>,
}

/// What `xnav report` prints on stdout.
#[derive(Debug, Serialize)]
pub struct Summary {
    /// The output directory.
    pub out: PathBuf,
    /// The page.
    pub index: PathBuf,
    /// Every figure, written or skipped.
    pub figures: Vec<FigureOut>,
    /// Drawable ticks in the log.
    pub ticks: usize,
    /// Episodes in the log.
    pub episodes: usize,
    /// Tick of the per-tick figures.
    pub tick: u64,
    /// Episode of the local figures.
    pub episode: u32,
    /// The log ended early somewhere.
    pub truncated: bool,
}

/// The 8 last-conv maps of a tick by re-running the model, or why they are not available.
fn activation_maps(
    model: Option<&Path>,
    t: &TickRecord,
) -> std::result::Result<(local::ActivationMaps, String), String> {
    let Some(model) = model else {
        return Err(
            "no model: the log names none (LogMeta.model_path) and --model was not given".into(),
        );
    };
    let Some(d) = t.depth_input.as_deref() else {
        return Err("the tick has no stored depth image to re-run the model on".into());
    };
    if !model.exists() {
        return Err(format!(
            "model {} not found (give it with --model)",
            model.display()
        ));
    }
    let mut policy = Policy::load(model).map_err(|e| format!("cannot load the model: {e}"))?;
    let mut depth = Box::new([0.0f32; DEPTH_LEN]);
    depth.copy_from_slice(d);
    let mut state = [0.0f32; STATE_LEN];
    state.copy_from_slice(&t.state);
    let mut ex = Explanation::new();
    policy.explain(&depth, &state, &mut ex);
    let diff = ex
        .action
        .iter()
        .zip(&t.action)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    let check = if diff == 0.0 {
        "the model re-run on the recorded input reproduces the recorded action bit for bit"
            .to_string()
    } else {
        format!("the model re-run on the recorded input differs from the recorded action by up to {diff:.3e} (another model, or other kernels?)")
    };
    let mut maps = [[0.0f32; xnav_policy::CAM_LEN]; xnav_policy::CNN_FEATURES];
    policy
        .last_conv_maps(&mut maps)
        .ok_or("the model produced no activations")?;
    Ok((maps, check))
}

/// Run one figure, turning an error or a panic inside the drawing library into a reason.
fn attempt(f: impl FnOnce() -> Result<()>) -> Option<String> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(Ok(())) => None,
        Ok(Err(e)) => Some(format!("{e:#}")),
        Err(_) => Some("internal error in the drawing library (panic)".into()),
    }
}

/// Write the report; see the module doc.
pub fn run(args: Args) -> Result<()> {
    let mut progress = Progress::for_args(&args);
    let summary = render_with(&args, &mut progress)?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    let failed: Vec<String> = summary
        .figures
        .iter()
        .filter(|f| f.file.is_none() && f.id != "activations")
        .filter_map(|f| f.skipped.as_ref().map(|s| format!("{}: {s}", f.id)))
        .collect();
    if !failed.is_empty() {
        bail!(
            "report written to {} without {} figure(s): {}",
            summary.index.display(),
            failed.len(),
            failed.join("; ")
        );
    }
    Ok(())
}

/// Read the log, draw every figure, write the page; returns what was written.
#[cfg(test)]
pub fn render(args: &Args) -> Result<Summary> {
    render_with(args, &mut Progress::off())
}

/// [`render`], reporting progress.
pub fn render_with(args: &Args, progress: &mut Progress) -> Result<Summary> {
    draw::init_font()?;
    let d = LogData::load_with(&args.log, &mut |n| progress.ticks(n))?;
    progress.loaded(d.ticks.len(), d.files.len());
    let sel: Selection = data::select(&d, args.tick, args.episode)?;
    fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create output directory {}", args.out.display()))?;
    let out = |name: &str| args.out.join(name);
    let t = &d.ticks[sel.tick_index];
    let depth_t = sel.depth_index.map(|i| &d.ticks[i]);
    let ep_ticks = d.episode_ticks(sel.episode);
    let mut figs: Vec<FigureOut> = Vec::new();
    let mut push =
        |id: &'static str, title: &str, file: &str, caption: String, r: Option<String>| {
            progress.figure(figs.len() + 1, id, r.is_some());
            figs.push(FigureOut {
                id,
                title: title.into(),
                file: r.is_none().then(|| file.to_string()),
                caption,
                skipped: r,
            });
        };

    // (1) One tick.
    let r = attempt(|| local::tick_figure(&out("tick.png"), t, depth_t, &d.actions));
    push(
        "tick",
        "Explanation of one tick (paper Fig. 6)",
        "tick.png",
        format!(
            "Tick {} of episode {} ({}). Top: the depth input (near = bright) and the SHAP-CAM map of each action over it (red: pushes the action up, blue: down; white/clear: no effect; each map has its own symmetric scale). Middle: the sentence sent to the ground station. Bottom: DeepSHAP of the 14 head inputs per action; each row sums to action - reference action.",
            t.tick, t.episode, sel.why
        ),
        r,
    );

    // (2) Strip.
    let mut strip_n = 0;
    let r = attempt(|| {
        strip_n = local::strip_figure(&out("strip.png"), &ep_ticks, &d.actions)?;
        Ok(())
    });
    push(
        "strip",
        "Depth and SHAP-CAM over the episode (paper Fig. 9)",
        "strip.png",
        format!(
            "Episode {}: the depth input (first row) and the SHAP-CAM map of each action (rows 2-4) at {strip_n} evenly spaced ticks with a stored depth image. One colour scale per row, so a row compares over time.",
            sel.episode
        ),
        r,
    );

    // (3) Traces.
    let r = attempt(|| {
        traces::traces_figure(
            &out("traces.png"),
            &ep_ticks,
            &d.actions,
            &d.reference_state,
        )
    });
    push(
        "traces",
        "State features and actions over the episode (paper Figs. 10-11)",
        "traces.png",
        format!(
            "Episode {}, {} ticks: the six state features (network units) and the three actions (physical units) in blue, their reference values in orange, the setpoint actually sent after the safety supervisor in green; red bands mark ticks where the supervisor overrode the policy.",
            sel.episode,
            ep_ticks.len()
        ),
        r,
    );

    // (4) Activation maps.
    let model_path = args.model.clone().or_else(|| {
        d.meta
            .as_ref()
            .filter(|m| !m.model_path.is_empty())
            .map(|m| resolve_model(&args.log, &m.model_path))
    });
    let act_t = depth_t.unwrap_or(t);
    match activation_maps(model_path.as_deref(), act_t) {
        Ok((maps, check)) => {
            let r = attempt(|| {
                local::activation_figure(&out("activations.png"), act_t, &maps, &d.actions)
            });
            push(
                "activations",
                "Last conv layer activation maps (paper Fig. 7)",
                "activations.png",
                format!(
                    "Tick {}: the eight 20x25 maps of the last conv layer (after ReLU, one colour scale), each with its CNN feature (the map's pooled mean) and that feature's SHAP value per action; {check}.",
                    act_t.tick
                ),
                r,
            );
        }
        Err(why) => push(
            "activations",
            "Last conv layer activation maps (paper Fig. 7)",
            "activations.png",
            format!("Not drawn: {why}."),
            Some(why),
        ),
    }

    // (5) Global.
    let n_eps = d.episode_ids().len();
    let r = attempt(|| global::summary_figure(&out("summary.png"), &d.ticks, &d.actions, n_eps));
    push(
        "summary",
        "Global explanation: SHAP summary (paper Fig. 12)",
        "summary.png",
        format!(
            "All {} ticks of {} episode(s). For each action the 14 head inputs are sorted by mean |SHAP| (in brackets); each dot is one tick at its SHAP value, coloured by the input's value (blue low, red high, 5-95 % range of the log).",
            d.ticks.len(),
            n_eps
        ),
        r,
    );
    let r = attempt(|| global::dependence_figure(&out("dependence.png"), &d.ticks, &d.actions));
    push(
        "dependence",
        "Global explanation: dependence plots (paper Fig. 13)",
        "dependence.png",
        format!(
            "All {} ticks: each state feature's value (x, network units: 0.5 is zero for the signed ones) against its SHAP value (y) for each action.",
            d.ticks.len()
        ),
        r,
    );

    // (6) Trajectory.
    let world = d.world(sel.episode);
    let outcome = d.episode_record(sel.episode).map(|e| e.outcome.clone());
    let mut counts = [0usize; trajectory::REASONS];
    let r = attempt(|| {
        counts = trajectory::trajectory_figure(
            &out("trajectory.png"),
            &ep_ticks,
            world,
            outcome.as_deref(),
        )?;
        Ok(())
    });
    let dominant: Vec<String> = (0..trajectory::REASONS)
        .filter(|&k| counts[k] > 0)
        .map(|k| format!("{}: {} ticks", trajectory::reason_name(k), counts[k]))
        .collect();
    push(
        "trajectory",
        "Trajectory seen from above, by dominant reason",
        "trajectory.png",
        format!(
            "Episode {}: the path (north up, east right), each segment coloured by the input with the largest |SHAP| summed over the three actions (the 8 CNN features pooled as the depth image): {}. {}",
            sel.episode,
            dominant.join(", "),
            if world.is_some() {
                "Grey: obstacle footprints from the log's world description."
            } else {
                "The log carries no world description (not from the harness), so no obstacles are drawn."
            }
        ),
        r,
    );

    let index = out("index.html");
    let page = html::page(&d, &sel, &args.log, &figs);
    fs::write(&index, page).with_context(|| format!("cannot write {}", index.display()))?;
    Ok(Summary {
        out: args.out.clone(),
        index,
        figures: figs,
        ticks: d.ticks.len(),
        episodes: n_eps,
        tick: t.tick,
        episode: sel.episode,
        truncated: d.truncated,
    })
}

/// The log's model path, taken as given when it exists, else relative to the log's
/// directory (logs are often copied off the vehicle together with the model).
fn resolve_model(log: &Path, model: &str) -> PathBuf {
    let p = PathBuf::from(model);
    if p.is_absolute() || p.exists() {
        return p;
    }
    let dir = if log.is_dir() {
        log.to_path_buf()
    } else {
        log.parent().map(Path::to_path_buf).unwrap_or_default()
    };
    let beside = dir.join(&p);
    if beside.exists() {
        beside
    } else {
        p
    }
}
