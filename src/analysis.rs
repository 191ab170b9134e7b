//! The paper's two analyses of a trained policy ("Who is attended to", "Effects of
//! APF-A"), on simulated validation episodes or on a flight's recording.
//!
//! - Attention against state-value influence: for every pursuer i with both neighbours
//!   j, k in sight, V(s) from the dueling network's value stream (Q = V + A − mean A, so V
//!   is the mean of the 24 Q-values), and s_{i,−j} the observation with j marked out of
//!   range (as the observation marks an unseen teammate). E1 is
//!   (|V(s_{i,−j}) − V(s_i)| − |V(s_{i,−k}) − V(s_i)|)(α_j − α_k) > 0, E2 its complement.
//! - Formation score S_i = Σ_{j≠i} (p_i − p_E)·(p_j − p_E), summed over the 24 parameter
//!   pairs of the position i reaches in one step with APF-A (the policy's attention) and
//!   with plain APF (no attention), in the states the paper selects: α_j > α0 and
//!   α_k < 1 − α0, |p_i − p_E| < 5 d_c (d_c = 200 mm), and |p_i − p_j| > |p_i − p_k|.

use std::path::Path;

use rayon::prelude::*;
use serde::Serialize;

use crate::arena::Arena;
use crate::geom::Vec2;
use crate::policy::onnx::RawRunner;
use crate::policy::{OnnxPolicy, PolicyError};
use crate::pursuit::apf::{apf_heading, decode_action, ApfInput, ApfParams};
use crate::pursuit::episode_rng;
use crate::pursuit::{obs_width, EnvConfig, Mode, World};

/// The paper's α0 values.
pub const ALPHA0: [f64; 5] = [0.5, 0.6, 0.7, 0.8, 0.9];
/// The capture distance d_c of the selection rule (mm).
const CAPTURE_DISTANCE: f64 = 200.0;
/// The number of parameter pairs.
const ACTIONS: usize = 24;
/// Where a teammate's slot starts in an observation, and what marks it unseen.
const SLOT0: usize = 5;
const UNSEEN: (f64, f64) = (2.0, 0.0);

/// E1 and E2 counts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Events {
    pub e1: u64,
    pub e2: u64,
    /// Pursuer states skipped: captured, or a neighbour out of sight (removing it changes
    /// nothing).
    pub skipped: u64,
}

impl Events {
    pub fn e1_rate(&self) -> Option<f64> {
        let n = self.e1 + self.e2;
        (n > 0).then(|| self.e1 as f64 / n as f64)
    }
}

/// For one α0: the states selected, and in how many S^APF-A > S^APF.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Formation {
    pub alpha0: f64,
    pub selected: u64,
    pub apfa_greater: u64,
}

/// Both analyses' counts.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Counts {
    pub states: u64,
    pub events: Events,
    pub formation: Vec<Formation>,
}

impl Counts {
    fn new() -> Counts {
        Counts {
            states: 0,
            events: Events::default(),
            formation: ALPHA0
                .iter()
                .map(|&a| Formation {
                    alpha0: a,
                    ..Formation::default()
                })
                .collect(),
        }
    }

    fn add(&mut self, o: &Counts) {
        self.states += o.states;
        self.events.e1 += o.events.e1;
        self.events.e2 += o.events.e2;
        self.events.skipped += o.events.skipped;
        for (a, b) in self.formation.iter_mut().zip(&o.formation) {
            a.selected += b.selected;
            a.apfa_greater += b.apfa_greater;
        }
    }
}

/// What `dacoop analyse` prints.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub policy: String,
    /// `N simulated episodes (seed S)` or the recording.
    pub source: String,
    #[serde(flatten)]
    pub counts: Counts,
    pub e1_rate: Option<f64>,
    /// Per α0: S^APF-A > S^APF among the selected states.
    pub formation_rates: Vec<(f64, Option<f64>)>,
    pub wall_s: f64,
}

