//! `xnav explain`: the policy's actions and their explanation for given inputs, as JSON.
//!
//! Input `{"depth": T, "state": T}` or `{"cases": [{"depth": T, "state": T}, ...]}`, a
//! tensor T being `{"shape": [...], "data": [...]}` in network units; output
//! `{"results": [...]}` (the command-line contract; attribution tensors output index first).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Serialize;
use serde_json::Value;
use xnav_policy::{
    DepthImage, Explanation, PixelExplanation, Policy, StateVec, CAM_H, CAM_LEN, CAM_W, DEPTH_H,
    DEPTH_LEN, DEPTH_W, HEAD_INPUTS, MAX_ACTIONS, STATE_LEN,
};

/// Arguments of `xnav explain`.
#[derive(clap::Args)]
pub struct Args {
    /// The ONNX actor (metadata embedded or in a `.xnav.json` sidecar; a plain export
    /// without metadata loads with the paper's scaling assumed, and then needs
    /// `--reference`).
    #[arg(long)]
    model: PathBuf,
    /// Input JSON: `{"depth": T, "state": T}` or `{"cases": [...]}`; `-` reads stdin.
    #[arg(long)]
    input: PathBuf,
    /// DeepSHAP reference `{"depth": T, "state": T}` (default: the model's own).
    #[arg(long)]
    reference: Option<PathBuf>,
    /// Also print pixel-level attributions (`depth_shap`, `state_shap`).
    #[arg(long)]
    pixels: bool,
    /// Also print exact head Shapley values over all 2^14 coalitions of the head inputs
    /// (`exact_head_shapley`, absent inputs at the reference's value).
    #[arg(long)]
    exact: bool,
}

/// A tensor as printed: shape and flat row-major data.
#[derive(Serialize)]
struct Tensor {
    shape: Vec<usize>,
    data: Vec<f32>,
}

impl Tensor {
    fn new(shape: &[usize], data: impl IntoIterator<Item = f32>) -> Tensor {
        Tensor {
            shape: shape.to_vec(),
            data: data.into_iter().collect(),
        }
    }
}

#[derive(Serialize)]
struct CaseOut {
    action: Vec<f32>,
    reference_action: Vec<f32>,
    head_features: [f32; HEAD_INPUTS],
    head_shap: Tensor,
    shap_cam: Tensor,
    text: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    depth_shap: Option<Tensor>,
    #[serde(skip_serializing_if = "Option::is_none")]
    state_shap: Option<Tensor>,
    #[serde(skip_serializing_if = "Option::is_none")]
    exact_head_shapley: Option<Tensor>,
}

#[derive(Serialize)]
struct Output {
    results: Vec<CaseOut>,
}

/// One input: depth and state in network units.
pub struct Case {
    /// Depth, row-major 80x100.
    pub depth: Box<DepthImage>,
    /// State features.
    pub state: StateVec,
}

fn read_json(path: &Path, what: &str) -> Result<Value> {
    let text = if path.as_os_str() == "-" {
        let mut t = String::new();
        std::io::Read::read_to_string(&mut std::io::stdin(), &mut t)
            .with_context(|| format!("cannot read {what} from stdin"))?;
        t
    } else {
        std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {what} file {}", path.display()))?
    };
    serde_json::from_str(&text)
        .with_context(|| format!("{what} file {} is not valid JSON", path.display()))
}

/// Parse `{"shape": [...], "data": [...]}`; returns (shape, data).
fn tensor(v: &Value, what: &str) -> Result<(Vec<usize>, Vec<f32>)> {
    let obj = v.as_object().with_context(|| {
        format!("{what} must be an object {{\"shape\": [...], \"data\": [...]}}")
    })?;
    let shape = obj
        .get("shape")
        .with_context(|| format!("{what} has no \"shape\""))?
        .as_array()
        .with_context(|| format!("{what}.shape must be an array"))?
        .iter()
        .map(|d| {
            d.as_u64()
                .map(|d| d as usize)
                .with_context(|| format!("{what}.shape has {d}, not a non-negative integer"))
        })
        .collect::<Result<Vec<usize>>>()?;
    let data = obj
        .get("data")
        .with_context(|| format!("{what} has no \"data\""))?
        .as_array()
        .with_context(|| format!("{what}.data must be an array"))?;
    let mut out = Vec::with_capacity(data.len());
    for (i, d) in data.iter().enumerate() {
        let f = d
            .as_f64()
            .with_context(|| format!("{what}.data[{i}] is {d}, not a number"))?;
        let f32v = f as f32;
        if !f32v.is_finite() {
            bail!("{what}.data[{i}] = {f} is not a finite float32");
        }
        out.push(f32v);
    }
    let n: usize = shape.iter().product();
    if n != out.len() {
        bail!(
            "{what} has shape {shape:?} ({n} values) but {} data values",
            out.len()
        );
    }
    Ok((shape, out))
}

