//! ONNX models of the DACOOP-A network, run with tract.
//!
//! Any export loads: the first input is the observation `[batch, 5 + 2K]` (batch and K
//! fixed or symbolic), the first two outputs are the Q-values `[batch, 24]` and the
//! attention `[batch, K]`; names, opset and exporter do not matter. A model whose batch
//! is fixed (say at 1) is run in slices of that size.
//!
//! tract's declutter fails on the authors' graph at the attention MatMul ("Trying to
//! substitute a B,K,F32 by B,1,F32"): its `ConcatThenEinsum` pass is the culprit. Preparing
//! a model therefore tries, in order, the full optimiser; declutter without that pass, then
//! codegen (the fastest path that loads the authors' exports: about 10% faster than codegen
//! alone at batch 75, see `examples/tract_declutter.rs`); codegen without declutter; and
//! the plain typed graph. It keeps the first that loads (`optimisation` says which).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use std::panic::{catch_unwind, AssertUnwindSafe};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::optim::Optimizer;
use tract_onnx::tract_hir::infer::{Factoid, GenericFactoid};

use super::{Decisions, Policy, PolicyError, Runner};
use crate::pursuit::{decode_action, NUM_ACTIONS};

type Plan = TypedSimplePlan;
/// A concrete-batch plan that gives the symbolic plan's bits, or none.
type Checked = Option<Arc<Plan>>;
/// One way of optimising a typed model.
type Optimisation = (&'static str, fn(TypedModel) -> TractResult<TypedModel>);

/// A loaded ONNX policy; prepared plans are cached per neighbour count (and batch size,
/// see [`CONCRETE_MIN_ROWS`]) and shared with its runners.
pub struct OnnxPolicy(Arc<Model>);

/// Calls of at least this many rows run a plan prepared for a concrete batch (the rows
/// padded up to a multiple of [`CONCRETE_STEP`]); smaller ones run the plan with a
/// symbolic batch. tract plans a concrete batch ahead of time: at 96 rows of the authors'
/// model that is 129 µs a call against 191 µs (`examples/tract_batch.rs`). Below about 31
/// rows it also picks other kernels, whose sums differ in the last bit from the symbolic
/// plan's; every concrete plan is checked against the symbolic one on probe rows when
/// prepared and used only if it gives the same bits, so that no result depends on how
/// many rows shared a call.
pub const CONCRETE_MIN_ROWS: usize = 32;
/// Concrete batches are multiples of this, so that a shrinking batch (validation's lanes
/// as their episodes end) needs a handful of plans, not one per size.
pub const CONCRETE_STEP: usize = 16;

/// What a policy and its runners share.
struct Model {
    path: String,
    model: InferenceModel,
    /// The model's batch size when fixed.
    fixed_batch: Option<usize>,
    /// The model's neighbour count when its input width is fixed.
    fixed_k: Option<usize>,
    /// The model's own symbolic batch dimension (e.g. `batch`), reused when preparing so
    /// that shapes the exporter wrote inside the graph still unify.
    batch_symbol: Option<TDim>,
    /// Plans by neighbour count, with a symbolic batch (or the model's fixed one).
    plans: Mutex<HashMap<usize, (Arc<Plan>, &'static str)>>,
    /// Plans by neighbour count and concrete batch; `None` where the concrete plan failed
    /// to prepare or did not give the symbolic plan's bits.
    concrete: Mutex<HashMap<(usize, usize), Checked>>,
    /// The model picks one of 24 headings (ME, D3QN-att, MAAC), not APF-A parameters.
    headings: bool,
}

impl std::fmt::Debug for OnnxPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxPolicy")
            .field("path", &self.0.path)
            .finish()
    }
}

fn dim_value(d: &GenericFactoid<TDim>) -> Option<usize> {
    d.concretize()
        .and_then(|t| t.as_i64())
        .and_then(|v| usize::try_from(v).ok())
}

impl OnnxPolicy {
    /// Reads and checks a model file of either action space: APF-A parameters (λ, η) or,
    /// tagged as such, one of 24 headings (see [`Policy::picks_headings`]); the gateway, the
    /// validator and the trainer fly both. Errors name the input or output that does not fit.
    pub fn load(path: &str) -> Result<OnnxPolicy, PolicyError> {
        Self::load_with(path, true)
    }

