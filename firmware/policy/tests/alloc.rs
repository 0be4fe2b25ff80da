//! Zero heap churn, proven: a counting global allocator around ≥10 000 explained ticks
//! (forward + head DeepSHAP + SHAP-CAM + text) and around pixel-level DeepSHAP.

mod common;

use common::*;
use xnav_policy::{Explanation, PixelExplanation, Policy};

// Per-thread counts: libtest's main thread allocates its "has been running for over 60
// seconds" line when the test is slow (under qemu it is), none of it the engine's.
#[global_allocator]
static GLOBAL: xnav_testkit::CountingAlloc = xnav_testkit::CountingAlloc;

/// Count allocations made by `f` on this thread (the engine runs on the caller's thread and
/// starts none; both scenarios are in one test function).
fn count(f: impl FnOnce()) -> (usize, usize) {
    let ((), a) = xnav_testkit::count(f);
    (a.count as usize, a.bytes as usize)
}

type Inputs = Vec<(Box<xnav_policy::DepthImage>, xnav_policy::StateVec)>;

/// A few different inputs, alternated so every tick runs the whole forward pass, each
/// explained once (head and pixel level) as the warm-up.
fn warmed_inputs(
    p: &mut Policy,
    e: &mut Explanation,
    px: &mut PixelExplanation,
    seed: u64,
) -> Inputs {
    let mut r = rng(seed);
    let inputs: Inputs = (0..4)
        .map(|_| (scene(&mut r), random_state(&mut r)))
        .collect();
    for (d, s) in &inputs {
        p.explain(d, s, e);
        p.explain_pixels(d, s, px);
    }
    inputs
}

#[test]
fn explained_ticks_and_pixel_deepshap_allocate_nothing() {
    let f = fixture(31);
    let mut p = Policy::load(&f.legacy).unwrap();
    let mut e = Explanation::new();
    let mut px = PixelExplanation::new();
    let inputs = warmed_inputs(&mut p, &mut e, &mut px, 1);
    let ticks = 10_000;
    let mut texts = 0usize;
    let (n, bytes) = count(|| {
        for i in 0..ticks {
            let (d, s) = &inputs[i % inputs.len()];
            p.explain(d, s, &mut e);
            texts += e.text.len();
        }
    });
    assert!(texts > 0);
    assert_eq!(
        (n, bytes),
        (0, 0),
        "{ticks} explained ticks: {n} allocations, {bytes} bytes"
    );
    let (n, bytes) = count(|| {
        for i in 0..200 {
            let (d, s) = &inputs[i % inputs.len()];
            p.explain_pixels(d, s, &mut px);
        }
    });
    assert_eq!(
        (n, bytes),
        (0, 0),
        "pixel-level: {n} allocations, {bytes} bytes"
    );
    let (n, _) = count(|| {
        let (d, s) = &inputs[0];
        p.set_reference(d, s);
        p.forward(d, s);
    });
    assert_eq!(n, 0, "set_reference + forward allocated");
    // Exact head Shapley: tables allocated when it is built, never when it runs.
    let mut exact = p.exact_head_shapley();
    let href = p.reference_head_features();
    let mut phi = [[0.0f32; xnav_policy::HEAD_INPUTS]; xnav_policy::MAX_ACTIONS];
    let heads: Vec<_> = inputs
        .iter()
        .map(|(d, s)| {
            p.explain(d, s, &mut e);
            e.head_features
        })
        .collect();
    let (n, bytes) = count(|| {
        for i in 0..20 {
            exact.explain(&heads[i % heads.len()], &href, &mut phi);
        }
    });
    assert_eq!((n, bytes), (0, 0), "exact head Shapley: {n} allocations");
    assert!(phi[0].iter().any(|v| *v != 0.0));
    // The counter works: an allocation is seen.
    let (n, _) = count(|| drop(std::hint::black_box(vec![1u8; 16])));
    assert!(n >= 1);
}

#[test]
fn the_depth_gain_path_allocates_nothing() {
    // The shipped trees model has a depth gain in front of conv 1.
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/xnav-trees.onnx");
    let mut p = Policy::load(&path).unwrap();
    assert!(p.depth_gain().is_some());
    let mut e = Explanation::new();
    let mut px = PixelExplanation::new();
    let inputs = warmed_inputs(&mut p, &mut e, &mut px, 2);
    let (n, bytes) = count(|| {
        for i in 0..10_000 {
            let (d, s) = &inputs[i % inputs.len()];
            p.explain(d, s, &mut e);
            if i % 50 == 0 {
                p.explain_pixels(d, s, &mut px);
            }
        }
    });
    assert_eq!((n, bytes), (0, 0), "{n} allocations, {bytes} bytes");
}
