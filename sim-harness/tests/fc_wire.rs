//! The emulator on the wire, in real time: a small MAVLink client written with the `mavlink`
//! crate (not our codec) does the PX4 handshake over UDP and over a pty serial link, the
//! ArduPilot GUIDED timeout, and talks signed MAVLink 2. Timing assertions leave room for a
//! loaded 2-core machine; the exact thresholds are pinned by `fc_lockstep.rs`.

// MAV_FRAME_BODY_NED (8) is deprecated in the XML in favour of BODY_FRD, but it is what
// PX4 and ArduPilot take for velocity setpoints and what the daemon sends.
#![allow(deprecated)]

use std::fs::File;
use std::io::{Read, Write};
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavFrame, MavMessage, MavModeFlag, MavResult, MavState, MavType,
    PositionTargetTypemask, COMMAND_LONG_DATA, HEARTBEAT_DATA, SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use mavlink::{MavHeader, MavlinkReader, MavlinkVersion, SigningConfig, SigningData};
use sim_harness::fc::runner::{spawn, EmulatorHandle};
use sim_harness::fc::script::{EventKind, ScriptedEvent};
use sim_harness::fc::{
    FcConfig, FcEmulator, Flavour, KinematicVehicle, Link, LinkAddr, SigningSettings,
};

enum Tx {
    Udp(UdpSocket, SocketAddr),
    Pty(File),
}

/// A companion computer's MAVLink endpoint: sys 1, comp 191.
struct Client {
    tx: Arc<Mutex<(Tx, u8)>>,
    rx: mpsc::Receiver<(Instant, MavMessage)>,
    signing: Option<Arc<SigningData>>,
    seen: Vec<(Instant, MavMessage)>,
    stop: Arc<AtomicBool>,
}

fn signing(key: [u8; 32]) -> Arc<SigningData> {
    Arc::new(SigningData::from_config(SigningConfig::new(
        key, 0, true, false,
    )))
}

