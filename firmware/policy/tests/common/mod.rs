//! Test fixtures: the paper actor written as ONNX protobufs from random weights, in the
//! shapes of both PyTorch exporters, and realistic inputs (ground plane + obstacles).
//! Lets the loader, forward and DeepSHAP tests run without Python; the golden tests use
//! the committed files made by the real exporters and the real shap library.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use xnav_policy::onnx_pb::{
    self as pb, attribute_proto::AttributeType, AttributeProto, GraphProto, ModelProto, NodeProto,
    OperatorSetIdProto, StringStringEntryProto, TensorProto,
};
use xnav_policy::{DepthImage, StateVec, DEPTH_H, DEPTH_LEN, DEPTH_W};

/// ONNX-layout weights (`[out][in][ky][kx]`, Linear `[out][in]`).
#[derive(Clone)]
pub struct Raw {
    pub conv: [(Vec<f32>, Vec<f32>); 3],
    pub fc: [(Vec<f32>, Vec<f32>); 3],
}

fn he(rng: &mut ChaCha8Rng, n: usize, fan_in: usize) -> Vec<f32> {
    let std = (2.0 / fan_in as f64).sqrt();
    (0..n)
        .map(|_| {
            // Box-Muller
            let u1: f64 = rng.gen_range(1e-12..1.0);
            let u2: f64 = rng.gen();
            ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos() * std) as f32
        })
        .collect()
}

fn bias(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.gen_range(-0.05..0.05)).collect()
}

pub fn random_weights(seed: u64) -> Raw {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let conv = [
        (he(&mut r, 8 * 9, 9), bias(&mut r, 8)),
        (he(&mut r, 8 * 8 * 9, 72), bias(&mut r, 8)),
        (he(&mut r, 8 * 8 * 9, 72), bias(&mut r, 8)),
    ];
    let fc = [
        (he(&mut r, 64 * 14, 14), bias(&mut r, 64)),
        (he(&mut r, 32 * 64, 64), bias(&mut r, 32)),
        (he(&mut r, 3 * 32, 32), bias(&mut r, 3)),
    ];
    Raw { conv, fc }
}

/// The ground plane seen from the flight height with no obstacle (near = 1).
pub fn ground_depth() -> Box<DepthImage> {
    let mut d = Box::new([0.0f32; DEPTH_LEN]);
    for y in DEPTH_H / 2..DEPTH_H {
        let angle = ((y - DEPTH_H / 2) as f32 + 0.5) / DEPTH_H as f32 * 58f32.to_radians();
        let dist = 5.0 / angle.tan();
        let v = 1.0 - dist.min(10.0) / 10.0;
        d[y * DEPTH_W..(y + 1) * DEPTH_W].fill(v);
    }
    d
}

pub const REFERENCE_STATE: StateVec = [1.0, 0.5, 0.5, 0.0, 0.5, 0.5];

/// Ground plus 1-4 smooth obstacles (rounded pillars at random depths).
pub fn scene(rng: &mut ChaCha8Rng) -> Box<DepthImage> {
    let mut d = ground_depth();
    for _ in 0..rng.gen_range(1..=4) {
        let cx: f32 = rng.gen_range(0.0..DEPTH_W as f32);
        let cy: f32 = rng.gen_range(10.0..DEPTH_H as f32);
        let rx: f32 = rng.gen_range(3.0..20.0);
        let ry: f32 = rng.gen_range(5.0..40.0);
        let near: f32 = rng.gen_range(0.2..0.95);
        for y in 0..DEPTH_H {
            for x in 0..DEPTH_W {
                let e = ((x as f32 - cx) / rx).powi(2) + ((y as f32 - cy) / ry).powi(2);
                if e < 1.0 {
                    let v = near * (1.0 - 0.3 * e);
                    let p = &mut d[y * DEPTH_W + x];
                    *p = p.max(v);
                }
            }
        }
    }
    d
}

pub fn random_state(rng: &mut ChaCha8Rng) -> StateVec {
    std::array::from_fn(|_| rng.gen_range(0.0..1.0))
}

