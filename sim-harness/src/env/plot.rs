//! A top-down picture of an episode, drawn with plotters: the world as a height map under
//! metre axes (east right, north up), a 10 m scale bar, and a legend of what is drawn.
//!
//! Obstacles are shaded by their top height (darker = taller; trees green), those that
//! reach the flight height band darker still; the path is blue, the start a green dot,
//! the goal a red ring of the success radius, and the end marked by outcome (red cross =
//! crash point, green ring = success, orange = timeout, purple = out of area).

use std::path::Path;
use std::sync::OnceLock;

use image::{Rgb, RgbImage};
use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::env::{Outcome, TrajPoint};
use crate::sim::geom::Obstacle;
use crate::sim::world::World;

/// Pixels per metre of the map.
pub const PX_PER_M: f32 = 4.0;
/// Margin around the area (m).
const MARGIN_M: f32 = 6.0;

/// Blue of the path.
pub const PATH: RGBColor = RGBColor(20, 60, 220);
/// Red of the goal ring.
pub const GOAL: RGBColor = RGBColor(210, 30, 30);
/// Green of the start dot.
pub const START: RGBColor = RGBColor(20, 160, 40);
/// Red of the crash point.
pub const CRASH: RGBColor = RGBColor(220, 0, 0);
/// Grey of a rock in the legend.
const ROCK: RGBColor = RGBColor(115, 115, 123);

/// Space for the axes around the map (px): left (north labels), bottom (east labels), top
/// (title), right.
const AXES_PX: (u32, u32, u32, u32) = (64, 48, 30, 16);

/// DejaVu Sans, the font of the xnav tool's figures, bundled: text on any machine.
static FONT: &[u8] = include_bytes!("../../../firmware/xnav/assets/fonts/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";

fn init_font() -> Result<(), String> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE
        .get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    ok.then_some(())
        .ok_or_else(|| "the bundled font could not be loaded".to_string())
}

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
}

/// The map under the chart: the area and its margin at [`PX_PER_M`], north up, obstacles
/// shaded by their top height (trees green), those reaching the flight height darker.
fn height_map(world: &World) -> RgbImage {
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
        let canopy = matches!(obs, Obstacle::Sphere { center, .. } if world.desc().config.kind == crate::sim::world::WorldKind::Trees && center[2] < -1.0);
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
    cv.img
}

/// A circle of `r` metres around (n, e) as chart points (east, north).
fn circle(n: f32, e: f32, r: f32) -> Vec<(f32, f32)> {
    (0..=64)
        .map(|k| {
            let a = k as f32 / 64.0 * std::f32::consts::TAU;
            (e + r * a.cos(), n + r * a.sin())
        })
        .collect()
}

/// Draw `world` and `traj` into a picture.
pub fn render(world: &World, traj: &[TrajPoint], outcome: Option<Outcome>) -> RgbImage {
    let map = height_map(world);
    let (l, b, t, r) = AXES_PX;
    let (w, h) = (map.width() + l + r, map.height() + b + t);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    if let Err(e) = draw_chart(&mut buf, (w, h), &map, world, traj, outcome) {
        // Text or layout failed: the map alone, so a picture is never lost.
        eprintln!("[plot] axes not drawn: {e}");
        return map;
    }
    RgbImage::from_raw(w, h, buf).unwrap_or(map)
}

