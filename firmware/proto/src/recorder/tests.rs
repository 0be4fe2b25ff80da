use super::writer::Opener;
use super::*;
use crate::record::{EpisodeRecord, EventRecord, LogMeta, TickRecord};
use std::fs::{self, File, OpenOptions};
use std::io::{Seek, Write};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

fn meta(tag: &str) -> Record {
    Record::Meta(LogMeta {
        writer: "xnavd".into(),
        version: format!("0.1.0 {tag}"),
        model_path: "models/test-actor.onnx".into(),
        model_meta: serde_json::json!({"format": "xnav-actor/1", "depth_max_m": 10.0}),
        rate_hz: 60.0,
        input_decimation: 4,
        start_unix_us: 1_700_000_000_000_000,
        world: Some(serde_json::json!({"seed": 7, "obstacles": [[1.0, 2.0, 0.5]]})),
        kernels: Some("fused".into()),
    })
}

/// A tick with values in the ranges the daemon writes; every 4th carries the depth input.
fn tick(i: u64, with_input: bool) -> Record {
    let f = i as f32;
    Record::Tick(Box::new(TickRecord {
        tick: i,
        t_us: i * 16_667,
        episode: (i / 50) as u32,
        frame_id: i as u32 + 3,
        frame_age_ms: 12.5 + (f * 0.37).sin(),
        telemetry_age_ms: 4.0,
        autopilot_time_boot_ms: (i % 7 != 0).then_some(5_000 + i as u32 * 17),
        pos_ned: [f * 0.05, -f * 0.01, -2.0],
        vel_ned: [1.2, 0.1, -0.01],
        yaw: 0.3 + f * 1e-3,
        goal_ned: [70.0, 0.0, -2.0],
        state: [0.93, 0.5, 0.51, 0.3, 0.5, 0.52],
        depth_min_m: if i % 7 == 0 { f32::INFINITY } else { 3.7 },
        depth_mean: 0.21,
        depth_input: (with_input && i % 4 == 0).then(|| {
            (0..8000)
                .map(|k| ((k as f32) * 1.3e-4 + f * 1e-3).fract())
                .collect()
        }),
        action: vec![0.4, -0.02, 0.11 * (f * 0.1).cos()],
        reference_action: vec![0.35, 0.0, 0.0],
        head_features: (0..14).map(|k| k as f32 * 0.07).collect(),
        head_shap: (0..3)
            .map(|a| {
                (0..14)
                    .map(|k| ((a * 14 + k) as f32 - 20.0) * 1e-3)
                    .collect()
            })
            .collect(),
        shap_cam: (0..3)
            .map(|a| {
                (0..500)
                    .map(|k| ((k + a) as f32 * 0.01).sin() * 1e-2)
                    .collect()
            })
            .collect(),
        text: "keep speed, hold altitude, turn right, mainly because of the angle to the goal"
            .into(),
        command: [2.8, 0.02, 0.11],
        sent: true,
        safety: "nominal".into(),
        mode: "navigate".into(),
        tick_us: 4100,
        overrun: false,
        exact_head_shapley: None,
        exact_of_tick: None,
        policy_text: None,
        override_text: None,
    }))
}

fn sample_records(n: u64, with_input: bool) -> Vec<Record> {
    let mut v = vec![meta("a")];
    for i in 0..n {
        v.push(tick(i, with_input));
        if i == n / 2 {
            v.push(Record::Event(EventRecord {
                t_us: i * 16_667,
                name: "mode".into(),
                detail: "OFFBOARD confirmed".into(),
            }));
        }
    }
    v.push(Record::Episode(EpisodeRecord {
        episode: 0,
        seed: 42,
        outcome: "success".into(),
        time_s: 31.2,
        path_m: 71.5,
        min_obstacle_m: 2.3,
        smoothness: 0.04,
    }));
    v
}

/// Like [`sample_records`] but with small ticks (no SHAP-CAM), for the tests that
/// re-read the log once per byte.
fn small_records(n: u64) -> Vec<Record> {
    sample_records(n, false)
        .into_iter()
        .map(|r| match r {
            Record::Tick(mut t) => {
                t.shap_cam = vec![vec![0.5; 4]; 3];
                Record::Tick(t)
            }
            r => r,
        })
        .collect()
}

fn no_sync() -> WriterOptions {
    WriterOptions {
        max_file_bytes: 0,
        sync_interval: None,
    }
}

