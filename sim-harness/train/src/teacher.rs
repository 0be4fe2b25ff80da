//! The privileged planner the student imitates. It sees what the student cannot: the
//! world's geometry (ray casts against the obstacles themselves, at and around the flight
//! height), the true pose and the goal. It never looks at the depth image or a network.
//!
//! It plans over a fan of headings covering the camera's view: each heading's free
//! distance comes from the geometry, headings towards near surfaces are repelled with a
//! weight that grows as the surface nears, the goal attracts; forward speed falls with
//! the free distance in the flight corridor. For 3 actions it also holds a height above
//! the goal and descends to it over the last metres.

use serde::{Deserialize, Serialize};
use sim_harness::sim::world::wrap_pi;
use sim_harness::sim::Sim;

/// The planner's gains (tuned by `xnav-train teacher-search` on training seeds).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TeacherParams {
    /// Ray range (m): surfaces farther than this are ignored.
    pub range_m: f32,
    /// Free distance (m) at which a heading counts as fully blocked.
    pub stop_m: f32,
    /// Half-angle of the fan (deg); the camera sees +-43.5.
    pub fan_deg: f32,
    /// Weight of the side balance in the turn.
    pub k_avoid: f32,
    /// Weight of the goal bearing (rad) in the turn.
    pub k_goal: f32,
    /// How much near surfaces damp the goal's pull (0..1).
    pub goal_gate: f32,
    /// When the corridor ahead is blocked and the sides balance, turn towards the goal's
    /// side with this much (tanh units).
    pub k_tie: f32,
    /// Half-width of the flight corridor (m) for the speed rule.
    pub corridor_m: f32,
    /// Cruise speed (fraction of the 4 m/s range).
    pub cruise: f32,
    /// How much a blocked corridor slows (0..1 of the cruise).
    pub brake: f32,
    /// Slow-down while turning hard (0..1).
    pub turn_slow: f32,
    /// Ray levels relative to the vehicle (m, down positive as NED).
    pub levels_m: Vec<f32>,
    /// 3 actions: height above the goal to cruise at (m).
    pub hold_dz_m: f32,
    /// 3 actions: horizontal distance (m) over which it descends to the goal height.
    pub descend_m: f32,
    /// 3 actions: P gain of the height hold (tanh units per m).
    pub k_z: f32,
    /// `gap`: choose the heading of least cost over a corridor clearance per heading
    /// (privileged: it sees past the camera's view); `balance`: turn away from the
    /// nearer half of the view.
    pub mode: String,
    /// `gap`: half-angle of the headings considered (deg).
    pub gap_fan_deg: f32,
    /// `gap`: cost weight of a blocked heading against the goal angle (per pi).
    pub w_block: f32,
    /// `gap`: cost weight of changing the chosen heading (hysteresis, per pi).
    pub w_hyst: f32,
    /// `gap`: turn gain (tanh units per rad of the chosen heading).
    pub k_yaw: f32,
    /// `gap`: clearance (m) at which the corridor ahead lets it fly at cruise speed.
    pub slow_m: f32,
}

impl Default for TeacherParams {
    fn default() -> Self {
        TeacherParams {
            range_m: 8.0,
            stop_m: 1.8,
            fan_deg: 45.0,
            k_avoid: 3.0,
            k_goal: 1.2,
            goal_gate: 0.8,
            k_tie: 0.8,
            corridor_m: 1.5,
            cruise: 0.85,
            brake: 0.8,
            turn_slow: 0.3,
            levels_m: vec![-1.1, 0.0, 1.1],
            hold_dz_m: 1.0,
            descend_m: 6.0,
            k_z: 1.0,
            mode: "gap".into(),
            gap_fan_deg: 75.0,
            w_block: 3.0,
            w_hyst: 0.3,
            k_yaw: 1.5,
            slow_m: 6.0,
        }
    }
}

/// Number of rays in the fan.
pub const RAYS: usize = 31;

/// What the planner measured on one step (for diagnostics and tests).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Scan {
    /// Weighted nearness of the left half of the fan (0..1).
    pub left: f32,
    /// The same for the right half.
    pub right: f32,
    /// Nearness of the corridor ahead (0..1).
    pub front: f32,
    /// Goal bearing relative to the nose (rad, clockwise positive).
    pub goal_bearing: f32,
}

