//! Helpers shared by the fuzz targets in `fuzz_targets/`: splitting one fuzz input into
//! datagrams, repairing the checksums and signatures of mutated MAVLink frames (so that
//! mutations reach the decoder instead of dying at the CRC), and scratch files for the
//! readers that take a path.

use std::path::PathBuf;

use mavlink::dialects::common::MavMessage;
use mavlink::Message;
use xnav_proto::mav::{
    compute_signature, mavlink_crc, signing_timestamp_now, IFLAG_SIGNED, SIGNATURE_LEN, STX_V1,
    STX_V2, V2_HEADER_LEN,
};

/// The signing key of the committed MAVLink test vectors and seeds: bytes 0x01..0x20.
pub const TEST_KEY: [u8; 32] = {
    let mut k = [0u8; 32];
    let mut i = 0;
    while i < 32 {
        k[i] = i as u8 + 1;
        i += 1;
    }
    k
};

/// Split `data` into `[u16 LE length][bytes]` records (the seed format of the datagram
/// targets); a last record cut short keeps what is there.
pub fn datagrams(data: &[u8]) -> Vec<&[u8]> {
    let mut out = Vec::new();
    let mut rest = data;
    while rest.len() >= 2 {
        let n = u16::from_le_bytes([rest[0], rest[1]]) as usize;
        rest = &rest[2..];
        let n = n.min(rest.len());
        out.push(&rest[..n]);
        rest = &rest[n..];
    }
    out
}

/// Make every frame-shaped run of bytes in `buf` a valid frame again: recompute the CRC
/// of each MAVLink 1/2 frame whose message id the dialect knows and, with `key`, put a
/// fresh signature on each signed MAVLink 2 frame, its timestamp moved so the first one
/// is "now" (the others keep their distance to it, so replays stay replays).
pub fn repair_frames(buf: &mut [u8], key: Option<&[u8; 32]>) {
    let now = signing_timestamp_now();
    let mut first_ts: Option<u64> = None;
    let mut i = 0;
    while i < buf.len() {
        let b = &buf[i..];
        let Some(total) = frame_len(b) else {
            i += 1;
            continue;
        };
        let v2 = b[0] == STX_V2;
        let payload_len = b[1] as usize;
        let (header, msg_id) = if v2 {
            (V2_HEADER_LEN, u32::from_le_bytes([b[7], b[8], b[9], 0]))
        } else {
            (6, u32::from(b[5]))
        };
        if MavMessage::default_message_from_id(msg_id).is_none() {
            i += 1;
            continue;
        }
        let frame = &mut buf[i..i + total];
        let crc_at = header + payload_len;
        let crc = mavlink_crc(&frame[1..crc_at], MavMessage::extra_crc(msg_id));
        frame[crc_at..crc_at + 2].copy_from_slice(&crc.to_le_bytes());
        if let (true, Some(key)) = (v2 && frame[2] & IFLAG_SIGNED != 0, key) {
            let n = frame.len();
            let mut ts8 = [0u8; 8];
            ts8[..6].copy_from_slice(&frame[n - 12..n - 6]);
            let ts = u64::from_le_bytes(ts8);
            let base = *first_ts.get_or_insert(ts);
            let moved = now.wrapping_add(ts.wrapping_sub(base)) & 0xFFFF_FFFF_FFFF;
            frame[n - 12..n - 6].copy_from_slice(&moved.to_le_bytes()[..6]);
            if let Some(sig) = compute_signature(key, frame) {
                frame[n - 6..].copy_from_slice(&sig);
            }
        }
        i += total;
    }
}

/// Length of the frame that starts at `b[0]` if its header is plausible and it fits.
fn frame_len(b: &[u8]) -> Option<usize> {
    if b.len() < 3 {
        return None;
    }
    let payload_len = b[1] as usize;
    let total = match b[0] {
        STX_V2 => {
            if b[2] & !IFLAG_SIGNED != 0 {
                return None;
            }
            let signed = b[2] & IFLAG_SIGNED != 0;
            V2_HEADER_LEN + payload_len + 2 + if signed { SIGNATURE_LEN } else { 0 }
        }
        STX_V1 => 6 + payload_len + 2,
        _ => return None,
    };
    (b.len() >= total && total >= 8).then_some(total)
}

/// A scratch directory of this process (one per fuzzing process, in the temp dir).
pub fn scratch_dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("xnav-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}
