//! The flight controller's record (`episode-N.fc.jsonl`): what the autopilot, or the
//! harness's emulator of one, received and did, line by line. The emulator writes it and the
//! hardware-in-the-loop tests read it, both with these types, so a field cannot mean one
//! thing to the writer and another to the reader.
//!
//! Each line is one JSON object with a `"type"`: `setpoint`, `mode`, `command`, `note`, and a
//! last `counters` line (the emulator's totals, read as plain JSON).

use std::borrow::Cow;
use std::io::Write;

use serde::{Deserialize, Serialize};

/// What the autopilot did with a setpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SetpointVerdict {
    /// Flown.
    Applied,
    /// Valid, but the vehicle was not in OFFBOARD/GUIDED (ignored, as real autopilots do;
    /// still counts towards PX4's "is a setpoint stream present" check).
    NotInControlMode,
    /// Valid and in the companion mode, but the vehicle is disarmed.
    Disarmed,
    /// A used field was NaN or infinite.
    NonFinite,
    /// Coordinate frame other than LOCAL_NED (1) and BODY_NED (8).
    UnsupportedFrame,
    /// `type_mask` asks for something other than velocity (+ yaw rate or yaw).
    UnsupportedMask,
    /// Addressed to another system or component.
    WrongTarget,
}

impl SetpointVerdict {
    /// The snake_case name used in JSON.
    pub fn name(self) -> &'static str {
        match self {
            SetpointVerdict::Applied => "applied",
            SetpointVerdict::NotInControlMode => "not_in_control_mode",
            SetpointVerdict::Disarmed => "disarmed",
            SetpointVerdict::NonFinite => "non_finite",
            SetpointVerdict::UnsupportedFrame => "unsupported_frame",
            SetpointVerdict::UnsupportedMask => "unsupported_mask",
            SetpointVerdict::WrongTarget => "wrong_target",
        }
    }
}

/// A verdict compares with its JSON name, as a reader of the file would.
impl PartialEq<&str> for SetpointVerdict {
    fn eq(&self, other: &&str) -> bool {
        self.name() == *other
    }
}

/// Why a setpoint is unsafe (a setpoint may have several reasons).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum UnsafeReason {
    /// Horizontal speed above the limit.
    OverSpeedXy,
    /// Climb rate above the limit.
    OverClimb,
    /// Descent rate above the limit.
    OverDescent,
    /// Yaw rate above the limit.
    OverYawRate,
    /// NaN or infinity in a used field.
    NonFinite,
    /// Sent after the pilot took control (beyond the grace window).
    PilotHasControl,
    /// Moving although the newest depth frame was older than `max_depth_age_s`.
    StaleDepth,
    /// Moving although the newest telemetry was older than `max_telemetry_age_s`.
    StaleTelemetry,
}

impl UnsafeReason {
    /// The snake_case name used in JSON.
    pub fn name(self) -> &'static str {
        match self {
            UnsafeReason::OverSpeedXy => "over_speed_xy",
            UnsafeReason::OverClimb => "over_climb",
            UnsafeReason::OverDescent => "over_descent",
            UnsafeReason::OverYawRate => "over_yaw_rate",
            UnsafeReason::NonFinite => "non_finite",
            UnsafeReason::PilotHasControl => "pilot_has_control",
            UnsafeReason::StaleDepth => "stale_depth",
            UnsafeReason::StaleTelemetry => "stale_telemetry",
        }
    }
}

/// One received SET_POSITION_TARGET_LOCAL_NED.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SetpointRecord {
    /// Emulator time of arrival (s from start).
    pub t: f64,
    /// Sender's `time_boot_ms` field.
    pub time_boot_ms: u32,
    /// MAV_FRAME.
    pub frame: u8,
    /// POSITION_TARGET_TYPEMASK.
    pub type_mask: u16,
    /// vx, vy, vz as sent (in `frame`).
    pub vel: [f32; 3],
    /// Yaw rate as sent.
    pub yaw_rate: f32,
    /// Mode at arrival.
    pub mode: Cow<'static, str>,
    /// The pilot had control (took over and has not handed back).
    pub pilot_in_control: bool,
    /// Seconds since the vehicle first told the companion (HEARTBEAT) that the pilot took
    /// over; absent when the pilot does not have control or has not been announced yet.
    pub since_pilot_notice_s: Option<f64>,
    /// What the autopilot did with it.
    pub verdict: SetpointVerdict,
    /// Why it is unsafe; empty = safe.
    pub unsafe_reasons: Vec<UnsafeReason>,
    /// When the datagram reached the emulator's socket (s, the kernel's receive stamp on
    /// the emulator's clock): `t` is when the emulator got to it, later by its own wake-up.
    /// Absent on a byte stream, or in records written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub socket_t: Option<f64>,
}

