//! The ray-cast depth camera: a pinhole RealSense D435 stand-in mounted on the body.
//!
//! Output is what the real camera gives the daemon: a z16 frame (depth along the optical
//! axis in millimetres, 0 = no return, valid 0.2..10 m) and, through the firmware's own
//! [`xnav_policy::preprocess::depth_to_input`], the network's 80x100 input.
//!
//! Speed: rapier's `cast_ray` does ~2 M rays/s per core, 250 frames/s at 100x80. The world
//! is static and made of analytic primitives, so [`DepthCamera::render`] instead gathers the
//! obstacles within range from the world's grid, bounds each one's projection in the image
//! (exactly, from its box corners and its bounding sphere), and intersects only the pixels
//! inside that rectangle, analytically; the ground is one slab test per pixel. Ray
//! directions are precomputed per column and row. [`DepthCamera::render_rapier`] casts
//! every pixel through rapier's query pipeline instead: the tests hold the two together.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Mat3, Quat, Vec3};
use serde::{Deserialize, Serialize};
use xnav_policy::preprocess::{depth_to_input, DepthFrame, PreprocessError};
use xnav_policy::DepthImage;

use crate::sim::geom::{ray_sphere, slab, Prim};
use crate::sim::physics::Physics;
use crate::sim::vehicle::VehicleState;
use crate::sim::world::World;

/// Depth noise of a real stereo camera. Off by default (training observations are clean
/// unless asked); deterministic per seed when on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NoiseConfig {
    /// Apply the noise at all.
    pub enabled: bool,
    /// Depth noise standard deviation per metre squared: sigma = k z^2 (m). The D435's
    /// stereo geometry (50 mm baseline, 0.08 px subpixel) gives about 0.0036 at 848 px width.
    pub sigma_per_m2: f32,
    /// Probability that a valid pixel reads 0 (no return).
    pub dropout: f32,
    /// Probability that a pixel on a depth edge reads 0 (stereo occlusion holes).
    pub edge_hole: f32,
    /// Depth jump to the left neighbour that makes a pixel an edge (m).
    pub edge_jump_m: f32,
}

impl Default for NoiseConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            sigma_per_m2: 0.0036,
            dropout: 0.01,
            edge_hole: 0.5,
            edge_jump_m: 0.3,
        }
    }
}

/// Camera intrinsics, range and mount. Defaults: D435 field of view and range at the
/// training resolution 100 x 80 (W x H).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// Columns (100 for training; 212, 424 or 848 for HIL).
    pub width: usize,
    /// Rows (80 for training; 120, 240 or 480 for HIL).
    pub height: usize,
    /// Horizontal field of view (deg; D435 ~87).
    pub hfov_deg: f32,
    /// Vertical field of view (deg; D435 ~58).
    pub vfov_deg: f32,
    /// Nearest valid depth (m); nearer reads 0, as on the D435.
    pub min_m: f32,
    /// Farthest valid depth (m); farther reads 0.
    pub max_m: f32,
    /// Metres per z16 unit (D435: 0.001).
    pub depth_scale_m: f32,
    /// Frame rate for streaming (Hz); lockstep rendering ignores it.
    pub rate_hz: f32,
    /// Camera position ahead of the body centre along body x (m).
    pub mount_forward_m: f32,
    /// Camera position below the body centre along body z (m).
    pub mount_down_m: f32,
    /// Camera tilt, up positive (deg).
    pub mount_pitch_deg: f32,
    /// Noise model.
    pub noise: NoiseConfig,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            width: 100,
            height: 80,
            hfov_deg: 87.0,
            vfov_deg: 58.0,
            min_m: 0.2,
            max_m: 10.0,
            depth_scale_m: 0.001,
            rate_hz: 30.0,
            mount_forward_m: 0.1,
            mount_down_m: 0.0,
            mount_pitch_deg: 0.0,
            noise: NoiseConfig::default(),
        }
    }
}

impl CameraConfig {
    /// The D435 at `width x height` (W x H), other settings default.
    pub fn d435(width: usize, height: usize) -> CameraConfig {
        CameraConfig {
            width,
            height,
            ..Default::default()
        }
    }

