//! The link over real transports, against a fake autopilot made with the mavlink crate:
//! UDP (udpout and udpin), TCP with reconnect, a pty serial pair that vanishes and comes
//! back, signing end to end with a wrongly signed peer ignored, the non-blocking queue.

mod link_common;

use std::io::{Read, Write};
use std::net::{TcpListener, UdpSocket};
use std::time::{Duration, Instant};

use link_common::*;
use mavlink::dialects::common::{MavCmd, MavMessage};
use xnav_proto::mav::{OutFrame, Setpoint};
use xnavd::link::{self, LinkConfig, LinkRx, LinkTx, SigningConfig, VehicleSnapshot};

// Counts per thread: the runtime's threads allocate freely.
#[global_allocator]
static A: xnav_testkit::CountingAlloc = xnav_testkit::CountingAlloc;

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("runtime")
}

fn cfg(address: String) -> LinkConfig {
    LinkConfig {
        address,
        reconnect_s: 0.1,
        ..LinkConfig::default()
    }
}

/// Poll the snapshot until `pred` holds.
fn wait_for(
    rx: &LinkRx,
    what: &str,
    secs: f64,
    pred: impl Fn(&VehicleSnapshot) -> bool,
) -> VehicleSnapshot {
    let end = Instant::now() + Duration::from_secs_f64(secs);
    loop {
        let s = rx.snapshot();
        if pred(&s) {
            return s;
        }
        assert!(Instant::now() < end, "timed out waiting for {what}: {s:#?}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Receive datagrams for `secs`, decoded with the crate's reader.
fn udp_collect(
    sock: &UdpSocket,
    secs: f64,
) -> Vec<(mavlink::MavHeader, MavMessage, std::net::SocketAddr)> {
    sock.set_read_timeout(Some(Duration::from_millis(20)))
        .expect("timeout");
    let end = Instant::now() + Duration::from_secs_f64(secs);
    let mut out = Vec::new();
    let mut buf = [0u8; 2048];
    while Instant::now() < end {
        if let Ok((n, from)) = sock.recv_from(&mut buf) {
            out.extend(read_all(&buf[..n]).into_iter().map(|(h, m)| (h, m, from)));
        }
    }
    out
}

fn send_setpoint(tx: &LinkTx, vx: f32) -> bool {
    tx.send_setpoint(&Setpoint::body(vx, 0.0, 0.0, 0.0, 0))
}

#[test]
fn udpout_round_trip_heartbeat_telemetry_setpoints() {
    let rt = runtime();
    let fc = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let (rx, tx) = link::spawn(
        &cfg(format!("udpout:{}", fc.local_addr().expect("addr"))),
        rt.handle(),
    )
    .expect("spawn");

    // Our heartbeat arrives at 1 Hz as an onboard controller, component 191.
    let got = udp_collect(&fc, 2.3);
    let hbs: Vec<_> = got
        .iter()
        .filter_map(|(h, m, from)| match m {
            MavMessage::HEARTBEAT(d) => Some((h, d, from)),
            _ => None,
        })
        .collect();
    assert!(
        (2..=4).contains(&hbs.len()),
        "{} heartbeats in 2.3 s",
        hbs.len()
    );
    let (h, d, daemon) = hbs[0];
    assert_eq!((h.system_id, h.component_id), (1, 191));
    assert_eq!(d.mavtype as u8, 18, "MAV_TYPE_ONBOARD_CONTROLLER");
    assert_eq!(d.autopilot as u8, 8, "MAV_AUTOPILOT_INVALID");
    let daemon = *daemon;

    // The autopilot talks back.
    let mut seq = 0u8;
    let mut send = |m: &MavMessage| {
        fc.send_to(&frame(m, 1, 1, seq), daemon).expect("send");
        seq = seq.wrapping_add(1);
    };
    send(&hb_px4(6, 0, true));
    send(&attitude(1.25, 0.5));
    send(&position([3.0, 4.0, -5.0], [1.0, 0.0, 0.0]));
    let s = wait_for(&rx, "telemetry", 2.0, |s| {
        s.telemetry_us.is_some() && s.heartbeat.is_some()
    });
    assert_eq!(s.telemetry.pos_ned, [3.0, 4.0, -5.0]);
    assert_eq!(s.telemetry.yaw, 1.25);
    assert_eq!(s.telemetry.yaw_rate, 0.5);
    assert_eq!(s.heartbeat.expect("hb").custom_mode >> 16, 6);
    assert!(s.connected);

    // Setpoints go out, re-sequenced as one stream with the heartbeats.
    for i in 0..50 {
        assert!(send_setpoint(&tx, i as f32 * 0.1));
        std::thread::sleep(Duration::from_millis(2));
    }
    let got = udp_collect(&fc, 0.5);
    let sps: Vec<_> = got
        .iter()
        .filter_map(|(h, m, _)| match m {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => Some((h.sequence, d.vx)),
            _ => None,
        })
        .collect();
    // Newest setpoint only: one the writer had not taken yet when the next came is
    // replaced and counted, never queued (a loaded machine may delay the writer past the
    // 2 ms between these). Every setpoint is on the wire or counted.
    let superseded = rx.snapshot().counters.setpoints_superseded as usize;
    assert_eq!(sps.len() + superseded, 50, "{superseded} superseded");
    assert!(sps.len() >= 40, "only {} of 50 on the wire", sps.len());
    for (i, w) in sps.windows(2).enumerate() {
        assert_eq!(w[1].0, w[0].0.wrapping_add(1), "sequence at {i}");
        assert!(w[1].1 > w[0].1, "order kept");
    }
    assert_eq!(rx.snapshot().counters.tx_dropped_full, 0);
}

#[test]
fn udpin_learns_the_autopilot_and_measures_latency() {
    let rt = runtime();
    let port = {
        let s = UdpSocket::bind("127.0.0.1:0").expect("bind");
        s.local_addr().expect("addr").port()
    };
    let (rx, tx) =
        link::spawn(&cfg(format!("udpin:127.0.0.1:{port}")), rt.handle()).expect("spawn");
    std::thread::sleep(Duration::from_millis(100));
    // Before the autopilot has spoken there is nowhere to send: counted, not queued.
    assert!(send_setpoint(&tx, 1.0));
    wait_for(&rx, "tx_failed", 1.0, |s| s.counters.tx_failed >= 1);

    let fc = UdpSocket::bind("127.0.0.1:0").expect("bind");
    // A foreign system first: not the autopilot, must not become the peer.
    fc.send_to(&frame(&hb_px4(6, 0, true), 7, 1, 0), ("127.0.0.1", port))
        .expect("send");
    fc.send_to(&frame(&hb_px4(6, 0, true), 1, 1, 0), ("127.0.0.1", port))
        .expect("send");
    wait_for(&rx, "heartbeat", 2.0, |s| s.heartbeat.is_some());
    assert_eq!(rx.snapshot().counters.drop_foreign, 1);

    // send_setpoint -> datagram at the autopilot, over loopback.
    fc.set_read_timeout(Some(Duration::from_millis(500)))
        .expect("timeout");
    let mut lat = Vec::new();
    let mut buf = [0u8; 600];
    for i in 0..500 {
        let t0 = Instant::now();
        assert!(send_setpoint(&tx, i as f32));
        loop {
            let (n, _) = fc.recv_from(&mut buf).expect("setpoint arrives");
            let msgs = read_all(&buf[..n]);
            if msgs
                .iter()
                .any(|(_, m)| matches!(m, MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) if d.vx == i as f32))
            {
                break;
            }
        }
        lat.push(t0.elapsed().as_micros() as u64);
    }
    lat.sort_unstable();
    let p50 = lat[lat.len() / 2];
    let p99 = lat[lat.len() * 99 / 100];
    eprintln!("send_setpoint -> autopilot socket over loopback: p50 {p50} µs, p99 {p99} µs");
    // Loose: CI machines are loaded; the number above is the measurement.
    assert!(p99 < 250_000, "p99 {p99} µs");
}

#[test]
fn telemetry_reaches_the_snapshot_fast() {
    let rt = runtime();
    let fc = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let (rx, _tx) = link::spawn(
        &cfg(format!("udpout:{}", fc.local_addr().expect("addr"))),
        rt.handle(),
    )
    .expect("spawn");
    let got = udp_collect(&fc, 1.1);
    let daemon = got.first().expect("our heartbeat").2;
    // Datagram sent by the autopilot -> visible in LinkRx::snapshot(), polled.
    let mut lat = Vec::new();
    for i in 0..300u32 {
        let yaw = i as f32 * 1e-3;
        let bytes = frame(&attitude(yaw, 0.0), 1, 1, i as u8);
        let t0 = Instant::now();
        fc.send_to(&bytes, daemon).expect("send");
        loop {
            if rx.snapshot().telemetry.yaw == yaw {
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(2),
                "attitude {i} never arrived"
            );
            std::hint::spin_loop();
        }
        lat.push(t0.elapsed().as_micros() as u64);
        std::thread::sleep(Duration::from_millis(1));
    }
    lat.sort_unstable();
    let (p50, p99) = (lat[lat.len() / 2], lat[lat.len() * 99 / 100]);
    eprintln!("autopilot datagram -> snapshot over loopback: p50 {p50} µs, p99 {p99} µs");
    assert!(p99 < 250_000, "p99 {p99} µs");
}

fn key_file(dir: &tempfile::TempDir, key: &[u8; 32], hex: bool) -> std::path::PathBuf {
    let p = dir.path().join(if hex { "key.hex" } else { "key.bin" });
    if hex {
        let s: String = key.iter().map(|b| format!("{b:02x}")).collect();
        std::fs::write(&p, format!("{s}\n")).expect("write");
    } else {
        std::fs::write(&p, key).expect("write");
    }
    private(&p);
    p
}

/// `chmod 600`: the daemon refuses a key file others can read.
fn private(p: &std::path::Path) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o600)).expect("chmod");
}

