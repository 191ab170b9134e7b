//! DACOOP-A training (REFERENCE.md, "Training"): D3QN with double-Q targets and the
//! dueling head, prioritised replay on a sum tree, the attention module, APF-A weighted by
//! attention, the KL regulariser against the target network, reward normalisation, the ε
//! schedule and training-mode collisions; and the paper's comparisons (`--algo`).
//!
//! Owns: the training loop, its checkpoints, learning curve and exports. Must not touch:
//! the environment's rules (`pursuit`), inference at run time (`policy`, which loads the
//! exported ONNX).
//!
//! One round: `parallel_episodes` episodes run in parallel with the current network
//! (exported to ONNX and run by tract, as `validate` and the gateway run it), their
//! transitions enter the replay in episode order, then `learn_steps_per_episode` learning
//! steps per episode run on one thread. Everything random is seeded, and nothing depends
//! on the thread count, so a seed gives the same policy on any machine of this kind;
//! a run resumed from a checkpoint goes on exactly as if it had not stopped.

pub mod checkpoint;
pub mod config;
pub mod curve;
pub mod episodes;
pub mod maac;
pub mod net;
pub mod replay;
pub mod rollout;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::arena::Arena;
use crate::policy::export::{write_onnx, write_onnx_headings, NetWeights};
use crate::policy::{OnnxPolicy, PolicyError};
use crate::pursuit::{obs_width, EnvConfig, Mode, Outcome};

pub use config::{ActionSpace, Algo, TrainConfig};
pub use curve::{plot_curve, read_curve_csv, write_curve_csv, CurveRow, CSV_HEADER};
pub use episodes::{read_episodes_csv, EpisodeRow};
use net::{Learner, LearnerConfig};
use replay::{Replay, Transition};
use rollout::{Rollout, RolloutOptions};

/// Why training stopped.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{0}")]
    Config(String),
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("{0}")]
    Export(#[from] crate::policy::export::ExportError),
    #[error("network: {0}")]
    Net(#[from] net::NetError),
    #[error("{0}")]
    Checkpoint(String),
    #[error(transparent)]
    Plot(#[from] crate::plot::PlotError),
}

/// Training since the last curve row.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
struct Window {
    episodes: usize,
    successes: usize,
    /// Episodes with at least one collision.
    #[serde(default)]
    collided: usize,
    collisions: u64,
    returns: f64,
    loss_sum: f64,
    losses: u64,
}

/// Running standard deviation of the raw rewards (Welford).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
struct RewardScale {
    count: u64,
    mean: f64,
    m2: f64,
}

impl RewardScale {
    fn normalise(&mut self, r: f64, clip: f64) -> f32 {
        self.count += 1;
        let d = r - self.mean;
        self.mean += d / self.count as f64;
        self.m2 += d * (r - self.mean);
        let std = (self.m2 / self.count as f64).sqrt();
        let scaled = if self.count > 1 && std > 1e-8 {
            r / std
        } else {
            r
        };
        scaled.clamp(-clip, clip) as f32
    }
}

/// A ChaCha8 stream's position, for checkpoints.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
struct RngState {
    seed: [u8; 32],
    stream: u64,
    /// u128 as a decimal string (JSON has no 128-bit integers).
    word_pos: String,
}

impl RngState {
    fn of(r: &ChaCha8Rng) -> RngState {
        RngState {
            seed: r.get_seed(),
            stream: r.get_stream(),
            word_pos: r.get_word_pos().to_string(),
        }
    }

    fn rng(&self) -> Result<ChaCha8Rng, String> {
        let mut r = ChaCha8Rng::from_seed(self.seed);
        r.set_stream(self.stream);
        r.set_word_pos(
            self.word_pos
                .parse()
                .map_err(|_| format!("bad random-stream position {:?}", self.word_pos))?,
        );
        Ok(r)
    }
}

/// The run's state besides tensors, stored as JSON in the checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
struct RunState {
    config: TrainConfig,
    episode: usize,
    learning_steps: u64,
    env_steps: u64,
    adam_t: u64,
    wall_s: f64,
    collect_s: f64,
    learn_s: f64,
    /// Seconds in validation checkpoints (validation, exports, the checkpoint file).
    #[serde(default)]
    checkpoint_s: f64,
    scale: RewardScale,
    sampler: RngState,
    replay_next: usize,
    replay_max_priority: f64,
    window: Window,
    rows: Vec<CurveRow>,
    best: Option<(usize, f64)>,
    /// One row per training episode so far (`episodes.csv`).
    #[serde(default)]
    episodes: Vec<EpisodeRow>,
}

/// Progress, after every round.
#[derive(Debug, Clone)]
pub struct Progress {
    pub episode: usize,
    pub episodes: usize,
    pub epsilon: f64,
    pub learning_steps: u64,
    pub memory: usize,
    pub last_validation: Option<f64>,
    /// The curve row this round's checkpoint wrote, if it wrote one.
    pub checkpoint: Option<CurveRow>,
}

/// What a finished run reports.
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    pub algo: &'static str,
    pub seed: u64,
    pub episodes: usize,
    pub env_steps: u64,
    pub learning_steps: u64,
    pub wall_s: f64,
    /// Where the wall time went: collecting training episodes, learning steps, and
    /// validation checkpoints (validation episodes, exports, the checkpoint file).
    pub collect_s: f64,
    pub learn_s: f64,
    pub checkpoint_s: f64,
    /// Environment steps per second of collection time (all collection threads).
    pub env_steps_per_s: f64,
    /// Learning steps per second of learning time.
    pub learning_steps_per_s: f64,
    pub final_policy: PathBuf,
    pub best_policy: Option<PathBuf>,
    pub best_episode: Option<usize>,
    pub best_val_success: Option<f64>,
    pub final_val_success: Option<f64>,
    pub curve_csv: PathBuf,
    pub curve_png: PathBuf,
    pub resumed_from: Option<usize>,
}

/// The file names in a run's directory.
pub struct RunFiles {
    pub dir: PathBuf,
}

impl RunFiles {
    pub fn checkpoint(&self) -> PathBuf {
        self.dir.join("checkpoint.safetensors")
    }
    pub fn csv(&self) -> PathBuf {
        self.dir.join("curve.csv")
    }
    pub fn png(&self) -> PathBuf {
        self.dir.join("curve.png")
    }
    pub fn episodes(&self) -> PathBuf {
        self.dir.join("episodes.csv")
    }
    pub fn final_policy(&self) -> PathBuf {
        self.dir.join("policy.onnx")
    }
    pub fn best_policy(&self) -> PathBuf {
        self.dir.join("best.onnx")
    }
    pub fn snapshot(&self, episode: usize) -> PathBuf {
        self.dir
            .join("checkpoints")
            .join(format!("ep-{episode:06}.onnx"))
    }
    fn acting(&self) -> PathBuf {
        self.dir.join("checkpoints").join("acting.onnx")
    }
}

fn write_err(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Write {
        path: path.to_path_buf(),
        source,
    }
}

struct Trainer<'a> {
    cfg: TrainConfig,
    files: RunFiles,
    arena: Arc<Arena>,
    env: EnvConfig,
    learner: Learner,
    replay: Replay,
    run: RunState,
    sampler: ChaCha8Rng,
    pool: &'a rayon::ThreadPool,
}

