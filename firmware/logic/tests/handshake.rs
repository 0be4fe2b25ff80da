//! The handshake state machine, per autopilot flavour: engage, confirm from the heartbeat
//! (not the ACK), pilot override, heartbeat loss, goal behaviours, refusals.

use mavlink::dialects::common::MavCmd;
use xnav_logic::handshake::{
    AtGoal, Engage, Flavour, Handover, Handshake, HandshakeConfig, ReadyMode, Step,
};
use xnav_logic::vehicle::{CommandAck, ExtendedState, HeartbeatInfo, RcChannels, VehicleSnapshot};

const TICK: u64 = 16_667; // 60 Hz, µs
const PX4: u8 = 12;
const APM: u8 = 3;

fn px4_mode(main: u32, sub: u32) -> u32 {
    (main << 16) | (sub << 24)
}

/// A test vehicle: a heartbeat that the test edits, re-stamped every second.
struct Vehicle {
    hb: HeartbeatInfo,
    snap: VehicleSnapshot,
    alive: bool,
    /// Report "in the air" the way the firmware does (PX4: EXTENDED_SYS_STATE; ArduPilot:
    /// system_status ACTIVE, already in `hb`, and a height 5 m above home); false leaves
    /// the landed state and position to the test.
    flying: bool,
    /// The pilot's hand-over switch (RC channel [`SWITCH`]) is high.
    switch_high: bool,
}

/// The hand-over switch's RC channel in these tests.
const SWITCH: u8 = 8;

impl Vehicle {
    fn new(autopilot: u8, custom_mode: u32, armed: bool) -> Self {
        let hb = HeartbeatInfo {
            custom_mode,
            base_mode: 1 | if armed { 128 } else { 0 },
            autopilot,
            mav_type: 2,
            system_status: 4,
            stamp_us: 0,
            count: 0,
        };
        Self {
            hb,
            snap: VehicleSnapshot::default(),
            alive: true,
            flying: true,
            switch_high: false,
        }
    }

    /// The snapshot at `now`: a fresh heartbeat each whole second while alive.
    fn at(&mut self, now: u64) -> &VehicleSnapshot {
        if self.alive
            && (self.snap.heartbeat.is_none() || now / 1_000_000 != self.hb.stamp_us / 1_000_000)
        {
            self.hb.stamp_us = now;
            self.hb.count += 1;
            self.snap.heartbeat = Some(self.hb);
        }
        if self.alive {
            let mut raw_us = [1500u16; 18];
            raw_us[usize::from(SWITCH) - 1] = if self.switch_high { 1900 } else { 1000 };
            self.snap.rc = Some(RcChannels {
                raw_us,
                count: 16,
                stamp_us: now,
            });
        }
        if self.alive && self.flying {
            if self.hb.autopilot == PX4 {
                self.snap.extended = Some(ExtendedState {
                    landed_state: 2,
                    vtol_state: 0,
                    stamp_us: now,
                });
            } else {
                self.snap.telemetry.pos_ned = [0.0, 0.0, -5.0];
                self.snap.position_us = Some(now);
            }
        }
        &self.snap
    }

    /// Change the mode and deliver that heartbeat at once.
    fn switch(&mut self, custom_mode: u32, now: u64) {
        self.hb.custom_mode = custom_mode;
        self.hb.stamp_us = now;
        self.hb.count += 1;
        self.snap.heartbeat = Some(self.hb);
    }
}

struct Run {
    hs: Handshake,
    now: u64,
    commands: Vec<(u64, MavCmd, [f32; 7])>,
    /// Before the first tick the machine sees the vehicle once with the hand-over switch
    /// low, then the pilot flips it high (false: nobody hands over).
    hand_over: bool,
    primed: bool,
}

impl Run {
    fn new(cfg: HandshakeConfig) -> Self {
        cfg.validate().expect("valid config");
        Self {
            hs: Handshake::new(&cfg),
            now: 5_000_000,
            commands: Vec::new(),
            hand_over: true,
            primed: false,
        }
    }

    /// A run in which nobody hands the vehicle over.
    fn without_hand_over(cfg: HandshakeConfig) -> Self {
        Self {
            hand_over: false,
            ..Self::new(cfg)
        }
    }

    fn tick(&mut self, v: &mut Vehicle, at_goal: bool) -> Step {
        if self.hand_over && !self.primed {
            self.primed = true;
            v.switch_high = false;
            if let Some(c) = self.hs.step(self.now, v.at(self.now), at_goal).command {
                self.commands.push((self.now, c.command, c.params));
            }
            v.switch_high = true;
        }
        self.now += TICK;
        let s = self.hs.step(self.now, v.at(self.now), at_goal);
        assert!(!(s.may_navigate && s.stream_zero), "both set: {s:?}");
        if let Some(c) = s.command {
            self.commands.push((self.now, c.command, c.params));
        }
        s
    }

