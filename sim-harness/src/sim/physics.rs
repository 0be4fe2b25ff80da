//! The world mirrored into rapier: the physics and collision engine of the harness.
//!
//! Ground = a cuboid collider (a halfspace ray-casts 2.5 x slower), obstacles = balls,
//! cylinders and cuboids as parentless (fixed) colliders, the vehicle = a kinematic
//! position-based rigid body with a ball collider that reports contacts with fixed
//! colliders. The frame is the world's NED (gravity +z), so positions need no conversion.

use rapier3d::glamx::{Quat, Vec3};
use rapier3d::math::Pose;
use rapier3d::prelude::*;

use crate::sim::geom::Obstacle;
use crate::sim::world::{World, GROUND_THICKNESS_M};

/// `user_data` of the ground collider (obstacles carry their index).
pub const GROUND_USER_DATA: u128 = u128::MAX;
/// `user_data` of the vehicle collider.
pub const VEHICLE_USER_DATA: u128 = u128::MAX - 1;

/// What the vehicle's collider touches after a step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Contacts {
    /// Touching the ground slab.
    pub ground: bool,
    /// Index of an obstacle it touches (the lowest, if several).
    pub obstacle: Option<usize>,
}

/// The rapier side of a simulation: one world, one vehicle body.
pub struct Physics {
    /// The rapier world (public so tools can reach any rapier feature).
    pub world: PhysicsWorld,
    /// The ground's collider.
    pub ground: ColliderHandle,
    /// The vehicle's body.
    pub vehicle_body: RigidBodyHandle,
    /// The vehicle's collider.
    pub vehicle_collider: ColliderHandle,
}

impl Physics {
    /// Mirror `world` into rapier with the vehicle (a ball of `vehicle_radius_m`) at `pose`.
    pub fn new(world: &World, vehicle_radius_m: f32, position: Vec3, attitude: Quat) -> Physics {
        let mut pw = PhysicsWorld {
            gravity: Vec3::new(0.0, 0.0, 9.81),
            ..Default::default()
        };
        let g = world.desc().ground_half_m;
        let ground = pw.colliders.insert(
            ColliderBuilder::cuboid(g, g, 0.5 * GROUND_THICKNESS_M)
                .translation(Vec3::new(0.0, 0.0, 0.5 * GROUND_THICKNESS_M))
                .user_data(GROUND_USER_DATA),
        );
        for (i, o) in world.obstacles().iter().enumerate() {
            pw.colliders.insert(collider_of(o).user_data(i as u128));
        }
        let vehicle_body = pw.bodies.insert(
            RigidBodyBuilder::kinematic_position_based().pose(Pose::from_parts(position, attitude)),
        );
        let vehicle_collider = pw.colliders.insert_with_parent(
            ColliderBuilder::ball(vehicle_radius_m)
                .active_collision_types(
                    ActiveCollisionTypes::default() | ActiveCollisionTypes::KINEMATIC_FIXED,
                )
                .user_data(VEHICLE_USER_DATA),
            vehicle_body,
            &mut pw.bodies,
        );
        // Build the broad phase so queries work before the first step.
        pw.detect_collisions(&(), &());
        Physics {
            world: pw,
            ground,
            vehicle_body,
            vehicle_collider,
        }
    }

    /// Move the vehicle body to `pose` over the next step and advance rapier by `dt` s.
    pub fn step(&mut self, dt: f32, position: Vec3, attitude: Quat) {
        if let Some(b) = self.world.bodies.get_mut(self.vehicle_body) {
            b.set_next_kinematic_position(Pose::from_parts(position, attitude));
        }
        self.world.integration_parameters.dt = dt;
        self.world.step();
    }

    /// Teleport the vehicle (external-pose mode) and refresh contacts without integrating.
    pub fn teleport(&mut self, position: Vec3, attitude: Quat) {
        if let Some(b) = self.world.bodies.get_mut(self.vehicle_body) {
            b.set_position(Pose::from_parts(position, attitude), true);
        }
        self.world.detect_collisions(&(), &());
    }

    /// Where rapier has the vehicle now.
    pub fn vehicle_position(&self) -> Vec3 {
        self.world.bodies[self.vehicle_body].translation()
    }

    /// Geometric contacts (penetration depth >= 0) of the vehicle collider from the last step.
    pub fn contacts(&self) -> Contacts {
        let mut out = Contacts::default();
        for pair in self
            .world
            .narrow_phase
            .contact_pairs_with(self.vehicle_collider)
        {
            let touching = pair
                .manifolds()
                .iter()
                .any(|m| m.points.iter().any(|p| p.dist <= 0.0));
            if !touching {
                continue;
            }
            let other = if pair.collider1 == self.vehicle_collider {
                pair.collider2
            } else {
                pair.collider1
            };
            match self.world.colliders.get(other).map(|c| c.user_data) {
                Some(GROUND_USER_DATA) => out.ground = true,
                Some(VEHICLE_USER_DATA) | None => {}
                Some(i) => {
                    let i = i as usize;
                    out.obstacle = Some(out.obstacle.map_or(i, |j| j.min(i)));
                }
            }
        }
        out
    }

