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

use std::fs::{self, File, OpenOptions};
use std::io::{self, BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::record::Record;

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
// Writer
// ------------------------------------------------------------------------------------------

/// How the writer cuts and syncs files.
#[derive(Clone, Debug, PartialEq)]
pub struct WriterOptions {
    /// A new file is started before a record that would make the current one larger than
    /// this (0 = never rotate). Bounds what one damaged file can lose and keeps files easy
    /// to copy off an SD card. A single record larger than this still gets written, alone.
    pub max_file_bytes: u64,
    /// `fdatasync` at most this long after the first unsynced write (None = only on
    /// [`Writer::sync`] and drop): the bound on what a power loss can take.
    pub sync_interval: Option<Duration>,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            max_file_bytes: 64 * 1024 * 1024,
            sync_interval: Some(Duration::from_secs(1)),
        }
    }
}

/// Counters of a writer, for the daemon's health report and the `records_dropped` event.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct WriterStats {
    /// Records written completely (handed to the kernel).
    pub records_written: u64,
    /// Records whose write failed (disk full, I/O error); they are not in the log.
    pub records_failed: u64,
    /// Bytes of all files, headers included.
    pub bytes_written: u64,
    /// Files created (including the first).
    pub files_created: u32,
    /// `fdatasync` calls that failed.
    pub sync_errors: u64,
}

/// What the writer needs from a file; a trait so tests can make a disk that fills up.
trait LogFile: Write + Send {
    /// Cut the file back to `len` bytes and continue writing there.
    fn truncate_to(&mut self, len: u64) -> io::Result<()>;
    /// Put written data on the disk.
    fn sync_data(&mut self) -> io::Result<()>;
}

impl LogFile for File {
    fn truncate_to(&mut self, len: u64) -> io::Result<()> {
        self.set_len(len)?;
        self.seek(SeekFrom::Start(len)).map(|_| ())
    }
    fn sync_data(&mut self) -> io::Result<()> {
        File::sync_data(self)
    }
}

/// Opens the file of a given path for a new log file (never an existing one).
type Opener = Box<dyn FnMut(&Path) -> io::Result<Box<dyn LogFile>> + Send>;

fn open_real(path: &Path) -> io::Result<Box<dyn LogFile>> {
    let f = OpenOptions::new().write(true).create_new(true).open(path)?;
    Ok(Box::new(f))
}

/// Writes records into rotated log files. Not for the control-loop thread: `write` does
/// a system call (and sometimes an `fdatasync`); the daemon feeds it from a queue.
pub struct Writer {
    dir: PathBuf,
    prefix: String,
    opts: WriterOptions,
    opener: Opener,
    file: Option<Box<dyn LogFile>>,
    /// Index of the current (or last attempted) file.
    index: u32,
    /// Index the next new file gets.
    next_index: u32,
    /// Bytes known to be in the current file.
    file_bytes: u64,
    /// Reused encoding buffer: `[len][crc][payload]`.
    frame: Vec<u8>,
    /// The latest Meta record, framed, to repeat at the top of each new file.
    meta_frame: Option<Vec<u8>>,
    /// The current file exists but its header is not written yet.
    header_pending: bool,
    /// Records appended to the current file (not counting its header and Meta repeat).
    file_records: u64,
    /// When the oldest unsynced write happened.
    unsynced_since: Option<Instant>,
    stats: WriterStats,
}

