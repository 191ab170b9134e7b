//! The paper's TABLE variation: how far a network's integrated embeddings e_i move when
//! the team grows from 3 to 10 pursuers, as the averaged Hausdorff distance (AHD) between
//! the two point sets.
//!
//! States are drawn uniformly: every robot's position uniform over the arena's free
//! space, every heading uniform on the circle, no capture yet. Each pursuer of each state
//! gives one e_i (128 numbers; [`integrated_embeddings`]); A holds those of the small
//! team's states, B the large team's, and AHD is the mean over the points b of B of the
//! distance from b to its nearest point of A — the paper's "Hausdorff distance between A
//! and each point in B, averaged over all points in B".
//!
//! The paper used 10⁶ states a set (3·10⁶ × 6·10⁶ pairs in 128 dimensions); here the
//! nearest-neighbour search is exact and brute force (blocked matrix products), on a
//! subsample of `states` states a set. A nearest-neighbour distance can only fall as A
//! grows, so a subsample's AHD is an upper bound that settles as `states` grows;
//! docs/experiments.md ("Generalisation") gives the figures at several sizes. The interval
//! reported is over B's points for that A (Student's t on the nearest distances).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use crate::arena::Arena;
use crate::geom::Vec2;
use crate::policy::export::NetWeights;
use crate::pursuit::{obs_width, World};
use crate::sweep::stats;
use crate::train::net::{integrated_embeddings, matmul, EMBEDDING};

/// What to measure.
#[derive(Debug, Clone)]
pub struct AhdOptions {
    /// States in each set.
    pub states: usize,
    /// The team sizes of A and B.
    pub small: usize,
    pub large: usize,
    /// Seed of the state draws (A and B from streams of their own).
    pub seed: u64,
    /// Perception range (mm), as the observations use it.
    pub perception: f64,
}

/// One network's AHD.
#[derive(Debug, Clone, Serialize)]
pub struct Ahd {
    pub ahd: f64,
    /// Half-width of the 95 % interval over B's points.
    pub ci95: f64,
    /// Points in A and in B.
    pub points_a: usize,
    pub points_b: usize,
    pub states: usize,
    pub seed: u64,
}

