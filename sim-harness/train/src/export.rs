//! The trained actor as the ONNX file the firmware flies: the graph of PyTorch's legacy
//! exporter (`Mul(depth, depth_gain)`, Conv / Relu / MaxPool x3, GlobalAveragePool,
//! Flatten, Concat, Gemm / Relu x2, Gemm, Tanh), initializers named like the PyTorch
//! `state_dict`, and the `xnav` metadata document with provenance.

use std::path::Path;

use anyhow::{Context, Result};
use prost::Message;
use xnav_policy::model::{ActionSet, ModelMeta};
use xnav_policy::onnx_build::{ftensor, int, ints, node, value};
use xnav_policy::onnx_pb::{
    attribute_proto::AttributeType, AttributeProto, GraphProto, ModelProto, OperatorSetIdProto,
    StringStringEntryProto,
};

use crate::net::{conv_offsets, Actor, CH};

/// The metadata document for an actor with `actions` outputs: the paper's simulation
/// action ranges and state scaling (v_xy 0..4 m/s, v_z +-1 m/s, yaw rate +-60 deg/s; a
/// 2-action model drops v_z and holds `hold_height_m`), the reference depth given, the
/// paper's reference state.
pub fn meta_for(
    actions: usize,
    hold_height_m: Option<f32>,
    reference_depth: &[f32],
    provenance: serde_json::Map<String, serde_json::Value>,
) -> Result<ModelMeta> {
    anyhow::ensure!(
        ActionSet::from_len(actions).is_some(),
        "2 or 3 actions, not {actions}"
    );
    let mut meta = ModelMeta::assumed_for_plain(ActionSet::Full);
    if actions == 2 {
        meta.actions.remove(1);
    }
    meta.hold_height_m = hold_height_m;
    meta.reference_depth = reference_depth.to_vec();
    meta.reference_state = vec![1.0, 0.5, 0.5, 0.0, 0.5, 0.5];
    meta.provenance = provenance;
    meta.validate().map_err(anyhow::Error::msg)?;
    Ok(meta)
}

