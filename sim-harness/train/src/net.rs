//! The paper's actor as a trainable network: forward with the caches its backward needs,
//! backward by hand, on fixed sizes. The firmware's engine flies and explains the exported
//! file; this copy exists only to take gradients (the two agree to float rounding: tested).
//!
//! Layout of the encoder's parameters (ONNX order): conv1 `[8][1][3][3]` + `[8]`, conv2 and
//! conv3 `[8][8][3][3]` + `[8]`. The head is an [`Mlp`] 14 -> 64 -> 32 -> actions, tanh.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use xnav_policy::{DEPTH_H, DEPTH_LEN, DEPTH_W};

/// Channels of every conv layer.
pub const CH: usize = 8;
/// Encoder output: the 8 global-average-pooled features.
pub const FEATURES: usize = CH;
/// Number of encoder parameters.
pub const ENC_PARAMS: usize = (CH * 9 + CH) + 2 * (CH * CH * 9 + CH);

/// Spatial sizes of the three conv layers (input = output before the pool).
const SIZES: [(usize, usize); 3] = [(DEPTH_H, DEPTH_W), (40, 50), (20, 25)];
/// After the last pool (ceil mode): 10 x 13.
const LAST: (usize, usize) = (10, 13);

fn pooled(h: usize, w: usize) -> (usize, usize) {
    (h.div_ceil(2), w.div_ceil(2))
}

/// PyTorch's default init for a layer with `fan_in` inputs: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
fn torch_uniform(rng: &mut ChaCha8Rng, out: &mut [f32], fan_in: usize) {
    let b = 1.0 / (fan_in as f32).sqrt();
    for v in out {
        *v = rng.gen_range(-b..b);
    }
}

/// Offsets of (weight, bias) of conv layer `l` in the encoder's parameter vector.
pub fn conv_offsets(l: usize) -> (usize, usize, usize) {
    let cin = if l == 0 { 1 } else { CH };
    let mut off = 0;
    for k in 0..l {
        let ck = if k == 0 { 1 } else { CH };
        off += CH * ck * 9 + CH;
    }
    (off, off + CH * cin * 9, cin)
}

/// Random encoder parameters (PyTorch's Conv2d init).
pub fn init_encoder(rng: &mut ChaCha8Rng) -> Vec<f32> {
    let mut p = vec![0.0; ENC_PARAMS];
    for l in 0..3 {
        let (w, b, cin) = conv_offsets(l);
        let fan = cin * 9;
        torch_uniform(rng, &mut p[w..b], fan);
        torch_uniform(rng, &mut p[b..b + CH], fan);
    }
    p
}

/// Per-sample buffers of the encoder (allocated once, reused). Conv inputs are stored
/// with a zero border of one pixel (row stride `w + 2`), and conv outputs in the same
/// stride with two unused columns per row, so that every 3x3 tap is one long
/// multiply-add over a whole plane.
#[derive(Clone)]
pub struct EncCache {
    /// Padded inputs of the three convs: (cin, h + 2, w + 2) plus two spare floats.
    inp: [Vec<f32>; 3],
    /// Their gradients (same layout).
    dinp: [Vec<f32>; 3],
    /// Conv outputs before the ReLU, (8, h, w + 2).
    z: [Vec<f32>; 3],
    dz: [Vec<f32>; 3],
    /// Winner of each pool window (index into `z`).
    idx: [Vec<u32>; 3],
    /// The last pool's output (8, 10, 13) and its gradient.
    p3: Vec<f32>,
    dp3: Vec<f32>,
    /// The 8 features of the last forward.
    pub feat: [f32; FEATURES],
}

fn padded_len(cin: usize, h: usize, w: usize) -> usize {
    cin * (h + 2) * (w + 2) + 2
}

impl Default for EncCache {
    fn default() -> Self {
        let cins = [1, CH, CH];
        let inp: [Vec<f32>; 3] =
            std::array::from_fn(|l| vec![0.0; padded_len(cins[l], SIZES[l].0, SIZES[l].1)]);
        let z: [Vec<f32>; 3] =
            std::array::from_fn(|l| vec![0.0; CH * SIZES[l].0 * (SIZES[l].1 + 2)]);
        let idx = std::array::from_fn(|l| {
            let (ph, pw) = pooled(SIZES[l].0, SIZES[l].1);
            vec![0u32; CH * ph * pw]
        });
        EncCache {
            dinp: inp.clone(),
            inp,
            dz: z.clone(),
            z,
            idx,
            p3: vec![0.0; CH * LAST.0 * LAST.1],
            dp3: vec![0.0; CH * LAST.0 * LAST.1],
            feat: [0.0; FEATURES],
        }
    }
}

