//! What an episode is: world, physics, camera, the action and state layout and the
//! reward, with the paper's training setup as the defaults.

use serde::{Deserialize, Serialize};
use xnav_policy::{ActionSet, ActionSpec, ModelMeta, StateScale, DEPTH_LEN};

use super::RewardConfig;
use crate::sim::camera::CameraConfig;
use crate::sim::clock::Ticker;
use crate::sim::world::WorldConfig;
use crate::sim::SimConfig;

/// The paper's action ranges: v_xy 0..4 m/s, v_z -1..1 m/s (up positive), yaw rate +-60 deg/s
/// (the firmware's own copy, [`ModelMeta::assumed_for_plain`]).
pub fn paper_actions() -> Vec<ActionSpec> {
    ModelMeta::assumed_for_plain(ActionSet::Full).actions
}

/// The paper's state scaling (d_xy 70, d_z span 10 clip 5, v_xy 4, v_z 1, yaw rate 60 deg/s).
pub fn paper_state_scale() -> StateScale {
    ModelMeta::assumed_for_plain(ActionSet::Full).state_scale
}

/// Everything an episode needs. Defaults: the paper's training setup.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EpisodeConfig {
    /// World generation (kind, density, size, goal circle, flight height).
    pub world: WorldConfig,
    /// Physics and crash rules (d_min = `sim.crash_distance_m`).
    pub sim: SimConfig,
    /// The camera (100 x 80 for training).
    pub camera: CameraConfig,
    /// Control rate (Hz; paper training 10).
    pub control_hz: f32,
    /// Steps before timeout (paper 400).
    pub max_steps: u32,
    /// Success radius around the goal (m; paper 2), 3D distance.
    pub success_radius_m: f32,
    /// Ceiling above the ground (m); above it counts as out of the area.
    pub max_height_m: f32,
    /// Reward shaping.
    pub reward: RewardConfig,
    /// Action ranges (from the model metadata; default the paper's): 3 (v_xy, v_z,
    /// yaw_rate) or 2 (v_xy, yaw_rate, with `hold_height_m`).
    pub actions: Vec<ActionSpec>,
    /// Height the controller holds for a 2-action model (m above the ground; from the
    /// model metadata); `None` for 3 actions.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub hold_height_m: Option<f32>,
    /// Replace the network's depth input (after preprocessing) before it reaches the
    /// policy: `zeros` (no return anywhere) or `reference` (the model's reference image);
    /// the proof that a policy's decisions come from its camera. Off by default.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub depth_ablation: Option<DepthAblation>,
    /// State feature scaling (from the model metadata; default the paper's).
    pub state_scale: StateScale,
    /// Depth that maps to 0 in the network input (m; from the model metadata).
    pub depth_max_m: f32,
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        Self {
            world: WorldConfig::default(),
            sim: SimConfig::default(),
            camera: CameraConfig::default(),
            control_hz: 10.0,
            max_steps: 400,
            success_radius_m: 2.0,
            max_height_m: 12.0,
            reward: RewardConfig::default(),
            actions: paper_actions(),
            hold_height_m: None,
            depth_ablation: None,
            state_scale: paper_state_scale(),
            depth_max_m: 10.0,
        }
    }
}

/// How [`EpisodeConfig::depth_ablation`] replaces the depth input.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthAblation {
    /// All zeros: the camera sees no return anywhere.
    Zeros,
    /// The DeepSHAP reference image: empty ground at flight height.
    Reference,
}

impl std::str::FromStr for DepthAblation {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "zeros" => Ok(DepthAblation::Zeros),
            "reference" => Ok(DepthAblation::Reference),
            _ => Err(format!(
                "unknown depth ablation {s:?}: expected zeros or reference"
            )),
        }
    }
}

impl EpisodeConfig {
    /// The action part of the config as model metadata (validated: 2 or 3 actions with
    /// the right names, a hold height exactly for 2): the one mapping from actions to
    /// commands is [`ModelMeta::command`].
    pub(super) fn meta_view(&self) -> Result<ModelMeta, String> {
        let meta = ModelMeta {
            format: xnav_policy::model::META_FORMAT.into(),
            actions: self.actions.clone(),
            depth_max_m: self.depth_max_m,
            state_scale: self.state_scale,
            hold_height_m: self.hold_height_m,
            reference_depth: vec![0.0; DEPTH_LEN],
            reference_state: vec![0.5; 6],
            provenance: Default::default(),
        };
        meta.validate().map_err(|e| format!("episode: {e}"))?;
        Ok(meta)
    }

    /// The action layout: 3 actions, or 2 with the height held.
    pub fn action_set(&self) -> ActionSet {
        ActionSet::from_len(self.actions.len()).unwrap_or_default()
    }

    /// Take action ranges, state scaling and depth range from a model's metadata.
    pub fn with_model_meta(mut self, meta: &ModelMeta) -> Self {
        self.actions = meta.actions.clone();
        self.hold_height_m = meta.hold_height_m;
        // A height-hold model flies (and its goal sits) at the height it holds.
        if let Some(h) = meta.hold_height_m {
            self.world.flight_height_m = h;
        }
        self.state_scale = meta.state_scale;
        self.depth_max_m = meta.depth_max_m;
        self
    }

    /// Refuse inconsistent settings with a message saying what to fix.
    pub fn validate(&self) -> Result<(), String> {
        self.world.validate()?;
        self.camera.validate()?;
        self.sim.vehicle.validate()?;
        self.meta_view()?;
        for a in &self.actions {
            if !(a.low.is_finite() && a.high.is_finite() && a.low < a.high) {
                return Err(format!(
                    "episode: action {} range {}..{} is not a range",
                    a.name, a.low, a.high
                ));
            }
        }
        self.state_scale
            .validate()
            .map_err(|e| format!("episode: {e}"))?;
        for (n, v) in [
            ("success_radius_m", self.success_radius_m),
            ("max_height_m", self.max_height_m),
            ("depth_max_m", self.depth_max_m),
            ("reward.d_safe_m", self.reward.d_safe_m),
            ("reward.clip", self.reward.clip),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("episode: {n} must be > 0, got {v}"));
            }
        }
        if self.max_steps == 0 {
            return Err("episode: max_steps must be > 0".into());
        }
        if self.max_height_m <= self.world.flight_height_m {
            return Err("episode: max_height_m must be above the flight height".into());
        }
        if self.camera.width * self.camera.height == 0 {
            return Err("episode: camera has no pixels".into());
        }
        Ticker::new(self.control_hz)?;
        Ok(())
    }
}
