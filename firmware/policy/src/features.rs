//! The paper's six state features from autopilot telemetry, relative to the goal.
//!
//! Shared by the daemon (from MAVLink LOCAL_POSITION_NED + ATTITUDE) and the harness
//! (from the simulated body), so training and flight see the same numbers.

use crate::{model::StateScale, StateVec};

/// Vehicle state in the autopilot's local NED frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Telemetry {
    /// Position north, east, down (m).
    pub pos_ned: [f32; 3],
    /// Velocity north, east, down (m/s).
    pub vel_ned: [f32; 3],
    /// Heading (rad, 0 = north, positive clockwise seen from above).
    pub yaw: f32,
    /// Yaw rate (rad/s, positive clockwise seen from above).
    pub yaw_rate: f32,
}

/// The paper's six features in network units (each clipped to 0..1):
/// `d_xy/d_xy_max`, `d_z/d_z_span + 0.5` (d_z = current height - goal height, clipped to
/// ±d_z_clip), `xi/(2 pi) + 0.5` (angle from heading to goal, wrapped to ±pi, positive =
/// goal to the right), `v_xy/v_xy_max`, `v_z/(2 v_z_max) + 0.5` (up positive),
/// `yaw_rate/(2 yaw_rate_max) + 0.5`.
pub fn state_features(t: &Telemetry, goal_ned: [f32; 3], scale: &StateScale) -> StateVec {
    todo!("policy engine: state features {t:?} {goal_ned:?} {scale:?}")
}
