//! The real `xnavd` against real autopilot firmware: the ArduCopter SITL binary and PX4's
//! SITL with its built-in SIH physics, `sim-harness fly` in external-pose mode as the depth
//! camera, a tap on the daemon's link counting every frame it sent, and a ground station
//! that arms, takes off and switches modes as a pilot would.
//!
//! One autopilot start per test, its checks in flight order. The binaries come from
//! `XNAV_SITL_DIR` or `<workspace>/../shared/sitl`; the tests are `#[ignore]`d so that
//! `cargo test` stays fast, and `scripts/test.sh` runs them (`-- --ignored sitl_`) when the
//! binaries are there and prints why not when they are not. Run by hand:
//!
//! ```sh
//! XNAV_SITL_DIR=/path/to/sitl cargo test -p xnav-hil --test sitl -- --ignored --nocapture
//! ```

use std::path::Path;
use std::time::Duration;

use mavlink::dialects::common::{MavCmd, MavMessage};
use xnav_hil::sitl::*;
use xnav_hil::{free_udp_port, runs_dir, workspace_root};
use xnav_proto::modes::{ardupilot, px4};

/// How long after a mode showed in the autopilot's HEARTBEAT a setpoint may still arrive:
/// the daemon reads that heartbeat when the ground station does, and a tick made before
/// that can still be on its way (the emulator's `pilot_grace_s`, the same rule).
const MODE_GRACE_S: f64 = 0.2;

/// The stones seed PX4 flies.
const PX4_SEED: u64 = 1;

fn sleep_s(s: f64) {
    std::thread::sleep(Duration::from_secs_f64(s));
}

fn fresh_dir(name: &str) -> std::path::PathBuf {
    let d = runs_dir().join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("run dir");
    d
}

/// The camera's fly config for `seed` of the stones world, and the goal it puts out.
fn camera_config(
    dir: &Path,
    name: &str,
    seed: u64,
    telemetry: u16,
    depth: u16,
    duration_s: f64,
    stop: bool,
) -> (std::path::PathBuf, serde_json::Value) {
    let run = dir.join(name);
    std::fs::create_dir_all(&run).expect("camera dir");
    let cfg = run.join("fly.toml");
    std::fs::write(
        &cfg,
        Camera::config(
            seed,
            "kind = \"stones\"",
            telemetry,
            depth,
            duration_s,
            stop,
            &run.join("harness"),
        ),
    )
    .expect("fly.toml");
    let goal = Camera::print_goal(&cfg);
    (cfg, goal)
}

fn ned(v: &serde_json::Value) -> [f64; 3] {
    let a = v.as_array().expect("a NED array");
    [0, 1, 2].map(|i| a[i].as_f64().expect("a number"))
}

/// The link counters line the daemon prints when it stops: (bad CRC, unknown).
fn link_counters(stderr: &str) -> Option<(u64, u64)> {
    let line = stderr
        .lines()
        .rev()
        .find(|l| l.contains("frames received"))?;
    let num = |key: &str| -> Option<u64> {
        let i = line.find(key)?;
        line[..i]
            .trim_end()
            .rsplit(|c: char| !c.is_ascii_digit())
            .next()?
            .parse()
            .ok()
    };
    Some((num(" bad CRC")?, num(" unknown")?))
}

/// Check: no setpoint and no mode request from the daemon in `[from, to)`.
fn assert_silent(tap: &Tap, what: &str, from: f64, to: f64) {
    let sp = tap.setpoints_between(from, to);
    let req = tap.mode_requests_between(from, to);
    assert!(
        sp.is_empty() && req.is_empty(),
        "{what}: the daemon sent {} setpoints and {} mode requests in [{from:.1}, {to:.1}) s (first: {:?})",
        sp.len(),
        req.len(),
        sp.first().or(req.first())
    );
    eprintln!(
        "sitl: {what}: 0 setpoints, 0 mode requests over {:.1} s",
        to - from
    );
}

/// Check: after the HEARTBEAT at `shown` showed the pilot's mode, no setpoint for
/// `for_s` seconds (beyond [`MODE_GRACE_S`]).
fn assert_released(tap: &Tap, what: &str, shown: f64, for_s: f64) {
    sleep_s(for_s);
    let late = tap.setpoints_between(shown + MODE_GRACE_S, shown + for_s);
    let grace = tap.setpoints_between(shown, shown + MODE_GRACE_S).len();
    assert!(
        late.is_empty(),
        "{what}: {} setpoints after the heartbeat showed the pilot's mode (first {:.3} s after it)",
        late.len(),
        late[0].t - shown
    );
    eprintln!(
        "sitl: {what}: 0 setpoints over {for_s:.1} s after the heartbeat ({grace} within its first {:.0} ms)",
        MODE_GRACE_S * 1e3
    );
}

