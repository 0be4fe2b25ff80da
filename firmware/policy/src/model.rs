//! Loading the actor from ONNX (both PyTorch exporters) into fixed-size weights, and the
//! metadata that travels with it (action ranges, input scaling, reference input).

use serde::{Deserialize, Serialize};

/// One output of the actor: what it commands and how tanh units map to physical units.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpec {
    /// Short name: `v_xy`, `v_z`, `yaw_rate`.
    pub name: String,
    /// Physical unit of `low`/`high`: `m/s` or `rad/s`.
    pub unit: String,
    /// Physical value at tanh = -1.
    pub low: f32,
    /// Physical value at tanh = +1.
    pub high: f32,
    /// Half-width of the "keep / hold" band around the reference action, tanh units (text).
    pub text_delta: f32,
}

/// How telemetry is scaled into the six 0..1 state features (see [`crate::features`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateScale {
    /// Horizontal distance that maps to 1 (m; paper: 70).
    pub d_xy_max: f32,
    /// d_z span: `d_z/d_z_span + 0.5` (m; paper: 10).
    pub d_z_span: f32,
    /// d_z clip (m; paper: 5).
    pub d_z_clip: f32,
    /// Horizontal speed that maps to 1 (m/s).
    pub v_xy_max: f32,
    /// Vertical speed limit: `v_z/(2 v_z_max) + 0.5` (m/s).
    pub v_z_max: f32,
    /// Yaw rate limit: `r/(2 r_max) + 0.5` (rad/s).
    pub yaw_rate_max: f32,
}

impl StateScale {
    /// Every scale is a divisor of a state feature: it must be a positive finite number.
    /// One check for every place a scale comes from (model metadata, harness episode files).
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("d_xy_max", self.d_xy_max),
            ("d_z_span", self.d_z_span),
            ("d_z_clip", self.d_z_clip),
            ("v_xy_max", self.v_xy_max),
            ("v_z_max", self.v_z_max),
            ("yaw_rate_max", self.yaw_rate_max),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("state_scale.{name} {v} is not a positive number"));
            }
        }
        Ok(())
    }
}

/// The metadata document stored as JSON under the ONNX `metadata_props` key `xnav`
/// (or in a sidecar `<model>.xnav.json`): everything about the model that is not weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelMeta {
    /// Format tag, `xnav-actor/1`.
    pub format: String,
    /// The three actions in output order.
    pub actions: Vec<ActionSpec>,
    /// Depth (m) that maps to 0 in the input image; nearer is `1 - d/depth_max_m`.
    pub depth_max_m: f32,
    /// State feature scaling.
    pub state_scale: StateScale,
    /// Reference depth image (row-major 80x100, network units) for DeepSHAP.
    pub reference_depth: Vec<f32>,
    /// Reference state (network units) for DeepSHAP.
    pub reference_state: Vec<f32>,
    /// Free-form provenance: training commit, date, seeds, exporter.
    #[serde(default)]
    pub provenance: serde_json::Map<String, serde_json::Value>,
}

/// Why a model file was refused: each variant names the problem for the operator.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// Anything the loader refuses, with a message that says what and where.
    #[error("{0}")]
    Invalid(String),
}

/// Output order the firmware interprets: forward speed, vertical speed (up), yaw rate.
pub const ACTION_NAMES: [&str; crate::ACTIONS] = ["v_xy", "v_z", "yaw_rate"];

/// The metadata format this firmware understands.
pub const META_FORMAT: &str = "xnav-actor/1";

/// The `metadata_props` key holding the metadata document.
pub const META_KEY: &str = "xnav";

impl ModelMeta {
    /// Parse and validate a metadata document; `source` names where it came from in errors.
    pub fn from_json(text: &str, source: &str) -> Result<ModelMeta, ModelError> {
        let meta: ModelMeta = serde_json::from_str(text)
            .map_err(|e| ModelError::Invalid(format!("{source}: invalid xnav metadata: {e}")))?;
        meta.validate()
            .map_err(|e| ModelError::Invalid(format!("{source}: invalid xnav metadata: {e}")))?;
        Ok(meta)
    }

    /// Check every field the firmware relies on; the message names the first bad field.
    pub fn validate(&self) -> Result<(), String> {
        if self.format != META_FORMAT {
            return Err(format!(
                "format is {:?}, this firmware reads {META_FORMAT:?}",
                self.format
            ));
        }
        if self.actions.len() != crate::ACTIONS {
            return Err(format!(
                "{} actions, the actor has {}",
                self.actions.len(),
                crate::ACTIONS
            ));
        }
        for (i, (a, want)) in self.actions.iter().zip(ACTION_NAMES).enumerate() {
            if a.name != want {
                return Err(format!(
                    "actions[{i}].name is {:?}, expected {want:?}",
                    a.name
                ));
            }
            if !(a.low.is_finite() && a.high.is_finite() && a.low < a.high) {
                return Err(format!(
                    "actions[{i}] ({}) range {}..{} is not a finite increasing range",
                    a.name, a.low, a.high
                ));
            }
            if !(a.text_delta.is_finite() && a.text_delta >= 0.0 && a.text_delta < 2.0) {
                return Err(format!(
                    "actions[{i}] ({}) text_delta {} is not in 0..2 (tanh units)",
                    a.name, a.text_delta
                ));
            }
        }
        if !(self.depth_max_m.is_finite() && self.depth_max_m > 0.0) {
            return Err(format!(
                "depth_max_m {} is not a positive distance",
                self.depth_max_m
            ));
        }
        self.state_scale.validate()?;
        if self.reference_depth.len() != crate::DEPTH_LEN {
            return Err(format!(
                "reference_depth has {} values, expected {} (80x100)",
                self.reference_depth.len(),
                crate::DEPTH_LEN
            ));
        }
        if let Some(i) = self
            .reference_depth
            .iter()
            .position(|v| !(v.is_finite() && (0.0..=1.0).contains(v)))
        {
            return Err(format!(
                "reference_depth[{i}] = {} is not in 0..1",
                self.reference_depth[i]
            ));
        }
        if self.reference_state.len() != crate::STATE_LEN {
            return Err(format!(
                "reference_state has {} values, expected {}",
                self.reference_state.len(),
                crate::STATE_LEN
            ));
        }
        if let Some(i) = self
            .reference_state
            .iter()
            .position(|v| !(v.is_finite() && (0.0..=1.0).contains(v)))
        {
            return Err(format!(
                "reference_state[{i}] = {} is not in 0..1",
                self.reference_state[i]
            ));
        }
        Ok(())
    }
}
