//! The shipped policies are learned networks, not wired controllers: nearly every conv and
//! linear weight is non-zero, no layer is an identity or a copy of another, the depth gain
//! is the one fixed signed-halves rule, and the provenance names the trainer, its command,
//! seeds and commit (`-dirty` when the tree had uncommitted changes; `models/EVAL.md`
//! says which).

use std::collections::HashMap;
use std::path::PathBuf;

use prost::Message;
use xnav_policy::onnx_build::float_values;
use xnav_policy::onnx_pb::ModelProto;

fn models() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models")
}

fn weights(file: &str) -> (HashMap<String, Vec<f32>>, String) {
    let bytes = std::fs::read(models().join(file)).unwrap();
    let m = ModelProto::decode(&bytes[..]).unwrap();
    let g = m.graph.unwrap();
    let w = g
        .initializer
        .iter()
        .map(|t| (t.name.clone(), float_values(t)))
        .collect();
    let meta = m
        .metadata_props
        .iter()
        .find(|p| p.key == "xnav")
        .map(|p| p.value.clone())
        .unwrap_or_default();
    (w, meta)
}

#[test]
fn the_shipped_policies_are_learned_networks() {
    for file in ["xnav-trees.onnx", "xnav-actor.onnx"] {
        let (w, meta) = weights(file);
        let names: Vec<String> = [
            "cnn.block1.conv",
            "cnn.block2.conv",
            "cnn.block3.conv",
            "head.fc1",
            "head.fc2",
            "head.fc3",
        ]
        .iter()
        .map(|s| format!("{s}.weight"))
        .collect();
        let (mut nz, mut all) = (0usize, 0usize);
        for n in &names {
            let v = w.get(n).unwrap_or_else(|| panic!("{file}: no {n}"));
            nz += v.iter().filter(|x| **x != 0.0).count();
            all += v.len();
        }
        assert!(
            nz as f64 >= 0.9 * all as f64,
            "{file}: {nz} of {all} weights non-zero"
        );
        // no conv 8 -> 8 is (close to) a per-channel identity: most of its mass would sit on
        // the centre tap of its own channel
        for n in &names[1..3] {
            let v = &w[n];
            let total: f32 = v.iter().map(|x| x.abs()).sum();
            let diag: f32 = (0..8).map(|c| v[((c * 8 + c) * 3 + 1) * 3 + 1].abs()).sum();
            assert!(
                diag < 0.5 * total,
                "{file}: {n} is an identity ({diag} of {total} on the diagonal centre)"
            );
        }
        for (i, a) in names.iter().enumerate() {
            for b in &names[i + 1..] {
                if w[a].len() == w[b].len() {
                    let d = w[a]
                        .iter()
                        .zip(&w[b])
                        .map(|(x, y)| (x - y).abs())
                        .fold(0.0f32, f32::max);
                    assert!(d > 1e-4, "{file}: {a} is a copy of {b}");
                }
            }
        }
        let gain = &w["depth_gain"];
        assert_eq!(gain.len(), 8000);
        for (i, g) in gain.iter().enumerate() {
            let want = if i % 100 < 50 { -1.0 } else { 1.0 };
            assert_eq!(*g, want, "{file}: depth gain at {i}");
        }
        let meta: serde_json::Value = serde_json::from_str(&meta).unwrap();
        let p = &meta["provenance"];
        for k in [
            "trainer",
            "command",
            "commit",
            "seed",
            "train_seeds",
            "validation_seeds",
        ] {
            assert!(!p[k].is_null(), "{file}: provenance lacks {k}: {p}");
        }
        assert!(
            p["trainer"].as_str().unwrap().starts_with("xnav-train"),
            "{file}: {p}"
        );
        let commit = p["commit"].as_str().unwrap().trim_end_matches("-dirty");
        assert!(
            commit.len() == 40 && commit.chars().all(|c| c.is_ascii_hexdigit()),
            "{file}: commit {commit}"
        );
    }
}
