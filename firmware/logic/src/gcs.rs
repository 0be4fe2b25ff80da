//! Explanations to the ground station, so QGroundControl shows why the drone does what
//! it does: the sentence as STATUSTEXT when it changes (rate-limited, chunked when longer
//! than 50 bytes), and the head SHAP values as NAMED_VALUE_FLOAT (plottable in QGC's
//! MAVLink inspector) or one DEBUG_FLOAT_ARRAY, at a configured rate.
//!
//! Allocation-free: called from the control loop every tick with the tick's explanation;
//! frames are handed to a caller's sink (in the daemon, its link's `try_send`).
//!
//! NAMED_VALUE_FLOAT names (≤ 10 chars): `s<action>_<input>` with action `v` (forward
//! speed), `z` (vertical speed) or `y` (yaw rate), and input `dxy`, `dz`, `xi`, `vxy`,
//! `vz`, `yr` (the six state features) or `cnn` (the sum over the 8 CNN features: the
//! depth image's share). E.g. `sy_xi` = how much the angle to the goal drove the turn.
//! DEBUG_FLOAT_ARRAY `xnav_shap` (array id 1) carries all 3 x 14 head SHAP values,
//! row-major `[action][head input]` in [`xnav_policy::HEAD_INPUT_NAMES`] order.

use mavlink::dialects::common::MavSeverity;
use serde::{Deserialize, Serialize};
use xnav_policy::{
    ActionKind, ActionSet, CNN_FEATURES, HEAD_INPUTS, MAX_ACTIONS, STATE_LEN, TEXT_CAP,
};

use xnav_proto::mav::{Encoder, OutFrame, STATUSTEXT_LEN};

/// How the SHAP values go out.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShapOutput {
    /// Not at all.
    Off,
    /// 21 NAMED_VALUE_FLOAT messages (3 actions x (6 state features + CNN sum)).
    NamedValueFloat,
    /// One DEBUG_FLOAT_ARRAY with all 42 values.
    DebugFloatArray,
}

/// The `[gcs]` section of the configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GcsConfig {
    /// Send the explanation sentence as STATUSTEXT when it changes.
    pub statustext: bool,
    /// At most one sentence per this many seconds (a changed sentence waits, and the
    /// newest one is sent when the interval is over).
    pub statustext_min_interval_s: f32,
    /// `MAV_SEVERITY` of the sentence (0 emergency .. 7 debug; 6 = info).
    pub statustext_severity: u8,
    /// `off`, `named_value_float` or `debug_float_array`.
    pub shap: ShapOutput,
    /// Rate of the SHAP values (Hz).
    pub shap_hz: f32,
    /// Most GCS frames sent in one tick (spreads NAMED_VALUE_FLOAT bursts over ticks so
    /// the link queue always has room for the setpoint).
    pub max_frames_per_tick: u32,
}

impl Default for GcsConfig {
    fn default() -> Self {
        Self {
            statustext: true,
            statustext_min_interval_s: 1.0,
            statustext_severity: 6,
            shap: ShapOutput::NamedValueFloat,
            shap_hz: 2.0,
            max_frames_per_tick: 4,
        }
    }
}

impl GcsConfig {
    /// Check every field; errors name it (`gcs.shap_hz: ...`).
    pub fn validate(&self) -> anyhow::Result<()> {
        let ok = |v: f32, lo: f32, hi: f32| v.is_finite() && v >= lo && v <= hi;
        if !ok(self.statustext_min_interval_s, 0.1, 600.0) {
            anyhow::bail!(
                "gcs.statustext_min_interval_s: {} is outside 0.1..600",
                self.statustext_min_interval_s
            );
        }
        if self.statustext_severity > 7 {
            anyhow::bail!(
                "gcs.statustext_severity: {} is not a MAV_SEVERITY (0..7)",
                self.statustext_severity
            );
        }
        if !ok(self.shap_hz, 0.1, 20.0) {
            anyhow::bail!("gcs.shap_hz: {} is outside 0.1..20", self.shap_hz);
        }
        if !(1..=16).contains(&self.max_frames_per_tick) {
            anyhow::bail!(
                "gcs.max_frames_per_tick: {} is outside 1..16",
                self.max_frames_per_tick
            );
        }
        Ok(())
    }
}