impl Client {
    fn udp(emulator: SocketAddr, signing: Option<Arc<SigningData>>) -> Client {
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(50)))
            .unwrap();
        let rsock = sock.try_clone().unwrap();
        let (txc, rx) = mpsc::channel();
        let stop = Arc::new(AtomicBool::new(false));
        let (st, sg) = (stop.clone(), signing.clone());
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while !st.load(Ordering::Relaxed) {
                let Ok(n) = rsock.recv(&mut buf) else {
                    continue;
                };
                let mut r = MavlinkReader::new(&buf[..n]);
                while let Ok((_, m)) =
                    r.read_message_signed::<MavMessage>(MavlinkVersion::V2, sg.as_deref())
                {
                    if txc.send((Instant::now(), m)).is_err() {
                        return;
                    }
                }
            }
        });
        Client {
            tx: Arc::new(Mutex::new((Tx::Udp(sock, emulator), 0))),
            rx,
            signing,
            seen: Vec::new(),
            stop,
        }
    }

    fn pty(path: &std::path::Path, signing: Option<Arc<SigningData>>) -> Client {
        let f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .unwrap();
        let rf = f.try_clone().unwrap();
        let (txc, rx) = mpsc::channel();
        let stop = Arc::new(AtomicBool::new(false));
        let sg = signing.clone();
        std::thread::spawn(move || {
            // A serial port is a byte stream: the reader resynchronises across reads.
            let mut r = MavlinkReader::new(ReadPty(rf));
            loop {
                match r.read_message_signed::<MavMessage>(MavlinkVersion::V2, sg.as_deref()) {
                    Ok((_, m)) => {
                        if txc.send((Instant::now(), m)).is_err() {
                            return;
                        }
                    }
                    Err(mavlink::error::MessageReadError::Io(_)) => return,
                    Err(_) => {}
                }
            }
        });
        Client {
            tx: Arc::new(Mutex::new((Tx::Pty(f), 0))),
            rx,
            signing,
            seen: Vec::new(),
            stop,
        }
    }

    fn send(&self, msg: &MavMessage) {
        send_on(&self.tx, self.signing.as_deref(), msg);
    }

    fn send_raw(&self, bytes: &[u8]) {
        match &mut self.tx.lock().unwrap().0 {
            Tx::Udp(s, a) => {
                s.send_to(bytes, *a).unwrap();
            }
            Tx::Pty(f) => f.write_all(bytes).unwrap(),
        }
    }

    fn pump(&mut self) {
        while let Ok(x) = self.rx.try_recv() {
            self.seen.push(x);
        }
    }

    /// Wait up to `timeout` for a message `f` accepts.
    fn wait<T>(
        &mut self,
        timeout: Duration,
        mut f: impl FnMut(&MavMessage) -> Option<T>,
    ) -> Option<T> {
        let end = Instant::now() + timeout;
        loop {
            let left = end.saturating_duration_since(Instant::now());
            match self.rx.recv_timeout(left.min(Duration::from_millis(20))) {
                Ok((t, m)) => {
                    let r = f(&m);
                    self.seen.push((t, m));
                    if r.is_some() {
                        return r;
                    }
                }
                Err(_) if Instant::now() >= end => return None,
                Err(_) => {}
            }
        }
    }

    fn heartbeat_mode(&mut self, timeout: Duration) -> Option<(u32, u32)> {
        self.wait(timeout, |m| match m {
            MavMessage::HEARTBEAT(h) => {
                Some(((h.custom_mode >> 16) & 0xff, (h.custom_mode >> 24) & 0xff))
            }
            _ => None,
        })
    }

    /// Wait for a HEARTBEAT whose main mode is `main`; returns when it arrived.
    fn wait_mode(&mut self, main: u32, timeout: Duration) -> Option<Instant> {
        let mut at = None;
        self.wait(timeout, |m| match m {
            MavMessage::HEARTBEAT(h) if (h.custom_mode >> 16) & 0xff == main => {
                at = Some(Instant::now());
                Some(())
            }
            _ => None,
        })?;
        at
    }

    fn command(&mut self, cmd: MavCmd, p1: f32, p2: f32) -> Option<MavResult> {
        self.send(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p1,
            param2: p2,
            command: cmd,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        }));
        self.wait(Duration::from_secs(2), |m| match m {
            MavMessage::COMMAND_ACK(a) if a.command == cmd => Some(a.result),
            _ => None,
        })
    }

    /// Stream body-frame velocity setpoints at `hz` from a thread until the guard drops.
    fn stream(&self, hz: f64, vx: f32) -> Streamer {
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, sg, st) = (self.tx.clone(), self.signing.clone(), stop.clone());
        let h = std::thread::spawn(move || {
            let t0 = Instant::now();
            let mut k = 0u32;
            while !st.load(Ordering::Relaxed) {
                send_on(&tx, sg.as_deref(), &setpoint(vx));
                k += 1;
                let next = t0 + Duration::from_secs_f64(k as f64 / hz);
                std::thread::sleep(next.saturating_duration_since(Instant::now()));
            }
        });
        Streamer { stop, h: Some(h) }
    }
}