/// out[j] += a * x[j]
#[inline(always)]
fn axpy(out: &mut [f32], a: f32, x: &[f32]) {
    for (o, v) in out.iter_mut().zip(x) {
        *o += a * v;
    }
}

/// sum x[j] * y[j], eight lanes (so it vectorises without fast-math).
#[inline(always)]
pub fn dot(x: &[f32], y: &[f32]) -> f32 {
    let n = x.len().min(y.len());
    let (x, y) = (&x[..n], &y[..n]);
    let mut acc = [0.0f32; 8];
    let xc = x.chunks_exact(8);
    let yc = y.chunks_exact(8);
    let (xr, yr) = (xc.remainder(), yc.remainder());
    for (a, b) in xc.zip(yc) {
        for k in 0..8 {
            acc[k] += a[k] * b[k];
        }
    }
    let mut s = 0.0;
    for (a, b) in xr.iter().zip(yr) {
        s += a * b;
    }
    s + acc.iter().sum::<f32>()
}

/// 3x3 'same' conv, stride 1, on a padded input (stride `w + 2`) into `out` (stride
/// `w + 2`, the last two columns of each row unused).
#[inline(always)]
fn conv_fwd(inp: &[f32], cin: usize, h: usize, w: usize, wt: &[f32], b: &[f32], out: &mut [f32]) {
    let s = w + 2;
    let plane_in = (h + 2) * s;
    let n = h * s;
    for co in 0..CH {
        let o = &mut out[co * n..(co + 1) * n];
        o.fill(b[co]);
        for ci in 0..cin {
            let src = &inp[ci * plane_in..];
            for ki in 0..3 {
                for kj in 0..3 {
                    let wv = wt[((co * cin + ci) * 3 + ki) * 3 + kj];
                    let off = ki * s + kj;
                    axpy(o, wv, &src[off..off + n]);
                }
            }
        }
    }
}

/// Backward of [`conv_fwd`]: weight and bias gradients, and the padded input's gradient
/// when `din` is given. `dz` must be zero in the unused columns.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn conv_bwd(
    inp: &[f32],
    cin: usize,
    h: usize,
    w: usize,
    wt: &[f32],
    dz: &[f32],
    gw: &mut [f32],
    gb: &mut [f32],
    mut din: Option<&mut [f32]>,
) {
    let s = w + 2;
    let plane_in = (h + 2) * s;
    let n = h * s;
    if let Some(d) = din.as_deref_mut() {
        d.fill(0.0);
    }
    for co in 0..CH {
        let g = &dz[co * n..(co + 1) * n];
        gb[co] += g.iter().sum::<f32>();
        for ci in 0..cin {
            for ki in 0..3 {
                for kj in 0..3 {
                    let k = ((co * cin + ci) * 3 + ki) * 3 + kj;
                    let off = ci * plane_in + ki * s + kj;
                    gw[k] += dot(g, &inp[off..off + n]);
                    if let Some(d) = din.as_deref_mut() {
                        axpy(&mut d[off..off + n], wt[k], g);
                    }
                }
            }
        }
    }
}

/// ReLU then 2x2 max-pool (stride 2, ceil mode) of `z` (stride `w + 2`), first maximum in
/// row-major order wins (PyTorch's rule); the winner's index into `z` is kept. The result
/// goes to `out` at `(c, i, j) -> c * plane + (i + pad) * stride + j + pad`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn relu_pool(
    z: &[f32],
    h: usize,
    w: usize,
    out: &mut [f32],
    plane: usize,
    stride: usize,
    pad: usize,
    idx: &mut [u32],
) {
    let (ph, pw) = pooled(h, w);
    let s = w + 2;
    for c in 0..CH {
        let zc = c * h * s;
        for i in 0..ph {
            let r0 = zc + 2 * i * s;
            let two_rows = 2 * i + 1 < h;
            let o = c * plane + (i + pad) * stride + pad;
            let ix = c * ph * pw + i * pw;
            for j in 0..pw {
                let k = r0 + 2 * j;
                let two_cols = 2 * j + 1 < w;
                // first maximum in row-major order: (0,0), (0,1), (1,0), (1,1)
                let (mut best, mut bi) = (z[k].max(0.0), k);
                if two_cols {
                    let v = z[k + 1].max(0.0);
                    if v > best {
                        best = v;
                        bi = k + 1;
                    }
                }
                if two_rows {
                    let v = z[k + s].max(0.0);
                    if v > best {
                        best = v;
                        bi = k + s;
                    }
                    if two_cols {
                        let v = z[k + s + 1].max(0.0);
                        if v > best {
                            best = v;
                            bi = k + s + 1;
                        }
                    }
                }
                out[o + j] = best;
                idx[ix + j] = bi as u32;
            }
        }
    }
}