    /// Tick until the state is `state` (panics after `max_s` seconds).
    fn until(&mut self, v: &mut Vehicle, state: &str, max_s: f64) -> Step {
        let end = self.now + (max_s * 1e6) as u64;
        while self.now < end {
            let s = self.tick(v, false);
            if s.state == state {
                return s;
            }
        }
        panic!("never reached {state}; in {}", self.hs.state());
    }
}

/// Requests from the pilot's position modes after the hand-over switch.
fn base() -> HandshakeConfig {
    HandshakeConfig {
        engage: Engage::Request,
        ready_modes: vec![ReadyMode::Posctl, ReadyMode::Loiter],
        handover_switch_channel: SWITCH,
        ..HandshakeConfig::default()
    }
}

fn px4() -> HandshakeConfig {
    HandshakeConfig {
        flavour: Flavour::Px4,
        ..base()
    }
}

#[test]
fn px4_full_sequence_confirmed_by_heartbeat_not_ack() {
    let mut v = Vehicle::new(PX4, px4_mode(3, 0), true); // POSCTL
    let mut r = Run::new(px4());
    let s = r.tick(&mut v, false);
    assert_eq!(s.state, "prestream");
    assert!(s.stream_zero && !s.may_navigate && s.command.is_none());
    let t_start = r.now;
    let s = r.until(&mut v, "request_mode", 2.0);
    // At least one second of zero setpoints before the request.
    assert!(
        r.now - t_start >= 1_000_000,
        "pre-stream {} µs",
        r.now - t_start
    );
    let c = s.command.expect("mode request");
    assert_eq!(c.command, MavCmd::MAV_CMD_DO_SET_MODE);
    assert_eq!(c.params[..2], [1.0, 6.0]);
    assert!(s.stream_zero);
    // An ACK alone does not count.
    v.snap.ack = Some(CommandAck {
        command: 176,
        result: 0,
        target: (1, 191),
        stamp_us: r.now,
        count: 1,
    });
    for _ in 0..10 {
        let s = r.tick(&mut v, false);
        assert_eq!(s.state, "request_mode");
        assert!(!s.may_navigate);
    }
    // The heartbeat says OFFBOARD: navigate in that same tick.
    v.switch(px4_mode(6, 0), r.now + 1);
    let s = r.tick(&mut v, false);
    assert_eq!(s.state, "navigate");
    assert!(s.may_navigate && !s.stream_zero);
    assert!(r.hs.in_control());
    assert_eq!(r.commands.len(), 1);
}

#[test]
fn px4_mode_request_is_retried_then_left_to_the_pilot() {
    let mut v = Vehicle::new(PX4, px4_mode(3, 0), true);
    let mut r = Run::new(px4());
    r.until(&mut v, "wait_pilot", 10.0);
    assert_eq!(r.commands.len(), 3, "mode_attempts = 3");
    // retries about one second apart
    assert!(r.commands[1].0 - r.commands[0].0 >= 1_000_000);
    // Streaming zero continues while waiting for the pilot, no more requests.
    for _ in 0..200 {
        let s = r.tick(&mut v, false);
        assert!(s.stream_zero && s.command.is_none());
    }
    v.switch(px4_mode(6, 0), r.now + 1);
    assert!(r.tick(&mut v, false).may_navigate);
}

#[test]
fn pilot_override_stops_commanding_in_the_same_tick_and_forever() {
    for (autopilot, ours, theirs, flavour) in [
        (PX4, px4_mode(6, 0), px4_mode(3, 0), Flavour::Px4),
        (APM, 4, 5, Flavour::Ardupilot),
    ] {
        let mut v = Vehicle::new(autopilot, ours, true);
        let mut r = Run::new(HandshakeConfig { flavour, ..base() });
        // Already in our mode after the pre-stream (e.g. the pilot switched first).
        r.until(&mut v, "navigate", 3.0);
        assert!(r.commands.is_empty());
        for _ in 0..30 {
            assert!(r.tick(&mut v, false).may_navigate);
        }
        // The pilot takes over: the heartbeat arrives, this very tick sends nothing.
        v.switch(theirs, r.now + 1);
        let s = r.tick(&mut v, false);
        assert_eq!(s.state, "pilot_override");
        assert!(!s.may_navigate && !s.stream_zero && s.command.is_none());
        // Even if the pilot switches back, we never ask, and never resume by ourselves.
        for i in 0..600 {
            if i == 300 {
                v.switch(ours, r.now + 1);
            }
            let s = r.tick(&mut v, false);
            assert!(!s.may_navigate && !s.stream_zero && s.command.is_none());
            assert_eq!(s.state, "pilot_override");
        }
        assert!(r.commands.is_empty(), "never re-requested");
    }
}

