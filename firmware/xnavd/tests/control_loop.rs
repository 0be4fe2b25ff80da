//! The control loop against a fake camera and a fake PX4: what goes on the wire for the
//! handshake, nominal flight, every safety rule, pilot override and shutdown.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use common::*;
use xnav_logic::control::{ControlLoop, TickOutcome};
use xnav_logic::ports::{Clock, MockClock};
use xnav_logic::safety::Rule;
use xnav_logic::ticker::Ticker;
use xnav_policy::Telemetry;
use xnavd::config::{Config, FailsafeAction};
use xnavd::hw::MonotonicClock;

type Loop = ControlLoop<MockClock, FakeCamera<MockClock>, FakeLink>;

struct Rig {
    lp: Loop,
    clock: MockClock,
    ticker: Ticker,
    k: u64,
    tel_age_us: u64,
    tel: fn(u64) -> Telemetry,
}

impl Rig {
    fn new(cfg: &Config) -> Self {
        Rig::with_model(cfg, &test_model())
    }

    fn with_model(cfg: &Config, model: &std::path::Path) -> Self {
        Rig::prepared(cfg, model, |_| {})
    }

    /// A rig whose loop `prepare` adjusts before its first tick.
    fn prepared(cfg: &Config, model: &std::path::Path, prepare: impl FnOnce(&mut Loop)) -> Self {
        let clock = MockClock::at(1_000_000);
        let mut lp = build_loop_with(cfg, clock.clone(), None, model);
        prepare(&mut lp);
        let ticker = Ticker::new(clock.now_us(), lp.period_us());
        let r = Rig {
            lp,
            clock,
            ticker,
            k: 0,
            tel_age_us: 10_000,
            tel: hover,
        };
        r.lp.link().update(1_000_000, hover(0), PX4_POSCTL, 10_000);
        // The loop sees the vehicle once before the pilot hands over (the switch is low in
        // the first update): nothing is sent in that tick.
        let mut r = r;
        let info = r.ticker.wait(&r.clock);
        let o = r.lp.tick(&info);
        assert!(!o.sent, "sent before the hand-over ({})", o.mode);
        r
    }

    fn tick(&mut self) -> TickOutcome {
        let info = self.ticker.wait(&self.clock);
        let link = self.lp.link();
        link.update(
            info.now_us,
            (self.tel)(self.k),
            link.mode(),
            self.tel_age_us,
        );
        self.k += 1;
        self.lp.tick(&info)
    }

    fn ticks(&mut self, n: usize) -> TickOutcome {
        let mut last = None;
        for _ in 0..n {
            last = Some(self.tick());
        }
        last.unwrap()
    }

    /// Run until navigating (prestream 1 s, mode request, confirmation).
    fn navigating(cfg: &Config) -> Self {
        Rig::navigating_with(cfg, &test_model())
    }

    fn navigating_with(cfg: &Config, model: &std::path::Path) -> Self {
        let mut r = Rig::with_model(cfg, model);
        for _ in 0..200 {
            if r.tick().mode == "navigate" {
                return r;
            }
        }
        panic!("never reached navigate: {}", r.tick().mode);
    }

    fn stall(&self) -> Arc<AtomicBool> {
        self.lp.depth().stalled.clone()
    }
}

#[test]
fn handshake_streams_zero_then_requests_offboard_then_navigates() {
    let cfg = test_config();
    let mut r = Rig::new(&cfg);
    let first = r.tick();
    assert_eq!(first.mode, "prestream");
    assert!(first.sent);
    assert_eq!(r.lp.link().last_setpoint.get().unwrap().vx, 0.0);
    // At least 1 s of zero setpoints before the request.
    let mut n = 1;
    while r.lp.link().commands.get() == 0 {
        let o = r.tick();
        assert!(o.sent);
        let sp = r.lp.link().last_setpoint.get().unwrap();
        assert_eq!((sp.vx, sp.vz, sp.yaw_rate), (0.0, 0.0, 0.0));
        n += 1;
        assert!(n < 200);
    }
    assert!(n >= 60, "only {n} ticks of prestream");
    assert_eq!(
        r.lp.link().last_command_id.get(),
        176,
        "MAV_CMD_DO_SET_MODE"
    );
    let o = r.ticks(2);
    assert_eq!(o.mode, "navigate");
    assert!(
        r.lp.anchor().is_some(),
        "home and goal fixed at navigation start"
    );
}

