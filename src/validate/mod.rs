//! Headless validation: many validation-mode episodes of a policy, in parallel, with
//! success, collision and timeout rates.
//!
//! Owns: the batched episode runner and its statistics. Must not touch: terminals (the
//! caller passes a progress callback), the policy's internals.
//!
//! Lanes (two a thread) take episodes from one queue, in index order. A lane runs up to
//! `SLOTS` episodes in lock-step, so that one policy call decides for every pursuer of
//! every running episode, and starts the next episode in the queue as soon as one ends.
//! Which episodes share a call therefore depends on timing, and nothing else does: each
//! episode draws from its own random stream (the seed, stream = episode index), and a
//! row's inference gives the same bits whatever batch it is in (see
//! `policy::onnx::CONCRETE_MIN_ROWS`; `tests/onnx_exports.rs` checks it). The results for
//! a seed never depend on the thread count.

mod flown;
mod record;
pub mod vehicle;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use crate::arena::Arena;
use crate::geom::Vec2;
use crate::policy::{Decisions, Policy, PolicyError};
use crate::pursuit::{obs_width, Collision, CollisionKind, EnvConfig, Mode, Outcome, World};

pub use flown::{fly, timing_rng, Flown};
pub use record::Recorder;
pub use vehicle::VehicleModel;

/// Lanes per worker thread (two, so that a thread whose lane is in its tail still has
/// another to run).
pub const LANES_PER_THREAD: usize = 2;
/// Episodes a lane runs at once: 192 rows a policy call with 3 pursuers. 1000 episodes of
/// the authors' policy on 2 threads: 1.26-1.32 s at 4 lanes of 64, 1.30-1.32 s at 4 of
/// 48 or 80, 1.49-1.54 s at 2 of 128, 1.44-1.48 s at 8 lanes dealt episodes in turn.
pub const SLOTS: usize = 64;

/// What to run.
#[derive(Debug, Clone)]
pub struct Options {
    pub episodes: usize,
    pub seed: u64,
    pub pursuers: usize,
    pub arena: Arc<Arena>,
    pub env: EnvConfig,
    /// Write each episode's trajectory here.
    pub record: Option<PathBuf>,
    /// Fly the episodes through the gateway's tick and a vehicle model instead of the
    /// reference's kinematics.
    pub vehicle: Option<Flown>,
}

/// Why a validation run stopped.
#[derive(Debug, thiserror::Error)]
pub enum ValidateError {
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("cannot write recording {path}: {source}")]
    Record {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{0}")]
    Invalid(String),
}

/// One episode's result.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct EpisodeResult {
    pub index: usize,
    pub outcome: Outcome,
    pub steps: u32,
    /// The collision that ended the episode ([`Collision::ending`] of its last step's).
    pub collision: Option<Collision>,
    /// The step of the first capture, whatever the outcome.
    pub first_capture: Option<u32>,
}

/// Collision episodes by what ended them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct CollisionBreakdown {
    /// With a pursuer that had captured (or captured in that step).
    pub captured_pursuer: usize,
    /// Between two pursuers still chasing.
    pub active_pursuer: usize,
    pub obstacle: usize,
    pub wall: usize,
}

impl CollisionBreakdown {
    /// The breakdown of `results`' collisions.
    pub fn of(results: &[EpisodeResult]) -> CollisionBreakdown {
        let mut b = CollisionBreakdown::default();
        for c in results.iter().filter_map(|r| r.collision) {
            *b.count_mut(c.kind) += 1;
        }
        b
    }

    /// The count of one kind.
    pub fn count(&self, kind: CollisionKind) -> usize {
        let mut copy = *self;
        *copy.count_mut(kind)
    }

    fn count_mut(&mut self, kind: CollisionKind) -> &mut usize {
        match kind {
            CollisionKind::CapturedPursuer => &mut self.captured_pursuer,
            CollisionKind::ActivePursuer => &mut self.active_pursuer,
            CollisionKind::Obstacle => &mut self.obstacle,
            CollisionKind::Wall => &mut self.wall,
        }
    }
}

/// A proportion with its 95% Wilson score interval.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Rate {
    pub rate: f64,
    pub low: f64,
    pub high: f64,
}

impl Rate {
    /// `k` of `n`, with the Wilson interval at z = 1.96.
    pub fn wilson(k: usize, n: usize) -> Rate {
        if n == 0 {
            return Rate {
                rate: 0.0,
                low: 0.0,
                high: 1.0,
            };
        }
        let (k, n, z) = (k as f64, n as f64, 1.96f64);
        let p = k / n;
        let denom = 1.0 + z * z / n;
        let centre = (p + z * z / (2.0 * n)) / denom;
        let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
        Rate {
            rate: p,
            low: (centre - half).max(0.0),
            high: (centre + half).min(1.0),
        }
    }
}

