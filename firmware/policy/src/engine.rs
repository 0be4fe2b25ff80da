//! The loaded policy: weights in fixed arrays, the reference pass done once, scratch
//! buffers for the activations DeepSHAP needs. API fixed; bodies by the policy-engine work.

use std::path::Path;

use crate::{
    model::{ModelError, ModelMeta},
    DepthImage, Explanation, PixelExplanation, StateVec, ACTIONS,
};

/// The actor, ready to run and explain with no allocation per call.
pub struct Policy {
    meta: ModelMeta,
}

impl Policy {
    /// Load and validate an ONNX actor (legacy or dynamo export) and its metadata;
    /// runs the reference forward pass once.
    pub fn load(path: &Path) -> Result<Policy, ModelError> {
        todo!("policy engine: load {}", path.display())
    }

    /// The model's metadata (action ranges, scaling, reference).
    pub fn meta(&self) -> &ModelMeta {
        &self.meta
    }

    /// Replace the DeepSHAP reference input (re-runs the reference pass; allocation-free).
    pub fn set_reference(&mut self, depth: &DepthImage, state: &StateVec) {
        todo!("policy engine: set_reference {} {state:?}", depth.len())
    }

    /// Plain forward pass: tanh outputs in -1..1.
    pub fn forward(&mut self, depth: &DepthImage, state: &StateVec) -> [f32; ACTIONS] {
        todo!("policy engine: forward {} {state:?}", depth.len())
    }

    /// Forward + head DeepSHAP + SHAP-CAM + sentence, into `out`; no allocation.
    pub fn explain(&mut self, depth: &DepthImage, state: &StateVec, out: &mut Explanation) {
        todo!("policy engine: explain {} {state:?} {}", depth.len(), out.text)
    }

    /// Pixel-level DeepSHAP of all actions (after a forward of the same input); no allocation.
    pub fn explain_pixels(
        &mut self,
        depth: &DepthImage,
        state: &StateVec,
        out: &mut PixelExplanation,
    ) {
        todo!("policy engine: pixels {} {state:?} {}", depth.len(), out.state_shap.len())
    }

    /// Tanh units to physical units (`low + (t+1)/2 (high-low)` per action).
    pub fn to_physical(&self, action: &[f32; ACTIONS]) -> [f32; ACTIONS] {
        let mut out = [0.0; ACTIONS];
        for (i, (a, spec)) in action.iter().zip(&self.meta.actions).enumerate() {
            out[i] = spec.low + (a + 1.0) * 0.5 * (spec.high - spec.low);
        }
        out
    }
}