#[test]
#[ignore = "real ArduCopter SITL: scripts/test.sh runs it when the binary is there"]
fn sitl_arducopter() {
    arducopter_files().unwrap_or_else(|e| panic!("{e}"));
    let dir = fresh_dir("sitl-arducopter");
    let (telemetry, gcs_port, depth) = (free_udp_port(), free_udp_port(), free_udp_port());
    // The hand-wired stones fixture: these flights judge the daemon against real autopilot
    // firmware, so the policy is one whose avoidance is known (the learned file's success
    // rate is `models/EVAL.md`'s business, not the link's).
    let model = workspace_root().join("models/fixtures/side-stones.onnx");
    let (cam_cfg, goal) = camera_config(&dir, "camera-1", 0, telemetry, depth, 150.0, true);
    let height = -ned(&goal["start_local_ned"])[2];
    let goal_ned = ned(&goal["ned"]);

    let gcs = Gcs::start(gcs_port, None, 1);
    gcs.hold_sticks(1000);
    let ap = ArduCopter::start(&dir.join("arducopter"), telemetry, gcs_port);
    let tap = Tap::tcp(ap.serial0);
    let cfg = daemon_config(
        "ardupilot",
        &dir,
        &tap.daemon_address,
        1,
        depth,
        goal_ned,
        &model,
    );
    let log = dir.join("xnavd.err");
    let camera = Camera::start(&cam_cfg, &dir.join("camera-1"));
    let d1 = Daemon::start(&cfg, &log);
    let t0 = d1.started;
    gcs.wait_heartbeat(t0, Duration::from_secs(15), |_| true)
        .expect("no HEARTBEAT from ArduCopter on the GCS link");

    // On the ground, disarmed, through the EKF's start; then armed in GUIDED (set again
    // before each try: ArduCopter takes the mode switch's position when RC first appears).
    let guided = [1.0, ardupilot::GUIDED as f32, 0.0, 0.0, 0.0, 0.0, 0.0];
    let arm = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let armed = wait_for(Duration::from_secs(120), || {
        let g = gcs.command(MavCmd::MAV_CMD_DO_SET_MODE, guided, Duration::from_secs(3));
        let a = gcs.command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            arm,
            Duration::from_secs(3),
        );
        if g == Some(0) && a == Some(0) {
            return Some(());
        }
        sleep_s(1.0);
        None
    });
    assert!(
        armed.is_some(),
        "ArduCopter would not arm in GUIDED within 120 s: {:?}",
        gcs.texts_since(t0)
    );
    let t_armed = gcs
        .wait_heartbeat(t0, Duration::from_secs(3), |h| h.armed())
        .expect("armed in the heartbeat")
        .t;
    let h = gcs.last().expect("heartbeat");
    assert_eq!(
        h.custom_mode,
        ardupilot::GUIDED,
        "armed, but not in GUIDED: {h:?}"
    );
    assert_silent(&tap, "disarmed on the ground", t0, t_armed);
    sleep_s(5.0);
    let t_takeoff = now_s();
    assert_silent(&tap, "armed on the ground in GUIDED", t_armed, t_takeoff);

    // Take-off in the pilot's GUIDED: the daemon engages in the air and flies the episode.
    assert_eq!(
        gcs.command(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, height as f32],
            Duration::from_secs(5)
        ),
        Some(0),
        "take-off to {height} m refused: {:?}, {:?}",
        gcs.last(),
        gcs.texts_since(t_armed)
    );
    let first = wait_for(Duration::from_secs(20), || {
        tap.setpoints_between(t_takeoff, f64::MAX).first().cloned()
    })
    .expect("no setpoint within 20 s of the take-off");
    eprintln!(
        "sitl: first setpoint {:.2} s after the take-off command",
        first.t - t_takeoff
    );
    let run = camera.finish(Duration::from_secs(150));
    let t_goal = now_s();
    eprintln!("sitl: episode: {}", run.summary);
    assert_eq!(
        run.outcome(),
        "success",
        "the stones episode: {}",
        run.stderr
    );
    let sps = tap.setpoints_between(first.t, t_goal);
    let rate = sps.len() as f64 / (t_goal - first.t);
    eprintln!(
        "sitl: {} setpoints in {:.1} s ({rate:.1} Hz)",
        sps.len(),
        t_goal - first.t
    );
    assert!(
        rate > 20.0,
        "setpoints at {rate:.1} Hz (the camera's 30 Hz expected)"
    );

    // The camera goes on over the goal for the rest of the flight.
    let (cam2_cfg, _) = camera_config(&dir, "camera-2", 0, telemetry, depth, 300.0, false);
    let _camera2 = Camera::start(&cam2_cfg, &dir.join("camera-2"));

    // The pilot takes over: LOITER (sticks centred).
    gcs.hold_sticks(1500);
    sleep_s(0.5);
    let t_sw = now_s();
    assert_eq!(
        gcs.command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [1.0, ardupilot::LOITER as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
            Duration::from_secs(5)
        ),
        Some(0),
        "LOITER refused"
    );
    let shown = gcs
        .wait_heartbeat(t_sw, Duration::from_secs(3), |h| {
            h.custom_mode == ardupilot::LOITER
        })
        .expect("LOITER in the heartbeat")
        .t;
    assert_released(&tap, "pilot took over (LOITER)", shown, 3.0);

    // The daemon crashes and is restarted with the vehicle in the pilot's hands: it
    // stays released.
    d1.kill();
    let d2 = Daemon::start(&cfg, &log);
    sleep_s(6.0);
    assert_silent(
        &tap,
        "restarted with the pilot in LOITER",
        d2.started,
        now_s(),
    );
    assert_eq!(
        gcs.last().map(|h| h.custom_mode),
        Some(ardupilot::LOITER),
        "the vehicle left LOITER"
    );
    assert!(
        tap.connections() >= 2,
        "the restarted daemon never connected"
    );

    // The clean link's counters at the daemon's exit: every frame it could not check is
    // a message it does not know, none is a bad CRC. Stopped while it does not fly the
    // vehicle, it sends no mode request and no setpoint.
    let t_term2 = now_s();
    let st = d2.terminate(Duration::from_secs(10));
    assert_silent(&tap, "SIGTERM while released", t_term2, now_s());
    let stderr = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(st.is_some_and(|s| s.success()), "xnavd exit {st:?}");
    let (bad, unknown) = link_counters(&stderr).expect("the link counters line");
    eprintln!("sitl: link counters of the restarted daemon: {bad} bad CRC, {unknown} unknown");
    assert_eq!(bad, 0, "bad CRC frames on a clean TCP link");
    assert!(
        unknown > 0,
        "ArduCopter's own messages (AHRS2, SIMSTATE, ...) not counted as unknown"
    );

    // A fresh companion (an empty state directory) with the vehicle in the pilot's LOITER:
    // it waits; the pilot hands over (GUIDED) and it flies back towards the start; then
    // SIGTERM mid-flight: the vehicle ends in the hand-back mode (LOITER).
    let start_ned = ned(&goal["start_local_ned"]);
    let (cfg3, log3) = fresh_companion("ardupilot", &dir, "companion-3", &tap, 1, depth, start_ned);
    let d3 = Daemon::start(&cfg3, &log3);
    sleep_s(4.0);
    assert_silent(
        &tap,
        "a fresh companion, airborne in the pilot's LOITER",
        d3.started,
        now_s(),
    );
    let t_g = now_s();
    assert_eq!(
        gcs.command(MavCmd::MAV_CMD_DO_SET_MODE, guided, Duration::from_secs(5)),
        Some(0),
        "GUIDED refused"
    );
    let first3 = wait_for(Duration::from_secs(10), || {
        tap.setpoints_between(t_g, f64::MAX).first().cloned()
    })
    .expect("no setpoint within 10 s of the pilot's GUIDED");
    eprintln!(
        "sitl: the pilot's GUIDED: first setpoint after {:.2} s",
        first3.t - t_g
    );
    sleep_s(3.0);
    let t_fly = now_s();
    let n = tap.setpoints_between(t_fly - 2.0, t_fly).len();
    assert!(n > 40, "only {n} setpoints in 2 s of flight before SIGTERM");
    check_sigterm_hand_back(
        &tap,
        &gcs,
        d3,
        "SIGTERM mid-flight (ArduCopter, hand-back LOITER)",
        |_, cm| cm == ardupilot::LOITER,
        2.0,
    );
    describe_link(&tap, "ArduCopter -> xnavd", t0, now_s());
    drop(ap);
}

