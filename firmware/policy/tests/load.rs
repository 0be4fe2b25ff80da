//! Model loading: both exporter shapes load; everything else is refused with a message
//! that names the problem.

mod common;

use common::*;
use prost::Message;
use xnav_policy::onnx_pb::ModelProto;
use xnav_policy::{ActionSet, Policy};

fn refused(path: &std::path::Path) -> String {
    match Policy::load(path) {
        Ok(_) => panic!("{} loaded but should be refused", path.display()),
        Err(e) => e.to_string(),
    }
}

fn with(m: &ModelProto, f: impl FnOnce(&mut ModelProto)) -> ModelProto {
    let mut m = m.clone();
    f(&mut m);
    m
}

/// Both policies give bit-identical actions on a random scene.
fn assert_same_forward(a: &mut Policy, b: &mut Policy, seed: u64) {
    let mut r = rng(seed);
    let d = scene(&mut r);
    let s = random_state(&mut r);
    assert_eq!(
        a.forward(&d, &s).map(f32::to_bits),
        b.forward(&d, &s).map(f32::to_bits)
    );
}

fn base() -> (tempfile::TempDir, ModelProto, Raw) {
    let dir = tempfile::tempdir().unwrap();
    let raw = random_weights(7);
    let m = actor_model(&raw, Style::Legacy, Some(&meta_json(&ground_depth())));
    (dir, m, raw)
}

#[test]
fn legacy_and_dynamo_shapes_load_and_agree_bit_for_bit() {
    let f = fixture(1);
    let mut a = Policy::load(&f.legacy).unwrap();
    let mut b = Policy::load(&f.dynamo).unwrap();
    let mut r = rng(2);
    for _ in 0..5 {
        let d = scene(&mut r);
        let s = random_state(&mut r);
        let (ya, yb) = (a.forward(&d, &s), b.forward(&d, &s));
        assert_eq!(ya.map(f32::to_bits), yb.map(f32::to_bits));
    }
    assert_eq!(a.meta().actions[2].name, "yaw_rate");
}

#[test]
fn the_shipped_models_load() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    for f in ["test-actor.onnx", "test-actor-dynamo.onnx"] {
        let p = Policy::load(&root.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert_eq!(p.meta().format, "xnav-actor/1");
    }
}

#[test]
fn a_missing_file_is_named() {
    let e = refused(std::path::Path::new("/nonexistent/model.onnx"));
    assert!(
        e.contains("/nonexistent/model.onnx") && e.contains("not found"),
        "{e}"
    );
}

#[test]
fn a_file_that_is_not_onnx_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("junk.onnx");
    std::fs::write(&p, b"this is not a protobuf \xff\xff\xff\xff").unwrap();
    let e = refused(&p);
    assert!(e.contains("not an ONNX model"), "{e}");
    std::fs::write(&p, b"").unwrap();
    let e = refused(&p);
    assert!(e.contains("not an ONNX model"), "{e}");
}

#[test]
fn another_graph_shape_is_refused() {
    let (dir, m, _) = base();
    // An extra ReLU after the first pool.
    let extra = with(&m, |m| {
        let g = m.graph.as_mut().unwrap();
        let i = g.node.iter().position(|n| n.name == "conv1").unwrap();
        g.node[i].input[0] = "p0b".into();
        g.node
            .push(node("Relu", "extra", &["p0"], &["p0b"], vec![]));
    });
    let e = refused(&write_model(dir.path(), "extra.onnx", &extra));
    assert!(e.contains("other graph shape"), "{e}");
    // Average instead of max pooling.
    let avg = with(&m, |m| {
        let g = m.graph.as_mut().unwrap();
        g.node
            .iter_mut()
            .find(|n| n.name == "pool1")
            .unwrap()
            .op_type = "AveragePool".into();
    });
    let e = refused(&write_model(dir.path(), "avg.onnx", &avg));
    assert!(
        e.contains("other graph shape") && e.contains("AveragePool"),
        "{e}"
    );
    // Sigmoid instead of tanh at the output.
    let sig = with(&m, |m| {
        let g = m.graph.as_mut().unwrap();
        g.node
            .iter_mut()
            .find(|n| n.name == "act2")
            .unwrap()
            .op_type = "Sigmoid".into();
    });
    let e = refused(&write_model(dir.path(), "sig.onnx", &sig));
    assert!(e.contains("Sigmoid"), "{e}");
    // Floor-mode last pool (20x25 -> 10x12).
    let floor = with(&m, |m| {
        let g = m.graph.as_mut().unwrap();
        let n = g.node.iter_mut().find(|n| n.name == "pool2").unwrap();
        n.attribute.retain(|a| a.name != "ceil_mode");
    });
    let e = refused(&write_model(dir.path(), "floor.onnx", &floor));
    assert!(e.contains("ceil_mode"), "{e}");
    // Concat in the wrong order.
    let swapped = with(&m, |m| {
        let g = m.graph.as_mut().unwrap();
        let n = g.node.iter_mut().find(|n| n.name == "cat").unwrap();
        n.input.swap(0, 1);
    });
    let e = refused(&write_model(dir.path(), "swapped.onnx", &swapped));
    assert!(e.contains("Concat"), "{e}");
}