fn draw_chart(
    buf: &mut [u8],
    size: (u32, u32),
    map: &RgbImage,
    world: &World,
    traj: &[TrajPoint],
    outcome: Option<Outcome>,
) -> Result<(), String> {
    init_font()?;
    let err = |e: &dyn std::fmt::Display| e.to_string();
    let root = BitMapBackend::with_buffer(buf, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let lim = world.half_size() + MARGIN_M;
    let (l, b, t, r) = AXES_PX;
    let title = match outcome {
        Some(o) => format!(
            "{} world, seed {}: {}",
            world.desc().config.kind.as_str(),
            world.desc().seed,
            o.as_str()
        ),
        None => format!(
            "{} world, seed {}",
            world.desc().config.kind.as_str(),
            world.desc().seed
        ),
    };
    // The title in the top margin (not a plotters caption, which would take height from
    // the map and make its metres non-square).
    root.draw_text(
        &title,
        &(FAMILY, 16).into_font().color(&BLACK),
        (l as i32, 7),
    )
    .map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .margin_top(t)
        .margin_right(r)
        .x_label_area_size(b)
        .y_label_area_size(l)
        .build_cartesian_2d(-lim..lim, -lim..lim)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("east (m)")
        .y_desc("north (m)")
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| format!("{v:.0}"))
        .label_style((FAMILY, 13))
        .axis_desc_style((FAMILY, 14))
        .draw()
        .map_err(|e| err(&e))?;
    // The map fills the plotting area exactly (the area is the map's size by construction).
    let (pw, ph) = chart.plotting_area().dim_in_pixel();
    let map = if (pw, ph) == map.dimensions() {
        map.clone()
    } else {
        image::imageops::resize(map, pw, ph, image::imageops::FilterType::Nearest)
    };
    chart
        .draw_series(std::iter::once(
            BitMapElement::with_owned_buffer((-lim, lim), (pw, ph), map.into_raw())
                .ok_or("map buffer size")?,
        ))
        .map_err(|e| err(&e))?;
    // Obstacles: a legend entry for the shading.
    chart
        .draw_series(std::iter::empty::<Rectangle<(f32, f32)>>())
        .map_err(|e| err(&e))?
        .label("obstacles (darker = taller)")
        .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], ROCK.filled()));
    let g = world.goal();
    let s = world.start();
    let r_goal = (g.x - s.x).hypot(g.y - s.y);
    chart
        .draw_series(std::iter::once(PathElement::new(
            circle(s.x, s.y, r_goal),
            RGBColor(200, 170, 170),
        )))
        .map_err(|e| err(&e))?;
    chart
        .draw_series(LineSeries::new(
            traj.iter().map(|p| (p.pos[1], p.pos[0])),
            PATH.stroke_width(2),
        ))
        .map_err(|e| err(&e))?
        .label("path")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 14, y)], PATH.stroke_width(2)));
    chart
        .draw_series(std::iter::once(PathElement::new(
            circle(g.x, g.y, 2.0),
            GOAL.stroke_width(3),
        )))
        .map_err(|e| err(&e))?
        .label("goal (2 m)")
        .legend(|(x, y)| Circle::new((x + 7, y), 5, GOAL.stroke_width(2)));
    chart
        .draw_series(std::iter::once(Circle::new((s.y, s.x), 5, START.filled())))
        .map_err(|e| err(&e))?
        .label("start")
        .legend(|(x, y)| Circle::new((x + 7, y), 5, START.filled()));
    if let Some(last) = traj.last() {
        let (n, e) = (last.pos[0], last.pos[1]);
        let end = match outcome {
            Some(Outcome::Crash) => Some(("crash point", CRASH)),
            Some(Outcome::Success) => Some(("end: success", RGBColor(0, 170, 0))),
            Some(Outcome::Timeout) => Some(("end: timeout", RGBColor(240, 140, 0))),
            Some(Outcome::OutOfArea) => Some(("end: out of area", RGBColor(150, 40, 170))),
            None => None,
        };
        match (end, outcome) {
            (Some((what, c)), Some(Outcome::Crash)) => {
                chart
                    .draw_series(std::iter::once(Cross::new((e, n), 7, c.stroke_width(3))))
                    .map_err(|e| err(&e))?
                    .label(what)
                    .legend(move |(x, y)| Cross::new((x + 7, y), 5, c.stroke_width(2)));
            }
            (Some((what, c)), _) => {
                chart
                    .draw_series(std::iter::once(Circle::new((e, n), 6, c.stroke_width(3))))
                    .map_err(|e| err(&e))?
                    .label(what)
                    .legend(move |(x, y)| Circle::new((x + 7, y), 5, c.stroke_width(2)));
            }
            (None, _) => {}
        }
    }
    // A 10 m scale bar, bottom left inside the map.
    let (x0, y0) = (-lim + 4.0, -lim + 3.0);
    chart
        .draw_series([
            PathElement::new(vec![(x0, y0), (x0 + 10.0, y0)], BLACK.stroke_width(3)),
            PathElement::new(vec![(x0, y0 - 0.8), (x0, y0 + 0.8)], BLACK.stroke_width(2)),
            PathElement::new(
                vec![(x0 + 10.0, y0 - 0.8), (x0 + 10.0, y0 + 0.8)],
                BLACK.stroke_width(2),
            ),
        ])
        .map_err(|e| err(&e))?;
    chart
        .draw_series(std::iter::once(Text::new(
            "10 m",
            (x0 + 2.5, y0 + 4.5),
            (FAMILY, 13).into_font().color(&BLACK),
        )))
        .map_err(|e| err(&e))?;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FAMILY, 13))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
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
    use crate::sim::world::WorldConfig;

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
        // The 212 m map at 4 px/m plus the axes: 1 px is 0.25 m both ways.
        let (l, b, t, r) = AXES_PX;
        assert_eq!((img.width(), img.height()), (848 + l + r, 848 + t + b));
        let count = |c: &dyn Fn(&Rgb<u8>) -> bool| img.pixels().filter(|p| c(p)).count();
        let path = [PATH.0, PATH.1, PATH.2];
        assert!(count(&|p| p.0 == path) > 50, "path drawn");
        assert!(
            count(&|p| p.0 == [GOAL.0, GOAL.1, GOAL.2]) > 20,
            "goal drawn"
        );
        assert!(
            count(&|p| p.0 == [CRASH.0, CRASH.1, CRASH.2]) > 10,
            "crash point drawn"
        );
        assert!(
            count(&|p| p.0[0] == p.0[1] && p.0[2] >= p.0[0] && p.0[0] < 190) > 10_000,
            "rocks drawn"
        );
        // Axis labels and tick numbers left of and below the map; the legend box (white
        // behind text) in the map's upper right.
        let dark = |x0: u32, x1: u32, y0: u32, y1: u32| {
            (x0..x1)
                .flat_map(|x| (y0..y1).map(move |y| (x, y)))
                .filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|&c| c < 90))
                .count()
        };
        assert!(dark(0, l - 2, t, t + 848) > 200, "north axis labelled");
        assert!(
            dark(l, l + 848, t + 852, t + 848 + b) > 200,
            "east axis labelled"
        );
        assert!(
            dark(l + 848 - 260, l + 848, t, t + 160) > 100,
            "legend text"
        );
        // The path's pixels are where its metres say: (north 10 m, east 0) is 10 m above
        // the map's centre.
        let (cx, cy) = (l + 424, t + 424);
        let near = |x: u32, y: u32| {
            (x - 2..=x + 2).any(|x| (y - 2..=y + 2).any(|y| img.get_pixel(x, y).0 == path))
        };
        assert!(near(cx, cy - 40), "the path at north 10 m");
        assert!(!near(cx + 40, cy - 40), "and not 10 m east of it");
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
