//! `MAV_CMD` ids as the 16-bit numbers COMMAND_LONG / COMMAND_INT carry, taken from the
//! `mavlink` crate's common dialect ([`MavCmd`]), for code that reads a command id off the
//! wire as a number (a command the dialect does not know must still be answered).

use mavlink::dialects::common::MavCmd;

/// MAV_CMD_NAV_RETURN_TO_LAUNCH.
pub const NAV_RETURN_TO_LAUNCH: u16 = MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH as u16;
/// MAV_CMD_NAV_LAND.
pub const NAV_LAND: u16 = MavCmd::MAV_CMD_NAV_LAND as u16;
/// MAV_CMD_NAV_TAKEOFF.
pub const NAV_TAKEOFF: u16 = MavCmd::MAV_CMD_NAV_TAKEOFF as u16;
/// MAV_CMD_DO_SET_MODE.
pub const DO_SET_MODE: u16 = MavCmd::MAV_CMD_DO_SET_MODE as u16;
/// MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN.
pub const PREFLIGHT_REBOOT_SHUTDOWN: u16 = MavCmd::MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN as u16;
/// MAV_CMD_COMPONENT_ARM_DISARM.
pub const COMPONENT_ARM_DISARM: u16 = MavCmd::MAV_CMD_COMPONENT_ARM_DISARM as u16;
/// MAV_CMD_SET_MESSAGE_INTERVAL.
pub const SET_MESSAGE_INTERVAL: u16 = MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL as u16;
/// MAV_CMD_REQUEST_MESSAGE.
pub const REQUEST_MESSAGE: u16 = MavCmd::MAV_CMD_REQUEST_MESSAGE as u16;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_the_dialect_numbers() {
        assert_eq!(
            [
                DO_SET_MODE,
                COMPONENT_ARM_DISARM,
                SET_MESSAGE_INTERVAL,
                REQUEST_MESSAGE
            ],
            [176, 400, 511, 512]
        );
    }
}
