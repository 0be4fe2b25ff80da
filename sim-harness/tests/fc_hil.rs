//! The real-time HIL loop with the simulation engineer's world, quadrotor and camera: a
//! stand-in companion (the `mavlink` crate over UDP, plus an `xnav_proto::camera` receiver)
//! does the PX4 handshake, flies to the goal, and echoes each depth frame's stamp in its
//! setpoints so the harness can measure frame-to-setpoint latency.

// MAV_FRAME_BODY_NED (8) is deprecated in the XML in favour of BODY_FRD, but it is what
// PX4 and ArduPilot take for velocity setpoints and what the daemon sends.
#![allow(deprecated)]

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavFrame, MavMessage, MavModeFlag, MavState, MavType,
    PositionTargetTypemask, COMMAND_LONG_DATA, HEARTBEAT_DATA, SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use mavlink::{MavHeader, MavlinkReader, MavlinkVersion};
use sim_harness::env::Outcome;
use sim_harness::fc::{FcConfig, Flavour};
use sim_harness::fly::realtime::{Hil, HilConfig};
use sim_harness::sim::camera::CameraConfig;
use sim_harness::sim::world::{World, WorldConfig, WorldKind};
use sim_harness::sim::SimConfig;
use xnav_proto::camera::{FrameAssembler, MAX_DATAGRAM};

#[derive(Default, Clone, Copy)]
struct Seen {
    pos: [f32; 3],
    yaw: f32,
    main_mode: u32,
    heartbeats: u32,
}

fn send(sock: &UdpSocket, to: SocketAddr, seq: &mut u8, msg: &MavMessage) {
    let mut v = Vec::new();
    let h = MavHeader {
        system_id: 1,
        component_id: 191,
        sequence: *seq,
    };
    *seq = seq.wrapping_add(1);
    mavlink::write_v2_msg(&mut v, h, msg).unwrap();
    let _ = sock.send_to(&v, to);
}

