//! The command-line contracts: `eval` prints one JSON summary last on stdout (with
//! progress on stderr), writes plots and a readable flight log when asked; `bench`
//! prints one JSON line; bad flags fail with a message, not a panic.

use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_sim-harness"))
}

fn model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/test-actor.onnx")
}

fn last_json(stdout: &[u8]) -> serde_json::Value {
    let s = String::from_utf8_lossy(stdout);
    let line = s
        .lines()
        .last()
        .unwrap_or_else(|| panic!("no stdout: {s:?}"));
    serde_json::from_str(line).unwrap_or_else(|e| panic!("last line is not JSON ({e}): {line}"))
}

#[test]
fn eval_summary_plot_and_record() {
    let dir = tempfile::tempdir().unwrap();
    let plots = dir.path().join("plots");
    let log = dir.path().join("log");
    let out = bin()
        .args([
            "eval",
            "--episodes",
            "2",
            "--seed",
            "5",
            "--world",
            "trees",
            "--model",
        ])
        .arg(model())
        .arg("--plot")
        .arg(&plots)
        .arg("--record")
        .arg(&log)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "eval failed: {stderr}");
    assert!(
        stderr.contains("[eval] 2/2 seed 6"),
        "progress on stderr: {stderr}"
    );
    // Not a terminal: plain lines, no bar and no control characters.
    assert!(
        !stderr.contains(['\r', '\x1b']) && !stderr.contains("ETA"),
        "plain progress lines off a terminal: {stderr:?}"
    );
    let j = last_json(&out.stdout);
    let n = |k: &str| {
        j[k].as_f64()
            .unwrap_or_else(|| panic!("{k} missing in {j}"))
    };
    assert_eq!(n("episodes"), 2.0);
    assert_eq!(
        n("success") + n("crash") + n("timeout") + n("out_of_area"),
        2.0
    );
    assert_eq!(n("success_rate"), n("success") / 2.0);
    assert_eq!(n("crash_rate"), n("crash") / 2.0);
    for k in [
        "mean_time_s",
        "mean_path_m",
        "min_obstacle_m",
        "steps_per_s",
    ] {
        assert!(n(k) >= 0.0 && n(k).is_finite(), "{k} = {}", n(k));
    }
    assert!(n("steps_per_s") > 0.0);
    let pngs: Vec<_> = std::fs::read_dir(&plots).unwrap().collect();
    assert_eq!(pngs.len(), 2);

    let read = xnav_proto::recorder::read_log(&log).unwrap();
    assert!(!read.truncated);
    use xnav_proto::record::Record;
    let metas = read
        .records
        .iter()
        .filter(|r| matches!(r, Record::Meta(_)))
        .count();
    let episodes: Vec<_> = read
        .records
        .iter()
        .filter_map(|r| match r {
            Record::Episode(e) => Some(e.clone()),
            _ => None,
        })
        .collect();
    let ticks: Vec<_> = read
        .records
        .iter()
        .filter_map(|r| match r {
            Record::Tick(t) => Some(t.clone()),
            _ => None,
        })
        .collect();
    assert_eq!(metas, 2, "one Meta (with its world) per episode");
    assert_eq!(episodes.len(), 2);
    assert_eq!(episodes[1].seed, 6);
    assert!(!ticks.is_empty());
    assert!(ticks
        .iter()
        .all(|t| t.depth_input.as_ref().is_some_and(|d| d.len() == 8000)));
    if let Some(Record::Meta(m)) = read.records.first() {
        let w = m.world.as_ref().expect("world in Meta");
        assert_eq!(w["seed"], 5);
        assert!(w["obstacles"].as_array().is_some_and(|o| !o.is_empty()));
    } else {
        panic!("first record is not Meta");
    }
}

#[test]
fn eval_is_reproducible() {
    let run = || {
        let out = bin()
            .args(["eval", "--episodes", "1", "--seed", "11", "--model"])
            .arg(model())
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let mut j = last_json(&out.stdout);
        j.as_object_mut().unwrap().remove("steps_per_s");
        j
    };
    assert_eq!(run(), run());
}

#[test]
fn bad_input_fails_cleanly() {
    for args in [
        vec!["eval", "--episodes", "0"],
        vec!["eval", "--world", "moon"],
        vec!["eval", "--episodes", "1", "--model", "/nonexistent.onnx"],
        vec!["eval", "--episodes", "1", "--density", "NaN"],
        vec!["eval", "--episodes", "1", "--ceiling", "-3"],
        vec!["eval", "--episodes", "1", "--ceiling", "1.5"],
        vec!["eval", "--episodes", "1", "--depth-ablation", "blank"],
        vec!["bench", "--seconds", "-1"],
    ] {
        let out = bin().args(&args).output().unwrap();
        assert!(!out.status.success(), "{args:?} should fail");
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(!e.contains("panicked"), "{args:?} panicked: {e}");
        assert!(!e.trim().is_empty(), "{args:?}: no message");
    }
}

