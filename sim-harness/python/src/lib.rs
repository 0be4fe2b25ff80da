//! `xnav_gym.xnav_gym_native`: the harness's lockstep [`sim_harness::episode::Env`] for Python.
//!
//! Observations cross as little-endian f32 bytes (the Python side views them with
//! `numpy.frombuffer`, no copy per element, no numpy C API needed); the observation is
//! made by the firmware's own preprocessing, so training sees what the daemon feeds the net.
#![allow(unsafe_op_in_unsafe_fn)]

use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use sim_harness::episode::{Env, EpisodeConfig, Obs};

fn obs_bytes<'py>(py: Python<'py>, obs: &Obs) -> (Bound<'py, PyBytes>, Vec<f32>) {
    let mut bytes = Vec::with_capacity(obs.depth.len() * 4);
    for v in obs.depth.iter() {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    (PyBytes::new(py, &bytes), obs.state.to_vec())
}

/// The lockstep environment: `reset(seed)`, `step(action)`.
///
/// Sendable (the harness's `Env` is `Send + Sync`; pyo3 guards `&mut self` itself), so an
/// env can be created in one thread and stepped in another, and vector envs
/// (`gymnasium.vector.AsyncVectorEnv`, SB3's `SubprocVecEnv`) can hold it.
#[pyclass]
struct NativeEnv {
    env: Env,
}

/// Compile-time proof that the env crosses threads.
const _: fn() = || {
    fn send_sync<T: Send + Sync>() {}
    send_sync::<Env>();
};

#[pymethods]
impl NativeEnv {
    /// `config_json`: an `EpisodeConfig` as JSON (missing fields take the paper's defaults).
    #[new]
    fn new(config_json: &str) -> PyResult<Self> {
        let cfg: EpisodeConfig = serde_json::from_str(config_json)
            .map_err(|e| PyValueError::new_err(format!("episode config: {e}")))?;
        let env = Env::new(cfg).map_err(PyValueError::new_err)?;
        Ok(Self { env })
    }

    /// The effective configuration as JSON.
    fn config_json(&self) -> PyResult<String> {
        serde_json::to_string(self.env.config()).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// Start the episode of `seed`: returns (depth bytes, state list).
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: u64,
    ) -> PyResult<(Bound<'py, PyBytes>, Vec<f32>)> {
        let obs = self.env.reset(seed).map_err(PyRuntimeError::new_err)?;
        Ok(obs_bytes(py, &obs))
    }

    /// One control step with `action` in tanh units, one value per model output (3, or 2
    /// for a height-hold config): (depth, state, reward, terminated, truncated, info).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: Vec<f32>,
    ) -> PyResult<(
        Bound<'py, PyBytes>,
        Vec<f32>,
        f32,
        bool,
        bool,
        Bound<'py, PyDict>,
    )> {
        let n = self.env.config().actions.len();
        if action.len() != n {
            return Err(pyo3::exceptions::PyValueError::new_err(format!(
                "action has {} values, this env's model has {n} outputs",
                action.len()
            )));
        }
        let mut a = [0.0f32; xnav_policy::MAX_ACTIONS];
        a[..n].copy_from_slice(&action);
        let t = self
            .env
            .step(a)
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        let (d, s) = obs_bytes(py, &t.obs);
        let info = PyDict::new(py);
        info.set_item("step", t.info.step)?;
        info.set_item("time_s", t.info.time_s)?;
        info.set_item("outcome", t.info.outcome.map(|o| o.as_str()))?;
        info.set_item("goal_distance_m", t.info.goal_distance_m)?;
        info.set_item("nearest_obstacle_m", t.info.nearest_obstacle_m)?;
        info.set_item("depth_min_m", t.info.depth_min_m)?;
        info.set_item("command", t.info.command.to_vec())?;
        info.set_item("action_rejected", t.info.action_rejected)?;
        Ok((d, s, t.reward, t.terminated, t.truncated, info))
    }

    /// The DeepSHAP reference depth (flight height, no obstacle), network units, as bytes.
    fn reference_depth<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let d = self
            .env
            .reference_depth()
            .map_err(PyRuntimeError::new_err)?;
        let mut bytes = Vec::with_capacity(d.len() * 4);
        for v in d.iter() {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        Ok(PyBytes::new(py, &bytes))
    }

    /// Position NED and yaw of the vehicle, and the goal NED (for plots and experts).
    fn pose(&self) -> PyResult<(Vec<f32>, f32, Vec<f32>)> {
        let sim = self
            .env
            .sim()
            .ok_or_else(|| PyRuntimeError::new_err("env: call reset() first"))?;
        let s = sim.state();
        let t = s.telemetry();
        let g = sim.world().goal();
        Ok((t.pos_ned.to_vec(), t.yaw, vec![g.x, g.y, g.z]))
    }

    /// Privileged ranging for demonstration experts: distance (m, capped at `max_m`) to the
    /// first obstacle along horizontal rays at yaw offsets `offsets_rad` from the heading,
    /// from the vehicle position shifted `dz_m` down (NED), via rapier's own ray cast.
    fn lidar(&self, offsets_rad: Vec<f32>, dz_m: f32, max_m: f32) -> PyResult<Vec<f32>> {
        let sim = self
            .env
            .sim()
            .ok_or_else(|| PyRuntimeError::new_err("env: call reset() first"))?;
        let t = sim.state().telemetry();
        let o = rapier3d::glamx::Vec3::new(t.pos_ned[0], t.pos_ned[1], t.pos_ned[2] + dz_m);
        Ok(offsets_rad
            .iter()
            .map(|a| {
                let y = t.yaw + a;
                let d = rapier3d::glamx::Vec3::new(y.cos(), y.sin(), 0.0);
                sim.physics().cast_ray(o, d, max_m).unwrap_or(max_m)
            })
            .collect())
    }

    /// The viewer frame (`render_mode="rgb_array"`): the network's depth input and the
    /// top-down view side by side, as (height, width, RGB bytes row-major).
    fn render_rgb<'py>(&self, py: Python<'py>) -> PyResult<(u32, u32, Bound<'py, PyBytes>)> {
        let sim = self
            .env
            .sim()
            .ok_or_else(|| PyRuntimeError::new_err("env: call reset() first"))?;
        let img = sim_harness::plot::render_view(
            &self.env.obs().depth[..],
            sim.world(),
            self.env.trajectory(),
            self.env.metrics().outcome,
        );
        Ok((img.height(), img.width(), PyBytes::new(py, img.as_raw())))
    }

    /// Episode metrics as JSON.
    fn metrics_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.env.metrics())
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }
}