/// Outcome counts and rates over some episodes or trials, with 95 % Wilson intervals.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Rates {
    /// How many outcomes are counted.
    pub counted: usize,
    pub successes: usize,
    pub collisions: usize,
    pub timeouts: usize,
    pub success_rate: f64,
    pub collision_rate: f64,
    pub timeout_rate: f64,
    pub success_ci95: [f64; 2],
    pub collision_ci95: [f64; 2],
    pub timeout_ci95: [f64; 2],
    /// Mean over the captures (s); None without one.
    pub mean_capture_time_s: Option<f64>,
}

impl Rates {
    /// The rates of these outcomes (and capture times).
    pub fn of(outcomes: &[(Outcome, Option<f64>)]) -> Rates {
        let n = outcomes.len();
        let count = |o: Outcome| outcomes.iter().filter(|(x, _)| *x == o).count();
        let (s, c, t) = (
            count(Outcome::Captured),
            count(Outcome::Collision),
            count(Outcome::Timeout),
        );
        let times: Vec<f64> = outcomes
            .iter()
            .filter(|(o, _)| *o == Outcome::Captured)
            .filter_map(|(_, t)| *t)
            .collect();
        let (rs, rc, rt) = (Rate::wilson(s, n), Rate::wilson(c, n), Rate::wilson(t, n));
        Rates {
            counted: n,
            successes: s,
            collisions: c,
            timeouts: t,
            success_rate: rs.rate,
            collision_rate: rc.rate,
            timeout_rate: rt.rate,
            success_ci95: [rs.low, rs.high],
            collision_ci95: [rc.low, rc.high],
            timeout_ci95: [rt.low, rt.high],
            mean_capture_time_s: (!times.is_empty())
                .then(|| times.iter().sum::<f64>() / times.len() as f64),
        }
    }
}

/// The results of a validation run.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub policy: String,
    pub arena: String,
    pub pursuers: usize,
    /// `reference` (the reference's kinematics) or the vehicle model flown.
    pub vehicle: String,
    /// The episode rule the outcomes were judged by ([`crate::pursuit::CaptureRule`]).
    pub rule: String,
    /// What the policy's actions are: `apf-a` (λ, η) or `headings`.
    pub action_space: String,
    /// The seed, or the first of `seeds`.
    pub seed: u64,
    /// Every seed whose episodes are counted here (one, unless pooled).
    pub seeds: Vec<u64>,
    pub episodes: usize,
    pub successes: usize,
    pub collisions: usize,
    pub timeouts: usize,
    pub success_rate: f64,
    pub collision_rate: f64,
    pub timeout_rate: f64,
    pub success_ci95: [f64; 2],
    pub collision_ci95: [f64; 2],
    pub timeout_ci95: [f64; 2],
    /// Mean over successful episodes, in seconds; null when none succeeded.
    pub mean_capture_time_s: Option<f64>,
    /// Half-width of its 95% interval.
    pub capture_time_ci95_s: Option<f64>,
    /// Collisions by what ended the episode.
    pub collision_breakdown: CollisionBreakdown,
    /// Episodes in which some pursuer captured, whatever the outcome.
    pub first_captures: usize,
    pub first_capture_rate: f64,
    pub first_capture_ci95: [f64; 2],
    /// Mean time of the first capture over those episodes (s).
    pub mean_first_capture_time_s: Option<f64>,
    /// Environment steps simulated, over all episodes.
    pub steps: u64,
    pub wall_s: f64,
    pub steps_per_s: f64,
    pub threads: usize,
    #[serde(skip)]
    pub results: Vec<EpisodeResult>,
}