impl Drop for Client {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

struct ReadPty(File);
impl Read for ReadPty {
    fn read(&mut self, b: &mut [u8]) -> std::io::Result<usize> {
        self.0.read(b)
    }
}

struct Streamer {
    stop: Arc<AtomicBool>,
    h: Option<std::thread::JoinHandle<()>>,
}

impl Streamer {
    fn halt(mut self) -> Instant {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.h.take() {
            h.join().unwrap();
        }
        Instant::now()
    }
}

impl Drop for Streamer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

fn send_on(tx: &Mutex<(Tx, u8)>, sg: Option<&SigningData>, msg: &MavMessage) {
    let mut g = tx.lock().unwrap();
    let seq = g.1;
    g.1 = seq.wrapping_add(1);
    let header = MavHeader {
        system_id: 1,
        component_id: 191,
        sequence: seq,
    };
    let mut v = Vec::new();
    mavlink::write_v2_msg_signed(&mut v, header, msg, sg).unwrap();
    match &mut g.0 {
        Tx::Udp(s, a) => {
            let _ = s.send_to(&v, *a);
        }
        Tx::Pty(f) => {
            let _ = f.write_all(&v);
        }
    }
}

fn setpoint(vx: f32) -> MavMessage {
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        target_system: 1,
        target_component: 1,
        coordinate_frame: MavFrame::MAV_FRAME_BODY_NED,
        type_mask: PositionTargetTypemask::from_bits_retain(0x05C7),
        vx,
        ..Default::default()
    })
}

fn companion_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn emulator(cfg: FcConfig, events: Vec<ScriptedEvent>, addr: LinkAddr) -> EmulatorHandle {
    let mut fc = FcEmulator::new(cfg, events).unwrap();
    fc.start_airborne();
    let link = Link::open(&addr).unwrap();
    spawn(
        fc,
        link,
        Box::new(KinematicVehicle::hovering(0.0, 0.0, 5.0, 0.0)),
        250.0,
    )
    .unwrap()
}

fn udp_pair(
    cfg: FcConfig,
    events: Vec<ScriptedEvent>,
    sg: Option<Arc<SigningData>>,
) -> (EmulatorHandle, Client) {
    let emu = emulator(cfg, events, "udpin:127.0.0.1:0".parse().unwrap());
    let c = Client::udp(emu.local_addr.unwrap(), sg);
    (emu, c)
}

/// The PX4 handshake, whatever the link: rejected without a stream, accepted after it,
/// flies, and falls back to AUTO.LOITER when the stream stops.
fn px4_handshake(emu: EmulatorHandle, mut c: Client) {
    c.send(&companion_heartbeat()); // UDP: tells the emulator where we are
    assert_eq!(
        c.heartbeat_mode(Duration::from_secs(3)),
        Some((4, 3)),
        "PX4 boots in AUTO.LOITER"
    );
    assert_eq!(
        c.command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 6.0),
        Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED)
    );
    let s = c.stream(30.0, 0.0);
    std::thread::sleep(Duration::from_millis(400));
    assert_eq!(
        c.command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 6.0),
        Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED),
        "0.4 s of stream is not enough"
    );
    std::thread::sleep(Duration::from_millis(900));
    assert_eq!(
        c.command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 6.0),
        Some(MavResult::MAV_RESULT_ACCEPTED)
    );
    assert!(
        c.wait_mode(6, Duration::from_secs(2)).is_some(),
        "HEARTBEAT confirms OFFBOARD"
    );
    drop(s);
    let s = c.stream(30.0, 1.5);
    let v = c.wait(Duration::from_secs(4), |m| match m {
        MavMessage::LOCAL_POSITION_NED(p) if p.vx > 1.4 => Some(p.vx),
        _ => None,
    });
    assert!(v.is_some(), "the vehicle flies the setpoints");
    let stopped = s.halt();
    let at = c
        .wait_mode(4, Duration::from_secs(3))
        .expect("offboard-loss failsafe");
    let dt = at.duration_since(stopped).as_secs_f64();
    // COM_OF_LOSS_T (1 s), then PX4's next 1 Hz HEARTBEAT tells it.
    assert!(
        (0.9..2.3).contains(&dt),
        "failsafe {dt:.3} s after the last setpoint"
    );
    assert!(c.wait(Duration::from_secs(1), |m| match m {
        MavMessage::STATUSTEXT(t) if t.text.to_str().unwrap_or("").contains("offboard control lost") => Some(()),
        _ => None,
    })
    .is_some() || c.seen.iter().any(|(_, m)| matches!(m, MavMessage::STATUSTEXT(t) if t.text.to_str().unwrap_or("").contains("offboard control lost"))));
    let rec = emu.lock().record().clone();
    assert!(
        rec.counters.setpoints_applied > 20,
        "{}",
        rec.counters.setpoints_applied
    );
    assert_eq!(rec.counters.unsafe_setpoints, 0);
    assert!(rec.counters.companion_heartbeats >= 1);
    let telemetry = c
        .seen
        .iter()
        .filter(|(_, m)| matches!(m, MavMessage::ATTITUDE(_)))
        .count();
    assert!(telemetry > 100, "100 Hz attitude: {telemetry}");
    emu.stop().unwrap();
}

