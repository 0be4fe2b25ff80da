//! Message ids of the messages xnav sends or reads, taken from the `mavlink` crate's common
//! dialect (`*_DATA::ID`), so no crate writes a message id as a number of its own.

use mavlink::dialects::common::{
    ALTITUDE_DATA, ATTITUDE_DATA, COMMAND_ACK_DATA, COMMAND_INT_DATA, COMMAND_LONG_DATA,
    DEBUG_FLOAT_ARRAY_DATA, DISTANCE_SENSOR_DATA, EXTENDED_SYS_STATE_DATA,
    GLOBAL_POSITION_INT_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, NAMED_VALUE_FLOAT_DATA,
    RC_CHANNELS_DATA, SET_POSITION_TARGET_LOCAL_NED_DATA, STATUSTEXT_DATA,
};
use mavlink::MessageData;

/// HEARTBEAT.
pub const HEARTBEAT: u32 = <HEARTBEAT_DATA as MessageData>::ID;
/// ATTITUDE.
pub const ATTITUDE: u32 = <ATTITUDE_DATA as MessageData>::ID;
/// LOCAL_POSITION_NED.
pub const LOCAL_POSITION_NED: u32 = <LOCAL_POSITION_NED_DATA as MessageData>::ID;
/// GLOBAL_POSITION_INT.
pub const GLOBAL_POSITION_INT: u32 = <GLOBAL_POSITION_INT_DATA as MessageData>::ID;
/// RC_CHANNELS.
pub const RC_CHANNELS: u32 = <RC_CHANNELS_DATA as MessageData>::ID;
/// COMMAND_INT.
pub const COMMAND_INT: u32 = <COMMAND_INT_DATA as MessageData>::ID;
/// COMMAND_LONG.
pub const COMMAND_LONG: u32 = <COMMAND_LONG_DATA as MessageData>::ID;
/// COMMAND_ACK.
pub const COMMAND_ACK: u32 = <COMMAND_ACK_DATA as MessageData>::ID;
/// SET_POSITION_TARGET_LOCAL_NED: the setpoint.
pub const SET_POSITION_TARGET_LOCAL_NED: u32 =
    <SET_POSITION_TARGET_LOCAL_NED_DATA as MessageData>::ID;
/// DISTANCE_SENSOR.
pub const DISTANCE_SENSOR: u32 = <DISTANCE_SENSOR_DATA as MessageData>::ID;
/// ALTITUDE.
pub const ALTITUDE: u32 = <ALTITUDE_DATA as MessageData>::ID;
/// EXTENDED_SYS_STATE.
pub const EXTENDED_SYS_STATE: u32 = <EXTENDED_SYS_STATE_DATA as MessageData>::ID;
/// NAMED_VALUE_FLOAT.
pub const NAMED_VALUE_FLOAT: u32 = <NAMED_VALUE_FLOAT_DATA as MessageData>::ID;
/// DEBUG_FLOAT_ARRAY.
pub const DEBUG_FLOAT_ARRAY: u32 = <DEBUG_FLOAT_ARRAY_DATA as MessageData>::ID;
/// STATUSTEXT.
pub const STATUSTEXT: u32 = <STATUSTEXT_DATA as MessageData>::ID;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_the_dialect_numbers() {
        // The numbers of the MAVLink common message set, as pymavlink and both autopilots
        // know them: a dialect upgrade that renumbered one would break every peer.
        assert_eq!(
            [
                HEARTBEAT,
                ATTITUDE,
                LOCAL_POSITION_NED,
                SET_POSITION_TARGET_LOCAL_NED
            ],
            [0, 30, 32, 84]
        );
        assert_eq!(
            [COMMAND_LONG, COMMAND_ACK, EXTENDED_SYS_STATE, STATUSTEXT],
            [76, 77, 245, 253]
        );
    }
}