#[test]
fn signing_end_to_end_and_a_wrongly_signed_peer_is_ignored() {
    let rt = runtime();
    let dir = tempfile::tempdir().expect("tmp");
    let key = test_key();
    for hex in [false, true] {
        let fc = UdpSocket::bind("127.0.0.1:0").expect("bind");
        let mut c = cfg(format!("udpout:{}", fc.local_addr().expect("addr")));
        c.signing = Some(SigningConfig {
            key_file: key_file(&dir, &key, hex),
            link_id: 2,
            timestamp_file: dir.path().join("signing-timestamp"),
        });
        let (rx, tx) = link::spawn(&c, rt.handle()).expect("spawn");
        // Everything we send is signed with the key (the crate verifies it).
        let got = udp_collect(&fc, 1.2);
        let (_, _, daemon) = got.first().expect("a heartbeat");
        let daemon = *daemon;
        assert!(send_setpoint(&tx, 2.0));
        let mut raw = Vec::new();
        fc.set_read_timeout(Some(Duration::from_millis(500)))
            .expect("t");
        let mut buf = [0u8; 600];
        let (n, _) = fc.recv_from(&mut buf).expect("setpoint");
        raw.extend_from_slice(&buf[..n]);
        let good = signer(key, 0);
        assert_eq!(read_all_signed(&raw, &good).len(), 1, "signed with our key");
        assert!(read_all_signed(&raw, &signer([0x55; 32], 0)).is_empty());

        // The autopilot signs with the key: accepted. An impostor: ignored.
        let fc_sign = signer(key, 1);
        let impostor = signer([0x66; 32], 1);
        fc.send_to(
            &frame_signed(&hb_px4(6, 0, true), 1, 1, 0, &fc_sign),
            daemon,
        )
        .expect("send");
        wait_for(&rx, "signed heartbeat", 2.0, |s| s.heartbeat.is_some());
        fc.send_to(
            &frame_signed(&hb_px4(3, 0, true), 1, 1, 1, &impostor),
            daemon,
        )
        .expect("send");
        fc.send_to(&frame(&hb_px4(2, 0, true), 1, 1, 2), daemon)
            .expect("send");
        let s = wait_for(&rx, "drops", 2.0, |s| {
            s.counters.drop_bad_signature >= 1 && s.counters.drop_unsigned >= 1
        });
        assert_eq!(
            s.heartbeat.expect("hb").custom_mode >> 16,
            6,
            "impostors changed nothing"
        );
        assert_eq!(s.heartbeat.expect("hb").count, 1);
    }
}