pub fn meta_json(reference: &DepthImage) -> String {
    let depth: Vec<String> = reference.iter().map(|v| format!("{v:?}")).collect();
    format!(
        r#"{{"format":"xnav-actor/1","actions":[
{{"name":"v_xy","unit":"m/s","low":0.0,"high":4.0,"text_delta":0.1}},
{{"name":"v_z","unit":"m/s","low":-1.0,"high":1.0,"text_delta":0.1}},
{{"name":"yaw_rate","unit":"rad/s","low":-1.0472,"high":1.0472,"text_delta":0.1}}],
"depth_max_m":10.0,
"state_scale":{{"d_xy_max":70.0,"d_z_span":10.0,"d_z_clip":5.0,"v_xy_max":4.0,"v_z_max":1.0,"yaw_rate_max":1.0472}},
"reference_depth":[{}],"reference_state":[1.0,0.5,0.5,0.0,0.5,0.5],"provenance":{{"made_by":"policy tests"}}}}"#,
        depth.join(",")
    )
}

use xnav_policy::onnx_build::value;
pub use xnav_policy::onnx_build::{ftensor, int, ints, itensor, node};

fn transpose(v: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; v.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = v[r * cols + c];
        }
    }
    t
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum Style {
    /// torch.onnx.export(dynamo=False): initializers, GlobalAveragePool, Flatten, Gemm.
    Legacy,
    /// dynamo: Constant nodes, ReduceMean(axes input), Reshape(allowzero=1), MatMul+Add.
    Dynamo,
}

