//! The link task: connect, read and write until the link goes away, reconnect.

use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use mavlink::dialects::common::MavState;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream, UdpSocket};

use super::{expire, mono_us, Address, LinkConfig, RxState, Shared};
use xnav_proto::mav::frame::frame_source;
use xnav_proto::mav::{Encoder, OutFrame, SigningKey};

/// A write that takes longer than this means the link is stuck (serial flow control,
/// a TCP peer that stopped reading): drop the connection and reconnect.
const WRITE_TIMEOUT: Duration = Duration::from_secs(1);
/// Read buffer: a few frames per wakeup.
const READ_BUF: usize = 2048;
/// udpin with signing on: a pinned autopilot silent this long may be re-pinned at a new
/// endpoint by a correctly signed frame (an autopilot or radio bridge restarted on another
/// port); until then, and always without signing, others are dropped.
const REPIN_AFTER_US: u64 = 10_000_000;
/// The task beats at least this often while it serves a connection.
pub(super) const BEAT_EVERY: Duration = Duration::from_millis(250);
/// Log a summary of dropped frames at most this often.
const DROP_LOG_EVERY_US: u64 = 10_000_000;

trait Stream: AsyncRead + AsyncWrite + Unpin + Send {}
impl<T: AsyncRead + AsyncWrite + Unpin + Send> Stream for T {}

enum Conn {
    /// Serial or TCP: a byte stream.
    Stream(Box<dyn Stream>),
    /// UDP: whole frames per datagram. `peer` is where we send (udpout: the configured
    /// endpoint; udpin: the autopilot, once heard; udpbcast: the broadcast address);
    /// `fixed` when it never moves (udpout, udpbcast). `heard` is the only endpoint we
    /// listen to: udpout the configured one; udpin and udpbcast pinned at first contact.
    /// `last_from_peer_us`: when it last sent an accepted frame.
    Udp {
        sock: UdpSocket,
        peer: Option<SocketAddr>,
        fixed: bool,
        heard: Option<SocketAddr>,
        last_from_peer_us: u64,
    },
}

/// Why `serve` returned.
enum End {
    /// Every handle was dropped: stop for good.
    Closed,
    /// The link went away.
    Lost(String),
}

pub(super) struct LinkTask {
    address: Address,
    autopilot: (u8, u8),
    ids: (u8, u8),
    heartbeat: Duration,
    reconnect: Duration,
    signing: Option<SigningKey>,
    backlog_us: u64,
    /// Signing on: where the timestamps' high-water mark is kept.
    mark_file: Option<std::path::PathBuf>,
    /// Fault injection ([`injected_stall`]): hang this long after each connection is up.
    stall_after: Option<Duration>,
}

/// Fault injection for the HIL fault matrix, in debug builds only (a release build, the
/// one deployed, always says `None`): `XNAVD_FAULT_LINK_STALL_S=N` makes the link task
/// hang N s after each connection comes up, the way a task stuck in a blocking call or
/// dead does: no reads, writes, heartbeats or beats. The watchdog feeder must then stop
/// feeding systemd, whose watchdog restarts the daemon; nothing else can test that path.
fn injected_stall() -> Option<Duration> {
    if !cfg!(debug_assertions) {
        return None;
    }
    let s: f64 = std::env::var("XNAVD_FAULT_LINK_STALL_S")
        .ok()?
        .parse()
        .ok()?;
    (s.is_finite() && s >= 0.0).then(|| Duration::from_secs_f64(s))
}

/// A connection as `connect` opened it: the connection, the serial backlog bound, and on
/// `tcpin` the listener (kept open to name and refuse a second peer) with the served peer.
type Opened = (Conn, Option<Backlog>, Option<(TcpListener, SocketAddr)>);

/// Bytes a signature adds to a MAVLink 2 frame.
const SIGNATURE_LEN: usize = 13;

/// The serial writer's bound on the bytes on their way to the wire: a model of the UART
/// draining at the configured baud (10 bits a byte, 8N1), raised to what the kernel says
/// is still in the tty's output queue (`TIOCOUTQ`) where the driver reports it (a pty
/// reports 0; the model alone then bounds it). Frames that would exceed the bound wait in
/// the queue instead, where their age is checked.
pub(super) struct Backlog {
    bytes_per_us: f64,
    budget: f64,
    queued: f64,
    at_us: u64,
    fd: Option<std::os::fd::RawFd>,
}

