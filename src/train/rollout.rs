//! Episodes for training and checkpoint validation, in parallel on the pursuit core that
//! `validate` runs: each episode draws the environment from `pursuit::episode_rng(seed,
//! index)`, so a validation-mode rollout with ε = 0 is the very episode `dacoop validate`
//! runs for that seed and index.
//!
//! Owns: ε-greedy exploration and the per-pursuer transitions of an episode. Must not
//! touch: the replay or the learner (the trainer stores what comes back, in episode order).

use rand::Rng;
use rayon::prelude::*;

use super::config::ActionSpace;
use crate::arena::Arena;
use crate::geom::Vec2;
use crate::policy::{Decisions, Policy, PolicyError};
use crate::pursuit::episode_rng;
use crate::pursuit::{
    action_heading, decode_action, obs_width, EnvConfig, Mode, Outcome, NUM_ACTIONS,
};

/// What a batch of episodes runs.
#[derive(Debug, Clone, Copy)]
pub struct RolloutOptions<'a> {
    pub arena: &'a Arena,
    pub env: &'a EnvConfig,
    pub pursuers: usize,
    pub mode: Mode,
    pub actions: ActionSpace,
    pub seed: u64,
    /// Keep each pursuer's transitions (training).
    pub collect: bool,
}

/// One pursuer's transition with its raw reward.
#[derive(Debug, Clone, PartialEq)]
pub struct RawTransition {
    pub obs: Vec<f32>,
    pub action: u8,
    pub reward: f64,
    pub next_obs: Vec<f32>,
    pub done: bool,
}

/// One episode.
#[derive(Debug, Clone)]
pub struct Rollout {
    pub index: usize,
    pub outcome: Outcome,
    pub steps: u32,
    /// Collisions (training mode goes on after them).
    pub collisions: u32,
    /// Sum of raw rewards of active pursuers over the episode, divided by the pursuer count.
    pub mean_return: f64,
    pub transitions: Vec<RawTransition>,
}

/// ε-greedy draws come from their own stream, so that exploration never shifts the
/// environment's.
const EXPLORATION_STREAM: u64 = 0x5eed_e9b1_0000_0000;

/// Runs episodes `indices` of `policy`, each with its ε, in parallel (rayon); results in
/// the order given.
pub fn run(
    policy: &dyn Policy,
    opts: &RolloutOptions<'_>,
    indices: &[(usize, f64)],
) -> Result<Vec<Rollout>, PolicyError> {
    indices
        .par_iter()
        .map(|&(index, epsilon)| episode(policy, opts, index, epsilon))
        .collect()
}

fn episode(
    policy: &dyn Policy,
    opts: &RolloutOptions<'_>,
    index: usize,
    epsilon: f64,
) -> Result<Rollout, PolicyError> {
    let n = opts.pursuers;
    let k = n - 1;
    let width = obs_width(k);
    let mut runner = policy.runner(k)?;
    let mut explore = episode_rng(opts.seed ^ EXPLORATION_STREAM, index);
    let mut decisions = Decisions::default();
    let mut transitions = Vec::new();
    let ended = play(
        opts,
        index,
        |obs, actions, attention| {
            decisions.clear();
            runner.decide(obs, &mut decisions)?;
            for (i, a) in actions.iter_mut().enumerate() {
                let greedy = decisions.actions.get(i).copied().flatten().unwrap_or(0);
                *a = if epsilon > 0.0 && explore.random::<f64>() < epsilon {
                    explore.random_range(0..NUM_ACTIONS as u8)
                } else {
                    greedy
                };
            }
            if opts.actions == ActionSpace::ApfA {
                attention.copy_from_slice(&decisions.attention[..n * k]);
            }
            Ok(())
        },
        |s| {
            if opts.collect {
                for i in (0..n).filter(|&i| s.active[i]) {
                    transitions.push(RawTransition {
                        obs: s.obs[i * width..(i + 1) * width].to_vec(),
                        action: s.actions[i],
                        reward: s.rewards[i],
                        next_obs: s.next_obs[i * width..(i + 1) * width].to_vec(),
                        done: s.done[i],
                    });
                }
            }
        },
    )?;
    Ok(Rollout {
        index,
        outcome: ended.outcome,
        steps: ended.steps,
        collisions: ended.collisions,
        mean_return: ended.mean_return,
        transitions,
    })
}

