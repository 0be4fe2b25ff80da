//! MAVLink 2 for the emulator: a stream parser that counts every way a frame can be bad
//! (instead of silently resyncing like a library reader), and an encoder that signs.
//!
//! The HIL suite asserts *how many* corrupted, unsigned or wrongly signed frames the vehicle
//! saw, so each rejection reason has to be observable. The frame scanner, the wire
//! constants, the key format and the encoder are the daemon's (`xnav_proto::mav`); payload
//! (de)serialisation, CRC and the signature hash are the `mavlink` crate's.

use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message};
use serde::Serialize;
use xnav_proto::mav::frame::{FrameParser, RawFrame};
use xnav_proto::mav::{self, msg, OutFrame, NEW_STREAM_WINDOW};

/// Buffer size for one MAVLink frame (the crate's raw-frame size: at least the largest
/// frame on the wire, [`mav::MAX_FRAME_LEN`]).
pub const MAX_FRAME: usize = mavlink::consts::MAX_FRAME_SIZE;
/// v2 signature trailer length (link id, 48-bit timestamp, 48-bit hash).
const SIG_LEN: usize = mav::SIGNATURE_LEN;

/// A MAVLink 2 signing key with the link id we sign with.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SigningKey {
    /// The 32-byte secret shared with the peer.
    pub secret: [u8; 32],
    /// Link id written into our signatures.
    pub link_id: u8,
}

impl SigningKey {
    /// Key from 64 hex digits (how it is written in configs and key files).
    pub fn from_hex(hex: &str, link_id: u8) -> Result<Self, String> {
        let secret = mav::key_from_hex(hex.as_bytes()).ok_or_else(|| {
            format!(
                "signing key must be 64 hex digits (32 bytes), got {} characters",
                hex.trim().len()
            )
        })?;
        Ok(Self { secret, link_id })
    }
}

/// What the receiving side demands of signatures.
#[derive(Clone, Debug)]
pub struct VerifyPolicy {
    /// The key incoming signatures must match.
    pub key: SigningKey,
    /// Accept unsigned frames anyway (they are still counted).
    pub allow_unsigned: bool,
}

/// Counters of everything the parser saw (all monotonic since creation).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct RxStats {
    /// Bytes fed in.
    pub bytes: u64,
    /// Frames accepted and decoded.
    pub frames: u64,
    /// Bytes skipped while hunting for a start byte or after a rejected frame header.
    pub garbage_bytes: u64,
    /// Frame candidates with a bad CRC or impossible header flags, and frames of message
    /// ids we do not know (their CRC extra is unknown, so they cannot be validated, exactly
    /// as on a real autopilot).
    pub bad_crc: u64,
    /// Frames whose payload did not decode (e.g. an enum value out of range).
    pub bad_payload: u64,
    /// Frames cut short at the end of a datagram.
    pub truncated: u64,
    /// MAVLink 1 frames (accepted unless signing is required).
    pub v1_frames: u64,
    /// Unsigned frames seen while signing is on.
    pub unsigned: u64,
    /// Unsigned frames dropped because signing is required.
    pub unsigned_rejected: u64,
    /// Signed frames whose signature did not match our key.
    pub bad_signature: u64,
    /// Signed frames with a timestamp not newer than the stream's last one (replay).
    pub replayed: u64,
    /// Signed frames accepted.
    pub signed_ok: u64,
}

impl RxStats {
    /// Frames rejected for any reason: the number the "malformed frames counted" tests watch.
    pub fn rejected(&self) -> u64 {
        self.bad_crc
            + self.bad_payload
            + self.truncated
            + self.unsigned_rejected
            + self.bad_signature
            + self.replayed
    }
}

