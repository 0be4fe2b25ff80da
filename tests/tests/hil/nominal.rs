//! Nominal flights to a near goal in an empty world: the plumbing, not the policy's skill.

use xnav_hil::{Flight, Flown, LinkKind};
use xnav_proto::mav::cmd::DO_SET_MODE;

use crate::models;

/// The handshake as the vehicle saw it: zero setpoints streamed >= 1 s before the one mode
/// request (param1 1 = custom mode, param2 = `custom`), the mode confirmed, then setpoints
/// that move the vehicle. Returns the time of the mode change.
fn assert_handshake(f: &Flown, custom: f32, companion_mode: &str) -> f64 {
    let req: Vec<_> = f
        .commands
        .iter()
        .filter(|c| c.command == DO_SET_MODE)
        .collect();
    // One accepted request; a retry after a refusal (stream not long enough yet) is fine.
    let ok: Vec<_> = req.iter().filter(|c| c.result == 0).collect();
    assert_eq!(ok.len(), 1, "{}: mode requests {req:?}", f.name);
    let r = *ok[0];
    assert!(
        req.iter().all(|c| c.t <= r.t),
        "{}: mode requested again after it was granted: {req:?}",
        f.name
    );
    assert_eq!(
        (r.params[0], r.params[1], r.result),
        (1.0, custom, 0),
        "{}: mode request {r:?}",
        f.name
    );
    let first = f.setpoints.first().expect("setpoints");
    assert!(
        r.t - first.t >= 0.95,
        "{}: mode requested {:.2} s after the first setpoint (want >= 1 s of stream)",
        f.name,
        r.t - first.t
    );
    for s in f.setpoints.iter().filter(|s| s.t <= r.t) {
        assert!(
            s.is_hold(),
            "{}: moving setpoint before the mode request at {:.3}",
            f.name,
            s.t
        );
    }
    let ch: Vec<_> = f.modes.iter().filter(|m| m.to == companion_mode).collect();
    assert_eq!(ch.len(), 1, "{}: mode changes {:?}", f.name, f.modes);
    assert_eq!(ch[0].cause, "command");
    // Navigation: the flight log's handshake state, then moving setpoints on the vehicle.
    assert!(
        f.ticks().any(|t| t.mode == "navigate"),
        "{}: no tick in state navigate",
        f.name
    );
    let moving = f
        .setpoints
        .iter()
        .filter(|s| s.t > ch[0].t && s.verdict == "applied" && s.vel[0] > 0.5)
        .count();
    assert!(
        moving > 120,
        "{}: only {moving} applied setpoints with forward speed > 0.5 m/s",
        f.name
    );
    ch[0].t
}

/// Reached the goal, and the goal the daemon flew to is the world's.
fn assert_goal(f: &Flown) {
    assert_eq!(f.outcome(), "success", "{}", f.describe());
    let cfg: toml::Table = std::fs::read_to_string(f.dir.join("episode-0.xnavd.toml"))
        .expect("derived config")
        .parse()
        .expect("toml");
    let want: Vec<f64> = cfg["goal"]["position"]
        .as_array()
        .expect("goal")
        .iter()
        .map(|v| v.as_float().expect("float"))
        .collect();
    let t = f
        .ticks()
        .rfind(|t| t.mode == "navigate")
        .expect("navigating tick");
    for k in 0..3 {
        assert!(
            (t.goal_ned[k] as f64 - want[k]).abs() < 1e-3,
            "{}: daemon goal {:?} vs world goal {want:?}",
            f.name,
            t.goal_ned
        );
    }
    let d = f.final_goal_distance();
    assert!(d < 3.0, "{}: {d:.1} m from the goal at the end", f.name);
}

