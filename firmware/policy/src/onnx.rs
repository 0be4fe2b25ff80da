//! Reading the paper's actor out of an ONNX file: walk the graph node by node, accept the
//! shapes both PyTorch exporters produce, refuse anything else with a message that says
//! what differs, and copy the weights into fixed-size arrays.
//!
//! `prost` only decodes the protobuf here ([`crate::onnx_pb`]); the graph is matched by hand so that a model
//! which would *run* but is not the network the firmware computes (an extra layer, another
//! pool, a transposed input) is refused at load instead of silently mis-explained.

use std::collections::HashMap;
use std::path::Path;

use prost::Message;

use crate::onnx_pb::{self as pb, tensor_proto::DataType, ModelProto, NodeProto, TensorProto};

use crate::model::{ActionSet, ModelError, ModelMeta, META_KEY};
use crate::MAX_ACTIONS;
use crate::{
    CAM_H, CAM_W, CNN_FEATURES, DEPTH_H, DEPTH_W, HEAD_INPUTS, HIDDEN1, HIDDEN2, STATE_LEN,
};

/// 3x3 kernel taps, `ky * 3 + kx`.
pub(crate) const TAPS: usize = 9;
const C: usize = CNN_FEATURES;

/// The actor's weights, laid out for the kernels (channels last, output channel innermost).
#[derive(Clone, Debug)]
pub(crate) struct Weights {
    /// conv1 `[tap][out channel]` (one input channel).
    pub conv1_w: [[f32; C]; TAPS],
    pub conv1_b: [f32; C],
    /// conv2 `[tap][in channel][out channel]`.
    pub conv2_w: [[[f32; C]; C]; TAPS],
    pub conv2_b: [f32; C],
    /// conv3 `[tap][in channel][out channel]`.
    pub conv3_w: [[[f32; C]; C]; TAPS],
    pub conv3_b: [f32; C],
    /// fc1 `[out][in]`.
    pub fc1_w: [[f32; HEAD_INPUTS]; HIDDEN1],
    pub fc1_b: [f32; HIDDEN1],
    pub fc2_w: [[f32; HIDDEN1]; HIDDEN2],
    pub fc2_b: [f32; HIDDEN2],
    /// fc3 `[out][in]`: rows past the model's action count stay zero.
    pub fc3_w: [[f32; HIDDEN2]; MAX_ACTIONS],
    pub fc3_b: [f32; MAX_ACTIONS],
    /// The output layout the graph has (2 or 3 outputs).
    pub set: ActionSet,
}

/// Everything read from one model file.
pub(crate) struct Loaded {
    pub weights: Box<Weights>,
    pub meta: ModelMeta,
    /// No `xnav` document was found: `meta` is [`ModelMeta::assumed_for_plain`].
    pub plain: bool,
}

fn err(path: &Path, msg: impl std::fmt::Display) -> ModelError {
    ModelError::Invalid(format!("{}: {msg}", path.display()))
}

