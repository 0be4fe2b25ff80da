//! What the emulated autopilot needs from a vehicle, and a kinematic stand-in.
//!
//! The emulator plays the autopilot's *outer* loops (mode logic, position hold, offboard
//! setpoint handling) and hands the vehicle one velocity + yaw-rate command per step: that is
//! the interface a multicopter velocity controller offers, and what the simulation's
//! quadrotor tracks. Keeping it this small lets the emulator be tested without physics.

/// Vehicle state as the autopilot's estimator would report it (local NED, origin at home on
/// the ground, metres, radians).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct VehicleState {
    /// Position, NED (z negative above ground).
    pub pos: [f64; 3],
    /// Velocity, NED.
    pub vel: [f64; 3],
    /// Roll, pitch, yaw (yaw 0 = north, positive clockwise seen from above).
    pub rpy: [f64; 3],
    /// Body rates (roll, pitch, yaw rate).
    pub rates: [f64; 3],
    /// Resting on the ground.
    pub on_ground: bool,
}

/// The command the autopilot gives its velocity controller each step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct VehicleCommand {
    /// Motors armed; disarmed = motors off.
    pub armed: bool,
    /// Velocity setpoint, local NED (m/s).
    pub vel_ned: [f64; 3],
    /// Yaw-rate setpoint (rad/s, positive clockwise seen from above).
    pub yaw_rate: f64,
}

/// A vehicle the emulator can fly: take a command, report the state.
pub trait VehicleIo {
    /// Latest state.
    fn state(&self) -> VehicleState;
    /// Set the command tracked from now on.
    fn command(&mut self, cmd: VehicleCommand);
}

/// Point-mass stand-in: first-order velocity lag with an acceleration limit, yaw integrates
/// the yaw rate, a flat ground at z = 0, falls when disarmed. Enough to test mode logic and
/// the wire without rapier.
#[derive(Clone, Debug)]
pub struct KinematicVehicle {
    state: VehicleState,
    cmd: VehicleCommand,
    /// Velocity time constant (s).
    pub tau: f64,
    /// Acceleration limit (m/s²).
    pub max_acc: f64,
}

impl KinematicVehicle {
    /// On the ground at `pos` (z ignored: on the ground), heading `yaw`.
    pub fn on_ground(x: f64, y: f64, yaw: f64) -> Self {
        Self {
            state: VehicleState {
                pos: [x, y, 0.0],
                rpy: [0.0, 0.0, yaw],
                on_ground: true,
                ..Default::default()
            },
            cmd: VehicleCommand::default(),
            tau: 0.3,
            max_acc: 4.0,
        }
    }

    /// Hovering at `height` metres above `(x, y)`.
    pub fn hovering(x: f64, y: f64, height: f64, yaw: f64) -> Self {
        let mut v = Self::on_ground(x, y, yaw);
        v.state.pos[2] = -height;
        v.state.on_ground = false;
        v
    }

    /// Advance by `dt` seconds.
    pub fn step(&mut self, dt: f64) {
        let s = &mut self.state;
        if !self.cmd.armed {
            s.rates = [0.0; 3];
            if s.on_ground {
                s.vel = [0.0; 3];
                return;
            }
            // Motors off in the air: free fall.
            s.vel[2] += 9.81 * dt;
        } else {
            let mut acc = [0.0; 3];
            for (i, a) in acc.iter_mut().enumerate() {
                *a = (self.cmd.vel_ned[i] - s.vel[i]) / self.tau;
            }
            let n = (acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2]).sqrt();
            if n > self.max_acc {
                acc.iter_mut().for_each(|a| *a *= self.max_acc / n);
            }
            for (v, a) in s.vel.iter_mut().zip(acc) {
                *v += a * dt;
            }
            s.rates[2] = self.cmd.yaw_rate;
            s.rpy[2] = wrap_pi(s.rpy[2] + self.cmd.yaw_rate * dt);
        }
        for i in 0..3 {
            s.pos[i] += s.vel[i] * dt;
        }
        if s.pos[2] >= 0.0 {
            s.pos[2] = 0.0;
            if s.vel[2] >= 0.0 {
                s.vel = [0.0; 3];
                s.on_ground = true;
            }
        } else {
            s.on_ground = false;
        }
    }
}

impl VehicleIo for KinematicVehicle {
    fn state(&self) -> VehicleState {
        self.state
    }
    fn command(&mut self, cmd: VehicleCommand) {
        self.cmd = cmd;
    }
}

/// Wrap an angle to (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinematic_vehicle_tracks_velocity_and_lands_on_the_ground() {
        let mut v = KinematicVehicle::hovering(0.0, 0.0, 5.0, 0.0);
        v.command(VehicleCommand {
            armed: true,
            vel_ned: [1.0, 0.0, 0.0],
            yaw_rate: 0.5,
        });
        for _ in 0..500 {
            v.step(0.01);
        }
        let s = v.state();
        assert!((s.vel[0] - 1.0).abs() < 1e-3 && s.pos[0] > 3.5);
        assert!((s.rpy[2] - 2.5).abs() < 1e-6);
        v.command(VehicleCommand::default());
        for _ in 0..300 {
            v.step(0.01);
        }
        assert!(v.state().on_ground && v.state().pos[2] == 0.0);
    }
}
