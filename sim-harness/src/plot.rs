//! A top-down picture of an episode: the world as a height map, the goal, the path.
//!
//! North is up, east is right, 4 pixels per metre. Obstacles are shaded by their top
//! height (darker = taller; trees green), obstacles that reach the flight height band are
//! outlined darker; the path is blue, the start a green dot, the goal a red ring of the
//! success radius, and the end marked by outcome (red cross = crash, green ring = success,
//! orange = timeout, purple = out of area).

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::episode::{Outcome, TrajPoint};
use crate::geom::Obstacle;
use crate::world::World;

/// Pixels per metre.
pub const PX_PER_M: f32 = 4.0;
/// Margin around the area (m).
const MARGIN_M: f32 = 6.0;

struct Canvas {
    img: RgbImage,
    half: f32,
}

impl Canvas {
    fn px(&self, n: f32, e: f32) -> (f32, f32) {
        (
            (e + self.half + MARGIN_M) * PX_PER_M,
            (self.half + MARGIN_M - n) * PX_PER_M,
        )
    }

    fn ne(&self, x: u32, y: u32) -> (f32, f32) {
        let e = (x as f32 + 0.5) / PX_PER_M - self.half - MARGIN_M;
        let n = self.half + MARGIN_M - (y as f32 + 0.5) / PX_PER_M;
        (n, e)
    }

    fn put(&mut self, x: i64, y: i64, c: Rgb<u8>) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, c);
        }
    }

    fn dot(&mut self, n: f32, e: f32, r_px: f32, c: Rgb<u8>) {
        let (x, y) = self.px(n, e);
        let r = r_px.ceil() as i64;
        for dy in -r..=r {
            for dx in -r..=r {
                if ((dx * dx + dy * dy) as f32) <= r_px * r_px {
                    self.put(x as i64 + dx, y as i64 + dy, c);
                }
            }
        }
    }

    fn ring(&mut self, n: f32, e: f32, r_m: f32, width_px: f32, c: Rgb<u8>) {
        let (x, y) = self.px(n, e);
        let r = r_m * PX_PER_M;
        let steps = (r * 8.0).max(32.0) as usize;
        for k in 0..steps {
            let a = k as f32 / steps as f32 * std::f32::consts::TAU;
            let (px, py) = (x + r * a.cos(), y + r * a.sin());
            let w = (width_px * 0.5).ceil() as i64;
            for dy in -w..=w {
                for dx in -w..=w {
                    self.put(px as i64 + dx, py as i64 + dy, c);
                }
            }
        }
    }

    fn line(&mut self, a: (f32, f32), b: (f32, f32), width: i64, c: Rgb<u8>) {
        let (pa, pb) = (self.px(a.0, a.1), self.px(b.0, b.1));
        let len = ((pb.0 - pa.0).hypot(pb.1 - pa.1)).ceil().max(1.0) as usize;
        for k in 0..=len {
            let t = k as f32 / len as f32;
            let x = pa.0 + (pb.0 - pa.0) * t;
            let y = pa.1 + (pb.1 - pa.1) * t;
            for dy in -width / 2..=width / 2 {
                for dx in -width / 2..=width / 2 {
                    self.put(x as i64 + dx, y as i64 + dy, c);
                }
            }
        }
    }
}