#[test]
fn ardupilot_requests_guided_and_lands_at_goal() {
    let mut v = Vehicle::new(APM, 5, true); // LOITER
    let mut r = Run::new(HandshakeConfig {
        flavour: Flavour::Auto,
        at_goal: AtGoal::Land,
        ..base()
    });
    let s = r.until(&mut v, "request_mode", 2.0);
    assert_eq!(s.command.expect("guided").params[..2], [1.0, 4.0]);
    assert_eq!(r.hs.flavour(), Some(Flavour::Ardupilot));
    v.switch(4, r.now + 1);
    assert!(r.tick(&mut v, false).may_navigate);
    // At the goal: request LAND, hold still until the autopilot has switched.
    let s = r.tick(&mut v, true);
    assert_eq!(s.state, "goal_handover");
    assert!(s.stream_zero && !s.may_navigate);
    assert_eq!(s.command.expect("land").params[..2], [1.0, 9.0]);
    v.switch(9, r.now + 1);
    let s = r.tick(&mut v, true);
    assert_eq!(s.state, "done");
    assert!(!s.may_navigate && !s.stream_zero);
}

#[test]
fn px4_loiter_and_hold_at_goal() {
    let mut v = Vehicle::new(PX4, px4_mode(6, 0), true);
    let mut r = Run::new(HandshakeConfig {
        at_goal: AtGoal::Loiter,
        ..px4()
    });
    r.until(&mut v, "navigate", 3.0);
    let s = r.tick(&mut v, true);
    assert_eq!(s.command.expect("loiter").params[..3], [1.0, 4.0, 3.0]);
    v.switch(px4_mode(4, 3), r.now + 1);
    assert_eq!(r.tick(&mut v, true).state, "done");

    let mut v = Vehicle::new(PX4, px4_mode(6, 0), true);
    let mut r = Run::new(px4()); // hold
    r.until(&mut v, "navigate", 3.0);
    let s = r.tick(&mut v, true);
    assert_eq!(s.state, "goal_hold");
    assert!(s.stream_zero && s.command.is_none());
    // goal reached latches: leaving the 2 m circle does not resume navigation
    assert_eq!(r.tick(&mut v, false).state, "goal_hold");
    // a pilot override is still honoured while holding
    v.switch(px4_mode(2, 0), r.now + 1);
    let s = r.tick(&mut v, false);
    assert_eq!(s.state, "pilot_override");
    assert!(!s.stream_zero);
}

#[test]
fn failsafe_handover_reads_as_done_not_as_a_pilot_override() {
    let land = MavCmd::MAV_CMD_NAV_LAND;
    let rtl = MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH;
    for (autopilot, ours, to, want, name, confirmed) in [
        (
            PX4,
            px4_mode(6, 0),
            Handover::Land,
            land,
            "failsafe_land",
            px4_mode(4, 6),
        ),
        (
            PX4,
            px4_mode(6, 0),
            Handover::Return,
            rtl,
            "failsafe_rtl",
            px4_mode(4, 5),
        ),
        (APM, 4, Handover::Return, rtl, "failsafe_rtl", 6),
        (APM, 4, Handover::Land, land, "failsafe_land", 9),
    ] {
        let mut v = Vehicle::new(autopilot, ours, true);
        // Enough attempts that the first mode is still asked for after 5 s.
        let mut r = Run::new(HandshakeConfig {
            mode_attempts: 20,
            ..base()
        });
        // Not in control yet: nothing to hand over.
        assert!(r.hs.hand_over(r.now, to).is_none());
        r.until(&mut v, "navigate", 3.0);
        let c = r.hs.hand_over(r.now, to).expect("in control");
        assert_eq!(c.command, want);
        assert_eq!(r.hs.state(), name);
        assert!(r.hs.hand_over(r.now, to).is_none(), "already handing over");
        // Zero setpoints until the autopilot confirms; the request is repeated every
        // mode_retry_s.
        let mut repeats = 0;
        for _ in 0..70 * 5 {
            let s = r.tick(&mut v, false);
            assert_eq!(s.state, name);
            assert!(s.stream_zero && !s.may_navigate);
            if let Some(c) = s.command {
                assert_eq!(c.command, want);
                repeats += 1;
            }
        }
        assert_eq!(repeats, 5, "repeated after each mode_retry_s");
        v.switch(confirmed, r.now + 1);
        let s = r.tick(&mut v, false);
        assert_eq!(s.state, "done");
        assert!(!s.stream_zero && !s.may_navigate);
    }
}