impl Backlog {
    /// `baud` on the line, at most `budget_us` of bytes outstanding, `fd` to ask the kernel.
    pub(super) fn new(baud: u32, budget_us: u64, fd: Option<std::os::fd::RawFd>) -> Self {
        let bytes_per_us = f64::from(baud.max(1)) / 10.0 / 1e6;
        Self {
            bytes_per_us,
            budget: budget_us as f64 * bytes_per_us,
            queued: 0.0,
            at_us: mono_us(),
            fd,
        }
    }

    /// Bytes outstanding at `now_us`.
    pub(super) fn outstanding(&mut self, now_us: u64) -> f64 {
        let dt = now_us.saturating_sub(self.at_us) as f64;
        self.queued = (self.queued - dt * self.bytes_per_us).max(0.0);
        self.at_us = now_us.max(self.at_us);
        let mut kernel: libc::c_int = 0;
        if let Some(fd) = self.fd {
            // SAFETY: TIOCOUTQ writes one c_int through the pointer; `fd` is the open tty
            // of the connection this backlog belongs to (both live in `serve`).
            if unsafe { libc::ioctl(fd, libc::TIOCOUTQ, &mut kernel) } != 0 {
                kernel = 0;
            }
        }
        self.queued.max(f64::from(kernel.max(0)))
    }

    /// Whether a frame of `bytes` may be written now: a setpoint while less than the bound
    /// is outstanding, anything else only if it keeps the outstanding bytes within half of
    /// it (room for the next setpoint), or onto an idle line (a frame longer than the bound
    /// on a slow line still goes, one at a time).
    pub(super) fn room(&mut self, now_us: u64, bytes: usize, setpoint: bool) -> bool {
        let out = self.outstanding(now_us);
        if setpoint {
            out < self.budget
        } else {
            out + bytes as f64 <= self.budget / 2.0 || out < 1.0
        }
    }

    /// `bytes` were handed to the tty at `now_us`.
    pub(super) fn wrote(&mut self, now_us: u64, bytes: usize) {
        self.outstanding(now_us);
        self.queued += bytes as f64;
    }

    /// How long until `bytes` more of another kind than a setpoint fit (µs, at least 1 ms).
    pub(super) fn wait_us(&mut self, now_us: u64, bytes: usize) -> u64 {
        let out = self.outstanding(now_us);
        let over = (out + bytes as f64 - self.budget / 2.0).min(out);
        ((over.max(0.0) / self.bytes_per_us) as u64).max(1000)
    }
}

impl LinkTask {
    pub(super) fn new(
        cfg: &LinkConfig,
        address: Address,
        signing: Option<SigningKey>,
        mark_file: Option<std::path::PathBuf>,
    ) -> Self {
        Self {
            address,
            autopilot: cfg.autopilot(),
            ids: (cfg.system_id, cfg.component_id),
            heartbeat: Duration::from_secs_f32(1.0 / cfg.heartbeat_hz),
            reconnect: Duration::from_secs_f32(cfg.reconnect_s),
            signing,
            backlog_us: u64::from(cfg.serial_backlog_ms) * 1000,
            mark_file,
            stall_after: injected_stall(),
        }
    }