impl Report {
    fn new(policy: String, source: String, counts: Counts, wall_s: f64) -> Report {
        Report {
            e1_rate: counts.events.e1_rate(),
            formation_rates: counts
                .formation
                .iter()
                .map(|f| {
                    (
                        f.alpha0,
                        (f.selected > 0).then(|| f.apfa_greater as f64 / f.selected as f64),
                    )
                })
                .collect(),
            policy,
            source,
            counts,
            wall_s,
        }
    }
}

/// The state value V(s) of each row: the mean of its 24 Q-values.
fn values(q: &[f32]) -> Vec<f64> {
    q.chunks(ACTIONS)
        .map(|r| r.iter().map(|&x| x as f64).sum::<f64>() / ACTIONS as f64)
        .collect()
}

/// S_i at `p_i` with the others at `world`'s positions.
fn formation_score(world: &World, i: usize, p_i: Vec2) -> f64 {
    let e = world.evader;
    (0..world.n())
        .filter(|&j| j != i)
        .map(|j| (p_i - e).dot(&(world.positions[j] - e)))
        .sum()
}

/// Σ over the 24 pairs of S_i where one step of `attention`'s rule takes pursuer i.
fn score_sum(world: &World, env: &EnvConfig, i: usize, attention: &[f64]) -> f64 {
    (0..ACTIONS)
        .map(|a| {
            let params: ApfParams = decode_action(a);
            let out = apf_heading(
                &ApfInput {
                    index: i,
                    positions: &world.positions,
                    heading: world.headings[i],
                    evader: world.evader,
                    nearest: world.nearest[i],
                    params,
                    attention,
                    perception: env.perception,
                },
                env.turn_limit,
            );
            let step = out.heading * (env.pursuer_speed * env.dt);
            formation_score(world, i, world.positions[i] + step)
        })
        .sum()
}

/// Whether pursuer i's state counts for E1/E2: not done, both neighbours in sight.
fn qualifies(world: &World, obs: &[f32], i: usize) -> bool {
    let o = &obs[i * obs_width(2)..(i + 1) * obs_width(2)];
    let seen = |slot: usize| (o[SLOT0 + 2 * slot] as f64) < UNSEEN.0;
    !world.status[i].is_done() && seen(0) && seen(1)
}

/// The network's rows for a step: every pursuer's observation, then for each pursuer
/// that [`qualifies`], its observation with neighbour slot 0 unseen and with slot 1 unseen.
fn rows_for(world: &World, obs: &[f32]) -> Vec<f32> {
    let (n, w) = (world.n(), obs_width(2));
    let mut rows = Vec::with_capacity(3 * n * w);
    rows.extend_from_slice(obs);
    for i in (0..n).filter(|&i| qualifies(world, obs, i)) {
        for slot in 0..2 {
            let mut r = obs[i * w..(i + 1) * w].to_vec();
            r[SLOT0 + 2 * slot] = UNSEEN.0 as f32;
            r[SLOT0 + 2 * slot + 1] = UNSEEN.1 as f32;
            rows.extend_from_slice(&r);
        }
    }
    rows
}