/// Where layer `l`'s pool writes: (plane, stride, pad) of the next conv's padded input,
/// or of the unpadded last pool.
fn pool_target(l: usize) -> (usize, usize, usize) {
    if l < 2 {
        let (h, w) = SIZES[l + 1];
        ((h + 2) * (w + 2), w + 2, 1)
    } else {
        (LAST.0 * LAST.1, LAST.1, 0)
    }
}

#[inline(always)]
fn enc_forward_impl(params: &[f32], gain: &[f32], depth: &[f32], c: &mut EncCache) {
    let s0 = DEPTH_W + 2;
    for r in 0..DEPTH_H {
        let row = &mut c.inp[0][(r + 1) * s0 + 1..(r + 1) * s0 + 1 + DEPTH_W];
        for ((x, d), g) in row
            .iter_mut()
            .zip(&depth[r * DEPTH_W..])
            .zip(&gain[r * DEPTH_W..])
        {
            *x = d * g;
        }
    }
    for l in 0..3 {
        let (h, w) = SIZES[l];
        let (wo, bo, cin) = conv_offsets(l);
        conv_fwd(
            &c.inp[l],
            cin,
            h,
            w,
            &params[wo..bo],
            &params[bo..bo + CH],
            &mut c.z[l],
        );
        let (plane, stride, pad) = pool_target(l);
        if l < 2 {
            let (lo, hi) = c.inp.split_at_mut(l + 1);
            let _ = lo;
            relu_pool(&c.z[l], h, w, &mut hi[0], plane, stride, pad, &mut c.idx[l]);
        } else {
            relu_pool(&c.z[l], h, w, &mut c.p3, plane, stride, pad, &mut c.idx[l]);
        }
    }
    let n = (LAST.0 * LAST.1) as f32;
    for k in 0..CH {
        let s: f32 = c.p3[k * LAST.0 * LAST.1..(k + 1) * LAST.0 * LAST.1]
            .iter()
            .sum();
        c.feat[k] = s / n;
    }
}

#[inline(always)]
fn enc_backward_impl(params: &[f32], dfeat: &[f32; FEATURES], c: &mut EncCache, grad: &mut [f32]) {
    let n = (LAST.0 * LAST.1) as f32;
    for k in 0..CH {
        c.dp3[k * LAST.0 * LAST.1..(k + 1) * LAST.0 * LAST.1].fill(dfeat[k] / n);
    }
    for l in (0..3).rev() {
        let (h, w) = SIZES[l];
        let (ph, pw) = pooled(h, w);
        let (plane, stride, pad) = pool_target(l);
        // pool + ReLU backward: to the winner, only where it was positive
        c.dz[l].fill(0.0);
        {
            let dsrc: &[f32] = if l < 2 { &c.dinp[l + 1] } else { &c.dp3 };
            for ch in 0..CH {
                for i in 0..ph {
                    for j in 0..pw {
                        let g = dsrc[ch * plane + (i + pad) * stride + j + pad];
                        let zi = c.idx[l][ch * ph * pw + i * pw + j] as usize;
                        if c.z[l][zi] > 0.0 {
                            c.dz[l][zi] += g;
                        }
                    }
                }
            }
        }
        let (wo, bo, cin) = conv_offsets(l);
        let (gw, gb) = grad.split_at_mut(bo);
        let gw = &mut gw[wo..];
        let gb = &mut gb[..CH];
        let din = if l > 0 {
            Some(&mut c.dinp[l][..])
        } else {
            None
        };
        conv_bwd(&c.inp[l], cin, h, w, &params[wo..bo], &c.dz[l], gw, gb, din);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn enc_forward_avx2(params: &[f32], gain: &[f32], depth: &[f32], c: &mut EncCache) {
    enc_forward_impl(params, gain, depth, c)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn enc_backward_avx2(
    params: &[f32],
    dfeat: &[f32; FEATURES],
    c: &mut EncCache,
    grad: &mut [f32],
) {
    enc_backward_impl(params, dfeat, c, grad)
}

fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The encoder forward (gain, three conv/ReLU/pool blocks, global average pool) into
/// `c.feat`, keeping what [`enc_backward`] needs.
pub fn enc_forward(params: &[f32], gain: &[f32], depth: &[f32], c: &mut EncCache) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU has AVX2 and FMA (checked above).
        unsafe { enc_forward_avx2(params, gain, depth, c) };
        return;
    }
    enc_forward_impl(params, gain, depth, c)
}

/// Backward of the last [`enc_forward`] on `c`: adds d(loss)/d(params) to `grad`.
pub fn enc_backward(params: &[f32], dfeat: &[f32; FEATURES], c: &mut EncCache, grad: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU has AVX2 and FMA (checked above).
        unsafe { enc_backward_avx2(params, dfeat, c, grad) };
        return;
    }
    enc_backward_impl(params, dfeat, c, grad)
}