/// Draw `world` and `traj` into a picture.
pub fn render(world: &World, traj: &[TrajPoint], outcome: Option<Outcome>) -> RgbImage {
    let half = world.half_size();
    let size = ((2.0 * (half + MARGIN_M)) * PX_PER_M).round() as u32;
    let mut cv = Canvas {
        img: RgbImage::from_pixel(size, size, Rgb([236, 228, 206])),
        half,
    };
    // Outside the area: darker.
    for y in 0..size {
        for x in 0..size {
            let (n, e) = cv.ne(x, y);
            if n.abs() > half || e.abs() > half {
                cv.img.put_pixel(x, y, Rgb([205, 198, 180]));
            }
        }
    }
    // Height map of obstacles: keep the tallest top per pixel.
    let mut top = vec![f32::NEG_INFINITY; (size * size) as usize];
    let mut is_tree = vec![false; (size * size) as usize];
    let fh = world.desc().config.flight_height_m;
    let mut blocks = vec![false; (size * size) as usize];
    for (prim, obs) in world.prims().iter().zip(world.obstacles()) {
        let bb = prim.aabb();
        let (x0, y0) = cv.px(bb.max.x, bb.min.y);
        let (x1, y1) = cv.px(bb.min.x, bb.max.y);
        let canopy = matches!(obs, Obstacle::Sphere { center, .. } if world.desc().config.kind == crate::world::WorldKind::Trees && center[2] < -1.0);
        // Does it reach the flight height (within 1 m, the crash distance)?
        let reaches = -bb.max.z <= fh + 1.0 && -bb.min.z >= fh - 1.0;
        for y in (y0.floor().max(0.0) as u32)..(y1.ceil().min(size as f32) as u32) {
            for x in (x0.floor().max(0.0) as u32)..(x1.ceil().min(size as f32) as u32) {
                let (n, e) = cv.ne(x, y);
                if let Some(z) = prim.top_at(n, e) {
                    let i = (y * size + x) as usize;
                    let h = -z;
                    if h > top[i] {
                        top[i] = h;
                        is_tree[i] = canopy || matches!(obs, Obstacle::Cylinder { .. });
                    }
                    blocks[i] |= reaches;
                }
            }
        }
    }
    for y in 0..size {
        for x in 0..size {
            let i = (y * size + x) as usize;
            let h = top[i];
            if h.is_finite() && h > 0.0 {
                let k = (h / 10.0).clamp(0.0, 1.0);
                let c = if is_tree[i] {
                    let g = (190.0 - 110.0 * k) as u8;
                    Rgb([g / 3, g, g / 3])
                } else {
                    let v = (175.0 - 120.0 * k) as u8;
                    Rgb([v, v, v.saturating_add(8)])
                };
                let c = if blocks[i] {
                    Rgb([c.0[0] / 2 + 20, c.0[1] / 2 + 20, c.0[2] / 2 + 20])
                } else {
                    c
                };
                cv.img.put_pixel(x, y, c);
            }
        }
    }
    // Goal circle (faint), goal, start.
    let g = world.goal();
    let s = world.start();
    let r_goal = (g.x - s.x).hypot(g.y - s.y);
    cv.ring(s.x, s.y, r_goal, 1.0, Rgb([200, 170, 170]));
    cv.ring(g.x, g.y, 2.0, 3.0, Rgb([210, 30, 30]));
    cv.dot(s.x, s.y, 5.0, Rgb([20, 160, 40]));
    // Path.
    for w in traj.windows(2) {
        cv.line(
            (w[0].pos[0], w[0].pos[1]),
            (w[1].pos[0], w[1].pos[1]),
            2,
            Rgb([20, 60, 220]),
        );
    }
    if let Some(last) = traj.last() {
        let (n, e) = (last.pos[0], last.pos[1]);
        match outcome {
            Some(Outcome::Crash) => {
                let d = 2.5;
                cv.line((n - d, e - d), (n + d, e + d), 3, Rgb([220, 0, 0]));
                cv.line((n - d, e + d), (n + d, e - d), 3, Rgb([220, 0, 0]));
            }
            Some(Outcome::Success) => cv.ring(n, e, 1.5, 2.0, Rgb([0, 170, 0])),
            Some(Outcome::Timeout) => cv.dot(n, e, 5.0, Rgb([240, 140, 0])),
            Some(Outcome::OutOfArea) => cv.dot(n, e, 5.0, Rgb([150, 40, 170])),
            None => cv.dot(n, e, 4.0, Rgb([20, 60, 220])),
        }
    }
    cv.img
}

