//! The inner loops: 3x3 convolutions, max-pools and the DeepSHAP coefficient maps, on
//! channels-last maps of `[f32; 8]` (the 8 channels of a pixel contiguous) so that every
//! inner loop is one 8-lane vector operation with no bounds checks.
//!
//! The loops are written once, generic over how a multiply-add is done ([`Madd`]), and
//! instantiated twice: portable (`a * b + c`, SSE2 / any target) and fused (`mul_add`,
//! compiled with AVX2+FMA on x86-64 after a run-time check, or NEON on aarch64).
//!
//! Here the entry points, which pick the form once per call: [`generic`] holds the portable
//! loops, [`avx2`] the hand-written x86-64 forms the fused instantiation runs.

#[cfg(target_arch = "x86_64")]
mod avx2;
mod generic;
#[cfg(test)]
mod tests;

use crate::CNN_FEATURES;

/// One pixel's channels.
pub(crate) type V8 = [f32; CNN_FEATURES];
/// Zero pixel.
pub(crate) const Z8: V8 = [0.0; CNN_FEATURES];

/// How `a * b + c` is computed in the kernels.
pub(crate) trait Madd {
    fn madd(a: f32, b: f32, c: f32) -> f32;
    /// The kernels that LLVM does not vectorize well from the generic loops (and the
    /// Winograd convs) run hand-written AVX2 ([`avx2`]) instead. Only [`Fused`] on x86-64, which the engine
    /// selects only after detecting AVX2 and FMA.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    const AVX2: bool = false;
}

/// Separate multiply and add: exact same results on every target.
pub(crate) struct Plain;
impl Madd for Plain {
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

/// Fused multiply-add: only used where the target has an FMA instruction.
#[allow(dead_code)]
pub(crate) struct Fused;
impl Madd for Fused {
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
    const AVX2: bool = cfg!(target_arch = "x86_64");
}

/// conv 3x3, 1 -> 8 channels, on a zero-padded `(h+2) x (w+2)` scalar image.
#[inline(always)]
pub(crate) fn conv1<M: Madd>(
    inp: &[f32],
    h: usize,
    w: usize,
    wt: &[V8; 9],
    bias: &V8,
    out: &mut [V8],
) {
    let wp = w + 2;
    assert!(inp.len() >= (h + 2) * wp && out.len() >= h * w);
    #[cfg(target_arch = "x86_64")]
    if M::AVX2 {
        // SAFETY: `M::AVX2` is only true for `Fused`, run only on CPUs with AVX2 and FMA
        // (`Kernels::best`); the sizes were checked just above.
        return unsafe { avx2::conv1(inp, h, w, wt, bias, out) };
    }
    generic::conv1::<M>(inp, h, w, wt, bias, out)
}

/// conv 3x3, 8 -> 8 channels, on a zero-padded `(h+2) x (w+2)` channels-last map.
/// `wt[tap][in][out]`. Two output pixels per step share each weight load.
#[inline(always)]
pub(crate) fn conv8<M: Madd>(
    inp: &[V8],
    h: usize,
    w: usize,
    wt: &[[V8; CNN_FEATURES]; 9],
    bias: &V8,
    out: &mut [V8],
) {
    let wp = w + 2;
    assert!(inp.len() >= (h + 2) * wp && out.len() >= h * w);
    #[cfg(target_arch = "x86_64")]
    if M::AVX2 {
        // SAFETY: `M::AVX2` is only true for `Fused`, run only on CPUs with AVX2 and FMA
        // (`Kernels::best`); the sizes were checked just above.
        return unsafe { avx2::conv8(inp, h, w, wt, bias, out) };
    }
    generic::conv8::<M>(inp, h, w, wt, bias, out)
}

/// Positions of a Winograd F(2x2, 3x3) tile (4x4, row-major).
pub(crate) const WINO_POS: usize = 16;

/// An 8 -> 8 conv's weights in Winograd F(2x2, 3x3) form (`U = G g G^T` per channel
/// pair): a 2x2 block of outputs then costs 16 x 8 8-lane multiply-adds instead of
/// 4 x 72, the input and output transforms being adds only. Stored as XOR diagonals,
/// `[position][k][lane] = U[position][in = lane ^ k][out = lane]`, so that the channel
/// mix needs only lane permutations of the input vector, not a broadcast per channel.
pub(crate) type WinoWeights = [[V8; CNN_FEATURES]; WINO_POS];

/// [`WinoWeights`] of `wt` (`[tap][in][out]`), computed in f64 and rounded once.
pub(crate) fn wino_weights(wt: &[[V8; CNN_FEATURES]; 9]) -> WinoWeights {
    const G: [[f64; 3]; 4] = [
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.5, -0.5, 0.5],
        [0.0, 0.0, 1.0],
    ];
    let mut u = [[Z8; CNN_FEATURES]; WINO_POS];
    for ci in 0..CNN_FEATURES {
        for co in 0..CNN_FEATURES {
            for (i, gi) in G.iter().enumerate() {
                for (j, gj) in G.iter().enumerate() {
                    let mut s = 0.0f64;
                    for ky in 0..3 {
                        for kx in 0..3 {
                            s += gi[ky] * wt[ky * 3 + kx][ci][co] as f64 * gj[kx];
                        }
                    }
                    u[i * 4 + j][ci ^ co][co] = s as f32;
                }
            }
        }
    }
    u
}