/// A fully connected network: ReLU between layers, tanh or nothing on the output.
#[derive(Clone, Debug)]
pub struct Mlp {
    /// Layer widths, input first.
    pub sizes: Vec<usize>,
    /// tanh on the output (the actor) or linear (a critic).
    pub out_tanh: bool,
    /// Weights `[out][in]` then bias, per layer.
    pub p: Vec<f32>,
}

/// Per-sample activations of an [`Mlp`].
#[derive(Clone, Debug, Default)]
pub struct MlpCache {
    /// Activations per layer (input first; hidden after ReLU; the output after tanh).
    pub act: Vec<Vec<f32>>,
    delta: Vec<Vec<f32>>,
}

impl Mlp {
    /// A network with PyTorch's Linear init.
    pub fn new(sizes: &[usize], out_tanh: bool, rng: &mut ChaCha8Rng) -> Mlp {
        let n: usize = sizes.windows(2).map(|s| s[0] * s[1] + s[1]).sum();
        let mut p = vec![0.0; n];
        let mut off = 0;
        for s in sizes.windows(2) {
            let (fi, fo) = (s[0], s[1]);
            torch_uniform(rng, &mut p[off..off + fi * fo + fo], fi);
            off += fi * fo + fo;
        }
        Mlp {
            sizes: sizes.to_vec(),
            out_tanh,
            p,
        }
    }

    /// A cache sized for this network.
    pub fn cache(&self) -> MlpCache {
        MlpCache {
            act: self.sizes.iter().map(|&n| vec![0.0; n]).collect(),
            delta: self.sizes.iter().map(|&n| vec![0.0; n]).collect(),
        }
    }

    /// (weight offset, bias offset) of layer `l`.
    pub fn offsets(&self, l: usize) -> (usize, usize) {
        let mut off = 0;
        for s in self.sizes.windows(2).take(l) {
            off += s[0] * s[1] + s[1];
        }
        (off, off + self.sizes[l] * self.sizes[l + 1])
    }

    /// Forward `x`; the output is `c.act.last()`.
    pub fn forward<'a>(&self, x: &[f32], c: &'a mut MlpCache) -> &'a [f32] {
        c.act[0].copy_from_slice(x);
        let nl = self.sizes.len() - 1;
        for l in 0..nl {
            let (wo, bo) = self.offsets(l);
            let (fi, fo) = (self.sizes[l], self.sizes[l + 1]);
            let (a, b) = c.act.split_at_mut(l + 1);
            let (inp, out) = (&a[l], &mut b[0]);
            for o in 0..fo {
                let mut v = self.p[bo + o] + dot(&self.p[wo + o * fi..wo + (o + 1) * fi], inp);
                if l + 1 < nl {
                    v = v.max(0.0);
                } else if self.out_tanh {
                    v = v.tanh();
                }
                out[o] = v;
            }
        }
        &c.act[nl]
    }

    /// Backward of the last forward on `c` for d(loss)/d(output) `dout`: adds the parameter
    /// gradient to `grad` and, if given, writes d(loss)/d(input) to `dx`.
    pub fn backward(
        &self,
        c: &mut MlpCache,
        dout: &[f32],
        grad: &mut [f32],
        dx: Option<&mut [f32]>,
    ) {
        let nl = self.sizes.len() - 1;
        for (k, d) in c.delta[nl].iter_mut().enumerate() {
            let y = c.act[nl][k];
            *d = if self.out_tanh {
                dout[k] * (1.0 - y * y)
            } else {
                dout[k]
            };
        }
        for l in (0..nl).rev() {
            let (wo, bo) = self.offsets(l);
            let (fi, fo) = (self.sizes[l], self.sizes[l + 1]);
            let (dl, dh) = c.delta.split_at_mut(l + 1);
            let delta = &dh[0];
            for o in 0..fo {
                grad[bo + o] += delta[o];
                axpy(
                    &mut grad[wo + o * fi..wo + (o + 1) * fi],
                    delta[o],
                    &c.act[l],
                );
            }
            if l > 0 || dx.is_some() {
                let din = &mut dl[l];
                din.fill(0.0);
                for o in 0..fo {
                    axpy(din, delta[o], &self.p[wo + o * fi..wo + (o + 1) * fi]);
                }
                if l > 0 {
                    for (d, a) in din.iter_mut().zip(&c.act[l]) {
                        if *a <= 0.0 {
                            *d = 0.0;
                        }
                    }
                }
            }
        }
        if let Some(dx) = dx {
            dx.copy_from_slice(&c.delta[0]);
        }
    }
}