    pub(super) async fn run(self, shared: Arc<Shared>) {
        let mut rx = RxState::new(self.autopilot, self.signing.as_ref().map(|k| *k.secret()));
        let mut ever_connected = false;
        let mut failures: u64 = 0;
        let mut keeper = self.mark_file.as_ref().map(|_| {
            let used = shared.lane().enc.signing_last_timestamp().unwrap_or(0);
            super::mark::Keeper::new(used, super::mark::wall_offset_us())
        });
        loop {
            if shared.closed.load(Ordering::SeqCst) {
                return;
            }
            shared.beats.fetch_add(1, Ordering::Relaxed);
            match beating(&shared, self.connect(&shared)).await {
                Ok((conn, backlog, listener)) => {
                    if ever_connected {
                        rx.snapshot_mut().counters.reconnects += 1;
                    }
                    ever_connected = true;
                    failures = 0;
                    tracing::info!(address = %self.address, "MAVLink link up");
                    rx.snapshot_mut().connected = true;
                    // Anything queued while we were down is stale: never send it late.
                    let stale = drain(&shared);
                    rx.snapshot_mut().counters.tx_failed += stale;
                    shared.snapshot.write(rx.snapshot());
                    let end = self
                        .serve(conn, backlog, listener, &mut rx, &shared, keeper.as_mut())
                        .await;
                    // The socket is going: setpoints take the slot again.
                    shared.lane().udp = None;
                    rx.snapshot_mut().connected = false;
                    rx.reset_stream();
                    shared.snapshot.write(rx.snapshot());
                    match end {
                        End::Closed => return,
                        End::Lost(why) => tracing::warn!(
                            address = %self.address,
                            "MAVLink link lost: {why}; reconnecting every {:?}",
                            self.reconnect
                        ),
                    }
                }
                Err(e) => {
                    // Say it once, then every 30 attempts: an absent autopilot is normal
                    // at boot and should not flood the journal.
                    if failures % 30 == 0 {
                        tracing::warn!(address = %self.address, "MAVLink link not available: {e}");
                    }
                    failures += 1;
                }
            }
            let stale = drain(&shared);
            if stale > 0 {
                rx.snapshot_mut().counters.tx_failed += stale;
                shared.snapshot.write(rx.snapshot());
            }
            beating(&shared, async {
                tokio::select! {
                    _ = tokio::time::sleep(self.reconnect) => {}
                    _ = shared.closed_wake.notified() => {}
                }
            })
            .await;
        }
    }

    async fn connect(&self, shared: &Shared) -> std::io::Result<Opened> {
        if let Address::TcpIn(addr) = &self.address {
            // One peer: the listener stays open while it is served, so that a second one is
            // accepted only to be named (logged, counted) and closed at once.
            let listener = TcpListener::bind(addr).await?;
            tracing::info!(address = %self.address, "waiting for a TCP peer");
            let (s, from) = tokio::select! {
                r = listener.accept() => r?,
                _ = shared.closed_wake.notified() => {
                    shared.closed_wake.notify_one();
                    return Err(std::io::Error::other("link closed"));
                }
            };
            tracing::info!(address = %self.address, "TCP peer {from} connected");
            s.set_nodelay(true)?;
            return Ok((Conn::Stream(Box::new(s)), None, Some((listener, from))));
        }
        if let Address::Serial { path, baud } = &self.address {
            use std::os::fd::AsRawFd as _;
            use tokio_serial::SerialPortBuilderExt;
            let port = tokio_serial::new(path.to_string_lossy(), *baud)
                .data_bits(tokio_serial::DataBits::Eight)
                .parity(tokio_serial::Parity::None)
                .stop_bits(tokio_serial::StopBits::One)
                .flow_control(tokio_serial::FlowControl::None)
                .open_native_async()
                .map_err(std::io::Error::other)?;
            let backlog = Backlog::new(*baud, self.backlog_us, Some(port.as_raw_fd()));
            return Ok((Conn::Stream(Box::new(port)), Some(backlog), None));
        }
        Ok((self.connect_conn().await?, None, None))
    }

    async fn connect_conn(&self) -> std::io::Result<Conn> {
        match &self.address {
            // Opened by `connect`, with its backlog.
            Address::Serial { .. } => Err(std::io::Error::other("serial opens in connect")),
            Address::TcpOut(hostport) => {
                let s = tokio::time::timeout(Duration::from_secs(5), TcpStream::connect(hostport))
                    .await
                    .map_err(|_| std::io::Error::other("connect timed out"))??;
                s.set_nodelay(true)?;
                Ok(Conn::Stream(Box::new(s)))
            }
            // Opened by `connect`, with its listener.
            Address::TcpIn(_) => Err(std::io::Error::other("tcpin opens in connect")),
            Address::UdpBcast(bcast) => Ok(Conn::Udp {
                sock: broadcast_socket(bcast.port())?,
                peer: Some(*bcast),
                fixed: true,
                heard: None,
                last_from_peer_us: 0,
            }),
            Address::UdpIn(addr) => Ok(Conn::Udp {
                sock: UdpSocket::bind(addr).await?,
                peer: None,
                fixed: false,
                heard: None,
                last_from_peer_us: 0,
            }),
            // Refused when the config is read (`address::parse`).
            Address::Pty(_) => Err(std::io::Error::other(
                "a pty is the harness's end of a serial link",
            )),
            Address::UdpOut(hostport) => {
                let peer = tokio::net::lookup_host(hostport.as_str())
                    .await?
                    .next()
                    .ok_or_else(|| std::io::Error::other(format!("{hostport}: no address")))?;
                let bind: SocketAddr = if peer.is_ipv4() {
                    "0.0.0.0:0".parse().expect("literal")
                } else {
                    "[::]:0".parse().expect("literal")
                };
                Ok(Conn::Udp {
                    sock: UdpSocket::bind(bind).await?,
                    peer: Some(peer),
                    fixed: true,
                    heard: Some(peer),
                    last_from_peer_us: 0,
                })
            }
        }
    }

