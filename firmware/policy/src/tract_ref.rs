//! tract's own execution of the same ONNX file: the independent reference our forward pass
//! is tested against, and the baseline `xnav bench` measures in the same process. Behind
//! the `tract-ref` feature: tests and tools only, never the flight binary.
//! Planned once, run many (it still allocates per run: not for the control loop).

use std::path::Path;

use tract_onnx::prelude::*;

use crate::model::ModelError;
use crate::{DepthImage, StateVec, DEPTH_H, DEPTH_W, MAX_ACTIONS, STATE_LEN};

/// tract's optimised plan of the actor, with a spawned state reused across runs.
pub struct TractActor {
    state: TypedSimpleState,
    depth_first: bool,
}

impl TractActor {
    /// Parse, type with batch 1, optimise and plan the model at `path`.
    pub fn load(path: &Path) -> Result<TractActor, ModelError> {
        let e = |m: &str, x: TractError| {
            ModelError::Invalid(format!("{}: tract: {m}: {x:#}", path.display()))
        };
        let mut model = tract_onnx::onnx()
            .model_for_path(path)
            .map_err(|x| e("parse", x))?;
        let names: Vec<String> = model
            .input_outlets()
            .map_err(|x| e("inputs", x))?
            .iter()
            .map(|o| model.node(o.node).name.clone())
            .collect();
        if names.len() != 2 {
            return Err(ModelError::Invalid(format!(
                "{}: tract: {} inputs, expected 2",
                path.display(),
                names.len()
            )));
        }
        let depth_first = names[1] != "depth";
        let depth_fact = f32::fact([1, 1, DEPTH_H, DEPTH_W]);
        let state_fact = f32::fact([1, STATE_LEN]);
        let (f0, f1) = if depth_first {
            (depth_fact, state_fact)
        } else {
            (state_fact, depth_fact)
        };
        model = model
            .with_input_fact(0, f0.into())
            .and_then(|m| m.with_input_fact(1, f1.into()))
            .map_err(|x| e("input facts", x))?;
        let plan = model
            .into_optimized()
            .map_err(|x| e("optimise", x))?
            .into_runnable()
            .map_err(|x| e("plan", x))?;
        let state = plan.spawn().map_err(|x| e("spawn", x))?;
        Ok(TractActor { state, depth_first })
    }

    /// One forward pass: tanh outputs (2 or 3; rows past the model's count are 0, as
    /// [`crate::Policy::forward`] returns them).
    pub fn run(
        &mut self,
        depth: &DepthImage,
        state: &StateVec,
    ) -> Result<[f32; MAX_ACTIONS], ModelError> {
        let e = |x: TractError| ModelError::Invalid(format!("tract run: {x:#}"));
        let d = Tensor::from_shape(&[1, 1, DEPTH_H, DEPTH_W], depth).map_err(e)?;
        let s = Tensor::from_shape(&[1, STATE_LEN], state).map_err(e)?;
        let inputs = if self.depth_first {
            tvec!(d.into(), s.into())
        } else {
            tvec!(s.into(), d.into())
        };
        let out = self.state.run(inputs).map_err(e)?;
        let view = out[0].to_plain_array_view::<f32>().map_err(e)?;
        let v: Vec<f32> = view.iter().copied().collect();
        if !(2..=MAX_ACTIONS).contains(&v.len()) {
            return Err(ModelError::Invalid(format!(
                "tract run: {} outputs, expected 2 or 3",
                v.len()
            )));
        }
        let mut out = [0.0; MAX_ACTIONS];
        out[..v.len()].copy_from_slice(&v);
        Ok(out)
    }
}
