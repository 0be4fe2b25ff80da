//! Property tests of the safety invariant: whatever the vehicle state, the ages of the
//! telemetry and the depth frame, the policy's outputs (NaN and infinities included) and
//! the configured limits, a setpoint that goes out is finite and inside the configured
//! envelope, and it is zero when any input is stale or missing.
//!
//! Two levels: the supervisor itself, on arbitrary inputs tick after tick (it keeps hold
//! and escalation state); and the whole control loop with the shipped test model, a fake
//! camera and a fake PX4, checking what reaches the wire.

mod common;

use common::*;
use proptest::prelude::*;
use xnav_logic::ports::{Clock, MockClock};
use xnav_logic::safety::{
    Geofence, Limits, SafetyConfig, SafetyInput, SafetyVerdict, Setpoint, Supervisor,
};
use xnav_logic::ticker::Ticker;
use xnav_policy::{Telemetry, MAX_ACTIONS};
use xnavd::config::{Config, FailsafeAction};

/// Any float, with the values that break arithmetic much more often than uniform bits
/// would give them.
fn wild_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => -50.0f32..50.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => Just(0.0f32),
        1 => Just(-0.0f32),
        1 => Just(f32::MAX),
        1 => Just(f32::MIN),
        1 => proptest::num::f32::ANY,
    ]
}

/// Mostly-sane floats: a run of ticks must also reach the rules past the finiteness check.
fn mostly_finite_f32() -> impl Strategy<Value = f32> {
    prop_oneof![12 => -20.0f32..20.0, 1 => wild_f32()]
}

/// Limits anywhere in the ranges `Config::validate` accepts, edges included.
fn limits() -> impl Strategy<Value = Limits> {
    let edge = |hi: f32| prop_oneof![Just(0.0f32), Just(hi), 0.0f32..=hi];
    (
        edge(20.0),
        edge(10.0),
        edge(10.0),
        edge(360.0),
        prop_oneof![Just(0.0f32), 0.0f32..=1000.0],
    )
        .prop_map(|(v, c, d, y, h)| Limits {
            max_v_xy: v,
            max_climb: c,
            max_descent: d,
            max_yaw_rate: y.to_radians(),
            min_height_m: (h > 0.0).then_some(h),
        })
}

fn safety_config() -> impl Strategy<Value = SafetyConfig> {
    (
        limits(),
        10u64..=10_000,
        10u64..=10_000,
        100u64..=600_000,
        prop_oneof![
            Just(FailsafeAction::Hold),
            Just(FailsafeAction::Land),
            Just(FailsafeAction::Return)
        ],
        proptest::option::of((1.0f32..1000.0, -100.0f32..5.0, 0.5f32..100.0)),
        proptest::option::of(0.0f32..=50.0),
    )
        .prop_map(
            |(limits, depth_ms, tel_ms, after_ms, action, fence, clearance)| SafetyConfig {
                limits,
                depth_stale_us: depth_ms * 1000,
                telemetry_stale_us: tel_ms * 1000,
                action_after_us: after_ms * 1000,
                action,
                geofence: fence.map(|(r, lo, hi)| Geofence {
                    radius_m: r,
                    min_rel_alt_m: lo,
                    max_rel_alt_m: hi,
                }),
                clearance: clearance.map(|d| xnav_logic::safety::ClearanceGuard {
                    margin_m: d,
                    decel_m_s2: 2.5,
                    latency_s: 0.15,
                    lag_s: 0.56,
                }),
                // The hold limit (setpoints stop) is flown in HIL; here holds last forever so
                // every tick's setpoint is checked.
                hold_limit_us: None,
                hold_limit_action: action,
            },
        )
}

/// One tick's inputs (the supervisor borrows its arrays, so they live here).
#[derive(Clone, Debug)]
struct Tick {
    dt_us: u64,
    depth_age_us: Option<u64>,
    telemetry_age_us: Option<u64>,
    telemetry: Telemetry,
    home: Option<[f32; 3]>,
    action: [f32; MAX_ACTIONS],
    command: [f32; 3],
    state: [f32; 6],
    explanation_finite: bool,
    depth_min_m: f32,
    height_m: f32,
}

fn age() -> impl Strategy<Value = Option<u64>> {
    prop_oneof![
        6 => (0u64..200_000).prop_map(Some),
        1 => (0u64..20_000_000).prop_map(Some),
        1 => Just(Some(u64::MAX)),
        1 => Just(None),
    ]
}