#[test]
fn nominal_setpoints_are_body_velocity_within_limits() {
    let mut cfg = test_config();
    cfg.limits.max_v_xy = 1.0;
    cfg.limits.max_climb = 0.3;
    cfg.limits.max_descent = 0.2;
    cfg.limits.max_yaw_rate_deg_s = 20.0;
    let mut r = Rig::navigating(&cfg);
    for _ in 0..300 {
        let o = r.tick();
        assert!(o.sent);
        let sp = r.lp.link().last_setpoint.get().unwrap();
        assert_eq!(sp.type_mask, 0x05C7);
        assert_eq!(sp.frame, 8, "MAV_FRAME_BODY_NED");
        assert_eq!(sp.vy, 0.0);
        assert!((0.0..=1.0).contains(&sp.vx), "{sp:?}");
        assert!((-0.3..=0.2).contains(&sp.vz), "{sp:?}");
        assert!(sp.yaw_rate.abs() <= 20f32.to_radians() + 1e-6, "{sp:?}");
        assert_eq!(
            [sp.vx, sp.vz, sp.yaw_rate],
            [o.setpoint.vx_fwd, o.setpoint.vz_down, o.setpoint.yaw_rate],
            "what the supervisor allowed is what went out"
        );
        assert!(matches!(
            o.verdict.rule,
            Rule::Nominal | Rule::Clamped | Rule::Clearance | Rule::FenceFloor
        ));
        // The fake vehicle hovers at home, on the fence's floor: never a descent there.
        if o.verdict.rule == Rule::FenceFloor {
            assert!(sp.vz <= 0.0, "{sp:?}");
        }
    }
}

#[test]
fn a_stalled_camera_holds_within_100_ms_and_resumes() {
    let mut r = Rig::navigating(&test_config());
    r.ticks(10);
    let stall = r.stall();
    stall.store(true, Ordering::Relaxed);
    let mut held_after = None;
    for i in 1..=30 {
        let o = r.tick();
        assert!(
            o.sent,
            "the zero stream continues: the autopilot keeps offboard"
        );
        if o.verdict.rule == Rule::DepthStale {
            held_after = Some(i);
            let sp = r.lp.link().last_setpoint.get().unwrap();
            assert_eq!((sp.vx, sp.vz, sp.yaw_rate), (0.0, 0.0, 0.0));
            assert!(
                r.lp.sentence().starts_with("holding: depth frame stale ("),
                "{}",
                r.lp.sentence()
            );
            assert!(r.lp.sentence().contains("; policy: "));
            break;
        }
    }
    // Frames were 5 ms old when they stopped: stale after 100 ms = 6 ticks at 60 Hz.
    let i = held_after.expect("held");
    assert!((5..=7).contains(&i), "held after {i} ticks");
    stall.store(false, Ordering::Relaxed);
    let o = r.tick();
    assert_ne!(o.verdict.rule, Rule::DepthStale);
}

/// Depth age counts from the exposure where the backend reports it: frames that reach the
/// daemon 5 ms after their receipt stamp but were exposed 150 ms earlier are stale (limit
/// 100 ms) and held on, as the same frames without an exposure time are not.
#[test]
fn depth_age_counts_from_the_exposure_where_the_backend_gives_it() {
    let mut r = Rig::navigating(&test_config());
    let o = r.ticks(10);
    assert_ne!(o.verdict.rule, Rule::DepthStale);
    let lag = r.lp.depth().capture_lag_us.clone();
    lag.store(150_000, Ordering::Relaxed);
    let o = r.ticks(3);
    assert_eq!(o.verdict.rule, Rule::DepthStale, "{}", r.lp.sentence());
    let sp = r.lp.link().last_setpoint.get().unwrap();
    assert_eq!((sp.vx, sp.vz, sp.yaw_rate), (0.0, 0.0, 0.0));
    // Exposed 40 ms before the receipt: fresh again.
    lag.store(40_000, Ordering::Relaxed);
    let o = r.ticks(3);
    assert_ne!(o.verdict.rule, Rule::DepthStale, "{}", r.lp.sentence());
}

