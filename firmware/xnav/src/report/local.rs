//! Local explanation figures (the paper's Figs. 6, 7 and 9): one tick explained, the
//! episode strip of SHAP-CAM maps, and the last-conv activation maps.

use std::path::Path;

use anyhow::Result;
use plotters::prelude::*;
use xnav_policy::{
    upsample_cam, CAM_H, CAM_LEN, CAM_W, CNN_FEATURES, DEPTH_H, DEPTH_LEN, DEPTH_W, HEAD_INPUTS,
    HEAD_INPUT_NAMES,
};
use xnav_proto::record::TickRecord;

use super::data::ActionInfo;
use super::draw::{self, de, font, Area};

/// One SHAP-CAM map bilinearly upsampled to the 80x100 input grid.
pub fn cam_up(cam: &[f32]) -> Vec<f32> {
    let mut fixed = [0.0f32; CAM_LEN];
    fixed.copy_from_slice(&cam[..CAM_LEN]);
    let mut out = vec![0.0f32; DEPTH_LEN];
    // Sizes are right by construction (the tick was checked at load).
    let _ = upsample_cam(&fixed, DEPTH_W, DEPTH_H, &mut out);
    out
}

/// Physical action text: `2.81 m/s (ref 3.71)`.
fn action_caption(info: &ActionInfo, t: &TickRecord, a: usize) -> String {
    format!(
        "{}: {} {} (ref {})",
        info.name,
        draw::fmt_num(info.physical(t.action[a])),
        info.unit,
        draw::fmt_num(info.physical(t.reference_action[a]))
    )
}

/// Draw text wrapped to `max_chars` per line; returns the number of lines.
fn wrapped(area: &Area, text: &str, size: u32, max_chars: usize, at: (i32, i32)) -> Result<i32> {
    let mut line = String::new();
    let mut y = at.1;
    let mut n = 0;
    for word in text.split_whitespace() {
        if !line.is_empty() && line.len() + 1 + word.len() > max_chars {
            area.draw_text(&line, &font(size), (at.0, y)).map_err(de)?;
            y += size as i32 + 6;
            n += 1;
            line.clear();
        }
        if !line.is_empty() {
            line.push(' ');
        }
        line.push_str(word);
    }
    if !line.is_empty() {
        area.draw_text(&line, &font(size), (at.0, y)).map_err(de)?;
        n += 1;
    }
    Ok(n)
}