fn tick() -> impl Strategy<Value = Tick> {
    let f = mostly_finite_f32;
    (
        (1u64..2_000_000, age(), age()),
        (
            [f(), f(), f()],
            [f(), f(), f()],
            f(),
            f(),
            proptest::option::of([f(), f(), f()]),
        ),
        (
            [f(), f(), f()],
            [f(), f(), f()],
            [f(), f(), f(), f(), f(), f()],
        ),
        (prop_oneof![9 => Just(true), 1 => Just(false)], f(), f()),
    )
        .prop_map(
            |(
                (dt_us, da, ta),
                (pos, vel, yaw, yaw_rate, home),
                (action, command, state),
                (ef, dm, h),
            )| {
                Tick {
                    dt_us,
                    depth_age_us: da,
                    telemetry_age_us: ta,
                    telemetry: Telemetry {
                        pos_ned: pos,
                        vel_ned: vel,
                        yaw,
                        yaw_rate,
                    },
                    home,
                    action,
                    command,
                    state,
                    explanation_finite: ef,
                    depth_min_m: dm,
                    height_m: h,
                }
            },
        )
}

/// The envelope check shared by both levels: `[v_forward, v_down, yaw_rate]`.
fn within(l: &Limits, sp: [f32; 3]) -> Result<(), String> {
    let [vx, vz, yaw] = sp;
    if !sp.iter().all(|v| v.is_finite()) {
        return Err(format!("non-finite setpoint {sp:?}"));
    }
    if !(0.0..=l.max_v_xy).contains(&vx) {
        return Err(format!("forward {vx} outside 0..{}", l.max_v_xy));
    }
    if !(-l.max_climb..=l.max_descent).contains(&vz) {
        return Err(format!(
            "down {vz} outside -{}..{}",
            l.max_climb, l.max_descent
        ));
    }
    if yaw.abs() > l.max_yaw_rate {
        return Err(format!("yaw rate {yaw} beyond ±{}", l.max_yaw_rate));
    }
    Ok(())
}

fn all_finite(t: &Tick) -> bool {
    let tel = &t.telemetry;
    t.action
        .iter()
        .chain(&t.command)
        .chain(&t.state)
        .chain(&tel.pos_ned)
        .chain(&tel.vel_ned)
        .chain([&tel.yaw, &tel.yaw_rate])
        .all(|v| v.is_finite())
        && t.explanation_finite
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1000, ..ProptestConfig::default() })]

    #[test]
    fn supervisor_setpoints_stay_in_the_envelope_and_hold_on_stale_input(
        cfg in safety_config(),
        ticks in proptest::collection::vec(tick(), 1..40),
    ) {
        let mut s = Supervisor::new(cfg);
        let mut now = 5_000_000u64;
        let mut latched_before = false;
        for (k, t) in ticks.iter().enumerate() {
            now += t.dt_us;
            let (sp, v): (Setpoint, SafetyVerdict) = s.check(&SafetyInput {
                now_us: now,
                depth_age_us: t.depth_age_us,
                telemetry_age_us: t.telemetry_age_us,
                telemetry: &t.telemetry,
                home_ned: t.home,
                action: &t.action,
                command: t.command,
                state: &t.state,
                explanation_finite: t.explanation_finite,
                depth_min_m: t.depth_min_m,
                depth_ahead_m: t.depth_min_m,
                height_m: t.height_m,
            });
            let arr = sp.as_array();
            if let Err(e) = within(&cfg.limits, arr) {
                prop_assert!(false, "tick {k}: {e}; verdict {v:?}; input {t:?}");
            }
            let stale = t.depth_age_us.is_none_or(|a| a > cfg.depth_stale_us)
                || t.telemetry_age_us.is_none_or(|a| a > cfg.telemetry_stale_us);
            if stale || !all_finite(t) || latched_before {
                prop_assert_eq!(arr, [0.0; 3], "tick {}: must hold; verdict {:?}; input {:?}", k, v, t);
                prop_assert!(v.rule.is_hold(), "tick {}: rule {:?} is no hold", k, v.rule);
            }
            // At or below the fence's floor (or with the height relative to home unknown)
            // nothing descends, whichever rule decided.
            if let (Some(g), Some(home)) = (cfg.geofence, t.home) {
                let rel_alt = home[2] - t.telemetry.pos_ned[2];
                if rel_alt.is_nan() || rel_alt <= g.min_rel_alt_m {
                    prop_assert!(arr[1] <= 0.0, "tick {}: descent {} at {} m relative to home (floor {}); verdict {:?}", k, arr[1], rel_alt, g.min_rel_alt_m, v);
                }
            }
            if latched_before {
                prop_assert!(s.latched(), "a land/return escalation never unlatches");
            }
            latched_before = s.latched();
        }
    }
}

/// One control-loop tick as the test drives it.
#[derive(Clone, Debug)]
struct LoopTick {
    telemetry: Telemetry,
    telemetry_age_us: u64,
    camera_stalled: bool,
    camera_delay_us: u64,
}

