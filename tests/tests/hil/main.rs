//! The HIL suite: the real `xnavd` binary flown by the real `sim-harness fly` in real
//! time, over UDP and a pty serial link, PX4 and ArduPilot flavours, nominal and under a
//! scripted fault matrix. Every test asserts the reaction twice — on the wire (what the
//! emulated autopilot received, `episode-0.fc.jsonl`) and in the daemon's own flight log
//! (the safety state of the tick that made each setpoint) — plus the invariants every
//! flight must keep ([`xnav_hil::Flown::check_invariants`]: 0 unsafe setpoints, 0 panics,
//! clean exit on SIGTERM).
//!
//! One test binary, so cargo runs the flights in parallel (one per test thread). Episodes
//! are 10-30 s; the whole file adds well under 4 minutes to `cargo test --workspace` on a
//! 2-core machine. The 10-minute soak, the latency runs and the aarch64 flight are ignored
//! (`cargo test` lists them so); `--ignored` flies them, `scripts/test.sh` the aarch64 one
//! when it built the deploy binary.
//!
//! Times: the harness clock starts before the daemon; the script (and so every `at` below)
//! starts at the daemon's first HEARTBEAT, `Flown::at` converts.

mod aarch64;
mod faults;
mod gates;
mod handover;
mod limits;
mod models;
mod nominal;
mod soak;
mod startup;

use xnav_hil::{Flown, Setpoint};

/// The first setpoint at or after `from` that satisfies `pred`.
pub fn first_after(f: &Flown, from: f64, pred: impl Fn(&Setpoint) -> bool) -> Option<&Setpoint> {
    f.setpoints.iter().find(|s| s.t >= from && pred(s))
}

/// Assert the vehicle was still flying up to `to`: more than a second's worth (30) of
/// moving setpoints that `counts` in `[from, to)` (a loaded machine engages later after the
/// hand-over, so not a fixed share of the window) and the last within 0.2 s of `to`.
pub fn assert_flying_until(
    f: &Flown,
    what: &str,
    from: f64,
    to: f64,
    counts: impl Fn(&Setpoint) -> bool,
) {
    let moving: Vec<_> = f
        .setpoints_in(from, to)
        .into_iter()
        .filter(|(_, s)| !s.is_hold() && counts(s))
        .collect();
    let last = moving.last().map_or(f64::NEG_INFINITY, |(_, s)| s.t);
    assert!(
        moving.len() > 30 && to - last < 0.2,
        "{what}: only {} moving setpoints, the last {:.3} s before the end of the window",
        moving.len(),
        to - last
    );
}

/// Assert every setpoint arriving in `[from, to)` is a hold, and that the ticks that made
/// them were in one of the `rules` safety states; at least `min` such setpoints.
pub fn assert_holds(f: &Flown, what: &str, from: f64, to: f64, rules: &[&str], min: usize) {
    let sps = f.setpoints_in(from, to);
    assert!(
        sps.len() >= min,
        "{what}: only {} setpoints in [{from:.2}, {to:.2}) s (want >= {min})",
        sps.len()
    );
    for (i, s) in &sps {
        assert!(
            s.is_hold(),
            "{what}: setpoint at {:.3} s is not a hold: vel {:?} yaw rate {}",
            s.t,
            s.vel,
            s.yaw_rate
        );
        let t = f
            .tick_for(*i)
            .unwrap_or_else(|| panic!("{what}: setpoint at {:.3} s has no tick", s.t));
        assert!(
            rules.contains(&t.safety.as_str()),
            "{what}: setpoint at {:.3} s made by a tick in safety state {:?}, want one of {rules:?}",
            s.t,
            t.safety
        );
    }
}

/// The first setpoint after `from` that moves the vehicle again, made by a tick the
/// supervisor let through (`nominal`, `clamped`, `clearance`, `min_height`): its arrival time.
pub fn resumed_at(f: &Flown, from: f64) -> Option<f64> {
    f.setpoints
        .iter()
        .enumerate()
        .find(|(i, s)| {
            s.t >= from
                && !s.is_hold()
                && f.tick_for(*i).is_some_and(|t| {
                    matches!(
                        t.safety.as_str(),
                        "nominal" | "clamped" | "clearance" | "min_height" | "fence_floor"
                    )
                })
        })
        .map(|(_, s)| s.t)
}

/// Whether a safety state is one of the supervisor's forced holds.
pub fn is_hold_rule(safety: &str) -> bool {
    matches!(
        safety,
        "non_finite"
            | "depth_stale"
            | "telemetry_stale"
            | "geofence"
            | "failsafe_hold"
            | "failsafe_land"
            | "failsafe_return"
            | "failsafe_stop"
    )
}
