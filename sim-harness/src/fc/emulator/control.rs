//! The autopilot's side of control: what the vehicle's velocity controller is told in each mode, and mode changes.

use super::*;

impl FcEmulator {
    pub(super) fn command(&mut self, s: &VehicleState) -> VehicleCommand {
        if !self.armed {
            return VehicleCommand::default();
        }
        // Hold where a braking vehicle comes to rest (as PX4's and ArduPilot's position
        // modes do), not where it was when the mode began.
        let hold_target = |me: &mut Self| -> [f64; 3] {
            if me.hold.is_none() {
                me.hold = Some((stopping_point(s), s.rpy[2]));
            }
            me.hold.map(|h| h.0).unwrap_or(s.pos)
        };
        let (vel, yaw_rate) = match self.mode {
            // ArduPilot after GUID_TIMEOUT: a zero-velocity target (it brakes and stays).
            Mode::Offboard if self.guided_stopped => ([0.0; 3], 0.0),
            Mode::Offboard => match self.active {
                Some(a) => {
                    let r = match a.yaw {
                        YawCmd::Rate(r) => r,
                        YawCmd::Angle(y) => {
                            let lim = self.cfg.limits.max_yaw_rate;
                            (2.0 * wrap_pi(y - s.rpy[2])).clamp(-lim, lim)
                        }
                        YawCmd::Keep => 0.0,
                    };
                    (a.vel_ned, r)
                }
                _ => {
                    let t = hold_target(self);
                    (self.hold_velocity(s, t), 0.0)
                }
            },
            Mode::Takeoff => {
                let t = hold_target(self);
                let dz = self.takeoff_z - s.pos[2];
                let vz = (1.5 * dz).clamp(-self.cfg.takeoff_speed, self.cfg.takeoff_speed);
                let mut v = self.hold_velocity(s, [t[0], t[1], s.pos[2]]);
                v[2] = vz;
                (v, 0.0)
            }
            Mode::Land => {
                let t = hold_target(self);
                let mut v = self.hold_velocity(s, [t[0], t[1], s.pos[2]]);
                v[2] = self.cfg.land_speed;
                (v, 0.0)
            }
            Mode::Rtl => match self.rtl {
                RtlPhase::Return => {
                    let d = s.pos[0].hypot(s.pos[1]);
                    let sp = self.cfg.rtl_speed.min(d);
                    let (vx, vy) = if d > 1e-6 {
                        (-s.pos[0] / d * sp, -s.pos[1] / d * sp)
                    } else {
                        (0.0, 0.0)
                    };
                    ([vx, vy, 0.0], 0.0)
                }
                RtlPhase::Descend => {
                    let mut v = self.hold_velocity(s, [0.0, 0.0, s.pos[2]]);
                    v[2] = self.cfg.land_speed;
                    (v, 0.0)
                }
            },
            Mode::Manual | Mode::Altctl | Mode::Posctl | Mode::Hold => {
                let t = hold_target(self);
                (self.hold_velocity(s, t), 0.0)
            }
        };
        VehicleCommand {
            armed: true,
            vel_ned: vel,
            yaw_rate,
        }
    }

    /// Proportional position hold (what the velocity loop gets in hold modes).
    pub(super) fn hold_velocity(&self, s: &VehicleState, target: [f64; 3]) -> [f64; 3] {
        let k = 1.0;
        let mut v = [
            k * (target[0] - s.pos[0]),
            k * (target[1] - s.pos[1]),
            k * (target[2] - s.pos[2]),
        ];
        let h = v[0].hypot(v[1]);
        let hmax = self.cfg.hold_max_speed;
        if h > hmax {
            v[0] *= hmax / h;
            v[1] *= hmax / h;
        }
        v[2] = v[2].clamp(-1.0, 1.0);
        v
    }

    pub(super) fn set_mode(&mut self, now: f64, mode: Mode, cause: &'static str) {
        if mode == self.mode {
            return;
        }
        let from = self.mode_name();
        self.mode = mode;
        self.hold = None;
        if mode == Mode::Offboard {
            self.active = None;
            self.guided_stopped = false;
        }
        if mode == Mode::Rtl {
            self.rtl = RtlPhase::Return;
        }
        let to = self.mode_name();
        self.rec.modes.push(ModeChange {
            t: now,
            from: from.into(),
            to: to.into(),
            cause: cause.into(),
            announced_t: None,
        });
        let text = format!("Mode: {to} ({cause})");
        self.status(MavSeverity::MAV_SEVERITY_INFO, &text);
        if self.cfg.heartbeat_on_mode_change() {
            self.send_heartbeat(now);
        }
    }

    pub(super) fn mode_name(&self) -> &'static str {
        self.mode.name(self.cfg.flavour)
    }

    pub(super) fn is_down(&self, now: f64) -> bool {
        self.down_until.is_some_and(|u| now < u)
    }

    pub(super) fn link_is_down(&self, now: f64) -> bool {
        self.link_down_until.is_some_and(|u| now < u)
    }

    pub(super) fn note(&mut self, now: f64, kind: &'static str, detail: String) {
        if self.rec.notes.len() < 100_000 {
            self.rec.notes.push(Note {
                t: now,
                kind: kind.into(),
                detail,
            });
        }
    }
}