/// A failsafe the autopilot does not honour moves on along the escalation chain, and then
/// stops streaming so that the autopilot's own offboard-loss failsafe acts.
#[test]
fn a_refused_failsafe_escalates_then_stops_streaming() {
    let mut v = Vehicle::new(APM, 4, true);
    let mut r = Run::new(HandshakeConfig {
        flavour: Flavour::Ardupilot,
        ..base()
    });
    r.until(&mut v, "navigate", 3.0);
    let c = r.hs.hand_over(r.now, Handover::Return).expect("in control");
    assert_eq!(c.command, MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH);
    let mut asked = vec![c.command];
    let mut states = vec![];
    for _ in 0..60 * 10 {
        let s = r.tick(&mut v, false);
        if states.last() != Some(&s.state) {
            states.push(s.state);
        }
        if let Some(c) = s.command {
            asked.push(c.command);
        }
        if s.state == "failsafe_stop" {
            assert!(!s.stream_zero && !s.may_navigate && s.command.is_none());
        }
    }
    let (rtl, land) = (
        MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH,
        MavCmd::MAV_CMD_NAV_LAND,
    );
    assert_eq!(asked, [rtl, rtl, rtl, land, land, land], "3 attempts each");
    assert_eq!(states, ["failsafe_rtl", "failsafe_land", "failsafe_stop"]);
}

/// At the goal with `at_goal = "hold"`: held for `goal_hold_s`, then handed back; an
/// autopilot that does not take it back gets no more setpoints.
#[test]
fn the_goal_hold_ends_in_a_hand_back() {
    let mut v = Vehicle::new(PX4, px4_mode(6, 0), true);
    let mut r = Run::new(HandshakeConfig {
        goal_hold_s: 2.0,
        ..px4()
    });
    r.until(&mut v, "navigate", 3.0);
    let held_at = r.now;
    assert_eq!(r.tick(&mut v, true).state, "goal_hold");
    let s = loop {
        let s = r.tick(&mut v, true);
        if s.command.is_some() {
            break s;
        }
        assert_eq!(s.state, "goal_hold");
        assert!(s.stream_zero);
    };
    assert!(r.now - held_at >= 2_000_000);
    assert_eq!(s.state, "goal_handover");
    assert_eq!(
        s.command.unwrap().params[..3],
        [1.0, 4.0, 3.0],
        "AUTO.LOITER"
    );
    v.switch(px4_mode(4, 3), r.now + 1);
    assert_eq!(r.tick(&mut v, true).state, "done");
    // Not taken back: after mode_attempts, silence.
    let mut v = Vehicle::new(PX4, px4_mode(6, 0), true);
    let mut r = Run::new(HandshakeConfig {
        goal_hold_s: 1.0,
        ..px4()
    });
    r.until(&mut v, "navigate", 3.0);
    for _ in 0..60 * 6 {
        r.tick(&mut v, true);
    }
    let s = r.tick(&mut v, true);
    assert_eq!(s.state, "failsafe_stop");
    assert!(!s.stream_zero && !s.may_navigate && s.command.is_none());
}

#[test]
fn heartbeat_loss_stops_then_resumes_only_in_our_mode() {
    let mut v = Vehicle::new(PX4, px4_mode(6, 0), true);
    let mut r = Run::new(px4());
    r.until(&mut v, "navigate", 3.0);
    v.alive = false;
    let lost_at = v.hb.stamp_us;
    let s = r.until(&mut v, "link_lost", 5.0);
    assert!(!s.may_navigate && !s.stream_zero);
    // lost after the configured 3 s, not before
    assert!(r.now - lost_at > 3_000_000 && r.now - lost_at < 3_100_000);
    for _ in 0..100 {
        assert_eq!(r.tick(&mut v, false).state, "link_lost");
    }
    // back in OFFBOARD: resume
    v.alive = true;
    v.switch(px4_mode(6, 0), r.now + 1);
    assert!(r.tick(&mut v, false).may_navigate);

    // back in another mode (the autopilot's failsafe or the pilot): never again
    v.alive = false;
    r.until(&mut v, "link_lost", 5.0);
    v.alive = true;
    v.switch(px4_mode(4, 3), r.now + 1);
    let s = r.tick(&mut v, false);
    assert_eq!(s.state, "control_lost");
    for _ in 0..200 {
        let s = r.tick(&mut v, false);
        assert!(!s.may_navigate && !s.stream_zero && s.command.is_none());
    }
}

/// A heartbeat loss before control was taken asks for a new hand-over: what happened while
/// the autopilot was not heard (an RTL, the pilot's own switch) is unknown.
#[test]
fn heartbeat_loss_before_control_needs_a_new_hand_over() {
    let mut v = Vehicle::new(PX4, px4_mode(3, 0), true);
    let mut r = Run::new(px4());
    assert_eq!(r.tick(&mut v, false).state, "prestream");
    v.alive = false;
    r.until(&mut v, "link_lost", 5.0);
    v.alive = true;
    v.switch(px4_mode(3, 0), r.now + 1);
    for _ in 0..300 {
        let s = r.tick(&mut v, false);
        assert_eq!(s.state, "wait_handover");
        assert!(!s.stream_zero && !s.may_navigate && s.command.is_none());
    }
    // The pilot flips the switch again: low, then high.
    v.switch_high = false;
    assert_eq!(r.tick(&mut v, false).state, "wait_handover");
    v.switch_high = true;
    assert_eq!(r.tick(&mut v, false).state, "prestream");
}

