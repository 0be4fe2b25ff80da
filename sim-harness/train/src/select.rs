//! Choose among trained files (seeds, stages) on selection seeds that neither training nor
//! the per-round validation used, and install the winner.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result};

use crate::common::{self, Task};

/// Flags of `xnav-train select`.
#[derive(Clone, Debug, clap::Args)]
pub struct SelectArgs {
    /// The task the candidates were trained for.
    #[arg(long, value_enum)]
    pub task: Task,
    /// Candidate ONNX files.
    #[arg(long, num_args = 1.., required = true)]
    pub candidates: Vec<PathBuf>,
    /// First selection seed.
    #[arg(long, default_value_t = 3_100_000)]
    pub seed0: u64,
    /// Selection episodes per candidate.
    #[arg(long, default_value_t = 100)]
    pub episodes: u32,
    /// Ceilings to judge under (each candidate is flown once per ceiling; "none" = the
    /// world's default). Stones: 4 and none.
    #[arg(long, num_args = 1..)]
    pub ceilings: Vec<String>,
    /// Threads for the judge.
    #[arg(long, default_value_t = 2)]
    pub jobs: u32,
    /// Where the winner is copied.
    #[arg(long)]
    pub out: PathBuf,
    /// The selection log (one JSON line per candidate and ceiling).
    #[arg(long)]
    pub log: PathBuf,
}

/// Judge every candidate and copy the best (most successes summed over the ceilings, then
/// fewest crashes) to `out`.
pub fn run(a: &SelectArgs) -> Result<PathBuf> {
    let ceilings: Vec<Option<f32>> = if a.ceilings.is_empty() {
        vec![a.task.default_ceiling()]
    } else {
        a.ceilings
            .iter()
            .map(|c| {
                if c == "none" {
                    Ok(None)
                } else {
                    c.parse::<f32>()
                        .map(Some)
                        .with_context(|| format!("--ceilings {c}"))
                }
            })
            .collect::<Result<_>>()?
    };
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&a.log)
        .with_context(|| format!("{}", a.log.display()))?;
    let mut best: Option<((u32, i64), PathBuf)> = None;
    for c in &a.candidates {
        let (mut succ, mut crash) = (0u32, 0u32);
        for ceil in &ceilings {
            let s = common::judge(c, a.task, a.seed0, a.episodes, *ceil, a.jobs)?;
            succ += s.success;
            crash += s.crash;
            writeln!(
                log,
                "{}",
                serde_json::json!({"candidate": c, "ceiling": ceil, "seeds": format!("{}..{}", a.seed0, a.seed0 + a.episodes as u64 - 1), "summary": common::summary_json(&s)})
            )?;
            eprintln!(
                "{}: ceiling {:?}: {}/{}/{} of {}",
                c.display(),
                ceil,
                s.success,
                s.crash,
                s.episodes - s.success - s.crash,
                s.episodes
            );
        }
        let key = (succ, -(crash as i64));
        if best.as_ref().is_none_or(|(k, _)| key > *k) {
            best = Some((key, c.clone()));
        }
    }
    let (_, win) = best.context("no candidate")?;
    std::fs::copy(&win, &a.out).with_context(|| format!("cannot write {}", a.out.display()))?;
    writeln!(
        log,
        "{}",
        serde_json::json!({"selected": win, "installed": a.out})
    )?;
    Ok(win)
}