/// A camera thread stuck in a driver call (its heartbeat counter stops) is noticed even
/// while its slot still hands out frames that look fresh: the depth counts as stale
/// after `failsafe.thread_stall_ms`, and the loop holds until the thread runs again.
#[test]
fn a_stuck_camera_thread_holds_even_with_fresh_looking_frames() {
    let mut cfg = test_config();
    cfg.failsafe.thread_stall_ms = 500;
    let mut r = Rig::navigating(&cfg);
    r.ticks(10);
    let stuck = r.lp.depth().beat_stuck.clone();
    stuck.store(true, Ordering::Relaxed);
    // 500 ms = 30 ticks: still flying until then, holding after.
    let mut held_after = None;
    for i in 1..=60 {
        let o = r.tick();
        if o.verdict.rule == Rule::DepthStale {
            held_after = Some(i);
            assert_eq!(o.setpoint.as_array(), [0.0; 3]);
            break;
        }
    }
    let i = held_after.expect("a stuck camera thread was not noticed");
    assert!((30..=32).contains(&i), "held after {i} ticks");
    assert_eq!(r.ticks(30).verdict.rule, Rule::DepthStale);
    stuck.store(false, Ordering::Relaxed);
    r.tick();
    assert_ne!(r.tick().verdict.rule, Rule::DepthStale);
}

#[test]
fn stale_telemetry_holds() {
    let mut r = Rig::navigating(&test_config());
    r.tel_age_us = 250_000;
    let o = r.tick();
    assert_eq!(o.verdict.rule, Rule::TelemetryStale);
    assert!(o.sent);
    assert_eq!(o.setpoint.as_array(), [0.0; 3]);
    r.tel_age_us = 10_000;
    assert_ne!(r.tick().verdict.rule, Rule::TelemetryStale);
}

#[test]
fn nan_telemetry_holds_and_never_reaches_the_wire() {
    let mut r = Rig::navigating(&test_config());
    r.tel = |k| {
        let mut t = hover(k);
        t.vel_ned[0] = f32::NAN;
        t
    };
    for _ in 0..10 {
        let o = r.tick();
        assert_eq!(o.verdict.rule, Rule::NonFinite);
        let sp = r.lp.link().last_setpoint.get().unwrap();
        assert!([sp.vx, sp.vy, sp.vz, sp.yaw_rate].iter().all(|v| *v == 0.0));
    }
}

#[test]
fn frames_with_no_return_or_a_bad_size_are_not_flown_on() {
    for fault in [1u32, 2] {
        let mut r = Rig::navigating(&test_config());
        r.ticks(5);
        r.lp.depth().fault.store(fault, Ordering::Relaxed);
        let o = r.ticks(8);
        assert_eq!(o.verdict.rule, Rule::DepthStale, "fault {fault}");
        assert_eq!(o.setpoint.as_array(), [0.0; 3]);
        assert!(
            r.lp.counters().frames_rejected.load(Ordering::Relaxed) >= 8,
            "fault {fault}"
        );
    }
}

/// `depth.max_no_return_fraction[_centre]`: a frame mostly without a return, or blank in
/// its central third, is refused like an all-blank one (counted, the depth goes stale, the
/// supervisor holds) below the blank-frame height, and flown on above it.
#[test]
fn mostly_blank_frames_or_a_blank_centre_are_not_flown_on_below_the_blank_frame_height() {
    fn high(k: u64) -> Telemetry {
        let mut t = hover(k);
        t.pos_ned[2] = -6.0;
        t
    }
    let mut cfg = test_config();
    cfg.depth.blank_frame_min_height_m = Some(4.5);
    cfg.depth.max_no_return_fraction = 0.9;
    cfg.depth.max_no_return_fraction_centre = 0.9;
    for fault in [3u32, 4] {
        let mut r = Rig::navigating(&cfg);
        r.ticks(5);
        assert_eq!(
            r.lp.counters().frames_rejected.load(Ordering::Relaxed),
            0,
            "the normal picture passes"
        );
        r.lp.depth().fault.store(fault, Ordering::Relaxed);
        let o = r.ticks(8);
        assert_eq!(o.verdict.rule, Rule::DepthStale, "fault {fault}");
        assert_eq!(o.setpoint.as_array(), [0.0; 3]);
        assert!(
            r.lp.counters().frames_rejected.load(Ordering::Relaxed) >= 8,
            "fault {fault}"
        );
        // Above the blank-frame height the same frames are flown on.
        let mut r = Rig::navigating(&cfg);
        r.tel = high;
        r.ticks(5);
        r.lp.depth().fault.store(fault, Ordering::Relaxed);
        let o = r.ticks(8);
        assert_ne!(o.verdict.rule, Rule::DepthStale, "fault {fault}, high");
        assert_eq!(r.lp.counters().frames_rejected.load(Ordering::Relaxed), 0);
    }
    // The bounds are the configured ones: at 1 the mostly blank frame is flown on.
    let mut loose = test_config();
    loose.depth.max_no_return_fraction = 1.0;
    loose.depth.max_no_return_fraction_centre = 1.0;
    let mut r = Rig::navigating(&loose);
    r.lp.depth().fault.store(3, Ordering::Relaxed);
    let o = r.ticks(8);
    assert_ne!(o.verdict.rule, Rule::DepthStale);
}