/// The actor as an ONNX model with `meta` under the `xnav` key.
pub fn actor_model(actor: &Actor, meta: &ModelMeta) -> Result<ModelProto> {
    let mut nodes = Vec::new();
    let mut inits = vec![ftensor("depth_gain", &[1, 1, 80, 100], &actor.gain)];
    nodes.push(node(
        "Mul",
        "depth_gain_mul",
        &["depth", "depth_gain"],
        &["gained"],
        vec![],
    ));
    let mut cur = "gained".to_string();
    for l in 0..3 {
        let (wo, bo, cin) = conv_offsets(l);
        let wn = format!("cnn.block{}.conv.weight", l + 1);
        let bn = format!("cnn.block{}.conv.bias", l + 1);
        inits.push(ftensor(
            &wn,
            &[CH as i64, cin as i64, 3, 3],
            &actor.enc[wo..bo],
        ));
        inits.push(ftensor(&bn, &[CH as i64], &actor.enc[bo..bo + CH]));
        let (z, a, p) = (format!("conv{l}"), format!("relu{l}"), format!("pool{l}"));
        nodes.push(node(
            "Conv",
            &format!("cnn.block{}.conv", l + 1),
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
        nodes.push(node(
            "Relu",
            &format!("cnn.block{}.relu", l + 1),
            &[&z],
            &[&a],
            vec![],
        ));
        nodes.push(node(
            "MaxPool",
            &format!("cnn.block{}.pool", l + 1),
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
    nodes.push(node(
        "GlobalAveragePool",
        "cnn.gap",
        &[&cur],
        &["gap"],
        vec![],
    ));
    nodes.push(node(
        "Flatten",
        "cnn.flatten",
        &["gap"],
        &["cnn"],
        vec![int("axis", 1)],
    ));
    nodes.push(node(
        "Concat",
        "concat",
        &["cnn", "state"],
        &["h0"],
        vec![int("axis", 1)],
    ));
    let head = &actor.head;
    let nl = head.sizes.len() - 1;
    let mut cur = "h0".to_string();
    for l in 0..nl {
        let (wo, bo) = head.offsets(l);
        let (fi, fo) = (head.sizes[l], head.sizes[l + 1]);
        let wn = format!("head.fc{}.weight", l + 1);
        let bn = format!("head.fc{}.bias", l + 1);
        inits.push(ftensor(&wn, &[fo as i64, fi as i64], &head.p[wo..bo]));
        inits.push(ftensor(&bn, &[fo as i64], &head.p[bo..bo + fo]));
        let u = format!("fc{l}");
        nodes.push(node(
            "Gemm",
            &format!("head.fc{}", l + 1),
            &[&cur, &wn, &bn],
            &[&u],
            vec![
                AttributeProto {
                    name: "alpha".into(),
                    r#type: AttributeType::Float as i32,
                    f: 1.0,
                    ..Default::default()
                },
                AttributeProto {
                    name: "beta".into(),
                    r#type: AttributeType::Float as i32,
                    f: 1.0,
                    ..Default::default()
                },
                int("transB", 1),
            ],
        ));
        let out = if l + 1 < nl {
            format!("h{}", l + 1)
        } else {
            "action".into()
        };
        let op = if l + 1 < nl { "Relu" } else { "Tanh" };
        nodes.push(node(
            op,
            &format!("head.act{}", l + 1),
            &[&u],
            &[&out],
            vec![],
        ));
        cur = out;
    }
    let meta_json = serde_json::to_string(meta).context("metadata to JSON")?;
    Ok(ModelProto {
        ir_version: 8,
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: 18,
        }],
        producer_name: "xnav-train".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        graph: Some(GraphProto {
            name: "actor".into(),
            node: nodes,
            initializer: inits,
            input: vec![value("depth", &[1, 1, 80, 100]), value("state", &[1, 6])],
            output: vec![value("action", &[1, actor.actions() as i64])],
            ..Default::default()
        }),
        metadata_props: vec![StringStringEntryProto {
            key: "xnav".into(),
            value: meta_json,
        }],
        ..Default::default()
    })
}

/// Write the actor to `path` as ONNX.
pub fn write_onnx(path: &Path, actor: &Actor, meta: &ModelMeta) -> Result<()> {
    let m = actor_model(actor, meta)?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).ok();
    }
    std::fs::write(path, m.encode_to_vec())
        .with_context(|| format!("cannot write {}", path.display()))
}

/// The actor's weights as JSON (a checkpoint the trainer reads back).
pub fn checkpoint_json(actor: &Actor) -> serde_json::Value {
    serde_json::json!({
        "format": "xnav-train-actor/1",
        "actions": actor.actions(),
        "gain": actor.gain,
        "enc": actor.enc,
        "head_sizes": actor.head.sizes,
        "head": actor.head.p,
    })
}

/// Read a checkpoint written by [`checkpoint_json`].
pub fn actor_from_checkpoint(path: &Path) -> Result<Actor> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("bad checkpoint {}", path.display()))?;
    let f = |k: &str| -> Result<Vec<f32>> {
        serde_json::from_value(v[k].clone())
            .with_context(|| format!("{}: field {k}", path.display()))
    };
    let sizes: Vec<usize> =
        serde_json::from_value(v["head_sizes"].clone()).context("head_sizes")?;
    let actor = Actor {
        gain: f("gain")?,
        enc: f("enc")?,
        head: crate::net::Mlp {
            sizes,
            out_tanh: true,
            p: f("head")?,
        },
    };
    anyhow::ensure!(
        actor.enc.len() == crate::net::ENC_PARAMS,
        "{}: encoder size",
        path.display()
    );
    anyhow::ensure!(
        actor.gain.len() == xnav_policy::DEPTH_LEN,
        "{}: gain size",
        path.display()
    );
    Ok(actor)
}
