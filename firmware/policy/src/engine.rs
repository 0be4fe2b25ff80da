//! The loaded policy: weights in fixed arrays, the reference pass done once, scratch
//! buffers for the activations DeepSHAP needs.
//!
//! Every buffer is allocated in [`Policy::load`]; `forward`, `explain`, `explain_pixels`
//! and `set_reference` only write into them (a counting-allocator test proves it).

use std::path::Path;

use crate::kernels::{self, Madd, V8, Z8};
use crate::model::{ActionSet, Command, ModelError, ModelMeta};
use crate::onnx::{Weights, TAPS};
use crate::{
    text, DepthImage, Explanation, PixelExplanation, StateVec, CAM_H, CAM_LEN, CAM_W, CNN_FEATURES,
    DEPTH_H, DEPTH_LEN, DEPTH_W, HEAD_INPUTS, HIDDEN1, HIDDEN2, MAX_ACTIONS, STATE_LEN,
};

const C: usize = CNN_FEATURES;
const H1: usize = DEPTH_H / 2; // 40
const W1: usize = DEPTH_W / 2; // 50
const H2: usize = CAM_H; // 20
const W2: usize = CAM_W; // 25
const H3: usize = CAM_H.div_ceil(2); // 10
const W3: usize = CAM_W.div_ceil(2); // 13
/// Cells averaged by the global average pool.
const GAP_N: usize = H3 * W3;

/// Which inner-loop instantiation runs (chosen once at load).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernels {
    /// `a * b + c`, any target.
    Portable,
    /// Fused multiply-add: AVX2+FMA on x86-64 (detected at run time), NEON on aarch64.
    Fused,
}

impl Kernels {
    /// The fastest instantiation this CPU runs.
    pub fn best() -> Kernels {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                return Kernels::Fused;
            }
        }
        #[cfg(target_arch = "aarch64")]
        {
            return Kernels::Fused;
        }
        #[allow(unreachable_code)]
        Kernels::Portable
    }

    /// Stable lower-case name (`portable`, `fused`): the flight log's `kernels` field.
    pub fn name(self) -> &'static str {
        match self {
            Kernels::Portable => "portable",
            Kernels::Fused => "fused",
        }
    }

    /// The kernels [`Kernels::name`] names (any case); `None` for anything else.
    pub fn from_name(s: &str) -> Option<Kernels> {
        match s.to_ascii_lowercase().as_str() {
            "portable" => Some(Kernels::Portable),
            "fused" => Some(Kernels::Fused),
            _ => None,
        }
    }
}

/// Activations of one forward pass (input or reference).
struct Acts {
    /// Zero-padded depth, `(80+2) x (100+2)`.
    dpad: Vec<f32>,
    /// conv1 pre-activation, 80x100.
    z1: Vec<V8>,
    /// pool1 output, zero-padded 42x52 (conv2 input).
    p1: Vec<V8>,
    /// conv2 pre-activation, 40x50.
    z2: Vec<V8>,
    /// pool2 output, zero-padded 22x27 (conv3 input).
    p2: Vec<V8>,
    /// conv3 pre-activation, 20x25 (its ReLU is the SHAP-CAM map).
    z3: Vec<V8>,
    /// pool3 output, 10x13.
    p3: Vec<V8>,
    /// The input, for "same input as the last forward" checks.
    depth: Box<DepthImage>,
    state: StateVec,
    head: Head,
}

/// The head's activations in f64 (cheap, and local accuracy holds to ~1e-15 there).
#[derive(Clone, Copy, Debug)]
struct Head {
    h: [f64; HEAD_INPUTS],
    u1: [f64; HIDDEN1],
    u2: [f64; HIDDEN2],
    o: [f64; MAX_ACTIONS],
    t: [f64; MAX_ACTIONS],
}