/// `depth.min_range_m`: a return nearer than the sensor's minimum range is an obstacle at
/// that range for the clearance guard, never open space.
#[test]
fn a_return_under_the_minimum_range_is_an_obstacle_at_that_range() {
    let mut r = Rig::navigating(&test_config());
    let o = r.ticks(5);
    assert_ne!(
        o.verdict.rule,
        Rule::Clearance,
        "the normal picture is clear"
    );
    r.lp.depth().fault.store(5, Ordering::Relaxed);
    let o = r.ticks(3);
    assert_eq!(o.verdict.rule, Rule::Clearance);
    assert_eq!(
        o.verdict.value, 0.2,
        "counted at depth.min_range_m, not 0.1 m"
    );
    assert_eq!(o.setpoint.vx_fwd, 0.0);
}

/// `depth.blank_frame_min_height_m`: a frame with no return is flown on (as open space)
/// only above that height on fresh telemetry; below it, or without the setting, it is
/// still a covered sensor.
#[test]
fn blank_frames_are_open_space_only_above_the_configured_height() {
    fn high(k: u64) -> Telemetry {
        let mut t = hover(k);
        t.pos_ned[2] = -6.0;
        t
    }
    let mut cfg = test_config();
    cfg.depth.blank_frame_min_height_m = Some(4.5);
    for (tel, setting, flown) in [
        (high as fn(u64) -> Telemetry, true, true),
        (hover, true, false),
        (high, false, false),
    ] {
        let c = if setting { cfg.clone() } else { test_config() };
        let mut r = Rig::navigating(&c);
        r.tel = tel;
        r.ticks(5);
        r.lp.depth().fault.store(1, Ordering::Relaxed);
        let o = r.ticks(8);
        let rejected = r.lp.counters().frames_rejected.load(Ordering::Relaxed);
        if flown {
            assert_ne!(o.verdict.rule, Rule::DepthStale, "high, setting on");
            assert_eq!(rejected, 0);
        } else {
            assert_eq!(o.verdict.rule, Rule::DepthStale, "setting {setting}");
            assert_eq!(o.setpoint.as_array(), [0.0; 3]);
            assert!(rejected >= 8);
        }
    }
    // Stale telemetry: the height is not known, so a blank frame is not flown on.
    let mut r = Rig::navigating(&cfg);
    r.tel = high;
    r.ticks(5);
    r.lp.depth().fault.store(1, Ordering::Relaxed);
    r.tel_age_us = 250_000;
    r.ticks(8);
    assert!(r.lp.counters().frames_rejected.load(Ordering::Relaxed) >= 8);
    let mut bad = Config {
        model: test_model(),
        ..test_config()
    };
    bad.validate()
        .expect("the default config with the test model is valid");
    bad.depth.blank_frame_min_height_m = Some(-1.0);
    let err = bad.validate().unwrap_err().to_string();
    assert!(err.contains("depth.blank_frame_min_height_m"), "{err}");
}

#[test]
fn pilot_override_stops_setpoints_in_the_same_tick_for_good() {
    let mut r = Rig::navigating(&test_config());
    r.ticks(5);
    let before = r.lp.link().setpoints.get();
    let mut s = r.lp.link().snap.get();
    s.heartbeat.as_mut().unwrap().custom_mode = PX4_POSCTL;
    r.lp.link().snap.set(s);
    let o = r.tick();
    assert!(!o.sent);
    assert_eq!(o.mode, "pilot_override");
    assert_eq!(r.lp.link().setpoints.get(), before, "not one more setpoint");
    // The pilot hands back OFFBOARD: we still do not take it.
    let mut s = r.lp.link().snap.get();
    s.heartbeat.as_mut().unwrap().custom_mode = PX4_OFFBOARD;
    r.lp.link().snap.set(s);
    r.ticks(120);
    assert_eq!(r.lp.link().setpoints.get(), before);
}

