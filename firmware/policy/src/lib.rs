//! The paper's TD3 actor, explained: forward pass, single-pass DeepSHAP (head and pixel
//! level), SHAP-CAM and a sentence, all on buffers sized by compile-time constants and
//! allocated once in [`Policy::load`] / [`Explanation::new`].
//!
//! Logic only: no I/O types beyond reading the model file at load. The daemon, the
//! harness and the `xnav` tool all link this one crate, so what is evaluated in
//! simulation is exactly what flies.
#![warn(missing_docs)]

pub mod features;
mod kernels;
pub mod model;
mod onnx;
pub mod onnx_build;
pub mod onnx_pb;
pub mod preprocess;
pub mod text;
#[cfg(feature = "tract-ref")]
pub mod tract_ref;

pub use features::{state_features, Telemetry};
pub use model::{
    hold_vz, ActionKind, ActionSet, ActionSpec, Command, ModelError, ModelMeta, StateScale,
    HOLD_KP, HOLD_VZ_MAX,
};

/// Depth image height fed to the network (rows).
pub const DEPTH_H: usize = 80;
/// Depth image width fed to the network (columns).
pub const DEPTH_W: usize = 100;
/// Number of depth pixels (row-major `DEPTH_H x DEPTH_W`).
pub const DEPTH_LEN: usize = DEPTH_H * DEPTH_W;
/// State features: `d_xy, d_z, xi, v_xy, v_z, yaw_rate`, each scaled to 0..1.
pub const STATE_LEN: usize = 6;
/// Channels of every conv layer, and so CNN features after global average pooling.
pub const CNN_FEATURES: usize = 8;
/// Head inputs: 8 CNN features followed by the 6 state features.
pub const HEAD_INPUTS: usize = CNN_FEATURES + STATE_LEN;
/// First hidden layer width of the head.
pub const HIDDEN1: usize = 64;
/// Second hidden layer width of the head.
pub const HIDDEN2: usize = 32;
/// Most actions a model may have: forward speed, vertical speed, yaw rate (tanh units,
/// -1..1). A height-hold model has 2 (forward speed, yaw rate); buffers are sized for 3 and
/// the model's [`ActionSet`] says how many rows are live.
pub const MAX_ACTIONS: usize = 3;
/// Height of the last conv activation map (before its pool), the SHAP-CAM grid.
pub const CAM_H: usize = 20;
/// Width of the last conv activation map (before its pool), the SHAP-CAM grid.
pub const CAM_W: usize = 25;
/// Cells of one SHAP-CAM map.
pub const CAM_LEN: usize = CAM_H * CAM_W;
/// Capacity of the explanation sentence, bytes.
pub const TEXT_CAP: usize = 256;

/// A network-ready depth image: row-major 80x100, 0..1, near = 1, far (or no return) = 0.
pub type DepthImage = [f32; DEPTH_LEN];
/// Network-ready state features, each 0..1 (see [`features`]).
pub type StateVec = [f32; STATE_LEN];

/// Names of the 14 head inputs, in head order (8 CNN, 6 state): for JSON, logs and text.
pub const HEAD_INPUT_NAMES: [&str; HEAD_INPUTS] = [
    "cnn0", "cnn1", "cnn2", "cnn3", "cnn4", "cnn5", "cnn6", "cnn7", "d_xy", "d_z", "xi", "v_xy",
    "v_z", "yaw_rate",
];

/// Everything the loop needs to say why it commanded what it did, for one tick.
///
/// Allocate once with [`Explanation::new`] (boxed: it is a few kB) and reuse every tick.
#[derive(Clone, Debug)]
pub struct Explanation {
    /// The model's outputs: only the first `set.len()` rows of the arrays below are live
    /// (the rest stay zero).
    pub set: ActionSet,
    /// Network output (tanh units, -1..1).
    pub action: [f32; MAX_ACTIONS],
    /// Network output for the reference input.
    pub reference_action: [f32; MAX_ACTIONS],
    /// The 14 head inputs: 8 CNN features (GAP of the last conv block) then 6 state features.
    pub head_features: [f32; HEAD_INPUTS],
    /// DeepSHAP attributions of the head inputs, `[action][head input]`; each row sums to
    /// `action - reference_action`.
    pub head_shap: [[f32; HEAD_INPUTS]; MAX_ACTIONS],
    /// SHAP-CAM per action: `sum_k head_shap[a][k] * A_k` over the 8 last-conv maps, row-major 20x25.
    pub shap_cam: [[f32; CAM_LEN]; MAX_ACTIONS],
    /// The sentence: one clause per action with its main driver(s).
    pub text: heapless::String<TEXT_CAP>,
}

/// Pixel-level DeepSHAP of all actions: allocate once with [`PixelExplanation::new`].
#[derive(Clone, Debug)]
pub struct PixelExplanation {
    /// The model's outputs: only the first `set.len()` rows below are live.
    pub set: ActionSet,
    /// Attribution of each depth pixel, `[action][row-major 80x100]`.
    pub depth_shap: [[f32; DEPTH_LEN]; MAX_ACTIONS],
    /// Attribution of each state feature, `[action][feature]`.
    pub state_shap: [[f32; STATE_LEN]; MAX_ACTIONS],
}

mod engine;
pub use engine::{check_input, upsample_cam, InputError, Kernels, LoadNote, Policy};
pub use exact::ExactHeadShapley;
mod exact;
pub use onnx::sidecar_paths;

impl Explanation {
    /// A zeroed explanation on the heap, to be filled in place every tick.
    pub fn new() -> Box<Self> {
        Box::new(Self {
            set: ActionSet::Full,
            action: [0.0; MAX_ACTIONS],
            reference_action: [0.0; MAX_ACTIONS],
            head_features: [0.0; HEAD_INPUTS],
            head_shap: [[0.0; HEAD_INPUTS]; MAX_ACTIONS],
            shap_cam: [[0.0; CAM_LEN]; MAX_ACTIONS],
            text: heapless::String::new(),
        })
    }
}

impl PixelExplanation {
    /// A zeroed pixel-level explanation on the heap, to be filled in place.
    pub fn new() -> Box<Self> {
        Box::new(Self {
            set: ActionSet::Full,
            depth_shap: [[0.0; DEPTH_LEN]; MAX_ACTIONS],
            state_shap: [[0.0; STATE_LEN]; MAX_ACTIONS],
        })
    }
}

impl Explanation {
    /// The live actions (tanh units), in output order.
    pub fn actions(&self) -> &[f32] {
        &self.action[..self.set.len()]
    }
}