fn loop_tick() -> impl Strategy<Value = LoopTick> {
    (
        (
            mostly_finite_f32(),
            mostly_finite_f32(),
            prop_oneof![4 => -10.0f32..-0.5, 1 => wild_f32()],
        ),
        [
            mostly_finite_f32(),
            mostly_finite_f32(),
            mostly_finite_f32(),
        ],
        mostly_finite_f32(),
        mostly_finite_f32(),
        prop_oneof![8 => 0u64..40_000, 1 => 0u64..3_000_000],
        prop_oneof![12 => Just(false), 1 => Just(true)],
        prop_oneof![8 => 0u64..30_000, 1 => 0u64..3_000_000],
    )
        .prop_map(
            |((n, e, d), vel, yaw, yaw_rate, tel_age, stalled, delay)| LoopTick {
                telemetry: Telemetry {
                    pos_ned: [n, e, d],
                    vel_ned: vel,
                    yaw,
                    yaw_rate,
                },
                telemetry_age_us: tel_age,
                camera_stalled: stalled,
                camera_delay_us: delay,
            },
        )
}

/// A daemon configuration with random limits and staleness bounds (valid ones only).
fn loop_config() -> impl Strategy<Value = Config> {
    (
        limits(),
        17u32..=2_000,
        10u32..=2_000,
        0.1f32..5.0,
        any::<bool>(),
    )
        .prop_map(|(l, depth_ms, tel_ms, after_s, land)| {
            let mut c = Config {
                model: test_model(),
                ..Config::default()
            };
            c.limits.max_v_xy = l.max_v_xy;
            c.limits.max_climb = l.max_climb;
            c.limits.max_descent = l.max_descent;
            c.limits.max_yaw_rate_deg_s = l.max_yaw_rate.to_degrees().min(360.0);
            c.limits.min_height_m = l.min_height_m.unwrap_or(0.0);
            c.failsafe.depth_stale_ms = depth_ms;
            c.failsafe.telemetry_stale_ms = tel_ms;
            c.failsafe.action_after_s = after_s;
            c.failsafe.action = if land {
                FailsafeAction::Land
            } else {
                FailsafeAction::Hold
            };
            c
        })
}

proptest! {
    // Each case builds the loop (model load) and flies ~2.5 s of ticks: few cases.
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn the_loop_only_sends_setpoints_in_the_envelope_and_zero_on_stale_input(
        cfg in loop_config(),
        ticks in proptest::collection::vec(loop_tick(), 100..160),
    ) {
        prop_assume!(cfg.validate().is_ok());
        let limits = cfg.safety_config().limits;
        let clock = MockClock::at(1_000_000);
        let mut lp = build_loop(&cfg, clock.clone(), None);
        let mut ticker = Ticker::new(clock.now_us(), lp.period_us());
        lp.link().update(1_000_000, Telemetry::default(), PX4_POSCTL, 10_000);
        let depth_stale_us = u64::from(cfg.failsafe.depth_stale_ms) * 1000;
        let tel_stale_us = u64::from(cfg.failsafe.telemetry_stale_ms) * 1000;
        let mut last_frame_us: Option<u64> = None;
        for (k, t) in ticks.iter().enumerate() {
            let info = ticker.wait(&clock);
            let link = lp.link();
            link.update(info.now_us, t.telemetry, link.mode(), t.telemetry_age_us);
            lp.depth().stalled.store(t.camera_stalled, std::sync::atomic::Ordering::Relaxed);
            // The fake camera stamps each new frame `delay_us` before the clock's now.
            let delay = t.camera_delay_us;
            lp.depth().delay_us.store(delay, std::sync::atomic::Ordering::Relaxed);
            if !t.camera_stalled {
                last_frame_us = Some(info.now_us.saturating_sub(delay));
            }
            let before = lp.link().setpoints.get();
            let o = lp.tick(&info);
            if lp.link().setpoints.get() == before {
                continue; // nothing went out
            }
            let sp = lp.link().last_setpoint.get().expect("decoded setpoint");
            prop_assert_eq!(sp.vy, 0.0);
            if let Err(e) = within(&limits, [sp.vx, sp.vz, sp.yaw_rate]) {
                prop_assert!(false, "tick {k}: {e}; outcome {o:?}; input {t:?}");
            }
            let depth_stale = last_frame_us.is_none_or(|f| info.now_us.saturating_sub(f) > depth_stale_us);
            let tel = &t.telemetry;
            let tel_bad = t.telemetry_age_us > tel_stale_us
                || !tel.pos_ned.iter().chain(&tel.vel_ned).chain([&tel.yaw, &tel.yaw_rate]).all(|v| v.is_finite());
            if depth_stale || tel_bad {
                prop_assert_eq!(
                    [sp.vx, sp.vz, sp.yaw_rate], [0.0; 3],
                    "tick {}: stale or bad input must send zero; outcome {:?}; input {:?}", k, o, t
                );
            }
        }
    }
}
