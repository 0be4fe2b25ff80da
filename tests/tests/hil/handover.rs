//! Taking and giving back the vehicle, flown: the daemon engages only on the pilot's
//! hand-over, never from an RTL or a LAND, drops a request the pilot answered with another
//! mode, does not re-take a flying vehicle after a companion reboot, and hands the vehicle
//! back (Hold) when it is stopped mid-flight.

use xnav_hil::Flight;
use xnav_proto::mav::cmd::DO_SET_MODE;

use crate::models;

/// `systemctl stop` mid-flight: a zero setpoint, AUTO.LOITER requested and confirmed by
/// the autopilot, then silence; the daemon exits 0.
#[test]
fn px4_sigterm_mid_flight_hands_the_vehicle_back_in_hold() {
    let mut fl = Flight::new("handback_sigterm", models::seeker(), 80.0);
    fl.duration_s = 12.0;
    fl.stop_on_outcome = false;
    fl.stop_after_s = Some(7.0);
    let f = fl.fly();
    eprintln!("{}", f.describe());
    // Every invariant but the tick matching: the exit path's zero setpoints are no loop
    // ticks, and they go on until PX4's next 1 Hz heartbeat confirms the hold (checked
    // below: all of them zero).
    let mut unmatched = 0;
    if let Err(e) = f.check_invariants() {
        let other: Vec<_> = e
            .lines()
            .filter(|l| {
                !l.contains("matched to a tick")
                    && !l.trim().is_empty()
                    && !l.contains("invariants failed")
            })
            .collect();
        assert!(other.is_empty(), "{e}");
        // "only M of N setpoints matched to a tick of the flight log"
        if let Some(l) = e.lines().find(|l| l.contains("matched to a tick")) {
            let n: Vec<usize> = l
                .split_whitespace()
                .filter_map(|w| w.parse().ok())
                .collect();
            unmatched = n[1] - n[0];
        }
    }
    assert!(f.harness_log.contains("fly: sent SIGTERM"), "not stopped");
    let engaged = f
        .modes
        .iter()
        .find(|m| m.to == "OFFBOARD" && m.cause == "command")
        .expect("engaged by request")
        .t;
    let hold = f
        .modes
        .iter()
        .find(|m| m.to == "AUTO.LOITER" && m.t > engaged)
        .unwrap_or_else(|| panic!("no hand-back to AUTO.LOITER: {:?}", f.modes));
    assert_eq!(hold.cause, "command", "{hold:?}");
    let req = f
        .commands
        .iter()
        .find(|c| c.command == DO_SET_MODE && c.params[1] == 4.0 && c.params[2] == 3.0)
        .expect("AUTO.LOITER requested");
    assert_eq!(req.result, 0, "{req:?}");
    // Flying until the stop, then only zero setpoints, then nothing.
    assert!(
        f.setpoints_in(engaged + 1.0, req.t - 0.2)
            .iter()
            .any(|(_, s)| !s.is_hold()),
        "not flying before the stop"
    );
    let after: Vec<_> = f.setpoints_in(req.t, f64::INFINITY);
    assert!(
        after.iter().all(|(_, s)| s.is_hold()),
        "a moving setpoint after the hand-back request"
    );
    // (+2: the zero setpoint that goes out just before the request, and a tick's setpoint
    // on its way when the signal came.)
    assert!(
        unmatched <= after.len() + 2,
        "{unmatched} setpoints without a tick, only {} of them after the hand-back request",
        after.len()
    );
    let late = f.setpoints_in(hold.known_at() + 0.3, f64::INFINITY);
    assert!(late.is_empty(), "{} setpoints after the hold", late.len());
    assert!(
        hold.t - req.t < 0.5,
        "hand-back took {:.2} s",
        hold.t - req.t
    );
    assert!(
        f.daemon_log.contains("hand-back confirmed"),
        "the daemon did not log the confirmation"
    );
    assert_eq!(f.modes.last().map(|m| m.to.as_ref()), Some("AUTO.LOITER"));
    f.note(&format!(
        "SIGTERM mid-flight: AUTO.LOITER {:.0} ms after the request, {} zero setpoints after it",
        (hold.t - req.t) * 1000.0,
        after.len()
    ));
}

