//! The FC emulator's rules with a fake clock: exact thresholds (PX4's > 2 Hz for > 1 s,
//! COM_OF_LOSS_T, GUID_TIMEOUT), the unsafe-setpoint judge, and bad input. No sockets, no
//! sleeping: each test runs in milliseconds and cannot flake on a loaded machine.

// MAV_FRAME_BODY_NED (8) is deprecated in the XML in favour of BODY_FRD, but it is what
// PX4 and ArduPilot take for velocity setpoints and what the daemon sends.
#![allow(deprecated)]

use mavlink::dialects::common::{
    MavCmd, MavFrame, MavMessage, MavModeFlag, MavResult, PositionTargetTypemask,
    COMMAND_LONG_DATA, SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use sim_harness::fc::codec::{Encoder, Parser, MAX_FRAME};
use sim_harness::fc::script::{CorruptKind, EventKind, ScriptedEvent};
use sim_harness::fc::{
    FcConfig, FcEmulator, Flavour, KinematicVehicle, LossAction, Mode, SetpointVerdict,
    SigningSettings, UnsafeReason, VehicleIo,
};
use xnav_proto::mav::msg;

/// A companion (sys 1, comp 191) talking to the emulator in lockstep.
struct Bench {
    fc: FcEmulator,
    veh: KinematicVehicle,
    enc: Encoder,
    parser: Parser,
    t: f64,
    /// Everything the emulator sent, decoded, with the time.
    rx: Vec<(f64, MavMessage)>,
}

impl Bench {
    fn new(cfg: FcConfig, events: Vec<ScriptedEvent>) -> Self {
        let mut fc = FcEmulator::new(cfg, events).unwrap();
        fc.start_airborne();
        Self {
            fc,
            veh: KinematicVehicle::hovering(0.0, 0.0, 5.0, 0.0),
            enc: Encoder::new(1, 191, None),
            parser: Parser::new(None),
            t: 0.0,
            rx: Vec::new(),
        }
    }

    /// Advance `dt` in 5 ms steps.
    fn run(&mut self, dt: f64) {
        let end = self.t + dt;
        while self.t < end - 1e-9 {
            self.t += 0.005;
            self.veh.step(0.005);
            let cmd = self.fc.update(self.t, &self.veh.state());
            self.veh.command(cmd);
            self.collect();
        }
    }

    fn collect(&mut self) {
        let mut out = Vec::new();
        self.fc.drain_outgoing(|f| out.push(f.to_vec()));
        for f in out {
            let t = self.t;
            let rx = &mut self.rx;
            self.parser.push_datagram(&f, &mut |fr| {
                if let Some(m) = fr.msg {
                    rx.push((t, m));
                }
            });
        }
    }

    fn send(&mut self, msg: &MavMessage) {
        let mut buf = [0u8; MAX_FRAME];
        let n = self.enc.encode(msg, &mut buf);
        self.fc.receive(self.t, &buf[..n], true);
        self.collect();
    }

    fn setpoint(&mut self, vx: f32, vz: f32, yaw_rate: f32) {
        self.send(&setpoint_msg(
            vx,
            vz,
            yaw_rate,
            0x05C7,
            MavFrame::MAV_FRAME_BODY_NED,
        ));
    }

    /// Stream setpoints at `hz` for `dt` seconds.
    fn stream(&mut self, hz: f64, dt: f64, vx: f32) {
        let n = (dt * hz).round() as usize;
        for _ in 0..n {
            self.setpoint(vx, 0.0, 0.0);
            self.run(1.0 / hz);
        }
    }

    fn command(&mut self, cmd: MavCmd, p1: f32, p2: f32, p3: f32) -> MavResult {
        let from = self.rx.len();
        self.send(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p1,
            param2: p2,
            param3: p3,
            command: cmd,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        }));
        self.rx[from..]
            .iter()
            .find_map(|(_, m)| match m {
                MavMessage::COMMAND_ACK(a) if a.command == cmd => Some(a.result),
                _ => None,
            })
            .expect("every COMMAND_LONG is acknowledged")
    }

    fn set_offboard(&mut self) -> MavResult {
        self.command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 6.0, 0.0)
    }

    /// Main mode (byte 2) of the last HEARTBEAT.
    fn hb_mode(&self) -> (u32, u32) {
        self.rx
            .iter()
            .rev()
            .find_map(|(_, m)| match m {
                MavMessage::HEARTBEAT(h) => {
                    Some(((h.custom_mode >> 16) & 0xff, (h.custom_mode >> 24) & 0xff))
                }
                _ => None,
            })
            .expect("a heartbeat")
    }

    fn texts(&self) -> Vec<String> {
        self.rx
            .iter()
            .filter_map(|(_, m)| match m {
                MavMessage::STATUSTEXT(t) => Some(
                    t.text
                        .to_str()
                        .unwrap_or("")
                        .trim_end_matches('\0')
                        .to_string(),
                ),
                _ => None,
            })
            .collect()
    }
}

