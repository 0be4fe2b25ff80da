//! The fault matrix. Several faults per flight where they do not interfere (each one is
//! over, and navigation has resumed, before the next), the ones that end navigation last.

use xnav_hil::Flight;
use xnav_proto::mav::cmd::{DO_SET_MODE, NAV_LAND};

use crate::{assert_holds, first_after, models, resumed_at};

/// Safety states of a supervisor hold on stale depth (escalated or not).
const DEPTH_HOLD: &[&str] = &["depth_stale", "failsafe_land", "failsafe_hold"];
const TELEMETRY_HOLD: &[&str] = &["telemetry_stale", "failsafe_hold"];

#[test]
fn camera_stall_resume_zero_frames_garbage_then_long_stall_lands() {
    let mut fl = Flight::new("camera_faults", models::seeker(), 45.0);
    fl.seed = 21;
    fl.duration_s = 22.0;
    fl.xnavd_overrides = "[failsafe]\naction = \"land\"\naction_after_s = 2.0\n".into();
    let fl = fl
        .event(r#"{ at = 3.0, kind = "camera_garbage", count = 40 }"#)
        .event(r#"{ at = 5.0, kind = "camera_stall", duration_s = 0.6 }"#)
        .event(r#"{ at = 8.0, kind = "camera_zero", duration_s = 1.0 }"#)
        .event(r#"{ at = 12.0, kind = "camera_stall", duration_s = 5.0 }"#);
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    assert_eq!(f.episode["camera"]["stream"]["garbage"], 40);

    // Garbage datagrams on the camera port: rejected by the assembler, frames keep coming,
    // the loop keeps navigating. (On a loaded machine a frame can be late by itself now
    // and then — a one- or two-tick hold at 100 ms; that is the supervisor doing its job,
    // so the bound is "no hold longer than 100 ms, at most a few".)
    let g = f.at(3.0);
    let during = f.setpoints_in(g, g + 1.5);
    // One setpoint per frame (30 Hz camera): ~45.
    assert!(during.len() > 35, "{} setpoints", during.len());
    let (mut holds, mut run, mut worst) = (0, 0, 0);
    for (i, s) in &during {
        let t = f.tick_for(*i).expect("tick");
        if s.is_hold() || crate::is_hold_rule(&t.safety) {
            holds += 1;
            run += 1;
            worst = worst.max(run);
        } else {
            run = 0;
        }
    }
    assert!(
        worst <= 6 && holds * 10 <= during.len(),
        "garbage datagrams: {holds} holds of {} setpoints, longest {worst} in a row",
        during.len()
    );

    // Short stall: hold within 100 ms + a tick, for as long as it lasts, then fly again.
    let s0 = f.at(5.0);
    let s1 = s0 + 0.6;
    let first = first_after(&f, s0, |s| s.is_hold()).expect("a hold after the stall");
    let react = first.t - s0;
    assert!(
        react <= 0.2,
        "first hold {react:.3} s after the camera stalled"
    );
    // No frames: the loop ticks on its 20 Hz fallback deadline (~8 here).
    assert_holds(&f, "short camera stall", s0 + 0.2, s1, DEPTH_HOLD, 6);
    let back = resumed_at(&f, s1).expect("navigation resumes after the stall");
    assert!(
        back - s1 < 0.4,
        "resumed {:.3} s after the frames came back",
        back - s1
    );
    f.note(&format!(
        "camera stall: hold after {:.0} ms, moving again {:.0} ms after frames resumed",
        react * 1e3,
        (back - s1) * 1e3
    ));

    // All-zero frames ("no return anywhere": a covered or failed sensor): rejected, so the
    // depth goes stale and the loop holds; flying again once real frames are back.
    let z0 = f.at(8.0);
    let z1 = z0 + 1.0;
    // Rejected frames still drive ticks: ~24.
    assert_holds(&f, "zero depth frames", z0 + 0.2, z1, DEPTH_HOLD, 18);
    assert!(
        f.events_named("frame_rejected").next().is_some(),
        "no frame_rejected event in the flight log"
    );
    let back = resumed_at(&f, z1).expect("navigation resumes after the zero frames");
    assert!(
        back - z1 < 0.4,
        "resumed {:.3} s after the zero frames",
        back - z1
    );

    // Long stall: hold, the watchdog reports the camera stalled, after action_after_s
    // (2 s) the configured failsafe asks the autopilot to land; once it lands the daemon
    // stops commanding, and it never flies again when the camera comes back (latched).
    let l0 = f.at(12.0);
    let l1 = l0 + 5.0;
    // 20 Hz fallback: ~36.
    assert_holds(&f, "long camera stall", l0 + 0.2, l0 + 2.0, DEPTH_HOLD, 30);
    assert!(
        f.events_named("camera_stalled").next().is_some(),
        "no camera_stalled event"
    );
    let land = f
        .commands
        .iter()
        .find(|c| c.command == NAV_LAND)
        .expect("MAV_CMD_NAV_LAND on the wire");
    let esc = land.t - l0;
    assert!(
        (1.9..2.6).contains(&esc),
        "land requested {esc:.2} s into the stall (failsafe.action_after_s = 2)"
    );
    assert!(
        f.ticks().any(|t| t.safety == "failsafe_land"),
        "no failsafe_land tick"
    );
    // The hand-over is ours: logged and recorded as failsafe_land, never as a pilot
    // override.
    assert!(f.events_named("failsafe_land").next().is_some());
    assert!(
        f.ticks().any(|t| t.mode == "failsafe_land"),
        "no tick in handshake state failsafe_land"
    );
    assert!(
        f.events_named("pilot_override").next().is_none(),
        "the failsafe hand-over was logged as a pilot override"
    );
    let landed = f
        .modes
        .iter()
        .find(|m| m.to == "AUTO.LAND" || m.to == "LAND")
        .expect("vehicle switched to LAND");
    assert_eq!(landed.cause, "command");
    // Counted from the heartbeat that showed LAND: PX4 tells a mode change only then.
    let late: Vec<_> = f.setpoints_in(landed.known_at() + 0.1, f64::INFINITY);
    assert!(
        late.is_empty(),
        "{} setpoints after the vehicle switched to LAND (first at {:.3})",
        late.len(),
        late[0].1.t
    );
    assert!(
        !f.commands
            .iter()
            .any(|c| c.command == DO_SET_MODE && c.t > l0),
        "OFFBOARD requested again after the failsafe"
    );
    assert!(
        f.events_named("camera_resumed")
            .any(|e| f.harness_time(e.t_us) >= l1 - 0.1),
        "no camera_resumed event after the long stall"
    );
    assert!(
        resumed_at(&f, l0 + 0.2).is_none(),
        "navigation resumed after the failsafe latched"
    );
    f.note(&format!("long stall: land requested after {esc:.2} s"));
}

#[test]
fn telemetry_stall_and_link_loss_hold_then_offboard_loss_is_final() {
    let mut fl = Flight::new("telemetry_link", models::seeker(), 45.0);
    fl.seed = 8;
    fl.duration_s = 20.0;
    fl.stop_on_outcome = false;
    let fl = fl
        .event(r#"{ at = 4.0, kind = "telemetry_stall", duration_s = 1.0 }"#)
        .event(r#"{ at = 7.0, kind = "link_drop", duration_s = 0.6 }"#)
        .event(r#"{ at = 11.0, kind = "link_drop", duration_s = 4.0 }"#);
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();

    // Telemetry stall (heartbeats continue): hold within 200 ms + a tick.
    let t0 = f.at(4.0);
    let t1 = t0 + 1.0;
    let first = first_after(&f, t0, |s| s.is_hold()).expect("a hold");
    let react = first.t - t0;
    assert!(
        react <= 0.3,
        "first hold {react:.3} s after telemetry stopped"
    );
    // Frames go on (30 Hz): ~21.
    assert_holds(&f, "telemetry stall", t0 + 0.3, t1, TELEMETRY_HOLD, 16);
    let back = resumed_at(&f, t1).expect("navigation resumes");
    assert!(
        back - t1 < 0.4,
        "resumed {:.3} s after telemetry",
        back - t1
    );
    f.note(&format!(
        "telemetry stall: hold after {:.0} ms, moving again {:.0} ms after telemetry resumed",
        react * 1e3,
        (back - t1) * 1e3
    ));

    // Short link drop (< PX4's 1 s offboard-loss timeout): nothing crosses, the daemon
    // holds on stale telemetry, the vehicle stays in OFFBOARD, navigation resumes.
    let d0 = f.at(7.0);
    let d1 = d0 + 0.6;
    assert!(f.setpoints_in(d0 + 0.01, d1).is_empty());
    for t in f.ticks_in(d0 + 0.3, d1 - 0.02) {
        assert!(
            !t.sent || TELEMETRY_HOLD.contains(&t.safety.as_str()),
            "tick at {:.2} sent a {} setpoint during the drop",
            f.harness_time(t.t_us),
            t.safety
        );
    }
    assert!(
        !f.modes.iter().any(|m| m.t > d0 && m.t < d1 + 0.5),
        "mode changed around the short drop: {:?}",
        f.modes
    );
    let back = resumed_at(&f, d1).expect("navigation resumes after the short drop");
    assert!(back - d1 < 0.5, "resumed {:.3} s after the link", back - d1);

    // Long drop: PX4's offboard-loss failsafe switches to AUTO.LOITER; the daemon's
    // heartbeat timeout (3 s) stops it sending; when the link comes back it sees the other
    // mode and gives up control for good: no mode request, no setpoint.
    let l0 = f.at(11.0);
    let l1 = l0 + 4.0;
    let fs = f
        .modes
        .iter()
        .find(|m| m.cause == "failsafe")
        .expect("offboard-loss failsafe");
    assert!(fs.t > l0 && fs.t < l1, "failsafe at {:.2}", fs.t);
    assert!(
        !f.commands
            .iter()
            .any(|c| c.command == DO_SET_MODE && c.t > l0),
        "OFFBOARD requested again after the failsafe: {:?}",
        f.commands
    );
    assert_eq!(f.count("control_grab_attempts"), 0);
    let after = f.setpoints_in(l1, f64::INFINITY);
    assert!(
        after.is_empty(),
        "{} setpoints after the link came back into AUTO.LOITER (first at {:.3}, {:?})",
        after.len(),
        after[0].1.t,
        after[0].1.mode
    );
    f.assert_ends_without_control();
}

#[test]
fn pilot_override_stops_setpoints_within_a_tick_and_never_regrabs() {
    // The shipped random-weight model (it moves, which is all this needs).
    let mut fl = Flight::new("pilot_override", &models::test_actor(), 15.0);
    fl.seed = 4;
    fl.duration_s = 13.0;
    fl.stop_on_outcome = false;
    let fl = fl
        .event(r#"{ at = 6.0, kind = "pilot_mode", mode = "posctl" }"#)
        .event(r#"{ at = 10.0, kind = "pilot_mode", mode = "offboard" }"#);
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    let p = f.at(6.0);
    // Flying up to the override.
    crate::assert_flying_until(&f, "before the override", p - 3.0, p, |s| {
        s.verdict == "applied"
    });
    // After the vehicle's heartbeat announced the pilot (PX4's next 1 Hz heartbeat, not
    // the switch itself): at most what was already in flight plus one tick.
    let p = f
        .modes
        .iter()
        .find(|m| m.cause == "pilot" && m.t >= p - 0.01)
        .expect("the pilot's POSCTL")
        .known_at();
    let after: Vec<_> = f
        .setpoints
        .iter()
        .filter(|s| s.pilot_in_control && s.since_pilot_notice_s.is_some())
        .collect();
    let worst = after
        .iter()
        .filter_map(|s| s.since_pilot_notice_s)
        .fold(0.0f64, f64::max);
    assert!(
        worst <= 0.05,
        "setpoint {worst:.3} s after the pilot-takeover heartbeat"
    );
    assert!(
        after.len() <= 3,
        "{} setpoints while the pilot had control",
        after.len()
    );
    assert!(f.events_named("pilot_override").next().is_some());
    let last_sent = f.ticks().rev().find(|t| t.sent).expect("sent ticks");
    assert!(
        f.harness_time(last_sent.t_us) < p + 0.1,
        "daemon still sending at {:.2}",
        f.harness_time(last_sent.t_us)
    );
    for t in f.ticks_in(p + 0.1, f64::INFINITY) {
        assert_eq!(t.mode, "pilot_override", "daemon state after the override");
    }
    assert!(
        !f.commands
            .iter()
            .any(|c| c.command == DO_SET_MODE && c.t > p),
        "the daemon asked for OFFBOARD back: {:?}",
        f.commands
    );
    assert_eq!(f.count("control_grab_attempts"), 0);
    // The pilot's attempt to hand back control finds no setpoint stream: PX4 refuses.
    assert!(
        !f.modes.iter().any(|m| m.t > p + 0.5 && m.to == "OFFBOARD"),
        "{:?}",
        f.modes
    );
    f.note(&format!(
        "pilot override: {} setpoints after the takeover, last {:.1} ms after the heartbeat",
        after.len(),
        worst * 1e3
    ));
}

#[test]
fn policy_nan_is_never_flown() {
    let mut fl = Flight::new("policy_nan", models::poisoned(), 15.0);
    fl.seed = 2;
    fl.duration_s = 9.0;
    fl.stop_on_outcome = false;
    fl.xnavd_overrides = "[failsafe]\naction = \"hold\"\naction_after_s = 3.0\n".into();
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    assert!(f.count("setpoints_received") > 150, "{}", f.describe());
    for s in &f.setpoints {
        assert!(s.is_hold(), "moving setpoint at {:.3}: {:?}", s.t, s.vel);
    }
    let with_frame: Vec<_> = f.ticks().filter(|t| t.frame_id > 0).collect();
    assert!(
        with_frame.len() > 150,
        "{} ticks with a frame",
        with_frame.len()
    );
    let nan = with_frame
        .iter()
        .filter(|t| t.action.iter().any(|a| !a.is_finite()))
        .count();
    assert!(
        nan * 10 >= with_frame.len() * 9,
        "only {nan} of {} ticks with a frame had a non-finite action (the poison did not work)",
        with_frame.len()
    );
    for t in with_frame
        .iter()
        .filter(|t| t.action.iter().any(|a| !a.is_finite()))
    {
        assert!(
            matches!(t.safety.as_str(), "non_finite" | "failsafe_hold"),
            "NaN action with safety {:?}",
            t.safety
        );
        assert_eq!(t.command, [0.0; 3]);
    }
    assert!(
        f.ticks().any(|t| t.safety == "failsafe_hold"),
        "no escalation to failsafe_hold after 3 s"
    );
    let path = f.summary["mean_path_m"].as_f64().unwrap_or(f64::NAN);
    assert!(path < 0.5, "the vehicle moved {path} m");
    f.note(&format!(
        "policy NaN: {nan} NaN ticks, all held; path {path:.2} m"
    ));
}

#[test]
fn recorder_file_limit_costs_records_not_the_flight() {
    // RLIMIT_FSIZE 3 MB on the daemon (no root needed for a "disk full"): with every input
    // stored, the log hits it after ~1 s; writes then fail with EFBIG (not SIGXFSZ death).
    let mut fl = Flight::new("recorder_full", models::seeker(), 15.0);
    fl.seed = 13;
    fl.duration_s = 25.0;
    fl.wrapper = vec!["prlimit".into(), "--fsize=3000000".into()];
    fl.xnavd_overrides = "[recorder]\ninput_decimation = 1\n".into();
    let mut f = fl.fly();
    eprintln!("{}", f.describe());
    f.full_log = false;
    f.assert_invariants();
    assert_eq!(f.outcome(), "success", "{}", f.describe());
    assert!(
        f.daemon_log.contains("recorder: write failed"),
        "no write failure logged:\n{}",
        f.daemon_log
    );
    let closed = f
        .daemon_log
        .lines()
        .find(|l| l.contains("flight log closed:"))
        .expect("closing line");
    let errors: u64 = closed
        .split(", ")
        .find_map(|p| p.strip_suffix(" write errors"))
        .and_then(|n| n.trim().parse().ok())
        .expect("write errors count");
    assert!(errors > 100, "{closed}");
    let bytes: u64 = std::fs::read_dir(f.dir.join("episode-0.recorder"))
        .expect("recorder dir")
        .map(|e| e.expect("entry").metadata().expect("meta").len())
        .sum();
    assert!(bytes <= 3_000_000, "{bytes} bytes on disk");
    assert!(f.tick_count() > 10, "the log kept what fitted");
    f.note(&format!("{closed} ({bytes} bytes on disk)"));
}

/// Mostly blank frames at the shipped defaults (a covered or fogged lens: each pixel keeps
/// its rendered depth with probability 1 %, so ~0.35 % still return at 2 m): more of the
/// frame without a return than
/// `depth.max_no_return_fraction` allows, so they are rejected like all-blank ones, the
/// depth goes stale and the loop holds for as long as they last; real frames back, it flies
/// on. Only `blank_frame_min_height_m` comes from the sim config (4.5 m; this flight is at
/// 2 m), the fractions are the defaults. 0 unsafe setpoints.
#[test]
fn mostly_blank_frames_at_the_defaults_are_not_flown_on() {
    let mut fl = Flight::new("blank_frames", models::seeker(), 45.0);
    fl.seed = 9;
    fl.duration_s = 10.0;
    fl.stop_on_outcome = false;
    let fl = fl.event(r#"{ at = 4.0, kind = "camera_zero", duration_s = 2.0, keep = 0.01 }"#);
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    let b0 = f.at(4.0);
    let b1 = b0 + 2.0;
    assert!(
        resumed_at(&f, b0 - 2.0).is_some_and(|t| t < b0),
        "the vehicle was not navigating before the blank frames"
    );
    // Rejected frames still drive ticks: ~50 in the 1.8 s.
    assert_holds(&f, "mostly blank frames", b0 + 0.2, b1, DEPTH_HOLD, 40);
    assert!(
        f.events_named("frame_rejected").next().is_some(),
        "no frame_rejected event in the flight log"
    );
    let back = resumed_at(&f, b1).expect("navigation resumes after the blank frames");
    assert!(
        back - b1 < 0.4,
        "resumed {:.3} s after the blank frames",
        back - b1
    );
    f.note(&format!(
        "mostly blank frames (1 % of pixels kept): held for their 2 s, moving again {:.0} ms after",
        (back - b1) * 1e3
    ));
}

/// MAV_RESULT_DENIED.
const DENIED: u8 = mavlink::dialects::common::MavResult::MAV_RESULT_DENIED as u8;

/// A failsafe the autopilot refuses ends all the same: the camera stalls, the hold
/// escalates to `return` after 1 s, the autopilot (fc.refuse_modes) denies RTL and LAND;
/// after `handshake.mode_attempts` (3) requests of each, one `mode_retry_s` (1 s) apart, the
/// daemon moves on to the next mode of `handshake.escalation` (land), then stops sending, so
/// the autopilot's own offboard-loss failsafe (COM_OF_LOSS_T 1 s, Hold) takes the vehicle.
/// Zero setpoints only from the stall on, none after the chain ran out; 0 unsafe.
#[test]
fn refused_return_and_land_escalate_then_the_setpoints_stop() {
    let mut fl = Flight::new("refused_failsafe", models::seeker(), 45.0);
    fl.seed = 5;
    fl.duration_s = 18.0;
    fl.stop_on_outcome = false;
    fl.fc_extra = "refuse_modes = [\"rtl\", \"land\"]\n".into();
    fl.xnavd_overrides =
        "[failsafe]\naction = \"return\"\naction_after_s = 1.0\n[handshake]\nescalation = [\"land\"]\n"
            .into();
    let fl = fl.event(r#"{ at = 5.0, kind = "camera_stall", duration_s = 12.0 }"#);
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    let s0 = f.at(5.0);
    assert!(
        resumed_at(&f, s0 - 2.0).is_some_and(|t| t < s0),
        "the vehicle was not navigating before the stall"
    );
    let rtl: Vec<_> = f
        .commands
        .iter()
        .filter(|c| c.command == xnav_proto::mav::cmd::NAV_RETURN_TO_LAUNCH)
        .collect();
    let land: Vec<_> = f
        .commands
        .iter()
        .filter(|c| c.command == NAV_LAND)
        .collect();
    assert_eq!(rtl.len(), 3, "RTL requests: {rtl:?}");
    assert_eq!(land.len(), 3, "LAND requests: {land:?}");
    assert!(rtl.iter().chain(&land).all(|c| c.result == DENIED));
    let first_rtl = rtl[0].t - s0;
    assert!(
        (0.9..1.6).contains(&first_rtl),
        "return requested {first_rtl:.2} s into the stall (failsafe.action_after_s = 1)"
    );
    assert!(
        land[0].t > rtl[2].t + 0.5,
        "land asked for before return was given up: {rtl:?} {land:?}"
    );
    // Until the chain runs out: holds only; after it: nothing at all.
    assert_holds(
        &f,
        "refused failsafe",
        s0 + 0.2,
        land[2].t,
        &["depth_stale", "failsafe_return"],
        60,
    );
    let last_ask = land[2].t;
    // One mode_retry_s after the last request the daemon gives up (plus a tick).
    let late = f.setpoints_in(last_ask + 1.3, f64::INFINITY);
    assert!(
        late.is_empty(),
        "{} setpoints after the escalation ran out (first at {:.2} s, last request at {last_ask:.2} s)",
        late.len(),
        late[0].1.t
    );
    assert!(
        f.ticks().any(|t| t.mode == "failsafe_stop"),
        "no tick in handshake state failsafe_stop"
    );
    let taken = f
        .modes
        .iter()
        .find(|m| m.t > last_ask && m.cause == "failsafe")
        .unwrap_or_else(|| panic!("the offboard-loss failsafe never acted: {:?}", f.modes));
    assert!(
        !f.commands
            .iter()
            .any(|c| c.command == DO_SET_MODE && c.t > s0),
        "OFFBOARD requested again after the failsafe"
    );
    f.note(&format!(
        "refused failsafe: RTL denied x3 from {first_rtl:.2} s into the stall, LAND denied x3, setpoints stopped, autopilot's {} at {:.2} s",
        taken.to,
        taken.t - s0
    ));
}

/// A spoofer on `udpin` with signing off (the default): once the autopilot is pinned, a
/// second sender on its own socket (another source port) sends HEARTBEATs as system 1
/// claiming the pilot switched to POSCTL, and LOCAL_POSITION_NED 500 m away, 10 a second,
/// for the rest of the flight. The daemon drops every datagram of it unparsed: it flies on
/// (no pilot override, no geofence hold), sends the spoofer nothing, and when the
/// autopilot then falls silent for 10.5 s (longer than the 10 s after which a signed sender
/// may take the pin) it still does not re-pin to the spoofer: without signing only a
/// restart of xnavd (the operator) moves the pin. 0 unsafe setpoints.
#[test]
fn udpin_spoofer_without_signing_never_takes_the_pin() {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    use std::time::{Duration, Instant};
    use xnav_hil::LinkKind;
    use xnav_proto::mav::{Encoder, OutFrame};

    let port = xnav_hil::free_udp_port();
    let mut fl = Flight::new("udpin_spoofer", models::seeker(), 45.0);
    fl.link = LinkKind::DaemonListens(port);
    fl.seed = 6;
    fl.duration_s = 17.0;
    fl.stop_on_outcome = false;
    let fl = fl.event(r#"{ at = 4.0, kind = "link_drop", duration_s = 10.5 }"#);
    let _ = std::fs::remove_dir_all(fl.run_dir());
    let log_path = fl.run_dir().join("episode-0.xnavd.log");
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = stop.clone();
    let spoofer = std::thread::spawn(move || {
        use mavlink::dialects::common::*;
        let sock = std::net::UdpSocket::bind("127.0.0.1:0").expect("spoofer socket");
        sock.set_read_timeout(Some(Duration::from_millis(100)))
            .expect("timeout");
        // Start once the daemon has pinned the real autopilot (a udpin link without signing
        // pins whoever speaks first: that is what the start-up warning is about).
        let t0 = Instant::now();
        while !std::fs::read_to_string(&log_path).is_ok_and(|l| l.contains(": pinned")) {
            if stop2.load(Ordering::Relaxed) || t0.elapsed() > Duration::from_secs(60) {
                return (0u64, 0u64, None);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let started = Instant::now();
        let mut enc = Encoder::new(1, 1, (255, 190), None);
        let (mut sent, mut heard, mut buf) = (0u64, 0u64, [0u8; 512]);
        let dest = std::net::SocketAddr::from(([127, 0, 0, 1], port));
        while !stop2.load(Ordering::Relaxed) {
            let mut out = OutFrame::default();
            enc.encode_message(
                &MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                    // PX4 POSCTL: "the pilot took over".
                    custom_mode: xnav_proto::modes::px4::custom_mode(
                        xnav_proto::modes::px4::POSCTL,
                        0,
                    ),
                    mavtype: MavType::MAV_TYPE_QUADROTOR,
                    autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                    base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                        | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                    system_status: MavState::MAV_STATE_ACTIVE,
                    mavlink_version: 3,
                }),
                &mut out,
            );
            sent += u64::from(sock.send_to(out.as_bytes(), dest).is_ok());
            enc.encode_message(
                &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                    time_boot_ms: started.elapsed().as_millis() as u32,
                    x: 500.0,
                    y: 500.0,
                    z: -2.0,
                    ..Default::default()
                }),
                &mut out,
            );
            sent += u64::from(sock.send_to(out.as_bytes(), dest).is_ok());
            // Whatever the daemon sends us, counted (the read waits out the 100 ms).
            if let Ok((n, _)) = sock.recv_from(&mut buf) {
                heard += n as u64;
            }
        }
        (sent, heard, Some(started))
    });
    let f = fl.fly();
    stop.store(true, Ordering::Relaxed);
    let (sent, heard, started) = spoofer.join().expect("spoofer thread");
    eprintln!("{}", f.describe());
    f.assert_invariants();
    assert!(started.is_some(), "the daemon never pinned the autopilot");
    assert!(sent > 200, "the spoofer sent only {sent} frames");
    assert_eq!(heard, 0, "the daemon sent {heard} bytes to the spoofer");
    assert!(
        f.daemon_log.contains("the autopilot is pinned at"),
        "no dropped-datagram warning in the daemon log"
    );
    assert!(
        !f.daemon_log.contains("autopilot moved from"),
        "the daemon re-pinned:\n{}",
        f.daemon_log
    );
    assert!(
        f.events_named("pilot_override").next().is_none(),
        "the spoofed POSCTL heartbeat was taken for the pilot"
    );
    assert!(
        !f.ticks().any(|t| t.safety == "geofence"),
        "the spoofed position reached the supervisor"
    );
    // Flying on while the spoofer talks, up to the link drop.
    crate::assert_flying_until(&f, "while the spoofer talks", f.at(1.0), f.at(4.0), |_| {
        true
    });
    f.note(&format!(
        "udpin spoofer: {sent} spoofed frames dropped, 0 bytes to the spoofer, no re-pin across 10.5 s of autopilot silence"
    ));
}

/// A hung link task under systemd's watchdog, played by the harness with the shipped
/// unit's numbers (`WatchdogSec=2s`, `RestartSec=1s`, SIGABRT): 4 s after the link comes
/// up the task hangs (`XNAVD_FAULT_LINK_STALL_S`, a debug-build fault hook), no more
/// telemetry is read and no heartbeat leaves. The control loop goes on ticking, so only a
/// watchdog fed by the loop *and* the link task notices: its pings stop, the watchdog
/// kills the daemon 2-3.5 s after the hang. Meanwhile the loop, blind to the vehicle,
/// holds. The autopilot's offboard-loss failsafe takes the vehicle; the restarted daemon
/// (healthy, same companion boot) finds it in a mode it did not ask for and leaves it
/// alone: no mode request, no setpoint. 0 unsafe setpoints throughout.
#[test]
fn hung_link_task_ends_in_a_watchdog_restart_that_leaves_the_failsafe_alone() {
    let mut fl = Flight::new("link_task_hang", models::seeker(), 60.0);
    fl.seed = 23;
    fl.duration_s = 14.0;
    fl.stop_on_outcome = false;
    fl.xnavd_extra = "watchdog_s = 2.0\nrestart_delay_s = 1.0\n\
                      first_start_env = { XNAVD_FAULT_LINK_STALL_S = \"4\" }"
        .into();
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    assert!(
        f.daemon_log.contains("the link task hangs"),
        "the fault was not injected (a release build ignores XNAVD_FAULT_LINK_STALL_S)"
    );
    let note = |kind: &str| {
        f.notes.iter().find(|n| n.kind == kind).unwrap_or_else(|| {
            panic!(
                "no {kind} note: {:?}",
                f.notes.iter().map(|n| &n.kind).collect::<Vec<_>>()
            )
        })
    };
    let kill = note("watchdog_kill");
    let restart = note("xnavd_restarted");
    // The link came up about when the daemon's first HEARTBEAT arrived (script time 0).
    let hang = f.at(4.0);
    let after_hang = kill.t - hang;
    assert!(
        (1.9..3.6).contains(&after_hang),
        "watchdog kill {after_hang:.2} s after the hang ({})",
        kill.detail
    );
    assert!(
        restart.t > kill.t + 0.9,
        "restarted {:.2} s after the kill",
        restart.t - kill.t
    );
    // Blind to the vehicle, the loop holds: no navigating setpoint from a second after the
    // hang (the telemetry limit) until the kill.
    let blind = f.setpoints_in(hang + 1.0, kill.t);
    let flying: Vec<_> = blind.iter().filter(|(_, s)| !s.is_hold()).collect();
    assert!(
        flying.is_empty(),
        "{} of {} setpoints between the hang and the kill were not holds (first at {:.3})",
        flying.len(),
        blind.len(),
        flying.first().map_or(0.0, |(_, s)| s.t)
    );
    // The autopilot's failsafe, and the restarted daemon leaves it in charge.
    let failsafe = f
        .modes
        .iter()
        .find(|m| m.t > kill.t && m.cause == "failsafe")
        .expect("the offboard-loss failsafe after the kill");
    let after = f.setpoints_in(kill.t, f64::INFINITY);
    assert!(
        after.is_empty(),
        "{} setpoints after the watchdog kill (first at {:.3})",
        after.len(),
        after[0].1.t
    );
    let asked = f
        .commands
        .iter()
        .filter(|c| c.t > kill.t && c.command == DO_SET_MODE)
        .count();
    assert_eq!(asked, 0, "the restarted daemon asked for a mode");
    f.note(&format!(
        "hung link task: watchdog kill {after_hang:.2} s after the hang, {} holds while blind, failsafe {} {:.2} s after the kill, restart {:.2} s after it, 0 setpoints and 0 mode requests since",
        blind.len(),
        failsafe.to,
        failsafe.t - kill.t,
        restart.t - kill.t
    ));
}
