//! The writer: records into rotated log files, crash-tolerant (see the module above for
//! the format and the guarantees).

use std::fs::{self, File, OpenOptions};
use std::io::{self, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::{encode_frame, file_name, header_bytes};
use crate::record::Record;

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
pub(super) trait LogFile: Write + Send {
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
pub(super) type Opener = Box<dyn FnMut(&Path) -> io::Result<Box<dyn LogFile>> + Send>;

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
    pub(super) unsynced_since: Option<Instant>,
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

    pub(super) fn create_with(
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
