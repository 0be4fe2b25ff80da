//! Reading the paper's actor out of an ONNX file: walk the graph node by node, accept the
//! shapes both PyTorch exporters produce, refuse anything else with a message that says
//! what differs, and copy the weights into fixed-size arrays.
//!
//! `prost` only decodes the protobuf here ([`crate::onnx_pb`]); the graph is matched by hand so that a model
//! which would *run* but is not the network the firmware computes (an extra layer, another
//! pool, a transposed input) is refused at load instead of silently mis-explained.

use std::path::Path;

use prost::Message;

use crate::onnx_pb::{self as pb, ModelProto, NodeProto};

use crate::kernels::WinoWeights;
use crate::model::{ActionSet, ModelError, ModelMeta, META_KEY};
use crate::MAX_ACTIONS;

mod actor;
mod graph;

use crate::{
    DepthImage, CAM_H, CAM_W, CNN_FEATURES, DEPTH_H, DEPTH_LEN, DEPTH_W, HEAD_INPUTS, HIDDEN1,
    HIDDEN2, STATE_LEN,
};
use actor::match_actor;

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
    /// conv2 and conv3 in Winograd form ([`crate::kernels::wino_weights`]), for the
    /// kernels that run the forward convs that way.
    pub conv2_u: WinoWeights,
    pub conv3_u: WinoWeights,
    /// fc1 `[out][in]`.
    pub fc1_w: [[f32; HEAD_INPUTS]; HIDDEN1],
    pub fc1_b: [f32; HIDDEN1],
    pub fc2_w: [[f32; HIDDEN1]; HIDDEN2],
    pub fc2_b: [f32; HIDDEN2],
    /// fc3 `[out][in]`: rows past the model's action count stay zero.
    pub fc3_w: [[f32; HIDDEN2]; MAX_ACTIONS],
    pub fc3_b: [f32; MAX_ACTIONS],
    /// A fixed per-pixel factor on the depth input (`Mul` in front of conv 1), when the
    /// model has one: it lets the global-average-pooled features tell image regions apart.
    pub depth_gain: Option<Box<DepthImage>>,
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
