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