impl std::fmt::Debug for Writer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Writer")
            .field("dir", &self.dir)
            .field("prefix", &self.prefix)
            .field("index", &self.index)
            .field("file_bytes", &self.file_bytes)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl Writer {
    /// Create the directory if needed and start `<prefix>-0000.xnlog` in it. Fails if that
    /// file already exists: a log is never overwritten (give each run its own prefix).
    pub fn create(dir: &Path, prefix: &str, opts: WriterOptions) -> io::Result<Writer> {
        Self::create_with(dir, prefix, opts, Box::new(open_real))
    }

    fn create_with(
        dir: &Path,
        prefix: &str,
        opts: WriterOptions,
        opener: Opener,
    ) -> io::Result<Writer> {
        if prefix.is_empty()
            || prefix.contains(['/', '\\'])
            || prefix == "."
            || prefix == ".."
            || prefix.contains('\0')
        {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("log prefix {prefix:?} must be a non-empty file name without '/'"),
            ));
        }
        fs::create_dir_all(dir).map_err(|e| {
            io::Error::new(
                e.kind(),
                format!("cannot create log directory {}: {e}", dir.display()),
            )
        })?;
        let mut w = Writer {
            dir: dir.to_path_buf(),
            prefix: prefix.to_string(),
            opts,
            opener,
            file: None,
            index: 0,
            next_index: 0,
            file_bytes: 0,
            frame: Vec::with_capacity(64 * 1024),
            meta_frame: None,
            header_pending: false,
            file_records: 0,
            unsynced_since: None,
            stats: WriterStats::default(),
        };
        w.start_file()?;
        w.ensure_header(false)?;
        Ok(w)
    }

    /// Path of the file being written now.
    pub fn current_path(&self) -> PathBuf {
        self.dir.join(file_name(&self.prefix, self.index))
    }

    /// The directory the files go to.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Counters so far.
    pub fn stats(&self) -> WriterStats {
        self.stats
    }

    /// Create the next file (empty; its header is written by [`Self::ensure_header`]).
    fn start_file(&mut self) -> io::Result<()> {
        self.file = None;
        self.file_bytes = 0;
        self.file_records = 0;
        self.index = self.next_index;
        let after = self
            .next_index
            .checked_add(1)
            .ok_or_else(|| io::Error::other("log file index overflow (u32)"))?;
        let path = self.current_path();
        let f = (self.opener)(&path).map_err(|e| {
            io::Error::new(
                e.kind(),
                format!("cannot create log file {}: {e}", path.display()),
            )
        })?;
        // Only a file that exists moves the numbering on (no gaps after a failed create).
        self.next_index = after;
        self.stats.files_created += 1;
        self.file = Some(f);
        self.header_pending = true;
        Ok(())
    }

    /// Write the header of a new file, followed by the latest Meta unless the record about
    /// to be written is a Meta itself, as one unit: after a failure the file is cut back
    /// to empty and the next write tries again (or, if even that fails, starts a new file),
    /// so a full disk does not leave a trail of half-made files.
    fn ensure_header(&mut self, record_is_meta: bool) -> io::Result<()> {
        if !self.header_pending {
            return Ok(());
        }
        let Some(f) = self.file.as_mut() else {
            return Err(io::Error::other("no open log file"));
        };
        let mut head = header_bytes().to_vec();
        if let (false, Some(meta)) = (record_is_meta, self.meta_frame.as_ref()) {
            head.extend_from_slice(meta);
        }
        let mut written = 0u64;
        match write_counted(f.as_mut(), &head, &mut written) {
            Ok(()) => {
                self.file_bytes = written;
                self.stats.bytes_written += written;
                self.header_pending = false;
                self.mark_unsynced();
                Ok(())
            }
            Err(e) => {
                if written != 0 && f.truncate_to(0).is_err() {
                    self.file = None;
                }
                Err(e)
            }
        }
    }

    /// Append one complete frame to the current file; on failure cut the torn part off.
    fn append(&mut self, frame: &[u8]) -> io::Result<()> {
        let Some(f) = self.file.as_mut() else {
            return Err(io::Error::other("no open log file"));
        };
        let start = self.file_bytes;
        let mut written = start;
        match write_counted(f.as_mut(), frame, &mut written) {
            Ok(()) => {
                self.file_bytes = written;
                self.file_records += 1;
                self.stats.bytes_written += frame.len() as u64;
                self.mark_unsynced();
                Ok(())
            }
            Err(e) => {
                if written != start && f.truncate_to(start).is_err() {
                    // Cannot cut the torn frame off: nothing more may go into this file
                    // (the reader stops at the torn frame), so the next write starts a
                    // new one.
                    self.file = None;
                }
                Err(e)
            }
        }
    }

    fn mark_unsynced(&mut self) {
        if self.unsynced_since.is_none() {
            self.unsynced_since = Some(Instant::now());
        }
    }

    /// Write one record. On error (disk full, I/O error) the record is not in the log,
    /// the log stays readable, `stats().records_failed` counts it, and later writes try
    /// again. Never panics.
    pub fn write(&mut self, record: &Record) -> io::Result<()> {
        let r = self.write_inner(record);
        match &r {
            Ok(()) => self.stats.records_written += 1,
            Err(_) => self.stats.records_failed += 1,
        }
        r
    }

    fn write_inner(&mut self, record: &Record) -> io::Result<()> {
        let mut frame = std::mem::take(&mut self.frame);
        let r = self.write_frame(record, &mut frame);
        self.frame = frame;
        r?;
        self.maybe_sync()
    }

    fn write_frame(&mut self, record: &Record, frame: &mut Vec<u8>) -> io::Result<()> {
        encode_frame(record, frame)?;
        let is_meta = matches!(record, Record::Meta(_));
        if is_meta {
            self.meta_frame = Some(frame.clone());
        }
        let len = frame.len() as u64;
        let full = self.opts.max_file_bytes != 0
            && !self.header_pending
            && self.file_bytes + len > self.opts.max_file_bytes
            && self.file_records > 0;
        if full {
            // Best effort: the file being closed is complete; put it on disk.
            if let Some(f) = self.file.as_mut() {
                if f.sync_data().is_err() {
                    self.stats.sync_errors += 1;
                }
            }
            self.file = None;
        }
        if self.file.is_none() {
            self.start_file()?;
        }
        self.ensure_header(is_meta)?;
        self.append(frame)
    }

    fn maybe_sync(&mut self) -> io::Result<()> {
        if let (Some(iv), Some(since)) = (self.opts.sync_interval, self.unsynced_since) {
            if since.elapsed() >= iv {
                return self.sync();
            }
        }
        Ok(())
    }

    /// Hand everything written to the kernel. Writes are unbuffered, so this only exists
    /// to make the intent explicit at call sites (and stays correct if a buffer is added).
    pub fn flush(&mut self) -> io::Result<()> {
        match self.file.as_mut() {
            Some(f) => f.flush(),
            None => Ok(()),
        }
    }

    /// `fdatasync` the current file: after this returns Ok, a power loss keeps every
    /// record written so far.
    pub fn sync(&mut self) -> io::Result<()> {
        self.unsynced_since = None;
        let Some(f) = self.file.as_mut() else {
            return Ok(());
        };
        f.flush()?;
        f.sync_data().inspect_err(|_| self.stats.sync_errors += 1)
    }

    /// Sync and close, returning the final counters.
    pub fn finish(mut self) -> io::Result<WriterStats> {
        self.sync()?;
        self.file = None;
        Ok(self.stats)
    }
}

