//! The paper's episodes: rules, reward, metrics, and the lockstep [`Env`] that training
//! and evaluation drive.
//!
//! Rules (paper section III): start at the centre of a 200 m square with random stones,
//! goal on a 70 m circle, success within 2 m of the goal, crash when the nearest obstacle
//! is under 1 m (d_min) or on contact, leaving the area fails, 400 steps at 10 Hz time out.
//!
//! Observations are made exactly as the daemon makes them in flight: the camera's z16
//! frame through [`xnav_policy::preprocess::depth_to_input`], and telemetry through
//! [`xnav_policy::features::state_features`], with the model's own scaling.

pub mod bench;
pub mod eval;
pub mod plot;
pub mod progress;

use serde::{Deserialize, Serialize};
use xnav_policy::{
    ActionSet, ActionSpec, Command as PolicyCommand, DepthImage, ModelMeta, StateScale, StateVec,
    DEPTH_LEN, MAX_ACTIONS,
};

use crate::sim::camera::{reference_depth, CameraConfig, DepthCamera};
use crate::sim::clock::Ticker;
use crate::sim::vehicle::{Command, Frame};
use crate::sim::world::{World, WorldConfig};
use crate::sim::{Crash, Sim, SimConfig};

/// How an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Within the success radius of the goal.
    Success,
    /// Contact, too close to an obstacle, or the ground.
    Crash,
    /// Out of steps.
    Timeout,
    /// Left the square (or climbed above the ceiling).
    OutOfArea,
}

impl Outcome {
    /// How the flight in `sim` has ended so far, by the paper's rules (timeouts are the
    /// caller's): crashed, within `success_radius_m` of the goal in 3-D, or out of the
    /// square or above `max_height_m`. The one rule for lockstep episodes, HIL and
    /// external-pose flights.
    pub fn of(sim: &Sim, success_radius_m: f32, max_height_m: f32) -> Option<Outcome> {
        let s = sim.state();
        let half = sim.world().half_size();
        if sim.crash().is_some() {
            Some(Outcome::Crash)
        } else if (s.pos - sim.world().goal()).length() <= success_radius_m {
            Some(Outcome::Success)
        } else if s.pos.x.abs() > half || s.pos.y.abs() > half || s.height() > max_height_m {
            Some(Outcome::OutOfArea)
        } else {
            None
        }
    }

    /// The name used in JSON and logs.
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::Crash => "crash",
            Outcome::Timeout => "timeout",
            Outcome::OutOfArea => "out_of_area",
        }
    }
}

/// The paper's reward (eq. 3-5). The paper gives the structure, d_safe = 5 m, d_min = 1 m,
/// +10 on success and the +-1 clip of the continuous part; it does not give the weights:
/// the defaults here are ours (the obstacle term dominates near obstacles, the action and
/// height terms are small shaping).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// Reward of the step that reaches the goal.
    pub success: f32,
    /// Obstacle penalty starts inside this distance (m; paper 5).
    pub d_safe_m: f32,
    /// w1: weight of the obstacle penalty C_obs.
    pub w_obs: f32,
    /// w2: weight of the action penalty C_act (vertical speed and yaw rate magnitude).
    pub w_act: f32,
    /// w3: weight of the position penalty C_pos (height error to the goal).
    pub w_pos: f32,
    /// The continuous part is clipped to +-clip (paper 1).
    pub clip: f32,
    /// Reward of a crash step; `None` = the continuous part, as in the paper.
    pub crash: Option<f32>,
    /// Reward of an out-of-area step; `None` = the continuous part.
    pub out_of_area: Option<f32>,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            success: 10.0,
            d_safe_m: 5.0,
            w_obs: 0.5,
            w_act: 0.1,
            w_pos: 0.1,
            clip: 1.0,
            crash: None,
            out_of_area: None,
        }
    }
}

/// What the reward of one step depends on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RewardInputs {
    /// Distance to the goal before the step (m).
    pub goal_dist_prev_m: f32,
    /// Distance to the goal after the step (m).
    pub goal_dist_m: f32,
    /// Nearest obstacle surface after the step (m; infinity if none near).
    pub obstacle_m: f32,
    /// d_min (m): the crash distance.
    pub d_min_m: f32,
    /// |commanded vertical speed| / its limit, 0..1.
    pub act_vz: f32,
    /// |commanded yaw rate| / its limit, 0..1.
    pub act_yaw: f32,
    /// Height minus goal height (m).
    pub height_error_m: f32,
    /// Height error that counts as full penalty (m; the state scaling's d_z clip).
    pub height_error_max_m: f32,
    /// How the step ended the episode, if it did.
    pub outcome: Option<Outcome>,
}