/// Nothing but the pilot's hand-over, seen by this daemon, engages an airborne vehicle:
/// not our own mode found on arrival, not the pilot's position mode, never RTL or LAND.
#[test]
fn an_airborne_vehicle_nobody_handed_over_is_never_taken() {
    for (autopilot, flavour, mode) in [
        (PX4, Flavour::Px4, px4_mode(3, 0)),
        (PX4, Flavour::Px4, px4_mode(6, 0)),
        (PX4, Flavour::Px4, px4_mode(4, 5)),
        (PX4, Flavour::Px4, px4_mode(4, 6)),
        (APM, Flavour::Ardupilot, 5),
        (APM, Flavour::Ardupilot, 4),
        (APM, Flavour::Ardupilot, 6),
        (APM, Flavour::Ardupilot, 9),
    ] {
        let mut v = Vehicle::new(autopilot, mode, true);
        let mut r = Run::without_hand_over(HandshakeConfig { flavour, ..base() });
        for _ in 0..600 {
            let s = r.tick(&mut v, false);
            assert_eq!(s.state, "wait_handover", "mode {mode:#x}");
            assert!(!s.may_navigate && !s.stream_zero && s.command.is_none());
        }
        assert!(r.commands.is_empty());
        assert_eq!(r.hs.handed_over_by(), None);
    }
    // ArduPilot: the pilot switches to ALT_HOLD and back to GUIDED: that is a hand-over.
    let mut v = Vehicle::new(APM, 4, true);
    let mut r = Run::without_hand_over(HandshakeConfig {
        flavour: Flavour::Ardupilot,
        ..base()
    });
    r.until(&mut v, "wait_handover", 1.0);
    v.switch(2, r.now + 1);
    assert_eq!(r.tick(&mut v, false).state, "wait_handover");
    v.switch(4, r.now + 1);
    assert_eq!(r.tick(&mut v, false).state, "prestream");
    assert_eq!(
        r.hs.handed_over_by(),
        Some("the pilot switched to our mode")
    );
    r.until(&mut v, "navigate", 2.0);
    assert!(r.commands.is_empty(), "the pilot chose GUIDED: no request");
}

/// A pending request is dropped the moment the mode changes away from the one it was sent
/// from, and never sent again in this flight; the pilot's own switch still engages.
#[test]
fn a_pending_request_is_dropped_when_the_pilot_changes_the_mode() {
    let mut v = Vehicle::new(PX4, px4_mode(3, 0), true); // POSCTL
    let mut r = Run::new(px4());
    r.until(&mut v, "request_mode", 2.0);
    assert_eq!(r.commands.len(), 1);
    v.switch(px4_mode(2, 0), r.now + 1); // ALTCTL
    let s = r.tick(&mut v, false);
    // The pilot's vehicle now: nothing at all, until it is handed over again.
    assert_eq!(s.state, "wait_handover");
    assert!(s.command.is_none() && !s.stream_zero && !s.may_navigate);
    for _ in 0..300 {
        let s = r.tick(&mut v, false);
        assert!(s.command.is_none() && !s.stream_zero && !s.may_navigate);
    }
    // Back in a ready mode (a hand-over): streaming again, but no request (the pilot chose
    // after the request).
    v.switch(px4_mode(3, 0), r.now + 1);
    for _ in 0..600 {
        let s = r.tick(&mut v, false);
        assert!(s.command.is_none() && !s.may_navigate, "{s:?}");
    }
    assert_eq!(r.hs.state(), "wait_pilot");
    assert_eq!(r.commands.len(), 1, "never asked again");
    v.switch(px4_mode(6, 0), r.now + 1);
    assert!(r.tick(&mut v, false).may_navigate);
}

/// Handed over, but in RTL or LAND, or with the autopilot in a failsafe state: no request.
#[test]
fn never_requested_from_rtl_land_or_a_failsafe() {
    for (autopilot, flavour, mode) in [
        (PX4, Flavour::Px4, px4_mode(4, 5)),
        (PX4, Flavour::Px4, px4_mode(4, 6)),
        (APM, Flavour::Ardupilot, 6),
        (APM, Flavour::Ardupilot, 9),
    ] {
        let mut v = Vehicle::new(autopilot, mode, true);
        let mut r = Run::new(HandshakeConfig { flavour, ..base() });
        for _ in 0..600 {
            let s = r.tick(&mut v, false);
            // Not even zero setpoints: the autopilot flies it by itself.
            assert!(
                s.command.is_none() && !s.may_navigate && !s.stream_zero,
                "mode {mode:#x}: {s:?}"
            );
        }
        assert!(r.commands.is_empty(), "mode {mode:#x}");
    }
    // MAV_STATE_CRITICAL (a failsafe) in the pilot's POSCTL: not even a pre-stream.
    let mut v = Vehicle::new(PX4, px4_mode(3, 0), true);
    v.hb.system_status = 5;
    let mut r = Run::new(px4());
    for _ in 0..600 {
        let s = r.tick(&mut v, false);
        assert_eq!(s.state, "autopilot_failsafe");
        assert!(!s.stream_zero && !s.may_navigate && s.command.is_none());
    }
    v.hb.system_status = 4;
    v.switch(px4_mode(3, 0), r.now + 1);
    r.until(&mut v, "request_mode", 2.0);
}

