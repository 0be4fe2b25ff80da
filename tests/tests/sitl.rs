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

use mavlink::dialects::common::MavCmd;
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
    // a message it does not know, none is a bad CRC.
    let st = d2.terminate(Duration::from_secs(10));
    let stderr = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(st.is_some_and(|s| s.success()), "xnavd exit {st:?}");
    let (bad, unknown) = link_counters(&stderr).expect("the link counters line");
    eprintln!("sitl: link counters of the restarted daemon: {bad} bad CRC, {unknown} unknown");
    assert_eq!(bad, 0, "bad CRC frames on a clean TCP link");
    assert!(
        unknown > 0,
        "ArduCopter's own messages (AHRS2, SIMSTATE, ...) not counted as unknown"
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
    let st = d2.terminate(Duration::from_secs(10));
    assert!(st.is_some_and(|s| s.success()), "xnavd exit {st:?}");
    describe_link(&tap, "PX4 -> xnavd", t0, now_s());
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