#[test]
fn other_tensor_shapes_are_refused() {
    let (dir, m, _raw) = base();
    // 16 channels in conv1.
    let wide = with(&m, |m| {
        let g = m.graph.as_mut().unwrap();
        let t = g
            .initializer
            .iter_mut()
            .find(|t| t.name == "conv0.weight")
            .unwrap();
        *t = ftensor("conv0.weight", &[16, 1, 3, 3], &[0.1; 144]);
    });
    let e = refused(&write_model(dir.path(), "wide.onnx", &wide));
    assert!(
        e.contains("other tensor shapes") && e.contains("[16, 1, 3, 3]"),
        "{e}"
    );
    // A head of 128 units.
    let big = with(&m, |m| {
        let g = m.graph.as_mut().unwrap();
        let t = g
            .initializer
            .iter_mut()
            .find(|t| t.name == "fc0.weight")
            .unwrap();
        *t = ftensor("fc0.weight", &[128, 14], &[0.0; 128 * 14]);
    });
    let e = refused(&write_model(dir.path(), "big.onnx", &big));
    assert!(e.contains("other tensor shapes"), "{e}");
    // A 64x64 depth input.
    let small = with(&m, |m| {
        let g = m.graph.as_mut().unwrap();
        let v = &mut g.input[0];
        let xnav_policy::onnx_pb::type_proto::Value::TensorType(t) =
            v.r#type.as_mut().unwrap().value.as_mut().unwrap();
        t.shape.as_mut().unwrap().dim[2].value =
            Some(xnav_policy::onnx_pb::tensor_shape_proto::dimension::Value::DimValue(64));
    });
    let e = refused(&write_model(dir.path(), "small.onnx", &small));
    assert!(
        e.contains("depth input") && e.contains("[1,1,64,100]"),
        "{e}"
    );
}

#[test]
fn non_finite_weights_are_refused() {
    for (bad, name) in [(f32::NAN, "NaN"), (f32::INFINITY, "inf")] {
        let (dir, _, mut raw) = base();
        raw.fc[1].0[17] = bad;
        let m = actor_model(&raw, Style::Dynamo, Some(&meta_json(&ground_depth())));
        let e = refused(&write_model(dir.path(), &format!("{name}.onnx"), &m));
        assert!(
            e.contains("non-finite weight") && e.contains("fc1.weight") || e.contains("non-finite"),
            "{e}"
        );
    }
}