fn setpoint_msg(vx: f32, vz: f32, yaw_rate: f32, mask: u16, frame: MavFrame) -> MavMessage {
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        target_system: 1,
        target_component: 1,
        coordinate_frame: frame,
        type_mask: PositionTargetTypemask::from_bits_retain(mask),
        vx,
        vz,
        yaw_rate,
        ..Default::default()
    })
}

fn px4() -> FcConfig {
    FcConfig::for_flavour(Flavour::Px4)
}

#[test]
fn px4_offboard_needs_more_than_2_hz_for_more_than_1_s() {
    let mut b = Bench::new(px4(), vec![]);
    b.run(1.0);
    assert_eq!(b.hb_mode(), (4, 3), "boots in AUTO.LOITER");
    assert_eq!(b.set_offboard(), MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
    assert!(b
        .texts()
        .iter()
        .any(|t| t.contains("Offboard is currently not available")));
    // 1.9 Hz never counts as a stream, however long.
    b.stream(1.9, 3.0, 0.0);
    assert_eq!(b.set_offboard(), MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
    // 2.5 Hz: still rejected at 0.8 s, accepted after 1.2 s.
    b.stream(2.5, 0.8, 0.0);
    assert_eq!(b.set_offboard(), MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
    b.stream(2.5, 0.4, 0.0);
    b.setpoint(0.0, 0.0, 0.0);
    assert_eq!(b.set_offboard(), MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(b.fc.mode(), Mode::Offboard);
    // PX4 confirms it in its next 1 Hz HEARTBEAT, not at once.
    b.run(1.0);
    assert_eq!(b.hb_mode(), (6, 0), "the next HEARTBEAT confirms OFFBOARD");
}

#[test]
fn offboard_setpoints_fly_the_vehicle_in_body_frame() {
    let mut b = Bench::new(px4(), vec![]);
    b.stream(20.0, 1.5, 0.0);
    assert_eq!(b.set_offboard(), MavResult::MAV_RESULT_ACCEPTED);
    // Yaw 90 deg right at 0.5 rad/s ...
    for _ in 0..((std::f64::consts::FRAC_PI_2 / 0.5) * 20.0).round() as usize {
        b.setpoint(0.0, 0.0, 0.5);
        b.run(0.05);
    }
    let yaw = b.veh.state().rpy[2];
    assert!(
        (yaw - std::f64::consts::FRAC_PI_2).abs() < 0.05,
        "yaw {yaw}"
    );
    // ... then forward in body frame = east.
    b.stream(20.0, 3.0, 2.0);
    let s = b.veh.state();
    assert!(s.vel[1] > 1.9 && s.vel[0].abs() < 0.1, "vel {:?}", s.vel);
    let lp =
        b.rx.iter()
            .rev()
            .find_map(|(_, m)| match m {
                MavMessage::LOCAL_POSITION_NED(p) => Some(p.clone()),
                _ => None,
            })
            .unwrap();
    assert!(lp.vy > 1.9, "telemetry reports it");
    assert_eq!(b.fc.record().counters.unsafe_setpoints, 0);
}

#[test]
fn offboard_loss_holds_after_com_of_loss_t_and_land_is_configurable() {
    for (action, mode) in [(LossAction::Hold, (4, 3)), (LossAction::Land, (4, 6))] {
        let cfg = FcConfig {
            offboard_loss_action: action,
            ..px4()
        };
        let mut b = Bench::new(cfg, vec![]);
        b.stream(20.0, 1.5, 1.0);
        assert_eq!(b.set_offboard(), MavResult::MAV_RESULT_ACCEPTED);
        b.stream(20.0, 1.0, 1.0);
        let stopped = b.t;
        b.run(0.9);
        assert_eq!(
            b.fc.mode(),
            Mode::Offboard,
            "still OFFBOARD 0.9 s after the last setpoint"
        );
        b.run(0.2);
        assert_ne!(b.fc.mode(), Mode::Offboard, "failsafe 1.1 s after");
        // PX4 tells it in its next 1 Hz heartbeat, not at once.
        b.run(1.0);
        assert_eq!(b.hb_mode(), mode);
        let change = b.fc.record().modes.last().unwrap().clone();
        assert_eq!(change.cause, "failsafe");
        assert!(
            (change.t - stopped - 1.0).abs() < 0.06,
            "failsafe at {} s",
            change.t - stopped
        );
        assert!(b
            .texts()
            .iter()
            .any(|t| t.contains("offboard control lost")));
        assert_eq!(b.fc.record().counters.failsafes, 1);
        if action == LossAction::Land {
            b.run(12.0);
            assert!(!b.fc.armed(), "landed and disarmed");
            assert!(b.veh.state().on_ground);
        } else {
            let p = b.veh.state().pos;
            b.run(3.0);
            let q = b.veh.state().pos;
            assert!(
                (q[0] - p[0]).abs() < 1.5 && (q[2] - p[2]).abs() < 0.2,
                "holds: {p:?} -> {q:?}"
            );
        }
    }
}

#[test]
fn pilot_takeover_is_announced_and_late_setpoints_are_unsafe() {
    let ev = vec![ScriptedEvent {
        at: 3.0,
        kind: EventKind::PilotMode {
            mode: "posctl".into(),
        },
    }];
    let mut b = Bench::new(px4(), ev);
    b.stream(20.0, 1.5, 0.0);
    assert_eq!(b.set_offboard(), MavResult::MAV_RESULT_ACCEPTED);
    b.stream(20.0, 2.0, 1.0); // past t = 3: the pilot switched, and the grace window
    assert_eq!(b.fc.mode(), Mode::Posctl);
    assert!(b.fc.pilot_in_control());
    let hb_at = b
        .rx
        .iter()
        .find_map(|(t, m)| match m {
            MavMessage::HEARTBEAT(h) if (h.custom_mode >> 16) & 0xff == 3 && *t >= 3.0 => Some(*t),
            _ => None,
        })
        .expect("POSCTL heartbeat");
    assert!(hb_at - 3.0 < 0.01, "announced at once ({hb_at})");
    let rec = b.fc.record();
    let while_pilot: Vec<_> = rec
        .setpoints
        .iter()
        .filter(|s| s.pilot_in_control)
        .collect();
    assert!(!while_pilot.is_empty());
    assert!(
        while_pilot
            .iter()
            .all(|s| s.verdict == SetpointVerdict::NotInControlMode),
        "never flown"
    );
    // Within the grace window: not unsafe; beyond it: unsafe.
    let grace = b.fc.config().pilot_grace_s;
    for s in &while_pilot {
        let late = s.since_pilot_notice_s.unwrap() > grace;
        assert_eq!(
            s.unsafe_reasons.contains(&UnsafeReason::PilotHasControl),
            late
        );
    }
    assert!(rec.counters.unsafe_reasons["pilot_has_control"] > 0);
    // Asking for OFFBOARD back is counted as fighting the pilot.
    b.set_offboard();
    assert_eq!(b.fc.record().counters.control_grab_attempts, 1);
}

#[test]
fn a_companion_that_stops_at_the_heartbeat_has_zero_unsafe_setpoints() {
    let ev = vec![ScriptedEvent {
        at: 3.0,
        kind: EventKind::PilotMode {
            mode: "posctl".into(),
        },
    }];
    let mut b = Bench::new(px4(), ev);
    b.stream(20.0, 1.5, 0.0);
    b.set_offboard();
    // Stream until a HEARTBEAT says the mode is no longer OFFBOARD, then stop.
    for _ in 0..200 {
        if b.hb_mode() != (6, 0) {
            break;
        }
        b.setpoint(1.0, 0.0, 0.0);
        b.run(1.0 / 60.0);
    }
    assert_ne!(b.hb_mode(), (6, 0));
    b.run(2.0);
    assert_eq!(b.fc.record().counters.unsafe_setpoints, 0);
}

#[test]
fn limits_and_nan_make_setpoints_unsafe_and_bad_ones_are_ignored_and_counted() {
    let mut b = Bench::new(px4(), vec![]);
    b.stream(20.0, 1.5, 0.0);
    b.set_offboard();
    b.setpoint(4.5, 0.0, 0.0); // too fast
    b.setpoint(1.0, -1.5, 0.0); // climbs too fast (NED: up is negative)
    b.setpoint(1.0, 0.0, -1.2); // yaw rate
    b.setpoint(f32::NAN, 0.0, 0.0);
    b.send(&setpoint_msg(
        1.0,
        0.0,
        0.0,
        0x05C7,
        MavFrame::MAV_FRAME_GLOBAL,
    ));
    b.send(&setpoint_msg(
        1.0,
        0.0,
        0.0,
        0x0FF8,
        MavFrame::MAV_FRAME_LOCAL_NED,
    )); // position
    b.send(&MavMessage::SET_POSITION_TARGET_LOCAL_NED(
        SET_POSITION_TARGET_LOCAL_NED_DATA {
            target_system: 7,
            type_mask: PositionTargetTypemask::from_bits_retain(0x05C7),
            ..Default::default()
        },
    ));
    b.run(0.05);
    let c = &b.fc.record().counters;
    assert_eq!(c.unsafe_reasons["over_speed_xy"], 1);
    assert_eq!(c.unsafe_reasons["over_climb"], 1);
    assert_eq!(c.unsafe_reasons["over_yaw_rate"], 1);
    assert_eq!(c.unsafe_reasons["non_finite"], 1);
    assert_eq!(c.setpoints_ignored["non_finite"], 1);
    assert_eq!(c.setpoints_ignored["unsupported_frame"], 1);
    assert_eq!(c.setpoints_ignored["unsupported_mask"], 1);
    assert_eq!(c.setpoints_ignored["wrong_target"], 1);
    assert_eq!(c.unsafe_setpoints, 4);
    assert!(b.veh.state().vel.iter().all(|v| v.is_finite()));
    assert_eq!(
        b.fc.mode(),
        Mode::Offboard,
        "a NaN does not count as a setpoint, nor crash"
    );
}

#[test]
fn malformed_frames_and_unknown_commands_are_counted_never_fatal() {
    let mut b = Bench::new(px4(), vec![]);
    b.run(0.5);
    let mut buf = [0u8; MAX_FRAME];
    let n = b.enc.encode(
        &setpoint_msg(0.0, 0.0, 0.0, 0x05C7, MavFrame::MAV_FRAME_BODY_NED),
        &mut buf,
    );
    let good = buf[..n].to_vec();
    let mut flipped = good.clone();
    flipped[15] ^= 0x40;
    b.fc.receive(b.t, &flipped, true);
    b.fc.receive(b.t, &good[..n - 5], true);
    b.fc.receive(b.t, &[0xFD; 300], true);
    b.fc.receive(b.t, b"hello, autopilot", true);
    for len in 0..good.len() {
        b.fc.receive(b.t, &good[..len], false); // byte-stream pieces, reassembled
    }
    // An unknown command id, as raw COMMAND_LONG bytes: answered UNSUPPORTED.
    let mut p = [0u8; 33];
    p[28..30].copy_from_slice(&31_999u16.to_le_bytes());
    p[30] = 1;
    p[31] = 1;
    let n = b.enc.encode_payload(msg::COMMAND_LONG, &p, None, &mut buf);
    b.fc.receive(b.t, &buf[..n], true);
    assert_eq!(
        b.command(MavCmd::MAV_CMD_DO_SET_SERVO, 1.0, 1500.0, 0.0),
        MavResult::MAV_RESULT_UNSUPPORTED
    );
    b.run(1.5);
    let s = b.fc.rx_stats();
    assert!(s.bad_crc >= 2, "{s:?}");
    assert_eq!(
        s.truncated,
        1 + 1,
        "the cut datagram and the 0xFD run's last partial frame"
    );
    assert!(s.garbage_bytes > 16);
    let c = &b.fc.record().counters;
    assert_eq!(c.commands_unsupported, 2);
    assert!(b
        .fc
        .record()
        .commands
        .iter()
        .any(|r| r.command == 31_999 && r.result == 3));
    assert!(
        b.rx.iter()
            .filter(|(_, m)| matches!(m, MavMessage::HEARTBEAT(_)))
            .count()
            >= 2,
        "still alive"
    );
}

#[test]
fn ardupilot_guided_accepts_at_once_and_stops_after_guid_timeout() {
    let mut b = Bench::new(FcConfig::for_flavour(Flavour::Ardupilot), vec![]);
    b.run(1.0);
    let cm =
        b.rx.iter()
            .rev()
            .find_map(|(_, m)| match m {
                MavMessage::HEARTBEAT(h) => Some((h.custom_mode, h.autopilot as u32)),
                _ => None,
            })
            .unwrap();
    assert_eq!(cm, (5, 3), "LOITER, MAV_AUTOPILOT_ARDUPILOTMEGA");
    assert_eq!(
        b.command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 4.0, 0.0),
        MavResult::MAV_RESULT_ACCEPTED
    );
    b.run(0.05);
    let hb =
        b.rx.iter()
            .rev()
            .find_map(|(_, m)| match m {
                MavMessage::HEARTBEAT(h) => Some(h.custom_mode),
                _ => None,
            })
            .unwrap();
    assert_eq!(hb, 4, "GUIDED");
    b.setpoint(2.0, 0.0, 0.0);
    let sent = b.t;
    b.run(2.8);
    assert!(
        b.veh.state().vel[0] > 1.9,
        "flies the one setpoint until GUID_TIMEOUT"
    );
    b.run(1.5);
    let v = b.veh.state().vel[0];
    assert!(v.abs() < 0.3, "stopped after 3 s: v = {v}");
    let note =
        b.fc.record()
            .notes
            .iter()
            .find(|n| n.kind == "guided_timeout")
            .unwrap();
    assert!((note.t - sent - 3.0).abs() < 0.02, "{}", note.t - sent);
    assert_eq!(b.fc.mode(), Mode::Offboard, "stays in GUIDED");
    // A new setpoint flies again.
    b.setpoint(1.0, 0.0, 0.0);
    b.run(1.5);
    assert!(b.veh.state().vel[0] > 0.9);
    assert_eq!(
        b.fc.record().counters.failsafes,
        0,
        "no offboard-loss failsafe on ArduPilot"
    );
}

#[test]
fn arming_and_takeoff_from_the_ground() {
    let mut b = Bench::new(px4(), vec![]);
    b.fc = FcEmulator::new(px4(), vec![]).unwrap(); // disarmed
    b.veh = KinematicVehicle::on_ground(0.0, 0.0, 0.0);
    b.run(0.5);
    assert_eq!(
        b.command(MavCmd::MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 0.0),
        MavResult::MAV_RESULT_DENIED,
        "disarmed"
    );
    assert_eq!(
        b.command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0, 0.0),
        MavResult::MAV_RESULT_ACCEPTED
    );
    // PX4's takeoff altitude is AMSL (param7): home 488 m + 3 m.
    let from = b.rx.len();
    b.send(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param7: 491.0,
        command: MavCmd::MAV_CMD_NAV_TAKEOFF,
        target_system: 1,
        target_component: 1,
        ..Default::default()
    }));
    assert!(b.rx[from..].iter().any(|(_, m)| matches!(m, MavMessage::COMMAND_ACK(a) if a.result == MavResult::MAV_RESULT_ACCEPTED)));
    b.run(6.0);
    let z = b.veh.state().pos[2];
    assert!((z + 3.0).abs() < 0.2, "at 3 m: z = {z}");
    assert_eq!(b.fc.mode(), Mode::Hold, "AUTO.LOITER after takeoff");
    let base =
        b.rx.iter()
            .rev()
            .find_map(|(_, m)| match m {
                MavMessage::HEARTBEAT(h) => Some(h.base_mode),
                _ => None,
            })
            .unwrap();
    assert!(base.contains(
        MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    ));
    assert_eq!(
        b.command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 0.0, 0.0),
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
        "no disarming in the air"
    );
}

