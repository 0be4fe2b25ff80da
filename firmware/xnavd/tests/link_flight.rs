//! The link parts of a flight, end to end over UDP: a fake autopilot (made with the
//! mavlink crate, PX4 and ArduPilot flavours) against the real link task driven by the
//! handshake at 60 Hz. Pre-stream before the mode request, the switch confirmed from the
//! heartbeat (after the pilot's hand-over switch), navigation setpoints, a pilot override that stops the setpoints within a
//! tick, no fight for control afterwards; with signing, an impostor's heartbeat ignored.

mod link_common;

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use link_common::*;
use mavlink::dialects::common::*;
use mavlink::{MavHeader, MavlinkReader, SigningData};
use xnav_logic::handshake::{Engage, Flavour, Handshake, HandshakeConfig, ReadyMode};
use xnav_proto::mav::{OutFrame, Setpoint};
use xnavd::link::{self, mono_us, LinkConfig, SigningConfig};

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Px4,
    Apm,
}

impl Kind {
    fn ours(self) -> u32 {
        match self {
            Kind::Px4 => 6 << 16,
            Kind::Apm => 4,
        }
    }
    fn pilot(self) -> u32 {
        match self {
            Kind::Px4 => 3 << 16, // POSCTL
            Kind::Apm => 5,       // LOITER
        }
    }
    fn heartbeat(self, mode: u32) -> MavMessage {
        match self {
            Kind::Px4 => hb_px4(mode >> 16, 0, true),
            Kind::Apm => hb_apm(mode, true),
        }
    }
}

#[derive(Debug, Clone, Copy)]
enum Event {
    Setpoint { vx: f32, at: Instant },
    SetMode { mode: f32, at: Instant },
    ModeChanged { mode: u32, at: Instant },
}

/// A fake autopilot: heartbeat at 10 Hz, telemetry at 50 Hz, OFFBOARD/GUIDED granted
/// after half a second of setpoints, and a pilot who takes over `override_after` after
/// the switch.
struct Fc {
    sock: UdpSocket,
    kind: Kind,
    signing: Option<SigningData>,
    impostor: Option<SigningData>,
    override_after: Duration,
    log: Arc<Mutex<Vec<Event>>>,
    stop: Arc<AtomicBool>,
}

impl Fc {
    fn send(&self, to: SocketAddr, m: &MavMessage, seq: &mut u8) {
        let bytes = match &self.signing {
            Some(s) => frame_signed(m, 1, 1, *seq, s),
            None => frame(m, 1, 1, *seq),
        };
        *seq = seq.wrapping_add(1);
        let _ = self.sock.send_to(&bytes, to);
    }