#[test]
fn bad_configs_are_refused_with_the_field_named() {
    let rt = runtime();
    for (addr, what) in [
        ("udp:1.2.3.4:5", "unknown scheme"),
        ("serial:/dev/ttyS0", "baud"),
        ("serial:/dev/ttyS0:fast", "baud"),
        ("udpin:localhost", "ip:port"),
        ("tcpout:host:0", "port"),
        ("tcpin:somehost:5760", "ip:port"),
        ("udpbcast:[::1]:14550", "IPv6"),
        ("", "no scheme"),
    ] {
        let e = link::spawn(&cfg(addr.to_string()), rt.handle())
            .err()
            .unwrap_or_else(|| panic!("{addr} accepted"))
            .to_string();
        assert!(
            e.contains("link.address") && e.contains(what),
            "{addr}: {e}"
        );
    }
    let dir = tempfile::tempdir().expect("tmp");
    let short = dir.path().join("short.key");
    std::fs::write(&short, [1u8; 31]).expect("write");
    private(&short);
    let mut c = cfg("udpin:0.0.0.0:0".into());
    c.signing = Some(SigningConfig {
        key_file: short,
        link_id: 0,
        timestamp_file: dir.path().join("signing-timestamp"),
    });
    let e = format!(
        "{:#}",
        link::spawn(&c, rt.handle()).err().expect("short key")
    );
    assert!(
        e.contains("link.signing.key_file") && e.contains("32 raw bytes"),
        "{e}"
    );
    c.signing = Some(SigningConfig {
        key_file: dir.path().join("missing"),
        link_id: 0,
        timestamp_file: dir.path().join("signing-timestamp"),
    });
    assert!(link::spawn(&c, rt.handle()).is_err());
    let mut c = cfg("udpin:0.0.0.0:0".into());
    c.autopilot_system_id = 0;
    let e = link::spawn(&c, rt.handle())
        .err()
        .expect("sysid 0")
        .to_string();
    assert!(e.contains("link.autopilot_system_id"), "{e}");
    let e: Result<LinkConfig, _> = toml::from_str("adress = \"udpin:0.0.0.0:14540\"");
    assert!(e.expect_err("typo").to_string().contains("adress"));
}

#[test]
fn tcp_reconnects_after_the_peer_closes() {
    let rt = runtime();
    let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
    let (rx, _tx) = link::spawn(
        &cfg(format!("tcpout:{}", listener.local_addr().expect("a"))),
        rt.handle(),
    )
    .expect("spawn");
    for round in 0..3u8 {
        let (mut s, _) = listener.accept().expect("link connects");
        s.write_all(&frame(&hb_apm(4, true), 1, 1, round))
            .expect("write");
        let snap = wait_for(&rx, "heartbeat", 2.0, |s| {
            s.connected && s.heartbeat.is_some_and(|h| h.count == u32::from(round) + 1)
        });
        assert_eq!(snap.counters.reconnects, u64::from(round));
        // We receive its heartbeat over the stream too.
        s.set_read_timeout(Some(Duration::from_millis(1500)))
            .expect("t");
        let mut buf = [0u8; 256];
        let n = s.read(&mut buf).expect("our heartbeat");
        assert!(read_all(&buf[..n])
            .iter()
            .any(|(_, m)| matches!(m, MavMessage::HEARTBEAT(_))));
        drop(s);
        wait_for(&rx, "disconnect", 2.0, |s| {
            !s.connected || s.counters.reconnects > u64::from(round)
        });
    }
}

