//! Writing DACOOP-A weights to ONNX in the layout of the authors' export, and reading them
//! back from such a model.
//!
//! Owns: [`NetWeights`] (the network's parameters by the authors' PyTorch names), the ONNX
//! graph of the network and its inverse. Must not touch: training (the trainer hands over
//! weights) or the runtime ([`super::OnnxPolicy`] loads what is written here).
//!
//! The parameters keep the names of the authors' `state_dict` (PyTorch `nn.Linear`: weight
//! `[out, in]`, `y = x·Wᵀ + b`). Their roles in the network of REFERENCE.md:
//!
//! | name        | shape       | role (REFERENCE.md)                                      |
//! |-------------|-------------|----------------------------------------------------------|
//! | `layer1`    | `[128, 2]`  | f_e, the embedding of each neighbour (+ReLU)             |
//! | `key`       | `[64, 128]` | key of each embedding (+ReLU)                            |
//! | `attention` | `[1, 197]`  | score of `[key 64, mean embedding 128, local 5]`         |
//! | `layer2`    | `[128, 133]`| hidden on `[local 5, weighted embedding 128]` (+ReLU)    |
//! | `layer3`    | `[64, 128]` | advantage hidden (+ReLU)                                 |
//! | `layer5`    | `[24, 64]`  | advantage A                                              |
//! | `layer4`    | `[64, 128]` | value hidden (+ReLU)                                     |
//! | `layer6`    | `[1, 64]`   | value V; Q = V + A − mean(A)                             |
//!
//! The graph is the authors' (opset 17): `layer1`, `key` and `attention` as MatMul with
//! the transposed weight `[in, out]` (named `onnx::MatMul_*` by the authors' exporter,
//! `<layer>.weight_t` here) plus Add of the bias, the rest as Gemm with `transB = 1`. The
//! input is `obs [batch, 5 + 2K]`, the outputs `q [batch, 24]` and `attention [batch, K]`;
//! K is read from the observation width when the model runs ([`write_onnx`]) or fixed in
//! the declared shapes ([`write_onnx_fixed_k`]).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use prost::Message;
use rand::{Rng, SeedableRng};
use tract_onnx::pb::{
    attribute_proto::AttributeType, tensor_proto::DataType, tensor_shape_proto, type_proto,
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, StringStringEntryProto,
    TensorProto, TensorShapeProto, TypeProto, ValueInfoProto,
};

/// Every parameter of the network, by the authors' name, with its shape.
pub const PARAMETERS: [(&str, &[usize]); 16] = [
    ("layer1.weight", &[128, 2]),
    ("layer1.bias", &[128]),
    ("key.weight", &[64, 128]),
    ("key.bias", &[64]),
    ("attention.weight", &[1, 197]),
    ("attention.bias", &[1]),
    ("layer2.weight", &[128, 133]),
    ("layer2.bias", &[128]),
    ("layer3.weight", &[64, 128]),
    ("layer3.bias", &[64]),
    ("layer4.weight", &[64, 128]),
    ("layer4.bias", &[64]),
    ("layer5.weight", &[24, 64]),
    ("layer5.bias", &[24]),
    ("layer6.weight", &[1, 64]),
    ("layer6.bias", &[1]),
];

/// Why weights could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("tensor {name} is missing")]
    Missing { name: String },
    #[error("tensor {name} has shape {got:?}, the network needs {expected:?}")]
    Shape {
        name: String,
        got: Vec<usize>,
        expected: Vec<usize>,
    },
    #[error("tensor {name}: shape {shape:?} holds {expected} values, the data has {got}")]
    Length {
        name: String,
        shape: Vec<usize>,
        expected: usize,
        got: usize,
    },
    #[error("tensor {name}: value {index} is {value}, not a finite number")]
    NonFinite {
        name: String,
        index: usize,
        value: f32,
    },
    #[error(
        "tensor {name} is not a parameter of the DACOOP-A network (layer1..6, key, attention)"
    )]
    Unknown { name: String },
    #[error("K = {k}: a fixed neighbour count must be at least 1")]
    BadK { k: usize },
    #[error("cannot write {path}: {message}")]
    Write { path: String, message: String },
    #[error("cannot read {path}: {message}")]
    Read { path: String, message: String },
    #[error("model {path} is not in the authors' layout: {message}")]
    Layout { path: String, message: String },
}