    fn run(self) {
        self.sock
            .set_read_timeout(Some(Duration::from_millis(2)))
            .expect("timeout");
        let mut daemon: Option<SocketAddr> = None;
        let mut mode = match self.kind {
            Kind::Px4 => 3 << 16,
            Kind::Apm => 5,
        };
        let mut seq = 0u8;
        let mut first_setpoint: Option<Instant> = None;
        let mut switched_at: Option<Instant> = None;
        let mut overridden = false;
        let mut next_hb = Instant::now();
        let mut next_tel = Instant::now();
        let mut next_impostor = Instant::now();
        let mut first_contact: Option<Instant> = None;
        let mut buf = [0u8; 2048];
        while !self.stop.load(Ordering::Relaxed) {
            let now = Instant::now();
            if let Ok((n, from)) = self.sock.recv_from(&mut buf) {
                daemon = Some(from);
                let mut r = MavlinkReader::new(&buf[..n]);
                loop {
                    let got: Result<(MavHeader, MavMessage), _> = match &self.signing {
                        Some(s) => r.read_message_signed(mavlink::MavlinkVersion::V2, Some(s)),
                        None => r.read_message(mavlink::MavlinkVersion::V2),
                    };
                    let Ok((h, m)) = got else { break };
                    assert_eq!((h.system_id, h.component_id), (1, 191));
                    match m {
                        MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => {
                            assert_eq!(d.type_mask.bits(), 0x05C7);
                            first_setpoint.get_or_insert(now);
                            self.log
                                .lock()
                                .unwrap()
                                .push(Event::Setpoint { vx: d.vx, at: now });
                        }
                        MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_MODE => {
                            self.log.lock().unwrap().push(Event::SetMode {
                                mode: c.param2,
                                at: now,
                            });
                            let streamed = first_setpoint
                                .is_some_and(|t| now - t > Duration::from_millis(500));
                            let want = match self.kind {
                                Kind::Px4 => (c.param2 as u32) << 16,
                                Kind::Apm => c.param2 as u32,
                            };
                            let result = if streamed && !overridden && want == self.kind.ours() {
                                mode = want;
                                switched_at = Some(now);
                                self.log
                                    .lock()
                                    .unwrap()
                                    .push(Event::ModeChanged { mode, at: now });
                                MavResult::MAV_RESULT_ACCEPTED
                            } else {
                                MavResult::MAV_RESULT_DENIED
                            };
                            let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                                command: c.command,
                                result,
                                progress: 0,
                                result_param2: 0,
                                target_system: 1,
                                target_component: 191,
                            });
                            self.send(from, &ack, &mut seq);
                            next_hb = now; // report the (new) mode at once
                        }
                        _ => {}
                    }
                }
            }
            let Some(to) = daemon else { continue };
            let since_contact = now - *first_contact.get_or_insert(now);
            // The pilot flips the switch: the heartbeat goes out immediately.
            if !overridden && switched_at.is_some_and(|t| now - t >= self.override_after) {
                overridden = true;
                mode = self.kind.pilot();
                self.log.lock().unwrap().push(Event::ModeChanged {
                    mode,
                    at: Instant::now(),
                });
                next_hb = now;
            }
            if now >= next_hb {
                next_hb = now + Duration::from_millis(100);
                self.send(to, &self.kind.heartbeat(mode), &mut seq);
            }
            if now >= next_tel {
                next_tel = now + Duration::from_millis(20);
                self.send(to, &attitude(0.3, 0.0), &mut seq);
                self.send(to, &position([0.0, 0.0, -5.0], [0.0; 3]), &mut seq);
                // PX4 streams its landed state; ArduCopter does not (its heartbeat's
                // system_status ACTIVE and the height say "in the air").
                if self.kind == Kind::Px4 {
                    let ext = MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                        vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
                        landed_state: MavLandedState::MAV_LANDED_STATE_IN_AIR,
                    });
                    self.send(to, &ext, &mut seq);
                }
                // The pilot's hand-over switch (RC channel 8): low until 0.2 s after the
                // companion showed up, then high.
                let switch = if since_contact > Duration::from_millis(200) {
                    1900
                } else {
                    1000
                };
                let rc = MavMessage::RC_CHANNELS(RC_CHANNELS_DATA {
                    chan8_raw: switch,
                    chancount: 8,
                    ..RC_CHANNELS_DATA::default()
                });
                self.send(to, &rc, &mut seq);
            }
            // Someone without the key claims our mode is on, 20 times a second.
            if let Some(imp) = &self.impostor {
                if now >= next_impostor {
                    next_impostor = now + Duration::from_millis(50);
                    let b = frame_signed(&self.kind.heartbeat(self.kind.ours()), 1, 1, 0, imp);
                    let _ = self.sock.send_to(&b, to);
                }
            }
        }
    }
}

