//! Analytic obstacle primitives: the world's geometry as plain data, with exact ray and
//! distance queries.
//!
//! Everything is in the local NED frame of the world (x north, y east, z down; the ground
//! top is the plane z = 0, so heights are `-z`). The same primitives are mirrored into
//! rapier colliders ([`crate::sim::physics`]) for collisions; the fast depth camera
//! ([`crate::sim::camera`]) intersects them directly. The ray queries use rapier's "solid"
//! semantics: a ray starting inside a shape hits at t = 0.

use rapier3d::glamx::{Mat3, Quat, Vec3};
use serde::{Deserialize, Serialize};

/// One obstacle as stored in the world description (JSON-friendly: plain arrays).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "shape", rename_all = "snake_case")]
pub enum Obstacle {
    /// A ball: round rocks and tree canopies.
    Sphere {
        /// Centre, NED (m).
        center: [f32; 3],
        /// Radius (m).
        radius: f32,
    },
    /// A vertical cylinder: tree trunks.
    Cylinder {
        /// Axis position north, east (m).
        center_ne: [f32; 2],
        /// Radius (m).
        radius: f32,
        /// z of the top cap (NED, so the smaller z).
        z_top: f32,
        /// z of the bottom cap (NED, the larger z).
        z_bottom: f32,
    },
    /// An oriented box: angular rocks.
    Box {
        /// Centre, NED (m).
        center: [f32; 3],
        /// Half extents along the box's own axes (m).
        half_extents: [f32; 3],
        /// Box-to-world rotation as a unit quaternion `[x, y, z, w]`.
        rotation: [f32; 4],
    },
}

/// An axis-aligned box: bounds, the ground slab, culling.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    /// Minimum corner.
    pub min: Vec3,
    /// Maximum corner.
    pub max: Vec3,
}

impl Aabb {
    /// The box's eight corners, for projecting it into a camera.
    pub fn corners(&self) -> [Vec3; 8] {
        let (a, b) = (self.min, self.max);
        [
            Vec3::new(a.x, a.y, a.z),
            Vec3::new(b.x, a.y, a.z),
            Vec3::new(a.x, b.y, a.z),
            Vec3::new(b.x, b.y, a.z),
            Vec3::new(a.x, a.y, b.z),
            Vec3::new(b.x, a.y, b.z),
            Vec3::new(a.x, b.y, b.z),
            Vec3::new(b.x, b.y, b.z),
        ]
    }

    /// Entry parameter of the ray `o + t d` into the box within `[0, t_max]` (0 if `o` is
    /// inside), as rapier's solid ray cast on a cuboid computes it.
    #[inline]
    pub fn ray(&self, o: Vec3, d: Vec3, t_max: f32) -> Option<f32> {
        let c = (self.min + self.max) * 0.5;
        let h = (self.max - self.min) * 0.5;
        slab(o - c, d, h, t_max)
    }
}

/// Ray against the centred box `[-h, h]` in its own frame (slab method).
#[inline]
pub(crate) fn slab(o: Vec3, d: Vec3, h: Vec3, t_max: f32) -> Option<f32> {
    let mut t0 = 0.0f32;
    let mut t1 = t_max;
    for i in 0..3 {
        let (oi, di, hi) = (o[i], d[i], h[i]);
        if di.abs() < 1e-12 {
            if oi < -hi || oi > hi {
                return None;
            }
        } else {
            let inv = 1.0 / di;
            let a = (-hi - oi) * inv;
            let b = (hi - oi) * inv;
            let (a, b) = if a <= b { (a, b) } else { (b, a) };
            t0 = t0.max(a);
            t1 = t1.min(b);
            if t0 > t1 {
                return None;
            }
        }
    }
    Some(t0)
}

/// An obstacle prepared for queries: glam types, rotation matrices and bounds precomputed.
#[derive(Clone, Copy, Debug)]
pub enum Prim {
    /// Ball.
    Sphere {
        /// Centre.
        c: Vec3,
        /// Radius.
        r: f32,
    },
    /// Vertical cylinder between `z0 < z1`.
    Cylinder {
        /// Axis north.
        cx: f32,
        /// Axis east.
        cy: f32,
        /// Radius.
        r: f32,
        /// Top cap z.
        z0: f32,
        /// Bottom cap z.
        z1: f32,
    },
    /// Oriented box.
    Box {
        /// Centre.
        c: Vec3,
        /// Half extents.
        h: Vec3,
        /// World-to-box rotation (the transpose of box-to-world).
        w2b: Mat3,
    },
}

