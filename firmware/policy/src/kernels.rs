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

/// Transposed conv 1 <- 8 (the input gradient of conv1): `out[p] = sum_tap,c g[p+tap][c] * wt[tap][c]`
/// on a zero-padded `(h+2) x (w+2)` gradient map; `wt` is the flipped kernel.
#[inline(always)]
pub(crate) fn conv1_t<M: Madd>(g: &[V8], h: usize, w: usize, wt: &[V8; 9], out: &mut [f32]) {
    let wp = w + 2;
    assert!(g.len() >= (h + 2) * wp && out.len() >= h * w);
    for y in 0..h {
        let rows = [
            &g[y * wp..(y + 1) * wp],
            &g[(y + 1) * wp..(y + 2) * wp],
            &g[(y + 2) * wp..(y + 3) * wp],
        ];
        let orow = &mut out[y * w..(y + 1) * w];
        for (x, o) in orow.iter_mut().enumerate() {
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
            let s = (acc[0] + acc[4]) + (acc[1] + acc[5]) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
            *o = s;
        }
    }
}

/// Max-pool 2x2 stride 2 (ceil mode) of `relu(z)`: `max(0, max z)` is the same value.
/// `z` is `h x w`; the result goes to `out` at row stride `ostride`, offset `ooff`
/// (to write into the interior of a padded map).
#[inline(always)]
pub(crate) fn pool_relu(z: &[V8], h: usize, w: usize, out: &mut [V8], ostride: usize, ooff: usize) {
    let oh = h.div_ceil(2);
    let ow = w.div_ceil(2);
    assert!(z.len() >= h * w && out.len() >= ooff + (oh - 1) * ostride + ow);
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
                m[k] = a[k].max(b[k]).max(c[k].max(d[k])).max(0.0);
            }
            *o = m;
        }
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
pub(crate) fn pool_relu_multipliers(zx: &[V8], zr: &[V8], h: usize, w: usize, k: &mut [V8]) {
    let oh = h.div_ceil(2);
    let ow = w.div_ceil(2);
    assert!(zx.len() >= h * w && zr.len() >= h * w && k.len() >= h * w);
    for oy in 0..oh {
        let y0 = 2 * oy;
        let y1 = if y0 + 1 < h { y0 + 1 } else { y0 };
        for ox in 0..ow {
            let x0 = 2 * ox;
            let x1 = if x0 + 1 < w { x0 + 1 } else { x0 };
            // Row-major window order, as PyTorch's argmax sees it.
            let idx = [y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1];
            let kw = window_multipliers(&idx.map(|i| zx[i]), &idx.map(|i| zr[i]));
            // Last to first: a repeated element (edge window) is overwritten by the real one.
            for j in (0..4).rev() {
                k[idx[j]] = kw[j];
            }
        }
    }
}

/// Lane-wise `if m { a } else { b }`.
#[inline(always)]
fn select(m: &[bool; CNN_FEATURES], a: &V8, b: &V8) -> V8 {
    std::array::from_fn(|c| if m[c] { a[c] } else { b[c] })
}

/// [`pool_relu_multipliers`] of one 2x2 window, all 8 channels at once.
#[inline(always)]
fn window_multipliers(zx: &[V8; 4], zr: &[V8; 4]) -> [V8; 4] {
    let ax = zx.map(|v| v.map(relu));
    let ar = zr.map(|v| v.map(relu));
    // First argmax as a one-hot mask per channel; window maxima.
    let mut ohx = [
        [true; CNN_FEATURES],
        [false; CNN_FEATURES],
        [false; CNN_FEATURES],
        [false; CNN_FEATURES],
    ];
    let mut ohr = ohx;
    let (mut yx, mut yr) = (ax[0], ar[0]);
    for j in 1..4 {
        let ux: [bool; CNN_FEATURES] = std::array::from_fn(|c| ax[j][c] > yx[c]);
        let ur: [bool; CNN_FEATURES] = std::array::from_fn(|c| ar[j][c] > yr[c]);
        yx = select(&ux, &ax[j], &yx);
        yr = select(&ur, &ar[j], &yr);
        for i in 0..j {
            ohx[i] = std::array::from_fn(|c| ohx[i][c] && !ux[c]);
            ohr[i] = std::array::from_fn(|c| ohr[i][c] && !ur[c]);
        }
        ohx[j] = ux;
        ohr[j] = ur;
    }
    let cross: V8 = std::array::from_fn(|c| yx[c].max(yr[c]));
    let to_x: V8 = std::array::from_fn(|c| cross[c] - yr[c]);
    let to_r: V8 = std::array::from_fn(|c| yx[c] - cross[c]);
    std::array::from_fn(|j| {
        std::array::from_fn(|c| {
            // As the scalar rule: the input's argmax gets `0 + to_x`, then the reference's
            // argmax `+ to_r` (both when they coincide).
            let nx = if ohx[j][c] { to_x[c] } else { 0.0 };
            let num = if ohr[j][c] { nx + to_r[c] } else { nx };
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
            coef * m
        })
    })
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
/// written into the interior of a zero-padded `(h+2) x (w+2)` map.
#[inline(always)]
pub(crate) fn unpool_scale(g: &[V8], k: &[V8], h: usize, w: usize, out: &mut [V8]) {
    let ow = w.div_ceil(2);
    let wp = w + 2;
    assert!(k.len() >= h * w && out.len() >= (h + 2) * wp && g.len() >= h.div_ceil(2) * ow);
    for y in 0..h {
        let grow = &g[(y / 2) * ow..(y / 2 + 1) * ow];
        let krow = &k[y * w..(y + 1) * w];
        let orow = &mut out[(y + 1) * wp + 1..(y + 1) * wp + 1 + w];
        for (x, (o, kv)) in orow.iter_mut().zip(krow).enumerate() {
            let gv = &grow[x / 2];
            for c in 0..CNN_FEATURES {
                o[c] = gv[c] * kv[c];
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

    #[test]
    fn vector_multipliers_equal_the_scalar_rule_bit_for_bit() {
        for (h, w) in [(80, 100), (40, 50), (20, 25), (5, 7), (1, 1), (3, 2)] {
            for seed in 0..20 {
                let (zx, zr) = maps(h * w, seed * 31 + h as u64);
                let mut kv = vec![[f32::NAN; CNN_FEATURES]; h * w];
                let mut ks = vec![[f32::NAN; CNN_FEATURES]; h * w];
                pool_relu_multipliers(&zx, &zr, h, w, &mut kv);
                pool_relu_multipliers_scalar(&zx, &zr, h, w, &mut ks);
                for i in 0..h * w {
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
