//! Criterion benches: forward, explained tick (forward + head DeepSHAP + SHAP-CAM + text),
//! pixel-level DeepSHAP (with its forward), and tract's forward of the same file.
//! `cargo bench -p xnav-policy` (model: `XNAV_BENCH_MODEL` or `models/test-actor.onnx`).

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion};
use xnav_policy::{tract_ref::TractActor, Explanation, PixelExplanation, Policy, DEPTH_W};

fn model() -> PathBuf {
    std::env::var_os("XNAV_BENCH_MODEL")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/test-actor.onnx")
        })
}

fn inputs(p: &Policy) -> [(Box<xnav_policy::DepthImage>, xnav_policy::StateVec); 2] {
    let mut d = Box::new([0.0f32; xnav_policy::DEPTH_LEN]);
    d.copy_from_slice(&p.meta().reference_depth);
    for y in 20..70 {
        for x in 55..75 {
            d[y * DEPTH_W + x] = d[y * DEPTH_W + x].max(0.7);
        }
    }
    let mut d2 = d.clone();
    d2[0] = 0.01;
    let s = [0.4, 0.55, 0.6, 0.5, 0.5, 0.5];
    [(d, s), (d2, s)]
}

fn benches(c: &mut Criterion) {
    let mut p = Policy::load(&model()).expect("model");
    let ins = inputs(&p);
    let mut e = Explanation::new();
    let mut px = PixelExplanation::new();
    let mut i = 0usize;
    c.bench_function("forward", |b| {
        b.iter(|| {
            i += 1;
            let (d, s) = &ins[i & 1];
            p.forward(d, s)
        })
    });
    c.bench_function("explained_tick", |b| {
        b.iter(|| {
            i += 1;
            let (d, s) = &ins[i & 1];
            p.explain(d, s, &mut e);
        })
    });
    c.bench_function("pixel_deepshap_with_forward", |b| {
        b.iter(|| {
            i += 1;
            let (d, s) = &ins[i & 1];
            p.explain_pixels(d, s, &mut px);
        })
    });
    let mut t = TractActor::load(&model()).expect("tract");
    c.bench_function("tract_forward", |b| {
        b.iter(|| {
            i += 1;
            let (d, s) = &ins[i & 1];
            t.run(d, s).expect("tract run")
        })
    });
}

criterion_group!(policy, benches);
criterion_main!(policy);
