//! What the daemon last did with the vehicle in this flight, as the handshake decides it
//! and the daemon's engagement store keeps it across a restart.

use serde::{Deserialize, Serialize};

/// Two autopilot boot instants this close (ms) are the same boot: link latency, the
/// 10 ms resolution of `/proc/uptime` and clock drift over a flight stay well below it,
/// and an autopilot reboot takes longer.
pub const SAME_BOOT_TOLERANCE_MS: i64 = 2_000;

/// What the daemon last did with the vehicle in this flight.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    /// In our mode by our hand (navigating or holding at the goal).
    Engaged,
    /// Given up for good: the pilot or the autopilot took it, it disarmed, or we handed
    /// it over. A restarted daemon never asks for the mode again in this flight.
    Released,
}

/// The flight-specific part of a record.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Engagement {
    /// Engaged or released.
    pub status: Status,
    /// The autopilot's boot instant on the companion's uptime clock (ms).
    pub autopilot_boot_ms: i64,
    /// Where navigation started (NED, m), so a resumed daemon keeps the same fence.
    pub home_ned: [f32; 3],
    /// The goal (NED, m), so a resumed daemon flies to the same one.
    pub goal_ned: [f32; 3],
    /// The model that flew: the first 8 bytes of its file's SHA-256 (big-endian; 0 =
    /// unknown). A resume with another model is refused: what was engaged was that policy.
    #[serde(default)]
    pub model_hash: u64,
}

impl Engagement {
    /// Whether `autopilot_boot_ms` is the boot this record is about.
    pub fn same_boot(&self, autopilot_boot_ms: i64) -> bool {
        (self.autopilot_boot_ms - autopilot_boot_ms).abs() <= SAME_BOOT_TOLERANCE_MS
    }
}
