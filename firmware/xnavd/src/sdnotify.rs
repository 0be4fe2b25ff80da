//! systemd readiness and watchdog (`Type=notify`, `WatchdogSec=` in `deploy/xnavd.service`).
//!
//! Why: systemd should call the daemon "started" only once the model is loaded and the loop
//! runs, and should kill and restart it when the *control loop* stalls — not merely when the
//! process is gone. A stalled loop sends no setpoints, so the autopilot's own offboard-loss
//! failsafe is already in charge; the restart brings the daemon back to its handshake.
//!
//! How, without breaking the loop's rules (no allocation, no system call, no lock per tick):
//! the loop only bumps an atomic counter ([`LoopHeartbeat::beat`]). A small feeder thread
//! ([`spawn_watchdog_feeder`]) wakes four times per watchdog interval and sends `WATCHDOG=1`
//! only if the counter moved since its last look. If the loop stops ticking, the pings stop and
//! systemd's watchdog fires after `WatchdogSec`.
//!
//! Outside systemd (`NOTIFY_SOCKET` unset: a terminal, the HIL tests) every call is a no-op.
//! The protocol is the one of `sd_notify(3)`: newline-separated `KEY=VALUE` lines in one
//! datagram to the unix socket named by `NOTIFY_SOCKET` (a path, or `@name` for the abstract
//! namespace); the watchdog is on when `WATCHDOG_USEC` is set and `WATCHDOG_PID` is unset or
//! this process. The socket is connected once at start-up, so a ping is one non-blocking
//! `send`.

use std::ffi::OsStr;
use std::io;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::net::UnixDatagram;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// Shortest ping period the feeder uses, whatever `WATCHDOG_USEC` says: a silly small
/// `WatchdogSec=` must not turn the feeder into a busy loop.
const MIN_FEED_PERIOD: Duration = Duration::from_millis(10);

pub use xnav_logic::ports::LoopHeartbeat;

/// A connection to systemd's notification socket, or nothing when not run by systemd.
#[derive(Debug)]
pub struct Notifier {
    socket: Option<UnixDatagram>,
    watchdog: Option<Duration>,
}

impl Notifier {
    /// Read `NOTIFY_SOCKET`, `WATCHDOG_USEC` and `WATCHDOG_PID` from the environment.
    ///
    /// Without `NOTIFY_SOCKET` the notifier is inactive and every call is a no-op. An error
    /// means the variable is set but its socket cannot be reached, which under systemd would
    /// end in a start time-out: better said at once.
    pub fn from_env() -> io::Result<Self> {
        let watchdog = parse_watchdog(
            std::env::var("WATCHDOG_USEC").ok().as_deref(),
            std::env::var("WATCHDOG_PID").ok().as_deref(),
            std::process::id(),
        );
        match std::env::var_os("NOTIFY_SOCKET") {
            Some(addr) if !addr.is_empty() => Self::connect(&addr, watchdog),
            _ => Ok(Self::inactive()),
        }
    }

    /// Connect to a notification socket given as `NOTIFY_SOCKET` would give it.
    ///
    /// `watchdog` is the interval within which systemd wants a `WATCHDOG=1` (`None`: off).
    pub fn connect(addr: &OsStr, watchdog: Option<Duration>) -> io::Result<Self> {
        let socket = UnixDatagram::unbound()?;
        let bytes = addr.as_bytes();
        if let Some(name) = bytes.strip_prefix(b"@") {
            connect_abstract(&socket, name)?;
        } else {
            socket.connect(addr).map_err(|e| {
                io::Error::new(
                    e.kind(),
                    format!("NOTIFY_SOCKET {}: {e}", addr.to_string_lossy()),
                )
            })?;
        }
        // Never block the caller on a busy service manager: a full queue is an error to log.
        socket.set_nonblocking(true)?;
        Ok(Self {
            socket: Some(socket),
            watchdog,
        })
    }

    /// A notifier that sends nothing (not run by systemd).
    pub fn inactive() -> Self {
        Self {
            socket: None,
            watchdog: None,
        }
    }

    /// Whether a service manager listens.
    pub fn is_active(&self) -> bool {
        self.socket.is_some()
    }

    /// The watchdog interval systemd asked for, if any (`WatchdogSec=`).
    pub fn watchdog_interval(&self) -> Option<Duration> {
        self.socket.as_ref().and(self.watchdog)
    }

    /// Start-up is complete: model loaded, loop running. `status` is what
    /// `systemctl status xnavd` shows.
    pub fn ready(&self, status: &str) -> io::Result<()> {
        self.send_with_status("READY=1\n", status)
    }

