//! The emulator's end of the link: UDP (like PX4/ArduPilot SITL) or a pseudo-terminal, so the
//! daemon's real serial code path (`serial:/dev/pts/N:921600`) is exercised too.
//!
//! Address strings (the daemon's grammar, [`xnav_proto::address`]), the emulator's side:
//! - `udpin:IP:PORT` — bind there; send to whoever sent to us last (the daemon then uses
//!   `udpout:HOST:PORT`).
//! - `udpout:HOST:PORT` — send there from an ephemeral port, as PX4 SITL does to its onboard
//!   link (the daemon then uses `udpin:0.0.0.0:PORT`).
//! - `tcpin:IP:PORT` — listen there for one TCP peer (the daemon then uses
//!   `tcpout:HOST:PORT`, as against ArduPilot SITL's `--serial1 tcp:PORT`); when it leaves,
//!   the next one may connect.
//! - `udpbcast:BCAST:PORT` — bind `0.0.0.0:PORT` (shared with other listeners), send to
//!   the broadcast address `BCAST:PORT`, hear whatever arrives on `PORT` (the daemon then
//!   uses the same `udpbcast:BCAST:PORT`); our own looped-back broadcasts are skipped.
//! - `pty` or `pty:/some/path` — open a pseudo-terminal pair; the daemon opens the slave
//!   (`serial:<slave>:921600`); with a path, a symlink to the slave is made there.

use std::fs::File;
use std::io::{self, ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs, UdpSocket};

use std::os::fd::{AsFd, AsRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;
use xnav_proto::address::Address;
use xnav_proto::mav::frame::frame_source;
use xnav_proto::net::broadcast_socket;

use nix::fcntl::{fcntl, FcntlArg, OFlag};
use nix::poll::{poll, PollFd, PollFlags, PollTimeout};
use nix::sys::socket::{
    recvmsg, setsockopt, sockopt, ControlMessageOwned, MsgFlags, SockaddrStorage,
};
use nix::sys::termios::{cfmakeraw, cfsetspeed, tcgetattr, tcsetattr, BaudRate, SetArg};

/// Where the emulator's link lives (see the module doc for the syntax).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum LinkAddr {
    /// Bind here, reply to the last sender.
    UdpIn(SocketAddr),
    /// Send here.
    UdpOut(SocketAddr),
    /// Listen here for one TCP peer.
    TcpIn(SocketAddr),
    /// Send to this broadcast address, receive on its port.
    UdpBcast(SocketAddr),
    /// A pty pair, optionally with a symlink to the slave.
    Pty(Option<PathBuf>),
}

impl FromStr for LinkAddr {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let forms = || {
            format!(
                "link address {s:?}: expected udpin:IP:PORT, udpout:HOST:PORT, tcpin:IP:PORT, \
                 udpbcast:BCAST:PORT, pty or pty:PATH"
            )
        };
        // The daemon's grammar (one for both ends); the emulator opens these forms of it.
        let scheme = s
            .trim()
            .split_once(':')
            .map_or(s.trim(), |(scheme, _)| scheme);
        if !matches!(scheme, "udpin" | "udpout" | "tcpin" | "udpbcast" | "pty") {
            return Err(forms());
        }
        match s
            .parse::<Address>()
            .map_err(|e| format!("link address {e}"))?
        {
            Address::UdpIn(a) => Ok(LinkAddr::UdpIn(a)),
            Address::TcpIn(a) => Ok(LinkAddr::TcpIn(a)),
            Address::UdpBcast(a) => Ok(LinkAddr::UdpBcast(a)),
            Address::Pty(p) => Ok(LinkAddr::Pty(p)),
            // Sent from an ephemeral port to where PX4 SITL's onboard peer listens: resolved
            // once, here.
            Address::UdpOut(hostport) => hostport
                .to_socket_addrs()
                .map_err(|e| format!("link address {s:?}: {e}"))?
                .next()
                .map(LinkAddr::UdpOut)
                .ok_or_else(|| format!("link address {s:?}: does not resolve")),
            Address::Serial { .. } | Address::TcpOut(_) => Err(forms()),
        }
    }
}