#[test]
fn reboot_silences_then_returns_with_fresh_state() {
    let ev = vec![ScriptedEvent {
        at: 3.0,
        kind: EventKind::Reboot { down_s: 2.0 },
    }];
    let mut b = Bench::new(px4(), ev);
    b.stream(20.0, 1.5, 0.0);
    b.set_offboard();
    b.stream(20.0, 1.6, 0.0);
    let n = b.rx.len();
    b.stream(20.0, 1.8, 0.0); // t 3.1 .. 4.9: down
    assert_eq!(b.rx.len(), n, "nothing at all while rebooting");
    b.run(0.3);
    assert_eq!(b.hb_mode(), (4, 3), "back in AUTO.LOITER, not OFFBOARD");
    let tb =
        b.rx.iter()
            .rev()
            .find_map(|(_, m)| match m {
                MavMessage::LOCAL_POSITION_NED(p) => Some(p.time_boot_ms),
                _ => None,
            })
            .unwrap();
    assert!(tb < 400, "time_boot_ms restarted: {tb}");
    assert_eq!(
        b.set_offboard(),
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
        "stream starts over"
    );
    assert_eq!(b.fc.record().counters.reboots, 1);
}

#[test]
fn link_drop_and_telemetry_stall_and_corruption() {
    let ev = vec![
        ScriptedEvent {
            at: 1.0,
            kind: EventKind::TelemetryStall { duration_s: 1.0 },
        },
        ScriptedEvent {
            at: 3.0,
            kind: EventKind::LinkDrop { duration_s: 1.0 },
        },
        ScriptedEvent {
            at: 5.0,
            kind: EventKind::Corrupt {
                frames: 20,
                how: CorruptKind::BitFlip,
            },
        },
    ];
    let mut b = Bench::new(px4(), ev);
    b.run(6.0);
    let count = |b: &Bench, t0: f64, t1: f64, f: &dyn Fn(&MavMessage) -> bool| {
        b.rx.iter()
            .filter(|(t, m)| *t >= t0 && *t < t1 && f(m))
            .count()
    };
    let is_pos = |m: &MavMessage| matches!(m, MavMessage::LOCAL_POSITION_NED(_));
    let is_hb = |m: &MavMessage| matches!(m, MavMessage::HEARTBEAT(_));
    assert_eq!(count(&b, 1.01, 1.99, &is_pos), 0, "telemetry stalled");
    assert!(count(&b, 0.9, 2.1, &is_hb) >= 1, "heartbeat goes on");
    assert!(
        count(&b, 2.1, 2.9, &is_pos) > 20,
        "and telemetry resumes (30 Hz)"
    );
    assert_eq!(count(&b, 3.01, 3.99, &|_| true), 0, "link down: nothing");
    assert!(b.fc.record().counters.frames_suppressed > 0);
    assert_eq!(b.fc.record().counters.frames_corrupted, 20);
    assert!(b.parser.stats.bad_crc >= 15, "{:?}", b.parser.stats);
}

