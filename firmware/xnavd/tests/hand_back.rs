//! The way out: a daemon that stops while it flies the vehicle hands it back (zero
//! setpoint, the hand-back mode requested, STATUSTEXT, a bounded wait for the heartbeat),
//! and one that does not fly it sends no command at all.

mod common;

use std::sync::Arc;

use common::*;
use xnav_logic::handback::{hand_back, HandBackOutcome, HandBackShare};
use xnav_logic::ports::{Clock, FlightLink, MockClock};
use xnav_logic::ticker::Ticker;
use xnav_proto::mav::{Encoder, OutFrame, Setpoint};
use xnavd::link::VehicleSnapshot;

/// The fake autopilot as the exit path sees it: its heartbeat re-stamped at the clock's
/// time (a live autopilot), frames counted by the fake link underneath.
struct Live<'a> {
    link: &'a FakeLink,
    clock: MockClock,
}

impl FlightLink for Live<'_> {
    fn snapshot(&self) -> VehicleSnapshot {
        let mut s = self.link.snapshot();
        if let Some(h) = s.heartbeat.as_mut() {
            h.stamp_us = self.clock.now_us();
        }
        s
    }
    fn send_setpoint(&self, sp: &Setpoint) -> bool {
        self.link.send_setpoint(sp)
    }
    fn try_send(&self, frame: &OutFrame) -> bool {
        self.link.try_send(frame)
    }
}

/// A loop that navigates a fake PX4, publishing what there is to hand back.
fn navigating() -> (
    xnav_logic::control::ControlLoop<MockClock, FakeCamera<MockClock>, FakeLink>,
    MockClock,
    Arc<HandBackShare>,
) {
    let cfg = test_config();
    let clock = MockClock::at(1_000_000);
    let mut lp = build_loop(&cfg, clock.clone(), None);
    let share = Arc::new(HandBackShare::default());
    lp.set_hand_back_share(share.clone());
    let mut ticker = Ticker::new(clock.now_us(), lp.period_us());
    for k in 0..300 {
        let info = ticker.wait(&clock);
        let link = lp.link();
        link.update(info.now_us, hover(k), link.mode(), 10_000);
        if lp.tick(&info).mode == "navigate" && k > 100 {
            return (lp, clock, share);
        }
    }
    panic!("never navigating");
}

#[test]
fn a_stopping_daemon_hands_the_vehicle_back_and_waits_for_the_mode() {
    let (lp, clock, share) = navigating();
    assert_eq!(lp.link().mode(), PX4_OFFBOARD);
    let cfg = test_config();
    let (sp0, cmd0) = (lp.link().setpoints.get(), lp.link().commands.get());
    let live = Live {
        link: lp.link(),
        clock: clock.clone(),
    };
    let t0 = clock.now_us();
    let out = hand_back(
        &clock,
        &live,
        &mut Encoder::new(1, 191, (1, 1), None),
        &share,
        &cfg.handshake,
        "SIGTERM",
    );
    assert!(matches!(out, HandBackOutcome::Confirmed { .. }), "{out:?}");
    // AUTO.LOITER (main 4, sub 3), asked once, a zero setpoint before it, a STATUSTEXT.
    assert_eq!(lp.link().mode(), (4 << 16) | (3 << 24));
    assert_eq!(lp.link().commands.get() - cmd0, 1);
    assert!(lp.link().setpoints.get() > sp0);
    let sp = lp.link().last_setpoint.get().expect("setpoint");
    assert_eq!((sp.vx, sp.vz, sp.yaw_rate), (0.0, 0.0, 0.0));
    assert!(lp.link().other.get() >= 2, "STATUSTEXT before and after");
    assert!(
        clock.now_us() - t0 < 200_000,
        "confirmed at the first heartbeat"
    );
}

#[test]
fn an_autopilot_that_does_not_switch_is_waited_for_at_most_the_timeout() {
    let (lp, clock, share) = navigating();
    lp.link().honour_mode_requests.set(false);
    let cfg = test_config();
    let (sp0, cmd0) = (lp.link().setpoints.get(), lp.link().commands.get());
    let live = Live {
        link: lp.link(),
        clock: clock.clone(),
    };
    let t0 = clock.now_us();
    let out = hand_back(
        &clock,
        &live,
        &mut Encoder::new(1, 191, (1, 1), None),
        &share,
        &cfg.handshake,
        "SIGTERM",
    );
    assert_eq!(out, HandBackOutcome::NotConfirmed);
    let waited = clock.now_us() - t0;
    let limit = (cfg.handshake.hand_back_timeout_s as f64 * 1e6) as u64;
    assert!(waited >= limit && waited <= limit + 60_000, "{waited} us");
    // Zero setpoints all along (20 Hz), the request repeated every mode_retry_s.
    let zeros = lp.link().setpoints.get() - sp0;
    assert!(zeros >= 35, "{zeros} zero setpoints in {waited} us");
    let sp = lp.link().last_setpoint.get().expect("setpoint");
    assert_eq!((sp.vx, sp.vz, sp.yaw_rate), (0.0, 0.0, 0.0));
    let asked = lp.link().commands.get() - cmd0;
    assert!((2..=3).contains(&asked), "{asked} requests");
}

#[test]
fn a_daemon_not_in_control_sends_no_command_on_its_way_out() {
    let cfg = test_config();
    let clock = MockClock::at(1_000_000);
    let mut lp = build_loop(&cfg, clock.clone(), None);
    let share = Arc::new(HandBackShare::default());
    lp.set_hand_back_share(share.clone());
    let mut ticker = Ticker::new(clock.now_us(), lp.period_us());
    // The pilot flies: in POSCTL, and the daemon only pre-streams.
    for k in 0..30 {
        let info = ticker.wait(&clock);
        lp.link().update(info.now_us, hover(k), PX4_POSCTL, 10_000);
        lp.tick(&info);
    }
    assert_eq!(share.get(), None);
    let (sp0, cmd0) = (lp.link().setpoints.get(), lp.link().commands.get());
    let live = Live {
        link: lp.link(),
        clock: clock.clone(),
    };
    let out = hand_back(
        &clock,
        &live,
        &mut Encoder::new(1, 191, (1, 1), None),
        &share,
        &cfg.handshake,
        "SIGINT",
    );
    assert_eq!(out, HandBackOutcome::NotInControl);
    assert_eq!(lp.link().commands.get(), cmd0, "no mode request");
    assert_eq!(lp.link().setpoints.get(), sp0, "no setpoint");
    assert_eq!(lp.link().mode(), PX4_POSCTL);
}

#[test]
fn the_pilot_taking_over_during_the_hand_back_ends_it() {
    let (lp, clock, share) = navigating();
    lp.link().honour_mode_requests.set(false);
    let cfg = test_config();
    // The pilot switches to POSCTL the moment the daemon stops.
    lp.link()
        .update(clock.now_us(), hover(0), PX4_POSCTL, 10_000);
    let live = Live {
        link: lp.link(),
        clock: clock.clone(),
    };
    let out = hand_back(
        &clock,
        &live,
        &mut Encoder::new(1, 191, (1, 1), None),
        &share,
        &cfg.handshake,
        "SIGTERM",
    );
    assert_eq!(out, HandBackOutcome::TakenOver);
}
