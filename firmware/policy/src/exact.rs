//! Exact Shapley values of the head: all 2^14 coalitions of the 14 head inputs, an absent
//! input taking its reference value. The fidelity anchor beside single-pass DeepSHAP,
//! which only approximates them.
//!
//! Cost is dominated by the head's 64 -> 32 layer on 16 384 coalitions. The first layer of
//! a coalition is `lo[S & 127] + hi[S >> 7]`: two tables of partial sums over 7 inputs
//! each, built in f64 once per call, so no error drifts along the coalition order (a
//! Gray-code walk would accumulate 16 384 float32 updates). The 64 -> 32 layer runs two
//! coalitions at a time over the units that can be on for the shared upper half (the
//! rest are ReLU 0 in all 128 coalitions of that half: skipped, same sums). The output
//! tanh runs branch-free in f64 over each action's row, and the Shapley sum over
//! contiguous runs in four f64 lanes. All buffers are
//! allocated in [`ExactHeadShapley::new`]; the explainer owns a copy of the head so it can
//! run on its own thread, beside the control loop.

// Index loops mirror the sums they compute and vectorise as written.
#![allow(clippy::needless_range_loop)]

use crate::kernels::{self, Madd};
use crate::model::ActionSet;
use crate::{HEAD_INPUTS, HIDDEN1, HIDDEN2, MAX_ACTIONS};

const N: usize = HEAD_INPUTS;
const COALITIONS: usize = 1 << N;
const HALF: usize = N / 2;
const HALF_SETS: usize = 1 << HALF;

/// Exact head Shapley values of one model: build with
/// [`Policy::exact_head_shapley`](crate::Policy::exact_head_shapley), run with
/// [`ExactHeadShapley::explain`].
pub struct ExactHeadShapley {
    set: ActionSet,
    fc1_w: Box<[[f32; N]; HIDDEN1]>,
    fc1_b: [f32; HIDDEN1],
    /// fc2 transposed, `[in][out]`: the inner loop runs over the 32 outputs.
    fc2_t: Box<[[f32; HIDDEN2]; HIDDEN1]>,
    fc2_b: [f32; HIDDEN2],
    fc3_w: [[f32; HIDDEN2]; MAX_ACTIONS],
    fc3_b: [f32; MAX_ACTIONS],
    fused: bool,
    /// First-layer partial sums over inputs 0..7 (bias and reference included), `[subset]`.
    lo: Vec<[f32; HIDDEN1]>,
    /// First-layer partial sums over inputs 7..14, `[subset]`.
    hi: Vec<[f32; HIDDEN1]>,
    /// `max` over subsets of `lo`, per unit: with `lo_max[j] + hi[n][j] <= 0` unit `j` is
    /// off (ReLU 0) in all 128 coalitions that share `hi[n]`, and is skipped there.
    lo_max: [f32; HIDDEN1],
    /// Head output (tanh) of every coalition, `[action][coalition]`: the Shapley sum runs
    /// down contiguous rows.
    values: Box<[[f32; COALITIONS]; MAX_ACTIONS]>,
    /// Shapley weight `|S|! (n-1-|S|)! / n!` of every coalition `S`.
    weight: Box<[f64; COALITIONS]>,
}

