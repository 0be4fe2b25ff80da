//! The paper's reward (eq. 3-5): its weights and the terms of one step.

use serde::{Deserialize, Serialize};

use super::Outcome;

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