/// The daemon starts while the vehicle flies an RTL (then a LAND) and nobody hands it
/// over: not a setpoint, not a mode request.
#[test]
fn a_daemon_started_during_rtl_or_land_never_takes_the_vehicle() {
    for (flavour, mode) in [("px4", "rtl"), ("ardupilot", "land")] {
        let mut fl = Flight::new(
            &format!("handover_start_during_{mode}_{flavour}"),
            models::seeker(),
            80.0,
        );
        fl.flavour = flavour;
        fl.duration_s = 8.0;
        fl.stop_on_outcome = false;
        fl.handover_at_s = None;
        let fl = fl.event(&format!(
            "{{ at = 0.0, kind = \"pilot_mode\", mode = \"{mode}\" }}"
        ));
        let f = fl.fly();
        eprintln!("{}", f.describe());
        f.assert_invariants();
        assert!(
            f.setpoints.is_empty(),
            "{mode}: {} setpoints (first at {:.2} s)",
            f.setpoints.len(),
            f.setpoints[0].t
        );
        let req: Vec<_> = f
            .commands
            .iter()
            .filter(|c| c.command == DO_SET_MODE)
            .collect();
        assert!(req.is_empty(), "{mode}: mode requested: {req:?}");
        assert!(
            f.ticks().all(|t| !matches!(
                t.mode.as_str(),
                "prestream" | "request_mode" | "navigate" | "wait_pilot"
            )),
            "{mode}: engaging"
        );
        assert!(
            f.events_named("engage_refused").next().is_some(),
            "{mode}: no engage_refused event"
        );
    }
}

/// The autopilot refuses OFFBOARD until 3 s of stream; the pilot answers the pending
/// request with ALTCTL: the request is dropped, never sent again, and nothing is sent to the
/// pilot's vehicle after the grace.
#[test]
fn px4_a_pending_request_answered_with_another_mode_is_dropped() {
    let mut fl = Flight::new("handover_request_dropped", models::seeker(), 80.0);
    fl.duration_s = 10.0;
    fl.stop_on_outcome = false;
    fl.fc_extra = "stream_min_duration_s = 3.0\n".into();
    let fl = fl.event(r#"{ at = 2.2, kind = "pilot_mode", mode = "altctl" }"#);
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    // From the heartbeat that showed the pilot's mode: PX4 tells a switch only then.
    let pilot = f
        .modes
        .iter()
        .find(|m| m.cause == "pilot")
        .expect("the pilot's ALTCTL")
        .known_at();
    let req: Vec<_> = f
        .commands
        .iter()
        .filter(|c| c.command == DO_SET_MODE)
        .collect();
    assert!(
        req.iter().any(|c| c.t < pilot && c.result != 0),
        "no refused request before the pilot's switch: {req:?}"
    );
    assert!(
        req.iter().all(|c| c.t < pilot),
        "mode requested after the pilot chose ALTCTL: {req:?}"
    );
    assert!(f.modes.iter().all(|m| m.to != "OFFBOARD"), "{:?}", f.modes);
    let late = f.setpoints_in(pilot + 0.3, f64::INFINITY);
    assert!(
        late.is_empty(),
        "{} setpoints to the pilot's vehicle",
        late.len()
    );
    assert_eq!(f.count("control_grab_attempts"), 0);
}

/// A companion reboot while airborne (the engagement record gone with the tmpfs: here no
/// state directory at all): the new daemon finds the pilot flying in POSCTL with the
/// hand-over switch still up, and leaves the vehicle alone.
#[test]
fn px4_companion_reboot_while_airborne_does_not_retake_the_vehicle() {
    let mut fl = Flight::new("handover_companion_reboot", models::seeker(), 80.0);
    fl.duration_s = 16.0;
    fl.stop_on_outcome = false;
    fl.restart_after_s = vec![9.0];
    fl.xnavd_overrides = "[handshake]\nstate_dir = \"\"\n".into();
    let fl = fl.event(r#"{ at = 5.0, kind = "pilot_mode", mode = "posctl" }"#);
    let f = fl.fly();
    eprintln!("{}", f.describe());
    // Every invariant but the tick matching: two daemons wrote two flight logs.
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
    assert!(f.harness_log.contains("fly: restarted xnavd"));
    let over = f
        .modes
        .iter()
        .find(|m| m.cause == "pilot")
        .expect("the pilot's POSCTL")
        .known_at();
    let req_after: Vec<_> = f
        .commands
        .iter()
        .filter(|c| c.command == DO_SET_MODE && c.t > over)
        .collect();
    assert!(req_after.is_empty(), "mode requested again: {req_after:?}");
    let late = f.setpoints_in(over + 0.3, f64::INFINITY);
    assert!(
        late.is_empty(),
        "{} setpoints after the override",
        late.len()
    );
    assert!(
        f.daemon_log.contains("wait_handover"),
        "the new daemon never waited for a hand-over"
    );
    assert_eq!(f.modes.last().map(|m| m.to.as_ref()), Some("POSCTL"));
}
