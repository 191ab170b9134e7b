//! Policies: what picks each pursuer's APF-A parameters (λ, η) and attention scores.
//!
//! Owns: the [`Policy`] trait, the ONNX runtime (tract), the ONNX exporter of trained
//! weights ([`export`]) and the baselines that need no model. Must not touch: the pursuit
//! model's state (policies see observations only).
//!
//! A [`Policy`] is shared between threads; each thread asks it for a [`Runner`], which
//! holds that thread's scratch state and decides for a whole batch of observations in one
//! call.

mod baseline;
pub mod export;
pub(crate) mod onnx;

pub use baseline::{FixedApf, PlainApf};
pub use onnx::OnnxPolicy;

use std::sync::Arc;

use crate::pursuit::ApfParams;

/// Why a policy could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("cannot read model {path}: {message}")]
    Read { path: String, message: String },
    #[error("model {path} does not fit: {what}: {why}")]
    Shape {
        path: String,
        what: String,
        why: String,
    },
    #[error("model {path}: tract could not prepare it for {k} neighbours: {message}")]
    Prepare {
        path: String,
        k: usize,
        message: String,
    },
    #[error("model {path}: inference failed: {message}")]
    Run { path: String, message: String },
    #[error("{0}")]
    Invalid(String),
}

/// Decisions for a batch of pursuers, one row each.
#[derive(Debug, Clone, Default)]
pub struct Decisions {
    /// APF-A parameters per row.
    pub params: Vec<ApfParams>,
    /// The discrete action per row, when the policy picks one of the 24.
    pub actions: Vec<Option<u8>>,
    /// `k` attention scores per row, row after row; zeros mean plain APF.
    pub attention: Vec<f64>,
}

impl Decisions {
    /// Empties the buffers, keeping their capacity.
    pub fn clear(&mut self) {
        self.params.clear();
        self.actions.clear();
        self.attention.clear();
    }
}

/// A controller for every pursuer: shared, and cheap to ask for per-thread runners.
pub trait Policy: Send + Sync {
    /// A one-line description for reports.
    fn describe(&self) -> String;
    /// A runner for swarms with `k` neighbours per pursuer (k = N − 1).
    fn runner(&self, k: usize) -> Result<Box<dyn Runner>, PolicyError>;
    /// Whether the action a runner picks is one of 24 headings (the paper's ME and
    /// D3QN-att, [`crate::pursuit::action_heading`]) rather than a (λ, η) pair; its
    /// `params` and attention are then meaningless to the potential field. No default: a
    /// wrapper that forgot to pass it on would fly a heading model's actions as (λ, η).
    fn picks_headings(&self) -> bool;
}

/// One thread's handle on a policy.
pub trait Runner: Send {
    /// Decides for every row of `obs` (each `5 + 2k` numbers), appending to `out`.
    fn decide(&mut self, obs: &[f32], out: &mut Decisions) -> Result<(), PolicyError>;
}

/// The spec of the project's own policy, `fixtures/policies/default.onnx`, trained by
/// `dacoop train` (docs/training.md, "The default policy") and built into the binary.
pub const DEFAULT_SPEC: &str = "default";

const DEFAULT_MODEL: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/fixtures/policies/default.onnx"
));

/// The project's default policy (see [`DEFAULT_SPEC`]).
pub fn default_policy() -> Result<OnnxPolicy, PolicyError> {
    OnnxPolicy::from_bytes("default (fixtures/policies/default.onnx)", DEFAULT_MODEL)
}

/// The weights of the policy `spec` names (`default` or an ONNX file), for what reads the
/// network itself rather than running it (the embeddings of `dacoop generalise --ahd`).
pub fn weights_of_spec(spec: &str) -> Result<export::NetWeights, PolicyError> {
    let w = if spec == DEFAULT_SPEC {
        export::onnx_weights_from_bytes("default (fixtures/policies/default.onnx)", DEFAULT_MODEL)
    } else {
        export::read_onnx_weights(std::path::Path::new(spec))
    };
    w.map_err(|e| PolicyError::Read {
        path: spec.to_string(),
        message: e.to_string(),
    })
}

/// The policy named on a command line: `default` (the project's trained policy), `apf`
/// (the fixed-parameter baseline) or a path to an ONNX model, optionally with plain APF
/// (attention ignored by the potential field).
///
/// Models of either action space are accepted: APF-A parameters or headings (ME, D3QN-att,
/// MAAC), each flown with its own actions.
pub fn from_spec(
    spec: &str,
    lambda: f64,
    eta: f64,
    plain_apf: bool,
) -> Result<Arc<dyn Policy>, PolicyError> {
    if spec == "apf" {
        if plain_apf {
            return Err(PolicyError::Invalid(
                "--plain-apf needs a model: the apf baseline has no attention".into(),
            ));
        }
        if !(lambda.is_finite() && eta.is_finite() && eta >= 0.0) {
            return Err(PolicyError::Invalid(format!(
                "apf baseline: λ = {lambda}, η = {eta}: both must be finite, η ≥ 0"
            )));
        }
        return Ok(Arc::new(FixedApf {
            params: ApfParams { lambda, eta },
        }));
    }
    let model = Arc::new(if spec == DEFAULT_SPEC {
        default_policy()?
    } else {
        OnnxPolicy::load(spec)?
    });
    if plain_apf && model.picks_headings() {
        return Err(PolicyError::Invalid(format!(
            "--plain-apf: {spec} picks headings, not APF parameters; it has no field to make plain"
        )));
    }
    if plain_apf {
        Ok(Arc::new(PlainApf { inner: model }))
    } else {
        Ok(model)
    }
}