    /// [`OnnxPolicy::load`] for the tools that study a model's (λ, η) (conformance against
    /// the reference's vectors, counterfactual replay): a heading-action model is refused.
    pub fn load_apf(path: &str) -> Result<OnnxPolicy, PolicyError> {
        Self::load_with(path, false)
    }

    fn load_with(path: &str, allow_headings: bool) -> Result<OnnxPolicy, PolicyError> {
        // Opened first for a plain "cannot read" error; parsed by path so that tract finds
        // weights an exporter stored beside the model (ONNX external data).
        std::fs::File::open(path).map_err(|e| PolicyError::Read {
            path: path.to_string(),
            message: e.to_string(),
        })?;
        let model = parse(path, || tract_onnx::onnx().model_for_path(path))?;
        OnnxPolicy::checked(path, model, allow_headings)
    }

    /// Reads and checks a model held in memory; `label` names it in errors and reports.
    pub fn from_bytes(label: &str, bytes: &[u8]) -> Result<OnnxPolicy, PolicyError> {
        let mut reader = std::io::Cursor::new(bytes);
        let model = parse(label, || tract_onnx::onnx().model_for_read(&mut reader))?;
        OnnxPolicy::checked(label, model, true)
    }

    fn checked(
        path: &str,
        model: InferenceModel,
        allow_headings: bool,
    ) -> Result<OnnxPolicy, PolicyError> {
        let shape_err = |what: &str, why: String| PolicyError::Shape {
            path: path.to_string(),
            what: what.to_string(),
            why,
        };
        let action_space = format!(
            "onnx.metadata_props.{}",
            crate::policy::export::ACTION_SPACE_KEY
        );
        let mut headings = false;
        if let Some(tag) = model.properties.get(&action_space) {
            let tag = tag
                .to_plain_array_view::<String>()
                .ok()
                .and_then(|v| v.iter().next().cloned())
                .unwrap_or_default();
            if tag != "headings" {
                return Err(shape_err(
                    "metadata",
                    format!(
                        "{} = {tag:?}: unknown action space (this build knows \"headings\", or none for APF-A parameters)",
                        crate::policy::export::ACTION_SPACE_KEY
                    ),
                ));
            }
            if !allow_headings {
                return Err(shape_err(
                    "metadata",
                    format!(
                        "{} = {tag:?}: the model picks headings (trained with --algo me, d3qn-att or maac); this tool studies models that pick APF-A parameters (λ, η); validate, run and serve fly it with its own actions",
                        crate::policy::export::ACTION_SPACE_KEY
                    ),
                ));
            }
            headings = true;
        }
        let inputs = model
            .input_outlets()
            .map_err(|e| shape_err("inputs", e.to_string()))?;
        if inputs.len() != 1 {
            return Err(shape_err(
                "inputs",
                format!(
                    "the model has {} inputs; a policy takes one, the observation",
                    inputs.len()
                ),
            ));
        }
        let outputs = model
            .output_outlets()
            .map_err(|e| shape_err("outputs", e.to_string()))?;
        if outputs.len() < 2 {
            return Err(shape_err(
                "outputs",
                format!(
                    "the model has {} output(s); a policy gives Q-values and attention",
                    outputs.len()
                ),
            ));
        }
        let name = model.node(inputs[0].node).name.clone();
        let fact = model
            .input_fact(0)
            .map_err(|e| shape_err("input 0", e.to_string()))?;
        if let Some(dt) = fact.datum_type.concretize() {
            if dt != f32::datum_type() {
                return Err(shape_err(
                    &format!("input '{name}'"),
                    format!("element type {dt:?}; the observation is float32"),
                ));
            }
        }
        let mut batch_symbol = None;
        let (fixed_batch, fixed_k) = match fact.shape.rank().concretize() {
            Some(2) => {
                let dims: Vec<_> = fact.shape.dims().cloned().collect();
                let batch = dim_value(&dims[0]);
                batch_symbol = dims[0].concretize().filter(|d| d.as_i64().is_none());
                let width = dim_value(&dims[1]);
                let k = match width {
                    Some(w) if w >= 7 && (w - 5) % 2 == 0 => Some((w - 5) / 2),
                    Some(w) => {
                        return Err(shape_err(
                            &format!("input '{name}'"),
                            format!(
                                "width {w}; an observation is 5 + 2K wide with K ≥ 1 neighbours"
                            ),
                        ))
                    }
                    None => None,
                };
                if batch == Some(0) {
                    return Err(shape_err(&format!("input '{name}'"), "batch size 0".into()));
                }
                (batch, k)
            }
            Some(r) => {
                return Err(shape_err(
                    &format!("input '{name}'"),
                    format!("rank {r}; the observation is [batch, 5 + 2K]"),
                ))
            }
            None => (None, None),
        };
        Ok(OnnxPolicy(Arc::new(Model {
            path: path.to_string(),
            model,
            fixed_batch,
            fixed_k,
            batch_symbol,
            plans: Mutex::new(HashMap::new()),
            concrete: Mutex::new(HashMap::new()),
            headings,
        })))
    }
}

