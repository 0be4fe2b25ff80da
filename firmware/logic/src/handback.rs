//! Handing the vehicle back when the daemon stops: on SIGTERM/SIGINT, a fatal error or a
//! panic, while the daemon flies the vehicle, it sends a zero-velocity setpoint, asks for
//! the configured hand-back mode (`handshake.hand_back`), tells the GCS, and waits (at most
//! `handshake.hand_back_timeout_s`) for the heartbeat to confirm before it exits. Without
//! it the autopilot would fly the last setpoint until its own offboard-loss timeout (PX4
//! `COM_OF_LOSS_T`, ArduPilot `GUID_TIMEOUT`) and then hover in GUIDED with nobody in
//! charge.
//!
//! The loop publishes what there is to hand back after every tick ([`HandBackShare`]: one
//! relaxed store); the exit path reads it without the loop, so it also works from a panic
//! hook on any thread while the link task still runs.

use std::sync::atomic::{AtomicU32, Ordering};

use mavlink::dialects::common::MavSeverity;
use xnav_proto::mav::{Encoder, OutFrame, Setpoint};

use crate::handshake::{Flavour, Handover, HandshakeConfig};
use crate::ports::{Clock, FlightLink};

/// What a stopping daemon must hand back, as the loop last left it.
#[derive(Debug, Default)]
pub struct HandBackShare(AtomicU32);

impl HandBackShare {
    /// Publish: in control on `flavour`, to be handed over to `to`; `None` = not in control.
    pub fn publish(&self, now: Option<(Flavour, Handover)>) {
        let v = match now {
            None => 0,
            Some((f, to)) => {
                let f = match f {
                    Flavour::Px4 => 1,
                    Flavour::Ardupilot => 2,
                    Flavour::Auto => 0,
                };
                let t = match to {
                    Handover::Loiter => 0,
                    Handover::Land => 1,
                    Handover::Return => 2,
                    Handover::Brake => 3,
                };
                if f == 0 {
                    0
                } else {
                    f | (t << 4)
                }
            }
        };
        self.0.store(v, Ordering::Relaxed);
    }

    /// What was last published.
    pub fn get(&self) -> Option<(Flavour, Handover)> {
        let v = self.0.load(Ordering::Relaxed);
        let f = match v & 0xF {
            1 => Flavour::Px4,
            2 => Flavour::Ardupilot,
            _ => return None,
        };
        let to = match v >> 4 {
            1 => Handover::Land,
            2 => Handover::Return,
            3 => Handover::Brake,
            _ => Handover::Loiter,
        };
        Some((f, to))
    }
}

/// How a hand-back ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HandBackOutcome {
    /// The daemon did not fly the vehicle: nothing was sent but the STATUSTEXT.
    NotInControl,
    /// The heartbeat showed the hand-back mode after this long (ms).
    Confirmed {
        /// Time from the request to the confirming heartbeat.
        after_ms: u64,
    },
    /// The heartbeat showed another mode than ours and the hand-back one: the pilot (or
    /// the autopilot) took the vehicle meanwhile.
    TakenOver,
    /// No confirmation within the timeout (or the autopilot went silent): the autopilot's
    /// own offboard-loss failsafe is in charge.
    NotConfirmed,
}

impl HandBackOutcome {
    /// In words, for the log.
    pub fn describe(self) -> &'static str {
        match self {
            HandBackOutcome::NotInControl => "not flying the vehicle: nothing to hand back",
            HandBackOutcome::Confirmed { .. } => "hand-back confirmed by the autopilot",
            HandBackOutcome::TakenOver => "the vehicle left our mode for another one meanwhile",
            HandBackOutcome::NotConfirmed => {
                "hand-back NOT confirmed in time: the autopilot's offboard-loss failsafe is in charge"
            }
        }
    }
}

fn mode_name(flavour: Flavour, to: Handover) -> &'static str {
    match (flavour, to) {
        (_, Handover::Land) => "LAND",
        (_, Handover::Return) => "RTL",
        (Flavour::Ardupilot, Handover::Brake) => "BRAKE",
        (Flavour::Ardupilot, Handover::Loiter) => "LOITER",
        _ => "HOLD",
    }
}