/// Both analyses for one decision step: `obs` every pursuer's observation, `q` the
/// Q-values of [`rows_for`]'s rows, `attention` every pursuer's scores (2 each), in
/// `world` (the state the decision was made in; three pursuers).
fn analyse_step(
    env: &EnvConfig,
    world: &World,
    obs: &[f32],
    q: &[f32],
    attention: &[f64],
    counts: &mut Counts,
) {
    let n = world.n();
    let k = 2;
    let v = values(q);
    let mut next = n;
    for i in 0..n {
        counts.states += 1;
        if !qualifies(world, obs, i) {
            counts.events.skipped += 1;
            continue;
        }
        let a = &attention[i * k..(i + 1) * k];
        let (dj, dk) = ((v[next] - v[i]).abs(), (v[next + 1] - v[i]).abs());
        next += 2;
        if (dj - dk) * (a[0] - a[1]) > 0.0 {
            counts.events.e1 += 1;
        } else {
            counts.events.e2 += 1;
        }
        // The formation selection: the attended neighbour is the farther one, and i is
        // near the evader.
        let others: Vec<usize> = (0..n).filter(|&j| j != i).collect();
        let p = world.positions[i];
        if (p - world.evader).norm() >= 5.0 * CAPTURE_DISTANCE {
            continue;
        }
        let (att, neg) = if a[0] >= a[1] { (0, 1) } else { (1, 0) };
        let (j, kk) = (others[att], others[neg]);
        if (p - world.positions[j]).norm() <= (p - world.positions[kk]).norm() {
            continue;
        }
        let mut full = None;
        for f in counts.formation.iter_mut() {
            if a[att] > f.alpha0 && a[neg] < 1.0 - f.alpha0 {
                f.selected += 1;
                let (sa, sp) = *full.get_or_insert_with(|| {
                    (
                        score_sum(world, env, i, a),
                        score_sum(world, env, i, &[0.0; 2]),
                    )
                });
                if sa > sp {
                    f.apfa_greater += 1;
                }
            }
        }
    }
}

/// Episodes flown in lockstep by one worker: their rows go through the network as one
/// batch per step, which costs far less per row than a batch per episode.
const LOCKSTEP: usize = 32;

/// One episode of [`simulated`], in flight.
struct Flying {
    world: World,
    rng: rand_chacha::ChaCha8Rng,
    obs: Vec<f32>,
    /// Where its rows start in the step's batch, and how many there are.
    rows: (usize, usize),
    done: bool,
}

/// Both analyses over `episodes` validation episodes of `policy` (seed `seed`, three
/// pursuers, the reference's rules), on all cores. Each episode draws from its own
/// stream, so the counts do not depend on how episodes are grouped or scheduled.
pub fn simulated(
    policy: &OnnxPolicy,
    label: &str,
    arena: &Arena,
    episodes: usize,
    seed: u64,
) -> Result<Report, PolicyError> {
    let started = std::time::Instant::now();
    let env = EnvConfig::default();
    let groups: Vec<std::ops::Range<usize>> = (0..episodes)
        .step_by(LOCKSTEP)
        .map(|s| s..(s + LOCKSTEP).min(episodes))
        .collect();
    let per: Vec<Counts> = groups
        .into_par_iter()
        .map(|group| fly_lockstep(policy, arena, &env, seed, group))
        .collect::<Result<_, PolicyError>>()?;
    let mut total = Counts::new();
    for c in &per {
        total.add(c);
    }
    Ok(Report::new(
        label.to_string(),
        format!("{episodes} simulated episodes (seed {seed})"),
        total,
        started.elapsed().as_secs_f64(),
    ))
}

/// Flies `group`'s episodes to their ends, a step of all of them at a time.
fn fly_lockstep(
    policy: &OnnxPolicy,
    arena: &Arena,
    env: &EnvConfig,
    seed: u64,
    group: std::ops::Range<usize>,
) -> Result<Counts, PolicyError> {
    let w = obs_width(2);
    let mut flying: Vec<Flying> = group
        .map(|index| {
            let mut rng = episode_rng(seed, index);
            let world = World::reset(arena, 3, &mut rng);
            Flying {
                world,
                rng,
                obs: Vec::with_capacity(3 * w),
                rows: (0, 0),
                done: false,
            }
        })
        .collect();
    let mut counts = Counts::new();
    let mut runner: RawRunner = policy.raw_runner(2)?;
    let (mut q, mut att) = (Vec::new(), Vec::new());
    let mut obs64 = vec![0.0; 3 * w];
    let mut batch: Vec<f32> = Vec::new();
    while flying.iter().any(|f| !f.done) {
        batch.clear();
        for f in flying.iter_mut().filter(|f| !f.done) {
            f.world.observe(env.perception, &mut obs64);
            f.obs.clear();
            f.obs.extend(obs64.iter().map(|&x| x as f32));
            // The decision's rows, then the rows with a neighbour removed.
            let rows = rows_for(&f.world, &f.obs);
            f.rows = (batch.len() / w, rows.len() / w);
            batch.extend_from_slice(&rows);
        }
        runner.infer(&batch, &mut q, &mut att)?;
        for f in flying.iter_mut().filter(|f| !f.done) {
            let (first, n) = f.rows;
            let q = &q[first * ACTIONS..(first + n) * ACTIONS];
            let attention: Vec<f64> = att[first * 2..(first + 3) * 2]
                .iter()
                .map(|&x| x as f64)
                .collect();
            analyse_step(env, &f.world, &f.obs, q, &attention, &mut counts);
            let params: Vec<ApfParams> = q[..3 * ACTIONS]
                .chunks(ACTIONS)
                .map(|r| decode_action(crate::policy::onnx::argmax(r)))
                .collect();
            let rep = f.world.step(
                arena,
                env,
                Mode::Validation,
                &params,
                &attention,
                &mut f.rng,
            );
            f.done = rep.outcome.is_some() || f.world.t > env.max_steps;
        }
    }
    Ok(counts)
}

