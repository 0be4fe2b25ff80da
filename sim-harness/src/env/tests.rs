//! The episode rules, reward, metrics and [`Env`] against the paper's setup.

use super::*;
use crate::sim::world::WorldConfig;

#[test]
fn a_bad_state_scale_is_refused_naming_the_field() {
    assert_eq!(EpisodeConfig::default().validate(), Ok(()));
    for bad in [0.0, -1.0, f32::NAN, f32::INFINITY] {
        let mut c = EpisodeConfig::default();
        c.state_scale.v_z_max = bad;
        let e = c.validate().unwrap_err();
        assert!(e.starts_with("episode: state_scale.v_z_max "), "{bad}: {e}");
    }
}

fn inputs() -> RewardInputs {
    RewardInputs {
        goal_dist_prev_m: 50.0,
        goal_dist_m: 49.6,
        obstacle_m: 20.0,
        d_min_m: 1.0,
        act_vz: 0.0,
        act_yaw: 0.0,
        height_error_m: 0.0,
        height_error_max_m: 5.0,
        outcome: None,
    }
}

#[test]
fn reward_progress_and_obstacle_penalty() {
    let c = RewardConfig::default();
    let r = reward(&c, &inputs());
    assert!((r.total - 0.4).abs() < 1e-5 && r.c_obs == 0.0);
    // at d_safe nothing, at d_min full weight, linear between
    let r = reward(
        &c,
        &RewardInputs {
            obstacle_m: 3.0,
            ..inputs()
        },
    );
    assert!((r.c_obs - 0.5).abs() < 1e-6);
    assert!((r.total - (0.4 - 0.25)).abs() < 1e-5);
    let r = reward(
        &c,
        &RewardInputs {
            obstacle_m: 0.5,
            ..inputs()
        },
    );
    assert_eq!(r.c_obs, 1.0);
}

#[test]
fn reward_success_clip_and_terminal_overrides() {
    let c = RewardConfig::default();
    let r = reward(
        &c,
        &RewardInputs {
            outcome: Some(Outcome::Success),
            ..inputs()
        },
    );
    assert_eq!(r.total, 10.0);
    let r = reward(
        &c,
        &RewardInputs {
            goal_dist_m: 40.0,
            ..inputs()
        },
    );
    assert_eq!(r.total, 1.0, "continuous part clipped");
    let r = reward(
        &c,
        &RewardInputs {
            goal_dist_m: 60.0,
            ..inputs()
        },
    );
    assert_eq!(r.total, -1.0);
    let crash = RewardInputs {
        outcome: Some(Outcome::Crash),
        obstacle_m: 0.9,
        ..inputs()
    };
    assert!(
        (reward(&c, &crash).total - (0.4 - 0.5)).abs() < 1e-5,
        "paper: crash = continuous"
    );
    let c2 = RewardConfig {
        crash: Some(-10.0),
        ..Default::default()
    };
    assert_eq!(reward(&c2, &crash).total, -10.0);
}

#[test]
fn reward_action_and_height_terms_and_nan_safety() {
    let c = RewardConfig::default();
    let r = reward(
        &c,
        &RewardInputs {
            act_vz: 1.0,
            act_yaw: -1.0,
            height_error_m: -10.0,
            ..inputs()
        },
    );
    assert_eq!((r.c_act, r.c_pos), (1.0, 1.0));
    assert!((r.total - (0.4 - 0.2)).abs() < 1e-5);
    let r = reward(
        &c,
        &RewardInputs {
            goal_dist_m: f32::NAN,
            obstacle_m: f32::NAN,
            act_vz: f32::NAN,
            ..inputs()
        },
    );
    assert!(r.total.is_finite());
}

#[test]
fn config_validation() {
    assert!(EpisodeConfig::default().validate().is_ok());
    let mut c = EpisodeConfig::default();
    c.actions.pop();
    assert!(c.validate().is_err());
    let c = EpisodeConfig {
        control_hz: 0.0,
        ..Default::default()
    };
    assert!(c.validate().is_err());
    let c = EpisodeConfig {
        max_height_m: 1.0,
        ..Default::default()
    };
    assert!(c.validate().is_err());
    assert!(Env::new(EpisodeConfig::default()).is_ok());
}