/// `tcpin` serves one peer: a second one that connects meanwhile is accepted only to be
/// named in the log and counted (`tcp_peers_refused`), then closed at once; nothing it sends
/// is heard. Once the first has gone, the next peer is served.
#[test]
fn tcpin_serves_one_peer_at_a_time_and_listens_again() {
    let rt = runtime();
    let port = {
        let l = TcpListener::bind("127.0.0.1:0").expect("bind");
        l.local_addr().expect("a").port()
    };
    let (rx, _tx) =
        link::spawn(&cfg(format!("tcpin:127.0.0.1:{port}")), rt.handle()).expect("spawn");
    let connect = || {
        let end = Instant::now() + Duration::from_secs(3);
        loop {
            match std::net::TcpStream::connect(("127.0.0.1", port)) {
                Ok(s) => return s,
                Err(e) => {
                    assert!(Instant::now() < end, "daemon never listened: {e}");
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
        }
    };
    for round in 0..2u8 {
        let mut s = connect();
        s.write_all(&frame(&hb_apm(4, true), 1, 1, round))
            .expect("write");
        wait_for(&rx, "heartbeat over tcpin", 2.0, |s| {
            s.connected && s.heartbeat.is_some_and(|h| h.count == u32::from(round) + 1)
        });
        // While one peer is connected a second one is refused: closed at once, unheard.
        if let Ok(mut intruder) = std::net::TcpStream::connect(("127.0.0.1", port)) {
            let _ = intruder.write_all(&frame(&hb_apm(9, true), 1, 1, 0));
            intruder
                .set_read_timeout(Some(Duration::from_secs(2)))
                .expect("t");
            let mut b = [0u8; 64];
            assert!(
                matches!(intruder.read(&mut b), Ok(0) | Err(_)),
                "a second peer was served"
            );
        }
        let s2 = wait_for(&rx, "second peer refused", 2.0, |s| {
            s.counters.tcp_peers_refused == u64::from(round) + 1
        });
        assert_eq!(
            s2.heartbeat.map(|h| h.custom_mode),
            Some(4),
            "the second peer's heartbeat (mode 9) was heard"
        );
        s.set_read_timeout(Some(Duration::from_millis(1500)))
            .expect("t");
        let mut buf = [0u8; 256];
        let n = s.read(&mut buf).expect("our heartbeat");
        assert!(read_all(&buf[..n])
            .iter()
            .any(|(_, m)| matches!(m, MavMessage::HEARTBEAT(_))));
        drop(s);
        wait_for(&rx, "peer gone", 2.0, |s| !s.connected);
    }
}

/// A socket on `0.0.0.0:port` that shares the port, as a GCS listening for broadcasts.
fn shared_port_socket(port: u16) -> UdpSocket {
    xnav_proto::net::broadcast_socket(port).expect("socket")
}

#[test]
fn udpbcast_sends_to_the_broadcast_address_and_hears_its_port() {
    let rt = runtime();
    let port = {
        let s = UdpSocket::bind("127.0.0.1:0").expect("bind");
        s.local_addr().expect("addr").port()
    };
    // Loopback's broadcast address: the traffic stays on this host.
    let bcast = format!("127.255.255.255:{port}");
    let fc = shared_port_socket(port);
    let (rx, tx) = link::spawn(&cfg(format!("udpbcast:{bcast}")), rt.handle()).expect("spawn");
    let got = udp_collect(&fc, 1.5);
    let ours: Vec<_> = got
        .iter()
        .filter(|(h, m, _)| {
            matches!(m, MavMessage::HEARTBEAT(_)) && (h.system_id, h.component_id) == (1, 191)
        })
        .collect();
    assert!(!ours.is_empty(), "no heartbeat broadcast: {got:?}");
    assert_eq!(ours[0].2.port(), port, "sent from the port it listens on");
    // The autopilot's side broadcasts too (to the same port): the daemon hears it.
    fc.send_to(&frame(&hb_px4(6, 0, true), 1, 1, 0), bcast.as_str())
        .expect("send");
    fc.send_to(&frame(&attitude(0.75, 0.0), 1, 1, 1), bcast.as_str())
        .expect("send");
    let s = wait_for(&rx, "heartbeat over udpbcast", 2.0, |s| {
        s.heartbeat.is_some() && s.telemetry.yaw == 0.75
    });
    // Its own looped-back broadcasts are not counted as foreign systems.
    assert_eq!(s.counters.drop_foreign, 0, "{s:#?}");
    assert!(send_setpoint(&tx, 1.5));
    let got = udp_collect(&fc, 0.5);
    assert!(got
        .iter()
        .any(|(_, m, _)| matches!(m, MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) if d.vx == 1.5)));
}

/// A pty pair: the master end plays the autopilot's UART; `path` is the slave device.
struct Pty {
    master: std::fs::File,
    path: std::path::PathBuf,
    _slave: std::os::fd::OwnedFd,
}

fn pty() -> Pty {
    let r = nix::pty::openpty(None, None).expect("openpty");
    let path = nix::unistd::ttyname(&r.slave).expect("ttyname");
    // Raw master: no echo, no line discipline games with our binary stream.
    let mut t = nix::sys::termios::tcgetattr(&r.slave).expect("tcgetattr");
    nix::sys::termios::cfmakeraw(&mut t);
    nix::sys::termios::tcsetattr(&r.slave, nix::sys::termios::SetArg::TCSANOW, &t).expect("raw");
    let flags = nix::fcntl::fcntl(&r.master, nix::fcntl::FcntlArg::F_GETFL).expect("getfl");
    let flags = nix::fcntl::OFlag::from_bits_retain(flags) | nix::fcntl::OFlag::O_NONBLOCK;
    nix::fcntl::fcntl(&r.master, nix::fcntl::FcntlArg::F_SETFL(flags)).expect("nonblock");
    Pty {
        master: std::fs::File::from(r.master),
        path,
        _slave: r.slave,
    }
}

fn pty_read(p: &mut Pty, secs: f64) -> Vec<u8> {
    let end = Instant::now() + Duration::from_secs_f64(secs);
    let mut out = Vec::new();
    let mut buf = [0u8; 1024];
    while Instant::now() < end {
        match p.master.read(&mut buf) {
            Ok(n) if n > 0 => out.extend_from_slice(&buf[..n]),
            _ => std::thread::sleep(Duration::from_millis(5)),
        }
    }
    out
}

#[test]
fn pty_serial_round_trip_and_device_coming_back() {
    let rt = runtime();
    let dir = tempfile::tempdir().expect("tmp");
    // A stable name, like a udev symlink (/dev/ttyTHS1 or /dev/serial/by-id/...).
    let link_path = dir.path().join("ttyFC");
    let mut p = pty();
    std::os::unix::fs::symlink(&p.path, &link_path).expect("symlink");
    let (rx, tx) = link::spawn(
        &cfg(format!("serial:{}:921600", link_path.display())),
        rt.handle(),
    )
    .expect("spawn");
    wait_for(&rx, "serial open", 3.0, |s| s.connected);

    // Autopilot -> daemon, in awkward pieces.
    let mut bytes = frame(&hb_px4(6, 0, true), 1, 1, 0);
    bytes.extend(frame(&attitude(-0.5, 0.0), 1, 1, 1));
    bytes.extend(frame(&position([1.0, 1.0, -2.0], [0.0; 3]), 1, 1, 2));
    for chunk in bytes.chunks(7) {
        p.master.write_all(chunk).expect("write");
        std::thread::sleep(Duration::from_millis(1));
    }
    let s = wait_for(&rx, "telemetry over serial", 2.0, |s| {
        s.telemetry_us.is_some()
    });
    assert_eq!(s.telemetry.yaw, -0.5);

    // Daemon -> autopilot.
    assert!(send_setpoint(&tx, 1.5));
    let got = read_all(&pty_read(&mut p, 1.2));
    assert!(got
        .iter()
        .any(|(_, m)| matches!(m, MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) if d.vx == 1.5)));
    assert!(got
        .iter()
        .any(|(_, m)| matches!(m, MavMessage::HEARTBEAT(_))));

    // The device vanishes (USB unplugged): the link notices and keeps retrying.
    drop(p);
    std::fs::remove_file(&link_path).expect("rm");
    wait_for(&rx, "link down", 3.0, |s| !s.connected);
    std::thread::sleep(Duration::from_millis(300));
    // ...and comes back under the same name.
    let mut p = pty();
    std::os::unix::fs::symlink(&p.path, &link_path).expect("symlink");
    let s = wait_for(&rx, "reconnected", 3.0, |s| {
        s.connected && s.counters.reconnects == 1
    });
    assert!(s.connected);
    p.master
        .write_all(&frame(&hb_px4(3, 0, true), 1, 1, 3))
        .expect("write");
    wait_for(&rx, "new heartbeat", 2.0, |s| {
        s.heartbeat.is_some_and(|h| h.count == 2)
    });
    assert!(send_setpoint(&tx, 2.5));
    let got = read_all(&pty_read(&mut p, 0.5));
    assert!(got
        .iter()
        .any(|(_, m)| matches!(m, MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) if d.vx == 2.5)));
}

#[test]
fn try_send_never_blocks_and_counts_drops() {
    let rt = runtime();
    let fc = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let (rx, tx) = link::spawn(
        &cfg(format!("udpout:{}", fc.local_addr().expect("a"))),
        rt.handle(),
    )
    .expect("spawn");
    let sp = Setpoint::body(1.0, 0.0, 0.0, 0.0, 0);
    let mut refused = 0u64;
    let _ = rx.snapshot();
    let before = xnav_testkit::thread_allocs().count;
    let t = Instant::now();
    let n = 20_000;
    for _ in 0..n {
        if !tx.send_setpoint(&sp) {
            refused += 1;
        }
        std::hint::black_box(rx.snapshot());
    }
    let per = t.elapsed().as_nanos() as f64 / f64::from(n);
    assert_eq!(
        xnav_testkit::thread_allocs().count - before,
        0,
        "send_setpoint/snapshot allocate nothing"
    );
    eprintln!("send_setpoint + snapshot: {per:.0} ns per pair, {refused} of {n} refused");
    assert!(per < 20_000.0);
    assert_eq!(rx.snapshot().counters.tx_dropped_full, refused);
    // Other frames take the bounded queue: refused when it is full, never an allocation.
    let mut f = OutFrame::new();
    tx.encoder()
        .command_long(MavCmd::MAV_CMD_REQUEST_MESSAGE, [0.0; 7], 0, &mut f);
    let mut queue_full = 0u64;
    let before = xnav_testkit::thread_allocs().count;
    for _ in 0..n {
        if !tx.try_send(&f) {
            queue_full += 1;
        }
    }
    assert_eq!(
        xnav_testkit::thread_allocs().count - before,
        0,
        "try_send allocates nothing"
    );
    eprintln!("try_send: {queue_full} of {n} refused (queue full)");
    assert_eq!(rx.snapshot().counters.tx_dropped_full, refused + queue_full);
    // An empty frame is refused, not sent.
    assert!(!tx.try_send(&OutFrame::new()));
}

