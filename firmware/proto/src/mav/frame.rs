//! A byte-stream MAVLink v1/v2 frame scanner that survives anything the wire can do: the
//! one both the daemon's receive side and the harness's emulator read their link with.
//!
//! Serial links lose, flip and insert bytes; UDP datagrams can be truncated; a peer can
//! send garbage. [`FrameParser`] looks for a start marker, checks the header, waits for
//! the whole frame, and verifies the CRC (with the message's CRC_EXTRA from the common
//! dialect). A candidate that fails any check is abandoned one byte past its marker, so a
//! real frame that starts inside a corrupted one is still found; a candidate still waiting
//! for bytes is abandoned as soon as a complete valid frame is seen to start inside it
//! (frames never overlap), so a truncated frame does not hold back the ones after it. It
//! never panics, never allocates after [`FrameParser::new`], and counts what it skips.
//!
//! A well-formed frame of a message the common dialect does not know (ArduPilot sends
//! AHRS2, SIMSTATE, MEMINFO, ESC_TELEMETRY_1_TO_4, ... from its own dialect) cannot be
//! CRC-checked without that message's CRC_EXTRA. It is counted once as unknown, and the
//! marker bytes its payload happens to hold (0xFD/0xFE: about one a frame) are skipped as
//! part of it, not counted as bad-CRC candidates; the scan still goes on byte by byte
//! inside it, so a real frame that starts there is found.

use mavlink::dialects::common::MavMessage;
use mavlink::Message;

use super::{
    mavlink_crc, IFLAG_SIGNED, MAX_FRAME_LEN, SIGNATURE_LEN, STX_V1, STX_V2, V2_HEADER_LEN,
};

/// Internal buffer: enough for several maximum-size frames, so a read never has to wait
/// for space.
const BUF_LEN: usize = 4 * MAX_FRAME_LEN;
/// MAVLink 1 header length including the STX byte.
const V1_HEADER_LEN: usize = 6;

/// One CRC-checked frame, borrowed from the parser's buffer.
#[derive(Clone, Copy, Debug)]
pub struct RawFrame<'a> {
    /// 1 or 2.
    pub version: u8,
    /// Sender's sequence number.
    pub sequence: u8,
    /// Sender system id.
    pub system_id: u8,
    /// Sender component id.
    pub component_id: u8,
    /// Message id.
    pub msg_id: u32,
    /// Payload as sent (MAVLink 2 payloads may be truncated: missing bytes are zero).
    pub payload: &'a [u8],
    /// True if the MAVLink 2 signed flag is set (the signature is not checked here).
    pub signed: bool,
    /// The complete frame, marker to last signature byte.
    pub bytes: &'a [u8],
}

/// What the parser has thrown away, for the link counters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ParserCounters {
    /// Bytes fed in.
    pub bytes: u64,
    /// Frames that passed the CRC.
    pub frames: u64,
    /// Candidates with a bad CRC or an impossible header.
    pub bad_crc: u64,
    /// Candidates whose message id this dialect does not know (CRC cannot be checked).
    pub unknown_msg: u64,
    /// Bytes skipped while looking for a start marker (including the marker bytes inside
    /// a frame of an unknown message).
    pub skipped_bytes: u64,
}

/// Incremental frame scanner; feed it bytes in any chunking.
pub struct FrameParser {
    buf: [u8; BUF_LEN],
    start: usize,
    end: usize,
    /// End (in `buf`) of the last frame of an unknown message: candidates before it are
    /// bytes of that frame.
    unknown_end: usize,
    counters: ParserCounters,
}

impl Default for FrameParser {
    fn default() -> Self {
        Self::new()
    }
}

enum Candidate {
    /// Not enough bytes yet.
    Incomplete,
    /// Not a frame: drop the marker byte and rescan.
    Bad,
    /// Well formed, `len` bytes long, but the message id is unknown.
    Unknown(usize),
    /// A good frame of `len` bytes.
    Good(usize),
}

impl FrameParser {
    /// An empty parser.
    pub fn new() -> Self {
        Self {
            buf: [0; BUF_LEN],
            start: 0,
            end: 0,
            unknown_end: 0,
            counters: ParserCounters::default(),
        }
    }

    /// Counters since creation.
    pub fn counters(&self) -> ParserCounters {
        self.counters
    }

    /// Forget any partial frame (e.g. at the end of a UDP datagram, or after a reconnect).
    pub fn reset(&mut self) {
        self.start = 0;
        self.end = 0;
        self.unknown_end = 0;
    }

    /// Bytes held waiting for the rest of a frame.
    pub fn pending(&self) -> usize {
        self.end - self.start
    }