/// Adam (Kingma & Ba), PyTorch's defaults but the learning rate.
#[derive(Clone, Debug)]
pub struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
    /// Step size.
    pub lr: f32,
}

impl Adam {
    /// State for `n` parameters.
    pub fn new(n: usize, lr: f32) -> Adam {
        Adam {
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
            lr,
        }
    }

    /// One step along `grad` (already averaged over the batch).
    pub fn step(&mut self, p: &mut [f32], grad: &[f32]) {
        self.t += 1;
        let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
        let c1 = 1.0 - b1.powi(self.t);
        let c2 = 1.0 - b2.powi(self.t);
        for i in 0..p.len() {
            let g = grad[i];
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * g;
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * g * g;
            let mh = self.m[i] / c1;
            let vh = self.v[i] / c2;
            p[i] -= self.lr * mh / (vh.sqrt() + eps);
        }
    }
}

/// The actor: the fixed depth gain, the encoder and the head.
#[derive(Clone, Debug)]
pub struct Actor {
    /// Fixed per-pixel factor on the depth input (architecture, never trained).
    pub gain: Vec<f32>,
    /// Encoder parameters ([`ENC_PARAMS`]).
    pub enc: Vec<f32>,
    /// Head 14 -> 64 -> 32 -> actions, tanh.
    pub head: Mlp,
}

impl Actor {
    /// A randomly initialised actor with `actions` outputs.
    pub fn new(actions: usize, gain: Vec<f32>, rng: &mut ChaCha8Rng) -> Actor {
        let enc = init_encoder(rng);
        let head = Mlp::new(&[FEATURES + 6, 64, 32, actions], true, rng);
        Actor { gain, enc, head }
    }

    /// Number of outputs.
    pub fn actions(&self) -> usize {
        *self.head.sizes.last().unwrap_or(&0)
    }

    /// The head's input (8 features + 6 state).
    pub fn head_input(feat: &[f32; FEATURES], state: &[f32]) -> [f32; FEATURES + 6] {
        let mut h = [0.0; FEATURES + 6];
        h[..FEATURES].copy_from_slice(feat);
        h[FEATURES..].copy_from_slice(&state[..6]);
        h
    }

    /// The action for one input.
    pub fn act(
        &self,
        depth: &[f32],
        state: &[f32],
        ec: &mut EncCache,
        hc: &mut MlpCache,
    ) -> Vec<f32> {
        enc_forward(&self.enc, &self.gain, depth, ec);
        let h = Actor::head_input(&ec.feat, state);
        self.head.forward(&h, hc).to_vec()
    }
}