impl Acts {
    fn new() -> Acts {
        Acts {
            dpad: vec![0.0; (DEPTH_H + 2) * (DEPTH_W + 2)],
            z1: vec![Z8; DEPTH_LEN],
            p1: vec![Z8; (H1 + 2) * (W1 + 2)],
            z2: vec![Z8; H1 * W1],
            p2: vec![Z8; (H2 + 2) * (W2 + 2)],
            z3: vec![Z8; CAM_LEN],
            p3: vec![Z8; GAP_N],
            depth: Box::new([0.0; DEPTH_LEN]),
            state: [0.0; STATE_LEN],
            head: Head {
                h: [0.0; HEAD_INPUTS],
                u1: [0.0; HIDDEN1],
                u2: [0.0; HIDDEN2],
                o: [0.0; MAX_ACTIONS],
                t: [0.0; MAX_ACTIONS],
            },
        }
    }
}

/// Weights of the transposed convolutions (flipped kernels, in/out swapped).
struct Backward {
    conv1_t: [V8; TAPS],
    conv2_t: [[V8; C]; TAPS],
    conv3_t: [[V8; C]; TAPS],
}

/// Pixel-level scratch: multiplier maps and gradient maps of one action.
struct PixelScratch {
    k1: Vec<V8>,
    k2: Vec<V8>,
    k3: Vec<V8>,
    gp3: Vec<V8>,
    gz3: Vec<V8>,
    gp2: Vec<V8>,
    gz2: Vec<V8>,
    gp1: Vec<V8>,
    gz1: Vec<V8>,
    gd: Vec<f32>,
}

/// The head's DeepSHAP gradient `d action / d head input` (Rescale multipliers), f64.
type HeadGrad = [[f64; HEAD_INPUTS]; MAX_ACTIONS];

/// The actor, ready to run and explain with no allocation per call.
pub struct Policy {
    meta: ModelMeta,
    w: Box<Weights>,
    bw: Box<Backward>,
    kernels: Kernels,
    x: Acts,
    r: Acts,
    /// `x` holds the activations of `x.depth`/`x.state`.
    x_valid: bool,
    pix: PixelScratch,
}

impl Policy {
    /// Load and validate an ONNX actor (legacy or dynamo export) and its metadata;
    /// runs the reference forward pass once. A model without `xnav` metadata (embedded or
    /// sidecar) is refused: flying needs its action ranges and scaling.
    pub fn load(path: &Path) -> Result<Policy, ModelError> {
        let loaded = crate::onnx::load(path, false)?;
        Ok(Policy::from_parts(loaded.weights, loaded.meta))
    }

    /// Like [`Policy::load`], but a plain export without `xnav` metadata loads too, with
    /// [`ModelMeta::assumed_for_plain`]; the note says so (for explaining and benchmarking,
    /// where the caller supplies the reference).
    pub fn load_allow_plain(path: &Path) -> Result<(Policy, Option<LoadNote>), ModelError> {
        let loaded = crate::onnx::load(path, true)?;
        let note = loaded.plain.then(|| LoadNote {
            path: path.display().to_string(),
            set: loaded.weights.set,
        });
        Ok((Policy::from_parts(loaded.weights, loaded.meta), note))
    }

    /// The model's output layout (2 or 3 actions).
    pub fn action_set(&self) -> ActionSet {
        self.w.set
    }

