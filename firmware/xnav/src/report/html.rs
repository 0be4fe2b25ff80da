//! The report page: one self-contained `index.html` (no scripts, no external files but
//! the PNGs beside it) with the log's provenance, its damage if any, the episodes, and
//! every figure with its caption.

use std::fmt::Write as _;
use std::path::Path;

use xnav_policy::{HEAD_INPUTS, HEAD_INPUT_NAMES};

use super::data::{LogData, Selection};
use super::{global, FigureOut};

/// Escape text for HTML.
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

const STYLE: &str = "body{font-family:sans-serif;max-width:1700px;margin:1em auto;padding:0 1em;color:#222}\
h1{font-size:1.6em}h2{font-size:1.25em;margin-top:1.6em;border-bottom:1px solid #ccc}\
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:.2em .6em;text-align:left}\
th{background:#f3f3f3}img{max-width:100%;border:1px solid #ddd}.note{background:#fff4e5;border-left:4px solid #f0a020;padding:.5em 1em}\
.skip{background:#f6f6f6;border-left:4px solid #999;padding:.5em 1em}figcaption{color:#444;margin:.4em 0 1em}code{background:#f3f3f3;padding:0 .2em}";

/// Per tick with exact head Shapley values: relative L2 distance of DeepSHAP from them,
/// `|deep - exact| / |exact|` per action, in action order (NaN when exact is all zero).
pub fn exact_disagreement(d: &LogData, by_tick: &TickIndex<'_>) -> Vec<(u64, Vec<f32>)> {
    let mut out = Vec::new();
    for t in &d.ticks {
        let (Some(ex), Some(of)) = (&t.exact_head_shapley, t.exact_of_tick) else {
            continue;
        };
        let Some(src) = by_tick.get(&of) else {
            continue;
        };
        let rel: Vec<f32> = ex
            .iter()
            .zip(&src.head_shap)
            .map(|(e, s)| {
                let num: f32 = e.iter().zip(s).map(|(a, b)| (a - b) * (a - b)).sum();
                let den: f32 = e.iter().map(|a| a * a).sum();
                if den > 0.0 {
                    (num / den).sqrt()
                } else {
                    f32::NAN
                }
            })
            .collect();
        out.push((of, rel));
    }
    out
}

/// Ticks by their `tick` counter.
pub type TickIndex<'a> = std::collections::HashMap<u64, &'a xnav_proto::record::TickRecord>;

fn exact_section(h: &mut String, d: &LogData) {
    let by_tick: TickIndex<'_> = d.ticks.iter().map(|t| (t.tick, t)).collect();
    let dis = exact_disagreement(d, &by_tick);
    h.push_str("<h2>DeepSHAP against exact head Shapley</h2>");
    if dis.is_empty() {
        h.push_str("<p>This log carries no exact head Shapley values (<code>control.exact_head_shapley_hz = 0</code>, or a harness log).</p>\n");
        return;
    }
    let _ = write!(
        h,
        "<p>{} ticks carry exact Shapley values of the 14 head inputs (all 2<sup>14</sup> coalitions, absent = reference). \
Single-pass DeepSHAP approximates them; the relative L2 distance <code>|DeepSHAP - exact| / |exact|</code> per action says where to trust it.</p>\
<table><tr><th>action</th><th>median</th><th>p90</th><th>max</th></tr>",
        dis.len()
    );
    for (a, info) in d.actions.iter().enumerate() {
        let mut v: Vec<f32> = dis
            .iter()
            .filter_map(|(_, r)| r.get(a).copied())
            .filter(|x| x.is_finite())
            .collect();
        if v.is_empty() {
            continue;
        }
        v.sort_by(|x, y| x.total_cmp(y));
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{:.1} %</td><td>{:.1} %</td><td>{:.1} %</td></tr>",
            esc(&info.name),
            100.0 * q(0.5),
            100.0 * q(0.9),
            100.0 * v[v.len() - 1]
        );
    }
    h.push_str("</table>\n");
    // The latest explained tick side by side.
    if let Some(t) = d
        .ticks
        .iter()
        .rev()
        .find(|t| t.exact_of_tick.is_some_and(|of| by_tick.contains_key(&of)))
    {
        let of = t.exact_of_tick.unwrap_or(0);
        let src = by_tick[&of];
        let ex = t.exact_head_shapley.as_deref().unwrap_or(&[]);
        let _ = write!(
            h,
            "<p>Tick {of}, DeepSHAP / exact per head input:</p><table><tr><th>input</th>"
        );
        for a in &d.actions {
            let _ = write!(
                h,
                "<th>{} DeepSHAP</th><th>{} exact</th>",
                esc(&a.name),
                esc(&a.name)
            );
        }
        h.push_str("</tr>");
        for (i, name) in HEAD_INPUT_NAMES.iter().enumerate() {
            let _ = write!(h, "<tr><td>{name}</td>");
            for a in 0..d.actions.len() {
                let deep = src
                    .head_shap
                    .get(a)
                    .and_then(|r| r.get(i))
                    .copied()
                    .unwrap_or(f32::NAN);
                let exv = ex
                    .get(a)
                    .and_then(|r| r.get(i))
                    .copied()
                    .unwrap_or(f32::NAN);
                let _ = write!(h, "<td>{deep:.5}</td><td>{exv:.5}</td>");
            }
            h.push_str("</tr>");
        }
        h.push_str("</table>\n");
    }
}

