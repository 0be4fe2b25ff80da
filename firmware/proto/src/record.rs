//! The flight-record schema: what the daemon (and `sim-harness eval --record`) writes for
//! every tick, and what `xnav replay` and `xnav report` read back.
//!
//! The container (file framing, rotation, crash tolerance) lives in [`crate::recorder`];
//! this module is only the content, so a reader needs nothing but this crate.

use serde::{Deserialize, Deserializer, Serialize};

/// Separator between the safety supervisor's clause and the policy's sentence in a
/// composed sentence (`TickRecord::text` of a tick the supervisor overrode).
pub const POLICY_MARKER: &str = "; policy: ";

/// The handshake state while the policy flies the vehicle: the daemon's name, which the
/// harness's evaluation writes too.
pub const MODE_NAVIGATE: &str = "navigate";

/// What older harness logs wrote for [`MODE_NAVIGATE`]; read as that.
const MODE_NAVIGATE_OLD: &str = "navigating";

/// One record in a flight log.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Record {
    /// First record of every file: who wrote it and with which model.
    Meta(LogMeta),
    /// One control tick.
    Tick(Box<TickRecord>),
    /// Something that happened outside the tick: link, mode, recorder, safety transitions.
    Event(EventRecord),
    /// End of a harness episode (outcome and metrics).
    Episode(EpisodeRecord),
}

/// Provenance of a log file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LogMeta {
    /// `xnavd` or `sim-harness`.
    pub writer: String,
    /// Writer's version (crate version, git commit when known).
    pub version: String,
    /// Path of the model as given in the config.
    pub model_path: String,
    /// The model's metadata document (JSON of `xnav_policy::ModelMeta`).
    pub model_meta: serde_json::Value,
    /// Control rate (Hz).
    pub rate_hz: f32,
    /// Every how many ticks the 80x100 input is stored (1 = every tick; 0 = never).
    pub input_decimation: u32,
    /// Wall-clock start, Unix microseconds.
    pub start_unix_us: u64,
    /// World description when the log comes from the harness (seed, kind, obstacles).
    #[serde(default)]
    pub world: Option<serde_json::Value>,
    /// The policy's inner-loop kernels (`portable` or `fused`), so that `xnav replay`
    /// re-runs the recorded ticks bit for bit; absent in older logs (which name them in
    /// `version`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kernels: Option<String>,
}

/// Everything one tick saw, decided and explained.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TickRecord {
    /// Tick counter since start.
    pub tick: u64,
    /// Monotonic time since start, microseconds.
    pub t_us: u64,
    /// Harness episode index (0 for the daemon).
    #[serde(default)]
    pub episode: u32,
    /// Id of the depth frame used.
    pub frame_id: u32,
    /// Age of that frame at the tick (ms).
    pub frame_age_ms: f32,
    /// Age of the telemetry at the tick (ms).
    pub telemetry_age_ms: f32,
    /// The autopilot's own clock, `time_boot_ms` of the LOCAL_POSITION_NED the tick used:
    /// the key that lines this log up with the autopilot's log of the same flight (PX4
    /// ULog, ArduPilot DataFlash). Absent before the first one and where no autopilot
    /// flies (the harness's in-process evaluation).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub autopilot_time_boot_ms: Option<u32>,
    /// Vehicle position NED (m) and yaw (rad) from telemetry.
    pub pos_ned: [f32; 3],
    /// Vehicle velocity NED (m/s).
    pub vel_ned: [f32; 3],
    /// Heading (rad).
    pub yaw: f32,
    /// Goal NED (m).
    pub goal_ned: [f32; 3],
    /// The six state features fed to the network (network units).
    pub state: [f32; 6],
    /// Nearest valid depth in the frame (m; infinity if none).
    pub depth_min_m: f32,
    /// Mean of the network input image (0..1).
    pub depth_mean: f32,
    /// The 80x100 network input, row-major, when this tick is on the decimation grid.
    #[serde(default)]
    pub depth_input: Option<Vec<f32>>,
    /// Network output (tanh units): 3 values (v_xy, v_z, yaw_rate) or 2 (v_xy, yaw_rate)
    /// for a height-hold model; the rows of `head_shap` and `shap_cam` follow it.
    pub action: Vec<f32>,
    /// Network output for the reference input.
    pub reference_action: Vec<f32>,
    /// The 14 head inputs (8 CNN, 6 state).
    pub head_features: Vec<f32>,
    /// Head DeepSHAP, `[action][14]`.
    pub head_shap: Vec<Vec<f32>>,
    /// SHAP-CAM, `[action][20*25]` row-major.
    pub shap_cam: Vec<Vec<f32>>,
    /// The sentence as shown on the ground station: the policy's own, or
    /// `"<override clause>; policy: <policy sentence>"` when the supervisor overrode it.
    pub text: String,
    /// The policy's own sentence (absent in older logs: see [`TickRecord::policy_sentence`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_text: Option<String>,
    /// The supervisor's clause when it overrode the policy (absent on nominal ticks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub override_text: Option<String>,
    /// What was commanded after safety: `[v_forward m/s, v_down m/s, yaw_rate rad/s]` (body frame).
    pub command: [f32; 3],
    /// Whether a setpoint was actually sent this tick.
    pub sent: bool,
    /// Safety supervisor state: `nominal`, or the rule that overrode the policy.
    pub safety: String,
    /// Handshake/navigation state (`waiting`, `priming`, `requesting`, `navigate`, `pilot`,
    /// ...); older harness logs' `navigating` is read as `navigate`.
    #[serde(deserialize_with = "mode_name")]
    pub mode: String,
    /// Tick duration (µs) and whether the deadline was missed.
    pub tick_us: u32,
    /// Deadline overrun on this tick.
    pub overrun: bool,
    /// Exact head Shapley values, `[action][14]`, of the tick named by `exact_of_tick`
    /// (computed beside the loop, so usually a tick or a few before this one); absent
    /// when none finished since the last record.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exact_head_shapley: Option<Vec<Vec<f32>>>,
    /// The tick whose head inputs `exact_head_shapley` explains.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exact_of_tick: Option<u64>,
}

