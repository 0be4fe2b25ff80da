//! Report tests on logs recorded from a small closed-loop simulation: the real policy
//! engine (the shipped random-weight test model) flies a point vehicle through a world of
//! spheres, seeing it through a ray-cast depth camera, and every tick is recorded with the
//! recorder exactly as the daemon records it.

use std::path::{Path, PathBuf};

use xnav_policy::{
    state_features, Explanation, Policy, Telemetry, CAM_LEN, CNN_FEATURES, DEPTH_H, DEPTH_LEN,
    DEPTH_W, STATE_LEN,
};
use xnav_proto::record::{EpisodeRecord, EventRecord, LogMeta, Record, TickRecord};
use xnav_proto::recorder::{Writer, WriterOptions};

use super::*;

fn model_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/test-actor.onnx")
}

/// Sphere obstacles `(north, east, down, radius)`.
const SPHERES: [(f32, f32, f32, f32); 4] = [
    (9.0, 1.0, -1.0, 2.0),
    (16.0, 7.0, -1.5, 2.5),
    (22.0, -3.0, -1.0, 1.5),
    (5.0, -6.0, -0.5, 1.2),
];

/// The world in sim-harness's `WorldDesc` JSON shape.
fn world_json(goal: [f32; 3]) -> serde_json::Value {
    let mut obs: Vec<serde_json::Value> = SPHERES
        .iter()
        .map(|&(n, e, d, r)| serde_json::json!({"shape": "sphere", "center": [n, e, d], "radius": r}))
        .collect();
    obs.push(serde_json::json!({"shape": "cylinder", "center_ne": [12.0, -8.0], "radius": 0.4, "z_top": -6.0, "z_bottom": 0.0}));
    obs.push(serde_json::json!({"shape": "box", "center": [26.0, 4.0, -1.0], "half_extents": [1.0, 2.0, 1.0], "rotation": [0.0, 0.0, 0.3826834, 0.9238795]}));
    serde_json::json!({
        "seed": 7, "config": {"kind": "stones"}, "start_ned": [0.0, 0.0, -2.0], "start_yaw": 0.0,
        "goal_ned": goal, "ground_half_m": 110.0, "obstacles": obs
    })
}

/// Ray-cast the 80x100 network input from `pos` with heading `yaw` (87 x 58 deg, 10 m).
fn render_depth(pos: [f32; 3], yaw: f32) -> Box<[f32; DEPTH_LEN]> {
    let (hf, vf) = (87f32.to_radians(), 58f32.to_radians());
    let (cy, sy) = (yaw.cos(), yaw.sin());
    let mut img = Box::new([0.0f32; DEPTH_LEN]);
    for r in 0..DEPTH_H {
        for c in 0..DEPTH_W {
            let right = ((c as f32 + 0.5) / DEPTH_W as f32 - 0.5) * 2.0 * (hf / 2.0).tan();
            let down = ((r as f32 + 0.5) / DEPTH_H as f32 - 0.5) * 2.0 * (vf / 2.0).tan();
            // Ray with unit forward component: the hit parameter is the planar depth.
            let d = [cy - right * sy, sy + right * cy, down];
            let mut best = f32::INFINITY;
            if d[2] > 1e-6 {
                best = -pos[2] / d[2];
            }
            for &(n, e, z, rad) in &SPHERES {
                let o = [pos[0] - n, pos[1] - e, pos[2] - z];
                let a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                let b = 2.0 * (o[0] * d[0] + o[1] * d[1] + o[2] * d[2]);
                let cc = o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - rad * rad;
                let disc = b * b - 4.0 * a * cc;
                if disc >= 0.0 {
                    let t = (-b - disc.sqrt()) / (2.0 * a);
                    if t > 0.0 && t < best {
                        best = t;
                    }
                }
            }
            img[r * DEPTH_W + c] = if best.is_finite() && best > 0.0 {
                1.0 - best.min(10.0) / 10.0
            } else {
                0.0
            };
        }
    }
    img
}