/// Longest sentence sent (bytes); longer ones are cut.
const MAX_TEXT: usize = TEXT_CAP;
/// Values per NAMED_VALUE_FLOAT round: per action, 6 state features + the CNN sum.
const NAMED_PER_ACTION: usize = STATE_LEN + 1;
const NAMED_TOTAL: usize = MAX_ACTIONS * NAMED_PER_ACTION;

/// The row of [`NAMED_VALUE_NAMES`] for an output: a 2-action model sends `sv_*` and
/// `sy_*` (no `sz_*`: its height is held, not commanded).
pub fn named_value_row(kind: ActionKind) -> usize {
    match kind {
        ActionKind::VXy => 0,
        ActionKind::Vz => 1,
        ActionKind::YawRate => 2,
    }
}

/// NAMED_VALUE_FLOAT names, `[forward, vertical, yaw][6 state features, cnn]`.
pub const NAMED_VALUE_NAMES: [[&str; NAMED_PER_ACTION]; MAX_ACTIONS] = [
    [
        "sv_dxy", "sv_dz", "sv_xi", "sv_vxy", "sv_vz", "sv_yr", "sv_cnn",
    ],
    [
        "sz_dxy", "sz_dz", "sz_xi", "sz_vxy", "sz_vz", "sz_yr", "sz_cnn",
    ],
    [
        "sy_dxy", "sy_dz", "sy_xi", "sy_vxy", "sy_vz", "sy_yr", "sy_cnn",
    ],
];

/// DEBUG_FLOAT_ARRAY name and id for the SHAP values.
pub const DEBUG_ARRAY_NAME: &str = "xnav_shap";
/// DEBUG_FLOAT_ARRAY id for the SHAP values.
pub const DEBUG_ARRAY_ID: u16 = 1;

/// Sends explanations to the GCS; one per daemon, fed every tick.
pub struct Gcs {
    cfg: GcsConfig,
    severity: MavSeverity,
    /// The newest sentence seen.
    text: heapless::Vec<u8, MAX_TEXT>,
    /// The last sentence sent: a sentence goes out only if it differs from this one.
    sent: heapless::Vec<u8, MAX_TEXT>,
    last_text_us: Option<u64>,
    statustext_id: u16,
    next_shap_us: u64,
    /// A NAMED_VALUE_FLOAT round in progress: its values and the next index.
    round: [f32; NAMED_TOTAL],
    round_next: usize,
    frames_sent: u64,
    frames_refused: u64,
}

fn severity(v: u8) -> MavSeverity {
    match v {
        0 => MavSeverity::MAV_SEVERITY_EMERGENCY,
        1 => MavSeverity::MAV_SEVERITY_ALERT,
        2 => MavSeverity::MAV_SEVERITY_CRITICAL,
        3 => MavSeverity::MAV_SEVERITY_ERROR,
        4 => MavSeverity::MAV_SEVERITY_WARNING,
        5 => MavSeverity::MAV_SEVERITY_NOTICE,
        6 => MavSeverity::MAV_SEVERITY_INFO,
        _ => MavSeverity::MAV_SEVERITY_DEBUG,
    }
}