/// Read, match and validate `path` (and its metadata, embedded or in a sidecar). With
/// `allow_plain`, a file without metadata loads with the assumed paper metadata.
pub(crate) fn load(path: &Path, allow_plain: bool) -> Result<Loaded, ModelError> {
    if !path.exists() {
        return Err(err(path, "model file not found"));
    }
    if path.is_dir() {
        return Err(err(path, "is a directory, not an ONNX model file"));
    }
    let bytes = std::fs::read(path).map_err(|e| err(path, format!("cannot read: {e}")))?;
    let proto = ModelProto::decode(bytes.as_slice()).map_err(|e| {
        err(
            path,
            format!("not an ONNX model (protobuf decode failed: {e})"),
        )
    })?;
    drop(bytes);
    let graph = proto
        .graph
        .as_ref()
        .ok_or_else(|| err(path, "not an ONNX model (no graph)"))?;
    if graph.node.is_empty() {
        return Err(err(path, "not an ONNX model (empty graph)"));
    }
    let weights = match_actor(graph).map_err(|e| err(path, e))?;
    let (meta, plain) = match read_meta(path, &proto)? {
        Some(meta) => (meta, false),
        None if allow_plain => (ModelMeta::assumed_for_plain(weights.set), true),
        None => {
            let tried: Vec<String> = sidecar_paths(path)
                .iter()
                .map(|p| p.display().to_string())
                .collect();
            return Err(err(
                path,
                format!(
                    "no xnav metadata: no metadata_props key {META_KEY:?} and no sidecar ({}); \
                     write one with `python3 models/tools/write_sidecar.py {} --reference-depth FILE` \
                     (action ranges, input scaling, DeepSHAP reference)",
                    tried.join(" or "),
                    path.display()
                ),
            ));
        }
    };
    if meta.actions.len() != weights.set.len() {
        return Err(err(
            path,
            format!(
                "metadata names {} actions ({}), the graph outputs {} ({})",
                meta.actions.len(),
                meta.actions
                    .iter()
                    .map(|a| a.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
                weights.set.len(),
                weights.set.as_str()
            ),
        ));
    }
    Ok(Loaded {
        weights,
        meta,
        plain,
    })
}

/// Embedded `metadata_props["xnav"]` first; else `<stem>.xnav.json` or `<file>.xnav.json`;
/// `None` when there is neither.
fn read_meta(path: &Path, proto: &ModelProto) -> Result<Option<ModelMeta>, ModelError> {
    if let Some(entry) = proto.metadata_props.iter().find(|e| e.key == META_KEY) {
        return ModelMeta::from_json(
            &entry.value,
            &format!("{}: metadata_props[{META_KEY:?}]", path.display()),
        )
        .map(Some);
    }
    for side in sidecar_paths(path) {
        if side.exists() {
            let text = std::fs::read_to_string(&side).map_err(|e| {
                ModelError::Invalid(format!("{}: cannot read metadata: {e}", side.display()))
            })?;
            return ModelMeta::from_json(&text, &side.display().to_string()).map(Some);
        }
    }
    Ok(None)
}

/// Where a sidecar metadata document may sit next to `model`.
pub fn sidecar_paths(model: &Path) -> [std::path::PathBuf; 2] {
    let stem = model.with_extension("xnav.json");
    let mut full = model.as_os_str().to_owned();
    full.push(".xnav.json");
    [stem, full.into()]
}

/// A constant tensor: initializer or `Constant` node output.
#[derive(Clone, Debug)]
struct Const {
    dims: Vec<usize>,
    floats: Option<Vec<f32>>,
    ints: Option<Vec<i64>>,
}

fn tensor_const(t: &TensorProto) -> Result<Const, String> {
    let name = &t.name;
    if t.data_location == Some(1) || !t.external_data.is_empty() {
        return Err(format!(
            "tensor {name:?} uses external data; export with external_data=False"
        ));
    }
    let dims: Vec<usize> = t
        .dims
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| format!("tensor {name:?} has dim {d}")))
        .collect::<Result<_, _>>()?;
    let n: usize = dims.iter().product();
    let dt = t.data_type;
    if dt == DataType::Float as i32 {
        let v: Vec<f32> = if !t.raw_data.is_empty() {
            if t.raw_data.len() != n * 4 {
                return Err(format!(
                    "tensor {name:?}: {} raw bytes for {n} floats",
                    t.raw_data.len()
                ));
            }
            t.raw_data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect()
        } else {
            t.float_data.clone()
        };
        if v.len() != n {
            return Err(format!(
                "tensor {name:?}: {} values for shape {dims:?}",
                v.len()
            ));
        }
        Ok(Const {
            dims,
            floats: Some(v),
            ints: None,
        })
    } else if dt == DataType::Int64 as i32 || dt == DataType::Int32 as i32 {
        let v: Vec<i64> = if !t.raw_data.is_empty() {
            if dt == DataType::Int64 as i32 {
                t.raw_data
                    .chunks_exact(8)
                    .map(|b| i64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
                    .collect()
            } else {
                t.raw_data
                    .chunks_exact(4)
                    .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as i64)
                    .collect()
            }
        } else if dt == DataType::Int64 as i32 {
            t.int64_data.clone()
        } else {
            t.int32_data.iter().map(|&v| v as i64).collect()
        };
        if v.len() != n {
            return Err(format!(
                "tensor {name:?}: {} values for shape {dims:?}",
                v.len()
            ));
        }
        Ok(Const {
            dims,
            floats: None,
            ints: Some(v),
        })
    } else {
        Err(format!(
            "tensor {name:?} has element type {dt}; the actor's weights must be float32"
        ))
    }
}

fn attr<'a>(n: &'a NodeProto, name: &str) -> Option<&'a pb::AttributeProto> {
    n.attribute.iter().find(|a| a.name == name)
}

fn attr_i(n: &NodeProto, name: &str, default: i64) -> i64 {
    attr(n, name).map(|a| a.i).unwrap_or(default)
}

fn attr_f(n: &NodeProto, name: &str, default: f32) -> f32 {
    attr(n, name).map(|a| a.f).unwrap_or(default)
}

fn attr_ints(n: &NodeProto, name: &str) -> Option<Vec<i64>> {
    attr(n, name).map(|a| a.ints.clone())
}

fn desc(n: &NodeProto) -> String {
    if n.name.is_empty() {
        format!("{} node", n.op_type)
    } else {
        format!("{} node {:?}", n.op_type, n.name)
    }
}

