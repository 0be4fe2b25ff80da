//! How PX4 and ArduPilot Copter number their flight modes in HEARTBEAT `custom_mode` and in
//! `MAV_CMD_DO_SET_MODE`: the daemon requests and confirms modes with these numbers and the
//! harness's emulator answers with them, so both read them from here.
//!
//! PX4 packs the main mode into byte 2 of `custom_mode` and the AUTO sub mode into byte 3;
//! ArduPilot Copter uses a plain mode number.

use serde::{Deserialize, Serialize};

/// Which autopilot firmware is at the other end: decides the mode numbers (the daemon's
/// handshake, once resolved) and what the harness's emulator pretends to be.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Autopilot {
    /// PX4: OFFBOARD mode, offboard-loss failsafe, streaming required before switching
    /// (the emulator's default).
    #[default]
    Px4,
    /// ArduPilot Copter: GUIDED mode, velocity commands expire after GUID_TIMEOUT.
    Ardupilot,
}

/// PX4 main modes (byte 2 of `custom_mode`) and AUTO sub modes (byte 3).
pub mod px4 {
    /// MANUAL.
    pub const MANUAL: u8 = 1;
    /// ALTCTL.
    pub const ALTCTL: u8 = 2;
    /// POSCTL.
    pub const POSCTL: u8 = 3;
    /// AUTO (sub mode in byte 3).
    pub const AUTO: u8 = 4;
    /// OFFBOARD: the companion flies.
    pub const OFFBOARD: u8 = 6;
    /// STABILIZED.
    pub const STABILIZED: u8 = 7;
    /// AUTO sub mode TAKEOFF.
    pub const AUTO_TAKEOFF: u8 = 2;
    /// AUTO sub mode LOITER.
    pub const AUTO_LOITER: u8 = 3;
    /// AUTO sub mode RTL.
    pub const AUTO_RTL: u8 = 5;
    /// AUTO sub mode LAND.
    pub const AUTO_LAND: u8 = 6;

    /// `custom_mode` from main and sub mode.
    pub const fn custom_mode(main: u8, sub: u8) -> u32 {
        ((main as u32) << 16) | ((sub as u32) << 24)
    }

    /// The main mode of a `custom_mode`.
    pub const fn main_mode(custom_mode: u32) -> u8 {
        (custom_mode >> 16) as u8
    }

    /// The AUTO sub mode of a `custom_mode`.
    pub const fn sub_mode(custom_mode: u32) -> u8 {
        (custom_mode >> 24) as u8
    }
}

/// ArduPilot Copter mode numbers (`custom_mode` as is).
pub mod ardupilot {
    /// STABILIZE.
    pub const STABILIZE: u32 = 0;
    /// ALT_HOLD.
    pub const ALT_HOLD: u32 = 2;
    /// AUTO: a mission.
    pub const AUTO: u32 = 3;
    /// GUIDED: the companion flies.
    pub const GUIDED: u32 = 4;
    /// LOITER.
    pub const LOITER: u32 = 5;
    /// RTL.
    pub const RTL: u32 = 6;
    /// LAND.
    pub const LAND: u32 = 9;
    /// POSHOLD.
    pub const POSHOLD: u32 = 16;
    /// BRAKE.
    pub const BRAKE: u32 = 17;
    /// SMART_RTL.
    pub const SMART_RTL: u32 = 21;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn px4_main_and_sub_mode_round_trip() {
        let cm = px4::custom_mode(px4::AUTO, px4::AUTO_LAND);
        assert_eq!(cm, (4 << 16) | (6 << 24));
        assert_eq!((px4::main_mode(cm), px4::sub_mode(cm)), (4, 6));
        assert_eq!(px4::main_mode(px4::custom_mode(px4::OFFBOARD, 0)), 6);
    }
}