#[test]
fn hil_px4_companion_flies_to_the_goal_with_camera_and_latency() {
    let world = World::generate(
        &WorldConfig {
            kind: WorldKind::Empty,
            goal_distance_m: 12.0,
            random_start_yaw: false,
            ..Default::default()
        },
        3,
    )
    .unwrap();
    let goal = world.goal();
    let depth_rx = UdpSocket::bind("127.0.0.1:0").unwrap();
    depth_rx
        .set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    let cfg = HilConfig {
        fc: FcConfig::for_flavour(Flavour::Px4),
        events: vec![],
        link: "udpin:127.0.0.1:0".parse().unwrap(),
        camera: CameraConfig {
            width: 64,
            height: 48,
            rate_hz: 20.0,
            ..Default::default()
        },
        depth_dest: depth_rx.local_addr().unwrap(),
        sim: SimConfig::default(),
        start_airborne: true,
        physics_hz: 200.0,
        success_radius_m: 2.0,
        max_height_m: 12.0,
        stop_on_outcome: true,
        wait_for_companion_s: Some(10.0),
    };
    let mut hil = Hil::new(world, 3, cfg).unwrap();
    let hint = hil.daemon_link_address();
    let port: u16 = hint.rsplit(':').next().unwrap().parse().unwrap();
    let fc_addr: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let run = std::thread::spawn(move || hil.run(Duration::from_secs(40), &mut |_| false).unwrap());

    // The camera side of the companion.
    let done = Arc::new(AtomicBool::new(false));
    let last_stamp_ms = Arc::new(AtomicU64::new(u64::MAX));
    let frames = Arc::new(AtomicU64::new(0));
    let cam = {
        let (done, last, frames) = (done.clone(), last_stamp_ms.clone(), frames.clone());
        std::thread::spawn(move || {
            let mut asm = FrameAssembler::new();
            let mut buf = [0u8; MAX_DATAGRAM];
            let mut dims = (0, 0);
            while !done.load(Ordering::Relaxed) {
                let Ok(n) = depth_rx.recv(&mut buf) else {
                    continue;
                };
                if let Some(h) = asm.push(&buf[..n]) {
                    dims = (h.width, h.height);
                    last.store(h.stamp_us / 1000, Ordering::Relaxed);
                    frames.fetch_add(1, Ordering::Relaxed);
                }
            }
            dims
        })
    };
    // The MAVLink side.
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let seen = Arc::new(Mutex::new(Seen::default()));
    let reader = {
        let (sock, seen, done) = (sock.try_clone().unwrap(), seen.clone(), done.clone());
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while !done.load(Ordering::Relaxed) {
                let Ok(n) = sock.recv(&mut buf) else { continue };
                let mut r = MavlinkReader::new(&buf[..n]);
                while let Ok((_, m)) = r.read_message::<MavMessage>(MavlinkVersion::V2) {
                    let mut s = seen.lock().unwrap();
                    match m {
                        MavMessage::HEARTBEAT(h) => {
                            s.main_mode = (h.custom_mode >> 16) & 0xff;
                            s.heartbeats += 1;
                        }
                        MavMessage::LOCAL_POSITION_NED(p) => s.pos = [p.x, p.y, p.z],
                        MavMessage::ATTITUDE(a) => s.yaw = a.yaw,
                        _ => {}
                    }
                }
            }
        })
    };
    let mut seq = 0u8;
    let t0 = Instant::now();
    let mut asked = false;
    let mut k = 0u64;
    while !run.is_finished() && t0.elapsed() < Duration::from_secs(45) {
        if k % 30 == 0 {
            send(
                &sock,
                fc_addr,
                &mut seq,
                &MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                    custom_mode: 0,
                    mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                    autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                    base_mode: MavModeFlag::empty(),
                    system_status: MavState::MAV_STATE_ACTIVE,
                    mavlink_version: 3,
                }),
            );
        }
        let s = *seen.lock().unwrap();
        let (mut vx, mut yaw_rate) = (0.0f32, 0.0f32);
        if s.main_mode == 6 {
            let bearing = (goal.y - s.pos[1]).atan2(goal.x - s.pos[0]);
            let mut err = bearing - s.yaw;
            while err > std::f32::consts::PI {
                err -= std::f32::consts::TAU;
            }
            while err < -std::f32::consts::PI {
                err += std::f32::consts::TAU;
            }
            yaw_rate = (2.0 * err).clamp(-0.9, 0.9);
            vx = if err.abs() < 0.3 { 2.5 } else { 0.3 };
        } else if t0.elapsed() > Duration::from_millis(1300) && !asked {
            asked = true;
            send(
                &sock,
                fc_addr,
                &mut seq,
                &MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                    param1: 1.0,
                    param2: 6.0,
                    command: MavCmd::MAV_CMD_DO_SET_MODE,
                    target_system: 1,
                    target_component: 1,
                    ..Default::default()
                }),
            );
        }
        let stamp = last_stamp_ms.load(Ordering::Relaxed);
        send(
            &sock,
            fc_addr,
            &mut seq,
            &MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
                time_boot_ms: if stamp == u64::MAX { 0 } else { stamp as u32 },
                target_system: 1,
                target_component: 1,
                coordinate_frame: MavFrame::MAV_FRAME_BODY_NED,
                type_mask: PositionTargetTypemask::from_bits_retain(0x05C7),
                vx,
                yaw_rate,
                ..Default::default()
            }),
        );
        k += 1;
        let next = t0 + Duration::from_secs_f64(k as f64 / 30.0);
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
    }
    let r = run.join().unwrap();
    done.store(true, Ordering::Relaxed);
    let dims = cam.join().unwrap();
    reader.join().unwrap();
    eprintln!(
        "HIL: outcome {:?} in {:.1} s, {} setpoints, latency {:?} (matched {:.2}), camera {:?}, overruns {}",
        r.metrics.outcome,
        r.metrics.time_s,
        r.fc.counters.setpoints_received,
        r.latency_ms,
        r.latency_matched_fraction,
        r.camera,
        r.loop_overruns
    );
    assert_eq!(r.metrics.outcome, Some(Outcome::Success), "{:?}", r.metrics);
    assert!(r.companion_seen_at_s.is_some());
    assert_eq!(r.fc.counters.unsafe_setpoints, 0);
    assert!(r.fc.mode_changes.iter().any(|m| m.to == "OFFBOARD"));
    assert_eq!(dims, (64, 48));
    let n = frames.load(Ordering::Relaxed);
    let expect = r.wall_s * 20.0;
    assert!(
        n as f64 > 0.7 * expect,
        "{n} frames in {:.1} s at 20 Hz",
        r.wall_s
    );
    assert!(
        r.latency_ms.n > 30 && r.latency_matched_fraction > 0.5,
        "{:?}",
        r.latency_ms
    );
    // The companion answers at 30 Hz with the newest frame: at most ~1/30 s plus jitter.
    assert!(r.latency_ms.p50.unwrap() < 60.0, "{:?}", r.latency_ms);
    assert!(r.metrics.path_m > 8.0);
}