/// A key file the group or others may read, or a key of all zero bytes, is a config error
/// that names the file and says why; the same key chmod 600 is accepted.
#[test]
fn a_readable_or_all_zero_signing_key_is_refused() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().expect("tmp");
    let key = test_key();
    let mut c = cfg("udpin:127.0.0.1:0".into());
    for hex in [false, true] {
        let p = key_file(&dir, &key, hex);
        c.signing = Some(SigningConfig {
            key_file: p.clone(),
            link_id: 0,
            timestamp_file: dir.path().join("signing-timestamp"),
        });
        c.validate().expect("a private key file is accepted");
        for mode in [0o640, 0o604, 0o644] {
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).expect("chmod");
            let e = format!("{:#}", c.validate().expect_err("readable key accepted"));
            assert!(
                e.contains("link.signing.key_file")
                    && e.contains(&p.display().to_string())
                    && e.contains("chmod 600"),
                "mode {mode:o}: {e}"
            );
        }
        let zero = key_file(&dir, &[0u8; 32], hex);
        c.signing = Some(SigningConfig {
            key_file: zero.clone(),
            link_id: 0,
            timestamp_file: dir.path().join("signing-timestamp"),
        });
        let e = format!("{:#}", c.validate().expect_err("zero key accepted"));
        assert!(
            e.contains(&zero.display().to_string()) && e.contains("all zero"),
            "{e}"
        );
    }
}

/// udpin pins the autopilot at first contact: a forged HEARTBEAT from another UDP port
/// (same system id, claiming OFFBOARD, unsigned like the real one) is dropped unread and
/// counted, and our frames keep going to the real autopilot.
#[test]
fn udpin_pins_the_autopilot_and_drops_frames_from_other_endpoints() {
    let rt = runtime();
    let port = {
        let s = UdpSocket::bind("127.0.0.1:0").expect("bind");
        s.local_addr().expect("addr").port()
    };
    let (rx, tx) =
        link::spawn(&cfg(format!("udpin:127.0.0.1:{port}")), rt.handle()).expect("spawn");
    std::thread::sleep(Duration::from_millis(100));
    let fc = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let forger = UdpSocket::bind("127.0.0.1:0").expect("bind");
    // The autopilot, in POSCTL (main mode 3).
    fc.send_to(&frame(&hb_px4(3, 0, true), 1, 1, 0), ("127.0.0.1", port))
        .expect("send");
    wait_for(&rx, "heartbeat", 2.0, |s| s.heartbeat.is_some());
    // The forger claims OFFBOARD from another port, 20 times.
    for i in 0..20u8 {
        forger
            .send_to(&frame(&hb_px4(6, 0, true), 1, 1, i), ("127.0.0.1", port))
            .expect("send");
    }
    let s = wait_for(&rx, "drops", 2.0, |s| s.counters.drop_other_endpoint >= 20);
    assert_eq!(s.counters.drop_other_endpoint, 20);
    assert_eq!(
        (s.heartbeat.unwrap().custom_mode >> 16) & 0xff,
        3,
        "the forged mode reached the snapshot"
    );
    assert_eq!(s.heartbeat.unwrap().count, 1);
    // Our setpoints still go to the autopilot, none to the forger.
    assert!(send_setpoint(&tx, 2.5));
    let got = udp_collect(&fc, 0.5);
    assert!(got
        .iter()
        .any(|(_, m, _)| matches!(m, MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) if d.vx == 2.5)));
    assert!(
        udp_collect(&forger, 0.3).is_empty(),
        "frames went to the forger"
    );
    // The real autopilot is still heard.
    fc.send_to(&frame(&hb_px4(3, 0, true), 1, 1, 1), ("127.0.0.1", port))
        .expect("send");
    wait_for(&rx, "second heartbeat", 2.0, |s| {
        s.heartbeat.is_some_and(|h| h.count == 2)
    });
}

