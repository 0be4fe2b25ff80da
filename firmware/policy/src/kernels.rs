//! The inner loops: 3x3 convolutions, max-pools and the DeepSHAP coefficient maps, on
//! channels-last maps of `[f32; 8]` (the 8 channels of a pixel contiguous) so that every
//! inner loop is one 8-lane vector operation with no bounds checks.
//!
//! The loops are written once, generic over how a multiply-add is done ([`Madd`]), and
//! instantiated twice: portable (`a * b + c`, SSE2 / any target) and fused (`mul_add`,
//! compiled with AVX2+FMA on x86-64 after a run-time check, or NEON on aarch64).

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
    for y in 0..h {
        let r0 = &inp[y * wp..(y + 1) * wp];
        let r1 = &inp[(y + 1) * wp..(y + 2) * wp];
        let r2 = &inp[(y + 2) * wp..(y + 3) * wp];
        let orow = &mut out[y * w..(y + 1) * w];
        for (x, o) in orow.iter_mut().enumerate() {
            let a: &[f32; 3] = r0[x..x + 3].try_into().unwrap_or(&[0.0; 3]);
            let b: &[f32; 3] = r1[x..x + 3].try_into().unwrap_or(&[0.0; 3]);
            let c: &[f32; 3] = r2[x..x + 3].try_into().unwrap_or(&[0.0; 3]);
            let taps = [a[0], a[1], a[2], b[0], b[1], b[2], c[0], c[1], c[2]];
            let mut acc = *bias;
            for (s, wk) in taps.iter().zip(wt) {
                for co in 0..CNN_FEATURES {
                    acc[co] = M::madd(*s, wk[co], acc[co]);
                }
            }
            *o = acc;
        }
    }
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
    for y in 0..h {
        let rows = [
            &inp[y * wp..(y + 1) * wp],
            &inp[(y + 1) * wp..(y + 2) * wp],
            &inp[(y + 2) * wp..(y + 3) * wp],
        ];
        let orow = &mut out[y * w..(y + 1) * w];
        let mut x = 0;
        while x + 2 <= w {
            let mut acc0 = *bias;
            let mut acc1 = *bias;
            for (ky, row) in rows.iter().enumerate() {
                let px: &[V8; 4] = row[x..x + 4].try_into().unwrap_or(&[Z8; 4]);
                for kx in 0..3 {
                    let wk = &wt[ky * 3 + kx];
                    let p0 = &px[kx];
                    let p1 = &px[kx + 1];
                    for ci in 0..CNN_FEATURES {
                        let s0 = p0[ci];
                        let s1 = p1[ci];
                        let wr = &wk[ci];
                        for co in 0..CNN_FEATURES {
                            acc0[co] = M::madd(s0, wr[co], acc0[co]);
                            acc1[co] = M::madd(s1, wr[co], acc1[co]);
                        }
                    }
                }
            }
            orow[x] = acc0;
            orow[x + 1] = acc1;
            x += 2;
        }
        if x < w {
            let mut acc = *bias;
            for (ky, row) in rows.iter().enumerate() {
                let px: &[V8; 3] = row[x..x + 3].try_into().unwrap_or(&[Z8; 3]);
                for (kx, p) in px.iter().enumerate() {
                    let wk = &wt[ky * 3 + kx];
                    for ci in 0..CNN_FEATURES {
                        let s = p[ci];
                        let wr = &wk[ci];
                        for co in 0..CNN_FEATURES {
                            acc[co] = M::madd(s, wr[co], acc[co]);
                        }
                    }
                }
            }
            orow[x] = acc;
        }
    }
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
    for y in 0..h {
        let rows = [
            &g[y * wp..(y + 1) * wp],
            &g[(y + 1) * wp..(y + 2) * wp],
            &g[(y + 2) * wp..(y + 3) * wp],
        ];
        let orow = &mut out[y * w..(y + 1) * w];
        let mut x = 0;
        while x + 2 <= w {
            let mut acc0 = Z8;
            let mut acc1 = Z8;
            for (ky, row) in rows.iter().enumerate() {
                let px: &[V8; 4] = row[x..x + 4].try_into().unwrap_or(&[Z8; 4]);
                for kx in 0..3 {
                    let wk = &wt[ky * 3 + kx];
                    let (p0, p1) = (&px[kx], &px[kx + 1]);
                    for c in 0..CNN_FEATURES {
                        acc0[c] = M::madd(p0[c], wk[c], acc0[c]);
                        acc1[c] = M::madd(p1[c], wk[c], acc1[c]);
                    }
                }
            }
            orow[x] = lane_sum(&acc0);
            orow[x + 1] = lane_sum(&acc1);
            x += 2;
        }
        if x < w {
            let mut acc = Z8;
            for (ky, row) in rows.iter().enumerate() {
                let px: &[V8; 3] = row[x..x + 3].try_into().unwrap_or(&[Z8; 3]);
                for (kx, p) in px.iter().enumerate() {
                    let wk = &wt[ky * 3 + kx];
                    for c in 0..CNN_FEATURES {
                        acc[c] = M::madd(p[c], wk[c], acc[c]);
                    }
                }
            }
            orow[x] = lane_sum(&acc);
        }
    }
}