fn write_all(dir: &Path, prefix: &str, opts: WriterOptions, recs: &[Record]) -> Writer {
    let mut w = Writer::create(dir, prefix, opts).unwrap();
    for r in recs {
        w.write(r).unwrap();
    }
    w.flush().unwrap();
    w
}

#[test]
fn round_trip_is_exact_including_non_finite_floats() {
    let dir = tempfile::tempdir().unwrap();
    let recs = sample_records(40, true);
    let w = write_all(dir.path(), "flight", WriterOptions::default(), &recs);
    let stats = w.finish().unwrap();
    assert_eq!(stats.records_written, recs.len() as u64);
    assert_eq!(stats.records_failed, 0);
    assert_eq!(stats.files_created, 1);
    let path = dir.path().join("flight-0000.xnlog");
    assert_eq!(fs::metadata(&path).unwrap().len(), stats.bytes_written);
    let log = read_log(&path).unwrap();
    assert!(!log.truncated);
    assert_eq!(log.bad_frames, 0);
    assert_eq!(log.records, recs);
    // The directory form reads the same.
    assert_eq!(read_log(dir.path()).unwrap().records, recs);
    // Infinity survived (JSON would have turned it into null).
    let Record::Tick(t) = &log.records[1] else {
        panic!("expected a tick")
    };
    assert!(t.depth_min_m.is_infinite());
}

#[test]
fn every_f32_bit_pattern_class_survives() {
    let dir = tempfile::tempdir().unwrap();
    // A spread of bit patterns: subnormals, large, small, negative zero, NaN, infinities.
    let mut bits: Vec<u32> = vec![0, 0x8000_0000, 1, 0x007f_ffff, 0x7f7f_ffff, 0x7f80_0000];
    bits.push(0xff80_0000);
    let mut x: u32 = 0x1234_5678;
    for _ in 0..20_000 {
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        bits.push(x);
    }
    let vals: Vec<f32> = bits.iter().map(|&b| f32::from_bits(b)).collect();
    let mut rec = TickRecord {
        depth_input: Some(vals.clone()),
        ..TickRecord::default()
    };
    rec.depth_min_m = f32::NAN;
    let w = write_all(
        dir.path(),
        "bits",
        no_sync(),
        &[Record::Tick(Box::new(rec))],
    );
    drop(w);
    let log = read_log(dir.path()).unwrap();
    let Record::Tick(t) = &log.records[0] else {
        panic!("expected a tick")
    };
    assert!(t.depth_min_m.is_nan());
    let got = t.depth_input.as_ref().unwrap();
    for (a, b) in vals.iter().zip(got) {
        if a.is_nan() {
            assert!(b.is_nan());
        } else {
            assert_eq!(a.to_bits(), b.to_bits(), "{a:e} came back as {b:e}");
        }
    }
}

#[test]
fn rotation_splits_files_each_self_describing_and_reads_back_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let recs = sample_records(60, false);
    let opts = WriterOptions {
        max_file_bytes: 20_000,
        sync_interval: None,
    };
    let w = write_all(dir.path(), "r", opts, &recs);
    let stats = w.stats();
    drop(w);
    assert!(stats.files_created >= 3, "{stats:?}");
    let files = log_files(dir.path()).unwrap();
    assert_eq!(files.len(), stats.files_created as usize);
    for (i, f) in files.iter().enumerate() {
        assert_eq!(
            f.file_name().unwrap().to_str().unwrap(),
            file_name("r", i as u32)
        );
        // No file exceeds the limit (each record is far below it).
        assert!(fs::metadata(f).unwrap().len() <= 20_000);
        // Each file starts with the Meta record.
        let one = read_log(f).unwrap();
        assert_eq!(one.records[0], recs[0], "file {i} lacks the Meta");
    }
    let log = read_log(dir.path()).unwrap();
    assert_eq!(log.files, files);
    assert_eq!(
        log.records, recs,
        "the rotation repeats of Meta must not show"
    );
    // A new Meta mid-log is kept, and repeated from then on.
    let dir2 = tempfile::tempdir().unwrap();
    let mut recs2 = sample_records(30, false);
    recs2.push(meta("b"));
    recs2.extend((100..130).map(|i| tick(i, false)));
    let opts = WriterOptions {
        max_file_bytes: 20_000,
        sync_interval: None,
    };
    drop(write_all(dir2.path(), "r", opts, &recs2));
    let files = log_files(dir2.path()).unwrap();
    let last = read_log(files.last().unwrap()).unwrap();
    assert_eq!(last.records[0], meta("b"));
    assert_eq!(read_log(dir2.path()).unwrap().records, recs2);
}