    fn from_parts(w: Box<Weights>, meta: ModelMeta) -> Policy {
        let mut bw = Box::new(Backward {
            conv1_t: [Z8; TAPS],
            conv2_t: [[Z8; C]; TAPS],
            conv3_t: [[Z8; C]; TAPS],
        });
        // Transposed conv = correlation with the kernel flipped and in/out swapped.
        for t in 0..TAPS {
            let tf = TAPS - 1 - t;
            bw.conv1_t[t] = w.conv1_w[tf];
            for ci in 0..C {
                for co in 0..C {
                    bw.conv2_t[t][co][ci] = w.conv2_w[tf][ci][co];
                    bw.conv3_t[t][co][ci] = w.conv3_w[tf][ci][co];
                }
            }
        }
        let mut p = Policy {
            meta,
            w,
            bw,
            kernels: Kernels::best(),
            x: Acts::new(),
            r: Acts::new(),
            x_valid: false,
            pix: PixelScratch {
                k1: vec![Z8; DEPTH_LEN],
                k2: vec![Z8; H1 * W1],
                k3: vec![Z8; CAM_LEN],
                gp3: vec![Z8; GAP_N],
                gz3: vec![Z8; (H2 + 2) * (W2 + 2)],
                gp2: vec![Z8; H2 * W2],
                gz2: vec![Z8; (H1 + 2) * (W1 + 2)],
                gp1: vec![Z8; H1 * W1],
                gz1: vec![Z8; (DEPTH_H + 2) * (DEPTH_W + 2)],
                gd: vec![0.0; DEPTH_LEN],
            },
        };
        let mut depth = Box::new([0.0; DEPTH_LEN]);
        depth.copy_from_slice(&p.meta.reference_depth);
        let mut state = [0.0; STATE_LEN];
        state.copy_from_slice(&p.meta.reference_state);
        p.set_reference(&depth, &state);
        p
    }

    /// The model's fixed per-pixel factor on the depth input (a `Mul` in front of conv 1),
    /// if it has one: operators and reports say so, since it decides what the CNN can see.
    pub fn depth_gain(&self) -> Option<&DepthImage> {
        self.w.depth_gain.as_deref()
    }

    /// The model's metadata (action ranges, scaling, reference).
    pub fn meta(&self) -> &ModelMeta {
        &self.meta
    }

    /// Which inner loops run (fused multiply-add when the CPU has it).
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// Choose the inner loops (tests compare both); re-runs the reference pass.
    /// Asking for [`Kernels::Fused`] on a CPU without FMA keeps the portable loops.
    pub fn set_kernels(&mut self, k: Kernels) {
        self.kernels = if k == Kernels::Fused && Kernels::best() != Kernels::Fused {
            Kernels::Portable
        } else {
            k
        };
        let depth = self.r.depth.clone();
        let state = self.r.state;
        self.set_reference(&depth, &state);
    }

    /// Replace the DeepSHAP reference input (re-runs the reference pass; allocation-free).
    pub fn set_reference(&mut self, depth: &DepthImage, state: &StateVec) {
        run_forward(self.kernels, &self.w, &mut self.r, depth, state);
    }

    /// The current DeepSHAP reference input.
    pub fn reference(&self) -> (&DepthImage, &StateVec) {
        (&self.r.depth, &self.r.state)
    }

    /// Plain forward pass: tanh outputs in -1..1.
    ///
    /// Inputs are not checked here (see [`check_input`]): a non-finite input gives
    /// non-finite outputs, which the safety layer must refuse.
    /// Rows past the model's action count are 0.
    pub fn forward(&mut self, depth: &DepthImage, state: &StateVec) -> [f32; MAX_ACTIONS] {
        self.ensure_forward(depth, state);
        self.x.head.t.map(|v| v as f32)
    }

    /// The 14 head inputs of the reference (8 CNN features, 6 state), f32: the "absent"
    /// values of exact head Shapley.
    pub fn reference_head_features(&self) -> [f32; HEAD_INPUTS] {
        self.r.head.h.map(|v| v as f32)
    }

    /// An exact head Shapley explainer holding a copy of this model's head, to run on
    /// another thread (allocates its tables here, never when it runs).
    pub fn exact_head_shapley(&self) -> crate::ExactHeadShapley {
        crate::ExactHeadShapley::new(
            &self.w.fc1_w,
            &self.w.fc1_b,
            &self.w.fc2_w,
            &self.w.fc2_b,
            &self.w.fc3_w,
            &self.w.fc3_b,
            self.w.set,
        )
    }

    fn ensure_forward(&mut self, depth: &DepthImage, state: &StateVec) {
        let same = self.x_valid
            && self
                .x
                .state
                .iter()
                .zip(state)
                .all(|(a, b)| a.to_bits() == b.to_bits())
            && self
                .x
                .depth
                .iter()
                .zip(depth.iter())
                .all(|(a, b)| a.to_bits() == b.to_bits());
        if !same {
            run_forward(self.kernels, &self.w, &mut self.x, depth, state);
            self.x_valid = true;
        }
    }