/// Fly `episodes` episodes of `ticks` ticks at 10 Hz and return the records (one Meta
/// first, as the daemon writes them).
fn simulate(ticks: u64, episodes: u32, decimation: u32, with_world: bool) -> Vec<Record> {
    let mut policy = Policy::load(&model_path()).expect("test model loads");
    let meta = policy.meta().clone();
    let goal = [30.0f32, 6.0, -2.0];
    let mut recs = vec![Record::Meta(LogMeta {
        writer: "sim-harness".into(),
        version: "test".into(),
        model_path: model_path().display().to_string(),
        model_meta: serde_json::to_value(&meta).unwrap(),
        rate_hz: 10.0,
        input_decimation: decimation,
        start_unix_us: 1_700_000_000_000_000,
        world: with_world.then(|| world_json(goal)),
        kernels: None,
    })];
    let mut ex = Explanation::new();
    let mut k = 0u64;
    for ep in 0..episodes {
        let mut pos = [0.0f32, 0.0, -2.0];
        let mut yaw = 0.15 * ep as f32;
        let (mut v, mut vz, mut r) = (0.0f32, 0.0f32, 0.0f32);
        let mut path = 0.0f32;
        let mut outcome = "timeout";
        let mut flown = 0u64;
        for i in 0..ticks {
            flown += 1;
            let depth = render_depth(pos, yaw);
            let tel = Telemetry {
                pos_ned: pos,
                vel_ned: [v * yaw.cos(), v * yaw.sin(), -vz],
                yaw,
                yaw_rate: r,
            };
            let state: [f32; STATE_LEN] = state_features(&tel, goal, &meta.state_scale);
            policy.explain(&depth, &state, &mut ex);
            let phys = policy.to_physical(&ex.action);
            let near = depth.iter().copied().fold(0.0f32, f32::max);
            let safety = if i % 37 == 20 {
                "depth_stale"
            } else {
                "nominal"
            };
            let cmd = if safety == "nominal" {
                [phys[0], -phys[1], phys[2]]
            } else {
                [0.0, 0.0, 0.0]
            };
            recs.push(Record::Tick(Box::new(TickRecord {
                tick: k,
                t_us: k * 100_000,
                episode: ep,
                frame_id: k as u32,
                frame_age_ms: 8.0,
                telemetry_age_ms: 3.0,
                autopilot_time_boot_ms: None,
                pos_ned: pos,
                vel_ned: tel.vel_ned,
                yaw,
                goal_ned: goal,
                state,
                depth_min_m: if near > 0.0 {
                    (1.0 - near) * 10.0
                } else {
                    f32::INFINITY
                },
                depth_mean: depth.iter().sum::<f32>() / DEPTH_LEN as f32,
                depth_input: (decimation > 0 && i % decimation as u64 == 0).then(|| depth.to_vec()),
                action: ex.actions().to_vec(),
                reference_action: ex.reference_action[..ex.set.len()].to_vec(),
                head_features: ex.head_features.to_vec(),
                head_shap: ex.head_shap.iter().map(|r| r.to_vec()).collect(),
                shap_cam: ex.shap_cam.iter().map(|c| c.to_vec()).collect(),
                text: ex.text.to_string(),
                command: cmd,
                sent: true,
                safety: safety.into(),
                mode: "navigate".into(),
                tick_us: 900,
                overrun: false,
                exact_head_shapley: None,
                exact_of_tick: None,
                policy_text: None,
                override_text: None,
            })));
            let crashed = SPHERES.iter().any(|&(n, e, z, rad)| {
                let d = [pos[0] - n, pos[1] - e, pos[2] - z];
                (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() < rad + 0.5
            }) || pos[2] > -0.3;
            let dist_goal = ((goal[0] - pos[0]).powi(2) + (goal[1] - pos[1]).powi(2)).sqrt();
            if crashed || dist_goal < 2.0 {
                outcome = if crashed { "crash" } else { "success" };
                k += 1;
                break;
            }
            // Point-mass kinematics, 10 Hz.
            let dt = 0.1;
            v = cmd[0];
            vz = -cmd[1];
            r = cmd[2];
            yaw += r * dt;
            pos[0] += v * yaw.cos() * dt;
            pos[1] += v * yaw.sin() * dt;
            pos[2] -= vz * dt;
            path += v * dt;
            k += 1;
        }
        recs.push(Record::Event(EventRecord {
            t_us: k * 100_000,
            name: "episode_end".into(),
            detail: format!("episode {ep} <{outcome}>"),
        }));
        recs.push(Record::Episode(EpisodeRecord {
            episode: ep,
            seed: 7 + ep as u64,
            outcome: outcome.into(),
            time_s: flown as f32 * 0.1,
            path_m: path,
            min_obstacle_m: 1.7,
            smoothness: 0.05,
        }));
    }
    recs
}

fn write_log(dir: &Path, recs: &[Record]) -> PathBuf {
    let logdir = dir.join("log");
    let opts = WriterOptions {
        max_file_bytes: 256 * 1024,
        sync_interval: None,
    };
    let mut w = Writer::create(&logdir, "flight", opts).unwrap();
    for r in recs {
        w.write(r).unwrap();
    }
    w.finish().unwrap();
    logdir
}

fn args(log: &Path, out: &Path) -> Args {
    Args {
        log: log.to_path_buf(),
        out: out.to_path_buf(),
        tick: None,
        episode: None,
        model: None,
        progress: false,
    }
}

#[test]
fn progress_counts_ticks_read_and_figures_written() {
    assert!(progress_wanted(true, false));
    assert!(progress_wanted(false, true));
    assert!(!progress_wanted(false, false));
    let dir = tempfile::tempdir().unwrap();
    let recs = simulate(30, 1, 2, true);
    let log = write_log(dir.path(), &recs);
    let mut p = Progress::capture();
    let s = render_with(&args(&log, &dir.path().join("r")), &mut p).unwrap();
    let lines = p.lines();
    assert!(
        lines[0].ends_with("1 ticks read"),
        "the first tick is shown at once: {lines:?}"
    );
    let loaded = format!("{} ticks read from ", s.ticks);
    assert!(lines.iter().any(|l| l.contains(&loaded)), "{lines:?}");
    let figs: Vec<&String> = lines.iter().filter(|l| l.contains("figures (")).collect();
    assert_eq!(figs.len(), FIGURES, "{lines:?}");
    assert!(figs[0].contains("1/7 figures (tick written)"), "{figs:?}");
    assert!(figs[6].contains("7/7 figures (trajectory"), "{figs:?}");
    assert_eq!(s.figures.len(), FIGURES);
}

/// Decode a PNG and return (width, height, variance of the luma): a blank image has ~0.
fn png_stats(path: &Path) -> (u32, u32, f64) {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{} does not decode: {e}", path.display()))
        .to_luma8();
    let n = img.pixels().len() as f64;
    let mean = img.pixels().map(|p| p.0[0] as f64).sum::<f64>() / n;
    let var = img
        .pixels()
        .map(|p| (p.0[0] as f64 - mean).powi(2))
        .sum::<f64>()
        / n;
    (img.width(), img.height(), var)
}

#[test]
fn report_from_a_recorded_flight_has_every_figure_decodable_and_not_blank() {
    let dir = tempfile::tempdir().unwrap();
    let recs = simulate(60, 2, 2, true);
    let log = write_log(dir.path(), &recs);
    assert!(
        xnav_proto::recorder::log_files(&log).unwrap().len() > 1,
        "the test log should span rotated files"
    );
    let out = dir.path().join("report");
    let s = render(&args(&log, &out)).unwrap();
    assert_eq!(s.ticks, ticks_of(&recs).len());
    assert_eq!(s.episodes, 2);
    assert!(!s.truncated);
    let html = std::fs::read_to_string(&s.index).unwrap();
    let mut drawn = 0;
    for f in &s.figures {
        match &f.file {
            Some(file) => {
                let p = out.join(file);
                let (w, h, var) = png_stats(&p);
                assert!(w >= 600 && h >= 500, "{file}: {w}x{h}");
                assert!(var > 200.0, "{file} looks blank (luma variance {var:.1})");
                assert!(
                    html.contains(&format!("src=\"{file}\"")),
                    "page lacks {file}"
                );
                drawn += 1;
            }
            None => panic!("{} not drawn: {:?}", f.id, f.skipped),
        }
    }
    assert!(drawn >= 7, "{drawn} figures drawn");
    for id in [
        "tick",
        "activations",
        "strip",
        "traces",
        "summary",
        "dependence",
        "trajectory",
    ] {
        assert!(
            s.figures.iter().any(|f| f.id == id && f.file.is_some()),
            "{id}"
        );
    }
    // The chosen tick: largest image attribution among ticks with a depth image, clear
    // of obstacles.
    let tick = s.tick;
    let chosen = ticks_of(&recs)
        .into_iter()
        .filter(|t| t.depth_input.is_some() && t.episode == s.episode && t.depth_min_m >= 1.0)
        .max_by(|a, b| data::image_attribution(a).total_cmp(&data::image_attribution(b)))
        .unwrap();
    assert_eq!(tick, chosen.tick);
    assert!(html.contains(&html::esc(&chosen.text)) || html.contains(&format!("Tick {tick}")));
    let Some(Record::Episode(e0)) = recs.iter().find(|r| matches!(r, Record::Episode(_))) else {
        panic!("no episode record")
    };
    assert!(
        html.contains(&format!("<td>{}</td>", e0.outcome)),
        "episode table"
    );
}

fn ticks_of(recs: &[Record]) -> Vec<&TickRecord> {
    recs.iter()
        .filter_map(|r| match r {
            Record::Tick(t) => Some(&**t),
            _ => None,
        })
        .collect()
}

#[test]
fn tick_and_episode_choice_and_their_errors() {
    let dir = tempfile::tempdir().unwrap();
    let recs = simulate(12, 2, 3, false);
    let ticks = ticks_of(&recs);
    let log = write_log(dir.path(), &recs);
    let out = dir.path().join("r");
    let mut a = args(&log, &out);
    // A tick of episode 1 without a depth image (decimation 3): the nearest one is shown.
    let t1 = ticks
        .iter()
        .find(|t| t.episode == 1 && t.depth_input.is_none())
        .expect("episode 1 has a tick without depth");
    a.tick = Some(t1.tick);
    let s = render(&a).unwrap();
    assert_eq!((s.tick, s.episode), (t1.tick, 1));
    let html = std::fs::read_to_string(&s.index).unwrap();
    assert!(
        html.contains("no world description"),
        "trajectory without world is explained"
    );
    assert!(html.contains(&format!("tick {} as asked", t1.tick)));
    a.tick = Some(999);
    let e = render(&a).unwrap_err().to_string();
    let last = ticks.last().unwrap().tick;
    assert!(
        e.contains("tick 999 is not in the log") && e.contains(&format!("0..={last}")),
        "{e}"
    );
    a.tick = None;
    a.episode = Some(5);
    let e = render(&a).unwrap_err().to_string();
    assert!(
        e.contains("episode 5 is not in the log") && e.contains("0, 1"),
        "{e}"
    );
    a.episode = Some(1);
    a.tick = Some(ticks[0].tick);
    let e = render(&a).unwrap_err().to_string();
    assert!(e.contains("of episode 1"), "{e}");
}

#[test]
fn bad_logs_give_clear_errors_or_a_partial_report() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    // Missing.
    let e = render(&args(&dir.path().join("nope.xnlog"), &out)).unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("nope.xnlog") && msg.contains("cannot read flight log"),
        "{msg}"
    );
    // Not a log.
    let junk = dir.path().join("junk.xnlog");
    std::fs::write(&junk, b"hello, I am not a flight log at all").unwrap();
    let msg = format!("{:#}", render(&args(&junk, &out)).unwrap_err());
    assert!(msg.contains("not an xnav flight log"), "{msg}");
    // Empty: only a Meta, no tick.
    let recs = simulate(3, 1, 1, true);
    let empty = write_log(&dir.path().join("e"), &recs[..1]);
    let msg = format!("{:#}", render(&args(&empty, &out)).unwrap_err());
    assert!(msg.contains("no drawable tick"), "{msg}");
    // Zero-byte file: a torn header.
    let zero = dir.path().join("zero.xnlog");
    std::fs::write(&zero, b"").unwrap();
    let msg = format!("{:#}", render(&args(&zero, &out)).unwrap_err());
    assert!(
        msg.contains("no drawable tick") && msg.contains("ends early"),
        "{msg}"
    );
    // Truncated in the middle of a record: a partial report that says so.
    let recs = simulate(20, 1, 2, true);
    let n_ticks = ticks_of(&recs).len();
    let one = write_log(&dir.path().join("t"), &recs);
    let file = xnav_proto::recorder::log_files(&one).unwrap()[0].clone();
    let len = std::fs::metadata(&file).unwrap().len();
    let f = std::fs::OpenOptions::new().write(true).open(&file).unwrap();
    f.set_len(len * 2 / 3).unwrap();
    let s = render(&args(&file, &out)).unwrap();
    assert!(s.truncated);
    assert!(s.ticks > 0 && s.ticks < n_ticks, "{} of {n_ticks}", s.ticks);
    let html = std::fs::read_to_string(&s.index).unwrap();
    assert!(html.contains("This log is incomplete"));
    assert!(html.contains("ends inside a record"));
    // Malformed tick shapes are left out and reported, not drawn from.
    let mut recs = simulate(6, 1, 1, false);
    if let Record::Tick(t) = &mut recs[2] {
        t.shap_cam[1].truncate(10);
    }
    let m = write_log(&dir.path().join("m"), &recs);
    let s = render(&args(&m, &out)).unwrap();
    assert_eq!(s.ticks, ticks_of(&recs).len() - 1);
    let html = std::fs::read_to_string(&s.index).unwrap();
    assert!(
        html.contains("1 tick(s) left out"),
        "malformed tick reported"
    );
}

