//! The reader: every record of a log (a file or a directory of rotated files), with the
//! damage it found counted instead of failing (see the module above for the format).

use std::fs::{self, File};
use std::io::{self, BufReader, Read};
use std::path::{Path, PathBuf};

use super::{
    decode_payload, frame_crc, header_bytes, ENCODING_CBOR, EXTENSION, FORMAT_VERSION,
    FRAME_HEADER_BYTES, HEADER_BYTES, MAGIC, MAX_FRAME_BYTES,
};
use crate::record::Record;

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
