//! Drawing helpers shared by the figures: the bundled font, colour maps, raster images
//! and colour bars on plotters' bitmap backend.

use std::sync::OnceLock;

use anyhow::{anyhow, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

/// The drawing surface of every figure.
pub type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// DejaVu Sans, bundled so the report draws text on any machine (no system fonts).
static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// The family name every figure uses.
pub const FAMILY: &str = "sans-serif";

/// Register the bundled font with plotters (once per process).
pub fn init_font() -> Result<()> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok()
            && plotters::style::register_font(FAMILY, FontStyle::Bold, FONT).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(anyhow!("the bundled font could not be loaded"))
    }
}

/// A text style of the report font.
pub fn font(size: u32) -> TextStyle<'static> {
    (FAMILY, size).into_font().color(&BLACK)
}

/// Linear interpolation between colour stops at evenly spaced positions, `t` in 0..1.
fn ramp(stops: &[(u8, u8, u8)], t: f32) -> RGBColor {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let n = stops.len() - 1;
    let x = t * n as f32;
    let i = (x.floor() as usize).min(n - 1);
    let f = x - i as f32;
    let (a, b) = (stops[i], stops[i + 1]);
    let l = |p: u8, q: u8| (p as f32 + (q as f32 - p as f32) * f).round() as u8;
    RGBColor(l(a.0, b.0), l(a.1, b.1), l(a.2, b.2))
}

/// Diverging map (blue - white - red, like matplotlib's `coolwarm`/`bwr` family), `t` in
/// -1..1 with 0 white: the sign of an attribution is its colour, its size the saturation.
pub fn diverging(t: f32) -> RGBColor {
    ramp(
        &[
            (33, 102, 172),
            (103, 169, 207),
            (247, 247, 247),
            (239, 138, 98),
            (178, 24, 43),
        ],
        (t + 1.0) * 0.5,
    )
}

/// [`diverging`] over 0..1 (for colour bars): 0.5 is white.
pub fn diverging_unit(t: f32) -> RGBColor {
    diverging(2.0 * t - 1.0)
}

/// Sequential map for non-negative maps (viridis control points).
pub fn viridis(t: f32) -> RGBColor {
    ramp(
        &[
            (68, 1, 84),
            (59, 82, 139),
            (33, 145, 140),
            (94, 201, 98),
            (253, 231, 37),
        ],
        t,
    )
}

/// Feature-value map of shap's summary plot: low blue, high red-pink.
pub fn feature_value(t: f32) -> RGBColor {
    ramp(&[(0, 138, 250), (125, 70, 180), (255, 0, 82)], t)
}

/// Depth in network units (near = 1) as grey: nearer is brighter.
pub fn depth_gray(v: f32) -> RGBColor {
    let g = if v.is_finite() {
        v.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let g = (25.0 + 230.0 * g).round() as u8;
    RGBColor(g, g, g)
}

/// `c` over `base` with opacity `alpha`.
pub fn blend(base: RGBColor, c: RGBColor, alpha: f32) -> RGBColor {
    let a = alpha.clamp(0.0, 1.0);
    let m = |p: u8, q: u8| (p as f32 * (1.0 - a) + q as f32 * a).round() as u8;
    RGBColor(m(base.0, c.0), m(base.1, c.1), m(base.2, c.2))
}

/// Largest finite |v| (at least a tiny positive number, so a map of zeros still draws).
pub fn abs_max<'a>(vals: impl IntoIterator<Item = &'a f32>) -> f32 {
    vals.into_iter()
        .filter(|v| v.is_finite())
        .fold(0.0f32, |m, v| m.max(v.abs()))
        .max(1e-12)
}

/// Finite min and max, or None.
pub fn min_max<'a>(vals: impl IntoIterator<Item = &'a f32>) -> Option<(f32, f32)> {
    vals.into_iter()
        .filter(|v| v.is_finite())
        .fold(None, |acc, &v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
        })
}

/// A heat map blended over the depth image: each pixel is the depth grey, covered by the
/// diverging colour of `cam / limit` with an opacity that grows with its magnitude, so a
/// zero attribution leaves the scene visible.
pub fn overlay(depth: Option<&[f32]>, cam_up: &[f32], limit: f32) -> Vec<RGBColor> {
    cam_up
        .iter()
        .enumerate()
        .map(|(i, &c)| {
            let base = depth.map_or(RGBColor(200, 200, 200), |d| depth_gray(d[i]));
            let t = if c.is_finite() { c / limit } else { 0.0 };
            blend(base, diverging(t), 0.25 + 0.7 * t.abs().min(1.0))
        })
        .collect()
}