    /// The last conv layer's activation maps (after ReLU, before its pool) of the input
    /// last run through [`Policy::forward`] or [`Policy::explain`], channel by channel: the
    /// maps SHAP-CAM weights, for drawing them (the paper's Fig. 7). `None` before any run.
    pub fn last_conv_maps(&self, out: &mut [[f32; CAM_LEN]; CNN_FEATURES]) -> Option<()> {
        if !self.x_valid {
            return None;
        }
        for (i, z) in self.x.z3.iter().enumerate() {
            for (k, map) in out.iter_mut().enumerate() {
                map[i] = z[k].max(0.0);
            }
        }
        Some(())
    }

    /// Forward + head DeepSHAP + SHAP-CAM + sentence, into `out`; no allocation.
    pub fn explain(&mut self, depth: &DepthImage, state: &StateVec, out: &mut Explanation) {
        self.ensure_forward(depth, state);
        let g = head_grad(&self.w, &self.x.head, &self.r.head);
        let (hx, hr) = (&self.x.head, &self.r.head);
        let n = self.w.set.len();
        out.set = self.w.set;
        for (a, ga) in g.iter().enumerate() {
            if a >= n {
                out.action[a] = 0.0;
                out.reference_action[a] = 0.0;
                out.head_shap[a] = [0.0; HEAD_INPUTS];
                out.shap_cam[a].fill(0.0);
                continue;
            }
            out.action[a] = hx.t[a] as f32;
            out.reference_action[a] = hr.t[a] as f32;
            for (i, gi) in ga.iter().enumerate().take(HEAD_INPUTS) {
                out.head_shap[a][i] = (gi * (hx.h[i] - hr.h[i])) as f32;
            }
        }
        for i in 0..HEAD_INPUTS {
            out.head_features[i] = hx.h[i] as f32;
        }
        // SHAP-CAM: cam_a = sum_k shap[a][k] * relu(z3_k).
        for a in 0..n {
            let s: V8 = out.head_shap[a][..C].try_into().unwrap_or(Z8);
            for (cell, z) in out.shap_cam[a].iter_mut().zip(&self.x.z3) {
                let mut acc = 0.0f32;
                for k in 0..C {
                    acc += s[k] * z[k].max(0.0);
                }
                *cell = acc;
            }
        }
        let regions = feature_regions(&self.x.z3, &self.r.z3, &hx.h, &hr.h);
        text::sentence(&self.meta, out, &regions);
    }

    /// Pixel-level DeepSHAP of all actions; no allocation. Runs the forward pass itself
    /// unless the last forward was of exactly this input.
    pub fn explain_pixels(
        &mut self,
        depth: &DepthImage,
        state: &StateVec,
        out: &mut PixelExplanation,
    ) {
        self.ensure_forward(depth, state);
        let g = head_grad(&self.w, &self.x.head, &self.r.head);
        out.set = self.w.set;
        for (a, ga) in g.iter().enumerate() {
            if a >= self.w.set.len() {
                out.state_shap[a] = [0.0; STATE_LEN];
                out.depth_shap[a].fill(0.0);
                continue;
            }
            for i in 0..STATE_LEN {
                let d = self.x.head.h[C + i] - self.r.head.h[C + i];
                out.state_shap[a][i] = (ga[C + i] * d) as f32;
            }
        }
        match self.kernels {
            Kernels::Portable => pixels_impl::<kernels::Plain>(self, &g, out),
            Kernels::Fused => pixels_fused(self, &g, out),
        }
    }

    /// Tanh units (clamped to -1..1) to physical units per output, in output order
    /// ([`crate::ActionSpec::to_physical`], the mapping the vehicle command uses too); rows
    /// past the model's action count are 0.
    pub fn to_physical(&self, action: &[f32; MAX_ACTIONS]) -> [f32; MAX_ACTIONS] {
        let mut out = [0.0; MAX_ACTIONS];
        for (o, (a, spec)) in out.iter_mut().zip(action.iter().zip(&self.meta.actions)) {
            *o = spec.to_physical(*a);
        }
        out
    }