/// I/O counters of a link.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct LinkIoStats {
    /// Bytes written.
    pub tx_bytes: u64,
    /// Frames that could not be written (no peer yet, buffer full: a serial port with nobody
    /// reading loses bytes the same way).
    pub tx_dropped: u64,
    /// Bytes read.
    pub rx_bytes: u64,
}

enum Inner {
    Udp {
        sock: UdpSocket,
        peer: Option<SocketAddr>,
        last_from: Option<SocketAddr>,
        fixed: bool,
        /// `udpbcast`: (system, component) of what we send, to skip our own echoes.
        echo_of: Option<Option<(u8, u8)>>,
    },
    Tcp {
        listener: TcpListener,
        stream: Option<TcpStream>,
    },
    Pty {
        master: File,
        last_nxcl: std::time::Instant,
        // Held open so the master never sees EIO while the daemon (re)opens the slave, and so
        // the slave keeps its raw settings between openers (see also `release_exclusive`).
        slave: OwnedFd,
        slave_path: PathBuf,
        symlink: Option<PathBuf>,
    },
}

/// An open link.
pub struct Link {
    inner: Inner,
    /// Counters.
    pub stats: LinkIoStats,
    /// When the last datagram received reached our socket, by the kernel's receive stamp.
    arrived: Option<std::time::Instant>,
    /// The control-message buffer of `recvmsg` (allocated once).
    cmsg: Vec<u8>,
}

impl Link {
    /// Open (bind, or create the pty).
    pub fn open(addr: &LinkAddr) -> io::Result<Link> {
        let inner = match addr {
            LinkAddr::UdpIn(a) => Inner::Udp {
                sock: UdpSocket::bind(a)?,
                peer: None,
                last_from: None,
                fixed: false,
                echo_of: None,
            },
            LinkAddr::UdpOut(a) => {
                let any: SocketAddr = if a.is_ipv4() {
                    "0.0.0.0:0".parse().expect("literal")
                } else {
                    "[::]:0".parse().expect("literal")
                };
                Inner::Udp {
                    sock: UdpSocket::bind(any)?,
                    peer: Some(*a),
                    last_from: None,
                    fixed: true,
                    echo_of: None,
                }
            }
            LinkAddr::TcpIn(a) => {
                let listener = TcpListener::bind(a)?;
                listener.set_nonblocking(true)?;
                Inner::Tcp {
                    listener,
                    stream: None,
                }
            }
            LinkAddr::UdpBcast(a) => Inner::Udp {
                sock: broadcast_socket(a.port())?,
                peer: Some(*a),
                last_from: None,
                fixed: true,
                echo_of: Some(None),
            },
            LinkAddr::Pty(symlink) => open_pty(symlink.clone())?,
        };
        if let Inner::Udp { sock, .. } = &inner {
            // The kernel stamps each datagram as it reaches the socket: an arrival time
            // that does not include how long this thread took to wake up and read it.
            setsockopt(sock, sockopt::ReceiveTimestampns, &true).map_err(io::Error::from)?;
        }
        Ok(Link {
            inner,
            stats: LinkIoStats::default(),
            arrived: None,
            cmsg: nix::cmsg_space!(nix::sys::time::TimeSpec),
        })
    }

    /// One read = one datagram (UDP) rather than a slice of a byte stream (pty).
    pub fn is_datagram(&self) -> bool {
        matches!(self.inner, Inner::Udp { .. })
    }