fn constant_node_value(n: &NodeProto) -> Result<Const, String> {
    if let Some(a) = attr(n, "value") {
        if let Some(t) = &a.t {
            return tensor_const(t);
        }
    }
    if let Some(a) = attr(n, "value_float") {
        return Ok(Const {
            dims: vec![],
            floats: Some(vec![a.f]),
            ints: None,
        });
    }
    if let Some(a) = attr(n, "value_floats") {
        return Ok(Const {
            dims: vec![a.floats.len()],
            floats: Some(a.floats.clone()),
            ints: None,
        });
    }
    if let Some(a) = attr(n, "value_int") {
        return Ok(Const {
            dims: vec![],
            floats: None,
            ints: Some(vec![a.i]),
        });
    }
    if let Some(a) = attr(n, "value_ints") {
        return Ok(Const {
            dims: vec![a.ints.len()],
            floats: None,
            ints: Some(a.ints.clone()),
        });
    }
    Err(format!("{} has no value this loader reads", desc(n)))
}

/// The graph with constants resolved and an index of who consumes which tensor.
struct Walk<'a> {
    nodes: Vec<&'a NodeProto>,
    used: Vec<bool>,
    consts: HashMap<&'a str, Const>,
    consumers: HashMap<&'a str, Vec<usize>>,
}

impl<'a> Walk<'a> {
    fn new(g: &'a pb::GraphProto) -> Result<Self, String> {
        let mut consts = HashMap::new();
        for t in &g.initializer {
            consts.insert(t.name.as_str(), tensor_const(t)?);
        }
        let mut nodes = Vec::new();
        for n in &g.node {
            if !(n.domain.is_empty() || n.domain == "ai.onnx") {
                return Err(format!(
                    "{} is from operator domain {:?}; the actor uses only standard ONNX ops",
                    desc(n),
                    n.domain
                ));
            }
            if n.op_type == "Constant" {
                let out = n
                    .output
                    .first()
                    .ok_or_else(|| format!("{} has no output", desc(n)))?;
                consts.insert(out.as_str(), constant_node_value(n)?);
            } else {
                nodes.push(n);
            }
        }
        let mut consumers: HashMap<&str, Vec<usize>> = HashMap::new();
        for (i, n) in nodes.iter().enumerate() {
            for inp in &n.input {
                if !inp.is_empty() && !consts.contains_key(inp.as_str()) {
                    consumers.entry(inp.as_str()).or_default().push(i);
                }
            }
        }
        Ok(Walk {
            used: vec![false; nodes.len()],
            nodes,
            consts,
            consumers,
        })
    }

    /// The one node consuming `t`, skipping (and consuming) Identity nodes; updates `t`.
    fn next(&mut self, t: &mut String, what: &str) -> Result<&'a NodeProto, String> {
        loop {
            let cons = self.consumers.get(t.as_str()).cloned().unwrap_or_default();
            let cons: Vec<usize> = cons.into_iter().filter(|&i| !self.used[i]).collect();
            let i = match cons.as_slice() {
                [] => {
                    return Err(format!(
                        "other graph shape: tensor {t:?} feeds nothing, expected {what}"
                    ))
                }
                [i] => *i,
                many => {
                    return Err(format!(
                        "other graph shape: tensor {t:?} feeds {} nodes, the paper actor is a chain (expected {what})",
                        many.len()
                    ))
                }
            };
            let n = self.nodes[i];
            self.used[i] = true;
            if n.op_type == "Identity" {
                *t = first_out(n)?;
                continue;
            }
            return Ok(n);
        }
    }

    fn konst(&self, n: &NodeProto, idx: usize, what: &str) -> Result<&Const, String> {
        let name = n
            .input
            .get(idx)
            .filter(|s| !s.is_empty())
            .ok_or_else(|| format!("{} has no {what} input", desc(n)))?;
        self.consts.get(name.as_str()).ok_or_else(|| {
            format!(
                "{}: {what} {name:?} is not a constant (weights must be initializers or Constant nodes)",
                desc(n)
            )
        })
    }

    fn floats(
        &self,
        n: &NodeProto,
        idx: usize,
        what: &str,
        dims: &[usize],
    ) -> Result<Vec<f32>, String> {
        let c = self.konst(n, idx, what)?;
        if c.dims != dims {
            return Err(format!(
                "other tensor shapes: {} {what} has shape {:?}, expected {dims:?}",
                desc(n),
                c.dims
            ));
        }
        let v = c
            .floats
            .clone()
            .ok_or_else(|| format!("{} {what} is not float32", desc(n)))?;
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(format!(
                "{} {what} has a non-finite weight ({} at flat index {i})",
                desc(n),
                v[i]
            ));
        }
        Ok(v)
    }
}