/// One step of an episode, as [`play`] hands it to its observer: every pursuer's
/// observation before and after it (row after row, `5 + 2K` each), action and raw reward,
/// whether it was active before the step (its transition counts) and whether its episode
/// is over after it.
pub struct StepView<'a> {
    pub obs: &'a [f32],
    pub actions: &'a [u8],
    pub rewards: &'a [f64],
    pub next_obs: &'a [f32],
    pub active: &'a [bool],
    pub done: &'a [bool],
}

/// How an episode [`play`]ed ended.
#[derive(Debug, Clone, Copy)]
pub struct Ended {
    pub outcome: Outcome,
    pub steps: u32,
    pub collisions: u32,
    /// Sum of raw rewards of active pursuers over the episode, divided by the pursuer count.
    pub mean_return: f64,
}

/// Plays episode `index` of `opts.seed` to its end: `choose` picks every pursuer's action
/// from the observations (and, for APF-A, fills the attention scores, K a pursuer; they
/// start at zero: plain APF), `on_step` sees each step. The environment's draws are the
/// episode's own (`pursuit::episode_rng`), whatever the choices draw.
pub fn play(
    opts: &RolloutOptions<'_>,
    index: usize,
    mut choose: impl FnMut(&[f32], &mut [u8], &mut [f64]) -> Result<(), PolicyError>,
    mut on_step: impl FnMut(StepView<'_>),
) -> Result<Ended, PolicyError> {
    let n = opts.pursuers;
    let k = n - 1;
    let width = obs_width(k);
    let mut rng = episode_rng(opts.seed, index);
    let mut world = crate::pursuit::World::reset(opts.arena, n, &mut rng);
    let mut obs64 = vec![0.0f64; n * width];
    let mut obs = vec![0.0f32; n * width];
    let mut next = vec![0.0f32; n * width];
    let mut actions = vec![0u8; n];
    let mut params = Vec::with_capacity(n);
    let mut attention = vec![0.0f64; n * k];
    let mut headings = vec![Vec2::zeros(); n];
    let mut done = vec![false; n];
    let (mut collisions, mut total) = (0u32, 0.0f64);
    world.observe(opts.env.perception, &mut obs64);
    for (o, v) in obs.iter_mut().zip(&obs64) {
        *o = *v as f32;
    }
    loop {
        attention.fill(0.0);
        choose(&obs, &mut actions, &mut attention)?;
        if opts.actions != ActionSpace::ApfA {
            attention.fill(0.0);
        }
        params.clear();
        for i in 0..n {
            params.push(decode_action(actions[i] as usize));
            headings[i] = action_heading(actions[i], world.headings[i]);
        }
        let active: Vec<bool> = world.status.iter().map(|s| !s.is_done()).collect();
        let report = match opts.actions {
            ActionSpace::Headings => {
                world.step_headings(opts.arena, opts.env, opts.mode, &headings, &mut rng)
            }
            _ => world.step(
                opts.arena, opts.env, opts.mode, &params, &attention, &mut rng,
            ),
        };
        collisions += report.collided.iter().filter(|&&c| c).count() as u32;
        total += (0..n)
            .filter(|&i| active[i])
            .map(|i| report.rewards[i])
            .sum::<f64>();
        world.observe(opts.env.perception, &mut obs64);
        for (o, v) in next.iter_mut().zip(&obs64) {
            *o = *v as f32;
        }
        for (d, s) in done.iter_mut().zip(&world.status) {
            *d = s.is_done();
        }
        on_step(StepView {
            obs: &obs,
            actions: &actions,
            rewards: &report.rewards,
            next_obs: &next,
            active: &active,
            done: &done,
        });
        std::mem::swap(&mut obs, &mut next);
        if let Some(outcome) = report.outcome {
            return Ok(Ended {
                outcome,
                steps: world.t,
                collisions,
                mean_return: total / n as f64,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::policy::export::{write_onnx, NetWeights};
    use crate::policy::OnnxPolicy;
    use crate::validate;

    fn policy(seed: u64) -> (tempfile::TempDir, OnnxPolicy) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("p.onnx");
        write_onnx(&NetWeights::random(seed), &p).unwrap();
        let pol = OnnxPolicy::load(p.to_str().unwrap()).unwrap();
        (dir, pol)
    }

    #[test]
    fn validate_runs_a_heading_model_as_the_trainer_acts_on_it() {
        let dir = tempfile::tempdir().unwrap();
        let (tagged, plain) = (dir.path().join("h.onnx"), dir.path().join("p.onnx"));
        let w = NetWeights::random(21);
        crate::policy::export::write_onnx_headings(&w, &tagged).unwrap();
        write_onnx(&w, &plain).unwrap();
        let heading = OnnxPolicy::load(tagged.to_str().unwrap()).unwrap();
        assert!(heading.picks_headings());
        assert!(OnnxPolicy::load_apf(tagged.to_str().unwrap()).is_err());
        let arena = Arc::new(Arena::load("training").unwrap());
        let env = EnvConfig::default();
        let opts = RolloutOptions {
            arena: &arena,
            env: &env,
            pursuers: 4,
            mode: Mode::Validation,
            actions: ActionSpace::Headings,
            seed: 9,
            collect: false,
        };
        let idx: Vec<(usize, f64)> = (0..24).map(|i| (i, 0.0)).collect();
        // The trainer acts on an untagged copy of the same network.
        let ours = run(
            &OnnxPolicy::load(plain.to_str().unwrap()).unwrap(),
            &opts,
            &idx,
        )
        .unwrap();
        let vopts = validate::Options {
            episodes: 24,
            seed: 9,
            pursuers: 4,
            arena: arena.clone(),
            env: env.clone(),
            record: None,
            vehicle: None,
        };
        let theirs = validate::run(&heading, &vopts, &|_| {}).unwrap();
        assert_eq!(theirs.action_space, "headings");
        for (a, b) in ours.iter().zip(&theirs.results) {
            assert_eq!((a.index, a.outcome, a.steps), (b.index, b.outcome, b.steps));
        }
        // The same network read as (λ, η) flies other episodes.
        let as_apf = OnnxPolicy::load(plain.to_str().unwrap()).unwrap();
        let apf = validate::run(&as_apf, &vopts, &|_| {}).unwrap();
        assert_eq!(apf.action_space, "apf-a");
        assert_ne!(
            apf.results.iter().map(|r| r.steps).collect::<Vec<_>>(),
            theirs.results.iter().map(|r| r.steps).collect::<Vec<_>>()
        );
    }

    #[test]
    fn a_greedy_validation_rollout_is_the_episode_validate_runs() {
        let (_d, pol) = policy(11);
        let arena = Arc::new(Arena::load("training").unwrap());
        let env = EnvConfig::default();
        let opts = RolloutOptions {
            arena: &arena,
            env: &env,
            pursuers: 3,
            mode: Mode::Validation,
            actions: ActionSpace::ApfA,
            seed: 5,
            collect: false,
        };
        let idx: Vec<(usize, f64)> = (0..16).map(|i| (i, 0.0)).collect();
        let ours = run(&pol, &opts, &idx).unwrap();
        let theirs = validate::run(
            &pol,
            &validate::Options {
                episodes: 16,
                seed: 5,
                pursuers: 3,
                arena: arena.clone(),
                env: env.clone(),
                record: None,
                vehicle: None,
            },
            &|_| {},
        )
        .unwrap();
        for (a, b) in ours.iter().zip(&theirs.results) {
            assert_eq!((a.index, a.outcome, a.steps), (b.index, b.outcome, b.steps));
        }
        assert_eq!(ours.len(), 16);
    }

    #[test]
    fn training_rollouts_go_on_after_collisions_and_keep_active_pursuers_only() {
        let (_d, pol) = policy(12);
        let arena = Arena::load("training").unwrap();
        let env = EnvConfig::default();
        let opts = RolloutOptions {
            arena: &arena,
            env: &env,
            pursuers: 3,
            mode: Mode::Training,
            actions: ActionSpace::ApfA,
            seed: 3,
            collect: true,
        };
        let idx: Vec<(usize, f64)> = (0..6).map(|i| (i, 1.0)).collect();
        let rs = run(&pol, &opts, &idx).unwrap();
        // Random actions collide often; training mode never ends an episode for it.
        assert!(rs.iter().any(|r| r.collisions > 0));
        for r in &rs {
            assert_ne!(r.outcome, Outcome::Collision);
            // Each pursuer contributes one transition per step while active and none
            // after its last (done) one: at most 3 per step, exactly one done each.
            assert!(r.transitions.len() <= 3 * r.steps as usize);
            assert_eq!(r.transitions.iter().filter(|t| t.done).count(), 3);
            assert!(r
                .transitions
                .iter()
                .all(|t| t.obs.len() == 9 && t.action < 24));
            if r.outcome == Outcome::Timeout {
                assert_eq!(r.steps, env.max_steps);
            }
        }
        // ε = 1 explores: many different actions.
        let mut seen = [false; 24];
        for t in rs.iter().flat_map(|r| &r.transitions) {
            seen[t.action as usize] = true;
        }
        assert!(seen.iter().filter(|&&s| s).count() > 20);
        // The same indices give the same episodes.
        let again = run(&pol, &opts, &idx).unwrap();
        assert_eq!(rs[2].transitions, again[2].transitions);
    }

    #[test]
    fn heading_actions_turn_towards_their_direction() {
        // Relative to the pursuer's own heading, counter-clockwise as the observation's φ.
        let own = Vec2::new(0.0, 2.0);
        assert!((action_heading(0, own) - Vec2::new(0.0, 1.0)).norm() < 1e-12);
        assert!((action_heading(6, own) - Vec2::new(-1.0, 0.0)).norm() < 1e-12);
        assert!((action_heading(18, own) - Vec2::new(1.0, 0.0)).norm() < 1e-12);
        let h = Vec2::new(0.6, 0.8);
        for a in 0..24u8 {
            let v = action_heading(a, h);
            let cross = h.x * v.y - h.y * v.x;
            let phi = h.dot(&v).clamp(-1.0, 1.0).acos() * if cross > 0.0 { 1.0 } else { -1.0 };
            let want = (a as f64 * 15.0).to_radians();
            let want = if want > std::f64::consts::PI + 1e-9 {
                want - std::f64::consts::TAU
            } else {
                want
            };
            assert!(
                (phi - want).abs() < 1e-9
                    || (a == 12 && (phi.abs() - std::f64::consts::PI).abs() < 1e-9),
                "{a}: {phi}"
            );
        }
        let (_d, pol) = policy(13);
        let arena = Arena::load("training").unwrap();
        let env = EnvConfig::default();
        let opts = RolloutOptions {
            arena: &arena,
            env: &env,
            pursuers: 3,
            mode: Mode::Training,
            actions: ActionSpace::Headings,
            seed: 4,
            collect: true,
        };
        let r = &run(&pol, &opts, &[(0, 0.5)]).unwrap()[0];
        assert!(!r.transitions.is_empty());
    }
}
