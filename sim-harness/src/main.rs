//! `sim-harness`: lockstep evaluation of the firmware's policy (`eval`), real-time HIL
//! against the real daemon (`fly`), and speed measurements (`bench`).

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use sim_harness::env::{bench, eval};
use sim_harness::fly;

#[derive(Parser)]
#[command(
    name = "sim-harness",
    version,
    about = "Desktop stand-in for the RealSense and the Pixhawk"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Fly N lockstep episodes with the firmware's policy; last stdout line = JSON summary.
    Eval(eval::EvalArgs),
    /// Measure physics, camera and episode speed; one JSON line.
    Bench(bench::BenchArgs),
    /// Real-time HIL with the real xnavd; last stdout line = JSON summary.
    Fly(fly::FlyArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let res = match cli.cmd {
        Cmd::Eval(a) => eval::run(&a).map(|_| ()),
        Cmd::Bench(a) => bench::run(&a).map(|_| ()),
        Cmd::Fly(a) => fly::run(a),
    };
    match res {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sim-harness: error: {e:#}");
            ExitCode::from(2)
        }
    }
}