fn first_out(n: &NodeProto) -> Result<String, String> {
    n.output
        .first()
        .cloned()
        .ok_or_else(|| format!("{} has no output", desc(n)))
}

fn expect_op(n: &NodeProto, ops: &[&str], what: &str) -> Result<(), String> {
    if ops.contains(&n.op_type.as_str()) {
        Ok(())
    } else {
        Err(format!(
            "other graph shape: found {} where the paper actor has {what}",
            desc(n)
        ))
    }
}

/// Declared dims of a graph input/output (`None` for symbolic dims).
fn value_dims(v: &pb::ValueInfoProto) -> Option<Vec<Option<i64>>> {
    use pb::tensor_shape_proto::dimension::Value;
    let pb::type_proto::Value::TensorType(t) = v.r#type.as_ref()?.value.as_ref()?;
    let shape = t.shape.as_ref()?;
    Some(
        shape
            .dim
            .iter()
            .map(|d| match &d.value {
                Some(Value::DimValue(v)) => Some(*v),
                _ => None,
            })
            .collect(),
    )
}

fn elem_type(v: &pb::ValueInfoProto) -> Option<i32> {
    let pb::type_proto::Value::TensorType(t) = v.r#type.as_ref()?.value.as_ref()?;
    Some(t.elem_type)
}

/// Check a declared shape: first dim is the batch (1 or symbolic), the rest must match.
fn check_io(v: &pb::ValueInfoProto, want: &[i64], what: &str) -> Result<(), String> {
    if let Some(et) = elem_type(v) {
        if et != DataType::Float as i32 {
            return Err(format!(
                "{what} {:?} has element type {et}, expected float32",
                v.name
            ));
        }
    }
    let Some(dims) = value_dims(v) else {
        return Ok(()); // undeclared shape: the weights decide
    };
    let ok = dims.len() == want.len()
        && dims
            .iter()
            .zip(want)
            .enumerate()
            .all(|(i, (d, w))| match d {
                None => i == 0,
                Some(d) => d == w,
            });
    if !ok {
        let shown: Vec<String> = dims
            .iter()
            .map(|d| d.map(|v| v.to_string()).unwrap_or_else(|| "?".into()))
            .collect();
        return Err(format!(
            "{what} {:?} has shape [{}], expected {want:?}",
            v.name,
            shown.join(",")
        ));
    }
    Ok(())
}