/// Byte offsets where each frame ends, for a log written from `recs` into one file.
fn frame_ends(bytes: &[u8]) -> Vec<usize> {
    let mut ends = vec![];
    let mut off = HEADER_BYTES;
    while off < bytes.len() {
        let len = u32::from_le_bytes(bytes[off..off + 4].try_into().unwrap()) as usize;
        off += FRAME_HEADER_BYTES + len;
        ends.push(off);
    }
    assert_eq!(off, bytes.len());
    ends
}

#[test]
fn truncation_at_every_byte_keeps_every_complete_record() {
    let dir = tempfile::tempdir().unwrap();
    let recs = small_records(3);
    drop(write_all(dir.path(), "t", no_sync(), &recs));
    let full = fs::read(dir.path().join("t-0000.xnlog")).unwrap();
    let ends = frame_ends(&full);
    let cut_path = dir.path().join("cut.xnlog");
    for cut in 0..=full.len() {
        fs::write(&cut_path, &full[..cut]).unwrap();
        let log = read_log(&cut_path).unwrap_or_else(|e| panic!("cut at {cut}: {e}"));
        let complete = ends.iter().filter(|&&e| e <= cut).count();
        assert_eq!(log.records, recs[..complete], "cut at {cut}");
        let clean = cut == HEADER_BYTES || ends.contains(&cut);
        assert_eq!(log.truncated, !clean, "cut at {cut}");
        assert_eq!(log.bad_frames, 0, "cut at {cut}");
        // The streaming reader agrees.
        let streamed: Vec<Record> = LogReader::open(&cut_path)
            .unwrap()
            .map(|r| r.unwrap())
            .collect();
        assert_eq!(streamed, log.records, "cut at {cut}");
    }
}

#[test]
fn flipped_bytes_never_yield_a_wrong_record() {
    let dir = tempfile::tempdir().unwrap();
    let recs = small_records(3);
    drop(write_all(dir.path(), "f", no_sync(), &recs));
    let full = fs::read(dir.path().join("f-0000.xnlog")).unwrap();
    let ends = frame_ends(&full);
    let p = dir.path().join("flip.xnlog");
    for off in 0..full.len() {
        for mask in [0x01u8, 0x80, 0xff] {
            let mut b = full.clone();
            b[off] ^= mask;
            fs::write(&p, &b).unwrap();
            let r = read_log(&p);
            if off < HEADER_BYTES {
                // Header damage: refused with a clear error, or (reserved bytes) ignored.
                match r {
                    Err(LogError::NotALog { .. }) | Err(LogError::Unsupported { .. }) => {}
                    Ok(log) => {
                        assert!(off >= 12, "header byte {off} flip accepted");
                        assert_eq!(log.records, recs);
                    }
                    Err(e) => panic!("byte {off}: unexpected {e}"),
                }
                continue;
            }
            let log = r.unwrap_or_else(|e| panic!("byte {off}: {e}"));
            let damaged = ends.iter().filter(|&&e| e <= off).count();
            assert_eq!(
                log.records,
                recs[..damaged],
                "flip {mask:#x} at {off}: records before the damage must be intact, none after"
            );
            assert!(log.truncated, "flip at {off}");
            assert_eq!(log.damage.len(), 1, "flip at {off}");
            assert_eq!(log.damage[0].offset as usize, ends_start(&ends, damaged));
        }
    }
}

fn ends_start(ends: &[usize], k: usize) -> usize {
    if k == 0 {
        HEADER_BYTES
    } else {
        ends[k - 1]
    }
}

#[test]
fn zero_filled_tail_after_power_loss_is_detected() {
    let dir = tempfile::tempdir().unwrap();
    let recs = sample_records(5, false);
    drop(write_all(dir.path(), "z", no_sync(), &recs));
    let p = dir.path().join("z-0000.xnlog");
    let mut b = fs::read(&p).unwrap();
    b.extend(std::iter::repeat_n(0u8, 4096));
    fs::write(&p, &b).unwrap();
    let log = read_log(&p).unwrap();
    assert_eq!(log.records, recs);
    assert!(log.truncated);
    assert_eq!(log.bad_frames, 1);
    assert_eq!(log.damage[0].kind, DamageKind::BadLength);
    // A file that is nothing but zeros (created, never written back) is an empty log.
    fs::write(&p, [0u8; 4096]).unwrap();
    let log = read_log(&p).unwrap();
    assert!(log.records.is_empty() && log.truncated);
}

