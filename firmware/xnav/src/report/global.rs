//! Global explanation over every tick of the log(s) (the paper's Figs. 12-13): the
//! summary plot (head inputs ranked by mean |SHAP| per action, a beeswarm coloured by the
//! input's value) and the dependence plots (state feature value against its SHAP value).

use std::path::Path;

use anyhow::Result;
use plotters::prelude::*;
use xnav_policy::{CNN_FEATURES, HEAD_INPUTS, HEAD_INPUT_NAMES, STATE_LEN};
use xnav_proto::record::TickRecord;

use super::data::ActionInfo;
use super::draw::{self, de, font};

/// Mean |SHAP| of every head input for every action (non-finite values left out).
pub fn mean_abs_shap(ticks: &[TickRecord]) -> Vec<[f32; HEAD_INPUTS]> {
    let rows = ticks.iter().map(|t| t.head_shap.len()).max().unwrap_or(0);
    let mut sum = vec![[0.0f64; HEAD_INPUTS]; rows];
    let mut n = vec![[0u64; HEAD_INPUTS]; rows];
    for t in ticks {
        for a in 0..t.head_shap.len() {
            for i in 0..HEAD_INPUTS {
                let v = t.head_shap[a][i];
                if v.is_finite() {
                    sum[a][i] += v.abs() as f64;
                    n[a][i] += 1;
                }
            }
        }
    }
    (0..rows)
        .map(|a| {
            std::array::from_fn(|i| {
                if n[a][i] == 0 {
                    0.0
                } else {
                    (sum[a][i] / n[a][i] as f64) as f32
                }
            })
        })
        .collect()
}

/// The `q` quantile (0..1) of finite values, or None.
fn quantile(v: &[f32], q: f32) -> Option<f32> {
    let mut s: Vec<f32> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return None;
    }
    s.sort_by(|a, b| a.total_cmp(b));
    Some(s[((s.len() - 1) as f32 * q).round() as usize])
}

/// Vertical offsets of a beeswarm row (as shap draws it): points are binned along x and
/// stacked alternately above and below the row centre, scaled so the fullest bin spans
/// `half_height` on each side.
fn swarm_offsets(xs: &[f32], lo: f32, hi: f32, half_height: f32) -> Vec<f32> {
    const BINS: usize = 100;
    let span = (hi - lo).max(1e-12);
    let mut counts = [0u32; BINS];
    let mut k_of = vec![0u32; xs.len()];
    // Deterministic order: by x, so neighbouring points alternate sides.
    let mut order: Vec<usize> = (0..xs.len()).collect();
    order.sort_by(|&a, &b| xs[a].total_cmp(&xs[b]));
    for &i in &order {
        let b = (((xs[i] - lo) / span) * (BINS - 1) as f32).round();
        let b = if b.is_finite() {
            b.clamp(0.0, (BINS - 1) as f32) as usize
        } else {
            0
        };
        k_of[i] = counts[b];
        counts[b] += 1;
    }
    let max_c = counts.iter().copied().max().unwrap_or(1).max(1) as f32;
    k_of.iter()
        .map(|&k| {
            let side = if k % 2 == 0 { 1.0 } else { -1.0 };
            side * k.div_ceil(2) as f32 * (2.0 * half_height / max_c).min(0.06)
        })
        .collect()
}