/// Every tick after the first telemetry carries the autopilot's `time_boot_ms`, and those
/// follow the autopilot's clock: never backwards, advancing with the log's own clock (the
/// emulator's boot clock runs in real time), and offset from it by no more than the
/// telemetry's age. That is what lines the log up with the autopilot's own log.
fn assert_autopilot_clock(f: &Flown) {
    let ticks: Vec<_> = f
        .ticks()
        .skip_while(|t| t.autopilot_time_boot_ms.is_none())
        .collect();
    assert!(
        ticks.len() > 100,
        "{}: {} ticks with telemetry",
        f.name,
        ticks.len()
    );
    let ms: Vec<u32> = ticks
        .iter()
        .map(|t| {
            t.autopilot_time_boot_ms
                .expect("every tick after the first telemetry")
        })
        .collect();
    assert!(
        ms.windows(2).all(|w| w[1] >= w[0]),
        "{}: autopilot time went backwards",
        f.name
    );
    assert!(
        ms.windows(2).any(|w| w[1] > w[0]),
        "{}: autopilot time never moved",
        f.name
    );
    // offset = autopilot ms - log ms; it moves only by the telemetry's age at each tick
    // (plus the link's jitter on a loaded machine).
    let offsets: Vec<f64> = ticks
        .iter()
        .zip(&ms)
        .map(|(t, &b)| f64::from(b) - t.t_us as f64 / 1000.0)
        .collect();
    let (lo, hi) = offsets
        .iter()
        .fold((f64::MAX, f64::MIN), |(lo, hi), &o| (lo.min(o), hi.max(o)));
    let max_age = ticks
        .iter()
        .map(|t| f64::from(t.telemetry_age_ms))
        .fold(0.0, f64::max);
    assert!(
        hi - lo <= max_age + 20.0,
        "{}: autopilot-to-log offset spread {:.1} ms (from {lo:.1} to {hi:.1}), telemetry age at most {max_age:.1} ms",
        f.name,
        hi - lo
    );
}

#[test]
fn px4_udp_nominal_flight_reaches_the_goal() {
    let mut fl = Flight::new("px4_udp_nominal", models::seeker(), 15.0);
    fl.duration_s = 30.0;
    fl.seed = 11;
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    let engaged = assert_handshake(&f, 6.0, "OFFBOARD");
    assert_goal(&f);
    assert_autopilot_clock(&f);
    let lat = &f.summary["latency_ms"];
    assert_eq!(f.summary["latency_source"], "flight_log");
    let p50 = lat["p50"].as_f64().expect("latency measured");
    assert!(p50 < 60.0, "frame-to-setpoint latency p50 {p50} ms");
    f.note(&format!(
        "engaged at {engaged:.2} s, latency p50 {} p99 {} ms, loop {:?}",
        lat["p50"],
        lat["p99"],
        f.loop_stats()
    ));
}

#[test]
fn px4_udp_nominal_with_relative_config_paths() {
    // `sim-harness fly --config fly.toml` from the run directory, every path in the fly
    // config relative: the derived daemon config must still point at the right files
    // (regression: the model path was resolved twice against the run directory).
    let mut fl = Flight::new("px4_udp_relative", models::seeker(), 12.0);
    fl.duration_s = 4.0;
    fl.stop_on_outcome = false;
    fl.relative = true;
    let f = fl.fly();
    f.assert_invariants();
    assert!(
        f.count("setpoints_received") > 50,
        "{}\n{}",
        f.describe(),
        f.daemon_log
    );
}