impl Gcs {
    /// A sender with nothing sent yet.
    pub fn new(cfg: &GcsConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            severity: severity(cfg.statustext_severity),
            text: heapless::Vec::new(),
            sent: heapless::Vec::new(),
            last_text_us: None,
            statustext_id: 0,
            next_shap_us: 0,
            round: [0.0; NAMED_TOTAL],
            round_next: NAMED_TOTAL,
            frames_sent: 0,
            frames_refused: 0,
        }
    }

    /// Frames handed to the sink and accepted by it.
    pub fn frames_sent(&self) -> u64 {
        self.frames_sent
    }

    /// Frames the sink refused (queue full).
    pub fn frames_refused(&self) -> u64 {
        self.frames_refused
    }

    /// One tick: maybe a STATUSTEXT (if `sentence` changed and the interval allows), maybe
    /// SHAP values (if due). `sink` gets each frame and says whether it was taken.
    /// Returns the number of frames produced.
    pub fn tick(
        &mut self,
        now_us: u64,
        sentence: &str,
        set: ActionSet,
        head_shap: &[[f32; HEAD_INPUTS]; MAX_ACTIONS],
        enc: &mut Encoder,
        mut sink: impl FnMut(&OutFrame) -> bool,
    ) -> usize {
        let mut budget = self.cfg.max_frames_per_tick as usize;
        let n_act = set.len();
        let named_total = n_act * NAMED_PER_ACTION;
        let mut produced = 0;
        let mut out = OutFrame::new();
        let mut emit = |this: &mut Self, f: &OutFrame| {
            if sink(f) {
                this.frames_sent += 1;
            } else {
                this.frames_refused += 1;
            }
        };

        if self.cfg.statustext {
            let bytes = &sentence.as_bytes()[..sentence.len().min(MAX_TEXT)];
            if bytes != self.text.as_slice() {
                self.text.clear();
                // Cannot fail: `bytes` is at most the capacity.
                let _ = self.text.extend_from_slice(bytes);
            }
            // A sentence that flickered and came back before it could be sent is not news.
            let pending = !self.text.is_empty() && self.text != self.sent;
            let interval_us = (self.cfg.statustext_min_interval_s as f64 * 1e6) as u64;
            let due = self
                .last_text_us
                .is_none_or(|t| now_us.saturating_sub(t) >= interval_us);
            if pending && due {
                self.sent = self.text.clone();
                self.last_text_us = Some(now_us);
                let n = self.text.len();
                if n <= STATUSTEXT_LEN {
                    let text = self.text.clone();
                    enc.statustext(self.severity, &text, 0, 0, &mut out);
                    emit(self, &out);
                    produced += 1;
                } else {
                    // MAVLink 2 long STATUSTEXT: same nonzero id on every chunk; a chunk
                    // containing a NUL ends the message, so a text that is an exact
                    // multiple of 50 bytes gets an empty final chunk.
                    self.statustext_id = self.statustext_id.wrapping_add(1).max(1);
                    let id = self.statustext_id;
                    let chunks = n / STATUSTEXT_LEN + 1;
                    let text = self.text.clone();
                    for seq in 0..chunks {
                        let a = seq * STATUSTEXT_LEN;
                        let b = (a + STATUSTEXT_LEN).min(n);
                        enc.statustext(self.severity, &text[a..b], id, seq as u8, &mut out);
                        emit(self, &out);
                        produced += 1;
                    }
                }
                // The sentence is worth its frames, but SHAP waits for the next tick.
                budget = budget.saturating_sub(produced);
            }
        }

        let period_us = (1e6 / self.cfg.shap_hz as f64) as u64;
        match self.cfg.shap {
            ShapOutput::Off => {}
            ShapOutput::DebugFloatArray => {
                if budget > 0 && now_us >= self.next_shap_us {
                    self.next_shap_us = now_us + period_us;
                    let mut values = [0f32; MAX_ACTIONS * HEAD_INPUTS];
                    for (a, row) in head_shap.iter().enumerate().take(n_act) {
                        values[a * HEAD_INPUTS..(a + 1) * HEAD_INPUTS].copy_from_slice(row);
                    }
                    enc.debug_float_array(
                        DEBUG_ARRAY_NAME,
                        DEBUG_ARRAY_ID,
                        &values[..n_act * HEAD_INPUTS],
                        now_us,
                        &mut out,
                    );
                    emit(self, &out);
                    produced += 1;
                }
            }
            ShapOutput::NamedValueFloat => {
                if self.round_next >= named_total && now_us >= self.next_shap_us {
                    self.next_shap_us = now_us + period_us;
                    // Freeze this tick's values for the whole round so one round is consistent.
                    for (a, row) in head_shap.iter().enumerate().take(n_act) {
                        let base = a * NAMED_PER_ACTION;
                        self.round[base..base + STATE_LEN].copy_from_slice(&row[CNN_FEATURES..]);
                        self.round[base + STATE_LEN] = row[..CNN_FEATURES].iter().sum();
                    }
                    self.round_next = 0;
                }
                let time_boot_ms = (now_us / 1000) as u32;
                while budget > 0 && self.round_next < named_total {
                    let i = self.round_next;
                    let row = named_value_row(set.kinds()[i / NAMED_PER_ACTION]);
                    let name = NAMED_VALUE_NAMES[row][i % NAMED_PER_ACTION];
                    enc.named_value_float(name, self.round[i], time_boot_ms, &mut out);
                    emit(self, &out);
                    produced += 1;
                    budget -= 1;
                    self.round_next += 1;
                }
            }
        }
        produced
    }
}
