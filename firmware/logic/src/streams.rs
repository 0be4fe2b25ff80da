//! Asking the autopilot for the messages the daemon needs, with
//! `MAV_CMD_SET_MESSAGE_INTERVAL` (COMMAND_LONG 511: param1 the message id, param2 the
//! interval in µs).
//!
//! Autopilots do not all stream what a companion relies on: ArduCopter sends no
//! EXTENDED_SYS_STATE (the landed state) unless asked, and a `MAVn_*`/`SRn_*` stream
//! rate of 0 silences LOCAL_POSITION_NED or ATTITUDE. So once the autopilot's heartbeat
//! is seen, every wanted message that has not arrived lately is requested, and requested
//! again while it still does not arrive (an autopilot reboot forgets requested rates).
//! A message that already arrives is left alone: its rate is the integrator's choice,
//! and on a 57 600-baud radio every message counts.
//!
//! Pure logic like [`crate::handshake`]: the loop calls [`StreamRequests::step`] once per
//! tick and sends the command it returns.

use mavlink::dialects::common::MavCmd;

use xnav_proto::mav::msg;

use crate::handshake::HandshakeCommand;
use crate::vehicle::VehicleSnapshot;

/// Seconds after the first heartbeat before anything is requested (a streaming autopilot
/// has sent everything by then).
const GRACE_US: u64 = 1_000_000;
/// A message last seen longer ago than this is missing.
const MISSING_AFTER_US: u64 = 2_000_000;
/// Retry period for the first few requests, then the slow one.
const RETRY_FAST_US: u64 = 1_000_000;
const RETRY_SLOW_US: u64 = 5_000_000;
/// Requests without an answer before the message is reported missing.
const FAST_TRIES: u32 = 3;

/// One message the daemon needs.
#[derive(Clone, Copy, Debug)]
struct Wanted {
    msg_id: u32,
    name: &'static str,
    hz: f32,
    requests: u32,
    last_request_us: Option<u64>,
    reported_missing: bool,
    arriving: bool,
}

/// Something worth a log line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum StreamEvent {
    /// A request went out (`n`-th for this message).
    Requested {
        /// Message name.
        name: &'static str,
        /// Rate asked for (Hz).
        hz: f32,
        /// How many requests so far.
        n: u32,
    },
    /// Still nothing after several requests.
    Missing {
        /// Message name.
        name: &'static str,
        /// How many requests so far.
        n: u32,
    },
    /// It arrives (after having been requested).
    Arriving {
        /// Message name.
        name: &'static str,
    },
}

/// What to do this tick.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StreamStep {
    /// Send this COMMAND_LONG.
    pub command: Option<HandshakeCommand>,
    /// Log this.
    pub event: Option<StreamEvent>,
}

/// The requester (see the module docs).
#[derive(Clone, Debug)]
pub struct StreamRequests {
    wanted: [Wanted; 3],
    enabled: bool,
    heartbeat_timeout_us: u64,
    first_heartbeat_us: Option<u64>,
}

impl StreamRequests {
    /// Request EXTENDED_SYS_STATE (2 Hz), LOCAL_POSITION_NED and ATTITUDE (30 Hz) when
    /// missing, while the autopilot is alive (HEARTBEAT no older than
    /// `heartbeat_timeout_us`, the handshake's rule); `enabled` false never sends anything.
    pub fn new(enabled: bool, heartbeat_timeout_us: u64) -> Self {
        let w = |msg_id, name, hz| Wanted {
            msg_id,
            name,
            hz,
            requests: 0,
            last_request_us: None,
            reported_missing: false,
            arriving: false,
        };
        Self {
            wanted: [
                w(msg::EXTENDED_SYS_STATE, "EXTENDED_SYS_STATE", 2.0),
                w(msg::LOCAL_POSITION_NED, "LOCAL_POSITION_NED", 30.0),
                w(msg::ATTITUDE, "ATTITUDE", 30.0),
            ],
            enabled,
            heartbeat_timeout_us,
            first_heartbeat_us: None,
        }
    }

    /// Requests sent so far for `msg_id`.
    pub fn requests(&self, msg_id: u32) -> u32 {
        self.wanted
            .iter()
            .find(|w| w.msg_id == msg_id)
            .map_or(0, |w| w.requests)
    }

    fn last_seen(snap: &VehicleSnapshot, msg_id: u32) -> Option<u64> {
        match msg_id {
            msg::EXTENDED_SYS_STATE => snap.extended.map(|e| e.stamp_us),
            msg::LOCAL_POSITION_NED => snap.position_us,
            msg::ATTITUDE => snap.attitude_us,
            _ => None,
        }
    }