    /// The vehicle command for `action` ([`ModelMeta::command`]: the height hold supplies
    /// the vertical speed of a 2-action model from `height_m`).
    pub fn command(&self, action: &[f32; MAX_ACTIONS], height_m: f32) -> Command {
        self.meta.command(action, height_m)
    }
}

/// What [`Policy::load_allow_plain`] assumed for a model without `xnav` metadata.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LoadNote {
    /// The model file.
    pub path: String,
    /// The output layout its graph has.
    pub set: ActionSet,
}

impl std::fmt::Display for LoadNote {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let ranges = match self.set {
            ActionSet::Full => "v_xy 0..4 m/s, v_z -1..1 m/s, yaw rate +-60 deg/s",
            ActionSet::HeightHold => "v_xy 0..1 m/s, yaw rate +-30 deg/s, height held at 5 m",
        };
        write!(
            f,
            "{}: no xnav metadata (plain export): assuming the paper's input scaling (depth 10 m, d_xy 70 m, d_z 10 m) and action ranges ({ranges}); explain needs --reference",
            self.path
        )
    }
}

/// Why an input cannot be fed to the network (small and `Copy`: used in the tick).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InputError {
    /// A depth pixel is NaN/infinite or outside 0..1.
    Depth,
    /// A state feature is NaN/infinite or outside 0..1.
    State,
}

/// Check that an input is in network units (finite, 0..1) before trusting its output.
pub fn check_input(depth: &DepthImage, state: &StateVec) -> Result<(), InputError> {
    if !depth.iter().all(|v| (0.0..=1.0).contains(v)) {
        return Err(InputError::Depth);
    }
    if !state.iter().all(|v| (0.0..=1.0).contains(v)) {
        return Err(InputError::State);
    }
    Ok(())
}

fn run_forward(k: Kernels, w: &Weights, a: &mut Acts, depth: &DepthImage, state: &StateVec) {
    match k {
        Kernels::Portable => forward_impl::<kernels::Plain>(w, a, depth, state),
        Kernels::Fused => forward_fused(w, a, depth, state),
    }
}

#[cfg(target_arch = "x86_64")]
fn forward_fused(w: &Weights, a: &mut Acts, depth: &DepthImage, state: &StateVec) {
    #[target_feature(enable = "avx2,fma")]
    fn inner(w: &Weights, a: &mut Acts, depth: &DepthImage, state: &StateVec) {
        forward_impl::<kernels::Fused>(w, a, depth, state)
    }
    // SAFETY: `Kernels::Fused` is only selected after `is_x86_feature_detected!` found
    // AVX2 and FMA on this CPU (see `Kernels::best` / `Policy::set_kernels`).
    unsafe { inner(w, a, depth, state) }
}

#[cfg(not(target_arch = "x86_64"))]
fn forward_fused(w: &Weights, a: &mut Acts, depth: &DepthImage, state: &StateVec) {
    forward_impl::<kernels::Fused>(w, a, depth, state)
}

#[cfg(target_arch = "x86_64")]
fn pixels_fused(p: &mut Policy, g: &HeadGrad, out: &mut PixelExplanation) {
    #[target_feature(enable = "avx2,fma")]
    fn inner(p: &mut Policy, g: &HeadGrad, out: &mut PixelExplanation) {
        pixels_impl::<kernels::Fused>(p, g, out)
    }
    // SAFETY: as in `forward_fused`: only reached after AVX2+FMA were detected.
    unsafe { inner(p, g, out) }
}

#[cfg(not(target_arch = "x86_64"))]
fn pixels_fused(p: &mut Policy, g: &HeadGrad, out: &mut PixelExplanation) {
    pixels_impl::<kernels::Fused>(p, g, out)
}