/// On UDP a setpoint leaves from the thread that hands it over: it is in the autopilot's
/// socket when `send_setpoint` returns, without waiting for the link task, and a burst arrives
/// whole and in order, one sequence with the task's own frames.
#[test]
fn udp_setpoints_leave_from_the_callers_thread_in_order() {
    let rt = runtime();
    let fc = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let (rx, tx) = link::spawn(
        &cfg(format!("udpout:{}", fc.local_addr().expect("a"))),
        rt.handle(),
    )
    .expect("spawn");
    wait_for(&rx, "link up", 2.0, |s| s.connected);
    fc.set_nonblocking(true).expect("nonblocking");
    let mut buf = [0u8; 2048];
    // Whatever the task sent so far (its first HEARTBEAT).
    while fc.recv(&mut buf).is_ok() {}
    let mut at_once = 0;
    for i in 0..20 {
        assert!(send_setpoint(&tx, 100.0 + i as f32));
        // Loopback delivers during send_to: a setpoint sent here is there now; one left
        // for the task would usually not be.
        if let Ok(n) = fc.recv(&mut buf) {
            if read_all(&buf[..n])
                .iter()
                .any(|(_, m)| matches!(m, MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) if d.vx == 100.0 + i as f32))
            {
                at_once += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    assert_eq!(at_once, 20, "setpoints waited for the link task");
    assert_eq!(rx.setpoints_written_directly(), 20);
    fc.set_nonblocking(false).expect("blocking");
    for i in 0..200 {
        assert!(send_setpoint(&tx, i as f32));
    }
    let got = udp_collect(&fc, 0.5);
    let sps: Vec<(u8, f32)> = got
        .iter()
        .filter_map(|(h, m, _)| match m {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => Some((h.sequence, d.vx)),
            _ => None,
        })
        .collect();
    let c = rx.snapshot().counters;
    assert_eq!(
        sps.len() as u64 + c.setpoints_superseded + c.setpoints_expired,
        200,
        "every setpoint is written or counted"
    );
    assert!(sps.len() >= 190, "only {} of 200 on the wire", sps.len());
    assert!(sps.windows(2).all(|w| w[0].1 < w[1].1), "order kept");
    assert_eq!(sps.last().map(|s| s.1), Some(199.0));
    assert!(
        c.tx_frames >= 220,
        "{} frames counted as written",
        c.tx_frames
    );
}

/// Where the link task writes (serial, TCP, or UDP while the socket is full), setpoints do
/// not queue: a burst leaves only the newest to be written (the rest counted as
/// superseded), and one older than the age limit when the writer gets to it is dropped
/// and counted, never sent late.
#[test]
fn setpoints_are_latest_wins_and_never_sent_old() {
    let rt = runtime();
    let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
    let (rx, tx) = link::spawn(
        &cfg(format!("tcpout:{}", listener.local_addr().expect("a"))),
        rt.handle(),
    )
    .expect("spawn");
    let (mut fc, _) = listener.accept().expect("link connects");
    fc.set_read_timeout(Some(Duration::from_millis(20)))
        .expect("timeout");
    let mut collect = |secs: f64| {
        let end = Instant::now() + Duration::from_secs_f64(secs);
        let mut bytes = Vec::new();
        let mut buf = [0u8; 4096];
        while Instant::now() < end {
            if let Ok(n) = fc.read(&mut buf) {
                bytes.extend_from_slice(&buf[..n]);
            }
        }
        read_all(&bytes)
    };
    // A burst of 200 in a few microseconds each (age limit 1 s: a loaded machine may
    // delay the writer by more than a tick, and this part is about superseding).
    tx.set_setpoint_max_age_us(1_000_000);
    wait_for(&rx, "link up", 2.0, |s| s.connected);
    for i in 0..200 {
        assert!(send_setpoint(&tx, i as f32));
    }
    let vx: Vec<f32> = collect(0.5)
        .iter()
        .filter_map(|(_, m)| match m {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => Some(d.vx),
            _ => None,
        })
        .collect();
    let c = rx.snapshot().counters;
    eprintln!(
        "burst of 200: {} written, {} superseded, {} expired",
        vx.len(),
        c.setpoints_superseded,
        c.setpoints_expired
    );
    assert_eq!(
        vx.last(),
        Some(&199.0),
        "the newest is written last: {vx:?}"
    );
    assert!(
        vx.windows(2).all(|w| w[0] < w[1]),
        "never an older one after: {vx:?}"
    );
    assert_eq!(
        vx.len() as u64 + c.setpoints_superseded + c.setpoints_expired,
        200,
        "every setpoint is written or counted"
    );
    assert_eq!(
        rx.setpoints_written_directly(),
        0,
        "a stream is the task's alone"
    );
    // An age limit nothing can meet: every setpoint is dropped at send time.
    tx.set_setpoint_max_age_us(0);
    std::thread::sleep(Duration::from_millis(50));
    for i in 0..20 {
        send_setpoint(&tx, 1000.0 + i as f32);
        std::thread::sleep(Duration::from_millis(5));
    }
    let late = collect(0.3);
    assert!(
        !late
            .iter()
            .any(|(_, m)| matches!(m, MavMessage::SET_POSITION_TARGET_LOCAL_NED(_))),
        "a setpoint older than the limit was sent"
    );
    let c2 = rx.snapshot().counters;
    assert_eq!(
        c2.setpoints_expired + c2.setpoints_superseded
            - c.setpoints_expired
            - c.setpoints_superseded,
        20
    );
}

/// Setpoint age on arrival over a 57 600-baud serial link: the daemon's serial code path on
/// a pty whose far end reads at 5 760 bytes/s (a pty itself has no baud rate, so the
/// reader paces itself), with 60 Hz setpoints and `gcs_bytes_s` of other frames
/// (NAMED_VALUE_FLOAT). Returns (ages of arrived setpoints in ms, sent, arrived, counters).
fn serial_57600_ages(gcs_hz: u32, secs: f64) -> (Vec<f64>, usize, usize, link::LinkCounters) {
    const BYTES_PER_S: f64 = 5760.0;
    let rt = runtime();
    let mut p = pty();
    let (rx, tx) = link::spawn(
        &cfg(format!("serial:{}:57600", p.path.display())),
        rt.handle(),
    )
    .expect("spawn");
    wait_for(&rx, "serial connected", 3.0, |s| s.connected);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sent_at = std::sync::Arc::new(std::sync::Mutex::new(Vec::<Instant>::new()));
    let sender = {
        let (tx, stop, sent_at) = (tx.clone(), stop.clone(), sent_at.clone());
        std::thread::spawn(move || {
            let mut enc = tx.encoder();
            let mut f = OutFrame::new();
            let t0 = Instant::now();
            let mut i = 0u32;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let due = t0 + Duration::from_micros(16_667 * u64::from(i));
                if let Some(d) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(d);
                }
                sent_at.lock().unwrap().push(Instant::now());
                tx.send_setpoint(&Setpoint::body(i as f32, 0.0, 0.0, 0.0, 0));
                // GCS frames: `gcs_hz` per second, spread over the ticks.
                let per_tick = (gcs_hz as f32 / 60.0 * (i + 1) as f32) as u32
                    - (gcs_hz as f32 / 60.0 * i as f32) as u32;
                for _ in 0..per_tick {
                    enc.named_value_float("shap_v_0", 0.5, 0, &mut f);
                    tx.try_send(&f);
                }
                i += 1;
            }
        })
    };
    // The far end: read at 5 760 bytes/s, find setpoints (v2, msg id 84; vx at payload 16).
    let t0 = Instant::now();
    let mut consumed = 0f64;
    let mut acc: Vec<u8> = Vec::new();
    let mut arrivals: Vec<(u32, Instant)> = Vec::new();
    let mut buf = [0u8; 256];
    while t0.elapsed().as_secs_f64() < secs {
        let allowed = (t0.elapsed().as_secs_f64() * BYTES_PER_S - consumed) as usize;
        if allowed == 0 {
            std::thread::sleep(Duration::from_millis(2));
            continue;
        }
        match p.master.read(&mut buf[..allowed.min(256)]) {
            Ok(n) if n > 0 => {
                consumed += n as f64;
                acc.extend_from_slice(&buf[..n]);
            }
            _ => std::thread::sleep(Duration::from_millis(2)),
        }
        let now = Instant::now();
        let mut i = 0;
        while i + 12 <= acc.len() {
            if acc[i] != 0xFD {
                i += 1;
                continue;
            }
            let len = acc[1 + i] as usize;
            let total = 12 + len + if acc[i + 2] & 1 != 0 { 13 } else { 0 };
            if i + total > acc.len() {
                break;
            }
            let id = u32::from_le_bytes([acc[i + 7], acc[i + 8], acc[i + 9], 0]);
            if id == 84 && len >= 20 {
                let p0 = i + 10;
                let vx =
                    f32::from_le_bytes([acc[p0 + 16], acc[p0 + 17], acc[p0 + 18], acc[p0 + 19]]);
                arrivals.push((vx as u32, now));
            }
            i += total;
        }
        acc.drain(..i);
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    sender.join().unwrap();
    let sent = sent_at.lock().unwrap().clone();
    let ages: Vec<f64> = arrivals
        .iter()
        .filter_map(|(seq, t)| {
            sent.get(*seq as usize)
                .map(|s| t.duration_since(*s).as_secs_f64() * 1e3)
        })
        .collect();
    let n = arrivals.len();
    (ages, sent.len(), n, rx.snapshot().counters)
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p / 100.0).round() as usize]
}