/// The network's parameters: name → (shape, row-major data), names and shapes as in
/// [`PARAMETERS`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NetWeights {
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
}

impl NetWeights {
    /// Seeded random weights initialised like PyTorch's `nn.Linear` (uniform in
    /// ±1/√in for weight and bias).
    pub fn random(seed: u64) -> NetWeights {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut tensors = BTreeMap::new();
        for (name, shape) in PARAMETERS {
            let layer = name.split('.').next().unwrap_or(name);
            let fan_in = PARAMETERS
                .iter()
                .find(|(n, _)| n.strip_suffix(".weight") == Some(layer))
                .map_or(1, |(_, s)| s[1]);
            let bound = 1.0 / (fan_in as f32).sqrt();
            let n: usize = shape.iter().product();
            let data = (0..n).map(|_| rng.random_range(-bound..bound)).collect();
            tensors.insert(name.to_string(), (shape.to_vec(), data));
        }
        NetWeights { tensors }
    }

    /// Checks that every parameter is there with its shape, the data fits the shape and is
    /// finite, and nothing else is there. The error names the first tensor that is wrong.
    pub fn check(&self) -> Result<(), ExportError> {
        for name in self.tensors.keys() {
            if !PARAMETERS.iter().any(|(n, _)| n == name) {
                return Err(ExportError::Unknown { name: name.clone() });
            }
        }
        for (name, expected) in PARAMETERS {
            let (shape, data) = self.tensors.get(name).ok_or_else(|| ExportError::Missing {
                name: name.to_string(),
            })?;
            if shape != expected {
                return Err(ExportError::Shape {
                    name: name.to_string(),
                    got: shape.clone(),
                    expected: expected.to_vec(),
                });
            }
            let n: usize = shape.iter().product();
            if data.len() != n {
                return Err(ExportError::Length {
                    name: name.to_string(),
                    shape: shape.clone(),
                    expected: n,
                    got: data.len(),
                });
            }
            if let Some((index, &value)) = data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(ExportError::NonFinite {
                    name: name.to_string(),
                    index,
                    value,
                });
            }
        }
        Ok(())
    }

    /// A checked parameter (call after [`NetWeights::check`]).
    fn get(&self, name: &str) -> (&[usize], &[f32]) {
        let (s, d) = &self.tensors[name];
        (s, d)
    }
}

/// Writes `w` as an ONNX model whose K (neighbour count) follows the observation width:
/// `obs [batch, width]`, `q [batch, 24]`, `attention [batch, neighbours]`.
pub fn write_onnx(w: &NetWeights, path: &Path) -> Result<(), ExportError> {
    write(w, None, path)
}

/// Writes `w` as an ONNX model declared for `k` neighbours: `obs [batch, 5 + 2k]`,
/// `q [batch, 24]`, `attention [batch, k]`.
pub fn write_onnx_fixed_k(w: &NetWeights, k: usize, path: &Path) -> Result<(), ExportError> {
    if k == 0 {
        return Err(ExportError::BadK { k });
    }
    write(w, Some(k), path)
}