/// Match the whole graph against the paper actor and extract its weights.
fn match_actor(g: &pb::GraphProto) -> Result<Box<Weights>, String> {
    let mut w = Walk::new(g)?;
    let inits: std::collections::HashSet<&str> =
        g.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs: Vec<&pb::ValueInfoProto> = g
        .input
        .iter()
        .filter(|i| !inits.contains(i.name.as_str()))
        .collect();
    if inputs.len() != 2 {
        let names: Vec<&str> = inputs.iter().map(|i| i.name.as_str()).collect();
        return Err(format!(
            "other graph shape: {} inputs {names:?}, the actor has 2 (depth, state)",
            inputs.len()
        ));
    }
    // By name when the exporter kept them, else by rank.
    let (depth_in, state_in) = {
        let by_name = |n: &str| inputs.iter().find(|i| i.name == n).copied();
        match (by_name("depth"), by_name("state")) {
            (Some(d), Some(s)) => (d, s),
            _ => {
                let rank = |v: &pb::ValueInfoProto| value_dims(v).map(|d| d.len()).unwrap_or(0);
                if rank(inputs[0]) == 4 && rank(inputs[1]) == 2 {
                    (inputs[0], inputs[1])
                } else if rank(inputs[1]) == 4 && rank(inputs[0]) == 2 {
                    (inputs[1], inputs[0])
                } else {
                    return Err(
                        "other graph shape: cannot tell the depth input from the state input (name them \"depth\" and \"state\")"
                            .into(),
                    );
                }
            }
        }
    };
    check_io(
        depth_in,
        &[1, 1, DEPTH_H as i64, DEPTH_W as i64],
        "depth input",
    )?;
    check_io(state_in, &[1, STATE_LEN as i64], "state input")?;
    if g.output.len() != 1 {
        return Err(format!(
            "other graph shape: {} outputs, the actor has 1 (action)",
            g.output.len()
        ));
    }
    let n_out = value_dims(&g.output[0])
        .and_then(|d| d.get(1).copied().flatten())
        .unwrap_or(0);
    let set = match n_out {
        2 => ActionSet::HeightHold,
        3 => ActionSet::Full,
        // Undeclared width: the 3-action layout, which the last layer's weights must fit.
        0 => ActionSet::Full,
        n => {
            return Err(format!(
                "output {:?} is {n} wide: the firmware flies 2 actions (v_xy, yaw_rate) or 3 (v_xy, v_z, yaw_rate)",
                g.output[0].name
            ))
        }
    };
    check_io(&g.output[0], &[1, set.len() as i64], "output")?;

    let mut cur = depth_in.name.clone();
    let mut conv_w: Vec<Vec<f32>> = Vec::new();
    let mut conv_b: Vec<Vec<f32>> = Vec::new();
    let sizes = [
        (DEPTH_H, DEPTH_W),
        (DEPTH_H / 2, DEPTH_W / 2),
        (CAM_H, CAM_W),
    ];
    for (block, &(h, wd)) in sizes.iter().enumerate() {
        let cin = if block == 0 { 1 } else { C };
        let n = w.next(&mut cur, &format!("conv {}", block + 1))?;
        expect_op(
            n,
            &["Conv"],
            &format!("conv {} (3x3, 8 channels)", block + 1),
        )?;
        let ks = attr_ints(n, "kernel_shape").unwrap_or_else(|| vec![3, 3]);
        let pads = attr_ints(n, "pads").unwrap_or_else(|| vec![0, 0, 0, 0]);
        let strides = attr_ints(n, "strides").unwrap_or_else(|| vec![1, 1]);
        let dil = attr_ints(n, "dilations").unwrap_or_else(|| vec![1, 1]);
        let group = attr_i(n, "group", 1);
        let auto_pad = attr(n, "auto_pad")
            .map(|a| String::from_utf8_lossy(&a.s).into_owned())
            .unwrap_or_default();
        let pad_ok = pads == [1, 1, 1, 1]
            || ((auto_pad == "SAME_UPPER" || auto_pad == "SAME_LOWER")
                && pads.iter().all(|&p| p == 0));
        if ks != [3, 3] || !pad_ok || strides != [1, 1] || dil != [1, 1] || group != 1 {
            return Err(format!(
                "other graph shape: {} has kernel {ks:?} pads {pads:?} strides {strides:?} dilations {dil:?} group {group}, expected 3x3, pad 1, stride 1",
                desc(n)
            ));
        }
        if n.input.first() != Some(&cur) {
            return Err(format!(
                "other graph shape: {} does not take {cur:?} as data",
                desc(n)
            ));
        }
        conv_w.push(w.floats(n, 1, "weight", &[C, cin, 3, 3])?);
        conv_b.push(if n.input.get(2).is_some_and(|s| !s.is_empty()) {
            w.floats(n, 2, "bias", &[C])?
        } else {
            vec![0.0; C]
        });
        cur = first_out(n)?;
        let n = w.next(&mut cur, "Relu")?;
        expect_op(n, &["Relu"], &format!("the ReLU of conv {}", block + 1))?;
        cur = first_out(n)?;
        let n = w.next(&mut cur, "MaxPool")?;
        expect_op(
            n,
            &["MaxPool"],
            &format!("max-pool {} (2x2 stride 2)", block + 1),
        )?;
        let ks = attr_ints(n, "kernel_shape").unwrap_or_default();
        let strides = attr_ints(n, "strides").unwrap_or_else(|| vec![1, 1]);
        let pads = attr_ints(n, "pads").unwrap_or_else(|| vec![0, 0, 0, 0]);
        let dil = attr_ints(n, "dilations").unwrap_or_else(|| vec![1, 1]);
        let ceil = attr_i(n, "ceil_mode", 0);
        let auto_pad = attr(n, "auto_pad")
            .map(|a| String::from_utf8_lossy(&a.s).into_owned())
            .unwrap_or_default();
        if ks != [2, 2]
            || strides != [2, 2]
            || pads.iter().any(|&p| p != 0)
            || dil != [1, 1]
            || !(auto_pad.is_empty() || auto_pad == "NOTSET")
        {
            return Err(format!(
                "other graph shape: {} has kernel {ks:?} strides {strides:?} pads {pads:?}, expected 2x2 stride 2 no padding",
                desc(n)
            ));
        }
        // Output size must be the ceil one (equal to floor when the size is even).
        let out = |s: usize| if ceil != 0 { s.div_ceil(2) } else { s / 2 };
        if out(h) != h.div_ceil(2) || out(wd) != wd.div_ceil(2) {
            return Err(format!(
                "other graph shape: {} pools {h}x{wd} to {}x{} (ceil_mode {ceil}), the paper actor pools to {}x{} (ceil_mode 1)",
                desc(n),
                out(h),
                out(wd),
                h.div_ceil(2),
                wd.div_ceil(2)
            ));
        }
        if n.output.len() > 1 && n.output[1..].iter().any(|o| !o.is_empty()) {
            return Err(format!(
                "other graph shape: {} also outputs indices",
                desc(n)
            ));
        }
        cur = first_out(n)?;
    }

    // Global average pool: GlobalAveragePool, or ReduceMean over H, W; then flatten to [1, 8].
    let n = w.next(&mut cur, "global average pool")?;
    expect_op(
        n,
        &["GlobalAveragePool", "ReduceMean", "AveragePool"],
        "global average pooling",
    )?;
    let mut shape: Vec<i64> = match n.op_type.as_str() {
        "GlobalAveragePool" => vec![1, C as i64, 1, 1],
        "AveragePool" => {
            let ks = attr_ints(n, "kernel_shape").unwrap_or_default();
            let pads = attr_ints(n, "pads").unwrap_or_else(|| vec![0, 0, 0, 0]);
            if ks != [(CAM_H / 2) as i64, CAM_W.div_ceil(2) as i64] || pads.iter().any(|&p| p != 0)
            {
                return Err(format!(
                    "other graph shape: {} has kernel {ks:?}, expected a global 10x13 average",
                    desc(n)
                ));
            }
            vec![1, C as i64, 1, 1]
        }
        _ => {
            let axes: Vec<i64> = if n.input.get(1).is_some_and(|s| !s.is_empty()) {
                w.konst(n, 1, "axes")?
                    .ints
                    .clone()
                    .ok_or_else(|| format!("{} axes are not integers", desc(n)))?
            } else {
                attr_ints(n, "axes").unwrap_or_default()
            };
            let mut axes: Vec<i64> = axes
                .iter()
                .map(|&a| if a < 0 { a + 4 } else { a })
                .collect();
            axes.sort_unstable();
            if axes != [2, 3] {
                return Err(format!(
                    "other graph shape: {} averages over axes {axes:?}, expected the spatial axes [2, 3]",
                    desc(n)
                ));
            }
            if attr_i(n, "keepdims", 1) != 0 {
                vec![1, C as i64, 1, 1]
            } else {
                vec![1, C as i64]
            }
        }
    };
    cur = first_out(n)?;
    let mut n = w.next(&mut cur, "Concat")?;
    while n.op_type != "Concat" {
        shape = reshape_like(&w, n, &shape)?;
        cur = first_out(n)?;
        n = w.next(&mut cur, "Concat")?;
    }
    if shape != [1, C as i64] {
        return Err(format!(
            "other graph shape: the CNN features reach the concat as {shape:?}, expected [1, 8]"
        ));
    }
    let concat = n;
    // The state path: the state input, through shape-only nodes, into the same Concat.
    let mut scur = state_in.name.clone();
    let mut sshape = vec![1i64, STATE_LEN as i64];
    loop {
        let cons: Vec<usize> = w
            .consumers
            .get(scur.as_str())
            .cloned()
            .unwrap_or_default()
            .into_iter()
            .filter(|&i| !w.used[i] || std::ptr::eq(w.nodes[i], concat))
            .collect();
        let [i] = cons.as_slice() else {
            return Err(format!(
                "other graph shape: the state input feeds {} nodes, expected only the concat",
                cons.len()
            ));
        };
        let sn = w.nodes[*i];
        if std::ptr::eq(sn, concat) {
            break;
        }
        w.used[*i] = true;
        if sn.op_type != "Identity" {
            sshape = reshape_like(&w, sn, &sshape)?;
        }
        scur = first_out(sn)?;
    }
    if sshape != [1, STATE_LEN as i64] {
        return Err(format!(
            "other graph shape: the state reaches the concat as {sshape:?}, expected [1, 6]"
        ));
    }
    let axis = attr_i(concat, "axis", 1);
    if !(axis == 1 || axis == -1) || concat.input != [cur.clone(), scur.clone()] {
        return Err(format!(
            "other graph shape: {} must join [CNN features, state] on axis 1 (found inputs {:?}, axis {axis})",
            desc(concat),
            concat.input
        ));
    }
    cur = first_out(concat)?;

    let mut fc_w: Vec<Vec<f32>> = Vec::new();
    let mut fc_b: Vec<Vec<f32>> = Vec::new();
    for (i, (fin, fout)) in [
        (HEAD_INPUTS, HIDDEN1),
        (HIDDEN1, HIDDEN2),
        (HIDDEN2, set.len()),
    ]
    .into_iter()
    .enumerate()
    {
        let (wt, b) = linear(&mut w, &mut cur, fin, fout, i + 1)?;
        fc_w.push(wt);
        fc_b.push(b);
        let n = w.next(&mut cur, if i < 2 { "Relu" } else { "Tanh" })?;
        expect_op(
            n,
            &[if i < 2 { "Relu" } else { "Tanh" }],
            if i < 2 { "a ReLU" } else { "the output Tanh" },
        )?;
        cur = first_out(n)?;
    }
    // Trailing Identity nodes up to the graph output.
    if cur != g.output[0].name {
        let n = w.next(&mut cur, "the graph output")?;
        return Err(format!(
            "other graph shape: {} after the output Tanh",
            desc(n)
        ));
    }
    if let Some(i) = w.used.iter().position(|u| !u) {
        return Err(format!(
            "other graph shape: {} is not part of the paper actor",
            desc(w.nodes[i])
        ));
    }

    let mut out = Box::new(Weights {
        conv1_w: [[0.0; C]; TAPS],
        conv1_b: [0.0; C],
        conv2_w: [[[0.0; C]; C]; TAPS],
        conv2_b: [0.0; C],
        conv3_w: [[[0.0; C]; C]; TAPS],
        conv3_b: [0.0; C],
        fc1_w: [[0.0; HEAD_INPUTS]; HIDDEN1],
        fc1_b: [0.0; HIDDEN1],
        fc2_w: [[0.0; HIDDEN1]; HIDDEN2],
        fc2_b: [0.0; HIDDEN2],
        fc3_w: [[0.0; HIDDEN2]; MAX_ACTIONS],
        fc3_b: [0.0; MAX_ACTIONS],
        set,
    });
    // ONNX conv weight is [out][in][ky][kx].
    for co in 0..C {
        for t in 0..TAPS {
            out.conv1_w[t][co] = conv_w[0][co * TAPS + t];
        }
        for ci in 0..C {
            for t in 0..TAPS {
                out.conv2_w[t][ci][co] = conv_w[1][(co * C + ci) * TAPS + t];
                out.conv3_w[t][ci][co] = conv_w[2][(co * C + ci) * TAPS + t];
            }
        }
    }
    out.conv1_b.copy_from_slice(&conv_b[0]);
    out.conv2_b.copy_from_slice(&conv_b[1]);
    out.conv3_b.copy_from_slice(&conv_b[2]);
    for (o, row) in out.fc1_w.iter_mut().enumerate() {
        row.copy_from_slice(&fc_w[0][o * HEAD_INPUTS..(o + 1) * HEAD_INPUTS]);
    }
    for (o, row) in out.fc2_w.iter_mut().enumerate() {
        row.copy_from_slice(&fc_w[1][o * HIDDEN1..(o + 1) * HIDDEN1]);
    }
    for (o, row) in out.fc3_w.iter_mut().enumerate().take(set.len()) {
        row.copy_from_slice(&fc_w[2][o * HIDDEN2..(o + 1) * HIDDEN2]);
    }
    out.fc1_b.copy_from_slice(&fc_b[0]);
    out.fc2_b.copy_from_slice(&fc_b[1]);
    out.fc3_b[..set.len()].copy_from_slice(&fc_b[2]);
    Ok(out)
}