impl Model {
    /// Prepares (or fetches) the plan for `k` neighbours (symbolic batch unless the model
    /// fixes it), and says how it was optimised.
    fn plan(&self, k: usize) -> Result<(Arc<Plan>, &'static str), PolicyError> {
        if let Some(fk) = self.fixed_k {
            if fk != k {
                return Err(PolicyError::Shape {
                    path: self.path.clone(),
                    what: "input 0".into(),
                    why: format!(
                        "exported for K = {fk} neighbours ({} pursuers), asked to run {} pursuers; use a model with a symbolic neighbour axis",
                        fk + 1,
                        k + 1
                    ),
                });
            }
        }
        let mut cache = self.plans.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(p) = cache.get(&k) {
            return Ok(p.clone());
        }
        let prepared = self.prepare(k, self.fixed_batch)?;
        cache.insert(k, prepared.clone());
        Ok(prepared)
    }

    /// The plan for `k` neighbours and a concrete `batch`, if one prepares and gives the
    /// same bits as the symbolic plan on probe rows (prepared once, then cached).
    fn concrete(&self, k: usize, batch: usize) -> Checked {
        let mut cache = self.concrete.lock().unwrap_or_else(|p| p.into_inner());
        cache
            .entry((k, batch))
            .or_insert_with(|| {
                let checked = self.prepare(k, Some(batch)).and_then(|(plan, how)| {
                    let (symbolic, _) = self.plan(k)?;
                    let agree = same_bits(&symbolic, &plan, k, batch, &self.path)?;
                    tracing::debug!(path = %self.path, k, batch, how, agree, "concrete ONNX plan");
                    Ok(agree.then_some(plan))
                });
                checked.ok().flatten()
            })
            .clone()
    }

    fn prepare(
        &self,
        k: usize,
        batch: Option<usize>,
    ) -> Result<(Arc<Plan>, &'static str), PolicyError> {
        let prep_err = |m: String| PolicyError::Prepare {
            path: self.path.clone(),
            k,
            message: m,
        };
        let mut model = self.model.clone();
        let batch: TDim = match batch {
            Some(b) => (b as i64).into(),
            None => self
                .batch_symbol
                .clone()
                .unwrap_or_else(|| model.symbols.sym("B").into()),
        };
        let width: TDim = ((5 + 2 * k) as i64).into();
        model
            .set_input_fact(0, f32::fact([batch, width]).into())
            .map_err(|e| prep_err(first_line(&e)))?;
        let typed = catch_unwind(AssertUnwindSafe(move || model.into_typed()))
            .map_err(|_| prep_err("type inference panicked".into()))?
            .map_err(|e| prep_err(first_line(&e)))?;
        self.check_outputs(&typed, k)?;
        let attempts: [Optimisation; 4] = [
            ("declutter + codegen", |m| m.into_optimized()),
            ("declutter without ConcatThenEinsum + codegen", |mut m| {
                let mut declutter = Optimizer::declutter();
                declutter
                    .passes
                    .retain(|p| !format!("{p:?}").starts_with("ConcatThenEinsum"));
                declutter.optimize(&mut m)?;
                m.optimize()?;
                Ok(m)
            }),
            ("codegen without declutter", |mut m| {
                m.optimize()?;
                Ok(m)
            }),
            ("unoptimised", Ok),
        ];
        let mut errors = Vec::new();
        for (how, f) in attempts {
            let m = typed.clone();
            match catch_unwind(AssertUnwindSafe(move || {
                f(m).and_then(|m| m.into_runnable())
            })) {
                Ok(Ok(plan)) => {
                    tracing::debug!(path = %self.path, k, how, "prepared ONNX policy");
                    return Ok((plan, how));
                }
                Ok(Err(e)) => errors.push(format!("{how}: {}", first_line(&e))),
                Err(_) => errors.push(format!("{how}: panicked")),
            }
        }
        Err(prep_err(errors.join("; ")))
    }

