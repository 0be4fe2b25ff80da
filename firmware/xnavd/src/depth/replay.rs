//! A camera made of a flight log: the recorded 80x100 network inputs, at their recorded
//! pace (for flying a recorded flight open-loop, bench tests, and the HIL fault matrix).
//!
//! The log stores network inputs (`1 - d/d_max`, 0..1), not raw z16. They are turned back
//! into an 80x100 frame with 65535 steps over `0..d_max` (raw 0 stays "no return" only
//! for inputs of exactly 0 = far, which the preprocessor maps back to 0 as well), so the
//! daemon's preprocessing reproduces each input to within 1/65535. For bit-exact
//! re-evaluation of a log use `xnav replay`, which feeds the recorded inputs directly.
//!
//! The producer thread streams the log (never loads it whole), publishing each frame when
//! its recorded time (scaled by `speed`) comes. At the end it stops, or starts over with
//! `repeat`; a stopped replay is a stalled camera to the watchdog, on purpose.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use xnav_policy::{DEPTH_H, DEPTH_LEN, DEPTH_W};
use xnav_proto::record::Record;
use xnav_proto::recorder::LogReader;

use super::{Producer, SlotSource};
use xnav_logic::ports::{Clock, FrameBuf};

/// Raw steps over `0..d_max`.
const STEPS: f32 = 65535.0;

/// Encode one network input as the raw frame the preprocessor turns back into it.
pub fn input_to_frame(input: &[f32], depth_max_m: f32, out: &mut FrameBuf) -> bool {
    if input.len() != DEPTH_LEN || !depth_max_m.is_finite() || depth_max_m <= 0.0 {
        return false;
    }
    out.width = DEPTH_W;
    out.height = DEPTH_H;
    out.depth_scale_m = depth_max_m / STEPS;
    for (o, &v) in out.pixels[..DEPTH_LEN].iter_mut().zip(input) {
        let v = if v.is_finite() {
            v.clamp(0.0, 1.0)
        } else {
            0.0
        };
        // v = 1 - d/d_max  =>  d = (1 - v) d_max  =>  raw = (1 - v) * STEPS.
        // v = 0 (far) encodes as d_max, which the preprocessor also maps to 0; raw 0 would
        // read as "no return" (far) too, but a near pixel (v = 1) must not become 0: clamp to 1.
        *o = ((1.0 - v) * STEPS).round().clamp(1.0, STEPS) as u16;
    }
    true
}

/// Open `path` (file or directory) and start playing it. Fails at once if it is not a log.
pub fn spawn(
    path: &Path,
    depth_max_m: f32,
    speed: f32,
    repeat: bool,
    clock: Arc<dyn Clock>,
) -> anyhow::Result<SlotSource> {
    // Open once here so a bad path is a start-up error with a clear message.
    LogReader::open(path).map_err(|e| anyhow::anyhow!("depth.replay.path: {e}"))?;
    let path = path.to_path_buf();
    tracing::info!("replay camera: {} at {speed}x", path.display());
    Ok(SlotSource::spawn("replay", move |p| {
        run(path, depth_max_m, speed.max(0.01), repeat, clock, p)
    })?)
}

fn sleep_until(clock: &dyn Clock, p: &Producer, t_us: u64) -> bool {
    loop {
        if !p.running() {
            return false;
        }
        let now = clock.now_us();
        if now >= t_us {
            return true;
        }
        clock.sleep_until(now + (t_us - now).min(50_000));
    }
}