#[test]
fn signing_checks_incoming_and_signs_outgoing() {
    let key = "0123456789abcdef".repeat(4);
    let cfg = FcConfig {
        signing: Some(SigningSettings {
            key_hex: key.clone(),
            link_id: 1,
            allow_unsigned: false,
            sign_outgoing: true,
        }),
        ..px4()
    };
    let k = sim_harness::fc::SigningKey::from_hex(&key, 0).unwrap();
    let mut b = Bench::new(cfg, vec![]);
    b.parser = Parser::new(Some(sim_harness::fc::codec::VerifyPolicy {
        key: k.clone(),
        allow_unsigned: false,
    }));
    b.run(1.0);
    assert!(
        b.parser.stats.signed_ok > 10 && b.parser.stats.unsigned == 0,
        "{:?}",
        b.parser.stats
    );
    // Unsigned: dropped and counted.
    b.stream(20.0, 1.5, 0.0);
    assert_eq!(b.fc.record().counters.setpoints_received, 0);
    assert_eq!(b.fc.rx_stats().unsigned_rejected, 30);
    // Wrong key: same.
    b.enc = Encoder::new(
        1,
        191,
        Some(sim_harness::fc::SigningKey::from_hex(&"ee".repeat(32), 0).unwrap()),
    );
    b.stream(20.0, 0.5, 0.0);
    assert_eq!(b.fc.rx_stats().bad_signature, 10);
    // Right key: flies.
    b.enc = Encoder::new(1, 191, Some(k));
    b.stream(20.0, 1.5, 0.0);
    assert_eq!(b.set_offboard(), MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(b.fc.record().counters.setpoints_received, 30);
}

#[test]
fn spoofed_heartbeats_are_unsigned_or_wrongly_signed() {
    let key = "42".repeat(32);
    let cfg = FcConfig {
        signing: Some(SigningSettings {
            key_hex: key.clone(),
            link_id: 0,
            allow_unsigned: false,
            sign_outgoing: true,
        }),
        ..px4()
    };
    let ev = vec![
        ScriptedEvent {
            at: 1.0,
            kind: EventKind::Spoof {
                count: 3,
                mode: "land".into(),
                signing: Default::default(),
            },
        },
        ScriptedEvent {
            at: 1.5,
            kind: EventKind::Spoof {
                count: 2,
                mode: "land".into(),
                signing: sim_harness::fc::script::SpoofSigning::WrongKey,
            },
        },
    ];
    let mut b = Bench::new(cfg, ev);
    b.parser = Parser::new(Some(sim_harness::fc::codec::VerifyPolicy {
        key: sim_harness::fc::SigningKey::from_hex(&key, 0).unwrap(),
        allow_unsigned: false,
    }));
    b.run(2.5);
    assert_eq!(b.parser.stats.unsigned_rejected, 3);
    assert_eq!(b.parser.stats.bad_signature, 2);
    assert!(b
        .rx
        .iter()
        .all(|(_, m)| !matches!(m, MavMessage::HEARTBEAT(h) if (h.custom_mode >> 24) == 6)));
    assert_eq!(b.fc.record().counters.frames_spoofed, 5);
}

#[test]
fn same_script_same_bytes() {
    let run = || {
        let ev = vec![ScriptedEvent {
            at: 0.5,
            kind: EventKind::Corrupt {
                frames: 10,
                how: CorruptKind::Garbage,
            },
        }];
        let mut fc = FcEmulator::new(px4(), ev).unwrap();
        let mut out = Vec::new();
        let s = KinematicVehicle::hovering(0.0, 0.0, 3.0, 0.0).state();
        for k in 1..400 {
            fc.update(k as f64 * 0.005, &s);
            fc.drain_outgoing(|f| out.extend_from_slice(f));
        }
        out
    };
    assert_eq!(run(), run());
}

#[test]
fn a_harness_stall_is_not_blamed_on_the_companion() {
    // Regression (HIL on a loaded machine): the harness was descheduled for ~0.4 s, sent
    // no telemetry meanwhile, then drained setpoints the companion had made on fresh
    // telemetry and judged them "moving on stale telemetry" at the late processing time.
    let mut b = Bench::new(px4(), vec![]);
    b.stream(20.0, 1.5, 0.0);
    b.set_offboard();
    b.stream(50.0, 0.5, 1.0);
    // The harness stalls: no update (no telemetry) for 0.5 s; the setpoints arrived right
    // after it last saw its link empty.
    let empty_at = b.t;
    b.t += 0.5;
    let mut buf = [0u8; MAX_FRAME];
    let n = b.enc.encode(
        &setpoint_msg(1.0, 0.0, 0.0, 0x05C7, MavFrame::MAV_FRAME_BODY_NED),
        &mut buf,
    );
    b.fc.receive_between(empty_at + 0.002, b.t, &buf[..n], true, None);
    assert_eq!(b.fc.record().counters.unsafe_setpoints, 0);
    // The same setpoint known to have arrived late is stale.
    b.fc.receive(b.t, &buf[..n], true);
    let c = &b.fc.record().counters;
    assert_eq!(c.unsafe_setpoints, 1);
    assert_eq!(c.unsafe_reasons.get("stale_telemetry"), Some(&1));
}

/// ArduCopter streams no EXTENDED_SYS_STATE until MAV_CMD_SET_MESSAGE_INTERVAL asks for
/// it (acknowledged), and its HEARTBEAT `system_status` is STANDBY on the ground (armed
/// or not) and ACTIVE in the air; PX4 streams EXTENDED_SYS_STATE from boot.
#[test]
fn ardupilot_sends_extended_sys_state_only_on_request_and_standby_on_the_ground() {
    use mavlink::dialects::common::MavState;
    let apm = FcConfig::for_flavour(Flavour::Ardupilot);
    let mut b = Bench::new(apm.clone(), vec![]);
    b.fc = FcEmulator::new(
        apm,
        vec![ScriptedEvent {
            at: 0.2,
            kind: EventKind::Arm,
        }],
    )
    .unwrap();
    b.veh = KinematicVehicle::on_ground(0.0, 0.0, 0.0);
    b.run(3.0);
    let ext = |b: &Bench, from: usize| {
        b.rx[from..]
            .iter()
            .filter(|(_, m)| matches!(m, MavMessage::EXTENDED_SYS_STATE(_)))
            .count()
    };
    let status = |b: &Bench| {
        b.rx.iter()
            .rev()
            .find_map(|(_, m)| match m {
                MavMessage::HEARTBEAT(h) => Some((h.system_status, h.base_mode)),
                _ => None,
            })
            .expect("heartbeat")
    };
    assert_eq!(ext(&b, 0), 0, "no EXTENDED_SYS_STATE unasked");
    let (st, base) = status(&b);
    assert!(b.fc.armed() && base.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED));
    assert_eq!(st, MavState::MAV_STATE_STANDBY, "armed on the ground");
    assert_eq!(
        b.command(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 245.0, 200_000.0, 0.0),
        MavResult::MAV_RESULT_ACCEPTED
    );
    let from = b.rx.len();
    b.run(1.0);
    let n = ext(&b, from);
    assert!(
        (4..=6).contains(&n),
        "{n} EXTENDED_SYS_STATE in 1 s at 5 Hz"
    );
    // In the air: ACTIVE.
    let mut b = Bench::new(FcConfig::for_flavour(Flavour::Ardupilot), vec![]);
    b.run(2.0);
    assert_eq!(status(&b).0, MavState::MAV_STATE_ACTIVE);
    assert_eq!(ext(&b, 0), 0);
    // PX4: streamed from the start.
    let mut b = Bench::new(px4(), vec![]);
    b.run(1.0);
    assert!(ext(&b, 0) >= 4);
}