#[test]
fn a_long_stall_escalates_to_land_and_gives_control_away() {
    let mut cfg = test_config();
    cfg.failsafe.action = FailsafeAction::Land;
    cfg.failsafe.action_after_s = 1.0;
    let mut r = Rig::navigating(&cfg);
    r.stall().store(true, Ordering::Relaxed);
    let cmds = r.lp.link().commands.get();
    let mut landed = None;
    for _ in 0..120 {
        let o = r.tick();
        if o.verdict.rule == Rule::FailsafeLand {
            landed = Some(o);
            break;
        }
    }
    let o = landed.expect("escalated to land");
    assert_eq!(o.mode, "failsafe_land", "the hand-over is the handshake's");
    assert_eq!(r.lp.link().commands.get(), cmds + 1);
    assert_eq!(r.lp.link().last_command_id.get(), 21, "MAV_CMD_NAV_LAND");
    assert!(
        r.lp.sentence().starts_with("landing:"),
        "{}",
        r.lp.sentence()
    );
    // Fresh frames do not bring the policy back.
    r.stall().store(false, Ordering::Relaxed);
    let o = r.ticks(30);
    assert_eq!(o.verdict.rule, Rule::FailsafeLand);
    assert_eq!(o.setpoint.as_array(), [0.0; 3]);
    assert_eq!(o.mode, "failsafe_land");
    // The autopilot switching to AUTO.LAND ends our commanding, as the hand-over we
    // asked for: `done`, not a pilot override.
    let mut s = r.lp.link().snap.get();
    s.heartbeat.as_mut().unwrap().custom_mode = (4 << 16) | (6 << 24);
    r.lp.link().snap.set(s);
    let o = r.tick();
    assert!(!o.sent);
    assert_eq!(o.mode, "done");
}

/// A failsafe hold that reaches its limit with `hold_limit_action = "stop"` hands the
/// vehicle back (`handshake.hand_back`: AUTO.LOITER on PX4), as at the goal: zero setpoints
/// until the autopilot has it, then none, never again; not a hover in our mode with nobody
/// in charge. An autopilot that does not take it back gets the escalation chain, then
/// silence.
#[test]
fn the_hold_limit_stop_ends_in_a_hand_back() {
    let mut cfg = test_config();
    cfg.failsafe.action = FailsafeAction::Hold;
    cfg.failsafe.action_after_s = 1.0;
    cfg.failsafe.hold_limit_s = 1.0;
    cfg.failsafe.hold_limit_action = FailsafeAction::Stop;
    let mut r = Rig::navigating(&cfg);
    r.stall().store(true, Ordering::Relaxed);
    let cmds = r.lp.link().commands.get();
    let mut stopped = None;
    for i in 0..300 {
        let o = r.tick();
        if o.verdict.rule == Rule::FailsafeStop {
            stopped = Some((i, o));
            break;
        }
    }
    let (i, o) = stopped.expect("the hold limit acted");
    // 1 s of depth-stale hold, then 1 s of failsafe hold (60 Hz ticks, some slack).
    assert!((110..=135).contains(&i), "stopped after {i} ticks");
    assert_eq!(o.mode, "handover", "a hand-back, not silence in OFFBOARD");
    assert_eq!(r.lp.link().commands.get(), cmds + 1);
    assert_eq!(
        r.lp.link().last_command_id.get(),
        176,
        "MAV_CMD_DO_SET_MODE"
    );
    assert_eq!(r.lp.link().mode(), (4 << 16) | (3 << 24), "AUTO.LOITER");
    // The autopilot has it: done, and no setpoint from now on, camera back or not.
    let o = r.tick();
    assert_eq!(o.mode, "done");
    assert!(!o.sent);
    let sent = r.lp.link().setpoints.get();
    r.stall().store(false, Ordering::Relaxed);
    let o = r.ticks(120);
    assert_eq!(o.mode, "done");
    assert_eq!(r.lp.link().setpoints.get(), sent);
    assert!(
        r.lp.link().commands.get() <= cmds + 1,
        "no request after done"
    );

    // Not taken back: zero setpoints while the hand-back is asked for, then the
    // escalation chain, then silence.
    let mut r = Rig::navigating(&cfg);
    r.lp.link().honour_mode_requests.set(false);
    r.stall().store(true, Ordering::Relaxed);
    let mut modes: Vec<&str> = Vec::new();
    let mut last = None;
    for _ in 0..60 * 30 {
        let o = r.tick();
        if o.verdict.rule == Rule::FailsafeStop && o.mode == "handover" {
            assert!(o.sent, "zero setpoints while the hand-back is asked for");
            assert_eq!(o.setpoint.as_array(), [0.0; 3]);
        }
        if modes.last() != Some(&o.mode) {
            modes.push(o.mode);
        }
        last = Some(o);
    }
    let last = last.unwrap();
    assert_eq!(last.mode, "failsafe_stop", "{modes:?}");
    assert!(!last.sent);
    let i = modes
        .iter()
        .position(|m| *m == "handover")
        .expect("hand-back");
    assert_eq!(modes.last(), Some(&"failsafe_stop"), "{modes:?}");
    assert!(!modes[i..].contains(&"navigate"), "{modes:?}");
}