#[test]
fn step_before_reset_is_an_error_not_a_panic() {
    let mut env = Env::new(EpisodeConfig::default()).unwrap();
    assert_eq!(env.step([0.0; 3]).unwrap_err(), EnvError::NotReset);
}

#[test]
fn actions_map_through_the_ranges() {
    let env = Env::new(EpisodeConfig::default()).unwrap();
    let p = env.to_physical(&[-1.0, 0.0, 1.0]);
    assert_eq!(p.v_xy, 0.0);
    assert_eq!(p.v_z_up, 0.0);
    assert!((p.yaw_rate - 60f32.to_radians()).abs() < 1e-6);
    let p = env.to_physical(&[5.0, -7.0, 0.0]);
    assert_eq!((p.v_xy, p.v_z_up), (4.0, -1.0));
}

fn hold_config(hold_m: f32, start_m: f32) -> EpisodeConfig {
    let mut a = paper_actions();
    a.remove(1);
    let mut c = EpisodeConfig {
        actions: a,
        hold_height_m: Some(hold_m),
        ..Default::default()
    };
    c.world.kind = WorldKind::Empty;
    c.world.flight_height_m = start_m;
    c
}

#[test]
fn a_two_action_model_flies_with_the_height_held() {
    let mut env = Env::new(hold_config(5.0, 2.0)).unwrap();
    env.reset(3).unwrap();
    // Output 1 is the yaw rate of a 2-action model; slot 2 is ignored.
    let mut last = None;
    for _ in 0..60 {
        let t = env.step([0.0, 0.0, f32::NAN]).unwrap();
        assert!(!t.info.action_rejected, "the unused slot is not checked");
        last = Some(t);
    }
    let t = last.unwrap();
    let h = env.sim().unwrap().state().height();
    assert!((h - 5.0).abs() < 0.3, "held height {h}");
    // Climbing at most at the hold's clamp: 3 m take at least 3 s.
    assert!(t.info.command[1].abs() <= HOLD_VZ_MAX + 1e-6);
    assert_eq!(t.info.command[2], 0.0, "yaw 0 = the middle of +-60 deg/s");
    // A 2-action model's hold height without its action layout is refused, and back.
    let mut bad = hold_config(5.0, 2.0);
    bad.hold_height_m = None;
    assert!(Env::new(bad).err().unwrap().contains("hold_height_m"));
    let bad = EpisodeConfig {
        hold_height_m: Some(5.0),
        ..Default::default()
    };
    assert!(Env::new(bad).err().unwrap().contains("hold_height_m"));
}

#[test]
fn a_height_hold_model_meta_moves_start_and_goal_to_its_height() {
    let mut meta = ModelMeta::assumed_for_plain(ActionSet::HeightHold);
    meta.hold_height_m = Some(5.0);
    let c = EpisodeConfig::default().with_model_meta(&meta);
    assert_eq!(c.world.flight_height_m, 5.0);
    assert_eq!(c.action_set(), ActionSet::HeightHold);
}

#[test]
fn depth_ablation_replaces_the_network_input() {
    let mut c = EpisodeConfig {
        depth_ablation: Some(DepthAblation::Zeros),
        ..Default::default()
    };
    let mut env = Env::new(c.clone()).unwrap();
    let o = env.reset(5).unwrap();
    assert!(o.depth.iter().all(|v| *v == 0.0));
    c.depth_ablation = Some(DepthAblation::Reference);
    let mut env = Env::new(c).unwrap();
    let want = env.reference_depth().unwrap();
    let o = env.reset(5).unwrap();
    assert_eq!(&o.depth[..], &want[..]);
    let t = env.step([0.0; 3]).unwrap();
    assert_eq!(&t.obs.depth[..], &want[..]);
    // The nearest depth is still measured on the real frame (metrics, not the input).
    assert!(t.info.depth_min_m.is_finite());
    assert_eq!("zeros".parse::<DepthAblation>(), Ok(DepthAblation::Zeros));
    assert!("blank".parse::<DepthAblation>().is_err());
}

