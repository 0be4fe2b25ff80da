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

mod config;
mod metrics;
mod reward;
#[cfg(test)]
mod tests;

pub use config::{paper_actions, paper_state_scale, DepthAblation, EpisodeConfig};
pub use metrics::{EpisodeMetrics, Outcome, TrajPoint};
pub use reward::{reward, RewardConfig, RewardInputs, RewardTerms};

use serde::Serialize;
use xnav_policy::{
    ActionSet, ActionSpec, Command as PolicyCommand, DepthImage, ModelMeta, StateVec, DEPTH_LEN,
    MAX_ACTIONS,
};

use crate::sim::camera::{reference_depth, DepthCamera};
use crate::sim::clock::Ticker;
use crate::sim::vehicle::{Command, Frame};
use crate::sim::world::World;
use crate::sim::{Crash, Sim};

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