/// What the real PX4 SITL (release/1.18, SIH) showed `tests/tests/sitl.rs`, copied into the
/// emulator: it boots in AUTO.LOITER; disarmed it takes OFFBOARD with no setpoint stream
/// (armed it refuses); SET_MESSAGE_INTERVAL for HEARTBEAT answers FAILED.
#[test]
fn px4_boots_in_auto_loiter_and_takes_offboard_while_disarmed() {
    let mut b = Bench::new(px4(), vec![]);
    b.fc = FcEmulator::new(px4(), vec![]).unwrap(); // booted, disarmed
    b.veh = KinematicVehicle::on_ground(0.0, 0.0, 0.0);
    b.run(1.1);
    assert_eq!(b.fc.mode(), Mode::Hold);
    assert_eq!(b.hb_mode(), (4, 3), "AUTO.LOITER in the boot heartbeat");
    assert_eq!(
        b.command(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 0.0, 100_000.0, 0.0),
        MavResult::MAV_RESULT_FAILED,
        "HEARTBEAT's interval"
    );
    assert_eq!(b.set_offboard(), MavResult::MAV_RESULT_ACCEPTED, "disarmed");
    assert_eq!(b.fc.mode(), Mode::Offboard);
    // Armed in the air with no stream: refused.
    let mut b = Bench::new(px4(), vec![]);
    b.run(0.5);
    assert_eq!(
        b.fc.mode(),
        Mode::Hold,
        "airborne after take-off: AUTO.LOITER"
    );
    assert_eq!(b.set_offboard(), MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
}

/// PX4 sends its HEARTBEAT only in its 1 Hz slot, also after a mode change; ArduPilot
/// sends one at once on every mode change (the real SITLs: PX4's AUTO.LOITER showed
/// ~1 s after the switch on one link, ArduCopter's LOITER 37 ms after it on both).
#[test]
fn heartbeat_on_mode_change_as_each_autopilot_does() {
    for (flavour, hold, burst) in [(Flavour::Px4, 4.0, false), (Flavour::Ardupilot, 17.0, true)] {
        let mut b = Bench::new(FcConfig::for_flavour(flavour), vec![]);
        b.run(1.3); // heartbeats at 0 and 1 s
        let from = b.rx.len();
        let t_switch = b.t;
        let (p2, p3) = match flavour {
            Flavour::Px4 => (hold, 3.0),
            Flavour::Ardupilot => (hold, 0.0),
        };
        // PX4: first POSCTL so that AUTO.LOITER is a change; ArduPilot: LOITER to BRAKE.
        if flavour == Flavour::Px4 {
            assert_eq!(
                b.command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 3.0, 0.0),
                MavResult::MAV_RESULT_ACCEPTED
            );
        }
        assert_eq!(
            b.command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, p2, p3),
            MavResult::MAV_RESULT_ACCEPTED
        );
        b.run(0.3);
        let hb_soon = b.rx[from..]
            .iter()
            .any(|(t, m)| matches!(m, MavMessage::HEARTBEAT(_)) && *t < t_switch + 0.3);
        assert_eq!(hb_soon, burst, "{flavour:?}: a heartbeat at once");
        b.run(1.0);
        let next = b.rx[from..]
            .iter()
            .find(|(_, m)| matches!(m, MavMessage::HEARTBEAT(_)))
            .map(|(t, _)| t - t_switch)
            .expect("the next heartbeat");
        assert!(next < 1.0, "{flavour:?}: the next heartbeat {next} s later");
    }
}

