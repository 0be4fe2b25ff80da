//! Quadrotor dynamics as PX4's multicopter position/velocity controller makes them look
//! from outside: velocity (or position) setpoints plus a yaw rate in, a smooth, limited
//! motion out.
//!
//! The model per step: velocity error -> acceleration command (P gains `MPC_XY_VEL_P_ACC`,
//! `MPC_Z_VEL_P_ACC`), clipped by the horizontal acceleration and tilt limits and the
//! up/down acceleration limits, jerk-limited (`MPC_JERK_MAX`), then a first-order lag
//! (the attitude and thrust loops), integrated semi-implicitly. The attitude follows
//! from the acceleration and the heading (PX4's `bodyzToAttitude`: thrust along body -z),
//! so the camera pitches when the vehicle accelerates. Yaw rate: clipped, first-order.
//! With no setpoint the vehicle holds position (brakes, then holds the stopping point).
//!
//! Pure arithmetic, no rapier: [`crate::sim::Sim`] moves the rapier body to the result
//! each step and reads contacts back. Deterministic: same inputs, same bits.

use rapier3d::glamx::{EulerRot, Mat3, Quat, Vec3};
use serde::{Deserialize, Serialize};

use crate::sim::world::wrap_pi;

/// Gravity (m/s^2), NED: +z.
pub const G: f32 = 9.81;

/// PX4-like controller limits and gains. Defaults are PX4 defaults where PX4 has one.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VehicleParams {
    /// Horizontal velocity error to acceleration (1/s; PX4 `MPC_XY_VEL_P_ACC` 1.8).
    pub vel_p_xy: f32,
    /// Vertical velocity error to acceleration (1/s; PX4 `MPC_Z_VEL_P_ACC` 4.0).
    pub vel_p_z: f32,
    /// Horizontal position error to velocity (1/s; PX4 `MPC_XY_P` 0.95).
    pub pos_p_xy: f32,
    /// Vertical position error to velocity (1/s; PX4 `MPC_Z_P` 1.0).
    pub pos_p_z: f32,
    /// Heading error to yaw rate (1/s; PX4 `MC_YAW_P` 2.8).
    pub yaw_p: f32,
    /// Horizontal acceleration limit (m/s^2; PX4 `MPC_ACC_HOR_MAX` 5).
    pub acc_xy_max: f32,
    /// Upward acceleration limit (m/s^2; PX4 `MPC_ACC_UP_MAX` 4).
    pub acc_up_max: f32,
    /// Downward acceleration limit (m/s^2; PX4 `MPC_ACC_DOWN_MAX` 3).
    pub acc_down_max: f32,
    /// Jerk limit on the acceleration command (m/s^3; PX4 `MPC_JERK_MAX` 8).
    pub jerk_max: f32,
    /// Tilt limit (rad; PX4 `MPC_TILTMAX_AIR` 45 deg).
    pub tilt_max: f32,
    /// Horizontal speed limit (m/s; PX4 `MPC_XY_VEL_MAX` 12).
    pub vel_xy_max: f32,
    /// Climb speed limit (m/s; PX4 `MPC_Z_VEL_MAX_UP` 3).
    pub vel_up_max: f32,
    /// Descent speed limit (m/s; PX4 `MPC_Z_VEL_MAX_DN` 1.5).
    pub vel_down_max: f32,
    /// Yaw rate limit (rad/s; 90 deg/s, above the policy's 60 deg/s range).
    pub yaw_rate_max: f32,
    /// Time constant of the achieved acceleration (attitude + thrust loops), s.
    pub acc_tau: f32,
    /// Time constant of the achieved yaw rate, s.
    pub yaw_tau: f32,
    /// Collision radius of the airframe (m).
    pub radius: f32,
    /// Touchdowns slower than this (m/s down) are landings, faster are crashes.
    pub land_speed_max: f32,
}

impl Default for VehicleParams {
    fn default() -> Self {
        Self {
            vel_p_xy: 1.8,
            vel_p_z: 4.0,
            pos_p_xy: 0.95,
            pos_p_z: 1.0,
            yaw_p: 2.8,
            acc_xy_max: 5.0,
            acc_up_max: 4.0,
            acc_down_max: 3.0,
            jerk_max: 8.0,
            tilt_max: 45f32.to_radians(),
            vel_xy_max: 12.0,
            vel_up_max: 3.0,
            vel_down_max: 1.5,
            yaw_rate_max: 90f32.to_radians(),
            acc_tau: 0.08,
            yaw_tau: 0.1,
            radius: 0.25,
            land_speed_max: 1.0,
        }
    }
}