use crate::sim::geom::Obstacle;
use crate::sim::world::{WorldDesc, WorldKind};
use xnav_policy::HOLD_VZ_MAX;

/// An empty world, start heading north, goal where asked, obstacles as given.
fn world(goal: [f32; 3], obstacles: Vec<Obstacle>) -> World {
    let cfg = WorldConfig {
        kind: WorldKind::Empty,
        random_start_yaw: false,
        ..Default::default()
    };
    let d: WorldDesc = World::generate(&cfg, 0).unwrap().desc().clone();
    World::from_desc(WorldDesc {
        goal_ned: goal,
        obstacles,
        ..d
    })
    .unwrap()
}

/// Run `policy` until the episode ends; returns the last transition and the step count.
fn run(env: &mut Env, w: World, mut policy: impl FnMut(&Obs) -> [f32; 3]) -> (Transition, u32) {
    let mut obs = env.reset_with_world(w, 0).unwrap();
    for n in 1..=10_000u32 {
        let t = env.step(policy(&obs)).unwrap();
        if t.terminated || t.truncated {
            return (t, n);
        }
        obs = t.obs;
    }
    panic!("episode never ended");
}

/// Steer by the angle-to-goal feature, full speed when roughly aligned.
fn to_goal(o: &Obs) -> [f32; 3] {
    let xi = (o.state[2] - 0.5) * std::f32::consts::TAU;
    let turn = (xi * 3.0).clamp(-1.0, 1.0);
    let fwd = if xi.abs() < 0.3 { 1.0 } else { -1.0 };
    [fwd, (0.5 - o.state[1]) * 4.0, turn]
}

#[test]
fn flying_to_the_goal_is_a_success_worth_ten() {
    let mut env = Env::new(EpisodeConfig::default()).unwrap();
    // goal behind-right: the vehicle must turn first
    let (t, n) = run(&mut env, world([-40.0, 57.1, -2.0], vec![]), to_goal);
    assert_eq!(t.info.outcome, Some(Outcome::Success));
    assert!(t.terminated && !t.truncated);
    assert_eq!(t.reward, 10.0);
    assert!(t.info.goal_distance_m <= 2.0);
    assert!((150..400).contains(&n), "{n} steps");
    let m = env.metrics();
    assert_eq!(m.outcome, Some(Outcome::Success));
    assert!(m.path_m > 68.0 && m.path_m < 85.0, "{}", m.path_m);
    assert!((m.time_s - n as f32 * 0.1).abs() < 1e-3);
    assert_eq!(m.min_obstacle_m, OBSTACLE_QUERY_M, "no obstacles: capped");
    assert!(
        m.total_reward > 10.0 + 40.0,
        "progress rewards add up: {}",
        m.total_reward
    );
    assert_eq!(env.trajectory().len() as u32, n + 1);
    assert_eq!(env.step([0.0; 3]).unwrap_err(), EnvError::EpisodeOver);
}

#[test]
fn hovering_times_out_at_400_steps() {
    let mut env = Env::new(EpisodeConfig::default()).unwrap();
    let (t, n) = run(&mut env, world([0.0, 70.0, -2.0], vec![]), |_| {
        [-1.0, 0.0, 0.0]
    });
    assert_eq!(n, 400);
    assert_eq!(t.info.outcome, Some(Outcome::Timeout));
    assert!(t.truncated && !t.terminated);
    assert!((t.info.time_s - 40.0).abs() < 1e-4);
    assert_eq!(env.metrics().smoothness, 0.0);
}

#[test]
fn leaving_the_square_or_climbing_too_high_is_out_of_area() {
    let mut env = Env::new(EpisodeConfig::default()).unwrap();
    let (t, _) = run(&mut env, world([0.0, -70.0, -2.0], vec![]), |_| {
        [1.0, 0.0, 0.0]
    });
    assert_eq!(t.info.outcome, Some(Outcome::OutOfArea));
    assert!(env.sim().unwrap().state().pos.x > 100.0);
    let (t, _) = run(&mut env, world([0.0, -70.0, -2.0], vec![]), |_| {
        [-1.0, 1.0, 0.0]
    });
    assert_eq!(t.info.outcome, Some(Outcome::OutOfArea));
    assert!(env.sim().unwrap().state().height() > 12.0);
}

