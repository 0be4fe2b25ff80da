//! Worlds from a seed: the paper's stones world and a trees world, bit-for-bit
//! reproducible (ChaCha8 from the seed, a fixed draw order, no hash maps, no threads).
//!
//! A world is plain geometry ([`Obstacle`]s in local NED, ground top at z = 0) plus the
//! episode's start and goal. It knows nothing about rapier: [`crate::sim::physics`] mirrors it
//! into colliders, [`crate::sim::camera`] renders it, and a 2D grid here answers "what is near
//! this point" for the camera's culling and the nearest-obstacle distance.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Quat, Vec3};
use serde::{Deserialize, Serialize};

use crate::sim::geom::{Aabb, Obstacle, Prim};

/// Which obstacle field to generate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum WorldKind {
    /// The paper's training world: random rocks (balls and tilted boxes) of varied size.
    #[default]
    Stones,
    /// Like the paper's Gazebo retraining world: trunks (cylinders) with canopies (balls).
    Trees,
    /// Ground only: the DeepSHAP reference view, and tests.
    Empty,
    /// One wall across the straight line from start to goal, halfway (12 m wide, 8 m
    /// tall, 0.4 m thick, standing on the ground): what a braking test flies into.
    Wall,
}

impl WorldKind {
    /// The name used on the command line and in JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            WorldKind::Stones => "stones",
            WorldKind::Trees => "trees",
            WorldKind::Empty => "empty",
            WorldKind::Wall => "wall",
        }
    }
}

impl std::str::FromStr for WorldKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "stones" => Ok(WorldKind::Stones),
            "trees" => Ok(WorldKind::Trees),
            "empty" => Ok(WorldKind::Empty),
            "wall" => Ok(WorldKind::Wall),
            _ => Err(format!(
                "unknown world {s:?}: expected stones, trees, empty or wall"
            )),
        }
    }
}

/// How to build a world. Defaults are the paper's: 200 m square, start at the centre,
/// goal on a 70 m circle.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorldConfig {
    /// Obstacle field.
    pub kind: WorldKind,
    /// Side of the square area (m); leaving it ends an episode.
    pub size_m: f32,
    /// Obstacle density knob: 1.0 = 1 rock (or 0.6 trees) per 100 m^2; 0 = none.
    pub density: f32,
    /// Radius of the goal circle around the start (m).
    pub goal_distance_m: f32,
    /// Height of start and goal above the ground (m).
    pub flight_height_m: f32,
    /// No obstacle surface within this distance of the start (m).
    pub start_clear_m: f32,
    /// No obstacle surface within this distance of the goal (m).
    pub goal_clear_m: f32,
    /// Draw the start heading at random (else north).
    pub random_start_yaw: bool,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            kind: WorldKind::Stones,
            size_m: 200.0,
            density: 1.0,
            goal_distance_m: 70.0,
            flight_height_m: 2.0,
            start_clear_m: 6.0,
            goal_clear_m: 4.0,
            random_start_yaw: true,
        }
    }
}

/// Most obstacles a world may hold (memory and generation time stay bounded).
pub const MAX_OBSTACLES: usize = 100_000;
/// Margin of ground beyond the area (m), so the camera never sees the edge of the world
/// from inside the area.
pub const GROUND_MARGIN_M: f32 = 30.0;
/// Thickness of the ground slab (m).
pub const GROUND_THICKNESS_M: f32 = 1.0;
/// Grid cell size for spatial lookups (m).
const CELL_M: f32 = 4.0;

impl WorldConfig {
    /// Refuse numbers that would make no sense or no world, with a message saying which.
    pub fn validate(&self) -> Result<(), String> {
        let fin = |v: f32, name: &str| -> Result<(), String> {
            if v.is_finite() {
                Ok(())
            } else {
                Err(format!("world: {name} must be finite, got {v}"))
            }
        };
        fin(self.size_m, "size_m")?;
        fin(self.density, "density")?;
        fin(self.goal_distance_m, "goal_distance_m")?;
        fin(self.flight_height_m, "flight_height_m")?;
        fin(self.start_clear_m, "start_clear_m")?;
        fin(self.goal_clear_m, "goal_clear_m")?;
        if !(10.0..=5000.0).contains(&self.size_m) {
            return Err(format!(
                "world: size_m must be 10..5000 m, got {}",
                self.size_m
            ));
        }
        if !(0.0..=20.0).contains(&self.density) {
            return Err(format!(
                "world: density must be 0..20, got {}",
                self.density
            ));
        }
        if self.goal_distance_m < 0.0 || self.goal_distance_m >= 0.5 * self.size_m {
            return Err(format!(
                "world: goal_distance_m must be 0..size_m/2 ({}), got {}",
                0.5 * self.size_m,
                self.goal_distance_m
            ));
        }
        if !(0.3..=100.0).contains(&self.flight_height_m) {
            return Err(format!(
                "world: flight_height_m must be 0.3..100 m, got {}",
                self.flight_height_m
            ));
        }
        if self.start_clear_m < 0.0 || self.goal_clear_m < 0.0 {
            return Err("world: clearances must be >= 0".into());
        }
        Ok(())
    }
}