    fn check_outputs(&self, typed: &TypedModel, k: usize) -> Result<(), PolicyError> {
        let bad = |what: String, why: String| PolicyError::Shape {
            path: self.path.clone(),
            what,
            why,
        };
        for (ix, (label, want)) in [("Q-values", Some(NUM_ACTIONS)), ("attention", Some(k))]
            .into_iter()
            .enumerate()
        {
            let outlet = typed
                .output_outlets()
                .map_err(|e| bad("outputs".into(), e.to_string()))?[ix];
            let name = typed.node(outlet.node).name.clone();
            let what = format!("output {ix} '{name}' ({label})");
            let fact = typed
                .outlet_fact(outlet)
                .map_err(|e| bad(what.clone(), e.to_string()))?;
            if fact.datum_type != f32::datum_type() {
                return Err(bad(
                    what,
                    format!("element type {:?}; expected float32", fact.datum_type),
                ));
            }
            let dims = fact.shape.dims();
            if dims.len() != 2 {
                return Err(bad(
                    what,
                    format!(
                        "rank {}; expected [batch, {}]",
                        dims.len(),
                        want.unwrap_or(0)
                    ),
                ));
            }
            if let (Some(w), Some(got)) = (want, dims[1].as_i64()) {
                if got as usize != w {
                    return Err(bad(what, format!("{got} columns; expected {w}")));
                }
            }
        }
        Ok(())
    }
}

fn first_line(e: &impl std::fmt::Display) -> String {
    // tract's errors chain causes with newlines; the first and last say the most.
    let s = format!("{e:#}");
    s.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join(": ")
}

impl Policy for OnnxPolicy {
    fn describe(&self) -> String {
        format!("ONNX model {}", self.0.path)
    }

    fn picks_headings(&self) -> bool {
        self.0.headings
    }

    fn runner(&self, k: usize) -> Result<Box<dyn Runner>, PolicyError> {
        Ok(Box::new(self.onnx_runner(k)?))
    }
}

struct OnnxRunner {
    model: Arc<Model>,
    /// The state of the plan with a symbolic (or the model's fixed) batch.
    state: TypedSimpleState,
    /// States of concrete-batch plans by batch size; `None` where there is none.
    concrete: Vec<(usize, Option<TypedSimpleState>)>,
    k: usize,
    /// Reused input buffer.
    buf: Vec<f32>,
}

fn f32s(t: &Tensor) -> TractResult<&[f32]> {
    t.try_as_plain_ram()?.as_slice::<f32>()
}