/// Shape-only nodes allowed between the pooled features and the concat (and on the state
/// path): Flatten, Reshape, Squeeze. Returns the new shape; anything else is refused.
fn reshape_like(w: &Walk<'_>, n: &NodeProto, shape: &[i64]) -> Result<Vec<i64>, String> {
    let total: i64 = shape.iter().product();
    match n.op_type.as_str() {
        "Flatten" => {
            let mut axis = attr_i(n, "axis", 1);
            if axis < 0 {
                axis += shape.len() as i64;
            }
            let axis = axis.clamp(0, shape.len() as i64) as usize;
            let a: i64 = shape[..axis].iter().product();
            Ok(vec![a, total / a.max(1)])
        }
        "Reshape" => {
            let spec = w
                .konst(n, 1, "shape")?
                .ints
                .clone()
                .ok_or_else(|| format!("{} shape is not integers", desc(n)))?;
            let allowzero = attr_i(n, "allowzero", 0) != 0;
            let mut out = Vec::with_capacity(spec.len());
            let mut infer = None;
            for (i, &s) in spec.iter().enumerate() {
                match s {
                    0 if !allowzero => out.push(*shape.get(i).ok_or_else(|| {
                        format!("{} copies dim {i} of a rank-{} tensor", desc(n), shape.len())
                    })?),
                    -1 => {
                        infer = Some(i);
                        out.push(1);
                    }
                    s if s >= 0 => out.push(s),
                    s => return Err(format!("{} has shape entry {s}", desc(n))),
                }
            }
            // Checked: a model's shape entries are untrusted (i64::MAX-sized ones overflowed).
            let known = out
                .iter()
                .try_fold(1i64, |a, &d| a.checked_mul(d))
                .ok_or_else(|| format!("{} reshapes to an impossible size {spec:?}", desc(n)))?;
            if let Some(i) = infer {
                if known == 0 || total % known != 0 {
                    return Err(format!("{} cannot reshape {shape:?} to {spec:?}", desc(n)));
                }
                out[i] = total / known;
            } else if known != total {
                return Err(format!("{} cannot reshape {shape:?} to {spec:?}", desc(n)));
            }
            Ok(out)
        }
        "Squeeze" => {
            let axes: Vec<i64> = if n.input.get(1).is_some_and(|s| !s.is_empty()) {
                w.konst(n, 1, "axes")?.ints.clone().unwrap_or_default()
            } else {
                attr_ints(n, "axes").unwrap_or_default()
            };
            let r = shape.len() as i64;
            let axes: Vec<usize> = axes
                .iter()
                .map(|&a| (if a < 0 { a + r } else { a }) as usize)
                .collect();
            Ok(shape
                .iter()
                .enumerate()
                .filter(|(i, &d)| if axes.is_empty() { d != 1 } else { !axes.contains(i) })
                .map(|(_, &d)| d)
                .collect())
        }
        _ => Err(format!(
            "other graph shape: found {} where the paper actor concatenates the CNN features with the state",
            desc(n)
        )),
    }
}