/// Fig. 6: depth, three SHAP-CAM overlays, the sentence and the 14 head SHAP values per
/// action, for one tick. `depth_from` is the tick whose depth image is shown (the tick
/// itself, or the nearest one with a stored image; None: no image in the episode).
pub fn tick_figure(
    path: &Path,
    t: &TickRecord,
    depth_from: Option<&TickRecord>,
    actions: &[ActionInfo],
) -> Result<()> {
    let root = BitMapBackend::new(path, (1600, 1040)).into_drawing_area();
    root.fill(&WHITE).map_err(de)?;
    let (head, rest) = root.split_vertically(56);
    head.draw_text(
        &format!(
            "Tick {} - episode {}, t = {:.2} s, nearest depth {} m, safety: {}, mode: {}",
            t.tick,
            t.episode,
            t.t_us as f64 * 1e-6,
            draw::fmt_num(t.depth_min_m),
            t.safety,
            t.mode
        ),
        &font(22),
        (16, 16),
    )
    .map_err(de)?;
    let (images, rest) = rest.split_vertically(360);
    let (sentence, bars) = rest.split_vertically(100);

    let depth = depth_from.and_then(|d| d.depth_input.as_deref());
    let panels = images.split_evenly((1, 4));
    // Depth panel.
    {
        let p = &panels[0];
        let (top, body) = p.split_vertically(30);
        let title = match depth_from {
            Some(d) if d.tick == t.tick => "depth input (near = bright)".to_string(),
            Some(d) => format!("depth input of tick {} (nearest stored)", d.tick),
            None => "depth input: not stored in this log".to_string(),
        };
        top.draw_text(&title, &font(15), (8, 8)).map_err(de)?;
        let body = body.margin(4, 4, 8, 8);
        match depth {
            Some(d) => {
                let px: Vec<RGBColor> = d.iter().map(|&v| draw::depth_gray(v)).collect();
                draw::blit(&body, &px, DEPTH_W, DEPTH_H)?;
            }
            None => {
                body.draw_text(
                    "(input_decimation = 0, or no stored tick nearby)",
                    &font(13),
                    (4, 100),
                )
                .map_err(de)?;
            }
        }
    }
    for a in 0..actions.len() {
        let p = &panels[a + 1];
        let (top, body) = p.split_vertically(30);
        top.draw_text(
            &format!("SHAP-CAM {}", action_caption(&actions[a], t, a)),
            &font(15),
            (8, 8),
        )
        .map_err(de)?;
        let (img, bar) = body.split_horizontally(p.dim_in_pixel().0 - 62);
        let up = cam_up(&t.shap_cam[a]);
        let lim = draw::abs_max(&up);
        let px = draw::overlay(depth, &up, lim);
        draw::blit(&img.margin(4, 4, 8, 4), &px, DEPTH_W, DEPTH_H)?;
        draw::colorbar(
            &bar.margin(60, 60, 0, 0),
            draw::diverging_unit,
            -lim,
            lim,
            "",
        )?;
    }
    // The sentence.
    sentence
        .draw_text(
            "Explanation:",
            &font(16).color(&RGBColor(90, 90, 90)),
            (16, 6),
        )
        .map_err(de)?;
    wrapped(&sentence, &t.text, 24, 110, (16, 30))?;

    // Head SHAP bars, one chart per action.
    let charts = bars.split_evenly((1, actions.len()));
    let lim = t
        .head_shap
        .iter()
        .flat_map(|r| r.iter())
        .filter(|v| v.is_finite())
        .fold(0.0f32, |m, v| m.max(v.abs()))
        .max(1e-9)
        * 1.15;
    for (a, area) in charts.iter().enumerate() {
        let sum: f32 = t.head_shap[a].iter().filter(|v| v.is_finite()).sum();
        let mut chart = ChartBuilder::on(&area.margin(6, 10, 10, 10))
            .caption(
                format!(
                    "head SHAP, {} (sum {} = action - reference)",
                    actions[a].name,
                    draw::fmt_num(sum)
                ),
                font(16),
            )
            .x_label_area_size(36)
            .y_label_area_size(78)
            .build_cartesian_2d(-lim..lim, -0.5f32..(HEAD_INPUTS as f32 - 0.5))
            .map_err(de)?;
        chart
            .configure_mesh()
            .y_labels(HEAD_INPUTS)
            .y_label_formatter(&|y| {
                let i = y.round();
                if (y - i).abs() < 0.01 && (0.0..HEAD_INPUTS as f32).contains(&i) {
                    HEAD_INPUT_NAMES[HEAD_INPUTS - 1 - i as usize].to_string()
                } else {
                    String::new()
                }
            })
            .x_labels(5)
            .x_label_formatter(&|x| draw::fmt_num(*x))
            .x_desc("SHAP value (tanh units)")
            .label_style(font(13))
            .axis_desc_style(font(13))
            .disable_y_mesh()
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(de)?;
        chart
            .draw_series((0..HEAD_INPUTS).map(|i| {
                let v = t.head_shap[a][i];
                let v = if v.is_finite() { v } else { 0.0 };
                let y = (HEAD_INPUTS - 1 - i) as f32;
                let c = if v >= 0.0 {
                    RGBColor(214, 39, 40)
                } else {
                    RGBColor(31, 119, 180)
                };
                Rectangle::new([(0.0, y - 0.35), (v, y + 0.35)], c.filled())
            }))
            .map_err(de)?;
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(0.0, -0.5), (0.0, HEAD_INPUTS as f32 - 0.5)],
                BLACK,
            )))
            .map_err(de)?;
    }
    root.present().map_err(de)?;
    Ok(())
}

/// Up to `n` evenly spaced elements of `v` (all of them when there are fewer).
pub fn evenly<T: Copy>(v: &[T], n: usize) -> Vec<T> {
    if v.len() <= n {
        return v.to_vec();
    }
    (0..n)
        .map(|k| v[(k * (v.len() - 1) + (n - 1) / 2) / (n - 1)])
        .collect()
}

