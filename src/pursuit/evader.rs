//! The evader's escape policy, after Janosov et al. (REFERENCE.md, "Evader escape policy").

use super::draws::Draws;
use crate::arena::Arena;
use crate::geom::{dot, norm, normalize, Vec2};

/// Pursuers farther than this do not frighten the evader (mm).
const SENSITIVITY: f64 = 2000.0;
/// Panic below which the evader zigzags.
const PANIC_ZIGZAG: f64 = 0.2;
/// Obstacle distance above which zigzagging is allowed (mm).
const ZIGZAG_CLEARANCE: f64 = 300.0;
const INFLUENCE_RANGE: f64 = 800.0;
const ETA: f64 = 1e7;
/// Slip is considered when more than one pursuer is this close (mm).
const SLIP_RANGE: f64 = 500.0;
/// The pursuers' capture radius used in the slip rule (mm).
const SLIP_CAPTURE: f64 = 200.0;
/// A zigzag leg lasts until the count exceeds an integer drawn from this range (inclusive).
const ZIGZAG_LEG: (u32, u32) = (10, 14);
/// Repulsion averages over this many nearest obstacle samples.
const REPULSE_SAMPLES: usize = 10;

/// State the escape policy carries from step to step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvaderMemory {
    pub zigzag_count: u32,
    pub zigzag_direction: Vec2,
    pub slip: bool,
    pub last_slip_direction: Vec2,
    /// The evader's last velocity (mm/s); only its direction matters.
    pub heading: Vec2,
}

impl EvaderMemory {
    /// The state at reset: heading (0, 1), nothing else set.
    pub fn new() -> EvaderMemory {
        EvaderMemory {
            zigzag_count: 0,
            zigzag_direction: Vec2::zeros(),
            slip: false,
            last_slip_direction: Vec2::zeros(),
            heading: Vec2::new(0.0, 1.0),
        }
    }
}

impl Default for EvaderMemory {
    fn default() -> Self {
        Self::new()
    }
}

/// What the escape policy decided this step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvaderDecision {
    /// Velocity (mm/s), speed × unit direction.
    pub velocity: Vec2,
    pub zigzag: bool,
    pub wall_following: bool,
    /// Distance to the nearest obstacle sample (mm).
    pub nearest_obstacle: f64,
    /// Distance to the nearest pursuer (mm).
    pub nearest_pursuer: f64,
    /// How the direction came about, for diagnostics.
    pub forces: EvaderForces,
}

/// The terms the escape policy combined, and which rule had the last word.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvaderForces {
    /// F_esc: the zigzag direction when zigzagging, else the flee direction.
    pub escape: Vec2,
    /// The flee direction (normalised mean of (e − p)/|e − p|² over pursuers within
    /// range), whichever branch was taken.
    pub flee: Vec2,
    /// F_r, the averaged repulsion of the 10 nearest obstacle samples.
    pub repulse: Vec2,
    /// The two wall-following normals n1, n2 (n2 = −n1).
    pub normals: [Vec2; 2],
    /// Which normal wall following took (0 for n1, 1 for n2), when it did.
    pub wall_side: Option<usize>,
    /// The slip direction u through the gap of the two nearest pursuers, when more than
    /// one was within slip range.
    pub gap_direction: Option<Vec2>,
    /// Whether the slip rule set the direction (to u or −u).
    pub slipped: bool,
}

impl EvaderForces {
    /// The rule that set the direction, in the reference's words.
    pub fn branch(&self, zigzag: bool) -> String {
        let escape = if zigzag { "zigzag" } else { "flee" };
        match (self.slipped, self.wall_side) {
            (true, _) => format!("slip through the gap ({escape} otherwise)"),
            (false, Some(side)) => format!("{escape}, wall following along n{}", side + 1),
            (false, None) => format!("{escape} (F_esc + F_r)"),
        }
    }
}