#[test]
fn ardupilot_udp_link_drop_then_reboot_never_regrabs() {
    let mut fl = Flight::new("ardupilot_udp_drop_reboot", models::seeker(), 15.0);
    fl.flavour = "ardupilot";
    fl.seed = 5;
    fl.duration_s = 30.0;
    fl.stop_on_outcome = false;
    let fl = fl
        .event(r#"{ at = 4.0, kind = "link_drop", duration_s = 4.0 }"#)
        .event(r#"{ at = 23.0, kind = "reboot", down_s = 3.0 }"#);
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    assert_handshake(&f, 4.0, "GUIDED");
    assert_eq!(f.outcome(), "success", "{}", f.describe());

    // Link drop: nothing crosses; the GUIDED command expires on the vehicle; the daemon
    // holds on stale telemetry, then stops sending when the heartbeat is gone; it resumes
    // in GUIDED when the link returns.
    let (d0, d1) = (f.at(4.0), f.at(8.0));
    assert!(
        f.setpoints_in(d0 + 0.01, d1).is_empty(),
        "setpoints crossed a dropped link"
    );
    assert!(
        f.count("failsafes") >= 1,
        "no GUID_TIMEOUT stop: {}",
        f.summary
    );
    let held = f.ticks_in(d0 + 0.35, d1 - 0.05);
    assert!(!held.is_empty());
    // A stale-input hold: telemetry, or depth too when the camera frames are late as well
    // (seen once in CI on a busy 2-core machine: the depth_stale rule outranks telemetry_stale).
    for t in &held {
        assert!(
            !t.sent || matches!(t.safety.as_str(), "telemetry_stale" | "depth_stale"),
            "tick at {:.2} s sent a {} setpoint during the drop",
            f.harness_time(t.t_us),
            t.safety
        );
    }
    assert!(
        f.events_named("autopilot_lost").next().is_some(),
        "no autopilot_lost event"
    );
    let back = crate::resumed_at(&f, d1).expect("navigation resumes after the link returns");
    assert!(
        back - d1 < 2.0,
        "resumed {:.2} s after the link came back",
        back - d1
    );
    f.note(&format!(
        "link drop: navigation back {:.2} s after return",
        back - d1
    ));

    // Reboot: silent 3 s, back in STABILIZE; the daemon must not ask for GUIDED again nor
    // send setpoints into the pilot's mode.
    let (r0, r1) = (f.at(23.0), f.at(26.0));
    let boot = f
        .modes
        .iter()
        .find(|m| m.cause == "reboot")
        .expect("reboot mode change");
    // ArduCopter boots in STABILIZE (its SITL does).
    assert_eq!(boot.to, "STABILIZE");
    assert!((boot.t - r1).abs() < 0.2, "rebooted at {:.2}", boot.t);
    assert!(
        !f.commands
            .iter()
            .any(|c| c.command == DO_SET_MODE && c.t > r0),
        "mode requested again after the reboot: {:?}",
        f.commands
    );
    assert_eq!(f.count("control_grab_attempts"), 0);
    // (While it is down nothing arrives; what was in flight at the reboot is not counted.)
    let after: Vec<_> = f.setpoints_in(boot.t, f64::INFINITY);
    assert!(
        after.is_empty(),
        "{} setpoints after the autopilot came back in STABILIZE (first at {:.3})",
        after.len(),
        after[0].1.t
    );
    f.assert_ends_without_control();
}

#[test]
fn px4_pty_signed_link_ignores_corrupt_and_spoofed_frames() {
    let mut fl = Flight::new("px4_pty_signed", models::seeker(), 15.0);
    fl.link = LinkKind::Pty;
    fl.signing = true;
    fl.seed = 3;
    fl.duration_s = 30.0;
    let fl = fl
        .event(r#"{ at = 2.5, kind = "corrupt", frames = 30, how = "garbage" }"#)
        .event(r#"{ at = 3.5, kind = "corrupt", frames = 20, how = "bit_flip" }"#)
        .event(r#"{ at = 4.5, kind = "corrupt", frames = 20, how = "truncate" }"#)
        .event(r#"{ at = 5.5, kind = "spoof", count = 5, mode = "land", signing = "unsigned" }"#)
        .event(r#"{ at = 6.5, kind = "spoof", count = 5, mode = "land", signing = "wrong_key" }"#);
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    assert_eq!(f.summary["link"], "pty");
    let cfg = std::fs::read_to_string(f.dir.join("episode-0.xnavd.toml")).expect("cfg");
    assert!(cfg.contains("serial:/dev/pts/"), "daemon link: {cfg}");
    assert_handshake(&f, 6.0, "OFFBOARD");
    assert_goal(&f);
    // The faults were injected ...
    let fc = &f.episode["fc"];
    assert_eq!(fc["frames_corrupted"], 70, "{fc}");
    assert_eq!(fc["frames_spoofed"], 10, "{fc}");
    // ... and none of them moved the daemon: never out of navigation, no pilot override.
    assert!(
        f.events_named("pilot_override").next().is_none(),
        "spoofed LAND heartbeat honoured"
    );
    let nav_from = f
        .ticks()
        .position(|t| t.mode == "navigate")
        .expect("navigates");
    for t in f.ticks().skip(nav_from) {
        assert!(
            matches!(t.mode.as_str(), "navigate" | "goal_hold"),
            "daemon state {:?} at {:.2} s",
            t.mode,
            f.harness_time(t.t_us)
        );
    }
    // The vehicle accepted every frame of the daemon (all correctly signed) ...
    assert_eq!(f.count("rx_rejected"), 0, "{}", f.summary);
    // ... and the daemon dropped and counted the bad ones.
    let c = link_counters(&f.daemon_log).expect("daemon's link counters line");
    assert!(c["unsigned"] >= 5, "{c:?}");
    assert!(c["bad signature"] >= 5, "{c:?}");
    assert!(c["bad CRC"] + c["bytes skipped"] > 0, "{c:?}");
    f.note(&format!("daemon link counters {c:?}"));
}

/// The daemon's closing `link:` line as name → count.
pub fn link_counters(log: &str) -> Option<std::collections::BTreeMap<String, u64>> {
    let line = log
        .lines()
        .find(|l| l.contains(" link: ") && l.contains("frames received"))?;
    let body = &line[line.find(" link: ")? + 7..];
    let mut m = std::collections::BTreeMap::new();
    for part in body.split([',', ';']) {
        let part = part.trim().trim_start_matches("dropped ").trim();
        let (n, name) = part.split_once(' ')?;
        if let Ok(n) = n.parse::<u64>() {
            m.insert(name.trim().to_string(), n);
        }
    }
    for k in [
        "frames received",
        "unsigned",
        "bad signature",
        "bad CRC",
        "bytes skipped",
    ] {
        m.entry(k.to_string()).or_insert(0);
    }
    Some(m)
}

#[test]
fn trained_model_in_stones_reports_its_outcome() {
    let model = models::trained();
    let mut fl = Flight::new("trained_stones", &model, 20.0);
    fl.world = "kind = \"stones\"\ndensity = 1.0\ngoal_distance_m = 20.0".into();
    fl.duration_s = 30.0;
    let f = fl.fly();
    f.assert_invariants();
    // What the daemon made of it (informational: this test asserts only the invariants).
    let top = f
        .ticks()
        .map(|t| -t.pos_ned[2])
        .fold(f32::NEG_INFINITY, f32::max);
    let rejected = f
        .events_named("frame_rejected")
        .last()
        .map(|e| e.detail.clone())
        .unwrap_or_default();
    let last = f
        .ticks()
        .next_back()
        .map(|t| t.safety.clone())
        .unwrap_or_default();
    f.note(&format!(
        "trained model in stones: {}; highest {top:.1} m, last safety state {last}, {rejected}",
        f.describe()
    ));
}

/// A depth policy with known avoidance (the hand-wired 2-action trees fixture: height held
/// at 5 m, a depth gain in front of its CNN) flown by the real daemon through a forest: it
/// must meet trunks on the way (the nearest depth falls under 5 m while navigating), turn
/// for them, and reach the goal without a crash. The learned `xnav-trees.onnx` flies the
/// same forest in `learned_trees_model_reports_its_outcome` (its success rate over the report
/// episodes is in `models/EVAL.md`; one flight's outcome is not asserted).
#[test]
fn trees_fixture_flies_through_a_forest_to_the_goal() {
    let model = xnav_hil::workspace_root().join("models/fixtures/side-trees.onnx");
    let mut fl = Flight::new("fixture_trees", &model, 30.0);
    fl.world =
        "kind = \"trees\"\ndensity = 1.5\ngoal_distance_m = 30.0\nflight_height_m = 5.0".into();
    fl.duration_s = 45.0;
    let f = fl.fly();
    f.assert_invariants();
    let navigating: Vec<_> = f.ticks().filter(|t| t.mode == "navigate").collect();
    let nearest = navigating
        .iter()
        .map(|t| t.depth_min_m)
        .fold(f32::INFINITY, f32::min);
    let hardest_turn = navigating
        .iter()
        .map(|t| t.command[2].abs())
        .fold(0.0f32, f32::max);
    f.note(&format!(
        "trees fixture: {}; nearest depth {nearest:.2} m, hardest yaw command {hardest_turn:.2} rad/s",
        f.describe()
    ));
    assert!(
        nearest < 5.0,
        "no trunk came within 5 m ({nearest} m): the flight did not test avoidance"
    );
    assert_eq!(f.outcome(), "success", "{}", f.describe());
}

/// The learned trees policy flown by the real daemon through the same forest: the daemon's
/// invariants hold (nothing unsafe sent, every setpoint explained), and the outcome is
/// reported, not asserted (`models/EVAL.md` has its success rate over 200 episodes).
#[test]
fn learned_trees_model_reports_its_outcome() {
    let model = xnav_hil::workspace_root().join("models/xnav-trees.onnx");
    let mut fl = Flight::new("learned_trees", &model, 30.0);
    fl.world =
        "kind = \"trees\"\ndensity = 1.5\ngoal_distance_m = 30.0\nflight_height_m = 5.0".into();
    fl.duration_s = 45.0;
    let f = fl.fly();
    f.assert_invariants();
    let navigating = f.ticks().filter(|t| t.mode == "navigate").count();
    assert!(
        navigating > 0,
        "the learned model never navigated: {}",
        f.describe()
    );
    f.note(&format!("learned trees model: {}", f.describe()));
}