/// The planner.
#[derive(Clone, Debug)]
pub struct Teacher {
    /// Its gains.
    pub p: TeacherParams,
    /// 2 (v_xy, yaw rate; height held) or 3 (v_xy, v_z, yaw rate).
    pub actions: usize,
    /// `gap`: the heading chosen last step (rad, relative to the nose, world-fixed).
    prev_heading: Option<f32>,
}

impl Teacher {
    /// A planner with `actions` outputs.
    pub fn new(p: TeacherParams, actions: usize) -> Teacher {
        Teacher {
            p,
            actions,
            prev_heading: None,
        }
    }

    /// Forget the last episode.
    pub fn reset(&mut self) {
        self.prev_heading = None;
    }

    /// Free distance (m) of a corridor of half-width `corridor_m` along `th` (rad from
    /// the nose): three parallel rays per level.
    fn corridor(&self, sim: &Sim, th: f32) -> f32 {
        let s = sim.state();
        let p = &self.p;
        let y = s.yaw + th;
        let dir = rapier3d::glamx::Vec3::new(y.cos(), y.sin(), 0.0);
        let side = rapier3d::glamx::Vec3::new(-y.sin(), y.cos(), 0.0);
        let mut d = p.range_m;
        for dz in &p.levels_m {
            for off in [-p.corridor_m, 0.0, p.corridor_m] {
                let o = rapier3d::glamx::Vec3::new(s.pos.x, s.pos.y, s.pos.z + dz) + side * off;
                if let Some(t) = sim.physics().cast_ray(o, dir, p.range_m) {
                    d = d.min(t);
                }
            }
        }
        d.min(self.corridor_exact(sim, th))
    }

    /// The same corridor against the exact geometry of balls and cylinders (thin trunks
    /// slip between parallel rays): each is a disc at the flight height, inflated by the
    /// corridor's half-width, a ball's disc shrinking with its height offset.
    fn corridor_exact(&self, sim: &Sim, th: f32) -> f32 {
        let s = sim.state();
        let p = &self.p;
        let y = s.yaw + th;
        let (dn, de) = (y.cos(), y.sin());
        let w = p.corridor_m;
        let r = p.range_m + 4.0;
        let world = sim.world();
        let mut free = p.range_m;
        let obs = world.obstacles();
        world.for_each_near(s.pos.x - r, s.pos.x + r, s.pos.y - r, s.pos.y + r, |i| {
            let (cn, ce, rad) = match obs[i as usize] {
                sim_harness::sim::geom::Obstacle::Sphere { center, radius } => {
                    let dz = center[2] - s.pos.z;
                    let rr = (radius + w).powi(2) - dz * dz;
                    if rr <= 0.0 {
                        return;
                    }
                    (center[0], center[1], rr.sqrt())
                }
                sim_harness::sim::geom::Obstacle::Cylinder {
                    center_ne,
                    radius,
                    z_top,
                    z_bottom,
                } => {
                    if s.pos.z < z_top - w || s.pos.z > z_bottom + w {
                        return;
                    }
                    (center_ne[0], center_ne[1], radius + w)
                }
                sim_harness::sim::geom::Obstacle::Box { .. } => return,
            };
            let (pn, pe) = (cn - s.pos.x, ce - s.pos.y);
            let along = pn * dn + pe * de;
            let lat = -pn * de + pe * dn;
            if lat.abs() >= rad {
                return;
            }
            let half = (rad * rad - lat * lat).sqrt();
            let t = along - half;
            if along + half < 0.0 {
                return;
            }
            free = free.min(t.max(0.0));
        });
        free
    }

    fn act_gap(&mut self, sim: &Sim, bearing: f32) -> (f32, f32) {
        let p = self.p.clone();
        let s = sim.state();
        let n = 31;
        let mut best = (f32::INFINITY, 0.0f32);
        let prev_world = self.prev_heading;
        let mut front = p.range_m;
        for k in 0..n {
            let th =
                (-p.gap_fan_deg + 2.0 * p.gap_fan_deg * k as f32 / (n - 1) as f32).to_radians();
            let free = self.corridor(sim, th);
            if k == n / 2 {
                front = free;
            }
            let blocked = ((p.range_m - free) / (p.range_m - p.stop_m).max(1e-3)).clamp(0.0, 1.0);
            let hyst = prev_world.map_or(0.0, |h| wrap_pi(s.yaw + th - h).abs());
            let cost = wrap_pi(th - bearing).abs() / std::f32::consts::PI
                + p.w_block * blocked
                + p.w_hyst * hyst / std::f32::consts::PI;
            if cost < best.0 {
                best = (cost, th);
            }
        }
        let th = best.1;
        self.prev_heading = Some(wrap_pi(s.yaw + th));
        let yaw = (p.k_yaw * th).clamp(-1.0, 1.0);
        let clear = ((front - p.stop_m) / (p.slow_m - p.stop_m).max(1e-3)).clamp(0.0, 1.0);
        let speed = (p.cruise * (1.0 - p.brake * (1.0 - clear)) * (1.0 - p.turn_slow * yaw.abs()))
            .clamp(0.05, 1.0);
        (2.0 * speed - 1.0, yaw)
    }

