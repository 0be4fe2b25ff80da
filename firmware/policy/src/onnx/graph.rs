//! The ONNX graph as the matcher walks it: constants (initializers and `Constant` nodes)
//! resolved, node attributes, consumers of each tensor, input/output shape checks.

use std::collections::HashMap;

use crate::onnx_pb::{self as pb, tensor_proto::DataType, NodeProto, TensorProto};

/// A constant tensor: initializer or `Constant` node output.
#[derive(Clone, Debug)]
pub(super) struct Const {
    pub(super) dims: Vec<usize>,
    pub(super) floats: Option<Vec<f32>>,
    pub(super) ints: Option<Vec<i64>>,
}

pub(super) fn tensor_const(t: &TensorProto) -> Result<Const, String> {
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
            crate::onnx_build::float_values(t)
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

pub(super) fn attr<'a>(n: &'a NodeProto, name: &str) -> Option<&'a pb::AttributeProto> {
    n.attribute.iter().find(|a| a.name == name)
}

pub(super) fn attr_i(n: &NodeProto, name: &str, default: i64) -> i64 {
    attr(n, name).map(|a| a.i).unwrap_or(default)
}

pub(super) fn attr_f(n: &NodeProto, name: &str, default: f32) -> f32 {
    attr(n, name).map(|a| a.f).unwrap_or(default)
}

pub(super) fn attr_ints(n: &NodeProto, name: &str) -> Option<Vec<i64>> {
    attr(n, name).map(|a| a.ints.clone())
}

pub(super) fn desc(n: &NodeProto) -> String {
    if n.name.is_empty() {
        format!("{} node", n.op_type)
    } else {
        format!("{} node {:?}", n.op_type, n.name)
    }
}

pub(super) fn constant_node_value(n: &NodeProto) -> Result<Const, String> {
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
pub(super) struct Walk<'a> {
    pub(super) nodes: Vec<&'a NodeProto>,
    pub(super) used: Vec<bool>,
    pub(super) consts: HashMap<&'a str, Const>,
    pub(super) consumers: HashMap<&'a str, Vec<usize>>,
}

impl<'a> Walk<'a> {
    pub(super) fn new(g: &'a pb::GraphProto) -> Result<Self, String> {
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
            // PyTorch's exporter writes identical weights once and aliases the copies
            // with Identity: such an alias is the constant it names.
            let alias = n.op_type == "Identity"
                && n.input.len() == 1
                && consts.contains_key(n.input[0].as_str());
            if n.op_type == "Constant" || alias {
                let out = n
                    .output
                    .first()
                    .ok_or_else(|| format!("{} has no output", desc(n)))?;
                let c = if alias {
                    consts[n.input[0].as_str()].clone()
                } else {
                    constant_node_value(n)?
                };
                consts.insert(out.as_str(), c);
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
    pub(super) fn next(&mut self, t: &mut String, what: &str) -> Result<&'a NodeProto, String> {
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

    pub(super) fn konst(&self, n: &NodeProto, idx: usize, what: &str) -> Result<&Const, String> {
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

    pub(super) fn floats(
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

pub(super) fn first_out(n: &NodeProto) -> Result<String, String> {
    n.output
        .first()
        .cloned()
        .ok_or_else(|| format!("{} has no output", desc(n)))
}

pub(super) fn expect_op(n: &NodeProto, ops: &[&str], what: &str) -> Result<(), String> {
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
pub(super) fn value_dims(v: &pb::ValueInfoProto) -> Option<Vec<Option<i64>>> {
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

pub(super) fn elem_type(v: &pb::ValueInfoProto) -> Option<i32> {
    let pb::type_proto::Value::TensorType(t) = v.r#type.as_ref()?.value.as_ref()?;
    Some(t.elem_type)
}

/// Check a declared shape: first dim is the batch (1 or symbolic), the rest must match.
pub(super) fn check_io(v: &pb::ValueInfoProto, want: &[i64], what: &str) -> Result<(), String> {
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
