//! What the validator expects of a campaign's trials, before anyone flies: trial k's start
//! (`dacoop validate --seed S` episode k) flown by the gateway's own tick and safety filter
//! against a vehicle model ([`crate::validate::fly`], what `validate --vehicle` runs).

use std::sync::Arc;

use rayon::prelude::*;
use serde::Serialize;

use crate::arena::Arena;
use crate::gateway::config::{GatewayConfig, Role};
use crate::policy::{Policy, PolicyError};
use crate::pursuit::{Outcome, World};
use crate::validate::{episode_rng, fly, timing_rng, Flown, VehicleModel};

/// One trial as the validator flies it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Prediction {
    /// `captured`, `timeout` or `collision`.
    #[schema(value_type = String)]
    pub outcome: Outcome,
    pub steps: u32,
    /// Pursuit time to capture (s), when captured.
    pub capture_time_s: Option<f64>,
}

/// The pursuers `cfg` flies.
pub fn pursuers(cfg: &GatewayConfig) -> usize {
    cfg.drones
        .iter()
        .filter(|d| d.role == Role::Pursuer)
        .count()
}

/// Trials `0..trials` of `seed`, flown with `model`'s vehicles under `cfg`'s speeds, rate,
/// duration and safety rules; in trial order. Pure: the same inputs give the same
/// predictions, whatever the thread count.
pub fn predict(
    policy: &dyn Policy,
    arena: &Arc<Arena>,
    cfg: &GatewayConfig,
    seed: u64,
    trials: u32,
    model: &VehicleModel,
) -> Result<Vec<Prediction>, PolicyError> {
    predict_until(policy, arena, cfg, seed, trials, model, &|| false).map(Option::unwrap_or_default)
}

/// [`predict`], cancelled when `stop` says so: `None` then, within one trial's flight
/// of the call that says so (each trial asks before it flies).
pub fn predict_until(
    policy: &dyn Policy,
    arena: &Arc<Arena>,
    cfg: &GatewayConfig,
    seed: u64,
    trials: u32,
    model: &VehicleModel,
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<Option<Vec<Prediction>>, PolicyError> {
    let n = pursuers(cfg);
    let env = cfg.env();
    let flown = Flown {
        model: model.clone(),
        rules: cfg.rules(),
        altitude_m: cfg.altitude_m,
    };
    let rules = flown.rules_for(n);
    let all: Vec<Option<Prediction>> = (0..trials as usize)
        .into_par_iter()
        .map(|k| {
            if stop() {
                return Ok(None);
            }
            let mut rng = episode_rng(seed, k);
            let world = World::reset(arena, n, &mut rng);
            let end = fly(
                policy,
                arena,
                &env,
                model,
                &rules,
                flown.altitude_m,
                &world,
                rng,
                timing_rng(seed, k),
            )?;
            let (outcome, steps) = (end.outcome, end.steps);
            Ok(Some(Prediction {
                outcome,
                steps,
                capture_time_s: (outcome == Outcome::Captured).then_some(steps as f64 * env.dt),
            }))
        })
        .collect::<Result<_, PolicyError>>()?;
    Ok(all.into_iter().collect())
}
