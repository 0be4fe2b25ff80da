//! The flight-log container: a writer with file rotation and a crash-tolerant reader.
//!
//! The daemon writes it off the control-loop thread, `sim-harness eval --record`
//! writes it per episode, and `xnav replay` / `xnav report` read it back. The content of
//! each record is [`crate::record::Record`]; this module only frames it.
//!
//! # File format (version 1)
//!
//! A log is one or more files `<prefix>-0000.xnlog`, `<prefix>-0001.xnlog`, ... in one
//! directory (a new file starts when the current one would pass
//! [`WriterOptions::max_file_bytes`]). Each file is:
//!
//! ```text
//! header, 16 bytes:
//!   0..8    magic  b"XNAVLOG\0"
//!   8..10   u16 LE format version   (1)
//!   10..12  u16 LE payload encoding (1 = CBOR)
//!   12..16  u32 LE reserved         (0)
//! then frames, back to back until the end of the file:
//!   u32 LE  len      payload length in bytes, 1 ..= MAX_FRAME_BYTES
//!   u32 LE  crc      CRC-32 (IEEE 802.3, as zlib) over the 4 `len` bytes, then the payload
//!   [u8; len]        payload: one `Record`:
//!                      u8 kind: 1 = Meta, 2 = Tick, 3 = Event, 4 = Episode
//!                      then the variant's struct (`LogMeta`, `TickRecord`, `EventRecord`,
//!                      `EpisodeRecord`) as CBOR (RFC 8949), serde's encoding: a map from
//!                      field name to value, floats in the shortest exact width
//! ```
//!
//! (The kind byte, rather than serde's `"kind"` tag inside the map, lets the reader decode
//! the struct directly; through the tag it buffers every value first and reads ~5x slower.)
//!
//! Why CBOR and not JSON: the schema holds non-finite floats (`depth_min_m` is infinity
//! when the frame has no return; NaN is what the safety supervisor must see and record),
//! and JSON cannot carry them (serde_json writes `null` and then cannot read it back).
//! CBOR keeps every `f32` bit for bit (needed by `xnav replay`), is about half the size,
//! and any CBOR library reads it (`python3 -c "import cbor2"`).
//!
//! Why the CRC covers the length: a power loss on ext4 can leave a zero-filled tail, and
//! a CRC over an empty payload is 0, so a CRC over the payload alone would accept
//! `len = 0, crc = 0` forever. Length 0 is refused as well.
//!
//! The first record of every file is a [`Record::Meta`]: the writer repeats the latest
//! `Meta` it was given at the start of each rotated file, so every file stands alone. The
//! reader drops such a repeat when it reads the files of one log in a row.
//!
//! # Crash behaviour
//!
//! Each record is handed to the kernel with one `write` as soon as it is given (no user
//! space buffer): a crash of the process loses nothing already written. A power loss
//! loses what the kernel had not put on disk: the writer calls `fdatasync` every
//! [`WriterOptions::sync_interval`] (1 s by default), so at most that much. A torn
//! or damaged frame ends the reading of its file cleanly (reported in [`ReadStats`]);
//! the records before it, and the later files of the log, are read as written.
//!
//! A failed write (disk full) is returned as an `io::Error` for the caller to count, the
//! torn bytes are cut off again (`ftruncate`) so the file stays readable, and the writer
//! keeps going: the next write tries again (in a fresh file if the cut failed).

use std::io;

use crate::record::Record;

mod reader;
mod writer;

pub use reader::*;
#[cfg(test)]
use writer::LogFile;
pub use writer::*;