#[inline(always)]
fn forward_impl<M: Madd>(w: &Weights, a: &mut Acts, depth: &DepthImage, state: &StateVec) {
    a.depth.copy_from_slice(depth);
    a.state = *state;
    let wp = DEPTH_W + 2;
    for (y, row) in depth.chunks_exact(DEPTH_W).enumerate() {
        let dst = &mut a.dpad[(y + 1) * wp + 1..(y + 1) * wp + 1 + DEPTH_W];
        match &w.depth_gain {
            None => dst.copy_from_slice(row),
            Some(g) => {
                let gr = &g[y * DEPTH_W..(y + 1) * DEPTH_W];
                for ((d, &v), &k) in dst.iter_mut().zip(row).zip(gr) {
                    *d = v * k;
                }
            }
        }
    }
    kernels::conv1::<M>(&a.dpad, DEPTH_H, DEPTH_W, &w.conv1_w, &w.conv1_b, &mut a.z1);
    kernels::pool_relu::<M>(&a.z1, DEPTH_H, DEPTH_W, &mut a.p1, W1 + 2, W1 + 3);
    kernels::conv8_wino::<M>(&a.p1, H1, W1, &w.conv2_w, &w.conv2_u, &w.conv2_b, &mut a.z2);
    kernels::pool_relu::<M>(&a.z2, H1, W1, &mut a.p2, W2 + 2, W2 + 3);
    kernels::conv8_wino::<M>(&a.p2, H2, W2, &w.conv3_w, &w.conv3_u, &w.conv3_b, &mut a.z3);
    kernels::pool_relu::<M>(&a.z3, H2, W2, &mut a.p3, W3, 0);
    let mut sum = Z8;
    for v in &a.p3 {
        for c in 0..C {
            sum[c] += v[c];
        }
    }
    let mut h = [0.0f64; HEAD_INPUTS];
    for c in 0..C {
        h[c] = (sum[c] / GAP_N as f32) as f64;
    }
    for i in 0..STATE_LEN {
        h[C + i] = state[i] as f64;
    }
    a.head = head_forward(w, &h);
}

/// ReLU as PyTorch and onnxruntime compute it: a NaN stays NaN (`f64::max` would make it
/// 0). A network whose arithmetic broke must end in a NaN action, which the supervisor
/// refuses, not in a finite one.
#[inline(always)]
fn relu(v: f64) -> f64 {
    if v.is_nan() {
        v
    } else {
        v.max(0.0)
    }
}

fn head_forward(w: &Weights, h: &[f64; HEAD_INPUTS]) -> Head {
    let mut u1 = [0.0f64; HIDDEN1];
    for (j, u) in u1.iter_mut().enumerate() {
        let mut s = w.fc1_b[j] as f64;
        for (wi, hi) in w.fc1_w[j].iter().zip(h) {
            s += *wi as f64 * hi;
        }
        *u = s;
    }
    let mut u2 = [0.0f64; HIDDEN2];
    for (j, u) in u2.iter_mut().enumerate() {
        let mut s = w.fc2_b[j] as f64;
        for (wi, v) in w.fc2_w[j].iter().zip(&u1) {
            s += *wi as f64 * relu(*v);
        }
        *u = s;
    }
    let mut o = [0.0f64; MAX_ACTIONS];
    for (j, u) in o.iter_mut().enumerate().take(w.set.len()) {
        let mut s = w.fc3_b[j] as f64;
        for (wi, v) in w.fc3_w[j].iter().zip(&u2) {
            s += *wi as f64 * relu(*v);
        }
        *u = s;
    }
    Head {
        h: *h,
        u1,
        u2,
        o,
        t: o.map(f64::tanh),
    }
}

/// shap's `nonlinear_1d` multiplier: secant, or the gradient at `x` when `|x - r| < 1e-6`.
#[inline]
fn secant(x: f64, r: f64, f: impl Fn(f64) -> f64, df: impl Fn(f64) -> f64) -> f64 {
    let d = x - r;
    if (d as f32).abs() < kernels::NONLINEAR_EPS {
        df(x)
    } else {
        (f(x) - f(r)) / d
    }
}