#[test]
fn damage_in_one_rotated_file_does_not_lose_the_next_files() {
    let dir = tempfile::tempdir().unwrap();
    let recs = sample_records(60, false);
    let opts = WriterOptions {
        max_file_bytes: 20_000,
        sync_interval: None,
    };
    drop(write_all(dir.path(), "d", opts, &recs));
    let files = log_files(dir.path()).unwrap();
    assert!(files.len() >= 3);
    let per_file: Vec<Vec<Record>> = files.iter().map(|f| read_log(f).unwrap().records).collect();
    // Tear file 1 in the middle.
    let len = fs::metadata(&files[1]).unwrap().len();
    OpenOptions::new()
        .write(true)
        .open(&files[1])
        .unwrap()
        .set_len(len / 2)
        .unwrap();
    let log = read_log(dir.path()).unwrap();
    assert!(log.truncated);
    let last_tick = |rs: &[Record]| {
        rs.iter()
            .rev()
            .find_map(|r| match r {
                Record::Tick(t) => Some(t.tick),
                _ => None,
            })
            .unwrap()
    };
    // Every record of the last file is there, after what was left of file 1.
    let n_last = per_file.last().unwrap().len() - 1; // minus its Meta repeat
    assert_eq!(
        log.records[log.records.len() - n_last..],
        per_file.last().unwrap()[1..]
    );
    assert_eq!(last_tick(&log.records), last_tick(&recs));
    assert!(log.records.len() < recs.len());
}

#[test]
fn undecodable_but_intact_frame_is_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let recs = sample_records(2, false);
    let p = dir.path().join("u-0000.xnlog");
    drop(write_all(dir.path(), "u", no_sync(), &recs[..2]));
    // Append an intact frame whose payload is not a Record, then the rest.
    let mut b = fs::read(&p).unwrap();
    // An unknown kind, and a known kind whose CBOR is not that struct.
    let junks: [&[u8]; 2] = [
        b"\x09\xa1\x64kind\x67unknown",
        b"\x02\xa1\x64tick\x67unknown",
    ];
    for junk in junks {
        let lb = (junk.len() as u32).to_le_bytes();
        b.extend_from_slice(&lb);
        b.extend_from_slice(&frame_crc(lb, junk).to_le_bytes());
        b.extend_from_slice(junk);
    }
    let mut fr = Vec::new();
    for r in &recs[2..] {
        encode_frame(r, &mut fr).unwrap();
        b.extend_from_slice(&fr);
    }
    fs::write(&p, &b).unwrap();
    let log = read_log(&p).unwrap();
    assert_eq!(log.records, recs);
    assert_eq!(log.undecodable, 2);
    assert!(!log.truncated);
}

#[test]
fn bad_paths_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let e = read_log(dir.path().join("nope.xnlog")).unwrap_err();
    assert!(matches!(e, LogError::Io { .. }), "{e}");
    assert!(e.to_string().contains("nope.xnlog"));
    let e = read_log(dir.path()).unwrap_err();
    assert!(matches!(e, LogError::NoLogFiles { .. }), "{e}");
    let p = dir.path().join("x.xnlog");
    fs::write(&p, b"{\"kind\":\"meta\"}\n this is a JSON file").unwrap();
    let e = read_log(&p).unwrap_err();
    assert!(matches!(e, LogError::NotALog { .. }), "{e}");
    let mut h = header_bytes();
    h[8] = 9;
    fs::write(&p, h).unwrap();
    let e = read_log(&p).unwrap_err();
    assert!(matches!(e, LogError::Unsupported { version: 9, .. }), "{e}");
    assert!(e.to_string().contains("version 9"));
    // The streaming reader reports the error once, then ends.
    let mut it = LogReader::open(&p).unwrap();
    assert!(matches!(it.next(), Some(Err(_))));
    assert!(it.next().is_none());
}

#[test]
fn writer_never_overwrites_and_checks_the_prefix() {
    let dir = tempfile::tempdir().unwrap();
    drop(write_all(
        dir.path(),
        "once",
        no_sync(),
        &sample_records(1, false),
    ));
    let e = Writer::create(dir.path(), "once", no_sync()).unwrap_err();
    assert_eq!(e.kind(), io::ErrorKind::AlreadyExists);
    assert!(e.to_string().contains("once-0000.xnlog"), "{e}");
    for bad in ["", "a/b", "..", "."] {
        let e = Writer::create(dir.path(), bad, no_sync()).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::InvalidInput, "{bad:?}");
    }
    // The directory is created when missing.
    let sub = dir.path().join("new/deeper");
    drop(write_all(&sub, "p", no_sync(), &sample_records(1, false)));
    assert!(sub.join("p-0000.xnlog").exists());
}