#[test]
fn setpoint_age_on_arrival_over_a_57600_baud_serial_link() {
    for (gcs_hz, what) in [
        (0, "setpoints only"),
        (40, "+ 40 GCS frames/s, near capacity"),
        (120, "+ 120 GCS frames/s, over capacity"),
    ] {
        let (mut ages, sent, arrived, c) = serial_57600_ages(gcs_hz, 8.0);
        assert!(arrived > 50, "{what}: only {arrived} setpoints arrived");
        let (p50, p99, max) = (
            pct(&mut ages, 50.0),
            pct(&mut ages, 99.0),
            pct(&mut ages, 100.0),
        );
        eprintln!(
            "57600 baud, {what}: {sent} setpoints made, {arrived} arrived; age on arrival p50 {p50:.1} ms, p99 {p99:.1} ms, max {max:.1} ms; {} superseded, {} dropped older than a tick, {} other frames refused (queue full), {} dropped older than command_max_age_ms, {} writes held back by the backlog bound",
            c.setpoints_superseded, c.setpoints_expired, c.tx_dropped_full, c.commands_expired, c.tx_deferred
        );
        // The writer keeps at most `serial_backlog_ms` (50 ms) of bytes on their way, so a
        // setpoint is never more than that plus its own frame time and the reader's pacing
        // old on arrival, within the link's capacity or over it (loose for a loaded
        // machine: the limit is four times the bound).
        assert!(p99 < 200.0, "{what}: p99 age {p99:.0} ms");
        if gcs_hz > 40 {
            assert!(
                c.tx_deferred > 0 && c.commands_expired + c.tx_dropped_full > 0,
                "{what}: over capacity and nothing held back or dropped: {c:?}"
            );
        }
    }
}

/// Every queued frame carries its hand-over time: one the link cannot carry within
/// `command_max_age_ms` is dropped and counted, never written late. A 1 200-baud serial
/// path (120 bytes/s, the writer's backlog bound keeps the rest queued) with 30 frames
/// queued at once: each takes ~0.25 s on the line, so most expire in the queue; every one
/// that is written leaves the queue within the limit.
#[test]
fn queued_frames_past_their_age_limit_are_dropped_not_sent() {
    let rt = runtime();
    let mut p = pty();
    let c = LinkConfig {
        command_max_age_ms: 100,
        heartbeat_hz: 0.2,
        ..cfg(format!("serial:{}:1200", p.path.display()))
    };
    let (rx, tx) = link::spawn(&c, rt.handle()).expect("spawn");
    wait_for(&rx, "serial connected", 3.0, |s| s.connected);
    // Let the first heartbeat's bytes drain from the backlog model.
    let _ = pty_read(&mut p, 0.6);
    let mut enc = tx.encoder();
    let mut f = OutFrame::new();
    let queued_at = Instant::now();
    let n = 30;
    for i in 0..n {
        enc.named_value_float("age_test", i as f32, 0, &mut f);
        assert!(tx.try_send(&f), "frame {i} refused");
    }
    let mut arrived: Vec<(f32, Duration)> = Vec::new();
    let mut acc = Vec::new();
    let end = Instant::now() + Duration::from_secs(3);
    let mut buf = [0u8; 256];
    while Instant::now() < end {
        match p.master.read(&mut buf) {
            Ok(k) if k > 0 => {
                let at = queued_at.elapsed();
                acc.extend_from_slice(&buf[..k]);
                let before = arrived.len();
                let all: Vec<f32> = read_all(&acc)
                    .into_iter()
                    .filter_map(|(_, m)| match m {
                        MavMessage::NAMED_VALUE_FLOAT(d) => Some(d.value),
                        _ => None,
                    })
                    .collect();
                for v in &all[before..] {
                    arrived.push((*v, at));
                }
            }
            _ => std::thread::sleep(Duration::from_millis(2)),
        }
    }
    let counters = rx.snapshot().counters;
    eprintln!(
        "1200 baud, {n} frames queued at once, limit 100 ms: {} written ({:?}), {} expired",
        arrived.len(),
        arrived,
        counters.commands_expired
    );
    assert!(!arrived.is_empty(), "nothing was written");
    assert_eq!(
        arrived.len() as u64 + counters.commands_expired,
        n as u64,
        "every frame is either written or counted as expired"
    );
    assert!(counters.commands_expired >= 25, "{counters:?}");
    // A pty has no baud rate: a frame appears as soon as the writer writes it, so its
    // arrival is when it left the queue (plus this reader's 2 ms polling).
    for (v, at) in &arrived {
        assert!(
            *at < Duration::from_millis(150),
            "frame {v} written {at:?} after it was queued (limit 100 ms)"
        );
    }
}

