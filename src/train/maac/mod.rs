//! MAAC, the paper's seventh algorithm (§ V-A: "MAPPO is selected as the backbone; the
//! attention mechanisms are employed to synthesize the observations of pursuers in the
//! centralized critic"): on-policy PPO with a decentralised actor and a centralised
//! attention critic.
//!
//! - The actor is ME's network (mean embedding over the neighbours, the pursuer's own
//!   observation, 24 headings a·15° from its own), shared by every pursuer; its 24 outputs
//!   are the logits of a categorical policy. Training samples from it; validation, like
//!   the runtime, takes its mode (the greedy pick of the export), so the export is a
//!   heading model like ME's and loads wherever ME's does.
//! - The critic ([`critic`]) sees every pursuer's observation: pursuer i's value attends
//!   from its own encoding to the others'.
//! - A round collects `parallel_episodes` episodes with the current actor (in parallel,
//!   each from its own random streams), normalises the rewards as the D3QN trainer does
//!   (running standard deviation, clip), computes advantages by GAE per pursuer, and then
//!   runs `maac.epochs` passes of `maac.minibatches` minibatches of steps: the clipped
//!   surrogate with an entropy bonus for the actor, the squared error to the returns for
//!   the critic, each with its own Adam and gradient clipping ([`ppo`]).
//!
//! The run directory, checkpoints (actor, critic and both optimisers; no replay: nothing
//! outlives its round), `--resume`, validation checkpoints, curve.csv and episodes.csv are
//! the D3QN trainer's.

pub mod critic;
pub mod ppo;

use std::sync::Arc;
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::config::ActionSpace;
use super::net::{policy_logits, PolicyNet, ACTIONS};
use super::rollout::{self, RolloutOptions};
use super::{
    export_policy, resume, summary, write_curve, Progress, RunFiles, RunOptions, RunState,
    TrainConfig, TrainError, TrainSummary,
};
use crate::arena::Arena;
use crate::policy::export::NetWeights;
use crate::policy::PolicyError;
use crate::pursuit::{episode_rng, obs_width, EnvConfig, Mode};
use critic::{Critic, CriticState};

/// The actor's sampling draws come from their own stream, so that they never shift the
/// environment's.
const SAMPLING_STREAM: u64 = 0x5a4d_91e0_0000_0000;

/// One training episode as MAAC keeps it: `n` pursuers, `steps` steps.
struct Episode {
    index: usize,
    ended: rollout::Ended,
    /// Every pursuer's observation at every step and after the last: [(steps + 1), n, w].
    obs: Vec<f32>,
    /// [steps, n] each.
    actions: Vec<u8>,
    logp: Vec<f32>,
    rewards: Vec<f64>,
    active: Vec<bool>,
    done: Vec<bool>,
}

/// Samples every pursuer's action from `logits` ([n, 24]); the log-probability of each.
fn sample(logits: &[f32], draw: &mut ChaCha8Rng, actions: &mut [u8], logp: &mut Vec<f32>) {
    let mut lp = [0.0f32; ACTIONS];
    for (i, a) in actions.iter_mut().enumerate() {
        ppo::log_softmax(&logits[i * ACTIONS..(i + 1) * ACTIONS], &mut lp);
        let u: f32 = draw.random();
        let mut pick = ACTIONS - 1;
        let mut c = 0.0;
        for (j, l) in lp.iter().enumerate() {
            c += l.exp();
            if u < c {
                pick = j;
                break;
            }
        }
        *a = pick as u8;
        logp.push(lp[pick]);
    }
}

/// Plays training episode `index` with the actor `params`, sampling its actions.
fn collect(
    params: &[f32],
    opts: &RolloutOptions<'_>,
    index: usize,
) -> Result<Episode, PolicyError> {
    let n = opts.pursuers;
    let w = obs_width(n - 1);
    let mut draw = episode_rng(opts.seed ^ SAMPLING_STREAM, index);
    let mut logp = Vec::new();
    let (mut obs, mut actions, mut rewards, mut active, mut done) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let ended = rollout::play(
        opts,
        index,
        |o, a, _attention| {
            let logits =
                policy_logits(params, o, w, true).map_err(|e| PolicyError::Invalid(e.0))?;
            sample(&logits, &mut draw, a, &mut logp);
            Ok(())
        },
        |s| {
            if obs.is_empty() {
                obs.extend_from_slice(s.obs);
            }
            obs.extend_from_slice(s.next_obs);
            actions.extend_from_slice(s.actions);
            rewards.extend_from_slice(s.rewards);
            active.extend_from_slice(s.active);
            done.extend_from_slice(s.done);
        },
    )?;
    Ok(Episode {
        index,
        ended,
        obs,
        actions,
        logp,
        rewards,
        active,
        done,
    })
}