/// The whole page.
pub fn page(d: &LogData, sel: &Selection, log: &Path, figs: &[FigureOut]) -> String {
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
<title>xnav report: {}</title><style>{STYLE}</style></head><body>\n",
        esc(&log.display().to_string())
    );
    let _ = writeln!(
        h,
        "<h1>xnav flight report</h1><p>Log <code>{}</code>: {} drawable ticks in {} episode(s), {} file(s).</p>",
        esc(&log.display().to_string()),
        d.ticks.len(),
        d.episode_ids().len(),
        d.files.len()
    );

    // Damage first: a reviewer must see it before trusting the figures.
    if d.truncated || d.bad_frames > 0 || d.undecodable > 0 || d.malformed_ticks > 0 {
        h.push_str("<div class=\"note\"><b>This log is incomplete.</b><ul>");
        for dm in &d.damage {
            let _ = write!(
                h,
                "<li><code>{}</code> at byte {}: {}</li>",
                esc(&dm.path.display().to_string()),
                dm.offset,
                match dm.kind {
                    xnav_proto::recorder::DamageKind::Torn =>
                        "the file ends inside a record (writer stopped mid-write); reading of this file ends here",
                    xnav_proto::recorder::DamageKind::BadLength =>
                        "damaged record length; reading of this file ends here",
                    xnav_proto::recorder::DamageKind::BadCrc =>
                        "damaged record (CRC mismatch); reading of this file ends here",
                    xnav_proto::recorder::DamageKind::Undecodable =>
                        "an intact record this build cannot decode (skipped)",
                }
            );
        }
        if d.malformed_ticks > 0 {
            let _ = write!(
                h,
                "<li>{} tick(s) left out with wrong field sizes; first: {}</li>",
                d.malformed_ticks,
                esc(d.malformed_reason.as_deref().unwrap_or(""))
            );
        }
        h.push_str("</ul></div>\n");
    }

    // Provenance.
    h.push_str("<h2>Log</h2><table>");
    let row = |h: &mut String, k: &str, v: String| {
        let _ = write!(h, "<tr><th>{}</th><td>{}</td></tr>", esc(k), esc(&v));
    };
    match &d.meta {
        Some(m) => {
            row(&mut h, "writer", format!("{} {}", m.writer, m.version));
            row(&mut h, "model", m.model_path.clone());
            row(&mut h, "control rate", format!("{} Hz", m.rate_hz));
            row(
                &mut h,
                "depth input stored",
                match m.input_decimation {
                    0 => "never".into(),
                    1 => "every tick".into(),
                    n => format!("every {n} ticks"),
                },
            );
            row(&mut h, "start (Unix µs)", m.start_unix_us.to_string());
            if let Some(p) = d.model_meta.as_ref().map(|mm| &mm.provenance) {
                if !p.is_empty() {
                    row(
                        &mut h,
                        "model provenance",
                        serde_json::to_string(p).unwrap_or_default(),
                    );
                }
            }
        }
        None => row(
            &mut h,
            "meta",
            "no Meta record: action ranges are the paper's defaults".into(),
        ),
    }
    let acts: Vec<String> = d
        .actions
        .iter()
        .map(|a| format!("{} {}..{} {}", a.name, a.low, a.high, a.unit))
        .collect();
    row(&mut h, "actions", acts.join(", "));
    let files: Vec<String> = d.files.iter().map(|f| f.display().to_string()).collect();
    row(&mut h, "files", files.join(", "));
    h.push_str("</table>\n");

    // Episodes.
    if !d.episodes.is_empty() {
        h.push_str("<h2>Episodes</h2><table><tr><th>episode</th><th>seed</th><th>outcome</th><th>time (s)</th><th>path (m)</th><th>closest obstacle (m)</th><th>smoothness</th></tr>");
        for e in &d.episodes {
            let _ = write!(
                h,
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{:.1}</td><td>{:.1}</td><td>{:.2}</td><td>{:.3}</td></tr>",
                e.episode,
                e.seed,
                esc(&e.outcome),
                e.time_s,
                e.path_m,
                e.min_obstacle_m,
                e.smoothness
            );
        }
        h.push_str("</table>\n");
    }

    let _ = writeln!(
        h,
        "<p>Local figures: episode {}, {}.</p>",
        sel.episode,
        esc(&sel.why)
    );

    for f in figs {
        let _ = write!(h, "<h2>{}</h2>", esc(&f.title));
        match &f.file {
            Some(file) => {
                let _ = writeln!(
                    h,
                    "<figure><a href=\"{0}\"><img src=\"{0}\" alt=\"{1}\"></a><figcaption>{2}</figcaption></figure>",
                    esc(file),
                    esc(&f.title),
                    esc(&f.caption)
                );
            }
            None => {
                let _ = writeln!(
                    h,
                    "<div class=\"skip\">{}</div>",
                    esc(&format!(
                        "Not drawn: {}",
                        f.skipped.as_deref().unwrap_or("unknown reason")
                    ))
                );
            }
        }
    }

    // The numbers behind the summary plot, for reading and diffing.
    let mean = global::mean_abs_shap(&d.ticks);
    h.push_str("<h2>Mean |SHAP| per head input and action</h2><table><tr><th>input</th>");
    for a in &d.actions {
        let _ = write!(h, "<th>{}</th>", esc(&a.name));
    }
    h.push_str("</tr>");
    for i in 0..HEAD_INPUTS {
        let _ = write!(h, "<tr><td>{}</td>", HEAD_INPUT_NAMES[i]);
        for m in mean.iter() {
            let _ = write!(h, "<td>{:.5}</td>", m[i]);
        }
        h.push_str("</tr>");
    }
    h.push_str("</table>\n");

    exact_section(&mut h, d);

    if !d.events.is_empty() {
        h.push_str("<h2>Events</h2><table><tr><th>t (s)</th><th>event</th><th>detail</th></tr>");
        for e in d.events.iter().take(200) {
            let _ = write!(
                h,
                "<tr><td>{:.3}</td><td>{}</td><td>{}</td></tr>",
                e.t_us as f64 * 1e-6,
                esc(&e.name),
                esc(&e.detail)
            );
        }
        if d.events.len() > 200 {
            let _ = write!(
                h,
                "<tr><td colspan=\"3\">... {} more</td></tr>",
                d.events.len() - 200
            );
        }
        h.push_str("</table>\n");
    }
    h.push_str("</body></html>\n");
    h
}
