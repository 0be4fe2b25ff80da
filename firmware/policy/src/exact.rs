//! Exact Shapley values of the head: all 2^14 coalitions of the 14 head inputs, an absent
//! input taking its reference value. The fidelity anchor beside single-pass DeepSHAP,
//! which only approximates them.
//!
//! Cost is dominated by the head's 64 -> 32 layer on 16 384 coalitions. The first layer of
//! a coalition is `lo[S & 127] + hi[S >> 7]`: two tables of partial sums over 7 inputs
//! each, built in f64 once per call, so no error drifts along the coalition order (a
//! Gray-code walk would accumulate 16 384 float32 updates). The 64 -> 32 layer runs two
//! coalitions at a time, dense (an inactive ReLU multiplies by 0). All buffers are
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
    /// Head output (tanh) of every coalition, `[coalition][action]`.
    values: Vec<[f32; MAX_ACTIONS]>,
    /// Shapley weight `|S|! (n-1-|S|)! / n!` by coalition size.
    weight: [f64; N],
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
        let weight = std::array::from_fn(|s| fact(s) * fact(N - 1 - s) / fact(N));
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
            values: vec![[0.0; MAX_ACTIONS]; COALITIONS],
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
        // phi_i = sum over S without i of w(|S|) (v(S+i) - v(S)): a null input gets exactly 0.
        let mut phi = [[0.0f64; N]; MAX_ACTIONS];
        for s in 0..COALITIONS {
            let v = &self.values[s];
            let w = self.weight[(s as u32).count_ones() as usize % N];
            for i in 0..N {
                if s & (1 << i) != 0 {
                    continue;
                }
                let with = &self.values[s | (1 << i)];
                for a in 0..n_act {
                    phi[a][i] += w * (with[a] as f64 - v[a] as f64);
                }
            }
        }
        for (a, row) in out.iter_mut().enumerate() {
            for (i, o) in row.iter_mut().enumerate() {
                *o = if a < n_act { phi[a][i] as f32 } else { 0.0 };
            }
        }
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
    }

    #[cfg(target_arch = "x86_64")]
    fn values_fused(&mut self) {
        // SAFETY: `fused` is set only when `Kernels::best` detected AVX2 and FMA.
        unsafe { self.values_avx2() }
    }

    /// [`Self::values_impl`] with the 64 -> 32 layer in AVX2 registers: two coalitions,
    /// 4 x 8 outputs each, every weight row loaded once for both (LLVM did not keep the
    /// generic loop's accumulators in registers). Same sums in the same order as the
    /// generic `Fused` loop, so the same results.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn values_avx2(&mut self) {
        use std::arch::x86_64::*;
        let n_act = self.set.len();
        let b2 = self.fc2_b.as_ptr();
        for s in (0..COALITIONS).step_by(2) {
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
                for j in 0..HIDDEN1 {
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
                let mut acc = [[0.0f32; HIDDEN2]; 2];
                for q in 0..4 {
                    _mm256_storeu_ps(acc[0].as_mut_ptr().add(8 * q), a0[q]);
                    _mm256_storeu_ps(acc[1].as_mut_ptr().add(8 * q), a1[q]);
                }
                self.values[s] = self.head_out::<kernels::Fused>(&acc[0], n_act);
                self.values[s + 1] = self.head_out::<kernels::Fused>(&acc[1], n_act);
            }
        }
    }

    #[cfg(not(target_arch = "x86_64"))]
    fn values_fused(&mut self) {
        self.values_impl::<kernels::Fused>()
    }

    /// The last layer and tanh for one coalition's 32 second-layer pre-activations.
    #[inline(always)]
    fn head_out<M: Madd>(&self, acc: &[f32; HIDDEN2], n_act: usize) -> [f32; MAX_ACTIONS] {
        let mut v = [0.0f32; MAX_ACTIONS];
        for a in 0..n_act {
            let mut o = self.fc3_b[a];
            for k in 0..HIDDEN2 {
                o = M::madd(self.fc3_w[a][k], acc[k].max(0.0), o);
            }
            v[a] = o.tanh();
        }
        v
    }

    /// The head's output for every coalition, two at a time (coalitions `2m` and `2m+1`
    /// share the upper half table): eight independent 8-lane accumulators per hidden unit.
    #[inline(always)]
    fn values_impl<M: Madd>(&mut self) {
        let n_act = self.set.len();
        for s in (0..COALITIONS).step_by(2) {
            let lo0 = &self.lo[s & (HALF_SETS - 1)];
            let lo1 = &self.lo[(s + 1) & (HALF_SETS - 1)];
            let hi = &self.hi[s >> HALF];
            let mut acc0 = self.fc2_b;
            let mut acc1 = self.fc2_b;
            for j in 0..HIDDEN1 {
                let h0 = (lo0[j] + hi[j]).max(0.0);
                let h1 = (lo1[j] + hi[j]).max(0.0);
                let w = &self.fc2_t[j];
                for k in 0..HIDDEN2 {
                    acc0[k] = M::madd(h0, w[k], acc0[k]);
                    acc1[k] = M::madd(h1, w[k], acc1[k]);
                }
            }
            self.values[s] = self.head_out::<M>(&acc0, n_act);
            self.values[s + 1] = self.head_out::<M>(&acc1, n_act);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