/// How to run: resume or start, and where to stop early.
#[derive(Debug, Clone, Copy, Default)]
pub struct RunOptions {
    /// Go on with the run in the output directory (refused otherwise when one is there).
    pub resume: bool,
    /// Stop at the first checkpoint at or after this episode (as an interrupted run).
    pub stop_after: Option<usize>,
}

/// Trains as `cfg` says into `out`. Collection and validation run on `pool`; learning
/// runs on the calling thread.
pub fn train(
    cfg: &TrainConfig,
    out: &Path,
    opts: RunOptions,
    pool: &rayon::ThreadPool,
    progress: &dyn Fn(&Progress),
) -> Result<TrainSummary, TrainError> {
    let (arena, files) = prepare(cfg, out)?;
    if cfg.algo == Algo::Maac {
        return maac::train(cfg, arena, files, opts, pool, progress);
    }
    let width = obs_width(cfg.pursuers - 1);
    let learner_cfg = LearnerConfig {
        gamma: cfg.gamma,
        lr: cfg.lr,
        kl_weight: if cfg.algo.kl() { cfg.kl_weight } else { 0.0 },
        mean_embedding: cfg.algo.mean_embedding(),
    };
    let mut replay = Replay::new(cfg.memory, width, cfg.priority_alpha, cfg.priority_eps);
    let (learner, run, sampler, resumed_from) = match resume(cfg, &files, opts)? {
        Some((mut run, loaded)) => {
            let ckpt = files.checkpoint();
            let arrays = loaded.replay.ok_or_else(|| {
                TrainError::Checkpoint(format!(
                    "{}: no replay memory in it: not a checkpoint of a {} run",
                    ckpt.display(),
                    cfg.algo.name()
                ))
            })?;
            replay
                .restore(
                    arrays.obs,
                    arrays.next_obs,
                    arrays.actions,
                    arrays.rewards,
                    arrays.done,
                    arrays.priorities,
                    run.replay_next,
                    run.replay_max_priority,
                )
                .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", ckpt.display())))?;
            let learner = Learner::restore(learner_cfg, &loaded.learner)?;
            let sampler = run
                .sampler
                .rng()
                .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", ckpt.display())))?;
            let from = run.episode;
            run.config = cfg.clone();
            (learner, run, sampler, Some(from))
        }
        None => {
            let init = NetWeights::random(cfg.seed);
            let learner = Learner::new(learner_cfg, &init)?;
            let mut sampler = ChaCha8Rng::seed_from_u64(cfg.seed);
            sampler.set_stream(1);
            let run = RunState::fresh(cfg, &sampler);
            (learner, run, sampler, None)
        }
    };
    let mut t = Trainer {
        cfg: cfg.clone(),
        files,
        arena,
        env: EnvConfig {
            rule: cfg.capture_rule,
            ..EnvConfig::default()
        },
        learner,
        replay,
        run,
        sampler,
        pool,
    };
    write_curve(&t.files, &t.run)?;
    t.run(opts.stop_after, progress)?;
    Ok(summary(&t.cfg, &t.files, &t.run, resumed_from))
}