/// One decision of the escape policy; updates `mem` (zigzag and slip state). The caller
/// decides whether the evader then moves and updates `mem.heading`.
pub fn evader_decision<D: Draws + ?Sized>(
    arena: &Arena,
    pursuers: &[Vec2],
    evader: Vec2,
    speed: f64,
    pursuer_speed: f64,
    mem: &mut EvaderMemory,
    rng: &mut D,
) -> EvaderDecision {
    let dists: Vec<f64> = pursuers.iter().map(|&p| norm(evader - p)).collect();
    let d_min = dists.iter().copied().fold(f64::INFINITY, f64::min);
    let nearest = arena.k_nearest::<REPULSE_SAMPLES>(evader);
    let o_min = nearest[0].1;

    let panic = if d_min > SENSITIVITY {
        0.0
    } else {
        1.0 / (std::f64::consts::E - 1.0) * ((-d_min / SENSITIVITY + 1.0).exp() - 1.0)
    };

    let flee = {
        let mut sum = Vec2::zeros();
        let mut n = 0usize;
        for (&p, &d) in pursuers.iter().zip(&dists) {
            if d < SENSITIVITY {
                sum += (evader - p) / (d * d);
                n += 1;
            }
        }
        if n == 0 {
            Vec2::zeros()
        } else {
            let mean = sum / n as f64;
            mean / norm(mean)
        }
    };
    let zigzag = panic < PANIC_ZIGZAG && o_min > ZIGZAG_CLEARANCE;
    let escape = if zigzag {
        if mem.zigzag_count > rng.integer(ZIGZAG_LEG.0, ZIGZAG_LEG.1) {
            mem.zigzag_count = 0;
        }
        if mem.zigzag_count == 0 {
            loop {
                let a = rng.uniform() * 2.0 * std::f64::consts::PI - std::f64::consts::PI;
                let dir = Vec2::new(a.cos(), a.sin());
                if dot(dir, mem.heading) > 0.0 {
                    mem.zigzag_direction = dir;
                    break;
                }
            }
        }
        mem.zigzag_count += 1;
        mem.zigzag_direction
    } else {
        mem.zigzag_count = 0;
        flee
    };

    let mut repulse = Vec2::zeros();
    for &(idx, d) in &nearest {
        if idx == usize::MAX || d >= INFLUENCE_RANGE {
            continue;
        }
        let o = arena.samples()[idx];
        repulse += ETA * (1.0 / (d - 100.0) - 1.0 / INFLUENCE_RANGE) / ((d - 100.0) * (d - 100.0))
            * (evader - o)
            / d;
    }
    let repulse = repulse / REPULSE_SAMPLES as f64;

    let wall_following = dot(escape + repulse, escape) < 0.0;
    let n1 = Vec2::new(-repulse.y, repulse.x);
    let n2 = -n1;
    let mut wall_side = None;
    let mut dir = if wall_following {
        let side = if dot(mem.heading, n1) > 0.0 {
            if d_min < 400.0 && dot(escape, n2) * 1.5 > dot(escape, -repulse) {
                1
            } else {
                0
            }
        } else if d_min < 400.0 && dot(escape, n1) * 1.5 > dot(escape, -repulse) {
            0
        } else {
            1
        };
        wall_side = Some(side);
        let mut f = [n1, n2][side];
        if o_min < 150.0 {
            f += repulse;
        }
        normalize(f)
    } else {
        normalize(repulse + escape)
    };

    // Slip through the gap between the two nearest pursuers.
    let mut gap_direction = None;
    let mut slipped = false;
    if dists.iter().filter(|&&d| d < SLIP_RANGE).count() > 1 {
        let (c1, c2) = two_nearest(&dists);
        let (c1, c2) = (pursuers[c1], pursuers[c2]);
        let u = normalize((c1 - evader) + (c2 - evader));
        gap_direction = Some(u);
        let gap = [c1, c2].iter().all(|&c| {
            let r = u * dot(u, c - evader);
            let tau_e = norm(r) / speed;
            let tau_c = (norm(r - c + evader) - SLIP_CAPTURE) / pursuer_speed;
            tau_e < tau_c
        });
        if !mem.slip {
            if gap && o_min < 300.0 && dot(repulse, u) >= 0.0 {
                dir = u;
                slipped = true;
                mem.last_slip_direction = u;
                mem.slip = true;
            } else {
                mem.slip = false;
            }
        } else if gap && o_min > 100.0 {
            slipped = true;
            dir = if dot(u, mem.last_slip_direction) >= 0.0 {
                u
            } else {
                -u
            };
        } else {
            mem.slip = false;
        }
    }

    EvaderDecision {
        velocity: dir * speed,
        zigzag,
        wall_following,
        nearest_obstacle: o_min,
        nearest_pursuer: d_min,
        forces: EvaderForces {
            escape,
            flee,
            repulse,
            normals: [n1, n2],
            wall_side,
            gap_direction,
            slipped,
        },
    }
}

