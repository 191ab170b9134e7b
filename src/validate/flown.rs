//! Validation episodes flown the way the gateway flies them: its control tick
//! ([`Pursuit::tick`]) decides from measured poses, its `[control]` handling (the
//! end-game rule, and the safety filter on predicted poses too: [`crate::control::lag`])
//! and its safety filter shape every setpoint, and the simulated fleet's vehicle
//! dynamics ([`Vehicle::step`], the code the loopback vehicles run) answer them, with
//! mocap rate, latency and noise and late setpoints as the vehicle model says. No sockets and no clocks: an episode is a pure
//! function of its seed, so results for a seed still do not depend on the thread count.

use std::collections::VecDeque;
use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::vehicle::VehicleModel;
use super::{episode_rng, EpisodeResult, Options, ValidateError};
use crate::arena::Arena;
use crate::control::{Lag, Pursuit, Rules};
use crate::frames::Arena3;
use crate::geom::Vec2;
use crate::policy::{Policy, PolicyError};
use crate::pursuit::{Collision, Draws, EnvConfig, Outcome, World};
use crate::sim::dynamics::{DynamicsParams, Vehicle};

/// The vehicles' physics step (s): the simulated fleet's.
const PHYSICS_DT: f64 = 0.01;

/// What a flown validation needs besides the usual options.
#[derive(Debug, Clone)]
pub struct Flown {
    pub model: VehicleModel,
    /// The control law's rules (rate, speeds, safety distances, `[control]`); their roles
    /// are replaced by the episode's pursuers and an evader drone.
    pub rules: Rules,
    /// The flight altitude (m).
    pub altitude_m: f64,
}

impl Flown {
    /// The rules for `n` pursuers and an evader drone, in that order (the order the
    /// tick's setpoints and the safety filter's arrays follow).
    pub fn rules_for(&self, n: usize) -> Rules {
        let mut rules = self.rules.clone();
        rules.roles = Rules::team(n).roles;
        rules
    }
}

/// The random stream of an episode's mocap noise and setpoint timing: apart from the
/// reset and zigzag draws, so the starts are `validate --seed S`'s episode for episode.
pub fn timing_rng(seed: u64, index: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7469_6d69_6e67);
    rng.set_stream(index as u64);
    rng
}

