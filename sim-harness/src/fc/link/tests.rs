//! The emulator's link ends: address forms, arrival stamps, tcpin peers, broadcast echoes,
//! pty raw mode.

use super::*;

#[test]
fn addresses_parse_and_bad_ones_say_what_is_expected() {
    assert_eq!(
        "udpin:127.0.0.1:14540".parse::<LinkAddr>().unwrap(),
        LinkAddr::UdpIn("127.0.0.1:14540".parse().unwrap())
    );
    assert_eq!("pty".parse::<LinkAddr>().unwrap(), LinkAddr::Pty(None));
    let e = "serial:/dev/ttyS0".parse::<LinkAddr>().unwrap_err();
    assert!(e.contains("expected udpin"), "{e}");
    assert!("udpout:nonsense".parse::<LinkAddr>().is_err());
    // One grammar with the daemon: its errors, its forms.
    let e = "tcpin:127.0.0.1:0".parse::<LinkAddr>().unwrap_err();
    assert!(e.contains("port 1..65535"), "{e}");
    assert_eq!(
        "pty:/tmp/fc".parse::<LinkAddr>().unwrap(),
        LinkAddr::Pty(Some(PathBuf::from("/tmp/fc")))
    );
}

#[test]
fn tcpin_and_udpbcast_parse() {
    assert_eq!(
        "tcpin:127.0.0.1:5760".parse::<LinkAddr>().unwrap(),
        LinkAddr::TcpIn("127.0.0.1:5760".parse().unwrap())
    );
    assert_eq!(
        "udpbcast:127.255.255.255:14555"
            .parse::<LinkAddr>()
            .unwrap(),
        LinkAddr::UdpBcast("127.255.255.255:14555".parse().unwrap())
    );
    let e = "udpbcast:[::1]:14555".parse::<LinkAddr>().unwrap_err();
    assert!(e.contains("IPv4 broadcast"), "{e}");
    let e = "udpbcast:0.0.0.0:14555".parse::<LinkAddr>().unwrap_err();
    assert!(e.contains("broadcast ipv4:port"), "{e}");
}

fn recv_some(link: &mut Link, buf: &mut [u8], secs: f64) -> Option<usize> {
    let end = std::time::Instant::now() + Duration::from_secs_f64(secs);
    while std::time::Instant::now() < end {
        if let Some(n) = link.recv(buf, Duration::from_millis(20)).unwrap() {
            return Some(n);
        }
    }
    None
}

#[test]
fn a_datagrams_arrival_is_when_it_reached_the_socket_not_when_it_was_read() {
    let mut link = Link::open(&LinkAddr::UdpIn("127.0.0.1:0".parse().unwrap())).unwrap();
    let to = link.local_addr().unwrap();
    let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
    // The kernel turns receive stamping on shortly after the first socket asks (a
    // deferred switch); until then it stamps at the read, which errs late, as allowed.
    std::thread::sleep(Duration::from_millis(200));
    let sent = std::time::Instant::now();
    peer.send_to(&[0xFD, 1, 2], to).unwrap();
    std::thread::sleep(Duration::from_millis(60));
    let mut buf = [0u8; 64];
    assert_eq!(
        link.recv(&mut buf, Duration::from_secs(1)).unwrap(),
        Some(3)
    );
    let read = std::time::Instant::now();
    let at = link
        .last_arrival()
        .expect("the kernel stamps UDP datagrams");
    // At the send (the conversion errs late, never early; the kernel's stamp and the
    // process's clock reads agree to about 10 µs on a VM), long before it was read.
    assert!(
        at + Duration::from_micros(200) >= sent,
        "{:?}",
        sent.saturating_duration_since(at)
    );
    assert!(
        read.duration_since(at) >= Duration::from_millis(40),
        "{:?}",
        read.duration_since(at)
    );
    // A stream has no stamp.
    let tcp = Link::open(&LinkAddr::TcpIn("127.0.0.1:0".parse().unwrap())).unwrap();
    assert_eq!(tcp.last_arrival(), None);
}

