//! External-pose mode: a stand-in SITL autopilot (the `mavlink` crate over UDP) reports a
//! vehicle flying north into a rock; the harness follows its LOCAL_POSITION_NED + ATTITUDE,
//! renders depth from there (the rock gets nearer in the frames it streams), and judges the
//! crash at d_min, timing the episode from the take-over its HEARTBEAT reports (OFFBOARD,
//! armed, after 1 s) and naming the autopilot from that HEARTBEAT.

use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::dialects::common::{
    MavAutopilot, MavMessage, MavModeFlag, MavState, MavType, ATTITUDE_DATA, HEARTBEAT_DATA,
    LOCAL_POSITION_NED_DATA,
};
use mavlink::MavHeader;
use sim_harness::env::Outcome;
use sim_harness::fly::realtime::{ExternalPose, ExternalPoseConfig};
use sim_harness::sim::camera::CameraConfig;
use sim_harness::sim::geom::Obstacle;
use sim_harness::sim::world::{World, WorldConfig, WorldKind};
use sim_harness::sim::{CrashKind, SimConfig};
use xnav_proto::camera::{FrameAssembler, MAX_DATAGRAM};

#[test]
fn follows_a_sitl_pose_renders_depth_there_and_judges_the_crash() {
    let mut desc = World::generate(
        &WorldConfig {
            kind: WorldKind::Empty,
            random_start_yaw: false,
            ..Default::default()
        },
        0,
    )
    .unwrap()
    .desc()
    .clone();
    desc.obstacles = vec![Obstacle::Sphere {
        center: [12.0, 0.0, -2.0],
        radius: 2.0,
    }];
    let world = World::from_desc(desc).unwrap();
    let depth_rx = UdpSocket::bind("127.0.0.1:0").unwrap();
    depth_rx
        .set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    let tele = UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = tele.local_addr().unwrap().port();
    drop(tele); // the harness binds it
    let cfg = ExternalPoseConfig {
        link: format!("udpin:127.0.0.1:{port}").parse().unwrap(),
        autopilot_system_id: 1,
        origin_ned: [0.0, 0.0, 0.0],
        camera: CameraConfig {
            width: 64,
            height: 48,
            rate_hz: 20.0,
            ..Default::default()
        },
        depth_dest: depth_rx.local_addr().unwrap(),
        sim: SimConfig::default(),
        success_radius_m: 2.0,
        stop_on_outcome: true,
    };
    let mut ext = ExternalPose::new(world, 0, cfg).unwrap();
    let run = std::thread::spawn(move || ext.run(Duration::from_secs(20), &mut || false).unwrap());

    // Centre-pixel depth of each frame (mm), to see the rock approach.
    let done = Arc::new(AtomicBool::new(false));
    let nearest_mm = Arc::new(AtomicU32::new(0));
    let first_mm = Arc::new(AtomicU32::new(0));
    let cam = {
        let (done, near, first) = (done.clone(), nearest_mm.clone(), first_mm.clone());
        std::thread::spawn(move || {
            let mut asm = FrameAssembler::new();
            let mut buf = [0u8; MAX_DATAGRAM];
            let mut frames = 0u32;
            while !done.load(Ordering::Relaxed) {
                let Ok(n) = depth_rx.recv(&mut buf) else {
                    continue;
                };
                if let Some(h) = asm.push(&buf[..n]) {
                    let c = asm.pixels()
                        [(h.height as usize / 2) * h.width as usize + h.width as usize / 2];
                    if c != 0 {
                        first
                            .compare_exchange(0, c as u32, Ordering::Relaxed, Ordering::Relaxed)
                            .ok();
                        near.store(c as u32, Ordering::Relaxed);
                    }
                    frames += 1;
                }
            }
            frames
        })
    };

    // The "autopilot": 2 m high, heading north at 1.5 m/s, 50 Hz telemetry, from comp 1.
    let ap = UdpSocket::bind("127.0.0.1:0").unwrap();
    let to = format!("127.0.0.1:{port}");
    let t0 = Instant::now();
    let mut seq = 0u8;
    let mut k = 0u32;
    while !run.is_finished() && t0.elapsed() < Duration::from_secs(20) {
        let t = t0.elapsed().as_secs_f32();
        let x = 1.5 * t;
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: seq,
        };
        seq = seq.wrapping_add(2);
        let mut v = Vec::new();
        mavlink::write_v2_msg(
            &mut v,
            h,
            &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: (t * 1000.0) as u32,
                x,
                z: -2.0,
                vx: 1.5,
                ..Default::default()
            }),
        )
        .unwrap();
        mavlink::write_v2_msg(
            &mut v,
            MavHeader {
                sequence: seq.wrapping_sub(1),
                ..h
            },
            &MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: (t * 1000.0) as u32,
                ..Default::default()
            }),
        )
        .unwrap();
        if k % 5 == 0 {
            // PX4, armed; POSCTL (main mode 3) for the first second, then OFFBOARD (6).
            let main_mode: u32 = if t < 1.0 { 3 } else { 6 };
            mavlink::write_v2_msg(
                &mut v,
                h,
                &MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                    custom_mode: main_mode << 16,
                    mavtype: MavType::MAV_TYPE_QUADROTOR,
                    autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                    base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                        | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                    system_status: MavState::MAV_STATE_ACTIVE,
                    mavlink_version: 3,
                }),
            )
            .unwrap();
        }
        let _ = ap.send_to(&v, &to);
        k += 1;
        std::thread::sleep(
            (t0 + Duration::from_millis(20 * k as u64)).saturating_duration_since(Instant::now()),
        );
    }
    let r = run.join().unwrap();
    done.store(true, Ordering::Relaxed);
    let frames = cam.join().unwrap();
    eprintln!(
        "external: {:?} after {} poses, {frames} frames, {:?}",
        r.metrics.outcome, r.pose_updates, r.camera
    );
    assert_eq!(r.metrics.outcome, Some(Outcome::Crash));
    assert_eq!(r.autopilot, "px4", "from the HEARTBEAT's autopilot field");
    let takeover = r.takeover_after_s.expect("take-over seen");
    assert!((takeover - 1.0).abs() < 0.3, "took over after {takeover} s");
    // Flying at 1.5 m/s from x = 0, the crash at x ~ 9 comes ~6 s after the first pose,
    // ~5 s after the take-over: the episode's time counts from the take-over.
    assert!((r.metrics.time_s - 5.0).abs() < 0.6, "{}", r.metrics.time_s);
    assert!((r.metrics.path_m - 7.5).abs() < 0.8, "{}", r.metrics.path_m);
    let crash = r.metrics.crash.unwrap();
    assert!(
        matches!(crash.kind, CrashKind::TooClose { index: 0, .. }),
        "{crash:?}"
    );
    // Sphere surface at x = 10, d_min 1 m: the crash is judged at x ~ 9.
    assert!((crash.pos_ned[0] - 9.0).abs() < 0.3, "{crash:?}");
    assert!(r.pose_updates > 200, "{}", r.pose_updates);
    assert!(r.max_pose_gap_ms < 500.0);
    assert!(frames > 40, "{frames}");
    let (first, last) = (
        first_mm.load(Ordering::Relaxed),
        nearest_mm.load(Ordering::Relaxed),
    );
    assert!(
        first > 8000 && last < 2500,
        "the rock approaches in the depth stream: {first} -> {last} mm"
    );
}