    /// Feed `data`; `on_frame` is called for every CRC-checked frame, in order.
    pub fn push(&mut self, mut data: &[u8], mut on_frame: impl FnMut(RawFrame<'_>)) {
        self.counters.bytes += data.len() as u64;
        while !data.is_empty() {
            if self.start > 0 {
                self.buf.copy_within(self.start..self.end, 0);
                self.end -= self.start;
                self.unknown_end = self.unknown_end.saturating_sub(self.start);
                self.start = 0;
            }
            // After a scan at most one incomplete frame (< MAX_FRAME_LEN bytes) remains,
            // so there is always room here.
            let n = data.len().min(BUF_LEN - self.end);
            self.buf[self.end..self.end + n].copy_from_slice(&data[..n]);
            self.end += n;
            data = &data[n..];
            self.scan(&mut on_frame);
        }
    }

    fn scan(&mut self, on_frame: &mut impl FnMut(RawFrame<'_>)) {
        loop {
            let window = &self.buf[self.start..self.end];
            let Some(pos) = window.iter().position(|&b| b == STX_V2 || b == STX_V1) else {
                self.counters.skipped_bytes += window.len() as u64;
                self.unknown_end = self.unknown_end.saturating_sub(self.end);
                self.start = 0;
                self.end = 0;
                return;
            };
            self.counters.skipped_bytes += pos as u64;
            self.start += pos;
            // A marker byte inside a frame of an unknown message is that frame's byte.
            let in_unknown = self.start < self.unknown_end;
            match self.candidate(self.start) {
                Candidate::Incomplete => {
                    // A truncated frame (or a marker byte in garbage) claims more bytes
                    // than have arrived. Real frames never overlap, so if a complete, valid
                    // frame starts later in what we hold, the candidate is bogus: skip to
                    // that frame now instead of holding everything behind it back. (A
                    // frame of an unknown message is no such proof: it cannot be checked.)
                    match self.later_good_frame() {
                        Some(at) => {
                            if in_unknown {
                                self.counters.skipped_bytes += (at - self.start) as u64;
                            } else {
                                self.counters.bad_crc += 1;
                                self.counters.skipped_bytes += (at - self.start - 1) as u64;
                            }
                            self.start = at;
                        }
                        None => return,
                    }
                }
                Candidate::Bad | Candidate::Unknown(_) if in_unknown => {
                    self.counters.skipped_bytes += 1;
                    self.start += 1;
                }
                Candidate::Bad => {
                    self.counters.bad_crc += 1;
                    self.start += 1;
                }
                Candidate::Unknown(len) => {
                    self.counters.unknown_msg += 1;
                    self.unknown_end = self.start + len;
                    self.start += 1;
                }
                Candidate::Good(len) => {
                    self.counters.frames += 1;
                    let bytes = &self.buf[self.start..self.start + len];
                    on_frame(decode_header(bytes));
                    self.start += len;
                }
            }
        }
    }

    /// Position of the first marker after `self.start` where a complete frame with a good
    /// CRC begins, if any.
    fn later_good_frame(&self) -> Option<usize> {
        let mut at = self.start + 1;
        while at < self.end {
            let rel = self.buf[at..self.end]
                .iter()
                .position(|&b| b == STX_V2 || b == STX_V1)?;
            at += rel;
            if let Candidate::Good(_) = self.candidate(at) {
                return Some(at);
            }
            at += 1;
        }
        None
    }

    /// Judge the candidate at `at` (which holds a marker byte).
    fn candidate(&self, at: usize) -> Candidate {
        let b = &self.buf[at..self.end];
        let v2 = b[0] == STX_V2;
        let header = if v2 { V2_HEADER_LEN } else { V1_HEADER_LEN };
        if b.len() < 2 {
            return Candidate::Incomplete;
        }
        let payload_len = b[1] as usize;
        let signed = if v2 {
            if b.len() < 3 {
                return Candidate::Incomplete;
            }
            // Only "signed" is defined; any other incompatibility flag means we cannot
            // understand the frame (and in practice: this is not a frame).
            if b[2] & !IFLAG_SIGNED != 0 {
                return Candidate::Bad;
            }
            b[2] & IFLAG_SIGNED != 0
        } else {
            false
        };
        let total = header + payload_len + 2 + if signed { SIGNATURE_LEN } else { 0 };
        if b.len() < total {
            return Candidate::Incomplete;
        }
        let msg_id = if v2 {
            u32::from_le_bytes([b[7], b[8], b[9], 0])
        } else {
            u32::from(b[5])
        };
        let extra = MavMessage::extra_crc(msg_id);
        if extra == 0 && MavMessage::default_message_from_id(msg_id).is_none() {
            return Candidate::Unknown(total);
        }
        let crc_at = header + payload_len;
        let crc = u16::from_le_bytes([b[crc_at], b[crc_at + 1]]);
        if mavlink_crc(&b[1..crc_at], extra) == crc {
            Candidate::Good(total)
        } else {
            Candidate::Bad
        }
    }
}

/// Split a complete, checked frame into its fields.
fn decode_header(bytes: &[u8]) -> RawFrame<'_> {
    if bytes[0] == STX_V2 {
        let len = bytes[1] as usize;
        RawFrame {
            version: 2,
            sequence: bytes[4],
            system_id: bytes[5],
            component_id: bytes[6],
            msg_id: u32::from_le_bytes([bytes[7], bytes[8], bytes[9], 0]),
            payload: &bytes[V2_HEADER_LEN..V2_HEADER_LEN + len],
            signed: bytes[2] & IFLAG_SIGNED != 0,
            bytes,
        }
    } else {
        let len = bytes[1] as usize;
        RawFrame {
            version: 1,
            sequence: bytes[2],
            system_id: bytes[3],
            component_id: bytes[4],
            msg_id: u32::from(bytes[5]),
            payload: &bytes[V1_HEADER_LEN..V1_HEADER_LEN + len],
            signed: false,
            bytes,
        }
    }
}

/// (system id, component id) of the MAVLink frame `d` starts with: whose a datagram is
/// (a `udpin` peer, a looped-back broadcast) without parsing it.
pub fn frame_source(d: &[u8]) -> Option<(u8, u8)> {
    match d {
        [STX_V2, _, _, _, _, sys, comp, ..] => Some((*sys, *comp)),
        [STX_V1, _, _, sys, comp, ..] => Some((*sys, *comp)),
        _ => None,
    }
}

/// Copy a (possibly truncated) MAVLink 2 payload into a zero-padded array of its full size.
pub fn padded<const N: usize>(payload: &[u8]) -> [u8; N] {
    let mut out = [0u8; N];
    let n = payload.len().min(N);
    out[..n].copy_from_slice(&payload[..n]);
    out
}