impl ExactHeadShapley {
    pub(crate) fn new(
        fc1_w: &[[f32; N]; HIDDEN1],
        fc1_b: &[f32; HIDDEN1],
        fc2_w: &[[f32; HIDDEN1]; HIDDEN2],
        fc2_b: &[f32; HIDDEN2],
        fc3_w: &[[f32; HIDDEN2]; MAX_ACTIONS],
        fc3_b: &[f32; MAX_ACTIONS],
        set: ActionSet,
    ) -> ExactHeadShapley {
        let mut fc2_t = Box::new([[0.0; HIDDEN2]; HIDDEN1]);
        for (k, row) in fc2_w.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                fc2_t[j][k] = *v;
            }
        }
        let fact = |n: usize| (1..=n).map(|v| v as f64).product::<f64>();
        let by_size: [f64; N] = std::array::from_fn(|s| fact(s) * fact(N - 1 - s) / fact(N));
        let mut weight = Box::new([0.0f64; COALITIONS]);
        for (s, w) in weight.iter_mut().enumerate() {
            *w = by_size[(s as u32).count_ones() as usize % N];
        }
        ExactHeadShapley {
            set,
            fc1_w: Box::new(*fc1_w),
            fc1_b: *fc1_b,
            fc2_t,
            fc2_b: *fc2_b,
            fc3_w: *fc3_w,
            fc3_b: *fc3_b,
            fused: crate::Kernels::best() == crate::Kernels::Fused,
            lo: vec![[0.0; HIDDEN1]; HALF_SETS],
            hi: vec![[0.0; HIDDEN1]; HALF_SETS],
            lo_max: [0.0; HIDDEN1],
            values: Box::new([[0.0; COALITIONS]; MAX_ACTIONS]),
            weight,
        }
    }

    /// The model's output layout: rows of `out` past its length are left 0.
    pub fn action_set(&self) -> ActionSet {
        self.set
    }

    /// Exact Shapley values of the head for input `x` against reference `r` (both the 14
    /// head inputs, [`crate::Explanation::head_features`] order), `out[action][input]`.
    /// Each row sums to `f(x) - f(r)` up to float32 rounding of the coalition values.
    /// No allocation.
    pub fn explain(
        &mut self,
        x: &[f32; HEAD_INPUTS],
        r: &[f32; HEAD_INPUTS],
        out: &mut [[f32; HEAD_INPUTS]; MAX_ACTIONS],
    ) {
        self.tables(x, r);
        if self.fused {
            self.values_fused();
        } else {
            self.values_impl::<kernels::Plain>();
        }
        let n_act = self.set.len();
        let mut phi = [[0.0f64; N]; MAX_ACTIONS];
        if self.fused {
            self.shapley_sum_fused(n_act, &mut phi);
        } else {
            shapley_sum(&self.values, &self.weight, n_act, &mut phi);
        }
        for (a, row) in out.iter_mut().enumerate() {
            for (i, o) in row.iter_mut().enumerate() {
                *o = if a < n_act { phi[a][i] as f32 } else { 0.0 };
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    fn shapley_sum_fused(&self, n_act: usize, phi: &mut [[f64; N]; MAX_ACTIONS]) {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2(
            values: &[[f32; COALITIONS]; MAX_ACTIONS],
            weight: &[f64; COALITIONS],
            n_act: usize,
            phi: &mut [[f64; N]; MAX_ACTIONS],
        ) {
            shapley_sum(values, weight, n_act, phi)
        }
        // SAFETY: `fused` is set only when `Kernels::best` detected AVX2 and FMA.
        unsafe { avx2(&self.values, &self.weight, n_act, phi) }
    }

    #[cfg(not(target_arch = "x86_64"))]
    fn shapley_sum_fused(&self, n_act: usize, phi: &mut [[f64; N]; MAX_ACTIONS]) {
        shapley_sum(&self.values, &self.weight, n_act, phi)
    }

    /// The two first-layer half tables for this `x`, `r` (f64 sums, stored f32).
    fn tables(&mut self, x: &[f32; N], r: &[f32; N]) {
        let mut base = [0.0f64; HIDDEN1];
        let mut delta = [[0.0f64; HIDDEN1]; N];
        for j in 0..HIDDEN1 {
            let mut s = self.fc1_b[j] as f64;
            for i in 0..N {
                let w = self.fc1_w[j][i] as f64;
                s += w * r[i] as f64;
                delta[i][j] = w * (x[i] as f64 - r[i] as f64);
            }
            base[j] = s;
        }
        for m in 0..HALF_SETS {
            for j in 0..HIDDEN1 {
                let mut lo = base[j];
                let mut hi = 0.0f64;
                for b in 0..HALF {
                    if m & (1 << b) != 0 {
                        lo += delta[b][j];
                        hi += delta[HALF + b][j];
                    }
                }
                self.lo[m][j] = lo as f32;
                self.hi[m][j] = hi as f32;
            }
        }
        for j in 0..HIDDEN1 {
            self.lo_max[j] = self
                .lo
                .iter()
                .map(|l| l[j])
                .fold(f32::NEG_INFINITY, f32::max);
        }
    }

    /// The units that can be on in the 128 coalitions sharing `hi[n]`, in order. Float
    /// addition is monotonic, so a unit left out has ReLU 0 in every one of them and the
    /// sums over the rest are the dense sums exactly.
    #[inline(always)]
    fn live_units(&self, n: usize, live: &mut [u8; HIDDEN1]) -> usize {
        let hi = &self.hi[n];
        let mut count = 0;
        for j in 0..HIDDEN1 {
            live[count] = j as u8;
            count += (self.lo_max[j] + hi[j] > 0.0) as usize;
        }
        count
    }

    #[cfg(target_arch = "x86_64")]
    fn values_fused(&mut self) {
        // SAFETY: `fused` is set only when `Kernels::best` detected AVX2 and FMA.
        unsafe { self.values_avx2() }
    }

    /// [`Self::values_impl`] with the 64 -> 32 layer in AVX2 registers: two coalitions,
    /// 4 x 8 outputs each, every weight row loaded once for both (LLVM did not keep the
    /// generic loop's accumulators in registers), and the last layer as four 8-wide FMAs
    /// and a horizontal sum per action. The 64 -> 32 sums are the generic `Fused` loop's in
    /// the same order; the last layer sums in another order (float32 rounding apart, the
    /// same values).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn values_avx2(&mut self) {
        use std::arch::x86_64::*;
        let n_act = self.set.len();
        let b2 = self.fc2_b.as_ptr();
        let mut live = [0u8; HIDDEN1];
        let mut n_live = 0;
        for s in (0..COALITIONS).step_by(2) {
            if s & (HALF_SETS - 1) == 0 {
                n_live = self.live_units(s >> HALF, &mut live);
            }
            let lo0 = &self.lo[s & (HALF_SETS - 1)];
            let lo1 = &self.lo[(s + 1) & (HALF_SETS - 1)];
            let hi = &self.hi[s >> HALF];
            // SAFETY: every pointer below points into a fixed-size array of 32 (or 64)
            // f32, read 8 at a time at offsets 0, 8, 16, 24 (unaligned loads/stores).
            unsafe {
                let mut a0 = [
                    _mm256_loadu_ps(b2),
                    _mm256_loadu_ps(b2.add(8)),
                    _mm256_loadu_ps(b2.add(16)),
                    _mm256_loadu_ps(b2.add(24)),
                ];
                let mut a1 = a0;
                for &j in &live[..n_live] {
                    let j = j as usize;
                    let h0 = (lo0[j] + hi[j]).max(0.0);
                    let h1 = (lo1[j] + hi[j]).max(0.0);
                    let (v0, v1) = (_mm256_set1_ps(h0), _mm256_set1_ps(h1));
                    let w = self.fc2_t[j].as_ptr();
                    for q in 0..4 {
                        let wq = _mm256_loadu_ps(w.add(8 * q));
                        a0[q] = _mm256_fmadd_ps(v0, wq, a0[q]);
                        a1[q] = _mm256_fmadd_ps(v1, wq, a1[q]);
                    }
                }
                // Last layer in registers: per action, 4 FMAs over the 32 ReLU'd units,
                // then one horizontal sum (not a 32-long dependent chain per action).
                let zero = _mm256_setzero_ps();
                let r0 = a0.map(|v| _mm256_max_ps(v, zero));
                let r1 = a1.map(|v| _mm256_max_ps(v, zero));
                for a in 0..n_act {
                    let w = self.fc3_w[a].as_ptr();
                    let wq = [
                        _mm256_loadu_ps(w),
                        _mm256_loadu_ps(w.add(8)),
                        _mm256_loadu_ps(w.add(16)),
                        _mm256_loadu_ps(w.add(24)),
                    ];
                    let dot = |r: &[__m256; 4]| {
                        let p = _mm256_fmadd_ps(r[1], wq[1], _mm256_mul_ps(r[0], wq[0]));
                        let q = _mm256_fmadd_ps(r[3], wq[3], _mm256_mul_ps(r[2], wq[2]));
                        let v = _mm256_add_ps(p, q);
                        let h =
                            _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
                        let h = _mm_add_ps(h, _mm_movehl_ps(h, h));
                        let h = _mm_add_ss(h, _mm_shuffle_ps::<0b01>(h, h));
                        _mm_cvtss_f32(h)
                    };
                    self.values[a][s] = dot(&r0) + self.fc3_b[a];
                    self.values[a][s + 1] = dot(&r1) + self.fc3_b[a];
                }
            }
        }
        for row in self.values.iter_mut().take(n_act) {
            tanh_row(row);
        }
    }

    #[cfg(not(target_arch = "x86_64"))]
    fn values_fused(&mut self) {
        self.values_impl::<kernels::Fused>()
    }

    /// The last layer for one coalition's 32 second-layer pre-activations, before tanh.
    #[inline(always)]
    fn head_out<M: Madd>(&mut self, acc: &[f32; HIDDEN2], n_act: usize, s: usize) {
        for a in 0..n_act {
            let mut o = self.fc3_b[a];
            for k in 0..HIDDEN2 {
                o = M::madd(self.fc3_w[a][k], acc[k].max(0.0), o);
            }
            self.values[a][s] = o;
        }
    }

    /// The head's output for every coalition, two at a time (coalitions `2m` and `2m+1`
    /// share the upper half table): eight independent 8-lane accumulators per hidden unit.
    #[inline(always)]
    fn values_impl<M: Madd>(&mut self) {
        let n_act = self.set.len();
        let mut live = [0u8; HIDDEN1];
        let mut n_live = 0;
        for s in (0..COALITIONS).step_by(2) {
            if s & (HALF_SETS - 1) == 0 {
                n_live = self.live_units(s >> HALF, &mut live);
            }
            let lo0 = &self.lo[s & (HALF_SETS - 1)];
            let lo1 = &self.lo[(s + 1) & (HALF_SETS - 1)];
            let hi = &self.hi[s >> HALF];
            let mut acc0 = self.fc2_b;
            let mut acc1 = self.fc2_b;
            for &j in &live[..n_live] {
                let j = j as usize;
                let h0 = (lo0[j] + hi[j]).max(0.0);
                let h1 = (lo1[j] + hi[j]).max(0.0);
                let w = &self.fc2_t[j];
                for k in 0..HIDDEN2 {
                    acc0[k] = M::madd(h0, w[k], acc0[k]);
                    acc1[k] = M::madd(h1, w[k], acc1[k]);
                }
            }
            self.head_out::<M>(&acc0, n_act, s);
            self.head_out::<M>(&acc1, n_act, s + 1);
        }
        for row in self.values.iter_mut().take(n_act) {
            tanh_row(row);
        }
    }
}

/// The head's output activation over one action's row of coalition values.
#[inline(always)]
fn tanh_row(row: &mut [f32; COALITIONS]) {
    for v in row.iter_mut() {
        *v = tanh_via_f64(*v);
    }
}

/// `tanh` of a float32, computed in f64 and rounded once: branch-free, so LLVM runs it
/// four coalitions at a time (libm's `tanhf` is a call per value and was a third of the
/// explainer's instructions). `(e - 1) / (e + 1)` with `e = exp(2x)` from a degree-10
/// polynomial on the reduced argument (truncation < 3e-13 relative), which is far below
/// float32's resolution; below `|x| < 1e-4` the series `x (1 - x^2/3)`. NaN stays NaN.
#[inline(always)]
fn tanh_via_f64(x: f32) -> f32 {
    // 1.5 * 2^52: adding it rounds to an integer held in the low mantissa bits.
    const ROUND: f64 = 6_755_399_441_055_744.0;
    const LN2_HI: f64 = 0.693_147_180_369_123_8;
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    let xd = x as f64;
    // exp(+-40) keeps e + 1 finite; tanh(20) rounds to 1 in float32.
    let y = (2.0 * xd).clamp(-40.0, 40.0);
    let t = y * std::f64::consts::LOG2_E + ROUND;
    let k = t - ROUND;
    let r = (y - k * LN2_HI) - k * LN2_LO;
    let mut p = 1.0 / 3_628_800.0;
    for c in [
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5_040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ] {
        p = p * r + c;
    }
    // 2^k from the integer in t's low bits (k + 1023 in the exponent field).
    let e = p * f64::from_bits(t.to_bits().wrapping_add(1023) << 52);
    let big = (e - 1.0) / (e + 1.0);
    let small = xd * (1.0 - xd * xd * (1.0 / 3.0));
    (if xd.abs() < 1e-4 { small } else { big }) as f32
}

/// `phi[a][i] = sum over S without i of w(|S|) (v(S+i) - v(S))`, in f64: a null input gets
/// exactly 0. For input `i`, the coalitions without it come in runs of `2^i` (then the
/// same run with it): four f64 lanes over each run (inputs 0 and 1 have shorter runs and
/// go one pair at a time). Plain mul + add, so every build sums in the same order.
#[inline(always)]
fn shapley_sum(
    values: &[[f32; COALITIONS]; MAX_ACTIONS],
    weight: &[f64; COALITIONS],
    n_act: usize,
    phi: &mut [[f64; N]; MAX_ACTIONS],
) {
    for a in 0..n_act {
        let v = &values[a];
        for i in 0..N {
            let bit = 1usize << i;
            let mut lanes = [0.0f64; 4];
            if bit >= 4 {
                for base in (0..COALITIONS).step_by(2 * bit) {
                    let (without, with) = (&v[base..base + bit], &v[base + bit..base + 2 * bit]);
                    let w = &weight[base..base + bit];
                    for ((o, n), w) in without
                        .chunks_exact(4)
                        .zip(with.chunks_exact(4))
                        .zip(w.chunks_exact(4))
                    {
                        for l in 0..4 {
                            lanes[l] += w[l] * (n[l] as f64 - o[l] as f64);
                        }
                    }
                }
            } else {
                for s in 0..COALITIONS {
                    if s & bit == 0 {
                        lanes[s & 3] += weight[s] * (v[s | bit] as f64 - v[s] as f64);
                    }
                }
            }
            phi[a][i] = (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The f64 route agrees with f64's own tanh to float32 rounding over the whole range,
    /// the series region, saturation, signed zero and NaN.
    #[test]
    fn tanh_via_f64_is_float32_accurate() {
        let mut worst = 0.0f64;
        let mut x = -30.0f32;
        while x < 30.0 {
            let want = (x as f64).tanh();
            let got = tanh_via_f64(x) as f64;
            // within one float32 rounding of the true value
            let ulp = (want.abs() as f32).max(f32::MIN_POSITIVE) as f64 * f32::EPSILON as f64;
            worst = worst.max((got - want).abs() / ulp);
            x += 0.000_731;
        }
        for x in [
            1e-3f32, 9.9e-5, 1e-4, 1e-7, 1e-30, -1e-5, 0.3, -0.7, 5.0, 9.0, 40.0, 1e30,
        ] {
            let want = (x as f64).tanh();
            let ulp = (want.abs() as f32).max(f32::MIN_POSITIVE) as f64 * f32::EPSILON as f64;
            worst = worst.max((tanh_via_f64(x) as f64 - want).abs() / ulp);
        }
        assert!(worst <= 0.5 + 1e-6, "worst error {worst} float32 ulps");
        assert_eq!(tanh_via_f64(0.0).to_bits(), 0.0f32.to_bits());
        assert!(tanh_via_f64(f32::NAN).is_nan());
        assert_eq!(tanh_via_f64(f32::INFINITY), 1.0);
        assert_eq!(tanh_via_f64(f32::NEG_INFINITY), -1.0);
    }

    /// A small head with a closed form: a single active path makes the head linear in
    /// the inputs up to tanh; exact Shapley of f = tanh(sum c_i x_i) must sum to
    /// f(x) - f(r) and treat symmetric inputs symmetrically.
    #[test]
    fn efficiency_and_symmetry_on_a_hand_made_head() {
        let mut fc1_w = [[0.0f32; N]; HIDDEN1];
        let mut fc1_b = [0.0f32; HIDDEN1];
        // Unit 0 = x0 + x1 (symmetric), unit 1 = relu(x2 - 0.5).
        fc1_w[0][0] = 1.0;
        fc1_w[0][1] = 1.0;
        fc1_w[1][2] = 1.0;
        fc1_b[1] = -0.5;
        let mut fc2_w = [[0.0f32; HIDDEN1]; HIDDEN2];
        fc2_w[0][0] = 0.5;
        fc2_w[0][1] = 0.7;
        let fc2_b = [0.0f32; HIDDEN2];
        let mut fc3_w = [[0.0f32; HIDDEN2]; MAX_ACTIONS];
        fc3_w[0][0] = 1.0;
        fc3_w[1][0] = -2.0;
        let fc3_b = [0.0f32; MAX_ACTIONS];
        for set in [ActionSet::Full, ActionSet::HeightHold] {
            let mut e = ExactHeadShapley::new(&fc1_w, &fc1_b, &fc2_w, &fc2_b, &fc3_w, &fc3_b, set);
            let mut x = [0.0f32; N];
            x[0] = 0.3;
            x[1] = 0.3;
            x[2] = 0.9;
            x[5] = 0.7; // feeds nothing: its value must be 0
            let r = [0.0f32; N];
            let mut out = [[9.0f32; N]; MAX_ACTIONS];
            e.explain(&x, &r, &mut out);
            let f = |x: &[f32; N], a: usize| {
                let u0 = (x[0] + x[1]).max(0.0);
                let u1 = (x[2] - 0.5).max(0.0);
                (fc3_w[a][0] * (0.5 * u0 + 0.7 * u1).max(0.0)).tanh()
            };
            for a in 0..set.len() {
                let sum: f32 = out[a].iter().sum();
                assert!((sum - (f(&x, a) - f(&r, a))).abs() < 1e-6, "{a}: {sum}");
                assert!((out[a][0] - out[a][1]).abs() < 1e-7);
                assert_eq!(out[a][5], 0.0);
                assert!(out[a][3..].iter().all(|v| *v == 0.0));
            }
            for row in out.iter().skip(set.len()) {
                assert!(row.iter().all(|v| *v == 0.0));
            }
        }
    }
}
