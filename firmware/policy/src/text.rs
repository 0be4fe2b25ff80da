//! The explanation sentence: one clause per action (below / within / above a band around
//! the reference action) with its main driver(s) in words, built into the fixed-capacity
//! [`Explanation::text`](crate::Explanation) without allocation.

use core::fmt::Write;

use crate::model::{ActionKind, ModelMeta};
use crate::{Explanation, CNN_FEATURES, HEAD_INPUTS};

/// Where a CNN feature's change from the reference sits in the image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Region {
    /// 3x3 grid cell, `row * 3 + col` (row 0 = upper, col 0 = left).
    pub cell: u8,
    /// The feature rose above the reference (something nearer than the reference scene).
    pub nearer: bool,
}

impl Region {
    /// "lower left", "centre", "upper right", ... of the image.
    pub fn words(&self) -> &'static str {
        const NAMES: [&str; 9] = [
            "upper left",
            "upper centre",
            "upper right",
            "left",
            "centre",
            "right",
            "lower left",
            "lower centre",
            "lower right",
        ];
        NAMES[(self.cell as usize).min(8)]
    }
}

/// The words for the three bands of an action: below, within, above the reference.
/// A height-hold model has no vertical-speed output, so its sentence has no altitude clause.
pub fn band_words(kind: ActionKind) -> [&'static str; 3] {
    match kind {
        ActionKind::VXy => ["slow down", "keep speed", "speed up"],
        ActionKind::Vz => ["descend", "hold altitude", "climb"],
        ActionKind::YawRate => ["turn left", "hold heading", "turn right"],
    }
}

/// The six state features in words, head order.
pub const STATE_WORDS: [&str; 6] = [
    "the distance to the goal",
    "the height above the goal",
    "the angle to the goal",
    "the speed",
    "the vertical speed",
    "the yaw rate",
];

/// Band of one action: 0 below, 1 within ±delta, 2 above the reference action.
pub fn band(action: f32, reference: f32, delta: f32) -> usize {
    let d = action - reference;
    if d < -delta {
        0
    } else if d > delta {
        2
    } else {
        1
    }
}

/// A second driver is named when it is at least this fraction of the first.
const SECOND_DRIVER: f32 = 0.5;

fn driver(w: &mut impl Write, k: usize, regions: &[Region; CNN_FEATURES]) -> core::fmt::Result {
    if k < CNN_FEATURES {
        let r = regions[k];
        let what = if r.nearer {
            "an obstacle"
        } else {
            "open space"
        };
        write!(w, "{what} in the {} of the image", r.words())
    } else {
        w.write_str(STATE_WORDS[k - CNN_FEATURES])
    }
}

fn same_words(a: usize, b: usize, regions: &[Region; CNN_FEATURES]) -> bool {
    a < CNN_FEATURES && b < CNN_FEATURES && regions[a] == regions[b]
}

/// The top two features pushing action `a` in direction `sign` (+1 up, -1 down).
fn top_drivers(shap: &[f32; HEAD_INPUTS], sign: f32) -> [Option<(usize, f32)>; 2] {
    let mut best: [Option<(usize, f32)>; 2] = [None, None];
    for (i, &s) in shap.iter().enumerate() {
        let v = s * sign;
        if v.is_nan() || v <= 0.0 {
            continue;
        }
        match best {
            [None, _] => best[0] = Some((i, v)),
            [Some((_, b0)), _] if v > b0 => {
                best[1] = best[0];
                best[0] = Some((i, v));
            }
            [_, None] => best[1] = Some((i, v)),
            [_, Some((_, b1))] if v > b1 => best[1] = Some((i, v)),
            _ => {}
        }
    }
    best
}

fn write_sentence(
    w: &mut impl Write,
    meta: &ModelMeta,
    e: &Explanation,
    regions: &[Region; CNN_FEATURES],
    max_drivers: usize,
) -> core::fmt::Result {
    for (a, kind) in e.set.kinds().iter().enumerate() {
        let band_words = band_words(*kind);
        let delta = meta.actions.get(a).map(|s| s.text_delta).unwrap_or(0.0);
        let b = band(e.action[a], e.reference_action[a], delta);
        let mut words = band_words[b];
        if a > 0 {
            w.write_str("; ")?;
        }
        let mut cap = [0u8; 16];
        if a == 0 {
            // Capitalise the sentence's first letter (all band words are ASCII).
            let n = words.len().min(cap.len());
            cap[..n].copy_from_slice(&words.as_bytes()[..n]);
            cap[0] = cap[0].to_ascii_uppercase();
            words = core::str::from_utf8(&cap[..n]).unwrap_or(words);
        }
        w.write_str(words)?;
        if b == 1 {
            continue;
        }
        let sign = if b == 2 { 1.0 } else { -1.0 };
        let [first, second] = top_drivers(&e.head_shap[a], sign);
        if let Some((k0, v0)) = first {
            w.write_str(", mainly because of ")?;
            driver(w, k0, regions)?;
            if let Some((k1, v1)) = second {
                if max_drivers > 1 && v1 >= SECOND_DRIVER * v0 && !same_words(k0, k1, regions) {
                    w.write_str(" and ")?;
                    driver(w, k1, regions)?;
                }
            }
        }
    }
    w.write_char('.')
}

/// Fill `e.text` from `e.action`, `e.reference_action` and `e.head_shap`.
///
/// Up to two drivers per clause; if that does not fit in [`crate::TEXT_CAP`] bytes, one
/// driver per clause (always fits: the longest such sentence is ~225 bytes).
pub(crate) fn sentence(meta: &ModelMeta, e: &mut Explanation, regions: &[Region; CNN_FEATURES]) {
    let mut text = core::mem::take(&mut e.text);
    text.clear();
    if write_sentence(&mut text, meta, e, regions, 2).is_err() {
        text.clear();
        if write_sentence(&mut text, meta, e, regions, 1).is_err() {
            text.clear();
            let _ = text.push_str("(explanation too long)");
        }
    }
    e.text = text;
}
