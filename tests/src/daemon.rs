//! `xnavd` started on its own, for start-up failure tests.

use crate::*;
use std::net::UdpSocket;
use std::path::Path;
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// What `xnavd` did when started on its own (start-up failure tests).
pub struct DaemonRun {
    /// Exit status (None = still running at the timeout, then killed).
    pub status: Option<ExitStatus>,
    /// stderr.
    pub stderr: String,
    /// stdout.
    pub stdout: String,
    /// Bytes that arrived on the link port while it ran.
    pub link_bytes: usize,
}

/// Run `xnavd --config <cfg>` whose link is `udpout:127.0.0.1:<port>` pointing at a socket
/// we listen on, for at most `timeout`; report how it ended and whether it sent anything.
pub fn run_daemon(cfg: &Path, link: &UdpSocket, timeout: Duration) -> DaemonRun {
    let mut child = Command::new(xnavd_bin())
        .arg("--config")
        .arg(cfg)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start xnavd");
    link.set_read_timeout(Some(Duration::from_millis(50)))
        .expect("timeout");
    let t0 = Instant::now();
    let mut buf = [0u8; 2048];
    let mut link_bytes = 0;
    let status = loop {
        if let Ok((n, _)) = link.recv_from(&mut buf) {
            link_bytes += n;
        }
        if let Some(st) = child.try_wait().expect("wait xnavd") {
            // Whatever it sent before exiting has arrived by now on loopback.
            while let Ok((n, _)) = link.recv_from(&mut buf) {
                link_bytes += n;
            }
            break Some(st);
        }
        if t0.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
    };
    let read = |r: Option<&mut dyn std::io::Read>| {
        let mut s = String::new();
        if let Some(r) = r {
            let _ = r.read_to_string(&mut s);
        }
        s
    };
    let stderr = read(child.stderr.as_mut().map(|s| s as &mut dyn std::io::Read));
    let stdout = read(child.stdout.as_mut().map(|s| s as &mut dyn std::io::Read));
    DaemonRun {
        status,
        stderr,
        stdout,
        link_bytes,
    }
}