/// Checks the config and the team, loads the arena and makes the run directory.
fn prepare(cfg: &TrainConfig, out: &Path) -> Result<(Arc<Arena>, RunFiles), TrainError> {
    cfg.check().map_err(TrainError::Config)?;
    let arena = Arc::new(Arena::load(&cfg.arena).map_err(|e| TrainError::Config(e.to_string()))?);
    arena
        .check_team(cfg.pursuers, EnvConfig::default().teammate_collision)
        .map_err(|e| TrainError::Config(format!("train.pursuers: {e}")))?;
    let files = RunFiles {
        dir: out.to_path_buf(),
    };
    std::fs::create_dir_all(out.join("checkpoints")).map_err(write_err(out))?;
    Ok((arena, files))
}

/// The checkpoint to go on from, if the directory holds one: refused without `--resume`,
/// or when `cfg` would not have done exactly what the run did so far.
fn resume(
    cfg: &TrainConfig,
    files: &RunFiles,
    opts: RunOptions,
) -> Result<Option<(RunState, checkpoint::Loaded)>, TrainError> {
    let ckpt = files.checkpoint();
    let out = &files.dir;
    if !ckpt.exists() {
        return Ok(None);
    }
    if !opts.resume {
        return Err(TrainError::Config(format!(
            "{} holds a training run ({}); pass --resume to go on with it, or choose another --out",
            out.display(),
            ckpt.display()
        )));
    }
    let loaded = checkpoint::load(&ckpt).map_err(TrainError::Checkpoint)?;
    let run: RunState = serde_json::from_str(&loaded.run)
        .map_err(|e| TrainError::Checkpoint(format!("{}: run state: {e}", ckpt.display())))?;
    // A run may go on under a config that would have done exactly what it did so far:
    // more episodes, later learning-rate steps, a β horizon that agrees.
    if cfg.episodes < run.episode {
        return Err(TrainError::Config(format!(
            "cannot resume {} with {} episodes: it has run {} already",
            out.display(),
            cfg.episodes,
            run.episode
        )));
    }
    if let Err(d) = run.config.same_history(cfg, run.episode) {
        return Err(TrainError::Config(format!(
            "cannot resume {}: the config differs in {d}",
            out.display()
        )));
    }
    Ok(Some((run, loaded)))
}

impl RunState {
    fn fresh(cfg: &TrainConfig, sampler: &ChaCha8Rng) -> RunState {
        RunState {
            config: cfg.clone(),
            episode: 0,
            learning_steps: 0,
            env_steps: 0,
            adam_t: 0,
            wall_s: 0.0,
            collect_s: 0.0,
            learn_s: 0.0,
            checkpoint_s: 0.0,
            scale: RewardScale::default(),
            sampler: RngState::of(sampler),
            replay_next: 0,
            replay_max_priority: 1.0,
            window: Window::default(),
            rows: Vec::new(),
            best: None,
            episodes: Vec::new(),
        }
    }

    /// Counts a training episode into the window and the episode log.
    fn count_episode(
        &mut self,
        index: usize,
        outcome: Outcome,
        steps: u32,
        collisions: u32,
        mean_return: f64,
    ) {
        let w = &mut self.window;
        w.episodes += 1;
        w.successes += (outcome == Outcome::Captured) as usize;
        w.collisions += collisions as u64;
        w.collided += (collisions > 0) as usize;
        w.returns += mean_return;
        self.env_steps += steps as u64;
        self.episodes.push(EpisodeRow {
            episode: index,
            outcome: episodes::outcome_name(outcome).into(),
            steps,
            collisions,
            train_return: mean_return,
            learning_steps: 0,
            kl: f64::NAN,
        });
    }