    /// Refuse settings no camera has, with a message saying which.
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=4096).contains(&self.width) || !(1..=4096).contains(&self.height) {
            return Err(format!(
                "camera: size {}x{} must be 1..4096 each",
                self.width, self.height
            ));
        }
        for (n, v, lo, hi) in [
            ("hfov_deg", self.hfov_deg, 1.0, 170.0),
            ("vfov_deg", self.vfov_deg, 1.0, 170.0),
            ("min_m", self.min_m, 0.0, 1000.0),
            ("max_m", self.max_m, 0.01, 1000.0),
            ("depth_scale_m", self.depth_scale_m, 1e-6, 1.0),
            ("rate_hz", self.rate_hz, 0.1, 1000.0),
            ("mount_forward_m", self.mount_forward_m, -10.0, 10.0),
            ("mount_down_m", self.mount_down_m, -10.0, 10.0),
            ("mount_pitch_deg", self.mount_pitch_deg, -90.0, 90.0),
            ("noise.sigma_per_m2", self.noise.sigma_per_m2, 0.0, 1.0),
            ("noise.dropout", self.noise.dropout, 0.0, 1.0),
            ("noise.edge_hole", self.noise.edge_hole, 0.0, 1.0),
            ("noise.edge_jump_m", self.noise.edge_jump_m, 0.0, 1000.0),
        ] {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(format!("camera: {n} must be {lo}..{hi}, got {v}"));
            }
        }
        if self.min_m >= self.max_m {
            return Err(format!(
                "camera: min_m {} must be below max_m {}",
                self.min_m, self.max_m
            ));
        }
        if self.max_m / self.depth_scale_m > u16::MAX as f32 {
            return Err(format!(
                "camera: max_m {} does not fit z16 at {} m/unit",
                self.max_m, self.depth_scale_m
            ));
        }
        Ok(())
    }

    /// Body-to-camera mount rotation: optical x right = body y, optical y down = body z,
    /// optical z forward = body x, then tilted up by `mount_pitch_deg` about body y.
    pub fn mount_rotation(&self) -> Mat3 {
        let base = Mat3::from_cols(Vec3::Y, Vec3::Z, Vec3::X);
        Mat3::from_rotation_y(self.mount_pitch_deg.to_radians()) * base
    }

    /// Where the camera is and how it looks, for a body pose.
    pub fn pose_of(&self, pos: Vec3, attitude: Quat) -> CameraPose {
        let rb = Mat3::from_quat(attitude);
        CameraPose {
            position: pos + rb * Vec3::new(self.mount_forward_m, 0.0, self.mount_down_m),
            rotation: rb * self.mount_rotation(),
        }
    }

    /// Camera pose for a vehicle state.
    pub fn pose_for(&self, s: &VehicleState) -> CameraPose {
        self.pose_of(s.pos, s.attitude)
    }
}

/// Camera position (NED) and camera-to-world rotation (columns: optical x, y, z in NED).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraPose {
    /// Optical centre, NED (m).
    pub position: Vec3,
    /// Camera-to-world rotation.
    pub rotation: Mat3,
}

/// A depth camera with its buffers, allocated once in [`DepthCamera::new`].
pub struct DepthCamera {
    cfg: CameraConfig,
    fx: f32,
    fy: f32,
    /// Normalised x of each column's ray (optical z = 1).
    xs: Vec<f32>,
    /// Normalised y of each row's ray.
    ys: Vec<f32>,
    /// `|d|^2` of each pixel's ray (rotation-invariant).
    len2: Vec<f32>,
    col: Vec<Vec3>,
    row: Vec<Vec3>,
    /// Depth along the optical axis per pixel (m; infinity = nothing within range).
    depth: Vec<f32>,
    frame: Vec<u16>,
    stamp: Vec<u32>,
    stamp_gen: u32,
    cands: Vec<u32>,
    rng: ChaCha8Rng,
    reach: f32,
}