impl OnnxRunner {
    /// Runs the network on `rows` observations (padded with zero rows to `padded`) and
    /// hands each row's Q-values and attention to `each`.
    fn forward(
        &mut self,
        obs: &[f32],
        rows: usize,
        padded: usize,
        mut each: impl FnMut(&[f32], &[f32]),
    ) -> Result<(), PolicyError> {
        let width = 5 + 2 * self.k;
        let path = &self.model.path;
        let run_err = |m: String| PolicyError::Run {
            path: path.clone(),
            message: m,
        };
        // A concrete plan for the padded batch when there is one that agrees (see
        // CONCRETE_MIN_ROWS); the symbolic plan otherwise.
        let (padded, concrete) = match self.model.fixed_batch {
            None if rows >= CONCRETE_MIN_ROWS => {
                let b = rows.next_multiple_of(CONCRETE_STEP);
                let slot = match self.concrete.iter().position(|(size, _)| *size == b) {
                    Some(i) => i,
                    None => {
                        let state = match self.model.concrete(self.k, b) {
                            Some(plan) => Some(plan.spawn().map_err(|e| run_err(first_line(&e)))?),
                            None => None,
                        };
                        self.concrete.push((b, state));
                        self.concrete.len() - 1
                    }
                };
                match &mut self.concrete[slot].1 {
                    Some(state) => (b, Some(state)),
                    None => (padded, None),
                }
            }
            _ => (padded, None),
        };
        let state = concrete.unwrap_or(&mut self.state);
        self.buf.clear();
        self.buf.extend_from_slice(obs);
        self.buf.resize(padded * width, 0.0);
        let input =
            Tensor::from_shape(&[padded, width], &self.buf).map_err(|e| run_err(first_line(&e)))?;
        let outputs = state
            .run(tvec![input.into()])
            .map_err(|e| run_err(first_line(&e)))?;
        let q = f32s(&outputs[0]).map_err(|e| run_err(first_line(&e)))?;
        let att = f32s(&outputs[1]).map_err(|e| run_err(first_line(&e)))?;
        if q.len() < rows * NUM_ACTIONS || att.len() < rows * self.k {
            return Err(run_err(format!(
                "outputs have {} Q-values and {} scores for {rows} rows",
                q.len(),
                att.len()
            )));
        }
        for r in 0..rows {
            each(
                &q[r * NUM_ACTIONS..(r + 1) * NUM_ACTIONS],
                &att[r * self.k..(r + 1) * self.k],
            );
        }
        Ok(())
    }

    /// Runs every row of `obs`, in slices of the model's fixed batch if it has one.
    fn forward_all(
        &mut self,
        obs: &[f32],
        mut each: impl FnMut(&[f32], &[f32]),
    ) -> Result<(), PolicyError> {
        let width = 5 + 2 * self.k;
        if !obs.len().is_multiple_of(width) {
            return Err(PolicyError::Invalid(format!(
                "{} numbers is not a whole number of {width}-wide rows",
                obs.len()
            )));
        }
        let rows = obs.len() / width;
        if rows == 0 {
            return Ok(());
        }
        match self.model.fixed_batch {
            None => self.forward(obs, rows, rows, each),
            Some(b) => {
                for chunk in obs.chunks(b * width) {
                    self.forward(chunk, chunk.len() / width, b, &mut each)?;
                }
                Ok(())
            }
        }
    }
}

impl OnnxPolicy {
    /// The neighbour count the model was exported for, if fixed.
    pub fn fixed_k(&self) -> Option<usize> {
        self.0.fixed_k
    }

    /// The model's batch size, if fixed.
    pub fn fixed_batch(&self) -> Option<usize> {
        self.0.fixed_batch
    }

    fn onnx_runner(&self, k: usize) -> Result<OnnxRunner, PolicyError> {
        let (plan, _) = self.0.plan(k)?;
        let state = plan.spawn().map_err(|e| PolicyError::Run {
            path: self.0.path.clone(),
            message: first_line(&e),
        })?;
        Ok(OnnxRunner {
            model: self.0.clone(),
            state,
            concrete: Vec::new(),
            k,
            buf: Vec::new(),
        })
    }

    /// The raw network outputs for observations with `k` neighbours: Q-values (24 per
    /// row) and attention (`k` per row).
    pub fn infer(&self, k: usize, obs: &[f32]) -> Result<(Vec<f32>, Vec<f32>), PolicyError> {
        let mut runner = self.onnx_runner(k)?;
        let (mut q, mut att) = (Vec::new(), Vec::new());
        runner.forward_all(obs, |qr, ar| {
            q.extend_from_slice(qr);
            att.extend_from_slice(ar);
        })?;
        Ok((q, att))
    }

    /// A reusable runner that hands back the raw outputs, for analyses that need the
    /// Q-values themselves (the state value is their mean).
    pub fn raw_runner(&self, k: usize) -> Result<RawRunner, PolicyError> {
        Ok(RawRunner(self.onnx_runner(k)?))
    }

    /// How the plan for `k` neighbours was optimised.
    pub fn optimisation(&self, k: usize) -> Result<&'static str, PolicyError> {
        Ok(self.0.plan(k)?.1)
    }
}