/// Runs `opts.episodes` validation episodes of `policy`; `progress` is called with the
/// number of episodes each time some finish.
pub fn run(
    policy: &dyn Policy,
    opts: &Options,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Summary, ValidateError> {
    if opts.pursuers < 2 {
        return Err(ValidateError::Invalid(format!(
            "--pursuers {}: DACOOP-A needs at least 2 pursuers (each sees N − 1 neighbours)",
            opts.pursuers
        )));
    }
    let k = opts.pursuers - 1;
    opts.env
        .rule
        .check(opts.pursuers)
        .map_err(ValidateError::Invalid)?;
    opts.arena
        .check_team(opts.pursuers, opts.env.teammate_collision)
        .map_err(ValidateError::Invalid)?;
    // Fail early, on the calling thread, if the policy cannot run this swarm.
    drop(policy.runner(k)?);
    if let Some(flown) = &opts.vehicle {
        if opts.record.is_some() {
            return Err(ValidateError::Invalid(
                "--record writes the reference's kinematics; it does not combine with --vehicle"
                    .into(),
            ));
        }
        let start = Instant::now();
        let results = flown::run(policy, opts, flown, progress)?;
        let wall_s = start.elapsed().as_secs_f64();
        return Ok(summarise(
            policy.describe(),
            actions_name(policy),
            opts,
            vec![opts.seed],
            results,
            wall_s,
        ));
    }
    if let Some(dir) = &opts.record {
        std::fs::create_dir_all(dir).map_err(|source| ValidateError::Record {
            path: dir.clone(),
            source,
        })?;
    }
    let start = Instant::now();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let take = || {
        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        (i < opts.episodes).then_some(i)
    };
    let lanes = (LANES_PER_THREAD * rayon::current_num_threads()).clamp(1, opts.episodes.max(1));
    let per_lane: Vec<Vec<EpisodeResult>> = (0..lanes)
        .into_par_iter()
        .map(|_| run_lane(policy, opts, k, std::iter::from_fn(take), progress))
        .collect::<Result<_, _>>()?;
    let mut results: Vec<EpisodeResult> = per_lane.into_iter().flatten().collect();
    results.sort_by_key(|r| r.index);
    let wall_s = start.elapsed().as_secs_f64();
    Ok(summarise(
        policy.describe(),
        actions_name(policy),
        opts,
        vec![opts.seed],
        results,
        wall_s,
    ))
}

/// Runs `opts.episodes` episodes under each of `seeds` (the reference's protocol: several
/// runs of 1000 with other seeds, pooled). Returns each seed's summary and the pool.
pub fn run_seeds(
    policy: &dyn Policy,
    opts: &Options,
    seeds: &[u64],
    progress: &(dyn Fn(u64) + Sync),
) -> Result<(Vec<Summary>, Summary), ValidateError> {
    if seeds.is_empty() {
        return Err(ValidateError::Invalid("no seeds to run".into()));
    }
    let per_seed = seeds
        .iter()
        .map(|&seed| {
            // Each seed's recordings in a folder of its own: episode numbers repeat.
            let opts = Options {
                seed,
                record: opts.record.as_ref().map(|d| d.join(format!("seed-{seed}"))),
                ..opts.clone()
            };
            run(policy, &opts, progress)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let pooled = pool(opts, &per_seed);
    Ok((per_seed, pooled))
}

/// Several runs' episodes counted as one sample (rates, intervals, capture time).
pub fn pool(opts: &Options, runs: &[Summary]) -> Summary {
    let results = runs
        .iter()
        .flat_map(|s| s.results.iter().copied())
        .collect();
    let seeds = runs.iter().flat_map(|s| s.seeds.iter().copied()).collect();
    let policy = runs.first().map(|s| s.policy.clone()).unwrap_or_default();
    let actions = runs
        .first()
        .map(|s| s.action_space.clone())
        .unwrap_or_default();
    let wall_s = runs.iter().map(|s| s.wall_s).sum();
    summarise(policy, actions, opts, seeds, results, wall_s)
}

/// `apf-a` or `headings`: what `policy`'s actions are.
fn actions_name(policy: &dyn Policy) -> String {
    action_space_name(policy.picks_headings()).into()
}

/// The name of an action space in results and recordings: `headings` or `apf-a`.
pub(crate) fn action_space_name(headings: bool) -> &'static str {
    if headings {
        "headings"
    } else {
        "apf-a"
    }
}

fn summarise(
    policy: String,
    actions: String,
    opts: &Options,
    seeds: Vec<u64>,
    results: Vec<EpisodeResult>,
    wall_s: f64,
) -> Summary {
    let outcomes: Vec<(Outcome, Option<f64>)> = results
        .iter()
        .map(|r| {
            let time = (r.outcome == Outcome::Captured).then_some(r.steps as f64 * opts.env.dt);
            (r.outcome, time)
        })
        .collect();
    let rates = Rates::of(&outcomes);
    let times: Vec<f64> = outcomes.iter().filter_map(|(_, t)| *t).collect();
    let mean = rates.mean_capture_time_s;
    let ci = mean.and_then(|m| {
        (times.len() > 1).then(|| {
            let var =
                times.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (times.len() - 1) as f64;
            1.96 * (var / times.len() as f64).sqrt()
        })
    });
    let steps: u64 = results.iter().map(|r| r.steps as u64).sum();
    let firsts: Vec<f64> = results
        .iter()
        .filter_map(|r| r.first_capture)
        .map(|t| t as f64 * opts.env.dt)
        .collect();
    let first = Rate::wilson(firsts.len(), results.len());
    Summary {
        policy,
        arena: opts.arena.name.clone(),
        pursuers: opts.pursuers,
        vehicle: opts
            .vehicle
            .as_ref()
            .map_or("reference".into(), |f| f.model.name.clone()),
        rule: opts.env.rule.to_string(),
        action_space: actions,
        seed: seeds.first().copied().unwrap_or(opts.seed),
        seeds,
        episodes: rates.counted,
        successes: rates.successes,
        collisions: rates.collisions,
        timeouts: rates.timeouts,
        success_rate: rates.success_rate,
        collision_rate: rates.collision_rate,
        timeout_rate: rates.timeout_rate,
        success_ci95: rates.success_ci95,
        collision_ci95: rates.collision_ci95,
        timeout_ci95: rates.timeout_ci95,
        mean_capture_time_s: mean,
        capture_time_ci95_s: ci,
        collision_breakdown: CollisionBreakdown::of(&results),
        first_captures: firsts.len(),
        first_capture_rate: first.rate,
        first_capture_ci95: [first.low, first.high],
        mean_first_capture_time_s: (!firsts.is_empty())
            .then(|| firsts.iter().sum::<f64>() / firsts.len() as f64),
        steps,
        wall_s,
        steps_per_s: if wall_s > 0.0 {
            steps as f64 / wall_s
        } else {
            0.0
        },
        threads: rayon::current_num_threads(),
        results,
    }
}

/// The random stream of episode `index` under `seed` (the pursuit core's, re-exported).
pub use crate::pursuit::episode_rng;

struct Running {
    index: usize,
    world: World,
    rng: ChaCha8Rng,
    recorder: Option<Recorder>,
}

fn start_episode(opts: &Options, index: usize, headings: bool) -> Running {
    let mut rng = episode_rng(opts.seed, index);
    let world = World::reset(&opts.arena, opts.pursuers, &mut rng);
    let recorder = opts
        .record
        .as_ref()
        .map(|_| Recorder::new(index, &world, &opts.env.rule, headings));
    Running {
        index,
        world,
        rng,
        recorder,
    }
}

fn run_lane(
    policy: &dyn Policy,
    opts: &Options,
    k: usize,
    mut queue: impl Iterator<Item = usize>,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<EpisodeResult>, ValidateError> {
    let n = opts.pursuers;
    let width = obs_width(k);
    let headings = policy.picks_headings();
    let mut runner = policy.runner(k)?;
    let mut running: Vec<Running> = queue
        .by_ref()
        .take(SLOTS)
        .map(|i| start_episode(opts, i, headings))
        .collect();
    let mut desired = vec![Vec2::zeros(); n];
    let mut results = Vec::new();
    let mut obs64 = vec![0.0f64; n * width];
    let mut obs = Vec::with_capacity(SLOTS * n * width);
    let mut decisions = Decisions::default();
    while !running.is_empty() {
        obs.clear();
        for r in &running {
            r.world.observe(opts.env.perception, &mut obs64);
            obs.extend(obs64.iter().map(|&v| v as f32));
        }
        decisions.clear();
        runner.decide(&obs, &mut decisions)?;
        let mut finished = Vec::new();
        for (i, r) in running.iter_mut().enumerate() {
            let rows = i * n..(i + 1) * n;
            let params = &decisions.params[rows.clone()];
            let attention = &decisions.attention[rows.start * k..rows.end * k];
            let report = if headings {
                // The paper's ME and D3QN-att: the action is a heading, relative to the
                // pursuer's own, as the trainer acts on it.
                r.world
                    .action_headings(&decisions.actions[rows.clone()], &mut desired);
                r.world.step_headings(
                    &opts.arena,
                    &opts.env,
                    Mode::Validation,
                    &desired,
                    &mut r.rng,
                )
            } else {
                r.world.step(
                    &opts.arena,
                    &opts.env,
                    Mode::Validation,
                    params,
                    attention,
                    &mut r.rng,
                )
            };
            if let Some(rec) = &mut r.recorder {
                rec.step(
                    &r.world,
                    &decisions.actions[rows.clone()],
                    params,
                    attention,
                    k,
                    &report.collisions,
                );
            }
            if let Some(outcome) = report.outcome {
                finished.push((
                    i,
                    EpisodeResult {
                        index: r.index,
                        outcome,
                        steps: r.world.t,
                        collision: Collision::ending(&report.collisions),
                        first_capture: r.world.first_capture,
                    },
                ));
            }
        }
        // Replace finished episodes in place (highest slot first keeps indices valid).
        for &(i, res) in finished.iter().rev() {
            let done = match queue.next() {
                Some(next) => {
                    std::mem::replace(&mut running[i], start_episode(opts, next, headings))
                }
                None => running.remove(i),
            };
            if let (Some(mut rec), Some(dir)) = (done.recorder, &opts.record) {
                rec.finish(res, opts.env.dt);
                let path = dir.join(format!("episode-{:06}.jsonl", res.index));
                rec.write(&path)
                    .map_err(|source| ValidateError::Record { path, source })?;
            }
            results.push(res);
        }
        if !finished.is_empty() {
            progress(finished.len() as u64);
        }
    }
    Ok(results)
}
