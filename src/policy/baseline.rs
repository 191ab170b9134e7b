//! Controllers without a learned attention: the fixed-parameter APF of the paper's No-RL
//! style, and DACOOP's plain APF (a model picks λ, η; the field ignores attention).

use std::sync::Arc;

use super::{Decisions, Policy, PolicyError, Runner};
use crate::pursuit::ApfParams;

/// Every pursuer, every step, the same (λ, η) and no attention.
#[derive(Debug, Clone)]
pub struct FixedApf {
    pub params: ApfParams,
}

struct FixedRunner {
    params: ApfParams,
    width: usize,
    k: usize,
}

impl Policy for FixedApf {
    fn describe(&self) -> String {
        format!(
            "apf baseline (λ = {}, η = {:e})",
            self.params.lambda, self.params.eta
        )
    }
    fn picks_headings(&self) -> bool {
        false
    }
    fn runner(&self, k: usize) -> Result<Box<dyn Runner>, PolicyError> {
        Ok(Box::new(FixedRunner {
            params: self.params,
            width: 5 + 2 * k,
            k,
        }))
    }
}

impl Runner for FixedRunner {
    fn decide(&mut self, obs: &[f32], out: &mut Decisions) -> Result<(), PolicyError> {
        let rows = obs.len() / self.width;
        out.params.extend(std::iter::repeat_n(self.params, rows));
        out.actions.extend(std::iter::repeat_n(None, rows));
        out.attention
            .extend(std::iter::repeat_n(0.0, rows * self.k));
        Ok(())
    }
}

/// A model's actions with its attention zeroed: DACOOP's plain APF.
pub struct PlainApf {
    pub inner: Arc<dyn Policy>,
}

struct PlainRunner {
    inner: Box<dyn Runner>,
}

impl Policy for PlainApf {
    fn describe(&self) -> String {
        format!(
            "{} with plain APF (attention not used by the field)",
            self.inner.describe()
        )
    }
    /// Only models of APF-A parameters are made plain (`from_spec` refuses the rest).
    fn picks_headings(&self) -> bool {
        false
    }
    fn runner(&self, k: usize) -> Result<Box<dyn Runner>, PolicyError> {
        Ok(Box::new(PlainRunner {
            inner: self.inner.runner(k)?,
        }))
    }
}

impl Runner for PlainRunner {
    fn decide(&mut self, obs: &[f32], out: &mut Decisions) -> Result<(), PolicyError> {
        let start = out.attention.len();
        self.inner.decide(obs, out)?;
        out.attention[start..].iter_mut().for_each(|a| *a = 0.0);
        Ok(())
    }
}