impl Drop for Writer {
    fn drop(&mut self) {
        if self.file.is_some() && self.unsynced_since.is_some() {
            let _ = self.sync();
        }
    }
}

/// Write all of `buf`, adding to `pos` what actually went out, so a partial write is known.
fn write_counted(f: &mut dyn LogFile, mut buf: &[u8], pos: &mut u64) -> io::Result<()> {
    while !buf.is_empty() {
        match f.write(buf) {
            Ok(0) => return Err(io::Error::new(io::ErrorKind::WriteZero, "write returned 0")),
            Ok(n) => {
                *pos += n as u64;
                buf = &buf[n..];
            }
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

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

// ------------------------------------------------------------------------------------------
// Reader
// ------------------------------------------------------------------------------------------

/// Why a log cannot be read at all (damage inside a file is not an error: see [`ReadStats`]).
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// The path cannot be opened or read.
    #[error("{}: {err}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What the OS said (in the message, so not repeated as a `source`).
        err: io::Error,
    },
    /// A directory without any `.xnlog` file.
    #[error("{}: no .xnlog files in this directory", path.display())]
    NoLogFiles {
        /// The directory.
        path: PathBuf,
    },
    /// The file does not start with the xnav log magic.
    #[error("{}: not an xnav flight log (bad magic)", path.display())]
    NotALog {
        /// The file.
        path: PathBuf,
    },
    /// Written by a newer (or unknown) format version or encoding.
    #[error("{}: unsupported log format version {version}, encoding {encoding} (this build reads version {FORMAT_VERSION}, encoding {ENCODING_CBOR})", path.display())]
    Unsupported {
        /// The file.
        path: PathBuf,
        /// Its format version.
        version: u16,
        /// Its payload encoding.
        encoding: u16,
    },
}

/// What kind of damage ended (or skipped part of) a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DamageKind {
    /// The file ends inside its header or a frame: the writer stopped mid-write.
    Torn,
    /// A frame's length is 0 or above [`MAX_FRAME_BYTES`]: damaged bytes.
    BadLength,
    /// A frame's CRC does not match: damaged bytes.
    BadCrc,
    /// The frame is intact but its payload is not a `Record` this build knows (skipped;
    /// reading goes on).
    Undecodable,
}

/// One place where a log file is damaged.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Damage {
    /// The file.
    pub path: PathBuf,
    /// Byte offset of the frame (or header) concerned.
    pub offset: u64,
    /// What is wrong there.
    pub kind: DamageKind,
}

