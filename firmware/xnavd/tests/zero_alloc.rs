//! The tick allocates nothing: a counting global allocator watches the control-loop thread
//! over 10 000 full ticks (newest frame + snapshot, preprocess of an 848x480 frame, state
//! features, policy + DeepSHAP + SHAP-CAM + sentence, safety, handshake, setpoint encode,
//! hand-off, GCS explanation frames, recorder push) after a warm-up, including ticks where
//! the supervisor overrides (camera stalls, stale telemetry) and events are queued.

mod common;

use std::sync::atomic::Ordering;

use xnav_testkit::Allocs;

use common::*;
use xnav_logic::ports::{Clock, MockClock};
use xnav_logic::ticker::Ticker;
use xnav_proto::recorder::WriterOptions;
use xnavd::recording::{Recorder, RecorderOptions};

#[global_allocator]
static A: xnav_testkit::CountingAlloc = xnav_testkit::CountingAlloc;

#[test]
fn ten_thousand_full_ticks_allocate_nothing() {
    // The counter sees an allocation on this thread (else the proof below proves nothing).
    let (probe, seen) = xnav_testkit::count(|| std::hint::black_box(vec![1u8; 16]));
    assert!(seen.count >= 1, "the counting allocator counts");
    drop(probe);
    let mut total = Allocs::default();

    let mut cfg = test_config();
    cfg.recorder.input_decimation = 6;
    let dir = tempfile::tempdir().unwrap();
    let (recorder, rec_tx) = Recorder::start(
        RecorderOptions {
            dir: dir.path().to_path_buf(),
            prefix: "alloc".into(),
            queue_len: 32,
            writer: WriterOptions::default(),
            max_total_bytes: None,
        },
        xnav_proto::record::LogMeta {
            writer: "test".into(),
            version: "test".into(),
            model_path: "test-actor.onnx".into(),
            model_meta: serde_json::json!({}),
            rate_hz: 60.0,
            input_decimation: 6,
            start_unix_us: 0,
            world: None,
            kernels: None,
        },
    )
    .unwrap();
    let clock = MockClock::at(1_000_000);
    let mut lp = build_loop(&cfg, clock.clone(), Some(rec_tx));
    let mut ticker = Ticker::new(clock.now_us(), lp.period_us());
    // Warm-up: handshake (prestream, mode request, navigate), first frames, first records.
    for k in 0..300 {
        step(&mut lp, &mut ticker, &clock, k);
    }
    assert_eq!(lp.link().mode(), PX4_OFFBOARD);
    let stall = lp_camera_stall(&lp);
    let sent_before = lp.link().setpoints.get();
    let mut overridden = 0;
    for k in 300..10_300u64 {
        stall.store(k % 1000 >= 100 && k % 1000 < 130, Ordering::Relaxed);
        let (out, a) = xnav_testkit::count(|| step(&mut lp, &mut ticker, &clock, k));
        total += a;
        if out.verdict.rule.is_hold() {
            overridden += 1;
        }
        assert!(out.sent, "tick {k}: no setpoint ({})", out.mode);
    }
    let (allocs, bytes) = (total.count, total.bytes);
    let sent = lp.link().setpoints.get() - sent_before;
    drop(lp);
    let ws = recorder.finish();
    println!(
        "10000 ticks: {allocs} allocations ({bytes} bytes), {sent} setpoints, {overridden} held ticks, {} records written",
        ws.records_written
    );
    assert_eq!(
        allocs, 0,
        "the tick allocated {allocs} times ({bytes} bytes)"
    );
    assert_eq!(sent, 10_000);
    assert!(
        overridden >= 400,
        "the override paths were exercised ({overridden})"
    );
    assert!(ws.records_written > 100);
}

type Loop = xnav_logic::control::ControlLoop<MockClock, FakeCamera<MockClock>, FakeLink>;

fn step(
    lp: &mut Loop,
    ticker: &mut Ticker,
    clock: &MockClock,
    k: u64,
) -> xnav_logic::control::TickOutcome {
    let info = ticker.wait(clock);
    let link = lp.link();
    // Telemetry stale for 30 ticks out of every 1000 (the camera stalls for 30 others).
    let tel_age = if k % 1000 >= 500 && k % 1000 < 530 {
        400_000
    } else {
        10_000
    };
    link.update(info.now_us, hover(k), link.mode(), tel_age);
    lp.tick(&info)
}

fn lp_camera_stall<C: Clock>(
    lp: &xnav_logic::control::ControlLoop<C, FakeCamera<C>, FakeLink>,
) -> std::sync::Arc<std::sync::atomic::AtomicBool> {
    lp.depth().stalled.clone()
}