/// The serialisable description of a world: enough to rebuild it exactly (plots,
/// replays, the `Meta` record of a log).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorldDesc {
    /// Seed it was generated from.
    pub seed: u64,
    /// The configuration used.
    pub config: WorldConfig,
    /// Start position NED (m).
    pub start_ned: [f32; 3],
    /// Start heading (rad, 0 = north, clockwise positive).
    pub start_yaw: f32,
    /// Goal position NED (m).
    pub goal_ned: [f32; 3],
    /// Ground slab half side (m); the ground top is z = 0.
    pub ground_half_m: f32,
    /// Every obstacle.
    pub obstacles: Vec<Obstacle>,
}

/// A generated world with its lookup structures.
#[derive(Clone, Debug)]
pub struct World {
    desc: WorldDesc,
    prims: Vec<Prim>,
    ground: Aabb,
    grid: Grid,
}

impl World {
    /// Generate the world for `seed`; same config and seed give the same world, bit for bit.
    pub fn generate(config: &WorldConfig, seed: u64) -> Result<World, String> {
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let h = config.flight_height_m;
        // Fixed draw order: start yaw, goal bearing, then obstacles.
        let start_yaw = if config.random_start_yaw {
            wrap_pi(rng.gen::<f32>() * std::f32::consts::TAU)
        } else {
            rng.gen::<f32>();
            0.0
        };
        let bearing = rng.gen::<f32>() * std::f32::consts::TAU;
        let start = Vec3::new(0.0, 0.0, -h);
        let goal = Vec3::new(
            config.goal_distance_m * bearing.cos(),
            config.goal_distance_m * bearing.sin(),
            -h,
        );
        let area = config.size_m * config.size_m;
        let base = match config.kind {
            WorldKind::Stones => 1.0,
            WorldKind::Trees => 0.6,
            WorldKind::Empty | WorldKind::Wall => 0.0,
        };
        let count = ((base * config.density * area / 100.0).round() as usize).min(MAX_OBSTACLES);
        let half = 0.5 * config.size_m;
        let mut obstacles = Vec::with_capacity(count * 2);
        let clear = |o: &Obstacle| -> bool {
            let p = Prim::from_obstacle(o).expect("generated obstacles are valid");
            p.distance(start) >= config.start_clear_m && p.distance(goal) >= config.goal_clear_m
        };
        for _ in 0..count {
            // Up to 64 attempts per obstacle; a crowded start just gets fewer obstacles.
            for _attempt in 0..64 {
                let n = (rng.gen::<f32>() * 2.0 - 1.0) * half;
                let e = (rng.gen::<f32>() * 2.0 - 1.0) * half;
                let made: Vec<Obstacle> = match config.kind {
                    WorldKind::Stones => vec![stone(&mut rng, n, e)],
                    WorldKind::Trees => tree(&mut rng, n, e).to_vec(),
                    WorldKind::Empty | WorldKind::Wall => Vec::new(),
                };
                if made.iter().all(clear) {
                    obstacles.extend(made);
                    break;
                }
            }
        }
        if config.kind == WorldKind::Wall {
            let mid = 0.5 * (start + goal);
            obstacles.push(Obstacle::Box {
                center: [mid.x, mid.y, -WALL_HALF_M[2]],
                half_extents: WALL_HALF_M,
                rotation: Quat::from_rotation_z(bearing).to_array(),
            });
        }
        let desc = WorldDesc {
            seed,
            config: config.clone(),
            start_ned: start.to_array(),
            start_yaw,
            goal_ned: goal.to_array(),
            ground_half_m: half + GROUND_MARGIN_M,
            obstacles,
        };
        World::from_desc(desc)
    }