#[test]
fn a_long_stall_escalates_to_return_and_reads_as_failsafe_rtl() {
    let mut cfg = test_config();
    cfg.failsafe.action = FailsafeAction::Return;
    cfg.failsafe.action_after_s = 1.0;
    let mut r = Rig::navigating(&cfg);
    r.stall().store(true, Ordering::Relaxed);
    let mut modes = Vec::new();
    for _ in 0..240 {
        modes.push(r.tick().mode);
    }
    assert!(modes.contains(&"failsafe_rtl"), "{modes:?}");
    assert!(!modes.contains(&"pilot_override"), "{modes:?}");
    assert_eq!(
        r.lp.link().last_command_id.get(),
        20,
        "MAV_CMD_NAV_RETURN_TO_LAUNCH, repeated until honoured"
    );
    let mut s = r.lp.link().snap.get();
    s.heartbeat.as_mut().unwrap().custom_mode = (4 << 16) | (5 << 24);
    r.lp.link().snap.set(s);
    let o = r.tick();
    assert!(!o.sent);
    assert_eq!(o.mode, "done");
}

#[test]
fn outside_the_geofence_holds() {
    let mut r = Rig::navigating(&test_config());
    r.tel = |k| {
        let mut t = hover(k);
        t.pos_ned = [150.0, 0.0, -2.0];
        t
    };
    let o = r.tick();
    assert_eq!(o.verdict.rule, Rule::Geofence);
    assert_eq!(o.setpoint.as_array(), [0.0; 3]);
    assert!(r.lp.sentence().starts_with("holding: outside the geofence"));
}

#[test]
fn reaching_the_goal_holds_position() {
    let mut cfg = test_config();
    cfg.goal.position = [1.0, 0.0, 0.0];
    cfg.goal.tolerance_m = 2.0;
    let mut r = Rig::navigating(&cfg);
    let o = r.tick();
    assert_eq!(o.mode, "goal_hold");
    assert!(o.sent);
    assert_eq!(r.lp.link().last_setpoint.get().unwrap().vx, 0.0);
}

#[test]
fn the_goal_counts_in_three_dimensions_as_in_the_harness() {
    // 1.5 m ahead but 1.8 m up: within 2 m horizontally, 2.34 m away in 3-D: not reached.
    let mut cfg = test_config();
    cfg.goal.position = [1.5, 0.0, 1.8];
    cfg.goal.tolerance_m = 2.0;
    let mut r = Rig::navigating(&cfg);
    for _ in 0..5 {
        assert_eq!(r.tick().mode, "navigate");
    }
    assert!((xnav_logic::control::goal_distance([1.5, 0.0, -1.8], [0.0; 3]) - 2.343).abs() < 1e-3);
}