/// What the reader found besides the records.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ReadStats {
    /// The files read, in order.
    pub files: Vec<PathBuf>,
    /// Some file ended early (torn tail or a damaged frame): records after that point in
    /// that file were lost.
    pub truncated: bool,
    /// Frames with a bad length or CRC (each ends its file).
    pub bad_frames: u64,
    /// Intact frames whose payload could not be decoded (skipped).
    pub undecodable: u64,
    /// Where, for the report.
    pub damage: Vec<Damage>,
}

/// A whole log read into memory by [`read_log`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LogRead {
    /// Every record, in order (a Meta repeated by rotation appears once).
    pub records: Vec<Record>,
    /// Some file ended early: see [`ReadStats::truncated`].
    pub truncated: bool,
    /// Frames with a bad length or CRC.
    pub bad_frames: u64,
    /// Intact frames that could not be decoded.
    pub undecodable: u64,
    /// The files read, in order.
    pub files: Vec<PathBuf>,
    /// Where the damage is.
    pub damage: Vec<Damage>,
}

/// Read a log (one file, or a directory of rotated files) into memory.
pub fn read_log(path: impl AsRef<Path>) -> Result<LogRead, LogError> {
    let mut reader = LogReader::open(path)?;
    let mut records = Vec::new();
    for r in reader.by_ref() {
        records.push(r?);
    }
    let s = reader.into_stats();
    Ok(LogRead {
        records,
        truncated: s.truncated,
        bad_frames: s.bad_frames,
        undecodable: s.undecodable,
        files: s.files,
        damage: s.damage,
    })
}

/// The log files of `path`, in reading order: the file itself, or the `.xnlog` files of
/// a directory sorted by prefix and then by rotation index (numerically).
pub fn log_files(path: &Path) -> Result<Vec<PathBuf>, LogError> {
    let io_err = |err| LogError::Io {
        path: path.to_path_buf(),
        err,
    };
    let md = fs::metadata(path).map_err(io_err)?;
    if !md.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut files: Vec<(String, u64, PathBuf)> = Vec::new();
    for entry in fs::read_dir(path).map_err(io_err)? {
        let entry = entry.map_err(io_err)?;
        let p = entry.path();
        if p.extension().and_then(|e| e.to_str()) != Some(EXTENSION) || p.is_dir() {
            continue;
        }
        let stem = p
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let key = match stem.rsplit_once('-') {
            Some((pre, idx)) if !idx.is_empty() && idx.bytes().all(|b| b.is_ascii_digit()) => {
                (pre.to_string(), idx.parse::<u64>().unwrap_or(u64::MAX))
            }
            _ => (stem, 0),
        };
        files.push((key.0, key.1, p));
    }
    if files.is_empty() {
        return Err(LogError::NoLogFiles {
            path: path.to_path_buf(),
        });
    }
    files.sort();
    Ok(files.into_iter().map(|f| f.2).collect())
}

/// One open file being read frame by frame.
struct FileFrames {
    path: PathBuf,
    r: BufReader<File>,
    offset: u64,
    first: bool,
}

/// Streaming reader: yields records one by one, holding one frame in memory, so logs
/// of any size can be read. Damage ends the damaged file (see [`ReadStats`]) and reading
/// goes on with the next file; an `Err` item (I/O error, a file that is not a log) ends
/// the iteration.
pub struct LogReader {
    files: Vec<PathBuf>,
    next_file: usize,
    cur: Option<FileFrames>,
    payload: Vec<u8>,
    last_meta: Option<Record>,
    stats: ReadStats,
    failed: bool,
}

impl LogReader {
    /// Open a log file or a directory of rotated files.
    pub fn open(path: impl AsRef<Path>) -> Result<LogReader, LogError> {
        let files = log_files(path.as_ref())?;
        Ok(LogReader {
            files,
            next_file: 0,
            cur: None,
            payload: Vec::new(),
            last_meta: None,
            stats: ReadStats::default(),
            failed: false,
        })
    }

    /// What was found so far (complete once the iterator has returned `None`).
    pub fn stats(&self) -> &ReadStats {
        &self.stats
    }

    /// The final statistics.
    pub fn into_stats(self) -> ReadStats {
        self.stats
    }

    fn damage(&mut self, path: &Path, offset: u64, kind: DamageKind) {
        match kind {
            DamageKind::Torn => self.stats.truncated = true,
            DamageKind::BadLength | DamageKind::BadCrc => {
                self.stats.truncated = true;
                self.stats.bad_frames += 1;
            }
            DamageKind::Undecodable => self.stats.undecodable += 1,
        }
        self.stats.damage.push(Damage {
            path: path.to_path_buf(),
            offset,
            kind,
        });
    }