    /// One tick at `now_us`: at most one command and one event.
    pub fn step(&mut self, now_us: u64, snap: &VehicleSnapshot) -> StreamStep {
        let mut out = StreamStep::default();
        if !self.enabled {
            return out;
        }
        if snap
            .live_heartbeat(now_us, self.heartbeat_timeout_us)
            .is_none()
        {
            return out;
        }
        let start = *self.first_heartbeat_us.get_or_insert(now_us);
        if now_us.saturating_sub(start) < GRACE_US {
            return out;
        }
        for w in &mut self.wanted {
            let seen = Self::last_seen(snap, w.msg_id)
                .is_some_and(|t| now_us.saturating_sub(t) <= MISSING_AFTER_US);
            if seen {
                if !w.arriving && w.requests > 0 && out.event.is_none() {
                    out.event = Some(StreamEvent::Arriving { name: w.name });
                }
                w.arriving = true;
                w.reported_missing = false;
                continue;
            }
            w.arriving = false;
            if out.command.is_some() {
                continue;
            }
            let retry = if w.requests < FAST_TRIES {
                RETRY_FAST_US
            } else {
                RETRY_SLOW_US
            };
            if w.last_request_us
                .is_some_and(|t| now_us.saturating_sub(t) < retry)
            {
                continue;
            }
            w.requests = w.requests.saturating_add(1);
            w.last_request_us = Some(now_us);
            out.command = Some(HandshakeCommand {
                command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                params: [
                    w.msg_id as f32,
                    (1e6 / w.hz).round(),
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                ],
                what: w.name,
            });
            if out.event.is_none() {
                out.event = Some(if w.requests > FAST_TRIES && !w.reported_missing {
                    w.reported_missing = true;
                    StreamEvent::Missing {
                        name: w.name,
                        n: w.requests - 1,
                    }
                } else {
                    StreamEvent::Requested {
                        name: w.name,
                        hz: w.hz,
                        n: w.requests,
                    }
                });
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vehicle::{ExtendedState, HeartbeatInfo};

    fn snap(now: u64) -> VehicleSnapshot {
        VehicleSnapshot {
            heartbeat: Some(HeartbeatInfo {
                autopilot: 3,
                stamp_us: now,
                ..HeartbeatInfo::default()
            }),
            position_us: Some(now),
            attitude_us: Some(now),
            ..VehicleSnapshot::default()
        }
    }

    #[test]
    fn requests_only_what_is_missing_and_repeats_until_it_arrives() {
        let mut r = StreamRequests::new(true, 3_000_000);
        let mut cmds = Vec::new();
        let mut events = Vec::new();
        let mut now = 10_000_000;
        // 15 s at 60 Hz without EXTENDED_SYS_STATE.
        for _ in 0..900 {
            now += 16_667;
            let s = r.step(now, &snap(now));
            if let Some(c) = s.command {
                assert_eq!(c.command, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL);
                assert_eq!(c.params[0], 245.0);
                assert_eq!(c.params[1], 500_000.0);
                cmds.push(now);
            }
            events.extend(s.event);
        }
        // Nothing in the first second; then 1 s apart three times, then every 5 s.
        assert!(cmds[0] - 10_000_000 >= GRACE_US, "{cmds:?}");
        assert_eq!(cmds.len(), 5, "{cmds:?}");
        assert!(cmds[3] - cmds[2] >= RETRY_SLOW_US);
        assert!(events.contains(&StreamEvent::Missing {
            name: "EXTENDED_SYS_STATE",
            n: 3
        }));
        // It arrives: no more requests, and that is said once.
        let mut arrived = Vec::new();
        for _ in 0..600 {
            now += 16_667;
            let mut s = snap(now);
            s.extended = Some(ExtendedState {
                landed_state: 2,
                vtol_state: 0,
                stamp_us: now,
            });
            let st = r.step(now, &s);
            assert!(st.command.is_none());
            arrived.extend(st.event);
        }
        assert_eq!(
            arrived,
            vec![StreamEvent::Arriving {
                name: "EXTENDED_SYS_STATE"
            }]
        );
        assert_eq!(
            r.requests(msg::LOCAL_POSITION_NED),
            0,
            "position arrived all along"
        );
    }

    #[test]
    fn silent_autopilot_or_disabled_gets_nothing() {
        let mut r = StreamRequests::new(true, 3_000_000);
        let mut s = VehicleSnapshot::default();
        for i in 0..600u64 {
            assert_eq!(r.step(i * 16_667, &s), StreamStep::default());
        }
        s = snap(0);
        let mut off = StreamRequests::new(false, 3_000_000);
        for i in 0..600u64 {
            s.heartbeat.as_mut().unwrap().stamp_us = i * 16_667;
            assert!(off.step(i * 16_667, &s).command.is_none());
        }
    }

    #[test]
    fn asks_while_the_autopilot_is_alive_by_the_handshake_rule() {
        // Heartbeats 4 s apart: alive under a 5 s timeout, dead under 3 s.
        let run = |timeout_us: u64| {
            let mut r = StreamRequests::new(true, timeout_us);
            let mut n = 0;
            for i in 0..1200u64 {
                let now = i * 16_667;
                let mut s = snap(now);
                s.heartbeat.as_mut().unwrap().stamp_us = now - now % 4_000_000;
                n += r.step(now, &s).command.is_some() as u32;
            }
            n
        };
        let (alive, dead) = (run(5_000_000), run(3_000_000));
        assert!(alive > dead, "5 s timeout {alive} requests, 3 s {dead}");
        let hb = snap(0).heartbeat.unwrap();
        let s = snap(0);
        assert_eq!(s.live_heartbeat(5_000_000, 5_000_000), Some(hb));
        assert_eq!(s.live_heartbeat(5_000_001, 5_000_000), None);
        assert!(crate::vehicle::fresh(Some(0), 0));
        assert!(!crate::vehicle::fresh(None, u64::MAX));
        assert_eq!(
            crate::vehicle::age_us(5, Some(9)),
            Some(0),
            "a stamp from the future is age 0"
        );
    }
}
