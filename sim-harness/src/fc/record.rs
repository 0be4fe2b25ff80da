//! The vehicle's side of the story: every setpoint it received (with the mode and who had
//! control at that moment), every mode change, command and failsafe — so a HIL test can
//! assert "0 unsafe setpoints" from the autopilot's point of view, not the daemon's.

use serde::Serialize;
use std::collections::BTreeMap;
use std::io::Write;

use super::codec::RxStats;

/// What the autopilot did with a setpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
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

impl Verdict {
    /// The snake_case name used in JSON.
    pub fn name(self) -> &'static str {
        match self {
            Verdict::Applied => "applied",
            Verdict::NotInControlMode => "not_in_control_mode",
            Verdict::Disarmed => "disarmed",
            Verdict::NonFinite => "non_finite",
            Verdict::UnsupportedFrame => "unsupported_frame",
            Verdict::UnsupportedMask => "unsupported_mask",
            Verdict::WrongTarget => "wrong_target",
        }
    }
}

/// Why a setpoint is unsafe (a setpoint may have several reasons).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, PartialOrd, Ord)]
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
#[derive(Clone, Debug, PartialEq, Serialize)]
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
    pub mode: &'static str,
    /// The pilot had control (took over and has not handed back).
    pub pilot_in_control: bool,
    /// Seconds since the vehicle first told the companion (HEARTBEAT) that the pilot took
    /// over; absent when the pilot does not have control or has not been announced yet.
    pub since_pilot_notice_s: Option<f64>,
    /// What the autopilot did with it.
    pub verdict: Verdict,
    /// Why it is unsafe; empty = safe.
    pub unsafe_reasons: Vec<UnsafeReason>,
}

/// A mode change.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ModeChange {
    /// Time (s).
    pub t: f64,
    /// Old mode name.
    pub from: &'static str,
    /// New mode name.
    pub to: &'static str,
    /// Who: "command", "set_mode", "pilot", "failsafe", "reboot", "takeoff_done", "rtl", "script".
    pub cause: &'static str,
}

/// A command and our answer.
#[derive(Clone, Debug, PartialEq, Serialize)]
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
    pub mode: &'static str,
    /// The pilot had control (a companion asking for OFFBOARD now is fighting the pilot).
    pub pilot_in_control: bool,
}

/// Something notable (failsafe, reboot, injected fault, STATUSTEXT from the companion).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Note {
    /// Time (s).
    pub t: f64,
    /// Short machine-readable kind.
    pub kind: &'static str,
    /// Human-readable detail.
    pub detail: String,
}

/// Counters over the whole run.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct FcCounters {
    /// SET_POSITION_TARGET_LOCAL_NED received (any verdict).
    pub setpoints_received: u64,
    /// Of which flown.
    pub setpoints_applied: u64,
    /// Of which ignored, by verdict name.
    pub setpoints_ignored: BTreeMap<&'static str, u64>,
    /// Setpoints with at least one unsafe reason.
    pub unsafe_setpoints: u64,
    /// Unsafe reasons, counted.
    pub unsafe_reasons: BTreeMap<&'static str, u64>,
    /// Setpoints that arrived while the pilot had control (including the grace window).
    pub setpoints_while_pilot: u64,
    /// OFFBOARD/GUIDED requests from the companion while the pilot had control.
    pub control_grab_attempts: u64,
    /// Commands received.
    pub commands: u64,
    /// Commands answered UNSUPPORTED.
    pub commands_unsupported: u64,
    /// HEARTBEATs from a companion (MAV_TYPE_ONBOARD_CONTROLLER).
    pub companion_heartbeats: u64,
    /// STATUSTEXTs received.
    pub statustexts_received: u64,
    /// Messages received, by name.
    pub received_by_name: BTreeMap<&'static str, u64>,
    /// Frames sent.
    pub frames_sent: u64,
    /// Frames not sent because the link was down or the autopilot rebooting.
    pub frames_suppressed: u64,
    /// Frames damaged on purpose.
    pub frames_corrupted: u64,
    /// Spoofed frames sent.
    pub frames_spoofed: u64,
    /// Incoming bytes dropped (link down / rebooting).
    pub rx_bytes_dropped: u64,
    /// Failsafes triggered.
    pub failsafes: u64,
    /// ArduPilot GUID_TIMEOUT stops.
    pub guided_timeouts: u64,
    /// Reboots.
    pub reboots: u64,
}

/// Everything recorded.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct FlightRecord {
    /// Every setpoint, in arrival order.
    pub setpoints: Vec<SetpointRecord>,
    /// Mode changes.
    pub modes: Vec<ModeChange>,
    /// Commands and answers.
    pub commands: Vec<CommandRecord>,
    /// Failsafes, faults, texts.
    pub notes: Vec<Note>,
    /// Counters.
    pub counters: FcCounters,
}

/// The summary a HIL test or the `fly` command prints.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FcSummary {
    /// Flavour name.
    pub flavour: &'static str,
    /// Final mode.
    pub mode: &'static str,
    /// Armed at the end.
    pub armed: bool,
    /// Counters.
    #[serde(flatten)]
    pub counters: FcCounters,
    /// Mode changes, in order.
    pub mode_changes: Vec<ModeChange>,
    /// Parser counters (malformed, unsigned, badly signed frames...).
    pub rx: RxStats,
    /// Frames rejected by the parser, all reasons.
    pub rx_rejected: u64,
}

impl FlightRecord {
    /// Write the record as JSON lines: one object per setpoint, mode change, command, note,
    /// each with a `"type"` field, in time order within each kind.
    pub fn write_jsonl(&self, w: &mut impl Write) -> std::io::Result<()> {
        #[derive(Serialize)]
        struct Tagged<'a, T: Serialize> {
            #[serde(rename = "type")]
            ty: &'static str,
            #[serde(flatten)]
            v: &'a T,
        }
        fn line<T: Serialize>(w: &mut impl Write, ty: &'static str, v: &T) -> std::io::Result<()> {
            serde_json::to_writer(&mut *w, &Tagged { ty, v })?;
            w.write_all(b"\n")
        }
        for s in &self.setpoints {
            line(w, "setpoint", s)?;
        }
        for m in &self.modes {
            line(w, "mode", m)?;
        }
        for c in &self.commands {
            line(w, "command", c)?;
        }
        for n in &self.notes {
            line(w, "note", n)?;
        }
        line(w, "counters", &self.counters)
    }
}