    /// The curve row of a checkpoint at this episode, from its validation episodes and
    /// the training window since the last row (emptied).
    fn validation_row(&mut self, cfg: &TrainConfig, results: &[Rollout]) -> CurveRow {
        let ep = self.episode;
        let n = results.len().max(1) as f64;
        let frac = |o: Outcome| results.iter().filter(|r| r.outcome == o).count() as f64 / n;
        let w = std::mem::take(&mut self.window);
        let we = w.episodes.max(1) as f64;
        CurveRow {
            episode: ep,
            env_steps: self.env_steps,
            learning_steps: self.learning_steps,
            epsilon: cfg.epsilon(ep.saturating_sub(1)),
            wall_s: self.wall_s,
            train_success: w.successes as f64 / we,
            train_collisions_per_episode: w.collisions as f64 / we,
            train_collision_rate: w.collided as f64 / we,
            train_return: w.returns / we,
            loss: if w.losses > 0 {
                w.loss_sum / w.losses as f64
            } else {
                f64::NAN
            },
            val_success: frac(Outcome::Captured),
            val_collision: frac(Outcome::Collision),
            val_timeout: frac(Outcome::Timeout),
        }
    }

    /// Appends a checkpoint's row: keeps the best export (`snapshot`) and, at the run's
    /// end, the final one; rewrites the curve and the episode log.
    fn push_row(
        &mut self,
        files: &RunFiles,
        snapshot: &Path,
        row: CurveRow,
    ) -> Result<(), TrainError> {
        let ep = row.episode;
        if self.best.is_none_or(|(_, s)| row.val_success >= s) {
            let best = files.best_policy();
            std::fs::copy(snapshot, &best).map_err(write_err(&best))?;
            self.best = Some((ep, row.val_success));
        }
        self.rows.push(row);
        write_curve(files, self)?;
        if ep == self.config.episodes {
            let fin = files.final_policy();
            std::fs::copy(snapshot, &fin).map_err(write_err(&fin))?;
        }
        Ok(())
    }
}

/// Rewrites the CSV and the PNG from the rows so far (a resumed run's files are the
/// checkpoint's, never half a row more).
fn write_curve(files: &RunFiles, run: &RunState) -> Result<(), TrainError> {
    write_curve_csv(&files.csv(), &run.rows)?;
    episodes::write_episodes_csv(&files.episodes(), &run.episodes)?;
    Ok(plot_curve(&files.png(), &run.rows)?)
}

fn summary(
    cfg: &TrainConfig,
    files: &RunFiles,
    r: &RunState,
    resumed_from: Option<usize>,
) -> TrainSummary {
    let rate = |n: u64, s: f64| if s > 0.0 { n as f64 / s } else { 0.0 };
    TrainSummary {
        algo: cfg.algo.name(),
        seed: cfg.seed,
        episodes: r.episode,
        env_steps: r.env_steps,
        learning_steps: r.learning_steps,
        wall_s: r.wall_s,
        collect_s: r.collect_s,
        learn_s: r.learn_s,
        checkpoint_s: r.checkpoint_s,
        env_steps_per_s: rate(r.env_steps, r.collect_s),
        learning_steps_per_s: rate(r.learning_steps, r.learn_s),
        final_policy: files.final_policy(),
        best_policy: r.best.map(|_| files.best_policy()),
        best_episode: r.best.map(|b| b.0),
        best_val_success: r.best.map(|b| b.1),
        final_val_success: r.rows.last().map(|x| x.val_success),
        curve_csv: files.csv(),
        curve_png: files.png(),
        resumed_from,
    }
}

/// Writes a heading-action or APF-A export of `w` to `path` and returns the policy the
/// trainer acts on: heading models are tagged as such (so that everything that loads them flies
/// their headings) and acted on from an untagged copy (`acting`).
fn export_policy(
    w: &NetWeights,
    actions: ActionSpace,
    path: &Path,
    acting: &Path,
) -> Result<OnnxPolicy, TrainError> {
    if actions == ActionSpace::Headings {
        write_onnx_headings(w, path)?;
        write_onnx(w, acting)?;
        return Ok(OnnxPolicy::load(&acting.to_string_lossy())?);
    }
    write_onnx(w, path)?;
    Ok(OnnxPolicy::load(&path.to_string_lossy())?)
}