impl VehicleParams {
    /// Refuse non-finite or non-positive limits.
    pub fn validate(&self) -> Result<(), String> {
        let v = [
            ("vel_p_xy", self.vel_p_xy),
            ("vel_p_z", self.vel_p_z),
            ("pos_p_xy", self.pos_p_xy),
            ("pos_p_z", self.pos_p_z),
            ("yaw_p", self.yaw_p),
            ("acc_xy_max", self.acc_xy_max),
            ("acc_up_max", self.acc_up_max),
            ("acc_down_max", self.acc_down_max),
            ("jerk_max", self.jerk_max),
            ("tilt_max", self.tilt_max),
            ("vel_xy_max", self.vel_xy_max),
            ("vel_up_max", self.vel_up_max),
            ("vel_down_max", self.vel_down_max),
            ("yaw_rate_max", self.yaw_rate_max),
            ("acc_tau", self.acc_tau),
            ("yaw_tau", self.yaw_tau),
            ("radius", self.radius),
            ("land_speed_max", self.land_speed_max),
        ];
        for (name, x) in v {
            if !(x.is_finite() && x > 0.0) {
                return Err(format!("vehicle: {name} must be finite and > 0, got {x}"));
            }
        }
        if self.tilt_max >= std::f32::consts::FRAC_PI_2 {
            return Err("vehicle: tilt_max must be below 90 deg".into());
        }
        Ok(())
    }
}

/// Frame of a velocity setpoint, as MAVLink names them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Frame {
    /// `MAV_FRAME_BODY_NED`: x forward, y right, z down, rotated by the current heading
    /// only (as PX4 interprets it), so roll and pitch do not tip the command.
    BodyNed,
    /// `MAV_FRAME_LOCAL_NED`: north, east, down.
    LocalNed,
}

/// What the vehicle is asked to do.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Command {
    /// Hold position (brake, then hold where it stopped); also what it does with no setpoint.
    Hold,
    /// Track a velocity (m/s, z down) in `frame` and a yaw rate (rad/s, clockwise positive).
    Velocity {
        /// Frame of `vel`.
        frame: Frame,
        /// Velocity setpoint (m/s), z down.
        vel: [f32; 3],
        /// Yaw rate setpoint (rad/s).
        yaw_rate: f32,
    },
    /// Fly to a position (NED, m), optionally turning to a heading (rad): takeoff and goto.
    Position {
        /// Target NED.
        target: [f32; 3],
        /// Target heading; `None` keeps the current one.
        yaw: Option<f32>,
    },
}

/// Why a command was refused (small and `Copy`: the FC emulator counts these).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CommandError {
    /// A component was NaN or infinite.
    NotFinite,
}

/// The vehicle's state, what telemetry reports.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VehicleState {
    /// Position NED (m).
    pub pos: Vec3,
    /// Velocity NED (m/s).
    pub vel: Vec3,
    /// Achieved acceleration NED (m/s^2).
    pub acc: Vec3,
    /// Attitude, body FRD to NED.
    pub attitude: Quat,
    /// Heading (rad, (-pi, pi], 0 = north, clockwise positive).
    pub yaw: f32,
    /// Yaw rate (rad/s, clockwise positive).
    pub yaw_rate: f32,
    /// Body angular rates (rad/s, FRD: roll, pitch, yaw rate), from the attitude change.
    pub body_rates: Vec3,
    /// Resting on the ground.
    pub landed: bool,
}

impl VehicleState {
    /// Roll, pitch, yaw (rad), aerospace ZYX convention.
    pub fn euler(&self) -> [f32; 3] {
        let (yaw, pitch, roll) = self.attitude.to_euler(EulerRot::ZYX);
        [roll, pitch, yaw]
    }

    /// Height above the ground top (m).
    pub fn height(&self) -> f32 {
        -self.pos.z
    }

    /// The telemetry the daemon (and so the state features) sees.
    pub fn telemetry(&self) -> xnav_policy::Telemetry {
        xnav_policy::Telemetry {
            pos_ned: self.pos.to_array(),
            vel_ned: self.vel.to_array(),
            yaw: self.yaw,
            yaw_rate: self.yaw_rate,
        }
    }
}

/// What happened to the airframe during a step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Touchdown {
    /// Still flying or still landed.
    None,
    /// Reached the ground slowly: now landed.
    Landed,
    /// Reached the ground too fast (down speed above `land_speed_max`).
    Hard,
}