#[test]
fn ready_modes_are_checked() {
    let e: Result<HandshakeConfig, _> = toml::from_str("ready_modes = [\"rtl\"]");
    assert!(e.expect_err("rtl").to_string().contains("rtl"));
    let e: Result<HandshakeConfig, _> = toml::from_str("ready_modes = [\"land\"]");
    assert!(e.is_err());
    let bad = HandshakeConfig {
        engage: Engage::Request,
        ..HandshakeConfig::default()
    };
    let e = bad
        .validate()
        .expect_err("request without ready modes")
        .to_string();
    assert!(e.contains("handshake.ready_modes"), "{e}");
    let d = HandshakeConfig::default();
    assert_eq!(
        d.engage,
        Engage::WaitForPilot,
        "the pilot's switch by default"
    );
    assert!(d.ready_modes.is_empty());
    d.validate().expect("defaults are valid");
}

#[test]
fn waits_for_arming_and_stops_on_disarm() {
    let mut v = Vehicle::new(PX4, px4_mode(6, 0), false);
    let mut r = Run::new(px4());
    for _ in 0..120 {
        let s = r.tick(&mut v, false);
        assert_eq!(s.state, "wait_armed");
        assert!(!s.stream_zero && !s.may_navigate);
    }
    v.hb.base_mode |= 128;
    r.until(&mut v, "navigate", 3.0);
    v.hb.base_mode &= !128;
    v.switch(px4_mode(6, 0), r.now + 1);
    let s = r.tick(&mut v, false);
    assert_eq!(s.state, "disarmed");
    assert!(!s.may_navigate && !s.stream_zero);
}

#[test]
fn waits_until_airborne_when_the_landed_state_is_reported() {
    let mut v = Vehicle::new(PX4, px4_mode(3, 0), true);
    v.flying = false;
    let mut r = Run::new(px4());
    let ground = |now| ExtendedState {
        landed_state: 1, // ON_GROUND
        vtol_state: 0,
        stamp_us: now,
    };
    for _ in 0..120 {
        v.snap.extended = Some(ground(r.now));
        let s = r.tick(&mut v, false);
        assert_eq!(s.state, "wait_airborne");
        assert!(!s.stream_zero && !s.may_navigate && s.command.is_none());
    }
    // Taking off: in the air now.
    v.snap.extended = Some(ExtendedState {
        landed_state: 2,
        ..ground(r.now)
    });
    assert_eq!(r.tick(&mut v, false).state, "prestream");
    // Back on the ground before the request: stop streaming, wait again.
    v.snap.extended = Some(ground(r.now));
    assert_eq!(r.tick(&mut v, false).state, "wait_airborne");
    // Taking off or landing is not "in the air" yet.
    for ls in [3, 4] {
        v.snap.extended = Some(ExtendedState {
            landed_state: ls,
            ..ground(r.now)
        });
        assert_eq!(
            r.tick(&mut v, false).state,
            "wait_airborne",
            "landed state {ls}"
        );
    }
    // A report older than heartbeat_timeout_s says nothing; nor does none at all, nor
    // MAV_LANDED_STATE_UNDEFINED: unknown is never taken for airborne.
    for ext in [
        Some(ExtendedState {
            landed_state: 2,
            ..ground(r.now - 4_000_000)
        }),
        None,
        Some(ExtendedState {
            landed_state: 0,
            ..ground(r.now)
        }),
    ] {
        v.snap.extended = ext;
        for _ in 0..60 {
            let s = r.tick(&mut v, false);
            assert_eq!(s.state, "airborne_unknown", "{ext:?}");
            assert!(!s.stream_zero && !s.may_navigate && s.command.is_none());
        }
    }
    // A PX4 heartbeat's ACTIVE only means armed: still unknown.
    assert_eq!(v.hb.system_status, 4);
    let (air, why) = r.hs.airborne(r.now, &v.snap);
    assert_eq!(air, None);
    assert!(why.contains("EXTENDED_SYS_STATE"), "{why}");
    // And the check can be switched off.
    let mut v = Vehicle::new(PX4, px4_mode(3, 0), true);
    v.flying = false;
    let mut r = Run::new(HandshakeConfig {
        require_airborne: false,
        ..px4()
    });
    v.snap.extended = Some(ground(r.now));
    assert_eq!(r.tick(&mut v, false).state, "prestream");
}