impl Trainer<'_> {
    fn rollout_options(&self, mode: Mode, seed: u64, collect: bool) -> RolloutOptions<'_> {
        RolloutOptions {
            arena: &self.arena,
            env: &self.env,
            pursuers: self.cfg.pursuers,
            mode,
            actions: self.cfg.algo.actions(),
            seed,
            collect,
        }
    }

    /// The current online network, exported and loaded back as the runtime loads it.
    fn export(&self, path: &Path) -> Result<OnnxPolicy, TrainError> {
        let w = self.learner.weights()?;
        export_policy(&w, self.cfg.algo.actions(), path, &self.files.acting())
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
            let policy = self.export(&self.files.acting())?;
            let indices: Vec<(usize, f64)> = (first..last).map(|i| (i, cfg.epsilon(i))).collect();
            let opts = self.rollout_options(Mode::Training, cfg.seed, true);
            let t0 = Instant::now();
            let rollouts = self
                .pool
                .install(|| rollout::run(&policy, &opts, &indices))?;
            self.run.collect_s += t0.elapsed().as_secs_f64();
            for r in &rollouts {
                self.store(r);
            }
            self.run.episode = last;
            if self.replay.len() >= cfg.learning_starts() {
                let t1 = Instant::now();
                let beta = cfg.beta(last);
                self.learner.set_lr(cfg.lr_at(first));
                // Each episode's share of the round's steps, in order, for its D_j.
                for ep in first..last {
                    let (mut kl_sum, mut n) = (0.0f64, 0u32);
                    for _ in 0..cfg.learn_steps_per_episode {
                        if let Some(kl) = self.learn_step(beta)? {
                            kl_sum += kl as f64;
                            n += 1;
                        }
                    }
                    if let Some(row) = self.run.episodes.iter_mut().rev().find(|r| r.episode == ep)
                    {
                        row.learning_steps = n;
                        row.kl = if n > 0 { kl_sum / n as f64 } else { f64::NAN };
                    }
                }
                self.run.learn_s += t1.elapsed().as_secs_f64();
            }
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
                epsilon: cfg.epsilon(last.saturating_sub(1)),
                learning_steps: self.run.learning_steps,
                memory: self.replay.len(),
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

    fn store(&mut self, r: &Rollout) {
        self.run
            .count_episode(r.index, r.outcome, r.steps, r.collisions, r.mean_return);
        for t in &r.transitions {
            let reward = self.run.scale.normalise(t.reward, self.cfg.reward_clip);
            self.replay.push(&Transition {
                obs: t.obs.clone(),
                action: t.action,
                reward,
                next_obs: t.next_obs.clone(),
                done: t.done,
            });
        }
    }

    /// One learning step; the attention KL it measured, if it took one.
    fn learn_step(&mut self, beta: f64) -> Result<Option<f32>, TrainError> {
        let Some(sample) = self.replay.sample(self.cfg.batch, beta, &mut self.sampler) else {
            return Ok(None);
        };
        let report = self.learner.learn(&sample.batch)?;
        self.replay.update(&sample.slots, &report.td_abs);
        self.run.learning_steps += 1;
        if report.loss.is_finite() {
            self.run.window.loss_sum += report.loss as f64;
            self.run.window.losses += 1;
        }
        if self.run.learning_steps.is_multiple_of(self.cfg.target_sync) {
            self.learner.sync_target()?;
        }
        Ok(Some(report.kl))
    }

    /// Validates the current network, appends a curve row, keeps the best export and
    /// writes a resumable checkpoint.
    fn checkpoint(&mut self) -> Result<(), TrainError> {
        let cfg = self.cfg.clone();
        let ep = self.run.episode;
        let snapshot = self.files.snapshot(ep);
        let policy = self.export(&snapshot)?;
        let opts = self.rollout_options(Mode::Validation, cfg.validation_seed, false);
        let indices: Vec<(usize, f64)> = (0..cfg.validation_episodes).map(|i| (i, 0.0)).collect();
        let results = self
            .pool
            .install(|| rollout::run(&policy, &opts, &indices))?;
        let row = self.run.validation_row(&cfg, &results);
        self.run.push_row(&self.files, &snapshot, row)?;
        self.run.sampler = RngState::of(&self.sampler);
        self.run.replay_next = self.replay.next;
        self.run.replay_max_priority = self.replay.max_priority;
        let state = self.learner.state()?;
        self.run.adam_t = state.adam_t;
        let json = serde_json::to_string(&self.run)
            .map_err(|e| TrainError::Checkpoint(format!("run state: {e}")))?;
        checkpoint::save(
            &self.files.checkpoint(),
            &json,
            &state,
            Some(&self.replay),
            &[],
        )
        .map_err(TrainError::Checkpoint)
    }
}