/// Height of [`render_view`]'s picture (px).
pub const VIEW_H: u32 = 400;

/// One frame for a viewer (Gymnasium's `rgb_array`): the network's depth input on the
/// left (80 x 100, near = bright, scaled 5x), the top-down view of the world and the path
/// so far on the right (scaled to the same height), side by side: 900 x 400 px.
pub fn render_view(
    depth: &[f32],
    world: &World,
    traj: &[TrajPoint],
    outcome: Option<Outcome>,
) -> RgbImage {
    use xnav_policy::{DEPTH_H, DEPTH_W};
    let k = VIEW_H / DEPTH_H as u32;
    let dw = DEPTH_W as u32 * k;
    let top = image::imageops::resize(
        &render(world, traj, outcome),
        VIEW_H,
        VIEW_H,
        image::imageops::FilterType::Triangle,
    );
    let mut img = RgbImage::new(dw + VIEW_H, VIEW_H);
    for y in 0..VIEW_H {
        for x in 0..dw {
            let i = (y / k) as usize * DEPTH_W + (x / k) as usize;
            let v = (depth.get(i).copied().unwrap_or(0.0).clamp(0.0, 1.0) * 255.0).round() as u8;
            img.put_pixel(x, y, Rgb([v, v, v]));
        }
    }
    image::imageops::replace(&mut img, &top, dw as i64, 0);
    img
}

/// Draw and write a PNG.
pub fn write_png(
    path: &Path,
    world: &World,
    traj: &[TrajPoint],
    outcome: Option<Outcome>,
) -> Result<(), String> {
    render(world, traj, outcome)
        .save(path)
        .map_err(|e| format!("cannot write {}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::WorldConfig;

    #[test]
    fn picture_shows_obstacles_path_and_goal() {
        let w = World::generate(&WorldConfig::default(), 3).unwrap();
        let traj: Vec<TrajPoint> = (0..50)
            .map(|k| TrajPoint {
                t_s: k as f32 * 0.1,
                pos: [k as f32 * 0.5, 0.0, -2.0],
                yaw: 0.0,
            })
            .collect();
        let img = render(&w, &traj, Some(Outcome::Crash));
        assert_eq!(img.width(), 848);
        let count = |c: &dyn Fn(&Rgb<u8>) -> bool| img.pixels().filter(|p| c(p)).count();
        assert!(count(&|p| p.0 == [20, 60, 220]) > 50, "path drawn");
        assert!(count(&|p| p.0 == [210, 30, 30]) > 20, "goal drawn");
        assert!(
            count(&|p| p.0[0] == p.0[1] && p.0[2] >= p.0[0] && p.0[0] < 190) > 10_000,
            "rocks drawn"
        );
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("ep.png");
        write_png(&f, &w, &traj, Some(Outcome::Crash)).unwrap();
        assert!(std::fs::metadata(&f).unwrap().len() > 1000);
        assert!(write_png(Path::new("/nonexistent/dir/x.png"), &w, &traj, None).is_err());

        // The viewer frame: depth on the left (a bright bottom row = near ground), the
        // top-down view on the right.
        let mut depth = vec![0.0f32; xnav_policy::DEPTH_LEN];
        for v in &mut depth[79 * 100..] {
            *v = 1.0;
        }
        let v = render_view(&depth, &w, &traj, None);
        assert_eq!((v.width(), v.height()), (900, 400));
        assert_eq!(v.get_pixel(10, 0).0, [0, 0, 0]);
        assert_eq!(v.get_pixel(10, 399).0, [255, 255, 255]);
        let right = (500..900)
            .flat_map(|x| (0..400).map(move |y| (x, y)))
            .filter(|&(x, y)| v.get_pixel(x, y).0[2] > 150 && v.get_pixel(x, y).0[0] < 100)
            .count();
        assert!(right > 10, "path visible in the top-down half");
    }
}