/// The 8 lanes summed pairwise (the same order everywhere, so results do not depend on
/// which loop computed them).
#[inline(always)]
fn lane_sum(a: &V8) -> f32 {
    (a[0] + a[4]) + (a[1] + a[5]) + ((a[2] + a[6]) + (a[3] + a[7]))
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
    for oy in 0..oh {
        let y0 = 2 * oy;
        let r0 = &z[y0 * w..(y0 + 1) * w];
        let r1 = if y0 + 1 < h {
            &z[(y0 + 1) * w..(y0 + 2) * w]
        } else {
            r0
        };
        let orow = &mut out[ooff + oy * ostride..ooff + oy * ostride + ow];
        for (ox, o) in orow.iter_mut().enumerate() {
            let x0 = 2 * ox;
            let x1 = if x0 + 1 < w { x0 + 1 } else { x0 };
            let (a, b, c, d) = (&r0[x0], &r0[x1], &r1[x0], &r1[x1]);
            let mut m = Z8;
            for k in 0..CNN_FEATURES {
                m[k] = if a[k].is_nan() || b[k].is_nan() || c[k].is_nan() || d[k].is_nan() {
                    f32::NAN
                } else {
                    max(max(max(a[k], b[k]), max(c[k], d[k])), 0.0)
                };
            }
            *o = m;
        }
    }
}

