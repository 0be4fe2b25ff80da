//! The sim camera datagram: one z16 depth frame, split into chunks that fit a UDP datagram.
//!
//! Layout, all little-endian, one chunk per datagram:
//!
//! | off | size | field |
//! |----:|-----:|-------|
//! | 0   | 4    | magic `b"XNDF"` |
//! | 4   | 2    | version (1) |
//! | 6   | 2    | chunk index |
//! | 8   | 2    | chunk count |
//! | 10  | 2    | reserved (0) |
//! | 12  | 4    | frame id (increments per frame) |
//! | 16  | 8    | sim timestamp, microseconds |
//! | 24  | 2    | width (px) |
//! | 26  | 2    | height (px) |
//! | 28  | 4    | depth scale, micrometres per unit (1000 = z16 millimetres) |
//! | 32  | 4    | offset of this chunk's first pixel in the frame |
//! | 36  | 4    | pixels in this chunk |
//! | 40  | 2n   | z16 payload (0 = no return) |
//!
//! A receiver keeps one frame in assembly; a chunk of a newer frame id starts over, a
//! frame is complete when every chunk arrived. Nothing here allocates.

/// Magic at the start of every chunk.
pub const MAGIC: [u8; 4] = *b"XNDF";
/// Format version.
pub const VERSION: u16 = 1;
/// Header bytes before the payload.
pub const HEADER_LEN: usize = 40;
/// Largest datagram we send (fits loopback and a typical LAN without IP fragmentation issues).
pub const MAX_DATAGRAM: usize = 8192;
/// Pixels per full chunk.
pub const PIXELS_PER_CHUNK: usize = (MAX_DATAGRAM - HEADER_LEN) / 2;
/// Largest frame accepted (D435's 848x480 and below).
pub const MAX_PIXELS: usize = 1280 * 720;

/// Header of one chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChunkHeader {
    /// Chunk index within the frame.
    pub chunk_index: u16,
    /// Chunks in the frame.
    pub chunk_count: u16,
    /// Frame id.
    pub frame_id: u32,
    /// Sim time of the exposure, microseconds.
    pub stamp_us: u64,
    /// Frame width.
    pub width: u16,
    /// Frame height.
    pub height: u16,
    /// Micrometres per raw unit.
    pub depth_scale_um: u32,
    /// First pixel of this chunk.
    pub pixel_offset: u32,
    /// Pixels in this chunk.
    pub pixel_count: u32,
}

/// Why a datagram was rejected (counted by the receiver, never fatal).
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum CameraWireError {
    /// Shorter than a header, or payload length disagrees with the header.
    #[error("truncated or oversized chunk")]
    Length,
    /// Not our magic or version.
    #[error("not an xnav depth chunk")]
    Magic,
    /// Dimensions, chunk indices or pixel ranges are inconsistent.
    #[error("inconsistent chunk header")]
    Header,
}

/// Number of chunks a frame of `pixels` needs.
pub fn chunk_count(pixels: usize) -> usize {
    pixels.div_ceil(PIXELS_PER_CHUNK).max(1)
}

/// Write chunk `index` of a frame into `buf`; returns the datagram length.
#[allow(clippy::too_many_arguments)] // one argument per header field, in wire order
pub fn encode_chunk(
    frame_id: u32,
    stamp_us: u64,
    width: u16,
    height: u16,
    depth_scale_um: u32,
    pixels: &[u16],
    index: usize,
    buf: &mut [u8; MAX_DATAGRAM],
) -> usize {
    let count = chunk_count(pixels.len());
    let start = index * PIXELS_PER_CHUNK;
    let end = (start + PIXELS_PER_CHUNK).min(pixels.len());
    let n = end.saturating_sub(start);
    buf[0..4].copy_from_slice(&MAGIC);
    buf[4..6].copy_from_slice(&VERSION.to_le_bytes());
    buf[6..8].copy_from_slice(&(index as u16).to_le_bytes());
    buf[8..10].copy_from_slice(&(count as u16).to_le_bytes());
    buf[10..12].copy_from_slice(&0u16.to_le_bytes());
    buf[12..16].copy_from_slice(&frame_id.to_le_bytes());
    buf[16..24].copy_from_slice(&stamp_us.to_le_bytes());
    buf[24..26].copy_from_slice(&width.to_le_bytes());
    buf[26..28].copy_from_slice(&height.to_le_bytes());
    buf[28..32].copy_from_slice(&depth_scale_um.to_le_bytes());
    buf[32..36].copy_from_slice(&(start as u32).to_le_bytes());
    buf[36..40].copy_from_slice(&(n as u32).to_le_bytes());
    for (i, p) in pixels[start..end].iter().enumerate() {
        let o = HEADER_LEN + 2 * i;
        buf[o..o + 2].copy_from_slice(&p.to_le_bytes());
    }
    HEADER_LEN + 2 * n
}

