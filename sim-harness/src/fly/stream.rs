//! The camera stream to the daemon's sim depth source: z16 frames cut into
//! [`xnav_proto::camera`] datagrams over UDP, at camera rate.
//!
//! The wire format is defined once, in `xnav_proto::camera` (the daemon reassembles with its
//! `FrameAssembler`); this side only encodes and sends. It also remembers when each frame
//! left (by its stamp), so a setpoint that carries its frame's stamp in `time_boot_ms` can
//! be turned into a frame-to-setpoint latency.

use std::collections::VecDeque;
use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::time::Instant;

use serde::Serialize;
use xnav_proto::camera::{chunk_count, encode_chunk, MAX_DATAGRAM, MAX_PIXELS};

/// Frames remembered for latency matching (a few seconds at 30-90 fps).
const SENT_RING: usize = 512;

/// Counters of the stream.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct StreamStats {
    /// Whole frames sent.
    pub frames: u64,
    /// Datagrams sent.
    pub datagrams: u64,
    /// Datagrams the socket refused (nobody listening yet, buffer full).
    pub send_errors: u64,
    /// Deliberately malformed datagrams sent (fault injection).
    pub garbage: u64,
    /// Frames not sent because of an injected camera stall.
    pub stalled: u64,
}

/// Sends depth frames to one UDP address.
pub struct DepthStreamer {
    sock: UdpSocket,
    dest: SocketAddr,
    next_id: u32,
    buf: Box<[u8; MAX_DATAGRAM]>,
    sent: VecDeque<(u32, u64, Instant)>,
    /// Counters.
    pub stats: StreamStats,
}

impl DepthStreamer {
    /// A streamer sending from an ephemeral port to `dest` (the daemon's
    /// `[depth.sim] bind` address).
    pub fn new(dest: SocketAddr) -> io::Result<Self> {
        let any: SocketAddr = if dest.is_ipv4() {
            "0.0.0.0:0".parse().expect("literal")
        } else {
            "[::]:0".parse().expect("literal")
        };
        let sock = UdpSocket::bind(any)?;
        Ok(Self {
            sock,
            dest,
            next_id: 0,
            buf: Box::new([0u8; MAX_DATAGRAM]),
            sent: VecDeque::with_capacity(SENT_RING),
            stats: StreamStats::default(),
        })
    }

    /// Where frames go.
    pub fn dest(&self) -> SocketAddr {
        self.dest
    }

    /// The id the next [`DepthStreamer::send_frame`] gives its frame (to announce a frame
    /// before it leaves).
    pub fn next_frame_id(&self) -> u32 {
        self.next_id
    }

    /// Send one z16 frame (`width * height` pixels, `depth_scale_um` micrometres per unit,
    /// 1000 = millimetres) stamped `stamp_us` (sim time). Returns its frame id.
    pub fn send_frame(
        &mut self,
        stamp_us: u64,
        width: u16,
        height: u16,
        depth_scale_um: u32,
        pixels: &[u16],
    ) -> io::Result<u32> {
        let n = width as usize * height as usize;
        if n == 0 || n > MAX_PIXELS || pixels.len() != n {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!(
                    "depth frame {width}x{height} with {} pixels does not fit the camera datagram",
                    pixels.len()
                ),
            ));
        }
        let id = self.next_id;
        self.next_id = self.next_id.wrapping_add(1);
        for i in 0..chunk_count(n) {
            let len = encode_chunk(
                id,
                stamp_us,
                width,
                height,
                depth_scale_um,
                pixels,
                i,
                &mut self.buf,
            );
            match self.sock.send_to(&self.buf[..len], self.dest) {
                Ok(_) => self.stats.datagrams += 1,
                Err(_) => self.stats.send_errors += 1,
            }
        }
        self.stats.frames += 1;
        if self.sent.len() == SENT_RING {
            self.sent.pop_front();
        }
        self.sent.push_back((id, stamp_us, Instant::now()));
        Ok(id)
    }

    /// Send a datagram that is not a valid chunk (fault injection: the daemon must count and
    /// drop it).
    pub fn send_garbage(&mut self, seed: u32) {
        let mut g = [0u8; 64];
        for (i, b) in g.iter_mut().enumerate() {
            *b = (seed.wrapping_mul(2654435761).wrapping_add(i as u32 * 40503) >> 13) as u8;
        }
        // Right magic, wrong everything else: the most convincing garbage.
        g[..4].copy_from_slice(b"XNDF");
        let _ = self.sock.send_to(&g, self.dest);
        self.stats.garbage += 1;
    }

    /// When the frame whose stamp, in whole milliseconds, is `stamp_ms` left, if it is still
    /// remembered (newest match first).
    pub fn sent_at_ms(&self, stamp_ms: u32) -> Option<Instant> {
        self.sent
            .iter()
            .rev()
            .find(|(_, s, _)| (s / 1000) as u32 == stamp_ms)
            .map(|x| x.2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;
    use xnav_proto::camera::FrameAssembler;

    #[test]
    fn frames_arrive_whole_at_a_udp_receiver() {
        let rx = UdpSocket::bind("127.0.0.1:0").unwrap();
        rx.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let mut s = DepthStreamer::new(rx.local_addr().unwrap()).unwrap();
        let (w, h) = (212u16, 120u16);
        let px: Vec<u16> = (0..w as usize * h as usize)
            .map(|i| (i * 7 % 10_000) as u16)
            .collect();
        let id = s.send_frame(1_234_000, w, h, 1000, &px).unwrap();
        let mut asm = FrameAssembler::new();
        let mut buf = [0u8; MAX_DATAGRAM];
        let hdr = loop {
            let n = rx.recv(&mut buf).unwrap();
            if let Some(hd) = asm.push(&buf[..n]) {
                break hd;
            }
        };
        assert_eq!(
            (hdr.frame_id, hdr.stamp_us, hdr.width, hdr.height),
            (id, 1_234_000, w, h)
        );
        assert_eq!(asm.pixels(), &px[..]);
        assert!(s.sent_at_ms(1234).is_some());
        assert!(s.sent_at_ms(1235).is_none());
        // A frame that does not match its dimensions is refused, not sent.
        assert!(s.send_frame(0, 10, 10, 1000, &px[..99]).is_err());
        s.send_garbage(1);
        let n = rx.recv(&mut buf).unwrap();
        assert!(asm.push(&buf[..n]).is_none());
        assert_eq!(asm.rejected, 1);
    }
}