/// Runs a model and returns its raw outputs (see [`OnnxPolicy::raw_runner`]).
pub struct RawRunner(OnnxRunner);

impl RawRunner {
    /// Q-values (24 per row) and attention (`k` per row) of every row of `obs`, into
    /// `q` and `att` (cleared first).
    pub fn infer(
        &mut self,
        obs: &[f32],
        q: &mut Vec<f32>,
        att: &mut Vec<f32>,
    ) -> Result<(), PolicyError> {
        q.clear();
        att.clear();
        self.0.forward_all(obs, |qr, ar| {
            q.extend_from_slice(qr);
            att.extend_from_slice(ar);
        })
    }
}

/// Whether `concrete` (prepared for `batch` rows) gives `symbolic`'s bits, Q-values and
/// attention, on `batch` probe rows spread over the range observations take.
fn same_bits(
    symbolic: &Arc<Plan>,
    concrete: &Arc<Plan>,
    k: usize,
    batch: usize,
    path: &str,
) -> Result<bool, PolicyError> {
    let width = 5 + 2 * k;
    // A fixed linear congruential sequence in [-1, 1): generic values, reproducible.
    let mut x: u32 = 0x2545_f491;
    let probe: Vec<f32> = (0..batch * width)
        .map(|_| {
            x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (x >> 8) as f32 / (1 << 23) as f32 - 1.0
        })
        .collect();
    let run_err = |e: TractError| PolicyError::Run {
        path: path.to_string(),
        message: first_line(&e),
    };
    let input = Tensor::from_shape(&[batch, width], &probe).map_err(run_err)?;
    let a = symbolic
        .spawn()
        .and_then(|mut s| s.run(tvec![input.clone().into()]));
    let b = concrete
        .spawn()
        .and_then(|mut s| s.run(tvec![input.into()]));
    let (a, b) = (a.map_err(run_err)?, b.map_err(run_err)?);
    for i in 0..2 {
        if f32s(&a[i]).map_err(run_err)? != f32s(&b[i]).map_err(run_err)? {
            return Ok(false);
        }
    }
    Ok(true)
}

/// Index of the largest value; the first one on ties, as `torch.max` does on CPU.
pub(crate) fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

impl Runner for OnnxRunner {
    fn decide(&mut self, obs: &[f32], out: &mut Decisions) -> Result<(), PolicyError> {
        self.forward_all(obs, |q, att| {
            let a = argmax(q);
            out.params.push(decode_action(a));
            out.actions.push(Some(a as u8));
            out.attention.extend(att.iter().map(|&v| v as f64));
        })
    }
}

/// Runs the ONNX parser on `label`'s model: a parse error or a parser panic (tract panics
/// on some malformed protobufs) becomes a read error naming the model.
fn parse(
    label: &str,
    f: impl FnOnce() -> TractResult<InferenceModel>,
) -> Result<InferenceModel, PolicyError> {
    catch_unwind(AssertUnwindSafe(f))
        .map_err(|_| PolicyError::Read {
            path: label.to_string(),
            message: "the ONNX parser panicked: not a valid model".into(),
        })?
        .map_err(|e| PolicyError::Read {
            path: label.to_string(),
            message: format!("not a loadable ONNX model: {}", first_line(&e)),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn own(name: &str) -> OnnxPolicy {
        let path = format!("{}/fixtures/policies/{name}", env!("CARGO_MANIFEST_DIR"));
        OnnxPolicy::load(&path).unwrap()
    }

    #[test]
    fn the_bit_check_accepts_a_concrete_plan_only_when_it_agrees() {
        let a = own("default.onnx");
        let b = own("me.onnx");
        let (sym, _) = a.0.plan(2).unwrap();
        let (concrete, _) = a.0.prepare(2, Some(48)).unwrap();
        assert!(same_bits(&sym, &concrete, 2, 48, "default").unwrap());
        // Another network's plan of the same shape gives other numbers: refused.
        let (other, _) = b.0.prepare(2, Some(48)).unwrap();
        assert!(!same_bits(&sym, &other, 2, 48, "default").unwrap());
    }
}