/// The reward and its parts (for logs and reward debugging).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RewardTerms {
    /// The reward.
    pub total: f32,
    /// R_goal = d(t-1) - d(t).
    pub r_goal: f32,
    /// C_obs = (d_safe - d_obs)/(d_safe - d_min), clipped to 0..1.
    pub c_obs: f32,
    /// C_act, 0..1.
    pub c_act: f32,
    /// C_pos, 0..1.
    pub c_pos: f32,
}

/// The paper's reward: +success on success, else clip(R_goal - P_state, -clip, clip) with
/// P_state = w1 C_obs + w2 C_act + w3 C_pos. Non-finite inputs give a finite reward (the
/// affected term counts as its worst case).
pub fn reward(cfg: &RewardConfig, x: &RewardInputs) -> RewardTerms {
    let r_goal = x.goal_dist_prev_m - x.goal_dist_m;
    let r_goal = if r_goal.is_finite() { r_goal } else { 0.0 };
    let span = (cfg.d_safe_m - x.d_min_m).max(1e-3);
    let c_obs = if x.obstacle_m.is_nan() {
        1.0
    } else {
        ((cfg.d_safe_m - x.obstacle_m) / span).clamp(0.0, 1.0)
    };
    let unit = |v: f32| if v.is_finite() { v.abs().min(1.0) } else { 1.0 };
    let c_act = 0.5 * (unit(x.act_vz) + unit(x.act_yaw));
    let c_pos = unit(x.height_error_m / x.height_error_max_m.max(1e-3));
    let p_state = cfg.w_obs * c_obs + cfg.w_act * c_act + cfg.w_pos * c_pos;
    let cont = (r_goal - p_state).clamp(-cfg.clip, cfg.clip);
    let total = match x.outcome {
        Some(Outcome::Success) => cfg.success,
        Some(Outcome::Crash) => cfg.crash.unwrap_or(cont),
        Some(Outcome::OutOfArea) => cfg.out_of_area.unwrap_or(cont),
        _ => cont,
    };
    RewardTerms {
        total,
        r_goal,
        c_obs,
        c_act,
        c_pos,
    }
}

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
    fn meta_view(&self) -> Result<ModelMeta, String> {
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

/// One observation: exactly the daemon's network inputs.
#[derive(Clone, Debug, PartialEq)]
pub struct Obs {
    /// 80 x 100 depth input (near = 1, far/no return = 0).
    pub depth: Box<DepthImage>,
    /// The six state features (0..1).
    pub state: StateVec,
}

/// Diagnostics of one step.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StepInfo {
    /// Steps taken in this episode (1 after the first step).
    pub step: u32,
    /// Sim time (s).
    pub time_s: f32,
    /// How the episode ended, if it did on this step.
    pub outcome: Option<Outcome>,
    /// 3D distance to the goal (m).
    pub goal_distance_m: f32,
    /// Nearest obstacle surface (m, capped at 50).
    pub nearest_obstacle_m: f32,
    /// Nearest valid depth in the frame (m; infinity if none).
    pub depth_min_m: f32,
    /// The reward and its parts.
    pub reward: RewardTerms,
    /// Command sent to the vehicle: forward m/s, down m/s, yaw rate rad/s (body frame).
    pub command: [f32; 3],
    /// The action had a NaN/infinite component and was ignored (previous command kept).
    pub action_rejected: bool,
    /// The crash, if there was one.
    pub crash: Option<Crash>,
}

/// The result of [`Env::step`].
#[derive(Clone, Debug, PartialEq)]
pub struct Transition {
    /// Observation after the step.
    pub obs: Obs,
    /// Reward of the step.
    pub reward: f32,
    /// Ended by success, crash or leaving the area.
    pub terminated: bool,
    /// Ended by the step limit.
    pub truncated: bool,
    /// Diagnostics.
    pub info: StepInfo,
}

/// Per-episode metrics.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EpisodeMetrics {
    /// Seed of the world and goal.
    pub seed: u64,
    /// How it ended (`None` while running).
    pub outcome: Option<Outcome>,
    /// Steps taken.
    pub steps: u32,
    /// Sim time (s).
    pub time_s: f32,
    /// Path flown (m).
    pub path_m: f32,
    /// Closest approach to an obstacle (m, capped at 50).
    pub min_obstacle_m: f32,
    /// Mean absolute change of the action between steps (tanh units, mean over the 3).
    pub smoothness: f32,
    /// Sum of rewards.
    pub total_reward: f32,
    /// Distance to the goal at the end (m).
    pub final_goal_distance_m: f32,
    /// The crash, if any.
    pub crash: Option<Crash>,
}

