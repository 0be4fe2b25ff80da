//! Golden vectors from the real `shap` library (`shap.DeepExplainer` on the PyTorch actor,
//! float64), made by `models/tools/make_golden.py`: our head- and pixel-level DeepSHAP must
//! agree to 1e-5 relative (max |ours - shap| / max |shap|), for both exporters' files.

use std::path::{Path, PathBuf};

use serde_json::Value;
use xnav_policy::{
    Explanation, Kernels, PixelExplanation, Policy, DEPTH_LEN, HEAD_INPUTS, MAX_ACTIONS as ACTIONS,
    STATE_LEN,
};

const TOL: f64 = 1e-5;
/// Exact head Shapley (float32 coalition values) against the Python float64 reference.
const EXACT_TOL: f64 = 2e-5;

fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models")
}

fn data(v: &Value) -> Vec<f64> {
    v["data"]
        .as_array()
        .expect("tensor data")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

fn plain(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// max |a - b| / max |b| (or max |a| when b is all zero, which must then be ~0).
fn rel(ours: &[f64], want: &[f64]) -> f64 {
    assert_eq!(ours.len(), want.len());
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let diff = ours
        .iter()
        .zip(want)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    if scale == 0.0 {
        diff / 1e-3
    } else {
        diff / scale
    }
}

fn golden(model: &str, golden_file: &str, kernels: Kernels) {
    golden_tol(model, golden_file, kernels, TOL)
}

/// `depth_tol`: the pixel-level bound. shap itself moves by up to 3.7e-6 (3-action test
/// model) and 8.2e-6 (2-action one) relative between float32 and float64 weights, and a
/// float32 engine sits about that far from the float64 golden numbers.
fn golden_tol(model: &str, golden_file: &str, kernels: Kernels, depth_tol: f64) {
    let path = models().join("golden").join(golden_file);
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&path).expect("golden file"))
        .expect("golden json");
    let mut p = Policy::load(&models().join(model)).expect("model");
    p.set_kernels(kernels);
    let rd = data(&doc["reference"]["depth"]);
    let rs = data(&doc["reference"]["state"]);
    let mut depth = Box::new([0.0f32; DEPTH_LEN]);
    let mut state = [0.0f32; STATE_LEN];
    for (d, v) in depth.iter_mut().zip(&rd) {
        *d = *v as f32;
    }
    for (d, v) in state.iter_mut().zip(&rs) {
        *d = *v as f32;
    }
    // The golden reference is the model's own.
    assert_eq!(p.reference().0.as_slice(), depth.as_slice());
    p.set_reference(&depth, &state);
    let mut e = Explanation::new();
    let mut px = PixelExplanation::new();
    let n = p.action_set().len();
    assert_eq!(
        plain(&doc["reference_action"]).len(),
        n,
        "golden action count"
    );
    let mut exact = p.exact_head_shapley();
    let mut phi = [[0.0f32; HEAD_INPUTS]; ACTIONS];
    let href = p.reference_head_features();
    let cases = doc["cases"].as_array().expect("cases");
    assert!(cases.len() >= 4);
    let mut worst = [0.0f64; 4];
    for c in cases {
        let name = c["name"].as_str().unwrap_or("?");
        for (d, v) in depth.iter_mut().zip(&data(&c["depth"])) {
            *d = *v as f32;
        }
        for (d, v) in state.iter_mut().zip(&data(&c["state"])) {
            *d = *v as f32;
        }
        p.explain(&depth, &state, &mut e);
        p.explain_pixels(&depth, &state, &mut px);
        let action = plain(&c["action"]);
        assert_eq!(action.len(), n);
        for (a, want) in action.iter().enumerate() {
            assert!(
                (e.action[a] as f64 - want).abs() < 1e-5,
                "{name}: action {a}"
            );
        }
        let hf = plain(&c["head_features"]);
        for (i, want) in hf.iter().enumerate().take(HEAD_INPUTS) {
            assert!(
                (e.head_features[i] as f64 - want).abs() < 1e-5,
                "{name}: head feature {i}"
            );
        }
        // Dead rows (past the model's action count) are zero and not in the golden file.
        for a in n..ACTIONS {
            assert!(e.head_shap[a].iter().all(|v| *v == 0.0) && e.action[a] == 0.0);
            assert!(px.depth_shap[a].iter().all(|v| *v == 0.0));
        }
        let live = |rows: &[f32], width: usize| -> Vec<f64> {
            rows[..n * width].iter().map(|v| *v as f64).collect()
        };
        let head = live(e.head_shap.as_flattened(), HEAD_INPUTS);
        let dep = live(px.depth_shap.as_flattened(), DEPTH_LEN);
        let st = live(px.state_shap.as_flattened(), STATE_LEN);
        exact.explain(&e.head_features, &href, &mut phi);
        let ex = live(phi.as_flattened(), HEAD_INPUTS);
        let errs = [
            rel(&head, &data(&c["head_shap"])),
            rel(&dep, &data(&c["depth_shap"])),
            rel(&st, &data(&c["state_shap"])),
            rel(&ex, &data(&c["head_shapley_exact"])),
        ];
        for (w, v) in worst.iter_mut().zip(errs) {
            *w = w.max(v);
        }
        eprintln!(
            "{model} {kernels:?} {name}: head {:.2e} depth {:.2e} state {:.2e} exact {:.2e}",
            errs[0], errs[1], errs[2], errs[3]
        );
        // Exact Shapley runs in float32 over 16 384 coalitions: a looser bound than the
        // single-pass rules, still far below DeepSHAP's distance from it (tens of %).
        assert!(
            errs[3] <= EXACT_TOL,
            "{model} {name}: exact head Shapley off by {:e} relative",
            errs[3]
        );
        assert!(
            errs[0] <= TOL,
            "{model} {name}: head_shap off by {:e} relative",
            errs[0]
        );
        assert!(
            errs[1] <= depth_tol,
            "{model} {name}: depth_shap off by {:e} relative",
            errs[1]
        );
        assert!(
            errs[2] <= TOL,
            "{model} {name}: state_shap off by {:e} relative",
            errs[2]
        );
    }
    eprintln!(
        "{model} {kernels:?} worst: head {:.2e} depth {:.2e} state {:.2e} exact {:.2e}",
        worst[0], worst[1], worst[2], worst[3]
    );
}