fn run(
    path: PathBuf,
    depth_max_m: f32,
    speed: f32,
    repeat: bool,
    clock: Arc<dyn Clock>,
    mut p: Producer,
) {
    let mut frame_id = 0u32;
    loop {
        let reader = match LogReader::open(&path) {
            Ok(r) => r,
            Err(e) => {
                tracing::error!("replay camera: {e}");
                p.stats.errors.fetch_add(1, Ordering::Relaxed);
                return;
            }
        };
        let start_us = clock.now_us();
        let mut t0: Option<u64> = None;
        let mut played = 0u64;
        for rec in reader {
            let tick = match rec {
                Ok(Record::Tick(t)) => t,
                Ok(_) => continue,
                Err(e) => {
                    tracing::warn!("replay camera: {e}");
                    p.stats.rejected.fetch_add(1, Ordering::Relaxed);
                    break;
                }
            };
            let Some(input) = tick.depth_input.as_deref() else {
                continue;
            };
            let t_rec = tick.t_us;
            let base = *t0.get_or_insert(t_rec);
            let due = start_us + (t_rec.saturating_sub(base) as f64 / speed as f64) as u64;
            if !sleep_until(&*clock, &p, due) {
                return;
            }
            let back = p.tx.back_mut();
            if !input_to_frame(input, depth_max_m, back) {
                p.stats.rejected.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            frame_id = frame_id.wrapping_add(1);
            back.frame_id = frame_id;
            back.sensor_us = t_rec;
            back.received_us = clock.now_us();
            p.publish();
            p.stats.frames.fetch_add(1, Ordering::Relaxed);
            played += 1;
        }
        if played == 0 {
            tracing::error!(
                "replay camera: {} has no ticks with depth_input (record with recorder.input_decimation = 1)",
                path.display()
            );
            return;
        }
        if !repeat {
            tracing::info!("replay camera: end of log after {played} frames");
            while p.running() {
                std::thread::sleep(Duration::from_millis(50));
            }
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hw::MonotonicClock;
    use xnav_logic::ports::DepthSource;
    use xnav_policy::preprocess::depth_to_input;
    use xnav_proto::record::TickRecord;
    use xnav_proto::recorder::{Writer, WriterOptions};

    fn input(seed: u32) -> Vec<f32> {
        (0..DEPTH_LEN)
            .map(|i| match (i as u32 + seed) % 7 {
                0 => 0.0,
                1 => 1.0,
                k => k as f32 / 7.0,
            })
            .collect()
    }

    #[test]
    fn preprocessing_a_replayed_frame_gives_back_the_recorded_input() {
        let want = input(3);
        let mut f = FrameBuf::new();
        assert!(input_to_frame(&want, 10.0, &mut f));
        let mut got = [0f32; DEPTH_LEN];
        depth_to_input(&f.as_frame(), 10.0, &mut got).unwrap();
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() <= 1.0 / 65535.0 + 1e-6, "{g} vs {w}");
        }
        assert!(!input_to_frame(&want[..10], 10.0, &mut f));
    }

    #[test]
    fn a_recorded_log_plays_back_its_inputs_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = Writer::create(dir.path(), "t", WriterOptions::default()).unwrap();
        for k in 0..3u32 {
            let t = TickRecord {
                tick: k as u64,
                t_us: k as u64 * 10_000,
                depth_input: Some(input(k)),
                ..Default::default()
            };
            w.write(&Record::Tick(Box::new(t))).unwrap();
        }
        // A tick without input is skipped.
        w.write(&Record::Tick(Box::default())).unwrap();
        w.finish().unwrap();
        let clock: Arc<dyn Clock> = Arc::new(MonotonicClock);
        let mut src = spawn(dir.path(), 10.0, 1.0, false, clock).unwrap();
        let t0 = std::time::Instant::now();
        let mut last_id = 0;
        while last_id < 3 {
            if let Some(f) = src.latest() {
                last_id = f.frame_id;
            }
            assert!(t0.elapsed().as_secs() < 5, "replay did not finish");
            std::thread::sleep(Duration::from_millis(1));
        }
        let f = src.latest().unwrap();
        let mut got = [0f32; DEPTH_LEN];
        depth_to_input(&f.as_frame(), 10.0, &mut got).unwrap();
        let want = input(2);
        assert!(got.iter().zip(&want).all(|(g, w)| (g - w).abs() < 1e-4));
        assert_eq!(src.stats().frames.load(Ordering::Relaxed), 3);
    }

    #[test]
    fn not_a_log_is_a_start_up_error() {
        let dir = tempfile::tempdir().unwrap();
        let e = spawn(dir.path(), 10.0, 1.0, false, Arc::new(MonotonicClock))
            .err()
            .unwrap();
        assert!(format!("{e}").contains("depth.replay.path"), "{e}");
    }
}
