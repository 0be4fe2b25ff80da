//! The tick's record in fixed-size fields, filled by the loop into a box the recorder
//! allocated at start-up ([`crate::ports::TickSink`]).

use xnav_policy::{CAM_LEN, DEPTH_LEN, HEAD_INPUTS, MAX_ACTIONS as ACTIONS, STATE_LEN, TEXT_CAP};
use xnav_proto::record::TickRecord;

use crate::safety::CLAUSE_CAP;

/// One tick as the loop saw it, in fixed-size fields: the loop copies into it, the
/// recorder thread makes the [`TickRecord`] from it.
#[derive(Clone, Debug)]
pub struct TickSnapshot {
    /// Tick counter since start.
    pub tick: u64,
    /// Time since the loop started (µs).
    pub t_us: u64,
    /// Id of the depth frame used.
    pub frame_id: u32,
    /// Its age (ms; infinity if there was none).
    pub frame_age_ms: f32,
    /// Telemetry age (ms; infinity if there was none).
    pub telemetry_age_ms: f32,
    /// The autopilot's `time_boot_ms` of that telemetry's LOCAL_POSITION_NED (`None`
    /// before the first).
    pub autopilot_time_boot_ms: Option<u32>,
    /// Position NED (m).
    pub pos_ned: [f32; 3],
    /// Velocity NED (m/s).
    pub vel_ned: [f32; 3],
    /// Heading (rad).
    pub yaw: f32,
    /// Goal NED (m); NaN before navigation anchored it.
    pub goal_ned: [f32; 3],
    /// State features (network units).
    pub state: [f32; STATE_LEN],
    /// Nearest valid depth (m).
    pub depth_min_m: f32,
    /// Mean of the network input.
    pub depth_mean: f32,
    /// Whether `depth_input` holds this tick's input (decimation).
    pub has_input: bool,
    /// The 80x100 input.
    pub depth_input: [f32; DEPTH_LEN],
    /// Network output (tanh).
    pub action: [f32; ACTIONS],
    /// Live rows of the action arrays: the model's action count (2 or 3).
    pub n_actions: usize,
    /// Exact head Shapley values finished since the last snapshot, and the tick they explain.
    pub exact: Option<(u64, [[f32; HEAD_INPUTS]; ACTIONS])>,
    /// Reference output.
    pub reference_action: [f32; ACTIONS],
    /// The 14 head inputs.
    pub head_features: [f32; HEAD_INPUTS],
    /// Head SHAP `[action][input]`.
    pub head_shap: [[f32; HEAD_INPUTS]; ACTIONS],
    /// SHAP-CAM `[action][20*25]`.
    pub shap_cam: [[f32; CAM_LEN]; ACTIONS],
    /// The policy's own sentence.
    pub policy_text: heapless::String<TEXT_CAP>,
    /// The supervisor's clause when it overrode the policy (empty otherwise); the sentence
    /// shown is composed from the two by the record.
    pub override_text: heapless::String<CLAUSE_CAP>,
    /// Command after safety `[v_forward, v_down, yaw_rate]`.
    pub command: [f32; 3],
    /// Whether a setpoint went out.
    pub sent: bool,
    /// Supervisor rule name.
    pub safety: &'static str,
    /// Handshake state name.
    pub mode: &'static str,
    /// Tick duration (µs).
    pub tick_us: u32,
    /// The tick ran past its period.
    pub overrun: bool,
}

impl TickSnapshot {
    /// A zeroed snapshot on the heap (about 40 kB).
    pub fn new_boxed() -> Box<Self> {
        Box::new(Self {
            tick: 0,
            t_us: 0,
            frame_id: 0,
            frame_age_ms: 0.0,
            telemetry_age_ms: 0.0,
            autopilot_time_boot_ms: None,
            pos_ned: [0.0; 3],
            vel_ned: [0.0; 3],
            yaw: 0.0,
            goal_ned: [0.0; 3],
            state: [0.0; STATE_LEN],
            depth_min_m: 0.0,
            depth_mean: 0.0,
            has_input: false,
            depth_input: [0.0; DEPTH_LEN],
            action: [0.0; ACTIONS],
            n_actions: ACTIONS,
            exact: None,
            reference_action: [0.0; ACTIONS],
            head_features: [0.0; HEAD_INPUTS],
            head_shap: [[0.0; HEAD_INPUTS]; ACTIONS],
            shap_cam: [[0.0; CAM_LEN]; ACTIONS],
            policy_text: heapless::String::new(),
            override_text: heapless::String::new(),
            command: [0.0; 3],
            sent: false,
            safety: "",
            mode: "",
            tick_us: 0,
            overrun: false,
        })
    }

    /// The schema's record (allocates: recorder thread only).
    pub fn to_record(&self) -> TickRecord {
        let mut r = TickRecord {
            tick: self.tick,
            t_us: self.t_us,
            episode: 0,
            frame_id: self.frame_id,
            frame_age_ms: self.frame_age_ms,
            telemetry_age_ms: self.telemetry_age_ms,
            autopilot_time_boot_ms: self.autopilot_time_boot_ms,
            pos_ned: self.pos_ned,
            vel_ned: self.vel_ned,
            yaw: self.yaw,
            goal_ned: self.goal_ned,
            state: self.state,
            depth_min_m: self.depth_min_m,
            depth_mean: self.depth_mean,
            depth_input: self.has_input.then(|| self.depth_input.to_vec()),
            command: self.command,
            sent: self.sent,
            safety: self.safety.to_string(),
            mode: self.mode.to_string(),
            tick_us: self.tick_us,
            overrun: self.overrun,
            ..TickRecord::default()
        };
        r.set_explanation(
            self.n_actions.clamp(1, ACTIONS),
            &self.action,
            &self.reference_action,
            &self.head_features,
            &self.head_shap,
            &self.shap_cam,
            self.exact.as_ref().map(|(t, e)| (*t, &e[..])),
        );
        let clause = (!self.override_text.is_empty()).then_some(self.override_text.as_str());
        r.set_sentence(clause, &self.policy_text);
        r
    }
}