/// Indices of the two smallest distances (ties by lower index).
fn two_nearest(d: &[f64]) -> (usize, usize) {
    let mut a = 0;
    for i in 1..d.len() {
        if d[i] < d[a] {
            a = i;
        }
    }
    let mut b = usize::MAX;
    for i in 0..d.len() {
        if i != a && (b == usize::MAX || d[i] < d[b]) {
            b = i;
        }
    }
    (a, b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pursuit::episode_rng;

    #[test]
    fn an_unhurried_evader_zigzags_forward_for_11_to_15_steps_at_a_time() {
        let arena = Arena::training();
        // Pursuers far away (no panic), evader in open space, and kept there.
        let pursuers = [
            Vec2::new(300.0, 300.0),
            Vec2::new(700.0, 300.0),
            Vec2::new(1100.0, 300.0),
        ];
        let e = Vec2::new(1800.0, 3300.0);
        let mut mem = EvaderMemory::new();
        let mut rng = episode_rng(11, 0);
        let mut runs = Vec::new();
        let mut run = 0;
        let mut last_dir = Vec2::zeros();
        for _ in 0..400 {
            let heading = mem.heading;
            let d = evader_decision(&arena, &pursuers, e, 600.0, 300.0, &mut mem, &mut rng);
            assert!(d.zigzag);
            let dir = d.velocity / 600.0;
            assert!((dir.norm() - 1.0).abs() < 1e-12);
            if dir != last_dir {
                assert!(dot(dir, heading) > 0.0, "a new zigzag leg never turns back");
                if run > 0 {
                    runs.push(run);
                }
                run = 0;
                last_dir = dir;
            }
            run += 1;
            mem.heading = d.velocity;
        }
        assert!(runs.len() > 20);
        assert!(runs.iter().all(|&r| (11..=15).contains(&r)), "{runs:?}");
        assert!(
            runs.iter().any(|&r| r != runs[0]),
            "leg length is drawn, not fixed: {runs:?}"
        );
    }

    #[test]
    fn a_frightened_evader_flees_its_pursuers_and_draws_no_random_numbers() {
        let arena = Arena::training();
        let e = Vec2::new(1800.0, 3300.0);
        let pursuers = [
            Vec2::new(1800.0, 2900.0),
            Vec2::new(1500.0, 3300.0),
            Vec2::new(3000.0, 1000.0),
        ];
        let mut mem = EvaderMemory::new();
        let mut a = episode_rng(1, 0);
        let b = a.clone();
        let d = evader_decision(&arena, &pursuers, e, 600.0, 300.0, &mut mem, &mut a);
        assert!(!d.zigzag);
        assert!(
            d.velocity.x > 0.0 && d.velocity.y > 0.0,
            "away from both near pursuers: {:?}",
            d.velocity
        );
        assert_eq!(a, b, "no randomness outside zigzag");
    }
}