#[test]
fn legacy_export_matches_shap_portable_kernels() {
    golden("test-actor.onnx", "test-actor.json", Kernels::Portable);
}

#[test]
fn legacy_export_matches_shap_best_kernels() {
    golden("test-actor.onnx", "test-actor.json", Kernels::best());
}

#[test]
fn dynamo_export_matches_shap() {
    golden("test-actor-dynamo.onnx", "test-actor.json", Kernels::best());
}

#[test]
fn two_action_legacy_export_matches_shap_both_kernels() {
    golden_tol(
        "test-actor-2a.onnx",
        "test-actor-2a.json",
        Kernels::Portable,
        2.5e-5,
    );
    golden_tol(
        "test-actor-2a.onnx",
        "test-actor-2a.json",
        Kernels::best(),
        2.5e-5,
    );
}

#[test]
fn two_action_dynamo_export_matches_shap() {
    golden_tol(
        "test-actor-2a-dynamo.onnx",
        "test-actor-2a.json",
        Kernels::best(),
        2.5e-5,
    );
}

#[test]
fn a_depth_gain_in_front_of_conv1_matches_shap_both_kernels_and_exporters() {
    for kernels in [Kernels::Portable, Kernels::best()] {
        golden_tol(
            "test-actor-2a-gain.onnx",
            "test-actor-2a-gain.json",
            kernels,
            2.5e-5,
        );
    }
    golden_tol(
        "test-actor-2a-gain-dynamo.onnx",
        "test-actor-2a-gain.json",
        Kernels::best(),
        2.5e-5,
    );
}