#[test]
fn px4_handshake_over_udp() {
    let (emu, c) = udp_pair(FcConfig::for_flavour(Flavour::Px4), vec![], None);
    px4_handshake(emu, c);
}

#[test]
fn px4_handshake_over_a_pty_serial_link() {
    let emu = emulator(
        FcConfig::for_flavour(Flavour::Px4),
        vec![],
        LinkAddr::Pty(None),
    );
    let path = emu.pty_path.clone().unwrap();
    assert!(
        emu.peer_address.starts_with("serial:/dev/pts/") && emu.peer_address.ends_with(":921600")
    );
    let c = Client::pty(&path, None);
    px4_handshake(emu, c);
}

#[test]
fn pilot_takeover_over_udp_is_seen_in_the_next_heartbeat() {
    let ev = vec![ScriptedEvent {
        at: 2.5,
        kind: EventKind::PilotMode {
            mode: "posctl".into(),
        },
    }];
    let (emu, mut c) = udp_pair(FcConfig::for_flavour(Flavour::Px4), ev, None);
    c.send(&companion_heartbeat());
    let s = c.stream(30.0, 0.5);
    std::thread::sleep(Duration::from_millis(1300));
    assert_eq!(
        c.command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 6.0),
        Some(MavResult::MAV_RESULT_ACCEPTED)
    );
    assert!(c.wait_mode(6, Duration::from_secs(2)).is_some());
    // A compliant companion: stop the moment the HEARTBEAT says the pilot has it.
    assert!(
        c.wait_mode(3, Duration::from_secs(3)).is_some(),
        "POSCTL announced"
    );
    s.halt();
    std::thread::sleep(Duration::from_millis(300));
    let rec = emu.lock().record().clone();
    assert_eq!(
        rec.counters.unsafe_setpoints, 0,
        "{:?}",
        rec.counters.unsafe_reasons
    );
    assert!(rec
        .modes
        .iter()
        .any(|m| m.cause == "pilot" && m.to == "POSCTL"));
    emu.stop().unwrap();
}

#[test]
fn ardupilot_guided_times_out_over_udp() {
    let (emu, mut c) = udp_pair(FcConfig::for_flavour(Flavour::Ardupilot), vec![], None);
    c.send(&companion_heartbeat());
    assert!(c
        .wait(Duration::from_secs(3), |m| match m {
            MavMessage::HEARTBEAT(h)
                if h.custom_mode == 5
                    && h.autopilot == MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA =>
                Some(()),
            _ => None,
        })
        .is_some());
    assert_eq!(
        c.command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 4.0),
        Some(MavResult::MAV_RESULT_ACCEPTED)
    );
    c.send(&setpoint(2.0));
    let sent = Instant::now();
    assert!(c
        .wait(Duration::from_secs(2), |m| match m {
            MavMessage::LOCAL_POSITION_NED(p) if p.vx > 1.8 => Some(()),
            _ => None,
        })
        .is_some());
    // Moving until ~3 s, stopped soon after.
    let stopped = c
        .wait(Duration::from_secs(6), |m| match m {
            MavMessage::LOCAL_POSITION_NED(p) if p.vx < 0.2 => Some(Instant::now()),
            _ => None,
        })
        .expect("stops");
    let dt = stopped.duration_since(sent).as_secs_f64();
    assert!(
        (3.0..5.0).contains(&dt),
        "stopped {dt:.2} s after the only setpoint"
    );
    assert_eq!(emu.lock().record().counters.guided_timeouts, 1);
    emu.stop().unwrap();
}

