//! `xnav-train`: one command per training stage (see `models/README.md`).

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "xnav-train",
    about = "Train the paper's actor in the harness: DAgger from a privileged planner, then TD3"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Fly the privileged planner alone and print its success / crash counts.
    Teacher(xnav_train::dagger::TeacherArgs),
    /// Tune the planner's gains on training seeds (cross-entropy method).
    TeacherSearch(xnav_train::dagger::SearchArgs),
    /// Stage 1: DAgger from the planner, every weight from a random initialisation.
    Dagger(xnav_train::dagger::DaggerArgs),
    /// Stage 2 (`--init`: fine-tune the head on the frozen encoder) or the paper's TD3 from scratch.
    Td3(xnav_train::td3::Td3Args),
    /// Judge candidate files on selection seeds and install the best.
    Select(xnav_train::select::SelectArgs),
}

fn main() -> Result<()> {
    match Cli::parse().cmd {
        Cmd::Teacher(a) => {
            let tp = match &a.teacher {
                Some(p) => serde_json::from_str(&std::fs::read_to_string(p)?)?,
                None => xnav_train::teacher::TeacherParams::default(),
            };
            let t0 = std::time::Instant::now();
            let ceiling = a.ceiling.or(a.task.default_ceiling());
            let (s, c, n, steps) =
                xnav_train::dagger::fly_teacher(a.task, &tp, a.seed, a.episodes, ceiling)?;
            println!(
                "{}",
                serde_json::json!({"episodes": n, "success": s, "crash": c, "success_rate": s as f64 / n as f64, "crash_rate": c as f64 / n as f64, "env_steps": steps, "steps_per_s": steps as f64 / t0.elapsed().as_secs_f64()})
            );
        }
        Cmd::TeacherSearch(a) => {
            let p = xnav_train::dagger::search(&a)?;
            println!("{}", serde_json::to_string(&p)?);
        }
        Cmd::Dagger(a) => {
            let best = xnav_train::dagger::run(&a)?;
            println!("{}", serde_json::json!({"selected": best}));
        }
        Cmd::Select(a) => {
            let best = xnav_train::select::run(&a)?;
            println!(
                "{}",
                serde_json::json!({"selected": best, "installed": a.out})
            );
        }
        Cmd::Td3(a) => {
            let best = xnav_train::td3::run(&a)?;
            println!("{}", serde_json::json!({"selected": best}));
        }
    }
    Ok(())
}