impl Prim {
    /// Prepare an [`Obstacle`]; `None` if its numbers are not finite or not positive.
    pub fn from_obstacle(o: &Obstacle) -> Option<Prim> {
        let p = match *o {
            Obstacle::Sphere { center, radius } => Prim::Sphere {
                c: Vec3::from_array(center),
                r: radius,
            },
            Obstacle::Cylinder {
                center_ne,
                radius,
                z_top,
                z_bottom,
            } => Prim::Cylinder {
                cx: center_ne[0],
                cy: center_ne[1],
                r: radius,
                z0: z_top,
                z1: z_bottom,
            },
            Obstacle::Box {
                center,
                half_extents,
                rotation,
            } => {
                let q = Quat::from_array(rotation);
                if !q.is_finite() || q.length_squared() < 1e-6 {
                    return None;
                }
                Prim::Box {
                    c: Vec3::from_array(center),
                    h: Vec3::from_array(half_extents),
                    w2b: Mat3::from_quat(q.normalize()).transpose(),
                }
            }
        };
        let ok = match p {
            Prim::Sphere { c, r } => c.is_finite() && r.is_finite() && r > 0.0,
            Prim::Cylinder { cx, cy, r, z0, z1 } => {
                [cx, cy, r, z0, z1].iter().all(|v| v.is_finite()) && r > 0.0 && z1 > z0
            }
            Prim::Box { c, h, w2b } => {
                c.is_finite() && h.is_finite() && h.min_element() > 0.0 && w2b.is_finite()
            }
        };
        ok.then_some(p)
    }

    /// World-space axis-aligned bounds.
    pub fn aabb(&self) -> Aabb {
        match *self {
            Prim::Sphere { c, r } => Aabb {
                min: c - Vec3::splat(r),
                max: c + Vec3::splat(r),
            },
            Prim::Cylinder { cx, cy, r, z0, z1 } => Aabb {
                min: Vec3::new(cx - r, cy - r, z0),
                max: Vec3::new(cx + r, cy + r, z1),
            },
            Prim::Box { c, h, w2b } => {
                // box-to-world = transpose(w2b); |R| h gives the world half extents.
                let b2w = w2b.transpose();
                let e = Vec3::new(
                    b2w.row(0).abs().dot(h),
                    b2w.row(1).abs().dot(h),
                    b2w.row(2).abs().dot(h),
                );
                Aabb {
                    min: c - e,
                    max: c + e,
                }
            }
        }
    }

    /// A bounding sphere (centre, radius), for cheap culling and projection bounds.
    pub fn bounding_sphere(&self) -> (Vec3, f32) {
        match *self {
            Prim::Sphere { c, r } => (c, r),
            Prim::Cylinder { cx, cy, r, z0, z1 } => {
                let hh = 0.5 * (z1 - z0);
                (Vec3::new(cx, cy, 0.5 * (z0 + z1)), (r * r + hh * hh).sqrt())
            }
            Prim::Box { c, h, .. } => (c, h.length()),
        }
    }

    /// First hit of the ray `o + t d` within `[0, t_max]` (0 if `o` is inside); `d` need
    /// not be unit length, `t` is in units of `d`.
    #[inline]
    pub fn ray(&self, o: Vec3, d: Vec3, t_max: f32) -> Option<f32> {
        match *self {
            Prim::Sphere { c, r } => ray_sphere(o - c, d, d.length_squared(), r * r, t_max),
            Prim::Cylinder { cx, cy, r, z0, z1 } => ray_cylinder(o, d, cx, cy, r, z0, z1, t_max),
            Prim::Box { c, h, w2b } => slab(w2b * (o - c), w2b * d, h, t_max),
        }
    }

    /// Euclidean distance from `p` to the primitive's surface, 0 inside.
    pub fn distance(&self, p: Vec3) -> f32 {
        match *self {
            Prim::Sphere { c, r } => ((p - c).length() - r).max(0.0),
            Prim::Cylinder { cx, cy, r, z0, z1 } => {
                let dxy = ((p.x - cx).hypot(p.y - cy) - r).max(0.0);
                let dz = (z0 - p.z).max(p.z - z1).max(0.0);
                dxy.hypot(dz)
            }
            Prim::Box { c, h, w2b } => {
                let q = (w2b * (p - c)).abs() - h;
                q.max(Vec3::ZERO).length()
            }
        }
    }

    /// Whether the vertical line through `(n, e)` meets the primitive, and the top z there:
    /// the top-down picture is a height map of these.
    pub fn top_at(&self, n: f32, e: f32) -> Option<f32> {
        let o = Vec3::new(n, e, -1000.0);
        self.ray(o, Vec3::Z, 2000.0).map(|t| o.z + t)
    }
}

/// Ray against a ball given `oc = o - c`, `a = |d|^2`, `r2 = r^2`.
#[inline]
pub(crate) fn ray_sphere(oc: Vec3, d: Vec3, a: f32, r2: f32, t_max: f32) -> Option<f32> {
    let b = oc.dot(d);
    let c = oc.length_squared() - r2;
    if c > 0.0 && b > 0.0 {
        return None;
    }
    let disc = b * b - a * c;
    if disc < 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / a;
    let t = t.max(0.0);
    (t <= t_max).then_some(t)
}