/// One fully connected layer: `Gemm`, or `MatMul` (+ `Add`). Returns (`[out][in]`, bias).
fn linear(
    w: &mut Walk<'_>,
    cur: &mut String,
    fin: usize,
    fout: usize,
    layer: usize,
) -> Result<(Vec<f32>, Vec<f32>), String> {
    let what = format!("linear layer {layer} ({fin} -> {fout})");
    let n = w.next(cur, &what)?;
    expect_op(n, &["Gemm", "MatMul"], &what)?;
    if n.input.first() != Some(cur) {
        return Err(format!(
            "other graph shape: {} does not take {cur:?} as its first input",
            desc(n)
        ));
    }
    let transpose = |v: &[f32], rows: usize, cols: usize| -> Vec<f32> {
        let mut t = vec![0.0; v.len()];
        for r in 0..rows {
            for c in 0..cols {
                t[c * rows + r] = v[r * cols + c];
            }
        }
        t
    };
    if n.op_type == "Gemm" {
        if attr_i(n, "transA", 0) != 0 {
            return Err(format!(
                "other graph shape: {} transposes its input",
                desc(n)
            ));
        }
        let alpha = attr_f(n, "alpha", 1.0);
        let beta = attr_f(n, "beta", 1.0);
        let mut wt = if attr_i(n, "transB", 0) != 0 {
            w.floats(n, 1, "weight", &[fout, fin])?
        } else {
            transpose(&w.floats(n, 1, "weight", &[fin, fout])?, fin, fout)
        };
        let mut b = if n.input.get(2).is_some_and(|s| !s.is_empty()) {
            let c = w.konst(n, 2, "bias")?;
            if c.dims != [fout] && c.dims != [1, fout] {
                return Err(format!(
                    "other tensor shapes: {} bias has shape {:?}, expected [{fout}]",
                    desc(n),
                    c.dims
                ));
            }
            w.floats(n, 2, "bias", &c.dims.clone())?
        } else {
            vec![0.0; fout]
        };
        if alpha != 1.0 {
            wt.iter_mut().for_each(|v| *v *= alpha);
        }
        if beta != 1.0 {
            b.iter_mut().for_each(|v| *v *= beta);
        }
        *cur = first_out(n)?;
        return Ok((wt, b));
    }
    // MatMul(x, W[in, out]) then optionally Add(bias).
    let wt = transpose(&w.floats(n, 1, "weight", &[fin, fout])?, fin, fout);
    *cur = first_out(n)?;
    let save = cur.clone();
    let cons: Vec<usize> = w
        .consumers
        .get(cur.as_str())
        .cloned()
        .unwrap_or_default()
        .into_iter()
        .filter(|&i| !w.used[i])
        .collect();
    if let [i] = cons.as_slice() {
        let a = w.nodes[*i];
        if a.op_type == "Add" {
            w.used[*i] = true;
            let other = if a.input.first() == Some(&save) { 1 } else { 0 };
            let c = w.konst(a, other, "bias")?;
            if c.dims != [fout] && c.dims != [1, fout] {
                return Err(format!(
                    "other tensor shapes: {} bias has shape {:?}, expected [{fout}]",
                    desc(a),
                    c.dims
                ));
            }
            let b = w.floats(a, other, "bias", &c.dims.clone())?;
            *cur = first_out(a)?;
            return Ok((wt, b));
        }
    }
    Ok((wt, vec![0.0; fout]))
}