/// First 8 bytes of every log file.
pub const MAGIC: [u8; 8] = *b"XNAVLOG\0";
/// The format version this code writes and reads.
pub const FORMAT_VERSION: u16 = 1;
/// Payload encoding code for CBOR, the only one defined.
pub const ENCODING_CBOR: u16 = 1;
/// Size of the file header.
pub const HEADER_BYTES: usize = 16;
/// Size of a frame header (`len` + `crc`).
pub const FRAME_HEADER_BYTES: usize = 8;
/// Largest payload a frame may hold. A full tick with the depth input is ~45 KB; the bound
/// only keeps a damaged length from making the reader allocate gigabytes.
pub const MAX_FRAME_BYTES: u32 = 16 * 1024 * 1024;
/// File name extension of log files.
pub const EXTENSION: &str = "xnlog";

/// The file header this code writes.
fn header_bytes() -> [u8; HEADER_BYTES] {
    let mut h = [0u8; HEADER_BYTES];
    h[0..8].copy_from_slice(&MAGIC);
    h[8..10].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    h[10..12].copy_from_slice(&ENCODING_CBOR.to_le_bytes());
    h
}

/// CRC of a frame: over the length bytes, then the payload.
fn frame_crc(len_bytes: [u8; 4], payload: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(&len_bytes);
    h.update(payload);
    h.finalize()
}

/// Name of file `index` of the log `prefix`.
pub fn file_name(prefix: &str, index: u32) -> String {
    format!("{prefix}-{index:04}.{EXTENSION}")
}

// ------------------------------------------------------------------------------------------
// Frames: one record per frame, the codec both sides share
// ------------------------------------------------------------------------------------------

/// Payload kind byte of [`Record::Meta`].
pub const KIND_META: u8 = 1;
/// Payload kind byte of [`Record::Tick`].
pub const KIND_TICK: u8 = 2;
/// Payload kind byte of [`Record::Event`].
pub const KIND_EVENT: u8 = 3;
/// Payload kind byte of [`Record::Episode`].
pub const KIND_EPISODE: u8 = 4;

/// Decode one frame payload (kind byte + CBOR); None if it is not a known record.
pub fn decode_payload(payload: &[u8]) -> Option<Record> {
    let (&kind, body) = payload.split_first()?;
    match kind {
        KIND_META => ciborium::from_reader(body).ok().map(Record::Meta),
        KIND_TICK => ciborium::from_reader(body)
            .ok()
            .map(|t| Record::Tick(Box::new(t))),
        KIND_EVENT => ciborium::from_reader(body).ok().map(Record::Event),
        KIND_EPISODE => ciborium::from_reader(body).ok().map(Record::Episode),
        _ => None,
    }
}

/// Encode `record` as one frame into `out` (cleared first).
pub fn encode_frame(record: &Record, out: &mut Vec<u8>) -> io::Result<()> {
    out.clear();
    out.extend_from_slice(&[0u8; FRAME_HEADER_BYTES]);
    let r = match record {
        Record::Meta(m) => {
            out.push(KIND_META);
            ciborium::into_writer(m, &mut *out)
        }
        Record::Tick(t) => {
            out.push(KIND_TICK);
            ciborium::into_writer(&**t, &mut *out)
        }
        Record::Event(e) => {
            out.push(KIND_EVENT);
            ciborium::into_writer(e, &mut *out)
        }
        Record::Episode(e) => {
            out.push(KIND_EPISODE);
            ciborium::into_writer(e, &mut *out)
        }
    };
    r.map_err(|e| {
        io::Error::new(
            io::ErrorKind::InvalidData,
            format!("cannot encode record: {e}"),
        )
    })?;
    let len = out.len() - FRAME_HEADER_BYTES;
    if len > MAX_FRAME_BYTES as usize {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("record of {len} bytes is larger than the frame limit {MAX_FRAME_BYTES}"),
        ));
    }
    let len_bytes = (len as u32).to_le_bytes();
    let crc = frame_crc(len_bytes, &out[FRAME_HEADER_BYTES..]);
    out[0..4].copy_from_slice(&len_bytes);
    out[4..8].copy_from_slice(&crc.to_le_bytes());
    Ok(())
}

#[cfg(test)]
mod tests;