    /// Update the one-line status shown by `systemctl status xnavd`.
    pub fn status(&self, status: &str) -> io::Result<()> {
        self.send_with_status("", status)
    }

    /// The daemon is shutting down on purpose (not a failure).
    pub fn stopping(&self) -> io::Result<()> {
        self.send(b"STOPPING=1\n")
    }

    /// One watchdog ping. Normally sent by [`spawn_watchdog_feeder`], not called directly.
    pub fn watchdog_ping(&self) -> io::Result<()> {
        self.send(b"WATCHDOG=1\n")
    }

    fn send_with_status(&self, prefix: &str, status: &str) -> io::Result<()> {
        if self.socket.is_none() {
            return Ok(());
        }
        // One line: a newline in the status would start a new (bogus) KEY=VALUE assignment.
        let line: String = status
            .chars()
            .map(|c| if c.is_control() { ' ' } else { c })
            .collect();
        self.send(format!("{prefix}STATUS={line}\n").as_bytes())
    }

    fn send(&self, msg: &[u8]) -> io::Result<()> {
        let Some(socket) = &self.socket else {
            return Ok(());
        };
        let n = socket.send(msg)?;
        if n == msg.len() {
            Ok(())
        } else {
            Err(io::Error::new(
                io::ErrorKind::WriteZero,
                "short write to NOTIFY_SOCKET",
            ))
        }
    }
}

#[cfg(any(target_os = "linux", target_os = "android"))]
fn connect_abstract(socket: &UnixDatagram, name: &[u8]) -> io::Result<()> {
    #[cfg(target_os = "android")]
    use std::os::android::net::SocketAddrExt;
    #[cfg(target_os = "linux")]
    use std::os::linux::net::SocketAddrExt;
    let addr = std::os::unix::net::SocketAddr::from_abstract_name(name)?;
    socket.connect_addr(&addr)
}

#[cfg(not(any(target_os = "linux", target_os = "android")))]
fn connect_abstract(_socket: &UnixDatagram, name: &[u8]) -> io::Result<()> {
    Err(io::Error::new(
        io::ErrorKind::Unsupported,
        format!(
            "abstract NOTIFY_SOCKET @{} needs Linux",
            String::from_utf8_lossy(name)
        ),
    ))
}

/// The watchdog interval from `WATCHDOG_USEC` / `WATCHDOG_PID`, as `sd_watchdog_enabled(3)`
/// reads them: on only when the microseconds parse and are not zero, and the pid (if given)
/// is ours — a child started by the daemon must not feed its parent's watchdog.
pub fn parse_watchdog(usec: Option<&str>, pid: Option<&str>, own_pid: u32) -> Option<Duration> {
    let usec: u64 = usec?.trim().parse().ok().filter(|&u| u > 0)?;
    if let Some(pid) = pid {
        if pid.trim().parse::<u32>().ok()? != own_pid {
            return None;
        }
    }
    Some(Duration::from_micros(usec))
}

/// The thread that turns loop heartbeats into `WATCHDOG=1` pings. Stops on drop.
#[derive(Debug)]
pub struct WatchdogFeeder {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    period: Duration,
}

impl WatchdogFeeder {
    /// How often the feeder looks at the heartbeat (a quarter of the watchdog interval).
    pub fn period(&self) -> Duration {
        self.period
    }
}

impl Drop for WatchdogFeeder {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.thread().unpark();
            let _ = t.join();
        }
    }
}

/// A counter another thread or task bumps while it is alive (the MAVLink link task's beats).
pub type BeatProbe = Box<dyn Fn() -> u64 + Send>;

/// The shortest time a [`BeatProbe`] may stand still and still count as alive: three beats
/// of the link task (it beats every 250 ms, connected or not).
pub const PROBE_GRACE_MIN: Duration = Duration::from_millis(750);