/// Regression: ArduCopter streams no EXTENDED_SYS_STATE, and with no landed state the
/// check did not block, so an armed copter on the ground in GUIDED was engaged.
#[test]
fn ardupilot_without_extended_sys_state_uses_heartbeat_status_and_height() {
    let apm = || HandshakeConfig {
        flavour: Flavour::Ardupilot,
        ..base()
    };
    // Armed on the ground in GUIDED: STANDBY (land_complete), height 0.
    let mut v = Vehicle::new(APM, 4, true);
    v.flying = false;
    v.hb.system_status = 3;
    let mut r = Run::new(apm());
    for _ in 0..600 {
        v.snap.position_us = Some(r.now);
        let s = r.tick(&mut v, false);
        assert_eq!(s.state, "wait_airborne");
        assert!(!s.stream_zero && !s.may_navigate && s.command.is_none());
    }
    // ACTIVE (flying) but no height known: unknown, still refused.
    v.hb.system_status = 4;
    v.switch(4, r.now + 1);
    v.snap.position_us = None;
    assert_eq!(r.tick(&mut v, false).state, "airborne_unknown");
    // ACTIVE below min_airborne_height_m (0.5 m): not yet.
    v.snap.telemetry.pos_ned = [0.0, 0.0, -0.3];
    v.snap.position_us = Some(r.now);
    assert_eq!(r.tick(&mut v, false).state, "wait_airborne");
    // ACTIVE at 2 m: airborne, and GUIDED is already on: navigate after the pre-stream.
    v.snap.telemetry.pos_ned = [0.0, 0.0, -2.0];
    v.snap.position_us = Some(r.now);
    assert_eq!(r.tick(&mut v, false).state, "prestream");
    // GLOBAL_POSITION_INT's height above home wins over the local origin's.
    v.snap.relative_alt_m = 0.2;
    v.snap.global_position_us = Some(r.now);
    assert_eq!(r.tick(&mut v, false).state, "wait_airborne");
    // In a failsafe (CRITICAL) the heartbeat says nothing about the ground.
    v.snap.global_position_us = None;
    v.hb.system_status = 5;
    v.switch(4, r.now + 1);
    assert_eq!(r.tick(&mut v, false).state, "airborne_unknown");
    // A requested EXTENDED_SYS_STATE decides over the heartbeat on the landed state, but
    // not on the failsafe: nothing is engaged while the autopilot reports CRITICAL.
    v.snap.extended = Some(ExtendedState {
        landed_state: 2,
        vtol_state: 0,
        stamp_us: r.now,
    });
    assert_eq!(r.tick(&mut v, false).state, "autopilot_failsafe");
    v.hb.system_status = 4;
    v.switch(4, r.now + 1);
    assert_eq!(r.tick(&mut v, false).state, "prestream");
}

#[test]
fn wait_for_pilot_never_requests() {
    let mut v = Vehicle::new(APM, 5, true);
    let mut r = Run::new(HandshakeConfig {
        flavour: Flavour::Ardupilot,
        engage: Engage::WaitForPilot,
        ..base()
    });
    r.until(&mut v, "wait_pilot", 3.0);
    for _ in 0..600 {
        assert!(r.tick(&mut v, false).stream_zero);
    }
    assert!(r.commands.is_empty());
    v.switch(4, r.now + 1);
    assert!(r.tick(&mut v, false).may_navigate);
}

#[test]
fn unknown_or_contradicting_autopilots_are_refused() {
    let mut v = Vehicle::new(8, 0, true); // MAV_AUTOPILOT_INVALID
    let mut r = Run::new(base());
    assert_eq!(r.tick(&mut v, false).state, "unsupported_autopilot");
    let mut v = Vehicle::new(APM, 4, true);
    let mut r = Run::new(px4());
    for _ in 0..200 {
        let s = r.tick(&mut v, false);
        assert_eq!(s.state, "unsupported_autopilot");
        assert!(!s.stream_zero && !s.may_navigate && s.command.is_none());
    }
}

#[test]
fn nothing_is_sent_before_the_autopilot_is_heard() {
    let mut r = Run::new(px4());
    let snap = VehicleSnapshot::default();
    for i in 0..100 {
        let s = r.hs.step(i * TICK, &snap, false);
        assert_eq!(s.state, "wait_autopilot");
        assert!(!s.may_navigate && !s.stream_zero && s.command.is_none());
    }
}

#[test]
fn config_validation_names_the_field() {
    let bad = HandshakeConfig {
        prestream_s: 0.5,
        ..base()
    };
    let e = bad.validate().expect_err("0.5 s pre-stream").to_string();
    assert!(e.contains("handshake.prestream_s"), "{e}");
    let e: Result<HandshakeConfig, _> = toml::from_str("flavor = \"px4\"");
    assert!(e.expect_err("misspelt").to_string().contains("flavor"));
    let ok: HandshakeConfig =
        toml::from_str("flavour = \"ardupilot\"\nat_goal = \"land\"").expect("ok");
    assert_eq!((ok.flavour, ok.at_goal), (Flavour::Ardupilot, AtGoal::Land));
}