#[test]
fn logs_without_depth_images_or_meta_still_draw() {
    let dir = tempfile::tempdir().unwrap();
    let mut recs = simulate(15, 1, 0, false);
    recs.remove(0); // no Meta at all
    let log = write_log(dir.path(), &recs);
    let out = dir.path().join("r");
    let s = render(&args(&log, &out)).unwrap();
    let html = std::fs::read_to_string(&s.index).unwrap();
    assert!(html.contains("paper&#39;s defaults") || html.contains("paper's defaults"));
    let act = s.figures.iter().find(|f| f.id == "activations").unwrap();
    assert!(act.file.is_none());
    assert!(
        act.skipped.as_deref().unwrap().contains("no model"),
        "{act:?}"
    );
    for id in [
        "tick",
        "strip",
        "traces",
        "summary",
        "dependence",
        "trajectory",
    ] {
        let f = s.figures.iter().find(|f| f.id == id).unwrap();
        let file = f
            .file
            .as_ref()
            .unwrap_or_else(|| panic!("{id}: {:?}", f.skipped));
        assert!(png_stats(&out.join(file)).2 > 100.0, "{id}");
    }
}

#[test]
fn activation_figure_draws_eight_maps() {
    let dir = tempfile::tempdir().unwrap();
    draw::init_font().unwrap();
    let recs = simulate(1, 1, 1, false);
    let Record::Tick(t) = &recs[1] else { panic!() };
    let mut maps = [[0.0f32; CAM_LEN]; CNN_FEATURES];
    for (k, m) in maps.iter_mut().enumerate() {
        for (i, v) in m.iter_mut().enumerate() {
            *v = (((i % 25) as f32 * 0.3 + k as f32).sin()).max(0.0);
        }
    }
    // XNAV_REPORT_TEST_OUT=DIR keeps the picture for a look.
    let keep = std::env::var_os("XNAV_REPORT_TEST_OUT").map(PathBuf::from);
    let p = keep
        .unwrap_or_else(|| dir.path().to_path_buf())
        .join("act.png");
    let d = default_actions_for_test();
    local::activation_figure(&p, t, &maps, &d).unwrap();
    assert!(png_stats(&p).2 > 200.0);
}

