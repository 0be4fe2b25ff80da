//! The flight-log reader (`xnav_proto::recorder`): file header, frame lengths, CRCs, the
//! CBOR records, the rotation rules, damage reporting. What `xnav replay` and
//! `xnav report` read.
//!
//! Input: one mode byte, then the log file's bytes. Mode bit 0: repair the CRC of every
//! frame first (walking the lengths as the reader does), so mutations reach the record
//! decoder; bit 1: read the file twice as a rotated log of two files.
#![no_main]

use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use xnav_proto::recorder::{decode_payload, read_log, FRAME_HEADER_BYTES, HEADER_BYTES};

fuzz_target!(|data: &[u8]| {
    static DIR: OnceLock<std::path::PathBuf> = OnceLock::new();
    let dir = DIR.get_or_init(xnav_fuzz::scratch_dir);
    let Some((&mode, body)) = data.split_first() else {
        return;
    };
    let mut bytes = body.to_vec();
    if mode & 1 != 0 {
        let mut off = HEADER_BYTES;
        while off + FRAME_HEADER_BYTES <= bytes.len() {
            let len = u32::from_le_bytes(bytes[off..off + 4].try_into().unwrap()) as usize;
            let end = off + FRAME_HEADER_BYTES + len;
            if len == 0 || end > bytes.len() {
                break;
            }
            let mut h = crc32fast::Hasher::new();
            h.update(&bytes[off..off + 4]);
            h.update(&bytes[off + FRAME_HEADER_BYTES..end]);
            let crc = h.finalize();
            bytes[off + 4..off + 8].copy_from_slice(&crc.to_le_bytes());
            // The decoder alone, as replay tools call it on a frame's payload.
            let _ = decode_payload(&bytes[off + FRAME_HEADER_BYTES..end]);
            off = end;
        }
    }
    let path = if mode & 2 != 0 {
        let d = dir.join("rotated");
        // A scratch write that fails (disk full) says nothing about the reader: skip.
        let ok = std::fs::create_dir_all(&d).is_ok()
            && std::fs::write(d.join("log-0000.xnlog"), &bytes).is_ok()
            && std::fs::write(d.join("log-0001.xnlog"), &bytes).is_ok();
        if !ok {
            return;
        }
        d
    } else {
        let p = dir.join("one.xnlog");
        if std::fs::write(&p, &bytes).is_err() {
            return;
        }
        p
    };
    match read_log(&path) {
        Ok(log) => {
            assert_eq!(
                log.bad_frames + log.undecodable,
                log.damage.len() as u64
                    - log
                        .damage
                        .iter()
                        .filter(|d| d.kind == xnav_proto::recorder::DamageKind::Torn)
                        .count() as u64
            );
            if log.bad_frames > 0 {
                assert!(log.truncated);
            }
        }
        Err(e) => assert!(!e.to_string().is_empty()),
    }
});
