//! Action decoding and the APF-A heading (REFERENCE.md, "Actions" and "APF-A heading").

use super::NUM_ACTIONS;
use crate::geom::{dot, norm, rotate, Vec2};

/// Obstacles repel within this range (mm).
const INFLUENCE_RANGE: f64 = 800.0;
/// Wall following adds the repulsion back when closer than this (mm).
const WALL_CLOSE: f64 = 150.0;

/// The two APF-A parameters a policy chooses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ApfParams {
    /// Inter-robot balance λ.
    pub lambda: f64,
    /// Obstacle repulsion scale η.
    pub eta: f64,
}

/// The expected heading of action `a` in the headings action space, for a pursuer
/// heading `own`: `own` turned by a·15°, counter-clockwise (the sign of the observation's
/// angles: a heading at +90° is the one φ calls +0.5), actions 13–23 being the turns of
/// −165° … −15°.
///
/// Relative to the pursuer, because its observation is: every angle in it is measured from
/// its own heading, which it does not observe, so a heading in the arena frame would ask
/// the network for the one thing it cannot know (in arena-frame headings, ME learned
/// nothing in 1900 episodes: a collision in every training episode; in its own frame,
/// 0.52 success within 500).
pub fn action_heading(a: u8, own: Vec2) -> Vec2 {
    let th = a as f64 * std::f64::consts::TAU / NUM_ACTIONS as f64;
    let (s, c) = th.sin_cos();
    let h = own / own.norm().max(1e-12);
    Vec2::new(c * h.x - s * h.y, s * h.x + c * h.y)
}

/// Decodes an action index 0..23: η = 1e6, 1e7, 1e8 by thirds; λ = (4000/7)·(a mod 8).
pub fn decode_action(a: usize) -> ApfParams {
    let eta = if a < 8 {
        1e6
    } else if a < 16 {
        1e7
    } else {
        1e8
    };
    ApfParams {
        lambda: 4000.0 / 7.0 * (a % 8) as f64,
        eta,
    }
}

/// Everything the APF-A heading of one pursuer depends on.
#[derive(Debug, Clone, Copy)]
pub struct ApfInput<'a> {
    /// This pursuer's index into `positions`.
    pub index: usize,
    pub positions: &'a [Vec2],
    pub heading: Vec2,
    pub evader: Vec2,
    /// The point o (nearest obstacle sample or virtual obstacle).
    pub nearest: Vec2,
    pub params: ApfParams,
    /// One score per teammate in index order; all zeros means plain APF.
    pub attention: &'a [f64],
    pub perception: f64,
}

/// The APF-A forces and resulting heading of one pursuer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ApfOutput {
    pub attract: Vec2,
    pub repulse: Vec2,
    pub inter: Vec2,
    /// The normalised resultant before rounding.
    pub force: Vec2,
    pub wall_following: bool,
    /// After rounding to 3 decimals and the turn limit.
    pub heading: Vec2,
}

/// The inter-robot force F_in, weighted by attention when any score is non-zero.
pub fn inter_force(
    index: usize,
    positions: &[Vec2],
    lambda: f64,
    attention: &[f64],
    perception: f64,
) -> Vec2 {
    let p = positions[index];
    let n = positions
        .iter()
        .enumerate()
        .filter(|&(j, &q)| j != index && norm(q - p) < perception)
        .count();
    if n == 0 {
        return Vec2::zeros();
    }
    let weighted = attention.iter().any(|&a| a != 0.0) && n > 1;
    let mut sum = Vec2::zeros();
    for (slot, (_, &q)) in positions
        .iter()
        .enumerate()
        .filter(|&(j, _)| j != index)
        .enumerate()
    {
        let v = q - p;
        let d = norm(v);
        if d >= perception {
            continue;
        }
        let mut t = v / d * (0.5 - lambda / (d - 200.0));
        if weighted {
            // (t·α)·n, in the reference's order of operations.
            t = t * attention.get(slot).copied().unwrap_or(0.0) * n as f64;
        }
        sum += t;
    }
    sum / n as f64
}

/// The APF-A heading of one pursuer, with wall following, rounding and the turn limit.
pub fn apf_heading(inp: &ApfInput<'_>, turn_limit_rad: f64) -> ApfOutput {
    let p = inp.positions[inp.index];
    let to_e = inp.evader - p;
    let attract = to_e / norm(to_e);
    let d = norm(p - inp.nearest);
    let repulse = if d < INFLUENCE_RANGE {
        inp.params.eta * (1.0 / (d - 100.0) - 1.0 / INFLUENCE_RANGE) / ((d - 100.0) * (d - 100.0))
            * (p - inp.nearest)
            / d
    } else {
        Vec2::zeros()
    };
    let inter = inter_force(
        inp.index,
        inp.positions,
        inp.params.lambda,
        inp.attention,
        inp.perception,
    );
    let mut total = attract + repulse + inter;
    let wall_following = dot(attract + repulse, attract) < 0.0;
    if wall_following {
        let n1 = Vec2::new(-repulse.y, repulse.x);
        let n2 = -n1;
        total = if norm(inter) < 1.0 {
            if norm(n1 - inp.heading) > norm(n2 - inp.heading) {
                n2
            } else {
                n1
            }
        } else if dot(n1, inter) > 0.0 {
            n1
        } else {
            n2
        };
        if d < WALL_CLOSE {
            total += repulse;
        }
    }
    let force = total / norm(total);
    let rounded = force.map(|c| (c * 1000.0).round_ties_even() / 1000.0);
    ApfOutput {
        attract,
        repulse,
        inter,
        force,
        wall_following,
        heading: turn_limit(inp.heading, rounded, turn_limit_rad),
    }
}

/// Limits the turn from heading `h` towards `f` to `limit` radians: beyond it, `h` rotated
/// by ±limit, whichever has the larger dot product with `f`.
pub fn turn_limit(h: Vec2, f: Vec2, limit: f64) -> Vec2 {
    let c = (dot(h, f) / norm(h) / norm(f)).clamp(-1.0, 1.0);
    if c.acos() > limit {
        let a = rotate(h, limit);
        let b = rotate(h, -limit);
        if dot(a, f) > dot(b, f) {
            a
        } else {
            b
        }
    } else {
        f
    }
}