/// Start feeding systemd's watchdog from `heartbeat` and `link`, if systemd asked for a
/// watchdog.
///
/// Returns `Ok(None)` when there is no watchdog (not under systemd, or no `WatchdogSec=`).
/// Every quarter interval the thread sends `WATCHDOG=1` if, and only if, the loop's heartbeat
/// moved since the last look *and* `link` (the link task's beat counter) moved within the
/// last half interval (at least [`PROBE_GRACE_MIN`]): a loop that ticks on while the task
/// that carries its setpoints is dead or stuck is no service, and systemd restarts it. Two
/// missed looks still leave half an interval of margin; a stalled loop is caught within one
/// interval. A failed send is logged, not fatal: systemd then restarts us, which is the point.
pub fn spawn_watchdog_feeder(
    notifier: Arc<Notifier>,
    heartbeat: Arc<LoopHeartbeat>,
    link: BeatProbe,
) -> io::Result<Option<WatchdogFeeder>> {
    let Some(interval) = notifier.watchdog_interval() else {
        return Ok(None);
    };
    let period = (interval / 4).max(MIN_FEED_PERIOD);
    let stop = Arc::new(AtomicBool::new(false));
    let stop_thread = stop.clone();
    let thread = std::thread::Builder::new()
        .name("xnavd-watchdog".into())
        .spawn(move || {
            let mut seen = heartbeat.ticks();
            let grace = (interval / 2).max(PROBE_GRACE_MIN);
            let mut link_seen = link();
            let mut link_moved = std::time::Instant::now();
            let mut link_said = false;
            let mut warned = false;
            while !stop_thread.load(Ordering::Relaxed) {
                std::thread::park_timeout(period);
                if stop_thread.load(Ordering::Relaxed) {
                    break;
                }
                let l = link();
                if l != link_seen {
                    link_seen = l;
                    link_moved = std::time::Instant::now();
                    if link_said {
                        tracing::info!("MAVLink link task beating again: feeding the watchdog");
                        link_said = false;
                    }
                }
                let now = heartbeat.ticks();
                if now == seen {
                    continue; // the loop did not tick: let the watchdog run down
                }
                seen = now;
                if link_moved.elapsed() > grace {
                    // The link task is dead or stuck: let the watchdog run down.
                    if !link_said {
                        tracing::error!(
                            "MAVLink link task silent for {:?}: no longer feeding the systemd watchdog (a restart follows)",
                            link_moved.elapsed()
                        );
                        link_said = true;
                    }
                    continue;
                }
                match notifier.watchdog_ping() {
                    Ok(()) => warned = false,
                    Err(e) if !warned => {
                        warned = true;
                        tracing::warn!("systemd watchdog ping failed: {e}");
                    }
                    Err(_) => {}
                }
            }
        })?;
    Ok(Some(WatchdogFeeder {
        stop,
        thread: Some(thread),
        period,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicU64;
    use std::time::Instant;

    /// A bound socket in a fresh directory, removed on drop (no tempfile dependency needed).
    struct Listener {
        dir: std::path::PathBuf,
    }
    impl Drop for Listener {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }

    fn listener() -> (Listener, std::path::PathBuf, UnixDatagram) {
        static N: AtomicU64 = AtomicU64::new(0);
        let dir = std::env::temp_dir().join(format!(
            "xnavd-sdnotify-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify");
        let sock = UnixDatagram::bind(&path).unwrap();
        sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        (Listener { dir }, path, sock)
    }

    fn recv(sock: &UnixDatagram) -> String {
        let mut buf = [0u8; 512];
        let n = sock.recv(&mut buf).unwrap();
        String::from_utf8(buf[..n].to_vec()).unwrap()
    }

    #[test]
    fn watchdog_env_is_read_like_sd_watchdog_enabled() {
        assert_eq!(
            parse_watchdog(Some("2000000"), None, 7),
            Some(Duration::from_secs(2))
        );
        assert_eq!(
            parse_watchdog(Some("2000000"), Some("7"), 7),
            Some(Duration::from_secs(2))
        );
        assert_eq!(parse_watchdog(Some("2000000"), Some("8"), 7), None);
        assert_eq!(parse_watchdog(Some("0"), None, 7), None);
        assert_eq!(parse_watchdog(Some("two"), None, 7), None);
        assert_eq!(parse_watchdog(Some("2000000"), Some("x"), 7), None);
        assert_eq!(parse_watchdog(None, Some("7"), 7), None);
    }

    #[test]
    fn inactive_notifier_is_a_no_op() {
        let n = Notifier::inactive();
        assert!(!n.is_active());
        assert_eq!(n.watchdog_interval(), None);
        n.ready("x").unwrap();
        n.status("x").unwrap();
        n.stopping().unwrap();
        n.watchdog_ping().unwrap();
        let hb = Arc::new(LoopHeartbeat::new());
        assert!(spawn_watchdog_feeder(Arc::new(n), hb, Box::new(|| 0))
            .unwrap()
            .is_none());
    }

    #[test]
    fn ready_status_and_stopping_reach_the_socket_as_sd_notify_lines() {
        let (_dir, path, sock) = listener();
        let n = Notifier::connect(path.as_os_str(), None).unwrap();
        assert!(n.is_active());
        n.ready("flying\nREADY=0 injected").unwrap();
        assert_eq!(recv(&sock), "READY=1\nSTATUS=flying READY=0 injected\n");
        n.status("holding: depth stale").unwrap();
        assert_eq!(recv(&sock), "STATUS=holding: depth stale\n");
        n.stopping().unwrap();
        assert_eq!(recv(&sock), "STOPPING=1\n");
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn abstract_socket_names_are_understood() {
        let name = format!("xnavd-test-{}", std::process::id());
        let addr = {
            use std::os::linux::net::SocketAddrExt;
            std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()).unwrap()
        };
        let sock = UnixDatagram::bind_addr(&addr).unwrap();
        sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let n = Notifier::connect(OsStr::new(&format!("@{name}")), None).unwrap();
        n.watchdog_ping().unwrap();
        assert_eq!(recv(&sock), "WATCHDOG=1\n");
    }

    #[test]
    fn unreachable_socket_is_an_error_that_names_it() {
        let err = Notifier::connect(OsStr::new("/nonexistent/xnav/notify"), None).unwrap_err();
        assert!(
            err.to_string().contains("/nonexistent/xnav/notify"),
            "{err}"
        );
    }

    #[test]
    fn feeder_pings_while_the_loop_and_the_link_task_beat_and_stops_when_either_stalls() {
        let (_dir, path, sock) = listener();
        let interval = Duration::from_millis(200);
        let n = Arc::new(Notifier::connect(path.as_os_str(), Some(interval)).unwrap());
        let hb = Arc::new(LoopHeartbeat::new());
        let link = Arc::new(AtomicU64::new(0));
        let probe = {
            let link = link.clone();
            Box::new(move || link.load(Ordering::Relaxed))
        };
        let feeder = spawn_watchdog_feeder(n, hb.clone(), probe)
            .unwrap()
            .unwrap();
        assert_eq!(feeder.period(), Duration::from_millis(50));

        // No tick yet: no ping within two intervals.
        sock.set_read_timeout(Some(2 * interval)).unwrap();
        let mut buf = [0u8; 64];
        assert!(
            sock.recv(&mut buf).is_err(),
            "pinged before the loop ticked"
        );

        // The loop ticks at ~100 Hz: pings arrive, each WATCHDOG=1 (at least 4; on a loaded
        // machine allow up to 10 s for them).
        let start = Instant::now();
        let mut pings = 0;
        sock.set_nonblocking(true).unwrap();
        while pings < 4 && start.elapsed() < Duration::from_secs(10) {
            hb.beat();
            link.fetch_add(1, Ordering::Relaxed);
            std::thread::sleep(Duration::from_millis(10));
            while let Ok(n) = sock.recv(&mut buf) {
                assert_eq!(&buf[..n], b"WATCHDOG=1\n");
                pings += 1;
            }
        }
        assert!(pings >= 4, "only {pings} pings in 10 s at a 50 ms period");

        // The loop stalls. At most one ping can still come (the feeder's first look after the
        // last beat); wait for a quiet second, then: silence for two whole intervals.
        sock.set_nonblocking(false).unwrap();
        sock.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
        let mut late = 0;
        while sock.recv(&mut buf).is_ok() {
            late += 1;
        }
        assert!(late <= 1, "{late} pings after the loop stalled");
        sock.set_read_timeout(Some(2 * interval)).unwrap();
        assert!(sock.recv(&mut buf).is_err(), "pinged for a stalled loop");

        // The loop ticks again but the link task is dead: pings stop within the grace
        // (750 ms here), and none come for two intervals after it, the loop beating on.
        let t = Instant::now();
        sock.set_nonblocking(true).unwrap();
        let mut last_ping = None;
        while t.elapsed() < PROBE_GRACE_MIN + Duration::from_millis(800) {
            hb.beat();
            std::thread::sleep(Duration::from_millis(10));
            while sock.recv(&mut buf).is_ok() {
                last_ping = Some(t.elapsed());
            }
        }
        let quiet_from = PROBE_GRACE_MIN + Duration::from_millis(100);
        assert!(
            last_ping.is_none_or(|p| p < quiet_from),
            "pinged {last_ping:?} after the link task stopped (grace {PROBE_GRACE_MIN:?})"
        );
        // The link task beats again: pings come back.
        let t = Instant::now();
        let mut back = 0;
        while back < 2 && t.elapsed() < Duration::from_secs(10) {
            hb.beat();
            link.fetch_add(1, Ordering::Relaxed);
            std::thread::sleep(Duration::from_millis(10));
            while sock.recv(&mut buf).is_ok() {
                back += 1;
            }
        }
        assert!(back >= 2, "no pings after the link task came back");

        // Dropping the feeder joins its thread promptly (it is parked, not sleeping blind).
        let t = Instant::now();
        drop(feeder);
        assert!(t.elapsed() < Duration::from_secs(1));
    }
}