/// The ONNX model of `w` (see [`write_onnx`]); `k` fixes the declared neighbour count.
pub fn model_proto(w: &NetWeights, k: Option<usize>) -> Result<ModelProto, ExportError> {
    w.check()?;
    let mut g = Builder::default();
    // Linear layers as the authors' export has them: MatMul by Wᵀ, then Add of the bias.
    for layer in ["layer1", "key", "attention"] {
        let (s, d) = transpose(&w.tensors[&format!("{layer}.weight")]).unwrap_or_default();
        g.f32(&format!("{layer}.weight_t"), &s, &d);
    }
    for (name, _) in PARAMETERS {
        let layer = name.split('.').next().unwrap_or(name);
        if name.ends_with(".bias") || !["layer1", "key", "attention"].contains(&layer) {
            let (s, d) = w.get(name);
            g.f32(name, s, d);
        }
    }
    let c0 = g.i64("c_0", &[0]);
    let c1 = g.i64("c_1", &[1]);
    let c2 = g.i64("c_2", &[2]);
    let c5 = g.i64("c_5", &[5]);
    let end = g.i64("c_end", &[i64::MAX]);
    let nb_shape = g.i64("c_neighbour_shape", &[0, -1, 2]);

    let local = g.op("Slice", &["obs", &c0, &c5, &c1], vec![]);
    let flat = g.op("Slice", &["obs", &c5, &end, &c1], vec![]);
    let nb = g.op("Reshape", &[&flat, &nb_shape], vec![]);
    let e = g.linear_matmul(&nb, "layer1");
    let e = g.op("Relu", &[&e], vec![]);
    let mean_e = g.op(
        "ReduceMean",
        &[&e],
        vec![ints("axes", &[1]), int("keepdims", 1)],
    );
    let shape_e = g.op("Shape", &[&e], vec![]);
    let mean_b = g.op("Expand", &[&mean_e, &shape_e], vec![]);
    let key = g.linear_matmul(&e, "key");
    let key = g.op("Relu", &[&key], vec![]);
    let local_u = g.op("Unsqueeze", &[&local, &c1], vec![]);
    let bk = g.op("Slice", &[&shape_e, &c0, &c2, &c0], vec![]);
    let shape_l = g.op("Concat", &[&bk, &c5], vec![int("axis", 0)]);
    let local_b = g.op("Expand", &[&local_u, &shape_l], vec![]);
    let cat = g.op("Concat", &[&key, &mean_b, &local_b], vec![int("axis", 2)]);
    let scores = g.linear_matmul(&cat, "attention");
    let scores = g.op("Squeeze", &[&scores, &c2], vec![]);
    g.op_named("Softmax", &[&scores], "attention", vec![int("axis", 1)]);
    let att_u = g.op("Unsqueeze", &["attention", &c2], vec![]);
    let weighted = g.op("Mul", &[&att_u, &e], vec![]);
    let weighted = g.op("ReduceSum", &[&weighted, &c1], vec![int("keepdims", 0)]);
    let h = g.op("Concat", &[&local, &weighted], vec![int("axis", 1)]);
    let h = g.gemm(&h, "layer2");
    let h = g.op("Relu", &[&h], vec![]);
    let a = g.gemm(&h, "layer3");
    let a = g.op("Relu", &[&a], vec![]);
    let adv = g.gemm(&a, "layer5");
    let v = g.gemm(&h, "layer4");
    let v = g.op("Relu", &[&v], vec![]);
    let value = g.gemm(&v, "layer6");
    let sum = g.op("Add", &[&value, &adv], vec![]);
    let mean_a = g.op(
        "ReduceMean",
        &[&adv],
        vec![ints("axes", &[1]), int("keepdims", 1)],
    );
    g.op_named("Sub", &[&sum, &mean_a], "q", vec![]);

    let batch = Dim::Param("batch");
    let (width, neighbours) = match k {
        Some(k) => (Dim::Value(5 + 2 * k), Dim::Value(k)),
        None => (Dim::Param("width"), Dim::Param("neighbours")),
    };
    let graph = GraphProto {
        name: "dacoop_a".into(),
        node: g.nodes,
        initializer: g.inits,
        input: vec![value_info("obs", &[batch, width])],
        output: vec![
            value_info("q", &[batch, Dim::Value(24)]),
            value_info("attention", &[batch, neighbours]),
        ],
        ..Default::default()
    };
    Ok(ModelProto {
        ir_version: 8,
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: 17,
        }],
        producer_name: "dacoop".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        graph: Some(graph),
        ..Default::default()
    })
}

/// The metadata key naming a model's action space; absent means the 24 (λ, η) pairs the
/// runtime flies.
pub const ACTION_SPACE_KEY: &str = "dacoop.action_space";

/// Writes `w` as [`write_onnx`] does, tagged as choosing one of 24 headings (the ME and
/// D3QN-att comparisons): the runtime refuses such a model rather than fly its actions as
/// APF-A parameters.
pub fn write_onnx_headings(w: &NetWeights, path: &Path) -> Result<(), ExportError> {
    let mut model = model_proto(w, None)?;
    model.metadata_props.push(StringStringEntryProto {
        key: ACTION_SPACE_KEY.into(),
        value: "headings".into(),
    });
    write_model(&model, path)
}

fn write(w: &NetWeights, k: Option<usize>, path: &Path) -> Result<(), ExportError> {
    write_model(&model_proto(w, k)?, path)
}

