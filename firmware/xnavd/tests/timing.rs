//! Measurements for the closing report (run with `--release -- --nocapture` for numbers
//! that mean something): tick time of the full tick on the real clock, and what the
//! recorder sustains. The asserts are loose bounds that only a broken build misses.

mod common;

use std::time::{Duration, Instant};

use common::*;
use xnav_logic::ports::Clock;
use xnav_logic::ticker::TickInfo;
use xnav_proto::record::LogMeta;
use xnav_proto::recorder::WriterOptions;
use xnavd::hw::MonotonicClock;
use xnavd::recording::{Recorder, RecorderOptions};

fn meta() -> LogMeta {
    LogMeta {
        writer: "test".into(),
        version: "test".into(),
        model_path: "test-actor.onnx".into(),
        model_meta: serde_json::json!({}),
        rate_hz: 60.0,
        input_decimation: 1,
        start_unix_us: 0,
        world: None,
        kernels: None,
    }
}

#[test]
fn tick_time_percentiles() {
    let cfg = test_config();
    let clock = MonotonicClock;
    let mut lp = build_loop(&cfg, clock, None);
    let n = 3_000u64;
    for k in 0..n {
        let now = clock.now_us();
        lp.link().update(now, hover(k), PX4_OFFBOARD, 1_000);
        let info = TickInfo {
            index: k,
            deadline_us: now,
            now_us: now,
            missed: 0,
        };
        lp.tick(&info);
    }
    let h = lp.histogram();
    println!(
        "tick time over {} full ticks (848x480 frame each): p50 {} us, p99 {} us, max {} us",
        h.count(),
        h.percentile_us(50.0),
        h.percentile_us(99.0),
        h.max_us()
    );
    assert_eq!(h.count(), n);
    assert!(h.percentile_us(50.0) > 0);
    assert!(
        h.percentile_us(50.0) < 16_667,
        "median tick longer than a 60 Hz period"
    );
}

#[test]
fn recorder_throughput() {
    let dir = tempfile::tempdir().unwrap();
    let (rec, mut tx) = Recorder::start(
        RecorderOptions {
            dir: dir.path().to_path_buf(),
            prefix: "tp".into(),
            queue_len: 64,
            writer: WriterOptions::default(),
            max_total_bytes: None,
        },
        meta(),
    )
    .unwrap();
    // Worst case: every tick with its 80x100 input, full explanation arrays.
    let n = 1_500u64;
    let t0 = Instant::now();
    let mut pushed = 0;
    while pushed < n {
        let ok = tx.push_tick(|s| {
            s.tick = pushed;
            s.has_input = true;
            for (i, v) in s.depth_input.iter_mut().enumerate() {
                *v = (i as f32 * 0.37 + pushed as f32).sin().abs();
            }
            for row in s.shap_cam.iter_mut() {
                for (i, v) in row.iter_mut().enumerate() {
                    *v = (i as f32 * 0.11).cos() * 1e-3;
                }
            }
        });
        if ok {
            pushed += 1;
        } else {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    drop(tx);
    let ws = rec.finish();
    let dt = t0.elapsed().as_secs_f64();
    let mb = ws.bytes_written as f64 / 1e6;
    println!(
        "recorder: {n} full ticks (with input) in {dt:.2} s = {:.0} ticks/s, {:.1} MB/s, {:.1} kB/tick",
        n as f64 / dt,
        mb / dt,
        ws.bytes_written as f64 / n as f64 / 1e3
    );
    // Meta + every tick (+ the `records_dropped` events of the pushes the full pool refused).
    assert!(ws.records_written > n, "{}", ws.records_written);
    assert_eq!(ws.records_failed, 0);
    // 60 Hz with the input on every tick is the heaviest configuration.
    assert!(n as f64 / dt > 60.0, "recorder cannot keep up with 60 Hz");
}