    /// Open the next file and check its header. Ok(None): no more files.
    fn open_next_file(&mut self) -> Result<Option<()>, LogError> {
        loop {
            let Some(path) = self.files.get(self.next_file).cloned() else {
                return Ok(None);
            };
            self.next_file += 1;
            let io_err = |err| LogError::Io {
                path: path.clone(),
                err,
            };
            let f = File::open(&path).map_err(io_err)?;
            let mut r = BufReader::with_capacity(256 * 1024, f);
            self.stats.files.push(path.clone());
            let mut h = [0u8; HEADER_BYTES];
            let n = read_full(&mut r, &mut h).map_err(io_err)?;
            if n < HEADER_BYTES {
                // Torn header: fine if what is there is a prefix of a valid header, or
                // zeros (a power loss on a freshly created file).
                let valid = header_bytes();
                if h[..n] == valid[..n] || h[..n].iter().all(|&b| b == 0) {
                    self.damage(&path, 0, DamageKind::Torn);
                    continue;
                }
                return Err(LogError::NotALog { path });
            }
            if h[0..8] != MAGIC {
                if h.iter().all(|&b| b == 0) {
                    self.damage(&path, 0, DamageKind::Torn);
                    continue;
                }
                return Err(LogError::NotALog { path });
            }
            let version = u16::from_le_bytes([h[8], h[9]]);
            let encoding = u16::from_le_bytes([h[10], h[11]]);
            if version != FORMAT_VERSION || encoding != ENCODING_CBOR {
                return Err(LogError::Unsupported {
                    path,
                    version,
                    encoding,
                });
            }
            self.cur = Some(FileFrames {
                path,
                r,
                offset: HEADER_BYTES as u64,
                first: true,
            });
            return Ok(Some(()));
        }
    }

    /// Next record from the current file. Ok(None): this file is done (end or damage).
    fn next_in_file(&mut self) -> Result<Option<Record>, LogError> {
        loop {
            let Some(cur) = self.cur.as_mut() else {
                return Ok(None);
            };
            let path = cur.path.clone();
            let io_err = |err| LogError::Io {
                path: path.clone(),
                err,
            };
            let offset = cur.offset;
            let mut fh = [0u8; FRAME_HEADER_BYTES];
            let n = read_full(&mut cur.r, &mut fh).map_err(io_err)?;
            if n == 0 {
                return Ok(None);
            }
            if n < FRAME_HEADER_BYTES {
                self.damage(&path, offset, DamageKind::Torn);
                return Ok(None);
            }
            let len_bytes = [fh[0], fh[1], fh[2], fh[3]];
            let len = u32::from_le_bytes(len_bytes);
            let crc = u32::from_le_bytes([fh[4], fh[5], fh[6], fh[7]]);
            if len == 0 || len > MAX_FRAME_BYTES {
                self.damage(&path, offset, DamageKind::BadLength);
                return Ok(None);
            }
            self.payload.resize(len as usize, 0);
            let n = read_full(&mut cur.r, &mut self.payload).map_err(io_err)?;
            if n < len as usize {
                self.damage(&path, offset, DamageKind::Torn);
                return Ok(None);
            }
            if frame_crc(len_bytes, &self.payload) != crc {
                self.damage(&path, offset, DamageKind::BadCrc);
                return Ok(None);
            }
            cur.offset += (FRAME_HEADER_BYTES + len as usize) as u64;
            let first = std::mem::replace(&mut cur.first, false);
            match decode_payload(&self.payload) {
                Some(rec) => {
                    if let Record::Meta(_) = rec {
                        if first && self.last_meta.as_ref() == Some(&rec) {
                            // The rotation repeat of the Meta in force.
                            continue;
                        }
                        self.last_meta = Some(rec.clone());
                    }
                    return Ok(Some(rec));
                }
                None => {
                    self.damage(&path, offset, DamageKind::Undecodable);
                    continue;
                }
            }
        }
    }
}

impl Iterator for LogReader {
    type Item = Result<Record, LogError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        loop {
            if self.cur.is_none() {
                match self.open_next_file() {
                    Ok(Some(())) => {}
                    Ok(None) => return None,
                    Err(e) => {
                        self.failed = true;
                        return Some(Err(e));
                    }
                }
            }
            match self.next_in_file() {
                Ok(Some(rec)) => return Some(Ok(rec)),
                Ok(None) => self.cur = None,
                Err(e) => {
                    self.failed = true;
                    self.cur = None;
                    return Some(Err(e));
                }
            }
        }
    }
}

/// Read until `buf` is full or the end of the input; returns how much was read.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests;