fn f32_bytes<'py>(py: Python<'py>, v: impl IntoIterator<Item = f32>) -> Bound<'py, PyBytes> {
    let bytes: Vec<u8> = v.into_iter().flat_map(f32::to_le_bytes).collect();
    PyBytes::new(py, &bytes)
}

/// `bytes` (little-endian f32, as numpy's `<f4`) into `out`, checked for length and range.
fn read_f32(bytes: &[u8], out: &mut [f32], what: &str) -> PyResult<()> {
    if bytes.len() != out.len() * 4 {
        return Err(PyValueError::new_err(format!(
            "{what}: {} values, expected {}",
            bytes.len() / 4,
            out.len()
        )));
    }
    for (o, c) in out.iter_mut().zip(bytes.chunks_exact(4)) {
        *o = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
    }
    if let Some(i) = out.iter().position(|v| !(0.0..=1.0).contains(v)) {
        return Err(PyValueError::new_err(format!(
            "{what}[{i}] = {} is outside 0..1 (network units)",
            out[i]
        )));
    }
    Ok(())
}

/// The firmware's policy engine: the actor ONNX file run and explained exactly as
/// `xnavd` and `xnav explain` do (single-pass DeepSHAP against the model's reference,
/// SHAP-CAM, the sentence), without torch.
#[pyclass]
struct NativePolicy {
    policy: xnav_policy::Policy,
    expl: Box<xnav_policy::Explanation>,
    px: Box<xnav_policy::PixelExplanation>,
    depth: Box<xnav_policy::DepthImage>,
    state: xnav_policy::StateVec,
}

impl NativePolicy {
    fn input(&mut self, depth: &[u8], state: &[u8]) -> PyResult<()> {
        read_f32(depth, &mut self.depth[..], "depth")?;
        read_f32(state, &mut self.state, "state")
    }
}