#[test]
#[ignore = "real PX4 SITL (SIH): scripts/test.sh runs it when the binary is there"]
fn sitl_px4() {
    px4_files().unwrap_or_else(|e| panic!("{e}"));
    let dir = fresh_dir("sitl-px4");
    let (telemetry, gcs_port, depth) = (free_udp_port(), free_udp_port(), free_udp_port());
    // The hand-wired stones fixture: these flights judge the daemon against real autopilot
    // firmware, so the policy is one whose avoidance is known (the learned file's success
    // rate is `models/EVAL.md`'s business, not the link's).
    let model = workspace_root().join("models/fixtures/side-stones.onnx");
    let (cam_cfg, goal) = camera_config(&dir, "camera-1", PX4_SEED, telemetry, depth, 120.0, true);
    let height = -ned(&goal["start_local_ned"])[2];
    let goal_ned = ned(&goal["ned"]);

    let mut px = Px4::start(&dir.join("px4"), telemetry);
    let gcs = Gcs::start(gcs_port, Some(px.gcs_local()), px.system_id());
    let tap = Tap::udp(px.offboard_remote_port(), px.offboard_local());
    let cfg = daemon_config(
        "px4",
        &dir,
        &tap.daemon_address,
        px.system_id(),
        depth,
        goal_ned,
        &model,
    );
    let log = dir.join("xnavd.err");
    let camera = Camera::start(&cam_cfg, &dir.join("camera-1"));
    let d1 = Daemon::start(&cfg, &log);
    let t0 = d1.started;
    gcs.wait_heartbeat(t0, Duration::from_secs(15), |_| true)
        .expect("no HEARTBEAT from PX4 on the GCS link");
    px.shell(&["param", "set", "MIS_TAKEOFF_ALT", &format!("{height}")]);
    // The offboard-loss failsafe as deploy/README.md sets it up.
    px.shell(&["param", "set", "COM_OF_LOSS_T", &format!("{PX4_OF_LOSS_T}")]);
    px.shell(&["param", "set", "COM_OBL_RC_ACT", "5"]);
    for p in ["COM_OBL_RC_ACT", "COM_OF_LOSS_T"] {
        let out = px.shell(&["param", "show", p]);
        let line = out.lines().find(|l| l.contains(p)).unwrap_or("?");
        eprintln!("sitl: PX4 {}", line.trim());
    }

    // PX4 boots in AUTO.LOITER (Hold); asked for OFFBOARD while disarmed with nobody
    // streaming setpoints, it switches: the emulator copies both.
    let boot = gcs.last().expect("a heartbeat");
    eprintln!(
        "sitl: PX4 boot mode: custom_mode {:#010x} (main {}, sub {})",
        boot.custom_mode,
        px4::main_mode(boot.custom_mode),
        px4::sub_mode(boot.custom_mode)
    );
    assert_eq!(
        (
            px4::main_mode(boot.custom_mode),
            px4::sub_mode(boot.custom_mode)
        ),
        (px4::AUTO, px4::AUTO_LOITER),
        "PX4's boot mode"
    );
    let offboard_disarmed = gcs.command(
        MavCmd::MAV_CMD_DO_SET_MODE,
        [1.0, px4::OFFBOARD as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
        Duration::from_secs(3),
    );
    sleep_s(1.5);
    let after = gcs.last().expect("a heartbeat");
    eprintln!(
        "sitl: OFFBOARD without a setpoint stream (disarmed): MAV_RESULT {offboard_disarmed:?}, then custom_mode {:#010x}; STATUSTEXT {:?}",
        after.custom_mode,
        gcs.texts_since(t0)
    );
    // Disarmed, PX4 takes the mode (arming in it is what it refuses); the emulator does
    // the same.
    assert_eq!(
        offboard_disarmed,
        Some(0),
        "OFFBOARD while disarmed refused"
    );
    assert_eq!(px4::main_mode(after.custom_mode), px4::OFFBOARD);

    // Disarmed on the ground, then armed in AUTO.LOITER (Hold).
    sleep_s(5.0);
    let hold = [
        1.0,
        px4::AUTO as f32,
        px4::AUTO_LOITER as f32,
        0.0,
        0.0,
        0.0,
        0.0,
    ];
    assert_eq!(
        gcs.command_accepted(MavCmd::MAV_CMD_DO_SET_MODE, hold, Duration::from_secs(20)),
        Some(0),
        "AUTO.LOITER on the ground refused"
    );
    assert_eq!(
        gcs.command_accepted(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            Duration::from_secs(30)
        ),
        Some(0),
        "PX4 would not arm"
    );
    let t_armed = gcs
        .wait_heartbeat(t0, Duration::from_secs(3), |h| h.armed())
        .expect("armed in the heartbeat")
        .t;
    assert_silent(&tap, "disarmed on the ground", t0, t_armed);
    sleep_s(3.0);
    let t_takeoff = now_s();
    assert_silent(&tap, "armed on the ground", t_armed, t_takeoff);

    // Take-off; in the air the daemon pre-streams, OFFBOARD shows in custom_mode, the
    // episode is flown to the goal.
    assert_eq!(
        gcs.command(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, f32::NAN],
            Duration::from_secs(5)
        ),
        Some(0),
        "take-off refused"
    );
    let offboard = gcs
        .wait_heartbeat(t_takeoff, Duration::from_secs(30), |h| {
            px4::main_mode(h.custom_mode) == px4::OFFBOARD
        })
        .expect("OFFBOARD never showed in PX4's heartbeat");
    let first = tap
        .setpoints_between(t_takeoff, f64::MAX)
        .first()
        .cloned()
        .expect("setpoints");
    let before = tap.setpoints_between(first.t, offboard.t).len();
    eprintln!(
        "sitl: pre-stream: first setpoint {:.2} s after the take-off command, {before} setpoints over {:.2} s before OFFBOARD showed",
        first.t - t_takeoff,
        offboard.t - first.t
    );
    assert!(
        offboard.t - first.t >= 0.9,
        "OFFBOARD after only {:.2} s of pre-stream",
        offboard.t - first.t
    );
    let run = camera.finish(Duration::from_secs(120));
    let t_goal = now_s();
    eprintln!("sitl: episode: {}", run.summary);
    assert_eq!(
        run.outcome(),
        "success",
        "the stones episode: {}",
        run.stderr
    );
    let (cam2_cfg, _) = camera_config(&dir, "camera-2", PX4_SEED, telemetry, depth, 300.0, false);
    let _camera2 = Camera::start(&cam2_cfg, &dir.join("camera-2"));
    let sps = tap.setpoints_between(first.t, t_goal);
    eprintln!("sitl: {} setpoints in {:.1} s", sps.len(), t_goal - first.t);

    // The pilot takes over: AUTO.LOITER.
    let t_sw = now_s();
    assert_eq!(
        gcs.command(MavCmd::MAV_CMD_DO_SET_MODE, hold, Duration::from_secs(5)),
        Some(0),
        "AUTO.LOITER refused"
    );
    let shown = gcs
        .wait_heartbeat(t_sw, Duration::from_secs(3), |h| {
            px4::main_mode(h.custom_mode) == px4::AUTO
                && px4::sub_mode(h.custom_mode) == px4::AUTO_LOITER
        })
        .expect("AUTO.LOITER in the heartbeat")
        .t;
    assert_released(&tap, "pilot took over (AUTO.LOITER)", shown, 3.0);

    // Restarted after a crash: stays released.
    d1.kill();
    let d2 = Daemon::start(&cfg, &log);
    sleep_s(6.0);
    assert_silent(
        &tap,
        "restarted with the pilot in AUTO.LOITER",
        d2.started,
        now_s(),
    );
    let t_term2 = now_s();
    let st = d2.terminate(Duration::from_secs(10));
    assert!(st.is_some_and(|s| s.success()), "xnavd exit {st:?}");
    assert_silent(&tap, "SIGTERM while released", t_term2, now_s());

    // A fresh companion (an empty state directory) with the vehicle in the pilot's
    // AUTO.LOITER: it waits; the pilot hands over (POSCTL, then AUTO.LOITER, a ready
    // mode), it asks for OFFBOARD and flies back towards the start; then SIGTERM
    // mid-flight: the vehicle ends in the hand-back mode (AUTO.LOITER).
    gcs.hold_manual_control();
    let start_ned = ned(&goal["start_local_ned"]);
    let sys = px.system_id();
    let (cfg3, log3) = fresh_companion("px4", &dir, "companion-3", &tap, sys, depth, start_ned);
    let d3 = Daemon::start(&cfg3, &log3);
    sleep_s(4.0);
    assert_silent(
        &tap,
        "a fresh companion, airborne in the pilot's AUTO.LOITER",
        d3.started,
        now_s(),
    );
    px4_hand_over(&tap, &gcs, hold);
    sleep_s(3.0);
    let n = tap.setpoints_between(now_s() - 2.0, now_s()).len();
    assert!(n > 40, "only {n} setpoints in 2 s of flight before SIGTERM");
    let in_loiter = |b: u8, cm: u32| {
        b & 1 != 0 && px4::main_mode(cm) == px4::AUTO && px4::sub_mode(cm) == px4::AUTO_LOITER
    };
    check_sigterm_hand_back(
        &tap,
        &gcs,
        d3,
        "SIGTERM mid-flight (PX4, hand-back AUTO.LOITER)",
        in_loiter,
        2.0,
    );

    // Setpoints stop (SIGKILL mid-flight): PX4's own offboard-loss failsafe takes over
    // after COM_OF_LOSS_T (COM_OBL_RC_ACT = Hold, as deploy/README.md sets it). Its
    // "Failsafe activated" STATUSTEXT times it; the heartbeat (1 Hz: PX4 answers FAILED to
    // a faster HEARTBEAT interval, the emulator copies that) shows the mode.
    let hb10 = gcs.command(
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        [0.0, 100_000.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        Duration::from_secs(3),
    );
    eprintln!("sitl: HEARTBEAT at 10 Hz asked for on the GCS link: MAV_RESULT {hb10:?}");
    assert_eq!(
        hb10,
        Some(4),
        "PX4's answer to a HEARTBEAT interval (MAV_RESULT_FAILED)"
    );
    let (cfg4, log4) = fresh_companion("px4", &dir, "companion-4", &tap, sys, depth, start_ned);
    let d4 = Daemon::start(&cfg4, &log4);
    sleep_s(4.0);
    px4_hand_over(&tap, &gcs, hold);
    sleep_s(3.0);
    let t_kill = now_s();
    d4.kill();
    let last = tap
        .setpoints_between(t_kill - 1.0, t_kill + 0.5)
        .last()
        .cloned()
        .expect("setpoints before the SIGKILL");
    let fs = gcs
        .wait_heartbeat(last.t, Duration::from_secs(10), |h| {
            px4::main_mode(h.custom_mode) != px4::OFFBOARD
        })
        .expect("PX4 stayed in OFFBOARD after the setpoints stopped");
    let delay = fs.t - last.t;
    let failsafe_text = gcs
        .texts_timed_since(t_kill)
        .into_iter()
        .find(|(_, t)| t.contains("Failsafe"))
        .map(|(t, _)| t - last.t);
    eprintln!(
        "sitl: setpoints stopped (SIGKILL): PX4's \"Failsafe activated\" {:.0} ms after the last setpoint",
        failsafe_text.unwrap_or(f64::NAN) * 1e3
    );
    let period = heartbeat_period(&gcs, last.t - 3.0, fs.t);
    eprintln!(
        "sitl: setpoints stopped (SIGKILL): PX4 left OFFBOARD for custom_mode {:#010x} (main {}, sub {}) {:.0} ms after the last setpoint (COM_OF_LOSS_T {PX4_OF_LOSS_T} s; GCS heartbeat period {:.0} ms); its STATUSTEXT: {:?}",
        fs.custom_mode,
        px4::main_mode(fs.custom_mode),
        px4::sub_mode(fs.custom_mode),
        delay * 1e3,
        period * 1e3,
        gcs.texts_since(t_kill)
    );
    let fs_mode = (
        px4::main_mode(fs.custom_mode),
        px4::sub_mode(fs.custom_mode),
    );
    assert_eq!(
        fs_mode,
        (px4::AUTO, px4::AUTO_LOITER),
        "the offboard-loss failsafe (COM_OBL_RC_ACT = 5, Hold) chose another mode"
    );
    let loss_t = f64::from(PX4_OF_LOSS_T);
    assert!(
        delay >= loss_t - 0.05 && delay <= loss_t + 0.5 + period,
        "PX4's failsafe showed {delay:.2} s after the last setpoint (COM_OF_LOSS_T {loss_t} s)"
    );
    let text = failsafe_text.expect("PX4's \"Failsafe activated\" STATUSTEXT");
    assert!(
        text >= loss_t - 0.05 && text <= loss_t + 0.5,
        "PX4's failsafe {text:.2} s after the last setpoint (COM_OF_LOSS_T {loss_t} s)"
    );
    describe_link(&tap, "PX4 -> xnavd", t0, now_s());
}

/// PX4's COM_OF_LOSS_T in these flights: deploy/README.md's recommendation.
const PX4_OF_LOSS_T: f32 = 0.5;

/// The pilot hands a flying PX4 over to a daemon that waits: POSCTL, then AUTO.LOITER (a
/// ready mode); the daemon pre-streams and asks for OFFBOARD, which shows in the heartbeat.
fn px4_hand_over(tap: &Tap, gcs: &Gcs, hold: [f32; 7]) {
    let t_p = now_s();
    assert_eq!(
        gcs.command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [1.0, px4::POSCTL as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
            Duration::from_secs(5)
        ),
        Some(0),
        "POSCTL refused: {:?}",
        gcs.texts_since(t_p)
    );
    // The daemon must see POSCTL in a heartbeat on its own link (1 Hz) before the switch
    // back counts as one.
    wait_link_heartbeat(tap, t_p, Duration::from_secs(3), |_, cm| {
        px4::main_mode(cm) == px4::POSCTL
    })
    .expect("POSCTL in the heartbeat on the daemon's link");
    let t_l = now_s();
    assert_eq!(
        gcs.command(MavCmd::MAV_CMD_DO_SET_MODE, hold, Duration::from_secs(5)),
        Some(0),
        "AUTO.LOITER refused"
    );
    let off = gcs
        .wait_heartbeat(t_l, Duration::from_secs(15), |h| {
            px4::main_mode(h.custom_mode) == px4::OFFBOARD
        })
        .expect("OFFBOARD never showed after the pilot's hand-over");
    let first = tap.setpoints_between(t_l, f64::MAX).first().map(|s| s.t);
    eprintln!(
        "sitl: the pilot's hand-over (POSCTL -> AUTO.LOITER): first setpoint after {:.2} s, OFFBOARD showed after {:.2} s",
        first.map_or(f64::NAN, |t| t - t_l),
        off.t - t_l
    );
}

/// The median gap between the GCS's heartbeats in `[from, to)` (s).
fn heartbeat_period(gcs: &Gcs, from: f64, to: f64) -> f64 {
    let t: Vec<f64> = gcs
        .heartbeats()
        .iter()
        .map(|h| h.t)
        .filter(|t| *t >= from && *t < to)
        .collect();
    let mut gaps: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    gaps.sort_by(f64::total_cmp);
    gaps.get(gaps.len() / 2).copied().unwrap_or(1.0)
}

/// What the autopilot sent the daemon in `[from, to)`: message rates, and each HEARTBEAT
/// change (base mode, custom mode, system status) and COMMAND_ACK, printed for the record.
fn describe_link(tap: &Tap, what: &str, from: f64, to: f64) {
    let heard = tap.heard_between(from, to);
    let mut rates: std::collections::BTreeMap<String, usize> = Default::default();
    let mut last_hb = None;
    for h in &heard {
        let name = format!("{:?}", h.msg);
        let name = name.split('(').next().unwrap_or("?").to_string();
        *rates.entry(name).or_default() += 1;
        match &h.msg {
            mavlink::dialects::common::MavMessage::HEARTBEAT(b) => {
                let key = (b.base_mode.bits(), b.custom_mode, b.system_status as u8);
                if last_hb != Some(key) {
                    eprintln!(
                        "sitl: {what}: {:.2} s HEARTBEAT base_mode {:#04x} custom_mode {:#010x} system_status {:?}",
                        h.t - from,
                        key.0,
                        key.1,
                        b.system_status
                    );
                    last_hb = Some(key);
                }
            }
            mavlink::dialects::common::MavMessage::COMMAND_ACK(a) => eprintln!(
                "sitl: {what}: {:.2} s COMMAND_ACK {:?} {:?}",
                h.t - from,
                a.command,
                a.result
            ),
            _ => {}
        }
    }
    let span = (to - from).max(1e-3);
    let r: Vec<String> = rates
        .iter()
        .map(|(k, n)| format!("{k} {:.1}", *n as f64 / span))
        .collect();
    eprintln!(
        "sitl: {what}: rates (Hz) over {span:.1} s: {}",
        r.join(", ")
    );
}

/// The first HEARTBEAT the autopilot sent the daemon at or after `from` that satisfies
/// `pred` (as the daemon's own link heard it), waiting at most `timeout`.
fn wait_link_heartbeat(
    tap: &Tap,
    from: f64,
    timeout: Duration,
    pred: impl Fn(u8, u32) -> bool,
) -> Option<f64> {
    wait_for(timeout, || {
        tap.heard_between(from, f64::MAX)
            .iter()
            .find_map(|s| match &s.msg {
                MavMessage::HEARTBEAT(h) if pred(h.base_mode.bits(), h.custom_mode) => Some(s.t),
                _ => None,
            })
    })
}

/// The first COMMAND_ACK of DO_SET_MODE the autopilot sent the daemon at or after `from`:
/// (when, MAV_RESULT).
fn set_mode_ack(tap: &Tap, from: f64) -> Option<(f64, u8)> {
    tap.heard_between(from, f64::MAX)
        .iter()
        .find_map(|s| match &s.msg {
            MavMessage::COMMAND_ACK(a) if a.command == MavCmd::MAV_CMD_DO_SET_MODE => {
                Some((s.t, a.result as u8))
            }
            _ => None,
        })
}

/// A fresh companion (its own, empty state directory) started while the vehicle flies in
/// the pilot's hands: the daemon config for it under `dir/name`.
fn fresh_companion(
    ap: &str,
    dir: &Path,
    name: &str,
    tap: &Tap,
    system_id: u8,
    depth: u16,
    goal_ned: [f64; 3],
) -> (std::path::PathBuf, std::path::PathBuf) {
    let d = dir.join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("companion dir");
    let model = workspace_root().join("models/fixtures/side-stones.onnx");
    let cfg = daemon_config(
        ap,
        &d,
        &tap.daemon_address,
        system_id,
        depth,
        goal_ned,
        &model,
    );
    (cfg, d.join("xnavd.err"))
}

/// SIGTERM while the daemon flies the vehicle: it hands the vehicle back. Checks, on the
/// wire and in the autopilot's own heartbeat: a mode request and a STATUSTEXT went out,
/// the autopilot acknowledged the request, its heartbeat (on the daemon's link and the
/// ground station's) shows the hand-back mode within `max_s` of the signal, the daemon
/// exits cleanly, and no setpoint follows the heartbeat that showed it (beyond
/// [`MODE_GRACE_S`]) or the exit. Returns (ACK, daemon-link heartbeat, GCS heartbeat)
/// seconds after the signal.
fn check_sigterm_hand_back(
    tap: &Tap,
    gcs: &Gcs,
    mut d: Daemon,
    what: &str,
    in_mode: impl Fn(u8, u32) -> bool + Copy,
    max_s: f64,
) -> (f64, f64, f64) {
    let t_term = now_s();
    d.proc.signal("TERM");
    // Poll the three events together so that each is timed on its own.
    let (mut link, mut seen, mut exit) = (None, None, None);
    while now_s() - t_term < 10.0 && (link.is_none() || seen.is_none() || exit.is_none()) {
        if link.is_none() {
            link = wait_link_heartbeat(tap, t_term, Duration::ZERO, in_mode);
        }
        if seen.is_none() {
            seen = gcs.wait_heartbeat(t_term, Duration::ZERO, |h| {
                in_mode(h.base_mode, h.custom_mode)
            });
        }
        if exit.is_none() {
            exit = d.proc.try_wait().map(|st| (now_s(), st));
        }
        sleep_s(0.01);
    }
    let (t_exit, st) = match exit {
        Some((t, st)) => (t, Some(st)),
        None => (now_s(), None),
    };
    let stderr = d.stderr();
    let link = link.unwrap_or_else(|| {
        panic!(
            "{what}: the hand-back mode never showed in the autopilot's heartbeat; the daemon said: {}",
            stderr.lines().rev().take(15).collect::<Vec<_>>().join("\n")
        )
    });
    let seen = seen.expect("the hand-back mode in the GCS's heartbeat").t;
    assert!(st.is_some_and(|s| s.success()), "{what}: xnavd exit {st:?}");
    let sent = tap.sent_between(t_term, t_exit + 0.01);
    let requests: Vec<_> = sent.iter().filter_map(Sent::mode_request).collect();
    let texts: Vec<String> = sent.iter().filter_map(Sent::statustext).collect();
    eprintln!("sitl: {what}: mode requests {requests:?}, STATUSTEXT {texts:?}");
    assert!(!requests.is_empty(), "{what}: no mode request went out");
    assert!(
        texts.iter().any(|t| t.contains("requested")),
        "{what}: no hand-back STATUSTEXT: {texts:?}"
    );
    let (t_ack, result) = set_mode_ack(tap, t_term).expect("a COMMAND_ACK for DO_SET_MODE");
    assert_eq!(result, 0, "{what}: the hand-back request was refused");
    sleep_s(2.0);
    let after = (link + MODE_GRACE_S).max(t_exit);
    let late = tap.setpoints_between(after, now_s());
    assert!(
        late.is_empty(),
        "{what}: {} setpoints after the hand-back showed (and the daemon exited)",
        late.len()
    );
    let zero = tap.setpoints_between(t_term, after).len();
    let (ack_s, link_s, gcs_s) = (t_ack - t_term, link - t_term, seen - t_term);
    eprintln!(
        "sitl: {what}: ACK {:.0} ms, heartbeat on the daemon's link {:.0} ms, on the GCS link {:.0} ms after SIGTERM; exit after {:.0} ms; {zero} zero setpoints meanwhile, 0 after",
        ack_s * 1e3,
        link_s * 1e3,
        gcs_s * 1e3,
        (t_exit - t_term) * 1e3
    );
    assert!(
        link_s <= max_s && gcs_s <= max_s,
        "{what}: the hand-back mode showed only {link_s:.2} s / {gcs_s:.2} s after SIGTERM (at most {max_s} s)"
    );
    (ack_s, link_s, gcs_s)
}
