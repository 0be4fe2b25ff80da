//! The machine's own latency floor, measured beside a latency flight: the shortest path a
//! frame can take between two processes, with the tick's work in the middle and nothing
//! else. Why: on a shared or virtual machine, waking a thread on another core can cost
//! milliseconds (the hypervisor runs the halted vCPU when it gets to it), and a
//! frame-to-setpoint figure read without that floor blames the daemon for the host.
//!
//! The path: a sender stamps a datagram and sends it over loopback (the harness's camera);
//! a relay thread wakes on it, works for `work`, and sends it on (the daemon's one
//! unavoidable hand-over); a receiver wakes and reads the clock (the harness's link). Two
//! wake-ups: a daemon that received, decided and sent on one thread would have exactly
//! these; every further thread on the way adds one.

use std::net::UdpSocket;
use std::time::{Duration, Instant};

/// What [`machine_floor`] measured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Floor {
    /// Datagrams that made the whole path.
    pub n: usize,
    /// Median latency (ms).
    pub p50_ms: f64,
    /// 99th percentile (ms).
    pub p99_ms: f64,
    /// Largest (ms).
    pub max_ms: f64,
    /// Fraction of samples over 1 ms.
    pub over_1ms: f64,
}

impl std::fmt::Display for Floor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "p50 {:.2} ms p99 {:.2} ms max {:.2} ms, {:.1} % over 1 ms, {} samples",
            self.p50_ms,
            self.p99_ms,
            self.max_ms,
            self.over_1ms * 100.0,
            self.n
        )
    }
}

fn bound() -> std::io::Result<UdpSocket> {
    let s = UdpSocket::bind("127.0.0.1:0")?;
    s.set_read_timeout(Some(Duration::from_secs(1)))?;
    Ok(s)
}

/// Send `samples` datagrams at `rate_hz` through the two-wake-up path with `work` of busy
/// work in the relay, and report the latencies.
pub fn machine_floor(samples: usize, rate_hz: f64, work: Duration) -> std::io::Result<Floor> {
    let epoch = Instant::now();
    let (send, relay, recv) = (bound()?, bound()?, bound()?);
    let relay_at = relay.local_addr()?;
    let recv_at = recv.local_addr()?;
    // The relay: wake, work, pass on; an empty datagram ends it.
    let relay_thread = std::thread::spawn(move || {
        let mut b = [0u8; 8];
        loop {
            match relay.recv(&mut b) {
                Ok(8) => {
                    let t = Instant::now();
                    while t.elapsed() < work {
                        std::hint::spin_loop();
                    }
                    let _ = relay.send_to(&b, recv_at);
                }
                Ok(_) => return,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
                Err(_) => return,
            }
        }
    });
    let recv_thread = std::thread::spawn(move || {
        let mut lat = Vec::with_capacity(samples);
        let mut b = [0u8; 8];
        while lat.len() < samples {
            match recv.recv(&mut b) {
                Ok(8) => {
                    let sent_ns = u64::from_le_bytes(b);
                    let now_ns = epoch.elapsed().as_nanos() as u64;
                    lat.push(now_ns.saturating_sub(sent_ns) as f64 * 1e-6);
                }
                Ok(_) => {}
                // A datagram lost on loopback (a full buffer) ends the wait, not the test.
                Err(_) => break,
            }
        }
        lat
    });
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    for k in 0..samples {
        let due = epoch + period * (k as u32 + 1);
        if let Some(d) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
        let ns = epoch.elapsed().as_nanos() as u64;
        send.send_to(&ns.to_le_bytes(), relay_at)?;
    }
    let mut lat = recv_thread.join().unwrap_or_default();
    send.send_to(&[], relay_at)?;
    let _ = relay_thread.join();
    Ok(summarise(&mut lat))
}

/// The `q` quantile (0..=1) of samples sorted ascending; NaN for none.
pub(crate) fn quantile(sorted: &[f64], q: f64) -> f64 {
    let n = sorted.len();
    if n == 0 {
        return f64::NAN;
    }
    sorted[((n as f64 * q) as usize).min(n - 1)]
}

fn summarise(lat: &mut [f64]) -> Floor {
    lat.sort_by(f64::total_cmp);
    let n = lat.len();
    let at = |q: f64| quantile(lat, q);
    Floor {
        n,
        p50_ms: at(0.5),
        p99_ms: at(0.99),
        max_ms: at(1.0),
        over_1ms: lat.iter().filter(|&&l| l > 1.0).count() as f64 / n.max(1) as f64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_floor_includes_the_relays_work_and_counts_every_sample() {
        let f = machine_floor(30, 200.0, Duration::from_millis(2)).unwrap();
        assert_eq!(f.n, 30);
        // Every datagram waited for the relay's 2 ms of work: a floor below it measured
        // something else than the path.
        assert!(f.p50_ms >= 2.0, "{f}");
        assert!(f.over_1ms == 1.0, "{f}");
        assert!(f.p50_ms <= f.p99_ms && f.p99_ms <= f.max_ms, "{f}");
    }

    #[test]
    fn percentiles_of_a_known_list() {
        let mut v: Vec<f64> = (1..=100).map(|i| i as f64 * 0.02).collect();
        let f = summarise(&mut v);
        assert_eq!(f.n, 100);
        assert_eq!(f.p50_ms, 1.02);
        assert_eq!(f.p99_ms, 2.0);
        assert_eq!(f.max_ms, 2.0);
        assert!((f.over_1ms - 0.50).abs() < 1e-12, "{f}");
    }
}
