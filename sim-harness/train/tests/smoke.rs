//! Every stage runs end to end on a few hundred steps (CI trains nothing real): DAgger,
//! TD3 fine-tune on its result, TD3 from scratch, selection; each writes a file the
//! firmware loads and a curve.

use clap::Parser;

#[derive(Parser)]
enum Cli {
    Dagger(xnav_train::dagger::DaggerArgs),
    Td3(xnav_train::td3::Td3Args),
    Select(xnav_train::select::SelectArgs),
}

fn parse(args: &str) -> Cli {
    Cli::try_parse_from(std::iter::once("xnav-train").chain(args.split_whitespace())).unwrap()
}

#[test]
fn every_stage_runs_and_writes_a_file_the_firmware_flies() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().display();
    let Cli::Dagger(a) = parse(&format!(
        "dagger --task trees --rounds 1 --episodes 2 --fit-steps0 8 --fit-steps 4 --batch 8 --threads 2 --val-episodes 2 --ema 0.9 --near-weight 3 --out {d}/dg"
    )) else {
        unreachable!()
    };
    let best = xnav_train::dagger::run(&a).unwrap();
    xnav_policy::Policy::load(&best).unwrap();
    let curve = std::fs::read_to_string(dir.path().join("dg/curve.csv")).unwrap();
    assert_eq!(curve.lines().count(), 3, "header + 2 rounds: {curve}");
    assert!(dir.path().join("dg/curve.png").exists());

    let Cli::Td3(t) = parse(&format!(
        "td3 --task trees --init {d}/dg/best.json --steps 300 --learning-starts 100 --batch 16 --critic-width 32 --val-every 150 --val-episodes 2 --bc-weight 2.5 --terminal-penalty -10 --out {d}/ft"
    )) else {
        unreachable!()
    };
    xnav_policy::Policy::load(&xnav_train::td3::run(&t).unwrap()).unwrap();
    let curve = std::fs::read_to_string(dir.path().join("ft/curve.csv")).unwrap();
    assert_eq!(
        curve.lines().count(),
        4,
        "header + start + 2 points: {curve}"
    );

    let Cli::Td3(t) = parse(&format!(
        "td3 --task stones --steps 200 --learning-starts 100 --batch 8 --critic-width 32 --train-every 4 --val-every 200 --val-episodes 1 --out {d}/scratch"
    )) else {
        unreachable!()
    };
    xnav_policy::Policy::load(&xnav_train::td3::run(&t).unwrap()).unwrap();

    let Cli::Select(s) = parse(&format!(
        "select --task trees --candidates {d}/dg/round0.onnx {d}/dg/round1.onnx --episodes 2 --jobs 1 --out {d}/picked.onnx --log {d}/select.jsonl"
    )) else {
        unreachable!()
    };
    xnav_train::select::run(&s).unwrap();
    let log = std::fs::read_to_string(dir.path().join("select.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 3, "{log}");
    xnav_policy::Policy::load(&dir.path().join("picked.onnx")).unwrap();
}