/// Fig. 12: one beeswarm per action, the 14 head inputs sorted by mean |SHAP|.
pub fn summary_figure(
    path: &Path,
    ticks: &[TickRecord],
    actions: &[ActionInfo],
    episodes: usize,
) -> Result<()> {
    let root = BitMapBackend::new(path, (1800, 860)).into_drawing_area();
    root.fill(&WHITE).map_err(de)?;
    root.draw_text(
        &format!(
            "SHAP summary over {} ticks in {} episode(s): head inputs ranked by mean |SHAP| per action",
            ticks.len(),
            episodes
        ),
        &font(20),
        (12, 10),
    )
    .map_err(de)?;
    let body = root.margin(40, 10, 4, 4);
    let (charts, bar) = body.split_horizontally(body.dim_in_pixel().0 - 90);
    let panels = charts.split_evenly((1, actions.len()));
    let mean = mean_abs_shap(ticks);
    // Colour scale per input: its 5 % .. 95 % range over the log (as shap does).
    let ranges: Vec<(f32, f32)> = (0..HEAD_INPUTS)
        .map(|i| {
            let v: Vec<f32> = ticks.iter().map(|t| t.head_features[i]).collect();
            let lo = quantile(&v, 0.05).unwrap_or(0.0);
            let hi = quantile(&v, 0.95).unwrap_or(1.0);
            (lo, if hi > lo { hi } else { lo + 1e-9 })
        })
        .collect();
    for (a, area) in panels.iter().enumerate() {
        let mut order: Vec<usize> = (0..HEAD_INPUTS).collect();
        order.sort_by(|&x, &y| mean[a][y].total_cmp(&mean[a][x]));
        let lim =
            draw::abs_max(ticks.iter().map(|t| &t.head_shap[a]).flat_map(|r| r.iter())) * 1.05;
        // Row r (0 = top) holds input order[r]; plotters' y grows upwards.
        let labels: Vec<String> = order
            .iter()
            .map(|&i| format!("{} ({})", HEAD_INPUT_NAMES[i], draw::fmt_num(mean[a][i])))
            .collect();
        let mut chart = ChartBuilder::on(&area.margin(4, 14, 4, 4))
            .caption(actions[a].label(), font(17))
            .x_label_area_size(40)
            .y_label_area_size(120)
            .build_cartesian_2d(-lim..lim, -0.6f32..(HEAD_INPUTS as f32 - 0.4))
            .map_err(de)?;
        let fmt = |y: &f32| {
            let r = y.round();
            if (y - r).abs() < 0.01 && (0.0..HEAD_INPUTS as f32).contains(&r) {
                labels[HEAD_INPUTS - 1 - r as usize].clone()
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .y_labels(HEAD_INPUTS)
            .y_label_formatter(&fmt)
            .x_labels(5)
            .x_label_formatter(&|x| draw::fmt_num(*x))
            .x_desc("SHAP value (impact on the action, tanh units)")
            .label_style(font(12))
            .axis_desc_style(font(12))
            .disable_y_mesh()
            .light_line_style(RGBColor(238, 238, 238))
            .draw()
            .map_err(de)?;
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(0.0, -0.6), (0.0, HEAD_INPUTS as f32 - 0.4)],
                RGBColor(150, 150, 150),
            )))
            .map_err(de)?;
        for (r, &i) in order.iter().enumerate() {
            let y = (HEAD_INPUTS - 1 - r) as f32;
            let pts: Vec<(f32, f32)> = ticks
                .iter()
                .filter(|t| t.head_shap[a][i].is_finite())
                .map(|t| (t.head_shap[a][i], t.head_features[i]))
                .collect();
            let xs: Vec<f32> = pts.iter().map(|p| p.0).collect();
            let offs = swarm_offsets(&xs, -lim, lim, 0.38);
            let (lo, hi) = ranges[i];
            chart
                .draw_series(pts.iter().zip(&offs).map(|(&(x, fv), &o)| {
                    let c = if fv.is_finite() {
                        draw::feature_value((fv - lo) / (hi - lo))
                    } else {
                        RGBColor(128, 128, 128)
                    };
                    Circle::new((x, y + o), 2, c.mix(0.85).filled())
                }))
                .map_err(de)?;
        }
    }
    let bar = bar.margin(120, 220, 10, 0);
    draw::colorbar_words(&bar, draw::feature_value, "high", "low")?;
    bar.draw_text("feature", &font(12), (0, -34)).map_err(de)?;
    bar.draw_text("value", &font(12), (0, -20)).map_err(de)?;
    root.present().map_err(de)?;
    Ok(())
}

/// Fig. 13: SHAP value of each state feature against its value, for each action.
pub fn dependence_figure(path: &Path, ticks: &[TickRecord], actions: &[ActionInfo]) -> Result<()> {
    let root = BitMapBackend::new(path, (1500, 1800)).into_drawing_area();
    root.fill(&WHITE).map_err(de)?;
    root.draw_text(
        &format!(
            "SHAP dependence over {} ticks: state feature value (x) against its SHAP value (y), per action",
            ticks.len()
        ),
        &font(20),
        (12, 10),
    )
    .map_err(de)?;
    let body = root.margin(40, 4, 4, 4);
    let cells = body.split_evenly((STATE_LEN, actions.len()));
    for s in 0..STATE_LEN {
        let i = CNN_FEATURES + s;
        for a in 0..actions.len() {
            let area = &cells[s * actions.len() + a];
            let pts: Vec<(f32, f32)> = ticks
                .iter()
                .map(|t| (t.head_features[i], t.head_shap[a][i]))
                .filter(|p| p.0.is_finite() && p.1.is_finite())
                .collect();
            let lim = draw::abs_max(pts.iter().map(|p| &p.1)) * 1.1;
            let mut chart = ChartBuilder::on(area)
                .caption(
                    format!("{} -> {}", HEAD_INPUT_NAMES[i], actions[a].name),
                    font(15),
                )
                .margin(6)
                .x_label_area_size(32)
                .y_label_area_size(62)
                .build_cartesian_2d(-0.02f32..1.02, -lim..lim)
                .map_err(de)?;
            chart
                .configure_mesh()
                .x_desc(format!("{} (network units)", HEAD_INPUT_NAMES[i]))
                .y_desc("SHAP")
                .x_labels(6)
                .y_labels(5)
                .y_label_formatter(&|v| draw::fmt_num(*v))
                .label_style(font(11))
                .axis_desc_style(font(11))
                .light_line_style(RGBColor(238, 238, 238))
                .draw()
                .map_err(de)?;
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(-0.02, 0.0), (1.02, 0.0)],
                    RGBColor(160, 160, 160),
                )))
                .map_err(de)?;
            chart
                .draw_series(
                    pts.iter()
                        .map(|&p| Circle::new(p, 2, RGBColor(31, 119, 180).mix(0.45).filled())),
                )
                .map_err(de)?;
        }
    }
    root.present().map_err(de)?;
    Ok(())
}
