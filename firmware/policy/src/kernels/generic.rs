//! The kernels' portable loops, generic over [`Madd`]: the `Plain` instantiation on every
//! target, and `Fused` wherever no hand-written form exists (aarch64 keeps these loops,
//! compiled with NEON and its FMA).

use super::{Madd, CNN_FEATURES, MAXPOOL_EPS, NONLINEAR_EPS, V8, Z8};

/// The portable loops of [`super::conv1`] (its sizes asserted there).
#[inline(always)]
pub(super) fn conv1<M: Madd>(
    inp: &[f32],
    h: usize,
    w: usize,
    wt: &[V8; 9],
    bias: &V8,
    out: &mut [V8],
) {
    let wp = w + 2;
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

/// The portable loops of [`super::conv8`] (its sizes asserted there).
#[inline(always)]
pub(super) fn conv8<M: Madd>(
    inp: &[V8],
    h: usize,
    w: usize,
    wt: &[[V8; CNN_FEATURES]; 9],
    bias: &V8,
    out: &mut [V8],
) {
    let wp = w + 2;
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

/// The portable loops of [`super::conv1_t`] (its sizes asserted there).
#[inline(always)]
pub(super) fn conv1_t<M: Madd>(g: &[V8], h: usize, w: usize, wt: &[V8; 9], out: &mut [f32]) {
    let wp = w + 2;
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

/// The portable loops of [`super::pool_relu`] (its sizes asserted there).
#[inline(always)]
pub(super) fn pool_relu<M: Madd>(
    z: &[V8],
    h: usize,
    w: usize,
    out: &mut [V8],
    ostride: usize,
    ooff: usize,
) {
    let oh = h.div_ceil(2);
    let ow = w.div_ceil(2);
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
pub(super) fn relu(v: f32) -> f32 {
    if v > 0.0 {
        v
    } else {
        0.0
    }
}

/// The portable loops of [`super::pool_relu_multipliers`] (its sizes asserted there).
#[inline(always)]
pub(super) fn pool_relu_multipliers<M: Madd>(
    zx: &[V8],
    zr: &[V8],
    h: usize,
    w: usize,
    k: &mut [V8],
) {
    let oh = h.div_ceil(2);
    let ow = w.div_ceil(2);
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

/// The portable loops of [`super::unpool_scale`] (its sizes asserted there).
#[inline(always)]
pub(super) fn unpool_scale<M: Madd>(g: &[V8], k: &[V8], h: usize, w: usize, out: &mut [V8]) {
    let ow = w.div_ceil(2);
    let wp = w + 2;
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