#[test]
fn bench_prints_one_json_line() {
    let out = bin().args(["bench", "--seconds", "0.2"]).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = String::from_utf8_lossy(&out.stdout);
    assert_eq!(s.lines().count(), 1, "{s}");
    let j = last_json(&out.stdout);
    for k in [
        "physics_steps_per_s",
        "depth_fps_80x100",
        "depth_fps_212x120",
        "rays_per_s",
    ] {
        assert!(j[k].as_f64().is_some_and(|v| v > 0.0), "{k} in {j}");
    }
}

#[test]
fn eval_flies_a_two_action_model_with_height_hold_ceiling_and_depth_ablation() {
    let m2 = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/test-actor-2a.onnx");
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("log");
    let out = bin()
        .args(["eval", "--episodes", "2", "--seed", "9", "--world", "trees"])
        .args(["--ceiling", "8", "--depth-ablation", "zeros", "--model"])
        .arg(&m2)
        .arg("--record")
        .arg(&log)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let j = last_json(&out.stdout);
    assert_eq!(j["episodes"], 2);
    for k in ["near_ticks", "near_cnn_led_ticks", "near_cnn_led_share"] {
        assert!(j[k].is_number(), "{k} in {j}");
    }
    // The log holds 2-action ticks at the held height's world, zeroed depth inputs.
    let records = xnav_proto::recorder::read_log(&log).unwrap().records;
    let mut ticks = 0;
    for r in records {
        if let xnav_proto::record::Record::Tick(t) = r {
            ticks += 1;
            assert_eq!(t.action.len(), 2);
            assert_eq!(t.head_shap.len(), 2);
            assert!(t.depth_input.as_ref().unwrap().iter().all(|v| *v == 0.0));
            // Start and goal at the 5 m hold height.
            assert_eq!(t.goal_ned[2], -5.0);
        }
    }
    assert!(ticks > 0);
}

/// On a terminal, stderr gets a bar with the time left (the episode lines above it), and
/// stdout still holds exactly the one JSON summary line.
#[test]
fn eval_draws_a_bar_with_eta_on_a_terminal() {
    use std::io::Read as _;
    let pty = nix::pty::openpty(None, None).expect("openpty");
    let mut master = std::fs::File::from(pty.master);
    let reader = std::thread::spawn(move || {
        let mut all = Vec::new();
        let mut buf = [0u8; 4096];
        // EIO once the child (the only holder of the slave) has gone.
        while let Ok(n) = master.read(&mut buf) {
            if n == 0 {
                break;
            }
            all.extend_from_slice(&buf[..n]);
        }
        String::from_utf8_lossy(&all).into_owned()
    });
    let mut cmd = bin();
    cmd.args([
        "eval",
        "--episodes",
        "2",
        "--seed",
        "5",
        "--density",
        "0",
        "--model",
    ])
    .arg(model())
    .stderr(std::process::Stdio::from(std::fs::File::from(pty.slave)))
    .stdout(std::process::Stdio::piped());
    let out = cmd.output().unwrap();
    drop(cmd);
    let tty = reader.join().unwrap();
    assert!(out.status.success(), "{tty}");
    assert!(
        tty.contains("[eval] 2/2 seed 6"),
        "episode lines on the terminal: {tty:?}"
    );
    assert!(
        tty.contains("ETA") && tty.contains("episodes"),
        "a bar: {tty:?}"
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(stdout.lines().count(), 1, "stdout: {stdout:?}");
    assert_eq!(last_json(&out.stdout)["episodes"], 2);
}

#[test]
fn fly_takes_the_flight_height_from_the_model() {
    // External-pose mode: `--print-goal` gives the start the SITL vehicle takes off to.
    let dir = tempfile::tempdir().unwrap();
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let goal_z = |model: Option<&str>| -> (f64, f64) {
        let cfg = dir.path().join("fly.toml");
        let model = model.map_or(String::new(), |m| {
            format!("model = \"{}\"\n", models.join(m).display())
        });
        std::fs::write(
            &cfg,
            format!("{model}[world]\nkind = \"trees\"\n\n[external]\n\n[xnavd]\nmode = \"none\"\n"),
        )
        .unwrap();
        let out = bin()
            .args(["fly", "--print-goal", "--config"])
            .arg(&cfg)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let g = last_json(&out.stdout);
        (
            g["start_local_ned"][2].as_f64().unwrap(),
            g["ned"][2].as_f64().unwrap(),
        )
    };
    // The world's default height; the 3-action model flies its own height.
    assert_eq!(goal_z(None), (-2.0, -2.0));
    assert_eq!(goal_z(Some("xnav-actor.onnx")), (-2.0, -2.0));
    // The 2-action trees model holds 5 m: start and goal at 5 m.
    assert_eq!(goal_z(Some("xnav-trees.onnx")), (-5.0, -5.0));
    // A model that does not load is a clear error.
    std::fs::write(
        dir.path().join("fly.toml"),
        "model = \"missing.onnx\"\n[external]\n\n[xnavd]\nmode = \"none\"\n",
    )
    .unwrap();
    let out = bin()
        .args(["fly", "--print-goal", "--config"])
        .arg(dir.path().join("fly.toml"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.onnx"));
}
