//! The flown path seen from above, each segment coloured by the dominant reason of the
//! command at that tick, over the obstacles of the world when the log came from the
//! harness (`LogMeta.world`, sim-harness's `WorldDesc` as JSON).

use std::path::Path;

use anyhow::Result;
use plotters::prelude::*;
use serde_json::Value;
use xnav_policy::{CNN_FEATURES, HEAD_INPUT_NAMES, STATE_LEN};
use xnav_proto::record::TickRecord;

use super::draw::{de, font};

/// Reason categories: the depth image (all 8 CNN features together), then each state feature.
pub const REASONS: usize = 1 + STATE_LEN;

/// Name of a reason category.
pub fn reason_name(r: usize) -> String {
    if r == 0 {
        "depth image (CNN features)".into()
    } else {
        format!("state {}", HEAD_INPUT_NAMES[CNN_FEATURES + r - 1])
    }
}

/// Category colours (matplotlib's tab10).
const COLORS: [RGBColor; REASONS] = [
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(148, 103, 189),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(140, 86, 75),
    RGBColor(23, 190, 207),
];

/// The dominant reason of a tick: the category with the largest |SHAP| summed over the
/// three actions (the CNN features pooled, as the sentence speaks of "the depth image").
pub fn dominant_reason(t: &TickRecord) -> usize {
    let mut score = [0.0f32; REASONS];
    for row in &t.head_shap {
        for (i, v) in row.iter().enumerate() {
            if v.is_finite() {
                let r = if i < CNN_FEATURES {
                    0
                } else {
                    i - CNN_FEATURES + 1
                };
                score[r] += v.abs();
            }
        }
    }
    (0..REASONS)
        .max_by(|&a, &b| score[a].total_cmp(&score[b]))
        .unwrap_or(0)
}

/// A footprint of an obstacle on the ground plane: `(north, east)` polygon or circle.
enum Footprint {
    Circle { n: f64, e: f64, r: f64 },
    Polygon(Vec<(f64, f64)>),
}

fn arr(v: &Value, key: &str) -> Option<Vec<f64>> {
    v.get(key)?
        .as_array()?
        .iter()
        .map(|x| x.as_f64())
        .collect::<Option<Vec<f64>>>()
}

/// Rotate `p` by the unit quaternion `q = [x, y, z, w]`.
fn rotate(q: &[f64], p: [f64; 3]) -> [f64; 3] {
    let (x, y, z, w) = (q[0], q[1], q[2], q[3]);
    // v' = v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
    let u = [x, y, z];
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let t = cross(u, p);
    let t2 = cross(u, t);
    [
        p[0] + 2.0 * (w * t[0] + t2[0]),
        p[1] + 2.0 * (w * t[1] + t2[1]),
        p[2] + 2.0 * (w * t[2] + t2[2]),
    ]
}