fn write_model(model: &ModelProto, path: &Path) -> Result<(), ExportError> {
    std::fs::write(path, model.encode_to_vec()).map_err(|e| ExportError::Write {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

/// Reads the weights of a model in the authors' layout (the authors' export or one of
/// [`write_onnx`]): each Gemm gives the layer named by its bias, each Add of a `*.bias`
/// to a MatMul by a constant gives that layer's weight (transposed back to `[out, in]`).
pub fn read_onnx_weights(path: &Path) -> Result<NetWeights, ExportError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| ExportError::Read {
        path: p.clone(),
        message: e.to_string(),
    })?;
    onnx_weights_from_bytes(&p, &bytes)
}

/// [`read_onnx_weights`] of a model held in memory; `label` names it in errors.
pub fn onnx_weights_from_bytes(label: &str, bytes: &[u8]) -> Result<NetWeights, ExportError> {
    let p = label.to_string();
    let model = ModelProto::decode(bytes).map_err(|e| ExportError::Read {
        path: p.clone(),
        message: format!("not an ONNX model: {e}"),
    })?;
    let layout = |message: String| ExportError::Layout {
        path: p.clone(),
        message,
    };
    let graph = model
        .graph
        .as_ref()
        .ok_or_else(|| layout("no graph".into()))?;
    let mut inits = HashMap::new();
    for t in &graph.initializer {
        if t.data_type == DataType::Float as i32 {
            inits.insert(t.name.as_str(), tensor_f32(t).map_err(&layout)?);
        }
    }
    let producer: HashMap<&str, &NodeProto> = graph
        .node
        .iter()
        .flat_map(|n| n.output.iter().map(move |o| (o.as_str(), n)))
        .collect();
    let mut tensors = BTreeMap::new();
    let mut put = |name: &str, t: (Vec<usize>, Vec<f32>)| {
        if PARAMETERS.iter().any(|(n, _)| *n == name) {
            tensors.insert(name.to_string(), t);
        }
    };
    for n in &graph.node {
        match n.op_type.as_str() {
            "Gemm" => {
                let [_, b, c] = n.input.as_slice() else {
                    continue;
                };
                let (Some(wt), Some(bias), Some(layer)) = (
                    inits.get(b.as_str()),
                    inits.get(c.as_str()),
                    c.strip_suffix(".bias"),
                ) else {
                    continue;
                };
                if attr_f(n, "alpha", 1.0) != 1.0
                    || attr_f(n, "beta", 1.0) != 1.0
                    || attr_i(n, "transA", 0) != 0
                {
                    return Err(layout(format!("Gemm of {layer} scales or transposes A")));
                }
                let weight = if attr_i(n, "transB", 0) == 1 {
                    wt.clone()
                } else {
                    transpose(wt).map_err(|m| layout(format!("{layer}: {m}")))?
                };
                put(&format!("{layer}.weight"), weight);
                put(c, bias.clone());
            }
            "Add" => {
                let (bias_name, other) = match n.input.as_slice() {
                    [a, b] if a.ends_with(".bias") && inits.contains_key(a.as_str()) => (a, b),
                    [a, b] if b.ends_with(".bias") && inits.contains_key(b.as_str()) => (b, a),
                    _ => continue,
                };
                let Some(mm) = producer
                    .get(other.as_str())
                    .filter(|m| m.op_type == "MatMul")
                else {
                    continue;
                };
                let Some(wt) = mm.input.get(1).and_then(|i| inits.get(i.as_str())) else {
                    continue;
                };
                let layer = bias_name.trim_end_matches(".bias");
                let weight = transpose(wt).map_err(|m| layout(format!("{layer}: {m}")))?;
                put(&format!("{layer}.weight"), weight);
                put(bias_name, inits[bias_name.as_str()].clone());
            }
            _ => {}
        }
    }
    let w = NetWeights { tensors };
    w.check().map_err(|e| layout(e.to_string()))?;
    Ok(w)
}

/// The float data of an initializer (raw little-endian or `float_data`).
fn tensor_f32(t: &TensorProto) -> Result<(Vec<usize>, Vec<f32>), String> {
    let shape = t
        .dims
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| format!("tensor {}: dimension {d}", t.name)))
        .collect::<Result<Vec<_>, _>>()?;
    let data: Vec<f32> = if !t.raw_data.is_empty() {
        if !t.raw_data.len().is_multiple_of(4) {
            return Err(format!("tensor {}: raw data not a float32 array", t.name));
        }
        t.raw_data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    } else {
        t.float_data.clone()
    };
    let n: usize = shape.iter().product();
    if data.len() != n {
        return Err(format!(
            "tensor {}: shape {shape:?} but {} values (external data is not supported)",
            t.name,
            data.len()
        ));
    }
    Ok((shape, data))
}