/// One accepted frame: header, raw message id and payload (zero-extended to its full length
/// for MAVLink 2's trailing-zero truncation), and the decoded message when the dialect knows it.
#[derive(Clone, Debug)]
pub struct RxFrame {
    /// Sender, sequence.
    pub header: MavHeader,
    /// Message id.
    pub msg_id: u32,
    /// Decoded message; `None` only for [`RAW_DECODED`] ids whose payload the dialect rejects
    /// (an unknown command id or frame), other decode failures are counted in
    /// [`RxStats::bad_payload`] and not returned.
    pub msg: Option<MavMessage>,
    /// Payload bytes as received (not zero-extended).
    pub payload: Vec<u8>,
    /// The frame carried a valid signature.
    pub signed: bool,
}

/// Stream parser: feed bytes (a UDP datagram or a chunk read from a serial port), get frames.
///
/// Framing, resync and CRC are the daemon's own scanner ([`FrameParser`]); on top of it
/// this checks signatures and replays as an autopilot does, decodes, and counts each
/// reason a frame was refused.
pub struct Parser {
    frames: FrameParser,
    check: Check,
    /// Counters.
    pub stats: RxStats,
}

/// What happens to a CRC-checked frame: the signing policy and its streams.
struct Check {
    verify: Option<VerifyPolicy>,
    /// Newest signature timestamp per (link id, system, component).
    streams: Vec<((u8, u32, u8), u64)>,
    newest_ts: u64,
    /// The counters this layer keeps (the framing ones come from the scanner).
    stats: RxStats,
}

impl Parser {
    /// A parser; with `verify`, signatures are checked.
    pub fn new(verify: Option<VerifyPolicy>) -> Self {
        Self {
            frames: FrameParser::new(),
            check: Check {
                verify,
                streams: Vec::new(),
                newest_ts: 0,
                stats: RxStats::default(),
            },
            stats: RxStats::default(),
        }
    }

    /// Forget partial frames and signing streams (a rebooted autopilot starts afresh).
    pub fn reset(&mut self) {
        self.frames.reset();
        self.check.streams.clear();
        self.check.newest_ts = 0;
    }

    /// Feed a byte-stream chunk (serial): a partial frame at the end waits for the next chunk.
    pub fn push_stream(&mut self, bytes: &[u8], out: &mut impl FnMut(RxFrame)) {
        let check = &mut self.check;
        self.frames.push(bytes, |raw| {
            if let Some(f) = check.accept(&raw) {
                out(f);
            }
        });
        self.sync();
    }

    /// Feed one whole datagram (UDP): a frame cut off at its end is counted as truncated.
    pub fn push_datagram(&mut self, bytes: &[u8], out: &mut impl FnMut(RxFrame)) {
        self.frames.reset();
        self.push_stream(bytes, out);
        let left = self.frames.pending() as u64;
        if left > 0 {
            self.check.stats.truncated += 1;
            self.check.stats.garbage_bytes += left;
        }
        self.frames.reset();
        self.sync();
    }

    /// The scanner's counters and this layer's, as one set.
    fn sync(&mut self) {
        let c = self.frames.counters();
        self.stats = RxStats {
            bytes: c.bytes,
            // A refused candidate's start byte is skipped too.
            garbage_bytes: self.check.stats.garbage_bytes + c.skipped_bytes + c.bad_crc,
            bad_crc: c.bad_crc + c.unknown_msg,
            ..self.check.stats
        };
    }
}