#[test]
fn stopping_the_loop_stops_the_setpoints() {
    // Real clock, the loop on its own thread, as the daemon runs it.
    let cfg = test_config();
    let clock = MonotonicClock;
    let mut lp = build_loop(&cfg, clock, None);
    // The loop sees the vehicle once before the pilot's hand-over switch flips.
    lp.link().update(clock.now_us(), hover(0), PX4_OFFBOARD, 0);
    let now = clock.now_us();
    lp.tick(&xnav_logic::ticker::TickInfo {
        index: 0,
        deadline_us: now,
        now_us: now,
        missed: 0,
    });
    lp.link().update(clock.now_us(), hover(0), PX4_OFFBOARD, 0);
    // FakeLink is not Sync; keep it on the loop thread: refresh the snapshot from a wrapper.
    let stop = Arc::new(AtomicBool::new(false));
    let s2 = stop.clone();
    let t = std::thread::spawn(move || {
        let lp = lp.run(&s2);
        lp.link().setpoints.get()
    });
    std::thread::sleep(std::time::Duration::from_millis(300));
    stop.store(true, Ordering::SeqCst);
    let sent = t.join().unwrap();
    // ~18 ticks in 300 ms: the zero stream of the prestream went out, then nothing more
    // can (the loop returned and gave the link back).
    assert!(sent >= 10, "{sent}");
}

#[test]
fn a_two_action_model_flies_with_the_daemon_holding_its_height() {
    let model =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/test-actor-2a.onnx");
    let mut cfg = test_config();
    cfg.limits.max_climb = 2.0;
    cfg.limits.max_descent = 2.0;
    let mut r = Rig::navigating_with(&cfg, &model);
    // At 2 m with a 5 m hold: climb at the hold's clamp, 1 m/s (down = -1).
    let mut nominal = 0;
    for _ in 0..60 {
        let o = r.tick();
        if matches!(o.verdict.rule, Rule::Nominal | Rule::Clamped) {
            nominal += 1;
            let sp = r.lp.link().last_setpoint.get().unwrap();
            assert_eq!(sp.vz, -1.0, "{sp:?}");
        }
        let e = r.lp.explanation();
        assert_eq!(e.set.len(), 2);
        assert!(
            !e.text.contains("altitude"),
            "no altitude clause: {}",
            e.text
        );
    }
    assert!(nominal > 30, "{nominal} nominal ticks");
    // 0.3 m above the hold: descend at 0.3 m/s.
    r.tel = |k| Telemetry {
        pos_ned: [0.01 * k as f32, 0.0, -5.3],
        vel_ned: [0.5, 0.0, 0.0],
        yaw: 0.0,
        yaw_rate: 0.0,
    };
    let mut seen = false;
    for _ in 0..30 {
        let o = r.tick();
        if matches!(o.verdict.rule, Rule::Nominal | Rule::Clamped) {
            let sp = r.lp.link().last_setpoint.get().unwrap();
            assert!((sp.vz - 0.3).abs() < 1e-5, "{sp:?}");
            seen = true;
        }
    }
    assert!(seen);
}

/// `limits.min_height_m`: the floor is measured by the downward rangefinder when the link
/// has a fresh reading (terrain under the vehicle), else above the local origin.
#[test]
fn the_minimum_height_stops_a_descent_over_rising_ground_seen_by_the_rangefinder() {
    let model =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/test-actor-2a.onnx");
    let mut r = Rig::navigating_with(&test_config(), &model);
    // 0.3 m above the 2-action model's 5 m hold: it descends (0.3 m/s).
    r.tel = |k| Telemetry {
        pos_ned: [0.01 * k as f32, 0.0, -5.3],
        vel_ned: [0.5, 0.0, 0.0],
        yaw: 0.0,
        yaw_rate: 0.0,
    };
    let descending = r.ticks(5);
    assert!(
        (descending.setpoint.vz_down - 0.3).abs() < 1e-5,
        "{descending:?}"
    );
    // The rangefinder sees the ground 0.8 m below: no descent, counted as an override.
    let overrides = r.lp.counters().overrides.load(Ordering::Relaxed);
    let mut floor = None;
    for _ in 0..5 {
        let mut s = r.lp.link().snap.get();
        s.rangefinder = Some(xnavd::link::Rangefinder {
            distance_m: 0.8,
            min_m: 0.1,
            max_m: 12.0,
            stamp_us: r.clock.now_us(),
        });
        r.lp.link().snap.set(s);
        floor = Some(r.tick());
    }
    let o = floor.unwrap();
    assert_eq!(o.verdict.rule, Rule::MinHeight);
    assert_eq!(o.verdict.value, 0.8);
    assert_eq!(o.setpoint.vz_down, 0.0);
    assert!(r.lp.counters().overrides.load(Ordering::Relaxed) >= overrides + 5);
    // A stale reading falls back to the local height (5.3 m): descending again.
    let o = r.ticks(20);
    assert!((o.setpoint.vz_down - 0.3).abs() < 1e-5, "{o:?}");
    // Without a rangefinder the local height counts: with the floor at 6 m, no descent
    // at 5.3 m; a fresh rangefinder reading of 8 m (a slope falling away) lets it descend.
    let mut cfg = test_config();
    cfg.limits.min_height_m = 6.0;
    let mut r = Rig::navigating_with(&cfg, &model);
    r.tel = |k| Telemetry {
        pos_ned: [0.01 * k as f32, 0.0, -5.3],
        vel_ned: [0.5, 0.0, 0.0],
        yaw: 0.0,
        yaw_rate: 0.0,
    };
    let o = r.ticks(5);
    assert_eq!(o.verdict.rule, Rule::MinHeight);
    assert!((o.verdict.value - 5.3).abs() < 1e-5, "{o:?}");
    assert_eq!(o.setpoint.vz_down, 0.0);
    let mut s = r.lp.link().snap.get();
    s.rangefinder = Some(xnavd::link::Rangefinder {
        distance_m: 8.0,
        min_m: 0.1,
        max_m: 12.0,
        stamp_us: r.clock.now_us(),
    });
    r.lp.link().snap.set(s);
    let o = r.tick();
    assert!((o.setpoint.vz_down - 0.3).abs() < 1e-5, "{o:?}");
}