    /// Bound UDP address.
    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &self.inner {
            Inner::Udp { sock, .. } => sock.local_addr().ok(),
            Inner::Tcp { listener, .. } => listener.local_addr().ok(),
            Inner::Pty { .. } => None,
        }
    }

    /// The pty slave the daemon should open (the symlink if one was asked for).
    pub fn pty_path(&self) -> Option<&Path> {
        match &self.inner {
            Inner::Pty {
                slave_path,
                symlink,
                ..
            } => Some(symlink.as_deref().unwrap_or(slave_path)),
            Inner::Udp { .. } | Inner::Tcp { .. } => None,
        }
    }

    /// The address string the *daemon* should use to reach this link.
    pub fn peer_address_hint(&self) -> String {
        match &self.inner {
            Inner::Udp {
                peer,
                echo_of: Some(_),
                ..
            } => match peer {
                Some(p) => format!("udpbcast:{p}"),
                None => "udpbcast:?".into(),
            },
            Inner::Tcp { listener, .. } => match listener.local_addr() {
                Ok(a) if a.ip().is_unspecified() => format!("tcpout:127.0.0.1:{}", a.port()),
                Ok(a) => format!("tcpout:{a}"),
                Err(_) => "tcpout:?".into(),
            },
            Inner::Udp {
                sock, fixed: false, ..
            } => match sock.local_addr() {
                Ok(a) if a.ip().is_unspecified() => format!("udpout:127.0.0.1:{}", a.port()),
                Ok(a) => format!("udpout:{a}"),
                Err(_) => "udpout:?".into(),
            },
            Inner::Udp {
                peer, fixed: true, ..
            } => match peer {
                Some(p) => format!("udpin:0.0.0.0:{}", p.port()),
                None => "udpin:?".into(),
            },
            Inner::Pty { .. } => format!(
                "serial:{}:921600",
                self.pty_path()
                    .map(|p| p.display().to_string())
                    .unwrap_or_default()
            ),
        }
    }

    /// `udpin`: make the sender of the last datagram our peer. Call it only when that
    /// datagram held a frame the autopilot accepted, so garbage, unsigned or wrongly signed
    /// senders cannot redirect our telemetry to themselves.
    pub fn accept_last_sender(&mut self) {
        if let Inner::Udp {
            peer,
            last_from,
            fixed: false,
            ..
        } = &mut self.inner
        {
            if last_from.is_some() {
                *peer = *last_from;
            }
        }
    }

    /// Send one frame; `Ok(false)` when it was dropped (no peer yet, or the pty is full).
    pub fn send(&mut self, frame: &[u8]) -> io::Result<bool> {
        let r = match &mut self.inner {
            Inner::Tcp { stream, .. } => match stream {
                None => Ok(false),
                Some(st) => match st.write(frame) {
                    Ok(n) if n == frame.len() => Ok(true),
                    Ok(_) => Ok(false),
                    Err(e) if e.kind() == ErrorKind::WouldBlock => Ok(false),
                    Err(_) => {
                        // The peer went away: listen for the next one.
                        *stream = None;
                        Ok(false)
                    }
                },
            },
            Inner::Udp {
                sock,
                peer,
                echo_of,
                ..
            } => match peer {
                None => Ok(false),
                Some(p) => match sock.send_to(frame, *p) {
                    Ok(_) => {
                        if let Some(own) = echo_of {
                            *own = frame_source(frame);
                        }
                        Ok(true)
                    }
                    // Nobody listening yet (ICMP port unreachable) or buffer full: lost.
                    Err(e)
                        if matches!(
                            e.kind(),
                            ErrorKind::ConnectionRefused | ErrorKind::WouldBlock
                        ) =>
                    {
                        Ok(false)
                    }
                    Err(e) => Err(e),
                },
            },
            Inner::Pty { master, .. } => match master.write(frame) {
                Ok(n) if n == frame.len() => Ok(true),
                Ok(_) => Ok(false), // partial: the rest is lost, like an overrun UART
                Err(e) if e.kind() == ErrorKind::WouldBlock => Ok(false),
                Err(e) if e.raw_os_error() == Some(nix::libc::EIO) => Ok(false),
                Err(e) => Err(e),
            },
        };
        match r {
            Ok(true) => self.stats.tx_bytes += frame.len() as u64,
            Ok(false) => self.stats.tx_dropped += 1,
            Err(_) => {}
        }
        r
    }

    /// When the datagram [`Link::recv`] returned last reached the socket (the kernel's
    /// receive stamp); `None` on a stream or pty, or when the kernel gave no stamp.
    pub fn last_arrival(&self) -> Option<std::time::Instant> {
        self.arrived
    }

    /// Wait up to `timeout` for input; `Ok(Some(n))` bytes were read into `buf`.
    pub fn recv(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<Option<usize>> {
        let r = match &mut self.inner {
            Inner::Tcp { listener, stream } => tcp_recv(listener, stream, buf, timeout),
            Inner::Udp {
                sock,
                last_from,
                echo_of,
                ..
            } => {
                if timeout.is_zero() {
                    sock.set_nonblocking(true)?;
                } else {
                    sock.set_nonblocking(false)?;
                    sock.set_read_timeout(Some(timeout))?;
                }
                match recv_stamped(sock, buf, &mut self.cmsg, &mut self.arrived) {
                    Ok((n, _))
                        if echo_of
                            .is_some_and(|own| own.is_some() && frame_source(&buf[..n]) == own) =>
                    {
                        // Our own broadcast, looped back by the host.
                        Ok(None)
                    }
                    Ok((n, from)) => {
                        *last_from = Some(from);
                        Ok(Some(n))
                    }
                    Err(e)
                        if matches!(
                            e.kind(),
                            ErrorKind::WouldBlock
                                | ErrorKind::TimedOut
                                | ErrorKind::ConnectionRefused
                        ) =>
                    {
                        Ok(None)
                    }
                    Err(e) => Err(e),
                }
            }
            Inner::Pty {
                master,
                slave,
                last_nxcl,
                ..
            } => {
                if last_nxcl.elapsed() >= Duration::from_secs(1) {
                    *last_nxcl = std::time::Instant::now();
                    release_exclusive(slave);
                }
                let ms = timeout.as_millis().min(60_000) as u16;
                let mut fds = [PollFd::new(master.as_fd(), PollFlags::POLLIN)];
                match poll(&mut fds, PollTimeout::from(ms)) {
                    Ok(0) => Ok(None),
                    Ok(_) => match master.read(buf) {
                        Ok(0) => Ok(None),
                        Ok(n) => Ok(Some(n)),
                        Err(e) if e.kind() == ErrorKind::WouldBlock => Ok(None),
                        Err(e) if e.raw_os_error() == Some(nix::libc::EIO) => {
                            std::thread::sleep(timeout.min(Duration::from_millis(5)));
                            Ok(None)
                        }
                        Err(e) => Err(e),
                    },
                    Err(nix::errno::Errno::EINTR) => Ok(None),
                    Err(e) => Err(io::Error::from(e)),
                }
            }
        };
        if let Ok(Some(n)) = r {
            self.stats.rx_bytes += n as u64;
        }
        r
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        if let Inner::Pty {
            symlink: Some(p), ..
        } = &self.inner
        {
            let _ = std::fs::remove_file(p);
        }
    }
}

