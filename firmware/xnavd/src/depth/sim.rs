//! The sim-harness camera: z16 frames as [`xnav_proto::camera`] datagrams over UDP.
//!
//! A producer thread receives datagrams (blocking, with a 50 ms timeout so it notices when
//! to stop), reassembles them with [`FrameAssembler`] (allocated once) and copies each
//! completed frame into the back buffer of the slot. Malformed datagrams and frames
//! abandoned incomplete are counted, never fatal. Frame ages are measured from the moment
//! the last chunk arrived, on the daemon's clock: the harness's sim time is not ours.

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context as _;
use xnav_proto::camera::{ChunkHeader, FrameAssembler, MAX_DATAGRAM};

use super::{Producer, SlotSource};
use xnav_logic::ports::{Clock, FrameBuf};

/// How long a blocking receive waits before the thread checks whether to stop.
const RECV_TIMEOUT: Duration = Duration::from_millis(50);

/// Bind `bind` and start receiving. Fails (with the address in the message) if the
/// address is bad or taken.
pub fn spawn(bind: &str, clock: Arc<dyn Clock>) -> anyhow::Result<SlotSource> {
    let addr: SocketAddr = bind
        .parse()
        .with_context(|| format!("depth.sim.bind: {bind:?} is not host:port"))?;
    let sock =
        UdpSocket::bind(addr).with_context(|| format!("depth.sim.bind: cannot bind UDP {addr}"))?;
    sock.set_read_timeout(Some(RECV_TIMEOUT))
        .context("setting the camera socket's timeout")?;
    tracing::info!("sim camera: listening on udp {}", sock.local_addr()?);
    Ok(SlotSource::spawn("sim", move |p| run(sock, clock, p))?)
}

fn run(sock: UdpSocket, clock: Arc<dyn Clock>, mut p: Producer) {
    let mut asm = FrameAssembler::new();
    let mut buf = vec![0u8; MAX_DATAGRAM + 1];
    let (mut seen_rejected, mut seen_incomplete) = (0, 0);
    while p.running() {
        let n = match sock.recv(&mut buf) {
            Ok(n) => n,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue
            }
            Err(e) => {
                // ICMP errors and the like: count, keep listening.
                p.stats.errors.fetch_add(1, Ordering::Relaxed);
                tracing::debug!("sim camera: recv: {e}");
                std::thread::sleep(Duration::from_millis(10));
                continue;
            }
        };
        let done = asm.push(&buf[..n]);
        if asm.rejected != seen_rejected {
            p.stats.rejected.store(asm.rejected, Ordering::Relaxed);
            if seen_rejected == 0 {
                tracing::warn!("sim camera: malformed datagram rejected (counted from now on)");
            }
            seen_rejected = asm.rejected;
        }
        if asm.incomplete != seen_incomplete {
            p.stats.incomplete.store(asm.incomplete, Ordering::Relaxed);
            seen_incomplete = asm.incomplete;
        }
        if let Some(h) = done {
            if !fill_frame(&h, asm.pixels(), clock.now_us(), p.tx.back_mut()) {
                p.stats.oversized.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            p.publish();
            p.stats.frames.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Copy a frame the assembler completed (`h`, its `pixels`) into `back`, stamped as
/// received at `received_us`; `false`, leaving `back` untouched, if it does not fit.
///
/// Public so the datagram path can be driven without a socket (the fuzz targets do).
pub fn fill_frame(h: &ChunkHeader, pixels: &[u16], received_us: u64, back: &mut FrameBuf) -> bool {
    if pixels.len() > back.pixels.len() {
        return false;
    }
    back.pixels[..pixels.len()].copy_from_slice(pixels);
    back.width = h.width as usize;
    back.height = h.height as usize;
    back.depth_scale_m = h.depth_scale_um as f32 * 1e-6;
    back.frame_id = h.frame_id;
    back.sensor_us = h.stamp_us;
    back.received_us = received_us;
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hw::MonotonicClock;
    use xnav_logic::ports::DepthSource;
    use xnav_proto::camera::{chunk_count, encode_chunk};

    fn send_frame(sock: &UdpSocket, to: SocketAddr, id: u32, w: u16, h: u16, px: &[u16]) {
        let mut buf = [0u8; MAX_DATAGRAM];
        for i in 0..chunk_count(px.len()) {
            let n = encode_chunk(id, 1_000 * id as u64, w, h, 1000, px, i, &mut buf);
            sock.send_to(&buf[..n], to).unwrap();
        }
    }

    #[test]
    fn frames_sent_over_udp_arrive_whole_and_garbage_is_counted() {
        let clock: Arc<dyn Clock> = Arc::new(MonotonicClock);
        // Port 0: the OS picks one; find it by binding ourselves first.
        let probe = UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = probe.local_addr().unwrap();
        drop(probe);
        let mut src = spawn(&addr.to_string(), clock.clone()).unwrap();
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        tx.send_to(b"not a chunk", addr).unwrap();
        let (w, h) = (160u16, 120u16);
        let px: Vec<u16> = (0..w as usize * h as usize)
            .map(|i| (i % 5000) as u16)
            .collect();
        let t0 = std::time::Instant::now();
        let mut id = 1;
        loop {
            send_frame(&tx, addr, id, w, h, &px);
            std::thread::sleep(Duration::from_millis(20));
            if let Some(f) = src.latest() {
                assert_eq!((f.width, f.height), (160, 120));
                assert_eq!(f.as_frame().data, &px[..]);
                assert!((f.depth_scale_m - 0.001).abs() < 1e-9);
                assert!(f.received_us <= clock.now_us());
                break;
            }
            assert!(t0.elapsed().as_secs() < 5, "no frame arrived");
            id += 1;
        }
        assert!(src.stats().rejected.load(Ordering::Relaxed) >= 1);
        assert!(src.stats().frames.load(Ordering::Relaxed) >= 1);
    }

    #[test]
    fn a_bad_bind_address_names_the_field() {
        let e = spawn("nope", Arc::new(MonotonicClock)).err().unwrap();
        assert!(format!("{e:#}").contains("depth.sim.bind"));
    }
}