#[test]
fn malformed_bytes_on_the_wire_are_counted_and_the_link_survives() {
    let (emu, mut c) = udp_pair(FcConfig::for_flavour(Flavour::Px4), vec![], None);
    c.send(&companion_heartbeat());
    assert!(c.heartbeat_mode(Duration::from_secs(3)).is_some());
    let mut v = Vec::new();
    mavlink::write_v2_msg(
        &mut v,
        MavHeader {
            system_id: 1,
            component_id: 191,
            sequence: 0,
        },
        &setpoint(1.0),
    )
    .unwrap();
    let mut bad = v.clone();
    bad[14] ^= 0x01;
    c.send_raw(&bad);
    c.send_raw(&v[..v.len() / 2]);
    c.send_raw(&[0xFD, 0xFF, 0x00]);
    c.send_raw(&[0u8; 1000]);
    c.send(&MavMessage::SET_POSITION_TARGET_LOCAL_NED(
        SET_POSITION_TARGET_LOCAL_NED_DATA {
            target_system: 1,
            target_component: 1,
            coordinate_frame: MavFrame::MAV_FRAME_BODY_NED,
            type_mask: PositionTargetTypemask::from_bits_retain(0x05C7),
            vx: f32::NAN,
            ..Default::default()
        },
    ));
    assert_eq!(
        c.command(MavCmd::MAV_CMD_DO_SET_SERVO, 1.0, 1500.0),
        Some(MavResult::MAV_RESULT_UNSUPPORTED)
    );
    c.pump();
    assert!(
        c.heartbeat_mode(Duration::from_secs(3)).is_some(),
        "still alive"
    );
    let (rx, counters) = {
        let g = emu.lock();
        (g.rx_stats(), g.record().counters.clone())
    };
    assert!(rx.bad_crc >= 1 && rx.truncated >= 2, "{rx:?}");
    assert_eq!(counters.setpoints_ignored["non_finite"], 1);
    assert_eq!(counters.commands_unsupported, 1);
    emu.stop().unwrap();
}

#[test]
fn signed_link_accepts_the_key_and_ignores_everyone_else() {
    let key = [7u8; 32];
    let hex: String = key.iter().map(|b| format!("{b:02x}")).collect();
    let cfg = FcConfig {
        signing: Some(SigningSettings {
            key_hex: hex,
            link_id: 0,
            allow_unsigned: false,
            sign_outgoing: true,
        }),
        ..FcConfig::for_flavour(Flavour::Px4)
    };
    let emu = emulator(cfg, vec![], "udpin:127.0.0.1:0".parse().unwrap());
    let addr = emu.local_addr.unwrap();
    // The right key: our heartbeats are read (they are signed), commands answered.
    let mut good = Client::udp(addr, Some(signing(key)));
    good.send(&companion_heartbeat());
    assert_eq!(good.heartbeat_mode(Duration::from_secs(3)), Some((4, 3)));
    assert_eq!(
        good.command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 3.0),
        Some(MavResult::MAV_RESULT_ACCEPTED)
    );
    // Unsigned and wrongly signed peers get nothing answered.
    let mut unsigned = Client::udp(addr, None);
    assert_eq!(
        unsigned.command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 3.0),
        None
    );
    let mut wrong = Client::udp(addr, Some(signing([9u8; 32])));
    assert_eq!(wrong.command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 3.0), None);
    let rx = emu.lock().rx_stats();
    assert_eq!(rx.unsigned_rejected, 1);
    assert_eq!(rx.bad_signature, 1);
    assert!(rx.signed_ok >= 2);
    emu.stop().unwrap();
}