/// The simulated quadrotor.
#[derive(Clone, Debug)]
pub struct Vehicle {
    params: VehicleParams,
    state: VehicleState,
    acc_target: Vec3,
    command: Command,
    hold: Option<(Vec3, f32)>,
    rejected: u64,
}

impl Vehicle {
    /// A vehicle at `pos` (NED) facing `yaw`, hovering (or resting on the ground when
    /// `landed`, in which case `pos.z` is put at the ground).
    pub fn new(
        params: VehicleParams,
        pos: Vec3,
        yaw: f32,
        landed: bool,
    ) -> Result<Vehicle, String> {
        params.validate()?;
        if !pos.is_finite() || !yaw.is_finite() {
            return Err("vehicle: start pose must be finite".into());
        }
        let mut pos = pos;
        if landed {
            pos.z = -params.radius;
        }
        let yaw = wrap_pi(yaw);
        let state = VehicleState {
            pos,
            vel: Vec3::ZERO,
            acc: Vec3::ZERO,
            attitude: attitude_from_acc(Vec3::ZERO, yaw),
            yaw,
            yaw_rate: 0.0,
            body_rates: Vec3::ZERO,
            landed,
        };
        Ok(Vehicle {
            params,
            state,
            acc_target: Vec3::ZERO,
            command: Command::Hold,
            hold: None,
            rejected: 0,
        })
    }

    /// The parameters.
    pub fn params(&self) -> &VehicleParams {
        &self.params
    }

    /// The current state.
    pub fn state(&self) -> &VehicleState {
        &self.state
    }

    /// The command being tracked.
    pub fn command(&self) -> Command {
        self.command
    }

