//! Recorder throughput: how many full tick records per second the writer and the reader
//! handle on this machine, with the default options (rotation at 64 MiB, fdatasync every
//! second). Run: `cargo run --release -p xnav-proto --example recorder_throughput [DIR]`
//! (DIR: where to write, default a temporary directory; use the vehicle's log disk).

use std::time::Instant;

use xnav_proto::record::{LogMeta, Record, TickRecord};
use xnav_proto::recorder::{LogReader, Writer, WriterOptions};

/// A tick as the daemon records it: every field filled, the 80x100 input included when
/// `with_input` (input_decimation = 1).
fn tick(i: u64, with_input: bool) -> Record {
    let f = i as f32;
    Record::Tick(Box::new(TickRecord {
        tick: i,
        t_us: i * 16_667,
        episode: 0,
        frame_id: i as u32,
        frame_age_ms: 11.0 + (f * 0.1).sin(),
        telemetry_age_ms: 4.2,
        autopilot_time_boot_ms: Some(12_345),
        pos_ned: [f * 0.05, 0.3, -2.0],
        vel_ned: [2.9, 0.1, 0.0],
        yaw: 0.01 * f,
        goal_ned: [70.0, 0.0, -2.0],
        state: [0.8, 0.5, 0.52, 0.7, 0.5, 0.49],
        depth_min_m: 4.3,
        depth_mean: 0.22,
        depth_input: with_input.then(|| {
            (0..8000)
                .map(|k| ((k as f32) * 0.013 + f * 0.001).sin() * 0.5 + 0.5)
                .collect()
        }),
        action: vec![0.41, -0.03, 0.12],
        reference_action: vec![0.86, -0.03, 0.07],
        head_features: (0..14).map(|k| 0.1 + k as f32 * 0.031).collect(),
        head_shap: (0..3)
            .map(|a| {
                (0..14)
                    .map(|k| ((a * 14 + k) as f32 * 0.7).sin() * 0.02)
                    .collect()
            })
            .collect(),
        shap_cam: (0..3)
            .map(|a| {
                (0..500)
                    .map(|k| ((k + 7 * a) as f32 * 0.05).sin() * 0.004)
                    .collect()
            })
            .collect(),
        text: "slow down, hold altitude, turn right, mainly because of the depth image".into(),
        command: [1.6, 0.03, 0.12],
        sent: true,
        safety: "nominal".into(),
        mode: "navigate".into(),
        tick_us: 4200,
        overrun: false,
        exact_head_shapley: None,
        exact_of_tick: None,
        policy_text: None,
        override_text: None,
    }))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let tmp = tempfile::tempdir()?;
    let dir = std::env::args()
        .nth(1)
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| tmp.path().to_path_buf());
    for with_input in [true, false] {
        let n: u64 = if with_input { 5_000 } else { 20_000 };
        let recs: Vec<Record> = (0..n).map(|i| tick(i, with_input)).collect();
        let prefix = if with_input { "full" } else { "noinput" };
        let mut w = Writer::create(&dir, prefix, WriterOptions::default())?;
        w.write(&Record::Meta(LogMeta {
            writer: "bench".into(),
            version: "0".into(),
            model_path: "m.onnx".into(),
            model_meta: serde_json::json!({}),
            rate_hz: 60.0,
            input_decimation: 1,
            start_unix_us: 0,
            world: None,
            kernels: None,
        }))?;
        let t0 = Instant::now();
        for r in &recs {
            w.write(r)?;
        }
        let stats = w.finish()?;
        let dt = t0.elapsed().as_secs_f64();
        let mb = stats.bytes_written as f64 / 1e6;
        println!(
            "write {prefix:8}: {n} records, {:.1} KB/record, {:.0} records/s, {:.1} MB/s, {} file(s) ({:.1} s of 60 Hz flight in {:.2} s)",
            mb * 1e3 / n as f64,
            n as f64 / dt,
            mb / dt,
            stats.files_created,
            n as f64 / 60.0,
            dt
        );
        let t0 = Instant::now();
        let mut count = 0u64;
        let mut reader = LogReader::open(&dir)?;
        for r in reader.by_ref() {
            if let Record::Tick(t) = r? {
                if t.depth_input.is_some() == with_input {
                    count += 1;
                }
            }
        }
        let dt = t0.elapsed().as_secs_f64();
        println!(
            "read  {prefix:8}: {count} records, {:.0} records/s, {:.1} MB/s",
            count as f64 / dt,
            mb / dt
        );
        for f in &reader.stats().files {
            std::fs::remove_file(f)?;
        }
    }
    Ok(())
}
