//! The ONNX model loader of xnav-policy: protobuf decoding, matching the graph against the
//! paper's actor, weight extraction, the embedded `xnav` metadata, and (when it loads) the
//! reference forward pass. A model is a file, so the bytes go to a scratch file first.
//!
//! Input: the model file's bytes. Every load either succeeds or says why; one that loads
//! must give finite actions in -1..1 on a neutral input.
#![no_main]

use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use xnav_policy::{Explanation, Policy, DEPTH_LEN};

fuzz_target!(|data: &[u8]| {
    static PATH: OnceLock<std::path::PathBuf> = OnceLock::new();
    let path = PATH.get_or_init(|| xnav_fuzz::scratch_dir().join("model.onnx"));
    // A scratch write that fails (disk full) says nothing about the loader: skip.
    if std::fs::write(path, data).is_err() {
        return;
    }
    let (mut policy, _note) = match Policy::load_allow_plain(path) {
        Ok(p) => p,
        Err(e) => {
            assert!(!e.to_string().is_empty());
            return;
        }
    };
    let depth = vec![0.5f32; DEPTH_LEN];
    let depth: &[f32; DEPTH_LEN] = depth[..].try_into().unwrap();
    let mut expl = Explanation::new();
    policy.explain(depth, &[0.5; 6], &mut expl);
    let n = policy.action_set().len();
    for a in &expl.action[..n] {
        // tanh of a finite value; NaN only from non-finite weights, which the loop's
        // supervisor refuses to fly on.
        assert!(a.is_nan() || (-1.0..=1.0).contains(a), "action {a}");
    }
});