/// Runs every episode of `opts` flown; results in episode order.
pub(super) fn run(
    policy: &dyn Policy,
    opts: &Options,
    flown: &Flown,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<EpisodeResult>, ValidateError> {
    let rules = Arc::new(flown.rules_for(opts.pursuers));
    (0..opts.episodes)
        .into_par_iter()
        .map(|index| {
            let r = episode(policy, opts, flown, &rules, index);
            progress(1);
            r
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(ValidateError::from)
}

/// A standard normal draw (Box–Muller).
fn gauss<D: Draws>(rng: &mut D) -> f64 {
    let u1 = 1.0 - rng.uniform();
    let u2 = rng.uniform();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// One episode from `validate --seed S` episode `index`'s start.
fn episode(
    policy: &dyn Policy,
    opts: &Options,
    flown: &Flown,
    rules: &Rules,
    index: usize,
) -> Result<EpisodeResult, PolicyError> {
    let mut rng = episode_rng(opts.seed, index);
    let world = World::reset(&opts.arena, opts.pursuers, &mut rng);
    let end = fly(
        policy,
        &opts.arena,
        &opts.env,
        &flown.model,
        rules,
        flown.altitude_m,
        &world,
        rng,
        timing_rng(opts.seed, index),
    )?;
    Ok(EpisodeResult { index, ..end })
}

/// Flies one pursuit from `world`'s positions at `altitude_m`: `rules` must list its
/// pursuers and then an evader drone ([`Flown::rules_for`]); `zigzag` feeds the evader's draws, `timing` the
/// mocap noise and setpoint delays. Returns how it ended (with index 0).
#[allow(clippy::too_many_arguments)]
pub fn fly(
    policy: &dyn Policy,
    arena: &Arc<Arena>,
    env: &EnvConfig,
    model: &VehicleModel,
    rules: &Rules,
    altitude_m: f64,
    world: &World,
    zigzag: ChaCha8Rng,
    mut timing: ChaCha8Rng,
) -> Result<EpisodeResult, PolicyError> {
    let n = world.n();
    let mut pursuit = Pursuit::new(
        arena.clone(),
        env.clone(),
        policy.runner(n.saturating_sub(1))?,
        &world.positions,
        world.evader,
        0,
    )
    .with_headings(policy.picks_headings())
    .with_rng(zigzag);
    let z = altitude_m;
    let mut vehicles: Vec<Vehicle> = world
        .positions
        .iter()
        .chain(std::iter::once(&world.evader))
        .map(|p| Vehicle::at(Arena3::new(p.x / 1000.0, p.y / 1000.0, z)))
        .collect();
    let lagged = model.dynamics();
    let exact = DynamicsParams {
        tau: 0.0,
        accel_limit: f64::INFINITY,
        max_speed: model.max_speed_mps,
    };
    let dynamics: Vec<DynamicsParams> = (0..=n)
        .map(|i| {
            if i < n || model.evader_lags {
                lagged
            } else {
                exact
            }
        })
        .collect();
    let per_tick = (env.dt / PHYSICS_DT).round().max(1.0) as usize;
    let jitter_steps = (model.setpoint_jitter_ms / 1000.0 / PHYSICS_DT).round() as u32;
    // Positions at the last physics steps, as far back as a mocap frame can be old
    // (latency plus one frame period), for the frame the gateway sees.
    let frame_s = if model.mocap_rate_hz > 0.0 {
        1.0 / model.mocap_rate_hz
    } else {
        0.0
    };
    let keep = ((model.mocap_latency_ms / 1000.0 + frame_s) / PHYSICS_DT).ceil() as usize + 2;
    let mut history: VecDeque<Vec<Vec2>> =
        VecDeque::from([vehicles.iter().map(|v| v.position.plane_mm()).collect()]);
    let mut targets = vec![Arena3::default(); n + 1];
    let mut lag = Lag::new(rules);
    let mut step = 0usize;
    loop {
        // The latest mocap frame the gateway has: published at the mocap rate, `latency`
        // before now.
        let now = step as f64 * PHYSICS_DT;
        let seen = now - model.mocap_latency_ms / 1000.0;
        let frame = if model.mocap_rate_hz > 0.0 {
            (seen * model.mocap_rate_hz).floor() / model.mocap_rate_hz
        } else {
            seen
        };
        let at = ((frame / PHYSICS_DT + 1e-9).floor().max(0.0) as usize).min(step);
        let noise = model.mocap_noise_m * 1000.0;
        // `history` holds steps `step + 1 − len ..= step`.
        let oldest = step + 1 - history.len();
        let poses: Vec<Vec2> = history[at.saturating_sub(oldest)]
            .iter()
            .map(|&p| {
                if noise > 0.0 {
                    p + Vec2::new(gauss(&mut timing), gauss(&mut timing)) * noise
                } else {
                    p
                }
            })
            .collect();
        let out = pursuit.tick(&poses[..n], poses[n])?;
        if let Some(outcome) = out.outcome {
            return Ok(EpisodeResult {
                index: 0,
                outcome,
                steps: out.t,
                collision: Collision::ending(&out.collisions),
                first_capture: pursuit.world().first_capture,
            });
        }
        let mut setpoints = out.pursuer_velocity.clone();
        lag.endgame(arena, rules, pursuit.world(), &mut setpoints);
        setpoints.push(out.evader_velocity);
        let measured: Vec<Option<Arena3>> = poses
            .iter()
            .map(|p| Some(Arena3::new(p.x / 1000.0, p.y / 1000.0, z)))
            .collect();
        let mut hover = vec![false; n + 1];
        lag.filter(arena, rules, &measured, &mut setpoints, &mut hover);
        let late = if jitter_steps > 0 {
            timing.integer(0, jitter_steps) as usize
        } else {
            0
        };
        for k in 0..per_tick {
            if k == late {
                targets.clone_from(&setpoints);
            }
            for ((v, t), d) in vehicles.iter_mut().zip(&targets).zip(&dynamics) {
                v.step(*t, PHYSICS_DT, d);
            }
            step += 1;
            if history.len() == keep {
                history.pop_front();
            }
            history.push_back(vehicles.iter().map(|v| v.position.plane_mm()).collect());
        }
        if late >= per_tick {
            targets.clone_from(&setpoints);
        }
        // A pursuit the tick has not ended by its step limit (it judges timeouts itself)
        // cannot run on: a guard against a model that never ends.
        if out.t > env.max_steps + 1 {
            return Ok(EpisodeResult {
                index: 0,
                outcome: Outcome::Timeout,
                steps: out.t,
                collision: None,
                first_capture: pursuit.world().first_capture,
            });
        }
    }
}
