//! The paper's actor matched node by node (both PyTorch exporters' shapes), its weights
//! copied into the kernels' layout.

use super::graph::*;
use super::*;
use crate::kernels::{wino_weights, WINO_POS};

/// Match the whole graph against the paper actor and extract its weights: the inputs and
/// the output, the optional depth gain, three conv blocks, the global average pool, the
/// concat with the state, the three linear layers; a node left over is refused.
pub(super) fn match_actor(g: &pb::GraphProto) -> Result<Box<Weights>, String> {
    let mut w = Walk::new(g)?;
    let (depth_in, state_in, set) = match_io(g)?;
    let mut cur = depth_in.name.clone();
    let depth_gain = match_depth_gain(&mut w, &mut cur)?;
    let mut conv_w: Vec<Vec<f32>> = Vec::new();
    let mut conv_b: Vec<Vec<f32>> = Vec::new();
    let sizes = [
        (DEPTH_H, DEPTH_W),
        (DEPTH_H / 2, DEPTH_W / 2),
        (CAM_H, CAM_W),
    ];
    for (block, &(h, wd)) in sizes.iter().enumerate() {
        let (wt, b) = conv_block(&mut w, &mut cur, block, h, wd)?;
        conv_w.push(wt);
        conv_b.push(b);
    }
    let concat = pool_to_concat(&mut w, &mut cur)?;
    let scur = state_path(&mut w, state_in, concat)?;
    let axis = attr_i(concat, "axis", 1);
    if !(axis == 1 || axis == -1) || concat.input != [cur.clone(), scur] {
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
    Ok(pack_weights(
        &conv_w, &conv_b, &fc_w, &fc_b, depth_gain, set,
    ))
}

/// The graph's data inputs (depth, state: by name when the exporter kept them, else by
/// rank) and its one output, whose width says the action set.
fn match_io(
    g: &pb::GraphProto,
) -> Result<(&pb::ValueInfoProto, &pb::ValueInfoProto, ActionSet), String> {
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
    Ok((depth_in, state_in, set))
}

/// Conv block `block` (0-based) on an `h` x `wd` input: a 3x3 'same' Conv with 8 output
/// channels, its ReLU and a 2x2 stride-2 ceil-mode MaxPool; returns the conv's weight
/// (ONNX `[out][in][ky][kx]`) and bias (zeros when the file has none).
fn conv_block(
    w: &mut Walk<'_>,
    cur: &mut String,
    block: usize,
    h: usize,
    wd: usize,
) -> Result<(Vec<f32>, Vec<f32>), String> {
    let cin = if block == 0 { 1 } else { C };
    let n = w.next(cur, &format!("conv {}", block + 1))?;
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
        || ((auto_pad == "SAME_UPPER" || auto_pad == "SAME_LOWER") && pads.iter().all(|&p| p == 0));
    if ks != [3, 3] || !pad_ok || strides != [1, 1] || dil != [1, 1] || group != 1 {
        return Err(format!(
            "other graph shape: {} has kernel {ks:?} pads {pads:?} strides {strides:?} dilations {dil:?} group {group}, expected 3x3, pad 1, stride 1",
            desc(n)
        ));
    }
    if n.input.first() != Some(&*cur) {
        return Err(format!(
            "other graph shape: {} does not take {cur:?} as data",
            desc(n)
        ));
    }
    let weight = w.floats(n, 1, "weight", &[C, cin, 3, 3])?;
    let bias = if n.input.get(2).is_some_and(|s| !s.is_empty()) {
        w.floats(n, 2, "bias", &[C])?
    } else {
        vec![0.0; C]
    };
    *cur = first_out(n)?;
    let n = w.next(cur, "Relu")?;
    expect_op(n, &["Relu"], &format!("the ReLU of conv {}", block + 1))?;
    *cur = first_out(n)?;
    let n = w.next(cur, "MaxPool")?;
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
    *cur = first_out(n)?;
    Ok((weight, bias))
}

/// The global average pool (GlobalAveragePool, a global AveragePool or ReduceMean over H,
/// W) and the shape-only nodes after it, up to the Concat it feeds, which is returned; the
/// features must reach it as `[1, 8]`.
fn pool_to_concat<'a>(w: &mut Walk<'a>, cur: &mut String) -> Result<&'a NodeProto, String> {
    let n = w.next(cur, "global average pool")?;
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
    *cur = first_out(n)?;
    let mut n = w.next(cur, "Concat")?;
    while n.op_type != "Concat" {
        shape = reshape_like(w, n, &shape)?;
        *cur = first_out(n)?;
        n = w.next(cur, "Concat")?;
    }
    if shape != [1, C as i64] {
        return Err(format!(
            "other graph shape: the CNN features reach the concat as {shape:?}, expected [1, 8]"
        ));
    }
    Ok(n)
}

