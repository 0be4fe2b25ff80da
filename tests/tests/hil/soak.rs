//! The 10-minute soak at 60 Hz (ignored by default: `cargo test -p xnav-hil --test hil --
//! --ignored soak`; `XNAV_HIL_SOAK_S` shortens it): frame-to-setpoint latency p50/p99 and the loop's deadline misses over a long
//! flight in stones, with the invariants of every flight.

use std::time::Duration;

use xnav_hil::Flight;

use crate::models;

#[test]
#[ignore = "the 10-minute soak: run it with --ignored soak (XNAV_HIL_SOAK_S shortens it)"]
fn soak_ten_minutes_at_60_hz() {
    let secs: f64 = std::env::var("XNAV_HIL_SOAK_S")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(600.0);
    let load0 = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    // The goal seeker (it holds its height, so the ground stays in the camera's range; the
    // trained fly-over model climbs out of it and the daemon then holds on rejected
    // all-zero frames, which would make the latency of held ticks meaningless).
    let model = models::seeker();
    let mut fl = Flight::new("soak", model, 70.0);
    fl.world = "kind = \"stones\"\ndensity = 0.3\ngoal_distance_m = 70.0".into();
    fl.seed = 1;
    fl.duration_s = secs;
    fl.stop_on_outcome = false;
    let f = fl.fly();
    let load1 = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    f.assert_invariants();
    let lat = &f.summary["latency_ms"];
    let stats = f.loop_stats().expect("loop statistics in the daemon log");
    let ticks = f.tick_count();
    f.note(&format!(
        "soak {secs:.0} s: {} setpoints, latency ({}) p50 {} ms p99 {} ms max {} ms over {} samples; \
         loop {} ticks p50 {} us p99 {} us max {} us, {} overruns, {} deadlines skipped; \
         outcome {} with {}; loadavg before [{}] after [{}]",
        f.count("setpoints_received"),
        f.summary["latency_source"],
        lat["p50"],
        lat["p99"],
        lat["max"],
        lat["n"],
        stats.ticks,
        stats.p50_us,
        stats.p99_us,
        stats.max_us,
        stats.overruns,
        stats.deadlines_skipped,
        f.outcome(),
        model.display(),
        load0.trim(),
        load1.trim()
    ));
    // 60 Hz for the whole flight (a loop that stalls sends nothing: fewer ticks).
    let want = (secs * 60.0) as usize;
    assert!(ticks * 100 >= want * 97, "{ticks} ticks in {secs} s");
    assert!(lat["p99"].as_f64().is_some_and(|p| p < 100.0), "{lat}");
}

/// Frame-to-setpoint latency of the frame-driven tick (ignored by default;
/// `XNAV_HIL_LATENCY_S` seconds per camera rate, default 60): 30 and 60 Hz cameras, the
/// daemon's default `control.rate_hz` (60) for the first and 90 for the second (the rate
/// is a cap and must sit above the camera's), the goal seeker in stones. Run it with the
/// release binaries: `cargo test --release -p xnav-hil -- --ignored --nocapture latency`;
/// `XNAV_HIL_REALTIME_PRIORITY=N` flies the daemon with `control.realtime_priority = N`
/// (SCHED_FIFO; needs root or an RLIMIT_RTPRIO of N); `XNAV_HIL_CPU_WAKE_LATENCY_US=N`
/// with `control.cpu_wake_latency_us = N`. Before each flight the machine's own floor for
/// the same path is measured for 10 s ([`xnav_hil::machine_floor`]: two wake-ups and the
/// tick's work, nothing else) and reported beside the flight's figures.
#[test]
#[ignore = "two minutes of flights per run, best with release binaries: run it with --ignored latency"]
fn latency_frame_driven_30_and_60_hz_camera() {
    let secs: f64 = std::env::var("XNAV_HIL_LATENCY_S")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60.0);
    let rt: u8 = std::env::var("XNAV_HIL_REALTIME_PRIORITY")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let wake_us: Option<u32> = std::env::var("XNAV_HIL_CPU_WAKE_LATENCY_US").ok().map(|s| {
        s.trim()
            .parse()
            .expect("XNAV_HIL_CPU_WAKE_LATENCY_US: a number of microseconds")
    });
    let wake = wake_us
        .map(|us| format!("cpu_wake_latency_us = {us}\n"))
        .unwrap_or_default();
    for (cam, rate) in [(30.0, 60.0), (60.0, 90.0)] {
        let name = format!("latency_{cam:.0}hz");
        let mut fl = Flight::new(&name, models::seeker(), 70.0);
        fl.world = "kind = \"stones\"\ndensity = 0.3\ngoal_distance_m = 70.0".into();
        fl.seed = 3;
        fl.duration_s = secs;
        fl.stop_on_outcome = false;
        fl.camera_hz = cam;
        fl.xnavd_overrides =
            format!("[control]\nrate_hz = {rate:.1}\nrealtime_priority = {rt}\n{wake}");
        // Under the daemon's idle-state request, if it makes one (held while this lives).
        let _hold = wake_us.map(hold_wake_latency);
        // The tick's own cost on this machine (p50 of a full tick, 0.25-0.3 ms).
        let floor = xnav_hil::machine_floor((10.0 * cam) as usize, cam, Duration::from_micros(300))
            .expect("loopback sockets for the machine floor");
        drop(_hold);
        let f = fl.fly();
        f.assert_invariants();
        let lat = &f.summary["latency_ms"];
        let stats = f.loop_stats().expect("loop statistics in the daemon log");
        let line = format!(
            "latency camera {cam} Hz (rate cap {rate} Hz, SCHED_FIFO priority {rt}), {secs:.0} s: {} setpoints ({} unsafe), \
             frame-to-setpoint p50 {} ms p99 {} ms max {} ms over {} samples ({}; to the harness reading it: p50 {} ms p99 {} ms); \
             tick p50 {} us p99 {} us max {} us; machine floor just before ({}): {floor}",
            f.count("setpoints_received"),
            f.count("unsafe_setpoints"),
            lat["p50"],
            lat["p99"],
            lat["max"],
            lat["n"],
            f.summary["latency_source"],
            f.summary["latency_read_ms"]["p50"],
            f.summary["latency_read_ms"]["p99"],
            stats.p50_us,
            stats.p99_us,
            stats.max_us,
            if wake.is_empty() { "idle as the kernel chooses".to_string() } else { wake.trim().to_string() },
        );
        let line = match f.latency_stages() {
            Some(st) => format!("{line}; stages: {st}"),
            None => line,
        };
        eprintln!("{line}");
        f.note(&line);
    }
}

/// Make the daemon's PM QoS request (`us`) from this process for as long as the file
/// stays open: the machine floor then runs as the flight will.
fn hold_wake_latency(us: u32) -> std::fs::File {
    use std::io::Write as _;
    let us = i32::try_from(us).unwrap_or(i32::MAX);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")
        .expect("/dev/cpu_dma_latency writable (root) for XNAV_HIL_CPU_WAKE_LATENCY_US");
    f.write_all(&us.to_ne_bytes()).expect("PM QoS request");
    f
}