#[test]
fn metadata_missing_invalid_or_in_a_sidecar() {
    let (dir, m, raw) = base();
    let bare = actor_model(&raw, Style::Legacy, None);
    let p = write_model(dir.path(), "bare.onnx", &bare);
    let e = refused(&p);
    assert!(
        e.contains("no xnav metadata") && e.contains("bare.xnav.json"),
        "{e}"
    );
    // Sidecar next to it: loads.
    std::fs::write(
        dir.path().join("bare.xnav.json"),
        meta_json(&ground_depth()),
    )
    .unwrap();
    let p1 = Policy::load(&p).unwrap();
    // Sidecar named after the whole file name also works.
    let p2_path = write_model(dir.path(), "bare2.onnx", &bare);
    std::fs::write(
        dir.path().join("bare2.onnx.xnav.json"),
        meta_json(&ground_depth()),
    )
    .unwrap();
    let p2 = Policy::load(&p2_path).unwrap();
    assert_eq!(p1.meta(), p2.meta());
    // An invalid sidecar is named.
    std::fs::write(dir.path().join("bare.xnav.json"), "{\"format\": 3}").unwrap();
    let e = refused(&p);
    assert!(
        e.contains("bare.xnav.json") && e.contains("invalid xnav metadata"),
        "{e}"
    );
    // Invalid embedded documents.
    let good = meta_json(&ground_depth());
    for (bad, want) in [
        (good.replace("xnav-actor/1", "xnav-actor/2"), "format"),
        (good.replace("\"v_z\"", "\"v_up\""), "actions[1].name"),
        (
            good.replace("\"depth_max_m\":10.0", "\"depth_max_m\":-1.0"),
            "depth_max_m",
        ),
        (
            good.replace("\"reference_depth\":[0.0,", "\"reference_depth\":["),
            "reference_depth",
        ),
        (
            good.replace("\"reference_state\":[1.0,", "\"reference_state\":[7.0,"),
            "reference_state[0]",
        ),
        (
            good.replace("\"format\"", "\"unknown\":1,\"format\""),
            "unknown field",
        ),
        ("not json".to_string(), "invalid xnav metadata"),
    ] {
        let mm = with(&m, |m| m.metadata_props[0].value = bad.clone());
        let e = refused(&write_model(dir.path(), "badmeta.onnx", &mm));
        assert!(
            e.contains(want) && e.contains("metadata"),
            "want {want:?} in {e}"
        );
    }
}

#[test]
fn weights_as_constant_nodes_and_matmul_add_are_read_correctly() {
    // The dynamo-style fixture stores weights as Constant nodes and fc1 as MatMul+Add with
    // a transposed weight: if either were misread the outputs would differ from legacy.
    let f = fixture(3);
    let bytes = std::fs::read(&f.dynamo).unwrap();
    let m = ModelProto::decode(bytes.as_slice()).unwrap();
    let ops: Vec<&str> = m
        .graph
        .as_ref()
        .unwrap()
        .node
        .iter()
        .map(|n| n.op_type.as_str())
        .collect();
    assert!(ops.contains(&"Constant") && ops.contains(&"MatMul") && ops.contains(&"ReduceMean"));
    let mut a = Policy::load(&f.legacy).unwrap();
    let mut b = Policy::load(&f.dynamo).unwrap();
    let d = scene(&mut rng(4));
    let s = [0.3, 0.2, 0.9, 0.1, 0.5, 0.7];
    assert_eq!(a.forward(&d, &s), b.forward(&d, &s));
}

#[test]
fn a_plain_export_loads_for_explaining_with_a_note_but_not_for_flying() {
    let (dir, _m, raw) = base();
    let bare = actor_model(&raw, Style::Legacy, None);
    let p = write_model(dir.path(), "plain.onnx", &bare);
    // Flying refuses it and says how to write the sidecar.
    let e = refused(&p);
    assert!(
        e.contains("write_sidecar.py") && e.contains("plain.onnx"),
        "{e}"
    );
    let (mut policy, note) = Policy::load_allow_plain(&p).unwrap();
    let note = note.expect("a plain export is noted").to_string();
    assert!(
        note.contains("no xnav metadata") && note.contains("--reference"),
        "{note}"
    );
    assert!(!note.contains('\n'), "one line: {note}");
    assert_eq!(policy.action_set(), ActionSet::Full);
    assert_eq!(policy.meta().state_scale.d_xy_max, 70.0);
    // Same weights with metadata: same outputs.
    let with_meta = actor_model(&raw, Style::Legacy, Some(&meta_json(&ground_depth())));
    let mut full = Policy::load(&write_model(dir.path(), "full.onnx", &with_meta)).unwrap();
    assert_same_forward(&mut policy, &mut full, 3);
    // A model with metadata gives no note.
    let (_, none) = Policy::load_allow_plain(&dir.path().join("full.onnx")).unwrap();
    assert!(none.is_none());
}

