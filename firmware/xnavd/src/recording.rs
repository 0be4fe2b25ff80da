//! The flight recorder: every tick (and every event) written off the loop thread.
//!
//! The loop fills a fixed-size [`TickSnapshot`] (no `Vec`, no `String`) taken from a pool
//! of boxes allocated at start-up, and pushes it into a bounded lock-free queue; the
//! recorder thread turns it into a [`TickRecord`] (allocating there is fine), writes it
//! with [`xnav_proto::recorder::Writer`] and gives the box back to the pool. If the
//! writer falls behind and the pool is empty, the tick is dropped — the loop never waits —
//! and the drop is counted and written to the log as a `records_dropped` event as soon as
//! the writer catches up. Write errors (disk full) are counted, logged at most every 10 s,
//! and recorded as a `recorder_errors` event once writing works again.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use xnav_proto::record::{EventRecord, LogMeta, Record};
use xnav_proto::recorder::{Writer, WriterOptions, WriterStats};

use crate::slots::{spsc, SpscReceiver, SpscSender};
pub use xnav_logic::control::TickSnapshot;
use xnav_logic::ports::TickSink;

/// Capacity of an event's detail text (bytes; longer is cut).
pub const EVENT_DETAIL_CAP: usize = 160;
/// Events the loop can queue before they are dropped (counted like ticks).
pub const EVENT_QUEUE_LEN: usize = 64;

/// An event from the loop, in fixed-size fields.
#[derive(Clone, Debug)]
pub struct EventSnapshot {
    /// Time since the loop started (µs).
    pub t_us: u64,
    /// Machine-readable name (`link_lost`, `mode`, `safety`, `camera_stalled`, ...).
    pub name: &'static str,
    /// Human-readable detail.
    pub detail: heapless::String<EVENT_DETAIL_CAP>,
}

/// Counters shared between the loop's side, the writer thread and the health report.
#[derive(Debug, Default)]
pub struct RecorderStats {
    /// Ticks dropped because the pool was empty (writer behind).
    pub ticks_dropped: AtomicU64,
    /// Events dropped because their queue was full.
    pub events_dropped: AtomicU64,
    /// Records written.
    pub records_written: AtomicU64,
    /// Records whose write failed.
    pub records_failed: AtomicU64,
}

/// The loop's end of the recorder: never blocks, never allocates.
pub struct RecorderTx {
    free: SpscReceiver<Box<TickSnapshot>>,
    full: SpscSender<Box<TickSnapshot>>,
    events: SpscSender<EventSnapshot>,
    stats: Arc<RecorderStats>,
    ticks_enabled: bool,
}