    /// Measure the surroundings from the world's geometry.
    pub fn scan(&self, sim: &Sim) -> Scan {
        let s = sim.state();
        let goal = sim.world().goal();
        let p = &self.p;
        let (mut l, mut lw, mut r, mut rw, mut front) = (0.0f32, 0.0f32, 0.0f32, 0.0f32, 0.0f32);
        let span = (p.range_m - p.stop_m).max(1e-3);
        for k in 0..RAYS {
            let th = (-p.fan_deg + 2.0 * p.fan_deg * k as f32 / (RAYS - 1) as f32).to_radians();
            let y = s.yaw + th;
            let dir = rapier3d::glamx::Vec3::new(y.cos(), y.sin(), 0.0);
            let mut d = p.range_m;
            for dz in &p.levels_m {
                let o = rapier3d::glamx::Vec3::new(s.pos.x, s.pos.y, s.pos.z + dz);
                if let Some(t) = sim.physics().cast_ray(o, dir, p.range_m) {
                    d = d.min(t);
                }
            }
            let n = ((p.range_m - d) / span).clamp(0.0, 1.0);
            let c = th.cos() * th.cos();
            if th < 0.0 {
                l += c * n;
                lw += c;
            } else if th > 0.0 {
                r += c * n;
                rw += c;
            }
            if d < p.range_m && (d * th.sin()).abs() < p.corridor_m {
                front = front.max(n);
            }
        }
        let to_goal = goal - s.pos;
        let bearing = wrap_pi(to_goal.y.atan2(to_goal.x) - s.yaw);
        Scan {
            left: l / lw.max(1e-6),
            right: r / rw.max(1e-6),
            front,
            goal_bearing: bearing,
        }
    }

    /// The action (tanh units, the model's output order) for the current state.
    pub fn act(&mut self, sim: &Sim) -> [f32; 3] {
        let (v, yaw) = if self.p.mode == "gap" {
            let s = sim.state();
            let to_goal = sim.world().goal() - s.pos;
            let bearing = wrap_pi(to_goal.y.atan2(to_goal.x) - s.yaw);
            self.act_gap(sim, bearing)
        } else {
            self.act_balance(sim)
        };
        if self.actions == 2 {
            return [v, yaw, 0.0];
        }
        let p = &self.p;
        let s = sim.state();
        let goal = sim.world().goal();
        let dxy = ((goal.x - s.pos.x).powi(2) + (goal.y - s.pos.y).powi(2)).sqrt();
        let frac = ((dxy - 1.0) / p.descend_m.max(1e-3)).clamp(0.0, 1.0);
        let target_h = -goal.z + p.hold_dz_m * frac;
        let vz = (p.k_z * (target_h - s.height())).clamp(-1.0, 1.0);
        [v, vz, yaw]
    }

    fn act_balance(&self, sim: &Sim) -> (f32, f32) {
        let p = &self.p;
        let sc = self.scan(sim);
        let near = sc.left.max(sc.right);
        let mut yaw = p.k_avoid * (sc.left - sc.right)
            + p.k_goal * sc.goal_bearing * (1.0 - p.goal_gate * near);
        // A blocked corridor with balanced sides: commit to the goal's side.
        let bal = 1.0 - ((sc.left - sc.right).abs() * 4.0).min(1.0);
        yaw += p.k_tie * sc.front * bal * sc.goal_bearing.signum();
        let yaw = yaw.clamp(-1.0, 1.0);
        let speed = (p.cruise * (1.0 - p.brake * sc.front) * (1.0 - p.turn_slow * yaw.abs()))
            .clamp(0.05, 1.0);
        (2.0 * speed - 1.0, yaw)
    }
}