    /// Rebuild a world from its description (e.g. read back from a log).
    pub fn from_desc(desc: WorldDesc) -> Result<World, String> {
        desc.config.validate()?;
        if desc.obstacles.len() > MAX_OBSTACLES {
            return Err(format!(
                "world: {} obstacles, at most {MAX_OBSTACLES}",
                desc.obstacles.len()
            ));
        }
        if !(desc.ground_half_m.is_finite() && desc.ground_half_m > 0.0) {
            return Err("world: ground_half_m must be positive".into());
        }
        let mut prims = Vec::with_capacity(desc.obstacles.len());
        for (i, o) in desc.obstacles.iter().enumerate() {
            prims.push(
                Prim::from_obstacle(o)
                    .ok_or_else(|| format!("world: obstacle {i} is invalid: {o:?}"))?,
            );
        }
        let g = desc.ground_half_m;
        let ground = Aabb {
            min: Vec3::new(-g, -g, 0.0),
            max: Vec3::new(g, g, GROUND_THICKNESS_M),
        };
        let grid = Grid::build(&prims, g);
        Ok(World {
            desc,
            prims,
            ground,
            grid,
        })
    }

    /// The description (seed, config, start, goal, obstacles).
    pub fn desc(&self) -> &WorldDesc {
        &self.desc
    }

    /// The description as JSON, for the `Meta` record of a log.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(&self.desc).expect("world description serialises")
    }

    /// The obstacle list, for plotting.
    pub fn obstacles(&self) -> &[Obstacle] {
        &self.desc.obstacles
    }

    /// The prepared primitives, same order as [`World::obstacles`].
    pub fn prims(&self) -> &[Prim] {
        &self.prims
    }

    /// The ground slab.
    pub fn ground(&self) -> &Aabb {
        &self.ground
    }

    /// Start position NED.
    pub fn start(&self) -> Vec3 {
        Vec3::from_array(self.desc.start_ned)
    }

    /// Start heading (rad).
    pub fn start_yaw(&self) -> f32 {
        self.desc.start_yaw
    }

    /// Goal position NED.
    pub fn goal(&self) -> Vec3 {
        Vec3::from_array(self.desc.goal_ned)
    }

    /// Half side of the area (m): `|n|` or `|e|` beyond it is out of the area.
    pub fn half_size(&self) -> f32 {
        0.5 * self.desc.config.size_m
    }

    /// Call `f(index)` for obstacles whose footprint may overlap the rectangle
    /// `[n0, n1] x [e0, e1]`; an index can come more than once.
    pub fn for_each_near(&self, n0: f32, n1: f32, e0: f32, e1: f32, f: impl FnMut(u32)) {
        self.grid.for_each(n0, n1, e0, e1, f);
    }

    /// Distance from `p` to the nearest obstacle surface (the ground is not an obstacle
    /// here), with that obstacle's index; `None` if none lies within `max_m`.
    pub fn nearest_obstacle(&self, p: Vec3, max_m: f32) -> Option<(usize, f32)> {
        if !p.is_finite() || !max_m.is_finite() || max_m < 0.0 {
            return None;
        }
        let mut best: Option<(usize, f32)> = None;
        self.grid
            .for_each(p.x - max_m, p.x + max_m, p.y - max_m, p.y + max_m, |i| {
                let d = self.prims[i as usize].distance(p);
                if d <= max_m
                    && best.is_none_or(|(bi, bd)| d < bd || (d == bd && (i as usize) < bi))
                {
                    best = Some((i as usize, d));
                }
            });
        best
    }
}

/// One rock at (n, e): a partly buried ball or a tilted, partly buried box.
fn stone(rng: &mut ChaCha8Rng, n: f32, e: f32) -> Obstacle {
    // Size 0.5..3 m, skewed small: many boulders, a few big rocks.
    let u: f32 = rng.gen();
    let s = 0.5 + 2.5 * u * u;
    let ball: bool = rng.gen::<f32>() < 0.55;
    let a: f32 = rng.gen();
    let b: f32 = rng.gen();
    let c: f32 = rng.gen();
    let d: f32 = rng.gen();
    let yaw: f32 = rng.gen::<f32>() * std::f32::consts::TAU;
    if ball {
        // Visible height 0.9..1.8 radii: from a low dome to a nearly whole ball.
        let top = s * (0.9 + 0.9 * a);
        Obstacle::Sphere {
            center: [n, e, -(top - s)],
            radius: s,
        }
    } else {
        let hx = s * (0.5 + 0.6 * a);
        let hy = s * (0.5 + 0.6 * b);
        let hz = s * (0.4 + 0.7 * c);
        let roll = (d - 0.5) * 0.6;
        let pitch = (a - 0.5) * 0.6;
        let q =
            Quat::from_rotation_z(yaw) * Quat::from_rotation_y(pitch) * Quat::from_rotation_x(roll);
        // Sunk by 0.2..0.5 of its height.
        let sink = hz * (0.2 + 0.3 * b);
        Obstacle::Box {
            center: [n, e, -(hz - sink)],
            half_extents: [hx, hy, hz],
            rotation: q.normalize().to_array(),
        }
    }
}