    /// rapier's own ray cast (the reference the fast camera is tested against): first hit
    /// of `o + t d` for t in `[0, t_max]`, the vehicle excluded.
    pub fn cast_ray(&self, o: Vec3, d: Vec3, t_max: f32) -> Option<f32> {
        let filter = QueryFilter::default().exclude_collider(self.vehicle_collider);
        self.world
            .query_pipeline_with_filter(filter)
            .cast_ray(&Ray::new(o, d), t_max, true)
            .map(|(_, t)| t)
    }

    /// rapier's distance from `p` to the nearest obstacle (ground and vehicle excluded),
    /// within `max_m`: the reference for [`World::nearest_obstacle`].
    pub fn nearest_obstacle(&self, p: Vec3, max_m: f32) -> Option<f32> {
        let ground = self.ground;
        let pred = move |h: ColliderHandle, _c: &Collider| h != ground;
        let filter = QueryFilter::default()
            .exclude_collider(self.vehicle_collider)
            .predicate(&pred);
        self.world
            .query_pipeline_with_filter(filter)
            .project_point(p, max_m, true)
            .map(|(_, proj)| (proj.point - p).length())
    }
}

/// The rapier collider of one obstacle.
fn collider_of(o: &Obstacle) -> ColliderBuilder {
    match *o {
        Obstacle::Sphere { center, radius } => {
            ColliderBuilder::ball(radius).translation(Vec3::from_array(center))
        }
        Obstacle::Cylinder {
            center_ne,
            radius,
            z_top,
            z_bottom,
        } => {
            // rapier's cylinder axis is local y; rotate it onto world z (down).
            let half = 0.5 * (z_bottom - z_top);
            let c = Vec3::new(center_ne[0], center_ne[1], 0.5 * (z_top + z_bottom));
            ColliderBuilder::cylinder(half, radius).position(Pose::from_parts(
                c,
                Quat::from_rotation_x(std::f32::consts::FRAC_PI_2),
            ))
        }
        Obstacle::Box {
            center,
            half_extents,
            rotation,
        } => ColliderBuilder::cuboid(half_extents[0], half_extents[1], half_extents[2]).position(
            Pose::from_parts(
                Vec3::from_array(center),
                Quat::from_array(rotation).normalize(),
            ),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::world::{WorldConfig, WorldKind};

    fn empty() -> World {
        World::generate(
            &WorldConfig {
                kind: WorldKind::Empty,
                ..Default::default()
            },
            0,
        )
        .unwrap()
    }

    #[test]
    fn ground_top_is_z0_and_ray_hits_it() {
        let w = empty();
        let p = Physics::new(&w, 0.25, Vec3::new(0.0, 0.0, -2.0), Quat::IDENTITY);
        let t = p
            .cast_ray(Vec3::new(0.0, 0.0, -2.0), Vec3::Z, 100.0)
            .unwrap();
        assert!((t - 2.0).abs() < 1e-5, "{t}");
        // the vehicle's own collider is not seen
        assert!(p
            .cast_ray(Vec3::new(0.0, 0.0, -2.0), -Vec3::Z, 100.0)
            .is_none());
    }

    #[test]
    fn kinematic_vehicle_reports_ground_and_obstacle_contacts() {
        let mut desc = empty().desc().clone();
        desc.obstacles.push(Obstacle::Sphere {
            center: [5.0, 0.0, -2.0],
            radius: 1.0,
        });
        let w = World::from_desc(desc).unwrap();
        let mut p = Physics::new(&w, 0.25, Vec3::new(0.0, 0.0, -2.0), Quat::IDENTITY);
        p.step(0.01, Vec3::new(0.0, 0.0, -2.0), Quat::IDENTITY);
        assert_eq!(p.contacts(), Contacts::default());
        p.step(0.01, Vec3::new(3.9, 0.0, -2.0), Quat::IDENTITY);
        p.step(0.01, Vec3::new(3.9, 0.0, -2.0), Quat::IDENTITY);
        assert_eq!(p.contacts().obstacle, Some(0));
        p.step(0.01, Vec3::new(0.0, 0.0, -0.2), Quat::IDENTITY);
        p.step(0.01, Vec3::new(0.0, 0.0, -0.2), Quat::IDENTITY);
        let c = p.contacts();
        assert!(c.ground && c.obstacle.is_none(), "{c:?}");
        let d = p.nearest_obstacle(Vec3::new(0.0, 0.0, -2.0), 50.0).unwrap();
        assert!((d - 4.0).abs() < 1e-4, "{d}");
    }
}