impl EpisodeMetrics {
    /// As the flight-log episode record.
    pub fn to_record(&self, episode: u32) -> xnav_proto::record::EpisodeRecord {
        xnav_proto::record::EpisodeRecord {
            episode,
            seed: self.seed,
            outcome: self.outcome.map_or("running", Outcome::as_str).to_string(),
            time_s: self.time_s,
            path_m: self.path_m,
            min_obstacle_m: self.min_obstacle_m,
            smoothness: self.smoothness,
        }
    }
}

/// Why [`Env::step`] could not step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EnvError {
    /// `reset` has not been called.
    NotReset,
    /// The episode is over; call `reset`.
    EpisodeOver,
}

impl std::fmt::Display for EnvError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            EnvError::NotReset => "env: call reset() before step()",
            EnvError::EpisodeOver => "env: the episode is over, call reset()",
        })
    }
}

impl std::error::Error for EnvError {}

/// Nearest-obstacle search radius for metrics and the reward (m).
pub const OBSTACLE_QUERY_M: f32 = 50.0;

/// One sample of the flown trajectory (per control step).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct TrajPoint {
    /// Sim time (s).
    pub t_s: f32,
    /// Position NED (m).
    pub pos: [f32; 3],
    /// Heading (rad).
    pub yaw: f32,
}

/// The lockstep environment: `reset(seed)`, then `step(action)` until terminated or truncated.
pub struct Env {
    cfg: EpisodeConfig,
    /// The action ranges as metadata, for [`ModelMeta::command`].
    actions: ModelMeta,
    reference_depth: Option<Box<DepthImage>>,
    camera: DepthCamera,
    sim: Option<Sim>,
    ticker: Ticker,
    obs: Obs,
    depth_min_m: f32,
    seed: u64,
    steps: u32,
    prev_goal_m: f32,
    prev_action: Option<[f32; MAX_ACTIONS]>,
    smooth_sum: f32,
    smooth_n: u32,
    total_reward: f32,
    min_obstacle_m: f32,
    outcome: Option<Outcome>,
    command: [f32; 3],
    traj: Vec<TrajPoint>,
}

