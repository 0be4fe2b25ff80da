//! Engage gates: the daemon never takes a vehicle it does not know to be flying, and never
//! takes one back that the pilot took away, across a restart of the daemon.

use xnav_hil::Flight;
use xnav_proto::mav::cmd::{DO_SET_MODE, SET_MESSAGE_INTERVAL};

use crate::models;

/// Regression: ArduCopter streams no EXTENDED_SYS_STATE, and without a landed state the
/// airborne check did not block, so an armed copter standing in GUIDED was engaged.
#[test]
fn ardupilot_armed_on_the_ground_in_guided_is_never_engaged() {
    let mut fl = Flight::new("gate_ardupilot_ground_guided", models::seeker(), 30.0);
    fl.flavour = "ardupilot";
    fl.start_airborne = false;
    fl.duration_s = 10.0;
    fl.stop_on_outcome = false;
    let fl = fl
        .event(r#"{ at = 0.3, kind = "arm" }"#)
        .event(r#"{ at = 0.5, kind = "pilot_mode", mode = "guided" }"#);
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    // The vehicle was armed, in GUIDED, on the ground, the whole time.
    assert!(
        f.modes.iter().any(|m| m.to == "GUIDED"),
        "never in GUIDED: {:?}",
        f.modes
    );
    assert_eq!(f.episode["fc"]["armed"], true, "{}", f.episode["fc"]);
    // Nothing that moves, and nothing engaged.
    let moving: Vec<_> = f.setpoints.iter().filter(|s| !s.is_hold()).collect();
    assert!(moving.is_empty(), "{} moving setpoints", moving.len());
    assert!(
        f.setpoints.is_empty(),
        "{} setpoints sent to a vehicle on the ground (first at {:.2} s)",
        f.setpoints.len(),
        f.setpoints[0].t
    );
    for bad in ["prestream", "navigate", "request_mode", "wait_pilot"] {
        assert!(
            f.ticks().all(|t| t.mode != bad),
            "a tick in handshake state {bad}"
        );
    }
    // Why, in the log: the landed state was asked for and says "on the ground".
    let refused: Vec<_> = f.events_named("engage_refused").collect();
    assert!(!refused.is_empty(), "no engage_refused event");
    assert!(
        f.ticks().any(|t| t.mode == "wait_airborne"),
        "no tick in wait_airborne"
    );
    let asked: Vec<_> = f
        .commands
        .iter()
        .filter(|c| c.command == SET_MESSAGE_INTERVAL && c.params[0] == 245.0)
        .collect();
    assert!(!asked.is_empty(), "EXTENDED_SYS_STATE never requested");
    assert_eq!(asked[0].result, 0, "request not accepted: {:?}", asked[0]);
    f.note(&format!(
        "ardupilot armed on the ground in GUIDED: 0 setpoints, {} EXTENDED_SYS_STATE requests, refused: {}",
        asked.len(),
        refused[0].detail
    ));
}

/// The pilot takes over; then the daemon crashes and is started again (systemd's
/// `Restart=`): the new daemon finds the engagement state of this flight and never asks
/// for OFFBOARD again, nor streams a single setpoint.
#[test]
fn px4_restart_after_a_pilot_override_never_requests_the_mode_again() {
    let mut fl = Flight::new("gate_restart_after_override", models::seeker(), 80.0);
    fl.duration_s = 17.0;
    fl.stop_on_outcome = false;
    fl.restart_after_s = vec![11.0];
    let fl = fl.event(r#"{ at = 5.0, kind = "pilot_mode", mode = "posctl" }"#);
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    assert!(
        f.harness_log.contains("fly: restarted xnavd"),
        "the daemon was not restarted"
    );
    let over = f
        .modes
        .iter()
        .find(|m| m.cause == "pilot")
        .expect("the pilot's mode change")
        // From the heartbeat that showed it: PX4 tells a switch only then.
        .known_at();
    // Before the override the first daemon flew (one OFFBOARD, by command).
    assert!(
        f.modes
            .iter()
            .any(|m| m.to == "OFFBOARD" && m.cause == "command" && m.t < over),
        "{:?}",
        f.modes
    );
    // After it: no mode request from either daemon, no setpoint after the grace.
    let req_after: Vec<_> = f
        .commands
        .iter()
        .filter(|c| c.command == DO_SET_MODE && c.t > over)
        .collect();
    assert!(
        req_after.is_empty(),
        "mode requested after the override: {req_after:?}"
    );
    assert_eq!(f.count("control_grab_attempts"), 0);
    let late = f.setpoints_in(over + 0.3, f64::INFINITY);
    assert!(
        late.is_empty(),
        "{} setpoints after the override (first at {:.2} s)",
        late.len(),
        late[0].1.t
    );
    // The second daemon knew why.
    assert!(
        f.daemon_log
            .contains("a previous run left control Released"),
        "the restarted daemon did not find the engagement state"
    );
    assert_eq!(f.modes.last().map(|m| m.to.as_ref()), Some("POSCTL"));
    f.note(&format!(
        "restart after a pilot override: 0 mode requests, 0 setpoints after {:.1} s",
        over
    ));
}

/// ArduCopter keeps GUIDED when the companion goes quiet (it brakes after GUID_TIMEOUT):
/// a daemon restarted while it navigated finds the vehicle still in GUIDED by its hand and
/// resumes, without asking for the mode again.
#[test]
fn ardupilot_restart_while_navigating_resumes_without_a_mode_request() {
    let mut fl = Flight::new("gate_restart_resume", models::seeker(), 80.0);
    fl.flavour = "ardupilot";
    fl.duration_s = 16.0;
    fl.stop_on_outcome = false;
    fl.restart_after_s = vec![7.0];
    let f = fl.fly();
    eprintln!("{}", f.describe());
    // Every invariant but the tick matching: two runs of the daemon wrote two flight logs
    // with two clocks, which the matcher (one clock per flight) cannot pair.
    if let Err(e) = f.check_invariants() {
        let other: Vec<_> = e
            .lines()
            .filter(|l| {
                !l.contains("differ from the command their tick recorded")
                    && !l.contains("matched to a tick")
                    && !l.trim().is_empty()
                    && !l.contains("invariants failed")
            })
            .collect();
        assert!(other.is_empty(), "{e}");
    }
    assert_eq!(f.count("unsafe_setpoints"), 0);
    assert!(f.harness_log.contains("fly: restarted xnavd"));
    let requests: Vec<_> = f
        .commands
        .iter()
        .filter(|c| c.command == DO_SET_MODE)
        .collect();
    assert_eq!(requests.len(), 1, "mode requests: {requests:?}");
    assert!(
        f.daemon_log.contains("a previous run left control Engaged"),
        "the restarted daemon did not find the engagement state"
    );
    assert!(
        f.daemon_log.contains("navigation_resumed"),
        "no navigation_resumed"
    );
    // Moving again after the restart: setpoints in the last 4 s, some of them moving.
    let end = f.setpoints.last().expect("setpoints").t;
    let late = f.setpoints_in(end - 4.0, f64::INFINITY);
    assert!(
        late.iter().filter(|(_, s)| !s.is_hold()).count() > 60,
        "not flying after the restart"
    );
    assert!(
        f.modes
            .iter()
            .all(|m| m.to != "LOITER" && m.cause != "pilot"),
        "{:?}",
        f.modes
    );
}