/// One tree at (n, e): a trunk and a canopy.
fn tree(rng: &mut ChaCha8Rng, n: f32, e: f32) -> [Obstacle; 2] {
    let r_trunk = 0.12 + 0.25 * rng.gen::<f32>();
    let height = 4.0 + 8.0 * rng.gen::<f32>();
    let r_canopy = (1.2 + 2.3 * rng.gen::<f32>()).min(0.5 * height);
    let canopy_z = -(height - 0.2 * r_canopy);
    [
        Obstacle::Cylinder {
            center_ne: [n, e],
            radius: r_trunk,
            z_top: -height,
            z_bottom: 0.0,
        },
        Obstacle::Sphere {
            center: [n, e, canopy_z],
            radius: r_canopy,
        },
    ]
}

/// Half extents of the [`WorldKind::Wall`] box: along the path, across it, up (m).
const WALL_HALF_M: [f32; 3] = [0.2, 6.0, 4.0];

/// Wrap an angle to (-pi, pi].
pub fn wrap_pi(a: f32) -> f32 {
    let tau = std::f32::consts::TAU;
    let mut x = a % tau;
    if x > std::f32::consts::PI {
        x -= tau;
    } else if x <= -std::f32::consts::PI {
        x += tau;
    }
    x
}

/// Uniform 2D grid over north/east; each cell lists the obstacles whose footprint
/// (AABB) overlaps it. Compressed rows: `start[c]..start[c+1]` index `items`.
#[derive(Clone, Debug)]
struct Grid {
    origin: f32,
    cells: usize,
    start: Vec<u32>,
    items: Vec<u32>,
}

impl Grid {
    fn build(prims: &[Prim], half: f32) -> Grid {
        let origin = -half;
        let cells = ((2.0 * half / CELL_M).ceil() as usize).max(1);
        let mut counts = vec![0u32; cells * cells + 1];
        let range = |p: &Prim| {
            let bb = p.aabb();
            let c = |v: f32| {
                (((v - origin) / CELL_M).floor() as isize).clamp(0, cells as isize - 1) as usize
            };
            (c(bb.min.x), c(bb.max.x), c(bb.min.y), c(bb.max.y))
        };
        for p in prims {
            let (i0, i1, j0, j1) = range(p);
            for i in i0..=i1 {
                for j in j0..=j1 {
                    counts[i * cells + j + 1] += 1;
                }
            }
        }
        for k in 1..counts.len() {
            counts[k] += counts[k - 1];
        }
        let start = counts.clone();
        let mut fill = counts;
        let mut items = vec![0u32; *start.last().unwrap_or(&0) as usize];
        for (idx, p) in prims.iter().enumerate() {
            let (i0, i1, j0, j1) = range(p);
            for i in i0..=i1 {
                for j in j0..=j1 {
                    let c = i * cells + j;
                    items[fill[c] as usize] = idx as u32;
                    fill[c] += 1;
                }
            }
        }
        Grid {
            origin,
            cells,
            start,
            items,
        }
    }

    fn for_each(&self, n0: f32, n1: f32, e0: f32, e1: f32, mut f: impl FnMut(u32)) {
        if !(n0.is_finite() && n1.is_finite() && e0.is_finite() && e1.is_finite())
            || self.items.is_empty()
        {
            return;
        }
        let lim = self.cells as isize - 1;
        let c = |v: f32| ((v - self.origin) / CELL_M).floor() as isize;
        let (i0, i1, j0, j1) = (c(n0).max(0), c(n1).min(lim), c(e0).max(0), c(e1).min(lim));
        for i in i0..=i1 {
            for j in j0..=j1 {
                let k = i as usize * self.cells + j as usize;
                for &it in &self.items[self.start[k] as usize..self.start[k + 1] as usize] {
                    f(it);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests;