/// DeepLIFT Rescale multipliers of the head, `[action][head input]`.
fn head_grad(w: &Weights, x: &Head, r: &Head) -> HeadGrad {
    let relu = |v: f64| v.max(0.0);
    let drelu = |v: f64| if v > 0.0 { 1.0 } else { 0.0 };
    let m1: [f64; HIDDEN1] = std::array::from_fn(|j| secant(x.u1[j], r.u1[j], relu, drelu));
    let m2: [f64; HIDDEN2] = std::array::from_fn(|j| secant(x.u2[j], r.u2[j], relu, drelu));
    let mut g = [[0.0f64; HEAD_INPUTS]; MAX_ACTIONS];
    for (a, ga) in g.iter_mut().enumerate().take(w.set.len()) {
        let mt = secant(x.o[a], r.o[a], f64::tanh, |v| 1.0 - v.tanh() * v.tanh());
        let mut g2 = [0.0f64; HIDDEN2];
        for k in 0..HIDDEN2 {
            g2[k] = w.fc3_w[a][k] as f64 * mt * m2[k];
        }
        let mut g1 = [0.0f64; HIDDEN1];
        for (k, gk) in g2.iter().enumerate() {
            for (j, wv) in w.fc2_w[k].iter().enumerate() {
                g1[j] += *wv as f64 * gk;
            }
        }
        for j in 0..HIDDEN1 {
            g1[j] *= m1[j];
        }
        for (j, gj) in g1.iter().enumerate() {
            for (i, wv) in w.fc1_w[j].iter().enumerate() {
                ga[i] += *wv as f64 * gj;
            }
        }
    }
    g
}

#[inline(always)]
fn pixels_impl<M: Madd>(p: &mut Policy, g: &HeadGrad, out: &mut PixelExplanation) {
    let (x, r, s, bw) = (&p.x, &p.r, &mut p.pix, &p.bw);
    kernels::pool_relu_multipliers::<M>(&x.z1, &r.z1, DEPTH_H, DEPTH_W, &mut s.k1);
    kernels::pool_relu_multipliers::<M>(&x.z2, &r.z2, H1, W1, &mut s.k2);
    kernels::pool_relu_multipliers::<M>(&x.z3, &r.z3, H2, W2, &mut s.k3);
    for (a, ga) in g.iter().enumerate().take(p.w.set.len()) {
        // GAP: every pool3 cell gets g / 130.
        let mut gf = Z8;
        for c in 0..C {
            gf[c] = (ga[c] / GAP_N as f64) as f32;
        }
        s.gp3.fill(gf);
        kernels::unpool_scale::<M>(&s.gp3, &s.k3, H2, W2, &mut s.gz3);
        kernels::conv8::<M>(&s.gz3, H2, W2, &bw.conv3_t, &Z8, &mut s.gp2);
        kernels::unpool_scale::<M>(&s.gp2, &s.k2, H1, W1, &mut s.gz2);
        kernels::conv8::<M>(&s.gz2, H1, W1, &bw.conv2_t, &Z8, &mut s.gp1);
        kernels::unpool_scale::<M>(&s.gp1, &s.k1, DEPTH_H, DEPTH_W, &mut s.gz1);
        kernels::conv1_t::<M>(&s.gz1, DEPTH_H, DEPTH_W, &bw.conv1_t, &mut s.gd);
        if let Some(gain) = &p.w.depth_gain {
            // The gain is linear per pixel: its multiplier is the gain itself.
            for (gd, &k) in s.gd.iter_mut().zip(gain.iter()) {
                *gd *= k;
            }
        }
        for (((o, gd), dx), dr) in out.depth_shap[a]
            .iter_mut()
            .zip(&s.gd)
            .zip(x.depth.iter())
            .zip(r.depth.iter())
        {
            *o = gd * (dx - dr);
        }
    }
}