/// A round's samples, ready for minibatches.
struct Round {
    n: usize,
    w: usize,
    /// Per step (of every episode, in order): every pursuer's observation [n · w].
    joint: Vec<f32>,
    /// Per step and pursuer [steps · n]: return, advantage (normalised), whether active,
    /// action and its log-probability when collected.
    returns: Vec<f32>,
    adv: Vec<f32>,
    mask: Vec<f32>,
    actions: Vec<u8>,
    logp: Vec<f32>,
}

impl Round {
    fn steps(&self) -> usize {
        self.returns.len() / self.n
    }
}

struct Maac<'a> {
    cfg: TrainConfig,
    files: RunFiles,
    arena: Arc<Arena>,
    env: EnvConfig,
    actor: PolicyNet,
    critic: Critic,
    run: RunState,
    sampler: ChaCha8Rng,
    pool: &'a rayon::ThreadPool,
}

/// Trains MAAC as `cfg` says into the run directory `files` (see [`super::train`]).
pub(super) fn train(
    cfg: &TrainConfig,
    arena: Arc<Arena>,
    files: RunFiles,
    opts: RunOptions,
    pool: &rayon::ThreadPool,
    progress: &dyn Fn(&Progress),
) -> Result<TrainSummary, TrainError> {
    let n = cfg.pursuers;
    let w = obs_width(n - 1);
    let m = &cfg.maac;
    let (actor, critic, run, sampler, resumed_from) = match resume(cfg, &files, opts)? {
        Some((mut run, loaded)) => {
            let ckpt = files.checkpoint();
            let bad = |e: String| TrainError::Checkpoint(format!("{}: {e}", ckpt.display()));
            let actor = PolicyNet::restore(&loaded.learner, m.lr, true)?;
            let part = |name: &str| {
                loaded
                    .extra
                    .get(name)
                    .cloned()
                    .ok_or_else(|| bad(format!("no {name}: not a checkpoint of a MAAC run")))
            };
            let state = CriticState {
                params: part("critic.params")?,
                adam_m: part("critic.adam_m")?,
                adam_v: part("critic.adam_v")?,
                adam_t: run.adam_t,
            };
            let critic = Critic::restore(n, w, m.critic_lr, &state).map_err(|e| bad(e.0))?;
            let sampler = run.sampler.rng().map_err(bad)?;
            let from = run.episode;
            run.config = cfg.clone();
            (actor, critic, run, sampler, Some(from))
        }
        None => {
            let actor = PolicyNet::new(&NetWeights::random(cfg.seed), m.lr, true)?;
            let critic = Critic::new(n, w, m.critic_lr, cfg.seed)?;
            let mut sampler = ChaCha8Rng::seed_from_u64(cfg.seed);
            sampler.set_stream(1);
            let run = RunState::fresh(cfg, &sampler);
            (actor, critic, run, sampler, None)
        }
    };
    let mut t = Maac {
        cfg: cfg.clone(),
        files,
        arena,
        env: EnvConfig {
            rule: cfg.capture_rule,
            ..EnvConfig::default()
        },
        actor,
        critic,
        run,
        sampler,
        pool,
    };
    write_curve(&t.files, &t.run)?;
    t.run(opts.stop_after, progress)?;
    Ok(summary(&t.cfg, &t.files, &t.run, resumed_from))
}

