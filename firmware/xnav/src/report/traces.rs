//! Traces over one episode (the paper's Figs. 10-11): the six state features and the
//! three actions, each with its reference value, plus what was actually commanded after
//! the safety supervisor and where it overrode the policy.

use std::path::Path;

use anyhow::Result;
use plotters::prelude::*;
use xnav_policy::{HEAD_INPUT_NAMES, STATE_LEN};
use xnav_proto::record::TickRecord;

use super::data::ActionInfo;
use super::draw::{self, de, font};

/// Line colours: the value (blue), its reference (orange), the command sent (green).
const VALUE: RGBColor = RGBColor(31, 119, 180);
const REFERENCE: RGBColor = RGBColor(255, 127, 14);
const SENT: RGBColor = RGBColor(44, 160, 44);

/// What the state features mean, for axis captions.
const STATE_DESC: [&str; STATE_LEN] = [
    "distance to goal",
    "height error",
    "angle to goal",
    "horizontal speed",
    "vertical speed",
    "yaw rate",
];

/// The commanded value of action `a` in the action's own sign convention (v_z up).
fn commanded(t: &TickRecord, a: usize) -> f32 {
    match a {
        1 => -t.command[1],
        _ => t.command[a],
    }
}

/// Runs of consecutive ticks where the safety supervisor overrode the policy.
fn override_runs(ticks: &[&TickRecord], t0: u64) -> Vec<(f64, f64)> {
    let mut runs = Vec::new();
    let mut start: Option<f64> = None;
    let time = |t: &TickRecord| (t.t_us.saturating_sub(t0)) as f64 * 1e-6;
    for w in ticks {
        let over = w.safety != "nominal" && !w.safety.is_empty();
        match (over, start) {
            (true, None) => start = Some(time(w)),
            (false, Some(s)) => {
                runs.push((s, time(w)));
                start = None;
            }
            _ => {}
        }
    }
    if let (Some(s), Some(last)) = (start, ticks.last()) {
        runs.push((s, time(last)));
    }
    runs
}

/// One panel: `series` (time, value) with optional reference and sent-command series.
#[allow(clippy::too_many_arguments)]
fn panel(
    area: &draw::Area,
    title: &str,
    ylabel: &str,
    series: &[(f64, f32)],
    reference: &[(f64, f32)],
    sent: &[(f64, f32)],
    overrides: &[(f64, f64)],
    fixed: Option<(f32, f32)>,
) -> Result<()> {
    let t_max = series.last().map_or(1.0, |p| p.0).max(1e-3);
    let (mut lo, mut hi) = fixed.unwrap_or((f32::MAX, f32::MIN));
    if let Some((a, b)) = draw::min_max(series.iter().chain(reference).chain(sent).map(|p| &p.1)) {
        lo = lo.min(a);
        hi = hi.max(b);
    }
    if lo > hi {
        (lo, hi) = (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-3);
    let (lo, hi) = (lo - pad, hi + pad);
    let mut chart = ChartBuilder::on(area)
        .caption(title, font(16))
        .margin(6)
        .x_label_area_size(34)
        .y_label_area_size(58)
        .build_cartesian_2d(0.0..t_max, lo..hi)
        .map_err(de)?;
    chart
        .configure_mesh()
        .x_desc("time in episode (s)")
        .y_desc(ylabel)
        .x_labels(6)
        .y_labels(6)
        .y_label_formatter(&|v| draw::fmt_num(*v))
        .label_style(font(12))
        .axis_desc_style(font(12))
        .light_line_style(RGBColor(238, 238, 238))
        .draw()
        .map_err(de)?;
    chart
        .draw_series(overrides.iter().map(|&(a, b)| {
            Rectangle::new(
                [(a, lo), (b.max(a + 1e-3), hi)],
                RGBColor(255, 200, 200).filled(),
            )
        }))
        .map_err(de)?;
    chart
        .draw_series(LineSeries::new(
            reference.iter().map(|&(t, v)| (t, v)),
            REFERENCE.stroke_width(2),
        ))
        .map_err(de)?
        .label("reference")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], REFERENCE.stroke_width(2)));
    chart
        .draw_series(LineSeries::new(
            series.iter().map(|&(t, v)| (t, v)),
            VALUE.stroke_width(2),
        ))
        .map_err(de)?
        .label("value")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], VALUE.stroke_width(2)));
    // Drawn last: where it equals the policy's action it dots the blue line.
    if !sent.is_empty() {
        chart
            .draw_series(
                sent.iter()
                    .map(|&(t, v)| Circle::new((t, v), 2, SENT.filled())),
            )
            .map_err(de)?
            .label("sent (after safety)")
            .legend(|(x, y)| Circle::new((x + 8, y), 3, SENT.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(RGBColor(180, 180, 180))
        .label_font(font(11))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(de)?;
    Ok(())
}

/// Draw the traces of one episode.
pub fn traces_figure(
    path: &Path,
    ticks: &[&TickRecord],
    actions: &[ActionInfo],
    reference_state: &[f32; STATE_LEN],
) -> Result<()> {
    let root = BitMapBackend::new(path, (1600, 1100)).into_drawing_area();
    root.fill(&WHITE).map_err(de)?;
    let episode = ticks.first().map_or(0, |t| t.episode);
    root.draw_text(
        &format!(
            "Episode {episode}: state features and actions over {} ticks (red bands: safety override)",
            ticks.len()
        ),
        &font(20),
        (12, 10),
    )
    .map_err(de)?;
    let body = root.margin(40, 4, 4, 4);
    let cells = body.split_evenly((3, 3));
    let t0 = ticks.first().map_or(0, |t| t.t_us);
    let time = |t: &TickRecord| (t.t_us.saturating_sub(t0)) as f64 * 1e-6;
    let overrides = override_runs(ticks, t0);
    let finite = |v: f32| v.is_finite();
    for i in 0..STATE_LEN {
        let s: Vec<(f64, f32)> = ticks
            .iter()
            .filter(|t| finite(t.state[i]))
            .map(|t| (time(t), t.state[i]))
            .collect();
        let r: Vec<(f64, f32)> = ticks
            .iter()
            .map(|t| (time(t), reference_state[i]))
            .collect();
        let name = HEAD_INPUT_NAMES[8 + i];
        panel(
            &cells[i],
            &format!("state {name} ({})", STATE_DESC[i]),
            "network units (0..1)",
            &s,
            &r,
            &[],
            &overrides,
            Some((0.0, 1.0)),
        )?;
    }
    for (a, info) in actions.iter().enumerate() {
        let s: Vec<(f64, f32)> = ticks
            .iter()
            .filter(|t| finite(t.action[a]))
            .map(|t| (time(t), info.physical(t.action[a])))
            .collect();
        let r: Vec<(f64, f32)> = ticks
            .iter()
            .filter(|t| finite(t.reference_action[a]))
            .map(|t| (time(t), info.physical(t.reference_action[a])))
            .collect();
        let sent: Vec<(f64, f32)> = ticks
            .iter()
            .filter(|t| t.sent && finite(commanded(t, a)))
            .map(|t| (time(t), commanded(t, a)))
            .collect();
        panel(
            &cells[STATE_LEN + a],
            &format!("action {}", info.label()),
            &info.unit,
            &s,
            &r,
            &sent,
            &overrides,
            Some((info.low, info.high)),
        )?;
    }
    root.present().map_err(de)?;
    Ok(())
}