    async fn serve(
        &self,
        conn: Conn,
        backlog: Option<Backlog>,
        listener: Option<(TcpListener, SocketAddr)>,
        rx: &mut RxState,
        shared: &Shared,
        mut keeper: Option<&mut super::mark::Keeper>,
    ) -> End {
        let mut session = Session {
            task: self,
            conn,
            backlog,
            listener,
            retry: None,
            last_drop_log: (0, 0),
            sig: if self.signing.is_some() {
                SIGNATURE_LEN
            } else {
                0
            },
        };
        let mut buf = [0u8; READ_BUF];
        open_lane(&session.conn, shared);
        let mut hb = tokio::time::interval(self.heartbeat);
        hb.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut beat = tokio::time::interval(BEAT_EVERY);
        beat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let stall_at = self.stall_after.map(|d| tokio::time::Instant::now() + d);
        loop {
            if stall_at.is_some_and(|t| tokio::time::Instant::now() >= t) {
                tracing::error!("fault injection (XNAVD_FAULT_LINK_STALL_S): the link task hangs");
                std::future::pending::<()>().await;
            }
            shared.beats.fetch_add(1, Ordering::Relaxed);
            if shared.closed.load(Ordering::SeqCst) {
                return End::Closed;
            }
            let step = match session
                .next_event(&mut buf, shared, &mut hb, &mut beat)
                .await
            {
                Ev::Closed => return End::Closed,
                Ev::Intruder(Ok((s, from))) => {
                    session.refuse_second_peer(s, from, rx, shared);
                    Ok(())
                }
                Ev::Intruder(Err(e)) => {
                    tracing::debug!("tcpin accept: {e}");
                    tokio::time::sleep(Duration::from_millis(10)).await;
                    Ok(())
                }
                Ev::Beat => Ok(()),
                Ev::Read(Err(e)) => {
                    if let Conn::Udp { .. } = session.conn {
                        // UDP has no connection to lose; e.g. an ICMP error. Keep going.
                        tracing::debug!("udp receive error: {e}");
                        tokio::time::sleep(Duration::from_millis(10)).await;
                        Ok(())
                    } else {
                        Err(End::Lost(format!("read error: {e}")))
                    }
                }
                Ev::Read(Ok((0, None))) => Err(End::Lost("closed by the other end".into())),
                Ev::Read(Ok((n, src))) => {
                    session.received(&buf[..n], src, rx, shared);
                    Ok(())
                }
                Ev::Heartbeat => session.heartbeat(rx, shared, keeper.as_deref_mut()).await,
                Ev::Write => session.write(rx, shared).await,
            };
            if let Err(end) = step {
                return end;
            }
        }
    }
}

/// What woke the link task.
enum Ev {
    /// Bytes (and on UDP their sender) arrived, or the read failed.
    Read(std::io::Result<(usize, Option<SocketAddr>)>),
    /// Frames or a setpoint to write (or the serial backlog's retry time came).
    Write,
    /// Time for our HEARTBEAT.
    Heartbeat,
    /// Time to show the watchdog we are alive.
    Beat,
    /// Every handle was dropped.
    Closed,
    /// `tcpin`: a second peer connected.
    Intruder(std::io::Result<(TcpStream, SocketAddr)>),
}

/// One connection while it is served, with what its handlers share.
struct Session<'a> {
    task: &'a LinkTask,
    conn: Conn,
    backlog: Option<Backlog>,
    /// `tcpin`: the listener (kept open to name and refuse a second peer), the served peer.
    listener: Option<(TcpListener, SocketAddr)>,
    /// Serial: when frames wait for the backlog to drain, when to try again.
    retry: Option<tokio::time::Instant>,
    /// When the signing drops were last logged, and their count then.
    last_drop_log: (u64, u64),
    /// Bytes a signature adds to each frame (0 without signing).
    sig: usize,
}

