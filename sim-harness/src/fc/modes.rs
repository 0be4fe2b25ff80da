//! Flight modes and how each autopilot writes them into HEARTBEAT `custom_mode`.
//!
//! One behavioural enum for the emulator ([`Mode`]) and two encodings, because the companion
//! must confirm its mode from `custom_mode`, and PX4 and ArduPilot number modes differently:
//! PX4 packs main mode into byte 2 and sub-mode into byte 3, ArduPilot Copter uses a plain
//! mode number.

use serde::{Deserialize, Serialize};

/// Which autopilot the emulator pretends to be (the daemon's type, one for both ends).
pub use xnav_proto::modes::Autopilot as Flavour;

/// Flight modes the emulator flies (a superset of what the companion needs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// PX4 MANUAL / ArduPilot STABILIZE: the pilot flies (sticks centred in the sim: hover).
    Manual,
    /// PX4 ALTCTL / ArduPilot ALT_HOLD.
    Altctl,
    /// PX4 POSCTL / ArduPilot LOITER (and POSHOLD): the pilot's position mode.
    Posctl,
    /// PX4 OFFBOARD / ArduPilot GUIDED: the companion flies.
    Offboard,
    /// PX4 AUTO.TAKEOFF (ArduPilot takes off inside GUIDED).
    Takeoff,
    /// PX4 AUTO.LOITER / ArduPilot BRAKE: hold position (also the offboard-loss hold).
    Hold,
    /// PX4 AUTO.LAND / ArduPilot LAND.
    Land,
    /// PX4 AUTO.RTL / ArduPilot RTL.
    Rtl,
}

/// The mode numbers, shared with the daemon.
pub use xnav_proto::modes::{ardupilot, px4};

impl Mode {
    /// Stable lower-case name (logs, JSON, TOML).
    pub fn name(self, flavour: Flavour) -> &'static str {
        match (flavour, self) {
            (Flavour::Px4, Mode::Manual) => "MANUAL",
            (Flavour::Px4, Mode::Altctl) => "ALTCTL",
            (Flavour::Px4, Mode::Posctl) => "POSCTL",
            (Flavour::Px4, Mode::Offboard) => "OFFBOARD",
            (Flavour::Px4, Mode::Takeoff) => "AUTO.TAKEOFF",
            (Flavour::Px4, Mode::Hold) => "AUTO.LOITER",
            (Flavour::Px4, Mode::Land) => "AUTO.LAND",
            (Flavour::Px4, Mode::Rtl) => "AUTO.RTL",
            (Flavour::Ardupilot, Mode::Manual) => "STABILIZE",
            (Flavour::Ardupilot, Mode::Altctl) => "ALT_HOLD",
            (Flavour::Ardupilot, Mode::Posctl) => "LOITER",
            (Flavour::Ardupilot, Mode::Offboard) => "GUIDED",
            (Flavour::Ardupilot, Mode::Takeoff) => "GUIDED",
            (Flavour::Ardupilot, Mode::Hold) => "BRAKE",
            (Flavour::Ardupilot, Mode::Land) => "LAND",
            (Flavour::Ardupilot, Mode::Rtl) => "RTL",
        }
    }

    /// HEARTBEAT `custom_mode` for this mode.
    pub fn custom_mode(self, flavour: Flavour) -> u32 {
        match flavour {
            Flavour::Px4 => match self {
                Mode::Manual => px4::custom_mode(px4::MANUAL, 0),
                Mode::Altctl => px4::custom_mode(px4::ALTCTL, 0),
                Mode::Posctl => px4::custom_mode(px4::POSCTL, 0),
                Mode::Offboard => px4::custom_mode(px4::OFFBOARD, 0),
                Mode::Takeoff => px4::custom_mode(px4::AUTO, px4::AUTO_TAKEOFF),
                Mode::Hold => px4::custom_mode(px4::AUTO, px4::AUTO_LOITER),
                Mode::Land => px4::custom_mode(px4::AUTO, px4::AUTO_LAND),
                Mode::Rtl => px4::custom_mode(px4::AUTO, px4::AUTO_RTL),
            },
            Flavour::Ardupilot => match self {
                Mode::Manual => ardupilot::STABILIZE,
                Mode::Altctl => ardupilot::ALT_HOLD,
                Mode::Posctl => ardupilot::LOITER,
                Mode::Offboard | Mode::Takeoff => ardupilot::GUIDED,
                Mode::Hold => ardupilot::BRAKE,
                Mode::Land => ardupilot::LAND,
                Mode::Rtl => ardupilot::RTL,
            },
        }
    }

    /// Decode a PX4 (main, sub) pair as sent in `MAV_CMD_DO_SET_MODE` param2/param3.
    pub fn from_px4(main: u8, sub: u8) -> Option<Mode> {
        Some(match main {
            px4::MANUAL | px4::STABILIZED => Mode::Manual,
            px4::ALTCTL => Mode::Altctl,
            px4::POSCTL => Mode::Posctl,
            px4::OFFBOARD => Mode::Offboard,
            px4::AUTO => match sub {
                px4::AUTO_TAKEOFF => Mode::Takeoff,
                px4::AUTO_LOITER => Mode::Hold,
                px4::AUTO_LAND => Mode::Land,
                px4::AUTO_RTL => Mode::Rtl,
                _ => return None,
            },
            _ => return None,
        })
    }

    /// Decode an ArduPilot Copter mode number.
    pub fn from_ardupilot(n: u32) -> Option<Mode> {
        Some(match n {
            ardupilot::STABILIZE => Mode::Manual,
            ardupilot::ALT_HOLD => Mode::Altctl,
            ardupilot::LOITER | ardupilot::POSHOLD => Mode::Posctl,
            ardupilot::GUIDED => Mode::Offboard,
            ardupilot::BRAKE => Mode::Hold,
            ardupilot::LAND => Mode::Land,
            ardupilot::RTL => Mode::Rtl,
            _ => return None,
        })
    }

    /// Decode a full HEARTBEAT / SET_MODE `custom_mode`.
    pub fn from_custom_mode(flavour: Flavour, custom_mode: u32) -> Option<Mode> {
        match flavour {
            Flavour::Px4 => Mode::from_px4(px4::main_mode(custom_mode), px4::sub_mode(custom_mode)),
            Flavour::Ardupilot => Mode::from_ardupilot(custom_mode),
        }
    }

    /// The companion's mode: setpoints are honoured only here.
    pub fn is_companion(self) -> bool {
        self == Mode::Offboard
    }

    /// A mode the pilot flies in (sticks), as opposed to autonomous modes.
    pub fn is_pilot(self) -> bool {
        matches!(self, Mode::Manual | Mode::Altctl | Mode::Posctl)
    }

    /// Autonomous modes (HEARTBEAT base_mode AUTO flag).
    pub fn is_auto(self) -> bool {
        matches!(self, Mode::Takeoff | Mode::Hold | Mode::Land | Mode::Rtl)
    }
}