/// The state path: from the state input through shape-only nodes into `concat`, arriving
/// as `[1, 6]`; returns the tensor name that enters the concat.
fn state_path(
    w: &mut Walk<'_>,
    state_in: &pb::ValueInfoProto,
    concat: &NodeProto,
) -> Result<String, String> {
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
            sshape = reshape_like(w, sn, &sshape)?;
        }
        scur = first_out(sn)?;
    }
    if sshape != [1, STATE_LEN as i64] {
        return Err(format!(
            "other graph shape: the state reaches the concat as {sshape:?}, expected [1, 6]"
        ));
    }
    Ok(scur)
}

/// The matched weights in the kernels' layout (conv taps first, Winograd transforms of
/// conv 2 and 3, linear rows as PyTorch's `[out][in]`).
fn pack_weights(
    conv_w: &[Vec<f32>],
    conv_b: &[Vec<f32>],
    fc_w: &[Vec<f32>],
    fc_b: &[Vec<f32>],
    depth_gain: Option<Box<DepthImage>>,
    set: ActionSet,
) -> Box<Weights> {
    let mut out = Box::new(Weights {
        conv1_w: [[0.0; C]; TAPS],
        conv1_b: [0.0; C],
        conv2_w: [[[0.0; C]; C]; TAPS],
        conv2_b: [0.0; C],
        conv3_w: [[[0.0; C]; C]; TAPS],
        conv3_b: [0.0; C],
        conv2_u: [[[0.0; C]; C]; WINO_POS],
        conv3_u: [[[0.0; C]; C]; WINO_POS],
        fc1_w: [[0.0; HEAD_INPUTS]; HIDDEN1],
        fc1_b: [0.0; HIDDEN1],
        fc2_w: [[0.0; HIDDEN1]; HIDDEN2],
        fc2_b: [0.0; HIDDEN2],
        fc3_w: [[0.0; HIDDEN2]; MAX_ACTIONS],
        fc3_b: [0.0; MAX_ACTIONS],
        depth_gain,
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
    out.conv2_u = wino_weights(&out.conv2_w);
    out.conv3_u = wino_weights(&out.conv3_w);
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
    out
}

/// Shape-only nodes allowed between the pooled features and the concat (and on the state
/// path): Flatten, Reshape, Squeeze. Returns the new shape; anything else is refused.
pub(super) fn reshape_like(w: &Walk<'_>, n: &NodeProto, shape: &[i64]) -> Result<Vec<i64>, String> {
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
pub(super) fn linear(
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

/// An optional `Mul(depth, gain)` in front of conv 1, `gain` a constant `[1,1,80,100]` (or
/// `[80,100]`) tensor of finite values: a fixed per-pixel factor on the network's input.
/// Anything else consuming the depth input is left for the conv matcher to refuse.
fn match_depth_gain(w: &mut Walk<'_>, cur: &mut String) -> Result<Option<Box<DepthImage>>, String> {
    let cons = w.consumers.get(cur.as_str()).cloned().unwrap_or_default();
    let [i] = cons.as_slice() else {
        return Ok(None);
    };
    let n = w.nodes[*i];
    if n.op_type != "Mul" {
        return Ok(None);
    }
    let other = match n.input.as_slice() {
        [a, _] if a == cur.as_str() => 1,
        [a, b] if b == cur.as_str() && a != b => 0,
        _ => {
            return Err(format!(
                "other graph shape: {} on the depth input is not depth x a constant",
                desc(n)
            ))
        }
    };
    // One factor per pixel, as [1, 1, 80, 100] or [80, 100].
    let want: &[usize] = if w.konst(n, other, "depth gain")?.dims.len() == 2 {
        &[DEPTH_H, DEPTH_W]
    } else {
        &[1, 1, DEPTH_H, DEPTH_W]
    };
    let v = w.floats(n, other, "depth gain", want)?;
    let mut g = Box::new([0.0f32; DEPTH_LEN]);
    g.copy_from_slice(&v);
    w.used[*i] = true;
    *cur = first_out(n)?;
    Ok(Some(g))
}