/// Fig. 9: depth and the three SHAP-CAM maps at up to 10 evenly spaced ticks of the
/// episode (ticks with a stored depth image when there are any). One colour scale per
/// action row, so the maps of a row compare over time.
pub fn strip_figure(path: &Path, ticks: &[&TickRecord], actions: &[ActionInfo]) -> Result<usize> {
    let with_depth: Vec<&TickRecord> = ticks
        .iter()
        .copied()
        .filter(|t| t.depth_input.is_some())
        .collect();
    let pool = if with_depth.is_empty() {
        ticks.to_vec()
    } else {
        with_depth
    };
    let chosen = evenly(&pool, 10);
    let cols = chosen.len().max(1);
    let (cell_w, cell_h) = (160u32, 136u32);
    let (label_w, bar_w, head_h) = (120u32, 70u32, 70u32);
    let w = label_w + cell_w * cols as u32 + bar_w;
    let h = head_h + cell_h * 4;
    let root = BitMapBackend::new(path, (w.max(700), h)).into_drawing_area();
    root.fill(&WHITE).map_err(de)?;
    root.draw_text(
        &format!(
            "Episode {}: depth and SHAP-CAM at {} evenly spaced ticks{}",
            chosen.first().map_or(0, |t| t.episode),
            chosen.len(),
            if pool.iter().all(|t| t.depth_input.is_none()) {
                " (no depth images stored)"
            } else {
                ""
            }
        ),
        &font(20),
        (12, 10),
    )
    .map_err(de)?;
    let ups: Vec<Vec<Vec<f32>>> = chosen
        .iter()
        .map(|t| (0..actions.len()).map(|a| cam_up(&t.shap_cam[a])).collect())
        .collect();
    let lims: Vec<f32> = (0..actions.len())
        .map(|a| draw::abs_max(ups.iter().flat_map(|u| u[a].iter())))
        .collect();
    let row_names = ["depth".to_string()]
        .into_iter()
        .chain(actions.iter().map(|a| format!("SHAP-CAM\n{}", a.name)));
    for (r, name) in row_names.enumerate() {
        let y0 = (head_h + r as u32 * cell_h) as i32;
        for (k, line) in name.split('\n').enumerate() {
            root.draw_text(line, &font(15), (10, y0 + 50 + 18 * k as i32))
                .map_err(de)?;
        }
        for (c, t) in chosen.iter().enumerate() {
            let x0 = (label_w + c as u32 * cell_w) as i32;
            let cell = root.clone().shrink((x0, y0), (cell_w, cell_h));
            if r == 0 {
                cell.draw_text(
                    &format!("t={} ({:.1} s)", t.tick, t.t_us as f64 * 1e-6),
                    &font(12),
                    (6, 0),
                )
                .map_err(de)?;
            }
            let body = cell.margin(16, 4, 4, 4);
            let depth = t.depth_input.as_deref();
            if r == 0 {
                match depth {
                    Some(d) => {
                        let px: Vec<RGBColor> = d.iter().map(|&v| draw::depth_gray(v)).collect();
                        draw::blit(&body, &px, DEPTH_W, DEPTH_H)?;
                    }
                    None => {
                        body.draw_text("not stored", &font(12), (30, 50))
                            .map_err(de)?;
                    }
                }
            } else {
                let a = r - 1;
                let px = draw::overlay(depth, &ups[c][a], lims[a]);
                draw::blit(&body, &px, DEPTH_W, DEPTH_H)?;
            }
        }
        if r > 0 {
            let x0 = (label_w + cols as u32 * cell_w) as i32;
            let bar = root
                .clone()
                .shrink((x0 + 4, y0 + 10), (bar_w - 4, cell_h - 10));
            let l = lims[r - 1];
            draw::colorbar(&bar, draw::diverging_unit, -l, l, "")?;
        }
    }
    root.present().map_err(de)?;
    Ok(chosen.len())
}

/// The 8 last-conv activation maps (after ReLU, 20x25 each) of one tick.
pub type ActivationMaps = [[f32; CAM_LEN]; CNN_FEATURES];

/// Fig. 7: the eight last-conv activation maps at one tick, beside its depth image, with
/// each map's CNN feature (its mean, the head input) and its SHAP value per action.
pub fn activation_figure(
    path: &Path,
    t: &TickRecord,
    maps: &ActivationMaps,
    actions: &[ActionInfo],
) -> Result<()> {
    let root = BitMapBackend::new(path, (1500, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(de)?;
    root.draw_text(
        &format!(
            "Last conv layer activation maps (8 x {CAM_H} x {CAM_W}, after ReLU) at tick {}, episode {}",
            t.tick, t.episode
        ),
        &font(20),
        (12, 10),
    )
    .map_err(de)?;
    let body = root.margin(44, 8, 8, 8);
    let (left, right) = body.split_horizontally(330);
    if let Some(d) = t.depth_input.as_deref() {
        let (top, img) = left.split_vertically(26);
        top.draw_text("depth input", &font(15), (6, 4))
            .map_err(de)?;
        let px: Vec<RGBColor> = d.iter().map(|&v| draw::depth_gray(v)).collect();
        draw::blit(&img.margin(0, 300, 4, 4), &px, DEPTH_W, DEPTH_H)?;
    }
    let lim = maps
        .iter()
        .flat_map(|m| m.iter())
        .filter(|v| v.is_finite())
        .fold(0.0f32, |m, v| m.max(*v))
        .max(1e-9);
    let (grid, bar) = right.split_horizontally(right.dim_in_pixel().0 - 70);
    let cells = grid.split_evenly((2, 4));
    for (k, cell) in cells.iter().enumerate() {
        let (top, img) = cell.split_vertically(44);
        top.draw_text(
            &format!(
                "{} = {}",
                HEAD_INPUT_NAMES[k],
                draw::fmt_num(t.head_features[k])
            ),
            &font(14),
            (4, 2),
        )
        .map_err(de)?;
        let shap: Vec<String> = (0..actions.len())
            .map(|a| format!("{} {}", actions[a].name, draw::fmt_num(t.head_shap[a][k])))
            .collect();
        top.draw_text(
            &format!("SHAP: {}", shap.join(", ")),
            &font(11).color(&RGBColor(80, 80, 80)),
            (4, 22),
        )
        .map_err(de)?;
        let px: Vec<RGBColor> = maps[k].iter().map(|&v| draw::viridis(v / lim)).collect();
        draw::blit(&img.margin(2, 6, 4, 4), &px, CAM_W, CAM_H)?;
    }
    draw::colorbar(&bar.margin(40, 300, 4, 0), draw::viridis, 0.0, lim, "")?;
    root.present().map_err(de)?;
    Ok(())
}