/// Draws `count` uniform states of `n` pursuers in `arena` and returns every pursuer's
/// observation, row after row (`count · n` rows of `obs_width(n − 1)`).
pub fn uniform_observations(
    arena: &Arena,
    n: usize,
    count: usize,
    perception: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<f32> {
    let b = &arena.boundary;
    let free = |rng: &mut ChaCha8Rng| loop {
        let p = Vec2::new(
            rng.random_range(b.min.x..b.max.x),
            rng.random_range(b.min.y..b.max.y),
        );
        if arena.is_free(p) {
            return p;
        }
    };
    let width = obs_width(n - 1);
    let mut obs64 = vec![0.0; n * width];
    let mut out = Vec::with_capacity(count * n * width);
    for _ in 0..count {
        let positions: Vec<Vec2> = (0..n).map(|_| free(rng)).collect();
        let headings: Vec<Vec2> = (0..n)
            .map(|_| {
                let th: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                Vec2::new(th.cos(), th.sin())
            })
            .collect();
        let evader = free(rng);
        let world = World::from_positions(arena, positions, headings, evader);
        world.observe(perception, &mut obs64);
        out.extend(obs64.iter().map(|&v| v as f32));
    }
    out
}

/// The AHD of `weights` between `opts.small`- and `opts.large`-pursuer states in `arena`.
pub fn measure(weights: &NetWeights, arena: &Arena, opts: &AhdOptions) -> Result<Ahd, String> {
    if opts.states == 0 || opts.small < 2 || opts.large < 2 {
        return Err("AHD needs at least one state a set and teams of 2 or more".into());
    }
    let embed = |n: usize, stream: u64| -> Result<Vec<f32>, String> {
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
        rng.set_stream(stream);
        let obs = uniform_observations(arena, n, opts.states, opts.perception, &mut rng);
        integrated_embeddings(weights, &obs, obs_width(n - 1)).map_err(|e| e.to_string())
    };
    let a = embed(opts.small, 1)?;
    let b = embed(opts.large, 2)?;
    let nearest = nearest_distances(&a, &b, EMBEDDING);
    Ok(Ahd {
        ahd: stats::mean(&nearest),
        ci95: stats::ci95_half(&nearest),
        points_a: a.len() / EMBEDDING,
        points_b: b.len() / EMBEDDING,
        states: opts.states,
        seed: opts.seed,
    })
}

/// For each row of `b` (`dim` wide), the Euclidean distance to its nearest row of `a`:
/// exact, by blocks of ‖a‖² + ‖b‖² − 2 a·b products, the nearest candidate's distance
/// then recomputed directly (in f64) so that cancellation cannot bias it.
pub fn nearest_distances(a: &[f32], b: &[f32], dim: usize) -> Vec<f64> {
    const BLOCK: usize = 256;
    let na = a.len() / dim;
    if na == 0 {
        return vec![f64::INFINITY; b.len() / dim];
    }
    let norms = |m: &[f32]| -> Vec<f32> {
        m.chunks_exact(dim)
            .map(|r| r.iter().map(|x| x * x).sum())
            .collect()
    };
    let a_norm = norms(a);
    b.par_chunks(BLOCK * dim)
        .flat_map_iter(|block| {
            let rows = block.len() / dim;
            let mut dots = vec![0.0f32; rows * na];
            matmul(
                (rows, na, dim),
                &mut dots,
                na,
                false,
                (block, dim, 1),
                (a, 1, dim),
            );
            (0..rows)
                .map(|r| {
                    let row = &dots[r * na..(r + 1) * na];
                    let (best, _) = row.iter().zip(&a_norm).enumerate().fold(
                        (0usize, f32::INFINITY),
                        |acc, (j, (d, an))| {
                            let d2 = an - 2.0 * d;
                            if d2 < acc.1 {
                                (j, d2)
                            } else {
                                acc
                            }
                        },
                    );
                    let (x, y) = (
                        &block[r * dim..(r + 1) * dim],
                        &a[best * dim..(best + 1) * dim],
                    );
                    x.iter()
                        .zip(y)
                        .map(|(p, q)| (*p as f64 - *q as f64).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_distances_match_a_full_scan() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let dim = 17;
        let a: Vec<f32> = (0..300 * dim)
            .map(|_| rng.random_range(-2.0..2.0))
            .collect();
        let b: Vec<f32> = (0..700 * dim)
            .map(|_| rng.random_range(-2.0..2.0))
            .collect();
        let got = nearest_distances(&a, &b, dim);
        assert_eq!(got.len(), 700);
        for (i, g) in got.iter().enumerate() {
            let x = &b[i * dim..(i + 1) * dim];
            let want = a
                .chunks_exact(dim)
                .map(|y| {
                    x.iter()
                        .zip(y)
                        .map(|(p, q)| (*p as f64 - *q as f64).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .fold(f64::INFINITY, f64::min);
            assert!((g - want).abs() < 1e-6, "{i}: {g} vs {want}");
        }
        // A point set's distance to itself is zero.
        assert!(nearest_distances(&a, &a, dim).iter().all(|&d| d == 0.0));
    }

    #[test]
    fn uniform_states_are_free_and_every_heading_occurs() {
        let arena = Arena::training();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let obs = uniform_observations(&arena, 4, 500, 2000.0, &mut rng);
        let w = obs_width(3);
        assert_eq!(obs.len(), 500 * 4 * w);
        // φ to the evader (entry 3, over π) covers (−1, 1) evenly: each quarter gets some.
        let mut quarters = [0; 4];
        for row in obs.chunks_exact(w) {
            assert!(row[4] == 0.0, "no capture in a uniform state");
            let q = (((row[3] + 1.0) / 2.0 * 4.0) as usize).min(3);
            quarters[q] += 1;
        }
        assert!(quarters.iter().all(|&c| c > 350), "{quarters:?}");
    }

    #[test]
    fn embeddings_of_another_team_size_lie_farther_than_the_same_sizes() {
        // A random network: 3-pursuer embeddings (A and B from different streams) lie
        // nearer one another than 10-pursuer ones do to them.
        let arena = Arena::training();
        let w = NetWeights::random(4);
        let opts = AhdOptions {
            states: 200,
            small: 3,
            large: 10,
            seed: 0,
            perception: 2000.0,
        };
        let r = measure(&w, &arena, &opts).unwrap();
        assert!(r.ahd.is_finite() && r.ahd > 0.0 && r.ci95 > 0.0, "{r:?}");
        assert_eq!((r.points_a, r.points_b), (600, 2000));
        let same = AhdOptions { large: 3, ..opts };
        let r3 = measure(&w, &arena, &same).unwrap();
        assert!(
            r3.ahd < r.ahd,
            "3 → 3 ({}) is nearer than 3 → 10 ({})",
            r3.ahd,
            r.ahd
        );
    }
}
