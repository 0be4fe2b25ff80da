//! Sockets both ends of a link open the same way (behind the `net` feature, which the
//! daemon and the harness turn on and the I/O-free logic crate does not).

use std::net::{SocketAddr, UdpSocket};

/// A UDP socket on `0.0.0.0:port` that may send to broadcast addresses and shares the
/// port with other listeners on the host (SO_REUSEADDR), so a GCS or bridge on the same
/// machine still hears the broadcasts (`udpbcast:` links). Blocking, as std opens sockets;
/// an async caller sets it non-blocking before handing it to its runtime.
pub fn broadcast_socket(port: u16) -> std::io::Result<UdpSocket> {
    use socket2::{Domain, Protocol, Socket, Type};
    let s = Socket::new(Domain::IPV4, Type::DGRAM, Some(Protocol::UDP))?;
    s.set_reuse_address(true)?;
    s.set_broadcast(true)?;
    s.bind(&SocketAddr::from(([0, 0, 0, 0], port)).into())?;
    Ok(s.into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_broadcast_sockets_share_a_port_and_may_broadcast() {
        let a = broadcast_socket(0).unwrap();
        let port = a.local_addr().unwrap().port();
        let b = broadcast_socket(port).unwrap();
        assert_eq!(b.local_addr().unwrap().port(), port);
        assert!(a.broadcast().unwrap() && b.broadcast().unwrap());
    }
}