impl Maac<'_> {
    fn options(&self, mode: Mode, seed: u64, collect: bool) -> RolloutOptions<'_> {
        RolloutOptions {
            arena: &self.arena,
            env: &self.env,
            pursuers: self.cfg.pursuers,
            mode,
            actions: ActionSpace::Headings,
            seed,
            collect,
        }
    }

    fn run(
        &mut self,
        stop_after: Option<usize>,
        progress: &dyn Fn(&Progress),
    ) -> Result<(), TrainError> {
        let cfg = self.cfg.clone();
        while self.run.episode < cfg.episodes {
            let started = Instant::now();
            let first = self.run.episode;
            let next_validation = (first / cfg.validate_every + 1) * cfg.validate_every;
            let last = (first + cfg.parallel_episodes)
                .min(cfg.episodes)
                .min(next_validation);
            let t0 = Instant::now();
            let episodes = {
                let opts = self.options(Mode::Training, cfg.seed, true);
                let params = self.actor.params();
                self.pool.install(|| {
                    (first..last)
                        .into_par_iter()
                        .map(|i| collect(params, &opts, i))
                        .collect::<Result<Vec<_>, _>>()
                })?
            };
            self.run.collect_s += t0.elapsed().as_secs_f64();
            for e in &episodes {
                let x = &e.ended;
                self.run
                    .count_episode(e.index, x.outcome, x.steps, x.collisions, x.mean_return);
            }
            self.run.episode = last;
            let t1 = Instant::now();
            let round = self.round(&episodes)?;
            let steps = self.learn(&round)?;
            for r in self.run.episodes.iter_mut().rev().take(episodes.len()) {
                r.learning_steps = (steps / episodes.len().max(1) as u64) as u32;
            }
            self.run.learn_s += t1.elapsed().as_secs_f64();
            self.run.wall_s += started.elapsed().as_secs_f64();
            let at_checkpoint = last.is_multiple_of(cfg.validate_every) || last == cfg.episodes;
            if at_checkpoint {
                let t2 = Instant::now();
                self.checkpoint()?;
                let dt = t2.elapsed().as_secs_f64();
                self.run.wall_s += dt;
                self.run.checkpoint_s += dt;
            }
            progress(&Progress {
                episode: last,
                episodes: cfg.episodes,
                epsilon: 0.0,
                learning_steps: self.run.learning_steps,
                memory: 0,
                last_validation: self.run.rows.last().map(|r| r.val_success),
                checkpoint: at_checkpoint
                    .then(|| self.run.rows.last().cloned())
                    .flatten(),
            });
            if at_checkpoint && stop_after.is_some_and(|s| last >= s) {
                break;
            }
        }
        Ok(())
    }

    /// The round's samples: rewards normalised in episode, step and pursuer order (as
    /// the D3QN trainer stores them), the critic's values, advantages and returns by GAE
    /// per pursuer, advantages normalised over the round.
    fn round(&mut self, episodes: &[Episode]) -> Result<Round, TrainError> {
        let n = self.cfg.pursuers;
        let w = obs_width(n - 1);
        let (gamma, lambda) = (self.cfg.gamma as f32, self.cfg.maac.gae_lambda as f32);
        let mut r = Round {
            n,
            w,
            joint: Vec::new(),
            returns: Vec::new(),
            adv: Vec::new(),
            mask: Vec::new(),
            actions: Vec::new(),
            logp: Vec::new(),
        };
        for e in episodes {
            let steps = e.actions.len() / n;
            let values = self.critic.values(&e.obs)?;
            let mut reward = vec![0.0f32; steps * n];
            for t in 0..steps {
                for i in 0..n {
                    if e.active[t * n + i] {
                        reward[t * n + i] = self
                            .run
                            .scale
                            .normalise(e.rewards[t * n + i], self.cfg.reward_clip);
                    }
                }
            }
            let (mut adv, mut ret) = (vec![0.0f32; steps * n], vec![0.0f32; steps * n]);
            for i in 0..n {
                let live: Vec<usize> = (0..steps).filter(|&t| e.active[t * n + i]).collect();
                let Some(&end) = live.last() else { continue };
                let traj: Vec<ppo::Step> = live
                    .iter()
                    .map(|&t| ppo::Step {
                        reward: reward[t * n + i],
                        value: values[t * n + i],
                        done: e.done[t * n + i],
                    })
                    .collect();
                let (a, g) = ppo::gae(&traj, values[(end + 1) * n + i], gamma, lambda);
                for (k, &t) in live.iter().enumerate() {
                    adv[t * n + i] = a[k];
                    ret[t * n + i] = g[k];
                }
            }
            r.joint.extend_from_slice(&e.obs[..steps * n * w]);
            r.returns.extend_from_slice(&ret);
            r.adv.extend_from_slice(&adv);
            r.mask
                .extend(e.active.iter().map(|&a| if a { 1.0f32 } else { 0.0 }));
            r.actions.extend_from_slice(&e.actions);
            r.logp.extend_from_slice(&e.logp);
        }
        // Normalised over the active samples only.
        let live: Vec<usize> = (0..r.mask.len()).filter(|&j| r.mask[j] > 0.0).collect();
        let mut a: Vec<f32> = live.iter().map(|&j| r.adv[j]).collect();
        ppo::normalise(&mut a);
        for (&j, v) in live.iter().zip(a) {
            r.adv[j] = v;
        }
        Ok(r)
    }

    /// PPO's epochs over the round; the number of minibatch steps taken.
    fn learn(&mut self, r: &Round) -> Result<u64, TrainError> {
        let m = self.cfg.maac.clone();
        let (n, w) = (r.n, r.w);
        let steps = r.steps();
        if steps == 0 {
            return Ok(0);
        }
        let size = steps.div_ceil(m.minibatches);
        let mut order: Vec<usize> = (0..steps).collect();
        let mut taken = 0u64;
        let (mut obs, mut actions, mut logp, mut adv) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut joint, mut ret, mut mask) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..m.epochs {
            order.shuffle(&mut self.sampler);
            for mb in order.chunks(size) {
                obs.clear();
                actions.clear();
                logp.clear();
                adv.clear();
                joint.clear();
                ret.clear();
                mask.clear();
                for &t in mb {
                    joint.extend_from_slice(&r.joint[t * n * w..(t + 1) * n * w]);
                    for i in 0..n {
                        let j = t * n + i;
                        ret.push(r.returns[j]);
                        mask.push(r.mask[j]);
                        if r.mask[j] > 0.0 {
                            obs.extend_from_slice(&r.joint[j * w..(j + 1) * w]);
                            actions.push(r.actions[j]);
                            logp.push(r.logp[j]);
                            adv.push(r.adv[j]);
                        }
                    }
                }
                let mut loss = 0.0f64;
                if !actions.is_empty() {
                    let (clip, ent) = (m.clip as f32, m.entropy as f32);
                    let a_loss = self.actor.gradient(&obs, w, |logits, d| {
                        ppo::actor_loss(logits, &actions, &logp, &adv, clip, ent, d).loss
                    })?;
                    self.actor.step(m.max_grad_norm);
                    loss += f64::from(a_loss);
                }
                let v_loss = self
                    .critic
                    .gradient(&joint, |v, dv| ppo::value_loss(v, &ret, &mask, dv))?;
                self.critic.step(m.max_grad_norm);
                loss += f64::from(v_loss);
                taken += 1;
                self.run.learning_steps += 1;
                if loss.is_finite() {
                    self.run.window.loss_sum += loss;
                    self.run.window.losses += 1;
                }
            }
        }
        Ok(taken)
    }

    /// Validates the actor's mode (its export, as the runtime loads it), appends a curve
    /// row, keeps the best export and writes a resumable checkpoint.
    fn checkpoint(&mut self) -> Result<(), TrainError> {
        let cfg = self.cfg.clone();
        let snapshot = self.files.snapshot(self.run.episode);
        let policy = export_policy(
            &self.actor.weights(),
            ActionSpace::Headings,
            &snapshot,
            &self.files.acting(),
        )?;
        let opts = self.options(Mode::Validation, cfg.validation_seed, false);
        let indices: Vec<(usize, f64)> = (0..cfg.validation_episodes).map(|i| (i, 0.0)).collect();
        let results = self
            .pool
            .install(|| rollout::run(&policy, &opts, &indices))?;
        let row = self.run.validation_row(&cfg, &results);
        self.run.push_row(&self.files, &snapshot, row)?;
        self.run.sampler = super::RngState::of(&self.sampler);
        let state = self.actor.state();
        self.run.adam_t = state.adam_t;
        let json = serde_json::to_string(&self.run)
            .map_err(|e| TrainError::Checkpoint(format!("run state: {e}")))?;
        let c = self.critic.state();
        let extra: [(&str, &[f32]); 3] = [
            ("critic.params", &c.params),
            ("critic.adam_m", &c.adam_m),
            ("critic.adam_v", &c.adam_v),
        ];
        super::checkpoint::save(&self.files.checkpoint(), &json, &state, None, &extra)
            .map_err(TrainError::Checkpoint)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_follows_the_policy() {
        // Logits favouring action 5 heavily and 7 a little: the draws follow softmax.
        let mut logits = vec![0.0f32; ACTIONS];
        logits[5] = 4.0;
        logits[7] = 2.0;
        let mut lp = [0.0f32; ACTIONS];
        ppo::log_softmax(&logits, &mut lp);
        let mut draw = ChaCha8Rng::seed_from_u64(1);
        let mut counts = [0usize; ACTIONS];
        let mut a = [0u8];
        let mut logp = Vec::new();
        let trials = 20_000;
        for _ in 0..trials {
            logp.clear();
            sample(&logits, &mut draw, &mut a, &mut logp);
            counts[a[0] as usize] += 1;
            assert_eq!(logp[0], lp[a[0] as usize]);
        }
        for (j, &c) in counts.iter().enumerate() {
            let p = f64::from(lp[j].exp());
            let sd = (p * (1.0 - p) / trials as f64).sqrt();
            let got = c as f64 / trials as f64;
            assert!(
                (got - p).abs() < 5.0 * sd + 1e-4,
                "action {j}: {got} vs {p}"
            );
        }
    }
}