    /// Commands refused so far (non-finite numbers).
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Replace the command. A command with a NaN or infinite number is refused (and
    /// counted); the previous command stays in force, as a flight controller would do
    /// with a garbage setpoint.
    pub fn set_command(&mut self, cmd: Command) -> Result<(), CommandError> {
        let finite = match cmd {
            Command::Hold => true,
            Command::Velocity { vel, yaw_rate, .. } => {
                vel.iter().all(|v| v.is_finite()) && yaw_rate.is_finite()
            }
            Command::Position { target, yaw } => {
                target.iter().all(|v| v.is_finite()) && yaw.is_none_or(|y| y.is_finite())
            }
        };
        if !finite {
            self.rejected += 1;
            return Err(CommandError::NotFinite);
        }
        if !matches!(cmd, Command::Hold) {
            self.hold = None;
        }
        self.command = cmd;
        Ok(())
    }

    /// Stop dead (after a crash): no motion, no command.
    pub fn freeze(&mut self) {
        self.state.vel = Vec3::ZERO;
        self.state.acc = Vec3::ZERO;
        self.state.yaw_rate = 0.0;
        self.state.body_rates = Vec3::ZERO;
        self.acc_target = Vec3::ZERO;
        self.command = Command::Hold;
        self.hold = Some((self.state.pos, self.state.yaw));
    }

    /// Overwrite the state (external-pose mode: another autopilot flies, we follow).
    pub fn set_state(&mut self, s: VehicleState) {
        if s.pos.is_finite() && s.vel.is_finite() && s.attitude.is_finite() && s.yaw.is_finite() {
            self.state = s;
            self.state.yaw = wrap_pi(s.yaw);
            self.acc_target = s.acc;
        }
    }

    /// Advance the dynamics by `dt` seconds (non-finite or non-positive `dt` does nothing).
    pub fn step(&mut self, dt: f32) -> Touchdown {
        if !(dt.is_finite() && dt > 0.0) {
            return Touchdown::None;
        }
        let p = self.params.clone();
        let s = self.state;
        // 1. velocity and yaw-rate setpoints from the command
        let (mut v_sp, mut r_sp) = match self.command {
            Command::Velocity {
                frame,
                vel,
                yaw_rate,
            } => {
                let v = Vec3::from_array(vel);
                let v = match frame {
                    Frame::LocalNed => v,
                    Frame::BodyNed => {
                        let (sn, cs) = s.yaw.sin_cos();
                        Vec3::new(v.x * cs - v.y * sn, v.x * sn + v.y * cs, v.z)
                    }
                };
                (v, yaw_rate)
            }
            Command::Position { target, yaw } => {
                let t = Vec3::from_array(target);
                let r = yaw.map_or(0.0, |y| p.yaw_p * wrap_pi(y - s.yaw));
                (self.position_to_velocity(t), r)
            }
            Command::Hold => {
                let (t, y) = *self.hold.get_or_insert_with(|| {
                    // brake at the horizontal acceleration limit: hold where that stops us
                    let v = s.vel;
                    let stop = v * (v.length() / (2.0 * p.acc_xy_max));
                    (s.pos + Vec3::new(stop.x, stop.y, 0.0), s.yaw)
                });
                (self.position_to_velocity(t), p.yaw_p * wrap_pi(y - s.yaw))
            }
        };
        // 2. speed limits
        let vxy = v_sp.truncate();
        let n = vxy.length();
        if n > p.vel_xy_max {
            let k = p.vel_xy_max / n;
            v_sp.x *= k;
            v_sp.y *= k;
        }
        v_sp.z = v_sp.z.clamp(-p.vel_up_max, p.vel_down_max);
        r_sp = r_sp.clamp(-p.yaw_rate_max, p.yaw_rate_max);

        // On the ground: stay put unless asked to climb.
        if s.landed {
            if v_sp.z < -0.1 {
                self.state.landed = false;
            } else {
                self.state.vel = Vec3::ZERO;
                self.state.acc = Vec3::ZERO;
                self.acc_target = Vec3::ZERO;
                self.state.yaw_rate = 0.0;
                self.state.body_rates = Vec3::ZERO;
                return Touchdown::None;
            }
        }

        // 3. acceleration command, limits
        let dv = v_sp - s.vel;
        let mut a_xy = dv.truncate() * p.vel_p_xy;
        let a_xy_lim = p.acc_xy_max.min(G * p.tilt_max.tan());
        let an = a_xy.length();
        if an > a_xy_lim {
            a_xy *= a_xy_lim / an;
        }
        let a_z = (dv.z * p.vel_p_z).clamp(-p.acc_up_max, p.acc_down_max);
        let a_cmd = Vec3::new(a_xy.x, a_xy.y, a_z);
        // 4. jerk limit
        let da = a_cmd - self.acc_target;
        let jl = p.jerk_max * dt;
        let dn = da.length();
        self.acc_target += if dn > jl { da * (jl / dn) } else { da };
        // 5. first-order lag, semi-implicit integration
        let ka = 1.0 - (-dt / p.acc_tau).exp();
        let acc = s.acc + (self.acc_target - s.acc) * ka;
        let vel = s.vel + acc * dt;
        let mut pos = s.pos + vel * dt;
        // 6. yaw
        let ky = 1.0 - (-dt / p.yaw_tau).exp();
        let yaw_rate = s.yaw_rate + (r_sp - s.yaw_rate) * ky;
        let yaw = wrap_pi(s.yaw + yaw_rate * dt);
        let attitude = attitude_from_acc(acc, yaw);
        let dq = s.attitude.inverse() * attitude;
        let dq = if dq.w < 0.0 { -dq } else { dq };
        let (axis, angle) = dq.to_axis_angle();
        let body_rates = if angle.is_finite() {
            axis * (angle / dt)
        } else {
            Vec3::ZERO
        };

        // 7. the ground
        let mut touchdown = Touchdown::None;
        let mut vel = vel;
        let mut acc = acc;
        if pos.z > -p.radius {
            touchdown = if vel.z > p.land_speed_max {
                Touchdown::Hard
            } else {
                Touchdown::Landed
            };
            pos.z = -p.radius;
            vel = Vec3::ZERO;
            acc = Vec3::ZERO;
            self.acc_target = Vec3::ZERO;
        }
        self.state = VehicleState {
            pos,
            vel,
            acc,
            attitude,
            yaw,
            yaw_rate,
            body_rates,
            landed: touchdown == Touchdown::Landed,
        };
        touchdown
    }

    fn position_to_velocity(&self, target: Vec3) -> Vec3 {
        let e = target - self.state.pos;
        Vec3::new(
            e.x * self.params.pos_p_xy,
            e.y * self.params.pos_p_xy,
            e.z * self.params.pos_p_z,
        )
    }
}

/// PX4's `bodyzToAttitude`: body z (down) opposite the specific thrust `a - g`, heading `yaw`.
pub fn attitude_from_acc(acc: Vec3, yaw: f32) -> Quat {
    let z = Vec3::new(0.0, 0.0, G) - acc;
    let z = if z.length_squared() > 1e-6 && z.is_finite() {
        z.normalize()
    } else {
        Vec3::Z
    };
    let y_c = Vec3::new(-yaw.sin(), yaw.cos(), 0.0);
    let x = y_c.cross(z);
    let x = if x.length_squared() > 1e-8 {
        x.normalize()
    } else {
        Vec3::X
    };
    let y = z.cross(x);
    Quat::from_mat3(&Mat3::from_cols(x, y, z)).normalize()
}

#[cfg(test)]
mod tests;
