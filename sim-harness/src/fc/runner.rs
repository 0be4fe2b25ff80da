//! The emulator on its own thread in real time, flying any [`SimVehicle`] — for tests of a
//! companion (ours or another) that need the autopilot but not the world or the camera.
//! The full HIL loop with world and camera is [`crate::fly::realtime::Hil`].

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::link::{Link, LinkIoStats};
use super::vehicle::{KinematicVehicle, VehicleIo};
use super::FcEmulator;

/// A vehicle the runner can step.
pub trait SimVehicle: VehicleIo + Send {
    /// Advance by `dt` seconds.
    fn step(&mut self, dt: f64);
}

impl SimVehicle for KinematicVehicle {
    fn step(&mut self, dt: f64) {
        KinematicVehicle::step(self, dt)
    }
}

/// A running emulator.
pub struct EmulatorHandle {
    fc: Arc<Mutex<FcEmulator>>,
    stop: Arc<AtomicBool>,
    join: Option<JoinHandle<std::io::Result<LinkIoStats>>>,
    /// The address string the companion should use to reach us.
    pub peer_address: String,
    /// UDP address we are bound to (UDP links).
    pub local_addr: Option<std::net::SocketAddr>,
    /// The pty slave (pty links).
    pub pty_path: Option<PathBuf>,
}

impl EmulatorHandle {
    /// Look at (or poke) the emulator while it runs; keep it short, the loop waits.
    pub fn lock(&self) -> MutexGuard<'_, FcEmulator> {
        self.fc.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Stop the thread; returns the link counters (or the I/O error that ended it).
    pub fn stop(mut self) -> std::io::Result<LinkIoStats> {
        self.stop.store(true, Ordering::Relaxed);
        match self.join.take() {
            Some(j) => j
                .join()
                .unwrap_or_else(|_| Err(std::io::Error::other("emulator thread panicked"))),
            None => Ok(LinkIoStats::default()),
        }
    }
}

impl Drop for EmulatorHandle {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
    }
}

/// Run `fc` over `link`, flying `vehicle`, stepping at `rate_hz` (time 0 = now).
pub fn spawn(
    fc: FcEmulator,
    mut link: Link,
    mut vehicle: Box<dyn SimVehicle>,
    rate_hz: f64,
) -> std::io::Result<EmulatorHandle> {
    let fc = Arc::new(Mutex::new(fc));
    let stop = Arc::new(AtomicBool::new(false));
    let peer_address = link.peer_address_hint();
    let local_addr = link.local_addr();
    let pty_path = link.pty_path().map(|p| p.to_path_buf());
    let (fc2, stop2) = (fc.clone(), stop.clone());
    let period = 1.0 / rate_hz.clamp(10.0, 2000.0);
    let join = std::thread::Builder::new()
        .name("fc-emulator".into())
        .spawn(move || {
            let t0 = Instant::now();
            let datagram = link.is_datagram();
            let mut buf = vec![0u8; 65_536];
            let mut next = 0.0f64;
            let mut last_step = 0.0f64;
            while !stop2.load(Ordering::Relaxed) {
                let now = t0.elapsed().as_secs_f64();
                let wait = Duration::from_secs_f64((next - now).clamp(0.0, 0.05));
                if let Some(n) = link.recv(&mut buf, wait)? {
                    let t = t0.elapsed().as_secs_f64();
                    let mut fc = fc2.lock().unwrap_or_else(|p| p.into_inner());
                    let before = fc.rx_stats().frames;
                    fc.receive(t, &buf[..n], datagram);
                    if fc.rx_stats().frames > before {
                        link.accept_last_sender();
                    }
                    fc.drain_outgoing(|f| {
                        let _ = link.send(f);
                    });
                    continue;
                }
                let now = t0.elapsed().as_secs_f64();
                if now < next {
                    continue;
                }
                next += period;
                if next <= now {
                    next = now + period;
                }
                vehicle.step(now - last_step);
                last_step = now;
                let mut fc = fc2.lock().unwrap_or_else(|p| p.into_inner());
                let cmd = fc.update(now, &vehicle.state());
                vehicle.command(cmd);
                fc.drain_outgoing(|f| {
                    let _ = link.send(f);
                });
            }
            Ok(link.stats)
        })?;
    Ok(EmulatorHandle {
        fc,
        stop,
        join: Some(join),
        peer_address,
        local_addr,
        pty_path,
    })
}
