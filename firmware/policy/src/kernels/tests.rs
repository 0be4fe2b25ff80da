//! The vector kernels against the generic loops and the scalar rule they were checked by.

use super::generic::relu;
use super::*;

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
