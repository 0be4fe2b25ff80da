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

impl ActionSpec {
    /// The physical value of a network output `t` in tanh units (clamped to -1..1):
    /// `low + (t+1)/2 (high-low)`. The one mapping every consumer uses ([`ModelMeta::command`]
    /// for the vehicle, `Policy::to_physical` for reports), so what is evaluated is what flies.
    pub fn to_physical(&self, t: f32) -> f32 {
        let t = t.clamp(-1.0, 1.0);
        self.low + (t + 1.0) * 0.5 * (self.high - self.low)
    }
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
    /// The actions in output order: `v_xy, v_z, yaw_rate` or `v_xy, yaw_rate` (height held).
    pub actions: Vec<ActionSpec>,
    /// Depth (m) that maps to 0 in the input image; nearer is `1 - d/depth_max_m`.
    pub depth_max_m: f32,
    /// State feature scaling.
    pub state_scale: StateScale,
    /// Height (m above the take-off ground) the controller holds for a model without a
    /// `v_z` output; absent for a model that commands its vertical speed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hold_height_m: Option<f32>,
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

/// What one network output commands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActionKind {
    /// Forward speed (m/s, body frame).
    VXy,
    /// Vertical speed, up positive (m/s).
    Vz,
    /// Yaw rate, clockwise seen from above positive (rad/s).
    YawRate,
}

impl ActionKind {
    /// The metadata name of the output.
    pub fn name(self) -> &'static str {
        match self {
            ActionKind::VXy => "v_xy",
            ActionKind::Vz => "v_z",
            ActionKind::YawRate => "yaw_rate",
        }
    }
}

/// The output layouts the firmware flies, told apart by the metadata's action names.
///
/// Buffers are sized for [`crate::MAX_ACTIONS`]; the set says how many rows are live, so
/// a 2-action model runs in the same fixed arrays with no allocation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ActionSet {
    /// `v_xy, v_z, yaw_rate`: the paper's simulation network (3 outputs).
    #[default]
    Full,
    /// `v_xy, yaw_rate`: the paper's real-flight network (2 outputs); the controller holds
    /// the metadata's `hold_height_m` with [`hold_vz`].
    HeightHold,
}

impl ActionSet {
    /// Number of network outputs.
    pub fn len(self) -> usize {
        self.kinds().len()
    }

    /// Never empty; present for clippy's `len_without_is_empty`.
    pub fn is_empty(self) -> bool {
        false
    }

    /// What each output commands, in output order.
    pub fn kinds(self) -> &'static [ActionKind] {
        match self {
            ActionSet::Full => &[ActionKind::VXy, ActionKind::Vz, ActionKind::YawRate],
            ActionSet::HeightHold => &[ActionKind::VXy, ActionKind::YawRate],
        }
    }

    /// The set for a network with `n` outputs, if the firmware flies it.
    pub fn from_len(n: usize) -> Option<ActionSet> {
        match n {
            3 => Some(ActionSet::Full),
            2 => Some(ActionSet::HeightHold),
            _ => None,
        }
    }

    /// Output names joined by commas, as logs and JSON name the set: `v_xy,v_z,yaw_rate`.
    pub fn as_str(self) -> &'static str {
        match self {
            ActionSet::Full => "v_xy,v_z,yaw_rate",
            ActionSet::HeightHold => "v_xy,yaw_rate",
        }
    }

    /// Index of the output that commands `kind`, if the set has one.
    pub fn index_of(self, kind: ActionKind) -> Option<usize> {
        self.kinds().iter().position(|k| *k == kind)
    }
}

/// Proportional gain of the height hold (1/s): 1 m of height error asks 1 m/s.
pub const HOLD_KP: f32 = 1.0;
/// The height hold's vertical-speed clamp (m/s): the paper's v_z range.
pub const HOLD_VZ_MAX: f32 = 1.0;

/// Vertical speed (m/s, up positive) that holds `hold_m` from `height_m`: a clamped
/// P-controller, `clamp(HOLD_KP * (hold - h), -HOLD_VZ_MAX, HOLD_VZ_MAX)`. The one rule
/// the harness (training and evaluation) and the daemon share; a non-finite height gives 0.
pub fn hold_vz(hold_m: f32, height_m: f32) -> f32 {
    let v = HOLD_KP * (hold_m - height_m);
    if v.is_finite() {
        v.clamp(-HOLD_VZ_MAX, HOLD_VZ_MAX)
    } else {
        0.0
    }
}