/// A 2-D tensor transposed.
fn transpose((s, d): &(Vec<usize>, Vec<f32>)) -> Result<(Vec<usize>, Vec<f32>), String> {
    let &[rows, cols] = s.as_slice() else {
        return Err(format!("weight of shape {s:?} is not a matrix"));
    };
    let t = (0..rows * cols)
        .map(|i| d[(i % rows) * cols + i / rows])
        .collect();
    Ok((vec![cols, rows], t))
}

fn attr<'a>(n: &'a NodeProto, name: &str) -> Option<&'a AttributeProto> {
    n.attribute.iter().find(|a| a.name == name)
}

fn attr_i(n: &NodeProto, name: &str, default: i64) -> i64 {
    attr(n, name).map_or(default, |a| a.i)
}

fn attr_f(n: &NodeProto, name: &str, default: f32) -> f32 {
    attr(n, name).map_or(default, |a| a.f)
}

fn int(name: &str, i: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Int as i32,
        i,
        ..Default::default()
    }
}

fn ints(name: &str, ints: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints: ints.to_vec(),
        ..Default::default()
    }
}

#[derive(Clone, Copy)]
enum Dim {
    Value(usize),
    Param(&'static str),
}

fn value_info(name: &str, dims: &[Dim]) -> ValueInfoProto {
    use tensor_shape_proto::{dimension::Value, Dimension};
    let dim = dims
        .iter()
        .map(|d| Dimension {
            denotation: String::new(),
            value: Some(match *d {
                Dim::Value(v) => Value::DimValue(v as i64),
                Dim::Param(p) => Value::DimParam(p.into()),
            }),
        })
        .collect();
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            denotation: String::new(),
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: DataType::Float as i32,
                shape: Some(TensorShapeProto { dim }),
            })),
        }),
        doc_string: String::new(),
    }
}

/// Nodes and initializers of the graph being built; values are named after their node.
#[derive(Default)]
struct Builder {
    nodes: Vec<NodeProto>,
    inits: Vec<TensorProto>,
}

impl Builder {
    fn f32(&mut self, name: &str, shape: &[usize], data: &[f32]) {
        self.inits.push(TensorProto {
            name: name.into(),
            dims: shape.iter().map(|&d| d as i64).collect(),
            data_type: DataType::Float as i32,
            raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        });
    }

    fn i64(&mut self, name: &str, data: &[i64]) -> String {
        self.inits.push(TensorProto {
            name: name.into(),
            dims: vec![data.len() as i64],
            data_type: DataType::Int64 as i32,
            int64_data: data.to_vec(),
            ..Default::default()
        });
        name.into()
    }

    fn op_named(&mut self, op: &str, inputs: &[&str], out: &str, attribute: Vec<AttributeProto>) {
        self.nodes.push(NodeProto {
            name: format!("/{out}"),
            op_type: op.into(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.into()],
            attribute,
            ..Default::default()
        });
    }

    fn op(&mut self, op: &str, inputs: &[&str], attribute: Vec<AttributeProto>) -> String {
        let out = format!("{op}_{}", self.nodes.len());
        self.op_named(op, inputs, &out, attribute);
        out
    }

    /// `x·Wᵀ + b` as MatMul by the transposed weight, then Add of the bias.
    fn linear_matmul(&mut self, x: &str, layer: &str) -> String {
        let mm = self.op("MatMul", &[x, &format!("{layer}.weight_t")], vec![]);
        self.op("Add", &[&mm, &format!("{layer}.bias")], vec![])
    }

    /// `x·Wᵀ + b` as one Gemm with `transB = 1`.
    fn gemm(&mut self, x: &str, layer: &str) -> String {
        let (w, b) = (format!("{layer}.weight"), format!("{layer}.bias"));
        self.op("Gemm", &[x, &w, &b], vec![int("transB", 1)])
    }
}