/// Convex hull of 2-D points (Andrew's monotone chain).
fn hull(mut p: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    p.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    if p.len() < 3 {
        return p;
    }
    let cross = |o: (f64, f64), a: (f64, f64), b: (f64, f64)| {
        (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
    };
    let mut h: Vec<(f64, f64)> = Vec::new();
    for pass in 0..2 {
        let start = h.len();
        let it: Box<dyn Iterator<Item = &(f64, f64)>> = if pass == 0 {
            Box::new(p.iter())
        } else {
            Box::new(p.iter().rev())
        };
        for &q in it {
            while h.len() >= start + 2 && cross(h[h.len() - 2], h[h.len() - 1], q) <= 0.0 {
                h.pop();
            }
            h.push(q);
        }
        h.pop();
    }
    h
}

/// Footprints of the obstacles of a world description (unknown shapes are skipped).
fn footprints(world: &Value) -> Vec<Footprint> {
    let Some(obs) = world.get("obstacles").and_then(|o| o.as_array()) else {
        return Vec::new();
    };
    obs.iter()
        .filter_map(|o| {
            let shape = o.get("shape")?.as_str()?;
            let radius = o.get("radius").and_then(|r| r.as_f64());
            match shape {
                "sphere" => {
                    let c = arr(o, "center")?;
                    Some(Footprint::Circle {
                        n: *c.first()?,
                        e: *c.get(1)?,
                        r: radius?,
                    })
                }
                "cylinder" => {
                    let c = arr(o, "center_ne")?;
                    Some(Footprint::Circle {
                        n: *c.first()?,
                        e: *c.get(1)?,
                        r: radius?,
                    })
                }
                "box" => {
                    let c = arr(o, "center")?;
                    let h = arr(o, "half_extents")?;
                    let q = arr(o, "rotation")?;
                    if c.len() != 3 || h.len() != 3 || q.len() != 4 {
                        return None;
                    }
                    let mut pts = Vec::with_capacity(8);
                    for sx in [-1.0, 1.0] {
                        for sy in [-1.0, 1.0] {
                            for sz in [-1.0, 1.0] {
                                let p = rotate(&q, [sx * h[0], sy * h[1], sz * h[2]]);
                                pts.push((c[0] + p[0], c[1] + p[1]));
                            }
                        }
                    }
                    Some(Footprint::Polygon(hull(pts)))
                }
                _ => None,
            }
        })
        .collect()
}

/// Draw the path of one episode. Returns how many ticks fell in each reason category.
pub fn trajectory_figure(
    path: &Path,
    ticks: &[&TickRecord],
    world: Option<&Value>,
    outcome: Option<&str>,
) -> Result<[usize; REASONS]> {
    let pts: Vec<(f64, f64, usize)> = ticks
        .iter()
        .filter(|t| t.pos_ned[0].is_finite() && t.pos_ned[1].is_finite())
        .map(|t| (t.pos_ned[0] as f64, t.pos_ned[1] as f64, dominant_reason(t)))
        .collect();
    let mut counts = [0usize; REASONS];
    for p in &pts {
        counts[p.2] += 1;
    }
    let goal = ticks
        .iter()
        .find(|t| t.goal_ned.iter().all(|v| v.is_finite()))
        .map(|t| (t.goal_ned[0] as f64, t.goal_ned[1] as f64));
    // Bounds: the path and the goal, with a margin; square (equal metres on both axes).
    let mut ns: Vec<f64> = pts.iter().map(|p| p.0).collect();
    let mut es: Vec<f64> = pts.iter().map(|p| p.1).collect();
    if let Some(g) = goal {
        ns.push(g.0);
        es.push(g.1);
    }
    let span = |v: &[f64]| {
        let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if lo.is_finite() {
            (lo, hi)
        } else {
            (-1.0, 1.0)
        }
    };
    let (n0, n1) = span(&ns);
    let (e0, e1) = span(&es);
    let side = ((n1 - n0).max(e1 - e0) * 1.15).max(10.0);
    let (nc, ec) = ((n0 + n1) / 2.0, (e0 + e1) / 2.0);
    let (nr, er) = (
        (nc - side / 2.0)..(nc + side / 2.0),
        (ec - side / 2.0)..(ec + side / 2.0),
    );

    let root = BitMapBackend::new(path, (1300, 1060)).into_drawing_area();
    root.fill(&WHITE).map_err(de)?;
    let (plot, legend) = root.split_horizontally(1040);
    let episode = ticks.first().map_or(0, |t| t.episode);
    let mut chart = ChartBuilder::on(&plot)
        .caption(
            format!(
                "Episode {episode} seen from above{}{}",
                outcome.map_or(String::new(), |o| format!(" ({o})")),
                if world.is_none() {
                    ", no world in the log"
                } else {
                    ""
                }
            ),
            font(20),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(56)
        .build_cartesian_2d(er.clone(), nr.clone())
        .map_err(de)?;
    chart
        .configure_mesh()
        .x_desc("east (m)")
        .y_desc("north (m)")
        .label_style(font(13))
        .axis_desc_style(font(13))
        .light_line_style(RGBColor(240, 240, 240))
        .draw()
        .map_err(de)?;
    let mut drawn_obstacles = 0;
    if let Some(w) = world {
        let grey = RGBColor(150, 150, 150);
        let inside = |n: f64, e: f64, r: f64| {
            n + r > nr.start && n - r < nr.end && e + r > er.start && e - r < er.end
        };
        for f in footprints(w) {
            match f {
                Footprint::Circle { n, e, r } if inside(n, e, r) => {
                    // A circle in data units: a polygon, so it scales with the axes.
                    let poly: Vec<(f64, f64)> = (0..32)
                        .map(|k| {
                            let a = k as f64 / 32.0 * std::f64::consts::TAU;
                            (e + r * a.sin(), n + r * a.cos())
                        })
                        .collect();
                    chart
                        .draw_series(std::iter::once(Polygon::new(poly, grey.mix(0.6).filled())))
                        .map_err(de)?;
                    drawn_obstacles += 1;
                }
                Footprint::Polygon(p) if p.iter().any(|&(n, e)| inside(n, e, 0.0)) => {
                    let poly: Vec<(f64, f64)> = p.iter().map(|&(n, e)| (e, n)).collect();
                    chart
                        .draw_series(std::iter::once(Polygon::new(poly, grey.mix(0.6).filled())))
                        .map_err(de)?;
                    drawn_obstacles += 1;
                }
                _ => {}
            }
        }
    }
    chart
        .draw_series(pts.windows(2).map(|w| {
            PathElement::new(
                vec![(w[0].1, w[0].0), (w[1].1, w[1].0)],
                COLORS[w[0].2].stroke_width(4),
            )
        }))
        .map_err(de)?;
    if let Some(&(n, e, _)) = pts.first() {
        chart
            .draw_series(std::iter::once(TriangleMarker::new(
                (e, n),
                9,
                RGBColor(0, 120, 0).filled(),
            )))
            .map_err(de)?;
    }
    if let Some((n, e)) = goal {
        let ring: Vec<(f64, f64)> = (0..=48)
            .map(|k| {
                let a = k as f64 / 48.0 * std::f64::consts::TAU;
                (e + 2.0 * a.sin(), n + 2.0 * a.cos())
            })
            .collect();
        chart
            .draw_series(std::iter::once(PathElement::new(
                ring,
                BLACK.stroke_width(2),
            )))
            .map_err(de)?;
        chart
            .draw_series(std::iter::once(Cross::new(
                (e, n),
                8,
                BLACK.stroke_width(3),
            )))
            .map_err(de)?;
    }
    // Legend.
    let f = font(15);
    legend
        .draw_text("dominant reason", &font(17), (6, 80))
        .map_err(de)?;
    legend
        .draw_text("(largest |SHAP|,", &font(13), (6, 102))
        .map_err(de)?;
    legend
        .draw_text("summed over actions)", &font(13), (6, 118))
        .map_err(de)?;
    let mut y = 150;
    for r in 0..REASONS {
        legend
            .draw(&Rectangle::new([(8, y), (34, y + 12)], COLORS[r].filled()))
            .map_err(de)?;
        let name = reason_name(r).replace(" (CNN features)", "");
        legend
            .draw_text(&format!("{name}: {}", counts[r]), &f, (42, y - 2))
            .map_err(de)?;
        y += 26;
    }
    y += 16;
    legend
        .draw(&TriangleMarker::new(
            (20, y + 6),
            8,
            RGBColor(0, 120, 0).filled(),
        ))
        .map_err(de)?;
    legend.draw_text("start", &f, (42, y - 2)).map_err(de)?;
    y += 26;
    legend
        .draw(&Cross::new((20, y + 6), 7, BLACK.stroke_width(3)))
        .map_err(de)?;
    legend
        .draw_text("goal (2 m circle)", &f, (42, y - 2))
        .map_err(de)?;
    y += 26;
    legend
        .draw(&Rectangle::new(
            [(8, y), (34, y + 12)],
            RGBColor(150, 150, 150).mix(0.6).filled(),
        ))
        .map_err(de)?;
    legend
        .draw_text(&format!("obstacles ({drawn_obstacles})"), &f, (42, y - 2))
        .map_err(de)?;
    root.present().map_err(de)?;
    Ok(counts)
}