impl Check {
    /// The frame if it passes the signing policy and decodes; else counted and `None`.
    fn accept(&mut self, raw: &RawFrame<'_>) -> Option<RxFrame> {
        let sys = raw.system_id;
        let comp = raw.component_id;
        if raw.version == 1 {
            self.stats.v1_frames += 1;
        }
        let mut sig_ok = false;
        if let Some(policy) = &self.verify {
            if raw.signed {
                let b = raw.bytes;
                let n = b.len();
                let sig = mav::compute_signature(&policy.key.secret, b);
                if sig.is_none_or(|sig| sig[..] != b[n - 6..]) {
                    self.stats.bad_signature += 1;
                    return None;
                }
                let mut ts = [0u8; 8];
                ts[..6].copy_from_slice(&b[n - 12..n - 6]);
                let ts = u64::from_le_bytes(ts);
                let key = (b[n - SIG_LEN], u32::from(sys), comp);
                match self.streams.iter_mut().find(|(k, _)| *k == key) {
                    Some((_, last)) => {
                        if ts <= *last {
                            self.stats.replayed += 1;
                            return None;
                        }
                        *last = ts;
                    }
                    None => {
                        if ts + NEW_STREAM_WINDOW < self.newest_ts {
                            self.stats.replayed += 1;
                            return None;
                        }
                        if self.streams.len() < 64 {
                            self.streams.push((key, ts));
                        }
                    }
                }
                self.newest_ts = self.newest_ts.max(ts);
                self.stats.signed_ok += 1;
                sig_ok = true;
            } else {
                self.stats.unsigned += 1;
                if !policy.allow_unsigned {
                    self.stats.unsigned_rejected += 1;
                    return None;
                }
            }
        }
        let version = if raw.version == 2 {
            MavlinkVersion::V2
        } else {
            MavlinkVersion::V1
        };
        let msg = match MavMessage::parse(version, raw.msg_id, raw.payload) {
            Ok(m) => Some(m),
            // Commands and setpoints are decoded by the emulator from the raw payload, so a
            // command id or frame the dialect does not know is still answered / counted.
            Err(_) if RAW_DECODED.contains(&raw.msg_id) => None,
            Err(_) => {
                self.stats.bad_payload += 1;
                return None;
            }
        };
        self.stats.frames += 1;
        Some(RxFrame {
            header: MavHeader {
                system_id: u32::from(sys),
                component_id: comp,
                sequence: raw.sequence,
            },
            msg_id: raw.msg_id,
            msg,
            payload: raw.payload.to_vec(),
            signed: sig_ok,
        })
    }
}

/// Messages the emulator decodes from the raw payload itself.
pub const RAW_DECODED: [u32; 3] = [
    msg::COMMAND_INT,
    msg::COMMAND_LONG,
    msg::SET_POSITION_TARGET_LOCAL_NED,
];

/// SET_POSITION_TARGET_LOCAL_NED exactly as it was on the wire: the frame as a raw number (so
/// an unsupported frame can be counted instead of failing to decode) and every float.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct RawLocalSetpoint {
    /// Sender's timestamp (ms).
    pub time_boot_ms: u32,
    /// Position (m), NED.
    pub pos: [f32; 3],
    /// Velocity (m/s), in `frame`.
    pub vel: [f32; 3],
    /// Acceleration (m/s²).
    pub acc: [f32; 3],
    /// Yaw (rad).
    pub yaw: f32,
    /// Yaw rate (rad/s).
    pub yaw_rate: f32,
    /// POSITION_TARGET_TYPEMASK bits (set = ignore).
    pub type_mask: u16,
    /// Addressed system.
    pub target_system: u8,
    /// Addressed component.
    pub target_component: u8,
    /// MAV_FRAME value.
    pub frame: u8,
}

impl RawLocalSetpoint {
    /// Decode from a MAVLink payload (zero-extends MAVLink 2's truncated trailing zeros).
    pub fn from_payload(p: &[u8]) -> Self {
        let mut b = [0u8; 53];
        let n = p.len().min(53);
        b[..n].copy_from_slice(&p[..n]);
        let f = |o: usize| f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        Self {
            time_boot_ms: u32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            pos: [f(4), f(8), f(12)],
            vel: [f(16), f(20), f(24)],
            acc: [f(28), f(32), f(36)],
            yaw: f(40),
            yaw_rate: f(44),
            type_mask: u16::from_le_bytes([b[48], b[49]]),
            target_system: b[50],
            target_component: b[51],
            frame: b[52],
        }
    }
}

/// COMMAND_LONG or COMMAND_INT as on the wire: the command id as a raw number, so a command
/// the dialect does not know is still answered (UNSUPPORTED) instead of vanishing.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct RawCommand {
    /// MAV_CMD id.
    pub command: u16,
    /// param1..param7 (COMMAND_INT: x and y converted to f32, z as param7).
    pub params: [f32; 7],
    /// Addressed system.
    pub target_system: u8,
    /// Addressed component.
    pub target_component: u8,
    /// Came as COMMAND_INT.
    pub is_int: bool,
}

