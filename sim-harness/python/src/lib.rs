//! `xnav._native`: the harness's lockstep [`sim_harness::env::Env`] for Python.
//!
//! and the firmware's policy engine for the `xnav` Python package.
//!
//! The env's observations cross as little-endian f32 bytes (the Python side views them
//! with `numpy.frombuffer`, no copy per element); the observation is made by the
//! firmware's own preprocessing, so training sees what the daemon feeds the net. The
//! policy's inputs and results cross as numpy arrays (rust-numpy), a batch at a time.
#![allow(unsafe_op_in_unsafe_fn)]

use numpy::{IntoPyArray, PyReadonlyArrayDyn};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use sim_harness::env::{Env, EpisodeConfig, Obs};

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
        let img = sim_harness::env::plot::render_view(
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

/// Network-unit inputs must be in 0..1: the first value outside, as an error.
fn check_units(v: &[f32], what: &str, row_len: usize) -> PyResult<()> {
    match v.iter().position(|x| !(0.0..=1.0).contains(x)) {
        None => Ok(()),
        Some(i) => Err(PyValueError::new_err(format!(
            "{what} [{}][{}] = {} is outside 0..1 (network units)",
            i / row_len,
            i % row_len,
            v[i]
        ))),
    }
}

/// A batch of inputs as numpy hands it over (float32, C-contiguous: read in place, no
/// copy): `depth` B x 8000 values, `state` B x 6, checked for length and range.
fn batch<'a>(
    depth: &'a PyReadonlyArrayDyn<'_, f32>,
    state: &'a PyReadonlyArrayDyn<'_, f32>,
) -> PyResult<(usize, &'a [f32], &'a [f32])> {
    use xnav_policy::{DEPTH_LEN, STATE_LEN};
    let contiguous = |what: &str| {
        PyValueError::new_err(format!("{what}: expected a C-contiguous float32 array"))
    };
    let d = depth.as_slice().map_err(|_| contiguous("depth"))?;
    let s = state.as_slice().map_err(|_| contiguous("state"))?;
    if s.is_empty() || s.len() % STATE_LEN != 0 {
        return Err(PyValueError::new_err(format!(
            "state: {} values, expected B x {STATE_LEN}",
            s.len()
        )));
    }
    let b = s.len() / STATE_LEN;
    if d.len() != b * DEPTH_LEN {
        return Err(PyValueError::new_err(format!(
            "depth: {} values for a batch of {b} states, expected {b} x {DEPTH_LEN}",
            d.len()
        )));
    }
    check_units(d, "depth", DEPTH_LEN)?;
    check_units(s, "state", STATE_LEN)?;
    Ok((b, d, s))
}

/// The firmware's policy engine: the actor ONNX file run and explained exactly as
/// `xnavd` and `xnav explain` do (single-pass DeepSHAP against the model's reference,
/// SHAP-CAM, the sentence), without torch. Arrays cross as numpy arrays both ways (read
/// in place, results moved into new arrays); a batch runs here, not in a Python loop.
#[pyclass]
struct NativePolicy {
    policy: xnav_policy::Policy,
    expl: Box<xnav_policy::Explanation>,
    px: Box<xnav_policy::PixelExplanation>,
    depth: Box<xnav_policy::DepthImage>,
    state: xnav_policy::StateVec,
}

impl NativePolicy {
    /// Row `i` of a batch into the engine's input buffers.
    fn load_row(&mut self, d: &[f32], s: &[f32], i: usize) {
        use xnav_policy::{DEPTH_LEN, STATE_LEN};
        self.depth
            .copy_from_slice(&d[i * DEPTH_LEN..(i + 1) * DEPTH_LEN]);
        self.state
            .copy_from_slice(&s[i * STATE_LEN..(i + 1) * STATE_LEN]);
    }
}

/// `v` as a numpy array of `shape` (moved, not copied).
fn shaped<'py, Sh: numpy::ndarray::ShapeBuilder>(
    py: Python<'py>,
    shape: Sh,
    v: Vec<f32>,
) -> PyResult<Bound<'py, numpy::PyArray<f32, Sh::Dim>>> {
    numpy::ndarray::Array::from_shape_vec(shape, v)
        .map(|a| a.into_pyarray(py))
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))
}