/// A velocity command in physical units, body frame, whatever the model's action set.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Command {
    /// Forward speed (m/s).
    pub v_xy: f32,
    /// Vertical speed, up positive (m/s): the network's, or the height hold's.
    pub v_z_up: f32,
    /// Yaw rate (rad/s).
    pub yaw_rate: f32,
}

/// The metadata format this firmware understands.
pub const META_FORMAT: &str = "xnav-actor/1";

/// The `metadata_props` key holding the metadata document.
pub const META_KEY: &str = "xnav";

impl ModelMeta {
    /// The output layout (valid once [`ModelMeta::validate`] passed; `Full` otherwise).
    pub fn action_set(&self) -> ActionSet {
        ActionSet::from_len(self.actions.len()).unwrap_or_default()
    }

    /// Tanh units (clamped to -1..1) to the physical command; the height hold supplies
    /// `v_z_up` for a 2-action model from `height_m` (height above the take-off ground).
    /// The one mapping from network output to vehicle command, for the harness and the daemon.
    pub fn command(&self, action: &[f32; crate::MAX_ACTIONS], height_m: f32) -> Command {
        let phys = |i: usize| self.actions[i].to_physical(action[i]);
        match self.action_set() {
            ActionSet::Full => Command {
                v_xy: phys(0),
                v_z_up: phys(1),
                yaw_rate: phys(2),
            },
            ActionSet::HeightHold => Command {
                v_xy: phys(0),
                v_z_up: hold_vz(self.hold_height_m.unwrap_or(height_m), height_m),
                yaw_rate: phys(1),
            },
        }
    }

    /// What is assumed for a plain PyTorch export that carries no `xnav` document: the
    /// paper's input scaling and action ranges (simulation ranges for 3 outputs, real-flight
    /// ranges and a 5 m hold for 2), a no-return reference image and the paper's reference
    /// state. Good for explaining with a reference the caller gives, not for flying.
    pub fn assumed_for_plain(set: ActionSet) -> ModelMeta {
        let a = |name: &str, unit: &str, low: f32, high: f32| ActionSpec {
            name: name.into(),
            unit: unit.into(),
            low,
            high,
            text_delta: 0.1,
        };
        let (actions, hold_height_m) = match set {
            ActionSet::Full => (
                vec![
                    a("v_xy", "m/s", 0.0, 4.0),
                    a("v_z", "m/s", -1.0, 1.0),
                    a("yaw_rate", "rad/s", -60f32.to_radians(), 60f32.to_radians()),
                ],
                None,
            ),
            ActionSet::HeightHold => (
                vec![
                    a("v_xy", "m/s", 0.0, 1.0),
                    a("yaw_rate", "rad/s", -30f32.to_radians(), 30f32.to_radians()),
                ],
                Some(5.0),
            ),
        };
        ModelMeta {
            format: META_FORMAT.into(),
            actions,
            depth_max_m: 10.0,
            state_scale: StateScale {
                d_xy_max: 70.0,
                d_z_span: 10.0,
                d_z_clip: 5.0,
                v_xy_max: if set == ActionSet::Full { 4.0 } else { 1.0 },
                v_z_max: 1.0,
                yaw_rate_max: if set == ActionSet::Full {
                    60f32.to_radians()
                } else {
                    30f32.to_radians()
                },
            },
            hold_height_m,
            reference_depth: vec![0.0; crate::DEPTH_LEN],
            reference_state: vec![1.0, 0.5, 0.5, 0.0, 0.5, 0.5],
            provenance: serde_json::Map::new(),
        }
    }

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
        let Some(set) = ActionSet::from_len(self.actions.len()) else {
            return Err(format!(
                "{} actions, the firmware flies 2 (v_xy, yaw_rate; height held) or 3 (v_xy, v_z, yaw_rate)",
                self.actions.len()
            ));
        };
        for (i, (a, want)) in self.actions.iter().zip(set.kinds()).enumerate() {
            if a.name != want.name() {
                return Err(format!(
                    "actions[{i}].name is {:?}, expected {:?} ({} actions: {})",
                    a.name,
                    want.name(),
                    set.len(),
                    set.as_str()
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
        match (set, self.hold_height_m) {
            (ActionSet::HeightHold, None) => {
                return Err(
                    "a 2-action model (v_xy, yaw_rate) needs hold_height_m, the height the controller holds".into(),
                )
            }
            (ActionSet::HeightHold, Some(h)) if !(h.is_finite() && (0.3..=100.0).contains(&h)) => {
                return Err(format!("hold_height_m {h} is not a height of 0.3..100 m"))
            }
            (ActionSet::Full, Some(h)) => {
                return Err(format!(
                    "hold_height_m {h} given for a model that commands v_z itself (3 actions)"
                ))
            }
            _ => {}
        }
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