#[test]
fn tcpin_takes_one_peer_then_the_next() {
    // Port 0 (any free one) is for code: an address string names a port a peer can use.
    let mut link = Link::open(&LinkAddr::TcpIn("127.0.0.1:0".parse().unwrap())).unwrap();
    let port = link.local_addr().unwrap().port();
    assert_eq!(link.peer_address_hint(), format!("tcpout:127.0.0.1:{port}"));
    assert!(!link.is_datagram());
    // Nobody connected: nothing to send to.
    assert!(!link.send(&[0xFD, 1]).unwrap());
    let mut buf = [0u8; 64];
    for round in 0..2u8 {
        let mut peer = TcpStream::connect(("127.0.0.1", port)).unwrap();
        peer.write_all(&[0xFD, round, 3]).unwrap();
        let n = recv_some(&mut link, &mut buf, 2.0).expect("bytes from the peer");
        assert_eq!(&buf[..n], &[0xFD, round, 3]);
        assert!(link.send(&[0xFE, 9, round]).unwrap());
        let mut got = [0u8; 3];
        peer.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        peer.read_exact(&mut got).unwrap();
        assert_eq!(got, [0xFE, 9, round]);
        drop(peer);
        // The close is noticed; the next peer is accepted.
        assert_eq!(recv_some(&mut link, &mut buf, 0.3), None);
    }
}

#[test]
fn udpbcast_two_ends_on_one_port_hear_each_other_not_themselves() {
    let port = UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let addr: LinkAddr = format!("udpbcast:127.255.255.255:{port}").parse().unwrap();
    let mut a = Link::open(&addr).unwrap();
    let mut b = Link::open(&addr).unwrap();
    assert_eq!(
        a.peer_address_hint(),
        format!("udpbcast:127.255.255.255:{port}")
    );
    // MAVLink 2 headers: a is system 1 component 1, b is 1/191.
    let fa = [0xFD, 0, 0, 0, 0, 1, 1, 0, 0, 0, 7];
    let fb = [0xFD, 0, 0, 0, 0, 1, 191, 0, 0, 0, 8];
    assert!(a.send(&fa).unwrap());
    let mut buf = [0u8; 64];
    let n = recv_some(&mut b, &mut buf, 2.0).expect("b hears a");
    assert_eq!(&buf[..n], &fa);
    assert!(b.send(&fb).unwrap());
    let n = recv_some(&mut a, &mut buf, 2.0).expect("a hears b");
    assert_eq!(&buf[..n], &fb, "a skipped its own echo and got b's frame");
    assert_eq!(recv_some(&mut a, &mut buf, 0.2), None);
    assert_eq!(recv_some(&mut b, &mut buf, 0.2), None, "b skipped its echo");
}

#[test]
fn pty_carries_bytes_both_ways_without_echo() {
    let mut link = Link::open(&LinkAddr::Pty(None)).unwrap();
    let path = link.pty_path().unwrap().to_path_buf();
    assert!(path.starts_with("/dev/pts"), "{path:?}");
    let mut peer = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(&path)
        .unwrap();
    assert!(link.send(&[0xFD, 1, 2, 3, b'\n', 0x0D]).unwrap());
    let mut got = [0u8; 6];
    peer.read_exact(&mut got).unwrap();
    assert_eq!(
        got,
        [0xFD, 1, 2, 3, b'\n', 0x0D],
        "raw mode: no CR/LF mangling"
    );
    peer.write_all(&[9, 8, 7]).unwrap();
    let mut buf = [0u8; 16];
    let n = link
        .recv(&mut buf, Duration::from_millis(500))
        .unwrap()
        .unwrap();
    assert_eq!(&buf[..n], &[9, 8, 7]);
    // No echo of what we sent came back to us.
    assert_eq!(
        link.recv(&mut buf, Duration::from_millis(50)).unwrap(),
        None
    );
}