/// `recv_from` with the kernel's receive stamp (SO_TIMESTAMPNS, on the realtime clock)
/// turned into an `Instant`: now minus how long ago the stamp was. Sets `arrived` to it
/// (`None` when the datagram carries no stamp).
fn recv_stamped(
    sock: &UdpSocket,
    buf: &mut [u8],
    cmsg: &mut [u8],
    arrived: &mut Option<std::time::Instant>,
) -> io::Result<(usize, SocketAddr)> {
    let mut iov = [std::io::IoSliceMut::new(buf)];
    let msg = recvmsg::<SockaddrStorage>(sock.as_raw_fd(), &mut iov, Some(cmsg), MsgFlags::empty())
        .map_err(io::Error::from)?;
    // The realtime clock first: a pause between the two reads can then only make the
    // arrival read later than it was (a latency longer, never shorter).
    let now_r = std::time::SystemTime::now();
    let now_i = std::time::Instant::now();
    *arrived = None;
    if let Ok(cmsgs) = msg.cmsgs() {
        for c in cmsgs {
            if let ControlMessageOwned::ScmTimestampns(ts) = c {
                let stamp = std::time::UNIX_EPOCH
                    + std::time::Duration::new(ts.tv_sec() as u64, ts.tv_nsec() as u32);
                // A stamp "in the future" (a clock step between the two reads) counts as now.
                let ago = now_r.duration_since(stamp).unwrap_or_default();
                *arrived = Some(now_i.checked_sub(ago).unwrap_or(now_i));
            }
        }
    }
    let from = msg
        .address
        .and_then(|a| {
            a.as_sockaddr_in()
                .map(|v4| SocketAddr::from(std::net::SocketAddrV4::from(*v4)))
                .or_else(|| {
                    a.as_sockaddr_in6()
                        .map(|v6| SocketAddr::from(std::net::SocketAddrV6::from(*v6)))
                })
        })
        .ok_or_else(|| io::Error::other("datagram without a source address"))?;
    Ok((msg.bytes, from))
}