fn default_actions_for_test() -> [data::ActionInfo; 3] {
    let a = |n: &str, u: &str, lo, hi| data::ActionInfo {
        name: n.into(),
        unit: u.into(),
        low: lo,
        high: hi,
    };
    [
        a("v_xy", "m/s", 0.0, 4.0),
        a("v_z", "m/s", -1.0, 1.0),
        a(
            "yaw_rate",
            "rad/s",
            -std::f32::consts::FRAC_PI_3,
            std::f32::consts::FRAC_PI_3,
        ),
    ]
}

#[test]
fn dominant_reason_pools_cnn_features() {
    let mut t = TickRecord {
        head_shap: vec![vec![0.0; 14]; 3],
        ..TickRecord::default()
    };
    // Each CNN feature small, together larger than xi.
    for a in 0..3 {
        for k in 0..8 {
            t.head_shap[a][k] = 0.01;
        }
    }
    t.head_shap[2][10] = 0.3; // xi
    assert_eq!(trajectory::dominant_reason(&t), 3);
    t.head_shap[2][10] = 0.1;
    assert_eq!(trajectory::dominant_reason(&t), 0);
    t.head_shap[0][9] = f32::NAN;
    assert_eq!(trajectory::dominant_reason(&t), 0);
}

/// Writes the README's example figures (not a check; run by hand):
/// `cargo test -p xnav --release report::tests::write_docs_example -- --ignored`.
#[test]
#[ignore]
fn write_docs_example() {
    let recs = simulate(120, 3, 2, true);
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../target/report-example");
    let _ = std::fs::remove_dir_all(&dir);
    let log = write_log(&dir, &recs);
    let s = render(&args(&log, &dir.join("report"))).unwrap();
    println!("{}", serde_json::to_string_pretty(&s).unwrap());
}