/// Where in the image each CNN feature's change from the reference sits: for feature
/// `k`, the 3x3 region of the 20x25 map with the largest `sign * (A_k(x) - A_k(ref))`,
/// `sign` the direction of the feature's change. Index `row * 3 + col`.
fn feature_regions(
    zx: &[V8],
    zr: &[V8],
    hx: &[f64; HEAD_INPUTS],
    hr: &[f64; HEAD_INPUTS],
) -> [text::Region; C] {
    let mut bins = [[0.0f32; 9]; C];
    for (i, (a, b)) in zx.iter().zip(zr).enumerate() {
        let (y, xx) = (i / CAM_W, i % CAM_W);
        let row = if y < 7 {
            0
        } else if y < 13 {
            1
        } else {
            2
        };
        let col = if xx < 8 {
            0
        } else if xx < 17 {
            1
        } else {
            2
        };
        for k in 0..C {
            bins[k][row * 3 + col] += a[k].max(0.0) - b[k].max(0.0);
        }
    }
    std::array::from_fn(|k| {
        let up = hx[k] >= hr[k];
        let mut best = 4;
        let mut best_v = f32::NEG_INFINITY;
        for (j, v) in bins[k].iter().enumerate() {
            let v = if up { *v } else { -*v };
            if v > best_v {
                best_v = v;
                best = j;
            }
        }
        text::Region {
            cell: best as u8,
            nearer: up,
        }
    })
}

/// Bilinearly upsample one 20x25 SHAP-CAM map to a `width x height` image (row-major
/// into `out`), cell centres aligned as in image resizing (`align_corners = false`).
/// Returns `false` (and leaves `out` alone) when `out.len() != width * height` or a
/// size is zero.
pub fn upsample_cam(cam: &[f32; CAM_LEN], width: usize, height: usize, out: &mut [f32]) -> bool {
    if width == 0 || height == 0 || out.len() != width * height {
        return false;
    }
    let sy = CAM_H as f32 / height as f32;
    let sx = CAM_W as f32 / width as f32;
    for (y, row) in out.chunks_exact_mut(width).enumerate() {
        let fy = ((y as f32 + 0.5) * sy - 0.5).clamp(0.0, (CAM_H - 1) as f32);
        let y0 = fy as usize;
        let y1 = (y0 + 1).min(CAM_H - 1);
        let ty = fy - y0 as f32;
        for (x, o) in row.iter_mut().enumerate() {
            let fx = ((x as f32 + 0.5) * sx - 0.5).clamp(0.0, (CAM_W - 1) as f32);
            let x0 = fx as usize;
            let x1 = (x0 + 1).min(CAM_W - 1);
            let tx = fx - x0 as f32;
            let v00 = cam[y0 * CAM_W + x0];
            let v01 = cam[y0 * CAM_W + x1];
            let v10 = cam[y1 * CAM_W + x0];
            let v11 = cam[y1 * CAM_W + x1];
            let top = v00 + (v01 - v00) * tx;
            let bot = v10 + (v11 - v10) * tx;
            *o = top + (bot - top) * ty;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upsample_of_a_constant_is_constant_and_corners_keep_values() {
        let mut cam = [0.5f32; CAM_LEN];
        let mut out = vec![0.0; 100 * 80];
        assert!(upsample_cam(&cam, 100, 80, &mut out));
        assert!(out.iter().all(|v| (v - 0.5).abs() < 1e-6));
        cam[0] = 2.0;
        assert!(upsample_cam(&cam, 100, 80, &mut out));
        assert_eq!(out[0], 2.0);
        assert!(!upsample_cam(&cam, 100, 80, &mut out[..10]));
        assert!(!upsample_cam(&cam, 0, 80, &mut out[..0]));
    }

    #[test]
    fn secant_falls_back_to_the_gradient_below_shaps_threshold() {
        let relu = |v: f64| v.max(0.0);
        let drelu = |v: f64| if v > 0.0 { 1.0 } else { 0.0 };
        assert_eq!(secant(1.0, -1.0, relu, drelu), 0.5);
        assert_eq!(secant(1e-7, -1e-7, relu, drelu), 1.0);
        assert_eq!(secant(-1e-7, 1e-7, relu, drelu), 0.0);
    }
}