/// A restarted daemon and what the previous run left for this flight.
#[test]
fn a_previous_runs_engagement_decides_after_a_restart() {
    use xnav_logic::engagement::{Engagement, Status};
    let rec = |status| Engagement {
        status,
        autopilot_boot_ms: 100_000,
        home_ned: [0.0; 3],
        goal_ned: [70.0, 0.0, -5.0],
        model_hash: 0xfeed,
    };
    // Released earlier in this flight: never engaged again, whatever the mode.
    for mode in [px4_mode(3, 0), px4_mode(6, 0)] {
        let mut v = Vehicle::new(PX4, mode, true);
        let mut r = Run::new(px4());
        r.hs.set_model_hash(0xfeed);
        r.hs.set_prior(Some(rec(Status::Released)));
        // Until the autopilot's boot instant is known: nothing at all.
        for _ in 0..60 {
            let s = r.tick(&mut v, false);
            assert_eq!(s.state, "check_restart");
            assert!(!s.stream_zero && !s.may_navigate && s.command.is_none());
        }
        r.hs.set_autopilot_boot(Some(100_000 + 400));
        for _ in 0..600 {
            let s = r.tick(&mut v, false);
            assert_eq!(s.state, "released");
            assert!(!s.stream_zero && !s.may_navigate && s.command.is_none());
        }
        assert!(r.commands.is_empty());
    }
    // Engaged and still in OFFBOARD, armed, in the air: resumed without a request.
    let mut v = Vehicle::new(PX4, px4_mode(6, 0), true);
    let mut r = Run::new(px4());
    r.hs.set_model_hash(0xfeed);
    r.hs.set_prior(Some(rec(Status::Engaged)));
    r.hs.set_autopilot_boot(Some(99_000));
    let s = r.tick(&mut v, false);
    assert_eq!(s.state, "navigate");
    assert!(s.may_navigate && r.hs.resumed() && r.commands.is_empty());
    // Engaged the same way, but this run flies another model: never resumed (released:
    // no request, no setpoint), and so is a record that names no model.
    for (this, recorded) in [(0xbeef, 0xfeed), (0xfeed, 0)] {
        let mut v = Vehicle::new(PX4, px4_mode(6, 0), true);
        let mut r = Run::new(px4());
        r.hs.set_model_hash(this);
        r.hs.set_prior(Some(Engagement {
            model_hash: recorded,
            ..rec(Status::Engaged)
        }));
        r.hs.set_autopilot_boot(Some(99_000));
        for _ in 0..120 {
            let s = r.tick(&mut v, false);
            assert_eq!(s.state, "released");
            assert!(!s.stream_zero && !s.may_navigate && s.command.is_none());
        }
        assert!(!r.hs.resumed() && r.commands.is_empty());
    }
    // Engaged, but the autopilot's failsafe left OFFBOARD meanwhile: released.
    let mut v = Vehicle::new(PX4, px4_mode(4, 3), true);
    let mut r = Run::new(px4());
    r.hs.set_model_hash(0xfeed);
    r.hs.set_prior(Some(rec(Status::Engaged)));
    r.hs.set_autopilot_boot(Some(100_000));
    assert_eq!(r.tick(&mut v, false).state, "released");
    // The autopilot rebooted since (its boot instant moved): a new flight, normal start.
    let mut v = Vehicle::new(PX4, px4_mode(3, 0), true);
    let mut r = Run::new(px4());
    r.hs.set_prior(Some(rec(Status::Released)));
    r.hs.set_autopilot_boot(Some(160_000));
    assert_eq!(r.tick(&mut v, false).state, "prestream");
    r.until(&mut v, "request_mode", 2.0);
    // Regression (flown against ArduCopter SITL): a record of an earlier autopilot boot and
    // a vehicle the pilot flies in LOITER. It is no reason to engage: without the pilot's
    // hand-over nothing is sent and nothing requested.
    for status in [Status::Released, Status::Engaged] {
        let mut v = Vehicle::new(APM, 5, true);
        let mut r = Run::without_hand_over(HandshakeConfig {
            flavour: Flavour::Ardupilot,
            ..base()
        });
        r.hs.set_prior(Some(rec(status)));
        r.hs.set_autopilot_boot(Some(160_000));
        for _ in 0..1500 {
            let s = r.tick(&mut v, false);
            assert_eq!(s.state, "wait_handover");
            assert!(!s.stream_zero && !s.may_navigate && s.command.is_none());
        }
        assert!(r.commands.is_empty());
    }
}