impl DepthCamera {
    /// A camera for `cfg`; all buffers sized here.
    pub fn new(cfg: CameraConfig) -> Result<DepthCamera, String> {
        cfg.validate()?;
        let (w, h) = (cfg.width, cfg.height);
        let tx = (0.5 * cfg.hfov_deg.to_radians()).tan();
        let ty = (0.5 * cfg.vfov_deg.to_radians()).tan();
        let fx = 0.5 * w as f32 / tx;
        let fy = 0.5 * h as f32 / ty;
        let xs: Vec<f32> = (0..w)
            .map(|u| (u as f32 + 0.5 - 0.5 * w as f32) / fx)
            .collect();
        let ys: Vec<f32> = (0..h)
            .map(|v| (v as f32 + 0.5 - 0.5 * h as f32) / fy)
            .collect();
        let mut len2 = Vec::with_capacity(w * h);
        for &y in &ys {
            for &x in &xs {
                len2.push(x * x + y * y + 1.0);
            }
        }
        let reach = cfg.max_m * (1.0 + tx * tx + ty * ty).sqrt();
        Ok(DepthCamera {
            fx,
            fy,
            xs,
            ys,
            len2,
            col: vec![Vec3::ZERO; w],
            row: vec![Vec3::ZERO; h],
            depth: vec![f32::INFINITY; w * h],
            frame: vec![0; w * h],
            stamp: Vec::new(),
            stamp_gen: 0,
            cands: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(0),
            reach,
            cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &CameraConfig {
        &self.cfg
    }

    /// Re-seed the noise generator (per episode, for reproducible noisy runs).
    pub fn seed_noise(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_CA3E_u64);
    }

    /// The last frame, z16 row-major.
    pub fn frame(&self) -> &[u16] {
        &self.frame
    }

    /// The last frame's clean depth along the optical axis (m), infinity where nothing is
    /// within `max_m`: before quantisation, range gating and noise.
    pub fn depth_m(&self) -> &[f32] {
        &self.depth
    }

    /// The last frame as the preprocessing borrows it.
    pub fn depth_frame(&self) -> DepthFrame<'_> {
        DepthFrame {
            width: self.cfg.width,
            height: self.cfg.height,
            data: &self.frame,
            depth_scale_m: self.cfg.depth_scale_m,
        }
    }

    /// The network input of the last frame, made by the firmware's own preprocessing;
    /// returns the nearest valid depth (m).
    pub fn network_input(
        &self,
        depth_max_m: f32,
        out: &mut DepthImage,
    ) -> Result<f32, PreprocessError> {
        depth_to_input(&self.depth_frame(), depth_max_m, out)
    }

    /// Render `world` from `pose` with the fast analytic caster; returns the z16 frame.
    pub fn render(&mut self, world: &World, pose: &CameraPose) -> &[u16] {
        self.render_depth(world, pose);
        self.finish();
        &self.frame
    }

    /// Render by casting every pixel through rapier's query pipeline (slow; the reference).
    pub fn render_rapier(&mut self, physics: &Physics, pose: &CameraPose) -> &[u16] {
        let (w, h) = (self.cfg.width, self.cfg.height);
        let r = pose.rotation;
        if !pose_ok(pose) {
            self.depth.fill(f32::INFINITY);
        } else {
            for v in 0..h {
                for u in 0..w {
                    let d = r * Vec3::new(self.xs[u], self.ys[v], 1.0);
                    self.depth[v * w + u] = physics
                        .cast_ray(pose.position, d, self.cfg.max_m)
                        .unwrap_or(f32::INFINITY);
                }
            }
        }
        self.finish();
        &self.frame
    }

    fn render_depth(&mut self, world: &World, pose: &CameraPose) {
        let (w, h) = (self.cfg.width, self.cfg.height);
        if !pose_ok(pose) {
            self.depth.fill(f32::INFINITY);
            return;
        }
        let o = pose.position;
        let r = pose.rotation;
        let (c0, c1, c2) = (r.x_axis, r.y_axis, r.z_axis);
        for (u, c) in self.col.iter_mut().enumerate() {
            *c = c0 * self.xs[u];
        }
        for (v, rw) in self.row.iter_mut().enumerate() {
            *rw = c1 * self.ys[v] + c2;
        }
        let t_lim = self.cfg.max_m;
        // The ground: one slab test per pixel, a plane division in the common case
        // (camera above the slab's top, inside its square).
        let g = *world.ground();
        let above =
            o.z < g.min.z && o.x > g.min.x && o.x < g.max.x && o.y > g.min.y && o.y < g.max.y;
        for v in 0..h {
            let rw = self.row[v];
            let line = &mut self.depth[v * w..(v + 1) * w];
            for (u, px) in line.iter_mut().enumerate() {
                let d = self.col[u] + rw;
                *px = if above {
                    if d.z > 0.0 {
                        let t = (g.min.z - o.z) / d.z;
                        let x = o.x + t * d.x;
                        let y = o.y + t * d.y;
                        if t <= t_lim
                            && x >= g.min.x
                            && x <= g.max.x
                            && y >= g.min.y
                            && y <= g.max.y
                        {
                            t
                        } else {
                            f32::INFINITY
                        }
                    } else {
                        f32::INFINITY
                    }
                } else {
                    g.ray(o, d, t_lim).unwrap_or(f32::INFINITY)
                };
            }
        }
        // Obstacles near enough to be seen.
        let reach = self.reach;
        let n = world.prims().len();
        if self.stamp.len() != n {
            self.stamp = vec![0; n];
            self.stamp_gen = 0;
        }
        self.stamp_gen = self.stamp_gen.wrapping_add(1);
        if self.stamp_gen == 0 {
            self.stamp.fill(0);
            self.stamp_gen = 1;
        }
        let gen = self.stamp_gen;
        self.cands.clear();
        {
            let stamp = &mut self.stamp;
            let cands = &mut self.cands;
            world.for_each_near(o.x - reach, o.x + reach, o.y - reach, o.y + reach, |i| {
                let s = &mut stamp[i as usize];
                if *s != gen {
                    *s = gen;
                    cands.push(i);
                }
            });
        }
        // Deterministic order regardless of grid layout: by index.
        self.cands.sort_unstable();
        let rt = r.transpose();
        for k in 0..self.cands.len() {
            let prim = world.prims()[self.cands[k] as usize];
            let (bc, br) = prim.bounding_sphere();
            if (bc - o).length() - br > reach {
                continue;
            }
            let Some((u0, u1, v0, v1)) = self.pixel_rect(&prim, o, &rt) else {
                continue;
            };
            self.intersect(&prim, o, &r, u0, u1, v0, v1);
        }
    }

    /// Conservative pixel rectangle (inclusive) that can see `prim`, or `None`.
    fn pixel_rect(&self, prim: &Prim, o: Vec3, rt: &Mat3) -> Option<(usize, usize, usize, usize)> {
        let (w, h) = (self.cfg.width, self.cfg.height);
        const EPS: f32 = 1e-4;
        let mut rect: Option<[f32; 4]> = None; // xmin xmax ymin ymax in normalised coords
        let mut all = false;
        // Box corners: exact hull of the projection when the box is wholly in front.
        let bb = prim.aabb();
        let mut zmin = f32::INFINITY;
        let mut zmax = f32::NEG_INFINITY;
        let mut corner_rect = [
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
        ];
        for c in bb.corners() {
            let p = *rt * (c - o);
            zmin = zmin.min(p.z);
            zmax = zmax.max(p.z);
            if p.z > EPS {
                let (x, y) = (p.x / p.z, p.y / p.z);
                corner_rect = [
                    corner_rect[0].min(x),
                    corner_rect[1].max(x),
                    corner_rect[2].min(y),
                    corner_rect[3].max(y),
                ];
            }
        }
        if zmax <= 0.0 || zmin > self.cfg.max_m {
            return None; // behind the camera, or wholly beyond range
        }
        if zmin > EPS {
            rect = Some(corner_rect);
        }
        // Bounding sphere: exact tangent bounds when the sphere is wholly in front.
        let (bc, br) = prim.bounding_sphere();
        let s = *rt * (bc - o);
        if s.z - br > EPS {
            let b = |sx: f32| -> (f32, f32) {
                let den = s.z * s.z - br * br;
                let root = br * (sx * sx + den).max(0.0).sqrt();
                ((sx * s.z - root) / den, (sx * s.z + root) / den)
            };
            let (x0, x1) = b(s.x);
            let (y0, y1) = b(s.y);
            rect = Some(match rect {
                Some(r) => [r[0].max(x0), r[1].min(x1), r[2].max(y0), r[3].min(y1)],
                None => [x0, x1, y0, y1],
            });
        } else if s.z + br < 0.0 {
            return None;
        } else if rect.is_none() {
            all = true;
        }
        if all {
            return Some((0, w - 1, 0, h - 1));
        }
        let [x0, x1, y0, y1] = rect?;
        // Pixel centres inside [x0, x1]: x = (u + 0.5 - w/2)/fx; one pixel of margin.
        let lo = |x: f32, f: f32, n: usize| -> isize {
            ((x * f + 0.5 * n as f32 - 0.5).ceil() as isize) - 1
        };
        let hi = |x: f32, f: f32, n: usize| -> isize {
            ((x * f + 0.5 * n as f32 - 0.5).floor() as isize) + 1
        };
        let u0 = lo(x0, self.fx, w).max(0);
        let u1 = hi(x1, self.fx, w).min(w as isize - 1);
        let v0 = lo(y0, self.fy, h).max(0);
        let v1 = hi(y1, self.fy, h).min(h as isize - 1);
        if u0 > u1 || v0 > v1 {
            return None;
        }
        Some((u0 as usize, u1 as usize, v0 as usize, v1 as usize))
    }

    #[allow(clippy::too_many_arguments)]
    fn intersect(
        &mut self,
        prim: &Prim,
        o: Vec3,
        r: &Mat3,
        u0: usize,
        u1: usize,
        v0: usize,
        v1: usize,
    ) {
        let w = self.cfg.width;
        match *prim {
            Prim::Sphere { c, r: rad } => {
                let oc = o - c;
                let r2 = rad * rad;
                for v in v0..=v1 {
                    let rw = self.row[v];
                    for u in u0..=u1 {
                        let i = v * w + u;
                        let d = self.col[u] + rw;
                        let t_max = self.depth[i].min(self.cfg.max_m);
                        if let Some(t) = ray_sphere(oc, d, self.len2[i], r2, t_max) {
                            if t < self.depth[i] {
                                self.depth[i] = t;
                            }
                        }
                    }
                }
            }
            Prim::Box { c, h: he, w2b } => {
                // Ray directions in the box frame: d_box = x m0 + y m1 + m2.
                let m = w2b * *r;
                let ol = w2b * (o - c);
                for v in v0..=v1 {
                    let rwb = m.y_axis * self.ys[v] + m.z_axis;
                    for u in u0..=u1 {
                        let i = v * w + u;
                        let dl = m.x_axis * self.xs[u] + rwb;
                        let t_max = self.depth[i].min(self.cfg.max_m);
                        if let Some(t) = slab(ol, dl, he, t_max) {
                            if t < self.depth[i] {
                                self.depth[i] = t;
                            }
                        }
                    }
                }
            }
            Prim::Cylinder { .. } => {
                for v in v0..=v1 {
                    let rw = self.row[v];
                    for u in u0..=u1 {
                        let i = v * w + u;
                        let d = self.col[u] + rw;
                        let t_max = self.depth[i].min(self.cfg.max_m);
                        if let Some(t) = prim.ray(o, d, t_max) {
                            if t < self.depth[i] {
                                self.depth[i] = t;
                            }
                        }
                    }
                }
            }
        }
    }

    /// Depth buffer to z16 (range gate, quantisation), then noise if enabled.
    fn finish(&mut self) {
        let scale = self.cfg.depth_scale_m;
        let (lo, hi) = (self.cfg.min_m, self.cfg.max_m);
        for (f, &z) in self.frame.iter_mut().zip(&self.depth) {
            *f = if z >= lo && z <= hi {
                (z / scale).round() as u16
            } else {
                0
            };
        }
        if self.cfg.noise.enabled {
            self.apply_noise();
        }
    }

    fn apply_noise(&mut self) {
        let n = self.cfg.noise.clone();
        let (w, scale) = (self.cfg.width, self.cfg.depth_scale_m);
        let (lo, hi) = (self.cfg.min_m, self.cfg.max_m);
        for i in 0..self.frame.len() {
            // Same number of draws per pixel whatever happens: reproducible streams.
            let u1: f32 = self.rng.gen();
            let u2: f32 = self.rng.gen();
            let drop: f32 = self.rng.gen();
            let edge: f32 = self.rng.gen();
            if self.frame[i] == 0 {
                continue;
            }
            let z = self.depth[i];
            let is_edge = i % w != 0 && {
                let zl = self.depth[i - 1];
                !zl.is_finite() || (zl - z).abs() > n.edge_jump_m
            };
            if drop < n.dropout || (is_edge && edge < n.edge_hole) {
                self.frame[i] = 0;
                continue;
            }
            // Box-Muller normal.
            let g = (-2.0 * (1.0 - u1).ln()).sqrt() * (std::f32::consts::TAU * u2).cos();
            let zn = z + n.sigma_per_m2 * z * z * g;
            self.frame[i] = if zn >= lo && zn <= hi {
                (zn / scale).round() as u16
            } else {
                0
            };
        }
    }
}

fn pose_ok(p: &CameraPose) -> bool {
    p.position.is_finite() && p.rotation.is_finite()
}

/// The DeepSHAP reference depth: what the camera sees over empty ground at `height_m`,
/// level, in network units (near = 1), through the firmware's preprocessing.
pub fn reference_depth(
    cfg: &CameraConfig,
    height_m: f32,
    depth_max_m: f32,
) -> Result<Box<DepthImage>, String> {
    let world = World::generate(
        &crate::sim::world::WorldConfig {
            kind: crate::sim::world::WorldKind::Empty,
            flight_height_m: height_m,
            ..Default::default()
        },
        0,
    )?;
    let mut cam = DepthCamera::new(CameraConfig {
        noise: NoiseConfig::default(),
        ..cfg.clone()
    })?;
    let pose = cfg.pose_of(Vec3::new(0.0, 0.0, -height_m), Quat::IDENTITY);
    cam.render(&world, &pose);
    let mut out = Box::new([0.0f32; xnav_policy::DEPTH_LEN]);
    cam.network_input(depth_max_m, &mut out)
        .map_err(|e| format!("preprocess refused the reference frame: {e:?}"))?;
    Ok(out)
}

#[cfg(test)]
mod tests;