/// Ray against a vertical cylinder (solid).
#[allow(clippy::too_many_arguments)]
#[inline]
fn ray_cylinder(
    o: Vec3,
    d: Vec3,
    cx: f32,
    cy: f32,
    r: f32,
    z0: f32,
    z1: f32,
    t_max: f32,
) -> Option<f32> {
    let mut t_in = 0.0f32;
    let mut t_out = t_max;
    // caps
    if d.z.abs() < 1e-12 {
        if o.z < z0 || o.z > z1 {
            return None;
        }
    } else {
        let inv = 1.0 / d.z;
        let a = (z0 - o.z) * inv;
        let b = (z1 - o.z) * inv;
        let (a, b) = if a <= b { (a, b) } else { (b, a) };
        t_in = t_in.max(a);
        t_out = t_out.min(b);
        if t_in > t_out {
            return None;
        }
    }
    // side
    let ox = o.x - cx;
    let oy = o.y - cy;
    let a = d.x * d.x + d.y * d.y;
    let c = ox * ox + oy * oy - r * r;
    if a < 1e-12 {
        if c > 0.0 {
            return None;
        }
    } else {
        let b = ox * d.x + oy * d.y;
        let disc = b * b - a * c;
        if disc < 0.0 {
            return None;
        }
        let s = disc.sqrt();
        t_in = t_in.max((-b - s) / a);
        t_out = t_out.min((-b + s) / a);
        if t_in > t_out {
            return None;
        }
    }
    Some(t_in)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn boxed(yaw: f32) -> Prim {
        Prim::from_obstacle(&Obstacle::Box {
            center: [5.0, 0.0, -1.0],
            half_extents: [1.0, 2.0, 1.0],
            rotation: Quat::from_rotation_z(yaw).to_array(),
        })
        .unwrap()
    }

    #[test]
    fn sphere_hit_miss_inside() {
        let s = Prim::Sphere {
            c: Vec3::new(10.0, 0.0, 0.0),
            r: 2.0,
        };
        let t = s.ray(Vec3::ZERO, Vec3::X, 100.0).unwrap();
        assert!((t - 8.0).abs() < 1e-5);
        assert!(s.ray(Vec3::ZERO, -Vec3::X, 100.0).is_none());
        assert!(s.ray(Vec3::ZERO, Vec3::X, 7.9).is_none());
        assert_eq!(s.ray(Vec3::new(10.5, 0.0, 0.0), Vec3::Y, 100.0), Some(0.0));
        // non-unit direction: t in units of d
        let t2 = s.ray(Vec3::ZERO, Vec3::X * 2.0, 100.0).unwrap();
        assert!((t2 - 4.0).abs() < 1e-5);
        assert!((s.distance(Vec3::ZERO) - 8.0).abs() < 1e-5);
    }

    #[test]
    fn cylinder_side_cap_and_distance() {
        let c = Prim::Cylinder {
            cx: 5.0,
            cy: 0.0,
            r: 0.5,
            z0: -4.0,
            z1: 0.0,
        };
        let t = c.ray(Vec3::new(0.0, 0.0, -2.0), Vec3::X, 100.0).unwrap();
        assert!((t - 4.5).abs() < 1e-5);
        // above the top cap: passes over
        assert!(c.ray(Vec3::new(0.0, 0.0, -5.0), Vec3::X, 100.0).is_none());
        // straight down onto the top cap
        let t = c.ray(Vec3::new(5.0, 0.0, -10.0), Vec3::Z, 100.0).unwrap();
        assert!((t - 6.0).abs() < 1e-5);
        assert!((c.distance(Vec3::new(5.0, 0.0, -7.0)) - 3.0).abs() < 1e-5);
        assert!((c.distance(Vec3::new(0.0, 0.0, -2.0)) - 4.5).abs() < 1e-5);
        assert_eq!(c.top_at(5.0, 0.2), Some(-4.0));
        assert_eq!(c.top_at(6.0, 0.0), None);
    }

    #[test]
    fn box_rotated_hit_and_bounds() {
        let b = boxed(0.0);
        let t = b.ray(Vec3::new(0.0, 0.0, -1.0), Vec3::X, 100.0).unwrap();
        assert!((t - 4.0).abs() < 1e-5);
        // rotated 90 deg: the 2 m half extent now faces north
        let b = boxed(std::f32::consts::FRAC_PI_2);
        let t = b.ray(Vec3::new(0.0, 0.0, -1.0), Vec3::X, 100.0).unwrap();
        assert!((t - 3.0).abs() < 1e-4);
        let bb = b.aabb();
        assert!((bb.min.x - 3.0).abs() < 1e-4 && (bb.max.y - 1.0).abs() < 1e-4);
        assert!((b.distance(Vec3::new(0.0, 0.0, -1.0)) - 3.0).abs() < 1e-4);
        assert_eq!(b.distance(Vec3::new(5.0, 0.0, -1.0)), 0.0);
    }

    #[test]
    fn bad_obstacles_are_refused() {
        assert!(Prim::from_obstacle(&Obstacle::Sphere {
            center: [f32::NAN, 0.0, 0.0],
            radius: 1.0
        })
        .is_none());
        assert!(Prim::from_obstacle(&Obstacle::Cylinder {
            center_ne: [0.0, 0.0],
            radius: 1.0,
            z_top: 0.0,
            z_bottom: -1.0
        })
        .is_none());
        assert!(Prim::from_obstacle(&Obstacle::Box {
            center: [0.0; 3],
            half_extents: [1.0; 3],
            rotation: [0.0; 4]
        })
        .is_none());
    }
}