/// Both analyses on a mission's recording: the observations, attention and state each
/// tick decided on (see [`crate::counterfactual`]); V from `policy`.
pub fn recording(
    policy: &OnnxPolicy,
    label: &str,
    path: &Path,
    arena: Option<&str>,
) -> Result<Report, crate::counterfactual::ReplayError> {
    let started = std::time::Instant::now();
    let (_, ticks) = crate::counterfactual::ticks(path, arena)?;
    let env = EnvConfig::default();
    let mut counts = Counts::new();
    let mut runner = policy.raw_runner(2)?;
    let (mut q, mut att) = (Vec::new(), Vec::new());
    for t in &ticks {
        let attention: Vec<f64> = t.flown.iter().flat_map(|c| c.attention.clone()).collect();
        if t.world.n() != 3 || attention.len() != 6 {
            // The paper's j and k: three pursuers flown with attention.
            continue;
        }
        let obs: Vec<f32> = t.obs.iter().map(|&x| x as f32).collect();
        runner.infer(&rows_for(&t.world, &obs), &mut q, &mut att)?;
        analyse_step(&env, &t.world, &obs, &q, &attention, &mut counts);
    }
    Ok(Report::new(
        label.to_string(),
        path.display().to_string(),
        counts,
        started.elapsed().as_secs_f64(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_value_is_the_mean_of_the_q_values() {
        let q: Vec<f32> = (0..48).map(|x| x as f32).collect();
        assert_eq!(values(&q), vec![11.5, 35.5]);
    }

    #[test]
    fn the_formation_score_sums_the_dot_products_about_the_evader() {
        let arena = Arena::training();
        let w = World::from_positions(
            &arena,
            vec![
                Vec2::new(1000.0, 1000.0),
                Vec2::new(1200.0, 1000.0),
                Vec2::new(1000.0, 1300.0),
            ],
            vec![Vec2::new(0.0, 1.0); 3],
            Vec2::new(1000.0, 1000.0),
        );
        // p_0 − e = (10, 0); (p_1 − e) = (200, 0), (p_2 − e) = (0, 300): 2000 + 0.
        assert_eq!(formation_score(&w, 0, Vec2::new(1010.0, 1000.0)), 2000.0);
    }

    #[test]
    fn episodes_flown_in_lockstep_count_as_when_flown_alone() {
        let policy = crate::policy::default_policy().unwrap();
        let (arena, env) = (Arena::training(), EnvConfig::default());
        let together = fly_lockstep(&policy, &arena, &env, 3, 0..6).unwrap();
        let mut alone = Counts::new();
        for i in 0..6 {
            alone.add(&fly_lockstep(&policy, &arena, &env, 3, i..i + 1).unwrap());
        }
        assert!(together.states > 0 && together.events.e1 > 0);
        assert_eq!(together, alone);
    }
}