/// Collects what the loop posts for the engagement store.
#[derive(Clone, Default)]
struct Posts(Arc<std::sync::Mutex<Vec<xnavd::engagement::Engagement>>>);

impl xnav_logic::ports::EngagementSink for Posts {
    fn post(&self, e: xnavd::engagement::Engagement) -> bool {
        self.0.lock().unwrap().push(e);
        true
    }
}

/// Regression (flown against ArduCopter SITL): a record of an earlier autopilot boot that
/// said "released" made the next run keep "released" as its own last word, so it never
/// wrote its own record, and a third run found only the stale one. Now every run writes
/// its own: engaged, then released when the pilot takes over.
#[test]
fn a_stale_record_does_not_stop_this_run_from_writing_its_own() {
    use xnavd::engagement::{Engagement, Status};
    let posts = Posts::default();
    let mut r = Rig::prepared(&test_config(), &test_model(), |lp| {
        lp.set_engagement(
            Some(posts.clone()),
            Some(Engagement {
                status: Status::Released,
                autopilot_boot_ms: -10_000_000,
                home_ned: [0.0; 3],
                goal_ned: [0.0; 3],
                model_hash: 0,
            }),
            0,
        )
    });
    for _ in 0..200 {
        if r.tick().mode == "navigate" {
            break;
        }
    }
    r.ticks(5);
    let mut s = r.lp.link().snap.get();
    s.heartbeat.as_mut().unwrap().custom_mode = PX4_POSCTL;
    r.lp.link().snap.set(s);
    assert_eq!(r.tick().mode, "pilot_override");
    r.ticks(3);
    let got: Vec<_> = posts.0.lock().unwrap().iter().map(|e| e.status).collect();
    assert_eq!(got, [Status::Engaged, Status::Released]);
    let boot = posts.0.lock().unwrap()[1].autopilot_boot_ms;
    assert!(
        (boot - -10_000_000).abs() > 2_000,
        "the record is about this autopilot boot"
    );
}

/// Our HEARTBEAT's `system_status` follows the daemon: STANDBY before it flies, ACTIVE
/// while it does, CRITICAL in a forced hold.
#[test]
fn the_companion_heartbeat_status_follows_the_daemon() {
    let mut r = Rig::new(&test_config());
    assert_eq!(r.lp.link().status.get(), 3, "STANDBY before the hand-over");
    for _ in 0..200 {
        if r.tick().mode == "navigate" {
            break;
        }
    }
    r.ticks(3);
    assert_eq!(r.lp.link().status.get(), 4, "ACTIVE while navigating");
    r.stall().store(true, Ordering::Relaxed);
    let o = r.ticks(20);
    assert!(o.verdict.rule.is_hold(), "{:?}", o.verdict.rule);
    assert_eq!(r.lp.link().status.get(), 5, "CRITICAL in a forced hold");
}