impl RawCommand {
    /// Decode COMMAND_LONG's payload.
    pub fn from_long(p: &[u8]) -> Self {
        let mut b = [0u8; 33];
        let n = p.len().min(33);
        b[..n].copy_from_slice(&p[..n]);
        let f = |o: usize| f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        Self {
            command: u16::from_le_bytes([b[28], b[29]]),
            params: [f(0), f(4), f(8), f(12), f(16), f(20), f(24)],
            target_system: b[30],
            target_component: b[31],
            is_int: false,
        }
    }

    /// Decode COMMAND_INT's payload.
    pub fn from_int(p: &[u8]) -> Self {
        let mut b = [0u8; 35];
        let n = p.len().min(35);
        b[..n].copy_from_slice(&p[..n]);
        let f = |o: usize| f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        let i = |o: usize| i32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]) as f32;
        Self {
            command: u16::from_le_bytes([b[28], b[29]]),
            params: [f(0), f(4), f(8), f(12), i(16), i(20), f(24)],
            target_system: b[30],
            target_component: b[31],
            is_int: true,
        }
    }
}

/// Encoder: numbers frames, signs them when a key is set. The framing and signing are
/// [`mav::Encoder`]'s, the daemon's own; this adds the per-frame key choice of the scripts.
pub struct Encoder {
    inner: mav::Encoder,
    key: Option<SigningKey>,
    /// One signing stream for every key used: timestamps strictly increase across all of
    /// our frames, whichever key signed them.
    stamp: mav::SigningKey,
    frame: OutFrame,
}

impl Encoder {
    /// Frames from `system_id`/`component_id`, signed with `key` if given.
    pub fn new(system_id: u8, component_id: u8, key: Option<SigningKey>) -> Self {
        Self {
            inner: mav::Encoder::new(system_id, component_id, (0, 0), None),
            stamp: mav::SigningKey::new([0; 32], 0),
            key,
            frame: OutFrame::new(),
        }
    }

    /// Restart sequence numbering (reboot).
    pub fn reset(&mut self) {
        self.inner.set_sequence(0);
    }

    /// Serialize `msg` as MAVLink 2 into `out`; returns the frame length.
    pub fn encode(&mut self, msg: &MavMessage, out: &mut [u8; MAX_FRAME]) -> usize {
        let key = self.key.clone();
        self.encode_with(msg, key.as_ref(), out)
    }

    /// Serialize with an explicit key (`None` = unsigned), e.g. to emit a frame signed with the
    /// wrong key as a scripted attack.
    pub fn encode_with(
        &mut self,
        msg: &MavMessage,
        key: Option<&SigningKey>,
        out: &mut [u8; MAX_FRAME],
    ) -> usize {
        let signing = rekeyed(&mut self.stamp, key);
        self.inner
            .encode_message_with(msg, signing, &mut self.frame);
        self.copy_out(out)
    }

    /// Serialize a payload given as bytes (for messages the typed dialect cannot express,
    /// e.g. a COMMAND_ACK for a command id the dialect does not know). MAVLink 2 trailing
    /// zeros are truncated as the spec requires.
    pub fn encode_payload(
        &mut self,
        msg_id: u32,
        payload: &[u8],
        key: Option<&SigningKey>,
        out: &mut [u8; MAX_FRAME],
    ) -> usize {
        let signing = rekeyed(&mut self.stamp, key);
        self.inner
            .encode_payload_with(msg_id, payload, signing, &mut self.frame);
        self.copy_out(out)
    }

    fn copy_out(&self, out: &mut [u8; MAX_FRAME]) -> usize {
        let bytes = self.frame.as_bytes();
        out[..bytes.len()].copy_from_slice(bytes);
        bytes.len()
    }
}