impl Env {
    /// An environment for `cfg` (validated here; the camera's buffers are allocated here).
    pub fn new(cfg: EpisodeConfig) -> Result<Env, String> {
        cfg.validate()?;
        let actions = cfg.meta_view()?;
        let camera = DepthCamera::new(cfg.camera.clone())?;
        let ticker = Ticker::new(cfg.control_hz)?;
        Ok(Env {
            actions,
            reference_depth: None,
            camera,
            sim: None,
            ticker,
            obs: Obs {
                depth: Box::new([0.0; DEPTH_LEN]),
                state: [0.0; 6],
            },
            depth_min_m: f32::INFINITY,
            seed: 0,
            steps: 0,
            prev_goal_m: 0.0,
            prev_action: None,
            smooth_sum: 0.0,
            smooth_n: 0,
            total_reward: 0.0,
            min_obstacle_m: OBSTACLE_QUERY_M,
            outcome: None,
            command: [0.0; 3],
            traj: Vec::new(),
            cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &EpisodeConfig {
        &self.cfg
    }

    /// Start an episode in the world made from `seed`; returns the first observation.
    pub fn reset(&mut self, seed: u64) -> Result<Obs, String> {
        let world = World::generate(&self.cfg.world, seed)?;
        self.reset_with_world(world, seed)
    }

    /// Start an episode in a given world (e.g. rebuilt from a log).
    pub fn reset_with_world(&mut self, world: World, seed: u64) -> Result<Obs, String> {
        let sim = Sim::new(self.cfg.sim.clone(), world, false)?;
        self.camera.seed_noise(seed);
        self.ticker = Ticker::new(self.cfg.control_hz)?;
        self.seed = seed;
        self.steps = 0;
        self.prev_action = None;
        self.smooth_sum = 0.0;
        self.smooth_n = 0;
        self.total_reward = 0.0;
        self.outcome = None;
        self.command = [0.0; 3];
        self.traj.clear();
        self.prev_goal_m = (sim.state().pos - sim.world().goal()).length();
        self.min_obstacle_m = sim.query_nearest(OBSTACLE_QUERY_M).min(OBSTACLE_QUERY_M);
        self.sim = Some(sim);
        self.push_traj();
        self.observe()?;
        Ok(self.obs.clone())
    }

    /// Use `depth` (e.g. the model's own reference) as the image of the `reference` depth
    /// ablation, instead of the harness's render of empty ground.
    pub fn set_ablation_reference(&mut self, depth: &DepthImage) {
        self.reference_depth = Some(Box::new(*depth));
    }

    /// Physical command for an action in tanh units (clamped to -1..1): the firmware's
    /// own mapping ([`ModelMeta::command`]), with the height hold for a 2-action model.
    pub fn to_physical(&self, action: &[f32; MAX_ACTIONS]) -> PolicyCommand {
        let h = self.sim.as_ref().map_or(0.0, |s| s.state().height());
        self.actions.command(action, h)
    }

    /// Apply `action` (tanh units, the model's outputs in order: forward speed, vertical
    /// speed up positive, yaw rate; or forward speed, yaw rate for a 2-action model, whose
    /// third slot is ignored) for one control period and observe.
    pub fn step(&mut self, action: [f32; MAX_ACTIONS]) -> Result<Transition, EnvError> {
        if self.sim.is_none() {
            return Err(EnvError::NotReset);
        }
        if self.outcome.is_some() {
            return Err(EnvError::EpisodeOver);
        }
        let n_act = self.actions.actions.len();
        let rejected = !action[..n_act].iter().all(|a| a.is_finite());
        let phys = if rejected {
            None
        } else {
            Some(self.to_physical(&action))
        };
        let deadline = self.ticker.next_deadline_us();
        let sim = self.sim.as_mut().ok_or(EnvError::NotReset)?;
        if let Some(PolicyCommand {
            v_xy,
            v_z_up: v_z,
            yaw_rate,
        }) = phys
        {
            self.command = [v_xy, -v_z, yaw_rate];
            // Finite by construction; a refusal cannot happen here.
            let _ = sim.set_command(Command::Velocity {
                frame: Frame::BodyNed,
                vel: [v_xy, 0.0, -v_z],
                yaw_rate,
            });
            if let Some(prev) = self.prev_action {
                let d: f32 = action[..n_act]
                    .iter()
                    .zip(&prev)
                    .map(|(a, b)| (a.clamp(-1.0, 1.0) - b.clamp(-1.0, 1.0)).abs())
                    .sum();
                self.smooth_sum += d / n_act as f32;
                self.smooth_n += 1;
            }
            self.prev_action = Some(action);
        }
        sim.advance(deadline.saturating_sub(sim.time_us()));
        self.steps += 1;

        let s = *sim.state();
        let goal = sim.world().goal();
        let goal_m = (s.pos - goal).length();
        let nearest = sim.query_nearest(OBSTACLE_QUERY_M).min(OBSTACLE_QUERY_M);
        self.min_obstacle_m = self.min_obstacle_m.min(nearest).min(sim.min_nearest_m());
        let outcome = Outcome::of(sim, self.cfg.success_radius_m, self.cfg.max_height_m)
            .or((self.steps >= self.cfg.max_steps).then_some(Outcome::Timeout));
        let crash = sim.crash().copied();
        let lim = |s: &ActionSpec| s.low.abs().max(s.high.abs());
        let (vz_lim, yaw_lim) = match self.cfg.action_set() {
            ActionSet::Full => (lim(&self.cfg.actions[1]), lim(&self.cfg.actions[2])),
            ActionSet::HeightHold => (xnav_policy::HOLD_VZ_MAX, lim(&self.cfg.actions[1])),
        };
        let terms = reward(
            &self.cfg.reward,
            &RewardInputs {
                goal_dist_prev_m: self.prev_goal_m,
                goal_dist_m: goal_m,
                obstacle_m: nearest,
                d_min_m: self.cfg.sim.crash_distance_m,
                act_vz: self.command[1] / vz_lim,
                act_yaw: self.command[2] / yaw_lim,
                height_error_m: s.height() - (-goal.z),
                height_error_max_m: self.cfg.state_scale.d_z_clip,
                outcome,
            },
        );
        self.prev_goal_m = goal_m;
        self.total_reward += terms.total;
        self.outcome = outcome;
        self.push_traj();
        // The observation after the step (also on the last step).
        let _ = self.observe();
        let time_s = self.sim.as_ref().map_or(0.0, |s| s.time_us() as f32 * 1e-6);
        Ok(Transition {
            obs: self.obs.clone(),
            reward: terms.total,
            terminated: matches!(
                outcome,
                Some(Outcome::Success | Outcome::Crash | Outcome::OutOfArea)
            ),
            truncated: outcome == Some(Outcome::Timeout),
            info: StepInfo {
                step: self.steps,
                time_s,
                outcome,
                goal_distance_m: goal_m,
                nearest_obstacle_m: nearest,
                depth_min_m: self.depth_min_m,
                reward: terms,
                command: self.command,
                action_rejected: rejected,
                crash,
            },
        })
    }

    fn observe(&mut self) -> Result<(), String> {
        let sim = self.sim.as_ref().ok_or("env: not reset")?;
        let pose = sim.camera_pose(&self.cfg.camera);
        self.camera.render(sim.world(), &pose);
        self.depth_min_m = self
            .camera
            .network_input(self.cfg.depth_max_m, &mut self.obs.depth)
            .map_err(|e| format!("preprocess: {e:?}"))?;
        match self.cfg.depth_ablation {
            None => {}
            Some(DepthAblation::Zeros) => self.obs.depth.fill(0.0),
            Some(DepthAblation::Reference) => {
                if self.reference_depth.is_none() {
                    self.reference_depth = Some(self.reference_depth()?);
                }
                if let Some(r) = &self.reference_depth {
                    self.obs.depth.copy_from_slice(&r[..]);
                }
            }
        }
        let t = sim.state().telemetry();
        self.obs.state =
            xnav_policy::state_features(&t, sim.world().goal().to_array(), &self.cfg.state_scale);
        Ok(())
    }

    fn push_traj(&mut self) {
        if let Some(sim) = &self.sim {
            let s = sim.state();
            self.traj.push(TrajPoint {
                t_s: sim.time_us() as f32 * 1e-6,
                pos: s.pos.to_array(),
                yaw: s.yaw,
            });
        }
    }

    /// The current observation.
    pub fn obs(&self) -> &Obs {
        &self.obs
    }

    /// Nearest valid depth in the current observation's frame (m; infinity if none).
    pub fn depth_min_m(&self) -> f32 {
        self.depth_min_m
    }

    /// The last raw z16 frame (camera resolution).
    pub fn frame(&self) -> &[u16] {
        self.camera.frame()
    }

    /// The camera.
    pub fn camera(&self) -> &DepthCamera {
        &self.camera
    }

    /// The simulation (after `reset`).
    pub fn sim(&self) -> Option<&Sim> {
        self.sim.as_ref()
    }

    /// The trajectory of this episode, one point per control step (and the start).
    pub fn trajectory(&self) -> &[TrajPoint] {
        &self.traj
    }

    /// How the episode ended, if it has.
    pub fn outcome(&self) -> Option<Outcome> {
        self.outcome
    }

    /// Metrics of the current (or just finished) episode.
    pub fn metrics(&self) -> EpisodeMetrics {
        let (time_s, path_m, crash, goal_m) = match &self.sim {
            Some(s) => (
                s.time_us() as f32 * 1e-6,
                s.path_m(),
                s.crash().copied(),
                (s.state().pos - s.world().goal()).length(),
            ),
            None => (0.0, 0.0, None, f32::NAN),
        };
        EpisodeMetrics {
            seed: self.seed,
            outcome: self.outcome,
            steps: self.steps,
            time_s,
            path_m,
            min_obstacle_m: self.min_obstacle_m,
            smoothness: if self.smooth_n > 0 {
                self.smooth_sum / self.smooth_n as f32
            } else {
                0.0
            },
            total_reward: self.total_reward,
            final_goal_distance_m: goal_m,
            crash,
        }
    }

    /// The DeepSHAP reference depth for this configuration: the camera over empty ground
    /// at the flight height, level, in network units.
    pub fn reference_depth(&self) -> Result<Box<DepthImage>, String> {
        reference_depth(
            &self.cfg.camera,
            self.cfg.world.flight_height_m,
            self.cfg.depth_max_m,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bad_state_scale_is_refused_naming_the_field() {
        assert_eq!(EpisodeConfig::default().validate(), Ok(()));
        for bad in [0.0, -1.0, f32::NAN, f32::INFINITY] {
            let mut c = EpisodeConfig::default();
            c.state_scale.v_z_max = bad;
            let e = c.validate().unwrap_err();
            assert!(e.starts_with("episode: state_scale.v_z_max "), "{bad}: {e}");
        }
    }

    fn inputs() -> RewardInputs {
        RewardInputs {
            goal_dist_prev_m: 50.0,
            goal_dist_m: 49.6,
            obstacle_m: 20.0,
            d_min_m: 1.0,
            act_vz: 0.0,
            act_yaw: 0.0,
            height_error_m: 0.0,
            height_error_max_m: 5.0,
            outcome: None,
        }
    }

    #[test]
    fn reward_progress_and_obstacle_penalty() {
        let c = RewardConfig::default();
        let r = reward(&c, &inputs());
        assert!((r.total - 0.4).abs() < 1e-5 && r.c_obs == 0.0);
        // at d_safe nothing, at d_min full weight, linear between
        let r = reward(
            &c,
            &RewardInputs {
                obstacle_m: 3.0,
                ..inputs()
            },
        );
        assert!((r.c_obs - 0.5).abs() < 1e-6);
        assert!((r.total - (0.4 - 0.25)).abs() < 1e-5);
        let r = reward(
            &c,
            &RewardInputs {
                obstacle_m: 0.5,
                ..inputs()
            },
        );
        assert_eq!(r.c_obs, 1.0);
    }

    #[test]
    fn reward_success_clip_and_terminal_overrides() {
        let c = RewardConfig::default();
        let r = reward(
            &c,
            &RewardInputs {
                outcome: Some(Outcome::Success),
                ..inputs()
            },
        );
        assert_eq!(r.total, 10.0);
        let r = reward(
            &c,
            &RewardInputs {
                goal_dist_m: 40.0,
                ..inputs()
            },
        );
        assert_eq!(r.total, 1.0, "continuous part clipped");
        let r = reward(
            &c,
            &RewardInputs {
                goal_dist_m: 60.0,
                ..inputs()
            },
        );
        assert_eq!(r.total, -1.0);
        let crash = RewardInputs {
            outcome: Some(Outcome::Crash),
            obstacle_m: 0.9,
            ..inputs()
        };
        assert!(
            (reward(&c, &crash).total - (0.4 - 0.5)).abs() < 1e-5,
            "paper: crash = continuous"
        );
        let c2 = RewardConfig {
            crash: Some(-10.0),
            ..Default::default()
        };
        assert_eq!(reward(&c2, &crash).total, -10.0);
    }

    #[test]
    fn reward_action_and_height_terms_and_nan_safety() {
        let c = RewardConfig::default();
        let r = reward(
            &c,
            &RewardInputs {
                act_vz: 1.0,
                act_yaw: -1.0,
                height_error_m: -10.0,
                ..inputs()
            },
        );
        assert_eq!((r.c_act, r.c_pos), (1.0, 1.0));
        assert!((r.total - (0.4 - 0.2)).abs() < 1e-5);
        let r = reward(
            &c,
            &RewardInputs {
                goal_dist_m: f32::NAN,
                obstacle_m: f32::NAN,
                act_vz: f32::NAN,
                ..inputs()
            },
        );
        assert!(r.total.is_finite());
    }

    #[test]
    fn config_validation() {
        assert!(EpisodeConfig::default().validate().is_ok());
        let mut c = EpisodeConfig::default();
        c.actions.pop();
        assert!(c.validate().is_err());
        let c = EpisodeConfig {
            control_hz: 0.0,
            ..Default::default()
        };
        assert!(c.validate().is_err());
        let c = EpisodeConfig {
            max_height_m: 1.0,
            ..Default::default()
        };
        assert!(c.validate().is_err());
        assert!(Env::new(EpisodeConfig::default()).is_ok());
    }

    #[test]
    fn step_before_reset_is_an_error_not_a_panic() {
        let mut env = Env::new(EpisodeConfig::default()).unwrap();
        assert_eq!(env.step([0.0; 3]).unwrap_err(), EnvError::NotReset);
    }

    #[test]
    fn actions_map_through_the_ranges() {
        let env = Env::new(EpisodeConfig::default()).unwrap();
        let p = env.to_physical(&[-1.0, 0.0, 1.0]);
        assert_eq!(p.v_xy, 0.0);
        assert_eq!(p.v_z_up, 0.0);
        assert!((p.yaw_rate - 60f32.to_radians()).abs() < 1e-6);
        let p = env.to_physical(&[5.0, -7.0, 0.0]);
        assert_eq!((p.v_xy, p.v_z_up), (4.0, -1.0));
    }

    fn hold_config(hold_m: f32, start_m: f32) -> EpisodeConfig {
        let mut a = paper_actions();
        a.remove(1);
        let mut c = EpisodeConfig {
            actions: a,
            hold_height_m: Some(hold_m),
            ..Default::default()
        };
        c.world.kind = WorldKind::Empty;
        c.world.flight_height_m = start_m;
        c
    }

    #[test]
    fn a_two_action_model_flies_with_the_height_held() {
        let mut env = Env::new(hold_config(5.0, 2.0)).unwrap();
        env.reset(3).unwrap();
        // Output 1 is the yaw rate of a 2-action model; slot 2 is ignored.
        let mut last = None;
        for _ in 0..60 {
            let t = env.step([0.0, 0.0, f32::NAN]).unwrap();
            assert!(!t.info.action_rejected, "the unused slot is not checked");
            last = Some(t);
        }
        let t = last.unwrap();
        let h = env.sim().unwrap().state().height();
        assert!((h - 5.0).abs() < 0.3, "held height {h}");
        // Climbing at most at the hold's clamp: 3 m take at least 3 s.
        assert!(t.info.command[1].abs() <= HOLD_VZ_MAX + 1e-6);
        assert_eq!(t.info.command[2], 0.0, "yaw 0 = the middle of +-60 deg/s");
        // A 2-action model's hold height without its action layout is refused, and back.
        let mut bad = hold_config(5.0, 2.0);
        bad.hold_height_m = None;
        assert!(Env::new(bad).err().unwrap().contains("hold_height_m"));
        let bad = EpisodeConfig {
            hold_height_m: Some(5.0),
            ..Default::default()
        };
        assert!(Env::new(bad).err().unwrap().contains("hold_height_m"));
    }

    #[test]
    fn a_height_hold_model_meta_moves_start_and_goal_to_its_height() {
        let mut meta = ModelMeta::assumed_for_plain(ActionSet::HeightHold);
        meta.hold_height_m = Some(5.0);
        let c = EpisodeConfig::default().with_model_meta(&meta);
        assert_eq!(c.world.flight_height_m, 5.0);
        assert_eq!(c.action_set(), ActionSet::HeightHold);
    }

    #[test]
    fn depth_ablation_replaces_the_network_input() {
        let mut c = EpisodeConfig {
            depth_ablation: Some(DepthAblation::Zeros),
            ..Default::default()
        };
        let mut env = Env::new(c.clone()).unwrap();
        let o = env.reset(5).unwrap();
        assert!(o.depth.iter().all(|v| *v == 0.0));
        c.depth_ablation = Some(DepthAblation::Reference);
        let mut env = Env::new(c).unwrap();
        let want = env.reference_depth().unwrap();
        let o = env.reset(5).unwrap();
        assert_eq!(&o.depth[..], &want[..]);
        let t = env.step([0.0; 3]).unwrap();
        assert_eq!(&t.obs.depth[..], &want[..]);
        // The nearest depth is still measured on the real frame (metrics, not the input).
        assert!(t.info.depth_min_m.is_finite());
        assert_eq!("zeros".parse::<DepthAblation>(), Ok(DepthAblation::Zeros));
        assert!("blank".parse::<DepthAblation>().is_err());
    }

    use crate::sim::geom::Obstacle;
    use crate::sim::world::{WorldDesc, WorldKind};
    use xnav_policy::HOLD_VZ_MAX;

    /// An empty world, start heading north, goal where asked, obstacles as given.
    fn world(goal: [f32; 3], obstacles: Vec<Obstacle>) -> World {
        let cfg = WorldConfig {
            kind: WorldKind::Empty,
            random_start_yaw: false,
            ..Default::default()
        };
        let d: WorldDesc = World::generate(&cfg, 0).unwrap().desc().clone();
        World::from_desc(WorldDesc {
            goal_ned: goal,
            obstacles,
            ..d
        })
        .unwrap()
    }

    /// Run `policy` until the episode ends; returns the last transition and the step count.
    fn run(env: &mut Env, w: World, mut policy: impl FnMut(&Obs) -> [f32; 3]) -> (Transition, u32) {
        let mut obs = env.reset_with_world(w, 0).unwrap();
        for n in 1..=10_000u32 {
            let t = env.step(policy(&obs)).unwrap();
            if t.terminated || t.truncated {
                return (t, n);
            }
            obs = t.obs;
        }
        panic!("episode never ended");
    }

    /// Steer by the angle-to-goal feature, full speed when roughly aligned.
    fn to_goal(o: &Obs) -> [f32; 3] {
        let xi = (o.state[2] - 0.5) * std::f32::consts::TAU;
        let turn = (xi * 3.0).clamp(-1.0, 1.0);
        let fwd = if xi.abs() < 0.3 { 1.0 } else { -1.0 };
        [fwd, (0.5 - o.state[1]) * 4.0, turn]
    }

    #[test]
    fn flying_to_the_goal_is_a_success_worth_ten() {
        let mut env = Env::new(EpisodeConfig::default()).unwrap();
        // goal behind-right: the vehicle must turn first
        let (t, n) = run(&mut env, world([-40.0, 57.1, -2.0], vec![]), to_goal);
        assert_eq!(t.info.outcome, Some(Outcome::Success));
        assert!(t.terminated && !t.truncated);
        assert_eq!(t.reward, 10.0);
        assert!(t.info.goal_distance_m <= 2.0);
        assert!((150..400).contains(&n), "{n} steps");
        let m = env.metrics();
        assert_eq!(m.outcome, Some(Outcome::Success));
        assert!(m.path_m > 68.0 && m.path_m < 85.0, "{}", m.path_m);
        assert!((m.time_s - n as f32 * 0.1).abs() < 1e-3);
        assert_eq!(m.min_obstacle_m, OBSTACLE_QUERY_M, "no obstacles: capped");
        assert!(
            m.total_reward > 10.0 + 40.0,
            "progress rewards add up: {}",
            m.total_reward
        );
        assert_eq!(env.trajectory().len() as u32, n + 1);
        assert_eq!(env.step([0.0; 3]).unwrap_err(), EnvError::EpisodeOver);
    }

    #[test]
    fn hovering_times_out_at_400_steps() {
        let mut env = Env::new(EpisodeConfig::default()).unwrap();
        let (t, n) = run(&mut env, world([0.0, 70.0, -2.0], vec![]), |_| {
            [-1.0, 0.0, 0.0]
        });
        assert_eq!(n, 400);
        assert_eq!(t.info.outcome, Some(Outcome::Timeout));
        assert!(t.truncated && !t.terminated);
        assert!((t.info.time_s - 40.0).abs() < 1e-4);
        assert_eq!(env.metrics().smoothness, 0.0);
    }

    #[test]
    fn leaving_the_square_or_climbing_too_high_is_out_of_area() {
        let mut env = Env::new(EpisodeConfig::default()).unwrap();
        let (t, _) = run(&mut env, world([0.0, -70.0, -2.0], vec![]), |_| {
            [1.0, 0.0, 0.0]
        });
        assert_eq!(t.info.outcome, Some(Outcome::OutOfArea));
        assert!(env.sim().unwrap().state().pos.x > 100.0);
        let (t, _) = run(&mut env, world([0.0, -70.0, -2.0], vec![]), |_| {
            [-1.0, 1.0, 0.0]
        });
        assert_eq!(t.info.outcome, Some(Outcome::OutOfArea));
        assert!(env.sim().unwrap().state().height() > 12.0);
    }

    #[test]
    fn a_rock_ahead_is_a_crash_with_the_paper_reward() {
        let mut env = Env::new(EpisodeConfig::default()).unwrap();
        let rock = Obstacle::Sphere {
            center: [20.0, 0.0, -2.0],
            radius: 2.0,
        };
        let (t, _) = run(&mut env, world([70.0, 0.0, -2.0], vec![rock]), |_| {
            [1.0, 0.0, 0.0]
        });
        assert_eq!(t.info.outcome, Some(Outcome::Crash));
        assert!(t.terminated);
        assert!(t.info.crash.is_some());
        // paper: the crash step gets the continuous part, here with C_obs = 1
        assert_eq!(t.info.reward.c_obs, 1.0);
        assert!(t.reward > -1.0 && t.reward < 0.0, "{}", t.reward);
        assert!(env.metrics().min_obstacle_m < 1.0);
        // the camera saw it coming: near pixels in the centre of the last input
        assert!(
            t.obs.depth[40 * 100 + 50] > 0.85,
            "{}",
            t.obs.depth[40 * 100 + 50]
        );
    }

    #[test]
    fn nan_actions_are_ignored_not_fatal() {
        let mut env = Env::new(EpisodeConfig::default()).unwrap();
        env.reset_with_world(world([0.0, 70.0, -2.0], vec![]), 0)
            .unwrap();
        let t = env.step([1.0, 0.0, 0.0]).unwrap();
        assert!(!t.info.action_rejected);
        let t = env.step([f32::NAN, 0.0, f32::INFINITY]).unwrap();
        assert!(t.info.action_rejected);
        assert_eq!(t.info.command, [4.0, 0.0, 0.0], "previous command kept");
        assert!(t.reward.is_finite() && t.obs.state.iter().all(|v| v.is_finite()));
        assert_eq!(
            env.sim().unwrap().vehicle().rejected(),
            0,
            "never reached the vehicle"
        );
    }

    #[test]
    fn observation_is_the_firmware_preprocessing_of_the_frame() {
        let mut env = Env::new(EpisodeConfig::default()).unwrap();
        let obs = env.reset(5).unwrap();
        let mut again = Box::new([0.0f32; DEPTH_LEN]);
        let f = env.camera().depth_frame();
        xnav_policy::preprocess::depth_to_input(&f, 10.0, &mut again).unwrap();
        assert_eq!(obs.depth, again);
        let sim = env.sim().unwrap();
        let st = xnav_policy::state_features(
            &sim.state().telemetry(),
            sim.world().goal().to_array(),
            &paper_state_scale(),
        );
        assert_eq!(obs.state, st);
        // at the start: 70 m away (d_xy feature 1), at goal height (0.5), at rest
        assert!((obs.state[0] - 1.0).abs() < 1e-6 && (obs.state[1] - 0.5).abs() < 1e-6);
        assert!((obs.state[3]).abs() < 1e-6 && (obs.state[4] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn reference_depth_is_the_view_over_empty_ground_at_flight_height() {
        let mut env = Env::new(EpisodeConfig::default()).unwrap();
        let r = env.reference_depth().unwrap();
        let obs = env
            .reset_with_world(world([0.0, 70.0, -2.0], vec![]), 0)
            .unwrap();
        let worst = r
            .iter()
            .zip(obs.depth.iter())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(worst < 1e-3, "{worst}");
        // sky above the horizon, ground below, nearer (larger) towards the bottom
        assert!(r[..40 * 100].iter().all(|&v| v == 0.0));
        assert!(r[79 * 100 + 50] > r[60 * 100 + 50] && r[60 * 100 + 50] > 0.0);
    }
}