/// Fly one scenario; returns the autopilot's event log and the handshake's states.
fn fly(kind: Kind, signed: bool) -> (Vec<Event>, Vec<(Instant, &'static str)>, link::LinkCounters) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("rt");
    let dir = tempfile::tempdir().expect("tmp");
    let sock = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let mut cfg = LinkConfig {
        address: format!("udpout:{}", sock.local_addr().expect("addr")),
        ..LinkConfig::default()
    };
    let key = test_key();
    if signed {
        let p = dir.path().join("key");
        std::fs::write(&p, key).expect("key");
        // The daemon refuses a key file others can read.
        let private = <std::fs::Permissions as std::os::unix::fs::PermissionsExt>::from_mode(0o600);
        std::fs::set_permissions(&p, private).expect("chmod");
        cfg.signing = Some(SigningConfig {
            timestamp_file: p.with_extension("mark"),
            key_file: p,
            link_id: 1,
        });
    }
    let log = Arc::new(Mutex::new(Vec::new()));
    let stop = Arc::new(AtomicBool::new(false));
    let fc = Fc {
        sock,
        kind,
        signing: signed.then(|| signer(key, 0)),
        impostor: signed.then(|| signer([0x42; 32], 0)),
        override_after: Duration::from_millis(1000),
        log: log.clone(),
        stop: stop.clone(),
    };
    let fc_thread = std::thread::spawn(move || fc.run());

    let (rx, tx) = link::spawn(&cfg, rt.handle()).expect("link");
    let mut hs = Handshake::new(&HandshakeConfig {
        flavour: Flavour::Auto,
        engage: Engage::Request,
        ready_modes: vec![ReadyMode::Posctl, ReadyMode::Loiter],
        handover_switch_channel: 8,
        ..HandshakeConfig::default()
    });
    let mut enc = tx.encoder();
    let mut f = OutFrame::new();
    let mut states = Vec::new();
    let period = Duration::from_micros(16_667);
    let mut next = Instant::now();
    let end = Instant::now() + Duration::from_secs(4);
    while Instant::now() < end {
        let snap = rx.snapshot();
        let step = hs.step(mono_us(), &snap, false);
        if states.last().map(|s: &(Instant, &str)| s.1) != Some(step.state) {
            states.push((Instant::now(), step.state));
        }
        let t = (mono_us() / 1000) as u32;
        if step.may_navigate {
            assert!(tx.send_setpoint(&Setpoint::body(1.0, 0.0, 0.0, 0.0, t)));
        } else if step.stream_zero {
            assert!(tx.send_setpoint(&Setpoint::body(0.0, 0.0, 0.0, 0.0, t)));
        }
        if let Some(c) = step.command {
            enc.command_long(c.command, c.params, 0, &mut f);
            assert!(tx.try_send(&f));
        }
        next += period;
        if let Some(d) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
    }
    let counters = rx.snapshot().counters;
    stop.store(true, Ordering::Relaxed);
    fc_thread.join().expect("fc");
    let events = log.lock().unwrap().clone();
    (events, states, counters)
}

fn check(kind: Kind, signed: bool) {
    let (events, states, counters) = fly(kind, signed);
    let names: Vec<_> = states.iter().map(|s| s.1).collect();
    assert_eq!(
        names,
        [
            "wait_autopilot",
            "wait_handover",
            "prestream",
            "request_mode",
            "navigate",
            "pilot_override"
        ],
        "states"
    );
    let first_sp = events
        .iter()
        .find_map(|e| match e {
            Event::Setpoint { at, .. } => Some(*at),
            _ => None,
        })
        .expect("setpoints");
    let requests: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            Event::SetMode { mode, at } => Some((*mode, *at)),
            _ => None,
        })
        .collect();
    assert_eq!(
        requests.len(),
        1,
        "one request, granted, never repeated: {requests:?}"
    );
    let want = if kind == Kind::Px4 { 6.0 } else { 4.0 };
    assert_eq!(requests[0].0, want);
    assert!(
        requests[0].1 - first_sp >= Duration::from_millis(990),
        "pre-stream ≥ 1 s"
    );
    let changes: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            Event::ModeChanged { mode, at } => Some((*mode, *at)),
            _ => None,
        })
        .collect();
    assert_eq!(changes.len(), 2);
    let (switched, overridden) = (changes[0].1, changes[1].1);
    // Zero setpoints before the switch, navigation setpoints after it.
    let before: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            Event::Setpoint { vx, at } if *at < switched => Some(*vx),
            _ => None,
        })
        .collect();
    assert!(before.len() > 55 && before.iter().all(|&v| v == 0.0));
    let navigating = events
        .iter()
        .filter(|e| matches!(e, Event::Setpoint { vx, at } if *vx == 1.0 && *at > switched && *at < overridden))
        .count();
    assert!(navigating > 45, "{navigating} navigation setpoints in 1 s");
    // The pilot's heartbeat left the autopilot at `overridden`; the loop saw it at
    // `t_seen` and sent nothing from that tick on. Every setpoint the autopilot got after
    // `overridden` was sent before `t_seen` (in flight, or ticks while the heartbeat was
    // being delivered), and then there is silence for the rest of the run (~1.9 s).
    let t_seen = states
        .iter()
        .find(|s| s.1 == "pilot_override")
        .expect("override")
        .0;
    let seen_after = t_seen.saturating_duration_since(overridden);
    let after: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            Event::Setpoint { at, .. } if *at > overridden => Some(*at - overridden),
            _ => None,
        })
        .collect();
    let ticks_in_between = (seen_after.as_secs_f64() / (1.0 / 60.0)).ceil() as usize;
    assert!(
        after.len() <= ticks_in_between + 1,
        "{} setpoints after the override, loop saw it after {seen_after:?}: {after:?}",
        after.len()
    );
    assert!(
        after
            .iter()
            .all(|d| *d < seen_after + Duration::from_millis(50)),
        "a setpoint sent after the loop saw the override: {after:?}, seen after {seen_after:?}"
    );
    // Delivery (socket -> link task -> snapshot -> next tick) is milliseconds; the bound
    // is loose because CI machines are loaded.
    assert!(seen_after < Duration::from_millis(300), "{seen_after:?}");
    eprintln!(
        "{} signed={signed}: the loop saw the override {:.1} ms after the pilot's heartbeat \
         left the autopilot; {} setpoints arrived after it",
        if kind == Kind::Px4 {
            "PX4"
        } else {
            "ArduPilot"
        },
        seen_after.as_secs_f64() * 1e3,
        after.len()
    );
    if signed {
        assert!(
            counters.drop_bad_signature > 50,
            "impostor frames dropped: {counters:?}"
        );
    }
    assert_eq!(counters.drop_bad_crc, 0);
}

#[test]
fn px4_flight_over_udp() {
    check(Kind::Px4, false);
}

#[test]
fn ardupilot_flight_over_udp() {
    check(Kind::Apm, false);
}

#[test]
fn px4_flight_signed_with_an_impostor() {
    check(Kind::Px4, true);
}