/// Parse and validate a chunk header; returns it and the payload bytes.
pub fn decode_chunk(datagram: &[u8]) -> Result<(ChunkHeader, &[u8]), CameraWireError> {
    if datagram.len() < HEADER_LEN || datagram.len() > MAX_DATAGRAM {
        return Err(CameraWireError::Length);
    }
    if datagram[0..4] != MAGIC || u16::from_le_bytes([datagram[4], datagram[5]]) != VERSION {
        return Err(CameraWireError::Magic);
    }
    let u16_at = |o: usize| u16::from_le_bytes([datagram[o], datagram[o + 1]]);
    let u32_at = |o: usize| {
        u32::from_le_bytes([
            datagram[o],
            datagram[o + 1],
            datagram[o + 2],
            datagram[o + 3],
        ])
    };
    let mut stamp = [0u8; 8];
    stamp.copy_from_slice(&datagram[16..24]);
    let h = ChunkHeader {
        chunk_index: u16_at(6),
        chunk_count: u16_at(8),
        frame_id: u32_at(12),
        stamp_us: u64::from_le_bytes(stamp),
        width: u16_at(24),
        height: u16_at(26),
        depth_scale_um: u32_at(28),
        pixel_offset: u32_at(32),
        pixel_count: u32_at(36),
    };
    let pixels = h.width as usize * h.height as usize;
    let end = h.pixel_offset as usize + h.pixel_count as usize;
    if pixels == 0
        || pixels > MAX_PIXELS
        || h.chunk_count as usize != chunk_count(pixels)
        || h.chunk_index >= h.chunk_count
        || h.pixel_offset as usize != h.chunk_index as usize * PIXELS_PER_CHUNK
        || end > pixels
        || h.depth_scale_um == 0
    {
        return Err(CameraWireError::Header);
    }
    let payload = &datagram[HEADER_LEN..];
    if payload.len() != 2 * h.pixel_count as usize {
        return Err(CameraWireError::Length);
    }
    Ok((h, payload))
}

/// Reassembles chunks into whole frames in a buffer allocated once.
pub struct FrameAssembler {
    pixels: Box<[u16]>,
    received: Box<[bool]>,
    frame_id: Option<u32>,
    header: Option<ChunkHeader>,
    missing: usize,
    /// Chunks rejected as malformed, since creation.
    pub rejected: u64,
    /// Frames abandoned incomplete because a newer one started.
    pub incomplete: u64,
}

impl Default for FrameAssembler {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameAssembler {
    /// Allocate room for the largest frame.
    pub fn new() -> Self {
        Self {
            pixels: vec![0; MAX_PIXELS].into_boxed_slice(),
            received: vec![false; MAX_PIXELS.div_ceil(PIXELS_PER_CHUNK)].into_boxed_slice(),
            frame_id: None,
            header: None,
            missing: 0,
            rejected: 0,
            incomplete: 0,
        }
    }

    /// Feed one datagram; returns the completed frame's header when this chunk finished it.
    /// The frame's pixels are then in [`FrameAssembler::pixels`] until the next call.
    pub fn push(&mut self, datagram: &[u8]) -> Option<ChunkHeader> {
        let (h, payload) = match decode_chunk(datagram) {
            Ok(x) => x,
            Err(_) => {
                self.rejected += 1;
                return None;
            }
        };
        let same = self.frame_id == Some(h.frame_id)
            && self
                .header
                .is_some_and(|o| o.width == h.width && o.height == h.height);
        if !same {
            if self.missing > 0 {
                self.incomplete += 1;
            }
            self.frame_id = Some(h.frame_id);
            self.header = Some(h);
            self.missing = h.chunk_count as usize;
            self.received[..h.chunk_count as usize].fill(false);
        }
        let i = h.chunk_index as usize;
        if self.received[i] {
            return None;
        }
        self.received[i] = true;
        let off = h.pixel_offset as usize;
        for (k, px) in payload.chunks_exact(2).enumerate() {
            self.pixels[off + k] = u16::from_le_bytes([px[0], px[1]]);
        }
        self.missing -= 1;
        if self.missing == 0 {
            self.header = Some(h);
            Some(h)
        } else {
            None
        }
    }

    /// Pixels of the last completed frame (`width * height` of its header).
    pub fn pixels(&self) -> &[u16] {
        let n = self
            .header
            .map(|h| h.width as usize * h.height as usize)
            .unwrap_or(0);
        &self.pixels[..n]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_round_trips_through_chunks_in_any_order() {
        let (w, h) = (212u16, 120u16);
        let px: Vec<u16> = (0..w as usize * h as usize)
            .map(|i| (i % 9000) as u16)
            .collect();
        let n = chunk_count(px.len());
        assert!(n > 1);
        let mut dgrams = Vec::new();
        for i in 0..n {
            let mut buf = [0u8; MAX_DATAGRAM];
            let len = encode_chunk(7, 123_456, w, h, 1000, &px, i, &mut buf);
            dgrams.push(buf[..len].to_vec());
        }
        dgrams.reverse();
        let mut asm = FrameAssembler::new();
        let mut done = None;
        for d in &dgrams {
            if let Some(hd) = asm.push(d) {
                done = Some(hd);
            }
        }
        let hd = done.expect("frame completes");
        assert_eq!(
            (hd.frame_id, hd.stamp_us, hd.width, hd.height),
            (7, 123_456, w, h)
        );
        assert_eq!(asm.pixels(), &px[..]);
    }

    #[test]
    fn malformed_chunks_are_rejected_and_counted() {
        let mut asm = FrameAssembler::new();
        assert!(asm.push(b"garbage").is_none());
        let px = [1u16; 100];
        let mut buf = [0u8; MAX_DATAGRAM];
        let len = encode_chunk(1, 0, 10, 10, 1000, &px, 0, &mut buf);
        assert!(asm.push(&buf[..len - 1]).is_none());
        buf[24] = 0; // width 0
        assert!(asm.push(&buf[..len]).is_none());
        assert_eq!(asm.rejected, 3);
    }
}