impl Session<'_> {
    /// Wait for the next thing to do.
    async fn next_event(
        &mut self,
        buf: &mut [u8],
        shared: &Shared,
        hb: &mut tokio::time::Interval,
        beat: &mut tokio::time::Interval,
    ) -> Ev {
        let retry_at = self.retry.unwrap_or_else(tokio::time::Instant::now);
        let retrying = self.retry.is_some();
        let listener = self.listener.as_ref();
        match &mut self.conn {
            Conn::Stream(s) => tokio::select! {
                r = s.read(buf) => Ev::Read(r.map(|n| (n, None))),
                r = async { listener.expect("guarded").0.accept().await }, if listener.is_some() => Ev::Intruder(r),
                _ = shared.wake.notified() => Ev::Write,
                _ = tokio::time::sleep_until(retry_at), if retrying => Ev::Write,
                _ = hb.tick() => Ev::Heartbeat,
                _ = beat.tick() => Ev::Beat,
                _ = shared.closed_wake.notified() => Ev::Closed,
            },
            Conn::Udp { sock, .. } => tokio::select! {
                r = sock.recv_from(buf) => Ev::Read(r.map(|(n, a)| (n, Some(a)))),
                _ = shared.wake.notified() => Ev::Write,
                _ = hb.tick() => Ev::Heartbeat,
                _ = beat.tick() => Ev::Beat,
                _ = shared.closed_wake.notified() => Ev::Closed,
            },
        }
    }

    /// `tcpin`: one peer owns the link; a second is named, counted and closed at once.
    fn refuse_second_peer(
        &self,
        s: TcpStream,
        from: SocketAddr,
        rx: &mut RxState,
        shared: &Shared,
    ) {
        drop(s);
        let c = &mut rx.snapshot_mut().counters;
        c.tcp_peers_refused += 1;
        let served = self.listener.as_ref().map(|(_, p)| *p);
        tracing::warn!(
            address = %self.task.address,
            "refused a second TCP peer {from} ({} so far): the link is {}'s",
            c.tcp_peers_refused,
            served.map_or_else(|| "?".to_string(), |p| p.to_string())
        );
        shared.snapshot.write(rx.snapshot());
    }

    /// Frames from the autopilot (UDP: from `src`, dropped whole unless it is the pinned
    /// endpoint), into the vehicle state.
    fn received(
        &mut self,
        data: &[u8],
        src: Option<SocketAddr>,
        rx: &mut RxState,
        shared: &Shared,
    ) {
        if matches!(self.task.address, Address::UdpBcast(_))
            && frame_source(data) == Some(self.task.ids)
        {
            // Our own broadcast, looped back by the host: not the autopilot.
            return;
        }
        let now = mono_us();
        // UDP: only the pinned endpoint is heard. Anyone else's datagram is
        // dropped whole before it is parsed, signed or not: a forged HEARTBEAT
        // from another port must neither move our replies nor reach the state.
        if let (
            Some(src),
            Conn::Udp {
                heard: Some(p),
                last_from_peer_us,
                ..
            },
        ) = (src, &mut self.conn)
        {
            // udpout listens to its configured peer only; a pin made at first
            // contact may move after a long silence, and only with signing on
            // (then only a correctly signed frame can take the pin). Without
            // signing anyone could take it: it stays until xnavd is restarted.
            let configured = matches!(self.task.address, Address::UdpOut(_));
            let silent = now.saturating_sub(*last_from_peer_us) >= REPIN_AFTER_US;
            let may_move = silent && self.task.signing.is_some();
            if src != *p && (configured || !may_move) {
                let c = &mut rx.snapshot_mut().counters;
                c.drop_other_endpoint += 1;
                if c.drop_other_endpoint.is_power_of_two() {
                    tracing::warn!(
                        "dropped {} datagrams from {src}: the autopilot is pinned at {p}",
                        c.drop_other_endpoint
                    );
                }
                shared.snapshot.write(rx.snapshot());
                return;
            }
        }
        let accepted = rx.feed(data, now);
        let mut peer_moved = false;
        if let Some(src) = src {
            // Datagrams carry whole frames: never join two.
            rx.reset_stream();
            if let Conn::Udp {
                peer,
                fixed,
                heard,
                last_from_peer_us,
                ..
            } = &mut self.conn
            {
                if accepted > 0 {
                    if *heard != Some(src) {
                        match heard {
                            None => tracing::info!("autopilot at {src}: pinned"),
                            Some(old) => tracing::warn!(
                                "autopilot moved from {old} to {src} after {} s of silence: pinned there",
                                REPIN_AFTER_US / 1_000_000
                            ),
                        }
                        *heard = Some(src);
                    }
                    if !*fixed && *peer != Some(src) {
                        *peer = Some(src);
                        peer_moved = true;
                    }
                    *last_from_peer_us = now;
                }
            }
        }
        if peer_moved {
            open_lane(&self.conn, shared);
        }
        if rx.take_new_statustext() {
            if let Some(t) = rx.snapshot().statustext {
                tracing::info!(severity = t.severity, "autopilot: {}", t.as_str());
            }
        }
        let c = rx.snapshot().counters;
        let drops = c.drop_unsigned + c.drop_bad_signature + c.drop_replayed;
        if drops != self.last_drop_log.1
            && now.saturating_sub(self.last_drop_log.0) > DROP_LOG_EVERY_US
        {
            tracing::warn!(
                unsigned = c.drop_unsigned,
                bad_signature = c.drop_bad_signature,
                replayed = c.drop_replayed,
                "dropping frames that fail MAVLink 2 signing"
            );
            self.last_drop_log = (now, drops);
        }
        shared.snapshot.write(rx.snapshot());
    }

    /// Our HEARTBEAT (its `system_status` the daemon's state), and the signing mark kept.
    async fn heartbeat(
        &mut self,
        rx: &mut RxState,
        shared: &Shared,
        keeper: Option<&mut super::mark::Keeper>,
    ) -> Result<(), End> {
        let status = match shared.system_status.load(Ordering::Relaxed) {
            3 => MavState::MAV_STATE_STANDBY,
            5 => MavState::MAV_STATE_CRITICAL,
            6 => MavState::MAV_STATE_EMERGENCY,
            _ => MavState::MAV_STATE_ACTIVE,
        };
        let bl = &mut self.backlog;
        let hb = |enc: &mut Encoder, f: &mut OutFrame| {
            enc.heartbeat(status, f);
            if let Some(b) = bl.as_mut() {
                b.wrote(mono_us(), f.as_bytes().len());
            }
            Stamp::Send
        };
        if let Err(why) = write_stamped(&mut self.conn, rx, shared, hb).await {
            return Err(End::Lost(why));
        }
        shared.snapshot.write(rx.snapshot());
        if let (Some(k), Some(file)) = (keeper, &self.task.mark_file) {
            self.task.keep_mark(k, file, shared);
        }
        Ok(())
    }

    /// The setpoint first (fresh only: latest wins, old ones go), then the queued frames,
    /// within the serial backlog's bound.
    async fn write(&mut self, rx: &mut RxState, shared: &Shared) -> Result<(), End> {
        self.retry = None;
        let mut held = false;
        // The setpoint first, if it is still fresh: latest wins, old ones go; it
        // is encoded here, as it leaves.
        // Taken under the lane's lock, so one the loop sends itself meanwhile
        // (newer) never goes out before it. On serial it waits in the slot
        // while the self.backlog is at its bound (and expires there).
        let bl = &mut self.backlog;
        let setpoint = |enc: &mut Encoder, f: &mut OutFrame| {
            if let Some(b) = bl.as_mut() {
                if !b.room(mono_us(), 0, true) {
                    held = shared.has_setpoint();
                    return Stamp::Skip;
                }
            }
            let Some((sp, t)) = shared.take_setpoint() else {
                return Stamp::Skip;
            };
            let age = mono_us().saturating_sub(t);
            if age > shared.setpoint_max_age_us.load(Ordering::Relaxed) {
                let n = shared.setpoints_expired.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_power_of_two() {
                    tracing::warn!(
                        "{n} setpoints dropped: older than one tick when the link could take them ({age} us)"
                    );
                }
                return Stamp::Skip;
            }
            enc.setpoint(&sp, f);
            if let Some(b) = bl.as_mut() {
                b.wrote(mono_us(), f.as_bytes().len());
            }
            Stamp::Send
        };
        if let Err(why) = write_stamped(&mut self.conn, rx, shared, setpoint).await {
            return Err(End::Lost(why));
        }
        loop {
            let mut wait = None;
            let bl = &mut self.backlog;
            let queued = |enc: &mut Encoder, f: &mut OutFrame| {
                let next = pop_fresh(shared, |q| {
                    let Some(b) = bl.as_mut() else {
                        return true;
                    };
                    let now = mono_us();
                    let bytes = q.as_bytes().len() + self.sig;
                    if b.room(now, bytes, false) {
                        true
                    } else {
                        wait = Some(b.wait_us(now, bytes));
                        false
                    }
                });
                match next {
                    None => Stamp::Skip,
                    Some(q) => {
                        *f = q;
                        if enc.finalize(f) {
                            if let Some(b) = bl.as_mut() {
                                b.wrote(mono_us(), f.as_bytes().len());
                            }
                            Stamp::Send
                        } else {
                            Stamp::Failed
                        }
                    }
                }
            };
            let r = write_stamped(&mut self.conn, rx, shared, queued).await;
            if let Some(us) = wait {
                shared.tx_deferred.fetch_add(1, Ordering::Relaxed);
                self.retry = Some(tokio::time::Instant::now() + Duration::from_micros(us));
            }
            match r {
                Ok(Stamp::Skip) => break,
                Ok(_) => {}
                Err(why) => return Err(End::Lost(why)),
            }
        }
        if held {
            shared.tx_deferred.fetch_add(1, Ordering::Relaxed);
            // Try again once a setpoint's worth has drained.
            let at = tokio::time::Instant::now() + Duration::from_millis(2);
            self.retry = Some(self.retry.map_or(at, |r| r.min(at)));
        }
        shared.snapshot.write(rx.snapshot());
        Ok(())
    }
}