/// The signed-halves gain: -1 on the left half of the image, +1 on the right. With
/// nearness input (far = 0), zero padding and a global average pool, the CNN's features
/// cannot otherwise tell left from right; this one fixed factor per pixel lets a conv
/// channel see one half only. The same rule for every world.
pub fn signed_halves_gain() -> Vec<f32> {
    let mut g = vec![0.0; DEPTH_LEN];
    for r in 0..DEPTH_H {
        for c in 0..DEPTH_W {
            g[r * DEPTH_W + c] = if c < DEPTH_W / 2 { -1.0 } else { 1.0 };
        }
    }
    g
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn scene(rng: &mut ChaCha8Rng) -> Vec<f32> {
        let mut d = vec![0.0; DEPTH_LEN];
        for r in 40..DEPTH_H {
            for c in 0..DEPTH_W {
                d[r * DEPTH_W + c] = 0.3 + 0.4 * (r - 40) as f32 / 40.0;
            }
        }
        let c0 = rng.gen_range(5..80);
        for r in 10..70 {
            for c in c0..c0 + 12 {
                d[r * DEPTH_W + c] = 0.7 + rng.gen_range(0.0..0.05);
            }
        }
        d
    }

    /// Central differences against the hand-written backward, for a random network and
    /// input: every encoder and head parameter family, and the head's input gradient.
    #[test]
    fn backward_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let actor = Actor::new(3, signed_halves_gain(), &mut rng);
        let depth = scene(&mut rng);
        let state = [0.9f32, 0.5, 0.4, 0.3, 0.5, 0.6];
        let wsum = [0.7f32, -1.3, 0.9];
        let loss = |a: &Actor| -> f64 {
            let mut ec = EncCache::default();
            let mut hc = a.head.cache();
            let y = a.act(&depth, &state, &mut ec, &mut hc);
            y.iter().zip(wsum).map(|(y, w)| (*y * w) as f64).sum()
        };
        let mut ec = EncCache::default();
        let mut hc = actor.head.cache();
        enc_forward(&actor.enc, &actor.gain, &depth, &mut ec);
        let h = Actor::head_input(&ec.feat, &state);
        actor.head.forward(&h, &mut hc);
        let mut gh = vec![0.0; actor.head.p.len()];
        let mut dh = [0.0f32; 14];
        actor.head.backward(&mut hc, &wsum, &mut gh, Some(&mut dh));
        let mut dfeat = [0.0f32; FEATURES];
        dfeat.copy_from_slice(&dh[..FEATURES]);
        let mut ge = vec![0.0; ENC_PARAMS];
        enc_backward(&actor.enc, &dfeat, &mut ec, &mut ge);

        let eps = 1e-3f32;
        let mut worst = 0.0f64;
        let mut checked = 0;
        for i in (0..ENC_PARAMS).step_by(7).chain([0, 8 * 9, ENC_PARAMS - 1]) {
            let mut a = actor.clone();
            a.enc[i] += eps;
            let lp = loss(&a);
            a.enc[i] -= 2.0 * eps;
            let lm = loss(&a);
            let num = (lp - lm) / (2.0 * eps as f64);
            let err = (num - ge[i] as f64).abs() / (num.abs().max(ge[i].abs() as f64).max(1e-2));
            worst = worst.max(err);
            checked += 1;
        }
        for i in (0..actor.head.p.len()).step_by(5) {
            let mut a = actor.clone();
            a.head.p[i] += eps;
            let lp = loss(&a);
            a.head.p[i] -= 2.0 * eps;
            let lm = loss(&a);
            let num = (lp - lm) / (2.0 * eps as f64);
            let err = (num - gh[i] as f64).abs() / (num.abs().max(gh[i].abs() as f64).max(1e-2));
            worst = worst.max(err);
            checked += 1;
        }
        assert!(checked > 100);
        assert!(worst < 2e-2, "worst relative gradient error {worst}");
    }

    #[test]
    fn adam_minimises_a_quadratic() {
        let mut p = vec![3.0f32, -2.0];
        let mut opt = Adam::new(2, 0.1);
        for _ in 0..500 {
            let g = vec![2.0 * p[0], 2.0 * p[1]];
            opt.step(&mut p, &g);
        }
        assert!(p[0].abs() < 1e-2 && p[1].abs() < 1e-2, "{p:?}");
    }
}

#[cfg(test)]
mod speed {
    use super::*;
    use rand::SeedableRng;

    /// `cargo test --release -p xnav-train speed -- --ignored --nocapture`: where the
    /// time of one training sample goes.
    #[test]
    #[ignore]
    fn time_per_sample() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let a = Actor::new(3, signed_halves_gain(), &mut rng);
        let d: Vec<f32> = (0..DEPTH_LEN)
            .map(|i| ((i * 7919) % 1000) as f32 / 1000.0)
            .collect();
        let mut c = EncCache::default();
        let mut g = vec![0.0; ENC_PARAMS];
        let n: usize = std::env::var("XNAV_SPEED_N")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(400);
        let t = std::time::Instant::now();
        for _ in 0..n {
            enc_forward(&a.enc, &a.gain, &d, &mut c);
        }
        let f = t.elapsed().as_secs_f64() / n as f64;
        let t = std::time::Instant::now();
        for _ in 0..n {
            enc_backward(&a.enc, &[0.1; FEATURES], &mut c, &mut g);
        }
        let b = t.elapsed().as_secs_f64() / n as f64;
        eprintln!("forward {:.0} us, backward {:.0} us", f * 1e6, b * 1e6);
    }
}