fn in_unit_range(data: &[f32], what: &str) -> Result<()> {
    if let Some(i) = data.iter().position(|v| !(0.0..=1.0).contains(v)) {
        bail!(
            "{what}.data[{i}] = {} is outside 0..1 (network units)",
            data[i]
        );
    }
    Ok(())
}

/// Parse one `{"depth": T, "state": T}` object.
pub fn case(v: &Value, what: &str) -> Result<Case> {
    let obj = v
        .as_object()
        .with_context(|| format!("{what} must be an object with \"depth\" and \"state\""))?;
    let dv = obj
        .get("depth")
        .with_context(|| format!("{what} has no \"depth\""))?;
    let sv = obj
        .get("state")
        .with_context(|| format!("{what} has no \"state\""))?;
    let (dshape, ddata) = tensor(dv, &format!("{what}.depth"))?;
    let ok_depth = [
        vec![DEPTH_H, DEPTH_W],
        vec![1, DEPTH_H, DEPTH_W],
        vec![1, 1, DEPTH_H, DEPTH_W],
    ];
    if !ok_depth.contains(&dshape) {
        bail!("{what}.depth has shape {dshape:?}, expected [80,100], [1,80,100] or [1,1,80,100]");
    }
    in_unit_range(&ddata, &format!("{what}.depth"))?;
    let (sshape, sdata) = tensor(sv, &format!("{what}.state"))?;
    if sshape != [STATE_LEN] && sshape != [1, STATE_LEN] {
        bail!("{what}.state has shape {sshape:?}, expected [6] or [1,6]");
    }
    in_unit_range(&sdata, &format!("{what}.state"))?;
    let mut depth = Box::new([0.0f32; DEPTH_LEN]);
    depth.copy_from_slice(&ddata);
    let mut state = [0.0f32; STATE_LEN];
    state.copy_from_slice(&sdata);
    Ok(Case { depth, state })
}

/// Parse an input document: one case or `{"cases": [...]}`.
pub fn cases(v: &Value, what: &str) -> Result<Vec<Case>> {
    if let Some(list) = v.get("cases") {
        let list = list
            .as_array()
            .with_context(|| format!("{what}: \"cases\" must be an array"))?;
        if list.is_empty() {
            bail!("{what}: \"cases\" is empty");
        }
        list.iter()
            .enumerate()
            .map(|(i, c)| case(c, &format!("{what}: cases[{i}]")))
            .collect()
    } else {
        Ok(vec![case(v, what)?])
    }
}

/// `xnav explain`.
pub fn run(args: Args) -> Result<()> {
    let input = read_json(&args.input, "input")?;
    let cases = cases(&input, "input")?;
    let reference = match &args.reference {
        Some(p) => Some(case(&read_json(p, "reference")?, "reference")?),
        None => None,
    };
    let (mut policy, note) = Policy::load_allow_plain(&args.model)?;
    if let Some(note) = &note {
        eprintln!("xnav: {note}");
        if reference.is_none() {
            bail!(
                "{}: a model without xnav metadata has no reference input: give --reference FILE ({{\"depth\": T, \"state\": T}})",
                args.model.display()
            );
        }
    }
    if let Some(r) = &reference {
        policy.set_reference(&r.depth, &r.state);
    }
    let n = policy.action_set().len();
    let mut e = Explanation::new();
    let mut px = PixelExplanation::new();
    let mut exact = args.exact.then(|| policy.exact_head_shapley());
    let href = policy.reference_head_features();
    let mut phi = [[0.0f32; HEAD_INPUTS]; MAX_ACTIONS];
    let mut results = Vec::with_capacity(cases.len());
    for c in &cases {
        policy.explain(&c.depth, &c.state, &mut e);
        let (depth_shap, state_shap) = if args.pixels {
            policy.explain_pixels(&c.depth, &c.state, &mut px);
            (
                Some(Tensor::new(
                    &[n, DEPTH_H, DEPTH_W],
                    px.depth_shap[..n].iter().flatten().copied(),
                )),
                Some(Tensor::new(
                    &[n, STATE_LEN],
                    px.state_shap[..n].iter().flatten().copied(),
                )),
            )
        } else {
            (None, None)
        };
        let exact_head_shapley = exact.as_mut().map(|x| {
            x.explain(&e.head_features, &href, &mut phi);
            Tensor::new(&[n, HEAD_INPUTS], phi[..n].iter().flatten().copied())
        });
        results.push(CaseOut {
            action: e.action[..n].to_vec(),
            reference_action: e.reference_action[..n].to_vec(),
            head_features: e.head_features,
            head_shap: Tensor::new(
                &[n, HEAD_INPUTS],
                e.head_shap[..n].iter().flatten().copied(),
            ),
            shap_cam: Tensor::new(
                &[n, CAM_H, CAM_W],
                e.shap_cam[..n]
                    .iter()
                    .flat_map(|r| r[..CAM_LEN].iter().copied()),
            ),
            text: e.text.as_str().to_owned(),
            depth_shap,
            state_shap,
            exact_head_shapley,
        });
    }
    let out = serde_json::to_string(&Output { results }).context("serialising the output")?;
    println!("{out}");
    Ok(())
}
