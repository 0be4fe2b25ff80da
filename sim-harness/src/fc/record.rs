//! The vehicle's side of the story: every setpoint it received (with the mode and who had
//! control at that moment), every mode change, command and failsafe — so a HIL test can
//! assert "0 unsafe setpoints" from the autopilot's point of view, not the daemon's.

use serde::Serialize;
use std::collections::BTreeMap;
use std::io::Write;

use super::codec::RxStats;
use xnav_proto::fc::{
    write_line, TYPE_COMMAND, TYPE_COUNTERS, TYPE_MODE, TYPE_NOTE, TYPE_SETPOINT,
};
/// The records of the file, shared with its readers.
pub use xnav_proto::fc::{
    CommandRecord, ModeChange, Note, SetpointRecord, SetpointVerdict, UnsafeReason,
};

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
        for s in &self.setpoints {
            write_line(w, TYPE_SETPOINT, s)?;
        }
        for m in &self.modes {
            write_line(w, TYPE_MODE, m)?;
        }
        for c in &self.commands {
            write_line(w, TYPE_COMMAND, c)?;
        }
        for n in &self.notes {
            write_line(w, TYPE_NOTE, n)?;
        }
        write_line(w, TYPE_COUNTERS, &self.counters)
    }
}