/// `tcpin`: accept a peer if none is connected, else read what it sent; a closed or
/// failed stream makes room for the next peer.
fn tcp_recv(
    listener: &TcpListener,
    stream: &mut Option<TcpStream>,
    buf: &mut [u8],
    timeout: Duration,
) -> io::Result<Option<usize>> {
    let ms = timeout.as_millis().min(60_000) as u16;
    let Some(st) = stream else {
        let mut fds = [PollFd::new(listener.as_fd(), PollFlags::POLLIN)];
        match poll(&mut fds, PollTimeout::from(ms)) {
            Ok(0) | Err(nix::errno::Errno::EINTR) => return Ok(None),
            Ok(_) => {}
            Err(e) => return Err(io::Error::from(e)),
        }
        match listener.accept() {
            Ok((s, _)) => {
                s.set_nonblocking(true)?;
                s.set_nodelay(true)?;
                *stream = Some(s);
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => {}
            Err(e) => return Err(e),
        }
        return Ok(None);
    };
    let mut fds = [PollFd::new(st.as_fd(), PollFlags::POLLIN)];
    match poll(&mut fds, PollTimeout::from(ms)) {
        Ok(0) | Err(nix::errno::Errno::EINTR) => return Ok(None),
        Ok(_) => {}
        Err(e) => return Err(io::Error::from(e)),
    }
    match st.read(buf) {
        Ok(0) => {
            *stream = None;
            Ok(None)
        }
        Ok(n) => Ok(Some(n)),
        Err(e) if e.kind() == ErrorKind::WouldBlock => Ok(None),
        Err(_) => {
            *stream = None;
            Ok(None)
        }
    }
}

mod ioctl {
    //! The one ioctl nix has no safe wrapper for.
    nix::ioctl_none_bad!(
        /// TIOCNXCL: clear a tty's exclusive-open flag.
        tiocnxcl,
        nix::libc::TIOCNXCL
    );
}

/// Clear TIOCEXCL on the slave. A serial-port library opens the slave exclusively and
/// clears that on close; a daemon killed with SIGKILL cannot, and because we hold the slave
/// open the flag would outlive it, so its restart (as a non-root user) would get EBUSY.
fn release_exclusive(slave: &OwnedFd) {
    // SAFETY: TIOCNXCL takes no argument and only clears a flag of the tty behind `slave`,
    // a descriptor we own and keep open for the lifetime of the link.
    let _ = unsafe { ioctl::tiocnxcl(slave.as_raw_fd()) };
}

fn open_pty(symlink: Option<PathBuf>) -> io::Result<Inner> {
    let pair = nix::pty::openpty(None, None).map_err(io::Error::from)?;
    // Raw 8N1 on the slave: no echo, no line discipline, so MAVLink bytes pass untouched
    // (a daemon that opens it as a serial port sets the same again).
    let mut t = tcgetattr(&pair.slave).map_err(io::Error::from)?;
    cfmakeraw(&mut t);
    cfsetspeed(&mut t, BaudRate::B921600).map_err(io::Error::from)?;
    tcsetattr(&pair.slave, SetArg::TCSANOW, &t).map_err(io::Error::from)?;
    let flags = fcntl(&pair.master, FcntlArg::F_GETFL).map_err(io::Error::from)?;
    fcntl(
        &pair.master,
        FcntlArg::F_SETFL(OFlag::from_bits_truncate(flags) | OFlag::O_NONBLOCK),
    )
    .map_err(io::Error::from)?;
    let slave_path = std::fs::read_link(format!("/proc/self/fd/{}", pair.slave.as_raw_fd()))?;
    if let Some(link) = &symlink {
        let _ = std::fs::remove_file(link);
        std::os::unix::fs::symlink(&slave_path, link)?;
    }
    Ok(Inner::Pty {
        last_nxcl: std::time::Instant::now(),
        master: File::from(pair.master),
        slave: pair.slave,
        slave_path,
        symlink,
    })
}

#[cfg(test)]
mod tests;
