//! Hand-written AVX2+FMA forms of the kernels (the `Fused` instantiation on x86-64). Same
//! arithmetic as the generic loops: the multipliers and pools bit for bit, the transposed
//! conv up to the order of its final 8-lane sum; the Winograd conv equals the direct one
//! up to f32 rounding.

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
unsafe fn wino_tile(q: *const V8, stride: usize, u: &super::WinoWeights, b: __m256) -> [__m256; 4] {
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
pub(super) unsafe fn pool_relu_multipliers(zx: &[V8], zr: &[V8], h: usize, w: usize, k: &mut [V8]) {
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