/// The paper actor as an ONNX model.
pub fn actor_model(w: &Raw, style: Style, meta: Option<&str>) -> ModelProto {
    let mut nodes = Vec::new();
    let mut inits = Vec::new();
    let add_const = |nodes: &mut Vec<NodeProto>, inits: &mut Vec<TensorProto>, t: TensorProto| {
        if style == Style::Dynamo {
            let name = t.name.clone();
            nodes.push(node(
                "Constant",
                &format!("const_{name}"),
                &[],
                &[&name],
                vec![AttributeProto {
                    name: "value".into(),
                    r#type: AttributeType::Tensor as i32,
                    t: Some(t),
                    ..Default::default()
                }],
            ));
        } else {
            inits.push(t);
        }
    };
    let mut cur = "depth".to_string();
    for (i, (cw, cb)) in w.conv.iter().enumerate() {
        let cin = if i == 0 { 1 } else { 8 };
        let wn = format!("conv{i}.weight");
        let bn = format!("conv{i}.bias");
        add_const(&mut nodes, &mut inits, ftensor(&wn, &[8, cin, 3, 3], cw));
        add_const(&mut nodes, &mut inits, ftensor(&bn, &[8], cb));
        let z = format!("z{i}");
        let a = format!("a{i}");
        let p = format!("p{i}");
        nodes.push(node(
            "Conv",
            &format!("conv{i}"),
            &[&cur, &wn, &bn],
            &[&z],
            vec![
                ints("dilations", &[1, 1]),
                int("group", 1),
                ints("kernel_shape", &[3, 3]),
                ints("pads", &[1, 1, 1, 1]),
                ints("strides", &[1, 1]),
            ],
        ));
        nodes.push(node("Relu", &format!("relu{i}"), &[&z], &[&a], vec![]));
        nodes.push(node(
            "MaxPool",
            &format!("pool{i}"),
            &[&a],
            &[&p],
            vec![
                int("ceil_mode", 1),
                ints("kernel_shape", &[2, 2]),
                ints("pads", &[0, 0, 0, 0]),
                ints("strides", &[2, 2]),
            ],
        ));
        cur = p;
    }
    match style {
        Style::Legacy => {
            nodes.push(node("GlobalAveragePool", "gap", &[&cur], &["gap"], vec![]));
            nodes.push(node(
                "Flatten",
                "flatten",
                &["gap"],
                &["cnn"],
                vec![int("axis", 1)],
            ));
        }
        Style::Dynamo => {
            add_const(&mut nodes, &mut inits, itensor("axes", &[-1, -2]));
            nodes.push(node(
                "ReduceMean",
                "mean",
                &[&cur, "axes"],
                &["gap"],
                vec![int("keepdims", 1)],
            ));
            add_const(&mut nodes, &mut inits, itensor("shape", &[1, 8]));
            nodes.push(node(
                "Reshape",
                "view",
                &["gap", "shape"],
                &["cnn"],
                vec![int("allowzero", 1)],
            ));
        }
    }
    nodes.push(node(
        "Concat",
        "cat",
        &["cnn", "state"],
        &["h0"],
        vec![int("axis", 1)],
    ));
    let dims = [(14usize, 64usize), (64, 32), (32, 3)];
    let mut cur = "h0".to_string();
    for (i, ((fw, fb), (fin, fout))) in w.fc.iter().zip(dims).enumerate() {
        let wn = format!("fc{i}.weight");
        let bn = format!("fc{i}.bias");
        let u = format!("u{i}");
        if style == Style::Dynamo && i == 0 {
            add_const(
                &mut nodes,
                &mut inits,
                ftensor(&wn, &[fin as i64, fout as i64], &transpose(fw, fout, fin)),
            );
            add_const(&mut nodes, &mut inits, ftensor(&bn, &[fout as i64], fb));
            let m = format!("mm{i}");
            nodes.push(node(
                "MatMul",
                &format!("matmul{i}"),
                &[&cur, &wn],
                &[&m],
                vec![],
            ));
            nodes.push(node("Add", &format!("add{i}"), &[&m, &bn], &[&u], vec![]));
        } else {
            add_const(
                &mut nodes,
                &mut inits,
                ftensor(&wn, &[fout as i64, fin as i64], fw),
            );
            add_const(&mut nodes, &mut inits, ftensor(&bn, &[fout as i64], fb));
            nodes.push(node(
                "Gemm",
                &format!("gemm{i}"),
                &[&cur, &wn, &bn],
                &[&u],
                vec![
                    AttributeProto {
                        name: "alpha".into(),
                        r#type: AttributeType::Float as i32,
                        f: 1.0,
                        ..Default::default()
                    },
                    int("transB", 1),
                ],
            ));
        }
        let out = if i < 2 {
            format!("v{i}")
        } else {
            "action".into()
        };
        nodes.push(node(
            if i < 2 { "Relu" } else { "Tanh" },
            &format!("act{i}"),
            &[&u],
            &[&out],
            vec![],
        ));
        cur = out;
    }
    ModelProto {
        ir_version: 8,
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: 18,
        }],
        producer_name: "xnav-policy tests".into(),
        graph: Some(GraphProto {
            name: "actor".into(),
            node: nodes,
            initializer: inits,
            input: vec![value("depth", &[1, 1, 80, 100]), value("state", &[1, 6])],
            output: vec![value("action", &[1, 3])],
            ..Default::default()
        }),
        metadata_props: meta
            .map(|m| {
                vec![StringStringEntryProto {
                    key: "xnav".into(),
                    value: m.into(),
                }]
            })
            .unwrap_or_default(),
        ..Default::default()
    }
}

pub fn write_model(dir: &Path, name: &str, m: &ModelProto) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, m.encode_to_vec()).expect("write model");
    p
}

/// A temp dir with a legacy and a dynamo model of the same random weights.
pub struct Fixture {
    pub dir: tempfile::TempDir,
    pub raw: Raw,
    pub legacy: PathBuf,
    pub dynamo: PathBuf,
}

pub fn fixture(seed: u64) -> Fixture {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = random_weights(seed);
    let meta = meta_json(&ground_depth());
    let legacy = write_model(
        dir.path(),
        "legacy.onnx",
        &actor_model(&raw, Style::Legacy, Some(&meta)),
    );
    let dynamo = write_model(
        dir.path(),
        "dynamo.onnx",
        &actor_model(&raw, Style::Dynamo, Some(&meta)),
    );
    Fixture {
        dir,
        raw,
        legacy,
        dynamo,
    }
}

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

pub fn _unused(_: pb::GraphProto) {}