#[pymethods]
impl NativePolicy {
    /// Load `path`. A plain export without xnav metadata needs `reference` =
    /// (depth bytes, state bytes), the DeepSHAP reference; with metadata it replaces the
    /// model's own.
    #[new]
    #[pyo3(signature = (path, reference=None))]
    fn new(path: &str, reference: Option<(Vec<u8>, Vec<u8>)>) -> PyResult<Self> {
        let (policy, note) = xnav_policy::Policy::load_allow_plain(std::path::Path::new(path))
            .map_err(|e| PyValueError::new_err(format!("{path}: {e}")))?;
        let mut me = Self {
            policy,
            expl: xnav_policy::Explanation::new(),
            px: xnav_policy::PixelExplanation::new(),
            depth: Box::new([0.0; xnav_policy::DEPTH_LEN]),
            state: [0.0; xnav_policy::STATE_LEN],
        };
        match (reference, note) {
            (Some((d, st)), _) => {
                me.input(&d, &st)?;
                let (d, st) = (me.depth.clone(), me.state);
                me.policy.set_reference(&d, &st);
            }
            (None, Some(note)) => {
                return Err(PyValueError::new_err(format!(
                    "{path}: {note}; a model without xnav metadata has no reference input: \
                     pass reference=(depth, state)"
                )))
            }
            (None, None) => {}
        }
        Ok(me)
    }

    /// Number of outputs (3, or 2 for a height-hold model).
    fn n_actions(&self) -> usize {
        self.policy.action_set().len()
    }

    /// The model metadata (actions, ranges, reference state, ...) as JSON.
    fn meta_json(&self) -> PyResult<String> {
        serde_json::to_string(self.policy.meta())
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// Actions in tanh units for one input (depth 8000 and state 6 values as `<f4` bytes).
    fn act<'py>(
        &mut self,
        py: Python<'py>,
        depth: &[u8],
        state: &[u8],
    ) -> PyResult<Bound<'py, PyBytes>> {
        self.input(depth, state)?;
        let n = self.n_actions();
        let a = self.policy.forward(&self.depth, &self.state);
        Ok(f32_bytes(py, a[..n].iter().copied()))
    }

    /// Head DeepSHAP, SHAP-CAM and the sentence for one input: (action, reference_action,
    /// head_features, head_shap [n x 14], shap_cam [n x 20 x 25] as bytes, text).
    #[allow(clippy::type_complexity)]
    fn explain<'py>(
        &mut self,
        py: Python<'py>,
        depth: &[u8],
        state: &[u8],
    ) -> PyResult<(
        Bound<'py, PyBytes>,
        Bound<'py, PyBytes>,
        Bound<'py, PyBytes>,
        Bound<'py, PyBytes>,
        Bound<'py, PyBytes>,
        String,
    )> {
        self.input(depth, state)?;
        self.policy
            .explain(&self.depth, &self.state, &mut self.expl);
        let e = &self.expl;
        let n = e.set.len();
        Ok((
            f32_bytes(py, e.action[..n].iter().copied()),
            f32_bytes(py, e.reference_action[..n].iter().copied()),
            f32_bytes(py, e.head_features.iter().copied()),
            f32_bytes(py, e.head_shap[..n].iter().flatten().copied()),
            f32_bytes(py, e.shap_cam[..n].iter().flatten().copied()),
            e.text.as_str().to_string(),
        ))
    }

    /// Pixel-level DeepSHAP for one input: (depth_shap [n x 80 x 100], state_shap [n x 6]).
    fn explain_pixels<'py>(
        &mut self,
        py: Python<'py>,
        depth: &[u8],
        state: &[u8],
    ) -> PyResult<(Bound<'py, PyBytes>, Bound<'py, PyBytes>)> {
        self.input(depth, state)?;
        self.policy
            .explain_pixels(&self.depth, &self.state, &mut self.px);
        let n = self.px.set.len();
        Ok((
            f32_bytes(py, self.px.depth_shap[..n].iter().flatten().copied()),
            f32_bytes(py, self.px.state_shap[..n].iter().flatten().copied()),
        ))
    }
}

/// The native module.
#[pymodule]
fn xnav_gym_native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeEnv>()?;
    m.add_class::<NativePolicy>()?;
    Ok(())
}
