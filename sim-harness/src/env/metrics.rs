//! What an episode measured: how it ended, its metrics and its flown trajectory.

use serde::{Deserialize, Serialize};

use crate::sim::{Crash, Sim};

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