#[test]
fn the_shipped_two_action_models_load_with_their_hold_height() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    for f in ["test-actor-2a.onnx", "test-actor-2a-dynamo.onnx"] {
        let p = Policy::load(&root.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert_eq!(p.action_set(), ActionSet::HeightHold);
        assert_eq!(p.meta().hold_height_m, Some(5.0));
        assert_eq!(p.meta().actions[1].name, "yaw_rate");
        // The held height, not a network output, gives the vertical speed.
        let c = p.command(&[0.0, 1.0, 0.0], 4.5);
        assert_eq!(c.v_z_up, 0.5);
        assert!((c.yaw_rate - p.meta().actions[1].high).abs() < 1e-6);
    }
}

#[test]
fn an_output_that_is_not_two_or_three_wide_or_disagrees_with_the_metadata_is_refused() {
    let (dir, m, _raw) = base();
    // Graph says 3 outputs; metadata says 2 (v_xy, yaw_rate).
    let two = meta_json(&ground_depth())
        .replacen(
            "{\"name\":\"v_z\",\"unit\":\"m/s\",\"low\":-1.0,\"high\":1.0,\"text_delta\":0.1},",
            "",
            1,
        )
        .replacen(
            "\"reference_depth\"",
            "\"hold_height_m\":5.0,\"reference_depth\"",
            1,
        );
    assert!(two.contains("hold_height_m"), "fixture: {two}");
    let mm = with(&m, |m| m.metadata_props[0].value = two.clone());
    let e = refused(&write_model(dir.path(), "mismatch.onnx", &mm));
    assert!(
        e.contains("metadata names 2 actions") && e.contains("graph outputs 3"),
        "{e}"
    );
    assert!(!e.contains('\n'), "one line: {e}");
    // A 4-wide output is refused whatever the metadata says.
    let wide = with(&m, |m| {
        let g = m.graph.as_mut().unwrap();
        if let Some(xnav_policy::onnx_pb::type_proto::Value::TensorType(t)) =
            g.output[0].r#type.as_mut().and_then(|t| t.value.as_mut())
        {
            if let Some(s) = t.shape.as_mut() {
                s.dim[1].value =
                    Some(xnav_policy::onnx_pb::tensor_shape_proto::dimension::Value::DimValue(4));
            }
        }
    });
    let e = refused(&write_model(dir.path(), "wide.onnx", &wide));
    assert!(e.contains("4 wide") && e.contains("2 actions"), "{e}");
    // 2 actions without a hold height, and a hold height on a 3-action model.
    let no_hold = two.replacen("\"hold_height_m\":5.0,", "", 1);
    let mm = with(&m, |m| m.metadata_props[0].value = no_hold);
    let e = refused(&write_model(dir.path(), "nohold.onnx", &mm));
    assert!(e.contains("hold_height_m"), "{e}");
    let hold3 = meta_json(&ground_depth()).replacen(
        "\"reference_depth\"",
        "\"hold_height_m\":5.0,\"reference_depth\"",
        1,
    );
    let mm = with(&m, |m| m.metadata_props[0].value = hold3);
    let e = refused(&write_model(dir.path(), "hold3.onnx", &mm));
    assert!(
        e.contains("hold_height_m") && e.contains("3 actions"),
        "{e}"
    );
}

/// Found by the `onnx_loader` fuzz target (fuzz/): a dynamo export whose Reshape shape
/// holds huge entries made the size product overflow, a panic in a checked build (and a
/// wrapped, meaningless size in release). It is refused with a message instead.
#[test]
fn a_reshape_whose_size_overflows_is_refused() {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fuzz-regressions/reshape-size-overflow.onnx");
    let msg = Policy::load_allow_plain(&p)
        .err()
        .expect("refused")
        .to_string();
    assert!(msg.contains("Reshape") || msg.contains("reshape"), "{msg}");
}

/// The base model with `Mul(depth, gain)` (gain an initializer of `dims`) in front of conv 1.
fn with_gain(m: &ModelProto, dims: &[i64], gain: &[f32], second: &str) -> ModelProto {
    with(m, |m| {
        let g = m.graph.as_mut().unwrap();
        for n in g.node.iter_mut() {
            for i in n.input.iter_mut() {
                if i == "depth" {
                    *i = "depth_scaled".into();
                }
            }
        }
        g.initializer.push(ftensor("depth_gain", dims, gain));
        g.node.insert(
            0,
            node("Mul", "gain", &["depth", second], &["depth_scaled"], vec![]),
        );
    })
}