/// [`conv8`] with the weights also in Winograd form (`u = wino_weights(wt)`). The AVX2
/// kernels run Winograd F(2x2, 3x3): equal to the direct conv up to f32 rounding (~1e-6
/// relative), at less than half the multiply-adds. The other instantiations run the
/// direct [`conv8`] (`Plain` stays the reference, aarch64 keeps its loops).
#[inline(always)]
pub(crate) fn conv8_wino<M: Madd>(
    inp: &[V8],
    h: usize,
    w: usize,
    wt: &[[V8; CNN_FEATURES]; 9],
    u: &WinoWeights,
    bias: &V8,
    out: &mut [V8],
) {
    assert!(inp.len() >= (h + 2) * (w + 2) && out.len() >= h * w);
    #[cfg(target_arch = "x86_64")]
    if M::AVX2 {
        // SAFETY: `M::AVX2` is only true for `Fused`, run only on CPUs with AVX2 and FMA
        // (`Kernels::best`); the sizes were checked just above.
        return unsafe { avx2::conv8_wino(inp, h, w, u, bias, out) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = u;
    conv8::<M>(inp, h, w, wt, bias, out)
}

/// Transposed conv 1 <- 8 (the input gradient of conv1): `out[p] = sum_tap,c g[p+tap][c] * wt[tap][c]`
/// on a zero-padded `(h+2) x (w+2)` gradient map; `wt` is the flipped kernel.
/// Two output pixels per step share each weight load (as [`conv8`]); the 8 channel lanes are
/// summed once per pixel at the end. (One pixel per step let LLVM vectorize across pixels
/// with strided shuffles instead: ~100 instructions per pixel.)
#[inline(always)]
pub(crate) fn conv1_t<M: Madd>(g: &[V8], h: usize, w: usize, wt: &[V8; 9], out: &mut [f32]) {
    let wp = w + 2;
    assert!(g.len() >= (h + 2) * wp && out.len() >= h * w);
    #[cfg(target_arch = "x86_64")]
    if M::AVX2 {
        // SAFETY: `M::AVX2` is only true for `Fused`, run only on CPUs with AVX2 and FMA
        // (`Kernels::best`); the sizes were checked just above.
        return unsafe { avx2::conv1_t(g, h, w, wt, out) };
    }
    generic::conv1_t::<M>(g, h, w, wt, out)
}

/// Max-pool 2x2 stride 2 (ceil mode) of `relu(z)`: `max(0, max z)` is the same value.
/// `z` is `h x w`; the result goes to `out` at row stride `ostride`, offset `ooff`
/// (to write into the interior of a padded map). A NaN in a window gives NaN: a network
/// whose arithmetic overflows (inf - inf in the Winograd transforms) must end in a NaN
/// action, which the supervisor refuses, never in a finite one because a max dropped it.
#[inline(always)]
pub(crate) fn pool_relu<M: Madd>(
    z: &[V8],
    h: usize,
    w: usize,
    out: &mut [V8],
    ostride: usize,
    ooff: usize,
) {
    let oh = h.div_ceil(2);
    let ow = w.div_ceil(2);
    assert!(z.len() >= h * w && out.len() >= ooff + (oh - 1) * ostride + ow);
    #[cfg(target_arch = "x86_64")]
    if M::AVX2 {
        // SAFETY: as in `conv1_t`: AVX2 detected, sizes checked above.
        return unsafe { avx2::pool_relu(z, h, w, out, ostride, ooff) };
    }
    generic::pool_relu::<M>(z, h, w, out, ostride, ooff)
}

/// shap's threshold below which a ReLU/Tanh uses its gradient instead of the secant.
pub(crate) const NONLINEAR_EPS: f32 = 1e-6;
/// shap's threshold below which a max-pool input gets no multiplier.
pub(crate) const MAXPOOL_EPS: f32 = 1e-7;

/// The DeepLIFT multiplier map of one `ReLU -> MaxPool(2, 2, ceil)` block, as
/// `shap.DeepExplainer` computes it for PyTorch, for every pool *input* element:
/// `g_z[i] = g_pool[window(i)] * k[i]`.
///
/// Max-pool (shap's `maxpool` rule): with `y_x`, `y_r` the window maxima of input and
/// reference and `c = max(y_x, y_r)`, `c - y_r` goes to the input's argmax and `y_x - c`
/// to the reference's argmax (first maximum in row-major order, as PyTorch), divided by
/// `a_x - a_r` there (0 where that is under 1e-7). ReLU (`nonlinear_1d`): the secant
/// `(relu(z_x) - relu(z_r)) / (z_x - z_r)`, or the gradient at `z_x` where
/// `|z_x - z_r| < 1e-6`.
///
/// Branch-free over the 8 channels (one vector per step, like the convolutions): a window
/// cut by the map's edge (ceil mode) repeats its first column/row, which never wins the
/// strict "first maximum" and is written before the real element it repeats.
#[inline(always)]
pub(crate) fn pool_relu_multipliers<M: Madd>(
    zx: &[V8],
    zr: &[V8],
    h: usize,
    w: usize,
    k: &mut [V8],
) {
    assert!(zx.len() >= h * w && zr.len() >= h * w && k.len() >= h * w);
    #[cfg(target_arch = "x86_64")]
    if M::AVX2 {
        // SAFETY: as in `conv1_t`: AVX2 detected, sizes checked above.
        return unsafe { avx2::pool_relu_multipliers(zx, zr, h, w, k) };
    }
    generic::pool_relu_multipliers::<M>(zx, zr, h, w, k)
}

/// `out[interior (y, x)] = g[y/2][x/2] * k[y][x]`: the gradient through a pool and its ReLU,
/// written into the interior of a zero-padded `(h+2) x (w+2)` map. One pool cell per step
/// (its 2 columns), so `g` is loaded once per cell.
#[inline(always)]
pub(crate) fn unpool_scale<M: Madd>(g: &[V8], k: &[V8], h: usize, w: usize, out: &mut [V8]) {
    let ow = w.div_ceil(2);
    let wp = w + 2;
    assert!(k.len() >= h * w && out.len() >= (h + 2) * wp && g.len() >= h.div_ceil(2) * ow);
    #[cfg(target_arch = "x86_64")]
    if M::AVX2 {
        // SAFETY: as in `conv1_t`: AVX2 detected, sizes checked above.
        return unsafe { avx2::unpool_scale(g, k, h, w, out) };
    }
    generic::unpool_scale::<M>(g, k, h, w, out)
}
