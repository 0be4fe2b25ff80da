//! Scripted events: the faults and pilot actions a HIL run injects at given times.
//!
//! In TOML (the `fly` config) each is an `[[events]]` table with `at` (seconds from start)
//! and `kind`, e.g. `{ at = 20.0, kind = "pilot_mode", mode = "posctl" }`.

use serde::{Deserialize, Serialize};

/// How an outgoing frame is damaged.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum CorruptKind {
    /// Flip one bit in the payload or header (CRC error at the receiver).
    #[default]
    BitFlip,
    /// Send only the first part of the frame.
    Truncate,
    /// Random bytes (including start bytes) before the frame.
    Garbage,
}

/// How spoofed frames are (not) signed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SpoofSigning {
    /// No signature at all.
    #[default]
    Unsigned,
    /// Signed with a key that is not the shared one.
    WrongKey,
}

/// One scripted event.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum EventKind {
    /// The pilot flips the mode switch (to `posctl`, `loiter`, `land`, ... = pilot takes
    /// control; to `offboard`/`guided` = the pilot hands control back to the companion).
    PilotMode {
        /// Mode name (see `modes::parse_mode_name`).
        mode: String,
    },
    /// The pilot moves a switch on the radio: RC channel `channel` (1..18) reads `pwm` µs
    /// in RC_CHANNELS from now on (e.g. the companion's hand-over switch).
    RcSwitch {
        /// Channel, 1..18.
        channel: u8,
        /// Pulse width (µs).
        pwm: u16,
    },
    /// A GCS arms the vehicle and commands a takeoff to `height_m` above home.
    ArmTakeoff {
        /// Takeoff height (m).
        height_m: f64,
    },
    /// A GCS arms the vehicle where it is, without a takeoff (on the ground it stays there,
    /// armed, in whatever mode it is in).
    Arm,
    /// The autopilot reboots: silent for `down_s`, then back with fresh state (the sim keeps
    /// the vehicle hovering meanwhile: a real reboot in the air would be a crash).
    Reboot {
        /// Seconds without any MAVLink.
        down_s: f64,
    },
    /// The link carries nothing in either direction for `duration_s`.
    LinkDrop {
        /// Seconds.
        duration_s: f64,
    },
    /// Telemetry (LOCAL_POSITION_NED, ATTITUDE, ALTITUDE) stops for `duration_s`;
    /// HEARTBEAT continues.
    TelemetryStall {
        /// Seconds.
        duration_s: f64,
    },
    /// Damage the next `frames` outgoing frames.
    Corrupt {
        /// Frames to damage.
        frames: u32,
        /// How.
        #[serde(default)]
        how: CorruptKind,
    },
    /// Send `count` HEARTBEATs claiming mode `mode` that are unsigned or wrongly signed (only
    /// meaningful with signing on: a daemon that honours them is broken).
    Spoof {
        /// Frames to send.
        count: u32,
        /// Mode they claim.
        mode: String,
        /// How they are signed.
        #[serde(default)]
        signing: SpoofSigning,
    },
    /// The camera stream stops for `duration_s` (handled by the real-time driver).
    CameraStall {
        /// Seconds.
        duration_s: f64,
    },
    /// The camera sends all-zero ("no return anywhere") frames for `duration_s`; with
    /// `keep` > 0 mostly blank ones instead (a covered, fogged or sun-blinded lens that
    /// still returns a few pixels): each pixel keeps its rendered depth with probability
    /// `keep`, the rest read 0.
    CameraZero {
        /// Seconds.
        duration_s: f64,
        /// Share of the pixels that still return (0..1; 0 = all blank).
        #[serde(default)]
        keep: f64,
    },
    /// The camera stream carries `count` malformed datagrams.
    CameraGarbage {
        /// Datagrams.
        count: u32,
    },
}

impl EventKind {
    /// Events for the camera stream, not for the autopilot.
    pub fn is_camera(&self) -> bool {
        matches!(
            self,
            EventKind::CameraStall { .. }
                | EventKind::CameraZero { .. }
                | EventKind::CameraGarbage { .. }
        )
    }
}

/// An event at a time.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "serde_json::Map<String, serde_json::Value>")]
pub struct ScriptedEvent {
    /// Seconds from the start of the run.
    pub at: f64,
    /// What happens.
    #[serde(flatten)]
    pub kind: EventKind,
}

// By hand because serde cannot combine `flatten` with `deny_unknown_fields`: a misspelt
// field in an event must be an error, not a silently ignored key.
impl TryFrom<serde_json::Map<String, serde_json::Value>> for ScriptedEvent {
    type Error = String;
    fn try_from(mut m: serde_json::Map<String, serde_json::Value>) -> Result<Self, String> {
        let at = m
            .remove("at")
            .ok_or("event without `at` (seconds from start)")?
            .as_f64()
            .ok_or("event `at` must be a number of seconds")?;
        let kind: EventKind =
            serde_json::from_value(serde_json::Value::Object(m)).map_err(|e| e.to_string())?;
        Ok(Self { at, kind })
    }
}

impl ScriptedEvent {
    /// Check values; the message names the bad event.
    pub fn validate(&self, index: usize) -> Result<(), String> {
        let bad = |what: &str| Err(format!("events[{index}]: {what}"));
        if !(self.at.is_finite() && self.at >= 0.0) {
            return bad("`at` must be a time >= 0 s");
        }
        match &self.kind {
            EventKind::PilotMode { mode } | EventKind::Spoof { mode, .. } => {
                if super::modes::parse_mode_name(mode).is_none() {
                    return bad(&format!("unknown mode {mode:?}"));
                }
            }
            EventKind::ArmTakeoff { height_m } => {
                if !(height_m.is_finite() && *height_m > 0.0 && *height_m < 500.0) {
                    return bad("height_m must be in (0, 500) m");
                }
            }
            EventKind::Reboot { down_s: d }
            | EventKind::LinkDrop { duration_s: d }
            | EventKind::TelemetryStall { duration_s: d }
            | EventKind::CameraStall { duration_s: d }
            | EventKind::CameraZero { duration_s: d, .. } => {
                if !(d.is_finite() && *d > 0.0) {
                    return bad("duration must be > 0 s");
                }
                if let EventKind::CameraZero { keep, .. } = &self.kind {
                    if !(0.0..1.0).contains(keep) {
                        return bad("keep must be in [0, 1)");
                    }
                }
            }
            EventKind::RcSwitch { channel, pwm } => {
                if !(1..=18).contains(channel) {
                    return bad("channel must be 1..18");
                }
                if !(800..=2200).contains(pwm) {
                    return bad("pwm must be 800..2200 us");
                }
            }
            EventKind::Arm | EventKind::Corrupt { .. } | EventKind::CameraGarbage { .. } => {}
        }
        Ok(())
    }
}