#[test]
fn a_depth_gain_loads_and_scales_the_input() {
    let (dir, m, _raw) = base();
    let mut gain = vec![1.0f32; 8000];
    gain.iter_mut().step_by(3).for_each(|v| *v = -0.5);
    let gm = with_gain(&m, &[1, 1, 80, 100], &gain, "depth_gain");
    let mut gained = Policy::load(&write_model(dir.path(), "gain.onnx", &gm)).unwrap();
    let mut plain = Policy::load(&write_model(dir.path(), "plain.onnx", &m)).unwrap();
    let mut r = rng(3);
    let d = scene(&mut r);
    let s = random_state(&mut r);
    // The same network without the gain, fed the scaled image (the engine takes inputs
    // outside 0..1 here; only the daemon's input check limits them).
    let mut scaled = Box::new([0.0f32; xnav_policy::DEPTH_LEN]);
    for i in 0..xnav_policy::DEPTH_LEN {
        scaled[i] = d[i] * gain[i];
    }
    assert_eq!(gained.depth_gain().map(|g| g[3]), Some(-0.5));
    assert!(plain.depth_gain().is_none());
    assert_eq!(
        gained.forward(&d, &s).map(f32::to_bits),
        plain.forward(&scaled, &s).map(f32::to_bits)
    );
    // Gain first in the Mul, and a 2-D gain, load too.
    let swapped = with(&gm, |m| {
        let n = &mut m.graph.as_mut().unwrap().node[0];
        n.input.swap(0, 1);
    });
    assert!(Policy::load(&write_model(dir.path(), "swapped.onnx", &swapped)).is_ok());
    let flat = with_gain(&m, &[80, 100], &gain, "depth_gain");
    assert!(Policy::load(&write_model(dir.path(), "flat.onnx", &flat)).is_ok());
}

#[test]
fn a_depth_gain_of_another_shape_non_finite_or_not_constant_is_refused() {
    let (dir, m, _raw) = base();
    let e = refused(&write_model(
        dir.path(),
        "scalar.onnx",
        &with_gain(&m, &[1], &[2.0], "depth_gain"),
    ));
    assert!(e.contains("depth gain") && e.contains("[1]"), "{e}");
    let mut gain = vec![1.0f32; 8000];
    gain[4321] = f32::NAN;
    let e = refused(&write_model(
        dir.path(),
        "nan.onnx",
        &with_gain(&m, &[1, 1, 80, 100], &gain, "depth_gain"),
    ));
    assert!(e.contains("non-finite") && e.contains("4321"), "{e}");
    let e = refused(&write_model(
        dir.path(),
        "square.onnx",
        &with_gain(&m, &[1, 1, 80, 100], &[1.0; 8000], "depth"),
    ));
    // depth x depth: the depth input feeds the Mul twice, which is not the chain.
    assert!(
        e.contains("other graph shape") && e.contains("depth"),
        "{e}"
    );
}

#[test]
fn a_weight_aliased_by_identity_loads_as_its_source() {
    // PyTorch's exporter writes identical initializers once: conv3's weight becomes an
    // Identity of conv2's.
    let (dir, _, mut raw) = base();
    raw.conv[2] = raw.conv[1].clone();
    let m2 = actor_model(&raw, Style::Legacy, Some(&meta_json(&ground_depth())));
    let aliased = with(&m2, |m| {
        let g = m.graph.as_mut().unwrap();
        g.initializer.retain(|t| t.name != "conv2.weight");
        g.node.insert(
            0,
            node(
                "Identity",
                "alias",
                &["conv1.weight"],
                &["conv2.weight"],
                vec![],
            ),
        );
    });
    let mut a = Policy::load(&write_model(dir.path(), "aliased.onnx", &aliased)).unwrap();
    let mut b = Policy::load(&write_model(dir.path(), "copied.onnx", &m2)).unwrap();
    assert_same_forward(&mut a, &mut b, 9);
}