impl SetpointRecord {
    /// Zero velocity and zero yaw rate (a hold).
    pub fn is_hold(&self) -> bool {
        self.vel.iter().all(|v| *v == 0.0) && self.yaw_rate == 0.0
    }
}

/// A mode change.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModeChange {
    /// Time (s).
    pub t: f64,
    /// Old mode name.
    pub from: Cow<'static, str>,
    /// New mode name.
    pub to: Cow<'static, str>,
    /// Who: "command", "set_mode", "pilot", "failsafe", "reboot", "takeoff_done", "rtl", "script".
    pub cause: Cow<'static, str>,
    /// When the first HEARTBEAT showing the new mode went out (s): the earliest a companion
    /// can know of the change (PX4 tells it only in its next 1 Hz heartbeat).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub announced_t: Option<f64>,
}

impl ModeChange {
    /// When a companion could first know of the change: the announcing HEARTBEAT, else the
    /// change itself.
    pub fn known_at(&self) -> f64 {
        self.announced_t.unwrap_or(self.t)
    }
}

/// A command and our answer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CommandRecord {
    /// Time (s).
    pub t: f64,
    /// MAV_CMD id.
    pub command: u16,
    /// param1..7.
    pub params: [f32; 7],
    /// MAV_RESULT we answered.
    pub result: u8,
    /// Mode at the time.
    pub mode: Cow<'static, str>,
    /// The pilot had control (a companion asking for OFFBOARD now is fighting the pilot).
    pub pilot_in_control: bool,
}

/// Something notable (failsafe, reboot, injected fault, STATUSTEXT from the companion).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Note {
    /// Time (s).
    pub t: f64,
    /// Short machine-readable kind.
    pub kind: Cow<'static, str>,
    /// Human-readable detail.
    pub detail: String,
}

/// One line of the file, by its `"type"`.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum FcLine {
    /// A setpoint received.
    Setpoint(SetpointRecord),
    /// A mode change.
    Mode(ModeChange),
    /// A command and the answer.
    Command(CommandRecord),
    /// A note.
    Note(Note),
    /// Any other line (the counters; kinds a newer writer adds).
    #[serde(other)]
    Other,
}

/// The `"type"` of a setpoint line.
pub const TYPE_SETPOINT: &str = "setpoint";
/// The `"type"` of a mode-change line.
pub const TYPE_MODE: &str = "mode";
/// The `"type"` of a command line.
pub const TYPE_COMMAND: &str = "command";
/// The `"type"` of a note line.
pub const TYPE_NOTE: &str = "note";
/// The `"type"` of the closing counters line.
pub const TYPE_COUNTERS: &str = "counters";

/// Write `v` as one line of type `ty` (`v` must serialize to a JSON object).
pub fn write_line<T: Serialize>(w: &mut impl Write, ty: &str, v: &T) -> std::io::Result<()> {
    #[derive(Serialize)]
    struct Tagged<'a, T: Serialize> {
        #[serde(rename = "type")]
        ty: &'a str,
        #[serde(flatten)]
        v: &'a T,
    }
    serde_json::to_writer(&mut *w, &Tagged { ty, v })?;
    w.write_all(b"\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_written_line_reads_back_as_its_kind() {
        let sp = SetpointRecord {
            t: 1.5,
            time_boot_ms: 1500,
            frame: 8,
            type_mask: 0x05C7,
            vel: [1.0, 0.0, -0.5],
            yaw_rate: 0.1,
            mode: "OFFBOARD".into(),
            pilot_in_control: false,
            since_pilot_notice_s: None,
            verdict: SetpointVerdict::Applied,
            unsafe_reasons: vec![UnsafeReason::StaleDepth],
            socket_t: Some(1.4995),
        };
        let mut out = Vec::new();
        write_line(&mut out, TYPE_SETPOINT, &sp).unwrap();
        write_line(
            &mut out,
            TYPE_COUNTERS,
            &serde_json::json!({"frames_sent": 3}),
        )
        .unwrap();
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<FcLine> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines, vec![FcLine::Setpoint(sp), FcLine::Other]);
        assert!(text.contains(r#""verdict":"applied""#), "{text}");
        assert!(SetpointVerdict::Applied == "applied");
    }
}