/// Period of the zero-velocity setpoints while waiting (µs): PX4 wants > 2 Hz.
const ZERO_PERIOD_US: u64 = 50_000;

/// Hand the vehicle back (see the module docs): blocks for at most
/// `cfg.hand_back_timeout_s`. `why` names the reason in the STATUSTEXT ("SIGTERM", "panic").
pub fn hand_back<C: Clock + ?Sized, L: FlightLink + ?Sized>(
    clock: &C,
    link: &L,
    encoder: &mut Encoder,
    share: &HandBackShare,
    cfg: &HandshakeConfig,
    why: &str,
) -> HandBackOutcome {
    let mut frame = OutFrame::new();
    let mut say = |enc: &mut Encoder, sev: MavSeverity, parts: &[&str]| {
        let mut text = [0u8; 50];
        let mut n = 0;
        for p in parts {
            for &b in p.as_bytes() {
                if n < text.len() {
                    text[n] = b;
                    n += 1;
                }
            }
        }
        enc.statustext(sev, &text[..n], 0, 0, &mut frame);
        link.try_send(&frame);
    };
    let Some((flavour, to)) = share.get() else {
        say(
            encoder,
            MavSeverity::MAV_SEVERITY_INFO,
            &["xnavd stopping (", why, "): not in control"],
        );
        return HandBackOutcome::NotInControl;
    };
    let Some(cmd) = flavour.handover_command(to) else {
        return HandBackOutcome::NotInControl;
    };
    let name = mode_name(flavour, to);
    let t0 = clock.now_us();
    let deadline = t0 + (cfg.hand_back_timeout_s as f64 * 1e6) as u64;
    let retry_us = (cfg.mode_retry_s as f64 * 1e6) as u64;
    let hb_timeout = cfg.heartbeat_timeout_us();
    let send_zero = |now: u64| {
        link.send_setpoint(&Setpoint::body(0.0, 0.0, 0.0, 0.0, (now / 1000) as u32));
    };
    let mut cmd_frame = OutFrame::new();
    let mut request = |enc: &mut Encoder| {
        enc.command_long(cmd.command, cmd.params, 0, &mut cmd_frame);
        link.try_send(&cmd_frame);
    };
    send_zero(t0);
    request(encoder);
    say(
        encoder,
        MavSeverity::MAV_SEVERITY_WARNING,
        &["xnavd stopping (", why, "): ", name, " requested"],
    );
    let mut last_request = t0;
    let mut now = t0;
    loop {
        let snap = link.snapshot();
        if let Some(hb) = snap.live_heartbeat(now, hb_timeout) {
            // A fresh heartbeat since the request tells the mode now.
            if hb.stamp_us >= t0 {
                if flavour.in_handover_mode(&hb, to) {
                    say(
                        encoder,
                        MavSeverity::MAV_SEVERITY_NOTICE,
                        &["xnavd stopped: vehicle in ", name],
                    );
                    return HandBackOutcome::Confirmed {
                        after_ms: (hb.stamp_us.saturating_sub(t0)) / 1000,
                    };
                }
                if !flavour.in_control_mode(&hb) {
                    say(
                        encoder,
                        MavSeverity::MAV_SEVERITY_NOTICE,
                        &["xnavd stopped: vehicle left our mode"],
                    );
                    return HandBackOutcome::TakenOver;
                }
            }
        }
        if now >= deadline {
            break;
        }
        send_zero(now);
        if now.saturating_sub(last_request) >= retry_us {
            request(encoder);
            last_request = now;
        }
        clock.sleep_until((now + ZERO_PERIOD_US).min(deadline));
        now = clock.now_us();
    }
    say(
        encoder,
        MavSeverity::MAV_SEVERITY_CRITICAL,
        &["xnavd stopped: ", name, " not confirmed"],
    );
    HandBackOutcome::NotConfirmed
}