impl TickRecord {
    /// Set the sentence from its parts: [`TickRecord::text`] as shown (the policy's sentence,
    /// behind the override clause when there is one) and the parts as their own fields.
    /// The one way every writer composes it.
    pub fn set_sentence(&mut self, override_clause: Option<&str>, policy: &str) {
        self.text = match override_clause {
            Some(c) => format!("{c}{POLICY_MARKER}{policy}"),
            None => policy.to_string(),
        };
        self.policy_text = Some(policy.to_string());
        self.override_text = override_clause.map(str::to_string);
    }

    /// The policy's own sentence: [`TickRecord::policy_text`], or for logs written before
    /// it existed, the part of `text` after [`POLICY_MARKER`] (all of it on nominal ticks).
    pub fn policy_sentence(&self) -> &str {
        if let Some(p) = &self.policy_text {
            return p;
        }
        if self.safety == "nominal" || self.safety.is_empty() {
            return &self.text;
        }
        match self.text.find(POLICY_MARKER) {
            Some(i) => &self.text[i + POLICY_MARKER.len()..],
            None => &self.text,
        }
    }

    /// Copy the explanation of one tick in from the engine's fixed rows: the first
    /// `n_actions` rows of each per-action array (the model's action count), the head inputs,
    /// and the exact Shapley values with the tick they explain when some finished. The one
    /// conversion the daemon's recorder and the harness's evaluation share.
    #[allow(clippy::too_many_arguments)]
    pub fn set_explanation<const H: usize, const C: usize>(
        &mut self,
        n_actions: usize,
        action: &[f32],
        reference_action: &[f32],
        head_features: &[f32],
        head_shap: &[[f32; H]],
        shap_cam: &[[f32; C]],
        exact: Option<(u64, &[[f32; H]])>,
    ) {
        let n = n_actions.min(action.len());
        let rows = |r: &[[f32; H]]| r[..n.min(r.len())].iter().map(|x| x.to_vec()).collect();
        self.action = action[..n].to_vec();
        self.reference_action = reference_action[..n.min(reference_action.len())].to_vec();
        self.head_features = head_features.to_vec();
        self.head_shap = rows(head_shap);
        self.shap_cam = shap_cam[..n.min(shap_cam.len())]
            .iter()
            .map(|r| r.to_vec())
            .collect();
        self.exact_head_shapley = exact.map(|(_, e)| rows(e));
        self.exact_of_tick = exact.map(|(t, _)| t);
    }
}

/// A tick's `mode`, with the older harness name of [`MODE_NAVIGATE`] read as that.
fn mode_name<'de, D: Deserializer<'de>>(d: D) -> Result<String, D::Error> {
    let m = String::deserialize(d)?;
    Ok(if m == MODE_NAVIGATE_OLD {
        MODE_NAVIGATE.to_string()
    } else {
        m
    })
}

/// An event outside the regular tick stream.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EventRecord {
    /// Monotonic time since start, microseconds.
    pub t_us: u64,
    /// Short machine-readable name: `link_up`, `link_lost`, `mode`, `pilot_override`, `records_dropped`, ...
    pub name: String,
    /// Human-readable detail.
    pub detail: String,
}

/// Name of the event that ties the setpoints' `time_boot_ms` to the log's tick clock.
pub const CLOCK_SYNC_EVENT: &str = "clock_sync";

