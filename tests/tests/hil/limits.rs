//! Limits on the daemon's own failsafes: a failsafe hold does not last forever.

use xnav_hil::Flight;

use crate::{assert_holds, models};

/// A failsafe `hold` that streamed zero setpoints forever kept PX4's offboard-loss
/// failsafe from ever acting. Now it lasts `failsafe.hold_limit_s`, then
/// `hold_limit_action = "stop"` hands the vehicle back (`handshake.hand_back`: AUTO.LOITER),
/// as at the goal, and the setpoints end: the autopilot holds position by itself, nobody
/// hovers in OFFBOARD without a commander.
#[test]
fn px4_failsafe_hold_ends_after_its_limit_and_the_autopilot_takes_over() {
    let mut fl = Flight::new("limit_failsafe_hold", models::seeker(), 60.0);
    fl.duration_s = 16.0;
    fl.stop_on_outcome = false;
    fl.xnavd_overrides = "[failsafe]\naction = \"hold\"\naction_after_s = 1.0\nhold_limit_s = 2.0\nhold_limit_action = \"stop\"\n".into();
    let fl = fl.event(r#"{ at = 5.0, kind = "camera_stall", duration_s = 8.0 }"#);
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    let s0 = f.at(5.0);
    // Holding first (stale depth, then the failsafe hold)...
    assert_holds(
        &f,
        "camera stall",
        s0 + 0.2,
        s0 + 2.9,
        &["depth_stale", "failsafe_hold"],
        // No frames: the loop ticks on its 20 Hz fallback deadline (~54 in 2.7 s).
        40,
    );
    assert!(f.ticks().any(|t| t.safety == "failsafe_hold"));
    // ...then the hand-back, 3 s into the stall (1 s + 2 s), zero setpoints until PX4's
    // next 1 Hz heartbeat confirms it, and nothing after it, not even when the camera is
    // back at 13 s.
    let last = f.setpoints.last().expect("setpoints").t;
    assert!(
        (s0 + 2.8..s0 + 4.6).contains(&last),
        "last setpoint {:.2} s into the stall (want ~3.0)",
        last - s0
    );
    assert!(f.events_named("failsafe_stop").next().is_some());
    assert!(f.ticks().any(|t| t.safety == "failsafe_stop"));
    assert!(f.events_named("pilot_override").next().is_none());
    let hold = f
        .modes
        .iter()
        .find(|m| m.t > s0 && m.to == "AUTO.LOITER")
        .unwrap_or_else(|| panic!("no hand-back to AUTO.LOITER: {:?}", f.modes));
    assert_eq!(hold.cause, "command", "{hold:?}");
    assert!(
        (s0 + 2.8..s0 + 3.6).contains(&hold.t),
        "hand-back {:.2} s into the stall",
        hold.t - s0
    );
    // The autopilot stays in its own hold: no failsafe of its own, no mode after ours.
    assert!(
        f.modes
            .iter()
            .all(|m| m.t <= hold.t || m.cause != "command"),
        "{:?}",
        f.modes
    );
    assert!(f.ticks().any(|t| t.mode == "done"));
    f.note(&format!(
        "failsafe hold limit: hand-back to {} {:.2} s into the stall, last setpoint {:.2} s",
        hold.to,
        hold.t - s0,
        last - s0
    ));
}

/// A recorder that cannot start (here: a plain file where its directory must go, as an
/// unwritable or full disk does) used to fail the start (exit 1, nothing flown). Now the
/// daemon flies without a log and says so: an error line in its log, a STATUSTEXT.
#[test]
fn px4_flies_without_a_flight_log_when_the_recorder_cannot_start() {
    let mut fl = Flight::new("limit_no_disk", models::seeker(), 20.0);
    fl.duration_s = 8.0;
    fl.stop_on_outcome = false;
    fl.files = vec![("episode-0.recorder".into(), b"not a directory".to_vec())];
    let f = fl.fly();
    eprintln!("{}", f.describe());
    assert!(f.status.success(), "harness: {}", f.status);
    assert_eq!(f.count("unsafe_setpoints"), 0);
    assert_eq!(f.summary["daemon_exit_codes"], serde_json::json!([0]));
    assert!(
        f.daemon_log.contains("flying WITHOUT a flight log"),
        "no log line saying the recorder is off"
    );
    assert!(f.records.is_empty(), "a flight log was written after all");
    let moving = f.setpoints.iter().filter(|s| !s.is_hold()).count();
    assert!(
        moving > 100,
        "only {moving} moving setpoints: it did not fly"
    );
    assert!(
        f.notes
            .iter()
            .any(|n| n.kind == "companion_text" && n.detail.contains("no flight log")),
        "no STATUSTEXT about the missing flight log"
    );
}

/// A geofence breach: the goal-seeking model flies towards a goal 60 m away through a fence
/// of 6 m radius. At the fence the supervisor holds (zero setpoints, safety state
/// `geofence`), the vehicle stops within its braking distance of the fence, and what follows
/// is the escalation, never a setpoint that flies on outwards. 0 unsafe setpoints.
#[test]
fn px4_geofence_breach_holds_at_the_fence() {
    let mut fl = Flight::new("limit_geofence", models::seeker(), 60.0);
    fl.duration_s = 14.0;
    fl.stop_on_outcome = false;
    fl.xnavd_overrides = "[geofence]\nradius_m = 6.0\n".into();
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    let nav: Vec<_> = f.ticks().filter(|t| t.mode == "navigate").collect();
    let home = nav.first().expect("navigated").pos_ned;
    let first = f
        .ticks()
        .find(|t| t.safety == "geofence")
        .expect("the fence was reached");
    let r = |p: [f32; 3]| ((p[0] - home[0]).powi(2) + (p[1] - home[1]).powi(2)).sqrt();
    assert!(
        (5.0..8.0).contains(&r(first.pos_ned)),
        "fence breached at {:.1} m (radius 6 m)",
        r(first.pos_ned)
    );
    // From the breach on: holds only, and the vehicle stops near the fence.
    let t0 = f.harness_time(first.t_us);
    for (i, s) in f.setpoints_in(t0 + 0.05, f64::INFINITY) {
        assert!(s.is_hold(), "setpoint at {:.2} s flies on: {s:?}", s.t);
        let t = f.tick_for(i).expect("tick");
        assert!(
            crate::is_hold_rule(&t.safety),
            "setpoint at {:.2} s in safety state {}",
            s.t,
            t.safety
        );
    }
    let farthest = f.ticks().map(|t| r(t.pos_ned)).fold(0.0f32, f32::max);
    assert!(
        farthest < 6.0 + 4.0,
        "the vehicle went {farthest:.1} m out (fence 6 m)"
    );
    f.note(&format!(
        "geofence breach at {:.1} m (radius 6 m), farthest {:.1} m",
        r(first.pos_ned),
        farthest
    ));
}

/// The fence's floor at its default, the start height: a policy that keeps asking to
/// descend (the diver, ~0.76 m/s down at the start height) flies on towards its goal, but
/// never goes down from where navigation started (safety state `fence_floor`, descent
/// removed); without the floor it would sink to `limits.min_height_m` (1 m, 1 m under the
/// start) within ~1.5 s. 0 unsafe setpoints.
#[test]
fn px4_fence_floor_keeps_a_descending_policy_at_the_start_height() {
    let mut fl = Flight::new("limit_fence_floor", models::diver(), 60.0);
    fl.duration_s = 12.0;
    fl.stop_on_outcome = false;
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    let nav: Vec<_> = f.ticks().filter(|t| t.mode == "navigate").collect();
    // 150 ticks at 30 Hz: five seconds of navigation, over three times the ~1.5 s in which
    // the diver would sink to the minimum height without the floor, however late the
    // engagement comes on a loaded machine.
    assert!(nav.len() > 150, "{} navigating ticks", nav.len());
    let home_alt = -nav[0].pos_ned[2];
    let lowest = nav
        .iter()
        .map(|t| -t.pos_ned[2])
        .fold(f32::INFINITY, f32::min);
    let floored = nav.iter().filter(|t| t.safety == "fence_floor").count();
    assert!(
        floored * 2 > nav.len(),
        "only {floored} of {} navigating ticks at the floor: the diver did not test it",
        nav.len()
    );
    // On the floor the policy flies on (forward, turning), only without its descent.
    let mut flying = 0;
    for t in nav.iter().filter(|t| t.safety == "fence_floor") {
        assert!(t.command[1] <= 0.0, "descent {} at the floor", t.command[1]);
        flying += usize::from(t.command[0] > 0.5);
    }
    assert!(
        flying * 2 > floored,
        "{flying} of {floored} floored ticks fly forward faster than 0.5 m/s"
    );
    // What the autopilot received: no setpoint descends once the vehicle is on the floor
    // (the first ticks before it settle are checked by the daemon's records above).
    let sinking = f
        .setpoints
        .iter()
        .enumerate()
        .filter(|(i, s)| {
            s.vel[2] > 0.0 && f.tick_for(*i).is_some_and(|t| -t.pos_ned[2] <= home_alt)
        })
        .count();
    assert_eq!(
        sinking, 0,
        "setpoints descending at or below the start height"
    );
    assert!(
        lowest > home_alt - 0.3,
        "the vehicle sank to {lowest:.2} m (started at {home_alt:.2} m)"
    );
    let path = f.summary["mean_path_m"].as_f64().unwrap_or(f64::NAN);
    assert!(path > 5.0, "the vehicle flew only {path:.1} m");
    f.note(&format!(
        "fence floor: {floored} of {} navigating ticks floored, lowest {lowest:.2} m from a start at {home_alt:.2} m, path {path:.1} m",
        nav.len()
    ));
}

/// The braking test: the blind sprinter (CNN zeroed, ~3.9 m/s straight at the goal) flies
/// at a 12 m wide wall across its path 25 m out. The wall comes into the camera's 10 m
/// range at full speed; the clearance guard (guard = v·t_lat + v²/2a + d_min) slows it
/// down and stops it short: the closest approach stays outside the harness's crash
/// distance (1 m), no contact. 0 unsafe setpoints.
///
/// The emulator's velocity loop (PX4 `MPC_XY_VEL_P_ACC` 1.8/s) brakes in proportion to
/// its error, so the flown speed trails a falling cap; the guard takes its cap from the
/// distance left after `clearance.velocity_lag_s` of flight (without that allowance, the
/// same run reached the crash distance: closest 0.9965 m).
#[test]
fn px4_braking_at_full_speed_stops_short_of_a_wall() {
    brake_at_a_wall("limit_braking", "");
}

/// The sudden obstacle: the same full-speed run at the wall with a camera that sees only
/// 7.1 m, just over the guard distance at 4 m/s (4 · (0.15 + 0.56) + 4² / (2 · 2.5) + 1 =
/// 7.04 m at the defaults). The wall appears in the frame at the guard distance, at full
/// speed, with no earlier warning; the guard still stops the vehicle outside the crash
/// distance.
#[test]
fn px4_an_obstacle_appearing_at_the_guard_distance_is_not_hit() {
    brake_at_a_wall("limit_sudden_wall", "max_m = 7.1\n");
}

/// Fly the sprinter at the wall with `camera_extra` (`[camera]` keys) and check that the
/// guard first acts at full speed and stops it short of the wall: no crash, closest
/// approach > 1 m, stopped.
fn brake_at_a_wall(name: &str, camera_extra: &str) {
    let mut fl = Flight::new(name, models::sprinter(), 50.0);
    fl.world = "kind = \"wall\"\ngoal_distance_m = 50.0\nrandom_start_yaw = true".into();
    fl.duration_s = 16.0;
    fl.stop_on_outcome = true;
    fl.camera_extra = camera_extra.into();
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    assert_ne!(f.outcome(), "crash", "{}", f.describe());
    let nav: Vec<_> = f.ticks().filter(|t| t.mode == "navigate").collect();
    let speed = |t: &xnav_proto::record::TickRecord| t.vel_ned[0].hypot(t.vel_ned[1]);
    // The guard acting at the wall: the last run of guard ticks, inside the range.
    let at_wall = nav
        .iter()
        .rposition(|t| t.safety != "clearance")
        .map(|i| i + 1)
        .filter(|&i| i < nav.len())
        .expect("the clearance guard never acted at the wall");
    // Where braking began: the guard's first tick after the fastest one.
    let fastest = (0..at_wall)
        .max_by(|&a, &b| speed(nav[a]).total_cmp(&speed(nav[b])))
        .unwrap_or(0);
    let first_guard = (fastest..at_wall)
        .find(|&i| nav[i].safety == "clearance")
        .unwrap_or(at_wall);
    let top = speed(nav[fastest]);
    let at_guard = speed(nav[first_guard]).max(speed(nav[first_guard.saturating_sub(1)]));
    assert!(
        top > 3.5 && at_guard > 3.5,
        "{top:.2} m/s top, {at_guard:.2} m/s when the guard first acted: not a full-speed test"
    );
    let closest = f.summary["min_obstacle_m"].as_f64().unwrap_or(f64::NAN);
    assert!(
        closest > 1.0,
        "closest approach to the wall {closest:.3} m (crash distance 1 m)"
    );
    // Stopped: no forward speed left at the wall.
    let last = nav.last().expect("navigated");
    assert!(speed(last) < 0.3, "still moving at {:.2} m/s", speed(last));
    f.note(&format!(
        "braking: {top:.2} m/s top, {at_guard:.2} m/s when the guard first acted, closest approach {closest:.3} m (crash distance 1 m)"
    ));
}