#[test]
fn directory_order_is_numeric_and_by_prefix() {
    let dir = tempfile::tempdir().unwrap();
    for n in ["b-0002", "b-10000", "b-0010", "a-0001", "b-0000"] {
        fs::write(dir.path().join(format!("{n}.xnlog")), b"").unwrap();
    }
    fs::write(dir.path().join("notes.txt"), b"x").unwrap();
    let names: Vec<String> = log_files(dir.path())
        .unwrap()
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        ["a-0001", "b-0000", "b-0002", "b-0010", "b-10000"].map(|n| format!("{n}.xnlog"))
    );
}

/// A disk that holds `budget` more bytes across all files, then says ENOSPC (after a
/// short write, like a real full disk).
struct FullDisk {
    f: File,
    budget: Arc<AtomicU64>,
    fail_truncate: bool,
}

impl Write for FullDisk {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let left = self.budget.load(Ordering::SeqCst);
        if left == 0 {
            return Err(io::Error::from_raw_os_error(28)); // ENOSPC
        }
        let n = (buf.len() as u64).min(left) as usize;
        let n = self.f.write(&buf[..n])?;
        self.budget.fetch_sub(n as u64, Ordering::SeqCst);
        Ok(n)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.f.flush()
    }
}

impl LogFile for FullDisk {
    fn truncate_to(&mut self, len: u64) -> io::Result<()> {
        if self.fail_truncate {
            return Err(io::Error::from_raw_os_error(5));
        }
        let cur = self.f.stream_position()?;
        self.f.truncate_to(len)?;
        // Cut bytes are free space again.
        self.budget.fetch_add(cur - len, Ordering::SeqCst);
        Ok(())
    }
    fn sync_data(&mut self) -> io::Result<()> {
        Ok(())
    }
}

fn full_disk_writer(dir: &Path, budget: &Arc<AtomicU64>, fail_truncate: bool) -> Writer {
    let b = budget.clone();
    let opener: Opener = Box::new(move |p: &Path| {
        let f = OpenOptions::new().write(true).create_new(true).open(p)?;
        Ok(Box::new(FullDisk {
            f,
            budget: b.clone(),
            fail_truncate,
        }) as Box<dyn LogFile>)
    });
    Writer::create_with(dir, "full", no_sync(), opener).unwrap()
}

#[test]
fn disk_full_is_a_countable_error_and_the_log_stays_readable() {
    for fail_truncate in [false, true] {
        let dir = tempfile::tempdir().unwrap();
        let budget = Arc::new(AtomicU64::new(10_000));
        let mut w = full_disk_writer(dir.path(), &budget, fail_truncate);
        let recs = sample_records(40, false);
        let mut ok = vec![];
        let mut failed = 0;
        for (i, r) in recs.iter().enumerate() {
            if i == 25 {
                // Space freed (old logs deleted): writing goes on.
                budget.store(1 << 30, Ordering::SeqCst);
            }
            match w.write(r) {
                Ok(()) => ok.push(r.clone()),
                Err(e) => {
                    assert_eq!(e.raw_os_error(), Some(28), "{e}");
                    failed += 1;
                }
            }
        }
        let s = w.stats();
        assert!(failed > 0);
        assert_eq!(s.records_failed, failed);
        assert_eq!(s.records_written, ok.len() as u64);
        drop(w);
        let log = read_log(dir.path()).unwrap();
        assert_eq!(log.records, ok, "fail_truncate={fail_truncate}");
        assert_eq!(log.bad_frames, 0);
        // With a working truncate the torn frame is cut off and no damage remains;
        // without, the torn file ends early and the writer went on in a new file.
        assert_eq!(log.truncated, fail_truncate);
        assert_eq!(log.files.len() > 1, fail_truncate);
    }
}

#[test]
fn sync_interval_syncs_and_finish_reports() {
    let dir = tempfile::tempdir().unwrap();
    let opts = WriterOptions {
        max_file_bytes: 0,
        sync_interval: Some(Duration::ZERO),
    };
    let w = write_all(dir.path(), "s", opts, &sample_records(5, false));
    assert!(w.unsynced_since.is_none());
    let s = w.finish().unwrap();
    assert_eq!(s.sync_errors, 0);
    assert_eq!(s.records_written, 8);
}