/// `if a > b { a } else { b }`: one `maxps` lane. (`f32::max`'s NaN rule costs a compare and
/// a blend per lane; [`pool_relu`] carries a NaN itself, once per window.)
#[inline(always)]
fn max(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

/// `relu(z)` as the activation value stored in the maps.
#[inline(always)]
fn relu(v: f32) -> f32 {
    if v > 0.0 {
        v
    } else {
        0.0
    }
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
    let oh = h.div_ceil(2);
    let ow = w.div_ceil(2);
    assert!(zx.len() >= h * w && zr.len() >= h * w && k.len() >= h * w);
    #[cfg(target_arch = "x86_64")]
    if M::AVX2 {
        // SAFETY: as in `conv1_t`: AVX2 detected, sizes checked above.
        return unsafe { avx2::pool_relu_multipliers(zx, zr, h, w, k) };
    }
    for oy in 0..oh {
        let y0 = 2 * oy;
        let y1 = if y0 + 1 < h { y0 + 1 } else { y0 };
        for ox in 0..ow {
            let x0 = 2 * ox;
            let x1 = if x0 + 1 < w { x0 + 1 } else { x0 };
            // Row-major window order, as PyTorch's argmax sees it.
            let idx = [y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1];
            let wx = [zx[idx[0]], zx[idx[1]], zx[idx[2]], zx[idx[3]]];
            let wr = [zr[idx[0]], zr[idx[1]], zr[idx[2]], zr[idx[3]]];
            let kw = window_multipliers(&wx, &wr);
            // Last to first: a repeated element (edge window) is overwritten by the real one.
            for j in (0..4).rev() {
                k[idx[j]] = kw[j];
            }
        }
    }
}

/// [`pool_relu_multipliers`] of one 2x2 window, all 8 channels at once. Plain loops over
/// the lanes with selects (no closures: those were left as calls, not vectorized).
#[inline(always)]
fn window_multipliers(zx: &[V8; 4], zr: &[V8; 4]) -> [V8; 4] {
    let mut ax = [Z8; 4];
    let mut ar = [Z8; 4];
    for j in 0..4 {
        for c in 0..CNN_FEATURES {
            ax[j][c] = relu(zx[j][c]);
            ar[j][c] = relu(zr[j][c]);
        }
    }
    // First argmax as a one-hot 0/1 mask per channel; window maxima.
    let mut ohx = [[1.0f32; CNN_FEATURES], Z8, Z8, Z8];
    let mut ohr = ohx;
    let (mut yx, mut yr) = (ax[0], ar[0]);
    for j in 1..4 {
        for c in 0..CNN_FEATURES {
            let ux = ax[j][c] > yx[c];
            let ur = ar[j][c] > yr[c];
            yx[c] = if ux { ax[j][c] } else { yx[c] };
            yr[c] = if ur { ar[j][c] } else { yr[c] };
            for i in 0..j {
                ohx[i][c] = if ux { 0.0 } else { ohx[i][c] };
                ohr[i][c] = if ur { 0.0 } else { ohr[i][c] };
            }
            ohx[j][c] = if ux { 1.0 } else { 0.0 };
            ohr[j][c] = if ur { 1.0 } else { 0.0 };
        }
    }
    let mut to_x = Z8;
    let mut to_r = Z8;
    for c in 0..CNN_FEATURES {
        let cross = yx[c].max(yr[c]);
        to_x[c] = cross - yr[c];
        to_r[c] = yx[c] - cross;
    }
    let mut k = [Z8; 4];
    for j in 0..4 {
        for c in 0..CNN_FEATURES {
            // As the scalar rule: the input's argmax gets `0 + to_x`, then the reference's
            // argmax `+ to_r` (both when they coincide).
            let nx = if ohx[j][c] != 0.0 { to_x[c] } else { 0.0 };
            let num = if ohr[j][c] != 0.0 { nx + to_r[c] } else { nx };
            let (a, b) = (zx[j][c], zr[j][c]);
            let da = ax[j][c] - ar[j][c];
            let coef = if da.abs() < MAXPOOL_EPS {
                0.0
            } else {
                num / da
            };
            let dz = a - b;
            let grad = if a > 0.0 { 1.0 } else { 0.0 };
            let m = if dz.abs() < NONLINEAR_EPS {
                grad
            } else {
                da / dz
            };
            k[j][c] = coef * m;
        }
    }
    k
}

/// The scalar, branchy form of [`pool_relu_multipliers`] (the one first checked against
/// shap): the vector form must agree with it bit for bit.
#[cfg(test)]
fn pool_relu_multipliers_scalar(zx: &[V8], zr: &[V8], h: usize, w: usize, k: &mut [V8]) {
    let oh = h.div_ceil(2);
    let ow = w.div_ceil(2);
    assert!(zx.len() >= h * w && zr.len() >= h * w && k.len() >= h * w);
    for oy in 0..oh {
        for ox in 0..ow {
            let mut idx = [0usize; 4];
            let mut n = 0;
            for dy in 0..2 {
                for dx in 0..2 {
                    let (y, x) = (2 * oy + dy, 2 * ox + dx);
                    if y < h && x < w {
                        idx[n] = y * w + x;
                        n += 1;
                    }
                }
            }
            let idx = &idx[..n];
            for c in 0..CNN_FEATURES {
                let (mut ix, mut yx) = (0, relu(zx[idx[0]][c]));
                let (mut ir, mut yr) = (0, relu(zr[idx[0]][c]));
                for (j, &i) in idx.iter().enumerate().skip(1) {
                    let vx = relu(zx[i][c]);
                    if vx > yx {
                        yx = vx;
                        ix = j;
                    }
                    let vr = relu(zr[i][c]);
                    if vr > yr {
                        yr = vr;
                        ir = j;
                    }
                }
                let cross = yx.max(yr);
                let mut num = [0.0f32; 4];
                num[ix] += cross - yr;
                num[ir] += yx - cross;
                for (j, &i) in idx.iter().enumerate() {
                    let (a, b) = (zx[i][c], zr[i][c]);
                    let da = relu(a) - relu(b);
                    let coef = if da.abs() < MAXPOOL_EPS {
                        0.0
                    } else {
                        num[j] / da
                    };
                    let dz = a - b;
                    let m = if dz.abs() < NONLINEAR_EPS {
                        if a > 0.0 {
                            1.0
                        } else {
                            0.0
                        }
                    } else {
                        da / dz
                    };
                    k[i][c] = coef * m;
                }
            }
        }
    }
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
    for y in 0..h {
        let grow = &g[(y / 2) * ow..(y / 2 + 1) * ow];
        let krow = &k[y * w..(y + 1) * w];
        let orow = &mut out[(y + 1) * wp + 1..(y + 1) * wp + 1 + w];
        for ((o2, k2), gv) in orow.chunks_exact_mut(2).zip(krow.chunks_exact(2)).zip(grow) {
            for c in 0..CNN_FEATURES {
                o2[0][c] = gv[c] * k2[0][c];
                o2[1][c] = gv[c] * k2[1][c];
            }
        }
        if w % 2 == 1 {
            let (o, kv, gv) = (&mut orow[w - 1], &krow[w - 1], &grow[ow - 1]);
            for c in 0..CNN_FEATURES {
                o[c] = gv[c] * kv[c];
            }
        }
    }
}

/// Hand-written AVX2+FMA forms of the kernels (the `Fused` instantiation on x86-64). Same
/// arithmetic as the generic loops: the multipliers and pools bit for bit, the transposed
/// conv up to the order of its final 8-lane sum; the Winograd conv equals the direct one
/// up to f32 rounding.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{CNN_FEATURES, MAXPOOL_EPS, NONLINEAR_EPS, V8};
    use std::arch::x86_64::*;

    /// Load one pixel's 8 channels.
    #[inline(always)]
    unsafe fn ld(p: *const V8) -> __m256 {
        unsafe { _mm256_loadu_ps(p as *const f32) }
    }

    /// Store one pixel's 8 channels.
    #[inline(always)]
    unsafe fn st(p: *mut V8, v: __m256) {
        unsafe { _mm256_storeu_ps(p as *mut f32, v) }
    }

    /// Sum of the 8 lanes: `((a0+a4) + (a2+a6)) + ((a1+a5) + (a3+a7))`.
    #[inline(always)]
    unsafe fn hsum(v: __m256) -> f32 {
        unsafe {
            let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
            let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
            _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps::<1>(s, s)))
        }
    }

    /// One row of `w` outputs in blocks of 8, then 4, 2 and 1: runs `$body` with `$x` the
    /// block's first column and `$n` its width as a constant (the block kernels' `N`).
    macro_rules! row_blocks {
        ($w:expr, |$x:ident, $n:ident| $body:expr) => {{
            let mut $x = 0;
            while $x + 8 <= $w {
                const $n: usize = 8;
                $body;
                $x += 8;
            }
            if $x + 4 <= $w {
                const $n: usize = 4;
                $body;
                $x += 4;
            }
            if $x + 2 <= $w {
                const $n: usize = 2;
                $body;
                $x += 2;
            }
            if $x < $w {
                const $n: usize = 1;
                $body;
            }
        }};
    }

    /// [`super::conv1`], in blocks of up to 8 output pixels as [`conv8`]: each depth value
    /// is broadcast once per kernel row and used by the (up to) 3 outputs it reaches.
    ///
    /// # Safety
    /// AVX2 and FMA present; `inp.len() >= (h+2)*(w+2)`, `out.len() >= h*w`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn conv1(
        inp: &[f32],
        h: usize,
        w: usize,
        wt: &[V8; 9],
        bias: &V8,
        out: &mut [V8],
    ) {
        unsafe {
            let wp = w + 2;
            let (ip, op) = (inp.as_ptr(), out.as_mut_ptr());
            let b = ld(bias);
            for y in 0..h {
                row_blocks!(w, |x, N| conv1_block::<N>(
                    ip.add(y * wp + x),
                    wp,
                    wt,
                    b,
                    op.add(y * w + x)
                ));
            }
        }
    }

    /// `N` consecutive outputs of [`conv1`]; `row` is the top-left input of the first.
    #[inline(always)]
    unsafe fn conv1_block<const N: usize>(
        row: *const f32,
        wp: usize,
        wt: &[V8; 9],
        b: __m256,
        o: *mut V8,
    ) {
        unsafe {
            let mut acc = [b; N];
            for ky in 0..3 {
                let r = row.add(ky * wp);
                let w0 = ld(&wt[ky * 3]);
                let w1 = ld(&wt[ky * 3 + 1]);
                let w2 = ld(&wt[ky * 3 + 2]);
                for j in 0..N + 2 {
                    let s = _mm256_broadcast_ss(&*r.add(j));
                    if j < N {
                        acc[j] = _mm256_fmadd_ps(s, w0, acc[j]);
                    }
                    if j >= 1 && j - 1 < N {
                        acc[j - 1] = _mm256_fmadd_ps(s, w1, acc[j - 1]);
                    }
                    if j >= 2 && j - 2 < N {
                        acc[j - 2] = _mm256_fmadd_ps(s, w2, acc[j - 2]);
                    }
                }
            }
            for (j, a) in acc.iter().enumerate() {
                st(o.add(j), *a);
            }
        }
    }

    /// [`super::conv8`]: blocks of up to 8 output pixels of a row in registers; per kernel
    /// row and input channel, the 3 weight rows are loaded once and each input value is
    /// broadcast once and used by the (up to) 3 outputs it reaches. ~1.5 instructions per
    /// 8-lane multiply-add instead of ~2.3 for 2 pixels per step.
    ///
    /// # Safety
    /// AVX2 and FMA present; `inp.len() >= (h+2)*(w+2)`, `out.len() >= h*w`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn conv8(
        inp: &[V8],
        h: usize,
        w: usize,
        wt: &[[V8; CNN_FEATURES]; 9],
        bias: &V8,
        out: &mut [V8],
    ) {
        unsafe {
            let wp = w + 2;
            let (ip, op) = (inp.as_ptr(), out.as_mut_ptr());
            let b = ld(bias);
            for y in 0..h {
                row_blocks!(w, |x, N| conv8_block::<N>(
                    ip.add(y * wp + x),
                    wp,
                    wt,
                    b,
                    op.add(y * w + x)
                ));
            }
        }
    }

    /// `N` consecutive outputs of [`conv8`]; `row` is the top-left input of the first.
    #[inline(always)]
    unsafe fn conv8_block<const N: usize>(
        row: *const V8,
        wp: usize,
        wt: &[[V8; CNN_FEATURES]; 9],
        b: __m256,
        o: *mut V8,
    ) {
        unsafe {
            let mut acc = [b; N];
            for ky in 0..3 {
                let r = row.add(ky * wp) as *const f32;
                let (t0, t1, t2) = (&wt[ky * 3], &wt[ky * 3 + 1], &wt[ky * 3 + 2]);
                for ci in 0..CNN_FEATURES {
                    let w0 = ld(&t0[ci]);
                    let w1 = ld(&t1[ci]);
                    let w2 = ld(&t2[ci]);
                    for j in 0..N + 2 {
                        let s = _mm256_broadcast_ss(&*r.add(j * CNN_FEATURES + ci));
                        if j < N {
                            acc[j] = _mm256_fmadd_ps(s, w0, acc[j]);
                        }
                        if j >= 1 && j - 1 < N {
                            acc[j - 1] = _mm256_fmadd_ps(s, w1, acc[j - 1]);
                        }
                        if j >= 2 && j - 2 < N {
                            acc[j - 2] = _mm256_fmadd_ps(s, w2, acc[j - 2]);
                        }
                    }
                }
            }
            for (j, a) in acc.iter().enumerate() {
                st(o.add(j), *a);
            }
        }
    }

    /// [`super::conv8_wino`]: one 2x2 output tile at a time, all in registers: the 4x4
    /// input tile to `B^T d B`, per position the 8x8 channel mix as 8 lane-permuted
    /// copies of the input vector times the weight diagonals ([`super::WinoWeights`]),
    /// then `A^T m A`. The bias enters at position (1, 1), which reaches all 4 outputs
    /// with weight 1. A tile cut by an odd edge reads a zero-padded copy of its input and
    /// stores only its outputs inside the map.
    ///
    /// # Safety
    /// AVX2 and FMA present; `inp.len() >= (h+2)*(w+2)`, `out.len() >= h*w`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn conv8_wino(
        inp: &[V8],
        h: usize,
        w: usize,
        u: &super::WinoWeights,
        bias: &V8,
        out: &mut [V8],
    ) {
        unsafe {
            let wp = w + 2;
            let (ip, op) = (inp.as_ptr(), out.as_mut_ptr());
            let b = ld(bias);
            for y in (0..h).step_by(2) {
                let full_y = y + 1 < h;
                for x in (0..w).step_by(2) {
                    let full_x = x + 1 < w;
                    let q = ip.add(y * wp + x);
                    let o = op.add(y * w + x);
                    if full_x && full_y {
                        let t = wino_tile(q, wp, u, b);
                        st(o, t[0]);
                        st(o.add(1), t[1]);
                        st(o.add(w), t[2]);
                        st(o.add(w + 1), t[3]);
                        continue;
                    }
                    // Edge tile: the input rows/columns past the padded map are zero.
                    let (rows, cols) = (if full_y { 4 } else { 3 }, if full_x { 4 } else { 3 });
                    let mut d = [[0.0f32; CNN_FEATURES]; 16];
                    for r in 0..rows {
                        for c in 0..cols {
                            d[r * 4 + c] = *q.add(r * wp + c);
                        }
                    }
                    let t = wino_tile(d.as_ptr(), 4, u, b);
                    st(o, t[0]);
                    if full_x {
                        st(o.add(1), t[1]);
                    }
                    if full_y {
                        st(o.add(w), t[2]);
                    }
                }
            }
        }
    }

    /// One tile of [`conv8_wino`]; `q` is its top-left input, `stride` the input row
    /// stride. Returns the outputs (0, 0), (0, 1), (1, 0), (1, 1).
    #[inline(always)]
    unsafe fn wino_tile(
        q: *const V8,
        stride: usize,
        u: &super::WinoWeights,
        b: __m256,
    ) -> [__m256; 4] {
        unsafe {
            let zero = _mm256_setzero_ps();
            let mut y = [zero; 4];
            for r in 0..4 {
                // Row r of B^T d, then of (B^T d) B. (Plain loops, no closures: a closure
                // passed to a generic helper is not compiled with AVX2.)
                let mut e = [zero; 4];
                for (c, ec) in e.iter_mut().enumerate() {
                    let dc = q.add(c);
                    *ec = match r {
                        0 => _mm256_sub_ps(ld(dc), ld(dc.add(2 * stride))),
                        1 => _mm256_add_ps(ld(dc.add(stride)), ld(dc.add(2 * stride))),
                        2 => _mm256_sub_ps(ld(dc.add(2 * stride)), ld(dc.add(stride))),
                        _ => _mm256_sub_ps(ld(dc.add(stride)), ld(dc.add(3 * stride))),
                    };
                }
                let v = [
                    _mm256_sub_ps(e[0], e[2]),
                    _mm256_add_ps(e[1], e[2]),
                    _mm256_sub_ps(e[2], e[1]),
                    _mm256_sub_ps(e[1], e[3]),
                ];
                let mut m = [zero; 4];
                for (c, mc) in m.iter_mut().enumerate() {
                    let p = 4 * r + c;
                    *mc = wino_mix(v[c], &u[p], if p == 5 { b } else { zero });
                }
                // Row r of m A, accumulated into A^T (m A).
                let s0 = _mm256_add_ps(_mm256_add_ps(m[0], m[1]), m[2]);
                let s1 = _mm256_sub_ps(_mm256_sub_ps(m[1], m[2]), m[3]);
                match r {
                    0 => {
                        y[0] = s0;
                        y[1] = s1;
                    }
                    1 => {
                        y[0] = _mm256_add_ps(y[0], s0);
                        y[1] = _mm256_add_ps(y[1], s1);
                        y[2] = s0;
                        y[3] = s1;
                    }
                    2 => {
                        y[0] = _mm256_add_ps(y[0], s0);
                        y[1] = _mm256_add_ps(y[1], s1);
                        y[2] = _mm256_sub_ps(y[2], s0);
                        y[3] = _mm256_sub_ps(y[3], s1);
                    }
                    _ => {
                        y[2] = _mm256_sub_ps(y[2], s0);
                        y[3] = _mm256_sub_ps(y[3], s1);
                    }
                }
            }
            y
        }
    }

    /// The channel mix of one position: `init + sum_k perm_k(v) * dk[k]`, `perm_k(v)[l] =
    /// v[l ^ k]` (in-lane shuffles for k < 4, the same after swapping the halves for
    /// k >= 4): no broadcast, no index register. Two chains of 4 multiply-adds.
    #[inline(always)]
    unsafe fn wino_mix(v: __m256, dk: &[V8; CNN_FEATURES], init: __m256) -> __m256 {
        unsafe {
            let sw = _mm256_permute2f128_ps::<0x01>(v, v);
            let mut a = _mm256_fmadd_ps(v, ld(&dk[0]), init);
            a = _mm256_fmadd_ps(_mm256_permute_ps::<0xB1>(v), ld(&dk[1]), a);
            a = _mm256_fmadd_ps(_mm256_permute_ps::<0x4E>(v), ld(&dk[2]), a);
            a = _mm256_fmadd_ps(_mm256_permute_ps::<0x1B>(v), ld(&dk[3]), a);
            let mut c = _mm256_mul_ps(sw, ld(&dk[4]));
            c = _mm256_fmadd_ps(_mm256_permute_ps::<0xB1>(sw), ld(&dk[5]), c);
            c = _mm256_fmadd_ps(_mm256_permute_ps::<0x4E>(sw), ld(&dk[6]), c);
            c = _mm256_fmadd_ps(_mm256_permute_ps::<0x1B>(sw), ld(&dk[7]), c);
            _mm256_add_ps(a, c)
        }
    }

    /// [`super::conv1_t`]: the 9 flipped taps stay in registers, one accumulator per kernel
    /// row so the multiply-add chains are short; 8 pixels' lane sums share one transpose
    /// (`hadd`) tree.
    ///
    /// # Safety
    /// AVX2 and FMA present; `g.len() >= (h+2)*(w+2)`, `out.len() >= h*w`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn conv1_t(g: &[V8], h: usize, w: usize, wt: &[V8; 9], out: &mut [f32]) {
        unsafe {
            let wp = w + 2;
            let wv: [__m256; 9] = std::array::from_fn(|t| ld(&wt[t]));
            let gp = g.as_ptr();
            let op = out.as_mut_ptr();
            for y in 0..h {
                let q = gp.add(y * wp);
                let o = op.add(y * w);
                let mut x = 0;
                while x + 8 <= w {
                    let p = |j: usize| q.add(x + j);
                    let a = [
                        conv1_t_pixel(p(0), wp, &wv),
                        conv1_t_pixel(p(1), wp, &wv),
                        conv1_t_pixel(p(2), wp, &wv),
                        conv1_t_pixel(p(3), wp, &wv),
                        conv1_t_pixel(p(4), wp, &wv),
                        conv1_t_pixel(p(5), wp, &wv),
                        conv1_t_pixel(p(6), wp, &wv),
                        conv1_t_pixel(p(7), wp, &wv),
                    ];
                    let t0 = _mm256_hadd_ps(a[0], a[1]);
                    let t1 = _mm256_hadd_ps(a[2], a[3]);
                    let t2 = _mm256_hadd_ps(a[4], a[5]);
                    let t3 = _mm256_hadd_ps(a[6], a[7]);
                    let u0 = _mm256_hadd_ps(t0, t1);
                    let u1 = _mm256_hadd_ps(t2, t3);
                    let lo = _mm256_permute2f128_ps::<0x20>(u0, u1);
                    let hi = _mm256_permute2f128_ps::<0x31>(u0, u1);
                    _mm256_storeu_ps(o.add(x), _mm256_add_ps(lo, hi));
                    x += 8;
                }
                while x < w {
                    *o.add(x) = hsum(conv1_t_pixel(q.add(x), wp, &wv));
                    x += 1;
                }
            }
        }
    }

    /// One output pixel of [`conv1_t`] (`q`: its top-left input), its 8 lanes before the sum.
    #[inline(always)]
    unsafe fn conv1_t_pixel(q: *const V8, wp: usize, wv: &[__m256; 9]) -> __m256 {
        unsafe {
            let mut a0 = _mm256_mul_ps(ld(q), wv[0]);
            let mut a1 = _mm256_mul_ps(ld(q.add(wp)), wv[3]);
            let mut a2 = _mm256_mul_ps(ld(q.add(2 * wp)), wv[6]);
            a0 = _mm256_fmadd_ps(ld(q.add(1)), wv[1], a0);
            a1 = _mm256_fmadd_ps(ld(q.add(wp + 1)), wv[4], a1);
            a2 = _mm256_fmadd_ps(ld(q.add(2 * wp + 1)), wv[7], a2);
            a0 = _mm256_fmadd_ps(ld(q.add(2)), wv[2], a0);
            a1 = _mm256_fmadd_ps(ld(q.add(wp + 2)), wv[5], a1);
            a2 = _mm256_fmadd_ps(ld(q.add(2 * wp + 2)), wv[8], a2);
            _mm256_add_ps(_mm256_add_ps(a0, a1), a2)
        }
    }

    /// [`super::pool_relu`], one pool cell (8 channels) per step: `maxps` has the same
    /// "second operand unless the first is greater" rule as the generic `max`, and a NaN
    /// in the window gives the same `f32::NAN`, so the results are the same bits. (LLVM
    /// leaves the generic lane loop scalar.)
    ///
    /// # Safety
    /// AVX2 present; the sizes [`super::pool_relu`] asserts.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn pool_relu(
        z: &[V8],
        h: usize,
        w: usize,
        out: &mut [V8],
        ostride: usize,
        ooff: usize,
    ) {
        unsafe {
            let (zp, op) = (z.as_ptr(), out.as_mut_ptr());
            #[inline(always)]
            unsafe fn cell(r0: *const V8, r1: *const V8, x0: usize, x1: usize) -> __m256 {
                unsafe {
                    let (a, b) = (ld(r0.add(x0)), ld(r0.add(x1)));
                    let (c, d) = (ld(r1.add(x0)), ld(r1.add(x1)));
                    let top = _mm256_max_ps(a, b);
                    let bot = _mm256_max_ps(c, d);
                    let m = _mm256_max_ps(_mm256_max_ps(top, bot), _mm256_setzero_ps());
                    // NaN in, NaN out (see `super::pool_relu`): `maxps` alone would drop it.
                    let nan = _mm256_or_ps(
                        _mm256_cmp_ps::<_CMP_UNORD_Q>(a, b),
                        _mm256_cmp_ps::<_CMP_UNORD_Q>(c, d),
                    );
                    _mm256_blendv_ps(m, _mm256_set1_ps(f32::NAN), nan)
                }
            }
            for oy in 0..h.div_ceil(2) {
                let y0 = 2 * oy;
                let r0 = zp.add(y0 * w);
                let r1 = if y0 + 1 < h { r0.add(w) } else { r0 };
                let o = op.add(ooff + oy * ostride);
                for ox in 0..w / 2 {
                    st(o.add(ox), cell(r0, r1, 2 * ox, 2 * ox + 1));
                }
                if w % 2 == 1 {
                    st(o.add(w / 2), cell(r0, r1, w - 1, w - 1));
                }
            }
        }
    }

    /// [`super::unpool_scale`].
    ///
    /// # Safety
    /// AVX2 present; the sizes [`super::unpool_scale`] asserts.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn unpool_scale(g: &[V8], k: &[V8], h: usize, w: usize, out: &mut [V8]) {
        unsafe {
            let ow = w.div_ceil(2);
            let wp = w + 2;
            let (gp, kp, op) = (g.as_ptr(), k.as_ptr(), out.as_mut_ptr());
            for y in 0..h {
                let grow = gp.add((y / 2) * ow);
                let krow = kp.add(y * w);
                let orow = op.add((y + 1) * wp + 1);
                for ox in 0..w / 2 {
                    let gv = ld(grow.add(ox));
                    st(orow.add(2 * ox), _mm256_mul_ps(gv, ld(krow.add(2 * ox))));
                    st(
                        orow.add(2 * ox + 1),
                        _mm256_mul_ps(gv, ld(krow.add(2 * ox + 1))),
                    );
                }
                if w % 2 == 1 {
                    let gv = ld(grow.add(ow - 1));
                    st(orow.add(w - 1), _mm256_mul_ps(gv, ld(krow.add(w - 1))));
                }
            }
        }
    }

    /// [`super::pool_relu_multipliers`], one 2x2 window per step, 8 channels per vector;
    /// the lane-wise selects of the generic form become blends.
    ///
    /// # Safety
    /// AVX2 present; `zx`, `zr`, `k` hold at least `h*w` pixels.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn pool_relu_multipliers(
        zx: &[V8],
        zr: &[V8],
        h: usize,
        w: usize,
        k: &mut [V8],
    ) {
        unsafe {
            let zero = _mm256_setzero_ps();
            let one = _mm256_set1_ps(1.0);
            let abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
            let pool_eps = _mm256_set1_ps(MAXPOOL_EPS);
            let lin_eps = _mm256_set1_ps(NONLINEAR_EPS);
            let (xp, rp, kp) = (zx.as_ptr(), zr.as_ptr(), k.as_mut_ptr());
            for oy in 0..h.div_ceil(2) {
                let y0 = 2 * oy;
                let y1 = if y0 + 1 < h { y0 + 1 } else { y0 };
                for ox in 0..w.div_ceil(2) {
                    let x0 = 2 * ox;
                    let x1 = if x0 + 1 < w { x0 + 1 } else { x0 };
                    let idx = [y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1];
                    let mut vx = [zero; 4];
                    let mut vr = [zero; 4];
                    let mut ax = [zero; 4];
                    let mut ar = [zero; 4];
                    for j in 0..4 {
                        vx[j] = ld(xp.add(idx[j]));
                        vr[j] = ld(rp.add(idx[j]));
                        ax[j] = _mm256_max_ps(vx[j], zero);
                        ar[j] = _mm256_max_ps(vr[j], zero);
                    }
                    let all = _mm256_cmp_ps::<_CMP_EQ_OQ>(zero, zero);
                    let mut ohx = [all, zero, zero, zero];
                    let mut ohr = ohx;
                    let (mut yx, mut yr) = (ax[0], ar[0]);
                    for j in 1..4 {
                        let ux = _mm256_cmp_ps::<_CMP_GT_OQ>(ax[j], yx);
                        let ur = _mm256_cmp_ps::<_CMP_GT_OQ>(ar[j], yr);
                        yx = _mm256_blendv_ps(yx, ax[j], ux);
                        yr = _mm256_blendv_ps(yr, ar[j], ur);
                        for i in 0..j {
                            ohx[i] = _mm256_andnot_ps(ux, ohx[i]);
                            ohr[i] = _mm256_andnot_ps(ur, ohr[i]);
                        }
                        ohx[j] = ux;
                        ohr[j] = ur;
                    }
                    let cross = _mm256_max_ps(yx, yr);
                    let to_x = _mm256_sub_ps(cross, yr);
                    let to_r = _mm256_sub_ps(yx, cross);
                    // Last to first: a repeated element (edge window) ends with the real one's value.
                    for j in (0..4).rev() {
                        let nx = _mm256_and_ps(ohx[j], to_x);
                        let num = _mm256_blendv_ps(nx, _mm256_add_ps(nx, to_r), ohr[j]);
                        let da = _mm256_sub_ps(ax[j], ar[j]);
                        let small_da =
                            _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_and_ps(da, abs_mask), pool_eps);
                        let coef = _mm256_blendv_ps(_mm256_div_ps(num, da), zero, small_da);
                        let dz = _mm256_sub_ps(vx[j], vr[j]);
                        let small_dz =
                            _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_and_ps(dz, abs_mask), lin_eps);
                        let grad = _mm256_and_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(vx[j], zero), one);
                        let m = _mm256_blendv_ps(_mm256_div_ps(da, dz), grad, small_dz);
                        st(kp.add(idx[j]), _mm256_mul_ps(coef, m));
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values on a coarse grid (ties and zeros are common), plus near-equal pairs around
    /// the 1e-6 / 1e-7 thresholds: every branch of the scalar rule gets hit.
    fn maps(n: usize, seed: u64) -> (Vec<V8>, Vec<V8>) {
        let mut s = seed;
        let mut next = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 33) as u32
        };
        let mut zx = vec![Z8; n];
        let mut zr = vec![Z8; n];
        for i in 0..n {
            for c in 0..CNN_FEATURES {
                let q = |u: u32| (u % 9) as f32 * 0.25 - 1.0;
                zx[i][c] = q(next());
                zr[i][c] = match next() % 4 {
                    0 => zx[i][c],
                    1 => zx[i][c] + 5e-7 * ((next() % 3) as f32 - 1.0),
                    _ => q(next()),
                };
            }
        }
        (zx, zr)
    }

    /// Uniform values in -1..1 from a fixed seed.
    fn uniform(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 40) as f32 / (1u64 << 23) as f32 * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn winograd_conv_equals_the_direct_conv() {
        // The layers' sizes, odd widths and heights, single rows and columns.
        for (h, w) in [(40, 50), (20, 25), (5, 7), (7, 4), (1, 1), (3, 2), (2, 11)] {
            for seed in 0..4u64 {
                let n = (h + 2) * (w + 2);
                let inp: Vec<V8> = uniform(n * CNN_FEATURES, seed)
                    .chunks_exact(CNN_FEATURES)
                    .map(|c| c.try_into().unwrap())
                    .collect();
                let wv = uniform(9 * CNN_FEATURES * CNN_FEATURES, seed + 100);
                let mut wt = [[Z8; CNN_FEATURES]; 9];
                for (i, v) in wv.iter().enumerate() {
                    wt[i / 64][(i / 8) % 8][i % 8] = *v * 0.3;
                }
                let bias: V8 = uniform(CNN_FEATURES, seed + 200).try_into().unwrap();
                let u = wino_weights(&wt);
                let mut direct = vec![[f32::NAN; CNN_FEATURES]; h * w];
                conv8::<Plain>(&inp, h, w, &wt, &bias, &mut direct);
                let mut runs = vec![];
                for k in [crate::Kernels::Portable, crate::Kernels::best()] {
                    // One element past the map: it must stay untouched.
                    let mut out = vec![[f32::NAN; CNN_FEATURES]; h * w + 1];
                    match k {
                        crate::Kernels::Portable => {
                            conv8_wino::<Plain>(&inp, h, w, &wt, &u, &bias, &mut out)
                        }
                        crate::Kernels::Fused => {
                            conv8_wino::<Fused>(&inp, h, w, &wt, &u, &bias, &mut out)
                        }
                    }
                    assert!(
                        out[h * w].iter().all(|v| v.is_nan()),
                        "{h}x{w}: wrote past the map"
                    );
                    runs.push(out);
                }
                let scale = direct.iter().flatten().fold(0.0f32, |m, v| m.max(v.abs()));
                for out in &runs {
                    for (i, (a, b)) in out.iter().zip(&direct).enumerate() {
                        for c in 0..CNN_FEATURES {
                            assert!(
                                (a[c] - b[c]).abs() <= 1e-5 * scale,
                                "{h}x{w} seed {seed} pixel {i} channel {c}: {} vs {}",
                                a[c],
                                b[c]
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn vector_pool_equals_the_generic_pool_bit_for_bit() {
        for (h, w) in [(80, 100), (40, 50), (20, 25), (5, 7), (1, 1), (3, 2)] {
            let (z, _) = maps(h * w, h as u64 * 7 + w as u64);
            let (oh, ow) = (h.div_ceil(2), w.div_ceil(2));
            // Into the interior of a padded map, as the forward pass writes it.
            let (ostride, ooff) = (ow + 2, ow + 3);
            let mut plain = vec![[f32::NAN; CNN_FEATURES]; (oh + 2) * ostride];
            let mut fused = plain.clone();
            pool_relu::<Plain>(&z, h, w, &mut plain, ostride, ooff);
            if crate::Kernels::best() == crate::Kernels::Fused {
                pool_relu::<Fused>(&z, h, w, &mut fused, ostride, ooff);
            } else {
                fused.clone_from(&plain);
            }
            for (i, (a, b)) in fused.iter().zip(&plain).enumerate() {
                assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits), "{h}x{w} cell {i}");
            }
        }
    }

    #[test]
    fn a_nan_in_a_pool_window_stays_nan_and_touches_no_other_cell() {
        let (h, w) = (5, 7);
        for (y, x, c) in [(0, 0, 0), (1, 3, 5), (4, 6, 7), (3, 2, 2)] {
            let (mut z, _) = maps(h * w, 11);
            z[y * w + x][c] = f32::NAN;
            // inf in the same window: a max alone would keep the inf (or a finite value).
            let yi = if y % 2 == 1 { y - 1 } else { y + 1 };
            if yi < h {
                z[yi * w + x][c] = f32::INFINITY;
            }
            let (oh, ow) = (h.div_ceil(2), w.div_ceil(2));
            for k in [crate::Kernels::Portable, crate::Kernels::best()] {
                let mut out = vec![Z8; oh * ow];
                match k {
                    crate::Kernels::Portable => pool_relu::<Plain>(&z, h, w, &mut out, ow, 0),
                    crate::Kernels::Fused => pool_relu::<Fused>(&z, h, w, &mut out, ow, 0),
                }
                for (i, cell) in out.iter().enumerate() {
                    for (ch, v) in cell.iter().enumerate() {
                        let hit = i == (y / 2) * ow + x / 2 && ch == c;
                        assert_eq!(
                            v.is_nan(),
                            hit,
                            "{k:?} NaN at ({y},{x},{c}): cell {i} ch {ch} = {v}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn vector_multipliers_equal_the_scalar_rule_bit_for_bit() {
        for (h, w) in [(80, 100), (40, 50), (20, 25), (5, 7), (1, 1), (3, 2)] {
            for seed in 0..20 {
                let (zx, zr) = maps(h * w, seed * 31 + h as u64);
                let mut kv = vec![[f32::NAN; CNN_FEATURES]; h * w];
                let mut ks = vec![[f32::NAN; CNN_FEATURES]; h * w];
                pool_relu_multipliers_scalar(&zx, &zr, h, w, &mut ks);
                pool_relu_multipliers::<Plain>(&zx, &zr, h, w, &mut kv);
                let mut kf = kv.clone();
                if crate::Kernels::best() == crate::Kernels::Fused {
                    pool_relu_multipliers::<Fused>(&zx, &zr, h, w, &mut kf);
                }
                for i in 0..h * w {
                    assert_eq!(
                        kf[i].map(f32::to_bits),
                        kv[i].map(f32::to_bits),
                        "fused {h}x{w} seed {seed} element {i}"
                    );
                    for c in 0..CNN_FEATURES {
                        assert_eq!(
                            kv[i][c].to_bits(),
                            ks[i][c].to_bits(),
                            "{h}x{w} seed {seed} element {i} channel {c}: {} vs {}",
                            kv[i][c],
                            ks[i][c]
                        );
                    }
                }
            }
        }
    }
}