impl EventRecord {
    /// The `clock_sync` event's offset, `time_boot_ms - t_us / 1000` (ms): a setpoint
    /// stamped `time_boot_ms = b` was made by the tick released at `t_us = (b - offset) *
    /// 1000` (to the millisecond `time_boot_ms` is cut to). `None` for any other event or
    /// a detail that does not parse.
    pub fn clock_sync_offset_ms(&self) -> Option<f64> {
        if self.name != CLOCK_SYNC_EVENT {
            return None;
        }
        let num = |key: &str| -> Option<f64> {
            self.detail
                .split_whitespace()
                .find_map(|w| w.strip_prefix(key))
                .and_then(|v| v.parse().ok())
        };
        Some(num("time_boot_ms=")? - num("t_us=")? / 1000.0)
    }
}

/// The first `clock_sync` offset in a log (see [`EventRecord::clock_sync_offset_ms`]).
pub fn clock_sync_offset_ms(records: &[Record]) -> Option<f64> {
    records.iter().find_map(|r| match r {
        Record::Event(e) => e.clock_sync_offset_ms(),
        _ => None,
    })
}

/// Outcome and metrics of one harness episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Episode index in the run.
    pub episode: u32,
    /// Seed that made the world and goal.
    pub seed: u64,
    /// `success`, `crash`, `timeout`, `out_of_area`.
    pub outcome: String,
    /// Simulated duration (s).
    pub time_s: f32,
    /// Flown path length (m).
    pub path_m: f32,
    /// Closest approach to any obstacle (m).
    pub min_obstacle_m: f32,
    /// Mean absolute change of the command between ticks (smoothness).
    pub smoothness: f32,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clock_sync_offset_is_read_from_its_event_only() {
        let ev = |name: &str, detail: &str| EventRecord {
            t_us: 0,
            name: name.into(),
            detail: detail.into(),
        };
        let e = ev(CLOCK_SYNC_EVENT, "time_boot_ms=2234 t_us=1000000");
        assert_eq!(e.clock_sync_offset_ms(), Some(1234.0));
        assert_eq!(
            ev("mode", "time_boot_ms=2234 t_us=1000000").clock_sync_offset_ms(),
            None
        );
        assert_eq!(
            ev(CLOCK_SYNC_EVENT, "time_boot_ms=x t_us=1").clock_sync_offset_ms(),
            None
        );
        let log = [Record::Event(ev("link_up", "")), Record::Event(e)];
        assert_eq!(clock_sync_offset_ms(&log), Some(1234.0));
    }

    #[test]
    fn the_sentence_parts_are_fields_and_older_logs_still_split() {
        let mut t = TickRecord {
            safety: "depth_stale".into(),
            ..TickRecord::default()
        };
        t.set_sentence(Some("holding: depth frame stale (230 ms)"), "speed up");
        assert_eq!(
            t.text,
            "holding: depth frame stale (230 ms); policy: speed up"
        );
        assert_eq!(t.policy_sentence(), "speed up");
        assert_eq!(
            t.override_text.as_deref(),
            Some("holding: depth frame stale (230 ms)")
        );
        // A log from before the parts were fields: only the joined sentence.
        t.policy_text = None;
        t.override_text = None;
        assert_eq!(t.policy_sentence(), "speed up");
        t.safety = "nominal".into();
        t.text = "speed up".into();
        assert_eq!(t.policy_sentence(), "speed up");
    }

    #[test]
    fn the_autopilot_clock_is_kept_and_older_logs_read_without_it() {
        let t = TickRecord {
            autopilot_time_boot_ms: Some(4_294_967_295),
            ..TickRecord::default()
        };
        let v = serde_json::to_value(&t).unwrap();
        assert_eq!(v["autopilot_time_boot_ms"], 4_294_967_295u32);
        assert_eq!(serde_json::from_value::<TickRecord>(v.clone()).unwrap(), t);
        // A log from before the field (and a harness tick, which has none): absent, None.
        let mut old = v;
        old.as_object_mut()
            .unwrap()
            .remove("autopilot_time_boot_ms");
        let t: TickRecord = serde_json::from_value(old).unwrap();
        assert_eq!(t.autopilot_time_boot_ms, None);
        let none = serde_json::to_value(TickRecord::default()).unwrap();
        assert!(none.get("autopilot_time_boot_ms").is_none());
    }

    #[test]
    fn the_older_harness_mode_name_reads_as_the_daemons() {
        let mut v = serde_json::to_value(TickRecord::default()).unwrap();
        v["mode"] = "navigating".into();
        let t: TickRecord = serde_json::from_value(v.clone()).unwrap();
        assert_eq!(t.mode, MODE_NAVIGATE);
        v["mode"] = "goal_hold".into();
        let t: TickRecord = serde_json::from_value(v).unwrap();
        assert_eq!(t.mode, "goal_hold");
    }
}
