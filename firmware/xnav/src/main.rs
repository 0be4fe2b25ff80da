//! `xnav`: explain, bench, replay, report, export — the operator's and the policy designer's tool.
//!
//! Every subcommand prints its result on stdout; on bad input it exits non-zero with one
//! line on stderr naming the problem (other tools call these commands and parse both).

use clap::{Parser, Subcommand};

mod bench;
mod explain;
mod export;
mod replay;
mod report;

/// Explainable onboard navigation: the offline tool.
#[derive(Parser)]
#[command(name = "xnav", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the policy on inputs and print actions, DeepSHAP, SHAP-CAM and the sentence as JSON.
    Explain(explain::Args),
    /// Time explained ticks, the forward pass, pixel-level DeepSHAP, exact head Shapley and
    /// (with the `tract` feature) tract's forward.
    Bench(bench::Args),
    /// Re-run the policy on a flight log's recorded inputs; report bit-for-bit agreement as JSON.
    Replay(replay::Args),
    /// Draw the paper's explanation figures from a flight log: PNGs and an index.html.
    Report(report::Args),
    /// Convert a flight log to MCAP (Foxglove schemas: depth and SHAP-CAM images, the
    /// per-tick explanation, sentences and events as log lines).
    Export(export::Args),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Explain(a) => explain::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Replay(a) => replay::run(a),
        Command::Report(a) => report::run(a),
        Command::Export(a) => export::run(a),
    };
    if let Err(e) = result {
        // One line, whatever the error chain looks like.
        let msg = format!("{e:#}").replace(['\n', '\r'], " ");
        eprintln!("xnav: error: {msg}");
        std::process::exit(1);
    }
}