/// Signed UDP: the setpoints the caller's thread sends itself and the frames the link task
/// writes (heartbeats at 10 Hz, queued commands from another thread) share one signing
/// clock and reach the wire in stamp order: every signature timestamp is newer than the one
/// before it, as the autopilot's replay check demands, and every frame verifies.
#[test]
fn signed_udp_frames_reach_the_wire_in_stamp_order() {
    let rt = runtime();
    let dir = tempfile::tempdir().expect("tmp");
    let key = test_key();
    let fc = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let mut c = cfg(format!("udpout:{}", fc.local_addr().expect("addr")));
    c.heartbeat_hz = 10.0;
    c.signing = Some(SigningConfig {
        key_file: key_file(&dir, &key, false),
        link_id: 3,
        timestamp_file: dir.path().join("signing-timestamp"),
    });
    let (rx, tx) = link::spawn(&c, rt.handle()).expect("spawn");
    wait_for(&rx, "link up", 2.0, |s| s.connected);
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stop = done.clone();
    let collector = std::thread::spawn(move || {
        fc.set_read_timeout(Some(Duration::from_millis(20)))
            .expect("timeout");
        let mut datagrams = Vec::new();
        let mut buf = [0u8; 600];
        let mut quiet_since = None;
        // Until the senders are done and then 300 ms more (heartbeats keep coming).
        loop {
            if let Ok(n) = fc.recv(&mut buf) {
                datagrams.push(buf[..n].to_vec());
            }
            if stop.load(std::sync::atomic::Ordering::Relaxed) {
                let t = *quiet_since.get_or_insert_with(Instant::now);
                if t.elapsed() > Duration::from_millis(300) {
                    return datagrams;
                }
            }
        }
    });
    let tx2 = tx.clone();
    let commands = std::thread::spawn(move || {
        let mut enc = tx2.encoder();
        let mut f = OutFrame::new();
        for _ in 0..300 {
            enc.command_long(MavCmd::MAV_CMD_REQUEST_MESSAGE, [0.0; 7], 0, &mut f);
            tx2.try_send(&f);
            std::thread::sleep(Duration::from_micros(700));
        }
    });
    for i in 0..600 {
        send_setpoint(&tx, i as f32);
        std::thread::sleep(Duration::from_micros(500));
    }
    commands.join().expect("commands");
    done.store(true, std::sync::atomic::Ordering::Relaxed);
    let datagrams = collector.join().expect("collector");
    let good = signer(key, 0);
    let (mut last, mut kinds) = (0u64, [0usize; 3]);
    for d in &datagrams {
        let msgs = read_all_signed(d, &good);
        assert_eq!(msgs.len(), 1, "one verified frame per datagram");
        match msgs[0].1 {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(_) => kinds[0] += 1,
            MavMessage::COMMAND_LONG(_) => kinds[1] += 1,
            MavMessage::HEARTBEAT(_) => kinds[2] += 1,
            _ => {}
        }
        // The signature block: link id, 48-bit timestamp (10 µs units), signature.
        let n = d.len();
        assert_eq!(d[n - 13], 3, "our link id");
        let mut ts = [0u8; 8];
        ts[..6].copy_from_slice(&d[n - 12..n - 6]);
        let ts = u64::from_le_bytes(ts);
        assert!(ts > last, "timestamp {ts} after {last}: out of stamp order");
        last = ts;
    }
    let direct = rx.setpoints_written_directly();
    eprintln!("signed: {kinds:?} setpoints/commands/heartbeats, {direct} setpoints sent directly");
    assert!(
        kinds[0] >= 500 && kinds[1] >= 250 && kinds[2] >= 3,
        "{kinds:?}"
    );
    assert!(
        direct >= 500,
        "{direct} setpoints left from the caller's thread"
    );
}

/// The link task beats while it waits to reconnect (here: a TCP peer that refuses, retried
/// every 5 s), so the systemd watchdog feeder, which stops feeding when the beats stop, does
/// not restart the daemon for an absent autopilot, only for a dead or stuck task.
#[test]
fn the_link_task_beats_while_it_waits_to_reconnect() {
    let rt = runtime();
    let port = {
        let l = TcpListener::bind("127.0.0.1:0").expect("bind");
        l.local_addr().expect("addr").port()
    };
    let c = LinkConfig {
        reconnect_s: 5.0,
        ..cfg(format!("tcpout:127.0.0.1:{port}"))
    };
    let (rx, _tx) = link::spawn(&c, rt.handle()).expect("spawn");
    let probe = rx.beat_probe();
    std::thread::sleep(Duration::from_millis(300));
    let b0 = probe();
    std::thread::sleep(Duration::from_millis(1200));
    let b1 = probe();
    assert!(!rx.snapshot().connected);
    assert!(
        b1 >= b0 + 3,
        "{} beats in 1.2 s while waiting to reconnect",
        b1 - b0
    );
    drop(rx);
    drop(_tx);
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(probe(), 0, "the probe does not keep the link alive");
}

/// Signing timestamps only grow across restarts: a run starts above the high-water mark
/// the last one stored (here an hour ahead of the wall clock, as after a reboot without RTC
/// the clock is an hour behind), and stores its own mark a lease ahead of what it uses.
#[test]
fn signing_timestamps_start_above_the_stored_mark_across_restarts() {
    let rt = runtime();
    let dir = tempfile::tempdir().expect("tmp");
    let key = test_key();
    let mark = dir.path().join("signing-timestamp");
    let ahead = xnav_proto::mav::signing_timestamp_now() + 360_000_000;
    std::fs::write(&mark, format!("{ahead}\n")).expect("mark");
    let fc = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let mut c = cfg(format!("udpout:{}", fc.local_addr().expect("addr")));
    c.heartbeat_hz = 10.0;
    c.signing = Some(SigningConfig {
        key_file: key_file(&dir, &key, false),
        link_id: 4,
        timestamp_file: mark.clone(),
    });
    let stamps = |fc: &UdpSocket| -> Vec<u64> {
        fc.set_read_timeout(Some(Duration::from_millis(500)))
            .expect("timeout");
        let mut buf = [0u8; 600];
        let mut out = Vec::new();
        while out.len() < 3 {
            let n = fc.recv(&mut buf).expect("a signed heartbeat");
            let d = &buf[..n];
            let mut ts = [0u8; 8];
            ts[..6].copy_from_slice(&d[n - 12..n - 6]);
            out.push(u64::from_le_bytes(ts));
        }
        out
    };
    let (rx, tx) = link::spawn(&c, rt.handle()).expect("spawn");
    let first = stamps(&fc);
    assert!(
        first[0] > ahead,
        "first timestamp {} <= mark {ahead}",
        first[0]
    );
    let stored: u64 = std::fs::read_to_string(&mark)
        .expect("mark")
        .trim()
        .parse()
        .expect("number");
    assert!(
        stored > first[2],
        "the stored mark {stored} is ahead of what was used"
    );
    drop((rx, tx));
    std::thread::sleep(Duration::from_millis(200));
    // The next run (the same wall clock, still behind): above this run's mark.
    let (_rx, _tx) = link::spawn(&c, rt.handle()).expect("spawn again");
    let _ = fc.recv(&mut [0u8; 600]);
    let second = stamps(&fc);
    assert!(second[0] > stored, "{} <= {stored}", second[0]);
}