/// The mode a (re)booted autopilot starts in, as the real SITLs do: PX4 in AUTO.LOITER
/// (Hold), ArduCopter in STABILIZE.
pub fn boot_mode(flavour: Flavour) -> Mode {
    match flavour {
        Flavour::Px4 => Mode::Hold,
        Flavour::Ardupilot => Mode::Manual,
    }
}

/// The mode a vehicle is in after the pilot's take-off: PX4's AUTO.TAKEOFF ends in
/// AUTO.LOITER; on ArduPilot the pilot's LOITER.
pub fn airborne_mode(flavour: Flavour) -> Mode {
    match flavour {
        Flavour::Px4 => Mode::Hold,
        Flavour::Ardupilot => Mode::Posctl,
    }
}

/// Parse a mode name as written in a config ("posctl", "loiter", "offboard", "guided", ...).
pub fn parse_mode_name(s: &str) -> Option<Mode> {
    Some(match s.to_ascii_lowercase().as_str() {
        "manual" | "stabilize" | "stabilized" => Mode::Manual,
        "altctl" | "alt_hold" => Mode::Altctl,
        "posctl" | "position" | "loiter" | "poshold" => Mode::Posctl,
        "offboard" | "guided" => Mode::Offboard,
        "takeoff" | "auto.takeoff" => Mode::Takeoff,
        "hold" | "auto.loiter" | "brake" => Mode::Hold,
        "land" | "auto.land" => Mode::Land,
        "rtl" | "auto.rtl" | "return" => Mode::Rtl,
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn px4_offboard_is_main_mode_6_in_byte_2() {
        let cm = Mode::Offboard.custom_mode(Flavour::Px4);
        assert_eq!((cm >> 16) & 0xff, 6);
        let cm = Mode::Hold.custom_mode(Flavour::Px4);
        assert_eq!(((cm >> 16) & 0xff, (cm >> 24) & 0xff), (4, 3));
        let cm = Mode::Land.custom_mode(Flavour::Px4);
        assert_eq!(((cm >> 16) & 0xff, (cm >> 24) & 0xff), (4, 6));
    }

    #[test]
    fn every_mode_round_trips_through_custom_mode() {
        for f in [Flavour::Px4, Flavour::Ardupilot] {
            for m in [
                Mode::Manual,
                Mode::Altctl,
                Mode::Posctl,
                Mode::Offboard,
                Mode::Hold,
                Mode::Land,
                Mode::Rtl,
            ] {
                assert_eq!(
                    Mode::from_custom_mode(f, m.custom_mode(f)),
                    Some(m),
                    "{f:?} {m:?}"
                );
            }
        }
        assert_eq!(Mode::Offboard.custom_mode(Flavour::Ardupilot), 4);
        assert_eq!(Mode::from_custom_mode(Flavour::Px4, 99 << 16), None);
    }
}