impl LinkTask {
    /// Once a heartbeat: renew the stored signing mark if due, and log a wall-clock step.
    fn keep_mark(&self, k: &mut super::mark::Keeper, file: &std::path::Path, shared: &Shared) {
        if let Some(step) = k.clock_step(super::mark::wall_offset_us()) {
            tracing::warn!(
                "the wall clock jumped {} by {:.3} s: signing timestamps stay monotonic (they never go back), but check NTP/RTC",
                if step < 0 { "back" } else { "forward" },
                step.unsigned_abs() as f64 / 1e6
            );
        }
        let used = shared.lane().enc.signing_last_timestamp().unwrap_or(0);
        if let Some(m) = k.due(used) {
            let r = super::mark::write(file, m);
            k.stored(m, r, file);
        }
    }
}

/// Run `fut`, beating every [`BEAT_EVERY`] meanwhile: the task is alive while it waits to
/// connect or reconnect (an unplugged autopilot is no reason for the watchdog to restart us).
async fn beating<T>(shared: &Shared, fut: impl std::future::Future<Output = T>) -> T {
    tokio::pin!(fut);
    let mut beat = tokio::time::interval(BEAT_EVERY);
    loop {
        tokio::select! {
            r = &mut fut => return r,
            _ = beat.tick() => {
                shared.beats.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// `udpbcast`: the shared broadcast socket, non-blocking for tokio.
fn broadcast_socket(port: u16) -> std::io::Result<UdpSocket> {
    let s = xnav_proto::net::broadcast_socket(port)?;
    s.set_nonblocking(true)?;
    UdpSocket::from_std(s)
}

fn pop(shared: &Shared) -> Option<OutFrame> {
    let mut q = shared
        .queue
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    q.pop_front().map(|(f, _)| f)
}

/// The oldest queued frame still within its age limit (older ones are dropped and
/// counted on the way), if `fits` lets it go now; otherwise it stays queued.
fn pop_fresh(shared: &Shared, fits: impl FnOnce(&OutFrame) -> bool) -> Option<OutFrame> {
    let mut q = shared
        .queue
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    expire(&mut q, mono_us(), shared);
    let (front, _) = q.front()?;
    if !fits(front) {
        return None;
    }
    q.pop_front().map(|(f, _)| f)
}

/// Throw away everything queued (the setpoint slot too); returns how many frames.
fn drain(shared: &Shared) -> u64 {
    let mut n = u64::from(shared.take_setpoint().is_some());
    while pop(shared).is_some() {
        n += 1;
    }
    n
}

/// What a stamping step made of its frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Stamp {
    /// Stamped: write it.
    Send,
    /// Nothing to write (no setpoint waiting, an expired one, an empty queue).
    Skip,
    /// Not a frame the encoder can stamp: counted as failed.
    Failed,
}

/// While a UDP link knows its peer, give the lane a handle on the socket (a duplicate of
/// its descriptor, non-blocking like the original) so setpoints leave from the loop's
/// thread; without one they take the slot, as on a stream.
fn open_lane(conn: &Conn, shared: &Shared) {
    let Conn::Udp {
        sock,
        peer: Some(peer),
        ..
    } = conn
    else {
        return;
    };
    use std::os::fd::AsFd as _;
    match sock.as_fd().try_clone_to_owned() {
        Ok(fd) => shared.lane().udp = Some((std::net::UdpSocket::from(fd), *peer)),
        Err(e) => tracing::debug!(
            "udp socket not shared with the loop ({e}): setpoints go through the link task"
        ),
    }
}

/// Stamp one frame with the lane's encoder (`make` fills and stamps it, or says there is
/// nothing to write) and write it. On UDP the stamp and the send happen under the lane's
/// lock, so the wire order is the stamp order, setpoints the loop sends itself included; a
/// full socket releases the lock, waits, and stamps the same frame again. On a stream the
/// task is the only writer: the lock covers only the stamp. `Err`: the connection is gone.
async fn write_stamped(
    conn: &mut Conn,
    rx: &mut RxState,
    shared: &Shared,
    mut make: impl FnMut(&mut Encoder, &mut OutFrame) -> Stamp,
) -> Result<Stamp, String> {
    let mut f = OutFrame::new();
    let (sock, peer) = match conn {
        Conn::Udp { sock, peer, .. } => (sock, peer),
        Conn::Stream(st) => {
            let made = make(&mut shared.lane().enc, &mut f);
            return match made {
                Stamp::Send => write_frame(st, &f, rx).await.map(|()| Stamp::Send),
                Stamp::Failed => {
                    rx.snapshot_mut().counters.tx_failed += 1;
                    Ok(Stamp::Failed)
                }
                Stamp::Skip => Ok(Stamp::Skip),
            };
        }
    };
    let mut made = false;
    loop {
        {
            let mut lane = shared.lane();
            let lane = &mut *lane;
            if !made {
                match make(&mut lane.enc, &mut f) {
                    Stamp::Send => made = true,
                    Stamp::Failed => {
                        rx.snapshot_mut().counters.tx_failed += 1;
                        return Ok(Stamp::Failed);
                    }
                    Stamp::Skip => return Ok(Stamp::Skip),
                }
            } else if !lane.enc.finalize(&mut f) {
                rx.snapshot_mut().counters.tx_failed += 1;
                return Ok(Stamp::Failed);
            }
            let c = &mut rx.snapshot_mut().counters;
            // udpin before the autopilot has spoken: nowhere to send yet.
            let Some(p) = *peer else {
                c.tx_failed += 1;
                return Ok(Stamp::Send);
            };
            match sock.try_send_to(f.as_bytes(), p) {
                Ok(_) => {
                    c.tx_frames += 1;
                    return Ok(Stamp::Send);
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                Err(e) => {
                    tracing::debug!("udp send to {p}: {e}");
                    c.tx_failed += 1;
                    return Ok(Stamp::Send);
                }
            }
        }
        let _ = sock.writable().await;
    }
}

/// Write one frame to a stream; `Err` means the connection is gone. Counts into `rx`'s
/// snapshot.
async fn write_frame(
    s: &mut Box<dyn Stream>,
    f: &OutFrame,
    rx: &mut RxState,
) -> Result<(), String> {
    let c = &mut rx.snapshot_mut().counters;
    match tokio::time::timeout(WRITE_TIMEOUT, s.write_all(f.as_bytes())).await {
        Ok(Ok(())) => {
            c.tx_frames += 1;
            Ok(())
        }
        Ok(Err(e)) => {
            c.tx_failed += 1;
            Err(format!("write error: {e}"))
        }
        Err(_) => {
            c.tx_failed += 1;
            Err(format!("write stuck for {WRITE_TIMEOUT:?}"))
        }
    }
}