#[pymethods]
impl NativePolicy {
    /// Load `path`. A plain export without xnav metadata needs `reference` =
    /// (depth [80 x 100], state [6]), the DeepSHAP reference; with metadata it replaces
    /// the model's own.
    #[new]
    #[pyo3(signature = (path, reference=None))]
    fn new(
        path: &str,
        reference: Option<(PyReadonlyArrayDyn<'_, f32>, PyReadonlyArrayDyn<'_, f32>)>,
    ) -> PyResult<Self> {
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
                let (b, d, st) = batch(&d, &st)?;
                if b != 1 {
                    return Err(PyValueError::new_err("reference: one input, not a batch"));
                }
                me.load_row(d, st, 0);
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

    /// Actions in tanh units of a batch: [B x n].
    fn act<'py>(
        &mut self,
        py: Python<'py>,
        depth: PyReadonlyArrayDyn<'py, f32>,
        state: PyReadonlyArrayDyn<'py, f32>,
    ) -> PyResult<Bound<'py, numpy::PyArray2<f32>>> {
        let (b, d, s) = batch(&depth, &state)?;
        let n = self.n_actions();
        let mut out = Vec::with_capacity(b * n);
        for i in 0..b {
            self.load_row(d, s, i);
            let a = self.policy.forward(&self.depth, &self.state);
            out.extend_from_slice(&a[..n]);
        }
        shaped(py, (b, n), out)
    }

    /// Head DeepSHAP, SHAP-CAM and the sentence of a batch: (action [B x n],
    /// reference_action [n], head_features [B x 14], head_shap [B x n x 14], shap_cam
    /// [B x n x 20 x 25], texts [B]).
    #[allow(clippy::type_complexity)]
    fn explain<'py>(
        &mut self,
        py: Python<'py>,
        depth: PyReadonlyArrayDyn<'py, f32>,
        state: PyReadonlyArrayDyn<'py, f32>,
    ) -> PyResult<(
        Bound<'py, numpy::PyArray2<f32>>,
        Bound<'py, numpy::PyArray1<f32>>,
        Bound<'py, numpy::PyArray2<f32>>,
        Bound<'py, numpy::PyArray3<f32>>,
        Bound<'py, numpy::PyArray4<f32>>,
        Vec<String>,
    )> {
        use xnav_policy::{CAM_H, CAM_W, HEAD_INPUTS};
        let (b, d, s) = batch(&depth, &state)?;
        let n = self.n_actions();
        let mut action = Vec::with_capacity(b * n);
        let mut head = Vec::with_capacity(b * HEAD_INPUTS);
        let mut head_shap = Vec::with_capacity(b * n * HEAD_INPUTS);
        let mut cam = Vec::with_capacity(b * n * CAM_H * CAM_W);
        let mut texts = Vec::with_capacity(b);
        for i in 0..b {
            self.load_row(d, s, i);
            self.policy
                .explain(&self.depth, &self.state, &mut self.expl);
            let e = &self.expl;
            action.extend_from_slice(&e.action[..n]);
            head.extend_from_slice(&e.head_features);
            head_shap.extend(e.head_shap[..n].iter().flatten());
            cam.extend(e.shap_cam[..n].iter().flatten());
            texts.push(e.text.as_str().to_string());
        }
        // The same for every row: the model's reference input's action.
        let reference = self.expl.reference_action[..n].to_vec();
        Ok((
            shaped(py, (b, n), action)?,
            reference.into_pyarray(py),
            shaped(py, (b, HEAD_INPUTS), head)?,
            shaped(py, (b, n, HEAD_INPUTS), head_shap)?,
            shaped(py, (b, n, CAM_H, CAM_W), cam)?,
            texts,
        ))
    }

    /// Pixel-level DeepSHAP of a batch: (depth_shap [B x n x 80 x 100], state_shap
    /// [B x n x 6]).
    #[allow(clippy::type_complexity)]
    fn explain_pixels<'py>(
        &mut self,
        py: Python<'py>,
        depth: PyReadonlyArrayDyn<'py, f32>,
        state: PyReadonlyArrayDyn<'py, f32>,
    ) -> PyResult<(
        Bound<'py, numpy::PyArray4<f32>>,
        Bound<'py, numpy::PyArray3<f32>>,
    )> {
        use xnav_policy::{DEPTH_H, DEPTH_W, STATE_LEN};
        let (b, d, s) = batch(&depth, &state)?;
        let n = self.n_actions();
        let mut ds = Vec::with_capacity(b * n * DEPTH_H * DEPTH_W);
        let mut ss = Vec::with_capacity(b * n * STATE_LEN);
        for i in 0..b {
            self.load_row(d, s, i);
            self.policy
                .explain_pixels(&self.depth, &self.state, &mut self.px);
            ds.extend(self.px.depth_shap[..n].iter().flatten());
            ss.extend(self.px.state_shap[..n].iter().flatten());
        }
        Ok((
            shaped(py, (b, n, DEPTH_H, DEPTH_W), ds)?,
            shaped(py, (b, n, STATE_LEN), ss)?,
        ))
    }
}

/// The native module (`xnav._native`; `xnav_gym` takes the env from it).
#[pymodule]
#[pyo3(name = "_native")]
fn xnav_native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeEnv>()?;
    m.add_class::<NativePolicy>()?;
    m.add("HEAD_INPUT_NAMES", xnav_policy::HEAD_INPUT_NAMES.to_vec())?;
    Ok(())
}