#[test]
fn a_rock_ahead_is_a_crash_with_the_paper_reward() {
    let mut env = Env::new(EpisodeConfig::default()).unwrap();
    let rock = Obstacle::Sphere {
        center: [20.0, 0.0, -2.0],
        radius: 2.0,
    };
    let (t, _) = run(&mut env, world([70.0, 0.0, -2.0], vec![rock]), |_| {
        [1.0, 0.0, 0.0]
    });
    assert_eq!(t.info.outcome, Some(Outcome::Crash));
    assert!(t.terminated);
    assert!(t.info.crash.is_some());
    // paper: the crash step gets the continuous part, here with C_obs = 1
    assert_eq!(t.info.reward.c_obs, 1.0);
    assert!(t.reward > -1.0 && t.reward < 0.0, "{}", t.reward);
    assert!(env.metrics().min_obstacle_m < 1.0);
    // the camera saw it coming: near pixels in the centre of the last input
    assert!(
        t.obs.depth[40 * 100 + 50] > 0.85,
        "{}",
        t.obs.depth[40 * 100 + 50]
    );
}

#[test]
fn nan_actions_are_ignored_not_fatal() {
    let mut env = Env::new(EpisodeConfig::default()).unwrap();
    env.reset_with_world(world([0.0, 70.0, -2.0], vec![]), 0)
        .unwrap();
    let t = env.step([1.0, 0.0, 0.0]).unwrap();
    assert!(!t.info.action_rejected);
    let t = env.step([f32::NAN, 0.0, f32::INFINITY]).unwrap();
    assert!(t.info.action_rejected);
    assert_eq!(t.info.command, [4.0, 0.0, 0.0], "previous command kept");
    assert!(t.reward.is_finite() && t.obs.state.iter().all(|v| v.is_finite()));
    assert_eq!(
        env.sim().unwrap().vehicle().rejected(),
        0,
        "never reached the vehicle"
    );
}

#[test]
fn observation_is_the_firmware_preprocessing_of_the_frame() {
    let mut env = Env::new(EpisodeConfig::default()).unwrap();
    let obs = env.reset(5).unwrap();
    let mut again = Box::new([0.0f32; DEPTH_LEN]);
    let f = env.camera().depth_frame();
    xnav_policy::preprocess::depth_to_input(&f, 10.0, &mut again).unwrap();
    assert_eq!(obs.depth, again);
    let sim = env.sim().unwrap();
    let st = xnav_policy::state_features(
        &sim.state().telemetry(),
        sim.world().goal().to_array(),
        &paper_state_scale(),
    );
    assert_eq!(obs.state, st);
    // at the start: 70 m away (d_xy feature 1), at goal height (0.5), at rest
    assert!((obs.state[0] - 1.0).abs() < 1e-6 && (obs.state[1] - 0.5).abs() < 1e-6);
    assert!((obs.state[3]).abs() < 1e-6 && (obs.state[4] - 0.5).abs() < 1e-6);
}

#[test]
fn reference_depth_is_the_view_over_empty_ground_at_flight_height() {
    let mut env = Env::new(EpisodeConfig::default()).unwrap();
    let r = env.reference_depth().unwrap();
    let obs = env
        .reset_with_world(world([0.0, 70.0, -2.0], vec![]), 0)
        .unwrap();
    let worst = r
        .iter()
        .zip(obs.depth.iter())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(worst < 1e-3, "{worst}");
    // sky above the horizon, ground below, nearer (larger) towards the bottom
    assert!(r[..40 * 100].iter().all(|&v| v == 0.0));
    assert!(r[79 * 100 + 50] > r[60 * 100 + 50] && r[60 * 100 + 50] > 0.0);
}