impl RecorderTx {
    /// Fill a pooled snapshot with `fill` and queue it. Returns `false` (and counts a drop)
    /// if the pool is empty because the writer is behind.
    pub fn push_tick(&mut self, fill: impl FnOnce(&mut TickSnapshot)) -> bool {
        if !self.ticks_enabled {
            return false;
        }
        let Some(mut b) = self.free.try_pop() else {
            self.stats.ticks_dropped.fetch_add(1, Ordering::Relaxed);
            return false;
        };
        fill(&mut b);
        match self.full.try_push(b) {
            Ok(()) => true,
            Err(_b) => {
                // Cannot happen (the queue holds the whole pool); if it did, the box is
                // lost to the pool, which only shrinks it.
                self.stats.ticks_dropped.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Queue an event; `detail` is formatted into a fixed buffer (cut when too long).
    pub fn event(
        &mut self,
        t_us: u64,
        name: &'static str,
        detail: core::fmt::Arguments<'_>,
    ) -> bool {
        let mut d = heapless::String::<EVENT_DETAIL_CAP>::new();
        let _ = core::fmt::write(&mut d, detail);
        let ok = self
            .events
            .try_push(EventSnapshot {
                t_us,
                name,
                detail: d,
            })
            .is_ok();
        if !ok {
            self.stats.events_dropped.fetch_add(1, Ordering::Relaxed);
        }
        ok
    }

    /// The counters.
    pub fn stats(&self) -> &Arc<RecorderStats> {
        &self.stats
    }
}

impl TickSink for RecorderTx {
    fn push_tick(&mut self, fill: &mut dyn FnMut(&mut TickSnapshot)) -> bool {
        RecorderTx::push_tick(self, |s| fill(s))
    }

    fn event(&mut self, t_us: u64, name: &'static str, detail: core::fmt::Arguments<'_>) -> bool {
        RecorderTx::event(self, t_us, name, detail)
    }
}

/// How the recorder writes.
#[derive(Clone, Debug)]
pub struct RecorderOptions {
    /// Directory of the log.
    pub dir: PathBuf,
    /// File name prefix (one per run: files are never overwritten).
    pub prefix: String,
    /// Snapshots in the pool = ticks the queue can hold.
    pub queue_len: usize,
    /// Writer rotation and sync.
    pub writer: WriterOptions,
    /// Bound on all `*.xnlog` files in `dir` together (bytes): the oldest are deleted
    /// first, at start-up and whenever the log moves on to a new file. `None` = no bound.
    pub max_total_bytes: Option<u64>,
}

/// Delete the oldest `*.xnlog` files in `dir` (by modification time, then name) until the
/// rest take at most `budget` bytes; `keep` is never deleted. Returns (files deleted, bytes
/// freed). Other files are not touched.
pub fn prune_logs(dir: &Path, budget: u64, keep: Option<&Path>) -> std::io::Result<(usize, u64)> {
    let mut files = Vec::new();
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        let p = e.path();
        if p.extension().is_some_and(|x| x == "xnlog") {
            let m = e.metadata()?;
            if m.is_file() {
                files.push((m.modified()?, p, m.len()));
            }
        }
    }
    files.sort();
    let mut total: u64 = files.iter().map(|f| f.2).sum();
    let (mut n, mut freed) = (0, 0);
    for (_, p, len) in &files {
        if total <= budget {
            break;
        }
        if keep.is_some_and(|k| k == p) {
            continue;
        }
        std::fs::remove_file(p)?;
        total -= len;
        freed += len;
        n += 1;
    }
    Ok((n, freed))
}

/// The recorder thread; dropping or [`Recorder::finish`] drains the queue and closes the log.
pub struct Recorder {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<WriterStats>>,
    stats: Arc<RecorderStats>,
    path: PathBuf,
}

impl Recorder {
    /// Create the log (fails with the directory in the message if it cannot), write `meta`
    /// as its first record, allocate the pool and start the writer thread.
    pub fn start(opts: RecorderOptions, meta: LogMeta) -> anyhow::Result<(Recorder, RecorderTx)> {
        // Room for this run's first file within the total budget.
        let prune = opts.max_total_bytes.map(|max| {
            let budget = max.saturating_sub(opts.writer.max_file_bytes);
            (opts.dir.clone(), budget)
        });
        if let Some((dir, budget)) = &prune {
            match prune_logs(dir, *budget, None) {
                Ok((0, _)) => {}
                Ok((n, b)) => tracing::info!(
                    "recorder: deleted the {n} oldest logs ({} MiB) to stay within recorder.max_total_mb",
                    b / (1024 * 1024)
                ),
                Err(e) => tracing::warn!("recorder: cannot prune {}: {e}", dir.display()),
            }
        }
        let mut writer = Writer::create(&opts.dir, &opts.prefix, opts.writer.clone())
            .with_context(|| {
                format!("recorder.dir: cannot start a log in {}", opts.dir.display())
            })?;
        writer
            .write(&Record::Meta(meta))
            .with_context(|| format!("recorder.dir: cannot write to {}", opts.dir.display()))?;
        let path = writer.current_path();
        Self::spawn(Some(writer), opts.queue_len, path, prune)
    }

    /// No log file: the thread only logs the loop's events through `tracing` (the loop
    /// itself never logs). Ticks pushed are ignored.
    pub fn events_only() -> anyhow::Result<(Recorder, RecorderTx)> {
        Self::spawn(None, 2, PathBuf::new(), None)
    }

    fn spawn(
        writer: Option<Writer>,
        queue_len: usize,
        path: PathBuf,
        prune: Option<(PathBuf, u64)>,
    ) -> anyhow::Result<(Recorder, RecorderTx)> {
        let ticks_enabled = writer.is_some();
        let n = queue_len.max(2);
        let (mut free_tx, free_rx) = spsc(n);
        let (full_tx, full_rx) = spsc(n);
        let (ev_tx, ev_rx) = spsc(EVENT_QUEUE_LEN);
        if ticks_enabled {
            for _ in 0..n {
                if free_tx.try_push(TickSnapshot::new_boxed()).is_err() {
                    unreachable!("pool fits its queue");
                }
            }
        }
        let stats = Arc::new(RecorderStats::default());
        let stop = Arc::new(AtomicBool::new(false));
        let worker = Worker {
            writer,
            free: free_tx,
            full: full_rx,
            events: ev_rx,
            stats: stats.clone(),
            reported_ticks_dropped: 0,
            reported_events_dropped: 0,
            reported_failed: 0,
            last_error_log: None,
            prune,
            current: path.clone(),
            since_check: 0,
        };
        let stop2 = stop.clone();
        let thread = std::thread::Builder::new()
            .name("xnav-recorder".into())
            .spawn(move || {
                if let Err(msg) =
                    crate::sched::lower_thread_priority(crate::sched::helper_nice::RECORDER)
                {
                    tracing::warn!("{msg}");
                }
                worker.run(&stop2)
            })
            .context("starting the recorder thread")?;
        Ok((
            Recorder {
                stop,
                thread: Some(thread),
                stats: stats.clone(),
                path,
            },
            RecorderTx {
                free: free_rx,
                full: full_tx,
                events: ev_tx,
                stats,
                ticks_enabled,
            },
        ))
    }

    /// The first file of the log.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The counters.
    pub fn stats(&self) -> &Arc<RecorderStats> {
        &self.stats
    }

    /// Drain what is queued, close the log, return the writer's counters.
    pub fn finish(mut self) -> WriterStats {
        self.stop_and_join()
    }

    fn stop_and_join(&mut self) -> WriterStats {
        self.stop.store(true, Ordering::SeqCst);
        self.thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or_default()
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if self.thread.is_some() {
            self.stop_and_join();
        }
    }
}

/// The loop's events in the daemon's log (journald): faults as warnings, the rest as info.
fn log_event(ev: &EventSnapshot) {
    let t = ev.t_us as f64 / 1e6;
    // Journal fields (XNAV_EVENT, XNAV_MODE, XNAV_RULE); absent ones are not written.
    let (mode, rule) = crate::logging::event_fields(ev.name, &ev.detail);
    let event = ev.name;
    match ev.name {
        "camera_stalled" | "frame_rejected" | "overrun" | "link_lost" | "autopilot_lost"
        | "pilot_override" | "failsafe_land" | "failsafe_rtl" => {
            tracing::warn!(event, mode, rule, "[{t:.3} s] {}: {}", ev.name, ev.detail)
        }
        "safety" if !ev.detail.contains("-> nominal") => {
            tracing::warn!(event, mode, rule, "[{t:.3} s] {}: {}", ev.name, ev.detail)
        }
        _ => tracing::info!(event, mode, rule, "[{t:.3} s] {}: {}", ev.name, ev.detail),
    }
}

struct Worker {
    writer: Option<Writer>,
    free: SpscSender<Box<TickSnapshot>>,
    full: SpscReceiver<Box<TickSnapshot>>,
    events: SpscReceiver<EventSnapshot>,
    stats: Arc<RecorderStats>,
    reported_ticks_dropped: u64,
    reported_events_dropped: u64,
    reported_failed: u64,
    last_error_log: Option<Instant>,
    /// `recorder.max_total_mb`: the directory and the budget for finished files.
    prune: Option<(PathBuf, u64)>,
    /// The file being written (a change means the writer moved on: prune).
    current: PathBuf,
    since_check: u32,
}

impl Worker {
    /// After the writer moved on to a new file, delete the oldest beyond the budget.
    fn prune_after_rotation(&mut self) {
        let (Some((dir, budget)), Some(w)) = (&self.prune, &self.writer) else {
            return;
        };
        let now = w.current_path();
        if now == self.current {
            return;
        }
        match prune_logs(dir, *budget, Some(&now)) {
            Ok((0, _)) => {}
            Ok((n, b)) => tracing::info!(
                "recorder: deleted the {n} oldest logs ({b} bytes) to stay within recorder.max_total_mb"
            ),
            Err(e) => tracing::warn!("recorder: cannot prune {}: {e}", dir.display()),
        }
        self.current = now;
    }

    fn run(mut self, stop: &AtomicBool) -> WriterStats {
        loop {
            // Read the flag before draining: whatever was queued before stop is written.
            let stopping = stop.load(Ordering::SeqCst) || self.full.is_disconnected();
            let did = self.drain();
            if stopping {
                self.drain();
                self.report_drops(0);
                let Some(mut w) = self.writer.take() else {
                    return WriterStats::default();
                };
                let _ = w.flush();
                return match w.finish() {
                    Ok(s) => s,
                    Err(e) => {
                        tracing::warn!("recorder: closing the log: {e}");
                        WriterStats::default()
                    }
                };
            }
            if did == 0 {
                std::thread::sleep(Duration::from_millis(5));
            }
        }
    }

    /// Write everything queued; returns how many records.
    fn drain(&mut self) -> usize {
        let mut n = 0;
        while let Some(ev) = self.events.try_pop() {
            log_event(&ev);
            let rec = Record::Event(EventRecord {
                t_us: ev.t_us,
                name: ev.name.to_string(),
                detail: ev.detail.as_str().to_string(),
            });
            self.write(&rec);
            n += 1;
        }
        let mut last_t = 0;
        while let Some(snap) = self.full.try_pop() {
            last_t = snap.t_us;
            let rec = Record::Tick(Box::new(snap.to_record()));
            // Back to the pool before the write: the loop gets it back sooner.
            if self.free.try_push(snap).is_err() {
                unreachable!("pool fits its queue");
            }
            self.write(&rec);
            n += 1;
        }
        if n > 0 {
            self.report_drops(last_t);
        }
        n
    }

    fn write(&mut self, rec: &Record) {
        let Some(writer) = self.writer.as_mut() else {
            return;
        };
        match writer.write(rec) {
            Ok(()) => {
                self.stats.records_written.fetch_add(1, Ordering::Relaxed);
                self.since_check += 1;
                if self.since_check >= 64 {
                    self.since_check = 0;
                    self.prune_after_rotation();
                }
            }
            Err(e) => {
                self.stats.records_failed.fetch_add(1, Ordering::Relaxed);
                let due = self
                    .last_error_log
                    .is_none_or(|t| t.elapsed() >= Duration::from_secs(10));
                if due {
                    self.last_error_log = Some(Instant::now());
                    tracing::error!(
                        "recorder: write failed ({} so far): {e}",
                        self.stats.records_failed.load(Ordering::Relaxed)
                    );
                }
            }
        }
    }

    /// Write `records_dropped` / `recorder_errors` events for counters that moved.
    fn report_drops(&mut self, t_us: u64) {
        let ticks = self.stats.ticks_dropped.load(Ordering::Relaxed);
        let events = self.stats.events_dropped.load(Ordering::Relaxed);
        if ticks != self.reported_ticks_dropped || events != self.reported_events_dropped {
            let rec = Record::Event(EventRecord {
                t_us,
                name: "records_dropped".into(),
                detail: format!(
                    "{} ticks and {} events dropped since start (writer behind)",
                    ticks, events
                ),
            });
            self.reported_ticks_dropped = ticks;
            self.reported_events_dropped = events;
            tracing::warn!("recorder: {ticks} ticks, {events} events dropped so far");
            self.write(&rec);
        }
        let failed = self.stats.records_failed.load(Ordering::Relaxed);
        if failed != self.reported_failed {
            let rec = Record::Event(EventRecord {
                t_us,
                name: "recorder_errors".into(),
                detail: format!("{failed} records could not be written since start"),
            });
            // Only counts as reported once this event itself made it to the log.
            let before = self.stats.records_failed.load(Ordering::Relaxed);
            self.write(&rec);
            if self.stats.records_failed.load(Ordering::Relaxed) == before {
                self.reported_failed = failed;
            }
        }
    }
}

#[cfg(test)]
mod prune_tests {
    use super::*;

    #[test]
    fn the_oldest_logs_go_first_until_the_rest_fit() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        for (i, name) in [
            "xnavd-100-0000.xnlog",
            "xnavd-200-0000.xnlog",
            "xnavd-300-0000.xnlog",
        ]
        .iter()
        .enumerate()
        {
            std::fs::write(d.join(name), vec![0u8; 1000]).unwrap();
            let t = std::time::SystemTime::UNIX_EPOCH + Duration::from_secs(1_000 + i as u64);
            std::fs::File::options()
                .write(true)
                .open(d.join(name))
                .unwrap()
                .set_modified(t)
                .unwrap();
        }
        std::fs::write(d.join("notes.txt"), vec![0u8; 5000]).unwrap();
        // 3000 bytes of logs, budget 2500: the oldest goes.
        assert_eq!(prune_logs(d, 2500, None).unwrap(), (1, 1000));
        assert!(!d.join("xnavd-100-0000.xnlog").exists());
        // The kept file survives even when it is the oldest left.
        let keep = d.join("xnavd-200-0000.xnlog");
        assert_eq!(prune_logs(d, 0, Some(&keep)).unwrap(), (1, 1000));
        assert!(keep.exists() && d.join("notes.txt").exists());
        assert_eq!(prune_logs(d, 10_000, None).unwrap(), (0, 0));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use xnav_policy::{CAM_LEN, DEPTH_LEN};
    use xnav_proto::record::TickRecord;
    use xnav_proto::recorder::read_log;

    fn meta() -> LogMeta {
        LogMeta {
            writer: "xnavd".into(),
            version: "test".into(),
            model_path: "m.onnx".into(),
            model_meta: serde_json::json!({}),
            rate_hz: 60.0,
            input_decimation: 1,
            start_unix_us: 0,
            world: None,
            kernels: None,
        }
    }

    fn opts(dir: &Path, queue_len: usize) -> RecorderOptions {
        RecorderOptions {
            dir: dir.to_path_buf(),
            prefix: "t".into(),
            queue_len,
            writer: WriterOptions::default(),
            max_total_bytes: None,
        }
    }

    #[test]
    fn ticks_and_events_reach_the_log_in_order_with_every_field() {
        let dir = tempfile::tempdir().unwrap();
        let (rec, mut tx) = Recorder::start(opts(dir.path(), 8), meta()).unwrap();
        for k in 0..20u64 {
            while !tx.push_tick(|s| {
                s.tick = k;
                s.t_us = k * 16_667;
                s.has_input = k % 2 == 0;
                s.depth_input[7] = k as f32;
                s.head_shap[2][13] = -(k as f32);
                s.shap_cam[1][499] = 0.5;
                s.depth_min_m = f32::INFINITY;
                s.policy_text.clear();
                let _ = s.policy_text.push_str("speed up");
                s.safety = "nominal";
                s.mode = "navigate";
            }) {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        assert!(tx.event(5, "mode", format_args!("navigate after {} s", 1.5)));
        drop(tx);
        let stats = rec.finish();
        assert!(stats.records_written >= 22);
        let log = read_log(dir.path()).unwrap();
        assert!(matches!(log.records[0], Record::Meta(_)));
        let ticks: Vec<&TickRecord> = log
            .records
            .iter()
            .filter_map(|r| match r {
                Record::Tick(t) => Some(&**t),
                _ => None,
            })
            .collect();
        assert_eq!(ticks.len(), 20);
        for (k, t) in ticks.iter().enumerate() {
            assert_eq!(t.tick, k as u64);
            assert_eq!(t.depth_input.is_some(), k % 2 == 0);
            if let Some(d) = &t.depth_input {
                assert_eq!(d.len(), DEPTH_LEN);
                assert_eq!(d[7], k as f32);
            }
            assert_eq!(t.head_shap.len(), 3);
            assert_eq!(t.head_shap[2][13], -(k as f32));
            assert_eq!(t.shap_cam[1].len(), CAM_LEN);
            assert_eq!(t.depth_min_m, f32::INFINITY);
            assert_eq!(t.text, "speed up");
            assert_eq!(t.policy_text.as_deref(), Some("speed up"));
            assert_eq!(t.override_text, None);
            assert_eq!(t.mode, "navigate");
        }
        assert!(log.records.iter().any(|r| matches!(r,
            Record::Event(e) if e.name == "mode" && e.detail == "navigate after 1.5 s")));
    }

    #[test]
    fn a_full_pool_drops_without_blocking_and_the_drop_is_recorded() {
        let dir = tempfile::tempdir().unwrap();
        let (rec, mut tx) = Recorder::start(opts(dir.path(), 2), meta()).unwrap();
        // Push far faster than any disk: some pushes must fail, none may block.
        let t0 = Instant::now();
        let mut dropped = 0;
        for k in 0..2_000u64 {
            if !tx.push_tick(|s| s.tick = k) {
                dropped += 1;
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(2), "push_tick blocked");
        assert!(dropped > 0);
        assert_eq!(tx.stats().ticks_dropped.load(Ordering::Relaxed), dropped);
        // One more tick after the writer caught up carries the drop report.
        std::thread::sleep(Duration::from_millis(100));
        assert!(tx.push_tick(|s| s.tick = 9_999));
        std::thread::sleep(Duration::from_millis(100));
        drop(tx);
        rec.finish();
        let log = read_log(dir.path()).unwrap();
        let ev = log
            .records
            .iter()
            .rev()
            .find_map(|r| match r {
                Record::Event(e) if e.name == "records_dropped" => Some(e.detail.clone()),
                _ => None,
            })
            .expect("records_dropped event");
        assert!(ev.starts_with(&format!("{dropped} ticks")), "{ev}");
    }

    #[test]
    fn an_unwritable_directory_is_a_start_up_error_naming_the_field() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("f");
        std::fs::write(&file, b"x").unwrap();
        let e = Recorder::start(opts(&file.join("sub"), 4), meta())
            .err()
            .unwrap();
        assert!(format!("{e:#}").contains("recorder.dir"), "{e:#}");
    }
}
