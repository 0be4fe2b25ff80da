//! systemd's watchdog, played by `sim-harness fly` (`[xnavd] watchdog_s`): the daemon's
//! `WATCHDOG=1` pings arrive on a notification socket in the run directory, and a daemon
//! that stops pinging is killed and started again, as `WatchdogSec=` and `Restart=` of
//! `deploy/xnavd.service` do on the vehicle. Without it, a HIL flight could not show that a
//! hung link task ends in a restart.

use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

/// The service manager's end of `NOTIFY_SOCKET`, and the watchdog's clock.
pub(super) struct Watchdog {
    socket: UnixDatagram,
    path: PathBuf,
    interval: Duration,
    /// The last `WATCHDOG=1` or `READY=1` of the current start (`None`: not armed yet).
    last_ping: Option<Instant>,
    pings: u64,
}

/// What one look at the socket found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum WatchdogState {
    /// Not armed yet (no ping since the start), or pinged within the interval.
    Fed,
    /// Armed and silent for longer than the interval: kill and restart.
    Expired,
}

impl Watchdog {
    /// Bind the notification socket at `path` (an old socket file there is replaced).
    pub(super) fn bind(path: &Path, interval: Duration) -> Result<Self> {
        let _ = std::fs::remove_file(path);
        let socket = UnixDatagram::bind(path)
            .with_context(|| format!("bind the notification socket {}", path.display()))?;
        socket.set_nonblocking(true)?;
        Ok(Self {
            socket,
            path: path.to_path_buf(),
            interval,
            last_ping: None,
            pings: 0,
        })
    }

    /// The environment systemd gives a `Type=notify` service with `WatchdogSec=`.
    pub(super) fn env(&self) -> [(&'static str, String); 2] {
        [
            ("NOTIFY_SOCKET", self.path.display().to_string()),
            ("WATCHDOG_USEC", self.interval.as_micros().to_string()),
        ]
    }

    /// A new start: disarmed until it pings.
    pub(super) fn restarted(&mut self) {
        self.drain(Instant::now());
        self.last_ping = None;
    }

    /// `WATCHDOG=1` pings received over every start.
    pub(super) fn pings(&self) -> u64 {
        self.pings
    }

    /// Read what arrived, then judge.
    pub(super) fn poll(&mut self, now: Instant) -> WatchdogState {
        self.drain(now);
        match self.last_ping {
            Some(t) if now.duration_since(t) > self.interval => WatchdogState::Expired,
            _ => WatchdogState::Fed,
        }
    }

    /// The silence so far (zero when not armed).
    pub(super) fn silent_for(&self, now: Instant) -> Duration {
        self.last_ping
            .map_or(Duration::ZERO, |t| now.duration_since(t))
    }

    fn drain(&mut self, now: Instant) {
        let mut buf = [0u8; 4096];
        while let Ok(n) = self.socket.recv(&mut buf) {
            for line in buf[..n].split(|&b| b == b'\n') {
                match line {
                    b"WATCHDOG=1" => {
                        self.pings += 1;
                        self.last_ping = Some(now);
                    }
                    b"READY=1" => self.last_ping = Some(now),
                    _ => {}
                }
            }
        }
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pings_keep_it_fed_and_silence_after_the_first_one_expires_it() {
        let dir = std::env::temp_dir().join(format!("xnav-watchdog-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify");
        let mut w = Watchdog::bind(&path, Duration::from_millis(200)).unwrap();
        let env = w.env();
        assert_eq!(env[1].1, "200000");
        let t0 = Instant::now();
        // Not armed: silence is no reason to kill a daemon that has not started to ping.
        assert_eq!(w.poll(t0 + Duration::from_secs(5)), WatchdogState::Fed);
        let daemon = UnixDatagram::unbound().unwrap();
        daemon.send_to(b"READY=1\nSTATUS=up", &path).unwrap();
        daemon.send_to(b"WATCHDOG=1", &path).unwrap();
        let t1 = Instant::now();
        assert_eq!(w.poll(t1), WatchdogState::Fed);
        assert_eq!(w.pings(), 1);
        assert_eq!(w.poll(t1 + Duration::from_millis(150)), WatchdogState::Fed);
        assert_eq!(
            w.poll(t1 + Duration::from_millis(250)),
            WatchdogState::Expired
        );
        assert!(w.silent_for(t1 + Duration::from_millis(250)) >= Duration::from_millis(250));
        // A new start is disarmed again until it pings.
        w.restarted();
        assert_eq!(w.poll(t1 + Duration::from_secs(9)), WatchdogState::Fed);
        drop(w);
        assert!(!path.exists(), "the socket file is removed");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