/// Draw a `w x h` row-major image into `area`, scaled to fit with its aspect ratio kept,
/// centred; returns the pixel rectangle used (for drawing on top of it).
pub fn blit(area: &Area, px: &[RGBColor], w: usize, h: usize) -> Result<(i32, i32, i32, i32)> {
    let (aw, ah) = area.dim_in_pixel();
    let s = (aw as f64 / w as f64).min(ah as f64 / h as f64);
    let (dw, dh) = ((w as f64 * s) as i32, (h as f64 * s) as i32);
    let (ox, oy) = ((aw as i32 - dw) / 2, (ah as i32 - dh) / 2);
    for y in 0..h {
        let y0 = oy + (y as f64 * s) as i32;
        let y1 = oy + ((y + 1) as f64 * s) as i32;
        for x in 0..w {
            let x0 = ox + (x as f64 * s) as i32;
            let x1 = ox + ((x + 1) as f64 * s) as i32;
            if x1 > x0 && y1 > y0 {
                area.draw(&Rectangle::new(
                    [(x0, y0), (x1, y1)],
                    px[y * w + x].filled(),
                ))
                .map_err(de)?;
            }
        }
    }
    area.draw(&Rectangle::new(
        [(ox, oy), (ox + dw - 1, oy + dh - 1)],
        BLACK.mix(0.6),
    ))
    .map_err(de)?;
    Ok((ox, oy, dw, dh))
}

/// A vertical colour bar with its limits written beside it.
pub fn colorbar(
    area: &Area,
    map: impl Fn(f32) -> RGBColor,
    lo: f32,
    hi: f32,
    label: &str,
) -> Result<()> {
    colorbar_text(
        area,
        map,
        &fmt_num(hi),
        &fmt_num(lo),
        lo < 0.0 && hi > 0.0,
        lo,
        hi,
        label,
    )
}

/// A vertical colour bar with words at its ends (`high` / `low`).
pub fn colorbar_words(
    area: &Area,
    map: impl Fn(f32) -> RGBColor,
    top: &str,
    bottom: &str,
) -> Result<()> {
    colorbar_text(area, map, top, bottom, false, 0.0, 1.0, "")
}

#[allow(clippy::too_many_arguments)]
fn colorbar_text(
    area: &Area,
    map: impl Fn(f32) -> RGBColor,
    top_text: &str,
    bottom_text: &str,
    zero: bool,
    lo: f32,
    hi: f32,
    label: &str,
) -> Result<()> {
    let (aw, ah) = area.dim_in_pixel();
    let (bx, bw) = (4i32, 14i32.min(aw as i32 / 3).max(4));
    let (top, bot) = (14i32, ah as i32 - 14);
    let n = (bot - top).max(1);
    for i in 0..n {
        let t = 1.0 - i as f32 / n as f32;
        area.draw(&Rectangle::new(
            [(bx, top + i), (bx + bw, top + i + 1)],
            map(t).filled(),
        ))
        .map_err(de)?;
    }
    area.draw(&Rectangle::new([(bx, top), (bx + bw, bot)], BLACK))
        .map_err(de)?;
    let f = font(11);
    let tx = bx + bw + 3;
    area.draw_text(top_text, &f, (tx, top - 5)).map_err(de)?;
    area.draw_text(bottom_text, &f, (tx, bot - 7)).map_err(de)?;
    if zero {
        let zy = top + ((hi / (hi - lo)) * n as f32) as i32;
        area.draw_text("0", &f, (tx, zy - 6)).map_err(de)?;
    }
    if !label.is_empty() {
        area.draw_text(label, &font(11), (0, bot + 2)).map_err(de)?;
    }
    Ok(())
}

/// Short number for labels: 3 significant digits, scientific when tiny or huge.
pub fn fmt_num(v: f32) -> String {
    let a = v.abs();
    if a < 1e-7 {
        // Also the float noise of axis ticks (-5.55e-17).
        "0".into()
    } else if !(1e-3..1e4).contains(&a) {
        format!("{v:.2e}")
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// Map a plotters drawing error into anyhow (its error type is generic over the backend).
pub fn de<E: std::error::Error + Send + Sync + 'static>(
    e: plotters::drawing::DrawingAreaErrorKind<E>,
) -> anyhow::Error {
    anyhow!("drawing failed: {e}")
}