/// The signing stream `stamp`, switched to `key`; `None` (unsigned) without a key.
fn rekeyed<'a>(
    stamp: &'a mut mav::SigningKey,
    key: Option<&SigningKey>,
) -> Option<&'a mut mav::SigningKey> {
    let k = key?;
    stamp.rekey(k.secret, k.link_id);
    Some(stamp)
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::HEARTBEAT_DATA;

    fn hb() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA::default())
    }

    fn collect(p: &mut Parser, bytes: &[u8]) -> Vec<RxFrame> {
        let mut v = Vec::new();
        p.push_stream(bytes, &mut |f| v.push(f));
        v
    }

    #[test]
    fn frames_survive_byte_by_byte_streaming_and_garbage() {
        let mut enc = Encoder::new(1, 1, None);
        let mut buf = [0u8; MAX_FRAME];
        let n = enc.encode(&hb(), &mut buf);
        let mut stream = vec![0x00, 0xFD, 0x42, 0x13];
        stream.extend_from_slice(&buf[..n]);
        stream.extend_from_slice(&buf[..n]);
        let mut p = Parser::new(None);
        let mut got = 0;
        for b in &stream {
            got += collect(&mut p, std::slice::from_ref(b)).len();
        }
        assert_eq!(got, 2);
        assert_eq!(p.stats.frames, 2);
        assert!(p.stats.garbage_bytes >= 3);
    }

    #[test]
    fn flipped_bit_is_a_crc_error_and_the_next_frame_still_parses() {
        let mut enc = Encoder::new(1, 1, None);
        let mut buf = [0u8; MAX_FRAME];
        let n = enc.encode(&hb(), &mut buf);
        let mut bad = buf[..n].to_vec();
        bad[12] ^= 0x10;
        let mut stream = bad;
        stream.extend_from_slice(&buf[..n]);
        let mut p = Parser::new(None);
        assert_eq!(collect(&mut p, &stream).len(), 1);
        assert_eq!(p.stats.bad_crc, 1);
    }

    #[test]
    fn signing_accepts_good_rejects_unsigned_wrong_key_and_replay() {
        let key = SigningKey::from_hex(&"ab".repeat(32), 3).unwrap();
        let wrong = SigningKey::from_hex(&"cd".repeat(32), 3).unwrap();
        let mut enc = Encoder::new(1, 1, Some(key.clone()));
        let mut p = Parser::new(Some(VerifyPolicy {
            key: key.clone(),
            allow_unsigned: false,
        }));
        let mut buf = [0u8; MAX_FRAME];
        let n = enc.encode(&hb(), &mut buf);
        let good = buf[..n].to_vec();
        assert_eq!(collect(&mut p, &good).len(), 1);
        assert!(collect(&mut p, &good).is_empty(), "replay must be refused");
        let n = enc.encode_with(&hb(), None, &mut buf);
        assert!(collect(&mut p, &buf[..n]).is_empty());
        let n = enc.encode_with(&hb(), Some(&wrong), &mut buf);
        assert!(collect(&mut p, &buf[..n]).is_empty());
        let n = enc.encode(&hb(), &mut buf);
        assert_eq!(collect(&mut p, &buf[..n]).len(), 1);
        let s = p.stats;
        assert_eq!(
            (
                s.signed_ok,
                s.replayed,
                s.unsigned_rejected,
                s.bad_signature
            ),
            (2, 1, 1, 1)
        );
    }

    #[test]
    fn truncated_datagram_is_counted() {
        let mut enc = Encoder::new(1, 1, None);
        let mut buf = [0u8; MAX_FRAME];
        let n = enc.encode(&hb(), &mut buf);
        let mut p = Parser::new(None);
        let mut v = 0;
        p.push_datagram(&buf[..n - 3], &mut |_| v += 1);
        assert_eq!((v, p.stats.truncated), (0, 1));
    }

    #[test]
    fn bad_hex_key_is_a_clear_error() {
        assert!(SigningKey::from_hex("12", 0)
            .unwrap_err()
            .contains("64 hex"));
        assert!(SigningKey::from_hex(&"zz".repeat(32), 0).is_err());
    }
}
