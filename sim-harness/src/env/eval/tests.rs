use super::*;

fn m(o: Outcome, t: f32, p: f32, d: f32) -> EpisodeMetrics {
    EpisodeMetrics {
        seed: 0,
        outcome: Some(o),
        steps: 10,
        time_s: t,
        path_m: p,
        min_obstacle_m: d,
        smoothness: 0.0,
        total_reward: 0.0,
        final_goal_distance_m: 0.0,
        crash: None,
    }
}

#[test]
fn summary_counts_rates_and_key_order() {
    let s = Summary::of(
        &[
            m(Outcome::Success, 20.0, 70.0, 3.0),
            m(Outcome::Crash, 10.0, 30.0, 0.9),
            m(Outcome::Timeout, 40.0, 20.0, 8.0),
            m(Outcome::OutOfArea, 30.0, 110.0, 50.0),
        ],
        400,
        2.0,
    );
    assert_eq!(
        (s.episodes, s.success, s.crash, s.timeout, s.out_of_area),
        (4, 1, 1, 1, 1)
    );
    assert_eq!((s.success_rate, s.crash_rate), (0.25, 0.25));
    assert_eq!(s.mean_time_s, 25.0);
    assert_eq!(s.mean_path_m, 57.5);
    assert!((s.min_obstacle_m - 0.9).abs() < 1e-6);
    assert_eq!(s.steps_per_s, 200.0);
    let j = serde_json::to_string(&s).unwrap();
    let keys = [
        "episodes",
        "success",
        "crash",
        "timeout",
        "out_of_area",
        "success_rate",
        "crash_rate",
        "mean_time_s",
        "mean_path_m",
        "min_obstacle_m",
        "steps_per_s",
    ];
    let mut at = 0;
    for k in keys {
        let p = j[at..]
            .find(&format!("\"{k}\":"))
            .unwrap_or_else(|| panic!("{k} in {j}"));
        at += p;
    }
}

#[test]
fn zero_episodes_and_missing_model_are_errors() {
    let args = EvalArgs {
        episodes: 0,
        seed: 0,
        world: WorldKind::Stones,
        model: None,
        plot: None,
        record: None,
        density: None,
        config: None,
        ceiling: None,
        depth_ablation: None,
        jobs: 1,
    };
    assert!(run(&args).is_err());
    let e = run(&EvalArgs {
        episodes: 1,
        jobs: 0,
        ..args.clone()
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("--jobs 0"), "{e}");
    let args = EvalArgs {
        episodes: 1,
        model: Some(PathBuf::from("/nonexistent/model.onnx")),
        ..args
    };
    let e = run(&args).unwrap_err().to_string();
    assert!(e.contains("/nonexistent/model.onnx"), "{e}");
}

/// The summary with the wall-clock rate zeroed, as JSON.
fn without_rate(mut s: Summary) -> String {
    assert!(s.steps_per_s > 0.0);
    s.steps_per_s = 0.0;
    serde_json::to_string(&s).unwrap()
}

#[test]
fn jobs_2_gives_the_summary_and_log_of_jobs_1() {
    let dir = tempfile::tempdir().unwrap();
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/xnav-actor.onnx");
    let base = EvalArgs {
        episodes: 3,
        seed: 11,
        world: WorldKind::Stones,
        model: Some(model),
        plot: None,
        record: None,
        density: None,
        config: None,
        ceiling: None,
        depth_ablation: None,
        jobs: 1,
    };
    let mut out = Vec::new();
    for jobs in [1, 2] {
        let rec = dir.path().join(format!("jobs{jobs}"));
        let s = evaluate(&EvalArgs {
            jobs,
            record: Some(rec.clone()),
            ..base.clone()
        })
        .unwrap();
        assert_eq!(s.episodes, 3);
        let log = xnav_proto::recorder::read_log(&rec).unwrap();
        let ticks: Vec<(u64, u32, Vec<u32>)> = log
            .records
            .iter()
            .filter_map(|r| match r {
                Record::Tick(t) => Some((
                    t.tick,
                    t.episode,
                    t.action.iter().map(|a| a.to_bits()).collect(),
                )),
                _ => None,
            })
            .collect();
        out.push((without_rate(s), ticks));
    }
    assert_eq!(out[0].0, out[1].0, "summaries differ");
    assert_eq!(out[0].1.len(), out[1].1.len());
    assert!(out[0].1 == out[1].1, "flight logs differ");
    // Ticks numbered through the log, episodes in order.
    for (k, t) in out[1].1.iter().enumerate() {
        assert_eq!(t.0, k as u64);
    }
    assert!(out[1].1.windows(2).all(|w| w[0].1 <= w[1].1));
}

#[test]
fn the_image_share_is_counted_per_action_and_reported_in_one_line() {
    let mut e = Explanation::new();
    // yaw row: the CNN features carry 3 of 4; v_xy row: the state carries 3 of 4
    e.head_shap[0][0] = 1.0;
    e.head_shap[0][xnav_policy::CNN_FEATURES] = -3.0;
    e.head_shap[1][2] = -3.0;
    e.head_shap[1][xnav_policy::CNN_FEATURES + 1] = 1.0;
    assert!((cnn_share_of_action(&e, 0) - 0.25).abs() < 1e-6);
    assert!((cnn_share_of_action(&e, 1) - 0.75).abs() < 1e-6);
    assert_eq!(
        cnn_share_of_action(&e, 2),
        0.0,
        "an empty row is led by nothing"
    );
    let names = ["v_xy".to_string(), "yaw_rate".to_string()];
    assert_eq!(
        near_led_by_action_line(&names, &[1, 3], 4).unwrap(),
        "near ticks led by the image, per action: v_xy 0.250, yaw_rate 0.750"
    );
    assert!(near_led_by_action_line(&names, &[0, 0], 0).is_none());
}
