//! The paper's six state features from autopilot telemetry, relative to the goal.
//!
//! Shared by the daemon (from MAVLink LOCAL_POSITION_NED + ATTITUDE) and the harness
//! (from the simulated body), so training and flight see the same numbers.

use core::f32::consts::PI;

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
    let dn = goal_ned[0] - t.pos_ned[0];
    let de = goal_ned[1] - t.pos_ned[1];
    let d_xy = (dn * dn + de * de).sqrt();
    // Heights are up positive: height = -down.
    let d_z = (-t.pos_ned[2]) - (-goal_ned[2]);
    let bearing = de.atan2(dn);
    let xi = wrap_pi(bearing - t.yaw);
    let v_xy = (t.vel_ned[0] * t.vel_ned[0] + t.vel_ned[1] * t.vel_ned[1]).sqrt();
    let v_z = -t.vel_ned[2];
    [
        unit(d_xy / scale.d_xy_max),
        unit(d_z.clamp(-scale.d_z_clip, scale.d_z_clip) / scale.d_z_span + 0.5),
        unit(xi / (2.0 * PI) + 0.5),
        unit(v_xy / scale.v_xy_max),
        unit(v_z / (2.0 * scale.v_z_max) + 0.5),
        unit(t.yaw_rate / (2.0 * scale.yaw_rate_max) + 0.5),
    ]
}

/// Wrap an angle to `[-pi, pi)`.
pub fn wrap_pi(a: f32) -> f32 {
    if !a.is_finite() {
        return a;
    }
    let w = (a + PI).rem_euclid(2.0 * PI) - PI;
    if w >= PI {
        w - 2.0 * PI
    } else {
        w
    }
}

/// Clip to 0..1; NaN stays NaN so that bad telemetry is caught by the input check, not
/// hidden as a plausible number.
fn unit(v: f32) -> f32 {
    if v.is_nan() {
        v
    } else {
        v.clamp(0.0, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::f32::consts::{FRAC_PI_2, FRAC_PI_4};

    const SCALE: StateScale = StateScale {
        d_xy_max: 70.0,
        d_z_span: 10.0,
        d_z_clip: 5.0,
        v_xy_max: 4.0,
        v_z_max: 1.0,
        yaw_rate_max: core::f32::consts::FRAC_PI_3,
    };

    fn close(a: StateVec, b: StateVec) -> bool {
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5)
    }

    #[test]
    fn at_rest_facing_a_goal_70m_north_at_the_same_height_is_the_reference_state() {
        let t = Telemetry {
            pos_ned: [0.0, 0.0, -5.0],
            ..Default::default()
        };
        let s = state_features(&t, [70.0, 0.0, -5.0], &SCALE);
        assert!(close(s, [1.0, 0.5, 0.5, 0.0, 0.5, 0.5]), "{s:?}");
    }

    #[test]
    fn goal_to_the_east_while_facing_north_is_to_the_right() {
        let t = Telemetry::default();
        let s = state_features(&t, [0.0, 35.0, 0.0], &SCALE);
        // xi = +pi/2 -> 0.75, d_xy = 35/70.
        assert!(close(s, [0.5, 0.5, 0.75, 0.0, 0.5, 0.5]), "{s:?}");
        // Facing east the goal is straight ahead.
        let t = Telemetry {
            yaw: FRAC_PI_2,
            ..Default::default()
        };
        assert!((state_features(&t, [0.0, 35.0, 0.0], &SCALE)[2] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn xi_wraps_across_south() {
        // Facing north-east (+pi/4... rotated to 3pi/4 = south-east), goal south-west.
        let t = Telemetry {
            yaw: 3.0 * FRAC_PI_4,
            ..Default::default()
        };
        // Bearing to goal = -3pi/4 (south-west); xi = -3pi/4 - 3pi/4 = -3pi/2 -> +pi/2.
        let s = state_features(&t, [-10.0, -10.0, 0.0], &SCALE);
        assert!((s[2] - 0.75).abs() < 1e-5, "{s:?}");
        assert!((wrap_pi(3.0 * PI) + PI).abs() < 1e-5);
        assert!(wrap_pi(PI) < PI);
    }

    #[test]
    fn above_the_goal_and_climbing_and_turning_right() {
        let t = Telemetry {
            pos_ned: [0.0, 0.0, -12.0],
            vel_ned: [3.0, 4.0, -0.5],
            yaw: 0.0,
            yaw_rate: core::f32::consts::FRAC_PI_6,
        };
        let s = state_features(&t, [70.0, 0.0, -10.0], &SCALE);
        // d_z = 12 - 10 = +2 -> 0.7; v_xy = 5 -> clipped 1; v_z = +0.5 up -> 0.75; r -> 0.75.
        assert!(close(s, [1.0, 0.7, 0.5, 1.0, 0.75, 0.75]), "{s:?}");
    }

    #[test]
    fn everything_is_clipped_to_unit_range() {
        let t = Telemetry {
            pos_ned: [0.0, 0.0, -100.0],
            vel_ned: [0.0, 0.0, 10.0],
            yaw: 0.0,
            yaw_rate: -5.0,
        };
        let s = state_features(&t, [500.0, 0.0, 0.0], &SCALE);
        // d_z = +100 clipped to +5 -> 1.0; v_z = -10 (down) -> 0; yaw rate -> 0.
        assert!(close(s, [1.0, 1.0, 0.5, 0.0, 0.0, 0.0]), "{s:?}");
        let nan = Telemetry {
            yaw: f32::NAN,
            ..Default::default()
        };
        assert!(state_features(&nan, [1.0, 0.0, 0.0], &SCALE)[2].is_nan());
    }
}