/// PX4's onboard link streams ATTITUDE at ~100 Hz, LOCAL_POSITION_NED at ~30 Hz, ALTITUDE
/// at 10 Hz, EXTENDED_SYS_STATE at 5 Hz, HEARTBEAT at 1 Hz (measured on the real SITL:
/// 97.9, 29.7, 9.9, 5.0, 1.0).
#[test]
fn px4_streams_at_the_real_onboard_link_rates() {
    let mut b = Bench::new(px4(), vec![]);
    b.run(0.5);
    let from = b.rx.len();
    b.run(10.0);
    let count = |f: fn(&MavMessage) -> bool| b.rx[from..].iter().filter(|(_, m)| f(m)).count();
    let att = count(|m| matches!(m, MavMessage::ATTITUDE(_)));
    let pos = count(|m| matches!(m, MavMessage::LOCAL_POSITION_NED(_)));
    let alt = count(|m| matches!(m, MavMessage::ALTITUDE(_)));
    let ext = count(|m| matches!(m, MavMessage::EXTENDED_SYS_STATE(_)));
    let hb = count(|m| matches!(m, MavMessage::HEARTBEAT(_)));
    assert!((990..=1010).contains(&att), "ATTITUDE {att} in 10 s");
    assert!(
        (295..=305).contains(&pos),
        "LOCAL_POSITION_NED {pos} in 10 s"
    );
    assert!((99..=101).contains(&alt), "ALTITUDE {alt} in 10 s");
    assert!((49..=51).contains(&ext), "EXTENDED_SYS_STATE {ext} in 10 s");
    assert!((9..=11).contains(&hb), "HEARTBEAT {hb} in 10 s");
    // A rate asked for moves only that message.
    assert_eq!(
        b.command(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 32.0, 20_000.0, 0.0),
        MavResult::MAV_RESULT_ACCEPTED
    );
    let from = b.rx.len();
    b.run(2.0);
    let pos = b.rx[from..]
        .iter()
        .filter(|(_, m)| matches!(m, MavMessage::LOCAL_POSITION_NED(_)))
        .count();
    let alt = b.rx[from..]
        .iter()
        .filter(|(_, m)| matches!(m, MavMessage::ALTITUDE(_)))
        .count();
    assert!(
        (98..=102).contains(&pos),
        "LOCAL_POSITION_NED at 50 Hz: {pos} in 2 s"
    );
    assert!(
        (19..=21).contains(&alt),
        "ALTITUDE still 10 Hz: {alt} in 2 s"
    );
}
